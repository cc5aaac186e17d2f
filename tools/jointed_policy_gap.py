"""How far a distilled policy's action is from the expert's on the states the policy itself
reaches: on clips it was trained on and on clips it never saw. A policy that falls on both
with a small gap falls because small errors add up in its closed loop; one whose gap is much
larger on the unseen clips falls because it does not generalise.

Each clip (and its mirror image) is driven by the policy alone from its first frame, with no
assist, until it falls or ``--seconds`` pass; at every control step the expert (predictive
sampling with the settings of the expert the bundle was distilled from, which
``distill-jointed`` records in its ``training``, or the defaults where it records none; on the
bundle's servos; one rollout thread) plans from the state, as a DAgger round labels it. Per
episode, in action units (1 = the bundle's ``scale_rad``):

- ``gap_rms``: the RMS over steps and servos of the policy's action minus the expert's label;
- ``gap_rms_first_0.5s``: the same over the first 0.5 s (states near the reference's);
- ``label_rms``: the RMS of the labels (how large a correction the expert asks for), and
  ``policy_rms`` the RMS of the policy's actions: a policy whose actions had nothing to do
  with the labels would have ``gap_rms`` near ``sqrt(label_rms² + policy_rms²)``, one that
  said nothing (zero) ``label_rms``;
- ``fell_s``: when it fell (None: it did not within ``--seconds``).

Groups are named by ``--group NAME CLIP...`` (built-in names or motion files); one JSON line
per episode, then one per group (the means over its episodes).

    .venv/bin/python tools/jointed_policy_gap.py --policy pretrained-jointed --seconds 3 \\
        --group built-in idle walk squat dance \\
        --group held-out ../shared/mocap/002_04.bvh ../shared/mocap/walk.bvh --out gap.jsonl
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from actnet.control.mpc import MPCConfig
from actnet.nn.bundle import resolve_bundle
from actnet.nn.jointed_distill import EpisodeTask, bundle_files, label_episode
from actnet.nn.jointed_ppo import TaskConfig, augmented_clips
from actnet.nn.policy_bundle import PolicyRunner, load_policy_bundle

FIRST_S = 0.5


def episode_gap(task: EpisodeTask, runner: PolicyRunner, control_dt: float) -> dict:
    """One episode of ``task`` (the policy driving every step) and its gap (module docstring)."""
    rows = label_episode(task)
    action = runner.predict(rows.X)
    gap = action - rows.y
    first = max(1, round(FIRST_S / control_dt))
    return {
        "clip": rows.clip, "mirrored": rows.mirrored, "steps": len(rows.y), "fell_s": None if rows.fell_step is None else round(rows.fell_step * control_dt, 2),
        "gap_rms": float(np.sqrt(np.mean(gap**2))), "gap_rms_first_0.5s": float(np.sqrt(np.mean(gap[:first] ** 2))), "label_rms": float(np.sqrt(np.mean(rows.y**2))),
        "policy_rms": float(np.sqrt(np.mean(action**2))),
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="pretrained-jointed", help="a servo policy bundle (default: the shipped one)")
    parser.add_argument("--group", nargs="+", action="append", required=True, metavar=("NAME", "CLIP"), help="a group's name and its clips")
    parser.add_argument("--seconds", type=float, default=3.0, help="each episode's length at most, s")
    parser.add_argument("--no-mirror", action="store_true", help="the clips alone, not their mirror images too")
    parser.add_argument("--out", type=Path, required=True, help="JSON lines")
    args = parser.parse_args()
    if any(len(g) < 2 for g in args.group):
        parser.error("--group takes a name and at least one clip")
    if not args.seconds > 0:
        parser.error(f"--seconds must be > 0, got {args.seconds}")
    path = resolve_bundle(args.policy, body="jointed")
    bundle = load_policy_bundle(path)
    files, runner = bundle_files(path), PolicyRunner(bundle)
    if bundle.action_kind != "servo":
        parser.error(f"{path}: a servo-offset policy is needed, this one's actions are {bundle.action_kind!r}")
    recorded = bundle.meta.get("training", {}).get("distill", {}).get("mpc")
    mpc = replace(MPCConfig(**recorded) if recorded else MPCConfig(), threads=1)
    with args.out.open("w") as out:
        for name, *clips in args.group:
            rows = []
            for i, clip in enumerate(augmented_clips(TaskConfig(clips=tuple(clips), mirrors=not args.no_mirror, warps=()))):
                task = EpisodeTask(
                    clip.first_seconds(args.seconds), files, expert_fraction=0.0, noise_rad=0.0, seed=i, mpc=mpc, scale_rad=bundle.action_scale_rad,
                    previous_action=bundle.previous_action, servo=bundle.gains, lookahead=bundle.lookahead,
                )  # fmt: skip
                rows.append(episode_gap(task, runner, bundle.dt) | {"group": name})
                out.write(json.dumps(rows[-1]) + "\n")
                out.flush()
                print(json.dumps(rows[-1]), flush=True)
            keys = ("gap_rms", "gap_rms_first_0.5s", "label_rms", "policy_rms")
            fell = [r["fell_s"] for r in rows if r["fell_s"] is not None]
            summary = {"group": name, "episodes": len(rows), "fell": len(fell), "fell_s_median": float(np.median(fell)) if fell else None} | {k: float(np.mean([r[k] for r in rows])) for k in keys}
            out.write(json.dumps(summary) + "\n")
            print(json.dumps(summary), flush=True)


if __name__ == "__main__":
    main()
