"""Actuation: turn commanded bone velocities into the forces and torques that produce them.

A controller commands, per bone, a linear velocity ``v`` (m/s, of the bone's joint, world
frame) and an angular velocity ``w`` (rad/s, world frame). For a free body MuJoCo's state is
``qvel = [v_joint (world), w (body frame)]`` and one Euler step is
``(M + dt·D) (qvel' - qvel)/dt = f_applied - bias - D·qvel`` (no contact), where ``M``
couples the joint's velocity with the rotation through the centre-of-mass offset and
``bias`` holds the gyroscopic (and, if on, gravity) terms. Choosing
``f_applied = M (qvel_des - qvel)/dt + bias + D·qvel_des`` makes ``qvel' = qvel_des`` exactly
— the thesis's ``F = m (v - v_cur)/dt``, ``tau = I (w - w_cur)/dt``, done right for a body
whose joint is not its centre of mass. The generalised force is a force at the joint (world
frame) and a torque (body frame); :meth:`VelocityActuation.wrench_at_com` gives the same
as a force and torque at the centre of mass, world frame, for engines that apply them there.
"""

from __future__ import annotations

import numpy as np

from . import kernels
from .mass import mass_of, sparse_layout
from .scene import Scene

NUM_FOLLOWER_DOFS = 16 * 6


class VelocityActuation:
    """Applies commanded velocities to the follower of ``scene``.

    Call :meth:`apply` after ``mj_step1`` (which computes the mass matrix and bias forces of
    the current state) and before ``mj_step2``.
    """

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        m, d = scene.model, scene.data
        self._inv_dt = 1.0 / m.opt.timestep
        self._qpos = d.qpos[: 16 * 7].reshape(16, 7)
        self._qvel = d.qvel[:NUM_FOLLOWER_DOFS].reshape(16, 6)
        self._qvel_des = np.zeros((16, 6))
        self._delta = np.zeros((16, 6))
        self._m_delta = np.zeros(NUM_FOLLOWER_DOFS)
        self._mass = mass_of(d)
        self._layout = sparse_layout(m, NUM_FOLLOWER_DOFS)[:3]  # the follower's rows couple only among themselves
        self._damping = np.array(m.dof_damping[:NUM_FOLLOWER_DOFS])
        self._bias = d.qfrc_bias[:NUM_FOLLOWER_DOFS]
        self._applied = d.qfrc_applied[:NUM_FOLLOWER_DOFS]

    def apply(self, v: np.ndarray, w: np.ndarray) -> None:
        """Set ``qfrc_applied`` so the follower's velocities after this step are ``v, w``
        (``(16, 3)`` each, world frame) when nothing else acts on it."""
        kernels.velocity_force(self._qpos, self._qvel, v, w, self._mass, *self._layout, self._bias, self._damping, self._inv_dt, self._qvel_des, self._delta, self._m_delta, self._applied)

    def wrench_at_com(self) -> tuple[np.ndarray, np.ndarray]:
        """The applied generalised force as forces ``(16, 3)`` N and torques ``(16, 3)`` N·m
        acting at each body's centre of mass, world frame (MuJoCo's ``xfrc_applied`` layout).
        With servo stiffness (or damping) it includes ``D·qvel_des``, which reaches the
        commanded velocity only together with MuJoCo's implicit damping ``D``: an engine
        without it should take the force of a scene with ``servo_stiffness = 0``."""
        d = self.scene.data
        ids = self.scene.follower_body_ids
        f = self._applied.reshape(16, 6)
        rot = d.xmat[ids].reshape(16, 3, 3)
        force = f[:, :3].copy()
        torque_joint = np.einsum("bij,bj->bi", rot, f[:, 3:])
        # Moving a force from the joint to the centre of mass adds (joint - com) x F.
        lever = d.xpos[ids] - d.xipos[ids]
        return force, torque_joint + np.cross(lever, force)

    def clear(self) -> None:
        self._applied[:] = 0.0
