"""A long continuous run of the jointed body: built-in clips played one after another (0.5 s
blends) for a given time, with a reference controller and no assist; prints whether and
when it fell, the mean error and the wall time.

    .venv/bin/python tools/jointed_sequence.py [--controller contact-inverse-dynamics]
        [--seconds 600] [--clips idle reach_left squat wave punch look_around reach_right]
"""

from __future__ import annotations

import argparse
import time

from actnet.control.jointed import REFERENCE_CONTROLLERS, reference_controller
from actnet.motion import concatenate
from actnet.motion.library import load_clip
from actnet.sim.joint_space import joint_reference
from actnet.sim.jointed_body import build_jointed
from actnet.sim.jointed_loop import Assist, run_jointed
from actnet.sim.jointed_metrics import summarize_jointed

STANDING = ["idle", "reach_left", "squat", "wave", "punch", "look_around", "reach_right"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", choices=REFERENCE_CONTROLLERS, default="contact-inverse-dynamics")
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--clips", nargs="+", default=STANDING)
    args = ap.parse_args()
    clips = [load_clip(name) for name in args.clips]
    cycle = sum(c.num_frames / c.fps for c in clips)
    sequence = concatenate(clips * (int(args.seconds // cycle) + 1), blend_seconds=0.5).first_seconds(args.seconds)
    body = build_jointed(sequence.rig)
    reference = joint_reference(sequence, body)
    assist = Assist(0.0)
    t0 = time.perf_counter()
    s = summarize_jointed(run_jointed(body, reference, reference_controller(args.controller, assist), assist=assist))
    wall = time.perf_counter() - t0
    status = f"fell at {s['first_fall_s']:.1f} s" if s["fell"] else "no fall"
    print(f"{args.controller}, assist off, {args.seconds:.0f} s of {' '.join(args.clips)}: {status}; mpjpe {s['mpjpe_m'] * 1e3:.1f} mm; {wall:.0f} s wall ({s['seconds'] / wall:.1f} x real time)")


if __name__ == "__main__":
    main()
