"""Simulation throughput: `simulate` (analytic controller, metrics on) next to a bare
`mj_step` loop on the same MuJoCo model, on one core.

Goals (issue: avatar physics core): >= 1000x real time at 50 Hz (50 000 steps/s) and
>= 40 % of the bare stepping rate.

    .venv/bin/python bench/sim_speed.py [--repeats 5] [--clip NAME ...]
"""

from __future__ import annotations

import argparse
import os
import time

import mujoco
import numpy as np
from rich.console import Console
from rich.table import Table


def pin_to_one_core() -> str:
    try:
        core = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {core})
        return f"pinned to core {core}"
    except (AttributeError, OSError):  # pragma: no cover - non-Linux
        return "not pinned"


def bare_steps_per_second(scene, steps: int) -> float:
    m, d = scene.model, scene.data
    mujoco.mj_resetData(m, d)
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(m, d)
    return steps / (time.perf_counter() - t0)


def simulate_steps_per_second(clip, options) -> tuple[float, float]:
    """(loop-only rate, rate including scene build and metrics)."""
    from actnet.sim.controllers import AnalyticController
    from actnet.sim.loop import run
    from actnet.sim.metrics import compute_metrics, summarize
    from actnet.sim.scene import build_scene

    t0 = time.perf_counter()
    scene = build_scene(clip.rig, options)
    traj = run(clip, AnalyticController(), scene=scene)
    summary = summarize(traj, compute_metrics(traj, clip.rig))
    total = time.perf_counter() - t0
    assert not summary["broken"] and summary["pos_err_mean_m"] < 1e-4
    return traj.steps_per_second, traj.num_steps / total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--clip", nargs="*", default=None, help="built-in clips to sequence (default: all)")
    args = parser.parse_args()
    where = pin_to_one_core()

    from actnet.motion import concatenate
    from actnet.motion.library import builtin_names, load_clip, prepare
    from actnet.sim import kernels
    from actnet.sim.scene import SceneOptions, build_scene

    names = args.clip or builtin_names()
    options = SceneOptions()
    clip = concatenate([prepare(load_clip(n), options.dt) for n in names], blend_seconds=0.2)
    kernels.warm_up()
    simulate_steps_per_second(clip.first_seconds(2.0), options)  # warm caches

    bare, loop, full = [], [], []
    scene = build_scene(clip.rig, options)
    for _ in range(args.repeats):  # interleaved, so drift affects both sides alike
        bare.append(bare_steps_per_second(scene, clip.num_frames))
        lo, fu = simulate_steps_per_second(clip, options)
        loop.append(lo)
        full.append(fu)
    b, lo, fu = (float(np.median(x)) for x in (bare, loop, full))
    rt = 1.0 / options.dt

    table = Table(title=f"sim_speed: {clip.num_frames} steps ({clip.num_frames * options.dt:.0f} s of motion, {len(names)} clips), median of {args.repeats}, {where}")
    for col in ("case", "steps/s", "x real time (50 Hz)", "ratio to bare", "goal", "met"):
        table.add_column(col, justify="right" if col != "case" else "left")
    table.add_row("bare mj_step loop", f"{b:,.0f}", f"{b / rt:,.0f}", "1.00", "", "")
    table.add_row("simulate: control loop", f"{lo:,.0f}", f"{lo / rt:,.0f}", f"{lo / b:.2f}", ">= 1000x, >= 0.40", _met(lo / rt >= 1000 and lo / b >= 0.4))
    table.add_row("simulate: + scene build + metrics", f"{fu:,.0f}", f"{fu / rt:,.0f}", f"{fu / b:.2f}", ">= 1000x, >= 0.40", _met(fu / rt >= 1000 and fu / b >= 0.4))
    Console(width=160).print(table)


def _met(ok: bool) -> str:
    return "yes" if ok else "NO"


if __name__ == "__main__":
    main()
