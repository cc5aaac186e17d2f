"""Retargeting a BVH skeleton (or an FBX / glTF one read as BVH) onto actnet's 16-bone rig.

Steps (all vectorised over frames):

1. *Mapping*: each rig bone gets one BVH joint (a preset such as ``cmu`` or a user mapping).
   Hands and feet may also get a *tip* joint (finger base, toe) that gives their direction.
2. *Units and axes*: file units become metres (``units``), the file's up axis becomes +z by a
   proper rotation (``up``); the root position channels are added to or replace the root
   OFFSET (``root_translation``). The world heading of the motion is kept.
3. *Canonical frames*: for each bone an alignment ``A_b`` maps the canonical frame (identity =
   the rig's T-pose, facing +x, left +y, z up) onto the bone's frame in the BVH rest pose
   (all channels zero); the canonical rotation is ``q_b(t) = R_b(t) R_b,rest^-1 A_b``. Rest
   poses stand upright, so Hips, Spine, Chest and Head take the rest body frame (up = Hips ->
   Head, left = right hip -> left hip); limbs turn their canonical direction onto the rest
   segment keeping the body's forward axis (this handles CMU-131's arms-down rest and CC3's
   rest with every limb pointing up). Feet take their shank's frame, pitched back to a neutral
   ankle where the rest foot points along the shank (:func:`foot_alignments`).
4. *Swing*: every bone but the Hips is turned by the shortest arc that points its canonical
   segment direction at its child joint (or tip) at every frame, so segments spanning several
   source joints (Chest -> Head through the neck) follow the motion. The Hips keep the source
   pelvis orientation. These rotations are the *prior* of the fit.
5. *Rig*: rest joint offsets in canonical frames are the clip's mean joint offsets seen in each
   parent's canonical frame, so the rig has the source's proportions whatever its rest pose
   looks like, left and right as captured (a mirrored clip plays on the mirrored rig).
6. *Position fit* (:mod:`actnet.motion.fit`): the Hips position and the rotations of every bone
   that carries a joint are fitted, frame by frame, to put the rig's joints at the source
   joints' positions (weighted least squares, :data:`FIT_WEIGHTS`), with a weak pull towards
   the prior that settles what positions leave free (twist); the offsets and the pose are
   refined in turn. Leaf bones (Head, Hands, Feet) keep their prior rotations. What a 16-bone
   rig cannot follow (a shrug of a clavicle it does not have) stays as a residual, recorded in
   ``meta["fidelity"]`` (:mod:`actnet.motion.fidelity`).

Measured on CMU trial 02_01 in two conversions (CMU-MB ``02_01.bvh``, CC3 ``002_01.bvh``):
whole bone rotations agree within 1.5-3 degrees on average for Hips, Spine, Head and the
limbs (see ``tests/test_retarget.py``).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import transforms as tf
from ..rig import BONE_INDEX, BONES, CHAIN_CHILD, NUM_BONES, PARENTS, REST_DIRECTIONS, Rig
from .bvh import BvhFile, read_bvh
from .formats import MOTION_SUFFIXES, read_motion_file
from .clip import MotionClip
from .fidelity import fidelity
from .fit import fit_pose, refit_offsets

__all__ = [
    "PRESETS",
    "MappingError",
    "Retargeted",
    "detect_preset",
    "load_bvh",
    "load_motion",
    "resolve_mapping",
    "retarget",
    "source_positions",
]

CMU_UNIT_M = 0.056444  # one CMU unit in metres ((1/0.45) inch)
UNIT_SCALES = {"m": 1.0, "cm": 0.01, "mm": 0.001, "cmu": CMU_UNIT_M, "inch": 0.0254}
_AUTO_UNITS = ("m", "cm", "mm", "cmu")
_TYPICAL_STATURE_PATH = 1.45  # m: ankle -> knee -> hip -> pelvis -> head-joint path, adult
# Quaternion of the proper rotation taking a y-up file (x left, y up, z forward) to actnet's
# axes (x forward, y left, z up): 120 degrees about (1, 1, 1).
_Y_UP_TO_Z_UP = np.array([0.5, 0.5, 0.5, 0.5])

_TIP_KEYS = {f"{s}{b}Tip": f"{s}{b}" for s in ("Left", "Right") for b in ("Hand", "Foot")}
_FEET = (BONE_INDEX["LeftFoot"], BONE_INDEX["RightFoot"])
_HEAD = BONE_INDEX["Head"]
_LIMBS = tuple(BONE_INDEX[s + b] for s in ("Left", "Right") for b in ("Arm", "ForeArm", "Hand", "UpLeg", "Leg"))
#: Degrees by which the ankle-to-tip direction of a foot with a neutral ankle points below the
#: shank's forward axis, for rest poses that do not show it (the rig's default foot: 15).
NEUTRAL_FOOT_PITCH_DEG = 15.0
#: Bones whose rotation is not swung towards their segment target (see canonical_motion).
NO_SWING: tuple[int, ...] = (BONE_INDEX["Hips"],)
#: Weight of each rig joint's squared error in the position fit: the joints a user sees count
#: fully; the Spine and Chest joints, which stand for different source joints in different
#: skeletons (a lower back, two chest joints), a tenth, so they only keep the torso plausible.
FIT_WEIGHTS: np.ndarray = np.where(np.isin(np.arange(NUM_BONES), [BONE_INDEX["Spine"], BONE_INDEX["Chest"]]), 0.1, 1.0)
#: m^2 per rad^2: the fit's pull towards the swung source rotations (one degree away costs as
#: much as a 0.55 mm joint error): it settles what positions leave open, such as twist, and
#: keeps the spine from bending far to make up for a shrug the rig cannot make.
FIT_PRIOR_WEIGHT = 1e-3
#: Gauss-Newton steps of the first fit and of each refit after the offsets move.
FIT_ITERATIONS = (4, 2)


class MappingError(ValueError):
    """A BVH file's joints cannot be mapped onto the rig's bones."""


# ---------------------------------------------------------------------- presets
@dataclass(frozen=True)
class Preset:
    """Joint names for one naming convention (left side; right side derived).

    ``bones`` lists, per rig bone, candidate joint base names (first found wins); ``tips``
    candidate tip joints of hands and feet; ``signature`` names that only this convention
    uses (they break ties during auto-detection).
    """

    name: str
    bones: dict[str, tuple[str, ...]]
    tips: dict[str, tuple[str, ...]] = field(default_factory=dict)
    signature: tuple[str, ...] = ()


def _mirror_name(name: str) -> str:
    """Left-side joint name -> right-side one (Left->Right, _L_->_R_, LFingers->RFingers)."""
    name = name.replace("Left", "Right").replace("_L_", "_R_")
    name = re.sub(r"^L(?=[A-Z])", "R", name)
    return re.sub(r"^l(?=hand)", "r", name)


def _preset(name, central, left, tips, signature) -> Preset:
    bones = {k: tuple(v) for k, v in central.items()}
    for side_bone, cands in left.items():
        bones["Left" + side_bone] = tuple(cands)
        bones["Right" + side_bone] = tuple(_mirror_name(c) for c in cands)
    full_tips = {}
    for leaf, cands in tips.items():
        full_tips["Left" + leaf] = tuple(cands)
        full_tips["Right" + leaf] = tuple(_mirror_name(c) for c in cands)
    return Preset(name, {b: bones[b] for b in BONES}, full_tips, tuple(signature))


def _limbs(arm, forearm, hand, upleg, leg, foot) -> dict[str, tuple[str, ...]]:
    return {"Arm": arm, "ForeArm": forearm, "Hand": hand, "UpLeg": upleg, "Leg": leg, "Foot": foot}


PRESETS: dict[str, Preset] = {
    p.name: p
    for p in (
        _preset(
            "cc3",
            {"Hips": ("CC_Base_Hip",), "Spine": ("CC_Base_Spine01", "CC_Base_Waist"),
             "Chest": ("CC_Base_Spine02",), "Head": ("CC_Base_Head",)},
            _limbs(("CC_Base_L_Upperarm",), ("CC_Base_L_Forearm",), ("CC_Base_L_Hand",),
                   ("CC_Base_L_Thigh",), ("CC_Base_L_Calf",), ("CC_Base_L_Foot",)),
            {"Hand": ("CC_Base_L_Mid1",), "Foot": ("CC_Base_L_ToeBase",)},
            ("CC_Base_Hip", "CC_Base_Waist", "CC_Base_NeckTwist01", "RL_BoneRoot"),
        ),
        _preset(
            "cmu131",
            {"Hips": ("Hips",), "Spine": ("Chest",), "Chest": ("Chest2",), "Head": ("Head",)},
            _limbs(("LeftShoulder",), ("LeftElbow",), ("LeftWrist",), ("LeftHip",), ("LeftKnee",), ("LeftAnkle",)),
            {"Hand": ("LFingers", "lhand"), "Foot": ("LeftToe",)},
            ("lowerback", "lowerneck", "LeftCollar", "LeftElbow", "LeftWrist", "LeftHip", "LeftKnee"),
        ),
        _preset(
            "cmu",
            {"Hips": ("Hips",), "Spine": ("Spine",), "Chest": ("Spine1",), "Head": ("Head",)},
            _limbs(("LeftArm",), ("LeftForeArm",), ("LeftHand",), ("LeftUpLeg",), ("LeftLeg",), ("LeftFoot",)),
            {"Hand": ("LeftHandIndex1", "LFingers"), "Foot": ("LeftToeBase",)},
            ("LowerBack", "LHipJoint", "Neck1", "LeftFingerBase", "LFingers", "LThumb"),
        ),
        _preset(
            "humanik",
            {"Hips": ("Hips",), "Spine": ("Spine",), "Chest": ("Spine3", "Spine2", "Spine1"), "Head": ("Head",)},
            _limbs(("LeftArm",), ("LeftForeArm",), ("LeftHand",), ("LeftUpLeg",), ("LeftLeg",), ("LeftFoot",)),
            {"Hand": ("LeftHandMiddle1", "LeftHandIndex1"), "Foot": ("LeftToeBase",)},
            ("Character1_Hips", "Character1_Spine", "Character1_Head"),
        ),
        _preset(
            "mixamo",
            {"Hips": ("Hips",), "Spine": ("Spine",), "Chest": ("Spine2", "Spine1"), "Head": ("Head",)},
            _limbs(("LeftArm",), ("LeftForeArm",), ("LeftHand",), ("LeftUpLeg",), ("LeftLeg",), ("LeftFoot",)),
            {"Hand": ("LeftHandMiddle1", "LeftHandIndex1"), "Foot": ("LeftToeBase",)},
            ("mixamorig:Hips", "Spine2", "HeadTop_End", "LeftHandMiddle1", "LeftToe_End"),
        ),
    )
}  # fmt: skip


def _find_joint(names: tuple[str, ...], base: str) -> str | None:
    """The joint named ``base``, else one named ``<prefix>base`` with the prefix ending in
    ``:``, ``|`` or ``_`` (``mixamorig:Hips``, ``Character1_Hips``); first in hierarchy order."""
    if base in names:
        return base
    for n in names:
        if n.endswith(base) and len(n) > len(base) and n[-len(base) - 1] in ":|_":
            return n
    return None


def _try_preset(bvh: BvhFile, preset: Preset) -> tuple[dict[str, str], list[str]]:
    """(bone -> joint for the bones found, bones missing)."""
    found, missing = {}, []
    for bone, cands in preset.bones.items():
        joint = next((j for j in (_find_joint(bvh.names, c) for c in cands) if j), None)
        if joint is None:
            missing.append(f"{bone} ({' or '.join(cands)})")
        else:
            found[bone] = joint
    return found, missing


def _signature_score(bvh: BvhFile, preset: Preset) -> int:
    return sum(_find_joint(bvh.names, s) is not None for s in preset.signature)


def detect_preset(bvh: BvhFile) -> str:
    """Name of the preset that maps all 16 bones (most signature joints on ties); raises
    :class:`MappingError` naming the missing bones and the file's joints when none does."""
    complete, partial = [], []
    for order, preset in enumerate(PRESETS.values()):
        found, missing = _try_preset(bvh, preset)
        score = _signature_score(bvh, preset)
        (complete if not missing else partial).append((-score, order, preset.name, missing, len(found)))
    if complete:
        return min(complete)[2]
    best = max(partial, key=lambda r: (r[4], -r[0], -r[1]))
    raise MappingError(
        f"{bvh.source}: cannot map the skeleton onto the rig: no preset ({', '.join(PRESETS)}) finds all "
        f"16 bones; the closest, {best[2]!r}, is missing rig bone(s) {', '.join(best[3])}. "
        f"The file's joints are {list(bvh.names)}. Pass mapping=<preset> or a JSON file "
        f'{{"Hips": "<joint>", ...}} naming a joint for each of {list(BONES)}.'
    )


def resolve_mapping(bvh: BvhFile, mapping: str | Path | dict = "auto") -> tuple[str, dict[str, str], dict[str, str]]:
    """(preset name or ``"user"``, bone -> joint for all 16 bones, leaf bone -> tip joint).

    ``mapping`` is ``"auto"``, a preset name, a dict ``{bone: joint}`` or the path of a JSON
    file holding one; a user mapping may also name tips (``"LeftHandTip"``, ``"RightFootTip"``,
    ...). Tips not given are looked for among the leaf joint's descendants."""
    if isinstance(mapping, str) and (mapping == "auto" or mapping in PRESETS):
        name = detect_preset(bvh) if mapping == "auto" else mapping
        found, missing = _try_preset(bvh, PRESETS[name])
        if missing:
            raise MappingError(
                f"{bvh.source}: preset {name!r} is missing rig bone(s) {', '.join(missing)}; "
                f"the file's joints are {list(bvh.names)}"
            )
        tips = {}
        for leaf, cands in PRESETS[name].tips.items():
            tip = next((j for j in (_find_joint(bvh.names, c) for c in cands) if j), None)
            if tip is not None:
                tips[leaf] = tip
    else:
        name, found, tips = "user", *_check_user_mapping(bvh, _read_user_mapping(mapping))
    for leaf in _TIP_KEYS.values():
        if leaf not in tips:
            tip = _auto_tip(bvh, found, leaf)
            if tip is not None:
                tips[leaf] = tip
    return name, found, tips


def _check_user_mapping(bvh: BvhFile, user: dict[str, str]) -> tuple[dict[str, str], dict[str, str]]:
    missing = [b for b in BONES if b not in user]
    unknown = {b: j for b, j in user.items() if (b in BONE_INDEX or b in _TIP_KEYS) and j not in bvh.names}
    extra = [b for b in user if b not in BONE_INDEX and b not in _TIP_KEYS]
    if missing or unknown or extra:
        raise MappingError(
            f"{bvh.source}: user mapping is incomplete: missing rig bone(s) {missing}; joints not in the "
            f"file {unknown}; unknown keys {extra}. The rig's bones are {list(BONES)} (optional tips: "
            f"{list(_TIP_KEYS)}); the file's joints are {list(bvh.names)}"
        )
    tips = {_TIP_KEYS[k]: v for k, v in user.items() if k in _TIP_KEYS}
    return {b: user[b] for b in BONES}, tips


def _descendants(parents: np.ndarray, j: int) -> list[int]:
    """Descendants of joint ``j`` in hierarchy (depth-first) order."""
    out, inside = [], {j}
    for k in range(j + 1, len(parents)):
        if parents[k] not in inside:
            break
        inside.add(k)
        out.append(k)
    return out


def _auto_tip(bvh: BvhFile, bones: dict[str, str], leaf: str) -> str | None:
    """First descendant of a hand/foot joint at least 10 % of the parent segment's length away
    (for hands also within 40 degrees of the forearm's direction) in the rest pose."""
    p0, _ = bvh.rest_pose()
    j = bvh.index(bones[leaf])
    parent = bvh.index(bones[BONES[PARENTS[BONE_INDEX[leaf]]]])
    seg = p0[j] - p0[parent]
    for k in _descendants(bvh.parents, j):
        v = p0[k] - p0[j]
        n = np.linalg.norm(v)
        if n < 0.1 * np.linalg.norm(seg):
            continue
        if leaf.endswith("Hand") and v @ seg < np.cos(np.radians(40.0)) * n * np.linalg.norm(seg):
            continue
        return bvh.names[k]
    return None


def _read_user_mapping(mapping) -> dict[str, str]:
    if isinstance(mapping, dict):
        return dict(mapping)
    path = Path(mapping)
    if not path.is_file():
        raise MappingError(f"mapping must be 'auto', one of {list(PRESETS)}, a dict or a JSON file; got {mapping!r}")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise MappingError(f"{path}: not a valid JSON mapping file ({exc})") from None
    if not isinstance(data, dict):
        raise MappingError(f"{path}: a mapping file must hold a JSON object {{bone: joint}}")
    return {str(k): str(v) for k, v in data.items()}


# ---------------------------------------------------------------------- units, axes, root
def _stature_path(bvh: BvhFile, joints: dict[str, int]) -> float:
    """Length (file units) of the rest-pose path ankle -> knee -> hip -> pelvis -> head joint,
    averaged over both sides: independent of how the rest pose is posed."""
    p0, _ = bvh.rest_pose()

    def seg(a, b):
        return float(np.linalg.norm(p0[joints[a]] - p0[joints[b]]))

    legs = [seg(f"{s}Foot", f"{s}Leg") + seg(f"{s}Leg", f"{s}UpLeg") + seg(f"{s}UpLeg", "Hips") for s in ("Left", "Right")]
    return 0.5 * sum(legs) + seg("Hips", "Head")


def detect_units(bvh: BvhFile, joints: dict[str, int], units: str | float = "auto") -> tuple[str, float]:
    """(label, metres per file unit). ``auto`` picks among m/cm/mm/CMU units the one making the
    ankle-to-head-joint path closest to an adult's (about 1.45 m)."""
    if not isinstance(units, str):
        scale = float(units)
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"units must be positive metres per unit, got {units}")
        metres = _stature_path(bvh, joints) * scale
        if not 1e-3 < metres < 1e3:  # far outside any body: a mistyped scale, not a giant
            raise ValueError(f"{bvh.source}: units {units:g} m per unit make the ankle-to-head path {metres:g} m; pass the file's metres per unit")
        return f"{scale:g} m", scale
    if units != "auto":
        if units in UNIT_SCALES:
            return units, UNIT_SCALES[units]
        try:
            scale = float(units)
        except ValueError:
            raise ValueError(f"units must be 'auto', one of {list(UNIT_SCALES)} or metres per unit, got {units!r}") from None
        return detect_units(bvh, joints, scale)
    path = _stature_path(bvh, joints)
    label = min(_AUTO_UNITS, key=lambda u: abs(np.log(max(path, 1e-12) * UNIT_SCALES[u] / _TYPICAL_STATURE_PATH)))
    metres = path * UNIT_SCALES[label]
    if not 0.7 < metres < 3.0:
        raise ValueError(
            f"{bvh.source}: cannot detect units: ankle-to-head path is {path:g} file units; pass units='m', 'cm', "
            f"'cmu' or metres per unit"
        )
    return label, UNIT_SCALES[label]


def detect_up(positions: np.ndarray, joints: dict[str, int], source: str = "<bvh>") -> str:
    """``"y"`` or ``"z"``: the file axis along which the feet-to-head direction, averaged over
    the animation ``positions (F, J, 3)`` (file axes), points."""
    feet = 0.5 * (positions[:, joints["LeftFoot"]] + positions[:, joints["RightFoot"]])
    v = np.mean(positions[:, joints["Head"]] - feet, axis=0)
    v = v / max(np.linalg.norm(v), 1e-12)
    axis = int(np.argmax(np.abs(v)))
    if axis == 0 or v[axis] < 0.5:
        raise ValueError(f"{source}: cannot detect the up axis: feet-to-head direction is {np.round(v, 3)}; pass up='y' or 'z'")
    return "yz"[axis - 1]


def _up_quat(up: str) -> np.ndarray:
    if up == "y":
        return _Y_UP_TO_Z_UP.copy()
    if up == "z":
        return tf.quat_identity()
    raise ValueError(f"up must be 'auto', 'y' or 'z', got {up!r}")


def _leg_length(bvh: BvhFile, joints: dict[str, int]) -> float:
    p0, _ = bvh.rest_pose()
    return float(
        np.mean(
            [np.linalg.norm(p0[joints[f"{s}Leg"]] - p0[joints[f"{s}UpLeg"]]) + np.linalg.norm(p0[joints[f"{s}Foot"]] - p0[joints[f"{s}Leg"]])
             for s in ("Left", "Right")]
        )
    )  # fmt: skip


def detect_root_translation(bvh: BvhFile, joints: dict[str, int], up: str) -> str:
    """``"offset"`` (root position = OFFSET + channels) or ``"absolute"`` (channels only).

    With a zero root OFFSET the two agree (``"offset"``). Otherwise the mode whose median hip
    height (along ``up``, floor at 0) is closer to the leg length wins; when both are about as
    plausible, ``"absolute"`` if the first frame's channels nearly equal the OFFSET."""
    root = int(np.flatnonzero(bvh.parents < 0)[0])
    offset = bvh.offsets[root]
    leg = _leg_length(bvh, joints)
    pos_cols = [bvh.channel_values(root, f"{a}position") for a in "XYZ"]
    if np.linalg.norm(offset) < 1e-3 * leg or all(c is None for c in pos_cols):
        return "offset"
    axis = 1 if up == "y" else 2
    sample = bvh.frames[:: max(1, bvh.num_frames // 50)]
    scores = {}
    for mode in ("offset", "absolute"):
        pos, _ = bvh.world_transforms(sample, mode)
        hip = np.median(pos[:, joints["Hips"], axis])
        scores[mode] = abs(np.log(max(hip, 1e-3 * leg) / (1.05 * leg)))
    if abs(scores["offset"] - scores["absolute"]) > 0.3:
        return min(scores, key=scores.get)
    first = np.array([0.0 if c is None else c[0] for c in pos_cols])
    return "absolute" if np.linalg.norm(first - offset) < 0.1 * leg else "offset"


def detect_skip_first(positions: np.ndarray, height: float) -> bool:
    """Whether frame 0 is a synthetic pose: the body-relative pose change from frame 0 to 1
    (mean joint displacement, ``positions (F, J, 3)`` metres) is far larger than any typical
    frame-to-frame change."""
    if positions.shape[0] < 4:
        return False
    rel = positions - positions[:, :1]
    d = np.linalg.norm(np.diff(rel, axis=0), axis=-1).mean(axis=1)
    rest = d[1:]
    return bool(d[0] > 0.02 * height and d[0] > 8.0 * np.median(rest) and d[0] > 2.0 * np.percentile(rest, 99))


# ---------------------------------------------------------------------- canonical frames
@dataclass(frozen=True, eq=False)
class Retargeted:
    """Per-frame world data of the mapped joints in actnet axes and metres.

    ``positions (F, 16, 3)``, ``rotations (F, 16, 4)`` (BVH joint frames), ``tips`` leaf bone
    index -> ``(F, 3)`` tip positions; ``rest_*`` the same for the all-zero rest pose."""

    positions: np.ndarray
    rotations: np.ndarray
    tips: dict[int, np.ndarray]
    rest_positions: np.ndarray
    rest_rotations: np.ndarray
    rest_tips: dict[int, np.ndarray]


def _mapped_world(bvh: BvhFile, joints, tips, scale, up, mode, frames=None) -> Retargeted:
    """World transforms of the mapped joints, converted to actnet axes and metres."""
    c = _up_quat(up)
    idx = [joints[b] for b in BONES]
    tip_idx = {BONE_INDEX[b]: bvh.index(j) for b, j in tips.items()}

    def convert(pos, rot):
        pos = tf.quat_rotate(c, pos) * scale
        rot = tf.quat_mul(c, rot)
        return pos[:, idx], rot[:, idx], {b: pos[:, j] for b, j in tip_idx.items()}

    pos, rot = bvh.world_transforms(frames, mode)
    p, r, t = convert(pos, rot)
    p0, r0 = bvh.rest_pose()
    rp, rr, rt = convert(p0[None], r0[None])
    return Retargeted(p, r, t, rp[0], rr[0], {b: v[0] for b, v in rt.items()})


def _segment_targets(pos: np.ndarray, tips: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    """Bone -> ``(..., 3)`` point its segment points at: the chain child's joint or the tip."""
    out = {}
    for b in range(NUM_BONES):
        if CHAIN_CHILD[b] >= 0:
            out[b] = pos[..., CHAIN_CHILD[b], :]
        elif b in tips:
            out[b] = tips[b]
    return out


def _body_frame(pos: np.ndarray) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` of the body (columns forward, left, up) from joint positions
    ``(16, 3)``: up = Hips -> Head, left = right hip -> left hip."""
    up = pos[_HEAD] - pos[0]
    left = pos[BONE_INDEX["LeftUpLeg"]] - pos[BONE_INDEX["RightUpLeg"]]
    return tf.frame_from_axes(up, left, 2, 1)


def _align(e: np.ndarray, u: np.ndarray, secondary: np.ndarray) -> np.ndarray:
    """Rotation matrix taking unit direction ``e`` onto ``u`` while keeping ``secondary`` (made
    orthogonal) as fixed as possible; the shortest arc when ``secondary`` is near either."""
    if abs(e @ secondary) > 0.95 or abs(u @ secondary) > 0.95:
        return tf.quat_to_matrix(tf.quat_from_two_vectors(e, u))
    return tf.frame_from_axes(u, secondary, 0, 1) @ tf.frame_from_axes(e, secondary, 0, 1).T


def rest_alignments(data: Retargeted) -> np.ndarray:
    """``(16, 4)`` alignment rotations ``A_b``: each bone's canonical frame expressed in the BVH
    rest pose (world), from the rest body frame and the rest segment directions.

    Every rest pose here stands upright, so the central bones (Hips, Spine, Chest, Head) take
    the body frame itself (so do the feet here; :func:`foot_alignments` replaces them); limbs
    turn the canonical direction onto the rest segment keeping the body's forward axis."""
    body = _body_frame(data.rest_positions)
    targets = _segment_targets(data.rest_positions, data.rest_tips)
    forward = np.array([1.0, 0.0, 0.0])
    out = np.empty((NUM_BONES, 4))
    for b in range(NUM_BONES):
        s = np.eye(3)
        if b in _LIMBS:
            end = targets.get(b, data.rest_positions[b] + data.rest_positions[b] - data.rest_positions[PARENTS[b]])
            u = body.T @ tf.normalize(end - data.rest_positions[b])
            s = _align(REST_DIRECTIONS[b], u, forward)
        out[b] = tf.matrix_to_quat(body @ s)
    return out


def foot_alignments(data: Retargeted, align: np.ndarray) -> np.ndarray:
    """``align`` with each foot's alignment taken from its shank's: the rest ankle is neutral.

    A foot's rest frame says nothing about flatness by itself (CMU rests splay the legs 20
    degrees and roll the feet with them, so the foot is level when the shank is vertical),
    but its pose relative to the shank does: where the rest foot points away from the shank
    (T-pose rests) the foot's canonical frame is the shank's; where it points along the shank
    (CC3 rests, every bone pointing up) it is pitched back to neutral, the ankle-to-tip
    direction then lying :data:`NEUTRAL_FOOT_PITCH_DEG` below the shank's forward axis (a
    fixed convention, so one skeleton gets one foot frame in every clip; CC3 walks measure
    12-15 degrees at flat-footed stance)."""
    out = align.copy()
    for f in _FEET:
        leg = PARENTS[f]
        s = np.eye(3)
        if f in data.rest_tips:
            rest_dir = tf.normalize(data.rest_tips[f] - data.rest_positions[f])
            u = tf.quat_rotate(tf.quat_conj(align[leg]), rest_dir)
            if u[2] < -np.cos(np.radians(40.0)):
                a = np.radians(NEUTRAL_FOOT_PITCH_DEG)
                s = _align(np.array([np.cos(a), 0.0, -np.sin(a)]), u, np.array([0.0, 1.0, 0.0]))
        out[f] = tf.quat_mul(align[leg], tf.matrix_to_quat(s))
    return out


def raw_rotations(data: Retargeted, align: np.ndarray) -> np.ndarray:
    """``(F, 16, 4)`` canonical rotations before the swing correction: ``R(t) R_rest^-1 A``."""
    delta = tf.quat_mul(data.rotations, tf.quat_conj(data.rest_rotations)[None])
    return tf.quat_mul(delta, align[None])


def swing_to(q: np.ndarray, direction: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Rotations ``q (F, 4)`` turned by the shortest arc taking ``q * direction`` onto the
    ``target (F, 3)`` directions (frames where the target is degenerate are left alone)."""
    current = tf.quat_rotate(q, np.broadcast_to(direction, target.shape))
    n = np.linalg.norm(target, axis=-1, keepdims=True)
    ok = n[..., 0] > 1e-9
    safe = np.where(ok[..., None], target, current)
    swing = tf.quat_from_two_vectors(current, safe)
    return tf.quat_mul(swing, q)


def canonical_offsets(pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """``(16, 3)`` mean offset of each joint from its parent's joint in the parent's canonical
    frame over the clip (row 0: zeros)."""
    out = np.zeros((NUM_BONES, 3))
    parents = list(PARENTS[1:])
    rel = pos[:, 1:] - pos[:, parents]
    out[1:] = np.mean(tf.quat_rotate(tf.quat_conj(rot[:, parents]), rel), axis=0)
    return out


def build_rig(
    offsets: np.ndarray, rot: np.ndarray, pos: np.ndarray, tips: dict[int, np.ndarray], body_mass: float, symmetric: bool
) -> Rig:
    """The rig with joint ``offsets (16, 3)`` (parent frames), feet on z = 0; its feet point
    where the tips lie on average in the feet's frames ``rot (F, 16, 4)`` from ``pos``."""
    joints = np.zeros((NUM_BONES, 3))
    for b in range(1, NUM_BONES):
        joints[b] = joints[PARENTS[b]] + offsets[b]
    ankle = min(joints[_FEET[0], 2], joints[_FEET[1], 2])
    height = (joints[_HEAD, 2] - ankle) / (0.870 - 0.039)
    joints[:, 2] += 0.039 * height - ankle
    foot_ends = None
    if all(f in tips for f in _FEET):
        foot_ends = np.stack([np.mean(tf.quat_rotate(tf.quat_conj(rot[:, f]), tips[f] - pos[:, f]), axis=0) for f in _FEET])
    return Rig.from_rest_joints(joints, foot_ends=foot_ends, body_mass=body_mass, symmetric=symmetric)


def swung_rotations(data: Retargeted, body_mass: float = 75.0, passes: int = 2) -> np.ndarray:
    """``(F, 16, 4)`` canonical rotations of the source bones, each but the Hips swung to point
    its segment at its child joint or tip (steps 3 and 4)."""
    align = foot_alignments(data, rest_alignments(data))
    raw = raw_rotations(data, align)
    targets = {b: t for b, t in _segment_targets(data.positions, data.tips).items() if b not in NO_SWING}
    rot = raw
    for _ in range(passes):
        rig = build_rig(canonical_offsets(data.positions, rot), rot, data.positions, data.tips, body_mass, symmetric=True)
        rot = raw.copy()
        for b, target in targets.items():
            direction = tf.normalize(rig.segment_ends[b])
            rot[:, b] = swing_to(raw[:, b], direction, target - data.positions[:, b])
    return tf.quat_positive(rot)


def canonical_motion(data: Retargeted, body_mass: float = 75.0, passes: int = 2) -> tuple[np.ndarray, np.ndarray, Rig]:
    """Hips positions ``(F, 3)``, canonical rotations ``(F, 16, 4)`` and the rig whose joints
    follow the mapped source joints (steps 3-6): the swung source rotations are the prior of a
    position fit; the rig's offsets and the fitted pose are refined in turn ``passes`` times."""
    prior = swung_rotations(data, body_mass)
    offsets = canonical_offsets(data.positions, prior)
    first, later = FIT_ITERATIONS
    root, rot = fit_pose(data.positions, offsets, prior, FIT_WEIGHTS, FIT_PRIOR_WEIGHT, iterations=first)
    for _ in range(passes):
        offsets = refit_offsets(data.positions, root, rot, offsets, FIT_WEIGHTS)
        root, rot = fit_pose(data.positions, offsets, prior, FIT_WEIGHTS, FIT_PRIOR_WEIGHT, iterations=later, start=(root, rot))
    return root, rot, build_rig(offsets, rot, data.positions, data.tips, body_mass, symmetric=False)


# ---------------------------------------------------------------------- entry point
def retarget(
    bvh: BvhFile,
    *,
    mapping: str | Path | dict = "auto",
    units: str | float = "auto",
    up: str = "auto",
    root_translation: str = "auto",
    skip_first_frame: bool | str = "auto",
    body_mass: float = 75.0,
    name: str | None = None,
) -> MotionClip:
    """A parsed BVH file as a :class:`MotionClip` on a rig of its proportions (see the module
    docstring). Root positions: Hips joint, metres, actnet axes, the file's floor at z = 0."""
    if up not in ("auto", "y", "z"):
        raise ValueError(f"up must be 'auto', 'y' or 'z', got {up!r}")
    if root_translation not in ("auto", "offset", "absolute"):
        raise ValueError(f"root_translation must be 'auto', 'offset' or 'absolute', got {root_translation!r}")
    preset, bone_joints, tips = resolve_mapping(bvh, mapping)
    joints = {b: bvh.index(j) for b, j in bone_joints.items()}
    unit_label, scale = detect_units(bvh, joints, units)
    if up == "auto":
        pos_file, _ = bvh.world_transforms(bvh.frames[:: max(1, bvh.num_frames // 100)])
        up = detect_up(pos_file, joints, bvh.source)
    if root_translation == "auto":
        root_translation = detect_root_translation(bvh, joints, up)
    data = _mapped_world(bvh, joints, tips, scale, up, root_translation)
    height = _stature_path(bvh, joints) * scale / 0.8
    if isinstance(skip_first_frame, str):
        if skip_first_frame != "auto":
            raise ValueError(f"skip_first_frame must be 'auto', True or False, got {skip_first_frame!r}")
        skip = detect_skip_first(data.positions, height)
    else:
        skip = bool(skip_first_frame)
    if skip:
        data = _drop_first(data)
    root, rotations, rig = canonical_motion(data, body_mass)
    meta = {
        "source": bvh.source, "preset": preset, "mapping": bone_joints, "tips": tips,
        "units": unit_label, "metres_per_unit": scale, "up": up, "root_translation": root_translation,
        "skipped_first_frame": skip, "frame_time": bvh.frame_time, "source_frames": bvh.num_frames,
        "fidelity": fidelity(rig.forward_kinematics(root, rotations), data.positions),
    }  # fmt: skip
    return MotionClip(
        name=name or Path(bvh.source).stem, fps=1.0 / bvh.frame_time, root_positions=root,
        rotations=rotations, rig=rig, meta=meta,
    )  # fmt: skip


def source_positions(bvh: BvhFile, meta: dict) -> np.ndarray:
    """``(T, 16, 3)`` metres, actnet axes: the mapped BVH joints' own world positions for a clip
    retargeted from ``bvh`` with ``meta`` (its decisions), frame for frame with the clip; for
    checking how closely the rig's forward kinematics follows the source skeleton."""
    joints = {b: bvh.index(j) for b, j in meta["mapping"].items()}
    data = _mapped_world(bvh, joints, {}, meta["metres_per_unit"], meta["up"], meta["root_translation"])
    return data.positions[1:] if meta["skipped_first_frame"] else data.positions


def _drop_first(data: Retargeted) -> Retargeted:
    return Retargeted(
        data.positions[1:], data.rotations[1:], {b: v[1:] for b, v in data.tips.items()},
        data.rest_positions, data.rest_rotations, data.rest_tips,
    )  # fmt: skip


def load_motion(
    path: str | Path,
    *,
    mapping: str | Path | dict = "auto",
    units: str | float = "auto",
    up: str = "auto",
    root_translation: str = "auto",
    skip_first_frame: bool | str = "auto",
    body_mass: float = 75.0,
) -> MotionClip:
    """Read the motion file at ``path`` (BVH, FBX, GLB or glTF) and retarget it onto actnet's rig.

    Args:
        mapping: ``"auto"`` (detect the naming convention), a preset name
            (``mixamo``, ``cmu``, ``cmu131``, ``cc3``, ``humanik``), a dict ``{bone: joint}`` or
            the path of a JSON file holding one, for all 16 rig bones.
        units: ``"auto"``, ``"m"``, ``"cm"``, ``"mm"``, ``"cmu"`` (0.056444 m), ``"inch"`` or metres
            per file unit.
        up: ``"auto"``, ``"y"`` or ``"z"``: the file's up axis in world space (after FK).
        root_translation: ``"auto"``, ``"offset"`` (root position = OFFSET + channels) or
            ``"absolute"`` (channels replace the OFFSET).
        skip_first_frame: ``"auto"`` drops a synthetic first frame (a T-pose far from the rest of
            the motion); ``True``/``False`` force it.
        body_mass: kilograms, for the rig's segment masses.

    Returns:
        The clip at the file's frame rate with its root motion and world heading kept;
        ``meta`` records the decisions taken.
    """
    bvh = read_motion_file(path)
    if Path(path).suffix.lower() != ".bvh" and root_translation == "absolute":
        raise ValueError(f"{path}: root_translation='absolute' is for BVH files; an FBX or glTF skeleton is read with its root's world position (leave it 'auto' or 'offset')")
    clip = retarget(
        bvh, mapping=mapping, units=units, up=up, root_translation=root_translation,
        skip_first_frame=skip_first_frame, body_mass=body_mass, name=Path(path).stem,
    )  # fmt: skip
    clip.meta["format"] = MOTION_SUFFIXES[Path(path).suffix.lower()]
    return clip


def load_bvh(path: str | Path, **options) -> MotionClip:
    """:func:`load_motion` for a BVH file whatever its suffix (options as there)."""
    bvh = read_bvh(path)
    return retarget(bvh, name=Path(path).stem, **options)
