"""DAgger (Ross, Gordon & Bagnell 2011) for the network controller.

A network trained on rows recorded under perfect tracking never sees the errors it makes
itself. Each round rolls out the current bundle on the training clips (its network drives
the follower; on a fraction β of the steps, chosen at random, the analytic command is applied
instead), labels every visited state with the analytic controller's velocities (labels are
a function of the state, so they are exact), appends those runs to the dataset and trains
again. β halves from round to round by default.

Only clips of the training split are rolled out, and their runs are named ``clip#<k>`` so
they join their clip's group; the merged dataset pins round 0's clip split (dataset meta
``clip_split``), so the split is the same in every round however many rows are added, and
held-out clips stay held out. Rollouts use the base recording's settings (features, dt,
mirroring, perturbations, dome).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

from ..data.recorder import RecordOptions, record
from ..data.splits import PINNED_SPLIT_KEY, group_key
from ..data.store import concat_datasets, load_dataset, save_dataset
from ..motion.clip import MotionClip
from .config import TrainConfig
from .experiment import RunOutput, train

ROUND_NAME_OFFSET = 100  # rolled-out runs are named clip#101, clip#102, ...


@dataclass
class DaggerRound:
    index: int
    expert_fraction: float
    rows_added: int
    rows_total: int
    run: RunOutput


def dagger(
    config: TrainConfig,
    dataset_path: str | Path,
    clips: list[MotionClip],
    out_dir: str | Path,
    rounds: int = 3,
    expert_fraction: float = 0.5,
    decay: float = 0.5,
    log: Callable[[str], None] = lambda _: None,
) -> list[DaggerRound]:
    """Train on ``dataset_path`` (round 0), then ``rounds`` DAgger rounds on ``clips`` (prepared,
    the clips the dataset was recorded from). Round ``i`` writes ``out_dir/round<i>/`` (its
    dataset ``data.parquet`` and run folder ``run/``)."""
    if rounds < 0:
        raise ValueError(f"rounds must be >= 0, got {rounds}")
    if config.data["split"] != "clip":
        raise ValueError("actnet dagger needs a split by clip ([data] split = \"clip\"): rolled-out rows must stay with their clip")
    out = Path(out_dir)
    data = load_dataset(dataset_path)
    run = train(config, dataset_path, out / "round0" / "run")
    split = json.loads((run.folder / "summary.json").read_text())["splits"]["clips"]
    data.meta[PINNED_SPLIT_KEY] = {k: list(v) for k, v in split.items()}
    done = [DaggerRound(0, 1.0, 0, len(data), run)]
    log(f"round 0: trained on {len(data)} rows -> {run.bundle}")
    train_clips = _training_clips(split["train"], clips)
    base = RecordOptions.from_dict(data.meta.get("recorder", {}), data.spec, data.dt)
    for i in range(1, rounds + 1):
        beta = expert_fraction * decay ** (i - 1)
        options = replace(base, seed=i, driver=str(run.bundle), expert_fraction=beta)
        renamed = [c.renamed(f"{group_key(c.name)}#{ROUND_NAME_OFFSET + i}") for c in train_clips]
        added = record(renamed, options)
        data = concat_datasets(data, added)
        path = save_dataset(data, out / f"round{i}" / "data.parquet")
        run = train(config, path, out / f"round{i}" / "run")
        done.append(DaggerRound(i, beta, len(added), len(data), run))
        log(f"round {i}: rolled out {len(train_clips)} clips (β {beta:g}), +{len(added)} rows = {len(data)} -> {run.bundle}")
    return done


def _training_clips(train_groups: list[str], clips: list[MotionClip]) -> list[MotionClip]:
    """The clips of the training split, each once."""
    chosen, seen = [], set()
    for c in clips:
        key = group_key(c.name)
        if key in train_groups and key not in seen:
            chosen.append(c)
            seen.add(key)
    if not chosen:
        raise ValueError(f"none of the clips {[c.name for c in clips]} is in the run's training split {sorted(train_groups)}")
    return chosen
