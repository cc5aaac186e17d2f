"""Distilling the expert into a policy (``actnet distill-jointed``): the servo-offset action,
the DAgger controller (the expert labels every state, whoever drives), episodes in worker
processes and Ray tasks, the fit, and the bundle and dataset a run writes (which load, run in
process and over a real socket)."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import jointed_clip, random_servo_policy, run_remote_jointed

from actnet.control.jointed_network import JointedPolicyController
from actnet.control.mpc import MPCConfig, SamplingMPC
from actnet.data.proprio import JointedFeatureSpec
from actnet.data.store import load_dataset
from actnet.motion.library import load_clip
from actnet.data.proprio import observe
from actnet.nn import jointed_distill
from actnet.nn.jointed_distill import DistillConfig, EpisodeTask, bundle_files, distill, episode_seeds, fit_policy, label_episode, run_episodes
from actnet.nn.jointed_ppo import PolicyNet, TaskConfig, save_policy_bundle
from actnet.nn.policy_bundle import expected_layouts, load_policy_bundle
from actnet.serve import protocol as P
from actnet.serve.client import Client, ServerError
from actnet.serve.server import ServerOptions, ServerThread
from actnet.sim.jointed_loop import run_jointed
from actnet.sim.servo import ACTION_TARGETS, ServoGains, offset_targets, servo_targets

ACTNET = [str(Path(sys.executable).with_name("actnet"))]
TINY = MPCConfig(samples=4, horizon_steps=3, threads=1, effort_cost=0.0)  # a cheap expert whose labels are not zero: the tests are about the plumbing
_, OBSERVATION, ACTION = expected_layouts()


wave = jointed_clip


@pytest.fixture(scope="module")
def servo_policy(tmp_path_factory) -> Path:
    """A servo-offset policy bundle of a small random network (its actions far from zero)."""
    return random_servo_policy(tmp_path_factory.mktemp("distilled") / "policy", seed=1)


def test_a_servo_action_moves_each_servos_target_by_its_offset():
    _, body, ref = wave()
    k = 10
    base, got = np.empty(body.model.nu), np.empty(body.model.nu)
    servo_targets(body, ref.qpos[k], ref.qvel[k], base)
    offsets = np.linspace(-1, 1, body.model.nu)
    offset_targets(body, ref.qpos[k], ref.qvel[k], offsets, 0.3, got)
    assert np.allclose(got - base, 0.3 * offsets, atol=1e-12)
    for kind, targets in ACTION_TARGETS.items():  # every kind's zero action is the servos on the reference
        targets(body, ref.qpos[k], ref.qvel[k], np.zeros(body.model.nu), 0.5, got)
        assert np.allclose(got, base, atol=1e-12), kind


def test_expert_episodes_label_with_the_experts_own_actions():
    """Driven by the expert alone with no noise, an episode is the expert's run, and its
    labels are the actions the expert took, step for step."""
    clip, body, ref = wave(1.0, "squat")

    class Recording(SamplingMPC):
        def decide(self, obs):
            super().decide(obs)
            self.taken.append(self.action.copy())

    expert = Recording(replace(TINY, seed=episode_seeds(5)[0]))
    expert.taken = []
    traj = run_jointed(body, ref, expert)
    rows = label_episode(EpisodeTask(clip, None, 1.0, 0.0, 5, TINY, expert.scale_rad))
    assert len(rows.X) == len(rows.y) == traj.num_steps == rows.clip_steps and rows.fell_step is None
    assert rows.X.shape == (traj.num_steps, len(OBSERVATION)) and rows.y.shape == (traj.num_steps, len(ACTION))
    assert np.abs(rows.y - np.clip(expert.taken, -1, 1)).max() < 1e-6 and np.abs(rows.y).max() > 0


def test_with_the_policy_driving_the_run_is_the_policys_and_the_expert_still_labels(servo_policy):
    clip, body, ref = wave()
    policy = JointedPolicyController(servo_policy)
    assert policy.action_kind == "servo"
    traj = run_jointed(body, ref, policy)
    rows = label_episode(EpisodeTask(clip, bundle_files(servo_policy), 0.0, 0.0, 3, TINY, 0.1))
    steps = len(rows.X)
    assert steps == traj.num_steps > 10
    want = observe(traj.qpos[:-1], traj.qvel[:-1], traj.target_qpos[1:])  # row t: state t against the reference one step on
    assert np.abs(rows.X - want).max() < 1e-5
    assert np.abs(rows.y).max() > 0 and not np.allclose(rows.y, policy.runner.predict(rows.X), atol=1e-3)


def test_a_pd_policy_cannot_drive_dagger(tmp_path):
    torch.manual_seed(0)
    _, body, _ = wave()
    pd = save_policy_bundle(PolicyNet(len(OBSERVATION), len(ACTION), hidden=(8,)), tmp_path / "pd", gains=ServoGains(), control_dt=body.control_dt, physics_dt=float(body.model.opt.timestep), scale_rad=0.5)
    clip = load_clip("wave").first_seconds(0.2)
    with pytest.raises(ValueError, match="servo-offset policies"):
        label_episode(EpisodeTask(clip, bundle_files(pd), 0.0, 0.0, 0, TINY, 0.5))


def test_episodes_in_worker_processes_and_ray_tasks_are_the_ones_here():
    clip = load_clip("squat").first_seconds(0.6)
    mirror = clip.mirror()
    tasks = [EpisodeTask(c, None, 1.0, 0.02, seed, TINY, 0.5) for c, seed in ((clip, 0), (clip, 1), (mirror, 0))]
    here = run_episodes(tasks)
    assert [(e.clip, e.mirrored) for e in here] == [("squat", False), ("squat", False), ("squat", True)]
    assert not np.allclose(here[0].X, here[1].X)  # another seed: other noise, another run
    for other in (run_episodes(tasks, workers=2), run_episodes(tasks, ray="local")):
        for a, b in zip(here, other):
            assert a.clip == b.clip and np.array_equal(a.X, b.X) and np.array_equal(a.y, b.y)
    import ray

    assert not ray.is_initialized()  # the call that started Ray stopped it


def test_the_fit_learns_a_mapping_from_observations_to_actions():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(2000, len(OBSERVATION))).astype(np.float32) * rng.uniform(0.01, 3, len(OBSERVATION)).astype(np.float32)
    X[:, 5] = 1.0  # a constant column: its normaliser must stay finite
    w = rng.normal(0, 0.05, (len(OBSERVATION), len(ACTION)))
    y = np.tanh((X / X.std(axis=0).clip(1e-2)) @ w).astype(np.float32)
    net, loss = fit_policy(X, y, DistillConfig(epochs=30, hidden=(64,)))
    assert loss < 0.1 * float(np.mean(y**2)) and torch.isfinite(net.obs_inv_std).all()


def test_distill_writes_a_servo_bundle_and_the_rows_of_every_round(tmp_path, monkeypatch):
    config = DistillConfig(rounds=2, epochs=3, hidden=(16,), workers=1, mpc=TINY, segment_seconds=0.0)  # whole clips: 2 episodes a round
    task = TaskConfig(clips=("wave",), mirrors=True, warps=())
    seen, drivers = [], []

    def recording(tasks, workers=1, ray=None):  # which bundle drove each round's episodes
        on_disk = bundle_files(tmp_path / "policy") if (tmp_path / "policy").exists() else None
        drivers.append([(t.bundle, on_disk) for t in tasks])
        return run_episodes(tasks, workers, ray)

    monkeypatch.setattr(jointed_distill, "run_episodes", recording)
    reports = distill(tmp_path / "policy", task, config, tmp_path / "rows.parquet", progress=seen.append)
    assert all(b is None and d is None for b, d in drivers[0])  # round 0: the expert alone
    assert all(b is not None and b == d for b, d in drivers[1])  # round 1: round 0's policy
    assert [r.index for r in reports] == [0, 1] == [r.index for r in seen]
    assert reports[0].expert_fraction == 1.0 and reports[1].expert_fraction == 0.5 and all(r.episodes == 2 for r in reports)
    assert reports[1].rows_total == reports[0].rows_added + reports[1].rows_added
    bundle = load_policy_bundle(tmp_path / "policy")
    assert bundle.action_kind == "servo" and bundle.action_scale_rad == config.scale_rad
    assert [r["index"] for r in bundle.meta["training"]["rounds"]] == [0, 1] and bundle.meta["metrics"]["fit_mse"] == reports[1].loss
    data = load_dataset(tmp_path / "rows.parquet")
    assert data.spec == JointedFeatureSpec(labels="servo_action") and data.spec.label_columns() == ACTION
    assert len(data) == reports[1].rows_total and [r["round"] for r in data.runs] == [0, 0, 1, 1]
    assert [(r["clip"], r["mirrored"]) for r in data.runs] == [("wave", False), ("wave", True)] * 2 and data.meta["scale_rad"] == config.scale_rad


def test_a_run_resumes_from_the_rows_an_earlier_one_wrote(tmp_path):
    config = DistillConfig(rounds=1, epochs=2, hidden=(16,), workers=1, mpc=TINY, segment_seconds=2.0)
    task = TaskConfig(clips=("wave",), mirrors=False, warps=())
    first = distill(tmp_path / "p1", task, config, tmp_path / "r1.parquet")
    more = distill(tmp_path / "p2", task, config, tmp_path / "r2.parquet", resume=tmp_path / "r1.parquet")
    assert [r.index for r in first] == [0] and [r.index for r in more] == [1]
    assert more[0].episodes == 3  # the wave (6 s) from 0, 2 and 4 s
    data = load_dataset(tmp_path / "r2.parquet")
    assert [(r["round"], r["start_s"]) for r in data.runs] == [(0, 0.0), (1, 0.0), (1, 2.0), (1, 4.0)]
    assert len(data) == first[0].rows_added + more[0].rows_added
    with pytest.raises(ValueError, match="scale"):
        distill(tmp_path / "p3", task, replace(config, scale_rad=0.25), resume=tmp_path / "r1.parquet")
    assert distill(tmp_path / "refit", task, replace(config, rounds=0, obs_noise=0.0), resume=tmp_path / "r1.parquet") == []
    assert load_policy_bundle(tmp_path / "refit").meta["training"]["distill"]["obs_noise"] == 0.0  # a refit alone
    cli = subprocess.run(ACTNET + ["distill-jointed", str(tmp_path / "cli"), "--resume", str(tmp_path / "r1.parquet"), "--rounds", "0", "--epochs", "1", "--hidden", "16", "--segment-seconds", "2", "--clip", "wave", "--no-mirrors", "--samples", "8", "--sigma", "0.05", "--nominal", "zero", "--iterations", "3"], capture_output=True, text=True, timeout=300)
    assert cli.returncode == 0, cli.stderr
    assert {k: load_policy_bundle(tmp_path / "cli").meta["training"]["distill"]["mpc"][k] for k in ("samples", "sigma_rad", "nominal", "iterations")} == {"samples": 8, "sigma_rad": 0.05, "nominal": "zero", "iterations": 3}
    with pytest.raises(ValueError, match="only refit"):
        distill(tmp_path / "p4", task, replace(config, rounds=0))


def test_a_distilled_policy_drives_the_servos_over_serve_as_in_process(servo_policy):
    clip, body, ref = wave(1.2)
    here = run_jointed(body, ref, JointedPolicyController(servo_policy))
    with ServerThread(servo_policy, ServerOptions(port=0, deadline_ms=0)) as server:
        there, remote = run_remote_jointed(server.url, body, ref)
        assert remote.action_kind == "servo"
    assert there.num_steps == here.num_steps > 10 and np.abs(there.qpos - here.qpos).max() <= 1e-9


def test_a_client_that_does_not_declare_the_servo_kind_is_refused(servo_policy):
    """A client that names no action kind applies 'pd' actions: it must not get servo offsets."""
    with ServerThread(servo_policy, ServerOptions(port=0)) as server:
        for action in (ACTION, {"columns": ACTION}, {"columns": ACTION, "kinds": ["pd"]}):
            with pytest.raises(ServerError) as info:
                Client(server.url, body="jointed", action=action).close()
            assert info.value.code == P.ErrorCode.LAYOUT_MISMATCH and "action.kind" in str(info.value)
        for action in ({"columns": ACTION, "kind": "servo"}, {"columns": ACTION, "kinds": ["pd", "servo"]}):
            with Client(server.url, body="jointed", action=action) as c:
                assert c.welcome["action"]["kind"] == "servo"


def test_the_cli_refuses_bad_settings_and_a_folder_it_would_overwrite(tmp_path):
    bad = subprocess.run(ACTNET + ["distill-jointed", str(tmp_path / "p"), "--hidden", "64,x"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--hidden" in bad.stderr
    keep = tmp_path / "notes"
    keep.mkdir()
    (keep / "a.txt").write_text("mine")
    refused = subprocess.run(ACTNET + ["distill-jointed", str(keep), "--clip", "wave", "--rounds", "1"], capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2 and "refusing to replace it" in refused.stderr and (keep / "a.txt").read_text() == "mine"


def test_the_label_set_round_trips_and_old_datasets_keep_torques():
    spec = JointedFeatureSpec(labels="servo_action")
    assert JointedFeatureSpec.from_dict(spec.to_dict()) == spec and "labels" not in JointedFeatureSpec().to_dict()
    assert JointedFeatureSpec.from_dict(json.loads(json.dumps({"name": "proprio", "body": "jointed", "version": 1}))).labels == "torque"
    with pytest.raises(ValueError, match="label set"):
        replace(spec, labels="velocities")


SOFT = ServoGains(stiffness_rad=0.2)


def test_softer_servos_reach_the_body_the_expert_the_bundle_and_the_rows(tmp_path, servo_policy):
    """With softer servos the episodes run on a body with them, the expert plans with them,
    and the bundle and the dataset record them; rows labelled on other gains, or a policy
    that drives other gains, are refused."""
    config = DistillConfig(rounds=1, epochs=2, hidden=(16,), workers=1, mpc=TINY, segment_seconds=0.0)
    task = TaskConfig(clips=("wave",), mirrors=False, warps=(), servo=SOFT)
    distill(tmp_path / "soft", task, config, tmp_path / "soft.parquet")
    bundle = load_policy_bundle(tmp_path / "soft")
    assert ServoGains(**bundle.servo) == SOFT and load_dataset(tmp_path / "soft.parquet").meta["servo"] == {"stiffness_rad": 0.2, "damping_s": 0.1}
    assert JointedPolicyController(tmp_path / "soft").gains == SOFT
    with pytest.raises(ValueError, match="labelled on servos"):
        distill(tmp_path / "stiff", replace(task, servo=ServoGains()), config, resume=tmp_path / "soft.parquet")
    clip = load_clip("wave").first_seconds(0.2)
    with pytest.raises(ValueError, match="this distillation's are"):
        label_episode(EpisodeTask(clip, bundle_files(servo_policy), 0.0, 0.0, 0, TINY, 0.1, servo=SOFT))  # the policy's are the default gains
    stiff, soft = [label_episode(EpisodeTask(clip, None, 1.0, 0.0, 0, TINY, 0.1, servo=g)) for g in (ServoGains(), SOFT)]
    assert len(stiff.X) == len(soft.X) and not np.allclose(stiff.X, soft.X, atol=1e-4)  # softer servos: another run


def test_a_dataset_without_recorded_gains_was_labelled_on_the_default_ones(tmp_path):
    config = DistillConfig(rounds=1, epochs=2, hidden=(16,), workers=1, mpc=TINY, segment_seconds=0.0)
    task = TaskConfig(clips=("wave",), mirrors=False, warps=())
    distill(tmp_path / "p", task, config, tmp_path / "r.parquet")
    data = load_dataset(tmp_path / "r.parquet")
    del data.meta["servo"]
    from actnet.data.store import save_dataset

    save_dataset(data, tmp_path / "old.parquet")
    assert [r.index for r in distill(tmp_path / "q", task, replace(config, rounds=0), resume=tmp_path / "old.parquet")] == []
    with pytest.raises(ValueError, match="labelled on servos"):
        distill(tmp_path / "q2", replace(task, servo=SOFT), replace(config, rounds=0), resume=tmp_path / "old.parquet")


def test_simulate_and_evaluate_run_the_servos_at_the_gains_asked_or_the_policys(tmp_path):
    soft = random_servo_policy(tmp_path / "soft", seed=4, gains=SOFT)

    def runs(*args):
        done = subprocess.run(ACTNET + list(args) + ["--seconds", "0.4", "--json"], capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr
        return {(r["controller"], r["assist"]): r for r in map(json.loads, done.stdout.splitlines())}

    (servo,) = runs("simulate", "idle", "--body", "jointed", "--controller", "servo", "--servo-stiffness-rad", "0.2").values()
    (stiff,) = runs("simulate", "idle", "--body", "jointed", "--controller", "servo").values()
    assert servo["servo"]["stiffness_rad"] == 0.2 and stiff["servo"]["stiffness_rad"] == 0.1 and servo["mpjpe_m"] != stiff["mpjpe_m"]
    evaluated = runs("evaluate", "--body", "jointed", str(soft), "idle", "--no-mirror")
    assert evaluated[("servo", "off")]["servo"] == servo["servo"] and evaluated[("servo", "off")]["mpjpe_m"] == servo["mpjpe_m"]  # the references on the policy's servos
    assert evaluated[("inverse-dynamics", "off")]["servo"] is None  # motors
    for args in (["simulate", "idle", "--body", "jointed", "--controller", f"network:{soft}", "--servo-stiffness-rad", "0.1"], ["simulate", "idle", "--servo-stiffness-rad", "0.2"]):
        bad = subprocess.run(ACTNET + args, capture_output=True, text=True, timeout=300)
        assert bad.returncode == 2 and "--servo-stiffness" in bad.stderr, bad.stderr


def test_the_expert_takes_over_where_the_body_strays_and_drives_the_steps_after(servo_policy, tmp_path):
    """HG-DAgger's takeover: with the expert on none of the steps by chance, it drives exactly
    the steps within ``takeover_steps`` of one where the observed Hips were farther than
    ``takeover_m`` from the reference's; with no takeover the policy drives every step."""
    clip, body, ref = wave(1.5, "squat")
    folder = tmp_path / "files"
    folder.mkdir()
    for name, data in bundle_files(servo_policy).items():
        (folder / name).write_bytes(data)

    class Logged(jointed_distill.DAggerController):
        def _taken_over(self, obs):
            took = super()._taken_over(obs)
            self.log.append((np.linalg.norm(obs.qpos[:3] - self.reference.qpos[obs.observed_step, :3]), took))
            return took

    def drive(takeover_m: float) -> Logged:
        controller = Logged(EpisodeTask(clip, bundle_files(servo_policy), 0.0, 0.0, 3, TINY, 0.1, takeover_m=takeover_m, takeover_steps=5), folder)
        controller.log = []
        run_jointed(body, ref, controller)
        return controller

    assert drive(0.0).expert_steps == 0
    strays = drive(0.004)
    distance, took = (np.array(x) for x in zip(*strays.log))
    far = distance > 0.004
    want = np.array([far[max(0, k - 4) : k + 1].any() for k in range(len(far))])
    assert far.any() and not far.all() and np.array_equal(took, want) and strays.expert_steps == took.sum()
    with pytest.raises(ValueError, match="takeover_m >= 0 and takeover_steps >= 1"):
        DistillConfig(takeover_m=-1.0)
