"""Episodes of ``actnet/JointedTrack-v0`` (PD targets) as PPO sees them: random clips of
``actnet train-jointed``'s training set (the built-in clips, their mirrors and time-warps),
random start frames, the episode ending at a fall or at the clip's end; under a policy
bundle's mean action, or the zero action, with Gaussian action noise of each ``--noise``
standard deviation (action units; PPO explores with such noise). Prints the mean episode
length and reward per step for each.

    .venv/bin/python tools/jointed_policy_episodes.py [--policy BUNDLE] [--noise 0 0.05 0.135] [--episodes 30]
"""

from __future__ import annotations

import argparse

import numpy as np

from actnet.envs.jointed_track import JointedTrackEnv
from actnet.nn.jointed_ppo import TaskConfig, augmented_clips


def episodes(env: JointedTrackEnv, act, noise: float, count: int, seed: int = 0) -> tuple[float, float]:
    """Mean episode length (s) and mean reward per step of ``count`` episodes (seeds 0, 1, ...)
    with ``act(observation) -> action`` plus noise."""
    rng = np.random.default_rng(seed)
    lengths, rewards = [], []
    for episode in range(count):
        observation, _ = env.reset(seed=episode)
        total, steps = 0.0, 0
        while True:
            action = act(observation) + rng.normal(size=env.action_space.shape) * noise
            observation, reward, terminated, truncated, _ = env.step(action)
            total, steps = total + reward, steps + 1
            if terminated or truncated:
                break
        lengths.append(steps * env.body.control_dt)
        rewards.append(total / steps)
    return float(np.mean(lengths)), float(np.mean(rewards))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", help="a policy bundle (default: the zero action)")
    ap.add_argument("--noise", type=float, nargs="+", default=[0.0])
    ap.add_argument("--episodes", type=int, default=30)
    args = ap.parse_args()
    env = JointedTrackEnv(augmented_clips(TaskConfig()), action="pd")
    if args.policy:
        from actnet.nn.policy_bundle import PolicyRunner

        runner = PolicyRunner(args.policy)
        act = lambda observation: runner.predict(observation[None])[0]  # noqa: E731
    else:
        act = lambda observation: np.zeros(env.action_space.shape)  # noqa: E731
    print(f"| {args.policy or 'zero action'}: noise std | episode s | reward per step |")
    print("|---|---|---|")
    for noise in args.noise:
        seconds, reward = episodes(env, act, noise, args.episodes)
        print(f"| {noise:g} | {seconds:.2f} | {reward:.3f} |", flush=True)


if __name__ == "__main__":
    main()
