"""The network controller: a model bundle driving the follower, in-process, at every step.

Per avatar it computes the bundle's feature row of the current observation (the same
:func:`actnet.data.features.compute_rows` the recorder uses, so training and control see the
same numbers), keeps the last ``seq_length`` rows (padded with the first row at the start, so
it acts from step 0 on — the thesis waited five steps), runs the ONNX model through ONNX
Runtime (an AllForOne bundle folds the 16 bones into one batch inside the graph: one call per
step), and turns the predicted velocities back into the world frame. Bones the bundle does not
model (a bone-subset bundle) are commanded by the analytic controller.

Under observation latency (``--latency-steps N``) the controller by default first predicts the
present, as a Smith predictor does: the late observation is advanced by its own commands still
in flight and the groundtruth extrapolated by as many steps (:class:`StatePredictor`, the
same prediction as the latency-compensated analytic controller's), and the network acts on
that predicted observation. With no latency the prediction is the observation itself.
``predict=False`` feeds the late observation to the network as it is (the thesis's setting).
``gap_correction`` (0..1, by default 1) replaces the predicted linear velocities of every bone
but the Hips by the ones that keep each joint on its parent's segment
(:mod:`actnet.control.chain`), so the network cannot open the joints; 0 applies the network's
velocities as they are (the thesis's setting).
A bundle whose features include the commands in flight (``inflight_steps``, trained by
``actnet unroll --latency-steps N``) learned the compensation itself: it gets the late
observation and its own last ``N`` commands, and no predictor.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..data.features import FeatureSpec, compute_rows, labels_to_world
from .. import transforms as tf
from .chain import DEFAULT_GAP_CORRECTION, chain_velocities
from .compensated import StatePredictor
from .analytic import AnalyticController
from ..nn.windows import History
from ..sim.controllers import Controller, Observation

class SentCommands:
    """The last ``steps`` commands ``(steps, 16, 6)`` (world frame, ``[v, ω]``, oldest first),
    the inputs of a bundle with in-flight command features; zero before the first (the
    follower starts at rest). With ``steps = 0`` it keeps nothing and :attr:`inputs` is None."""

    def __init__(self, steps: int) -> None:
        self.commands = np.zeros((steps, 16, 6))

    @property
    def inputs(self) -> np.ndarray | None:
        return self.commands if len(self.commands) else None

    def reset(self) -> None:
        self.commands[:] = 0.0

    def push(self, v: np.ndarray, w: np.ndarray) -> None:
        if len(self.commands):
            self.commands[:-1] = self.commands[1:]
            self.commands[-1] = np.concatenate([v, w], axis=1)

    def replace_last(self, v: np.ndarray, w: np.ndarray) -> None:
        if len(self.commands):
            self.commands[-1] = np.concatenate([v, w], axis=1)



def check_latency(inflight_steps: int, latency_steps: int) -> None:
    """A bundle trained for ``N`` steps of latency reads its last ``N`` commands as the ones in
    flight: a run with another latency would feed it other inputs, so it is refused."""
    if inflight_steps and latency_steps != inflight_steps:
        raise ValueError(f"the bundle's in-flight command inputs were trained for {inflight_steps} steps of latency, not {latency_steps} (use --latency-steps {inflight_steps})")


def feature_row(spec: FeatureSpec, obs: Observation, inflight: np.ndarray | None = None) -> np.ndarray:
    """The feature row ``(F,)`` float32 of one observation (``inflight``: the last
    ``spec.inflight_steps`` commands ``(N, 16, 6)``, world frame, oldest first)."""
    X, _ = compute_rows(spec, obs.qpos[None], obs.qvel[None], obs.target_pos[None], obs.target_quat[None], inflight=None if inflight is None else inflight[None])
    return X[0].astype(np.float32)


class NetworkController(Controller):
    """Commands from a model bundle (see the module docstring)."""

    def __init__(self, bundle: str | Path, threads: int = 1, predict: bool = True, gap_correction: float = DEFAULT_GAP_CORRECTION) -> None:
        from ..nn.bundle import OnnxRunner, load_bundle

        self.bundle = load_bundle(bundle)
        self.runner = OnnxRunner(self.bundle, threads=threads)
        self.spec = self.bundle.spec
        self.history = History(self.bundle.seq_length, self.spec.num_features)
        self.bones = self.spec.bone_indices
        self.fallback = AnalyticController() if len(self.bones) < 16 else None
        if not 0.0 <= gap_correction <= 1.0:
            raise ValueError(f"gap_correction must be in [0, 1], got {gap_correction}")
        self.gap_correction = float(gap_correction)
        self.name = f"network:{Path(bundle).name}" + ("" if predict else " (no prediction)") + ("" if gap_correction == DEFAULT_GAP_CORRECTION else f" (gap correction {gap_correction:g})")
        self.predictor = StatePredictor() if predict and not self.spec.inflight_steps else None
        self._predicted: Observation | None = None
        self.sent = SentCommands(self.spec.inflight_steps)

    def reset(self, num_steps: int) -> None:
        self.history.reset()
        self.sent.reset()
        if self.predictor is not None:
            self.predictor.reset()

    def check_latency(self, latency_steps: int) -> None:
        check_latency(self.spec.inflight_steps, latency_steps)

    def command(self, obs: Observation, v_out: np.ndarray, w_out: np.ndarray) -> None:
        in_flight = obs.step - obs.observed_step  # of the observation as it came, before predicting
        if self.predictor is not None:
            obs = self._predict(obs)
        self._command(obs, v_out, w_out)
        self.sent.push(v_out, w_out)
        if self.predictor is not None:
            self.predictor.sent(v_out, w_out, keep=in_flight + 1)

    def _predict(self, obs: Observation) -> Observation:
        """The observation as it is predicted to be now (itself when nothing is in flight)."""
        pos, quat, target_pos, target_quat, in_flight = self.predictor.predict(obs)
        if in_flight == 0:
            return obs
        p = self._predicted or Observation(obs.dt)
        self._predicted = p
        p.step = p.observed_step = obs.step
        p.qpos = np.concatenate([pos, quat], axis=1)
        v, w = self.predictor.last_sent()  # the follower moves at its last command
        p.qvel = np.concatenate([v, tf.quat_rotate(tf.quat_conj(quat), w)], axis=1)
        p.target_pos, p.target_quat = target_pos, target_quat
        p.contact = obs.contact
        return p

    def applied(self, v: np.ndarray, w: np.ndarray) -> None:
        """Tell the predictor that another command than this controller's was applied this
        step (a :class:`~actnet.control.switching.SwitchingController` chose another)."""
        if self.predictor is not None:
            self.predictor.replace_last(v, w)
        self.sent.replace_last(v, w)

    def _command(self, obs: Observation, v_out: np.ndarray, w_out: np.ndarray) -> None:
        window = self.history.push(feature_row(self.spec, obs, self.sent.inputs))
        pred = self.runner.predict(window[None])
        vel = labels_to_world(self.spec, pred, obs.qpos[None, 0, 3:])[0]  # (bones, 6)
        if self.fallback is not None:
            self.fallback.command(obs, v_out, w_out)
        v_out[self.bones] = vel[:, :3]
        w_out[self.bones] = vel[:, 3:]
        if self.gap_correction:
            v_out[:] = chain_velocities(obs.pos, obs.quat, obs.target_pos, obs.target_quat, v_out, w_out, obs.dt, self.gap_correction)
