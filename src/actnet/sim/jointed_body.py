"""The jointed body: the rig's 16 bones as one articulated MuJoCo tree on a floor, under gravity.

The Hips carry a free joint (the root); every other bone hangs from its parent at the rig's
offset with a ball joint, except the elbows (ForeArm) and knees (Leg), which are hinges. Body
frames are the rig's canonical bone frames (identity in the T-pose), so a ball joint's
``qpos`` is the bone's rotation relative to its parent, and ``qvel`` its angular velocity
relative to the parent, in the bone's own frame (MuJoCo's convention). Segments are the
rig's capsules; the feet are boxes with a flat sole so the body can stand. Masses are the
rig's (de Leva 1996). The floor is a plane at z = 0 with friction.

Joint limits (degrees, from the T-pose; :data:`JOINTS`). Ball joints limit the total rotation
angle away from the rest pose (MuJoCo's ball ``range``); hinges limit the flexion angle.
Elbow flexion 0-150 and knee flexion 0-150 follow the normal adult ranges of the AAOS
(Greene & Heckman, *The Clinical Measurement of Joint Motion*, 1994: elbow 0-150, knee
0-135; the knee gets 15 more so deep squats in mocap stay inside), with 5 degrees of
hyperextension. The ball cones are wide, because the T-pose is not the anatomical neutral
pose (an arm hanging down is already 90 degrees from it): shoulder 170 (arm down plus
flexion and twist), hip 130 (AAOS hip flexion 120 plus twist), spine and chest 60 and 45
(lumbar and thoracic flexion), neck 80, wrist 90, ankle 70 (AAOS plantar flexion 50 plus inversion).

Torque limits (N·m for a 75 kg body, scaled linearly with body mass; :data:`JOINTS`): rounded
to the peak isometric joint torques reported for adult men (hip and knee extension about
200-250, ankle plantar flexion about 150-200, shoulder about 80-100, elbow about 70, neck
about 40, wrist about 15; e.g. Anderson, Madigan and Nussbaum, J. Biomech. 40, 2007, and the
review by Kulig, Andrews and Hay, Exerc. Sport Sci. Rev. 12, 1984). A ball joint's three
components are limited each; actions are normalised: torque = action x limit.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from ..rig import BONES, PARENTS, Rig
from .servo import JointLimits, ServoGains, servo_xml
from .scene import EXTERNAL_CONAFFINITY, EXTERNAL_CONTYPE, FOLLOWER_CONAFFINITY, FOLLOWER_CONTYPE, FOLLOWER_RGBA, _vec

GRAVITY = 9.81  # m/s^2


@dataclass(frozen=True)
class JointSpec:
    """One joint of the jointed body: the joint that moves ``bone`` against its parent.

    Attributes:
        kind: ``"ball"`` or ``"hinge"``.
        range_deg: ball: largest rotation angle from the T-pose; hinge: ``(min, max)``
            flexion angle about ``axis``.
        torque_nm: torque limit per component for a 75 kg body, N·m.
        axis: hinge axis in the bone's frame (positive flexion), unit.
    """

    kind: str
    range_deg: tuple[float, float] | float
    torque_nm: float
    axis: tuple[float, float, float] | None = None


#: The 15 joints by bone (every bone but the Hips, whose root is free).
JOINTS: dict[str, JointSpec] = {
    "Spine": JointSpec("ball", 60.0, 250.0),
    "Chest": JointSpec("ball", 45.0, 200.0),
    "Head": JointSpec("ball", 80.0, 40.0),
    "LeftArm": JointSpec("ball", 170.0, 90.0),
    "LeftForeArm": JointSpec("hinge", (-5.0, 150.0), 70.0, (0.0, 0.0, -1.0)),
    "LeftHand": JointSpec("ball", 90.0, 15.0),
    "RightArm": JointSpec("ball", 170.0, 90.0),
    "RightForeArm": JointSpec("hinge", (-5.0, 150.0), 70.0, (0.0, 0.0, 1.0)),
    "RightHand": JointSpec("ball", 90.0, 15.0),
    "LeftUpLeg": JointSpec("ball", 130.0, 250.0),
    "LeftLeg": JointSpec("hinge", (-5.0, 150.0), 220.0, (0.0, 1.0, 0.0)),
    "LeftFoot": JointSpec("ball", 70.0, 170.0),
    "RightUpLeg": JointSpec("ball", 130.0, 250.0),
    "RightLeg": JointSpec("hinge", (-5.0, 150.0), 220.0, (0.0, 1.0, 0.0)),
    "RightFoot": JointSpec("ball", 70.0, 170.0),
}
REFERENCE_MASS_KG = 75.0

FOOT_BONES = ("LeftFoot", "RightFoot")


@dataclass(frozen=True)
class JointedOptions:
    """Physics of the jointed body.

    Attributes:
        physics_dt: physics step, s (a body on a floor needs small steps: 2-5 ms; MuJoCo's
            humanoids and dm_control's walkers use 5 ms, 4 per 50 Hz control step).
        control_dt: control step, s (a whole number of physics steps).
        armature: rotor inertia added to every joint DOF, kg·m^2 (numerical stiffness).
        damping: passive joint damping, N·m·s/rad.
        friction: floor (and foot) sliding friction coefficient.
    """

    physics_dt: float = 0.005
    control_dt: float = 0.02
    armature: float = 0.01
    damping: float = 0.5
    friction: float = 1.0

    def __post_init__(self) -> None:
        if not 0 < self.physics_dt <= 0.02:
            raise ValueError(f"physics_dt must be in (0, 0.02] s, got {self.physics_dt}")
        if self.armature < 0 or self.damping < 0 or self.friction <= 0:
            raise ValueError("armature and damping must be >= 0, friction > 0")


def foot_box(rig: Rig, bone: int) -> tuple[np.ndarray, np.ndarray]:
    """The foot's box in its bone frame: ``(centre (3,), half sizes (3,))`` metres. It runs
    from a heel behind the ankle to the toes, its sole at the rest pose's floor level."""
    toe = rig.segment_ends[bone]
    ankle_height = float(np.sum(rig.offsets[[0, bone - 2, bone - 1, bone], 2]))
    sole = -float(np.clip(ankle_height, 0.02 * rig.height, 0.07 * rig.height))
    heel, front = -0.25 * abs(toe[0]), abs(toe[0])
    half = np.array([(front - heel) / 2, 1.3 * rig.radii[bone], -sole / 2])
    return np.array([(front + heel) / 2, toe[1], sole / 2]), half


def torque_limits(rig: Rig) -> np.ndarray:
    """``(nv - 6,)`` N·m: each joint DOF's limit in tree order, scaled to the rig's mass."""
    scale = float(np.sum(rig.masses)) / REFERENCE_MASS_KG
    return np.concatenate([np.full(3 if JOINTS[b].kind == "ball" else 1, JOINTS[b].torque_nm * scale) for b in BONES[1:]])


def jointed_xml(rig: Rig, options: JointedOptions = JointedOptions(), extra_worldbody: str = "", servo: ServoGains | None = None, servo_ctrl_limited: bool = False) -> str:
    """MJCF text of the jointed body on its floor; motors (ctrl in [-1, 1], gear = the torque
    limit) on every joint DOF, in tree order, so the model also runs in MuJoCo's own viewer;
    with ``servo``, position servos instead (ctrl: target coordinates, :mod:`actnet.sim.servo`)
    and the ``implicitfast`` integrator their damping needs (``servo_ctrl_limited``: each
    target limited to its joint's range, for MuJoCo's viewer)."""
    children = {b: [c for c, p in enumerate(PARENTS) if p == b] for b in range(len(BONES))}

    def body(b: int) -> str:
        name = BONES[b]
        pos = _vec(rig.offsets[b]) if b else _vec(rig.offsets[0])
        joint = '<freejoint name="root"/>' if b == 0 else _joint_xml(name)
        return f'<body name="{name}" pos="{pos}">{joint}{_geom_xml(rig, b)}{"".join(body(c) for c in children[b])}</body>'

    floor = (
        f'<geom name="floor" type="plane" size="50 50 0.1" friction="{options.friction:.9g} 0.005 0.0001" '
        f'contype="{EXTERNAL_CONTYPE}" conaffinity="{EXTERNAL_CONAFFINITY}" rgba="0.8 0.8 0.8 1"/>'
    )
    motors = "".join(_motor_xml(rig, b, servo, servo_ctrl_limited) for b in range(1, len(BONES)))
    integrator = "Euler" if servo is None else "implicitfast"
    return (
        '<mujoco model="actnet jointed">'
        f'<option timestep="{options.physics_dt:.9g}" gravity="0 0 {-GRAVITY}" integrator="{integrator}"/>'
        f'<default><joint armature="{options.armature:.9g}" damping="{options.damping:.9g}"/>'
        f'<geom friction="{options.friction:.9g} 0.005 0.0001" contype="{FOLLOWER_CONTYPE}" conaffinity="{FOLLOWER_CONAFFINITY}"/></default>'
        '<visual><headlight ambient="0.4 0.4 0.4"/></visual>'
        f"<worldbody>{floor}{body(0)}{extra_worldbody}</worldbody>"
        f"<actuator>{motors}</actuator></mujoco>"
    )


def _joint_xml(name: str) -> str:
    spec = JOINTS[name]
    if spec.kind == "ball":
        return f'<joint name="{name}" type="ball" limited="true" range="0 {spec.range_deg:.9g}"/>'
    lo, hi = spec.range_deg
    return f'<joint name="{name}" type="hinge" axis="{_vec(spec.axis)}" limited="true" range="{lo:.9g} {hi:.9g}"/>'


def _geom_xml(rig: Rig, b: int) -> str:
    name = BONES[b]
    mass = f'mass="{rig.masses[b]:.9g}" rgba="{FOLLOWER_RGBA}"'
    if name in FOOT_BONES:
        centre, half = foot_box(rig, b)
        return f'<geom name="{name}" type="box" pos="{_vec(centre)}" size="{_vec(half)}" {mass}/>'
    return f'<geom name="{name}" type="capsule" fromto="0 0 0 {_vec(rig.segment_ends[b])}" size="{rig.radii[b]:.9g}" {mass}/>'


def _motor_xml(rig: Rig, b: int, servo: ServoGains | None = None, ctrl_limited: bool = False) -> str:
    name, spec = BONES[b], JOINTS[BONES[b]]
    limit = spec.torque_nm * float(np.sum(rig.masses)) / REFERENCE_MASS_KG
    axes = ("x", "y", "z") if spec.kind == "ball" else ("",)
    if servo is not None:
        span = np.radians((-spec.range_deg, spec.range_deg) if spec.kind == "ball" else spec.range_deg)
        ctrl_range = tuple(span) if ctrl_limited else None
        return "".join(servo_xml(f"{name}{'/' + axis if axis else ''}", name, i if axis else None, limit, servo, ctrl_range) for i, axis in enumerate(axes))
    out = []
    for i, axis in enumerate(axes):
        gear = np.zeros(3)
        gear[i] = limit
        gear_text = f"{_vec(gear)} 0 0 0" if spec.kind == "ball" else f"{limit:.9g}"
        out.append(f'<motor name="{name}{"/" + axis if axis else ""}" joint="{name}" gear="{gear_text}" ctrlrange="-1 1" ctrllimited="true"/>')
    return "".join(out)


@dataclass
class JointedBody:
    """A compiled jointed body and its index maps (rig order).

    Attributes:
        model, data: MuJoCo model and data (``data.ctrl``: normalised joint torques, or the
            servos' targets with ``servo``). The body
            comes first in the model: ``qpos[:nq]``, ``qvel[:nv]``.
        rig: the body's geometry and masses.
        options: its physics settings.
        body_ids: ``(16,)`` MuJoCo body ids of the bones.
        foot_geoms: ``(2,)`` geom ids of the left and right foot boxes.
        floor_geom: the floor's geom id.
        torque_limit: ``(nv - 6,)`` N·m per joint DOF (tree order, as ``qvel[6:]``).
        weight_n: body weight, N.
        servo: the servos' gains when the joints carry position servos (``ctrl``: targets,
            :mod:`actnet.sim.servo`), None for motors.
        actuator_dofs: ``(nu,)`` the DOF each actuator drives (``qvel`` index).
        servo_scratch: data for computing servo targets (None for motors).
        servo_limits: the joints' limits, for bringing servo targets inside them (None for
            motors).
    """

    model: mujoco.MjModel
    data: mujoco.MjData
    rig: Rig
    options: JointedOptions
    body_ids: np.ndarray
    foot_geoms: np.ndarray
    floor_geom: int
    torque_limit: np.ndarray
    weight_n: float
    servo: ServoGains | None = None
    actuator_dofs: np.ndarray | None = None
    servo_scratch: mujoco.MjData | None = None
    servo_limits: JointLimits | None = None

    @property
    def control_dt(self) -> float:
        """The control step, s."""
        return self.options.control_dt

    @property
    def nq(self) -> int:
        """The body's own position coordinates: ``qpos[:nq]`` (anything else in the model,
        such as a thrown box, comes after)."""
        last = self.model.joint(BONES[-1]).id
        return int(self.model.jnt_qposadr[last]) + (4 if JOINTS[BONES[-1]].kind == "ball" else 1)

    @property
    def nv(self) -> int:
        """The body's own degrees of freedom: ``qvel[:nv]`` (6 root, then the joints)."""
        last = self.model.joint(BONES[-1]).id
        return int(self.model.jnt_dofadr[last]) + (3 if JOINTS[BONES[-1]].kind == "ball" else 1)

    def full_qpos(self, body_qpos: np.ndarray) -> np.ndarray:
        """``(model.nq,)``: ``body_qpos (nq,)`` with anything else at its model default."""
        q = self.model.qpos0.copy()
        q[: self.nq] = body_qpos
        return q

    def bone_pose(self, bone: int) -> tuple[np.ndarray, np.ndarray]:
        """Bone ``bone``'s joint position ``(3,)`` m and rotation ``(4,)``, world frame, from
        the last kinematics (one physics step old between steps)."""
        i = self.body_ids[bone]
        return self.data.xpos[i], self.data.xquat[i]

    def bone_body_id(self, bone: int) -> int:
        """The MuJoCo body id of bone ``bone``."""
        return int(self.body_ids[bone])


def build_jointed(rig: Rig, options: JointedOptions = JointedOptions(), extra_worldbody: str = "", servo: ServoGains | None = None) -> JointedBody:
    """Compile the jointed body for ``rig`` on its floor (with ``servo``: position servos on
    its joints instead of motors)."""
    model = mujoco.MjModel.from_xml_string(jointed_xml(rig, options, extra_worldbody, servo))
    model.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_INVDISCRETE  # mj_inverse matches mj_step exactly
    data = mujoco.MjData(model)
    ids = np.array([model.body(n).id for n in BONES])
    feet = np.array([model.geom(n).id for n in FOOT_BONES])
    weight = float(np.sum(rig.masses)) * GRAVITY
    axis = np.abs(model.actuator_gear[:, :3]).argmax(axis=1) * (model.jnt_type[model.actuator_trnid[:, 0]] == mujoco.mjtJoint.mjJNT_BALL)
    dofs = model.jnt_dofadr[model.actuator_trnid[:, 0]] + axis
    scratch = limits = None
    if servo is not None:
        scratch, limits = mujoco.MjData(model), JointLimits.of(model, np.array([model.joint(n).id for n in BONES[1:]]))
    return JointedBody(model, data, rig, options, ids, feet, model.geom("floor").id, torque_limits(rig), weight, servo, dofs, scratch, limits)
