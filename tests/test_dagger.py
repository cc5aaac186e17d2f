"""DAgger: the bundle's own rollouts on the training clips, labelled by the analytic
controller, are added to the data; held-out clips stay held out."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from actnet.data.features import FeatureSpec
from actnet.data.recorder import RecordOptions, record
from actnet.data.store import load_dataset, save_dataset
from actnet.motion.library import load_clip, prepare
from actnet.nn.config import load_config
from actnet.nn.dagger import dagger

ROOT = Path(__file__).resolve().parents[1]
CLIPS = ("walk", "wave", "squat", "dance", "kick", "punch")


def test_one_round(tmp_path):
    torch.set_num_threads(1)
    clips = [prepare(load_clip(n), seconds=2.0) for n in CLIPS]
    base = save_dataset(record(clips, RecordOptions(spec=FeatureSpec("rotvec"))), tmp_path / "base.parquet")
    rounds = dagger(load_config(ROOT / "configs" / "tiny.toml"), base, clips, tmp_path / "dagger", rounds=1)
    assert [r.index for r in rounds] == [0, 1] and rounds[1].rows_added > 0
    splits = [json.loads((r.run.folder / "summary.json").read_text())["splits"]["clips"] for r in rounds]
    assert splits[0] == splits[1], "the clip split is the same in every round"
    data = load_dataset(tmp_path / "dagger" / "round1" / "data.parquet")
    added = [r for r in data.runs if "#" in r["clip"]]
    assert {r["clip"].split("#")[0] for r in added} == set(splits[0]["train"]), "only training clips rolled out"
    assert all(r["clip"].endswith("#101") for r in added) and len(data) == len(load_dataset(base)) + rounds[1].rows_added
    assert load_dataset(base).meta["recorder"].get("driver") is None and data.meta["appended"][0]["driver"] == str(rounds[0].run.bundle)
    # The added rows are the network's own states, labelled by the analytic controller: the
    # label is the deadbeat velocity of the row's error (rotvec: y = X / dt, exactly).
    start = sum(r["rows"] for r in data.runs[: data.runs.index(added[0])])
    X, y = data.X[start : start + added[0]["rows"]], data.y[start : start + added[0]["rows"]]
    np.testing.assert_allclose(y, X / data.dt, rtol=1e-4, atol=1e-4)
    assert np.abs(X).max() > 0
    # ... and not the analytic controller's (which the base recording holds for the same clip).
    clip = added[0]["clip"].split("#")[0]
    same = next(r for r in data.runs if r["clip"] == clip and r["mirrored"] == added[0]["mirrored"])
    base_start = sum(r["rows"] for r in data.runs[: data.runs.index(same)])
    n = min(same["rows"], added[0]["rows"])
    assert not np.allclose(X[:n], data.X[base_start : base_start + n], atol=1e-6)


def test_record_options_round_trip_through_the_dataset_meta():
    from actnet.sim.dome import DomeOptions
    from actnet.sim.perturb import PerturbOptions
    from actnet.sim.scene import SceneOptions

    spec = FeatureSpec("rotvec", heading_frame=True)
    scene = SceneOptions(gravity=(0.0, 0.0, -9.81), self_collision=True, servo_stiffness=2.0)
    opts = RecordOptions(spec=spec, mirror=False, dt=0.01, dome=DomeOptions(box_mass=1.0, target_bones=("LeftHand",)), perturb=PerturbOptions(rate=2.0), scene=scene)
    assert RecordOptions.from_dict(opts.to_dict(), spec, 0.01) == opts
    assert RecordOptions.from_dict({}, spec, 0.02).scene.servo_stiffness == 0.0, "older recordings: explicit forces"


def test_a_pinned_split_is_kept_and_checked():
    from actnet.data.splits import PINNED_SPLIT_KEY, split_dataset

    clips = [prepare(load_clip(n), seconds=1.0) for n in ("walk", "wave", "squat")]
    data = record(clips, RecordOptions(spec=FeatureSpec("rotvec")))
    data.meta[PINNED_SPLIT_KEY] = {"train": ["walk", "wave"], "test": ["squat"], "performance": []}
    s = split_dataset(data, (0.1, 0.1, 0.8))  # the fractions do not move a pinned clip
    assert s.info["clips"] == {"train": ["walk", "wave"], "test": ["squat"], "performance": []} and s.sizes()["performance"] == 0
    data.meta[PINNED_SPLIT_KEY] = {"train": ["walk"], "test": ["squat"]}
    with pytest.raises(ValueError, match="wave"):
        split_dataset(data)
