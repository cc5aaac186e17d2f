"""The physics core: one-step exactness, latency behaviour, actuation, contact, playback."""

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from actnet import transforms as tf
from actnet.rig import Rig
from actnet.sim import kernels
from actnet.sim.actuation import VelocityActuation
from actnet.control.analytic import AnalyticController, PlaybackController, read_commands, write_commands
from actnet.sim.controllers import Observation
from actnet.sim.dome import DomeOptions
from actnet.sim.loop import run
from actnet.sim.metrics import compute_metrics, summarize
from actnet.sim.scene import EXTERNAL_CONAFFINITY, EXTERNAL_CONTYPE, SceneOptions, build_scene

from conftest import static_clip, synthetic_clip

RIG = Rig.default()


def random_state(scene, rng, speed=2.0):
    q = scene.follower_qpos
    q[:, :3] = rng.normal(scale=0.5, size=(16, 3))
    q[:, 3:] = tf.normalize(rng.normal(size=(16, 4)))
    scene.follower_qvel[:] = rng.normal(scale=speed, size=(16, 6))


def one_step(scene, v, w):
    mujoco.mj_step1(scene.model, scene.data)
    VelocityActuation(scene).apply(v, w)
    mujoco.mj_step2(scene.model, scene.data)


@pytest.mark.parametrize(
    "options",
    [SceneOptions(), SceneOptions(gravity=(0, 0, -9.81)), SceneOptions(linear_damping=3.0, angular_damping=0.5), SceneOptions(dt=0.005), SceneOptions(servo_stiffness=0.0), SceneOptions(servo_stiffness=50.0, extra_worldbody=DomeOptions().xml())],  # the box is parked out of reach
    ids=["default", "gravity", "damping", "dt=0.005", "explicit", "stiff"],
)
def test_actuation_reaches_commanded_velocity_exactly(options):
    scene = build_scene(RIG, options)
    rng = np.random.default_rng(0)
    for _ in range(5):
        random_state(scene, rng)
        v, w = rng.normal(size=(16, 3)), rng.normal(scale=3, size=(16, 3))
        one_step(scene, v, w)
        quat = scene.follower_qpos[:, 3:]
        assert np.allclose(scene.follower_qvel[:, :3], v, atol=1e-9)
        assert np.allclose(tf.quat_rotate(quat, scene.follower_qvel[:, 3:]), w, atol=1e-9)


def test_naive_force_without_bias_compensation_is_not_exact():
    """The centre-of-mass offset and gyroscopic terms matter (the reason for the actuation design)."""
    scene = build_scene(RIG)
    rng = np.random.default_rng(1)
    random_state(scene, rng, speed=5.0)
    mujoco.mj_step1(scene.model, scene.data)
    act = VelocityActuation(scene)
    act.apply(np.zeros((16, 3)), np.zeros((16, 3)))
    scene.data.qfrc_applied[:96] -= scene.data.qfrc_bias[:96]
    mujoco.mj_step2(scene.model, scene.data)
    assert np.abs(scene.follower_qvel).max() > 1e-3


def test_wrench_at_com_is_equivalent_to_generalised_force():
    scene = build_scene(RIG)
    rng = np.random.default_rng(2)
    random_state(scene, rng)
    mujoco.mj_step1(scene.model, scene.data)
    act = VelocityActuation(scene)
    v, w = rng.normal(size=(16, 3)), rng.normal(size=(16, 3))
    act.apply(v, w)
    force, torque = act.wrench_at_com()
    other = mujoco.MjData(scene.model)
    other.qpos[:], other.qvel[:] = scene.data.qpos, scene.data.qvel
    other.xfrc_applied[scene.follower_body_ids] = np.hstack([force, torque])
    mujoco.mj_step(scene.model, other)
    mujoco.mj_step2(scene.model, scene.data)
    assert np.allclose(other.qvel, scene.data.qvel, atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_analytic_controller_reaches_any_pose_in_one_step(seed):
    rng = np.random.default_rng(seed)
    scene = build_scene(RIG)
    random_state(scene, rng)
    target_pos = rng.normal(scale=0.5, size=(16, 3))
    target_quat = tf.normalize(rng.normal(size=(16, 4)))
    obs = Observation(0.02)
    obs.qpos, obs.qvel = scene.follower_qpos.copy(), scene.follower_qvel.copy()
    obs.target_pos, obs.target_quat = target_pos, target_quat
    v, w = np.zeros((16, 3)), np.zeros((16, 3))
    AnalyticController().command(obs, v, w)
    one_step(scene, v, w)
    assert np.allclose(scene.follower_qpos[:, :3], target_pos, atol=1e-9)
    assert np.all(np.degrees(tf.quat_between(target_quat, scene.follower_qpos[:, 3:])) < 1e-6)


def test_kernel_matches_numpy_reference():
    rng = np.random.default_rng(3)
    qpos = np.hstack([rng.normal(size=(16, 3)), tf.normalize(rng.normal(size=(16, 4)))])
    tp, tq = rng.normal(size=(16, 3)), tf.normalize(rng.normal(size=(16, 4)))
    v, w = np.zeros((16, 3)), np.zeros((16, 3))
    kernels.analytic_command(qpos, tp, tq, 0.7, 50.0, v, w)
    assert np.allclose(v, 0.7 * 50 * (tp - qpos[:, :3]))
    assert np.allclose(w, 0.7 * 50 * tf.quat_to_rotvec(tf.quat_mul(tq, tf.quat_conj(qpos[:, 3:]))))


def test_closed_loop_is_exact_on_a_moving_clip():
    clip = synthetic_clip(seconds=6.0, amplitude=1.2)
    traj = run(clip, AnalyticController())
    m = compute_metrics(traj, clip.rig)
    s = summarize(traj, m)
    assert s["pos_err_max_m"] < 1e-9 and s["rot_err_max_deg"] < 1e-6 and s["gap_max_m"] < 1e-9
    assert not s["broken"] and s["first_break_s"] is None
    assert s["track_err_mean_m"] > 1e-3, "the follower runs one step behind the groundtruth"
    assert np.allclose(traj.pos[1:], traj.target_pos, atol=1e-9)


def test_loop_resamples_clip_to_scene_dt():
    clip = synthetic_clip(seconds=2.0, fps=120.0)
    traj = run(clip, AnalyticController())
    assert traj.num_steps == clip.resample(0.02).num_frames


def _error_envelope(traj):
    err = np.linalg.norm(traj.pos - traj.target_pos[:1], axis=-1).max(axis=1)
    return err


def _offset(seed=4, scale=0.01):
    return np.random.default_rng(seed).normal(scale=scale, size=(16, 3))


def test_latency_one_gain_one_is_marginally_stable():
    """z^2 - z + 1 = 0: |z| = 1, the error oscillates with period 6 steps and never decays."""
    clip = static_clip(seconds=8.0)
    traj = run(clip, AnalyticController(1.0), latency_steps=1, initial_offset=_offset())
    err = _error_envelope(traj)
    early, late = err[:12].max(), err[-60:].max()
    assert late > 0.9 * early, "error must not decay"
    assert late < 1.1 * early, "nor grow"
    assert not summarize(traj, compute_metrics(traj, clip.rig))["broken"]
    # Period 6: the offset repeats (up to sign) every 3 steps.
    assert np.allclose(traj.pos[6::6][:10], traj.pos[6], atol=1e-9)


def test_latency_two_breaks_the_deadbeat_controller():
    clip = static_clip(seconds=6.0)
    traj = run(clip, AnalyticController(1.0), latency_steps=2, initial_offset=_offset())
    s = summarize(traj, compute_metrics(traj, clip.rig))
    assert s["broken"] and s["first_break_s"] < 3.0
    err = _error_envelope(traj)
    assert err[100] > 100 * err[0]


def test_gain_half_with_latency_one_converges():
    clip = static_clip(seconds=4.0)
    traj = run(clip, AnalyticController(0.5), latency_steps=1, initial_offset=_offset())
    err = _error_envelope(traj)
    assert err[-1] < 1e-6 * err[0]
    assert not summarize(traj, compute_metrics(traj, clip.rig))["broken"]


def test_gain_half_with_latency_one_tracks_a_moving_clip_without_breaking():
    clip = synthetic_clip(seconds=6.0, amplitude=0.6)
    traj = run(clip, AnalyticController(0.5), latency_steps=1)
    assert not summarize(traj, compute_metrics(traj, clip.rig))["broken"]


def test_playback_reproduces_a_recorded_run(tmp_path):
    clip = synthetic_clip(seconds=3.0)
    traj = run(clip, AnalyticController())
    path = tmp_path / "commands.csv"
    write_commands(path, traj.commands)
    assert np.allclose(read_commands(path), traj.commands, rtol=1e-8, atol=1e-12)
    replay = run(clip, PlaybackController.from_file(path))
    assert np.allclose(replay.qpos, traj.qpos, atol=1e-6)
    np.save(tmp_path / "c.npy", traj.commands)
    short = PlaybackController(traj.commands[:10])
    assert run(clip, short).num_steps == 10


def test_playback_rejects_bad_files(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("step,a,b\n0,1,2\n")
    with pytest.raises(ValueError, match="97 columns"):
        read_commands(bad)
    with pytest.raises(ValueError, match="non-finite command at step 1"):
        c = np.zeros((3, 16, 6))
        c[1, 2, 3] = np.inf
        PlaybackController(c)
    with pytest.raises(FileNotFoundError):
        read_commands(tmp_path / "missing.csv")
    gaps = tmp_path / "gaps.csv"
    write_commands(gaps, np.zeros((3, 16, 6)))
    lines = gaps.read_text().splitlines()
    gaps.write_text("\n".join([lines[0], lines[1], lines[3]]) + "\n")
    with pytest.raises(ValueError, match="steps must run"):
        read_commands(gaps)


def test_contact_with_an_external_object_is_flagged_and_perturbs():
    box = (
        f'<body name="wall" pos="0.18 0 1.0"><geom type="box" size="0.02 0.5 0.5" '
        f'contype="{EXTERNAL_CONTYPE}" conaffinity="{EXTERNAL_CONAFFINITY}"/></body>'
    )
    options = SceneOptions(extra_worldbody=box)
    clip = synthetic_clip(seconds=3.0, amplitude=1.0)
    traj = run(clip, AnalyticController(), options=options)
    s = summarize(traj, compute_metrics(traj, clip.rig))
    assert s["contact_steps"] > 0
    assert s["pos_err_max_m"] > 1e-3


def test_follower_does_not_collide_with_itself_by_default():
    scene = build_scene(RIG)
    scene.reset(RIG.forward_kinematics(RIG.offsets[0], tf.quat_identity((16,))), tf.quat_identity((16,)))
    assert scene.data.ncon == 0
    scene = build_scene(RIG, SceneOptions(self_collision=True))
    # Fold the left forearm back through the chest: a non-adjacent pair now touches.
    rot = tf.quat_identity((16,))
    rot[5] = tf.axis_angle_quat("Z", np.pi)
    pos = RIG.forward_kinematics(RIG.offsets[0], rot)
    scene.reset(pos, rot)
    assert scene.data.ncon > 0


def test_bad_arguments():
    with pytest.raises(ValueError, match="gain"):
        AnalyticController(0)
    with pytest.raises(ValueError, match="latency"):
        run(static_clip(1.0), AnalyticController(), latency_steps=-1)
    with pytest.raises(ValueError, match="dt"):
        SceneOptions(dt=0)


def test_fused_metrics_equal_the_reference_definition():
    from actnet.sim.metrics import reference_metrics

    clip = synthetic_clip(seconds=3.0)
    traj = run(clip, AnalyticController(1.0), latency_steps=2)  # diverges: large errors and gaps
    fast, ref = compute_metrics(traj, clip.rig), reference_metrics(traj, clip.rig)
    for name in ("pos_err", "track_err", "gap"):
        assert np.allclose(getattr(fast, name), getattr(ref, name), rtol=1e-9, atol=1e-12), name
    assert np.allclose(fast.rot_err, ref.rot_err, atol=1e-5)
    assert fast.gap.max() > 0.05


def test_a_diverging_run_is_cut_and_reported():
    """Three steps of latency blow the deadbeat loop up until MuJoCo resets its state; the run
    ends there and says so (no metrics of a reset body)."""
    clip = static_clip(seconds=20.0)
    traj = run(clip, AnalyticController(1.0), latency_steps=3, initial_offset=_offset())
    assert traj.diverged_step is not None and traj.num_steps <= traj.diverged_step + 1
    s = summarize(traj, compute_metrics(traj, clip.rig))
    assert s["diverged"] and s["broken"] and s["diverged_at_s"] > s["first_break_s"]
    import json

    json.dumps(s, allow_nan=False)


def test_servo_stiffness_makes_a_box_push_a_bone_less():
    """In contact a bone answers like one ``1 + k`` times as heavy: the same boxes open smaller
    joint gaps, and the deadbeat command still closes them after the contact."""
    from actnet.control.analytic import AnalyticController
    from actnet.sim.dome import ColliderDome, DomeOptions
    from actnet.sim.loop import run
    from actnet.sim.metrics import compute_metrics, summarize

    from conftest import static_clip

    clip = static_clip(seconds=3.0)
    dome = DomeOptions(target_bones=("LeftHand", "RightForeArm"), seed=2)
    gaps = {}
    for k in (0.0, 4.0):
        options = SceneOptions(extra_worldbody=dome.xml(), servo_stiffness=k)
        traj = run(clip, AnalyticController(), options=options, hooks=[ColliderDome(dome)])
        s = summarize(traj, compute_metrics(traj, clip.rig))
        assert s["hits"] >= 2 and s["unrecovered_hits"] == 0
        gaps[k] = s["gap_max_m"]
    assert gaps[4.0] < 0.5 * gaps[0.0]


def test_servo_stiffness_is_validated():
    for bad in (-1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="servo_stiffness"):
            SceneOptions(servo_stiffness=bad)


def test_servo_stiffness_applies_only_where_the_follower_can_be_touched():
    """Without anything to collide with it could change nothing, so it is not paid for."""
    assert not build_scene(RIG, SceneOptions(servo_stiffness=4.0)).model.dof_damping.any()
    damped = build_scene(RIG, SceneOptions(servo_stiffness=4.0, self_collision=True)).model
    assert np.allclose(damped.dof_damping[:96], 4.0 * damped.dof_M0[:96] / damped.opt.timestep)
