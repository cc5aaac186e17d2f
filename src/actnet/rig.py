"""The 16-bone humanoid rig: bone order, hierarchy, mirror pairs, segment geometry, masses.

Canonical frames. The rig's rest pose is a T-pose in the world frame (z up, metres): the body
faces +x, its left is +y, arms stretch out horizontally along +-y, legs point down, feet
point forward. In the rest pose every bone's world rotation is the identity, so a bone's
rotation says how its segment is turned away from the T-pose, whatever skeleton the motion
came from.

Geometry. Each bone has a *joint* (the origin of its frame) and a capsule segment from the
joint to ``segment_end`` (bone frame). For bones with a child in the chain (Hips -> Spine,
Chest -> Head, Arm -> ForeArm, ...) the segment ends at that child's joint; Head, Hands and
Feet have fixed lengths proportional to body height.

Masses follow de Leva (1996), "Adjustments to Zatsiorsky-Seluyanov's segment inertia
parameters", J. Biomech. 29(9), male segment mass fractions: Hips = lower trunk, Spine =
middle trunk, Chest = upper trunk, Head = head + neck.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from . import transforms as tf

BONES: tuple[str, ...] = (
    "Hips", "Spine", "Chest", "Head",
    "LeftArm", "LeftForeArm", "LeftHand",
    "RightArm", "RightForeArm", "RightHand",
    "LeftUpLeg", "LeftLeg", "LeftFoot",
    "RightUpLeg", "RightLeg", "RightFoot",
)  # fmt: skip
NUM_BONES = len(BONES)
BONE_INDEX: dict[str, int] = {name: i for i, name in enumerate(BONES)}

#: Parent of each bone (-1 for the root, Hips). Parents precede children.
PARENTS: tuple[int, ...] = (-1, 0, 1, 2, 2, 4, 5, 2, 7, 8, 0, 10, 11, 0, 13, 14)

#: The bone whose joint ends each bone's segment (-1: fixed-length leaf segment).
CHAIN_CHILD: tuple[int, ...] = (1, 2, 3, -1, 5, 6, -1, 8, 9, -1, 11, 12, -1, 14, 15, -1)

#: Index of each bone's left/right counterpart (central bones map to themselves).
MIRROR: tuple[int, ...] = (0, 1, 2, 3, 7, 8, 9, 4, 5, 6, 13, 14, 15, 10, 11, 12)

#: Component signs of the left/right mirror (actnet's y -> -y, the x-z plane): polar vectors
#: (positions, velocities) flip y; axial vectors (rotation vectors, angular velocities) flip
#: x and z; unit quaternions (w, x, y, z) flip x and z.
MIRROR_POLAR = np.array([1.0, -1.0, 1.0])
MIRROR_AXIAL = np.array([-1.0, 1.0, -1.0])
MIRROR_QUAT = np.array([1.0, -1.0, 1.0, -1.0])


def mirror_bones(values: np.ndarray, signs: np.ndarray) -> np.ndarray:
    """Per-bone values ``(..., 16, C)`` of the mirror image: left and right bones swapped, each
    component times ``signs`` (one of the ``MIRROR_*`` patterns)."""
    return np.asarray(values)[..., list(MIRROR), :] * signs


#: de Leva (1996) male segment mass fractions, in rig order; they sum to 1.
MASS_FRACTIONS: tuple[float, ...] = (
    0.1117, 0.1633, 0.1596, 0.0694,
    0.0271, 0.0162, 0.0061,
    0.0271, 0.0162, 0.0061,
    0.1416, 0.0433, 0.0137,
    0.1416, 0.0433, 0.0137,
)  # fmt: skip

#: Capsule radius of each bone as a fraction of body height.
RADIUS_FRACTIONS: tuple[float, ...] = (
    0.048, 0.043, 0.050, 0.050,
    0.024, 0.020, 0.017,
    0.024, 0.020, 0.017,
    0.034, 0.025, 0.019,
    0.034, 0.025, 0.019,
)  # fmt: skip

#: Canonical rest direction of each segment (unit, rest pose = world frame).
REST_DIRECTIONS: np.ndarray = np.array(
    [[0, 0, 1], [0, 0, 1], [0, 0, 1], [0, 0, 1],
     [0, 1, 0], [0, 1, 0], [0, 1, 0],
     [0, -1, 0], [0, -1, 0], [0, -1, 0],
     [0, 0, -1], [0, 0, -1], [1, 0, 0],
     [0, 0, -1], [0, 0, -1], [1, 0, 0]],
    dtype=np.float64,
)  # fmt: skip

#: Fixed leaf segment lengths (Head, Hands, Feet) as fractions of body height.
LEAF_LENGTH_FRACTIONS: dict[str, float] = {"Head": 0.13, "Hand": 0.10, "Foot": 0.12}

# Default body proportions as fractions of height (after Drillis & Contini 1966):
# joint positions of the rest pose, x forward, y left, z up, feet on z = 0.
_DEFAULT_JOINTS: np.ndarray = np.array(
    [
        [0.0, 0.0, 0.530],     # Hips (pelvis centre)
        [0.0, 0.0, 0.600],     # Spine
        [0.0, 0.0, 0.700],     # Chest
        [0.0, 0.0, 0.870],     # Head (base of the skull)
        [0.0, 0.129, 0.818],   # LeftArm (shoulder)
        [0.0, 0.315, 0.818],   # LeftForeArm (elbow)
        [0.0, 0.461, 0.818],   # LeftHand (wrist)
        [0.0, -0.129, 0.818],
        [0.0, -0.315, 0.818],
        [0.0, -0.461, 0.818],
        [0.0, 0.052, 0.500],   # LeftUpLeg (hip joint)
        [0.0, 0.052, 0.285],   # LeftLeg (knee)
        [0.0, 0.052, 0.039],   # LeftFoot (ankle)
        [0.0, -0.052, 0.500],
        [0.0, -0.052, 0.285],
        [0.0, -0.052, 0.039],
    ]
)
_DEFAULT_FOOT_END = np.array([0.11, 0.0, -0.030])  # ankle -> toes, fraction of height


def bone_indices(names: list[str] | tuple[str, ...]) -> list[int]:
    """Rig indices of bone ``names``; raises naming any unknown bone."""
    unknown = [n for n in names if n not in BONE_INDEX]
    if unknown:
        raise ValueError(f"unknown bone(s) {unknown}; the rig's bones are {list(BONES)}")
    return [BONE_INDEX[n] for n in names]


def _depth(b: int) -> int:
    return 0 if PARENTS[b] < 0 else 1 + _depth(PARENTS[b])


_PARENT_INDEX = np.asarray(PARENTS)
#: Non-root bones grouped by depth in the tree (each group's parents are in the groups before).
_LEVELS = [np.array([b for b in range(1, len(PARENTS)) if _depth(b) == d]) for d in range(1, 1 + max(map(_depth, range(len(PARENTS)))))]


def world_rotations(local: np.ndarray) -> np.ndarray:
    """World rotations ``(..., 16, 4)`` from rotations relative to each bone's parent (the
    root's: world), composed down the tree one depth level at a time."""
    world = np.array(local, dtype=np.float64)
    for level in _LEVELS:
        world[..., level, :] = tf.quat_mul(world[..., _PARENT_INDEX[level], :], world[..., level, :])
    return world


def local_rotations(world: np.ndarray) -> np.ndarray:
    """Each bone's rotation relative to its parent ``(..., 16, 4)`` (the root's: world); the
    inverse of :func:`world_rotations`."""
    local = np.array(world, dtype=np.float64)
    local[..., 1:, :] = tf.quat_mul(tf.quat_conj(local[..., _PARENT_INDEX[1:], :]), local[..., 1:, :])
    return local


@dataclass(frozen=True)
class Rig:
    """Segment geometry and masses of one body.

    Attributes:
        offsets: ``(16, 3)`` metres. Joint of each bone relative to its parent's joint, in the
            parent's frame (= world frame in the rest pose). Row 0 is the rest position of the
            Hips joint in the world: ``(0, 0, height of the Hips)``.
        segment_ends: ``(16, 3)`` metres. End of each bone's capsule in its own frame.
        radii: ``(16,)`` metres, capsule radii.
        masses: ``(16,)`` kilograms.
        height: body height in metres (the scale of the fixed fractions).
    """

    offsets: np.ndarray
    segment_ends: np.ndarray
    radii: np.ndarray
    masses: np.ndarray
    height: float
    bones: tuple[str, ...] = field(default=BONES)

    def __post_init__(self) -> None:
        for name, shape in (("offsets", (16, 3)), ("segment_ends", (16, 3)), ("radii", (16,)), ("masses", (16,))):
            arr = np.asarray(getattr(self, name), dtype=np.float64)
            if arr.shape != shape:
                raise ValueError(f"Rig.{name} must have shape {shape}, got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"Rig.{name} has non-finite values")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if np.any(self.radii <= 0) or np.any(self.masses <= 0):
            raise ValueError("Rig radii and masses must be positive")

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_rest_joints(
        cls,
        joints: np.ndarray,
        foot_ends: np.ndarray | None = None,
        body_mass: float = 75.0,
        height: float | None = None,
        symmetric: bool = True,
    ) -> "Rig":
        """A rig from rest-pose joint positions ``(16, 3)`` metres in canonical rest frames.

        ``foot_ends`` ``(2, 3)`` (left, right) are ankle -> toe vectors; by default they point
        forward. With ``symmetric`` the rig is made left/right symmetric (lengths averaged,
        central bones on the mid-plane), so mirroring a clip never changes its rig; without it
        the rig keeps the joints as given (a captured skeleton's own, uneven proportions) and a
        mirrored clip plays on :meth:`mirrored`.
        """
        joints = np.asarray(joints, dtype=np.float64)
        if joints.shape != (16, 3):
            raise ValueError(f"rest joints must have shape (16, 3), got {joints.shape}")
        if height is None:
            # The head joint sits at 0.87 of body height, the ankle at 0.039.
            height = float((joints[3, 2] - min(joints[12, 2], joints[15, 2])) / (0.870 - 0.039))
        if not height > 0.3:
            raise ValueError(f"implausible body height {height:.3f} m from the rest pose")
        offsets = np.empty((16, 3))
        offsets[0] = joints[0]
        for b in range(1, 16):
            offsets[b] = joints[b] - joints[PARENTS[b]]
        if symmetric:
            offsets = _symmetrize(offsets)
        offsets[0, :2] = 0.0  # only the rest height of the Hips matters
        if foot_ends is None:
            foot_ends = np.stack([_DEFAULT_FOOT_END, _DEFAULT_FOOT_END]) * height
        ends = _segment_ends(offsets, height, np.asarray(foot_ends, dtype=np.float64))
        return cls(
            offsets=offsets,
            segment_ends=_symmetrize(ends) if symmetric else ends,
            radii=np.asarray(RADIUS_FRACTIONS) * height,
            masses=np.asarray(MASS_FRACTIONS) * body_mass,
            height=height,
        )

    @classmethod
    def default(cls, height: float = 1.75, body_mass: float = 75.0) -> "Rig":
        """The default body: ``height`` metres tall, ``body_mass`` kilograms."""
        return cls.from_rest_joints(_DEFAULT_JOINTS * height, body_mass=body_mass, height=height)

    # ------------------------------------------------------------------ kinematics
    def forward_kinematics(self, root_positions: np.ndarray, rotations: np.ndarray) -> np.ndarray:
        """Joint positions ``(T, 16, 3)`` m from Hips positions ``(T, 3)`` and world rotations
        ``(T, 16, 4)``: each child's joint is where its parent's frame carries its offset."""
        from . import fastkin  # numba: imported where kinematics run, not by every reader of the rig

        return fastkin.fk(root_positions, rotations, self.offsets, PARENTS)

    def joint_gaps(self, positions: np.ndarray, rotations: np.ndarray) -> np.ndarray:
        """Distance ``(..., 15)`` metres, for each non-root bone, between its joint and where its
        parent's segment places it (0 for a rigid, connected body)."""
        positions = np.asarray(positions, dtype=np.float64)
        parents = np.asarray(PARENTS[1:])
        expected = positions[..., parents, :] + tf.quat_rotate(rotations[..., parents, :], self.offsets[1:])
        return np.linalg.norm(positions[..., 1:, :] - expected, axis=-1)

    def mirrored(self) -> "Rig":
        """The left/right mirror image (equal to ``self`` for a symmetric rig)."""
        idx = list(MIRROR)
        return Rig(
            offsets=mirror_bones(self.offsets, MIRROR_POLAR),
            segment_ends=mirror_bones(self.segment_ends, MIRROR_POLAR),
            radii=self.radii[idx],
            masses=self.masses[idx],
            height=self.height,
        )

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict:
        """JSON-ready description (metres, kilograms), used by rollout files."""
        return {
            "bones": list(self.bones),
            "parents": list(PARENTS),
            "height": self.height,
            "offsets": self.offsets.round(9).tolist(),
            "segment_ends": self.segment_ends.round(9).tolist(),
            "radii": self.radii.round(9).tolist(),
            "masses": self.masses.round(9).tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Rig":
        if list(d.get("bones", BONES)) != list(BONES):
            raise ValueError(f"rig bones {d.get('bones')} differ from the canonical order {list(BONES)}")
        return cls(
            offsets=np.asarray(d["offsets"]),
            segment_ends=np.asarray(d["segment_ends"]),
            radii=np.asarray(d["radii"]),
            masses=np.asarray(d["masses"]),
            height=float(d["height"]),
        )

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Rig):
            return NotImplemented
        return (
            np.allclose(self.offsets, other.offsets, atol=1e-9)
            and np.allclose(self.segment_ends, other.segment_ends, atol=1e-9)
            and np.allclose(self.radii, other.radii)
            and np.allclose(self.masses, other.masses)
        )

    __hash__ = None  # type: ignore[assignment]


def _symmetrize(vectors: np.ndarray) -> np.ndarray:
    """Average each bone's vector with its mirror's reflection; central bones get y = 0."""
    return 0.5 * (vectors + mirror_bones(vectors, MIRROR_POLAR))


def _segment_ends(offsets: np.ndarray, height: float, foot_ends: np.ndarray) -> np.ndarray:
    ends = np.empty((16, 3))
    for b in range(16):
        child = CHAIN_CHILD[b]
        if child >= 0:
            ends[b] = offsets[child]
    head, hand, foot = (LEAF_LENGTH_FRACTIONS[k] * height for k in ("Head", "Hand", "Foot"))
    ends[3] = REST_DIRECTIONS[3] * head
    ends[6] = REST_DIRECTIONS[6] * hand
    ends[9] = REST_DIRECTIONS[9] * hand
    for b, v in ((12, foot_ends[0]), (15, foot_ends[1])):
        n = np.linalg.norm(v)
        ends[b] = v / n * foot if n > 1e-6 else REST_DIRECTIONS[b] * foot
    return ends
