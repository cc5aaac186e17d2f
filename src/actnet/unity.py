"""Unity's conventions, converted at the boundary (the only module that knows them).

actnet's world frame is right-handed, z up, x forward, y left. Unity's is left-handed,
y up, z forward, x right. Coordinates map as ``u = C p`` with

    C = [[0, -1, 0],     unity x (right)   = -actnet y
         [0,  0, 1],     unity y (up)      =  actnet z
         [1,  0, 0]]     unity z (forward) =  actnet x

``det C = -1`` (the change of handedness). A rotation matrix maps as ``R_u = C R C^T``; for
quaternions that is ``(w, v) -> (w, -C v)``; axial vectors (angular velocity, rotation
vectors) map as ``-C w`` and polar vectors (positions, velocities) as ``C p``.

Unity's Euler angles (``Transform.eulerAngles``, degrees) rotate about z, then x, then y
(world axes), i.e. ``R = Ry(y) Rx(x) Rz(z)``; ``Mathf.DeltaAngle`` is the smallest signed
difference of two angles.
"""

from __future__ import annotations

import numpy as np

from . import transforms as tf

C = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


def position_to_unity(p: np.ndarray) -> np.ndarray:
    """Points or velocities ``(..., 3)`` from actnet's frame to Unity's."""
    p = np.asarray(p, dtype=np.float64)
    return np.stack([-p[..., 1], p[..., 2], p[..., 0]], axis=-1)


def position_from_unity(u: np.ndarray) -> np.ndarray:
    """Inverse of :func:`position_to_unity`."""
    u = np.asarray(u, dtype=np.float64)
    return np.stack([u[..., 2], -u[..., 0], u[..., 1]], axis=-1)


def axial_to_unity(w: np.ndarray) -> np.ndarray:
    """Angular velocities / rotation vectors ``(..., 3)`` to Unity's frame (``-C w``)."""
    return -position_to_unity(w)


def axial_from_unity(u: np.ndarray) -> np.ndarray:
    """Inverse of :func:`axial_to_unity`."""
    return -position_from_unity(u)


def quat_to_unity(q: np.ndarray) -> np.ndarray:
    """Quaternions ``(..., 4)`` (w, x, y, z) in actnet's frame to the same rotations in
    Unity's frame, still stored (w, x, y, z)."""
    q = np.asarray(q, dtype=np.float64)
    return np.concatenate([q[..., :1], axial_to_unity(q[..., 1:])], axis=-1)


def quat_from_unity(u: np.ndarray) -> np.ndarray:
    """Inverse of :func:`quat_to_unity`."""
    u = np.asarray(u, dtype=np.float64)
    return np.concatenate([u[..., :1], axial_from_unity(u[..., 1:])], axis=-1)


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    """Reorder to Unity's storage order ``(x, y, z, w)``."""
    return np.roll(np.asarray(q), -1, axis=-1)


def xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    return np.roll(np.asarray(q), 1, axis=-1)


def euler_from_unity_quat(q_unity: np.ndarray) -> np.ndarray:
    """Unity ``eulerAngles`` ``(..., 3)`` = (x, y, z) in degrees, ``[0, 360)``, of rotations
    already in Unity's frame (w, x, y, z)."""
    y, x, z = np.moveaxis(tf.quat_to_euler(q_unity, "YXZ"), -1, 0)
    return np.mod(np.degrees(np.stack([x, y, z], axis=-1)), 360.0)


def unity_euler(q: np.ndarray) -> np.ndarray:
    """Unity ``eulerAngles`` (degrees) of actnet-frame rotations ``(..., 4)``."""
    return euler_from_unity_quat(quat_to_unity(q))


def quat_from_unity_euler(angles_deg: np.ndarray) -> np.ndarray:
    """``Quaternion.Euler(x, y, z)`` (Unity frame, w-first) from degrees ``(..., 3)``."""
    a = np.radians(np.asarray(angles_deg, dtype=np.float64))
    return tf.euler_to_quat(np.stack([a[..., 1], a[..., 0], a[..., 2]], axis=-1), "YXZ")


def delta_angle(current_deg: np.ndarray, target_deg: np.ndarray) -> np.ndarray:
    """``Mathf.DeltaAngle``: the smallest signed difference ``target - current`` in degrees,
    in ``(-180, 180]`` (Unity: ``Repeat(target - current, 360)``, minus 360 above 180)."""
    d = np.mod(np.asarray(target_deg, dtype=np.float64) - np.asarray(current_deg, dtype=np.float64), 360.0)
    return np.where(d > 180.0, d - 360.0, d)
