"""Jointed datasets: `actnet record --body jointed` rows (proprioception and next target,
torque and assist labels), the observation shared with ``actnet/JointedTrack-v0``, and the
commands that refuse what they cannot use."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import actnet.envs  # noqa: F401  (registers the environments)
from actnet.data import proprio
from actnet.data.proprio import JointedFeatureSpec
from actnet.data.store import load_dataset
from actnet.sim.jointed_body import build_jointed
from actnet.motion.library import load_clip

ACTNET = [str(Path(sys.executable).with_name("actnet"))]


def _record(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(ACTNET + ["record", "walk", "--body", "jointed", "--seconds", "1", "--out", str(tmp_path / "j.parquet"), *args], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def exact(tmp_path_factory):
    """Inverse dynamics with the unlimited assist: the body is on the reference at every step."""
    d = tmp_path_factory.mktemp("jrec")
    proc = _record(d, "--assist", "unlimited")
    assert proc.returncode == 0, proc.stderr
    return load_dataset(d / "j.parquet")


def test_the_columns_match_the_body():
    spec = JointedFeatureSpec()
    body = build_jointed(load_clip("walk").rig)
    joints_q, joints_v = body.nq - 7, body.nv - 6
    assert spec.num_features == 2 * joints_q + joints_v + 1 + 4 + 6 + 3 + 4
    assert spec.num_labels == joints_v + 6
    assert len(set(spec.feature_columns())) == spec.num_features
    assert spec.unit("target.q.LeftLeg.angle") == spec.unit("q.LeftLeg.angle") and spec.unit("assist.force.x").startswith("N")


def test_recorded_rows_follow_the_reference(exact):
    ds = exact
    assert ds.spec.body == "jointed" and [r["mirrored"] for r in ds.runs] == [False, True]
    assert ds.X.shape == (len(ds), 151) and ds.y.shape == (len(ds), 43)
    cols = ds.spec.feature_columns()
    q = [i for i, c in enumerate(cols) if c.startswith("q.")]
    target_q = [cols.index("target." + cols[i]) for i in q]
    run = slice(0, ds.runs[0]["rows"])
    X = ds.X[run]
    # Tracked exactly: the joints reached at step t + 1 are the targets of step t.
    np.testing.assert_allclose(X[1:, q], X[:-1, target_q], atol=2e-4)
    # The root target is where the body's root goes next: the walk steps forward.
    pos = [cols.index(f"target.root.pos.{a}") for a in "xyz"]
    assert np.abs(X[:, pos]).max() > 1e-3
    # Labels: torques within the body's limits; the unlimited assist holds the body (force up).
    labels = ds.spec.label_columns()
    limit = build_jointed(load_clip("walk").rig).torque_limit
    assert (np.abs(ds.y[:, :37]) <= limit + 1e-3).all()
    assert ds.y[:, labels.index("assist.force.z")].mean() > 0
    assert np.isfinite(ds.X).all() and np.isfinite(ds.y).all()


def test_without_assist_the_run_ends_at_its_fall(tmp_path):
    proc = subprocess.run(ACTNET + ["record", "run", "--body", "jointed", "--no-mirror", "--out", str(tmp_path / "f.parquet")], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    ds = load_dataset(tmp_path / "f.parquet")
    (run,) = ds.runs
    assert run["fell_s"] is not None and run["rows"] == round(run["fell_s"] / ds.dt)
    assert not ds.y[:, -6:].any(), "no assist: the assist labels are zero"


def test_the_environment_observes_what_datasets_record():
    env = gym.make("actnet/JointedTrack-v0", clips=["walk"])
    obs, _ = env.reset(seed=3)
    inner = env.unwrapped
    d, body = inner.body.data, inner.body
    target = inner.reference.qpos[inner._frame() + inner._substeps]
    expected = proprio.observe(d.qpos[None, : body.nq], d.qvel[None, : body.nv], target[None])[0]
    np.testing.assert_allclose(obs, expected, rtol=1e-6, atol=1e-6)
    assert obs.shape == (JointedFeatureSpec().num_features,)


def test_free_body_options_and_training_are_refused(tmp_path, exact):
    proc = _record(tmp_path, "--velocities")
    assert proc.returncode == 2 and "--velocities is for the free body" in proc.stderr
    proc = subprocess.run(ACTNET + ["record", "walk", "--assist", "unlimited", "--out", str(tmp_path / "x.parquet")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "--body jointed" in proc.stderr
    from actnet.data.store import save_dataset

    save_dataset(exact, tmp_path / "j.parquet")
    proc = subprocess.run(ACTNET + ["train", str(Path(__file__).resolve().parents[1] / "configs" / "tiny.toml"), "--data", str(tmp_path / "j.parquet"), "--out", str(tmp_path / "run")], capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0 and "jointed-body dataset" in proc.stderr and proc.stderr.strip().count("\n") == 0, proc.stderr
    proc = subprocess.run(ACTNET + ["data", "stats", str(tmp_path / "j.parquet")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "tau.LeftFoot.x" in proc.stdout and "jointed body" in proc.stdout
