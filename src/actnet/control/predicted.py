"""Latency compensation for the jointed body's torque controllers: plan on the predicted
present, not on the late observation.

With a latency of ``D`` physics steps, a controller acting at step ``k`` sees the state of
step ``o = k - D`` and the reference up to frame ``o + 1``. The torques it sent at steps
``o .. k - 1`` are still unseen in that state, but it knows them, and it knows the model:
:class:`PredictedStateController` copies the observed state into a scratch ``MjData`` and
steps it ``D`` times with those torques (clipped to the joints' limits, as the loop clips
them; no assist), so the wrapped controller plans on a prediction of the body's state at
``k``: exact while nothing the controller cannot see acts on the body (a thrown box), a
Smith predictor. The reference is the one that has arrived (:func:`delayed_reference`): the
body is predicted, the motion is not. Extrapolating the reference ``D`` steps ahead at its
last velocity was tried and made a squat fall at a latency of two control steps; tracking
the late reference keeps the standing clips up at one to three (``docs/RESULTS.md``).
"""

from __future__ import annotations

import mujoco
import numpy as np

from ..sim.joint_space import JointReference
from ..sim.jointed_body import JointedBody
from ..sim.jointed_loop import JointObservation


class PredictedStateController:
    """``inner`` planning on the predicted present (see the module docstring).

    Args:
        inner: a torque controller run with the assist off.
        delay_steps: the latency, physics steps (control steps times substeps).
    """

    def __init__(self, inner, delay_steps: int) -> None:
        if delay_steps < 1:
            raise ValueError(f"a predictor needs a latency of at least one physics step, got {delay_steps}")
        self.inner, self.delay = inner, delay_steps
        self.name = inner.name

    def reset(self, body: JointedBody, reference: JointReference) -> None:
        self.body = body
        self.model = body.model
        self.scratch = mujoco.MjData(body.model)
        self._sent = np.zeros((self.delay, body.nv - 6))  # ring: the torque sent at step s in slot s % D
        self._reference = delayed_reference(reference, self.delay)
        self._obs = JointObservation()
        self._obs.reference, self._obs.live = self._reference, None
        self.inner.reset(body, self._reference)

    def act(self, obs: JointObservation, torque: np.ndarray, assist: np.ndarray) -> None:
        d, m, nv = self.scratch, self.model, self.body.nv
        d.qpos[:], d.qvel[:] = obs.qpos, obs.qvel
        d.qfrc_applied[:] = 0.0
        for s in range(obs.observed_step, obs.step):  # the torques sent since the observation
            d.qfrc_applied[6:nv] = self._sent[s % self.delay]
            mujoco.mj_step(m, d)
        pred = self._obs
        pred.step = pred.observed_step = obs.step
        pred.qpos, pred.qvel = d.qpos, d.qvel
        self.inner.act(pred, torque, assist)
        assist[:] = 0.0
        self._sent[obs.step % self.delay] = np.clip(torque, -self.body.torque_limit, self.body.torque_limit)


def delayed_reference(reference: JointReference, delay_steps: int) -> JointReference:
    """The reference as a controller ``delay_steps`` physics steps late has it: frame ``k`` is
    frame ``k - delay_steps - 1`` (the newest frame ``o + 1`` has arrived, and frame ``o``'s
    velocity and acceleration need it), bone poses included."""
    n = reference.num_frames
    seen = np.clip(np.arange(n) - delay_steps - 1, 0, n - 1)
    return JointReference(reference.name, reference.dt, reference.qpos[seen], reference.qvel[seen], reference.positions[seen], reference.rotations[seen], reference.report)


class PredictedServoController:
    """A servo controller (``drives_servos``: the servos alone, a policy bundle, a served
    policy) deciding on the predicted present, ``delay_steps`` physics steps late.

    The servos' targets it set over the last ``delay_steps`` physics steps are still unseen in
    the late state, but it knows them: at each control step it copies the observed state into
    a scratch ``MjData``, steps it with those targets, and lets ``inner`` decide on that
    prediction as if there were no latency (the observation a policy trained without latency
    expects), against the reference as it plays (a clip's frames are known ahead). Exact but
    for what acts unseen on the body (a box thrown after the observation).

    Args:
        inner: a controller with ``drives_servos = True``
            (:class:`~actnet.control.jointed_network.ServoReferenceController` or a subclass).
        delay_steps: the latency, physics steps (control steps times substeps).
    """

    drives_servos = True

    def __init__(self, inner, delay_steps: int) -> None:
        if delay_steps < 1:
            raise ValueError(f"a predictor needs a latency of at least one physics step, got {delay_steps}")
        if not getattr(inner, "drives_servos", False):
            raise ValueError(f"{inner.name} drives no servos: use PredictedStateController")
        self.inner, self.delay = inner, delay_steps
        self.name = inner.name
        self.gains = inner.gains
        if hasattr(inner, "summary"):  # a remote policy's round trips
            self.summary = inner.summary

    def reset(self, body: JointedBody, reference: JointReference) -> None:
        self.inner.reset(body, reference)
        self.body, self.model = body, body.model
        self.scratch = mujoco.MjData(body.model)
        self.substeps = self.inner.substeps
        self._sent = np.zeros((self.delay, body.model.nu))  # ring: the targets of step s in slot s % D
        self._obs = JointObservation()
        self._obs.reference, self._obs.live = reference, None

    def act(self, obs: JointObservation, torque: np.ndarray, assist: np.ndarray) -> None:
        """At a control step's first physics step, predict the present (``delay`` physics
        steps of the scratch ``MjData`` from the observed state, each with the servo targets
        of that step, rad: the ring ``_sent (delay, nu)``) and let ``inner`` decide on it;
        then record the targets ``inner`` left in the body's ``ctrl`` for this step."""
        if obs.step % self.substeps == 0:
            d, m = self.scratch, self.model
            d.qpos[:], d.qvel[:] = obs.qpos, obs.qvel
            for s in range(obs.observed_step, obs.step):  # the targets held since the observation
                d.ctrl[:] = self._sent[s % self.delay]
                mujoco.mj_step(m, d)
            pred = self._obs
            pred.step = pred.observed_step = obs.step
            pred.qpos, pred.qvel = d.qpos, d.qvel
            obs = pred
        self.inner.act(obs, torque, assist)
        self._sent[obs.step % self.delay] = self.body.data.ctrl

    def close(self) -> None:
        getattr(self.inner, "close", lambda: None)()
