"""The Gymnasium environments: Gymnasium's own checker, the task semantics (the analytic
controller is perfect on Track-v0; the reference state scores 1 on JointedTrack-v0; an idle
jointed body falls and the episode ends), vector environments, and a PPO smoke run."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import actnet.envs  # noqa: F401  (registers the environments)
from actnet.envs.jointed_track import REWARD_WEIGHTS, tracking_reward

CLIPS = ["walk", "squat"]


@pytest.mark.parametrize("env_id", ["actnet/Track-v0", "actnet/JointedTrack-v0"])
def test_gymnasium_checker_passes(env_id):
    env = gym.make(env_id, clips=CLIPS)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert obs in env.observation_space and info["clip"] in CLIPS
    again, _ = gym.make(env_id, clips=CLIPS).reset(seed=3)
    assert np.array_equal(obs, again)  # the seed decides the clip and the start


def test_the_analytic_controller_is_perfect_on_track():
    env = gym.make("actnet/Track-v0", clips=CLIPS)
    obs, _ = env.reset(seed=0)
    for _ in range(100):
        obs, reward, terminated, truncated, _ = env.step(obs / 0.02)  # v = e / dt
        assert reward == pytest.approx(1.0, abs=1e-6) and not terminated
        if truncated:
            obs, _ = env.reset()
    env.reset(seed=0)
    rewards = [env.step(np.zeros(96))[1] for _ in range(20)]
    assert rewards[-1] < rewards[1] < 1.0  # doing nothing falls behind a moving clip


def test_track_window_and_latency():
    """With 2 steps of latency the observation is the one the undelayed task showed 2 steps
    before; a window stacks the last rows."""
    fresh, late = (gym.make("actnet/Track-v0", clips=["walk"], latency_steps=n) for n in (0, 2))
    seen = {0: [fresh.reset(seed=0)[0]], 2: [late.reset(seed=0)[0]]}
    for _ in range(6):
        seen[0].append(fresh.step(np.zeros(96))[0])
        seen[2].append(late.step(np.zeros(96))[0])
    for t in range(2, 7):
        assert np.array_equal(seen[2][t], seen[0][t - 2])
    window = gym.make("actnet/Track-v0", clips=["walk"], seq_length=3)
    first, _ = window.reset(seed=0)
    assert first.shape == (3, 96)
    rows = [window.step(np.zeros(96))[0] for _ in range(3)]
    assert np.array_equal(rows[2][1], rows[1][2]) and np.array_equal(rows[2][0], rows[0][2])


def test_jointed_reference_state_scores_one_and_an_idle_body_falls():
    env = gym.make("actnet/JointedTrack-v0", clips=["walk"])
    env.reset(seed=0)
    raw = env.unwrapped
    import mujoco

    mujoco.mj_kinematics(raw.body.model, raw.body.data)
    terms = tracking_reward(raw.body, raw.reference, raw._frame())
    assert all(v == pytest.approx(1.0) for v in terms.values()) and sum(REWARD_WEIGHTS.values()) == pytest.approx(1.0)
    for step in range(200):
        _, reward, terminated, truncated, _ = env.step(np.zeros(env.action_space.shape))
        assert 0.0 <= reward <= 1.0
        if terminated or truncated:
            break
    assert terminated and step < 100  # no torque: it falls within 2 s


def test_jointed_assist_adds_six_actions_and_unlimited_is_refused():
    assert gym.make("actnet/JointedTrack-v0", clips=["walk"], assist=0.5).action_space.shape == (43,)
    assert gym.make("actnet/JointedTrack-v0", clips=["walk"]).action_space.shape == (37,)
    with pytest.raises(ValueError, match="unlimited"):
        gym.make("actnet/JointedTrack-v0", clips=["walk"], assist="unlimited")


@pytest.mark.parametrize("env_id", ["actnet/Track-v0", "actnet/JointedTrack-v0"])
def test_async_vector_env(env_id):
    envs = gym.vector.AsyncVectorEnv([lambda: gym.make(env_id, clips=["walk"])] * 2)
    try:
        obs, _ = envs.reset(seed=[1, 2])
        assert obs.shape[0] == 2
        for _ in range(5):
            obs, reward, terminated, truncated, _ = envs.step(np.zeros((2,) + envs.single_action_space.shape, np.float32))
        assert reward.shape == (2,) and np.isfinite(reward).all()
    finally:
        envs.close()


@pytest.mark.parametrize("env_id", ["actnet/Track-v0", "actnet/JointedTrack-v0"])
def test_ppo_smoke_run(env_id):
    from stable_baselines3 import PPO

    env = gym.make(env_id, clips=["walk"], episode_seconds=2.0)
    model = PPO("MlpPolicy", env, n_steps=512, batch_size=128, n_epochs=2, seed=0, device="cpu", verbose=0)
    model.learn(total_timesteps=2048)
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == env.action_space.shape and np.isfinite(action).all()
