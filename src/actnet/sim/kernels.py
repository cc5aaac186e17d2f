"""Compiled per-step kernels of the control loop (numba, cached on disk).

The control loop runs tens of thousands of steps per second, so the per-bone arithmetic of
one step is fused into a few compiled calls instead of dozens of small numpy operations.
Tests check each kernel against numpy (:mod:`actnet.transforms`) or MuJoCo's own functions
(``mj_differentiatePos``, ``mj_mulM``, ``mj_fullM``, the contact list).

Array arguments are float64 unless noted (ids and addresses: integers); shapes are noted per
argument.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from ..fastkin import mul_conj, rotate

_jit = numba.njit(cache=True, fastmath=False, nogil=True)


@_jit
def analytic_command(qpos, target_pos, target_quat, gain, inv_dt, v_out, w_out):  # pragma: no cover - compiled
    """The deadbeat command per bone.

    ``v = gain * (target_pos - pos) / dt`` and ``w = gain * rotvec(target_quat * quat^-1) / dt``
    (shortest arc), world frame. qpos ``(n, 7)`` = position m and quaternion per bone;
    target_pos ``(n, 3)`` m; target_quat ``(n, 4)``; v_out m/s, w_out rad/s ``(n, 3)``.
    """
    k = gain * inv_dt
    for b in range(qpos.shape[0]):
        for i in range(3):
            v_out[b, i] = k * (target_pos[b, i] - qpos[b, i])
        tq = target_quat[b]
        dw, dx, dy, dz = mul_conj(tq[0], tq[1], tq[2], tq[3], qpos[b, 3], qpos[b, 4], qpos[b, 5], qpos[b, 6])
        if dw < 0.0:
            dw, dx, dy, dz = -dw, -dx, -dy, -dz
        s = math.sqrt(dx * dx + dy * dy + dz * dz)
        if s < 1e-8:
            scale = 2.0 / max(dw, 1e-12)
        else:
            scale = 2.0 * math.atan2(s, dw) / s
        w_out[b, 0] = k * scale * dx
        w_out[b, 1] = k * scale * dy
        w_out[b, 2] = k * scale * dz


@_jit
def velocity_delta(qpos, qvel, v, w, qvel_des, delta):  # pragma: no cover - compiled
    """Free-joint velocity targets from world-frame commands.

    qpos ``(n, 7)`` current free-joint positions (orientation in columns 3:7); qvel ``(n, 6)`` current free-joint velocities
    (linear world, angular body frame); v, w ``(n, 3)`` commanded linear (m/s) and angular
    (rad/s) velocity, world frame. Writes ``qvel_des`` and ``delta = qvel_des - qvel``
    ``(n, 6)``; the angular part is rotated into the body frame (``R^T w``).
    """
    for b in range(qpos.shape[0]):
        bx, by, bz = rotate(qpos[b, 3], -qpos[b, 4], -qpos[b, 5], -qpos[b, 6], w[b, 0], w[b, 1], w[b, 2])  # R^T w
        qvel_des[b, 0] = v[b, 0]
        qvel_des[b, 1] = v[b, 1]
        qvel_des[b, 2] = v[b, 2]
        qvel_des[b, 3] = bx
        qvel_des[b, 4] = by
        qvel_des[b, 5] = bz
        for i in range(6):
            delta[b, i] = qvel_des[b, i] - qvel[b, i]


@_jit
def generalized_force(m_delta, bias, damping, qvel_des, inv_dt, out):  # pragma: no cover - compiled
    """``out = M·delta/dt + bias + D·qvel_des`` for the DOFs of the follower.

    With MuJoCo's Euler integrator (damping implicit: ``(M + dt·D) qacc = f - bias - D·qvel``)
    this force makes the next velocity exactly ``qvel_des``. All ``(n,)`` flat arrays.
    """
    for i in range(out.shape[0]):
        out[i] = m_delta[i] * inv_dt + bias[i] + damping[i] * qvel_des[i]


@_jit
def symmetric_multiply(mass, rowadr, rownnz, colind, x, out):  # pragma: no cover - compiled
    """``out (n,) = M x`` for a mass matrix whose first ``n = rowadr.shape[0]`` rows couple
    only among themselves (a free body's blocks), from its lower triangle in compressed rows
    (:func:`actnet.sim.mass.sparse_layout`; ``mass (nM,)``: MuJoCo's sparse storage). ``x (>= n,)``."""
    n = rowadr.shape[0]
    for i in range(n):
        out[i] = 0.0
    for i in range(n):
        for k in range(rowadr[i], rowadr[i] + rownnz[i]):
            j = colind[k]
            out[i] += mass[k] * x[j]
            if j != i:
                out[j] += mass[k] * x[i]


@_jit
def velocity_force(qpos, qvel, v, w, mass, rowadr, rownnz, colind, bias, damping, inv_dt, qvel_des, delta, m_delta, out):  # pragma: no cover - compiled
    """The follower's generalised force for commanded velocities in one call:
    :func:`velocity_delta`, ``M·delta`` (:func:`symmetric_multiply`), :func:`generalized_force`.
    qpos ``(n, 7)``, qvel ``(n, 6)``, v, w ``(n, 3)``; qvel_des, delta ``(n, 6)`` (written);
    m_delta, out ``(6n,)``; bias, damping ``(6n,)``."""
    velocity_delta(qpos, qvel, v, w, qvel_des, delta)
    symmetric_multiply(mass, rowadr, rownnz, colind, delta.reshape(-1), m_delta)
    generalized_force(m_delta, bias, damping, qvel_des.reshape(-1), inv_dt, out)


@_jit
def tree_spd_solve(mass: np.ndarray, diagonal: np.ndarray, parent: np.ndarray, rhs: np.ndarray, work: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover - compiled
    """Solve ``(mass + diag(diagonal)) out = rhs`` for the mass matrix of a kinematic tree.

    ``n = rhs.shape[0]``; mass ``(>= n, >= n)`` dense (its first n DOFs are used), diagonal
    ``(n,)``, parent ``(n,)`` each DOF's parent DOF (``model.dof_parentid``; -1 at a root:
    the first n DOFs must be closed under parents), work ``(>= n, >= n)`` scratch, out
    ``(n,)``. A tree's mass matrix fills in only along ancestor chains, so the ``L^T D L``
    factorisation (Featherstone, "Rigid Body Dynamics Algorithms", 2008, section 6.5) touches
    only DOF-ancestor pairs: O(n * depth^2), a few times cheaper than dense Cholesky at n = 43.
    """
    n = rhs.shape[0]
    for k in range(n):
        work[k, k] = mass[k, k] + diagonal[k]
        j = parent[k]
        while j >= 0:
            work[k, j] = mass[k, j]
            j = parent[j]
    for k in range(n - 1, -1, -1):
        i = parent[k]
        while i >= 0:
            a = work[k, i] / work[k, k]
            j = i
            while j >= 0:
                work[i, j] -= a * work[k, j]
                j = parent[j]
            work[k, i] = a
            i = parent[i]
    for k in range(n):
        out[k] = rhs[k]
    for k in range(n - 1, -1, -1):  # L^T y = rhs
        i = parent[k]
        while i >= 0:
            out[i] -= work[k, i] * out[k]
            i = parent[i]
    for k in range(n):  # D z = y
        out[k] /= work[k, k]
    for k in range(n):  # L x = z
        i = parent[k]
        while i >= 0:
            out[k] -= work[k, i] * out[i]
            i = parent[i]


@_jit
def stable_pd_system(joint_type, qpos_adr, dof_adr, target_qpos, qpos, velocity, reference_velocity, kp, kd, h, bias, passive, mass, shifted_mass, diagonal_index, tau, rhs):  # pragma: no cover - compiled
    """The linear system of stable PD (Tan, Liu and Turk 2011) for the body's ``n = kp.shape[0]``
    DOFs, in place, to be solved by MuJoCo's sparse factorisation (:mod:`actnet.control.jointed`).

    The position error ``e = q ⊖ q*`` (``qpos`` against ``target_qpos``, :func:`qpos_difference`
    for the joints listed); ``tau (n,) = p = -Kp (e + h v) - Kd (v - v*)`` (velocity,
    reference_velocity ``(n,)``; kp, kd ``(n,)`` gains; h the physics step, s);
    ``rhs (>= n,) = p - c + passive`` (bias, passive ``(n,)``: MuJoCo's ``qfrc_bias``,
    ``qfrc_passive``; rows past n zeroed); ``shifted_mass = mass + h Kd`` in MuJoCo's sparse
    storage (``mass``, ``shifted_mass`` ``(nM,)``; ``diagonal_index (n,)``: each DOF's diagonal
    entry there). The acceleration of ``(M + h Kd) a = rhs`` gives the torque
    (:func:`stable_pd_torque`).
    """
    n = kp.shape[0]
    qpos_difference(joint_type, qpos_adr, dof_adr, target_qpos, qpos, tau)
    for i in range(n):
        p = -kp[i] * (tau[i] + h * velocity[i]) - kd[i] * (velocity[i] - reference_velocity[i])
        tau[i] = p
        rhs[i] = p - bias[i] + passive[i]
    for i in range(n, rhs.shape[0]):
        rhs[i] = 0.0
    for i in range(mass.shape[0]):
        shifted_mass[i] = mass[i]
    for i in range(n):
        shifted_mass[diagonal_index[i]] += h * kd[i]


@_jit
def stable_pd_torque(tau, kd, h, acc, assist, torque):  # pragma: no cover - compiled
    """Stable PD's force ``tau - h Kd a`` for the ``(6 + m,)`` DOFs of ``tau`` and ``kd`` with
    the acceleration ``acc (>= 6 + m,)``: the root's rows into ``assist (6,)``, the joints'
    into ``torque (m,)``."""
    for i in range(6):
        assist[i] = tau[i] - h * kd[i] * acc[i]
    for i in range(torque.shape[0]):
        torque[i] = tau[6 + i] - h * kd[6 + i] * acc[6 + i]


@_jit
def apply_torques(torque: np.ndarray, wrench: np.ndarray, limit: np.ndarray, qfrc: np.ndarray, torque_sum: np.ndarray, wrench_sum: np.ndarray) -> tuple[int, float]:
    """One physics step's actuation of the jointed body, in place: clip ``torque (n,)`` to
    ``+-limit``, write it and ``wrench (6,)`` into ``qfrc (6 + n,)`` (root first), add both to
    the step's sums. Returns (DOFs at their limit, the wrench's force norm N)."""
    at_limit = 0
    for i in range(torque.shape[0]):
        t = torque[i]
        if t >= limit[i]:
            t = limit[i]
            at_limit += 1
        elif t <= -limit[i]:
            t = -limit[i]
            at_limit += 1
        torque[i] = t
        qfrc[6 + i] = t
        torque_sum[i] += t
    for i in range(6):
        qfrc[i] = wrench[i]
        wrench_sum[i] += wrench[i]
    return at_limit, np.sqrt(wrench[0] ** 2 + wrench[1] ** 2 + wrench[2] ** 2)


@_jit
def control_step_means(torque_sum, wrench_sum, substeps, torque_mean, wrench_mean) -> None:  # pragma: no cover - compiled
    """A control step's mean joint torque ``(n,)`` and root wrench ``(6,)`` over its
    ``substeps`` physics steps from their sums, which are zeroed for the next step."""
    for i in range(torque_sum.shape[0]):
        torque_mean[i] = torque_sum[i] / substeps
        torque_sum[i] = 0.0
    for i in range(6):
        wrench_mean[i] = wrench_sum[i] / substeps
        wrench_sum[i] = 0.0


@_jit
def record_and_pose(qpos, qvel, t, qpos_now, qvel_now, target_pos, target_quat, mocap_pos, mocap_quat):  # pragma: no cover - compiled
    """End of the free body's control step ``t - 1``: record the state into row ``t`` of
    ``qpos (T + 1, 16, 7)`` and ``qvel (T + 1, 16, 6)`` from ``qpos_now (16, 7)``,
    ``qvel_now (16, 6)``, and, if ``t < T``, pose the groundtruth (``mocap_pos (16, 3)``,
    ``mocap_quat (16, 4)``) at row ``t`` of ``target_pos (T, 16, 3)``, ``target_quat (T, 16, 4)``."""
    for b in range(qpos_now.shape[0]):
        for i in range(7):
            qpos[t, b, i] = qpos_now[b, i]
        for i in range(6):
            qvel[t, b, i] = qvel_now[b, i]
    if t < target_pos.shape[0]:
        for b in range(mocap_pos.shape[0]):
            for i in range(3):
                mocap_pos[b, i] = target_pos[t, b, i]
            for i in range(4):
                mocap_quat[b, i] = target_quat[t, b, i]


@_jit
def floor_contacts(geom, dist, floor, left_foot, right_foot, feet) -> float:  # pragma: no cover - compiled
    """Of MuJoCo's contacts ``geom (ncon, 2)`` (geom ids) with distances ``dist (ncon,)`` m:
    the deepest penetration into the ``floor`` geom (m, 0 if none), and into ``feet (2,)``
    bool whether the ``left_foot`` and ``right_foot`` geoms touch it."""
    feet[0] = feet[1] = False
    deepest = 0.0
    for i in range(geom.shape[0]):
        a, b = geom[i, 0], geom[i, 1]
        if a != floor and b != floor:
            continue
        other = b if a == floor else a
        if other == left_foot:
            feet[0] = True
        elif other == right_foot:
            feet[1] = True
        deepest = max(deepest, -dist[i])
    return deepest


@_jit
def inverse_command(qfrc: np.ndarray, contact: np.ndarray, with_contact: bool, limit: np.ndarray, torque: np.ndarray, assist: np.ndarray) -> bool:
    """Split an inverse's generalised force ``qfrc (>= 6 + n,)`` into the root ``assist (6,)``
    and the joint ``torque (n,)``, adding ``contact (>= 6 + n,)`` first when ``with_contact``;
    returns whether any ``|torque[i]| > limit[i]``."""
    for i in range(6):
        assist[i] = qfrc[i] + contact[i] if with_contact else qfrc[i]
    beyond = False
    for i in range(torque.shape[0]):
        t = qfrc[6 + i] + contact[6 + i] if with_contact else qfrc[6 + i]
        torque[i] = t
        if abs(t) > limit[i]:
            beyond = True
    return beyond


@_jit
def tracking_acceleration(error: np.ndarray, gain: float, max_correction: float, reference_velocity: np.ndarray, velocity: np.ndarray, h: float, out: np.ndarray) -> None:
    """``out = (reference_velocity + c - velocity) / h`` with the correction
    ``c = gain * error / h`` clipped to ``+-max_correction``: the acceleration that closes a
    ``gain`` fraction of the position ``error`` in one step of ``h`` s, at most that fast."""
    for i in range(out.shape[0]):
        c = min(max(gain * error[i] / h, -max_correction), max_correction)
        out[i] = (reference_velocity[i] + c - velocity[i]) / h


@_jit
def _quat_difference(qa, ia, qb, ib, out, io):  # pragma: no cover - compiled
    """``out[io:io+3]``: the rotation vector ``r`` with ``qa * quat(r) = qb`` (local frame,
    shortest arc): MuJoCo's ``mju_subQuat(out, qb, qa)``."""
    aw, ax, ay, az = qa[ia], -qa[ia + 1], -qa[ia + 2], -qa[ia + 3]  # conj(qa)
    bw, bx, by, bz = qb[ib], qb[ib + 1], qb[ib + 2], qb[ib + 3]
    w = aw * bw - ax * bx - ay * by - az * bz
    x = aw * bx + ax * bw + ay * bz - az * by
    y = aw * by - ax * bz + ay * bw + az * bx
    z = aw * bz + ax * by - ay * bx + az * bw
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        out[io] = out[io + 1] = out[io + 2] = 0.0
        return
    angle = 2.0 * math.atan2(s, w)
    if angle > math.pi:
        angle -= 2.0 * math.pi
    k = angle / s
    out[io], out[io + 1], out[io + 2] = k * x, k * y, k * z


@_jit
def qpos_difference(joint_type, qpos_adr, dof_adr, q_from, q_to, out):  # pragma: no cover - compiled
    """``out (nv,) = q_to ⊖ q_from``, the velocity that takes ``q_from`` to ``q_to`` in unit
    time, for the joints listed (MuJoCo's ``mj_differentiatePos`` with ``dt = 1``): free and
    ball joints' rotations as local-frame rotation vectors, positions and angles as
    differences. joint_type, qpos_adr, dof_adr ``(njnt,)`` (``model.jnt_type`` etc.)."""
    for j in range(joint_type.shape[0]):
        t, qa, da = joint_type[j], qpos_adr[j], dof_adr[j]
        if t == 0:  # free
            for i in range(3):
                out[da + i] = q_to[qa + i] - q_from[qa + i]
            _quat_difference(q_from, qa + 3, q_to, qa + 3, out, da + 3)
        elif t == 1:  # ball
            _quat_difference(q_from, qa, q_to, qa, out, da)
        else:  # slide, hinge
            out[da] = q_to[qa] - q_from[qa]


@_jit
def tracking_acceleration_toward(joint_type, qpos_adr, dof_adr, target_qpos, qpos, gain, max_correction, reference_velocity, velocity, h, error, out):  # pragma: no cover - compiled
    """:func:`tracking_acceleration` with the position error ``target_qpos ⊖ qpos`` computed
    here (:func:`qpos_difference` into ``error``): one call per physics step."""
    qpos_difference(joint_type, qpos_adr, dof_adr, qpos, target_qpos, error)
    tracking_acceleration(error, gain, max_correction, reference_velocity, velocity, h, out)


def warm_up() -> None:
    """Compile (or load from cache) every kernel once."""
    z3 = np.zeros((1, 3))
    q = np.zeros((1, 4))
    q[0, 0] = 1.0
    qpos = np.zeros((1, 7))
    qpos[0, 3] = 1.0
    analytic_command(qpos, z3, q, 1.0, 50.0, np.zeros((1, 3)), np.zeros((1, 3)))
    velocity_delta(qpos, np.zeros((1, 6)), z3, z3, np.zeros((1, 6)), np.zeros((1, 6)))
    generalized_force(np.zeros(6), np.zeros(6), np.zeros(6), np.zeros(6), 50.0, np.zeros(6))
    parent = np.array([-1, 0])
    tree_spd_solve(np.eye(2), np.ones(2), parent, np.ones(2), np.zeros((2, 2)), np.zeros(2))
    apply_torques(np.zeros(2), np.zeros(6), np.ones(2), np.zeros(8), np.zeros(2), np.zeros(6))
    inverse_command(np.zeros(8), np.zeros(8), False, np.ones(2), np.zeros(2), np.zeros(6))
    tracking_acceleration(np.zeros(2), 1.0, 1.0, np.zeros(2), np.zeros(2), 0.01, np.zeros(2))
    types, adr = np.array([3, 1], np.int32), np.array([0, 1], np.int32)
    qpos1 = np.array([0.0, 1.0, 0.0, 0.0, 0.0])
    tracking_acceleration_toward(types, adr, adr, qpos1, qpos1, 1.0, 1.0, np.zeros(4), np.zeros(4), 0.01, np.zeros(4), np.zeros(4))
    z4 = np.zeros(4)
    stable_pd_system(types, adr, adr, qpos1, qpos1, z4, z4, z4, z4, 0.01, z4, z4, z4, np.zeros(4), np.arange(4), np.zeros(4), np.zeros(5))
    stable_pd_torque(np.zeros(8), np.zeros(8), 0.01, np.zeros(8), np.zeros(6), np.zeros(2))
    contacts = np.zeros((2, 4), np.int32)[:, :2], np.zeros(4)[::2]  # MuJoCo's contact fields are strided views
    floor_contacts(*contacts, 0, 1, 2, np.zeros(2, bool))
    one = np.arange(6, dtype=np.int64)
    velocity_force(qpos, np.zeros((1, 6)), z3, z3, np.ones(6), one, np.ones(6, np.int64), one, np.zeros(6), np.zeros(6), 50.0, np.zeros((1, 6)), np.zeros((1, 6)), np.zeros(6), np.zeros(6))
    control_step_means(np.zeros(2), np.zeros(6), 4, np.zeros(2), np.zeros(6))
    targets = np.zeros((1, 1, 3)), np.zeros((1, 1, 4))
    for writable in (True, False):  # a clip's arrays may be read-only
        for a in targets:
            a.setflags(write=writable)
        record_and_pose(np.zeros((2, 1, 7)), np.zeros((2, 1, 6)), 1, np.zeros((1, 7)), np.zeros((1, 6)), *targets, np.zeros((1, 3)), np.zeros((1, 4)))
    parents = np.array([-1, 0])
    tracking_errors(np.zeros((2, 2, 7)), np.zeros((1, 2, 3)), np.zeros((1, 2, 4)), np.zeros((2, 3)), parents,
                    np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 1)))


@_jit
def tracking_errors(qpos, target_pos, target_quat, offsets, parents, pos_err, track_err, rot_err, gap):  # pragma: no cover - compiled
    """All per-step errors of a run in one pass (the fused form of
    :func:`actnet.sim.metrics.reference_metrics`).

    qpos ``(T+1, n, 7)`` follower states; target_pos ``(T, n, 3)``; target_quat ``(T, n, 4)``;
    offsets ``(n, 3)`` rig joint offsets; parents ``(n,)`` (parents[0] = -1). Writes
    pos_err, track_err ``(T, n)`` m, rot_err ``(T, n)`` degrees and gap ``(T, n-1)`` m.
    """
    rad2deg = 180.0 / math.pi
    for t in range(target_pos.shape[0]):
        for b in range(target_pos.shape[1]):
            e1 = 0.0
            e0 = 0.0
            for i in range(3):
                d1 = qpos[t + 1, b, i] - target_pos[t, b, i]
                d0 = qpos[t, b, i] - target_pos[t, b, i]
                e1 += d1 * d1
                e0 += d0 * d0
            pos_err[t, b] = math.sqrt(e1)
            track_err[t, b] = math.sqrt(e0)
            # angle of d = q_s * conj(q_g) as 2 atan2(|d_xyz|, |d_w|) (accurate near 0)
            a, c = qpos[t + 1, b], target_quat[t, b]
            dw, dx, dy, dz = mul_conj(a[3], a[4], a[5], a[6], c[0], c[1], c[2], c[3])
            rot_err[t, b] = 2.0 * math.atan2(math.sqrt(dx * dx + dy * dy + dz * dz), abs(dw)) * rad2deg
            p = parents[b]
            if p >= 0:
                q = qpos[t + 1, p]
                rx, ry, rz = rotate(q[3], q[4], q[5], q[6], offsets[b, 0], offsets[b, 1], offsets[b, 2])
                gx = qpos[t + 1, b, 0] - qpos[t + 1, p, 0] - rx
                gy = qpos[t + 1, b, 1] - qpos[t + 1, p, 1] - ry
                gz = qpos[t + 1, b, 2] - qpos[t + 1, p, 2] - rz
                gap[t, b - 1] = math.sqrt(gx * gx + gy * gy + gz * gz)
