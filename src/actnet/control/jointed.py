"""Reference controllers of the jointed body: computed torque (inverse dynamics) and stable PD.

Both act once per physics step ``h`` toward the reference's next frame ``q*`` (see
:mod:`actnet.sim.jointed_loop`), on the state they observe ``(q, v)``.

- :class:`InverseDynamicsController`: computed torque. The reference's velocity ``v_ref[k]``
  takes its frame ``k`` to ``k + 1`` in one step, so on the reference the acceleration
  ``a = (v_ref[k] - v) / h`` keeps the body on it; off it, the position error
  ``e = q*_k ⊖ q`` (MuJoCo's ``mj_differentiatePos``) is closed by a fraction ``gain`` per
  step: ``a = (v_ref[k] + clip(gain e / h) - v) / h`` (``gain = 1``: deadbeat, all in one
  step; a smaller gain keeps a torque that hit its limit from ringing; the corrective
  velocity is clipped to ``MAX_CORRECTION``). ``mj_inverse``
  (discrete-time, contacts included up to a net force of ``MAX_PLANNED_CONTACT`` body
  weights; a plan that needs more is made without them, see
  ``_implausible_contact_force``) gives the generalised force for ``a``: its joint rows
  are the torques, its root rows the assist the body would need. When a torque is beyond
  its limit, it is clipped and the assist recomputed for the torques the joints get, so the
  root still gets its planned acceleration (a root wrench planned for joint accelerations
  that do not happen turned hard pushes into divergences). With an assist the root's acceleration is the reference's too (a limited
  assist is clipped by the loop); with none (``free_root``) nothing can impose it, so it is
  what the joints' accelerations make of it (the floating-base inverse: the root rows of ``M a + c = f``
  with no root force give ``M_rr a_r = -c_r - M_rj a_j``; contacts left out of that solve),
  and the joint torques are those of that motion: a body without support falls, but its
  joints still track. With the assist unlimited
  and nothing clipped the next state is ``q*_{k+1}`` to float precision: the jointed body's
  analytic controller.
- :class:`StablePDController`: stable PD (Tan, Liu and Turk 2011, "Stable
  Proportional-Derivative Controllers", IEEE CG&A 31(4)): the PD law on the state one step
  ahead, ``tau = -Kp (q + h v ⊖ q*) - Kd (v + h a - v*)``, with the acceleration ``a`` solved
  together with ``tau`` from ``(M + h Kd) a = -c - Kp (q + h v ⊖ q*) - Kd (v - v*)`` (``c``:
  bias and passive forces; contacts left out, as in the paper). Gains per DOF from its
  inertia at rest: ``Kp = M0 w^2``, ``Kd = 2 zeta M0 w`` (``w = 2 pi f``). With the assist on,
  the root gets the same law (a PD wrench on the Hips); off, its rows are left free.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from ..rig import BONES
from ..sim.joint_space import JointReference
from ..sim.jointed_body import JointedBody
from ..sim import kernels
from ..sim.mass import ShiftedMass, mass_matrix_function, mass_of
from ..sim.jointed_loop import JointObservation


#: MuJoCo's constraint types from this one on are contacts (frictionless, pyramidal, elliptic).
_FIRST_CONTACT_TYPE = int(mujoco.mjtConstraint.mjCNSTR_CONTACT_FRICTIONLESS)

#: The largest net contact force inverse dynamics plans with, in body weights (landing from a
#: jump takes about 3); a plan that needs more is made without contacts.
MAX_PLANNED_CONTACT = 4.0

#: Largest corrective velocity of inverse dynamics, rad/s or m/s per DOF: a large error is
#: closed at most this fast. It bounds what one bad step can ask for; while tracking it never
#: binds (a lower bound, 2, slowed the return after clipped torques to 26 mm mean error).
MAX_CORRECTION = 20.0


class InverseDynamicsController:
    """Computed torque with ``mj_inverse`` along the reference (see the module docstring).

    Args:
        gain: the fraction of a position error closed per physics step, in (0, 1].
        free_root: the root's acceleration follows from the joints' (no assist imposes it).
    """

    name = "inverse-dynamics"

    def __init__(self, gain: float = 0.25, free_root: bool = False) -> None:
        if not (math.isfinite(gain) and 0 < gain <= 1):
            raise ValueError(f"gain must be in (0, 1], got {gain}")
        self.gain = gain
        self.free_root = free_root

    def reset(self, body: JointedBody, reference: JointReference) -> None:
        self.model = body.model
        self.scratch = mujoco.MjData(body.model)
        self.h = float(body.model.opt.timestep)
        self.nq, self.nv = body.nq, body.nv
        self._e = np.zeros(body.model.nv)
        self._joints = body_joints(body)
        self._others = free_fall(body)
        self._last = len(reference.qpos) - 1
        self._mass = np.zeros((body.model.nv, body.model.nv))
        self._work = np.zeros((6, 6))  # buffers of the floating-base solve, reused every step
        self._root_parent = np.ascontiguousarray(body.model.dof_parentid[:6], dtype=np.int64)
        self._full_m = mass_matrix_function()
        self._no_diagonal = np.zeros(6)
        self._root_acc = np.zeros(6)
        self._limit = body.torque_limit
        self._contact = np.zeros(body.model.nv)
        self._max_contact_n = MAX_PLANNED_CONTACT * body.weight_n
        # Views of both datas' arrays, taken once (each attribute access builds a new view).
        nv = self.nv
        self._arrays = {id(d): (d.qacc, d.qacc[:nv], d.qfrc_inverse) for d in (body.data, self.scratch)}

    def act(self, obs: JointObservation, torque: np.ndarray, assist: np.ndarray) -> None:
        k = min(obs.observed_step, self._last)
        nv = self.nv
        d = self._data_for(obs)
        qacc, body_qacc, qfrc = self._arrays[id(d)]
        ref = obs.reference
        # q*_k ⊖ q (as mj_differentiatePos), then the acceleration that closes it, in one call
        kernels.tracking_acceleration_toward(*self._joints, ref.qpos[k], obs.qpos, self.gain, MAX_CORRECTION, ref.qvel[k], obs.qvel, self.h, self._e, body_qacc)
        if len(self._others):
            qacc[nv:] = self._others
        if self.free_root:
            self._root_follows_joints(d, qacc)
        mujoco.mj_inverseSkip(self.model, d, mujoco.mjtStage.mjSTAGE_VEL, 0)
        contact = self._implausible_contact_force(d) if d.ncon else None
        # the inverse's rows (plus, for a plan without contacts, what it expected of them)
        beyond = kernels.inverse_command(qfrc, self._contact, contact is not None, self._limit, torque, assist)
        if beyond and not self.free_root:
            self._root_for_clipped_joints(d, torque, assist, contact)

    def _implausible_contact_force(self, d: mujoco.MjData) -> np.ndarray | None:
        """``(model.nv,)`` the generalised force ``J_c^T f_c`` of the contacts in the inverse
        just computed when their net force on the body passes :data:`MAX_PLANNED_CONTACT`
        body weights, else None (the plan keeps its contacts: on the reference they are the
        floor's support, and the step lands on it exactly). MuJoCo's soft-contact inverse
        asks for whatever force makes the planned acceleration happen against a contact: a
        foot knocked off its reference and planned into the floor gets 10^5 N, and the run
        diverges. Such a step is planned without contacts (their force is added back to the
        inverse's), and the contacts act in it as the physics makes them."""
        rows = d.efc_type >= _FIRST_CONTACT_TYPE
        if not rows.any():
            return None
        out = self._contact
        mujoco.mj_mulJacTVec(self.model, d, out, np.where(rows, d.efc_force, 0.0))
        if float(np.linalg.norm(out[:3])) <= self._max_contact_n:  # the root's translation rows: the net force
            return None
        return out

    def _root_for_clipped_joints(self, d: mujoco.MjData, torque: np.ndarray, assist: np.ndarray, contact: np.ndarray | None) -> None:
        """Clip ``torque (nv - 6,)`` N·m to the limits and give the root the wrench that still
        gives it its planned acceleration with those torques (``assist (6,)``, in place;
        ``contact (model.nv,)`` the contact force taken out of the plan, or None). The
        inverse's root rows assume every joint gets its torque; when one cannot, the joints'
        accelerations follow from the clipped torques (the joint rows of ``M' a + c = f``,
        ``M' = M + h D`` as in the discrete inverse), and the root's wrench from those. The
        constraint forces (joint limits, and the contacts the plan kept) are held at what the
        inverse found: exact with no constraint active; with some, the step's soft constraints
        answer the new accelerations a little differently. Without this the root is driven by
        a wrench planned for joint accelerations that do not happen, and a hard push grows
        into a divergence."""
        nv = self.nv
        np.clip(torque, -self._limit, self._limit, out=torque)
        mass = self._mass
        self._full_m(self.model, d, mass)
        m = mass[:nv, :nv]
        m[np.diag_indices(nv)] += self.h * self.model.dof_damping[:nv]
        c = d.qfrc_bias[:nv] - d.qfrc_passive[:nv] - d.qfrc_constraint[:nv]
        if contact is not None:
            c += contact[:nv]
        root_acc = d.qacc[:6]
        joint_acc = np.linalg.solve(m[6:, 6:], torque - c[6:] - m[6:, :6] @ root_acc)
        assist[:] = m[:6, :6] @ root_acc + m[:6, 6:] @ joint_acc + c[:6]

    def _data_for(self, obs: JointObservation) -> mujoco.MjData:
        """The data to compute the inverse on (:func:`body_alone_data`)."""
        return body_alone_data(obs, self.model, self.scratch, self.nq, self.nv)

    def _root_follows_joints(self, d: mujoco.MjData, qacc: np.ndarray) -> None:
        """Replace the root's rows of ``qacc`` by what the joints' accelerations make of it."""
        mass = self._mass
        self._full_m(self.model, d, mass)
        rhs = d.qfrc_passive[:6] - d.qfrc_bias[:6] - mass[:6, 6 : self.nv] @ qacc[6 : self.nv]
        kernels.tree_spd_solve(mass, self._no_diagonal, self._root_parent, rhs, self._work, self._root_acc)
        qacc[:6] = self._root_acc


class StablePDController:
    """Stable PD toward the reference (see the module docstring).

    Args:
        frequency_hz: natural frequency ``f`` of each DOF's closed loop at rest.
        damping_ratio: ``zeta``.
        root: give the root DOFs the PD law too (the wrench then goes to the assist).
    """

    def __init__(self, frequency_hz: float = 10.0, damping_ratio: float = 1.0, root: bool = True) -> None:
        if not (math.isfinite(frequency_hz) and frequency_hz > 0 and math.isfinite(damping_ratio) and damping_ratio >= 0):
            raise ValueError(f"PD needs a positive frequency and a damping ratio >= 0, got {frequency_hz}, {damping_ratio}")
        self.frequency_hz = frequency_hz
        self.damping_ratio = damping_ratio
        self.root = root
        self.name = "pd"

    def reset(self, body: JointedBody, reference: JointReference) -> None:
        m = body.model
        nv = self.nv = body.nv
        self.model = m
        self.scratch = mujoco.MjData(m)
        self.h = float(m.opt.timestep)
        w = 2.0 * math.pi * self.frequency_hz
        self.kp = m.dof_M0[:nv] * w * w
        self.kd = 2.0 * self.damping_ratio * m.dof_M0[:nv] * w
        if not self.root:
            self.kp[:6] = self.kd[:6] = 0.0
        self._tau = np.zeros(nv)
        self._rhs, self._acc = np.zeros((1, m.nv)), np.zeros((1, m.nv))  # mj_solveM's (1, nv) rows
        self._joints = body_joints(body)
        self._last = len(reference.qpos) - 1
        self._shifted = ShiftedMass(m, nv)
        # Views of both datas' arrays, taken once (each attribute access builds a new view).
        self._arrays = {id(d): (d.qfrc_bias, d.qfrc_passive, mass_of(d)) for d in (body.data, self.scratch)}

    def act(self, obs: JointObservation, torque: np.ndarray, assist: np.ndarray) -> None:
        m = self.model
        d = state_data(obs, self.scratch)
        if obs.live is None:  # the mass matrix, bias and passive forces of the late state
            mujoco.mj_fwdPosition(m, d)
            mujoco.mj_fwdVelocity(m, d)
        k = min(obs.observed_step + 1, self._last)
        bias, passive, mass = self._arrays[id(d)]
        shifted = self._shifted
        kernels.stable_pd_system(*self._joints, obs.reference.qpos[k], obs.qpos, obs.qvel, obs.reference.qvel[k], self.kp, self.kd, self.h, bias, passive, mass, shifted.mass, shifted.diagonal, self._tau, self._rhs[0])
        shifted.solve(self._acc, self._rhs)
        kernels.stable_pd_torque(self._tau, self.kd, self.h, self._acc[0], assist, torque)


#: The reference controllers of the jointed body, by name (``--controller``).
REFERENCE_CONTROLLERS = ("inverse-dynamics", "pd", "contact-inverse-dynamics")


def reference_controller(name: str, assist, delay_steps: int = 0):
    """The reference controller ``name`` for the ``assist`` setting
    (:class:`~actnet.sim.jointed_loop.Assist`): with the assist off, inverse dynamics lets the
    root follow the joints and PD leaves the root's rows free; contact-aware inverse dynamics
    (:mod:`actnet.control.contact`) takes the assist off only and, ``delay_steps`` physics
    steps late, plans on the predicted present (:mod:`actnet.control.predicted`)."""
    if name == "inverse-dynamics":
        return InverseDynamicsController(free_root=assist.limit == 0)
    if name == "pd":
        return StablePDController(root=assist.limit != 0)
    if name == "contact-inverse-dynamics":
        if assist.limit != 0:
            raise ValueError(f"contact-inverse-dynamics carries the body by its floor contacts alone: give --assist off, not {assist.label}")
        from .contact import ContactInverseDynamicsController
        from .predicted import PredictedStateController

        planner = ContactInverseDynamicsController()
        return PredictedStateController(planner, delay_steps) if delay_steps else planner
    raise ValueError(f"{name!r} does not drive the jointed body: use {', '.join(REFERENCE_CONTROLLERS)}, servo or network:BUNDLE")


def free_fall(body: JointedBody) -> np.ndarray:
    """``(model.nv - body.nv,)`` the accelerations of whatever else the model holds (free
    bodies: gravity) when nothing touches it."""
    m = body.model
    acc = np.zeros(m.nv - body.nv)
    for j in range(m.njnt):
        if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE and m.jnt_dofadr[j] >= body.nv:
            start = m.jnt_dofadr[j] - body.nv
            acc[start : start + 3] = m.opt.gravity
    return acc


def body_alone_data(obs: JointObservation, model: mujoco.MjModel, scratch: mujoco.MjData, nq: int, nv: int) -> mujoco.MjData:
    """The data to plan on for the body's first ``nq`` / ``nv`` coordinates, positions and
    velocities computed: the body's own after ``mj_step1``, or ``scratch`` for a late
    observation or when the model holds anything else (a thrown box). There the others are
    parked where the model puts them, so the plan is for the body and the floor alone: a
    box's push is a disturbance the next steps correct, not a force to predict."""
    if obs.live is not None and model.nv == nv:
        return obs.live
    scratch.qpos[:nq], scratch.qvel[:nv] = obs.qpos[:nq], obs.qvel[:nv]
    scratch.qpos[nq:], scratch.qvel[nv:] = model.qpos0[nq:], 0.0
    mujoco.mj_fwdPosition(model, scratch)
    mujoco.mj_fwdVelocity(model, scratch)
    return scratch


def state_data(obs: JointObservation, scratch: mujoco.MjData) -> mujoco.MjData:
    """The data to compute with: the body's own (its state's quantities already computed by
    ``mj_step1``) or, for a late observation, ``scratch`` set to the observed state (the
    caller runs the stages it needs)."""
    if obs.live is not None:
        return obs.live
    scratch.qpos[:] = obs.qpos
    scratch.qvel[:] = obs.qvel
    return scratch


def body_joints(body: JointedBody) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(type, qpos address, dof address)`` of the body's own joints (root first; not those
    of anything else in the model), int32, for :func:`actnet.sim.kernels.qpos_difference`."""
    m = body.model
    joints = list(range(m.joint(BONES[-1]).id + 1))
    return tuple(np.ascontiguousarray(a[joints], dtype=np.int32) for a in (m.jnt_type, m.jnt_qposadr, m.jnt_dofadr))
