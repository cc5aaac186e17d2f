"""The free body's controller interface: what the control loop (:mod:`actnet.sim.loop`)
shows a controller and what it asks of it. The controllers themselves sit above the bodies
and the data layer, in :mod:`actnet.control`.

Every controller writes ``v (16, 3)`` m/s (velocity of each bone's joint) and
``w (16, 3)`` rad/s (angular velocity), both world frame, into arrays the loop owns.
"""

from __future__ import annotations


import numpy as np

from .. import transforms as tf

class Observation:
    """What a controller sees at one control step (arrays are views; do not keep them).

    Attributes:
        step: the control step being commanded (0-based).
        observed_step: the step the state and target were taken at (``step - latency``,
            clamped at 0).
        qpos: ``(16, 7)`` follower free-joint positions: joint position (m, world) and
            orientation quaternion per bone (see :attr:`pos`, :attr:`quat`).
        qvel: ``(16, 6)`` follower free-joint velocities: linear m/s world, angular rad/s
            *body* frame (see :meth:`angular_velocity`).
        target_pos: ``(16, 3)`` m, groundtruth joints.
        target_quat: ``(16, 4)`` groundtruth orientations.
        contact: whether the follower touched anything during the step that led to the
            observed state (as late as the state itself).
        dt: control step, seconds.
    """

    __slots__ = ("step", "observed_step", "qpos", "qvel", "target_pos", "target_quat", "contact", "dt")

    def __init__(self, dt: float) -> None:
        self.dt = dt
        self.step = 0
        self.observed_step = 0
        self.contact = False

    @property
    def pos(self) -> np.ndarray:
        """``(16, 3)`` m, follower joints, world frame."""
        return self.qpos[:, :3]

    @property
    def quat(self) -> np.ndarray:
        """``(16, 4)`` follower orientations."""
        return self.qpos[:, 3:]

    @property
    def linear_velocity(self) -> np.ndarray:
        """``(16, 3)`` m/s, world frame."""
        return self.qvel[:, :3]

    @property
    def angular_velocity(self) -> np.ndarray:
        """``(16, 3)`` rad/s, world frame."""
        return tf.quat_rotate(self.quat, self.qvel[:, 3:])


class Controller:
    """Base class. Subclasses implement :meth:`command`."""

    name = "controller"

    def reset(self, num_steps: int) -> None:
        """Called once before a run of ``num_steps`` steps."""

    def max_steps(self) -> int | None:
        """The most steps this controller can command (None: no limit)."""
        return None

    def check_latency(self, latency_steps: int) -> None:
        """Called once before a run with its observation latency; raise ValueError if this
        controller cannot act under it (one trained for another latency)."""

    def command(self, obs: Observation, v_out: np.ndarray, w_out: np.ndarray) -> None:
        raise NotImplementedError

    def applied(self, v: np.ndarray, w: np.ndarray) -> None:
        """Another command than this controller's was applied this step (a controller that
        combines several tells the others); controllers that remember their commands use it."""
