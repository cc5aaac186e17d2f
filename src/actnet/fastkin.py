"""Compiled kinematics kernels (numba, cached on disk) for the rig's hot paths.

Each kernel equals a vectorised numpy formula of :mod:`actnet.transforms`; tests compare them.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True, inline="always")
def rotate(qw, qx, qy, qz, vx, vy, vz):  # pragma: no cover - compiled
    """Vector ``(vx, vy, vz)`` rotated by the unit quaternion ``(qw, qx, qy, qz)``:
    ``v + 2w (u x v) + 2 u x (u x v)``; returns a 3-tuple."""
    tx = 2.0 * (qy * vz - qz * vy)
    ty = 2.0 * (qz * vx - qx * vz)
    tz = 2.0 * (qx * vy - qy * vx)
    return (
        vx + qw * tx + (qy * tz - qz * ty),
        vy + qw * ty + (qz * tx - qx * tz),
        vz + qw * tz + (qx * ty - qy * tx),
    )


@numba.njit(cache=True, nogil=True, inline="always")
def mul_conj(aw, ax, ay, az, bw, bx, by, bz):  # pragma: no cover - compiled
    """The quaternion ``a * conj(b)`` (the rotation from ``b`` to ``a``); returns a 4-tuple."""
    bx, by, bz = -bx, -by, -bz
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


@numba.njit(cache=True, nogil=True)
def forward_kinematics(root, rotations, offsets, parents, out):  # pragma: no cover - compiled
    """Joint positions: ``out[t, b] = out[t, parent] + rotate(rotations[t, parent], offsets[b])``.

    root ``(T, 3)``; rotations ``(T, n, 4)``; offsets ``(n, 3)``; parents ``(n,)`` with
    parents[0] = -1 and parents before children; out ``(T, n, 3)``.
    """
    for t in range(rotations.shape[0]):
        out[t, 0, 0], out[t, 0, 1], out[t, 0, 2] = root[t, 0], root[t, 1], root[t, 2]
        for b in range(1, rotations.shape[1]):
            p = parents[b]
            q, v = rotations[t, p], offsets[b]
            rx, ry, rz = rotate(q[0], q[1], q[2], q[3], v[0], v[1], v[2])
            out[t, b, 0] = out[t, p, 0] + rx
            out[t, b, 1] = out[t, p, 1] + ry
            out[t, b, 2] = out[t, p, 2] + rz


def fk(root: np.ndarray, rotations: np.ndarray, offsets: np.ndarray, parents) -> np.ndarray:
    """Positions ``(..., n, 3)`` for any leading shape of ``rotations (..., n, 4)``."""
    rotations = np.asarray(rotations, dtype=np.float64)
    lead = rotations.shape[:-2]
    n = rotations.shape[-2]
    rot = np.ascontiguousarray(rotations.reshape(-1, n, 4))
    r = np.ascontiguousarray(np.broadcast_to(np.asarray(root, dtype=np.float64), lead + (3,)).reshape(-1, 3))
    out = np.empty((rot.shape[0], n, 3))
    forward_kinematics(r, rot, np.ascontiguousarray(offsets, dtype=np.float64), np.asarray(parents, dtype=np.int64), out)
    return out.reshape(lead + (n, 3))
