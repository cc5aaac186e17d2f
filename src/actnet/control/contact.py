"""Contact-aware inverse dynamics: the jointed body tracks with no assist, its root carried by
the floor's contact forces alone.

Computed torque (:class:`~actnet.control.jointed.InverseDynamicsController`) asks for a root
wrench the body cannot produce by itself; with the assist off it lets the root fall. This
controller asks only for what the floor can give. Once per physics step ``h``:

1. **Desired acceleration** ``a* (nv,)``: the reference's acceleration plus PD feedback,
   ``a* = a_ref + w^2 e + 2 zeta w (v_ref - v)`` with ``e = q*_k ⊖ q`` (MuJoCo's
   ``mj_differentiatePos``), ``w = 2 pi joint_hz`` on the joints and ``2 pi root_hz`` on
   the root (softer: the root can only be moved through the feet).
2. **Contacts**: every contact of a body geom with the floor, except those of a foot the
   reference lifts (a foot is in stance where its lowest sole corner is within
   ``stance_height`` of its own 10th-percentile height over the clip, so a clip whose feet
   hover above the floor still has stances). Each contact point ``p`` gets four force
   directions, the edges of the friction pyramid ``(±mu, 0, 1)``, ``(0, ±mu, 1)`` (world:
   the floor is the plane z = 0), with generalised forces ``G = J_p^T E``.
3. **Plan**: the accelerations ``a`` and the non-negative edge forces ``lambda`` minimising
   ``|W (a - a*)|^2 + rho |M_r a + c_r - G_r lambda|^2 + rho |J a + Jdot v|^2 + eps |lambda|^2``:
   stay near ``a*`` (``W^2`` = MuJoCo's ``dof_M0``), give the root's six rows ``r`` exactly
   what the contacts give (Newton–Euler of the floating base: no assist), and keep the
   contact points still (stance feet do not slide). For fixed ``lambda`` the optimal ``a``
   is a least-squares solution, so the problem reduces to a non-negative least squares in
   ``lambda`` on the complement of ``a``'s columns (QR), solved by ``scipy.optimize.nnls``.
   Friction pyramids and the sole's corners as contact points keep the plan inside the
   friction cones and the centre of pressure inside the support polygon.
4. **Torques**: the root's acceleration is recomputed from the contact forces and the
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
from scipy.optimize import nnls

from ..rig import BONE_INDEX
from ..sim import kernels
from ..sim.joint_space import JointReference, lowest_foot_points
from ..sim.jointed_body import FOOT_BONES, JointedBody
from ..sim.jointed_loop import JointObservation
from .jointed import body_joints, mass_matrix_function


class ContactInverseDynamicsController:
    """Inverse dynamics whose root is carried by the floor's contact forces (module docstring).

    Args:
        joint_hz, root_hz: natural frequencies of the joints' and the root's PD feedback, Hz.
        damping_ratio: ``zeta`` of both.
        friction: the planned friction coefficient ``mu`` (below the floor's, for margin).
        stance_height: how far above its lowest level a reference foot still stands, m.
        rho: weight of the root and stance equations against the tracking rows.
        eps: regularisation of the contact forces (spreads them over the contact points).
    """

    name = "contact-inverse-dynamics"

    def __init__(self, joint_hz: float = 8.0, root_hz: float = 2.0, damping_ratio: float = 1.0, friction: float = 0.7,
                 stance_height: float = 0.03, rho: float = 100.0, eps: float = 1e-6) -> None:  # fmt: skip
        values = {"joint_hz": joint_hz, "root_hz": root_hz, "friction": friction, "stance_height": stance_height, "rho": rho, "eps": eps}
        bad = [name for name, v in values.items() if not (math.isfinite(v) and v > 0)]
        if bad or not (math.isfinite(damping_ratio) and damping_ratio >= 0):
            raise ValueError(f"{', '.join(bad) or 'damping_ratio'} must be positive and finite")
        self.joint_w, self.root_w = 2 * math.pi * joint_hz, 2 * math.pi * root_hz
        self.damping_ratio, self.friction, self.stance_height, self.rho, self.eps = damping_ratio, friction, stance_height, rho, eps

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
        self._foot_bodies = tuple(int(body.body_ids[BONE_INDEX[b]]) for b in FOOT_BONES)
        self._body_geom = np.zeros(m.ngeom, bool)
        self._body_geom[[g for g in range(m.ngeom) if m.body_rootid[m.geom_bodyid[g]] == body.body_ids[0]]] = True
        self.stance = reference_stance(body, reference, self.stance_height)
        self._sqrt_m0 = np.sqrt(m.dof_M0[:nv])
        kd = 2 * self.damping_ratio
        self._kp = np.full(nv, self.joint_w**2)
        self._kd = np.full(nv, kd * self.joint_w)
        self._kp[:6], self._kd[:6] = self.root_w**2, kd * self.root_w
        mu = self.friction
        self._edges = np.array([[mu, 0, 1], [-mu, 0, 1], [0, mu, 1], [0, -mu, 1]]) / math.sqrt(1 + mu * mu)  # (4, 3) unit
        self._others = m.nv > nv

    def act(self, obs: JointObservation, torque: np.ndarray, assist: np.ndarray) -> None:
        d = self._data_for(obs)
        nv = self.nv
        k = min(obs.observed_step, self._last)
        desired = self._desired_acceleration(obs, k)
        mass = self._mass(d)
        bias = d.qfrc_bias[:nv] - d.qfrc_passive[:nv]
        jac, drift, forces = self._contacts(d, obs.qvel[:nv], self.stance[k])
        acc, contact = self._plan(desired, mass, bias, jac, drift, forces)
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

    def _mass(self, d: mujoco.MjData) -> np.ndarray:
        """``(nv, nv)`` the body's mass matrix with the Euler integrator's implicit damping."""
        nv = self.nv
        self._full_m(self.model, d, self._full)
        mass = self._full[:nv, :nv].copy()
        mass[np.diag_indices(nv)] += self.h * self.model.dof_damping[:nv]
        return mass

    def _contacts(self, d: mujoco.MjData, qvel: np.ndarray, stance: np.ndarray):
        """The body's floor contacts that may carry it: ``J (3n, nv)`` their points' Jacobians,
        ``Jdot v (3n,)`` and ``G (nv, 4n)`` the generalised forces of their pyramid edges;
        ``None`` for all three when there are none."""
        m, nv = self.model, self.nv
        floor = self.body.floor_geom
        jacs, drifts = [], []
        for i in range(d.ncon):
            g1, g2 = d.contact.geom[i]
            other = g2 if g1 == floor else g1 if g2 == floor else -1
            if other < 0 or not self._body_geom[other]:
                continue
            b = int(m.geom_bodyid[other])
            if b in self._foot_bodies and not stance[self._foot_bodies.index(b)]:
                continue  # the reference lifts this foot
            point = d.contact.pos[i]
            mujoco.mj_jac(m, d, self._jacp, None, point, b)
            mujoco.mj_jacDot(m, d, self._jdot, None, point, b)
            jacs.append(self._jacp[:, :nv].copy())
            drifts.append(self._jdot[:, :nv] @ qvel)
        if not jacs:
            return None, None, None
        jac = np.stack(jacs)  # (n, 3, nv)
        forces = np.einsum("nkv,ek->vne", jac, self._edges).reshape(nv, -1)
        return jac.reshape(-1, nv), np.concatenate(drifts), forces

    def _plan(self, desired, mass, bias, jac, drift, forces) -> tuple[np.ndarray, np.ndarray]:
        """The planned accelerations ``(nv,)`` and contact generalised force ``(nv,)``."""
        nv, r = self.nv, math.sqrt(self.rho)
        rows = [np.diag(self._sqrt_m0), r * mass[:6]]
        rhs = [self._sqrt_m0 * desired, -r * bias[:6]]
        if jac is not None:
            rows.append(r * jac)
            rhs.append(-r * drift)
        a_cols, b = np.vstack(rows), np.concatenate(rhs)
        if forces is None:
            return np.linalg.lstsq(a_cols, b, rcond=None)[0], np.zeros(nv)
        n = forces.shape[1]
        f_cols = np.zeros((len(b), n))
        f_cols[nv : nv + 6] = -r * forces[:6]
        q, _ = np.linalg.qr(a_cols)
        reduced = f_cols - q @ (q.T @ f_cols)
        target = b - q @ (q.T @ b)
        lam = nnls(np.vstack([reduced, math.sqrt(self.eps) * np.eye(n)]), np.concatenate([target, np.zeros(n)]), maxiter=20 * n)[0]
        acc = np.linalg.lstsq(a_cols, b - f_cols @ lam, rcond=None)[0]
        return acc, forces @ lam

    def _data_for(self, obs: JointObservation) -> mujoco.MjData:
        """The body's own data after ``mj_step1``, or a scratch copy of a late state (or of a
        model holding anything else, parked where the model puts it: a thrown box's push
        is a disturbance to correct, not a force to plan with)."""
        if obs.live is not None and not self._others:
            return obs.live
        d, nq, nv = self.scratch, self.body.nq, self.nv
        d.qpos[:nq], d.qvel[:nv] = obs.qpos[:nq], obs.qvel[:nv]
        d.qpos[nq:], d.qvel[nv:] = self.model.qpos0[nq:], 0.0
        mujoco.mj_fwdPosition(self.model, d)
        mujoco.mj_fwdVelocity(self.model, d)
        return d


def reference_stance(body: JointedBody, reference: JointReference, height: float) -> np.ndarray:
    """``(K, 2)`` bool: whether the reference's left and right foot stand at each physics
    step: the foot box's lowest corner within ``height`` m of its 10th-percentile height over
    the clip."""
    lowest = np.stack([lowest_foot_points(body, reference.positions, reference.rotations, (name,)) for name in FOOT_BONES], axis=1)
    return lowest < np.percentile(lowest, 10, axis=0) + height
