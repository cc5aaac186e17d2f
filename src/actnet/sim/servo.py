"""Position servos on the jointed body's joints: the actuation a PD-target policy drives.

A torque policy must hold the body up through every 20 ms control step with a torque fixed
for the whole step; a PD target lets each physics step's feedback do that. With servos, each
joint DOF carries one of MuJoCo's affine position actuators instead of a motor:

``force = Kp (ctrl - length) - Kv velocity``, clipped to the DOF's torque limit,

where ``length`` is the DOF's coordinate (a hinge's angle; for a ball joint, one component
of its rotation vector from the T-pose, MuJoCo's ball-joint transmission), ``velocity`` its
``qvel``. The model's integrator is ``implicitfast``, which integrates ``Kv`` implicitly
(with the floor's contacts in the same step), so a damping stiff enough to hold a stance leg
does not ring on a light foot. The force MuJoCo computes is clipped to the limit, and a
servo at its limit gets no implicit damping (MuJoCo leaves clamped actuators out of the
velocity derivative); one just below its limit can pass it within a step by the implicit
damping's share (its linearisation).

``ctrl`` is set by :func:`servo_targets`: the target pose's coordinates (the pose first
brought inside the joint limits) plus ``Kv / Kp`` times the target velocity, so the force is
``Kp (c* - c) + Kv (v* - v)`` in those coordinates ``c``. For a hinge that is PD on its angle.
For a ball joint it is PD on the rotation vector's components, which equals PD on the
rotation error near the T-pose; far from it (an arm hanging down is 90 degrees away) the
same rotation error moves the components by less and not along one axis, so the servo is
softer there and its pull not exactly along the error. The limits keep every target inside
its cone (at most 170 degrees), below the 180 at which a rotation vector turns over.

Gains from the torque limits (a stance ankle carries the whole body while its foot weighs
little, so gains from the joint's own inertia leave it limp): ``Kp = limit / stiffness_rad``
(a joint reaches its limit at ``stiffness_rad`` of error) and ``Kv = damping_s Kp``
(DeepMimic's ``kd = kp / 10``, Peng et al. 2018). ``Kp`` is integrated explicitly; gains
stiffer than the default (``stiffness_rad`` below 0.1) were not measured.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import mujoco
import numpy as np

if TYPE_CHECKING:
    from .jointed_body import JointedBody


@dataclass(frozen=True)
class ServoGains:
    """The servos' gains.

    Attributes:
        stiffness_rad: error at which a joint reaches its torque limit, rad (``Kp = limit /
            stiffness_rad``).
        damping_s: ``Kv / Kp``, s.
    """

    stiffness_rad: float = 0.1
    damping_s: float = 0.1

    def __post_init__(self) -> None:
        if not (math.isfinite(self.stiffness_rad) and self.stiffness_rad > 0 and math.isfinite(self.damping_s) and self.damping_s > 0):
            raise ValueError(f"servo gains need stiffness_rad > 0 and damping_s > 0, got {self.stiffness_rad}, {self.damping_s}")


def servo_xml(name: str, joint: str, axis: int | None, limit: float, gains: ServoGains, ctrl_range: tuple[float, float] | None = None) -> str:
    """One servo's MJCF: on hinge ``joint``, or on component ``axis`` (0-2) of ball ``joint``;
    ``limit`` its torque limit, N·m; ``ctrl_range`` (rad) limits its target (for MuJoCo's
    viewer, whose sliders span a limited ctrl's range; unlimited, a target's velocity term
    may take it past the joint's range)."""
    kp = limit / gains.stiffness_rad
    gear = "1" if axis is None else " ".join("1" if i == axis else "0" for i in range(3)) + " 0 0 0"
    ctrl = f' ctrllimited="true" ctrlrange="{ctrl_range[0]:.9g} {ctrl_range[1]:.9g}"' if ctrl_range else ""
    return (
        f'<general name="{name}" joint="{joint}" gear="{gear}" gainprm="{kp:.9g}" biastype="affine" '
        f'biasprm="0 {-kp:.9g} {-gains.damping_s * kp:.9g}" forcelimited="true" forcerange="{-limit:.9g} {limit:.9g}"{ctrl}/>'
    )


def servo_targets(body: "JointedBody", qpos: np.ndarray, qvel: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Write into ``out (nu,)`` the servos' ``ctrl`` for the target pose ``qpos (nq,)`` and
    velocity ``qvel (nv,)`` (the body's coordinates; the root's are not used): each servo's
    length at that pose (MuJoCo's own transmission, so the two agree exactly) plus
    ``damping_s`` times its target velocity."""
    if body.servo is None:
        raise ValueError("the body has motors, not servos: build it with build_jointed(..., servo=ServoGains())")
    m, d = body.model, body.servo_scratch
    d.qpos[: body.nq] = qpos
    body.servo_limits.apply(d.qpos)
    mujoco.mj_transmission(m, d)  # a joint's transmission reads qpos alone
    out[:] = d.actuator_length + body.servo.damping_s * qvel[body.actuator_dofs]
    return out


#: A residual PD action of 1 turns a joint DOF's target this far from the reference, rad
#: (``actnet/JointedTrack-v0``'s ``action="pd"`` and the policies trained on it).
PD_ACTION_RAD = 0.5


def residual_targets(body: "JointedBody", qpos: np.ndarray, qvel: np.ndarray, offsets: np.ndarray, scale_rad: float, out: np.ndarray) -> np.ndarray:
    """Write into ``out (nu,)`` the servos' ``ctrl`` for a residual PD action: the reference
    pose ``qpos (nq,)`` turned by ``offsets (nv - 6,)`` times ``scale_rad`` per joint DOF (a
    hinge's angle moves; a ball joint's rotation turns by that rotation vector, in the bone's
    frame: MuJoCo's ``mj_integratePos``), tracked with the reference velocity ``qvel (nv,)``
    (see :func:`servo_targets`)."""
    target = body.full_qpos(qpos)
    turn = np.zeros(body.model.nv)
    turn[6 : body.nv] = offsets * scale_rad
    mujoco.mj_integratePos(body.model, target, turn, 1.0)
    return servo_targets(body, target[: body.nq], qvel, out)


def offset_targets(body: "JointedBody", qpos: np.ndarray, qvel: np.ndarray, offsets: np.ndarray, scale_rad: float, out: np.ndarray) -> np.ndarray:
    """Write into ``out (nu,)`` the servos' ``ctrl`` for a servo-offset action: the servos on
    the reference (:func:`servo_targets` of ``qpos (nq,)``, ``qvel (nv,)``) plus ``offsets
    (nu,)`` times ``scale_rad``, rad per servo (the action the expert, ``--controller mpc``,
    plans in)."""
    servo_targets(body, qpos, qvel, out)
    out += offsets * scale_rad
    return out


#: A policy's action kinds: ``"pd"`` (:func:`residual_targets`) and ``"servo"``
#: (:func:`offset_targets`); both are ``(nu,)`` in units of a scale in rad, zero on the reference.
ACTION_TARGETS = {"pd": residual_targets, "servo": offset_targets}


@dataclass(frozen=True)
class JointLimits:
    """The limits of a set of joints, indexed once for :meth:`apply` (which runs every
    control step).

    Attributes:
        hinge_adr: ``(h,)`` the hinges' ``qpos`` addresses; hinge_low, hinge_high ``(h,)`` rad.
        ball_rows: ``(b, 4)`` the ball joints' quaternion addresses; ball_high ``(b,)`` their
            cones, rad.
    """

    hinge_adr: np.ndarray
    hinge_low: np.ndarray
    hinge_high: np.ndarray
    ball_rows: np.ndarray
    ball_high: np.ndarray

    @classmethod
    def of(cls, model: mujoco.MjModel, joints: np.ndarray) -> "JointLimits":
        """The limits of ``joints`` (ids) in ``model``."""
        kind = model.jnt_type[joints]
        hinge, ball = joints[kind == mujoco.mjtJoint.mjJNT_HINGE], joints[kind == mujoco.mjtJoint.mjJNT_BALL]
        rows = model.jnt_qposadr[ball][:, None] + np.arange(4)
        return cls(model.jnt_qposadr[hinge], model.jnt_range[hinge, 0].copy(), model.jnt_range[hinge, 1].copy(), rows, model.jnt_range[ball, 1].copy())

    def apply(self, qpos: np.ndarray) -> np.ndarray:
        """Bring ``qpos (model.nq,)`` inside the limits, in place: a ball joint's rotation
        shortened to its cone, a hinge's angle clipped."""
        qpos[self.hinge_adr] = np.clip(qpos[self.hinge_adr], self.hinge_low, self.hinge_high)
        q = qpos[self.ball_rows]  # (b, 4)
        q *= np.where(q[:, :1] < 0, -1.0, 1.0)  # the same rotations, the short way
        sine = np.linalg.norm(q[:, 1:], axis=1)
        over = 2.0 * np.arctan2(sine, q[:, 0]) > self.ball_high
        if over.any():
            high = self.ball_high[over]
            q[over, 0] = np.cos(high / 2)
            q[over, 1:] *= (np.sin(high / 2) / sine[over])[:, None]
        qpos[self.ball_rows] = q
        return qpos
