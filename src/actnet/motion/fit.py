"""Fitting the rig's pose to source joint positions (inverse kinematics by least squares).

A 16-bone rig cannot follow every source skeleton exactly: the source may have joints between
the mapped ones (clavicles, a lower back, two neck joints) that change the distances between
mapped joints over time, while the rig's bones are rigid. :func:`fit_pose` finds, frame by
frame, the Hips position and the world rotations of the bones that carry other joints (Hips,
Spine, Chest, upper and lower limbs) that put the rig's joints closest to the source's, in the
weighted least-squares sense, with a weak pull towards prior rotations. The pull only decides
what the positions leave free (a limb's twist about its own segment, the spine's share of a
bend); the leaf bones (Head, Hands, Feet) carry no joint and keep their prior rotations.

Solved by Gauss-Newton, vectorised over frames: the residuals are the weighted joint errors
(metres) and the prior's rotation vectors (radians, times ``sqrt(prior_weight)``); the unknowns
are the root translation and a rotation increment ``exp(delta) q`` per fitted bone.
"""

from __future__ import annotations

import numpy as np

from .. import transforms as tf
from ..rig import CHAIN_CHILD, NUM_BONES, PARENTS

#: Frames fitted at once (each holds a 48 x 33 Jacobian, about 13 kB).
CHUNK_FRAMES = 4096
#: Bones that carry another bone's joint: their rotation moves joints, so it is fitted.
CARRIERS: tuple[int, ...] = tuple(sorted({p for p in PARENTS if p >= 0}))
_CHILDREN: dict[int, tuple[int, ...]] = {b: tuple(c for c in range(NUM_BONES) if PARENTS[c] == b) for b in range(NUM_BONES)}


def _subtree(b: int) -> list[int]:
    """Bone ``b`` and every bone below it."""
    out = [b]
    for c in _CHILDREN[b]:
        out += _subtree(c)
    return out


_SUBTREES: dict[int, list[int]] = {b: _subtree(b) for b in range(NUM_BONES)}
assert all(CHAIN_CHILD[b] in _CHILDREN[b] for b in CARRIERS)


def _forward(root: np.ndarray, rotations: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Joint positions ``(F, 16, 3)``: the rig's forward kinematics (compiled; imported here so
    that reading this module needs no numba)."""
    from .. import fastkin

    return fastkin.fk(root, rotations, offsets, PARENTS)


def _skew(v: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` matrices with ``skew(v) @ x = v x x``."""
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2)


def _jacobian(rotations: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """``(F, 16*3, 3 + 3*len(CARRIERS))``: joint positions against the root translation and a
    world-frame rotation increment of each carrier bone."""
    frames = rotations.shape[0]
    jac = np.zeros((frames, NUM_BONES, 3, 3 + 3 * len(CARRIERS)))
    jac[:, :, :, :3] = np.eye(3)
    for col, b in enumerate(CARRIERS):
        for c in _CHILDREN[b]:
            # d(R_b o_c) = delta x (R_b o_c): every joint below c moves with it.
            block = -_skew(tf.quat_rotate(rotations[:, b], offsets[c]))
            for k in _SUBTREES[c]:
                jac[:, k, :, 3 + 3 * col : 6 + 3 * col] = block
    return jac.reshape(frames, NUM_BONES * 3, -1)


def fit_pose(
    targets: np.ndarray,
    offsets: np.ndarray,
    prior: np.ndarray,
    weights: np.ndarray,
    prior_weight: float = 1e-4,
    iterations: int = 6,
    start: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The Hips positions and world rotations that best place the rig's joints on ``targets``.

    Args:
        targets: ``(F, 16, 3)`` metres: where each rig joint should be.
        offsets: ``(16, 3)`` metres: the rig's joint offsets (parent frames).
        prior: ``(F, 16, 4)`` start rotations; the result stays near them where the targets do
            not decide (and leaf bones keep them).
        weights: ``(16,)`` weight of each joint's squared error (0: not a target).
        prior_weight: m^2 per rad^2: cost of turning a carrier bone away from its prior, next to
            a squared joint error.
        iterations: Gauss-Newton steps.
        start: ``(root, rotations)`` to start from (default: the targets' Hips and the prior).

    Returns:
        ``root (F, 3)`` and ``rotations (F, 16, 4)``.
    """
    root, rot = (targets[:, 0], prior) if start is None else start
    if len(targets) > CHUNK_FRAMES:  # frames are independent: bound the memory of the Jacobians
        parts = [
            fit_pose(targets[i : i + CHUNK_FRAMES], offsets, prior[i : i + CHUNK_FRAMES], weights, prior_weight, iterations,
                     (root[i : i + CHUNK_FRAMES], rot[i : i + CHUNK_FRAMES]))
            for i in range(0, len(targets), CHUNK_FRAMES)
        ]  # fmt: skip
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
    root, rot = np.array(root, dtype=np.float64), np.array(rot, dtype=np.float64)
    sw = np.repeat(np.sqrt(np.asarray(weights, dtype=np.float64)), 3)
    n = 3 + 3 * len(CARRIERS)
    damping = np.zeros((n, n))
    damping[3:, 3:] = prior_weight * np.eye(n - 3)
    for _ in range(iterations):
        err = (_forward(root, rot, offsets) - targets).reshape(len(rot), -1) * sw
        jac = _jacobian(rot, offsets) * sw[:, None]
        away = tf.quat_to_rotvec(tf.quat_mul(rot[:, CARRIERS], tf.quat_conj(prior[:, CARRIERS]))).reshape(len(rot), -1)
        jac_t = jac.transpose(0, 2, 1)
        lhs = jac_t @ jac + damping
        rhs = (jac_t @ err[..., None])[..., 0]
        rhs[:, 3:] += prior_weight * away
        step = -np.linalg.solve(lhs, rhs[..., None])[..., 0]
        root += step[:, :3]
        turn = tf.rotvec_to_quat(step[:, 3:].reshape(len(rot), len(CARRIERS), 3))
        rot[:, CARRIERS] = tf.quat_mul(turn, rot[:, CARRIERS])
    return root, tf.quat_positive(rot / np.linalg.norm(rot, axis=-1, keepdims=True))


def refit_offsets(
    targets: np.ndarray, root: np.ndarray, rotations: np.ndarray, offsets: np.ndarray, weights: np.ndarray
) -> np.ndarray:
    """``(16, 3)`` offsets that, for the pose ``root (F, 3)``, ``rotations (F, 16, 4)``, bring the
    joints closer to ``targets (F, 16, 3)`` in the weighted least-squares sense.

    One sweep of exact coordinate descent from the Hips down: each offset moves its whole
    subtree, so it takes the weighted mean error of that subtree, seen in the parent's frame."""
    weights = np.asarray(weights, dtype=np.float64)
    out = np.array(offsets, dtype=np.float64)
    pos = _forward(root, rotations, out)
    for c in range(1, NUM_BONES):
        sub, p = _SUBTREES[c], PARENTS[c]
        w = weights[sub]
        if w.sum() <= 0:
            continue
        err = targets[:, sub] - pos[:, sub]
        local = tf.quat_rotate(tf.quat_conj(rotations[:, p])[:, None], err)
        delta = np.einsum("fkj,k->j", local, w) / (len(rotations) * w.sum())
        out[c] += delta
        pos[:, sub] += tf.quat_rotate(rotations[:, p], delta)[:, None]
    return out
