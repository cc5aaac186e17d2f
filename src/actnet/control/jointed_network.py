"""A policy bundle driving the jointed body's servos in :func:`~actnet.sim.jointed_loop.run_jointed`.

Once per control step (the first physics step of it) the controller observes as
``actnet/JointedTrack-v0`` does (:func:`actnet.data.proprio.observe` of the state it sees,
``latency`` late, against the reference one control step after that state), runs the
policy in ONNX Runtime, and sets the servos' targets: the reference's pose at the end of the
present step turned by the action (:func:`actnet.sim.servo.residual_targets`). Run from a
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
from ..sim.servo import ServoGains, residual_targets


class JointedPolicyController:
    """The policy of a bundle (:mod:`actnet.nn.policy_bundle`) as a servo controller.

    Args:
        bundle_or_path: a :class:`PolicyBundle` or its directory.
    """

    drives_servos = True

    def __init__(self, bundle_or_path: PolicyBundle | str | Path) -> None:
        bundle = bundle_or_path if isinstance(bundle_or_path, PolicyBundle) else load_policy_bundle(bundle_or_path)
        self.runner = PolicyRunner(bundle)
        self.bundle = bundle
        self.name = f"network:{bundle.path.name}"
        self.gains = ServoGains(**bundle.servo)
        self.action = np.zeros(bundle.num_actions)

    def reset(self, body: JointedBody, reference: JointReference) -> None:
        if body.servo != self.gains:
            raise ValueError(f"{self.name} was trained on servos {self.gains}; the body has {body.servo} (build it with the bundle's servo gains)")
        if abs(body.control_dt - self.bundle.dt) > 1e-12 or abs(float(body.model.opt.timestep) - self.bundle.meta["body"]["physics_dt"]) > 1e-12:
            raise ValueError(f"{self.name} acts every {self.bundle.dt} s on physics steps of {self.bundle.meta['body']['physics_dt']} s; the body's are {body.control_dt} and {body.model.opt.timestep}")
        self.body, self.reference = body, reference
        self.substeps = round(body.control_dt / float(body.model.opt.timestep))
        self.last = reference.num_frames - 1

    def act(self, obs: JointObservation, torque: np.ndarray, assist: np.ndarray) -> None:
        if obs.step % self.substeps:
            return  # the targets hold over the control step
        body, ref = self.body, self.reference
        target = ref.qpos[min(obs.observed_step + self.substeps, self.last)]
        x = proprio.observe(obs.qpos[None, : body.nq], obs.qvel[None, : body.nv], target[None]).astype(np.float32)
        self.action[:] = self.runner.predict(x)[0]
        k = min(obs.step + self.substeps, self.last)
        residual_targets(body, ref.qpos[k], ref.qvel[k], self.action, self.bundle.action_scale_rad, body.data.ctrl)
