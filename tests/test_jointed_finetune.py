"""PPO fine-tuning of a policy bundle on JointedTrack-v0: the environment's servo-offset
action and previous-action observation take the closed loop's own steps, and PPO starts from
the bundle's policy exactly (its network, its normaliser held), learning from there."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from conftest import jointed_clip, random_servo_policy

import actnet.envs  # noqa: F401  (registers the environments)
from actnet.control.jointed_network import JointedPolicyController
from actnet.nn.jointed_ppo import PPOConfig, TaskConfig, _EnvFactory, augmented_clips, freeze_policy, train_ppo
from actnet.nn.policy_bundle import PolicyRunner, load_policy_bundle
from actnet.sim.jointed_loop import run_jointed
from actnet.sim.servo import PD_ACTION_RAD, ServoGains

ACTNET = [str(Path(sys.executable).with_name("actnet"))]
HIDDEN = (32,)
TINY = PPOConfig(steps=128, envs=1, hidden=HIDDEN, n_steps=64, batch_size=32, epochs=1, learning_rate=1e-3)
TASK = TaskConfig(clips=("wave",), mirrors=False, warps=(), episode_seconds=1.0, action="servo", previous_action=True)


@pytest.fixture(scope="module")
def start(tmp_path_factory) -> Path:
    """A servo-offset bundle observing its previous action, at the environment's action scale."""
    return random_servo_policy(tmp_path_factory.mktemp("start") / "start", seed=3, hidden=HIDDEN, previous_action=True, scale_rad=PD_ACTION_RAD)


@pytest.mark.parametrize("latency", [0, 2])
def test_the_servo_action_and_previous_action_take_the_closed_loops_steps(start, latency):
    clip, body, reference = jointed_clip(1.0)
    controller = JointedPolicyController(start)
    traj = run_jointed(body, reference, controller, latency_steps=latency)
    env = gym.make("actnet/JointedTrack-v0", clips=[clip], action="servo", previous_action=True, latency_steps=latency, episode_seconds=1e9).unwrapped
    observation, _ = env.reset(seed=0, options={"from_start": True})
    assert observation.shape == (188,) and env.observation_space.shape == (188,) and not observation[151:].any()
    states, actions = [env.body.data.qpos[: env.body.nq].copy()], []
    for _ in range(traj.num_steps):
        actions.append(controller.runner.predict(observation[None])[0])
        observation, _, terminated, truncated, _ = env.step(actions[-1])
        assert np.array_equal(observation[151:], actions[-1])  # the last action, not late
        states.append(env.body.data.qpos[: env.body.nq].copy())
        if terminated or truncated:
            break
    assert len(states) == len(traj.qpos) and np.abs(np.array(actions)).max() > 0.1
    assert np.abs(np.array(states) - traj.qpos).max() == 0.0


def test_a_previous_action_with_an_assist_is_refused():
    with pytest.raises(ValueError, match="assist 'off'"):
        gym.make("actnet/JointedTrack-v0", clips=["wave"], action="servo", previous_action=True, assist="1")


def _actions(bundle: Path, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The bundle's actions on observations around its normaliser's mean, and those."""
    b = load_policy_bundle(bundle)
    norm = b.meta["normalizer"]
    x = np.asarray(norm["mean"]) + np.random.default_rng(seed).normal(size=(16, b.num_observations)) / np.asarray(norm["inv_std"])
    return PolicyRunner(b).predict(x.astype(np.float32)), x


def test_ppo_starts_from_the_bundles_policy_and_its_warm_up_holds_it(start, tmp_path):
    before, _ = _actions(start)
    held = train_ppo(tmp_path / "held", TASK, PPOConfig(**{**TINY.__dict__, "critic_warmup_steps": TINY.steps - 1}), init=start)
    after, _ = _actions(held.bundle)
    assert np.abs(after - before).max() < 1e-5  # the copied policy, the fixed normaliser, nothing learnt
    meta = load_policy_bundle(held.bundle).meta
    assert meta["action"]["kind"] == "servo" and meta["observation"]["previous_action"] is True
    assert meta["normalizer"]["mean"] == pytest.approx(load_policy_bundle(start).meta["normalizer"]["mean"], abs=1e-6)
    assert meta["training"]["init"]["bundle"] == str(start) and meta["training"]["ppo"]["critic_warmup_steps"] == TINY.steps - 1
    tuned = train_ppo(tmp_path / "tuned", TASK, TINY, init=start)
    moved = np.abs(_actions(tuned.bundle)[0] - before).max()
    assert 1e-4 < moved < 0.5  # it learns from the start, and starts from it


def test_the_warm_up_trains_the_value_function_alone():
    """Frozen, SB3's updates leave the actor and its log std as they were and move the critic;
    freed, the actor moves too."""
    from stable_baselines3 import PPO

    env = gym.make("actnet/JointedTrack-v0", clips=["wave"], action="servo", episode_seconds=1.0)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=1, learning_rate=1e-3, seed=0, device="cpu", policy_kwargs={"net_arch": {"pi": [16], "vf": [16]}})
    policy = model.policy

    def params():
        actor = [p.detach().clone() for m in (policy.mlp_extractor.policy_net, policy.action_net) for p in m.parameters()] + [policy.log_std.detach().clone()]
        return actor, [p.detach().clone() for m in (policy.mlp_extractor.value_net, policy.value_net) for p in m.parameters()]

    freeze_policy(policy, True)
    actor, critic = params()
    model.learn(64)
    actor_after, critic_after = params()
    assert all(np.array_equal(a, b) for a, b in zip(actor, actor_after)) and any(not np.array_equal(a, b) for a, b in zip(critic, critic_after))
    freeze_policy(policy, False)
    model.learn(64, reset_num_timesteps=False)
    assert any(not np.array_equal(a, b) for a, b in zip(actor_after, params()[0]))


def test_a_warm_up_that_outlasts_the_run_is_refused():
    with pytest.raises(ValueError, match="--critic-warmup"):
        PPOConfig(**{**TINY.__dict__, "critic_warmup_steps": TINY.steps})


def test_a_bundle_that_does_not_fit_the_run_is_refused_before_training(start, tmp_path):
    for task, ppo, field in [
        (TaskConfig(**{**TASK.__dict__, "previous_action": False}), TINY, "observation.previous_action"),
        (TaskConfig(**{**TASK.__dict__, "action": "pd"}), TINY, "action.kind"),
        (TASK, PPOConfig(**{**TINY.__dict__, "hidden": (16,)}), "architecture.hidden"),
        (TaskConfig(**{**TASK.__dict__, "servo": ServoGains(stiffness_rad=0.2)}), TINY, "body.servo"),
        (TaskConfig(**{**TASK.__dict__, "latency_steps": 2}), TINY, "observation.latency_steps"),
    ]:
        with pytest.raises(ValueError, match=field):
            train_ppo(tmp_path / "out", task, ppo, init=start)
    assert not (tmp_path / "out").exists()
    coarse = random_servo_policy(tmp_path / "coarse", seed=1, hidden=HIDDEN, previous_action=True)  # scale 0.1 rad
    with pytest.raises(ValueError, match="action.scale_rad"):
        train_ppo(tmp_path / "out", TASK, TINY, init=coarse)


def test_the_task_servo_gains_reach_ppos_environments_and_init_brings_its_own(tmp_path):
    soft = ServoGains(stiffness_rad=0.2)
    task = TaskConfig(**{**TASK.__dict__, "servo": soft})
    env = _EnvFactory(augmented_clips(task), task)().unwrapped
    env.reset(seed=0)
    assert env.body.servo == soft
    bundle = random_servo_policy(tmp_path / "soft", seed=2, hidden=HIDDEN, previous_action=True, scale_rad=PD_ACTION_RAD, gains=soft)
    cmd = ACTNET + ["train-jointed", str(tmp_path / "tuned"), "--init", str(bundle), "--clip", "wave", "--no-mirrors", "--warps", "", "--steps", "32", "--envs", "1", "--n-steps", "16", "--batch-size", "16", "--episode-seconds", "0.5"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert ServoGains(**json.loads((tmp_path / "tuned" / "bundle.json").read_text())["body"]["servo"]) == soft  # --init's gains, no flag given
    bad = subprocess.run(cmd[:2] + [str(tmp_path / "x")] + cmd[3:] + ["--servo-stiffness-rad", "0.1"], capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and "body.servo" in bad.stderr and not (tmp_path / "x").exists()


def test_train_jointed_init_takes_the_bundles_layout(start, tmp_path):
    out = tmp_path / "tuned"
    cmd = ACTNET + ["train-jointed", str(out), "--init", str(start), "--clip", "wave", "--no-mirrors", "--warps", "", "--steps", "32", "--envs", "1", "--n-steps", "16", "--batch-size", "16", "--critic-warmup", "16", "--episode-seconds", "0.5"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    meta = json.loads((out / "bundle.json").read_text())
    assert meta["action"]["kind"] == "servo" and meta["observation"]["previous_action"] and meta["architecture"]["hidden"] == list(HIDDEN)
    bad = subprocess.run(ACTNET + ["train-jointed", str(tmp_path / "x"), "--init", str(start), "--no-previous-action", "--clip", "wave", "--no-mirrors", "--warps", "", "--steps", "32"], capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and "observation.previous_action" in bad.stderr and not (tmp_path / "x").exists()
