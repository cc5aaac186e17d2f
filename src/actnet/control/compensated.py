"""The latency-compensated analytic controller: the reference for what is achievable when
observations arrive ``latency`` steps late.

At step ``t`` it observes ``s_{t-N}`` and ``g_{t-N}``. Its own commands of steps
``t-N .. t-1`` are still in flight (they act, or acted, after that observation), so it
predicts the follower's state at ``t`` by integrating them exactly as the physics does
(``p += v dt``; ``q = exp(ω dt) q``, world frame), extrapolates the groundtruth ``N`` steps
ahead at its last observed velocity, and commands the deadbeat velocity from the predicted
state to the predicted target.

The groundtruth is extrapolated as a body, not bone by bone: the root's position and
rotation and every joint's rotation relative to its parent advance at their last observed
rates, and the pose is rebuilt by forward kinematics with the bone offsets the observation
shows (each child's joint in its parent's frame). The prediction is wrong where the motion
accelerates, but it is always a connected body; extrapolating each bone's world position
on its own would tear fast limbs apart (a swinging shin moves on an arc, its tangent leaves
the knee), and a deadbeat follower copies such a tear as a joint gap. With ``N = 0`` it is the analytic controller; without contact
its prediction of the follower is exact, so any remaining error comes from the motion the
delayed observation could not show.
"""

from __future__ import annotations

import numpy as np

from .. import transforms as tf
from .. import fastkin
from ..rig import PARENTS, local_rotations, world_rotations
from ..sim.controllers import Controller, Observation

_PARENTS = np.asarray(PARENTS)


class StatePredictor:
    """The follower's and the groundtruth's state at the current step, predicted from a late
    observation (see the module docstring); tell it every command with :meth:`sent`.

    Args:
        extrapolate: also extrapolate the groundtruth at its last observed velocity.
    """

    def __init__(self, extrapolate: bool = True) -> None:
        self.extrapolate = extrapolate
        self.reset()

    def reset(self) -> None:
        self._sent_v: list[np.ndarray] = []
        self._sent_w: list[np.ndarray] = []
        self._last_target: tuple[np.ndarray, np.ndarray] | None = None
        self._last_obs_step = -1

    def predict(self, obs: Observation) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
        """``(pos (16, 3), quat (16, 4), target_pos, target_quat, in_flight)`` at ``obs.step``:
        the observed follower advanced by the commands in flight, and the target extrapolated
        by as many steps. With no latency: the observation itself."""
        dt = obs.dt
        pos, quat = obs.pos.copy(), obs.quat.copy()
        # Commands issued after the observed state was taken: steps observed_step .. step-1.
        in_flight = min(obs.step - obs.observed_step, len(self._sent_v))
        for v, w in zip(self._sent_v[len(self._sent_v) - in_flight :], self._sent_w[len(self._sent_w) - in_flight :]):
            pos += v * dt
            quat = tf.quat_mul(tf.rotvec_to_quat(w * dt), quat)
        target_pos, target_quat = self._predicted_target(obs, in_flight)
        return pos, quat, target_pos, target_quat, in_flight

    def last_sent(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The last command ``(v (16, 3), ω (16, 3))`` (world frame), or None."""
        return (self._sent_v[-1], self._sent_w[-1]) if self._sent_v else None

    def sent(self, v: np.ndarray, w: np.ndarray, keep: int) -> None:
        """Record the command just issued; keep the last ``keep`` (latency + 1)."""
        self._sent_v.append(v.copy())
        self._sent_w.append(w.copy())
        if len(self._sent_v) > keep:
            del self._sent_v[:-keep], self._sent_w[:-keep]

    def replace_last(self, v: np.ndarray, w: np.ndarray) -> None:
        """The last command recorded was not the one applied: this one was."""
        if self._sent_v:
            self._sent_v[-1], self._sent_w[-1] = v.copy(), w.copy()

    def _predicted_target(self, obs: Observation, ahead: int) -> tuple[np.ndarray, np.ndarray]:
        """The groundtruth ``ahead`` steps after the observed one, at constant joint rates."""
        tp, tq = obs.target_pos.copy(), obs.target_quat.copy()
        prev = self._last_target if obs.observed_step == self._last_obs_step + 1 else None
        if obs.observed_step != self._last_obs_step:
            self._last_target, self._last_obs_step = (tp, tq), obs.observed_step
        if not self.extrapolate or ahead == 0 or prev is None:
            return tp, tq
        return extrapolate_pose(prev[0], prev[1], tp, tq, ahead)


def extrapolate_pose(prev_pos: np.ndarray, prev_quat: np.ndarray, pos: np.ndarray, quat: np.ndarray, ahead: int) -> tuple[np.ndarray, np.ndarray]:
    """The pose ``(pos (16, 3), quat (16, 4))`` ``ahead`` steps after ``pos, quat``, given the
    pose one step before (``prev_*``), at constant root velocity and joint angular rates; the
    bone offsets are those of ``pos, quat`` (see the module docstring)."""
    prev_local, local = local_rotations(prev_quat), local_rotations(quat)
    # Joint rates in the parent's frame (root: world), as one step's rotation vector.
    rate = tf.quat_to_rotvec(tf.quat_mul(local, tf.quat_conj(prev_local)))
    out_quat = world_rotations(tf.quat_mul(tf.rotvec_to_quat(ahead * rate), local))
    offsets = np.zeros_like(pos)  # each joint in its parent's frame, as observed
    offsets[1:] = tf.quat_rotate(tf.quat_conj(quat[_PARENTS[1:]]), pos[1:] - pos[_PARENTS[1:]])
    root = pos[0] + ahead * (pos[0] - prev_pos[0])
    return fastkin.fk(root, out_quat, offsets, PARENTS), out_quat


class CompensatedController(Controller):
    """Deadbeat control on the predicted state (see the module docstring)."""

    def __init__(self, latency_steps: int, gain: float = 1.0, extrapolate: bool = True) -> None:
        if latency_steps < 0:
            raise ValueError(f"latency_steps must be >= 0, got {latency_steps}")
        self.latency = int(latency_steps)
        self.gain = float(gain)
        self.predictor = StatePredictor(extrapolate)
        self.name = f"compensated(latency={self.latency})"

    def reset(self, num_steps: int) -> None:
        self.predictor.reset()

    def applied(self, v: np.ndarray, w: np.ndarray) -> None:
        """Another command than this controller's was applied this step (see
        :class:`~actnet.control.switching.SwitchingController`): predict with that one."""
        self.predictor.replace_last(v, w)

    def command(self, obs: Observation, v_out: np.ndarray, w_out: np.ndarray) -> None:
        pos, quat, target_pos, target_quat, _ = self.predictor.predict(obs)
        k = self.gain / obs.dt
        v_out[:] = k * (target_pos - pos)
        w_out[:] = k * tf.quat_to_rotvec(tf.quat_mul(target_quat, tf.quat_conj(quat)))
        self.predictor.sent(v_out, w_out, keep=self.latency + 1)
