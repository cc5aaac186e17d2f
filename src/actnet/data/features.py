"""Features X and labels y of a control step, computed in bulk from recorded states.

A row describes control step ``t``: the follower state ``s_t`` and the groundtruth pose
``g_t`` it is commanded toward. Per bone, contiguous, in rig order (a subset of bones keeps
that order):

Feature sets (name, version):

- ``thesis`` v1 — what the thesis's Unity recorder wrote: ``[e_p xyz (m), e_r xyz (deg)]``
  with ``e_p = p_target - p`` (actnet world frame, or heading frame) and ``e_r`` the per-axis
  smallest signed difference (``Mathf.DeltaAngle``) of the follower's and the target's Unity
  Euler angles (Unity's left-handed y-up frame, its Z-X-Y order), ordered Unity (x, y, z).
  Per-axis Euler differences do not determine the rotation the controller must make.
- ``rotvec`` v1 — ``[e_p xyz (m), r xyz (rad)]`` with ``r = rotvec(q_target · q⁻¹)``, the
  shortest-arc rotation vector in the world (or heading) frame: exactly what the analytic
  controller turns into ``ω = r / dt``.

Options: ``heading_frame`` expresses every vector (errors, velocities and labels) in the
follower's heading frame — the world frame turned about z by the yaw of the follower's Hips —
so facing direction does not matter; for ``thesis`` both rotations are turned by the same
yaw before taking Euler angles. ``velocities`` appends the follower's current linear (m/s)
and angular (rad/s) velocity per bone (the thesis's "62MV" dataset). ``inflight_steps = N``
appends the follower's last ``N`` commands per bone, oldest first, ``[v xyz (m/s), ω xyz
(rad/s)]`` each, in the same frame: under ``N`` steps of observation latency these are the
commands still in flight, which a network needs to learn to compensate the delay
(datasets cannot record them; ``actnet unroll --latency-steps N`` trains on them).

Labels ``y``: per bone ``[v xyz (m/s), ω xyz (rad/s)]``, the analytic controller's command
for the visited state (gain 1), world or heading frame.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from .. import transforms as tf
from .. import unity
from ..rig import BONES, MIRROR_AXIAL, MIRROR_POLAR, bone_indices

FEATURE_SETS: dict[str, int] = {"thesis": 1, "rotvec": 1}
#: The most commands in flight a feature row may carry (``FeatureSpec.inflight_steps``).
MAX_INFLIGHT_STEPS = 32


@dataclass(frozen=True)
class FeatureSpec:
    """Which features a dataset or model uses.

    Attributes:
        name: ``"thesis"`` or ``"rotvec"``.
        heading_frame: vectors in the follower's heading frame instead of the world frame.
        velocities: append current linear and angular velocity per bone.
        bones: the bones recorded (rig order), default all 16.
        inflight_steps: append the last this many commands per bone (see the module docstring).
    """

    name: str = "rotvec"
    heading_frame: bool = False
    velocities: bool = False
    bones: tuple[str, ...] = field(default=BONES)
    inflight_steps: int = 0

    def __post_init__(self) -> None:
        if self.name not in FEATURE_SETS:
            raise ValueError(f"unknown feature set {self.name!r}; choose one of {sorted(FEATURE_SETS)}")
        bones = tuple(self.bones)
        idx = bone_indices(list(bones))
        if idx != sorted(set(idx)):
            raise ValueError(f"bones must be distinct and in rig order {list(BONES)}, got {list(bones)}")
        object.__setattr__(self, "bones", bones)
        n = self.inflight_steps
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 0 <= n <= MAX_INFLIGHT_STEPS:
            raise ValueError(f"inflight_steps must be an integer in 0..{MAX_INFLIGHT_STEPS}, got {n!r}")
        object.__setattr__(self, "inflight_steps", int(n))

    #: The body the features describe (the jointed body's are in :mod:`actnet.data.proprio`).
    body = "free"

    @property
    def version(self) -> int:
        return FEATURE_SETS[self.name]

    @property
    def bone_indices(self) -> list[int]:
        return bone_indices(list(self.bones))

    @property
    def per_bone(self) -> int:
        """Feature values per bone (6, +6 with velocities, +6 per in-flight command)."""
        return 6 * (1 + int(self.velocities) + self.inflight_steps)

    @property
    def num_features(self) -> int:
        return self.per_bone * len(self.bones)

    @property
    def num_labels(self) -> int:
        return 6 * len(self.bones)

    def vectors(self) -> list[tuple[str, str]]:
        """The 3-vectors of each bone's features, in order: ``(name, kind)`` with kind
        ``"polar"`` (positions, linear velocities), ``"axial"`` (rotation vectors, angular
        velocities) or ``"euler"`` (the thesis's Unity Euler deltas). Column names, mirroring
        and frame conversion all follow from it."""
        out = [("err_pos", "polar"), ("err_rot", "euler" if self.name == "thesis" else "axial")]
        if self.velocities:
            out += [("cur_vel", "polar"), ("cur_angvel", "axial")]
        return out + [(f"inflight{i}_{k}", kind) for i in range(self.inflight_steps) for k, kind in (("vel", "polar"), ("angvel", "axial"))]

    def feature_columns(self) -> list[str]:
        return [f"{b}.{name}.{a}" for b in self.bones for name, _ in self.vectors() for a in "xyz"]

    def label_columns(self) -> list[str]:
        return [f"{b}.{k}.{a}" for b in self.bones for k in ("vel", "angvel") for a in "xyz"]

    def units(self) -> dict[str, str]:
        rot = "deg (Unity Euler delta)" if self.name == "thesis" else "rad (rotation vector)"
        units = {"err_pos": "m", "err_rot": rot, "cur_vel": "m/s", "cur_angvel": "rad/s", "vel": "m/s", "angvel": "rad/s"}
        return units | {f"inflight{i}_{k}": units[k] for i in range(self.inflight_steps) for k in ("vel", "angvel")}

    def to_dict(self) -> dict:
        d = asdict(self)
        d["bones"] = list(self.bones)
        d["version"] = self.version
        if not self.inflight_steps:  # written only when used: older specs read and hash the same
            del d["inflight_steps"]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "FeatureSpec":
        spec = cls(name=d["name"], heading_frame=bool(d["heading_frame"]), velocities=bool(d["velocities"]), bones=tuple(d["bones"]), inflight_steps=d.get("inflight_steps", 0))
        if int(d.get("version", spec.version)) != spec.version:
            raise ValueError(f"feature set {spec.name!r} version {d['version']} is not supported (this actnet has {spec.version})")
        return spec


def heading_quat(hips_quat: np.ndarray) -> np.ndarray:
    """Yaw-only rotations ``(..., 4)`` about z that turn +x onto the horizontal forward
    direction of Hips orientations ``(..., 4)``."""
    fwd = tf.quat_rotate(hips_quat, np.array([1.0, 0.0, 0.0]))
    yaw = np.arctan2(fwd[..., 1], fwd[..., 0])
    return tf.axis_angle_quat("Z", yaw)


def compute_features(spec: FeatureSpec, qpos: np.ndarray, qvel: np.ndarray, target_pos: np.ndarray, target_quat: np.ndarray) -> np.ndarray:
    """Features ``(T, F)`` float64 of states ``qpos (T, 16, 7)``, ``qvel (T, 16, 6)`` (angular
    part body frame, MuJoCo's convention) against targets ``(T, 16, 3)``, ``(T, 16, 4)``."""
    return compute_rows(spec, qpos, qvel, target_pos, target_quat)[0]


def compute_labels(spec: FeatureSpec, qpos: np.ndarray, target_pos: np.ndarray, target_quat: np.ndarray, dt: float) -> np.ndarray:
    """Labels ``(T, 6·bones)``: the analytic controller's commanded velocities (gain 1)."""
    return compute_rows(spec, qpos, None, target_pos, target_quat, dt)[1]


def compute_rows(
    spec: FeatureSpec, qpos: np.ndarray, qvel: np.ndarray | None, target_pos: np.ndarray, target_quat: np.ndarray, dt: float | None = None, inflight: np.ndarray | None = None
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``(X, y)`` together, sharing the work: features need ``qvel`` (None: skip X), labels
    need ``dt`` (None: skip y); with ``spec.inflight_steps`` features also need ``inflight
    (T, N, 16, 6)``, the last N commands (world frame, oldest first)."""
    idx = spec.bone_indices
    pos, quat = qpos[..., idx, :3], qpos[..., idx, 3:]
    tpos, tquat = target_pos[..., idx, :], target_quat[..., idx, :]
    frame = _frame(spec, qpos[..., 0, 3:])
    e_p = _to_frame(frame, tpos - pos)
    r = _to_frame(frame, tf.quat_to_rotvec(tf.quat_mul(tquat, tf.quat_conj(quat))))
    y = None if dt is None else _flatten([e_p / dt, r / dt])
    if qvel is None:
        return None, y
    if spec.name == "thesis":
        cur, tgt = (quat, tquat) if frame is None else (tf.quat_mul(tf.quat_conj(frame), quat), tf.quat_mul(tf.quat_conj(frame), tquat))
        r = unity.delta_angle(unity.unity_euler(cur), unity.unity_euler(tgt))
    parts = [e_p, r]
    if spec.velocities:
        v = qvel[..., idx, :]
        parts += [_to_frame(frame, v[..., :3]), _to_frame(frame, tf.quat_rotate(quat, v[..., 3:]))]
    if spec.inflight_steps:
        if inflight is None or inflight.shape[-3:] != (spec.inflight_steps, 16, 6):
            raise ValueError(f"features with {spec.inflight_steps} in-flight commands need them as (T, {spec.inflight_steps}, 16, 6), got {None if inflight is None else inflight.shape}")
        for i in range(spec.inflight_steps):
            cmd = inflight[..., i, idx, :]
            parts += [_to_frame(frame, cmd[..., :3]), _to_frame(frame, cmd[..., 3:])]
    return _flatten(parts), y


def labels_to_world(spec: FeatureSpec, y: np.ndarray, hips_quat: np.ndarray) -> np.ndarray:
    """Velocities ``(T, bones, 6)`` in the world frame from labels or predictions ``(T, 6·bones)``
    (undoes ``heading_frame`` with the follower's Hips orientation ``(T, 4)``)."""
    y = np.asarray(y, dtype=np.float64).reshape(len(y), len(spec.bones), 6)
    if not spec.heading_frame:
        return y
    h = heading_quat(hips_quat)[:, None, :]
    return np.concatenate([tf.quat_rotate(h, y[..., :3]), tf.quat_rotate(h, y[..., 3:])], axis=-1)


#: Sign of each (x, y, z) component under the left/right mirror (see actnet.rig); Unity Euler
#: deltas (the mirror is Unity's x -> -x) flip y and z.
_MIRROR_SIGNS = {
    "polar": MIRROR_POLAR,
    "axial": MIRROR_AXIAL,
    "euler": np.array([1.0, -1.0, -1.0]),
}


def mirror_features(spec: FeatureSpec, X: np.ndarray) -> np.ndarray:
    """Features ``(T, F)`` of the left/right mirror image of the same states."""
    return _mirror(spec, X, [kind for _, kind in spec.vectors()])


def mirror_labels(spec: FeatureSpec, y: np.ndarray) -> np.ndarray:
    """Labels ``(T, 6·bones)`` of the left/right mirror image."""
    return _mirror(spec, y, ["polar", "axial"])


def _mirror(spec: FeatureSpec, rows: np.ndarray, kinds: list[str]) -> np.ndarray:
    from ..rig import MIRROR

    idx = spec.bone_indices
    pos = {b: i for i, b in enumerate(idx)}
    if any(MIRROR[b] not in pos for b in idx):
        raise ValueError(f"bones {list(spec.bones)} are not closed under left/right mirroring")
    signs = np.concatenate([_MIRROR_SIGNS[k] for k in kinds])
    per = rows.reshape(len(rows), len(idx), -1)
    return (per[:, [pos[MIRROR[b]] for b in idx]] * signs).reshape(rows.shape)


def _frame(spec: FeatureSpec, hips_quat: np.ndarray) -> np.ndarray | None:
    """Heading rotation ``(T, 1, 4)`` per step, or None for the world frame."""
    return heading_quat(hips_quat)[..., None, :] if spec.heading_frame else None


def _to_frame(frame: np.ndarray | None, v: np.ndarray) -> np.ndarray:
    return v if frame is None else tf.quat_rotate(tf.quat_conj(frame), v)


def _flatten(parts: list[np.ndarray]) -> np.ndarray:
    """Lay values out per bone, contiguous: ``(T, bones·3·len(parts))``."""
    stacked = np.concatenate(parts, axis=-1)
    return stacked.reshape(stacked.shape[0], -1)
