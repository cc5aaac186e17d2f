"""The expert (predictive sampling on the servos, no assist) with its plan averaged over its
``--elite`` cheapest candidates, its nominal ``--nominal`` (plan, anchored, hold or zero) and
``--iterations`` rounds of sampling per control step (``--average K``: the mean of K
independent plans from each state, with the zero nominal): per clip whether it stays up, its error, and how much its
action changes from one control step to the next (RMS, action units: how noisy a teacher it
is). One JSON line per clip, printed and written to ``--out``.

``--servo-stiffness-rad RAD`` builds the body with softer (or stiffer) servos (``ServoGains.stiffness_rad``:
the error at which a joint reaches its torque limit; the expert plans with the same), and
``--target-noise RAD`` adds Gaussian noise of that size to the targets it applies, drawn per
control step and servo (seed ``--seed``), as a policy's imitation error would (DART's noise):
how robust a teacher it is. ``--controller servo`` runs the servos on the reference instead.

    .venv/bin/python tools/jointed_mpc_elite.py --elite 4 --out e4.jsonl [--samples 32]
        [--nominal hold | --nominal zero [--average 4]] [--iterations 4] [--horizon-steps 50] [--sigma-rad 0.06] [--threads 1] [--clips idle walk ...]
        [--servo-stiffness-rad 0.2] [--target-noise 0.005] [--controller servo]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from actnet.control.jointed_network import ServoReferenceController
from actnet.control.mpc import NOMINALS, MPCConfig, SamplingMPC
from actnet.motion.library import builtin_names, load_clip
from actnet.sim.joint_space import joint_reference
from actnet.sim.jointed_body import build_jointed
from actnet.sim.jointed_loop import Assist, run_jointed
from actnet.sim.jointed_metrics import summarize_jointed
from actnet.sim.servo import ServoGains


class Recording:
    """Mixin: keeps every action decided (``actions``: one ``(nu,)`` row per control step,
    before the noise), then adds ``noise_rad`` of Gaussian noise to what is applied."""

    noise_rad = 0.0
    noise_seed = 0

    def reset(self, body, reference) -> None:
        super().reset(body, reference)
        self.actions: list[np.ndarray] = []
        self.noise = np.random.default_rng(self.noise_seed)

    def decide(self, obs) -> None:
        if self.actions:
            self.action[:] = self.actions[-1]  # the last decision without its noise (the servos' is zero; the anchored nominal starts there)
        super().decide(obs)
        self.actions.append(self.action.copy())
        if self.noise_rad > 0:
            self.action += self.noise.normal(0.0, self.noise_rad, self.action.shape) / self.scale_rad


class RecordingMPC(Recording, SamplingMPC):
    """The expert, keeping every action it takes; with ``average`` K > 1 (and the zero
    nominal, which carries nothing from one plan to the next) its plan is the mean of K
    independent plans from the state it sees: a step towards the expert's mean answer to
    that state, which is what a regression on its labels learns (``costs`` then holds K
    entries per control step)."""

    average = 1

    def plan(self, obs, frames):
        # super() with its arguments: a comprehension is its own scope, where the bare form fails
        return np.mean([super(RecordingMPC, self).plan(obs, frames) for _ in range(self.average)], axis=0)


class RecordingServos(Recording, ServoReferenceController):
    """The servos on the reference (the zero action), with the same noise."""

    action_kind = "servo"  # the noise is an offset to the targets, as for the expert


def run_clip(name: str, config: MPCConfig, gains: ServoGains = ServoGains(), noise_rad: float = 0.0, seed: int = 0, controller: str = "mpc", average: int = 1) -> dict:
    clip = load_clip(name)
    body = build_jointed(clip.rig, servo=gains)
    expert = RecordingMPC(config, gains) if controller == "mpc" else RecordingServos(gains)
    expert.noise_rad, expert.noise_seed, expert.average = noise_rad, seed, average
    start = time.perf_counter()
    traj = run_jointed(body, joint_reference(clip, body), expert, assist=Assist(0.0))
    wall = time.perf_counter() - start
    summary = summarize_jointed(traj)
    actions = np.array(expert.actions)
    return {
        "clip": name, "controller": controller, "elite": config.elite if controller == "mpc" else None, "samples": config.samples if controller == "mpc" else None, "horizon_steps": config.horizon_steps if controller == "mpc" else None, "sigma_rad": config.sigma_rad if controller == "mpc" else None, "mpc_seed": config.seed if controller == "mpc" else None, "nominal": config.nominal if controller == "mpc" else None, "iterations": config.iterations if controller == "mpc" else None, "average": average if controller == "mpc" else None, "stiffness_rad": gains.stiffness_rad, "target_noise_rad": noise_rad, "fell": summary["fell"], "first_fall_s": summary["first_fall_s"],
        "mpjpe_mm": 1e3 * summary["mpjpe_m"], "step_change_rms": float(np.sqrt(np.mean(np.diff(actions, axis=0) ** 2))),
        "action_rms": float(np.sqrt(np.mean(actions**2))), "real_time_factor": traj.num_steps * traj.dt / wall,
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--elite", type=int, default=1)
    parser.add_argument("--samples", type=int, default=MPCConfig().samples)
    parser.add_argument("--nominal", choices=NOMINALS, default=MPCConfig().nominal)
    parser.add_argument("--iterations", type=int, default=MPCConfig().iterations, help="rounds of sampling per control step")
    parser.add_argument("--average", type=int, default=1, help="the plan is the mean of this many independent plans from the state (needs --nominal zero)")
    parser.add_argument("--horizon-steps", type=int, default=MPCConfig().horizon_steps, help="control steps each candidate is rolled out")
    parser.add_argument("--sigma-rad", type=float, default=MPCConfig().sigma_rad, help="a knot's perturbation, rad")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--clips", nargs="*", default=None, help="built-in clips (default: all)")
    parser.add_argument("--servo-stiffness-rad", type=float, default=ServoGains().stiffness_rad, help="servo stiffness, rad of error at the torque limit")
    parser.add_argument("--target-noise", type=float, default=0.0, help="Gaussian noise on the applied targets, rad")
    parser.add_argument("--seed", type=int, default=0, help="the target noise's seed")
    parser.add_argument("--mpc-seed", type=int, default=MPCConfig().seed, help="the planner's perturbations' seed")
    parser.add_argument("--controller", choices=("mpc", "servo"), default="mpc")
    parser.add_argument("--out", type=Path, required=True, help="JSON lines, one per clip")
    args = parser.parse_args()
    if not args.target_noise >= 0:
        parser.error(f"--target-noise must be >= 0, got {args.target_noise}")
    if not args.servo_stiffness_rad > 0:
        parser.error(f"--servo-stiffness-rad must be > 0, got {args.servo_stiffness_rad}")
    if args.average < 1 or (args.average > 1 and args.nominal != "zero"):
        parser.error(f"--average must be >= 1, and above 1 needs --nominal zero (each plan from the zero plan, independent of the others), got {args.average} with --nominal {args.nominal}")
    config = MPCConfig(elite=args.elite, samples=args.samples, nominal=args.nominal, iterations=args.iterations, threads=args.threads, horizon_steps=args.horizon_steps, sigma_rad=args.sigma_rad, seed=args.mpc_seed)
    gains = ServoGains(stiffness_rad=args.servo_stiffness_rad)
    with args.out.open("w") as out:
        for name in args.clips or builtin_names():
            row = run_clip(name, config, gains, args.target_noise, args.seed, args.controller, args.average)
            out.write(json.dumps(row) + "\n")
            out.flush()
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
