"""The jointed policy's cost per avatar per control step, on one core.

The shipped pretrained jointed policy (``src/actnet/data/pretrained-jointed/``: the default
architecture, MLP 256-256, tanh) in ONNX Runtime (one thread):
the network alone for one avatar and per avatar in a batch of 32, and the whole controller
step of ``simulate --body jointed --controller network:BUNDLE`` (observation, network, servo
targets) next to the physics of that control step (4 ``mj_step`` of 5 ms on the same body).

Goal (issue: learned control of the jointed avatar): the policy costs at most 1 ms per avatar
per step in ONNX Runtime on one core.

    .venv/bin/python bench/policy_speed.py [--repeats 2000]
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np
from rich.console import Console
from rich.table import Table

from sim_speed import pin_to_one_core


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2000)
    args = parser.parse_args()
    if args.repeats < 8:
        parser.error("--repeats must be at least 8")
    core = pin_to_one_core()
    from actnet.control.jointed_network import JointedPolicyController
    from actnet.motion.library import load_clip
    from actnet.nn.bundle import PRETRAINED_JOINTED_BUNDLE
    from actnet.nn.policy_bundle import PolicyRunner
    from actnet.sim.joint_space import joint_reference
    from actnet.sim.jointed_body import build_jointed
    from actnet.sim.jointed_loop import JointObservation

    clip = load_clip("walk")
    controller = JointedPolicyController(PRETRAINED_JOINTED_BUNDLE)
    body = build_jointed(clip.rig, servo=controller.gains)
    reference = joint_reference(clip, body)
    runner = PolicyRunner(PRETRAINED_JOINTED_BUNDLE)
    width = runner.bundle.num_observations
    rows = {
        "network, 1 avatar": _per_call(lambda x: runner.predict(x), np.zeros((1, width), np.float32), args.repeats),
        "network, batch of 32 (per avatar)": _per_call(lambda x: runner.predict(x), np.zeros((32, width), np.float32), args.repeats // 8) / 32,
        "controller step (observe + network + servo targets)": _controller_step(controller, body, reference, JointObservation(), args.repeats),
    }
    physics = _physics_step(body, reference, args.repeats)
    table = Table(title=f"policy_speed: the pretrained jointed policy (MLP 256-256) in ONNX Runtime, one thread, {core}")
    for col in ("case", "µs per avatar per control step", "ratio to the step's physics", "goal", "met"):
        table.add_column(col, justify="right" if col != "case" else "left")
    for name, seconds in rows.items():
        table.add_row(name, f"{seconds * 1e6:,.1f}", f"{seconds / physics:.2f}", "<= 1000 µs", "yes" if seconds <= 1e-3 else "NO")
    table.add_row("physics of one control step (4 mj_step)", f"{physics * 1e6:,.1f}", "1.00", "", "")
    Console(width=160).print(table)


def _per_call(call, x: np.ndarray, repeats: int) -> float:
    """Median seconds of ``call(x)`` over ``repeats`` calls (after a warm-up)."""
    for _ in range(20):
        call(x)
    times = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        call(x)
        times[i] = time.perf_counter() - t0
    return float(np.median(times))


def _controller_step(controller, body, reference, obs, repeats: int) -> float:
    """Median seconds of the controller's act at a control step's first physics step."""
    mujoco.mj_resetData(body.model, body.data)
    body.data.qpos[: body.nq] = reference.qpos[0]
    mujoco.mj_forward(body.model, body.data)
    controller.reset(body, reference)
    obs.reference, obs.qpos, obs.qvel, obs.live = reference, body.data.qpos, body.data.qvel, body.data
    times = np.empty(repeats)
    torque, assist = np.zeros(body.nv - 6), np.zeros(6)
    steps = (reference.num_frames - 1) // controller.substeps
    for i in range(repeats):
        obs.step = obs.observed_step = (i % steps) * controller.substeps
        t0 = time.perf_counter()
        controller.act(obs, torque, assist)
        times[i] = time.perf_counter() - t0
    return float(np.median(times))


def _physics_step(body, reference, repeats: int) -> float:
    """Median seconds of one control step's physics (its substeps of ``mj_step``) from
    reference states, the servos on the reference."""
    from actnet.sim.servo import servo_targets

    m, d = body.model, body.data
    substeps = round(body.control_dt / m.opt.timestep)
    steps = (reference.num_frames - 1) // substeps
    times = np.empty(repeats // 4)
    for i in range(len(times)):
        k = (i % steps) * substeps
        d.qpos[: body.nq], d.qvel[: body.nv] = reference.qpos[k], reference.qvel[k]
        servo_targets(body, reference.qpos[k + substeps], reference.qvel[k + substeps], d.ctrl)
        t0 = time.perf_counter()
        for _ in range(substeps):
            mujoco.mj_step(m, d)
        times[i] = time.perf_counter() - t0
    return float(np.median(times))


if __name__ == "__main__":
    main()
