"""Recording throughput: rows/s of `record` next to `simulate` on the same clips, on one core,
and with `--workers`.

Goals (issue: dataset recording): >= 500x real time on one core (25 000 rows/s at 50 Hz) and
>= 80 % of `simulate`'s rate.

    .venv/bin/python bench/record_speed.py [--repeats 3] [--workers 2] [CLIP ...]

CLIPs default to the developer mocap set beside the checkout (../shared/mocap), or the
built-in clips when it is absent; all are played plain and mirrored.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

SHARED = Path(__file__).resolve().parents[2] / "shared" / "mocap"


def simulate_rate(clips, options) -> float:
    """Rows (steps) per second of simulate's per-run work: scene, loop, metrics."""
    from actnet.control.analytic import AnalyticController
    from actnet.sim.loop import run
    from actnet.sim.metrics import compute_metrics, summarize

    steps, t0 = 0, time.perf_counter()
    for clip in clips:
        for c in (clip, clip.mirror()):
            traj = run(c, AnalyticController(), options=options)
            summarize(traj, compute_metrics(traj, c.rig))
            steps += traj.num_steps
    return steps / (time.perf_counter() - t0)


def record_rate(clips, options, workers: int = 1) -> tuple[float, int, float]:
    """(rows/s of recording in memory, rows, seconds to write the Parquet file)."""
    from actnet.data.recorder import record
    from actnet.data.store import save_dataset

    t0 = time.perf_counter()
    ds = record(clips, options, workers=workers)
    rate = len(ds) / (time.perf_counter() - t0)
    with tempfile.TemporaryDirectory() as tmp:
        t1 = time.perf_counter()
        save_dataset(ds, Path(tmp) / "d.parquet")
        write = time.perf_counter() - t1
    return rate, len(ds), write


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("clips", nargs="*")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    args = parser.parse_args()

    from actnet.data.recorder import RecordOptions
    from actnet.motion.library import builtin_names, load_clips, prepare
    from actnet.sim import kernels
    from actnet.sim.scene import SceneOptions

    specs = args.clips or ([str(SHARED)] if SHARED.is_dir() else builtin_names())
    clips = [prepare(c) for c in load_clips(specs)]
    kernels.warm_up()
    options = RecordOptions()
    scene = SceneOptions()
    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    if affinity:
        os.sched_setaffinity(0, {min(affinity)})
    record_rate(clips[:1], options)  # warm caches
    sims, recs = [], []
    for _ in range(args.repeats):
        sims.append(simulate_rate(clips, scene))
        rate, rows, write = record_rate(clips, options)
        recs.append(rate)
    if affinity:
        os.sched_setaffinity(0, affinity)
    par, _, _ = record_rate(clips, options, workers=args.workers)
    sim, rec = float(np.median(sims)), float(np.median(recs))
    rt = 1.0 / options.dt

    table = Table(title=f"record_speed: {len(clips)} clips plain + mirrored, {rows} rows ({rows * options.dt:.0f} s of motion), median of {args.repeats}")
    for col in ("case", "rows/s", "x real time (50 Hz)", "ratio to simulate", "goal", "met"):
        table.add_column(col, justify="left" if col == "case" else "right")
    table.add_row("simulate (scene + loop + metrics), 1 core", f"{sim:,.0f}", f"{sim / rt:,.0f}", "1.00", "", "")
    table.add_row("record (scene + loop + features + labels), 1 core", f"{rec:,.0f}", f"{rec / rt:,.0f}", f"{rec / sim:.2f}",
                  ">= 500x, >= 0.80", "yes" if rec / rt >= 500 and rec / sim >= 0.8 else "NO")
    table.add_row(f"record, --workers {args.workers}", f"{par:,.0f}", f"{par / rt:,.0f}", f"{par / sim:.2f}", "", "")
    table.add_row("write Parquet (zstd)", f"{rows / write:,.0f}", "", "", "", "")
    Console(width=160).print(table)


if __name__ == "__main__":
    main()
