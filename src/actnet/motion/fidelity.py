"""How faithfully a retargeted clip keeps its source's geometry.

Two measures, both in millimetres: the *residual* of each rig joint (its distance from the
source joint it stands for, frame by frame) and the *distance error* of the pairwise distances
among the 14 joints a user sees (hips, head, shoulders, elbows, wrists, hips of the legs, knees,
ankles): rigid motions of the whole body do not change it, so it compares a clip with any
independent forward kinematics of the same file whatever its axes, units or root convention.
"""

from __future__ import annotations

import numpy as np

from ..rig import BONE_INDEX, BONES, MIRROR

#: The rig joints whose pairwise distances are compared (the Spine and Chest joints stand for
#: different source joints in different skeletons; Hands and Feet joints are wrists and ankles).
MEASURED_JOINTS: tuple[str, ...] = (
    "Hips", "Head", "LeftArm", "RightArm", "LeftForeArm", "RightForeArm", "LeftHand", "RightHand",
    "LeftUpLeg", "RightUpLeg", "LeftLeg", "RightLeg", "LeftFoot", "RightFoot",
)  # fmt: skip
_MEASURED = [BONE_INDEX[b] for b in MEASURED_JOINTS]
_PAIRS = np.triu_indices(len(MEASURED_JOINTS), 1)


def pairwise_distances(positions: np.ndarray) -> np.ndarray:
    """``(F, 91)`` metres: distances between every pair of :data:`MEASURED_JOINTS`, from
    ``positions (F, J, 3)`` that hold them in rig order (``J = 16``) or in that order (``J = 14``)."""
    p = np.asarray(positions, dtype=np.float64)
    if p.shape[-2] == len(BONES):
        p = p[..., _MEASURED, :]
    d = np.linalg.norm(p[..., :, None, :] - p[..., None, :, :], axis=-1)
    return d[..., _PAIRS[0], _PAIRS[1]]


def distance_error_mm(positions: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``(F, 91)`` millimetres: how much each pairwise distance of ``positions`` differs from
    the same distance in ``reference`` (both as :func:`pairwise_distances` takes them)."""
    return 1000.0 * np.abs(pairwise_distances(positions) - pairwise_distances(reference))


def fidelity(positions: np.ndarray, source: np.ndarray) -> dict:
    """JSON-ready summary for rig joints ``positions (F, 16, 3)`` and the source's joints
    ``source (F, 16, 3)`` (metres, same frames and axes): per-joint residual ``mean`` and
    ``max`` (mm, by bone name) and the pairwise ``distance_error`` ``median``, ``p99``, ``max``."""
    residual = 1000.0 * np.linalg.norm(np.asarray(positions) - np.asarray(source), axis=-1)
    dist = distance_error_mm(positions, source)
    return {
        "residual_mm": {
            "mean": {b: round(float(v), 3) for b, v in zip(BONES, residual.mean(axis=0))},
            "max": {b: round(float(v), 3) for b, v in zip(BONES, residual.max(axis=0))},
        },
        "distance_error_mm": {
            "median": round(float(np.median(dist)), 3),
            "p99": round(float(np.percentile(dist, 99)), 3),
            "max": round(float(dist.max()), 3),
        },
    }


def clip_fidelity(clip) -> dict | None:
    """The fidelity a retargeted ``clip`` (:class:`~actnet.motion.clip.MotionClip`) recorded on
    import, with left and right joint names swapped for a mirror image; ``None`` for clips that
    were not imported (built-in ones)."""
    found = clip.meta.get("fidelity")
    if found is None or not clip.mirrored:
        return found
    swap = {b: BONES[m] for b, m in zip(BONES, MIRROR)}
    residual = {k: {swap[b]: v for b, v in found["residual_mm"][k].items()} for k in ("mean", "max")}
    return {**found, "residual_mm": {k: {b: residual[k][b] for b in BONES} for k in residual}}
