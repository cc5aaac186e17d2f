"""Dataset statistics against numpy, the pooled per-bone view, PNG histograms."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from actnet.data.features import FeatureSpec
from actnet.data.stats import column_moments, feature_stats, plot_histograms, pooled_bone_stats
from actnet.data.store import Dataset

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def make_dataset(spec: FeatureSpec, n_runs: int = 4, rows: int = 50, seed: int = 0) -> Dataset:
    """Random rows with per-column offsets and scales, ``n_runs`` runs (mirrored pairs)."""
    rng = np.random.default_rng(seed)
    runs = [{"clip": f"c{i // 2}", "mirrored": bool(i % 2), "rows": rows, "duration_s": rows * 0.02} for i in range(n_runs)]
    n = n_runs * rows
    X = (rng.standard_normal((n, spec.num_features)) * rng.uniform(0.1, 5, spec.num_features) + rng.uniform(-3, 3, spec.num_features)).astype(np.float32)
    step = np.tile(np.arange(rows), n_runs).astype(np.int32)
    return Dataset(
        spec=spec, X=X, y=rng.standard_normal((n, spec.num_labels)).astype(np.float32), runs=runs, step=step,
        time=(step * 0.02).astype(np.float32), contact=np.zeros(n, bool), meta={"dt": 0.02},
    )  # fmt: skip


@pytest.mark.parametrize("spec", [FeatureSpec("thesis"), FeatureSpec("rotvec", velocities=True, bones=("Hips", "LeftUpLeg"))])
def test_feature_stats_match_numpy(spec: FeatureSpec):
    ds = make_dataset(spec)
    stats = feature_stats(ds)
    assert [s["name"] for s in stats] == spec.feature_columns() + spec.label_columns()
    assert {s["kind"] for s in stats[: spec.num_features]} == {"feature"}
    both = np.concatenate([ds.X, ds.y], axis=1).astype(np.float64)
    for key, fn in [("mean", np.mean), ("std", np.std), ("min", np.min), ("max", np.max)]:
        assert np.allclose([s[key] for s in stats], fn(both, axis=0), rtol=1e-12, atol=1e-12), key
    units = {s["name"]: s["unit"] for s in stats}
    assert units[f"{spec.bones[0]}.err_rot.x"] == ("deg (Unity Euler delta)" if spec.name == "thesis" else "rad (rotation vector)")
    assert units[f"{spec.bones[-1]}.angvel.z"] == "rad/s"


def test_chunked_moments_match_numpy():
    rng = np.random.default_rng(1)
    a = (rng.standard_normal((150_000, 3)) * [1, 100, 1e-3] + [1e3, -5, 0]).astype(np.float32)
    m = column_moments(a)
    ref = a.astype(np.float64)
    assert np.allclose(m["mean"], ref.mean(axis=0), rtol=1e-12)
    assert np.allclose(m["std"], ref.std(axis=0), rtol=1e-10)
    with pytest.raises(ValueError, match="non-empty"):
        column_moments(np.zeros((0, 3), np.float32))


def test_pooled_bone_stats():
    spec = FeatureSpec("thesis", velocities=True, bones=("Hips", "Head", "LeftFoot"))
    ds = make_dataset(spec)
    pooled = pooled_bone_stats(ds)
    assert [p["name"] for p in pooled[:12]] == [f"{k}.{a}" for k in ("err_pos", "err_rot", "cur_vel", "cur_angvel") for a in "xyz"]
    assert [p["name"] for p in pooled[12:]] == [f"{k}.{a}" for k in ("vel", "angvel") for a in "xyz"]
    x = ds.X.astype(np.float64).reshape(len(ds), 3, 12)
    j = 4  # err_rot.y
    col = x[:, :, j].ravel()
    assert pooled[j]["name"] == "err_rot.y" and pooled[j]["unit"].startswith("deg")
    assert np.isclose(pooled[j]["mean"], col.mean()) and np.isclose(pooled[j]["std"], col.std())
    assert pooled[j]["min"] == col.min() and pooled[j]["max"] == col.max()
    yv = ds.y.astype(np.float64).reshape(len(ds), 3, 6)[:, :, 5].ravel()
    assert np.isclose(pooled[17]["mean"], yv.mean()) and pooled[17]["name"] == "angvel.z"


def assert_png(path: Path) -> None:
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, path
    assert len(data) > 5000, (path, len(data))


def test_plot_histograms(tmp_path: Path):
    ds = make_dataset(FeatureSpec("rotvec", velocities=True, bones=("Hips", "Spine", "LeftFoot")), n_runs=2, rows=40)
    with pytest.warns(UserWarning, match=r"\['Head'\] are not in the dataset"):
        paths = plot_histograms(ds, tmp_path / "plots", bins=20)
    assert [p.name for p in paths] == ["hist_X_Hips.png", "hist_X_LeftFoot.png", "hist_X_pooled.png", "hist_y.png"]
    for p in paths:
        assert_png(p)
    assert not list((tmp_path / "plots").glob("*.tmp"))


def test_plot_histograms_no_listed_bone(tmp_path: Path):
    ds = make_dataset(FeatureSpec("thesis", bones=("Spine",)), n_runs=1, rows=30)
    with pytest.warns(UserWarning):
        paths = plot_histograms(ds, tmp_path)
    assert [p.name for p in paths] == ["hist_X_pooled.png"]
    assert_png(paths[0])
