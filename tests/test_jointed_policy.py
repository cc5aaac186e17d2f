"""Policies of the jointed body: PPO on JointedTrack-v0 (PD targets), the policy bundle it
writes (ONNX against PyTorch against stable-baselines3, checked on load), and the policy in
closed loop (``run_jointed`` takes the environment's own steps; the CLI's simulate and
evaluate)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import actnet.envs  # noqa: F401  (registers the environments)
from actnet.control.jointed import StablePDController
from actnet.control.jointed_network import JointedPolicyController, ServoReferenceController
from actnet.motion.library import load_clip
from actnet.nn.bundle import BundleError
from actnet.nn.jointed_ppo import PPOConfig, TaskConfig, augmented_clips, check_policy_bundle, load_policy_net, policy_from_sb3, train_ppo
from actnet.nn.policy_bundle import PolicyRunner, load_policy_bundle
from actnet.sim.joint_space import joint_reference
from actnet.sim.jointed_body import build_jointed
from actnet.sim.jointed_loop import run_jointed
from actnet.sim.servo import ServoGains

ACTNET = [str(Path(sys.executable).with_name("actnet"))]
TINY = PPOConfig(steps=256, envs=1, hidden=(16, 16), n_steps=128, batch_size=64, epochs=1)


@pytest.fixture(scope="module")
def policy(tmp_path_factory) -> Path:
    """A policy bundle from two PPO updates on two clips (untrained in effect: a real bundle)."""
    out = tmp_path_factory.mktemp("policy") / "policy"
    result = train_ppo(out, TaskConfig(clips=("idle", "squat"), warps=(), episode_seconds=2.0), TINY)
    assert result.steps == 256 and result.bundle == out
    return out


def test_the_bundle_states_its_body_and_layouts_and_onnx_matches_pytorch(policy):
    bundle = load_policy_bundle(policy)
    meta = bundle.meta
    assert meta["body"]["kind"] == "jointed" and meta["body"]["servo"] == {"stiffness_rad": 0.1, "damping_s": 0.1}
    assert meta["observation"]["shape"] == ["batch", 151] and len(meta["observation"]["columns"]) == 151
    assert meta["action"]["shape"] == ["batch", 37] and meta["action"]["kind"] == "pd" and meta["action"]["scale_rad"] == 0.5
    assert meta["action"]["columns"][0] == "offset.Spine.x" and meta["training"]["steps"] == 256
    assert check_policy_bundle(policy) <= 1e-5
    actions = PolicyRunner(bundle).predict(np.zeros((3, 151), np.float32))
    assert actions.shape == (3, 37) and np.abs(actions).max() <= 1.0


def test_the_exported_net_is_the_sb3_policys_mean_action_on_normalised_observations():
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    venv = VecNormalize(DummyVecEnv([lambda: gym.make("actnet/JointedTrack-v0", clips=["squat"], action="pd")]))
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=32, n_epochs=1, policy_kwargs={"net_arch": [32], "activation_fn": torch.nn.Tanh}, device="cpu", seed=0)
    model.learn(64)  # moves the weights and the normaliser's statistics away from their start
    obs = venv.get_original_obs()
    net = policy_from_sb3(model, venv)
    want, _ = model.predict(venv.normalize_obs(obs), deterministic=True)
    with torch.no_grad():
        got = net(torch.as_tensor(obs, dtype=torch.float32)).numpy()
    assert np.abs(got - np.clip(want, -1, 1)).max() < 1e-5 and np.abs(got).max() > 0


def test_a_tampered_or_foreign_bundle_is_refused_naming_what(policy, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(policy, copy)
    with open(copy / "model.onnx", "ab") as f:
        f.write(b"0")
    with pytest.raises(BundleError, match="model.onnx: sha256 mismatch"):
        load_policy_bundle(copy)
    shutil.copy(policy / "model.onnx", copy / "model.onnx")
    meta = json.loads((copy / "bundle.json").read_text())
    meta["observation"]["columns"][0] = "q.Spine.v"
    (copy / "bundle.json").write_text(json.dumps(meta))
    with pytest.raises(BundleError, match="observation.columns.*column 0 is 'q.Spine.v'"):
        load_policy_bundle(copy)
    meta["format"] = "actnet-bundle"
    (copy / "bundle.json").write_text(json.dumps(meta))
    with pytest.raises(BundleError, match="free-body bundle"):
        load_policy_bundle(copy)
    with pytest.raises(BundleError, match="not a policy bundle directory"):
        load_policy_bundle(tmp_path / "none")


@pytest.mark.parametrize("latency", [0, 2])
def test_the_closed_loop_takes_the_environments_steps(policy, latency):
    clip = load_clip("squat")
    body = build_jointed(clip.rig, servo=ServoGains())
    controller = JointedPolicyController(policy)
    traj = run_jointed(body, joint_reference(clip, body), controller, latency_steps=latency)
    env = gym.make("actnet/JointedTrack-v0", clips=[clip], action="pd", latency_steps=latency, episode_seconds=1e9).unwrapped
    observation, _ = env.reset(seed=0, options={"from_start": True})
    states, torques = [env.body.data.qpos[: env.body.nq].copy()], []
    for _ in range(traj.num_steps):
        observation, _, terminated, truncated, info = env.step(controller.runner.predict(observation[None])[0])
        states.append(env.body.data.qpos[: env.body.nq].copy())
        torques.append(info["torque"])
        if terminated or truncated:
            break
    assert len(states) == len(traj.qpos) and terminated == (traj.fell_step is not None)
    assert np.abs(np.array(states) - traj.qpos).max() == 0.0
    assert np.abs(np.array(torques) - traj.torque).max() < 1e-9 and np.abs(traj.torque).max() > 1.0


def test_the_servos_on_the_reference_are_the_zero_action_and_keep_idle_up():
    clip = load_clip("idle")
    body = build_jointed(clip.rig, servo=ServoGains())
    traj = run_jointed(body, joint_reference(clip, body), ServoReferenceController())
    env = gym.make("actnet/JointedTrack-v0", clips=[clip], action="pd", episode_seconds=1e9).unwrapped
    env.reset(seed=0, options={"from_start": True})
    for t in range(traj.num_steps):
        env.step(np.zeros(env.action_space.shape))
    assert traj.fell_step is None and traj.num_steps * traj.dt > 4.0
    assert np.abs(env.body.data.qpos[: env.body.nq] - traj.qpos[-1]).max() == 0.0


def test_a_body_and_a_controller_that_do_not_match_are_refused(policy):
    clip = load_clip("idle").first_seconds(0.5)
    motors = build_jointed(clip.rig)
    with pytest.raises(ValueError, match="carry motors"):
        run_jointed(motors, joint_reference(clip, motors), JointedPolicyController(policy))
    servos = build_jointed(clip.rig, servo=ServoGains())
    with pytest.raises(ValueError, match="carry servos"):
        run_jointed(servos, joint_reference(clip, servos), StablePDController(root=False))
    softer = build_jointed(clip.rig, servo=ServoGains(stiffness_rad=0.2))
    with pytest.raises(ValueError, match="drives servos"):
        run_jointed(softer, joint_reference(clip, softer), JointedPolicyController(policy))


def test_simulate_and_evaluate_run_a_policy_bundle(policy):
    proc = subprocess.run(ACTNET + ["simulate", "idle", "--body", "jointed", "--controller", f"network:{policy}", "--seconds", "1", "--json"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    (summary,) = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    assert summary["controller"] == "network:policy" and summary["assist"] == "off" and summary["mpjpe_m"] < 0.1
    proc = subprocess.run(ACTNET + ["evaluate", "--body", "jointed", str(policy), "idle", "--seconds", "1", "--no-mirror", "--json"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    runs = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    assert [r["controller"] for r in runs][:2] == ["network:policy", "inverse-dynamics"] and len(runs) == 7 and "servo" in [r["controller"] for r in runs]
    for args, says in ((["--controller", f"network:{policy}", "--assist", "1"], "--assist off"), (["--controller", "servo", "--assist", "unlimited"], "--assist off"), (["--controller", "network", "--servo-stiffness-rad", "0.3"], "'--servo-stiffness-rad'")):
        bad = subprocess.run(ACTNET + ["simulate", "idle", "--body", "jointed", "--seconds", "1", *args], capture_output=True, text=True, timeout=120)
        assert bad.returncode == 2 and says in bad.stderr, bad.stderr
    assert "asks for 0.3 rad" in bad.stderr  # the policy's gains against the option's


def test_training_clips_come_with_mirrors_and_time_warps():
    clips = augmented_clips(TaskConfig(clips=("squat",), warps=(0.5, 2.0)))
    assert [c.name for c in clips] == ["squat", "squat~mirror", "squat@0.5x", "squat@2x", "squat~mirror@0.5x", "squat~mirror@2x"]
    assert clips[2].duration == pytest.approx(2 * clips[0].duration, rel=0.01) and clips[1].mirrored
    np.testing.assert_array_equal(clips[3].rotations, clips[0].rotations)


def test_train_jointed_writes_a_bundle_and_checkpoints(tmp_path):
    out = tmp_path / "p"
    proc = subprocess.run(
        ACTNET + ["train-jointed", str(out), "--clip", "idle", "--steps", "128", "--envs", "1", "--hidden", "8", "--n-steps", "64", "--batch-size", "32", "--epochs", "1", "--checkpoint-steps", "64", "--warps", ""],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "wrote" in proc.stdout and proc.stdout.count("steps  episode") == 2
    meta = load_policy_bundle(out).meta
    assert meta["architecture"]["hidden"] == [8] and meta["training"]["task"]["clips"] == ["idle", "idle~mirror"] and meta["training"]["checkpoint"] is False
    assert load_policy_net(load_policy_bundle(out)).net[0].in_features == 151
    assert meta["observation"]["latency_steps"] == 0


def test_train_jointed_refuses_bad_options_and_keeps_what_it_must_not_replace(tmp_path):
    from typer.testing import CliRunner

    from actnet.cli.main import app

    for args, says in ((["--warps", "fast"], "--warps"), (["--warps", "inf"], "--warps"), (["--hidden", "256.5"], "--hidden"), (["--hidden", "0"], "--hidden"), (["--hidden", ""], "--hidden")):
        bad = CliRunner().invoke(app, ["train-jointed", str(tmp_path / "p"), *args])
        assert bad.exit_code == 2 and says in bad.output, (args, bad.output)
    free = tmp_path / "free"
    free.mkdir()
    (free / "bundle.json").write_text(json.dumps({"format": "actnet-bundle"}))
    kept = CliRunner().invoke(app, ["train-jointed", str(free), "--steps", "8"])
    assert kept.exit_code == 2 and "not a policy bundle" in kept.output and json.loads((free / "bundle.json").read_text()) == {"format": "actnet-bundle"}


def test_ray_actors_step_the_environments_as_sb3_does_here():
    import ray
    from stable_baselines3.common.vec_env import DummyVecEnv

    from actnet.nn.jointed_ppo import _EnvFactory
    from actnet.nn.ray_vec_env import RayVecEnv

    clips = augmented_clips(TaskConfig(clips=("squat",), warps=()))
    make = [_EnvFactory(clips, TaskConfig(episode_seconds=0.3)) for _ in range(2)]
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        with pytest.raises(ValueError, match="3 environments need as many CPUs"):
            RayVecEnv(make + make[:1])
        remote, here = RayVecEnv(make), DummyVecEnv(make)
        assert remote.num_envs == 2 and remote.observation_space == here.observation_space and remote.get_attr("action_kind") == ["pd", "pd"]
        remote.seed(3), here.seed(3)
        a, b = remote.reset(), here.reset()
        np.testing.assert_array_equal(a, b)
        rng = np.random.default_rng(0)
        resets = 0
        for _ in range(40):  # episodes of 15 steps: each environment ends and resets twice
            actions = rng.uniform(-0.1, 0.1, (2, 37)).astype(np.float32)
            (oa, ra, da, ia), (ob, rb, db, ib) = remote.step(actions), here.step(actions)
            np.testing.assert_array_equal(oa, ob)
            np.testing.assert_array_equal(ra, rb)
            np.testing.assert_array_equal(da, db)
            for x, y in zip(ia, ib):
                assert x["TimeLimit.truncated"] == y["TimeLimit.truncated"] and ("terminal_observation" in x) == ("terminal_observation" in y)
            resets += int(da.sum())
        from stable_baselines3.common.monitor import Monitor

        assert resets >= 4 and remote.env_is_wrapped(Monitor) == [True, True] and remote.env_is_wrapped(gym.wrappers.TimeLimit) == [False, False]
        remote.close()
    finally:
        ray.shutdown()


def test_late_the_policy_decides_on_the_predicted_present(policy):
    """At a latency of two control steps, a policy made without latency that decides on the
    predicted present takes the latency-0 run's steps (the prediction replays the servo
    targets it sent since the observation); deciding on the late state, it does not."""
    from actnet.control.predicted import PredictedServoController

    clip = load_clip("squat").first_seconds(1.0)
    body = build_jointed(clip.rig, servo=ServoGains())
    reference = joint_reference(clip, body)
    now = run_jointed(body, reference, JointedPolicyController(policy))
    predicted = run_jointed(body, reference, PredictedServoController(JointedPolicyController(policy), 2 * 4), latency_steps=2)
    late = run_jointed(body, reference, JointedPolicyController(policy), latency_steps=2)
    n = min(now.num_steps, predicted.num_steps, late.num_steps) + 1
    assert n > 10
    assert np.abs(predicted.qpos[:n] - now.qpos[:n]).max() < 1e-6
    assert np.abs(late.qpos[:n] - now.qpos[:n]).max() > 1e-3
    with pytest.raises(ValueError, match="drives no servos"):
        PredictedServoController(StablePDController(root=False), 8)


def test_evaluate_predicts_the_present_unless_told_not_to(policy):
    def network_run(*args):
        proc = subprocess.run(ACTNET + ["evaluate", "--body", "jointed", str(policy), "squat", "--seconds", "1", "--no-mirror", "--json", *args], capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        return next(r for r in map(json.loads, (x for x in proc.stdout.splitlines() if x.startswith("{"))) if r["controller"] == "network:policy")

    now, predicted, late = network_run(), network_run("--latency-steps", "2"), network_run("--latency-steps", "2", "--no-predict")
    assert predicted["latency_steps"] == late["latency_steps"] == 2
    assert abs(predicted["mpjpe_m"] - now["mpjpe_m"]) < 1e-6 and abs(late["mpjpe_m"] - now["mpjpe_m"]) > 1e-5


def test_evaluate_plays_the_clips_as_one_long_sequence(policy):
    proc = subprocess.run(ACTNET + ["evaluate", "--body", "jointed", str(policy), "idle", "wave", "--seconds", "1", "--sequence-minutes", "0.05", "--json"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    runs = [json.loads(x) for x in proc.stdout.splitlines() if x.startswith("{")]
    assert len(runs) == 7 and {r["clip"] for r in runs} == {"sequence of 4 clips x 1"}  # idle, wave and their mirrors
    assert max(r["steps"] for r in runs) * 0.02 > 3.0  # at least 0.05 minutes: the inverse dynamics with the assist runs it all
