"""Contact-aware inverse dynamics: the jointed body tracks with no assist, its root carried by
the floor's contact forces alone.

Computed torque (:class:`~actnet.control.jointed.InverseDynamicsController`) asks for a root
wrench the body cannot produce by itself; with the assist off it lets the root fall. This
controller asks only for what the floor can give. Once per physics step ``h``:

1. **Desired acceleration** ``a* (nv,)``: the reference's acceleration plus PD feedback,
   ``a* = a_ref + w^2 e + 2 zeta w (v_ref - v)`` with ``e = q*_k ⊖ q`` (MuJoCo's
   ``mj_differentiatePos``), ``w = 2 pi joint_hz`` on the joints and ``2 pi root_hz`` on
   the Hips' height and rotation. The Hips' horizontal position is not tracked: the body
   can only move it through its feet, and the balance task below does.
2. **Balance**: the centre of mass (CoM) ``x`` is driven by capture-point feedback (the
   divergent component of motion ``xi = x + xdot / omega``, ``omega = sqrt(g / z)``, of the
   linear inverted pendulum; Englsberger, Ott and Albu-Schäffer 2015): horizontally
   ``xddot* = xddot_ref + omega (xdot_ref - xdot) - k omega^2 (xi - xi_ref)`` (``k =
   capture_gain``), vertically a PD at ``com_hz``; the reference's CoM comes from its poses.
3. **Contacts**: a foot the reference stands on (its lowest sole corner within
   ``stance_height`` of its own 10th-percentile height over the clip, so a clip whose feet
   hover above the floor still has stances) and that touches the floor is planned as a
   flat sole: its box's four bottom corners are its contact points, whether each touches
   yet or not, and their accelerations are driven to the floor and to rest (a PD at
   ``sole_hz``: the foot settles flat and does not slide). Any other body geom touching the
   floor (a knee, a hand) contributes its MuJoCo contact points, held still. Each point gets
   four force directions, the edges of the friction pyramid ``(±mu, 0, 1)``, ``(0, ±mu, 1)``
   (the floor is the plane z = 0), with generalised forces ``G = J_p^T E``.
4. **Plan**: the accelerations ``a`` and the non-negative edge forces ``lambda`` minimising
   ``|W (a - a*)|^2 + rho |M_r a + c_r - G_r lambda|^2 + rho |J a - a_p*|^2
   + w_com |J_com a - xddot*|^2 + eps |lambda|^2``: stay near ``a*`` (``W^2`` = MuJoCo's
   ``dof_M0``), give the root's six rows ``r`` exactly what the contacts give (Newton–Euler of
   the floating base: no assist), move the contact points as step 3 asks and the CoM as
   step 2 asks (``J_com``: ``mj_jacSubtreeCom``; its ``Jdot v`` is left out). For fixed
   ``lambda`` the optimal ``a`` is a least-squares solution, so the problem reduces to a
   non-negative least squares in ``lambda`` on the complement of ``a``'s columns (QR),
   solved by ``scipy.optimize.nnls``. Friction pyramids and the sole's corners keep the
   plan inside the friction cones and the centre of pressure inside the support polygon.
5. **Torques**: the root's acceleration is recomputed from the contact forces and the
   joints' accelerations (``M_rr a_r = G_r lambda - c_r - M_rj a_j``), and the joint
   torques are the joint rows of ``M a + c - G lambda`` (``M`` with the implicit damping
   ``h D`` of the Euler integrator, ``c`` bias minus passive forces). The loop clips them to
   the joints' limits; the assist it is given is always zero.

It keeps the body up through standing, reaching, squatting and gesturing motions; it does not
plan steps (no foot placement), so a push or a walk that needs a step to recover falls. That
is the gap a learned policy or a model-predictive planner closes.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
from scipy.linalg import solve_triangular
from scipy.optimize import nnls

from ..rig import BONE_INDEX
from ..sim import kernels
from ..sim.joint_space import JointReference, lowest_foot_points
from ..sim.jointed_body import FOOT_BONES, GRAVITY, JointedBody
from ..sim.jointed_loop import JointObservation
from ..sim.mass import mass_matrix_function
from .jointed import body_alone_data, body_joints


#: The bottom corners of a foot box in units of its half sizes (its sole).
SOLE_CORNERS = np.array([[sx, sy, -1.0] for sx in (-1.0, 1.0) for sy in (-1.0, 1.0)])


class ContactInverseDynamicsController:
    """Inverse dynamics whose root is carried by the floor's contact forces (module docstring).

    Args:
        joint_hz, root_hz: natural frequencies of the joints' and the Hips' PD feedback, Hz.
        damping_ratio: ``zeta`` of every PD here.
        capture_gain: ``k``, the capture point's feedback gain in units of ``omega``.
        com_hz: natural frequency of the CoM's vertical PD, Hz.
        sole_hz: natural frequency that brings a stance sole's corners to the floor, Hz.
        friction: the planned friction coefficient ``mu`` (below the floor's, for margin).
        stance_height: how far above its lowest level a reference foot still stands, m.
        rho: weight of the root and contact equations against the tracking rows.
        com_weight: weight of the CoM rows.
        eps: regularisation of the contact forces (spreads them over the contact points).
    """

    name = "contact-inverse-dynamics"

    def __init__(self, joint_hz: float = 8.0, root_hz: float = 2.0, damping_ratio: float = 1.0, capture_gain: float = 2.0,
                 com_hz: float = 2.0, sole_hz: float = 5.0, friction: float = 0.7, stance_height: float = 0.03,
                 rho: float = 100.0, com_weight: float = 1000.0, eps: float = 1e-6) -> None:  # fmt: skip
        values = {"joint_hz": joint_hz, "root_hz": root_hz, "capture_gain": capture_gain, "com_hz": com_hz, "sole_hz": sole_hz,
                  "friction": friction, "stance_height": stance_height, "rho": rho, "com_weight": com_weight, "eps": eps}  # fmt: skip
        bad = [name for name, v in values.items() if not (math.isfinite(v) and v > 0)]
        if bad or not (math.isfinite(damping_ratio) and damping_ratio >= 0):
            raise ValueError(f"{', '.join(bad) or 'damping_ratio'} must be positive and finite")
        self.joint_w, self.root_w, self.com_w, self.sole_w = (2 * math.pi * f for f in (joint_hz, root_hz, com_hz, sole_hz))
        self.damping_ratio, self.capture_gain, self.friction, self.stance_height = damping_ratio, capture_gain, friction, stance_height
        self.rho, self.com_weight, self.eps = rho, com_weight, eps

    def reset(self, body: JointedBody, reference: JointReference) -> None:
        m = self.model = body.model
        self.body = body
        nv = self.nv = body.nv
        self.h = float(m.opt.timestep)
        self.scratch = mujoco.MjData(m)
        self._joints = body_joints(body)
        self._last = len(reference.qpos) - 1
        self._e = np.zeros(m.nv)
        self._full = np.zeros((m.nv, m.nv))
        self._full_m = mass_matrix_function()
        self._jacp = np.zeros((3, m.nv))
        self._jdot = np.zeros((3, m.nv))
        self._jcom = np.zeros((3, m.nv))
        self._root = int(body.body_ids[0])
        self._foot_bodies = tuple(int(body.body_ids[BONE_INDEX[b]]) for b in FOOT_BONES)
        self._body_geom = np.zeros(m.ngeom, bool)
        self._body_geom[[g for g in range(m.ngeom) if m.body_rootid[m.geom_bodyid[g]] == self._root]] = True
        self.stance = reference_stance(body, reference, self.stance_height)
        self.com, self.com_vel, self.com_acc = reference_com(body, reference)
        self._sqrt_m0 = np.sqrt(m.dof_M0[:nv])
        kd = 2 * self.damping_ratio
        self._kp = np.full(nv, self.joint_w**2)
        self._kd = np.full(nv, kd * self.joint_w)
        self._kp[2:6], self._kd[2:6] = self.root_w**2, kd * self.root_w
        self._kp[:2] = self._kd[:2] = 0.0  # the Hips' horizontal position: the balance task's
        mu = self.friction
        self._edges = np.array([[mu, 0, 1], [-mu, 0, 1], [0, mu, 1], [0, -mu, 1]]) / math.sqrt(1 + mu * mu)  # (4, 3) unit

    def act(self, obs: JointObservation, torque: np.ndarray, assist: np.ndarray) -> None:
        d = self._data_for(obs)
        nv = self.nv
        qvel = obs.qvel[:nv]
        k = min(obs.observed_step, self._last)
        desired = self._desired_acceleration(obs, k)
        mass = self._mass(d)
        bias = d.qfrc_bias[:nv] - d.qfrc_passive[:nv]
        jac, point_acc, forces = self._contacts(d, qvel, self.stance[k])
        com_jac, com_acc = self._balance(d, qvel, k)
        acc, contact = self._plan(desired, mass, bias, jac, point_acc, forces, com_jac, com_acc)
        acc[:6] = np.linalg.solve(mass[:6, :6], contact[:6] - bias[:6] - mass[:6, 6:] @ acc[6:])
        torque[:] = mass[6:] @ acc + bias[6:] - contact[6:]
        assist[:] = 0.0

    # ------------------------------------------------------------------ the steps
    def _desired_acceleration(self, obs: JointObservation, k: int) -> np.ndarray:
        """``(nv,)`` the reference's acceleration at physics step ``k`` plus PD feedback."""
        ref, nv = obs.reference, self.nv
        kernels.qpos_difference(*self._joints, obs.qpos, ref.qpos[k], self._e)  # q*_k ⊖ q
        a_ref = (ref.qvel[min(k + 1, self._last)] - ref.qvel[k]) / self.h
        return a_ref + self._kp * self._e[:nv] + self._kd * (ref.qvel[k] - obs.qvel[:nv])

    def _balance(self, d: mujoco.MjData, qvel: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The CoM's Jacobian ``(3, nv)`` and its desired acceleration ``(3,)`` m/s^2 (capture
        point feedback horizontally, PD vertically; module docstring, step 2)."""
        mujoco.mj_jacSubtreeCom(self.model, d, self._jcom, self._root)
        jac = self._jcom[:, : self.nv].copy()
        x, v = d.subtree_com[self._root], jac @ qvel
        x_ref, v_ref, a_ref = self.com[k], self.com_vel[k], self.com_acc[k]
        omega = math.sqrt(GRAVITY / max(float(x[2]), 0.3))
        xi, xi_ref = x[:2] + v[:2] / omega, x_ref[:2] + v_ref[:2] / omega
        acc = np.empty(3)
        acc[:2] = a_ref[:2] + omega * (v_ref[:2] - v[:2]) - self.capture_gain * omega**2 * (xi - xi_ref)
        w, kd = self.com_w, 2 * self.damping_ratio * self.com_w
        acc[2] = a_ref[2] + w * w * (x_ref[2] - x[2]) + kd * (v_ref[2] - v[2])
        return jac, acc

    def _mass(self, d: mujoco.MjData) -> np.ndarray:
        """``(nv, nv)`` the body's mass matrix with the Euler integrator's implicit damping."""
        nv = self.nv
        self._full_m(self.model, d, self._full)
        mass = self._full[:nv, :nv].copy()
        mass[np.diag_indices(nv)] += self.h * self.model.dof_damping[:nv]
        return mass

    def _contacts(self, d: mujoco.MjData, qvel: np.ndarray, stance: np.ndarray):
        """The points that may carry the body (module docstring, step 3): ``J (3n, nv)``
        their Jacobians, ``(3n,)`` the accelerations asked of them, ``G (nv, 4n)`` the
        generalised forces of their pyramid edges; ``None`` for all three when there are none."""
        m, floor = self.model, self.body.floor_geom
        points: list[tuple[int, np.ndarray, bool]] = []  # (body, world point, a sole corner)
        soles = set()
        for i in range(d.ncon):
            g1, g2 = d.contact.geom[i]
            other = g2 if g1 == floor else g1 if g2 == floor else -1
            if other < 0 or not self._body_geom[other]:
                continue
            b = int(m.geom_bodyid[other])
            if b in self._foot_bodies:
                if stance[self._foot_bodies.index(b)]:
                    soles.add(self._foot_bodies.index(b))
                continue  # a foot the reference lifts carries nothing
            points.append((b, d.contact.pos[i].copy(), False))
        for f in sorted(soles):
            g = self.body.foot_geoms[f]
            corners = d.geom_xpos[g] + (SOLE_CORNERS * m.geom_size[g]) @ d.geom_xmat[g].reshape(3, 3).T
            points += [(self._foot_bodies[f], c, True) for c in corners]
        if not points:
            return None, None, None
        return self._point_rows(d, qvel, points)

    def _point_rows(self, d: mujoco.MjData, qvel: np.ndarray, points):
        """:meth:`_contacts`'s three arrays for ``points``, ``(body id, world point (3,) m,
        whether it is a sole corner)``: a corner is asked to reach the floor and rest (a PD at
        ``sole_hz``), any other point to keep still."""
        nv = self.nv
        w, kd = self.sole_w, 2 * self.damping_ratio * self.sole_w
        jacs, wanted = [], []
        for b, point, sole in points:
            mujoco.mj_jac(self.model, d, self._jacp, None, point, b)
            mujoco.mj_jacDot(self.model, d, self._jdot, None, point, b)
            jac = self._jacp[:, :nv].copy()
            v = jac @ qvel
            acc = -kd * v if sole else np.zeros(3)
            if sole:
                acc[2] -= w * w * point[2]  # to the floor, z = 0
            jacs.append(jac)
            wanted.append(acc - self._jdot[:, :nv] @ qvel)  # J a = acc - Jdot v
        jac = np.stack(jacs)  # (n, 3, nv)
        forces = np.einsum("nkv,ek->vne", jac, self._edges).reshape(nv, -1)
        return jac.reshape(-1, nv), np.concatenate(wanted), forces

    def _plan(self, desired, mass, bias, jac, point_acc, forces, com_jac, com_acc) -> tuple[np.ndarray, np.ndarray]:
        """The planned accelerations ``(nv,)`` and contact generalised force ``(nv,)``."""
        nv, r, rc = self.nv, math.sqrt(self.rho), math.sqrt(self.com_weight)
        rows = [np.diag(self._sqrt_m0), r * mass[:6], rc * com_jac]
        rhs = [self._sqrt_m0 * desired, -r * bias[:6], rc * com_acc]
        if jac is not None:
            rows.append(r * jac)
            rhs.append(r * point_acc)
        a_cols, b = np.vstack(rows), np.concatenate(rhs)
        q, upper = np.linalg.qr(a_cols)  # full column rank: the tracking rows are diagonal
        if forces is None:
            return solve_triangular(upper, q.T @ b), np.zeros(nv)
        n = forces.shape[1]
        f_cols = np.zeros((len(b), n))
        f_cols[nv : nv + 6] = -r * forces[:6]
        reduced = f_cols - q @ (q.T @ f_cols)
        target = b - q @ (q.T @ b)
        lam = nnls(np.vstack([reduced, math.sqrt(self.eps) * np.eye(n)]), np.concatenate([target, np.zeros(n)]), maxiter=20 * n)[0]
        acc = solve_triangular(upper, q.T @ (b - f_cols @ lam))
        return acc, forces @ lam

    def _data_for(self, obs: JointObservation) -> mujoco.MjData:
        """The data to plan on (:func:`~actnet.control.jointed.body_alone_data`)."""
        return body_alone_data(obs, self.model, self.scratch, self.body.nq, self.nv)


def reference_com(body: JointedBody, reference: JointReference) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(K, 3)`` m, m/s, m/s^2: the reference's centre of mass at each physics step (the
    body's masses in the reference's poses), its velocity and acceleration (central
    differences)."""
    m, d = body.model, mujoco.MjData(body.model)
    root = int(body.body_ids[0])
    com = np.empty((reference.num_frames, 3))
    for k in range(reference.num_frames):
        d.qpos[: body.nq] = reference.qpos[k]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        com[k] = d.subtree_com[root]
    vel = np.gradient(com, reference.dt, axis=0)
    return com, vel, np.gradient(vel, reference.dt, axis=0)


def reference_stance(body: JointedBody, reference: JointReference, height: float) -> np.ndarray:
    """``(K, 2)`` bool: whether the reference's left and right foot stand at each physics
    step: the foot box's lowest corner within ``height`` m of its 10th-percentile height over
    the clip."""
    lowest = np.stack([lowest_foot_points(body, reference.positions, reference.rotations, (name,)) for name in FOOT_BONES], axis=1)
    return lowest < np.percentile(lowest, 10, axis=0) + height
