"""Grounding a jointed reference (actnet.sim.grounding): the floor where the stance feet
stand, rigid foot boxes levelled where a toe-off would put them into the floor, poses lifted
where a foot still would be; checked with MuJoCo's own kinematics."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from actnet import transforms as tf
from actnet.motion import MotionClip
from actnet.motion.library import load_clip
from actnet.rig import BONES, Rig, world_rotations
from actnet.sim.grounding import STILL_M_S, lowest_foot_points
from actnet.sim.joint_space import joint_reference
from actnet.sim.jointed_body import build_jointed

from conftest import SHARED_MOCAP

FPS = 200.0  # the physics rate: the reference keeps the clip's frames
LEFT_FOOT = BONES.index("LeftFoot")


def _foot_corners(body, qpos: np.ndarray) -> np.ndarray:
    """``(K, 2)`` m: per frame, each foot box's lowest corner, from MuJoCo's kinematics."""
    m, d = body.model, mujoco.MjData(body.model)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    lowest = np.zeros((len(qpos), len(body.foot_geoms)))
    for k, q in enumerate(qpos):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        for i, g in enumerate(body.foot_geoms):
            lowest[k, i] = ((d.geom_xpos[g] + (corners * m.geom_size[g]) @ d.geom_xmat[g].reshape(3, 3).T)[:, 2]).min()
    return lowest


def _standing_clip(frames: int, left_pitch_deg: np.ndarray, speed_m_s: float = 0.0) -> MotionClip:
    """The default rig in its T-pose, 10 cm above its rest height, moving forward at
    ``speed_m_s``; the left foot pitched toes-down by ``left_pitch_deg (frames,)``."""
    rig = Rig.default()
    rotations = tf.quat_identity((frames, 16))
    rotations[:, LEFT_FOOT] = tf.rotvec_to_quat(np.radians(left_pitch_deg)[:, None] * np.array([0.0, 1.0, 0.0]))
    root = np.tile(rig.offsets[0] + [0.0, 0.0, 0.1], (frames, 1))
    root[:, 0] += speed_m_s * np.arange(frames) / FPS
    return MotionClip("stand", FPS, root, rotations, rig)


def _toes_down(frames: int = 1200, start: int = 800, peak_deg: float = 50.0) -> np.ndarray:
    """A foot flat until ``start``, then pitched up to ``peak_deg`` and back."""
    pitch = np.zeros(frames)
    pitch[start:] = peak_deg * np.sin(np.linspace(0.0, np.pi, frames - start))
    return pitch


def test_a_toe_off_no_longer_lifts_the_stance_feet_off_the_floor():
    """A foot that pitches toes-down for a third of the clip: the rigid box would dip its toe
    below the stance floor. The floor stays where the feet stand, the pitched foot is turned
    towards level onto it, and every joint stays where the clip put it (one vertical shift)."""
    pitch = _toes_down()
    clip = _standing_clip(len(pitch), pitch)
    body = build_jointed(clip.rig)
    ref = joint_reference(clip, body, smoothing_s=0.0)
    lowest = _foot_corners(body, ref.qpos)
    assert lowest.min() > -1e-6  # never in the floor
    assert np.abs(lowest[:600]).max() < 1e-6  # the flat stance stands on the floor: no hover
    assert ref.report["floor_from"] == "stance"
    levelled = ref.report["feet_levelled"]
    assert levelled["RightFoot"]["fraction"] == 0.0 and 0.05 < levelled["LeftFoot"]["fraction"] < 1 / 3
    assert 0 < levelled["LeftFoot"]["max_deg"] < 50.0  # turned, but less than all the way to level
    assert ref.report["lift_m"]["max"] < 1e-6  # the ankle stands high enough: levelling alone sufficed
    given = clip.rig.forward_kinematics(clip.root_positions, clip.rotations)
    shift = ref.positions - given
    assert np.abs(shift[..., :2]).max() < 1e-9 and np.ptp(shift[..., 2]) < 1e-9
    # Grounded by its lowest point instead, the clip's flat stance would hover by the dip.
    lowest_given = lowest_foot_points(body, given, world_rotations(np.asarray(clip.rotations)))
    assert lowest_given[:600].min() - lowest_given.min() > 0.02


def test_a_clip_whose_feet_never_stand_is_grounded_by_its_lowest_point():
    """Moving on at twice the stance speed the whole time, no foot is ever still: the floor
    goes at the lowest foot point, as before."""
    clip = _standing_clip(400, np.zeros(400), speed_m_s=2 * STILL_M_S)
    body = build_jointed(clip.rig)
    ref = joint_reference(clip, body)
    assert ref.report["floor_from"] == "lowest point"
    assert _foot_corners(body, ref.qpos).min() == pytest.approx(0.0, abs=1e-6)


@pytest.mark.skipif(not (SHARED_MOCAP / "02_01.bvh").is_file(), reason="the reference mocap set is not beside the checkout")
def test_a_captured_walk_stands_on_the_floor():
    """CMU 02_01, a walk: where a foot stands still its box is on the floor (its lowest corner
    within 5 mm; grounded by the clip's lowest point it hovered 5 cm), and no corner is ever
    below it."""
    clip = load_clip(str(SHARED_MOCAP / "02_01.bvh"))
    body = build_jointed(clip.rig)
    ref = joint_reference(clip, body)
    lowest = _foot_corners(body, ref.qpos)
    feet = [BONES.index(n) for n in ("LeftFoot", "RightFoot")]
    speed = np.linalg.norm(np.gradient(ref.positions[:, feet], ref.dt, axis=0), axis=-1)
    assert lowest.min() > -1e-6
    assert np.median(lowest[speed < STILL_M_S]) < 5e-3
    given = lowest_foot_points(body, clip.rig.forward_kinematics(clip.root_positions, clip.rotations), world_rotations(np.asarray(clip.rotations)))
    assert ref.report["floor_from"] == "stance" and ref.report["ground_shift_m"] < -given.min() - 0.02  # 2 cm and more below the lowest-point floor


def test_an_ankle_too_low_for_a_level_foot_lifts_the_pose_smoothly():
    """An ankle that sinks below the box's depth for a while (a capture that slid into its
    floor): levelling cannot clear it, so the pose is lifted, by at least the depth, with no
    corner below the floor and without a jerk (smoothed, default settings)."""
    frames = 800
    clip = _standing_clip(frames, np.zeros(frames))
    sink = np.zeros(frames)
    sink[400:500] = 0.03 * np.sin(np.linspace(0.0, np.pi, 100)) ** 2  # the whole pose, 3 cm into the floor at most
    root = np.array(clip.root_positions)
    root[:, 2] -= sink
    clip = MotionClip("sinks", FPS, root, clip.rotations, clip.rig)
    body = build_jointed(clip.rig)
    ref = joint_reference(clip, body)
    lowest = _foot_corners(body, ref.qpos)
    assert lowest.min() > -1e-6 and np.abs(lowest[:300]).max() < 1e-6
    assert 0.029 < ref.report["lift_m"]["max"] < 0.035
    lift = ref.positions[:, 0, 2] - (root[:, 2] + ref.report["ground_shift_m"])
    assert np.all(lift >= sink - 1e-6)
    accel = np.diff(lift, 2) / ref.dt**2
    assert np.abs(accel).max() < np.abs(np.diff(sink, 2) / ref.dt**2).max()  # m/s²: no harsher than the sink it lifts out of
