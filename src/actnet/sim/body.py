"""What every simulated body offers the parts that work on either one (the collider dome, a
hook, a viewer's recorder): its MuJoCo model and data, its rig, and where each bone is.

Two bodies satisfy it: the free body's :class:`~actnet.sim.scene.Scene` (16 free rigid bodies
beside the groundtruth's mocap bodies, gravity off) and the
:class:`~actnet.sim.jointed_body.JointedBody` (one tree on a floor). How a body is commanded
differs (velocities per bone, or joint torques and a root wrench), and so does its loop
(:mod:`actnet.sim.loop`, :mod:`actnet.sim.jointed_loop`); docs/ARCHITECTURE.md compares them.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import mujoco
import numpy as np

from ..rig import Rig


@runtime_checkable
class Body(Protocol):
    """A simulated avatar body (see the module docstring).

    Attributes:
        model, data: its MuJoCo model and data (anything else, such as a thrown box, is in them too).
        rig: the skeleton, segment sizes and masses it is built from.
    """

    model: mujoco.MjModel
    data: mujoco.MjData
    rig: Rig

    def bone_pose(self, bone: int) -> tuple[np.ndarray, np.ndarray]:
        """Bone ``bone``'s (rig order) joint position ``(3,)`` m and rotation ``(4,)``, world frame."""
        ...

    def bone_body_id(self, bone: int) -> int:
        """The MuJoCo body id of bone ``bone``."""
        ...
