"""Groundtruth in joint space: a clip as a ``qpos`` trajectory of the jointed body.

A clip gives each bone's world rotation; the jointed body moves only through its joints. Per
frame (the clip resampled to the physics step, root motion kept):

1. Joint rotations from bone rotations: each bone's rotation relative to its parent (ball
   joints take it whole).
2. Hinges (elbows, knees). A source skeleton's elbow bends about one axis of its own, which
   in canonical frames lies wherever that skeleton turned the upper arm about its length (30
   degrees off for CMU's conversions). Per clip, the hinge axis the motion uses (the principal
   axis of the joint's rotations) is found and the parent bone turned about its own length
   so that it becomes the body's axis; the forearm turns the same about its own length and
   the wrist takes the turn back: every joint position and the hand's world rotation stay as
   they were, only the twists of the two segments change (reported, degrees). Then the hinge keeps
   the part of the rotation about its axis (the swing-twist decomposition's twist); the rest
   is lost and reported (degrees, per hinge).
3. Limits: a ball rotation beyond its cone is shortened to the cone, a hinge angle clamped
   to its range; the fraction of clamped frames is reported per joint.
4. Smoothing: every joint's rotation and the root's position are smoothed over time with a
   Gaussian of ``smoothing_s`` (20 ms by default; in the tangent space of each frame). Resampling to the
   physics step interpolates between source frames, which leaves a kink in the velocity at
   every source frame, and mocap has jitter: both ask for accelerations no torque limit
   allows. The Gaussian passes 82 % of 5 Hz and 45 % of 10 Hz (-3 dB at 6.6 Hz, about the
   6 Hz cut-off biomechanics filters gait data with, Winter 2009);
   how far it moved the joints is reported (mm). Past the clip's ends the Gaussian sees the
   end frames' point reflections (the motion continued at its pace), so that a clip that
   starts or ends in motion (7 of the 17 reference mocap clips start at 0.56 to 2.0 m/s, and
   every slice of a walk does) keeps its speed there; repeating the end frames halved it,
   an acceleration of about 12 m/s² over the first 40 ms of a 1.2 m/s walk. A reflection
   keeps the end frames themselves as captured (their jitter, a millimetre or so, is not
   filtered there); the velocity at the ends is filtered as everywhere.
5. The pose is rebuilt by forward kinematics and grounded (:mod:`actnet.sim.grounding`): the
   floor goes where the stance feet stand, a rigid foot box that would reach into the floor
   at a toe-off is turned about its ankle towards level, and where a foot still would, the
   pose is lifted; no reference foot is ever in the floor. The shift, the feet's turns and
   the lift are reported, and how high the feet stay above the floor in their stance frames
   (``stance_clearance_m``: the 10th percentile of the per-frame lowest foot point).

Velocities are MuJoCo's own finite differences of consecutive ``qpos`` (``mj_differentiatePos``),
so integrating them with the physics step reproduces the trajectory.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from .. import transforms as tf
from ..motion.clip import MotionClip
from ..rig import BONES, PARENTS, REST_DIRECTIONS, local_rotations, world_rotations
from .grounding import floor_lift, gaussian_weights, level_feet, lowest_foot_points, smooth_turns, stance_floor, turn_report
from .jointed_body import FOOT_BONES, JOINTS, JointedBody

_INSIDE = np.radians(0.01)  # clamp this far inside a limit, so a reference never starts on it


@dataclass
class JointReference:
    """A clip in the jointed body's coordinates, at the physics step.

    Attributes:
        name: clip label.
        dt: physics step, s.
        qpos: ``(K, nq)`` the body's joint positions (root: Hips position m and quaternion;
            joints in tree order).
        qvel: ``(K, nv)`` its velocities (root: linear m/s world, angular rad/s body; joints: rad/s).
        positions: ``(K, 16, 3)`` m, the bones' joints after projection, clamping and grounding.
        rotations: ``(K, 16, 4)`` world rotations of the bones, likewise.
        report: ``hinge_retwist_deg`` (per hinge: the parent's turn that aligned the axes),
            ``hinge_lost_deg`` (per hinge: mean and max angle dropped by the projection),
            ``clamped`` (per joint: fraction of frames at a limit), ``smoothing``,
            ``stance_clearance_m`` and the grounding's (:mod:`actnet.sim.grounding`)
            ``ground_shift_m``, ``floor_from``, ``feet_levelled`` (per foot: the fraction of
            frames turned by more than a degree, their mean and largest turn, degrees) and
            ``lift_m`` (mean and largest).
    """

    name: str
    dt: float
    qpos: np.ndarray
    qvel: np.ndarray
    positions: np.ndarray
    rotations: np.ndarray
    report: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return len(self.qpos)


def joint_reference(clip: MotionClip, body: JointedBody, smoothing_s: float = 0.02) -> JointReference:
    """The clip (any frame rate, root motion kept) as a trajectory of ``body``; see the module
    docstring for each step. ``smoothing_s``: the Gaussian's standard deviation, s (0: none)."""
    dt = float(body.model.opt.timestep)
    clip = clip.resample(dt) if abs(clip.fps * dt - 1.0) > 1e-9 else clip
    local = tf.quat_positive(local_rotations(clip.rotations))
    root = np.array(clip.root_positions, dtype=np.float64)
    _check_root_speed(clip.label, root, dt)
    report: dict = {"hinge_lost_deg": {}, "clamped": {}, "hinge_retwist_deg": {}}
    for name in (n for n in BONES if JOINTS.get(n) and JOINTS[n].kind == "hinge"):
        report["hinge_retwist_deg"][name] = round(float(np.degrees(_align_hinge(local, BONES.index(name)))), 4)
    for b, name in enumerate(BONES[1:], start=1):
        local[:, b], lost, clamped = _fit_joint(local[:, b], name)
        report["clamped"][name] = round(float(clamped.mean()), 6)
        if lost is not None:
            report["hinge_lost_deg"][name] = {"mean": round(float(np.degrees(lost).mean()), 4), "max": round(float(np.degrees(lost).max()), 4)}
    if smoothing_s > 0:
        before = clip.rig.forward_kinematics(root, world_rotations(local))
        root, local = _smooth(root, local, smoothing_s / dt)
        for b, name in enumerate(BONES[1:], start=1):
            local[:, b] = _fit_joint(local[:, b], name)[0]  # smoothing stays inside; make sure
        moved = np.linalg.norm(clip.rig.forward_kinematics(root, world_rotations(local)) - before, axis=-1)
        report["smoothing"] = {"sigma_s": smoothing_s, "moved_mean_mm": round(float(moved.mean() * 1e3), 4), "moved_max_mm": round(float(moved.max() * 1e3), 4)}
    positions, local = _ground(body, clip.rig.forward_kinematics(root, world_rotations(local)), local, dt, smoothing_s, report)
    rotations = world_rotations(local)
    report["stance_clearance_m"] = round(float(np.percentile(lowest_foot_points(body, positions, rotations), 10)), 6)
    qpos = _qpos(body, positions[:, 0], local)
    return JointReference(clip.label, dt, qpos, _qvel(body, qpos, dt), positions, rotations, report)


def _ground(body: JointedBody, positions: np.ndarray, local: np.ndarray, dt: float, smoothing_s: float, report: dict) -> tuple[np.ndarray, np.ndarray]:
    """Step 5 (:mod:`actnet.sim.grounding`) on the pose ``positions (K, 16, 3)`` m, ``local
    (K, 16, 4)``: the floor from the stance feet, feet levelled where they would reach into
    it (then held in the ankles' range; the turns smoothed as every joint is, so that they
    begin and end without a kink), the pose lifted where a foot still would. Returns the new positions and joint rotations; adds ``ground_shift_m``,
    ``floor_from``, ``feet_levelled`` and ``lift_m`` to ``report``."""
    positions, local = positions.copy(), local.copy()
    floor, report["floor_from"] = stance_floor(body, positions, world_rotations(local), dt)
    positions[..., 2] -= floor
    report["ground_shift_m"] = round(-floor, 6)
    rotations = world_rotations(local)
    turned = level_feet(body, positions, rotations)
    feet = [BONES.index(name) for name in FOOT_BONES]
    before = local[:, feet].copy()
    for b, name in zip(feet, FOOT_BONES):
        local[:, b] = _fit_joint(tf.quat_mul(tf.quat_conj(rotations[:, PARENTS[b]]), turned[name]), name)[0]
    if smoothing_s > 0:  # a turn begins and ends where a foot meets the floor: without kinks
        local[:, feet] = smooth_turns(before, local[:, feet], smoothing_s / dt)
        for b, name in zip(feet, FOOT_BONES):
            local[:, b] = _fit_joint(local[:, b], name)[0]
    report["feet_levelled"] = turn_report(before, local[:, feet])
    lift = floor_lift(body, positions, world_rotations(local), dt)
    positions[..., 2] += lift[:, None]
    report["lift_m"] = {"mean": round(float(lift.mean()), 6), "max": round(float(lift.max()), 6)}
    return positions, local


#: Fastest the Hips of a clip may move, m/s (a sprinter peaks near 12): beyond it a frame is
#: an error in the file, and a body on a floor would be flung.
MAX_ROOT_SPEED_M_S = 30.0


def _check_root_speed(label: str, root: np.ndarray, dt: float) -> None:
    """Refuse a clip whose Hips jump faster than :data:`MAX_ROOT_SPEED_M_S` between frames."""
    if len(root) < 2:
        return
    speed = np.linalg.norm(np.diff(root, axis=0), axis=-1) / dt
    worst = int(np.argmax(speed))
    if speed[worst] > MAX_ROOT_SPEED_M_S:
        raise ValueError(f"{label}: the Hips move {speed[worst]:.3g} m/s at {worst * dt:.3f} s (more than {MAX_ROOT_SPEED_M_S:g} m/s): a broken frame, not motion a jointed body can follow")


def _smooth(root: np.ndarray, local: np.ndarray, sigma_frames: float) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian smoothing over frames of ``root (K, 3)`` and of the rotations ``(K, 16, 4)``
    (each frame moved by the weighted mean of its neighbours' offsets from it, in its tangent
    space); frames past the ends are the end frames' point reflections
    (:func:`_reflect_ends`), so that a clip that starts or ends in motion keeps its speed
    there (repeating the end frames would halve it, as if the motion began from rest)."""
    weights = gaussian_weights(sigma_frames)
    root_ext, local_ext = _reflect_ends(root, local, len(weights) // 2)
    index = np.arange(len(root))[:, None] + np.arange(len(weights))[None]  # (K, W), into the extended frames
    smooth_root = np.tensordot(root_ext[index], weights, axes=([1], [0]))
    inverse = tf.quat_conj(local)
    mean = np.zeros(local.shape[:-1] + (3,))
    for j, w in enumerate(weights):
        mean += w * tf.quat_to_rotvec(tf.quat_positive(tf.quat_mul(inverse, local_ext[index[:, j]])))
    return smooth_root, tf.quat_mul(local, tf.rotvec_to_quat(mean))


def _reflect_ends(root: np.ndarray, local: np.ndarray, radius: int) -> tuple[np.ndarray, np.ndarray]:
    """``root (K, 3)`` and ``local (K, 16, 4)`` extended by ``radius`` frames at each end:
    frame ``-i`` is frame ``i`` reflected through frame 0 (``2 x_0 - x_i``; ``q_0 q_i^-1
    q_0``, the same turn from frame 0 the other way), and likewise past the last frame
    (clips shorter than ``radius`` reflect their farthest frame again)."""
    last = len(root) - 1
    before = np.clip(np.arange(radius, 0, -1), 0, last)  # frames radius .. 1 give -radius .. -1
    after = np.clip(last - np.arange(1, radius + 1), 0, last)  # frames last-1 .. give last+1 ..

    def mirrored(end: int, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pivot = local[end][None]
        return 2.0 * root[end] - root[frames], tf.quat_mul(tf.quat_mul(pivot, tf.quat_conj(local[frames])), pivot)
    (root_before, local_before), (root_after, local_after) = mirrored(0, before), mirrored(last, after)
    return np.concatenate([root_before, root, root_after]), np.concatenate([local_before, local, local_after])


def _align_hinge(local: np.ndarray, bone: int) -> float:
    """Turn the parent of hinge ``bone`` about its own segment so that the clip's hinge axis
    becomes the body's (in place on ``local (K, 16, 4)``); returns the turn, radians."""
    parent = PARENTS[bone]
    along = tf.normalize(np.asarray(local_rest_direction(bone)))  # the parent's segment, its own frame
    model_axis = np.asarray(JOINTS[BONES[bone]].axis, dtype=np.float64)
    rotvec = tf.quat_to_rotvec(local[:, bone])
    if np.sqrt(np.mean(np.sum(rotvec**2, axis=-1))) < np.radians(5.0):
        return 0.0  # barely bends: the axis is noise
    _, vectors = np.linalg.eigh(rotvec.T @ rotvec)
    clip_axis = vectors[:, -1] * (1.0 if np.mean(rotvec @ vectors[:, -1]) >= 0 else -1.0)
    clip_axis = clip_axis - along * (clip_axis @ along)  # the part a turn about the segment can reach
    if np.linalg.norm(clip_axis) < 1e-6:
        return 0.0
    clip_axis /= np.linalg.norm(clip_axis)
    angle = float(np.arctan2(np.cross(model_axis, clip_axis) @ along, model_axis @ clip_axis))
    # The parent and the hinge bone both turn by ``turn`` about their (shared) segment
    # direction; the hinge's children keep their world rotations.
    turn = tf.rotvec_to_quat(along * angle)  # takes the body's axis onto the clip's
    local[:, parent] = tf.quat_mul(local[:, parent], turn)
    local[:, bone] = tf.quat_mul(tf.quat_mul(tf.quat_conj(turn), local[:, bone]), turn)
    for child in (c for c, p in enumerate(PARENTS) if p == bone):
        local[:, child] = tf.quat_mul(tf.quat_conj(turn), local[:, child])
    return angle


def local_rest_direction(bone: int) -> np.ndarray:
    """The direction from the parent's joint to ``bone``'s joint in the T-pose (= the
    parent's frame)."""
    return REST_DIRECTIONS[PARENTS[bone]]


def _fit_joint(q: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """``(K, 4)`` joint rotations the joint can take, the hinge's lost angle (rad) or None, and
    which frames were clamped."""
    spec = JOINTS[name]
    if spec.kind == "hinge":
        axis = np.asarray(spec.axis)
        angle = 2.0 * np.arctan2(q[:, 1:] @ axis, q[:, 0])
        angle = (angle + np.pi) % (2 * np.pi) - np.pi
        lo, hi = np.radians(spec.range_deg)
        clamped = (angle < lo) | (angle > hi)
        twist = tf.rotvec_to_quat(np.clip(angle, lo + _INSIDE, hi - _INSIDE)[:, None] * axis)
        lost = tf.quat_angle(tf.quat_mul(tf.quat_conj(tf.rotvec_to_quat(angle[:, None] * axis)), q))
        return twist, lost, clamped
    rotvec = tf.quat_to_rotvec(q)
    angle = np.linalg.norm(rotvec, axis=-1)
    limit = np.radians(spec.range_deg) - _INSIDE
    clamped = angle > limit
    scale = np.where(clamped, limit / np.maximum(angle, 1e-12), 1.0)
    return tf.rotvec_to_quat(rotvec * scale[:, None]), None, clamped


def _qpos(body: JointedBody, root: np.ndarray, local: np.ndarray) -> np.ndarray:
    """``(K, nq)`` from the Hips positions ``(K, 3)`` and joint rotations ``(K, 16, 4)``."""
    model = body.model
    qpos = np.zeros((len(root), body.nq))
    qpos[:, :3] = root
    qpos[:, 3:7] = local[:, 0]
    for b, name in enumerate(BONES[1:], start=1):
        adr = model.jnt_qposadr[model.joint(name).id]
        if JOINTS[name].kind == "ball":
            qpos[:, adr : adr + 4] = local[:, b]
        else:
            axis = np.asarray(JOINTS[name].axis)
            qpos[:, adr] = 2.0 * np.arctan2(local[:, b, 1:] @ axis, local[:, b, 0])
    return qpos


def _qvel(body: JointedBody, qpos: np.ndarray, dt: float) -> np.ndarray:
    """``(K, nv)``: the velocity that takes frame k to frame k+1 in one step (the last repeats)."""
    qvel = np.zeros((len(qpos), body.nv))
    full = np.zeros(body.model.nv)
    a, b = body.full_qpos(qpos[0]), body.full_qpos(qpos[0])
    for k in range(len(qpos) - 1):
        a[: body.nq], b[: body.nq] = qpos[k], qpos[k + 1]
        mujoco.mj_differentiatePos(body.model, full, dt, a, b)
        qvel[k] = full[: body.nv]
    if len(qpos) > 1:
        qvel[-1] = qvel[-2]
    return qvel
