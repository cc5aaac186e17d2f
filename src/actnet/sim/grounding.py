"""Putting a reference's feet on the floor: the jointed body's rigid foot boxes against a clip's feet.

A captured foot bends at its toes; the body's foot is one rigid box from the heel to the
toes. At a toe-off the captured foot pitches 25 to 65 degrees about the ankle while its toes
stay on the floor, and the rigid box's toe corner dips centimetres below where the real toes
were. Grounding a clip by its single lowest foot point puts that dipped corner on the floor,
and every flat stance above it then hovers (2 to 5 cm on CMU clips). Instead, per clip:

1. **The floor from the stance feet**: the floor goes where the feet stand, the median over
   the frames where a foot is still (its ankle slower than :data:`STILL_M_S`) of that foot's
   lowest box corner. A clip where no foot is ever still is grounded by its lowest foot
   point.
2. **Levelled feet**: a foot box that then reaches below the floor is turned about its ankle
   towards level (its heading kept), by the least fraction of the way that brings its lowest
   corner onto the floor (the rigid box pivots on its toe edge, as the toes would bend); then
   held within the ankle's range. The ankle and every other joint stay where they are: only
   the foot's rotation changes.
3. **Lifted poses**: where a foot is still in the floor (the ankle itself lower than the box
   is deep, or the ankle's range forbids the level foot), the whole pose goes up by that
   depth, smoothed over time (:data:`LIFT_SMOOTHING_S`) so that it adds no jerk; no foot
   corner of the result is below the floor.
"""

from __future__ import annotations

import numpy as np

from .. import transforms as tf
from ..rig import BONES
from .jointed_body import FOOT_BONES, JointedBody, foot_box

#: A foot whose ankle moves slower than this (m/s, 3-D) stands.
STILL_M_S = 0.1
#: A foot's turn towards level counted in the report, degrees.
TURN_REPORTED_DEG = 1.0
#: The Gaussian (s) the pose's lift is smoothed with.
LIFT_SMOOTHING_S = 0.05
_BISECTIONS = 40


def lowest_foot_points(body: JointedBody, positions: np.ndarray, rotations: np.ndarray, feet: tuple[str, ...] = FOOT_BONES) -> np.ndarray:
    """``(K,)`` m: per frame, the lowest z of the corners of the ``feet``'s boxes, for bones at
    ``positions (K, 16, 3)`` m and ``rotations (K, 16, 4)`` (world)."""
    lowest = np.full(len(positions), np.inf)
    for name in feet:
        b = BONES.index(name)
        lowest = np.minimum(lowest, _lowest_corner(body, positions[:, b], rotations[:, b], b))
    return lowest


def _lowest_corner(body: JointedBody, ankle: np.ndarray, rotation: np.ndarray, bone: int) -> np.ndarray:
    """``(K,)`` m: the lowest z of foot ``bone``'s box with its ankle at ``ankle (K, 3)`` m
    and its world rotation ``rotation (K, 4)``."""
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    centre, half = foot_box(body.rig, bone)
    world = ankle[:, None, :] + tf.quat_rotate(rotation[:, None, :], (centre + corners * half)[None])
    return world[..., 2].min(axis=1)


def stance_floor(body: JointedBody, positions: np.ndarray, rotations: np.ndarray, dt: float) -> tuple[float, str]:
    """The floor's height (m, in the pose's frame) under ``positions (K, 16, 3)`` m and world
    ``rotations (K, 16, 4)`` at step ``dt`` s, and what set it: ``"stance"`` (the median lowest
    box corner of the feet while still) or ``"lowest point"`` (no foot is ever still)."""
    feet = [BONES.index(name) for name in FOOT_BONES]
    lowest = np.stack([_lowest_corner(body, positions[:, b], rotations[:, b], b) for b in feet], axis=1)  # (K, 2)
    if len(positions) < 2:
        return float(lowest.min()), "lowest point"
    still = np.linalg.norm(np.gradient(positions[:, feet], dt, axis=0), axis=-1) < STILL_M_S
    return (float(np.median(lowest[still])), "stance") if still.any() else (float(lowest.min()), "lowest point")


def level_feet(body: JointedBody, positions: np.ndarray, rotations: np.ndarray) -> dict[str, np.ndarray]:
    """Per foot (:data:`FOOT_BONES`), its world rotations ``(K, 4)`` turned towards level where
    its box reaches below the floor (z = 0), for bones at ``positions (K, 16, 3)`` m with world
    ``rotations (K, 16, 4)``."""
    return {name: _level_foot(body, positions[:, BONES.index(name)], rotations[:, BONES.index(name)], BONES.index(name)) for name in FOOT_BONES}


def turn_report(before: np.ndarray, after: np.ndarray) -> dict:
    """Per foot, how far the feet's joint rotations ``after (K, 2, 4)`` are turned from
    ``before (K, 2, 4)``: the fraction of frames turned by more than
    :data:`TURN_REPORTED_DEG` (a stance foot on the floor's median is turned by less, where
    capture noise has it a millimetre low), and the mean and largest turn of those, degrees."""
    report = {}
    for i, name in enumerate(FOOT_BONES):
        degrees = np.degrees(tf.quat_angle(tf.quat_mul(tf.quat_conj(before[:, i]), after[:, i])))
        degrees = degrees[degrees > TURN_REPORTED_DEG]
        report[name] = {"fraction": round(len(degrees) / len(before), 6), "mean_deg": round(float(degrees.mean()), 4) if len(degrees) else 0.0, "max_deg": round(float(degrees.max()), 4) if len(degrees) else 0.0}
    return report


def smooth_turns(before: np.ndarray, after: np.ndarray, sigma_frames: float) -> np.ndarray:
    """``(K, ..., 4)``: rotations ``before`` turned by the turns that take them to ``after``
    (same shape), each turn's rotation vector smoothed over frames by a Gaussian of
    ``sigma_frames``: frames no foot was turned on stay as they were, and a turn begins and
    ends without a kink."""
    turn = tf.quat_to_rotvec(tf.quat_positive(tf.quat_mul(tf.quat_conj(before), after)))
    return tf.quat_mul(before, tf.rotvec_to_quat(gaussian(turn, sigma_frames)))


def floor_lift(body: JointedBody, positions: np.ndarray, rotations: np.ndarray, dt: float) -> np.ndarray:
    """``(K,)`` m: how far to raise each pose of ``positions (K, 16, 3)`` m, world ``rotations
    (K, 16, 4)`` at step ``dt`` s so that no foot corner is below the floor, smoothed by a
    Gaussian of :data:`LIFT_SMOOTHING_S` (never less than the depth it lifts out of)."""
    return _smooth_cover(np.maximum(0.0, -lowest_foot_points(body, positions, rotations)), LIFT_SMOOTHING_S / dt)


def _level_foot(body: JointedBody, ankle: np.ndarray, rotation: np.ndarray, bone: int) -> np.ndarray:
    """Foot ``bone``'s world rotations ``(K, 4)`` turned towards level by the least fraction
    that lifts the box's lowest corner onto the floor (all the way where level is not enough)."""
    level = _heading(rotation)
    inside = _lowest_corner(body, ankle, rotation, bone) < 0.0
    t = inside.astype(np.float64)  # 0: as it is; 1: level (where level is not enough either)
    bisect = np.flatnonzero(inside & (_lowest_corner(body, ankle, level, bone) >= 0.0))
    lo, hi = np.zeros(len(bisect)), np.ones(len(bisect))
    for _ in range(_BISECTIONS):  # the least t in [0, 1] with the corner on the floor
        mid = 0.5 * (lo + hi)
        clear = _lowest_corner(body, ankle[bisect], tf.slerp(rotation[bisect], level[bisect], mid), bone) >= 0.0
        hi, lo = np.where(clear, mid, hi), np.where(clear, lo, mid)
    t[bisect] = hi
    return tf.slerp(rotation, level, t)


def _heading(rotation: np.ndarray) -> np.ndarray:
    """``(K, 4)``: the twist of ``rotation (K, 4)`` about the vertical (its swing-twist
    decomposition): the foot level, turned as ``rotation`` turns it seen from above, also
    where it points its toes at the floor."""
    twist = np.zeros_like(rotation)
    twist[:, 0], twist[:, 3] = rotation[:, 0], rotation[:, 3]
    return tf.normalize(twist)


def _smooth_cover(depth: np.ndarray, sigma_frames: float) -> np.ndarray:
    """``(K,)``: ``depth (K,)`` smoothed by a Gaussian of ``sigma_frames`` after a running
    maximum over the Gaussian's support, so that the result is at least ``depth`` everywhere."""
    if not depth.any():
        return depth
    index, weights = gaussian_window(len(depth), sigma_frames)
    cover = depth[index].max(axis=1)[index] @ weights
    return np.maximum(cover, depth)  # the cover is at least the depth but for the weights' rounding


def gaussian(values: np.ndarray, sigma_frames: float) -> np.ndarray:
    """``values (K, ...)`` smoothed over frames by a Gaussian of ``sigma_frames`` (out to
    3 sigma; frames past the ends repeat the first and last)."""
    index, weights = gaussian_window(len(values), sigma_frames)
    return np.tensordot(values[index], weights, axes=([1], [0]))


def gaussian_weights(sigma_frames: float) -> np.ndarray:
    """``(W,)``: a Gaussian of ``sigma_frames`` over the offsets ``-r .. r`` frames (``r``:
    3 sigma, at least 1), summing to 1."""
    radius = max(1, int(np.ceil(3 * sigma_frames)))
    weights = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma_frames) ** 2)
    return weights / weights.sum()


def gaussian_window(count: int, sigma_frames: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`gaussian_weights` over ``count`` frames: ``index (count, W)``, per frame the
    frames of its support clipped to ``[0, count)``, and the ``weights (W,)``."""
    weights = gaussian_weights(sigma_frames)
    radius = len(weights) // 2
    return np.clip(np.arange(count)[:, None] + np.arange(-radius, radius + 1)[None], 0, count - 1), weights
