"""How the jointed references' feet meet the floor, per clip: the hover of the lower foot
(the median over frames of its box's lowest corner height, after grounding), the ankle's
height where the foot is still (its ankle slower than 0.1 m/s, as the grounding has it), the foot box's depth below
the ankle, the foot's pitch at the clip's lowest corner, and what the grounding
(:mod:`actnet.sim.grounding`) did: what set the floor, the frames whose feet it turned
towards level by more than a degree (the foot turned on most) and the largest turn, and the largest lift.

    .venv/bin/python tools/jointed_feet.py CLIP... (built-in names or motion files)
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from actnet import transforms as tf
from actnet.motion.library import load_clip
from actnet.rig import BONE_INDEX
from actnet.sim.grounding import STILL_M_S
from actnet.sim.joint_space import joint_reference, lowest_foot_points
from actnet.sim.jointed_body import FOOT_BONES, build_jointed, foot_box



def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("clips", nargs="+")
    args = ap.parse_args()
    print("| clip | lower foot's hover, median cm | still ankle height cm | box depth cm | pitch at the lowest corner, deg | floor from | feet turned over 1°: frames %, largest deg | largest lift cm |")
    print("|---|---|---|---|---|---|---|---|")
    for spec in args.clips:
        clip = load_clip(spec)
        body = build_jointed(clip.rig)
        ref = joint_reference(clip, body)
        lowest = np.stack([lowest_foot_points(body, ref.positions, ref.rotations, (f,)) for f in FOOT_BONES], axis=1)  # (K, 2)
        bones = [BONE_INDEX[f] for f in FOOT_BONES]
        ankle = ref.positions[:, bones]  # (K, 2, 3)
        speed = np.linalg.norm(np.gradient(ankle, ref.dt, axis=0), axis=-1)  # as the grounding's
        still = ankle[..., 2][speed < STILL_M_S]
        depth = -2 * foot_box(clip.rig, bones[0])[0][2]
        k, f = np.unravel_index(np.argmin(lowest), lowest.shape)
        forward = tf.quat_rotate(ref.rotations[k, bones[f]], np.array([1.0, 0.0, 0.0]))
        pitch = np.degrees(np.arcsin(np.clip(-forward[2], -1.0, 1.0)))
        still_cm = f"{np.median(still) * 100:.1f}" if len(still) else "never still"
        name = Path(spec).name if Path(spec).suffix else spec
        levelled = ref.report["feet_levelled"].values()
        turned = f"{max(v['fraction'] for v in levelled) * 100:.0f}, {max(v['max_deg'] for v in levelled):.0f}"
        print(f"| {name} | {np.median(lowest.min(axis=1)) * 100:.1f} | {still_cm} | {depth * 100:.1f} | {pitch:.0f} | {ref.report['floor_from']} | {turned} | {ref.report['lift_m']['max'] * 100:.1f} |", flush=True)


if __name__ == "__main__":
    main()
