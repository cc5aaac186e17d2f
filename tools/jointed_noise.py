"""Torque noise against the jointed body's reference controllers: how many clips stay up.

Every physics step each joint's torque gets white Gaussian noise of ``sigma`` times its limit
(seed 0), with the assist off; prints per noise level the clips that stayed up to the end and
when the others fell.

    .venv/bin/python tools/jointed_noise.py [--controller contact-inverse-dynamics]
        [--sigma 0.02 0.05] [--clips idle reach_left reach_right squat wave punch look_around]
"""

from __future__ import annotations

import argparse

import numpy as np

from actnet.control.jointed import REFERENCE_CONTROLLERS, reference_controller
from actnet.motion.library import load_clip
from actnet.sim.joint_space import joint_reference
from actnet.sim.jointed_body import build_jointed
from actnet.sim.jointed_loop import Assist, run_jointed
from actnet.sim.jointed_metrics import summarize_jointed

STANDING = ["idle", "reach_left", "reach_right", "squat", "wave", "punch", "look_around"]


class NoisyTorques:
    """``inner``'s torques plus white noise of ``sigma`` times each joint's limit."""

    def __init__(self, inner, sigma: float, seed: int = 0) -> None:
        self.inner, self.sigma, self.seed = inner, sigma, seed
        self.name = inner.name

    def reset(self, body, reference) -> None:
        self.inner.reset(body, reference)
        self.rng = np.random.default_rng(self.seed)
        self.limit = body.torque_limit

    def act(self, obs, torque: np.ndarray, assist: np.ndarray) -> None:
        self.inner.act(obs, torque, assist)
        torque += self.sigma * self.limit * self.rng.standard_normal(len(torque))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", choices=REFERENCE_CONTROLLERS, default="contact-inverse-dynamics")
    ap.add_argument("--sigma", type=float, nargs="+", default=[0.02, 0.05], help="noise, fractions of each joint's torque limit")
    ap.add_argument("--clips", nargs="+", default=STANDING)
    args = ap.parse_args()
    assist = Assist(0.0)
    runs = []
    for name in args.clips:
        clip = load_clip(name)
        body = build_jointed(clip.rig)
        reference = joint_reference(clip, body)
        runs.append((name, body, reference))
    for sigma in args.sigma:
        results = []
        for name, body, reference in runs:
            s = summarize_jointed(run_jointed(body, reference, NoisyTorques(reference_controller(args.controller, assist), sigma), assist=assist))
            results.append(f"{name} " + (f"fell at {s['first_fall_s']:.2f} s" if s["fell"] else "up"))
        up = sum(r.endswith(" up") for r in results)
        print(f"{args.controller}, noise {sigma:g} x limit: {up} of {len(results)} up; " + "; ".join(results), flush=True)


if __name__ == "__main__":
    main()
