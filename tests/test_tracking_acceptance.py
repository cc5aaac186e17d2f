"""The analytic controller tracks every built-in and every real mocap clip, whole, plain and
mirrored, to float precision (gain 1, no latency)."""

import pytest

from actnet.motion.bvh import bundled_clip_paths
from actnet.motion.retarget import load_bvh
from actnet.motion.library import builtin_names, load_clip, prepare
from actnet.control.analytic import AnalyticController
from actnet.sim.loop import run
from actnet.sim.metrics import compute_metrics, summarize

from conftest import shared_mocap_files


def check_tracks(clip):
    for c in (clip, clip.mirror()):
        traj = run(c, AnalyticController())
        s = summarize(traj, compute_metrics(traj, c.rig))
        assert not s["broken"], s
        assert s["pos_err_mean_m"] < 1e-4, s
        assert s["rot_err_mean_deg"] < 0.05, s
        assert s["gap_max_m"] < 1e-6, s


@pytest.mark.parametrize("name", builtin_names())
def test_builtin_clip(name):
    check_tracks(prepare(load_clip(name)))


@pytest.mark.parametrize("path", bundled_clip_paths(), ids=lambda p: p.name)
def test_bundled_clip(path):
    check_tracks(prepare(load_bvh(path)))


@pytest.mark.parametrize("path", shared_mocap_files(), ids=lambda p: p.name)
def test_shared_mocap_clip(path):
    check_tracks(prepare(load_bvh(path)))


def test_shared_mocap_present_or_skipped(mocap_files):
    assert len(mocap_files) >= 17
