"""The MuJoCo scene: a follower avatar of 16 free rigid bodies and a groundtruth avatar of 16
mocap bodies, built programmatically from a :class:`~actnet.rig.Rig`.

Follower bodies have their origin at the bone's joint and a capsule from the joint to the
segment end; they collide with external objects (contype/conaffinity bits below) but not with
each other, unless ``self_collision`` is on (then only non-adjacent pairs). Groundtruth bodies
are visual only. Gravity is off and there is no damping by default, as in the thesis.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import copy
import functools
import logging

import mujoco
import numpy as np

from ..rig import BONES, PARENTS, Rig
from . import DEFAULT_SERVO_STIFFNESS

#: Collision bits. Follower geoms collide with ``EXTERNAL`` objects (e.g. dome boxes), which
#: do not collide with each other; ``SELF`` bits are set on the follower for self-collision.
FOLLOWER_CONTYPE, FOLLOWER_CONAFFINITY = 2, 1
EXTERNAL_CONTYPE, EXTERNAL_CONAFFINITY = 1, 2
SELF_BIT = 4

_log = logging.getLogger("actnet.mujoco")


def _mujoco_warning(message: str) -> None:
    """MuJoCo's warnings go to Python logging, not to a MUJOCO_LOG.TXT in the working folder."""
    _log.warning("MuJoCo: %s", message)


mujoco.set_mju_user_warning(_mujoco_warning)

FOLLOWER_RGBA = "1.0 0.55 0.1 1"
GROUNDTRUTH_RGBA = "0.2 0.45 1.0 0.5"


@dataclass(frozen=True)
class SceneOptions:
    """Physics settings.

    Attributes:
        dt: control and physics step, seconds.
        gravity: ``(3,)`` m/s^2, world frame; off by default.
        linear_damping: N·s/m on each follower body's translational DOFs (0 = none).
        angular_damping: N·m·s/rad on each follower body's rotational DOFs (0 = none).
        servo_stiffness: how hard the follower resists what pushes it *during* a step, in
            multiples ``k`` of the deadbeat gain: each follower DOF gets the damping
            ``k·M_ii/dt`` (``M_ii``: the DOF's diagonal mass-matrix entry; body mass and
            inertia about the joint), which MuJoCo's Euler integrator treats implicitly.
            Actuation adds the matching force, so without contact the commanded velocity is
            still reached exactly; in contact the bone answers like one ``1 + k`` times as
            heavy (the velocity servo evaluated at the end of the step, as stable PD
            control does). 0 is the thesis's explicit forces. Applied only when the
            follower can touch something (bodies in ``extra_worldbody``, or self-collision):
            otherwise it changes nothing but would cost MuJoCo's implicit-damping solve.
        self_collision: follower segments collide with non-adjacent follower segments.
        floor: add a visual floor plane (never collides).
    """

    dt: float = 0.02
    gravity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    linear_damping: float = 0.0
    angular_damping: float = 0.0
    servo_stiffness: float = DEFAULT_SERVO_STIFFNESS
    self_collision: bool = False
    floor: bool = True
    extra_worldbody: str = field(default="", repr=False)

    def __post_init__(self) -> None:
        if not self.dt > 0:
            raise ValueError(f"dt must be positive, got {self.dt}")
        if self.linear_damping < 0 or self.angular_damping < 0:
            raise ValueError("damping must be non-negative")
        if not 0 <= self.servo_stiffness < float("inf"):
            raise ValueError(f"servo_stiffness must be a finite number >= 0, got {self.servo_stiffness}")


@dataclass
class Scene:
    """A compiled scene and the index maps into it.

    Attributes:
        model, data: MuJoCo model and data.
        rig: the body the avatars are built from.
        options: the physics settings.
        follower_body_ids: ``(16,)`` body ids of the follower, rig order.
        groundtruth_mocap_ids: ``(16,)`` rows of ``data.mocap_pos`` for the groundtruth.
    """

    model: mujoco.MjModel
    data: mujoco.MjData
    rig: Rig
    options: SceneOptions
    follower_body_ids: np.ndarray
    groundtruth_mocap_ids: np.ndarray

    @property
    def follower_qpos(self) -> np.ndarray:
        """``(16, 7)`` view of the follower's free-joint coordinates: position (m, world) and
        quaternion (w, x, y, z)."""
        return self.data.qpos[: 16 * 7].reshape(16, 7)

    @property
    def follower_qvel(self) -> np.ndarray:
        """``(16, 6)`` view: linear velocity of the joint (m/s, world) and angular velocity
        (rad/s, *body* frame — MuJoCo's free-joint convention)."""
        return self.data.qvel[: 16 * 6].reshape(16, 6)

    def bone_pose(self, bone: int) -> tuple[np.ndarray, np.ndarray]:
        """Bone ``bone``'s joint position ``(3,)`` m and rotation ``(4,)``, world frame."""
        q = self.follower_qpos[bone]
        return q[:3], q[3:]

    def bone_body_id(self, bone: int) -> int:
        """The MuJoCo body id of follower bone ``bone``."""
        return int(self.follower_body_ids[bone])

    def reset(self, positions: np.ndarray, rotations: np.ndarray) -> None:
        """Put the follower at rest at ``positions (16,3)``, ``rotations (16,4)`` and the
        groundtruth at the same pose."""
        mujoco.mj_resetData(self.model, self.data)
        self.follower_qpos[:, :3] = positions
        self.follower_qpos[:, 3:] = rotations
        self.set_groundtruth(positions, rotations)
        mujoco.mj_forward(self.model, self.data)

    def set_groundtruth(self, positions: np.ndarray, rotations: np.ndarray) -> None:
        self.data.mocap_pos[self.groundtruth_mocap_ids] = positions
        self.data.mocap_quat[self.groundtruth_mocap_ids] = rotations


def scene_xml(rig: Rig, options: SceneOptions = SceneOptions()) -> str:
    """MJCF text of the scene. Follower bodies come first, so their free joints occupy
    ``qpos[0:112]`` and ``qvel[0:96]`` in rig order."""
    g = _vec(options.gravity)
    follower_bits = (FOLLOWER_CONTYPE | SELF_BIT, FOLLOWER_CONAFFINITY | SELF_BIT) if options.self_collision else (FOLLOWER_CONTYPE, FOLLOWER_CONAFFINITY)
    bodies, ghosts = [], []
    for b, name in enumerate(BONES):
        end = _vec(rig.segment_ends[b])
        capsule = f'type="capsule" fromto="0 0 0 {end}" size="{rig.radii[b]:.9g}"'
        bodies.append(
            f'<body name="follower/{name}"><freejoint name="follower/{name}"/>'
            f'<geom name="follower/{name}" {capsule} mass="{rig.masses[b]:.9g}" '
            f'contype="{follower_bits[0]}" conaffinity="{follower_bits[1]}" rgba="{FOLLOWER_RGBA}"/></body>'
        )
        ghosts.append(
            f'<body name="groundtruth/{name}" mocap="true"><geom name="groundtruth/{name}" {capsule} '
            f'contype="0" conaffinity="0" group="1" mass="0" rgba="{GROUNDTRUTH_RGBA}"/></body>'
        )
    floor = '<geom name="floor" type="plane" size="5 5 0.1" contype="0" conaffinity="0" rgba="0.8 0.8 0.8 1"/>' if options.floor else ""
    excludes = "".join(f'<exclude body1="follower/{BONES[a]}" body2="follower/{BONES[b]}"/>' for a, b in adjacent_pairs())
    contact = f"<contact>{excludes}</contact>" if options.self_collision else ""
    return (
        '<mujoco model="actnet">'
        f'<option timestep="{options.dt:.9g}" gravity="{g}" integrator="Euler"/>'
        f'<default><joint damping="0"/></default>'
        f"<worldbody>{floor}{''.join(bodies)}{''.join(ghosts)}{options.extra_worldbody}</worldbody>"
        f"{contact}</mujoco>"
    )


def _vec(values) -> str:
    """Numbers for MJCF; ``+ 0.0`` turns -0.0 into 0.0 so a rig and its mirror image give the
    same text (and share one compiled model)."""
    return " ".join(f"{float(v) + 0.0:.9g}" for v in values)


def adjacent_pairs() -> list[tuple[int, int]]:
    """Bone pairs that touch in the rig: parent-child and siblings (children of one parent)."""
    pairs = {(min(b, p), max(b, p)) for b, p in enumerate(PARENTS) if p >= 0}
    for p in range(len(BONES)):
        kids = [b for b, q in enumerate(PARENTS) if q == p]
        pairs |= {(a, b) for i, a in enumerate(kids) for b in kids[i + 1 :]}
    return sorted(pairs)


@functools.lru_cache(maxsize=32)
def _compile(xml: str, linear_damping: float, angular_damping: float, servo_stiffness: float) -> mujoco.MjModel:
    model = mujoco.MjModel.from_xml_string(xml)
    # Damping per DOF: 3 translational then 3 rotational per follower free joint.
    damping = np.tile(np.r_[np.full(3, linear_damping), np.full(3, angular_damping)], 16)
    # dof_M0: the mass matrix's diagonal (constant for a free joint: body mass, inertia about
    # the joint in the body frame).
    model.dof_damping[: 16 * 6] = damping + servo_stiffness * model.dof_M0[: 16 * 6] / model.opt.timestep
    return model


def build_scene(rig: Rig, options: SceneOptions = SceneOptions()) -> Scene:
    """Compile the scene for ``rig`` (compiled models are cached; each scene gets its own
    copy of the model and fresh data)."""
    contact = bool(options.extra_worldbody) or options.self_collision
    stiffness = options.servo_stiffness if contact else 0.0  # see SceneOptions.servo_stiffness
    model = copy.copy(_compile(scene_xml(rig, options), options.linear_damping, options.angular_damping, stiffness))
    data = mujoco.MjData(model)
    follower = np.array([model.body(f"follower/{n}").id for n in BONES])
    mocap = np.array([model.body_mocapid[model.body(f"groundtruth/{n}").id] for n in BONES])
    if not np.array_equal(model.jnt_qposadr[:16], np.arange(16) * 7):
        raise RuntimeError("follower free joints are not the first 16 joints of the model")
    return Scene(model, data, rig, options, follower, mocap)
