"""A policy bundle driving the jointed body's servos in :func:`~actnet.sim.jointed_loop.run_jointed`.

Once per control step (the first physics step of it) the controller observes as
``actnet/JointedTrack-v0`` does (:func:`actnet.data.proprio.observe` of the state it sees,
``latency`` late, against the reference one control step after that state), runs the
policy in ONNX Runtime, and sets the servos' targets: the reference's pose at the end of the
present step turned by the action (``pd``: :func:`actnet.sim.servo.residual_targets`; or, a
``servo`` action, the servos' targets on it moved by the action:
:func:`actnet.sim.servo.offset_targets`). Run from a
clip's first frame, it takes the same steps as the environment's episode from there.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..data import proprio
from ..nn.policy_bundle import PolicyBundle, PolicyRunner, load_policy_bundle
from ..sim.joint_space import JointReference
from ..sim.jointed_body import JointedBody
from ..sim.jointed_loop import JointObservation
from ..sim.servo import ACTION_TARGETS, PD_ACTION_RAD, ServoGains


class ServoReferenceController:
    """The servos on the reference itself (the zero residual action): the jointed body's PD
    baseline without assist, the one a policy must beat (``--controller servo``).

    Args:
        gains: the servos' gains (default: those ``actnet train-jointed`` trains with).
        scale_rad: what an action of 1 turns a target by, rad.
    """

    drives_servos = True
    name = "servo"
    latency_steps = 0  # the control steps late its observations were when it was made (a policy trained with latency)
    action_kind = "pd"  # how ``action`` turns into targets (:data:`~actnet.sim.servo.ACTION_TARGETS`)
    previous_action = False  # whether its observation ends with the action decided at the last control step
    lookahead: tuple[int, ...] = ()  # the control steps ahead whose reference frames it observes (:mod:`actnet.data.proprio`)

    def __init__(self, gains: ServoGains = ServoGains(), scale_rad: float = PD_ACTION_RAD) -> None:
        self.gains, self.scale_rad = gains, scale_rad
        self.action: np.ndarray | None = None

    def reset(self, body: JointedBody, reference: JointReference) -> None:
        if body.servo != self.gains:
            raise ValueError(f"{self.name} drives servos {self.gains}; the body has {body.servo} (build it with those gains)")
        self.body, self.reference = body, reference
        self.substeps = round(body.control_dt / float(body.model.opt.timestep))
        self.last = reference.num_frames - 1
        self.action = np.zeros(body.nv - 6)

    def act(self, obs: JointObservation, torque: np.ndarray, assist: np.ndarray) -> None:
        if obs.step % self.substeps:
            return  # the targets hold over the control step
        self.decide(obs)
        body, ref = self.body, self.reference
        k = min(obs.step + self.substeps, self.last)
        ACTION_TARGETS[self.action_kind](body, ref.qpos[k], ref.qvel[k], self.action, self.scale_rad, body.data.ctrl)

    def decide(self, obs: JointObservation) -> None:
        """Set ``self.action`` for this control step (here: none, the reference itself)."""

    def last_decision(self) -> np.ndarray:
        """``(nu,)`` the action decided at the last control step (zero before the first): what
        a policy with ``previous_action`` observes. Here ``action`` before this step's
        decision; a controller that adds noise to what it applies returns the action clean."""
        return self.action

    def policy_observation(self, obs: JointObservation) -> np.ndarray:
        """``(1, O)`` float32: what ``actnet/JointedTrack-v0`` observes of ``obs`` (the state
        seen, against the reference one control step after it, and with ``lookahead`` the
        reference that many control steps after it); with ``previous_action``, ending with
        :meth:`last_decision`."""
        body, qpos = self.body, self.reference.qpos
        target = qpos[min(obs.observed_step + self.substeps, self.last)]
        ahead = qpos[[min(obs.observed_step + a * self.substeps, self.last) for a in self.lookahead]][None] if self.lookahead else None
        previous = self.last_decision()[None] if self.previous_action else None
        return proprio.observe(obs.qpos[None, : body.nq], obs.qvel[None, : body.nv], target[None], previous, ahead).astype(np.float32)


def check_steps(name: str, control_dt: float, physics_dt: float, body: JointedBody) -> None:
    """Refuse a body whose control or physics step is not the policy's (s)."""
    if abs(body.control_dt - control_dt) > 1e-12 or abs(float(body.model.opt.timestep) - physics_dt) > 1e-12:
        raise ValueError(f"{name} acts every {control_dt} s on physics steps of {physics_dt} s; the body's are {body.control_dt} and {body.model.opt.timestep}")


class JointedPolicyController(ServoReferenceController):
    """The policy of a bundle (:mod:`actnet.nn.policy_bundle`) as a servo controller.

    Args:
        bundle_or_path: a :class:`PolicyBundle` or its directory.
    """

    def __init__(self, bundle_or_path: PolicyBundle | str | Path) -> None:
        bundle = bundle_or_path if isinstance(bundle_or_path, PolicyBundle) else load_policy_bundle(bundle_or_path)
        super().__init__(bundle.gains, bundle.action_scale_rad)
        self.runner = PolicyRunner(bundle)
        self.bundle = bundle
        self.name = f"network:{bundle.path.name}"
        self.latency_steps = bundle.latency_steps
        self.action_kind = bundle.action_kind
        self.previous_action = bundle.previous_action
        self.lookahead = bundle.lookahead

    def reset(self, body: JointedBody, reference: JointReference) -> None:
        meta = self.bundle.meta["body"]
        check_steps(self.name, meta["control_dt"], meta["physics_dt"], body)
        super().reset(body, reference)

    def decide(self, obs: JointObservation) -> None:
        self.action[:] = self.runner.predict(self.policy_observation(obs))[0]
