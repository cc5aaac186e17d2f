"""The action decided at the last control step, in the jointed policy's observation, and the
expert's nominals that make its answer depend on it (``--nominal anchored|hold``,
``--previous-action``): the columns, the rows DAgger writes, a bundle that observes it (in
process and over a real socket) and the refusals when the two sides disagree."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import edited_bundle, jointed_clip, random_servo_policy, run_remote_jointed

from actnet.control.jointed_network import JointedPolicyController
from actnet.control.mpc import MPCConfig, SamplingMPC
from actnet.data.jointed_recorder import JointedRecordOptions
from actnet.data.proprio import JointedFeatureSpec
from actnet.nn.bundle import BundleError
from actnet.nn.jointed_distill import DAggerController, DistillConfig, EpisodeTask, bundle_files, distill, label_episode
from actnet.nn.jointed_ppo import TaskConfig
from actnet.nn.policy_bundle import expected_layouts, load_policy_bundle
from actnet.serve import protocol as P
from actnet.serve.client import Client, ServerError
from actnet.serve.remote_jointed import RemoteJointedController
from actnet.serve.server import ServerOptions, ServerThread
from actnet.sim.jointed_loop import run_jointed

TINY = MPCConfig(samples=4, horizon_steps=3, threads=1, effort_cost=0.0, nominal="anchored")
_, PLAIN, ACTION = expected_layouts()
_, WITH_PREVIOUS, _ = expected_layouts(previous_action=True)


def clip_and_body(seconds: float = 1.0):
    return jointed_clip(seconds, "squat")


@pytest.fixture(scope="module")
def previous_policy(tmp_path_factory) -> Path:
    """A servo-offset policy bundle observing its previous action (a small random network)."""
    return random_servo_policy(tmp_path_factory.mktemp("previous") / "policy", seed=2, previous_action=True)


def test_the_columns_end_with_the_previous_action_and_round_trip():
    spec = JointedFeatureSpec(labels="servo_action", previous_action=True)
    assert spec.feature_columns() == PLAIN + ["prev." + c for c in ACTION] == WITH_PREVIOUS and spec.num_features == 188
    assert JointedFeatureSpec.from_dict(json.loads(json.dumps(spec.to_dict()))) == spec
    assert "previous_action" not in JointedFeatureSpec().to_dict() and not JointedFeatureSpec.from_dict({"name": "proprio", "version": 1}).previous_action
    with pytest.raises(ValueError, match="previous_action must be true or false"):
        JointedFeatureSpec.from_dict({"name": "proprio", "version": 1, "previous_action": "yes"})
    assert spec.unit("prev.offset.Spine.x").startswith("the servo-offset action decided")
    with pytest.raises(ValueError, match="records no previous action"):
        JointedRecordOptions(spec=JointedFeatureSpec(previous_action=True))


class NominalWins(SamplingMPC):
    """The expert with every candidate but the nominal (candidate 0) made dear: what it plans
    is its nominal, so the test sees which nominal it built."""

    def _costs(self, states, frames):
        return np.arange(len(states), dtype=float)


@pytest.mark.parametrize("nominal", ["plan", "anchored", "hold"])
def test_each_nominal_starts_where_it_says(nominal):
    _, body, ref = clip_and_body()
    expert = NominalWins(MPCConfig(samples=3, horizon_steps=6, knots=3, sigma_rad=0.0, effort_cost=0.0, threads=1, nominal=nominal))
    expert.reset(body, ref)
    rng = np.random.default_rng(0)
    expert.nominal = rng.normal(0, 0.05, expert.nominal.shape)  # a plan with a shape
    shape = np.einsum("hk,ku->hu", expert.spline, expert.nominal)
    expert.action[:] = rng.normal(0, 0.5, expert.action.shape)  # the action decided at the last step
    applied = expert.action * expert.scale_rad
    frames = np.arange(1, 7) * expert.substeps
    obs = type("Obs", (), {"qpos": body.data.qpos.copy(), "qvel": body.data.qvel.copy(), "live": None})()
    got = expert.plan(obs, frames)
    want = {"plan": shape, "anchored": shape - shape[0] + applied, "hold": np.repeat(applied[None], 6, axis=0)}[nominal]
    assert np.allclose(got, want, atol=1e-12)


def test_dagger_rows_end_with_the_action_decided_at_the_step_before():
    """The expert alone, with noise on its targets: row t's last columns are row t - 1's
    label, its decision without the noise (zero at the first), and the rest is the plain
    observation of the same run."""
    clip, body, ref = clip_and_body()
    rows = label_episode(EpisodeTask(clip, None, 1.0, 0.004, 5, TINY, 0.5, previous_action=True))
    assert rows.X.shape == (len(rows.y), 188) and len(rows.y) > 10 and np.abs(rows.y).max() > 0
    assert np.array_equal(rows.X[0, -37:], np.zeros(37)) and np.allclose(rows.X[1:, -37:], rows.y[:-1], atol=1e-6)
    plain = label_episode(EpisodeTask(clip, None, 1.0, 0.004, 5, TINY, 0.5))
    assert np.array_equal(plain.X, rows.X[:, :-37]) and np.array_equal(plain.y, rows.y)


def test_with_both_driving_the_row_and_the_experts_nominal_take_the_last_decision(previous_policy):
    """The expert and the policy drive alternate steps at random: each row ends with the
    decision of the step before, whoever made it, and the expert starts from it too."""
    clip, body, ref = clip_and_body()
    controller = DAggerController(EpisodeTask(clip, None, 0.5, 0.004, 7, TINY, 0.1, previous_action=True), previous_policy)
    starts, decisions = [], []
    expert_decide, decide = controller.expert.decide, controller.decide

    def expert_spy(obs):
        starts.append((controller.expert.action.copy(), controller.decided.copy()))
        expert_decide(obs)

    def spy(obs):
        decide(obs)
        decisions.append(controller.decided.copy())

    controller.expert.decide, controller.decide = expert_spy, spy
    run_jointed(body, ref, controller)
    X, y, decided = np.array(controller.rows_X), np.array(controller.rows_y), np.array(decisions)
    by_expert = np.all(decided == y, axis=1)
    assert 5 < by_expert.sum() < len(y) - 5  # both drove
    assert np.array_equal(X[0, -37:], np.zeros(37)) and np.allclose(X[1:, -37:], decided[:-1], atol=1e-6)
    assert all(np.array_equal(a, d) for a, d in starts)


def test_a_client_of_an_older_server_connects_with_the_plain_layout(monkeypatch, previous_policy, tmp_path):
    """A server from before ``column_sets`` compares it as any other field and refuses it: the
    client then declares the 151 columns alone (served there: the policy of an older actnet
    observes no previous action)."""
    from actnet.serve import server as server_module

    monkeypatch.setattr(server_module, "_check_column_sets", lambda want, mine: want)
    plain = random_servo_policy(tmp_path / "plain", seed=3)
    with ServerThread(plain, ServerOptions(port=0)) as s:
        remote = RemoteJointedController(s.url, pace=False)
        assert not remote.previous_action and remote.client.welcome["observation"]["columns"] == PLAIN
        remote.close()
    with ServerThread(previous_policy, ServerOptions(port=0)) as s:
        with pytest.raises(ServerError) as info:
            RemoteJointedController(s.url)
    assert info.value.code == P.ErrorCode.LAYOUT_MISMATCH and "151 columns" in str(info.value)


def test_a_policy_observes_the_action_it_decided_last(previous_policy):
    clip, body, ref = clip_and_body()

    class Recording(JointedPolicyController):
        def decide(self, obs):
            self.seen.append(self.policy_observation(obs)[0])
            super().decide(obs)
            self.taken.append(self.action.copy())

    policy = Recording(previous_policy)
    policy.seen, policy.taken = [], []
    traj = run_jointed(body, ref, policy)
    seen, taken = np.array(policy.seen), np.array(policy.taken)
    assert policy.previous_action and load_policy_bundle(previous_policy).num_observations == 188
    assert traj.num_steps > 10 and np.abs(taken).max() > 0.05
    assert np.array_equal(seen[0, -37:], np.zeros(37)) and np.allclose(seen[1:, -37:], taken[:-1], atol=1e-6)
    rows = label_episode(EpisodeTask(clip, bundle_files(previous_policy), 0.0, 0.0, 3, TINY, 0.1, previous_action=True))
    assert np.allclose(rows.X, seen[: len(rows.X)], atol=1e-5)  # DAgger, the policy driving, observes as the policy does
    with pytest.raises(ValueError, match="ends with the previous action; this distillation.s does not"):
        label_episode(EpisodeTask(clip, bundle_files(previous_policy), 0.0, 0.0, 3, TINY, 0.1))


def test_served_it_takes_the_in_process_steps_and_a_client_without_it_is_refused(previous_policy):
    _, body, ref = clip_and_body(1.2)
    here = run_jointed(body, ref, JointedPolicyController(previous_policy))
    with ServerThread(previous_policy, ServerOptions(port=0, deadline_ms=0)) as server:
        there, remote = run_remote_jointed(server.url, body, ref)
        assert remote.previous_action and remote.client.welcome["observation"]["previous_action"] is True
        kinds = {"columns": ACTION, "kinds": ["servo"]}
        for observation, code, says in (
            (PLAIN, P.ErrorCode.LAYOUT_MISMATCH, "151 columns"),
            ({"column_sets": [PLAIN]}, P.ErrorCode.LAYOUT_MISMATCH, "none of the 1 the client computes"),
            ({"column_sets": "all"}, P.ErrorCode.BAD_HELLO, "column_sets must be"),
        ):
            with pytest.raises(ServerError) as info:
                Client(server.url, body="jointed", observation=observation, action=kinds).close()
            assert info.value.code == code and says in str(info.value)
    assert there.num_steps == here.num_steps > 10 and np.abs(there.qpos - here.qpos).max() <= 1e-9


def test_a_bundle_says_it_in_its_observation_and_is_checked(previous_policy, tmp_path):
    for value, says in (("yes", "observation.previous_action': must be true or false"), (False, r"observation.shape.*\(observation.previous_action is false, observation.lookahead \[\]\)")):
        other = edited_bundle(previous_policy, tmp_path / f"bad_{value}", "observation.previous_action", value)
        with pytest.raises(BundleError, match=says):
            load_policy_bundle(other)
        served = "must be true or false" if value == "yes" else "is false, but the observation's columns end with prev"
        with pytest.raises(BundleError, match=served):  # a server, which does not know the body, checks the flag too
            load_policy_bundle(other, check_body=False)


def test_a_distillation_resumes_only_from_rows_that_observe_as_it_does(tmp_path):
    config = DistillConfig(rounds=1, epochs=2, hidden=(16,), workers=1, mpc=TINY, segment_seconds=0.0, previous_action=True)
    task = TaskConfig(clips=("wave",), mirrors=False, warps=())
    distill(tmp_path / "p", task, config, tmp_path / "rows.parquet")
    assert load_policy_bundle(tmp_path / "p").previous_action
    with pytest.raises(ValueError, match="do not"):
        distill(tmp_path / "q", task, replace(config, previous_action=False), resume=tmp_path / "rows.parquet")
