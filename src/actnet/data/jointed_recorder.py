"""The jointed body's recorder: run clips with a reference controller and turn every control
step into a row of :mod:`actnet.data.proprio` (observation, and the controller's torques and
assist as labels).

A run is a clip (plain or mirrored) played on the jointed body from its first frame, root
motion kept, grounded, with the controller and assist of :class:`JointedRecordOptions`; it
ends when the body falls (the states after a fall are no one's to imitate), so a run without
assist holds the steps up to its fall. Row ``t``: the state of control step ``t`` against the
reference one step later; labels: the torques and assist applied over that step (the mean of
its physics steps).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .. import __version__
from ..motion.clip import MotionClip
from . import proprio
from .proprio import JointedFeatureSpec
from .recorder import RecordingError, RunRows, run_seeds, validate_rows

@dataclass(frozen=True)
class JointedRecordOptions:
    """What to record on the jointed body.

    Attributes:
        controller: ``"inverse-dynamics"`` or ``"pd"`` (see :mod:`actnet.control.jointed`).
        assist: the root assist: ``"off"``, ``"unlimited"`` or K (multiples of body weight).
        mirror: also record each clip's mirror image.
        dome: throw the collider dome's boxes at the body (seeded per run).
        seed: base seed; each run derives its own from (seed, run index, mirrored).
        dt: control step, s.
    """

    controller: str = "inverse-dynamics"
    assist: str = "off"
    mirror: bool = True
    dome: bool = False
    seed: int = 0
    dt: float = 0.02
    spec: JointedFeatureSpec = field(default_factory=JointedFeatureSpec)

    def __post_init__(self) -> None:
        from ..control.jointed import REFERENCE_CONTROLLERS, reference_controller
        from ..sim.jointed_loop import Assist

        if self.controller not in REFERENCE_CONTROLLERS:
            raise ValueError(f"controller {self.controller!r} does not label the jointed body: use {', '.join(REFERENCE_CONTROLLERS)}")
        reference_controller(self.controller, Assist.parse(self.assist))  # the pair is one it takes
        if self.spec.labels != "torque":
            raise ValueError(f"the recorder labels with a reference controller's torques, not {self.spec.labels!r} (actnet distill-jointed writes the expert's actions)")
        if self.spec.previous_action:
            raise ValueError("the recorder's reference controllers apply torques, not servo-offset actions: it records no previous action (actnet distill-jointed --previous-action does)")
        if self.spec.lookahead:
            raise ValueError("the recorder writes the 151 columns of the reference controllers' rows, with no lookahead (actnet distill-jointed --lookahead does; tools/jointed_add_lookahead.py adds them to rows after)")

    def to_dict(self) -> dict:
        return {"body": "jointed", "controller": self.controller, "assist": self.assist, "mirror": self.mirror, "dome": self.dome, "seed": self.seed, "dt": self.dt}

    def record_run(self, clip: MotionClip, index: int) -> RunRows:
        """Record one run of ``clip`` (see the module docstring)."""
        from ..control.jointed import reference_controller
        from ..sim.dome import ColliderDome, DomeOptions
        from ..sim.joint_space import joint_reference
        from ..sim.jointed_body import JointedOptions, build_jointed
        from ..sim.jointed_loop import Assist, run_jointed

        dome_seed, _ = run_seeds(self.seed, index, clip.mirrored)
        dome = DomeOptions(seed=dome_seed) if self.dome else None
        body = build_jointed(clip.rig, JointedOptions(control_dt=self.dt), extra_worldbody=dome.xml() if dome else "")
        reference = joint_reference(clip, body)
        assist = Assist.parse(self.assist)
        hooks = [ColliderDome(dome)] if dome else []
        traj = run_jointed(body, reference, reference_controller(self.controller, assist), dt=self.dt, assist=assist, hooks=hooks)
        if traj.diverged_step is not None:
            raise RecordingError(f"{clip.label}: step {traj.diverged_step}: the simulation diverged (unstable physics)")
        X = proprio.observe(traj.qpos[:-1], traj.qvel[:-1], traj.target_qpos[1:])
        y = proprio.labels(traj.qpos[:-1], traj.torque, traj.assist_wrench)
        validate_rows(clip.label, X, y)
        return RunRows(
            label=clip.label, clip=clip.name, mirrored=clip.mirrored, X=X.astype(np.float32), y=y.astype(np.float32),
            contact=traj.external_contact.copy(), duration_s=traj.num_steps * traj.dt, source=str(clip.meta.get("source", "")),
            extra={"fell_s": None if traj.fell_step is None else round(traj.fell_step * traj.dt, 6)},
        )  # fmt: skip

    @property
    def meta(self) -> dict:
        return {"dt": self.dt, "seed": self.seed, "recorder": self.to_dict(), "actnet_version": __version__}
