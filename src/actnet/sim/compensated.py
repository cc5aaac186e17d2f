"""The latency-compensated analytic controller: the reference for what is achievable when
observations arrive ``latency`` steps late.

At step ``t`` it observes ``s_{t-N}`` and ``g_{t-N}``. Its own commands of steps
``t-N .. t-1`` are still in flight (they act, or acted, after that observation), so it
predicts the follower's state at ``t`` by integrating them exactly as the physics does
(``p += v dt``; ``q = exp(ω dt) q``, world frame), extrapolates the groundtruth ``N`` steps
ahead at its last observed velocity, and commands the deadbeat velocity from the predicted
state to the predicted target. With ``N = 0`` it is the analytic controller; without contact
its prediction of the follower is exact, so any remaining error comes from the motion the
delayed observation could not show.
"""

from __future__ import annotations

import numpy as np

from .. import transforms as tf
from .controllers import Controller, Observation


class CompensatedController(Controller):
    """Deadbeat control on the predicted state (see the module docstring)."""

    def __init__(self, latency_steps: int, gain: float = 1.0, extrapolate: bool = True) -> None:
        if latency_steps < 0:
            raise ValueError(f"latency_steps must be >= 0, got {latency_steps}")
        self.latency = int(latency_steps)
        self.gain = float(gain)
        self.extrapolate = extrapolate
        self.name = f"compensated(latency={self.latency})"
        self._sent_v: list[np.ndarray] = []
        self._sent_w: list[np.ndarray] = []
        self._last_target: tuple[np.ndarray, np.ndarray] | None = None
        self._last_obs_step = -1

    def reset(self, num_steps: int) -> None:
        self._sent_v, self._sent_w = [], []
        self._last_target, self._last_obs_step = None, -1

    def command(self, obs: Observation, v_out: np.ndarray, w_out: np.ndarray) -> None:
        dt = obs.dt
        pos, quat = obs.pos.copy(), obs.quat.copy()
        # Commands issued after the observed state was taken: steps observed_step .. step-1.
        in_flight = obs.step - obs.observed_step
        for v, w in zip(self._sent_v[len(self._sent_v) - in_flight :], self._sent_w[len(self._sent_w) - in_flight :]):
            pos += v * dt
            quat = tf.quat_mul(tf.rotvec_to_quat(w * dt), quat)
        target_pos, target_quat = self._predicted_target(obs, in_flight)
        k = self.gain / dt
        v_out[:] = k * (target_pos - pos)
        w_out[:] = k * tf.quat_to_rotvec(tf.quat_mul(target_quat, tf.quat_conj(quat)))
        self._sent_v.append(v_out.copy())
        self._sent_w.append(w_out.copy())
        keep = self.latency + 1
        if len(self._sent_v) > keep:
            del self._sent_v[:-keep], self._sent_w[:-keep]

    def _predicted_target(self, obs: Observation, ahead: int) -> tuple[np.ndarray, np.ndarray]:
        """The groundtruth ``ahead`` steps after the observed one, at constant velocity."""
        tp, tq = obs.target_pos.copy(), obs.target_quat.copy()
        prev = self._last_target if obs.observed_step == self._last_obs_step + 1 else None
        if obs.observed_step != self._last_obs_step:
            self._last_target, self._last_obs_step = (tp, tq), obs.observed_step
        if not self.extrapolate or ahead == 0 or prev is None:
            return tp, tq
        step_p = tp - prev[0]
        step_r = tf.quat_to_rotvec(tf.quat_mul(tq, tf.quat_conj(prev[1])))
        return tp + ahead * step_p, tf.quat_mul(tf.rotvec_to_quat(ahead * step_r), tq)
