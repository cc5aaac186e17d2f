"""The motion coming, in the jointed policy's observation (``lookahead``, ``ahead<a>.*``): the
columns and their frame, what a policy, DAgger's rows and JointedTrack-v0 observe, a bundle
that looks ahead (in process and over a real socket) and the refusals when two sides differ."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import edited_bundle, jointed_clip, random_servo_policy, run_remote_jointed

from actnet import transforms as tf
from actnet.control.jointed_network import JointedPolicyController
from actnet.control.mpc import MPCConfig
from actnet.data.proprio import JointedFeatureSpec, ahead_features
from actnet.envs.jointed_track import JointedTrackEnv
from actnet.nn.bundle import BundleError
from actnet.nn.jointed_distill import DistillConfig, EpisodeTask, bundle_files, distill, label_episode
from actnet.nn.jointed_ppo import TaskConfig
from actnet.nn.policy_bundle import expected_layouts, load_policy_bundle
from actnet.serve.server import ServerOptions, ServerThread
from actnet.sim.jointed_loop import run_jointed

AHEAD = (3, 10)
TINY = MPCConfig(samples=4, horizon_steps=3, threads=1, effort_cost=0.0)
_, PLAIN, ACTION = expected_layouts()


@pytest.fixture(scope="module")
def ahead_policy(tmp_path_factory) -> Path:
    """A servo-offset policy bundle looking 3 and 10 control steps ahead (a small random network)."""
    return random_servo_policy(tmp_path_factory.mktemp("ahead") / "policy", seed=4, lookahead=AHEAD)


def test_the_columns_follow_the_target_and_round_trip():
    spec = JointedFeatureSpec(labels="servo_action", previous_action=True, lookahead=AHEAD)
    columns = spec.feature_columns()
    frame = [c.removeprefix("target.") for c in PLAIN if c.startswith("target.")]
    assert columns[: len(PLAIN)] == PLAIN and columns[-37:] == ["prev." + c for c in ACTION]
    assert columns[len(PLAIN) : -37] == [f"ahead{a}.{c}" for a in AHEAD for c in frame] and spec.num_features == 151 + 2 * 55 + 37
    assert JointedFeatureSpec.from_dict(json.loads(json.dumps(spec.to_dict()))) == spec
    assert "lookahead" not in JointedFeatureSpec().to_dict()
    assert spec.unit("ahead10.root.pos.x") == "m, the target's heading frame" and spec.unit("ahead3.q.LeftLeg.angle").startswith("quaternion (ball) or rad")
    for bad, says in (((1,), "at least 2"), ((10, 3), "must increase"), ((3, 3), "must increase"), ("3", "a list of control steps"), ((2.5,), "whole number")):
        with pytest.raises(ValueError, match=says):
            JointedFeatureSpec(lookahead=bad)


def test_the_frames_ahead_are_seen_from_the_target_whatever_the_world_frame():
    """Turned about z and moved, a reference gives the same columns; the target against itself
    is at zero and unturned; the joints are the frame's own."""
    _, _, ref = jointed_clip(1.0, "walk")
    target, ahead = ref.qpos[[8, 40]], np.stack([ref.qpos[[20, 52]], ref.qpos[[48, 80]]], axis=1)  # (2, nq), (2, 2, nq)
    features = ahead_features(target, ahead)
    turn = tf.axis_angle_quat("Z", np.array(1.1))

    def moved(q):
        out = q.copy()
        out[..., :3] = tf.quat_rotate(turn, q[..., :3]) + np.array([3.0, -2.0, 0.0])
        out[..., 3:7] = tf.quat_mul(turn, q[..., 3:7])
        return out

    assert features.shape == (2, 110) and np.allclose(ahead_features(moved(target), moved(ahead)), features, atol=1e-9)
    itself = ahead_features(target, target[:, None])
    assert np.allclose(itself[:, 48:51], 0.0) and np.allclose(np.abs(itself[:, 51]), 1.0)
    assert np.allclose(np.abs(features[0, :4]), np.abs(ahead[0, 0, 7:11]))  # Spine's quaternion, either sign
    assert np.abs(features[1, 55 + 48 : 55 + 51]).max() > 0.01  # the walk moves on in 10 steps


def test_a_policy_observes_the_reference_ahead_and_the_last_frame_past_its_end(ahead_policy):
    clip, body, ref = jointed_clip(1.0, "squat")

    class Recording(JointedPolicyController):
        def decide(self, obs):
            self.seen.append((obs.observed_step, self.policy_observation(obs)[0]))
            super().decide(obs)

    policy = Recording(ahead_policy)
    policy.seen = []
    run_jointed(body, ref, policy)
    assert policy.lookahead == AHEAD and load_policy_bundle(ahead_policy).num_observations == 261
    last, sub = ref.num_frames - 1, policy.substeps
    for step, seen in policy.seen[:: max(1, len(policy.seen) // 8)] + [policy.seen[-1]]:
        frames = ref.qpos[[min(step + a * sub, last) for a in AHEAD]]
        assert np.allclose(seen[151:261], ahead_features(ref.qpos[min(step + sub, last)], frames[None])[0], atol=1e-5)
    assert min(policy.seen[-1][0] + 10 * sub, last) == last  # the run's end looks past the clip
    rows = label_episode(EpisodeTask(clip, bundle_files(ahead_policy), 0.0, 0.0, 3, TINY, 0.1, lookahead=AHEAD))
    assert np.allclose(rows.X, np.array([s for _, s in policy.seen])[: len(rows.X)], atol=1e-5)  # DAgger observes as the policy does
    with pytest.raises(ValueError, match=r"looks ahead \[3, 10\] control steps; this distillation's rows \[\]"):
        label_episode(EpisodeTask(clip, bundle_files(ahead_policy), 0.0, 0.0, 3, TINY, 0.1))


def test_jointed_track_observes_as_the_policy_does(ahead_policy):
    """Stepped to the clip's end (the servos on the reference), the environment's observation
    at every step is the one the policy computes for that state (the lookahead past the clip's
    end included)."""
    clip, _, _ = jointed_clip(1.0, "wave")
    env = JointedTrackEnv([clip], action="servo", lookahead=AHEAD)
    obs, _ = env.reset(seed=0, options={"from_start": True})
    assert env.observation_space.shape == (261,) and obs.shape == (261,)
    policy = JointedPolicyController(ahead_policy)
    policy.reset(env.body, env.reference)
    compared = 0
    done = False
    while not done:
        state = _Observed(env)
        assert np.allclose(obs, policy.policy_observation(state)[0], atol=1e-5)
        compared += 1
        obs, _, fell, truncated, _ = env.step(np.zeros(env.action_space.shape, np.float32))
        done = fell or truncated
    assert compared > 10 and env._frame() + 10 * env._substeps > env.reference.num_frames - 1  # it looked past the end
    with pytest.raises(ValueError, match="at least 2"):
        JointedTrackEnv([clip], action="servo", lookahead=(1,))


class _Observed:
    """The environment's present state as a :class:`~actnet.sim.jointed_loop.JointObservation` holds it."""

    def __init__(self, env) -> None:
        self.step = self.observed_step = env._frame()
        self.qpos, self.qvel = env.body.data.qpos.copy(), env.body.data.qvel.copy()


def test_served_it_takes_the_in_process_steps(ahead_policy):
    _, body, ref = jointed_clip(1.2, "squat")
    here = run_jointed(body, ref, JointedPolicyController(ahead_policy))
    with ServerThread(ahead_policy, ServerOptions(port=0, deadline_ms=0)) as server:
        there, remote = run_remote_jointed(server.url, body, ref)
    assert remote.lookahead == AHEAD and not remote.previous_action
    assert there.num_steps == here.num_steps > 10 and np.abs(there.qpos - here.qpos).max() <= 1e-9


def test_a_bundle_says_it_in_its_observation_and_is_checked(ahead_policy, tmp_path):
    for value, says in (([1, 5], "observation.lookahead': lookahead: each entry"), ([3, 11], r"observation.columns.*ahead11"), ([], r"observation.shape")):
        other = edited_bundle(ahead_policy, tmp_path / f"bad_{len(value)}_{value[-1] if value else 0}", "observation.lookahead", value)
        with pytest.raises(BundleError, match=says):
            load_policy_bundle(other)
        if value and value[0] >= 2:  # a server, which does not know the body, checks the steps against the columns
            with pytest.raises(BundleError, match=r"observation.lookahead.*look ahead \[3, 10\] control steps"):
                load_policy_bundle(other, check_body=False)


def test_a_distillation_resumes_only_from_rows_that_look_as_far_ahead(tmp_path):
    config = DistillConfig(rounds=1, epochs=2, hidden=(16,), workers=1, mpc=TINY, segment_seconds=0.0, lookahead=AHEAD)
    task = TaskConfig(clips=("wave",), mirrors=False, warps=())
    distill(tmp_path / "p", task, config, tmp_path / "rows.parquet")
    assert load_policy_bundle(tmp_path / "p").lookahead == AHEAD
    with pytest.raises(ValueError, match=r"look ahead \[3, 10\] control steps; this distillation's \[\]"):
        distill(tmp_path / "q", task, replace(config, lookahead=()), resume=tmp_path / "rows.parquet")
    with pytest.raises(ValueError, match="at least 2"):
        DistillConfig(lookahead=(0,))
