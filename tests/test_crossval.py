"""``actnet crossval``: folds by clip, one bundle per fold, held-out runs in closed loop."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from actnet.data.splits import clip_folds, held_out_split
from actnet.data.store import load_dataset

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "tiny.toml"


@pytest.fixture(scope="module")
def quick_config(tmp_path_factory) -> Path:
    """tiny.toml cut to one trial of 40 steps: the test is about the folds, not the fit."""
    text = CONFIG.read_text().replace("iterations = 300", "iterations = 40").replace("eval_every = 50", "eval_every = 20")
    text = text.replace("learning_rate = [3e-3, 1e-3]", "learning_rate = [3e-3]")
    assert "iterations = 40" in text and "learning_rate = [3e-3]" in text
    path = tmp_path_factory.mktemp("config") / "quick.toml"
    path.write_text(text)
    return path


def _actnet(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "actnet.cli", *args], capture_output=True, text=True, timeout=600, cwd=cwd)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("crossval")
    res = _actnet("record", "walk", "idle", "squat", "wave", "--seconds", "1.5", "--out", "cv.parquet", cwd=folder)
    assert res.returncode == 0, res.stderr
    return folder / "cv.parquet"


def test_folds_keep_mirrors_with_their_clips_and_cover_every_clip(dataset):
    ds = load_dataset(dataset)
    folds = clip_folds(ds, 3, seed=1)
    assert sorted(g for f in folds for g in f) == ["idle", "squat", "walk", "wave"] and all(folds)
    split = held_out_split(ds, folds[0])
    split.check(ds)
    held = {ds.runs[i]["clip"] for i in ds.run_index[split.rows("performance")]}
    trained = {ds.runs[i]["clip"] for i in ds.run_index[split.rows("train")]}
    assert held == set(folds[0]) and not held & trained and split.sizes()["test"] == 0
    with pytest.raises(ValueError, match="a clip group per fold"):
        clip_folds(ds, 5)
    with pytest.raises(ValueError, match="not in the dataset"):
        held_out_split(ds, ["run"])


def test_crossval_trains_a_bundle_per_fold_and_evaluates_its_unseen_clips(dataset, quick_config, tmp_path):
    res = _actnet("crossval", str(quick_config), "--data", str(dataset), "--out", "cv", "--folds", "2", "--latencies", "0,2",
                  "--seconds", "0.5", "--unroll-iterations", "2", "--workers", "2", cwd=tmp_path)  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "cross-validation by clip" in res.stdout
    report = json.loads((tmp_path / "cv" / "crossval.json").read_text())
    folds = report["folds"]
    assert len(folds) == 2 and sorted(sum((f["held_out"] for f in folds), [])) == ["idle", "squat", "walk", "wave"]
    for f in folds:  # each bundle trained without its fold's clips, fine-tuned on the others
        assert Path(f["bundle"]).parent.name == f"fold{f['fold']}" and Path(f["bundle"]).name == "unroll"
        run_summary = json.loads((tmp_path / "cv" / f"fold{f['fold']}" / "train" / "summary.json").read_text())
        assert sorted(run_summary["splits"]["clips"]["performance"]) == sorted(f["held_out"])
        assert not set(run_summary["splits"]["clips"]["train"]) & set(f["held_out"])
    rows = report["rows"]
    assert {r["condition"] for r in rows} == {"latency 0", "latency 2", "dome"}
    assert len(rows) == 4 * 2 * 3 * 2  # 4 clips, plain and mirrored, 3 conditions, gap correction 0 and 1
    assert {r["clip"] for r in rows if r["fold"] == 0} == {c for g in folds[0]["held_out"] for c in (g, f"{g} (mirrored)")}
    total = {(s["condition"], s["gap_correction"]): s for s in report["summary"] if s["fold"] == "all"}
    assert total[("latency 2", 0.0)]["runs"] == 8 and total[("latency 0", 0.0)]["median_ratio"] is None
    assert total[("latency 2", 0.0)]["compensated_broken"] == 0
    # The gap correction keeps every joint closed, whatever the (tiny, poor) network predicts.
    corrected = [r for r in rows if r["gap_correction"] == 1.0 and not r["dome"]]
    assert max(r["network_gap_max_mm"] for r in corrected) < 1.0
    assert not any(r["network_broken"] for r in corrected)


def test_crossval_refuses_bad_latencies(dataset, tmp_path):
    res = _actnet("crossval", str(CONFIG), "--data", str(dataset), "--out", "cv", "--latencies", "0,x", cwd=tmp_path)
    assert res.returncode == 2 and "latencies" in res.stderr and "Traceback" not in res.stderr


def test_clips_sharing_a_name_share_a_fold_and_are_all_evaluated(tmp_path):
    """The built-in walk and a walk.glb file are one clip group (one fold), two sources."""
    from actnet.evaluate.crossval import clip_sources

    glb = Path(__file__).parent / "data" / "formats" / "walk.glb"
    res = _actnet("record", "walk", str(glb), "--seconds", "0.3", "--out", "two.parquet", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    sources = clip_sources(load_dataset(tmp_path / "two.parquet"))
    assert list(sources) == ["walk"] and sources["walk"] == ["walk", str(glb)]
