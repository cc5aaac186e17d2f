"""Perturbations: random pushes to follower bones while recording (DART-style noise
injection), so datasets cover states away from perfect tracking.

Pushes arrive as a Poisson process at ``rate`` per second. Each push picks a random bone and
adds a random velocity to what the controller commanded for one step: a linear velocity of
magnitude uniform in ``[0, linear]`` m/s and an angular velocity uniform in ``[0, angular]``
rad/s, in random directions. The recorded labels stay what the analytic controller commands
in the state actually visited (recomputed from the states).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import transforms as tf
from .controllers import Controller, Observation


@dataclass(frozen=True)
class PerturbOptions:
    """Push rate (1/s), magnitudes (m/s, rad/s) and seed."""

    rate: float = 4.0
    linear: float = 1.0
    angular: float = 6.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.rate < 0 or self.linear < 0 or self.angular < 0:
            raise ValueError("perturbation rate and magnitudes must be non-negative")


class PerturbedController(Controller):
    """Executes ``inner``'s commands plus random pushes (see the module docstring)."""

    def __init__(self, inner: Controller, options: PerturbOptions = PerturbOptions(), dt: float = 0.02) -> None:
        self.inner, self.options, self.dt = inner, options, dt
        self.name = f"{inner.name}+perturb"
        self.pushes = np.zeros((0, 16, 6))

    def reset(self, num_steps: int) -> None:
        self.inner.reset(num_steps)
        rng = np.random.default_rng(self.options.seed)
        self.pushes = np.zeros((num_steps, 16, 6))
        count = rng.poisson(self.options.rate * num_steps * self.dt)
        steps = rng.integers(0, num_steps, size=count)
        bones = rng.integers(0, 16, size=count)
        lin = tf.normalize(rng.normal(size=(count, 3))) * rng.uniform(0, self.options.linear, (count, 1)) if count else np.zeros((0, 3))
        ang = tf.normalize(rng.normal(size=(count, 3))) * rng.uniform(0, self.options.angular, (count, 1)) if count else np.zeros((0, 3))
        np.add.at(self.pushes, (steps, bones), np.hstack([lin, ang]))

    def max_steps(self) -> int | None:
        return self.inner.max_steps()

    def check_latency(self, latency_steps: int) -> None:
        self.inner.check_latency(latency_steps)

    def command(self, obs: Observation, v_out: np.ndarray, w_out: np.ndarray) -> None:
        self.inner.command(obs, v_out, w_out)
        push = self.pushes[obs.step]
        v_out += push[:, :3]
        w_out += push[:, 3:]
