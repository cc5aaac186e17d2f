"""What does the expert's action at a state depend on? A policy learns it from what it
observes; the expert (predictive sampling, ``nominal="plan"``) also carries its last plan.

The expert drives each clip with no assist; every ``--every`` control steps (at step 5 of
each block) it plans ``--repeats`` more times from the same state, each with fresh samples:
once from its own nominal (warm: the last plan moved on one step) and once from the zero plan
(cold), then acts as it would have. Per clip, in action units squared (1 = 0.5 rad):

- ``label_ms``: the mean square of the action it takes;
- ``warm_within_var``: the variance of the warm answers at one state (sampling noise);
- ``cold_within_var``: the same, cold;
- ``warm_cold_mean_gap``: the mean squared gap between the warm and cold answers' means (how
  much the hidden plan moves the answer);
- ``action_minus_nominal_ms``: the mean square of the action minus its nominal's first step
  (what is left when the plan is known).

    .venv/bin/python tools/jointed_expert_labels.py walk dance squat kick [--repeats 6] [--every 10]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from actnet.control.mpc import MPCConfig, SamplingMPC
from actnet.motion.library import load_clip
from actnet.sim.joint_space import joint_reference
from actnet.sim.jointed_body import build_jointed
from actnet.sim.jointed_loop import Assist, run_jointed
from actnet.sim.servo import ServoGains


class ProbedMPC(SamplingMPC):
    """The expert, planning ``repeats`` more times warm and cold at every ``every``-th step
    (its own run unchanged: the nominal, the samples' generator and the costs restored)."""

    def __init__(self, config: MPCConfig, repeats: int, every: int) -> None:
        super().__init__(config)
        self.repeats, self.every = repeats, every

    def reset(self, body, reference) -> None:
        super().reset(body, reference)
        self.probes: list[dict] = []

    def decide(self, obs) -> None:
        if (obs.step // self.substeps) % self.every != min(5, self.every - 1):
            super().decide(obs)
            return
        frames = np.minimum(obs.step + (np.arange(self.config.horizon_steps) + 1) * self.substeps, self.last)
        nominal, rng, costs = self.nominal.copy(), self.rng, list(self.costs)
        warm, cold = [], []
        for r in range(self.repeats):
            self.nominal, self.rng = nominal.copy(), np.random.default_rng(1000 + r)
            warm.append(self.plan(obs, frames)[0] / self.scale_rad)
            self.nominal, self.rng = np.zeros_like(nominal), np.random.default_rng(2000 + r)
            cold.append(self.plan(obs, frames)[0] / self.scale_rad)
        self.nominal, self.rng, self.costs = nominal, rng, costs
        super().decide(obs)
        self.probes.append({"action": self.action.copy(), "warm": np.array(warm), "cold": np.array(cold), "nominal": nominal[0] / self.scale_rad})


def probe_clip(name: str, repeats: int, every: int, threads: int) -> dict:
    clip = load_clip(name)
    body = build_jointed(clip.rig, servo=ServoGains())
    expert = ProbedMPC(MPCConfig(threads=threads), repeats, every)
    run_jointed(body, joint_reference(clip, body), expert, assist=Assist(0.0))
    a, nominal = np.array([p["action"] for p in expert.probes]), np.array([p["nominal"] for p in expert.probes])
    warm, cold = np.array([p["warm"] for p in expert.probes]), np.array([p["cold"] for p in expert.probes])
    return {
        "clip": name, "states": len(a), "label_ms": float(np.mean(a**2)),
        "warm_within_var": float(warm.var(axis=1).mean()), "cold_within_var": float(cold.var(axis=1).mean()),
        "warm_cold_mean_gap": float(np.mean((warm.mean(axis=1) - cold.mean(axis=1)) ** 2)),
        "action_minus_nominal_ms": float(np.mean((a - nominal) ** 2)),
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("clips", nargs="+", help="built-in clips or motion files")
    parser.add_argument("--repeats", type=int, default=6)
    parser.add_argument("--every", type=int, default=10, help="probe every this many control steps")
    parser.add_argument("--threads", type=int, default=2, help="MuJoCo rollout threads")
    args = parser.parse_args()
    for name in args.clips:
        print(json.dumps(probe_clip(name, args.repeats, args.every, args.threads)), flush=True)


if __name__ == "__main__":
    main()
