"""Rotation maths, vectorised over leading axes.

Conventions (MuJoCo's): quaternions are unit ``(w, x, y, z)``, shape ``(..., 4)``;
rotation vectors are axis * angle in radians, shape ``(..., 3)``; rotation matrices are
``(..., 3, 3)`` and act on column vectors (``v' = R @ v``). ``quat_mul(a, b)`` is the
rotation ``b`` followed by ``a`` (as matrices: ``R(a) @ R(b)``).

Euler angles follow the BVH reading: an order string such as ``"ZXY"`` lists the axes of
*intrinsic* rotations, so ``R = Rz(a0) @ Rx(a1) @ Ry(a2)`` for angles ``(a0, a1, a2)``.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12


def normalize(v: np.ndarray, axis: int = -1) -> np.ndarray:
    """``v / |v|`` along ``axis``; raises on zero-length input."""
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v, axis=axis, keepdims=True)
    if np.any(n < _EPS):
        raise ValueError("cannot normalise a zero-length vector or quaternion")
    return v / n


def quat_identity(shape: tuple[int, ...] = ()) -> np.ndarray:
    """Identity quaternions of shape ``(*shape, 4)``."""
    q = np.zeros((*shape, 4))
    q[..., 0] = 1.0
    return q


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (the inverse of a unit quaternion), ``(..., 4)``."""
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` (rotation ``b`` then ``a``), broadcasting ``(..., 4)``."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v (..., 3)`` by unit quaternions ``q (..., 4)``."""
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * _cross(u, v)
    return v + w * t + _cross(u, t)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a x b`` over the last axis (3), broadcast: ``np.cross``'s arithmetic without its
    axis handling, which costs more than the products on a few vectors."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def quat_positive(q: np.ndarray) -> np.ndarray:
    """The same rotations with ``w >= 0`` (the shortest-arc representative)."""
    q = np.asarray(q, dtype=np.float64)
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Shortest-arc rotation vector (radians, angle in ``[0, pi]``) of ``q (..., 4)``."""
    q = quat_positive(q)
    w = np.clip(q[..., 0], -1.0, 1.0)
    u = q[..., 1:]
    s = np.linalg.norm(u, axis=-1)
    angle = 2.0 * np.arctan2(s, w)
    # angle / sin(angle/2); near zero use the series 2 + angle^2/12.
    small = s < 1e-8
    scale = np.where(small, 2.0 / np.where(small, np.maximum(w, _EPS), 1.0), angle / np.where(small, 1.0, s))
    return u * scale[..., None]


def rotvec_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternion of rotation vectors ``r (..., 3)`` (radians)."""
    r = np.asarray(r, dtype=np.float64)
    angle = np.linalg.norm(r, axis=-1)
    half = 0.5 * angle
    small = angle < 1e-8
    # sin(angle/2)/angle; series 1/2 - angle^2/48 near zero.
    k = np.where(small, 0.5 - angle**2 / 48.0, np.sin(half) / np.where(small, 1.0, angle))
    return np.concatenate([np.cos(half)[..., None], r * k[..., None]], axis=-1)


def quat_angle(q: np.ndarray) -> np.ndarray:
    """Rotation angle in radians, ``[0, pi]``, of ``q (..., 4)``."""
    q = np.asarray(q, dtype=np.float64)
    s = np.linalg.norm(q[..., 1:], axis=-1)
    return 2.0 * np.arctan2(s, np.abs(q[..., 0]))


def quat_between(q_from: np.ndarray, q_to: np.ndarray) -> np.ndarray:
    """Angle in radians of the rotation taking ``q_from`` to ``q_to`` (``(...,)``)."""
    return quat_angle(quat_mul(q_to, quat_conj(q_from)))


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of unit quaternions ``(..., 4)``."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """Unit quaternions (``w >= 0``) of rotation matrices ``(..., 3, 3)`` (Shepperd's method)."""
    m = np.asarray(m, dtype=np.float64)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    cands = np.stack(
        [
            np.stack([1 + trace, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
            np.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m00 - m11 - m22, m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
            np.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 - m00 + m11 - m22, m[..., 1, 2] + m[..., 2, 1]], -1),
            np.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 - m00 - m11 + m22], -1),
        ],
        axis=-2,
    )
    pick = np.argmax(np.stack([trace, m00, m11, m22], -1), axis=-1)
    q = np.take_along_axis(cands, pick[..., None, None], axis=-2)[..., 0, :]
    return quat_positive(normalize(q))


def quat_from_two_vectors(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Shortest-arc rotation taking direction ``a`` onto direction ``b`` (``(..., 3)`` each).

    For opposite vectors the rotation is half a turn about an axis perpendicular to ``a``.
    """
    a = normalize(a)
    b = normalize(b)
    # Via the half-way direction h: q = (a·h, a×h). Unlike (1 + a·b, a×b) it keeps full
    # precision when a and b are nearly opposite (a + b loses no digits there).
    half = a + b
    norm = np.linalg.norm(half, axis=-1, keepdims=True)
    opposite = norm[..., 0] < 1e-12
    if np.any(opposite):
        # Any axis perpendicular to a: cross with the coordinate axis least aligned with a.
        helper = np.eye(3)[np.argmin(np.abs(a), axis=-1)]
        half = np.where(opposite[..., None], normalize(np.cross(a, helper)), half)
        norm = np.where(opposite[..., None], 1.0, norm)
    h = half / norm
    w = np.where(opposite, 0.0, np.sum(a * h, axis=-1))
    axis = np.where(opposite[..., None], h, np.cross(a, h))
    return quat_positive(normalize(np.concatenate([w[..., None], axis], axis=-1)))


def frame_from_axes(primary: np.ndarray, secondary: np.ndarray, primary_axis: int, secondary_axis: int) -> np.ndarray:
    """Rotation matrix whose column ``primary_axis`` is ``primary`` and whose column
    ``secondary_axis`` is ``secondary`` made orthogonal to it (Gram-Schmidt); ``(..., 3, 3)``."""
    if primary_axis == secondary_axis:
        raise ValueError("primary and secondary axes must differ")
    p = normalize(primary)
    s = np.asarray(secondary, dtype=np.float64)
    s = normalize(s - np.sum(s * p, axis=-1, keepdims=True) * p)
    third = 3 - primary_axis - secondary_axis
    # Right-handed: e_i x e_j = e_k for cyclic (i, j, k).
    cyclic = (secondary_axis - primary_axis) % 3 == 1
    t = np.cross(p, s) if cyclic else np.cross(s, p)
    cols = [None, None, None]
    cols[primary_axis], cols[secondary_axis], cols[third] = p, s, t
    return np.stack(cols, axis=-1)


def slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray | float) -> np.ndarray:
    """Spherical linear interpolation along the shorter arc; ``t`` broadcasts over ``(...)``."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    dot = np.sum(q0 * q1, axis=-1)
    q1 = np.where(dot[..., None] < 0.0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    near = sin_theta < 1e-6
    safe = np.where(near, 1.0, sin_theta)
    w0 = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    w1 = np.where(near, t, np.sin(t * theta) / safe)
    return normalize(w0[..., None] * q0 + w1[..., None] * q1)


_AXIS_INDEX = {"X": 0, "Y": 1, "Z": 2}


def axis_angle_quat(axis: str, angle: np.ndarray) -> np.ndarray:
    """Quaternions of rotations by ``angle (...,)`` radians about coordinate axis ``"X"|"Y"|"Z"``."""
    angle = np.asarray(angle, dtype=np.float64)
    q = np.zeros((*angle.shape, 4))
    q[..., 0] = np.cos(0.5 * angle)
    q[..., 1 + _AXIS_INDEX[axis.upper()]] = np.sin(0.5 * angle)
    return q


def euler_to_quat(angles: np.ndarray, order: str) -> np.ndarray:
    """Quaternions of intrinsic Euler rotations: ``angles (..., 3)`` radians in ``order`` (e.g. "ZXY")."""
    order = order.upper()
    if sorted(order) != ["X", "Y", "Z"]:
        raise ValueError(f"Euler order must be a permutation of XYZ, got {order!r}")
    angles = np.asarray(angles, dtype=np.float64)
    q = axis_angle_quat(order[0], angles[..., 0])
    for i in (1, 2):
        q = quat_mul(q, axis_angle_quat(order[i], angles[..., i]))
    return q


def quat_to_euler(q: np.ndarray, order: str) -> np.ndarray:
    """Inverse of :func:`euler_to_quat`: intrinsic angles ``(..., 3)`` radians; the middle
    angle lies in ``[-pi/2, pi/2]``."""
    order = order.upper()
    if sorted(order) != ["X", "Y", "Z"]:
        raise ValueError(f"Euler order must be a permutation of XYZ, got {order!r}")
    i, j, k = (_AXIS_INDEX[c] for c in order)
    m = quat_to_matrix(q)
    # R = R_i(a) R_j(b) R_k(c); sign of the permutation decides the signs below.
    sign = 1.0 if (j - i) % 3 == 1 else -1.0
    b = np.arcsin(np.clip(sign * m[..., i, k], -1.0, 1.0))
    a = np.arctan2(-sign * m[..., j, k], m[..., k, k])
    c = np.arctan2(-sign * m[..., i, j], m[..., i, i])
    gimbal = np.abs(np.abs(sign * m[..., i, k]) - 1.0) < 1e-9
    if np.any(gimbal):
        # Gimbal lock: put all of the remaining rotation into the first angle.
        a_lock = np.arctan2(sign * m[..., k, j], m[..., j, j])
        a = np.where(gimbal, a_lock, a)
        c = np.where(gimbal, 0.0, c)
    return np.stack([a, b, c], axis=-1)
