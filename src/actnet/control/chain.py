"""Joint-gap correction: linear velocities that keep the free body's bones connected.

A controller that predicts each bone's linear velocity on its own lets small errors open the
joints. Here every bone but the Hips takes, instead, the linear velocity that puts its joint,
one control step later, where its parent's segment will carry it: the parent's joint moved by
its own (corrected) velocity and its frame turned by its angular velocity, carrying the child's
offset as the groundtruth pose shows it (the groundtruth is a rigid, connected body, so the
offset of a child in its parent's frame is read off the target pose, no rig needed). The
follower's actuation reaches the commanded velocities within the step, so the joints close.
The Hips' velocity and every angular velocity are the controller's own.

    p_c' = p_p' + exp(w_p dt) q_p * o_c,   o_c = conj(q*_p) * (p*_c - p*_p),   v_c = (p_c' - p_c) / dt

``amount`` blends: 0 keeps the controller's velocities, 1 takes the chain's.
"""

from __future__ import annotations

import numpy as np

from .. import transforms as tf
from ..rig import PARENTS

#: What actnet's network-driven controllers use unless told otherwise: cross-validated by
#: clip it keeps every joint closed at 0 to 3 steps of latency for a position error within
#: 0.4 % of the uncorrected network's (docs/RESULTS.md).
DEFAULT_GAP_CORRECTION = 1.0


def chain_velocities(
    pos: np.ndarray, quat: np.ndarray, target_pos: np.ndarray, target_quat: np.ndarray, v: np.ndarray, w: np.ndarray, dt: float, amount: float = 1.0
) -> np.ndarray:
    """``(16, 3)`` m/s linear velocities: ``v`` with every non-root bone's replaced (by
    ``amount``) by the one that keeps it on its parent's segment.

    Args:
        pos, quat: ``(16, 3)`` m and ``(16, 4)``: the follower's joints and orientations, world.
        target_pos, target_quat: the groundtruth's, same layout.
        v, w: ``(16, 3)`` commanded linear (m/s) and angular (rad/s) velocities, world frame.
        dt: control step, s.
        amount: 0..1, how much of the chain's velocity to take.
    """
    parents = np.asarray(PARENTS[1:])
    offsets = tf.quat_rotate(tf.quat_conj(target_quat[parents]), target_pos[1:] - target_pos[parents])
    turned = tf.quat_mul(tf.rotvec_to_quat(w * dt), quat)
    carried = tf.quat_rotate(turned[parents], offsets)  # (15, 3): each child's offset after the step
    out = np.array(v, dtype=np.float64)
    after = np.empty_like(pos)
    after[0] = pos[0] + v[0] * dt
    for c in range(1, len(PARENTS)):
        chain = (after[PARENTS[c]] + carried[c - 1] - pos[c]) / dt
        out[c] = (1.0 - amount) * v[c] + amount * chain
        after[c] = pos[c] + out[c] * dt
    return out
