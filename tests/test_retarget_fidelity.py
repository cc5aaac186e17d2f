"""Retargeting keeps the clips' geometry: the groundtruth actnet plays against an independent
forward kinematics (pybvh) of the same BVH files.

Compared: the pairwise distances among 14 joints (hips, head, shoulders, elbows, wrists, hips of
the legs, knees, ankles), which no choice of axes, units or root convention changes, at the
instants where a 50 Hz control step falls on a source frame (no interpolation on either side).
A 16-bone rig cannot follow joints that the source moves between its mapped ones (clavicles
shrugging, a lower back, two neck joints) exactly; what it can, it does: see docs/RESULTS.md."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pybvh
import pytest

from actnet.motion.bvh import bundled_clip_paths
from actnet.motion.fidelity import MEASURED_JOINTS, distance_error_mm
from actnet.motion.retarget import load_bvh
from actnet.rig import BONE_INDEX

MOCAP = Path(__file__).resolve().parents[2] / "shared" / "mocap"
CLIPS = sorted(MOCAP.glob("*.bvh")) if MOCAP.is_dir() else []
DT = 0.02  # s, the control step
ON_FRAME = 0.02  # a step within 2 % of a frame time of a source frame falls on it


CHEST_PAIRS = [(MEASURED_JOINTS.index(a), MEASURED_JOINTS.index(b)) for a, b in (("Head", "LeftArm"), ("Head", "RightArm"), ("LeftArm", "RightArm"))]


@functools.lru_cache(maxsize=None)
def measured(path: Path) -> tuple[np.ndarray, float]:
    """``(N, 91)`` mm: distance errors of the groundtruth at the steps that fall on frames; and
    how much the source itself bends what the rig holds rigid: the 99th percentile (mm) of the
    change of the head-to-shoulder and shoulder-to-shoulder distances from their medians."""
    clip = load_bvh(path)
    ground = clip.resample(DT).positions  # what the simulation plays, 50 Hz
    ref = pybvh.read_bvh_file(str(path))
    names = list(ref.joint_names)
    cols = [names.index(clip.meta["mapping"][b]) for b in MEASURED_JOINTS]
    frame_time = clip.meta["frame_time"]
    first = int(clip.meta["skipped_first_frame"])
    steps = np.arange(len(ground))
    frames = steps * DT / frame_time
    on = np.abs(frames - np.round(frames)) < ON_FRAME
    source = ref.joint_positions()[np.round(frames[on]).astype(int) + first][:, cols] * clip.meta["metres_per_unit"]
    ours = ground[on][:, [BONE_INDEX[b] for b in MEASURED_JOINTS]]
    assert len(ours) >= 5, f"{path.name}: only {len(ours)} steps fall on a frame"
    sides = np.stack([np.linalg.norm(source[:, a] - source[:, b], axis=-1) for a, b in CHEST_PAIRS], axis=1)
    bend = 1000.0 * np.percentile(np.abs(sides - np.median(sides, axis=0)), 99)
    return distance_error_mm(ours, source), float(bend)


@pytest.mark.skipif(not CLIPS, reason=f"the reference mocap set {MOCAP} is not here")
@pytest.mark.parametrize("path", CLIPS, ids=[p.stem for p in CLIPS])
def test_distances_between_joints_are_kept(path):
    _check_clip(path)


@pytest.mark.parametrize("path", bundled_clip_paths(), ids=lambda p: p.stem)
def test_bundled_clips_keep_their_geometry(path):
    _check_clip(path)


def _check_clip(path: Path) -> None:
    """Median at most 1 mm; 99th percentile at most 10 mm, or, where the source's shoulders
    move on its chest (clavicles shrugging), within a quarter more than they move: the rig's
    shoulders sit on a rigid chest, so every distance to a shoulder carries that motion."""
    err, bend = measured(path)
    assert np.median(err) <= 1.0, f"{path.name}: median distance error {np.median(err):.2f} mm"
    p99 = np.percentile(err, 99)
    assert p99 <= max(10.0, 1.25 * bend), f"{path.name}: 99th percentile {p99:.1f} mm; the source's chest bends {bend:.1f} mm"


@pytest.mark.skipif(not CLIPS, reason=f"the reference mocap set {MOCAP} is not here")
def test_distances_over_the_whole_set():
    err = np.concatenate([measured(p)[0].ravel() for p in CLIPS])
    assert np.median(err) <= 1.0 and np.percentile(err, 99) <= 10.0, (np.median(err), np.percentile(err, 99))


def test_recorded_fidelity_matches_the_independent_measure():
    """``meta["fidelity"]`` (our own kinematics, every frame) tells the same story."""
    path = bundled_clip_paths()[0]
    recorded = load_bvh(path).meta["fidelity"]["distance_error_mm"]
    err, _ = measured(path)
    assert abs(recorded["median"] - np.median(err)) < 0.5
    assert abs(recorded["p99"] - np.percentile(err, 99)) < 3.0
