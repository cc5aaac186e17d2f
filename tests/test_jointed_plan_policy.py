"""tools/jointed_plan_policy.py: the expert labelling from the plan carried at each step, and a
policy that carries its plan. Where the expert drives, the rows are its own run's plans; a
policy whose correction is zero carries the zero plan, which is the servos on the reference."""

from __future__ import annotations

import importlib.util
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from actnet.control.jointed_network import ServoReferenceController
from actnet.control.mpc import MPCConfig, SamplingMPC
from actnet.data.proprio import JointedFeatureSpec
from actnet.motion.library import load_clip
from actnet.sim.joint_space import joint_reference
from actnet.sim.jointed_body import build_jointed
from actnet.sim.jointed_loop import run_jointed
from actnet.sim.servo import PD_ACTION_RAD, ServoGains


def _load_tool():
    spec = importlib.util.spec_from_file_location("jointed_plan_policy", Path(__file__).resolve().parents[1] / "tools" / "jointed_plan_policy.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


plan_policy = _load_tool()

CONFIG = MPCConfig(samples=8, threads=1, seed=3)
GAINS = ServoGains(stiffness_rad=0.2)


def squat(seconds: float):
    clip = load_clip("squat").first_seconds(seconds)
    body = build_jointed(clip.rig, servo=GAINS)
    return body, joint_reference(clip, body)


def zero_net(inputs: int, outputs: int) -> "plan_policy.MLP":
    return plan_policy.MLP([np.zeros((inputs, outputs), np.float32)], [np.zeros(outputs, np.float32)], np.zeros(inputs, np.float32), np.ones(inputs, np.float32))


def test_the_expert_driving_labels_its_own_plans():
    """With the expert on every step and no noise, the run is the expert's own (same draws);
    each row's carried plan is the last row's label moved on one control step."""
    body, ref = squat(0.4)
    controller = plan_policy.PlanDAgger(CONFIG, GAINS, None, 1.0, 0.0, seed=5)
    traj = run_jointed(body, ref, controller)
    expert = SamplingMPC(replace(CONFIG, seed=plan_policy.episode_seeds(5)[0]), GAINS)
    expert.scale_rad = PD_ACTION_RAD
    body2, ref2 = squat(0.4)
    traj2 = run_jointed(body2, ref2, expert)
    np.testing.assert_array_equal(traj.qpos, traj2.qpos)
    labels = np.asarray(controller.rows_label).reshape(len(controller.rows_label), CONFIG.knots, -1)
    carried = np.asarray(controller.rows_carried).reshape(labels.shape)
    assert np.all(carried[0] == 0.0) and np.any(carried[1:] != 0.0)
    assert np.any(labels != carried)  # the expert corrected the plan it carried
    assert len(labels) == traj.num_steps
    spline = plan_policy._spline_weights(CONFIG.knots, CONFIG.horizon_steps)
    for k in range(len(labels) - 1):
        moved = plan_policy._shifted_knots(spline @ labels[k], CONFIG.knots)
        np.testing.assert_allclose(carried[k + 1], moved, atol=1e-6)


def test_a_zero_correction_carries_the_zero_plan_as_the_servos_do():
    body, ref = squat(0.6)
    nu, knots = body.model.nu, CONFIG.knots
    obs_width = JointedFeatureSpec().num_features
    policy = plan_policy.Policy(zero_net(obs_width + knots * nu, knots * nu), carries=True)
    controller = plan_policy.PlanDAgger(CONFIG, GAINS, policy, 0.0, 0.0, seed=0, label=False)
    traj = run_jointed(body, ref, controller)
    body2, ref2 = squat(0.6)
    traj2 = run_jointed(body2, ref2, ServoReferenceController(GAINS, PD_ACTION_RAD))
    np.testing.assert_array_equal(traj.qpos, traj2.qpos)
    assert np.all(controller.carried == 0.0) and not controller.rows_obs  # nothing planned, nothing labelled


class NominalSeen(SamplingMPC):
    """The expert, keeping the nominal each plan starts from (rad)."""

    def plan(self, obs, frames):
        self.seen.append(self.nominal.copy())
        return super().plan(obs, frames)


def test_the_expert_labels_from_the_policys_carried_plan():
    """A policy that adds a constant to its carried plan drives. Every plan the expert labels
    with starts from the plan carried into that step, and each step's carried plan is the
    last one plus the constant, clipped, moved on one step (action units)."""
    body, ref = squat(0.4)
    nu, knots = body.model.nu, CONFIG.knots
    width = JointedFeatureSpec().num_features + knots * nu
    bias = np.random.default_rng(0).uniform(-0.3, 0.3, knots * nu).astype(np.float32)
    net = zero_net(width, knots * nu)
    net.biases[0] = bias
    controller = plan_policy.PlanDAgger(CONFIG, GAINS, plan_policy.Policy(net, carries=True), 0.0, 0.0, seed=1)
    controller.expert = NominalSeen(CONFIG, GAINS)
    controller.expert.scale_rad, controller.expert.seen = PD_ACTION_RAD, []
    run_jointed(body, ref, controller)
    carried = np.asarray(controller.rows_carried).reshape(-1, knots, nu)
    assert len(carried) >= 10 and np.any(carried != 0.0)
    np.testing.assert_allclose(np.asarray(controller.expert.seen) / PD_ACTION_RAD, carried, atol=1e-6)
    spline = plan_policy._spline_weights(knots, CONFIG.horizon_steps)
    for k in range(len(carried) - 1):
        moved = plan_policy._shifted_knots(spline @ np.clip(carried[k] + bias.reshape(knots, nu), -1, 1), knots)
        np.testing.assert_allclose(carried[k + 1], moved, atol=1e-5)


def test_a_second_draw_labels_the_same_rows_differently():
    """--agreement: the second expert plans from the same state and carried plan with its own
    draws; the first's run is unchanged by it."""
    body, ref = squat(0.5)
    with_second = plan_policy.PlanDAgger(CONFIG, GAINS, None, 1.0, 0.0, seed=2, second_label=True)
    traj = run_jointed(body, ref, with_second)
    body2, ref2 = squat(0.5)
    alone = plan_policy.PlanDAgger(CONFIG, GAINS, None, 1.0, 0.0, seed=2)
    traj2 = run_jointed(body2, ref2, alone)
    np.testing.assert_array_equal(traj.qpos, traj2.qpos)
    np.testing.assert_array_equal(np.asarray(with_second.rows_label), np.asarray(alone.rows_label))
    assert len(with_second.rows_second) == len(with_second.rows_label)
    assert np.any(np.asarray(with_second.rows_second) != np.asarray(with_second.rows_label))
