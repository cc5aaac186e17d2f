"""DAgger (Ross, Gordon & Bagnell 2011) for the network controller.

A network trained on rows recorded under perfect tracking never sees the errors it makes
itself. Each round rolls out the current bundle on the training clips (its network drives
the follower; on a fraction β of the steps, chosen at random, the analytic command is applied
instead), labels every visited state with the analytic controller's velocities (labels are
a function of the state, so they are exact), appends those runs to the dataset and trains
again. β halves from round to round by default.

Only clips of the training split are rolled out, and their runs are named ``clip#<k>`` so
they join their clip's group: the split of clips into train / test / performance is the same
in every round, and held-out clips stay held out.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from ..data.recorder import RecordOptions, record
from ..data.splits import group_key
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
    out = Path(out_dir)
    data = load_dataset(dataset_path)
    run = train(config, dataset_path, out / "round0" / "run")
    done = [DaggerRound(0, 1.0, 0, len(data), run)]
    log(f"round 0: trained on {len(data)} rows -> {run.bundle}")
    for i in range(1, rounds + 1):
        train_clips = _training_clips(run, clips)
        beta = expert_fraction * decay ** (i - 1)
        options = RecordOptions(spec=data.spec, dt=data.dt, seed=i, driver=str(run.bundle), expert_fraction=beta)
        renamed = [c.renamed(f"{c.name}#{ROUND_NAME_OFFSET + i}") for c in train_clips]
        added = record(renamed, options)
        data = concat_datasets(data, added)
        path = save_dataset(data, out / f"round{i}" / "data.parquet")
        run = train(config, path, out / f"round{i}" / "run")
        done.append(DaggerRound(i, beta, len(added), len(data), run))
        log(f"round {i}: rolled out {len(train_clips)} clips (β {beta:g}), +{len(added)} rows = {len(data)} -> {run.bundle}")
    return done


def _training_clips(run: RunOutput, clips: list[MotionClip]) -> list[MotionClip]:
    import json

    train_groups = set(json.loads((run.folder / "summary.json").read_text())["splits"]["clips"]["train"])
    chosen = [c for c in clips if group_key(c.name) in train_groups]
    if not chosen:
        raise ValueError(f"none of the clips {[c.name for c in clips]} is in the run's training split {sorted(train_groups)}")
    return chosen
