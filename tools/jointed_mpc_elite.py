"""The expert (predictive sampling on the servos, no assist) with its plan averaged over its
``--elite`` cheapest candidates and its nominal ``--nominal`` (plan, anchored or hold): per clip whether it stays up, its error, and how much its
action changes from one control step to the next (RMS, action units: how noisy a teacher it
is). One JSON line per clip, printed and written to ``--out``.

    .venv/bin/python tools/jointed_mpc_elite.py --elite 4 --out e4.jsonl [--samples 32]
        [--nominal hold] [--threads 1] [--clips idle walk ...]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from actnet.control.mpc import NOMINALS, MPCConfig, SamplingMPC
from actnet.motion.library import builtin_names, load_clip
from actnet.sim.joint_space import joint_reference
from actnet.sim.jointed_body import build_jointed
from actnet.sim.jointed_loop import Assist, run_jointed
from actnet.sim.jointed_metrics import summarize_jointed
from actnet.sim.servo import ServoGains


class RecordingMPC(SamplingMPC):
    """The expert, keeping every action it takes (``actions``: one ``(nu,)`` row per step)."""

    def reset(self, body, reference) -> None:
        super().reset(body, reference)
        self.actions: list[np.ndarray] = []

    def decide(self, obs) -> None:
        super().decide(obs)
        self.actions.append(self.action.copy())


def run_clip(name: str, config: MPCConfig) -> dict:
    clip = load_clip(name)
    body = build_jointed(clip.rig, servo=ServoGains())
    expert = RecordingMPC(config)
    start = time.perf_counter()
    traj = run_jointed(body, joint_reference(clip, body), expert, assist=Assist(0.0))
    wall = time.perf_counter() - start
    summary = summarize_jointed(traj)
    actions = np.array(expert.actions)
    return {
        "clip": name, "elite": config.elite, "nominal": config.nominal, "fell": summary["fell"], "first_fall_s": summary["first_fall_s"],
        "mpjpe_mm": 1e3 * summary["mpjpe_m"], "step_change_rms": float(np.sqrt(np.mean(np.diff(actions, axis=0) ** 2))),
        "action_rms": float(np.sqrt(np.mean(actions**2))), "real_time_factor": traj.num_steps * traj.dt / wall,
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--elite", type=int, default=1)
    parser.add_argument("--samples", type=int, default=MPCConfig().samples)
    parser.add_argument("--nominal", choices=NOMINALS, default=MPCConfig().nominal)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--clips", nargs="*", default=None, help="built-in clips (default: all)")
    parser.add_argument("--out", type=Path, required=True, help="JSON lines, one per clip")
    args = parser.parse_args()
    config = MPCConfig(elite=args.elite, samples=args.samples, nominal=args.nominal, threads=args.threads)
    with args.out.open("w") as out:
        for name in args.clips or builtin_names():
            row = run_clip(name, config)
            out.write(json.dumps(row) + "\n")
            out.flush()
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
