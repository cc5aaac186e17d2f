"""Contact-aware inverse dynamics (:mod:`actnet.control.contact`): the jointed body on its
floor with no assist, carried by the contact forces the controller plans."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from actnet.control.contact import ContactInverseDynamicsController, reference_stance
from actnet.control.jointed import StablePDController, reference_controller
from actnet.control.predicted import PredictedStateController
from actnet.data.jointed_recorder import JointedRecordOptions
from actnet.motion.library import load_clip
from actnet.sim.dome import ColliderDome, DomeOptions
from actnet.sim.joint_space import joint_reference
from actnet.sim.jointed_body import build_jointed
from actnet.sim.jointed_loop import Assist, JointObservation, run_jointed
from actnet.sim.jointed_metrics import summarize_jointed

ACTNET = [str(Path(sys.executable).with_name("actnet"))]


def reference_of(spec: str, seconds: float, dome: DomeOptions | None = None):
    clip = load_clip(spec).first_seconds(seconds)
    body = build_jointed(clip.rig, extra_worldbody=dome.xml() if dome else "")
    return body, joint_reference(clip, body)


@pytest.mark.parametrize("spec", ["squat", "reach_left", "punch"])
def test_it_keeps_the_body_up_without_assist_where_pd_falls(spec):
    body, ref = reference_of(spec, 4.0)
    held = run_jointed(body, ref, ContactInverseDynamicsController(), assist=Assist(0.0))
    s = summarize_jointed(held)
    assert not s["fell"] and not s["diverged"] and s["seconds"] > 3.9, s
    assert s["mpjpe_m"] < 0.025, s
    assert s["assist_impulse_ns"] == 0.0 and np.all(held.assist_wrench == 0.0)  # nothing from outside the body
    assert np.all(np.abs(held.torque) <= body.torque_limit + 1e-9)
    assert held.foot_contact.all(axis=1).mean() > 0.9  # it stands on its feet
    pd = summarize_jointed(run_jointed(body, ref, StablePDController(root=False), assist=Assist(0.0)))
    assert pd["fell"], pd  # the same clip without a balancing plan


def test_its_plan_is_what_the_floor_does():
    """One physics step from a settled stance: the plan's contact forces carry the body's
    weight, and the joint torques it returns, applied, give the root about the acceleration
    the plan expects of those forces (no assist; a plan counting on forces the floor does not
    give would be off by the order of g, 9.8 m/s^2)."""
    body, ref = reference_of("squat", 2.0)
    controller = ContactInverseDynamicsController()
    controller.reset(body, ref)
    m, d = body.model, body.data
    k = 200
    d.qpos[: body.nq], d.qvel[: body.nv] = ref.qpos[k], ref.qvel[k]
    mujoco.mj_forward(m, d)
    for step in range(k, k + 20):  # let the contacts settle under the controller
        mujoco.mj_step1(m, d)
        torque, assist = np.zeros(body.nv - 6), np.ones(6)
        controller.act(_observation(step, d, ref), torque, assist)
        assert np.all(assist == 0.0)
        d.qfrc_applied[6 : body.nv] = np.clip(torque, -body.torque_limit, body.torque_limit)
        mujoco.mj_step2(m, d)
    assert d.ncon >= 2
    mujoco.mj_step1(m, d)
    planned = {}
    original = controller._plan
    controller._plan = lambda *a: planned.setdefault("plan", original(*a))
    torque = np.zeros(body.nv - 6)
    controller.act(_observation(k + 20, d, ref), torque, np.zeros(6))
    d.qfrc_applied[6 : body.nv] = torque
    mujoco.mj_step2(m, d)
    acc, contact = planned["plan"]
    assert abs(contact[2] - body.weight_n) < 0.1 * body.weight_n, contact[:3]  # the floor carries the body
    assert np.abs(d.qacc[:6] - acc[:6]).max() < 0.6, (d.qacc[:6], acc[:6])


def _observation(step: int, d: mujoco.MjData, ref) -> JointObservation:
    obs = JointObservation()
    obs.step = obs.observed_step = step
    obs.qpos, obs.qvel, obs.reference, obs.live = d.qpos, d.qvel, ref, d
    return obs


def test_boxes_of_the_dome_hit_it_and_it_stays_up():
    dome = DomeOptions(seed=1)
    body, ref = reference_of("idle", 6.0, dome)
    s = summarize_jointed(run_jointed(body, ref, ContactInverseDynamicsController(), assist=Assist(0.0), hooks=[ColliderDome(dome)]))
    assert s["contact_steps"] > 0 and not s["fell"] and not s["diverged"], s


def test_a_foot_the_reference_lifts_is_not_a_stance():
    body, ref = reference_of("kick", 3.4)
    stance = reference_stance(body, ref, 0.03)
    assert stance[:, 0].all()  # the standing foot
    assert 0.1 < (~stance[:, 1]).mean() < 0.9  # the kicking foot is in the air part of the time


def test_it_takes_the_assist_off_only():
    with pytest.raises(ValueError, match="--assist off"):
        reference_controller("contact-inverse-dynamics", Assist(None))
    with pytest.raises(ValueError, match="--assist off"):
        JointedRecordOptions(controller="contact-inverse-dynamics", assist="1")
    with pytest.raises(ValueError, match="must be positive"):
        ContactInverseDynamicsController(friction=0.0)
    proc = subprocess.run(ACTNET + ["simulate", "squat", "--body", "jointed", "--controller", "contact-inverse-dynamics", "--assist", "unlimited", "--seconds", "1"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "--assist off" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


def test_late_it_plans_on_the_predicted_present_which_is_the_true_state():
    """Two control steps late: the predictor's state (the late observation stepped on with the
    torques sent since) is the body's true state when nothing else acts, to the contact
    solver's tolerance (the predictor's solver starts without the true body's warm start);
    the squat stays up."""
    body, ref = reference_of("squat", 4.0)
    predicted, truth = {}, {}

    class Recorded(PredictedStateController):
        def act(self, obs, torque, assist):
            super().act(obs, torque, assist)
            predicted[obs.step] = self.scratch.qpos[: body.nq].copy()

    class Truth:
        def reset(self, steps, body):
            pass

        def before_step(self, t, body):
            truth[4 * t] = body.data.qpos[: body.nq].copy()

    traj = run_jointed(body, ref, Recorded(ContactInverseDynamicsController(), 8), assist=Assist(0.0), latency_steps=2, hooks=[Truth()])
    s = summarize_jointed(traj)
    assert not s["fell"] and s["seconds"] > 3.9 and s["mpjpe_m"] < 0.03, s
    steps = sorted(set(predicted) & set(truth))
    assert len(steps) > 100
    assert max(np.abs(predicted[k] - truth[k]).max() for k in steps) < 1e-6
    unpredicted = summarize_jointed(run_jointed(body, ref, ContactInverseDynamicsController(), assist=Assist(0.0), latency_steps=2))
    assert unpredicted["fell"], unpredicted  # planning on the late state instead


def test_simulate_runs_it_late_through_the_predictor():
    proc = subprocess.run(ACTNET + ["simulate", "squat", "--body", "jointed", "--controller", "contact-inverse-dynamics", "--assist", "off", "--latency-steps", "1", "--seconds", "3", "--json"], capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr
    row = json.loads(proc.stdout)
    assert row["latency_steps"] == 1 and not row["fell"] and row["assist_ratio"] == 0.0, row
