"""Simulation throughput: `simulate` (analytic controller, metrics on) next to a bare
`mj_step` loop on the same MuJoCo model, on one core.

Goals (issue: avatar physics core): >= 1000x real time at 50 Hz (50 000 steps/s) and
>= 40 % of the bare stepping rate.

The jointed body (issue: jointed avatar): its inverse-dynamics and stable-PD loops (4 physics
steps of 5 ms per 50 Hz control step) next to bare ``mj_step`` of the same model at the same
physics step on the states that run visited (from each control step's recorded state, with
its recorded torques and assist: the contacts and the constraint solver's work are that
run's). Goals: >= 0.4x bare and >= 100x real time. Contact-aware inverse dynamics (no assist)
is measured beside them: a planner, its ratio to real time is reported, not a goal.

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
    from actnet.control.analytic import AnalyticController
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
    Console(width=160).print(jointed_table(names, args.repeats))


def jointed_table(names: list[str], repeats: int) -> Table:
    """The jointed body's reference loops next to bare stepping (see the module docstring)."""
    from actnet.control.contact import ContactInverseDynamicsController
    from actnet.control.jointed import InverseDynamicsController, StablePDController
    from actnet.motion import concatenate
    from actnet.motion.library import load_clip
    from actnet.sim.joint_space import joint_reference
    from actnet.sim.jointed_body import build_jointed
    from actnet.sim.jointed_loop import Assist, run_jointed

    clip = concatenate([load_clip(n) for n in names], blend_seconds=0.2).first_seconds(30.0)
    body = build_jointed(clip.rig)
    ref = joint_reference(clip, body)
    substeps = round(0.02 / body.model.opt.timestep)
    cases = {"inverse-dynamics, unlimited assist": (InverseDynamicsController, Assist(None)), "pd, unlimited assist": (lambda: StablePDController(root=True), Assist(None)),
             CONTACT_CASE: (ContactInverseDynamicsController, Assist(0.0))}  # fmt: skip
    run_jointed(body, joint_reference(clip.first_seconds(1.0), body), InverseDynamicsController(), assist=Assist(None))  # warm up
    table = Table(title=f"sim_speed, jointed body: {ref.num_frames - 1} physics steps of {body.model.opt.timestep * 1e3:.0f} ms ({ref.num_frames * ref.dt:.0f} s of motion), median of {repeats}")
    for col in ("case", "physics steps/s", "x real time (50 Hz control)", "ratio to bare", "goal", "met"):
        table.add_column(col, justify="right" if col != "case" else "left")
    for name, (make, assist) in cases.items():
        loop, bare = [], []
        for _ in range(repeats):
            traj = run_jointed(body, ref, make(), assist=assist)
            loop.append(traj.steps_per_second * substeps)  # physics steps/s
            bare.append(_bare_jointed(body, traj, substeps))
        r, b = float(np.median(loop)), float(np.median(bare))
        table.add_row("  bare mj_step on its states and torques", f"{b:,.0f}", f"{b / substeps / 50:,.0f}", "1.00", "", "")
        if name == CONTACT_CASE:  # a planner: its ratio to real time is measured, not a goal
            table.add_row(f"{name} (until it falls: {traj.num_steps * traj.dt:.1f} s)", f"{r:,.0f}", f"{r / substeps / 50:,.1f}", f"{r / b:.2f}", "", "")
            continue
        table.add_row(name, f"{r:,.0f}", f"{r / substeps / 50:,.0f}", f"{r / b:.2f}", ">= 100x, >= 0.40", _met(r / substeps / 50 >= 100 and r / b >= 0.4))
    return table


CONTACT_CASE = "contact-inverse-dynamics, no assist"


def _bare_jointed(body, traj, substeps: int) -> float:
    """Physics steps/s of ``mj_step`` alone on the states a run visited: from each control
    step's recorded state, ``substeps`` steps with the step's recorded torques and assist (so
    the contacts and constraint work are those of that run)."""
    m, d = body.model, body.data
    mujoco.mj_resetData(m, d)
    forces = np.concatenate([traj.assist_wrench, traj.torque], axis=1)
    t0 = time.perf_counter()
    for t in range(traj.num_steps):
        d.qpos[: body.nq] = traj.qpos[t]
        d.qvel[: body.nv] = traj.qvel[t]
        d.qfrc_applied[: body.nv] = forces[t]
        for _ in range(substeps):
            mujoco.mj_step(m, d)
    return traj.num_steps * substeps / (time.perf_counter() - t0)


def _met(ok: bool) -> str:
    return "yes" if ok else "NO"


if __name__ == "__main__":
    main()
