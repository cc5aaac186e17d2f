"""Controllers that combine two.

:class:`SwitchingController` (after Chen & Narendra's switching between a fixed and an
adaptive controller): the analytic controller (or, under latency, the compensated one) while
the follower is free, a network controller while it is in contact and for ``hold_s`` seconds
after. :class:`MixedController`: DAgger's random mixture of a learner and an expert.

The analytic controller is exact without contact (the follower sits on the commanded pose one
step later); contact is where a learned controller can add something, because the deadbeat
command ignores the forces of the collision. Both controllers run at every step, so the
network's input window and latency predictor stay current whichever command is applied; the
contact flag is the observation's (as late as the state).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .analytic import AnalyticController

from ..sim.controllers import Controller, Observation
from .chain import DEFAULT_GAP_CORRECTION
from .network import NetworkController


class SwitchingController(Controller):
    """Analytic when free, network in contact (see the module docstring).

    Args:
        bundle: the network's model bundle.
        hold_s: seconds after the last contact during which the network stays in charge.
        predict: the network controller's latency predictor.
        free: the controller while free (default: the analytic controller; under latency pass
            the compensated one).
    """

    def __init__(self, bundle: str | Path, hold_s: float = 0.5, predict: bool = True, free: Controller | None = None, gap_correction: float = DEFAULT_GAP_CORRECTION) -> None:
        self.network = NetworkController(bundle, predict=predict, gap_correction=gap_correction)
        self.free = free if free is not None else AnalyticController()
        self.hold_s = float(hold_s)
        self.name = f"switching:{Path(bundle).name}"
        self._last_contact = -np.inf
        self._v, self._w = np.zeros((16, 3)), np.zeros((16, 3))
        self._fv, self._fw = np.zeros((16, 3)), np.zeros((16, 3))
        self.network_steps = 0

    def check_latency(self, latency_steps: int) -> None:
        self.network.check_latency(latency_steps)
        self.free.check_latency(latency_steps)

    def reset(self, num_steps: int) -> None:
        self.network.reset(num_steps)
        self.free.reset(num_steps)
        self._last_contact = -np.inf
        self.network_steps = 0

    def command(self, obs: Observation, v_out: np.ndarray, w_out: np.ndarray) -> None:
        if obs.contact:
            self._last_contact = obs.observed_step
        self.network.command(obs, self._v, self._w)
        self.free.command(obs, self._fv, self._fw)
        if (obs.observed_step - self._last_contact) * obs.dt <= self.hold_s:
            v_out[:], w_out[:] = self._v, self._w
            self.network_steps += 1
        else:
            v_out[:], w_out[:] = self._fv, self._fw
        # Whichever was applied, both predict the present from the commands really sent.
        self.network.applied(v_out, w_out)
        self.free.applied(v_out, w_out)


class MixedController(Controller):
    """Applies ``expert``'s command on a random ``expert_fraction`` of the steps (seeded) and
    ``learner``'s on the others (DAgger's β mixture); the learner runs every step and is told
    which command was applied."""

    def __init__(self, learner: Controller, expert: Controller, expert_fraction: float, seed: int) -> None:
        if not 0.0 <= expert_fraction <= 1.0:
            raise ValueError(f"expert_fraction must be in [0, 1], got {expert_fraction}")
        self.learner, self.expert, self.fraction = learner, expert, float(expert_fraction)
        self.rng = np.random.default_rng(seed)
        self.name = f"{learner.name}+{expert.name}({self.fraction:g})"

    def check_latency(self, latency_steps: int) -> None:
        self.learner.check_latency(latency_steps)
        self.expert.check_latency(latency_steps)

    def reset(self, num_steps: int) -> None:
        self.learner.reset(num_steps)
        self.expert.reset(num_steps)

    def command(self, obs: Observation, v_out: np.ndarray, w_out: np.ndarray) -> None:
        self.learner.command(obs, v_out, w_out)
        if self.fraction > 0 and self.rng.random() < self.fraction:
            self.expert.command(obs, v_out, w_out)
            self.learner.applied(v_out, w_out)
