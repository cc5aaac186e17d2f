"""The zero action of ``actnet/JointedTrack-v0`` under each action space: how long an episode
from each clip's first frame lasts and its mean reward (the floor a learned policy starts
from; with ``action="pd"`` the zero action is the servo on the reference).

    .venv/bin/python tools/jointed_env_baseline.py [--clips idle walk ...] [--seconds 10]
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import actnet.envs  # noqa: F401  (registers the environments)
from actnet.envs.jointed_track import ACTIONS
from actnet.motion.library import builtin_names


def zero_action_episode(clip: str, action: str, seconds: float) -> tuple[float, bool, float]:
    """``(seconds survived, whether it fell, mean reward)`` of the zero action from ``clip``'s
    first frame."""
    env = gym.make("actnet/JointedTrack-v0", clips=[clip], episode_seconds=seconds, action=action)
    env.reset(seed=0, options={"from_start": True})
    rewards = []
    while True:
        _, reward, terminated, truncated, _ = env.step(np.zeros(env.action_space.shape))
        rewards.append(reward)
        if terminated or truncated:
            return len(rewards) * env.unwrapped.body.control_dt, terminated, float(np.mean(rewards))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", nargs="+", default=builtin_names())
    ap.add_argument("--seconds", type=float, default=10.0, help="longest episode, s")
    args = ap.parse_args()
    print("| clip | " + " | ".join(f"{a}: s (fell) / mean reward" for a in ACTIONS) + " |")
    print("|---|" + "---|" * len(ACTIONS))
    for clip in args.clips:
        cells = []
        for action in ACTIONS:
            seconds, fell, reward = zero_action_episode(clip, action, args.seconds)
            cells.append(f"{seconds:.2f}{' (fell)' if fell else ''} / {reward:.3f}")
        print(f"| {clip} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
