"""Would a window of the reference's future help the distilled policy? An offline test on a
dataset `actnet distill-jointed --dataset` wrote: each row gets the reference at ``--deltas``
control steps after its target (joint coordinates, and the root against the target's root in
the target's heading frame: 55 columns each, from the row's clip, mirror, segment start and
step), an MLP is fitted as `distill-jointed` fits (its defaults), and it drives the 12 built-in
clips with no assist. ``--deltas ''`` is the control: the rows as they are, which gives what
`distill-jointed --resume ROWS --rounds 0` gives (with `--previous-action` for rows that
observe the previous action).

    .venv/bin/python tools/jointed_future_window.py ROWS.parquet --deltas 2,5,10,20
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from actnet.control.jointed_network import ServoReferenceController
from actnet.data.proprio import ahead_features
from actnet.data.store import load_dataset
from actnet.motion.library import builtin_names, load_clip
from actnet.nn.jointed_distill import DistillConfig, dataset_servo, fit_policy
from actnet.nn.jointed_ppo import TaskConfig, augmented_clips
from actnet.sim.joint_space import joint_reference
from actnet.sim.jointed_body import build_jointed
from actnet.sim.jointed_loop import Assist, run_jointed
from actnet.sim.jointed_metrics import summarize_jointed
from actnet.sim.servo import ServoGains


def future_features(ref_qpos: np.ndarray, frame: int, substeps: int, deltas: list[int]) -> np.ndarray:
    """``(55 * len(deltas),)``: the reference ``ref_qpos (F, nq)`` at control steps ``1 + d``
    after physics frame ``frame``, against the reference one control step after it: the
    columns of a policy's ``lookahead`` ``1 + d`` (:func:`actnet.data.proprio.ahead_features`)."""
    if not deltas:
        return np.zeros(0)
    last = len(ref_qpos) - 1
    frames = ref_qpos[[min(frame + substeps * (1 + d), last) for d in deltas]]
    return ahead_features(ref_qpos[min(frame + substeps, last)], frames[None])[0]


def augmented_rows(path: str, deltas: list[int], substeps: int) -> tuple[np.ndarray, np.ndarray, bool, ServoGains]:
    """The dataset's ``X`` with the future columns appended, its ``y``, whether its
    observations end with the previous action (before the future columns), and the servo
    gains it was labelled on."""
    data = load_dataset(path)
    gains = dataset_servo(path, data.meta.get("servo"))
    if not deltas:
        return data.X, data.y, data.spec.previous_action, gains
    clips = {c.name: c for c in augmented_clips(TaskConfig())}
    body = build_jointed(next(iter(clips.values())).rig, servo=gains)
    extra = []
    for run in data.runs:
        clip, start = clips[run["clip"]], float(run.get("start_s", 0.0))
        ref = joint_reference(clip if start == 0 else clip.slice(int(round(start * clip.fps))), body).qpos
        extra += [future_features(ref, s * substeps, substeps, deltas) for s in range(run["rows"])]
    return np.concatenate([data.X, np.array(extra, np.float32)], axis=1), data.y, data.spec.previous_action, gains


class FuturePolicy(ServoReferenceController):
    """The fitted network on the observation with the future columns (servo-offset actions)."""

    action_kind = "servo"
    name = "future-window"

    def __init__(self, net, deltas: list[int], scale_rad: float, previous_action: bool, gains: ServoGains) -> None:
        super().__init__(gains, scale_rad)
        self.net, self.deltas, self.previous_action = net, deltas, previous_action

    def decide(self, obs) -> None:
        future = future_features(self.reference.qpos, obs.observed_step, self.substeps, self.deltas).astype(np.float32)
        with torch.no_grad():
            self.action[:] = self.net(torch.from_numpy(np.concatenate([self.policy_observation(obs)[0], future])[None]))[0].numpy()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rows", help="a dataset distill-jointed wrote (--dataset)")
    parser.add_argument("--deltas", default="2,5,10,20", help="control steps after the target, comma-separated ('' : none, the control)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    deltas = [int(x) for x in args.deltas.split(",") if x.strip()]
    config = DistillConfig()
    X, y, previous, gains = augmented_rows(args.rows, deltas, substeps=4)
    net, mse = fit_policy(X, y, config)
    print(f"{len(X)} rows, {X.shape[1]} observation columns; fit mse {mse:.5f}")
    up = 0
    for name in builtin_names():
        clip = load_clip(name)
        body = build_jointed(clip.rig, servo=gains)
        s = summarize_jointed(run_jointed(body, joint_reference(clip, body), FuturePolicy(net.eval(), deltas, config.scale_rad, previous, gains), assist=Assist(0.0)))
        up += not s["fell"]
        print(f"{name}: {'falls at %.2f s' % s['first_fall_s'] if s['fell'] else 'up'} / {s['mpjpe_m'] * 1e3:.1f} mm")
    print(f"{up} of {len(builtin_names())} up")


if __name__ == "__main__":
    main()
