"""The jointed body: the articulated tree on a floor, its joint-space groundtruth (hinge
alignment and projection, limits, grounding), the inverse-dynamics and stable-PD references,
the root assist and the metrics, on built-in clips and the reference mocap set."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from actnet import transforms as tf
from actnet.control.jointed import InverseDynamicsController, StablePDController
from actnet.motion import MotionClip
from actnet.motion.library import builtin_names, load_clip
from actnet.rig import BONES, PARENTS, REST_DIRECTIONS, Rig, world_rotations
from actnet.sim.joint_space import joint_reference
from actnet.sim.jointed_body import JOINTS, build_jointed
from actnet.sim.jointed_loop import Assist, run_jointed
from actnet.sim.jointed_metrics import summarize_jointed

from conftest import shared_mocap_files

ACTNET = [str(Path(sys.executable).with_name("actnet"))]
REFERENCE_CLIPS = [*builtin_names(), *(str(p) for p in shared_mocap_files())]


def reference_of(spec: str | MotionClip, seconds: float | None = None, **options):
    clip = load_clip(spec) if isinstance(spec, str) else spec
    if seconds:
        clip = clip.first_seconds(seconds)
    body = build_jointed(clip.rig)
    return body, joint_reference(clip, body, **options)


def test_the_model_is_one_tree_with_the_documented_joints():
    body = build_jointed(Rig.default())
    m = body.model
    balls = [n for n, j in JOINTS.items() if j.kind == "ball"]
    assert m.njnt == 16 and m.nbody == 17 and m.nv == 6 + 3 * len(balls) + (15 - len(balls))
    assert m.nu == m.nv - 6 and np.allclose(m.actuator_gear[:, :3].max(axis=1), body.torque_limit)
    for name in BONES[1:]:
        j = m.joint(name)
        assert j.type[0] == (mujoco.mjtJoint.mjJNT_BALL if JOINTS[name].kind == "ball" else mujoco.mjtJoint.mjJNT_HINGE)
        assert m.jnt_limited[j.id]
    assert m.opt.gravity[2] == pytest.approx(-9.81)
    assert body.weight_n == pytest.approx(75.0 * 9.81)
    heavy = build_jointed(Rig.default(body_mass=150.0))
    assert np.allclose(heavy.torque_limit, 2 * body.torque_limit)  # limits scale with body mass


def test_export_mjcf_writes_a_model_mujoco_loads(tmp_path):
    for body in ("jointed", "free"):
        path = tmp_path / f"{body}.xml"
        proc = subprocess.run(ACTNET + ["export-mjcf", str(path), "--body", body], capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        model = mujoco.MjModel.from_xml_path(str(path))
        assert model.nbody == (17 if body == "jointed" else 33)
    path = tmp_path / "servo.xml"
    proc = subprocess.run(ACTNET + ["export-mjcf", str(path), "--servo"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    model = mujoco.MjModel.from_xml_path(str(path))
    assert model.nu == 37 and model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert np.all(model.actuator_biastype == mujoco.mjtBias.mjBIAS_AFFINE) and np.all(model.actuator_forcelimited)
    knee = model.actuator("LeftLeg")
    assert knee.ctrllimited and knee.ctrlrange[1] == pytest.approx(np.radians(150.0))  # the viewer's slider spans the joint
    proc = subprocess.run(ACTNET + ["export-mjcf", str(path), "--body", "free", "--servo"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "--body jointed" in proc.stderr


@pytest.mark.parametrize("spec", REFERENCE_CLIPS, ids=[Path(s).stem for s in REFERENCE_CLIPS])
def test_reference_respects_limits_is_grounded_and_keeps_hinges(spec):
    body, ref = reference_of(spec)
    m = body.model
    for name in BONES[1:]:
        j = m.joint(name)
        adr = m.jnt_qposadr[j.id]
        if JOINTS[name].kind == "ball":
            angle = np.degrees(tf.quat_angle(tf.quat_positive(ref.qpos[:, adr : adr + 4])))
            assert angle.max() <= m.jnt_range[j.id, 1] * 180 / np.pi + 1e-6, name
        else:
            lo, hi = m.jnt_range[j.id]
            assert lo - 1e-9 <= ref.qpos[:, adr].min() and ref.qpos[:, adr].max() <= hi + 1e-9, name
    # Grounded (MuJoCo's own kinematics): the clip's lowest foot point on the floor.
    lowest = _lowest_foot_corners(body, ref.qpos)
    assert lowest.min() == pytest.approx(0.0, abs=1e-6)
    assert np.percentile(lowest, 10) == pytest.approx(ref.report["stance_clearance_m"], abs=1e-6)
    assert set(ref.report) >= {"hinge_lost_deg", "hinge_retwist_deg", "clamped", "smoothing", "ground_shift_m", "stance_clearance_m"}
    # Elbows and knees of real motion are hinges once their axis is found: little is lost.
    lost = ref.report["hinge_lost_deg"]
    assert max(v["mean"] for v in lost.values()) < 15.0, lost


def _lowest_foot_corners(body, qpos) -> np.ndarray:
    """Per frame, the lowest foot-box corner (m), from MuJoCo's kinematics."""
    m, d = body.model, mujoco.MjData(body.model)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    lowest = np.full(len(qpos), np.inf)
    for k, q in enumerate(qpos):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        for g in body.foot_geoms:
            world = d.geom_xpos[g] + (corners * m.geom_size[g]) @ d.geom_xmat[g].reshape(3, 3).T
            lowest[k] = min(lowest[k], world[:, 2].min())
    return lowest


def test_a_tilted_elbow_axis_is_found_and_positions_are_kept():
    """A clip whose elbows bend about an axis 30 degrees off the body's (as CMU's conversions
    do): the reference turns the upper arm about its length, keeps every joint position and
    loses nothing of the bend."""
    rig = Rig.default()
    t = np.arange(200) / 50.0
    local = tf.quat_identity((200, 16))
    for bone in ("LeftForeArm", "RightForeArm"):
        b = BONES.index(bone)
        along = REST_DIRECTIONS[PARENTS[b]]  # the upper arm's own direction
        axis = tf.quat_rotate(tf.rotvec_to_quat(along * np.radians(30.0)), np.array(JOINTS[bone].axis))
        local[:, b] = tf.rotvec_to_quat((0.8 + 0.6 * np.sin(2 * t))[:, None] * axis)
    world = world_rotations(local)
    clip = MotionClip("tilted", 50.0, np.tile(rig.offsets[0] + [0, 0, 0.1], (200, 1)), world, rig)
    body, ref = reference_of(clip, smoothing_s=0.0)
    assert max(v["max"] for v in ref.report["hinge_lost_deg"].values()) < 1e-6
    assert abs(ref.report["hinge_retwist_deg"]["LeftForeArm"]) == pytest.approx(30.0, abs=1e-6)
    expected = rig.forward_kinematics(clip.root_positions, clip.rotations)
    expected[..., 2] += ref.report["ground_shift_m"]
    assert np.abs(ref.positions[::4] - expected).max() < 1e-9


def test_a_clip_that_starts_and_ends_in_motion_keeps_its_speed_there():
    """Walking at 1.2 m/s with an arm swinging at 1 rad/s from the first frame to the last: the
    reference's smoothing keeps those speeds at its ends (as if the clip went on), not half of
    them (as if it began and ended at rest), and moves no frame of the steady motion."""
    rig, n, fps = Rig.default(), 120, 60.0
    t = np.arange(n) / fps
    root = rig.offsets[0] + np.outer(t, [1.2, 0.0, 0.0])
    local = tf.quat_identity((n, 16))
    arm = BONES.index("LeftArm")
    local[:, arm] = tf.rotvec_to_quat(np.outer(0.2 + t, [0.0, 1.0, 0.0]))
    clip = MotionClip("striding", fps, root + [0, 0, 0.1], world_rotations(local), rig)
    body, ref = reference_of(clip)
    speed = np.linalg.norm(ref.qvel[:, :2], axis=1)
    assert np.abs(speed - 1.2).max() < 0.01
    dof = int(body.model.jnt_dofadr[body.model.joint("LeftArm").id])
    swing = ref.qvel[:, dof : dof + 3]
    assert np.abs(np.linalg.norm(swing, axis=1)[:-1] - 1.0).max() < 0.01
    assert ref.report["smoothing"]["moved_max_mm"] < 0.5


@pytest.mark.parametrize("frames", [7, 2])
def test_the_frames_past_a_clips_ends_are_its_end_frames_reflections(frames):
    """Frame ``-i`` is frame ``i`` turned the other way from frame 0 (``q_0^-1 q_-i`` is the
    inverse of ``q_0^-1 q_i``; positions ``2 x_0 - x_i``), and likewise past the last frame;
    a clip shorter than the reflection reflects its farthest frame again."""
    from actnet.sim.joint_space import _reflect_ends

    rng, radius = np.random.default_rng(3), 4
    root, local = rng.normal(size=(frames, 3)), tf.normalize(rng.normal(size=(frames, 16, 4)))
    root_ext, local_ext = _reflect_ends(root, local, radius)
    assert root_ext.shape == (frames + 2 * radius, 3) and local_ext.shape == (frames + 2 * radius, 16, 4)
    assert np.array_equal(root_ext[radius:-radius], root) and np.array_equal(local_ext[radius:-radius], local)
    last = frames - 1
    for i in range(1, radius + 1):
        for end, outside in ((0, radius - i), (last, radius + last + i)):
            inside = min(i, last) if end == 0 else max(last - i, 0)
            np.testing.assert_allclose(root_ext[outside], 2 * root[end] - root[inside], atol=1e-12)
            there = tf.quat_mul(tf.quat_conj(local[end]), local_ext[outside])
            back = tf.quat_conj(tf.quat_mul(tf.quat_conj(local[end]), local[inside]))
            np.testing.assert_allclose(tf.quat_positive(there), tf.quat_positive(back), atol=1e-12)


@pytest.mark.parametrize("spec", REFERENCE_CLIPS, ids=[Path(s).stem for s in REFERENCE_CLIPS])
def test_inverse_dynamics_with_unlimited_assist_tracks_exactly(spec):
    body, ref = reference_of(spec)
    traj = run_jointed(body, ref, InverseDynamicsController(), assist=Assist(None))
    s = summarize_jointed(traj)
    assert s["mpjpe_m"] <= 1e-3 and not s["fell"] and not s["diverged"], s
    assert s["assist_ratio"] > 0  # it holds the body: not physically plausible


def test_inverse_dynamics_reproduces_the_reference_accelerations():
    """One physics step of the computed torques lands on the reference's next frame to float
    precision, contacts included (the walk's feet are on the floor)."""
    body, ref = reference_of("walk", seconds=2.0)
    traj = run_jointed(body, ref, InverseDynamicsController(), assist=Assist(None))
    assert np.abs(traj.qpos - traj.target_qpos).max() < 1e-8


def test_the_tree_solves_agree_with_dense_linear_algebra():
    """The sparse tree factorisation of the floating-base solve and stable PD's system, solved
    by MuJoCo's factorisation of ``M + h Kd``, against numpy, on the jointed body's own mass
    matrix at a state of the walk."""
    from actnet.sim.mass import mass_matrix_function
    from actnet.sim import kernels

    body, ref = reference_of("walk", seconds=1.0)
    m, d = body.model, body.data
    d.qpos[:] = ref.qpos[20]
    d.qvel[:] = ref.qvel[20]
    mujoco.mj_forward(m, d)
    mass = np.zeros((m.nv, m.nv))
    mass_matrix_function()(m, d, mass)
    rng = np.random.default_rng(0)
    parent = m.dof_parentid.astype(np.int64)
    diagonal, rhs, out = rng.uniform(0, 5, m.nv), rng.normal(size=m.nv), np.zeros(m.nv)
    kernels.tree_spd_solve(mass, diagonal, parent, rhs, np.zeros_like(mass), out)
    np.testing.assert_allclose(out, np.linalg.solve(mass + np.diag(diagonal), rhs), rtol=1e-10, atol=1e-12)
    root = np.zeros(6)  # a prefix closed under parents: the root's 6 DOFs alone
    kernels.tree_spd_solve(mass, np.zeros(6), parent[:6], rhs[:6], np.zeros((6, 6)), root)
    np.testing.assert_allclose(root, np.linalg.solve(mass[:6, :6], rhs[:6]), rtol=1e-10, atol=1e-12)

    # stable PD: its system and MuJoCo's sparse factorisation of M + h Kd, against numpy
    from actnet.control.jointed import body_joints
    from actnet.sim.jointed_loop import JointObservation
    from actnet.sim.mass import ShiftedMass, mass_of

    shifted = ShiftedMass(m, m.nv)
    target = ref.qpos[21]
    vel, ref_vel = rng.normal(size=m.nv), rng.normal(size=m.nv)
    kp, kd, h = rng.uniform(10, 100, m.nv), rng.uniform(1, 10, m.nv), 0.005
    tau, rhs, acc = np.zeros(m.nv), np.zeros((1, m.nv)), np.zeros((1, m.nv))
    kernels.stable_pd_system(*body_joints(body), target, d.qpos, vel, ref_vel, kp, kd, h, d.qfrc_bias, d.qfrc_passive, mass_of(d), shifted.mass, shifted.diagonal, tau, rhs[0])
    shifted.solve(acc, rhs)
    assist, torque = np.zeros(6), np.zeros(m.nv - 6)
    kernels.stable_pd_torque(tau, kd, h, acc[0], assist, torque)
    err = np.zeros(m.nv)
    mujoco.mj_differentiatePos(m, err, 1.0, target, d.qpos)  # q ⊖ q*
    pd = -kp * (err + h * vel) - kd * (vel - ref_vel)
    expected_acc = np.linalg.solve(mass + np.diag(h * kd), pd - d.qfrc_bias + d.qfrc_passive)
    np.testing.assert_allclose(acc[0], expected_acc, rtol=1e-9, atol=1e-9)
    force = np.concatenate([assist, torque])
    np.testing.assert_allclose(force, pd - h * kd * expected_acc, rtol=1e-9, atol=1e-9)
    # the force is the one that gives acc: M a + c = tau + passive
    np.testing.assert_allclose(mass @ acc[0] + d.qfrc_bias, force + d.qfrc_passive, rtol=1e-8, atol=1e-8)
    # acting on the live state, the controller leaves its factor (the constraint solver's) as it was
    controller = StablePDController()
    controller.reset(body, ref)
    obs = JointObservation()
    obs.reference, obs.live, obs.qpos, obs.qvel, obs.step, obs.observed_step = ref, d, d.qpos, d.qvel, 20, 20
    before = d.qLD.copy()
    controller.act(obs, np.zeros(m.nv - 6), np.zeros(6))
    np.testing.assert_array_equal(d.qLD, before)


def test_stable_pd_solves_the_body_alone_when_the_model_holds_a_box():
    """With a dome box after the body (``model.nv > body.nv``) stable PD's solve covers the
    body's DOFs and gives the box none: the body's block of the dense system, against numpy."""
    from actnet.control.jointed import body_joints
    from actnet.sim.mass import ShiftedMass, mass_matrix_function
    from actnet.sim import kernels
    from actnet.sim.dome import DomeOptions
    from actnet.sim.mass import mass_of

    clip = load_clip("walk").first_seconds(1.0)
    body = build_jointed(clip.rig, extra_worldbody=DomeOptions().xml())
    ref = joint_reference(clip, body)
    m, d, n = body.model, body.data, body.nv
    assert m.nv > n
    d.qpos[: body.nq], d.qvel[:n] = ref.qpos[20], ref.qvel[20]
    d.qvel[n:] = 1.0  # the box moving: nothing of it may leak into the body's solve
    mujoco.mj_forward(m, d)
    rng = np.random.default_rng(1)
    kp, kd, h = rng.uniform(10, 100, n), rng.uniform(1, 10, n), 0.005
    shifted = ShiftedMass(m, n)
    tau, rhs, acc = np.zeros(n), np.zeros((1, m.nv)), np.zeros((1, m.nv))
    rhs[0, n:] = 7.0  # stale values past the body: the kernel zeroes them
    kernels.stable_pd_system(*body_joints(body), ref.qpos[21], d.qpos, d.qvel, ref.qvel[21], kp, kd, h, d.qfrc_bias, d.qfrc_passive, mass_of(d), shifted.mass, shifted.diagonal, tau, rhs[0])
    shifted.solve(acc, rhs)
    dense = np.zeros((m.nv, m.nv))
    mass_matrix_function()(m, d, dense)
    expected = np.linalg.solve(dense[:n, :n] + np.diag(h * kd), rhs[0, :n])
    np.testing.assert_allclose(acc[0, :n], expected, rtol=1e-9, atol=1e-9)
    assert np.all(rhs[0, n:] == 0.0) and np.all(acc[0, n:] == 0.0)


def test_the_floor_contact_kernel_reads_the_feet_and_the_deepest_penetration():
    """kernels.floor_contacts against MuJoCo's contact list read in numpy, on states of the
    walk pressed 1 cm into the floor (both feet, one foot, none)."""
    from actnet.sim import kernels

    body, ref = reference_of("walk", seconds=2.0)
    m, d = body.model, body.data
    seen = set()
    for frame in range(0, ref.num_frames, 7):
        d.qpos[:] = ref.qpos[frame]
        d.qpos[2] -= 0.01
        mujoco.mj_forward(m, d)
        geoms, dist = d.contact.geom, d.contact.dist
        on_floor = (geoms == body.floor_geom).any(axis=1)
        expected_feet = [bool((geoms[on_floor] == g).any()) for g in body.foot_geoms]
        expected_depth = max(0.0, float(-dist[on_floor].min())) if on_floor.any() else 0.0
        feet = np.ones(2, bool)
        depth = kernels.floor_contacts(geoms, dist, body.floor_geom, *body.foot_geoms, feet)
        assert list(feet) == expected_feet and depth == expected_depth, frame
        seen.add(tuple(expected_feet))
    assert len(seen) >= 2  # the walk gives states with different feet down


def test_pd_tracks_with_assist_and_falls_without():
    body, ref = reference_of("walk", seconds=4.0)
    held = summarize_jointed(run_jointed(body, ref, StablePDController(root=True), assist=Assist(None)))
    assert held["mpjpe_m"] < 0.02 and not held["fell"]
    free = summarize_jointed(run_jointed(body, ref, StablePDController(root=False), assist=Assist(0.0)))
    assert free["fell"] and free["first_fall_s"] > 0 and free["assist_ratio"] == 0.0 and free["assist_impulse_ns"] == 0.0


def test_a_limited_assist_helps_and_a_broken_clip_is_refused(tmp_path):
    body, ref = reference_of("walk")
    runs = {label: summarize_jointed(run_jointed(body, ref, InverseDynamicsController(free_root=label == "off"), assist=Assist.parse(label))) for label in ("off", "1")}
    assert runs["off"]["fell"]
    assert not runs["1"]["fell"] and runs["1"]["mpjpe_m"] < 0.01  # one body weight of help keeps it up
    clip = load_clip("walk").first_seconds(1.0)
    root = clip.root_positions.copy()
    root[10] += [0.0, 0.0, 5.0]  # one frame of the Hips 5 m up: a broken file
    broken = MotionClip("broken", clip.fps, root, clip.rotations, clip.rig)
    with pytest.raises(ValueError, match="broken: the Hips move"):
        joint_reference(broken, build_jointed(clip.rig))


def test_a_limited_assist_is_clipped_to_its_force():
    body, ref = reference_of("squat", seconds=2.0)
    traj = run_jointed(body, ref, InverseDynamicsController(), assist=Assist(0.3))
    force = np.linalg.norm(traj.assist_wrench[:, :3], axis=1)
    assert force.max() <= 0.3 * body.weight_n + 1e-6
    assert summarize_jointed(traj)["assist_ratio"] <= 0.3 + 1e-9


def test_latency_delays_what_the_controller_sees():
    body, ref = reference_of("wave", seconds=2.0)
    fresh = summarize_jointed(run_jointed(body, ref, StablePDController(root=True), assist=Assist(None)))
    late = summarize_jointed(run_jointed(body, ref, StablePDController(root=True), assist=Assist(None), latency_steps=1))
    assert late["latency_steps"] == 1 and late["mpjpe_m"] > fresh["mpjpe_m"]


def test_assist_parsing():
    assert Assist.parse("off").limit == 0 and Assist.parse("unlimited").limit is None and Assist.parse("0.5").limit == 0.5
    for bad in ("-1", "nan", "inf", "lots"):
        with pytest.raises(ValueError, match="assist"):
            Assist.parse(bad)


def test_simulate_jointed_json_and_errors():
    proc = subprocess.run(ACTNET + ["simulate", "walk", "--body", "jointed", "--assist", "unlimited", "--seconds", "1", "--json"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    row = json.loads(proc.stdout)
    assert row["body"] == "jointed" and row["mpjpe_m"] < 1e-3 and row["joint_gap"].startswith("zero by construction")
    assert {"mpjpe_local_m", "fell", "first_fall_s", "assist_ratio", "assist_impulse_ns", "torque_saturation", "foot_skate_m_s", "penetration_max_m", "reference"} <= set(row)
    for args, needle in ((["--assist", "lots"], "'--assist'"), (["--gravity"], "--gravity"), (["--controller", "analytic"], "'--controller'")):
        bad = subprocess.run(ACTNET + ["simulate", "walk", "--body", "jointed", "--seconds", "1", *args], capture_output=True, text=True, timeout=120)
        assert bad.returncode == 2 and needle in bad.stderr and "Traceback" not in bad.stderr, bad.stderr
    free = subprocess.run(ACTNET + ["simulate", "walk", "--assist", "1"], capture_output=True, text=True, timeout=120)
    assert free.returncode == 2 and "jointed" in free.stderr


def test_the_dome_hits_the_jointed_body_and_it_reacts():
    from actnet.sim.dome import ColliderDome, DomeOptions

    clip = load_clip("idle").first_seconds(4.0)
    dome = DomeOptions(seed=1)
    body = build_jointed(clip.rig, extra_worldbody=dome.xml())
    ref = joint_reference(clip, body)
    hook = ColliderDome(dome)
    traj = run_jointed(body, ref, InverseDynamicsController(), assist=Assist(None), hooks=[hook])
    s = summarize_jointed(traj)
    hits = np.flatnonzero(np.diff(np.r_[0, traj.external_contact.astype(int)]) == 1)
    assert len(hook.launches) == 4 and len(hits) >= 3  # boxes fly a parabola under gravity and still arrive
    assert s["contact_steps"] > 0 and s["mpjpe_max_m"] > 1e-3 and not s["fell"]  # pushed, and back
    assert np.abs(traj.qpos[-1] - traj.target_qpos[-1]).max() < 1e-3
    assert s["hits"] == len(hits) and s["hits_then_fell"] == 0


def test_a_fall_counts_against_the_hit_before_it_within_the_window():
    from actnet.sim.jointed_metrics import hits_then_falls

    contact = np.zeros(400, bool)
    contact[[10, 11, 100, 300]] = True  # hits at steps 10-11, 100, 300
    fell = np.zeros(401, bool)
    assert hits_then_falls(contact, fell, 0.02) == (3, 0)
    fell[150:] = True  # 49 steps (0.98 s) after the second hit: its fall; the third hit finds the body down
    assert hits_then_falls(contact, fell, 0.02) == (2, 1)
    fell[:] = False
    fell[250:] = True  # 149 steps (2.98 s) after the second hit: past the window, nobody's
    assert hits_then_falls(contact, fell, 0.02) == (2, 0)
    fell[:] = False
    fell[60:] = True  # after the first hit, before the second
    assert hits_then_falls(contact, fell, 0.02) == (1, 1)


def test_clipped_joint_torques_still_give_the_root_its_planned_acceleration():
    """When a joint's torque is clipped, the assist is recomputed for the torques the joints
    get: a forward step with them gives the root the acceleration inverse dynamics planned
    (in the air, so no contact differs between the inverse and the step)."""
    from actnet.sim.jointed_loop import JointObservation

    clip = load_clip("walk").first_seconds(1.0)
    body = build_jointed(clip.rig)
    ref = joint_reference(clip, body)
    body.torque_limit = body.torque_limit * 0.05  # most joints at their limit
    ctrl = InverseDynamicsController()
    ctrl.reset(body, ref)
    d = body.data
    d.qpos[: body.nq] = ref.qpos[20]
    d.qpos[2] += 1.0  # lifted clear of the floor
    d.qvel[: body.nv] = ref.qvel[20] + np.random.default_rng(0).normal(0, 1.0, body.nv)
    mujoco.mj_forward(body.model, d)
    assert d.nefc == 0  # no contact, no joint at its limit: the step's constraint forces are the inverse's
    obs = JointObservation()
    obs.step = obs.observed_step = 20
    obs.qpos, obs.qvel, obs.reference, obs.live = d.qpos, d.qvel, ref, d
    torque, assist = np.zeros(body.nv - 6), np.zeros(6)
    ctrl.act(obs, torque, assist)
    planned = d.qacc[:6].copy()
    limit = body.torque_limit
    assert np.all(np.abs(torque) <= limit + 1e-9) and np.any(np.abs(torque) >= limit - 1e-9)
    d.qfrc_applied[: body.nv] = np.r_[assist, torque]
    v0 = d.qvel[:6].copy()
    mujoco.mj_step(body.model, d)  # Euler with implicit damping: the step's acceleration is (v1 - v0) / h
    h = body.model.opt.timestep
    np.testing.assert_allclose((d.qvel[:6] - v0) / h, planned, rtol=1e-6, atol=1e-6 * np.abs(planned).max())


@pytest.mark.parametrize("reference_drop_m", [0.0, 0.02])
def test_inverse_dynamics_plans_with_contacts_unless_they_push_with_body_weights(reference_drop_m):
    """Feet 1 cm in the floor. A reference at the clip's height plans out of the floor: the
    plan keeps its contacts (the torques are ``mj_inverse``'s). A reference 2 cm lower plans
    into the floor, which MuJoCo's soft contact answers with many body weights: that plan is
    made without contacts (the torques and assist are ``mj_inverse``'s with contacts off)."""
    import copy
    import dataclasses

    from actnet.sim.jointed_loop import JointObservation

    clip = load_clip("walk").first_seconds(1.0)
    body = build_jointed(clip.rig)
    ref = joint_reference(clip, body)
    target = dataclasses.replace(ref, qpos=ref.qpos.copy())
    target.qpos[:, 2] -= reference_drop_m
    ctrl = InverseDynamicsController()
    ctrl.reset(body, target)
    d = body.data
    d.qpos[: body.nq] = ref.qpos[20]
    d.qpos[2] -= 0.01
    d.qvel[: body.nv] = ref.qvel[20]
    mujoco.mj_step1(body.model, d)
    assert d.ncon > 0
    obs = JointObservation()
    obs.step = obs.observed_step = 20
    obs.qpos, obs.qvel, obs.reference, obs.live = d.qpos, d.qvel, target, d
    torque, assist = np.zeros(body.nv - 6), np.zeros(6)
    ctrl.act(obs, torque, assist)
    model = copy.copy(body.model)
    if reference_drop_m:
        model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    expected = mujoco.MjData(model)
    expected.qpos[:], expected.qvel[:] = d.qpos, d.qvel
    mujoco.mj_forward(model, expected)
    expected.qacc[:] = d.qacc  # the planned acceleration
    mujoco.mj_inverse(model, expected)
    assert not np.any(np.abs(torque) >= body.torque_limit)  # nothing clipped: the inverse's own torques
    np.testing.assert_allclose(torque, expected.qfrc_inverse[6 : body.nv], atol=1e-8)
    np.testing.assert_allclose(assist, expected.qfrc_inverse[:6], atol=1e-8)


def test_simulate_jointed_writes_rollouts(tmp_path):
    from actnet.sim.rollout import read_rollout

    out = tmp_path / "runs"
    proc = subprocess.run(ACTNET + ["simulate", "walk", "squat", "--body", "jointed", "--controller", "pd", "--assist", "unlimited", "--seconds", "1", "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in out.iterdir()) == ["squat.rollout", "walk.rollout"]
    r = read_rollout(out / "walk.rollout")
    assert r.header["body"] == "jointed" and r.header["assist"] == "unlimited"
    frames = r.frames
    assert frames["torque"].shape == (len(frames), 37) and np.abs(frames["torque"][1:]).max() > 0
    assert np.allclose(frames["pos_err"], np.linalg.norm(frames["follower_pos"] - frames["groundtruth_pos"], axis=-1), atol=1e-5)
    assert not frames["gap"].any()


def test_both_bodies_offer_the_body_interface():
    from actnet.sim.body import Body
    from actnet.sim.scene import build_scene

    rig = load_clip("walk").rig
    free, jointed = build_scene(rig), build_jointed(rig)
    for body in (free, jointed):
        assert isinstance(body, Body)
        mujoco.mj_forward(body.model, body.data)
        pos, quat = body.bone_pose(0)
        assert pos.shape == (3,) and abs(np.linalg.norm(quat) - 1) < 1e-9
        assert body.model.body(body.bone_body_id(0)).name.endswith("Hips")


def test_the_compiled_qpos_difference_is_mujocos():
    """kernels.qpos_difference against mj_differentiatePos on states of a falling run (free
    root, ball joints and hinges far from the reference), both directions."""
    from actnet.control.jointed import body_joints
    from actnet.sim import kernels

    body, ref = reference_of("run", seconds=2.0)
    traj = run_jointed(body, ref, StablePDController(root=False), assist=Assist(0.0), stop_at_fall=False)
    m = body.model
    joints = body_joints(body)
    expected, got = np.zeros(m.nv), np.zeros(m.nv)
    for a, b in zip(traj.qpos[::5], traj.target_qpos[::5]):
        for q_from, q_to in ((a, b), (b, a)):
            mujoco.mj_differentiatePos(m, expected, 1.0, q_from, q_to)
            kernels.qpos_difference(*joints, q_from, q_to, got)
            np.testing.assert_allclose(got, expected, atol=1e-9)


def test_the_loops_fall_check_is_the_metrics_one():
    from actnet.sim.jointed_loop import has_fallen
    from actnet.sim.jointed_metrics import fall_mask

    body, ref = reference_of("walk", seconds=3.0)
    traj = run_jointed(body, ref, StablePDController(root=False), assist=Assist(0.0), stop_at_fall=False)
    expected = fall_mask(traj.pos, traj.target_pos)
    assert expected.any() and not expected.all()
    for i, q in enumerate(traj.qpos):
        body.data.qpos[: body.nq] = q
        assert has_fallen(body, traj.target_pos[i]) == expected[i], i
