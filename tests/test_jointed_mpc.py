"""The jointed body's expert: predictive sampling on the servos (``--controller mpc``). With
no perturbation it is the servos on the reference, step for step; with its defaults it keeps
up a clip the servos alone fall on, with no assist."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from actnet.control.jointed_network import ServoReferenceController
from actnet.control.mpc import MPCConfig, SamplingMPC, _spline_weights
from actnet.motion.library import load_clip
from actnet.sim.joint_space import joint_reference
from actnet.sim.jointed_body import build_jointed
from actnet.sim.jointed_loop import run_jointed
from actnet.sim.servo import ServoGains

ACTNET = [str(Path(sys.executable).with_name("actnet"))]


def squat(seconds: float):
    clip = load_clip("squat").first_seconds(seconds)
    body = build_jointed(clip.rig, servo=ServoGains())
    return body, joint_reference(clip, body)


def observed_at(reference, qpos, qvel):
    """The planner's view of the body at the reference's first frame, without a live MjData."""
    from actnet.sim.jointed_loop import JointObservation

    obs = JointObservation()
    obs.reference, obs.step, obs.observed_step, obs.live = reference, 0, 0, None
    obs.qpos, obs.qvel = qpos, qvel
    return obs


def test_unperturbed_it_is_the_servos_on_the_reference():
    body, reference = squat(1.0)
    servos = run_jointed(body, reference, ServoReferenceController())
    mpc = run_jointed(body, reference, SamplingMPC(MPCConfig(samples=2, sigma_rad=0.0, horizon_steps=3, threads=1)))
    assert mpc.num_steps == servos.num_steps and np.abs(mpc.qpos - servos.qpos).max() == 0.0


def test_its_effort_cost_holds_the_plans_to_the_reference():
    """Offsets cost effort: at a prohibitive cost the zero plan always wins (the servos on the
    reference, step for step); at the default the offsets are smaller than with none."""
    body, reference = squat(1.0)
    servos = run_jointed(body, reference, ServoReferenceController())
    held = run_jointed(body, reference, SamplingMPC(MPCConfig(samples=4, horizon_steps=3, threads=1, effort_cost=1e9)))
    assert np.abs(held.qpos - servos.qpos).max() == 0.0
    rms = {}
    for cost in (0.0, MPCConfig().effort_cost):
        taken = []
        planner = SamplingMPC(MPCConfig(samples=8, horizon_steps=5, threads=1, effort_cost=cost))
        planner.decide = _recording(planner, taken)
        run_jointed(body, reference, planner)
        rms[cost] = float(np.sqrt(np.mean(np.square(taken))))
    assert MPCConfig().effort_cost > 0 and 0 < rms[MPCConfig().effort_cost] < rms[0.0]


def _recording(planner, taken):
    plain = planner.decide

    def decide(obs):
        plain(obs)
        taken.append(planner.action.copy())

    return decide


def test_an_elite_plan_is_the_mean_of_the_cheapest_candidates():
    """With ``elite`` k the plan is the mean of the k cheapest candidates' offsets (the same
    candidates as predictive sampling draws, same seed); k must lie in [1, samples]."""
    body, reference = squat(0.2)
    traj = run_jointed(body, reference, ServoReferenceController())
    obs = observed_at(reference, traj.qpos[0], traj.qvel[0])
    frames = np.arange(1, 6) * 4
    plans, costs = {}, {}
    for k in (1, 3):
        planner = SamplingMPC(MPCConfig(samples=6, horizon_steps=5, threads=1, elite=k))
        planner.reset(body, reference)
        candidates = []
        original = planner._costs

        def costs_of(states, frames, planner=planner, original=original, candidates=candidates):
            cost = original(states, frames)
            candidates.append(cost)
            return cost

        planner._costs = costs_of
        plans[k], costs[k] = planner.plan(obs, frames), candidates[0]
    assert np.array_equal(costs[1], costs[3])  # the same candidates
    c = MPCConfig(samples=6, horizon_steps=5)
    knots = np.zeros((c.samples, c.knots, body.model.nu))  # the first nominal: zero
    knots[2:] += c.sigma_rad * np.random.default_rng(c.seed).standard_normal(knots[2:].shape)
    candidates = np.einsum("hk,nku->nhu", _spline_weights(c.knots, c.horizon_steps), knots)
    total = costs[1] + c.effort_cost * np.mean(candidates**2, axis=2).sum(axis=1)  # tracking + effort
    order = np.argsort(total, kind="stable")
    np.testing.assert_array_equal(plans[1], candidates[order[0]])
    np.testing.assert_allclose(plans[3], candidates[order[:3]].mean(axis=0), rtol=0, atol=1e-15)
    assert not np.allclose(plans[1], plans[3])
    for bad in (0, 7):
        with pytest.raises(ValueError, match="elite"):
            MPCConfig(samples=6, elite=bad)


def test_it_keeps_up_the_squat_the_servos_alone_fall_on():
    body, reference = squat(2.4)
    servos = run_jointed(body, reference, ServoReferenceController())
    planner = SamplingMPC()
    mpc = run_jointed(body, reference, planner)
    assert servos.fell_step is not None and servos.fell_step * servos.dt < 2.0  # the servos fall at 1.76 s
    assert mpc.fell_step is None and mpc.num_steps * mpc.dt > 2.3  # the whole 2.4 s, no assist
    assert len(planner.costs) == mpc.num_steps and np.isfinite(planner.costs).all()


def test_the_spline_passes_through_its_knots():
    w = _spline_weights(3, 25)
    assert w.shape == (25, 3) and np.allclose(w.sum(axis=1), 1.0)
    assert np.array_equal(w[0], [1, 0, 0]) and np.array_equal(w[12], [0, 1, 0]) and np.array_equal(w[24], [0, 0, 1])
    with pytest.raises(ValueError, match="samples >= 2"):
        MPCConfig(samples=1)


def test_simulate_runs_it_and_refuses_the_assist():
    args = ["simulate", "idle", "--body", "jointed", "--controller", "mpc", "--seconds", "0.3", "--json"]
    proc = subprocess.run(ACTNET + args, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    (run,) = [json.loads(x) for x in proc.stdout.splitlines() if x.startswith("{")]
    assert run["controller"] == "mpc" and run["assist"] == "off" and not run["fell"] and run["mpjpe_m"] < 0.05
    bad = subprocess.run(ACTNET + args + ["--assist", "unlimited"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--assist off" in bad.stderr
    for spec in ("mpc:1", "mpc:many"):
        bad = subprocess.run(ACTNET + args[:4] + ["--controller", spec], capture_output=True, text=True, timeout=120)
        assert bad.returncode == 2 and f"{spec}: mpc:N takes N, the expert's candidate plans per control step" in bad.stderr


def test_the_expert_plans_with_as_many_candidates_as_its_spec_names():
    from actnet.cli.jointed import jointed_controller
    from actnet.sim.jointed_loop import Assist

    expert = jointed_controller("mpc:5", Assist(0.0))
    assert expert.config.samples == 5 and expert.name == "mpc:5" and jointed_controller("mpc", Assist(0.0)).name == "mpc"
    body, reference = squat(0.1)
    traj = run_jointed(body, reference, expert)
    assert traj.controller == "mpc:5" and traj.num_steps > 0


def test_evaluate_puts_the_expert_beside_the_references():
    proc = subprocess.run(ACTNET + ["evaluate", "--body", "jointed", "idle", "--seconds", "0.2", "--no-mirror", "--expert", "--expert-samples", "4", "--json"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert [json.loads(x)["controller"] for x in proc.stdout.splitlines() if x.startswith("{")][:2] == ["mpc:4", "inverse-dynamics"]
    free = subprocess.run(ACTNET + ["evaluate", "idle", "--expert"], capture_output=True, text=True, timeout=120)
    assert free.returncode == 2 and "--body jointed" in free.stderr
    alone = subprocess.run(ACTNET + ["evaluate", "--body", "jointed", "idle", "--expert-samples", "4"], capture_output=True, text=True, timeout=120)
    assert alone.returncode == 2 and "--expert-samples sets the expert's candidate plans: give --expert too" in alone.stderr


def test_rollout_noise_is_one_disturbance_for_every_candidate():
    """With ``rollout_noise_rad`` every candidate's rolled-out targets carry the same noise,
    held over each control step: two candidates' controls differ by their plans alone."""
    body, reference = squat(0.2)
    obs = observed_at(reference, reference.qpos[0].copy(), reference.qvel[0].copy())
    frames = np.arange(1, 6) * 4
    sent = {}
    for noise in (0.0, 0.01):
        planner = SamplingMPC(MPCConfig(samples=4, horizon_steps=5, threads=1, rollout_noise_rad=noise))
        planner.reset(body, reference)
        rollouts = planner._rollouts
        planner._rollouts = lambda obs, ctrl, rollouts=rollouts, noise=noise: (sent.__setitem__(noise, ctrl.copy()), rollouts(obs, ctrl))[1]
        plan = planner.plan(obs, frames)
        quiet_targets = sent[0.0][:, ::4]  # (N, H, nu): the candidates without noise (the same samples in both runs)
        assert any(np.allclose(plan + planner.reference_ctrl[frames], row, atol=1e-12) for row in quiet_targets)  # the plan is one, free of the noise
    quiet, noisy = sent[0.0], sent[0.01]
    assert noisy.shape == quiet.shape == (4, 5 * 4, body.model.nu)
    disturbance = noisy - quiet  # the same samples (drawn before the noise), so the plans cancel
    assert np.allclose(disturbance, disturbance[:1], atol=1e-12)  # one draw for all candidates
    assert np.allclose(disturbance[:, ::4], disturbance[:, 3::4], atol=1e-12)  # held over a control step
    assert 0.005 < float(np.std(disturbance)) < 0.02
    with pytest.raises(ValueError, match="rollout_noise_rad"):
        MPCConfig(rollout_noise_rad=-0.1)


def test_rounds_refine_the_plan_within_a_step_and_the_zero_nominal_carries_nothing():
    """With ``iterations`` 2 the second round's candidates are the first round's best and its
    perturbations at half the size, so the step's plan costs no more than the first round's
    best; with ``nominal="zero"`` each step starts again from the servos on the reference."""
    body, reference = squat(0.2)
    obs = observed_at(reference, reference.qpos[0].copy(), reference.qvel[0].copy())
    frames = np.arange(1, 6) * 4
    planner = SamplingMPC(MPCConfig(samples=6, horizon_steps=5, threads=1, iterations=2, nominal="zero", rollout_noise_rad=0.01))
    planner.reset(body, reference)
    rounds = []
    plan_costs = planner._plan_costs
    planner._plan_costs = lambda obs, frames, plans, disturbance: (rounds.append((plans.copy(), c := plan_costs(obs, frames, plans, disturbance), disturbance)), c)[1]
    plan = planner.plan(obs, frames)
    assert len(rounds) == 2
    (first, cost1, noise1), (second, cost2, noise2) = rounds
    assert noise1.shape == (5, body.model.nu) and noise2 is noise1  # one disturbance for every round
    assert np.abs(first[0]).max() == 0.0 and np.abs(first[1]).max() == 0.0  # the zero nominal and the servos
    np.testing.assert_allclose(second[0], first[np.argmin(cost1)], rtol=0, atol=1e-12)  # round 2 starts at round 1's best
    spread = float(np.std(second[2:] - second[0])) / float(np.std(first[2:] - first[0]))
    assert 0.3 < spread < 0.7  # half the perturbation (0.5), up to the draw
    assert cost2.min() <= cost1.min()
    np.testing.assert_array_equal(plan, second[np.argmin(cost2)])
    planner.nominal[:] = 0.1  # whatever the last step kept,
    planner.plan(obs, frames)
    assert np.abs(rounds[2][0][0]).max() == 0.0  # the next step's nominal is zero again
    elite = SamplingMPC(MPCConfig(samples=6, horizon_steps=5, threads=1, iterations=2, elite=3))
    elite.reset(body, reference)
    seen = []
    elite_costs = elite._plan_costs
    elite._plan_costs = lambda obs, frames, plans, disturbance: (seen.append((plans.copy(), c := elite_costs(obs, frames, plans, disturbance))), c)[1]
    elite.plan(obs, frames)
    (first, cost1), (second, _) = seen
    np.testing.assert_allclose(second[0], first[np.argsort(cost1, kind="stable")[:3]].mean(axis=0), rtol=0, atol=1e-12)  # the elite's mean
    with pytest.raises(ValueError, match="iterations"):
        MPCConfig(iterations=0)
