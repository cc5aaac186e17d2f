"""The switching controller (after Chen & Narendra's switching between a fixed and an
adaptive controller): the analytic controller (or, under latency, the compensated one) while
the follower is free, a network controller while it is in contact and for ``hold_s`` seconds
after.

The analytic controller is exact without contact (the follower sits on the commanded pose one
step later); contact is where a learned controller can add something, because the deadbeat
command ignores the forces of the collision. Both controllers run at every step, so the
network's input window and latency predictor stay current whichever command is applied; the
contact flag is the observation's (as late as the state).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .controllers import AnalyticController, Controller, Observation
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

    def __init__(self, bundle: str | Path, hold_s: float = 0.5, predict: bool = True, free: Controller | None = None) -> None:
        self.network = NetworkController(bundle, predict=predict)
        self.free = free if free is not None else AnalyticController()
        self.hold_s = float(hold_s)
        self.name = f"switching:{Path(bundle).name}"
        self._last_contact = -np.inf
        self._v, self._w = np.zeros((16, 3)), np.zeros((16, 3))
        self._fv, self._fw = np.zeros((16, 3)), np.zeros((16, 3))
        self.network_steps = 0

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
        for ctrl in (self.network, self.free):
            if hasattr(ctrl, "applied"):
                ctrl.applied(v_out, w_out)
