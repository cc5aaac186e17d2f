"""The control loop of the jointed body: a joint-space reference, a torque controller, physics
substeps, and everything a run records.

Control runs at ``dt`` (0.02 s); the physics steps ``N = dt / physics_dt`` times per control
step. A :class:`TorqueController` acts at every physics step (the reference controllers are
computed-torque and stable PD, both defined per physics step); a learned policy that acts once
per control step holds its command over the substeps. At physics step ``k`` the controller
sees the state of step ``k - latency_steps * N`` and the reference up to one step after it.

Actuation: the joint torques (clipped to each DOF's limit) go on the joint DOFs, the root
assist (clipped by :class:`Assist`) on the free root's 6 DOFs, both through
``qfrc_applied``; a joint torque is internal (it acts on parent and child), the assist is the
only force from outside the body.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field
from typing import Protocol

import mujoco
import numpy as np

from . import kernels
from .joint_space import JointReference
from .jointed_body import JointedBody


@dataclass(frozen=True)
class Assist:
    """The root assist ("hand of god"): a 6-D wrench on the Hips.

    Attributes:
        limit: ``None`` for unlimited, ``0`` for off, else K: the force is clipped to K times
            body weight (N) and the torque to K times body weight times half the body height
            (N·m), each as a vector norm.
    """

    limit: float | None = 0.0

    @classmethod
    def parse(cls, text: str) -> "Assist":
        """``off``, ``unlimited`` or a number K >= 0 (multiples of body weight)."""
        if text == "off":
            return cls(0.0)
        if text == "unlimited":
            return cls(None)
        try:
            k = float(text)
        except ValueError:
            raise ValueError(f"assist must be 'off', 'unlimited' or a number K >= 0 (multiples of body weight), got {text!r}") from None
        if not (math.isfinite(k) and k >= 0):
            raise ValueError(f"assist K must be a finite number >= 0, got {text!r}")
        return cls(k)

    @property
    def label(self) -> str:
        return "unlimited" if self.limit is None else "off" if self.limit == 0 else f"{self.limit:g}"

    def clip(self, wrench: np.ndarray, body: JointedBody) -> np.ndarray:
        """``wrench (6,)`` (force N world, torque N·m body frame) within the limit, in place."""
        if self.limit is None:
            return wrench
        if self.limit == 0:
            wrench[:] = 0.0
            return wrench
        force_max = self.limit * body.weight_n
        for part, limit in ((wrench[:3], force_max), (wrench[3:], force_max * 0.5 * body.rig.height)):
            norm = float(np.linalg.norm(part))
            if norm > limit:
                part *= limit / norm
        return wrench


class JointObservation:
    """What a torque controller sees at one physics step (views; do not keep them).

    Attributes:
        step: the physics step being actuated.
        observed_step: the physics step the state was taken at (``step`` minus the latency).
        qpos, qvel: ``(model.nq,)``, ``(model.nv,)`` the observed state of the model (the
            body's part first: ``[:body.nq]``, ``[:body.nv]``).
        reference: the run's joint-space reference (a controller tracks it from frame
            ``observed_step`` on: inverse dynamics aims at ``observed_step + 1`` through the
            velocity of frame ``observed_step``, stable PD at ``observed_step + 1``).
        live: with no latency, the body's own ``MjData`` after ``mj_step1`` (positions and
            velocities computed for this state: mass matrix, bias forces, contacts), so a
            controller need not recompute them; None when the state is a late copy.
    """

    __slots__ = ("step", "observed_step", "qpos", "qvel", "reference", "live")


class TorqueController(Protocol):
    """Joint torques and a root wrench for the jointed body, once per physics step.

    A controller of a body with servos (``build_jointed(..., servo=...)``) says so with
    ``drives_servos = True``: it writes the servos' targets into the body's ``data.ctrl``
    instead of ``torque`` (left zero), and the run records the servos' forces as the joints'
    torques."""

    name: str

    def reset(self, body: JointedBody, reference: JointReference) -> None: ...

    def act(self, obs: JointObservation, torque: np.ndarray, assist: np.ndarray) -> None:
        """Write ``torque (nv - 6,)`` N·m (joint DOFs, tree order) and ``assist (6,)`` (the root
        wrench the controller would like; the loop clips both)."""


@dataclass
class JointedTrajectory:
    """Everything a jointed run produced, at the control step (``T`` steps, ``T + 1`` states).

    Attributes:
        name, controller: clip label and controller name.
        dt, physics_dt: control and physics steps, s.
        latency_steps: observation latency, control steps.
        assist: the assist setting's label.
        target_qpos: ``(T+1, nq)`` the reference at each control step.
        target_pos, target_quat: ``(T+1, 16, 3)`` m and ``(T+1, 16, 4)``, the reference's bones.
        qpos, qvel: ``(T+1, nq)``, ``(T+1, nv)`` the follower's states.
        pos, quat: ``(T+1, 16, 3)`` m and ``(T+1, 16, 4)``, the follower's bones (world).
        torque: ``(T, nv-6)`` N·m, applied joint torques (mean over the step's substeps).
        assist_wrench: ``(T, 6)`` applied root wrench (mean over substeps).
        foot_contact: ``(T+1, 2)`` whether the left/right foot touches the floor.
        external_contact: ``(T,)`` whether anything but the floor touched the body.
        saturated_fraction: joint-DOF physics steps at the torque limit / all of them.
        assist_impulse_ns: the integral of the assist force's norm, N·s.
        assist_force_mean_n: mean norm of the assist force over physics steps, N.
        penetration_max_m: the deepest floor penetration at a control step, m.
        wall_seconds: time in the loop, s.
        diverged_step: control step at which the physics went unstable, or None.
        fell_step: the state at which the body fell and the run ended, or None.
    """

    name: str
    controller: str
    dt: float
    physics_dt: float
    latency_steps: int
    assist: str
    weight_n: float
    target_qpos: np.ndarray
    target_pos: np.ndarray
    target_quat: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    pos: np.ndarray = field(default_factory=lambda: np.zeros((0, 16, 3)))
    quat: np.ndarray = field(default_factory=lambda: np.zeros((0, 16, 4)))
    torque: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    assist_wrench: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))
    foot_contact: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), bool))
    external_contact: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    saturated_fraction: float = 0.0
    assist_impulse_ns: float = 0.0
    assist_force_mean_n: float = 0.0
    penetration_max_m: float = 0.0
    wall_seconds: float = 0.0
    diverged_step: int | None = None
    fell_step: int | None = None

    @property
    def num_steps(self) -> int:
        return len(self.qpos) - 1

    @property
    def steps_per_second(self) -> float:
        return self.num_steps / self.wall_seconds if self.wall_seconds > 0 else float("inf")


def run_jointed(
    body: JointedBody,
    reference: JointReference,
    controller: TorqueController,
    *,
    dt: float | None = None,
    latency_steps: int = 0,
    assist: Assist = Assist(0.0),
    hooks=(),
    stop_at_fall: bool = True,
) -> JointedTrajectory:
    """Play ``reference`` with ``controller`` on ``body``, starting at the reference's first
    frame with its velocity. The run ends when the body falls (as an episode does: what a
    fallen body does next says nothing of the controller), unless ``stop_at_fall`` is off."""
    dt = body.control_dt if dt is None else dt
    h = float(body.model.opt.timestep)
    substeps = round(dt / h)
    if substeps < 1 or abs(substeps * h - dt) > 1e-9:
        raise ValueError(f"the control step {dt} s is not a whole number of physics steps of {h} s")
    steps = (reference.num_frames - 1) // substeps
    if steps < 1:
        raise ValueError(f"{reference.name}: too short for one control step")
    if latency_steps >= steps:
        raise ValueError(f"a latency of {latency_steps} steps does not fit {reference.name} ({steps} steps)")
    if (body.servo is not None) != bool(getattr(controller, "drives_servos", False)):
        have, need = ("servos", "a servo controller (a PD-target policy)") if body.servo is not None else ("motors", "a torque controller")
        raise ValueError(f"{controller.name} cannot drive this body: its joints carry {have}, which take {need}")
    if body.servo is not None and abs(dt - body.control_dt) > 1e-12:
        raise ValueError(f"{controller.name} sets the servos once per control step of the body ({body.control_dt} s): run it at that dt, not {dt}")
    model, data = body.model, body.data
    mujoco.mj_resetData(model, data)
    data.qpos[: body.nq] = reference.qpos[0]
    data.qvel[: body.nv] = reference.qvel[0]
    mujoco.mj_forward(model, data)
    controller.reset(body, reference)
    for hook in hooks:
        hook.reset(steps, body)
    traj = _allocate(body, reference, controller.name, dt, latency_steps, assist, steps, substeps)
    t0 = time.perf_counter()
    _step_all(body, reference, controller, traj, substeps, latency_steps * substeps, assist, hooks, stop_at_fall)
    traj.wall_seconds = time.perf_counter() - t0
    if traj.diverged_step is not None or traj.fell_step is not None:
        _truncate(traj, traj.diverged_step if traj.diverged_step is not None else traj.fell_step)
    _bone_poses(body, traj)
    return traj


def _allocate(body, reference, name, dt, latency, assist, steps, substeps) -> JointedTrajectory:
    idx = np.arange(steps + 1) * substeps
    nv = body.nv
    return JointedTrajectory(
        name=reference.name, controller=name, dt=dt, physics_dt=float(body.model.opt.timestep), latency_steps=latency,
        assist=assist.label, weight_n=body.weight_n, target_qpos=reference.qpos[idx], target_pos=reference.positions[idx],
        target_quat=reference.rotations[idx], qpos=np.empty((steps + 1, body.nq)), qvel=np.empty((steps + 1, nv)),
        torque=np.zeros((steps, nv - 6)), assist_wrench=np.zeros((steps, 6)), foot_contact=np.zeros((steps + 1, 2), bool),
        external_contact=np.zeros(steps, bool),
    )  # fmt: skip


def has_fallen(body: JointedBody, target_pos: np.ndarray) -> bool:
    """The fall criterion of :func:`~actnet.sim.jointed_metrics.fall_mask` on the current
    state against the reference's bones ``target_pos (16, 3)`` m (runs the kinematics; scalar
    arithmetic, as the loop asks once per control step)."""
    head_fraction, root_distance, head = _fall_criterion()
    mujoco.mj_kinematics(body.model, body.data)
    xpos = body.data.xpos
    if xpos[body.body_ids[head], 2] < head_fraction * target_pos[head, 2]:
        return True
    root = body.body_ids[0]
    dx, dy, dz = xpos[root, 0] - target_pos[0, 0], xpos[root, 1] - target_pos[0, 1], xpos[root, 2] - target_pos[0, 2]
    return dx * dx + dy * dy + dz * dz > root_distance * root_distance


@functools.cache
def _fall_criterion() -> tuple[float, float, int]:
    """(head height fraction, root distance m, head bone) of the fall criterion (imported on
    first use: the metrics module imports this one)."""
    from .jointed_metrics import FALL_HEAD_FRACTION, FALL_ROOT_DISTANCE_M, HEAD

    return FALL_HEAD_FRACTION, FALL_ROOT_DISTANCE_M, HEAD


def _step_all(body, reference, controller, traj, substeps, delay, assist, hooks, stop_at_fall) -> None:
    """The run's physics steps (the hot loop: views cached, no allocation per step)."""
    model, data = body.model, body.data
    nv = body.nv
    limit = body.torque_limit
    qfrc = data.qfrc_applied
    history = _History(model, delay)
    obs = JointObservation()
    obs.reference = reference
    torque, wrench = np.zeros(nv - 6), np.zeros(6)
    torque_sum, wrench_sum = np.zeros(nv - 6), np.zeros(6)
    saturated = 0
    force_sum = deepest = 0.0
    bodies_outside = model.nbody > 17  # anything but the world and the 16 bones (a thrown box)
    unlimited = assist.limit is None
    nq = body.nq
    servos = data.actuator_force if body.servo is not None else None  # a view
    servo_cap = limit * (1 - 1e-9)
    qpos_now, qvel_now = data.qpos[:nq], data.qvel[:nv]  # views: they follow the state
    traj.qpos[0], traj.qvel[0] = qpos_now, qvel_now
    deepest = _floor_contacts(body, traj.foot_contact[0])
    bad_acceleration = data.warning[int(mujoco.mjtWarning.mjWARN_BADQACC)]  # a view: it follows the data
    live = delay == 0
    obs.live = data if live else None
    if live:
        obs.qpos, obs.qvel = history.observe(0, data)
    for t in range(traj.num_steps):
        for hook in hooks:
            hook.before_step(t, body)
        for s in range(substeps):
            k = t * substeps + s
            if live:
                obs.step = obs.observed_step = k
            else:
                obs.step, obs.observed_step = k, max(k - delay, 0)
                obs.qpos, obs.qvel = history.observe(k, data)
            mujoco.mj_step1(model, data)  # this state's kinematics, inertia, contacts, bias forces
            controller.act(obs, torque, wrench)
            if not unlimited:
                assist.clip(wrench, body)
            at_limit, force = kernels.apply_torques(torque, wrench, limit, qfrc, torque_sum, wrench_sum)
            force_sum += force
            mujoco.mj_step2(model, data)
            if servos is None:
                saturated += at_limit
            else:  # the joints' torques are the servos' forces (computed in mj_step2)
                torque_sum += servos
                saturated += int(np.count_nonzero(np.abs(servos) >= servo_cap))
            if bodies_outside and data.ncon:
                traj.external_contact[t] |= _external_contact(body)
        kernels.control_step_means(torque_sum, wrench_sum, substeps, traj.torque[t], traj.assist_wrench[t])  # and zeroes the sums
        traj.qpos[t + 1], traj.qvel[t + 1] = qpos_now, qvel_now
        deepest = max(deepest, _floor_contacts(body, traj.foot_contact[t + 1]))
        if bad_acceleration.number:  # MuJoCo reset the state
            traj.diverged_step = t
            break
        if stop_at_fall and has_fallen(body, traj.target_pos[t + 1]):
            traj.fell_step = t + 1
            break
    ended = traj.diverged_step if traj.diverged_step is not None else traj.fell_step
    physics_steps = (traj.num_steps if ended is None else ended + (traj.diverged_step is not None)) * substeps
    traj.saturated_fraction = saturated / max(physics_steps * (nv - 6), 1)
    traj.assist_impulse_ns = force_sum * float(model.opt.timestep)
    traj.assist_force_mean_n = force_sum / max(physics_steps, 1)
    traj.penetration_max_m = deepest


class _History:
    """The states a controller observes ``delay`` physics steps late (a ring of copies; with
    no delay, the live state itself)."""

    def __init__(self, model: mujoco.MjModel, delay: int) -> None:
        self.delay = delay
        self.q = np.empty((delay + 1, model.nq))
        self.v = np.empty((delay + 1, model.nv))
        self.live: tuple[np.ndarray, np.ndarray] | None = None

    def observe(self, k: int, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """Record step ``k``'s state; return the one of step ``max(k - delay, 0)``."""
        if self.delay == 0:
            if self.live is None:
                self.live = (data.qpos, data.qvel)  # views: they follow the state
            return self.live
        slot = k % (self.delay + 1)
        self.q[slot], self.v[slot] = data.qpos, data.qvel
        seen = max(k - self.delay, 0) % (self.delay + 1)
        return self.q[seen], self.v[seen]


def _floor_contacts(body: JointedBody, feet: np.ndarray) -> float:
    """Now: the deepest floor penetration (m, 0 if none), and into ``feet (2,)`` bool whether
    the left and right foot boxes touch the floor (MuJoCo's contacts of the last step; read
    once per control step)."""
    contact = body.data.contact
    left, right = body.foot_geoms
    return kernels.floor_contacts(contact.geom, contact.dist, body.floor_geom, left, right, feet)


def _external_contact(body: JointedBody) -> bool:
    """Whether anything but the floor touches the body now (a thrown box)."""
    geoms = body.data.contact.geom
    if not len(geoms):
        return False
    roots = body.model.body_rootid[body.model.geom_bodyid[geoms]]  # (ncon, 2)
    other = (geoms != body.floor_geom).all(axis=1) & (roots[:, 0] != roots[:, 1])
    return bool(other.any())


def _bone_poses(body: JointedBody, traj: JointedTrajectory) -> None:
    """The follower's bone poses from its recorded states (kinematics on a scratch copy)."""
    scratch = mujoco.MjData(body.model)
    n = len(traj.qpos)
    traj.pos = np.empty((n, 16, 3))
    traj.quat = np.empty((n, 16, 4))
    for i in range(n):
        scratch.qpos[: body.nq] = traj.qpos[i]
        mujoco.mj_kinematics(body.model, scratch)
        traj.pos[i] = scratch.xpos[body.body_ids]
        traj.quat[i] = scratch.xquat[body.body_ids]


def _truncate(traj: JointedTrajectory, steps: int) -> None:
    """Keep the first ``steps`` control steps (the states before the physics went unstable)."""
    steps = max(steps, 1)
    for name in ("target_qpos", "target_pos", "target_quat", "qpos", "qvel", "foot_contact"):
        setattr(traj, name, getattr(traj, name)[: steps + 1])
    for name in ("torque", "assist_wrench", "external_contact"):
        setattr(traj, name, getattr(traj, name)[:steps])
