"""Observations and labels of the jointed body: proprioception and the next target.

One definition serves the recorder (``actnet record --body jointed``), the Gymnasium task
``actnet/JointedTrack-v0`` and, later, policies. A row describes control step ``t``: the
body's state ``s_t`` and the reference's state one control step later, both in the heading
frame (the world turned about z by the yaw of the Hips: facing direction does not matter),
in this order (``J`` = 15 joints: 11 ball, 4 hinge; 48 joint coordinates, 37 DOFs):

- ``q.<bone>.w/x/y/z`` (ball: the joint's quaternion against its parent; every quaternion
  here is on its ``w >= 0`` half) and
  ``q.<bone>.angle`` (hinge, rad): the body's ``qpos[7:]``;
- ``qd.<bone>.x/y/z`` (ball, rad/s, in the bone's frame) and ``qd.<bone>.angle`` (hinge,
  rad/s): ``qvel[6:]``;
- ``root.height`` (m), ``root.tilt.w/x/y/z`` (the Hips' rotation with the yaw removed),
  ``root.vel.x/y/z`` (m/s) and ``root.angvel.x/y/z`` (rad/s), heading frame;
- ``target.q.*``: the reference's joint coordinates; ``target.root.pos.x/y/z`` (m, the
  reference's Hips relative to the body's, heading frame); ``target.root.rot.w/x/y/z``
  (the reference's Hips rotation in the body's Hips frame).

With ``lookahead`` (control steps ``a >= 2``, e.g. ``(3, 10)``), the motion coming is
observed too, after the target: per ``a``, the reference ``a`` control steps after ``s_t``
against the target (the reference one step after), so that these columns follow from the
clip alone: ``ahead<a>.q.*`` (its joint coordinates), ``ahead<a>.root.pos.x/y/z`` (m, its
Hips relative to the target's, in the target's heading frame) and
``ahead<a>.root.rot.w/x/y/z`` (its Hips rotation in the target's Hips frame). A clip's last
frame stands in for the frames after it.

With ``previous_action`` the observation ends with ``prev.offset.<bone>.x/y/z`` /
``prev.offset.<bone>.angle``: the servo-offset action decided at the last control step (zero at
an episode's first), so that a policy can continue what it did, as the expert it learns from
does (:attr:`actnet.control.mpc.MPCConfig.nominal` ``"anchored"`` or ``"hold"``).

Labels (a reference controller's command over the step, the mean of its physics steps):
``tau.<bone>.x/y/z`` / ``tau.<bone>.angle`` (N·m, joint torques) and the root assist
``assist.force.x/y/z`` (N, heading frame) and ``assist.torque.x/y/z`` (N·m, Hips frame).
With ``labels="servo_action"`` instead: ``offset.<bone>.x/y/z`` / ``offset.<bone>.angle``,
the expert's action at the step (see :data:`LABEL_SETS`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from .. import transforms as tf
from ..rig import BONES
from .features import heading_quat

NAME = "proprio"
VERSION = 1
#: The label sets: ``"torque"`` (a reference controller's joint torques and root wrench) and
#: ``"servo_action"`` (``offset.<bone>.*``: an expert's servo-offset actions,
#: :func:`actnet.sim.servo.offset_targets`; the datasets of ``actnet distill-jointed``).
LABEL_SETS = ("torque", "servo_action")
#: What the previous action's columns are named: this before each action column.
PREVIOUS_ACTION_PREFIX = "prev."


def previous_action_columns(action_columns: list[str]) -> list[str]:
    """The observation's columns of the previous action, for ``action_columns`` (a bundle's)."""
    return [PREVIOUS_ACTION_PREFIX + c for c in action_columns]


def _joint_names(prefix: str, quaternion: bool) -> list[str]:
    from ..sim.jointed_body import JOINTS

    out = []
    for bone in BONES[1:]:
        if JOINTS[bone].kind == "hinge":
            out.append(f"{prefix}{bone}.angle")
        else:
            out += [f"{prefix}{bone}.{a}" for a in ("wxyz" if quaternion else "xyz")]
    return out


@dataclass(frozen=True)
class JointedFeatureSpec:
    """The jointed body's observation and labels (see the module docstring): ``labels`` one
    of :data:`LABEL_SETS`; ``lookahead``: the control steps ahead (each at least 2,
    increasing) whose reference frames are observed after the target; ``previous_action``:
    the observation ends with the servo-offset action decided at the last control step."""

    name: str = NAME
    labels: str = "torque"
    previous_action: bool = False
    lookahead: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.name != NAME:
            raise ValueError(f"unknown jointed feature set {self.name!r}; this actnet has {NAME!r}")
        if self.labels not in LABEL_SETS:
            raise ValueError(f"unknown jointed label set {self.labels!r}; this actnet has {', '.join(LABEL_SETS)}")
        object.__setattr__(self, "lookahead", check_lookahead(self.lookahead))

    body = "jointed"
    version = VERSION
    bones = BONES
    inflight_steps = 0

    def feature_columns(self) -> list[str]:
        q, qd = _joint_names("q.", True), _joint_names("qd.", False)
        root = ["root.height", *(f"root.tilt.{a}" for a in "wxyz"), *(f"root.vel.{a}" for a in "xyz"), *(f"root.angvel.{a}" for a in "xyz")]
        frame = q + [f"root.pos.{a}" for a in "xyz"] + [f"root.rot.{a}" for a in "wxyz"]
        ahead = [f"ahead{a}.{c}" for a in self.lookahead for c in frame]
        return q + qd + root + ["target." + c for c in frame] + ahead + (previous_action_columns(_joint_names("offset.", False)) if self.previous_action else [])

    def label_columns(self) -> list[str]:
        if self.labels == "servo_action":
            return _joint_names("offset.", False)
        return _joint_names("tau.", False) + [f"assist.force.{a}" for a in "xyz"] + [f"assist.torque.{a}" for a in "xyz"]

    @property
    def num_features(self) -> int:
        return _column_count(self, "feature_columns")

    @property
    def num_labels(self) -> int:
        return _column_count(self, "label_columns")

    def units(self) -> dict[str, str]:
        return {
            "q": "quaternion (ball) or rad (hinge)", "qd": "rad/s", "root.height": "m", "root.tilt": "quaternion",
            "root.vel": "m/s, heading frame", "root.angvel": "rad/s, heading frame", "target.root.pos": "m, heading frame",
            "target.root.rot": "quaternion, Hips frame", "root.pos": "m, the target's heading frame", "root.rot": "quaternion, the target's Hips frame", "tau": "N·m", "assist.force": "N, heading frame", "assist.torque": "N·m, Hips frame",
            "offset": "servo-offset action, in units of the dataset's scale_rad (rad), on the servos' targets one control step ahead",
            "prev.offset": "the servo-offset action decided at the last control step, in units of scale_rad (rad)",
        }  # fmt: skip

    def unit(self, column: str) -> str:
        """The unit of one of :meth:`feature_columns` or :meth:`label_columns`."""
        units = self.units()
        for key in sorted(units, key=len, reverse=True):
            if column == key or column.startswith(key + "."):
                return units[key]
        if column.startswith("target."):
            return self.unit(column[len("target.") :])
        return self.unit(column.partition(".")[2]) if column.startswith("ahead") else ""

    def to_dict(self) -> dict:
        d = {"name": self.name, "body": self.body, "version": self.version} | ({"labels": self.labels} if self.labels != "torque" else {})
        return d | ({"previous_action": True} if self.previous_action else {}) | ({"lookahead": list(self.lookahead)} if self.lookahead else {})

    @classmethod
    def from_dict(cls, d: dict) -> "JointedFeatureSpec":
        previous = d.get("previous_action", False)
        if not isinstance(previous, bool):
            raise ValueError(f"jointed feature set: previous_action must be true or false, got {previous!r}")
        spec = cls(name=d["name"], labels=d.get("labels", "torque"), previous_action=previous, lookahead=d.get("lookahead", ()))
        if int(d.get("version", VERSION)) != VERSION:
            raise ValueError(f"jointed feature set {spec.name!r} version {d['version']} is not supported (this actnet has {VERSION})")
        return spec


def check_lookahead(steps) -> tuple[int, ...]:
    """``steps`` as the tuple of control steps a :class:`JointedFeatureSpec` looks ahead;
    raises ValueError unless they are whole numbers of at least 2 (the target is 1), increasing."""
    if isinstance(steps, (str, bytes)) or not hasattr(steps, "__iter__"):
        raise ValueError(f"lookahead must be a list of control steps, got {steps!r}")
    steps = tuple(steps)
    if not all(isinstance(a, (int, np.integer)) and not isinstance(a, bool) and a >= 2 for a in steps):
        raise ValueError(f"lookahead: each entry is a whole number of control steps of at least 2 (1 is the target), got {list(steps)}")
    if any(b <= a for a, b in zip(steps, steps[1:])):
        raise ValueError(f"lookahead: the steps must increase, got {list(steps)}")
    return tuple(int(a) for a in steps)


@functools.cache
def _column_count(spec: JointedFeatureSpec, which: str) -> int:
    return len(getattr(spec, which)())


def observe(qpos: np.ndarray, qvel: np.ndarray, target_qpos: np.ndarray, previous_action: np.ndarray | None = None, ahead_qpos: np.ndarray | None = None) -> np.ndarray:
    """Observations ``(T, F)`` float64 of body states ``qpos (T, nq)``, ``qvel (T, nv)``
    (MuJoCo's: root position m, quaternion, joints; root linear velocity world, angular
    body frame) against the reference's ``target_qpos (T, nq)`` one control step later; with
    ``ahead_qpos (T, A, nq)``, the reference at a spec's ``lookahead`` steps, in its order
    (:func:`ahead_features`); with ``previous_action (T, nv - 6)`` (servo-offset actions,
    units of scale_rad) it ends the observation (a spec with ``previous_action``)."""
    qpos, qvel, target = np.atleast_2d(qpos), np.atleast_2d(qvel), np.atleast_2d(target_qpos)
    extra = [] if ahead_qpos is None else [ahead_features(target, ahead_qpos)]
    extra += [] if previous_action is None else [np.atleast_2d(previous_action)]
    root_quat = qpos[:, 3:7]
    inv = tf.quat_conj(heading_quat(root_quat))
    omega_world = tf.quat_rotate(root_quat, qvel[:, 3:6])
    return np.concatenate([
        _joints_positive(qpos[:, 7:]), qvel[:, 6:], qpos[:, 2:3], tf.quat_positive(tf.quat_mul(inv, root_quat)),
        tf.quat_rotate(inv, qvel[:, :3]), tf.quat_rotate(inv, omega_world),
        _joints_positive(target[:, 7:]), tf.quat_rotate(inv, target[:, :3] - qpos[:, :3]),
        tf.quat_positive(tf.quat_mul(tf.quat_conj(root_quat), target[:, 3:7])), *extra,
    ], axis=1)  # fmt: skip


def ahead_features(target_qpos: np.ndarray, ahead_qpos: np.ndarray) -> np.ndarray:
    """``(T, 55 A)``: the ``ahead<a>.*`` columns of reference frames ``ahead_qpos (T, A, nq)``
    against the targets ``target_qpos (T, nq)`` (see the module docstring)."""
    target, ahead = np.atleast_2d(target_qpos), np.asarray(ahead_qpos, dtype=np.float64)
    count = ahead.shape[1]
    root_quat = np.repeat(target[:, None, 3:7], count, axis=1)
    inv = tf.quat_conj(heading_quat(root_quat))
    parts = [
        _joints_positive(ahead[..., 7:].reshape(-1, ahead.shape[-1] - 7)).reshape(len(target), count, -1),
        tf.quat_rotate(inv, ahead[..., :3] - target[:, None, :3]),
        tf.quat_positive(tf.quat_mul(tf.quat_conj(root_quat), ahead[..., 3:7])),
    ]
    return np.concatenate(parts, axis=-1).reshape(len(target), -1)


def _joints_positive(joints: np.ndarray) -> np.ndarray:
    """``joints (T, 48)`` (``qpos[7:]``) with every ball joint's quaternion on the ``w >= 0``
    half (``q`` and ``-q`` are one rotation: the features see one of them), as
    :func:`~actnet.transforms.quat_positive` does for each, in one gather."""
    w, blocks = _ball_columns()
    out = np.array(joints, dtype=np.float64)
    flip = np.repeat(out[:, w] < 0.0, 4, axis=1)  # (T, 4 per ball joint)
    out[:, blocks] = np.where(flip, -out[:, blocks], out[:, blocks])
    return out


@functools.cache
def _ball_columns() -> tuple[np.ndarray, np.ndarray]:
    """Columns of ``qpos[7:]``: each ball joint's ``w``, and its four quaternion columns."""
    starts = np.array(_ball_starts())
    return starts, (starts[:, None] + np.arange(4)).ravel()


@functools.cache
def _ball_starts() -> tuple[int, ...]:
    """Where each ball joint's quaternion starts in ``qpos[7:]`` (the joint table's, once)."""
    from ..sim.jointed_body import JOINTS

    starts, at = [], 0
    for bone in BONES[1:]:
        if JOINTS[bone].kind == "ball":
            starts.append(at)
        at += 4 if JOINTS[bone].kind == "ball" else 1
    return tuple(starts)


def labels(qpos: np.ndarray, torque: np.ndarray, assist_wrench: np.ndarray) -> np.ndarray:
    """Labels ``(T, L)``: joint torques ``(T, nv - 6)`` N·m and the root wrench ``(T, 6)``
    (force N world, torque N·m Hips frame) with the force turned into the heading frame of
    the states ``qpos (T, nq)``."""
    inv = tf.quat_conj(heading_quat(qpos[:, 3:7]))
    return np.concatenate([torque, tf.quat_rotate(inv, assist_wrench[:, :3]), assist_wrench[:, 3:]], axis=1)
