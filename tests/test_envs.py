"""The Gymnasium environments: Gymnasium's own checker, the task semantics (the analytic
controller is perfect on Track-v0; the reference state scores 1 on JointedTrack-v0; an idle
jointed body falls and the episode ends; the PD action space's servos hold a standing clip),
vector environments, and a PPO smoke run."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import actnet.envs  # noqa: F401  (registers the environments)
from actnet.envs.jointed_track import REWARD_WEIGHTS, tracking_reward

CLIPS = ["walk", "squat"]


@pytest.mark.parametrize(("env_id", "options"), [("actnet/Track-v0", {}), ("actnet/JointedTrack-v0", {}), ("actnet/JointedTrack-v0", {"action": "pd"})])
def test_gymnasium_checker_passes(env_id, options):
    env = gym.make(env_id, clips=CLIPS, **options)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert obs in env.observation_space and info["clip"] in CLIPS
    again, _ = gym.make(env_id, clips=CLIPS, **options).reset(seed=3)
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


def test_pd_actions_hold_a_standing_clip_where_torques_let_it_fall():
    """The zero PD action is the servo on the reference: it keeps idle up to the episode's
    end, near reward 1; the zero torque action falls within a second (the tool behind
    docs/RESULTS.md's table)."""
    spec = importlib.util.spec_from_file_location("jointed_env_baseline", Path(__file__).resolve().parents[1] / "tools" / "jointed_env_baseline.py")
    baseline = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(baseline)
    seconds, fell, reward = baseline.zero_action_episode("idle", "pd", 4.0)
    assert not fell and seconds == pytest.approx(4.0) and reward > 0.95, (seconds, fell, reward)
    seconds, fell, reward = baseline.zero_action_episode("idle", "torque", 4.0)
    assert fell and seconds < 1.0, (seconds, fell, reward)


def test_pd_targets_are_the_servos_coordinates_and_offsets_turn_them():
    """A target at the present pose with no velocity gives no servo force; an offset on a
    hinge moves that servo's target by offset x PD_ACTION_RAD and nothing else; an offset on
    a ball joint turns its target rotation by that rotation vector in the bone's frame; a
    target past a limit is brought to it; an unknown action kind is refused."""
    import mujoco

    from actnet import transforms as tf
    from actnet.envs.jointed_track import PD_ACTION_RAD
    from actnet.sim.servo import servo_targets

    env = gym.make("actnet/JointedTrack-v0", clips=["squat"], action="pd").unwrapped
    env.reset(seed=1)
    body, d, m = env.body, env.body.data, env.body.model
    servo_targets(body, d.qpos[: body.nq], np.zeros(body.nv), d.ctrl)
    saved = d.qvel.copy()
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)
    assert np.abs(d.actuator_force).max() < 1e-9
    d.qvel[:] = saved
    offsets = np.zeros(body.nv - 6)
    env._servo_targets(offsets)
    base = d.ctrl.copy()
    knee = list(m.actuator_trnid[:, 0]).index(m.joint("LeftLeg").id)
    offsets[knee] = -0.4  # extends the knee, away from its limits
    env._servo_targets(offsets)
    moved = d.ctrl - base
    assert moved[knee] == pytest.approx(-0.4 * PD_ACTION_RAD) and np.abs(np.delete(moved, knee)).max() < 1e-12
    offsets[:] = 0.0
    hip = list(m.actuator_trnid[:, 0]).index(m.joint("LeftUpLeg").id)  # its x component
    offsets[hip : hip + 3] = (0.3, -0.2, 0.1)
    env._servo_targets(offsets)
    k = min(env._frame() + env._substeps, env.reference.num_frames - 1)
    adr = m.jnt_qposadr[m.joint("LeftUpLeg").id]
    expected = tf.quat_mul(env.reference.qpos[k, adr : adr + 4], tf.rotvec_to_quat(np.array([0.3, -0.2, 0.1]) * PD_ACTION_RAD))
    got = tf.rotvec_to_quat(d.ctrl[hip : hip + 3] - body.servo.damping_s * env.reference.qvel[k, body.actuator_dofs[hip : hip + 3]])
    assert tf.quat_angle(tf.quat_mul(tf.quat_conj(expected), got)) < 1e-9
    far = body.full_qpos(env.reference.qpos[k])
    far[m.jnt_qposadr[m.joint("LeftLeg").id]] = 3.0  # past the knee's 150 degrees
    far[adr : adr + 4] = -tf.rotvec_to_quat(np.array([0.0, 3.0, 0.0]))  # 172 degrees, sign flipped
    body.servo_limits.apply(far)
    assert far[m.jnt_qposadr[m.joint("LeftLeg").id]] == pytest.approx(m.jnt_range[m.joint("LeftLeg").id, 1])
    assert tf.quat_angle(far[adr : adr + 4]) == pytest.approx(m.jnt_range[m.joint("LeftUpLeg").id, 1])
    assert tf.quat_angle(tf.quat_mul(tf.quat_conj(far[adr : adr + 4]), tf.rotvec_to_quat(np.array([0.0, 1.0, 0.0]) * m.jnt_range[m.joint("LeftUpLeg").id, 1]))) < 1e-9
    with pytest.raises(ValueError, match="torque, pd"):
        gym.make("actnet/JointedTrack-v0", clips=["walk"], action="target")


def test_pd_actions_with_the_dome_an_assist_and_latency():
    """The thrown boxes add free bodies to the model, the assist six actions, the latency a
    late observation: all three together run, and info reports the servos' torques."""
    env = gym.make("actnet/JointedTrack-v0", clips=["walk"], action="pd", dome=True, assist=0.5, latency_steps=1)
    assert env.action_space.shape == (43,)
    obs, _ = env.reset(seed=2)
    assert env.unwrapped.body.model.nv > env.unwrapped.body.nv  # the dome's boxes
    for _ in range(10):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample() * 0.2)
        assert obs in env.observation_space and 0.0 <= reward <= 1.0
        assert info["torque"].shape == (37,) and np.all(np.abs(info["torque"]) <= env.unwrapped.body.torque_limit + 1e-9)
        assert np.abs(info["torque"]).max() > 1.0  # the servos' forces, N·m, not the unused motor torques
        if terminated or truncated:
            break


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


def test_servo_gains_reach_the_environments_body():
    from actnet.sim.servo import ServoGains

    soft = ServoGains(stiffness_rad=0.3)
    env = gym.make("actnet/JointedTrack-v0", clips=["idle"], action="servo", servo=soft).unwrapped
    env.reset(seed=0)
    assert env.body.servo == soft
    assert gym.make("actnet/JointedTrack-v0", clips=["idle"], action="pd").unwrapped.servo == ServoGains()
    with pytest.raises(ValueError, match="torque"):
        gym.make("actnet/JointedTrack-v0", clips=["idle"], action="torque", servo=soft)
