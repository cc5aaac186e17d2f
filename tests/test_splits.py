"""Splits: by clip (mirrored pairs together, seeded, fractions approximated) and contiguous."""

from __future__ import annotations

import json

import numpy as np
import pytest

from actnet.data.features import FeatureSpec
from actnet.data.splits import SPLIT_NAMES, Splits, split_dataset
from actnet.data.store import Dataset


def make_dataset(clips, mirrored=True, spec=None, seed=0, dt=0.02) -> Dataset:
    """Random rows; each clip ``(name, rows)`` as a plain run, then (if ``mirrored``) its mirror."""
    spec = spec or FeatureSpec("thesis", bones=("Hips", "LeftUpLeg"))
    runs = []
    for name, n in clips:
        runs.append({"clip": name, "mirrored": False, "rows": n, "duration_s": n * dt})
        if mirrored:
            runs.append({"clip": name, "mirrored": True, "rows": n, "duration_s": n * dt})
    n = sum(r["rows"] for r in runs)
    rng = np.random.default_rng(seed)
    step = np.concatenate([np.arange(r["rows"]) for r in runs]).astype(np.int32)
    return Dataset(
        spec=spec, X=rng.standard_normal((n, spec.num_features)).astype(np.float32),
        y=rng.standard_normal((n, spec.num_labels)).astype(np.float32), runs=runs, step=step,
        time=(step * dt).astype(np.float32), contact=np.zeros(n, bool), meta={"dt": dt},
    )  # fmt: skip


def many_clips(k=40, seed=1):
    rng = np.random.default_rng(seed)
    return [(f"clip{i:02d}", int(n)) for i, n in enumerate(rng.integers(20, 60, size=k))]


def assert_valid(ds: Dataset, sp: Splits) -> None:
    """Every segment inside one run, no overlaps, all rows covered."""
    sp.check(ds)
    run = ds.run_index
    for name in SPLIT_NAMES:
        for a, b in sp.segments(name):
            assert run[a] == run[b - 1], f"{name} segment ({a}, {b}) crosses runs"
    rows = np.concatenate([sp.rows(n) for n in SPLIT_NAMES])
    assert np.array_equal(np.sort(rows), np.arange(len(ds)))


def clips_of(ds: Dataset, sp: Splits, name: str) -> set[tuple[str, bool]]:
    run = ds.run_index
    return {(ds.runs[i]["clip"], ds.runs[i]["mirrored"]) for i in np.unique(run[sp.rows(name)])}


def test_by_clip_keeps_mirrored_pairs_and_runs_together():
    ds = make_dataset(many_clips())
    sp = split_dataset(ds, seed=3)
    assert_valid(ds, sp)
    seen = {}
    for name in SPLIT_NAMES:
        for clip, _mirrored in clips_of(ds, sp, name):
            assert seen.setdefault(clip, name) == name, f"clip {clip} in two splits"
        for clip, _ in clips_of(ds, sp, name):
            assert {(clip, False), (clip, True)} <= clips_of(ds, sp, name)
    # one segment per run
    assert sum(len(sp.segments(n)) for n in SPLIT_NAMES) == len(ds.runs)


def test_fractions_approximated():
    ds = make_dataset(many_clips(60))
    largest = max(r["rows"] for r in ds.runs) * 2
    for fr in [(0.8, 0.1, 0.1), (0.5, 0.3, 0.2), (0.6, 0.4, 0.0)]:
        sizes = split_dataset(ds, fractions=fr, seed=0).sizes()
        for name, f in zip(SPLIT_NAMES, fr):
            assert abs(sizes[name] - f * len(ds)) <= largest, (fr, sizes)
    assert split_dataset(ds, fractions=(0.6, 0.4, 0.0)).performance == []


def test_deterministic_and_seed_matters():
    ds = make_dataset(many_clips())
    a, b = split_dataset(ds, seed=7), split_dataset(ds, seed=7)
    assert a.to_dict() == b.to_dict()
    assert any(split_dataset(ds, seed=s).to_dict() != a.to_dict() for s in range(8))


def test_three_groups_each_split_gets_one():
    ds = make_dataset([("a", 40), ("b", 40), ("c", 40)])
    for seed in range(5):
        sp = split_dataset(ds, seed=seed)
        assert_valid(ds, sp)
        assert all(len(sp.segments(n)) == 2 for n in SPLIT_NAMES)  # one clip + its mirror each
        assert sp.info["mode"] == "clip" and sum(len(c) for c in sp.info["clips"].values()) == 3


def test_too_few_groups():
    ds = make_dataset([("a", 40), ("b", 10)])
    with pytest.raises(ValueError, match="2 clip group.*mirrored copy.*contiguous=True"):
        split_dataset(ds)
    sp = split_dataset(ds, fractions=(0.8, 0.2, 0.0))
    assert sp.performance == [] and sp.sizes()["train"] == 80


@pytest.mark.parametrize("fr", [(0.8, 0.1), (0.9, 0.2, 0.1), (1.1, -0.05, -0.05), (float("nan"), 0.5, 0.5)])
def test_bad_fractions(fr):
    with pytest.raises(ValueError, match="fractions"):
        split_dataset(make_dataset([("a", 5), ("b", 5), ("c", 5)]), fractions=fr)


def test_contiguous_thesis_way():
    ds = make_dataset([("a", 37), ("b", 50), ("c", 13)])  # 200 rows in 6 runs
    sp = split_dataset(ds, contiguous=True)
    assert_valid(ds, sp)
    assert sp.sizes() == {"train": 160, "test": 20, "performance": 20}
    assert np.array_equal(sp.rows("train"), np.arange(160))
    assert np.array_equal(sp.rows("test"), np.arange(160, 180))
    b = ds.boundaries  # [0, 37, 74, 124, 174, 187, 200]
    assert sp.train == [(0, 37), (37, 74), (74, 124), (124, 160)]
    assert sp.test == [(160, 174), (174, 180)]
    assert sp.performance == [(180, 187), (187, 200)] and b[-1] == 200
    assert split_dataset(ds, contiguous=True, seed=5).to_dict() == sp.to_dict()


def test_contiguous_too_small():
    with pytest.raises(ValueError, match="too few"):
        split_dataset(make_dataset([("a", 3)], mirrored=False), contiguous=True)


def test_to_dict_round_trip_json():
    ds = make_dataset(many_clips(10))
    sp = split_dataset(ds, seed=2)
    back = Splits.from_dict(json.loads(json.dumps(sp.to_dict())))
    assert back == sp
    for n in SPLIT_NAMES:
        assert np.array_equal(back.rows(n), sp.rows(n))
    with pytest.raises(ValueError, match=r"splits\['test'\]\[0\]"):
        Splits.from_dict({"train": [[0, 5]], "test": [[5, "x"]]})
    with pytest.raises(ValueError, match="unknown split"):
        sp.rows("validation")


def test_check_rejects_crossing_segment():
    ds = make_dataset([("a", 10), ("b", 10)], mirrored=False)
    with pytest.raises(ValueError, match="crosses the end of run 0 at row 10"):
        Splits(train=[(5, 15)]).check(ds)


def test_repeated_recordings_of_a_clip_stay_together():
    """The recorder names a second recording of a clip ``walk#2``: same group as ``walk``."""
    clips = many_clips(12) + [("clip03#2", 30), ("clip03#3", 20)]
    ds = make_dataset(clips)
    for seed in range(6):
        sp = split_dataset(ds, seed=seed)
        homes = {name for name in SPLIT_NAMES for c, _ in clips_of(ds, sp, name) if c.startswith("clip03")}
        assert len(homes) == 1
