"""The collider dome against the jointed body: how often a run falls or diverges.

For every clip and seed, the jointed body tracks the clip with a reference controller while
the dome throws its boxes (``DomeOptions(seed=s)``, one box per second at a random bone);
prints per clip the runs that fell or diverged and when, and a total line.

    .venv/bin/python tools/jointed_dome.py [--controller inverse-dynamics|pd|contact-inverse-dynamics] [--assist unlimited|off|K]
        [--seeds 20] [--clips walk run dance kick squat]
"""

from __future__ import annotations

import argparse

import numpy as np

from actnet.control.jointed import REFERENCE_CONTROLLERS, reference_controller
from actnet.motion.library import load_clip
from actnet.sim import kernels
from actnet.sim.dome import ColliderDome, DomeOptions
from actnet.sim.joint_space import joint_reference
from actnet.sim.jointed_body import build_jointed
from actnet.sim.jointed_loop import Assist, run_jointed
from actnet.sim.jointed_metrics import summarize_jointed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", choices=REFERENCE_CONTROLLERS, default="inverse-dynamics")
    ap.add_argument("--assist", default="unlimited", help="off, unlimited or K (multiples of body weight)")
    ap.add_argument("--seeds", type=int, default=20, help="dome seeds 0..N-1 per clip")
    ap.add_argument("--clips", nargs="+", default=["walk", "run", "dance", "kick", "squat"])
    args = ap.parse_args()
    assist = Assist.parse(args.assist)
    kernels.warm_up()
    runs = fell = diverged = 0
    errors = []
    for name in args.clips:
        clip = load_clip(name)
        events = []
        for seed in range(args.seeds):
            dome = DomeOptions(seed=seed)
            body = build_jointed(clip.rig, extra_worldbody=dome.xml())
            traj = run_jointed(body, joint_reference(clip, body), reference_controller(args.controller, assist), assist=assist, hooks=[ColliderDome(dome)])
            summary = summarize_jointed(traj)
            runs += 1
            if traj.diverged_step is not None:
                diverged += 1
                events.append(f"seed {seed} diverged at {traj.diverged_step * traj.dt:.2f} s")
            else:
                errors.append(summary["mpjpe_m"])  # until the fall, if it fell
                if summary["fell"]:
                    fell += 1
                    events.append(f"seed {seed} fell at {summary['first_fall_s']:.2f} s")
        print(f"{name}: {len(events)} of {args.seeds} runs fell or diverged" + (f" ({'; '.join(events)})" if events else ""), flush=True)
    print(f"{args.controller}, assist {assist.label}: {runs} runs, {fell} fell, {diverged} diverged; mpjpe median {np.median(errors) * 1e3:.2f} mm (runs that did not diverge)")


if __name__ == "__main__":
    main()
