"""A sampled node animation (glTF, FBX) as a :class:`~actnet.motion.bvh.BvhFile`.

Scene formats animate a tree of nodes, each with a rest transform (translation, rotation) and
per-frame local transforms; BVH rotates joints away from a rest pose whose rotations are all
zero. :func:`skeleton_to_bvh` rewrites one as the other without changing any joint's world
position: each joint's BVH frame is its node frame turned back by the node's world rest
rotation (so a BVH rest pose is the file's rest pose), its OFFSET is its rest translation seen
in the parent's turned-back frame, and its channels are ``Zrotation Xrotation Yrotation``
(plus position channels where a file animates a translation). Everything downstream of
reading (mapping presets, units, up axis, retargeting) then treats every format alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import transforms as tf
from .bvh import BvhFile

_ORDER = "ZXY"
_ROTATION_CHANNELS = ("Zrotation", "Xrotation", "Yrotation")
_POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")


class SceneImportError(ValueError):
    """A scene file holds no usable skeletal animation; the message names the file."""


@dataclass(frozen=True)
class NodeAnimation:
    """Local transforms of a tree of nodes, sampled at a fixed rate (file units and axes).

    Attributes:
        names: node names, parents before children, ``J`` of them.
        parents: ``(J,)`` index of each node's parent, ``-1`` for the root (one root).
        rest_translations: ``(J, 3)`` local translations in the rest pose.
        rest_rotations: ``(J, 4)`` local rotations ``(w, x, y, z)`` in the rest pose.
        translations: ``(F, J, 3)`` local translations per frame.
        rotations: ``(F, J, 4)`` local rotations per frame.
        frame_time: seconds between frames.
        root_transform: ``(position (3,), rotation (4,), uniform scale)`` of the root's parent
            in the file's world (a scene or armature node above the skeleton).
        source: file path, for messages.
    """

    names: tuple[str, ...]
    parents: np.ndarray
    rest_translations: np.ndarray
    rest_rotations: np.ndarray
    translations: np.ndarray
    rotations: np.ndarray
    frame_time: float
    root_transform: tuple[np.ndarray, np.ndarray, float]
    source: str


def _world_rotations(local: np.ndarray, parents: np.ndarray, root: np.ndarray) -> np.ndarray:
    """World rotations ``(..., J, 4)`` of local rotations ``(..., J, 4)`` under ``root (4,)``."""
    out = np.empty_like(local)
    for j, p in enumerate(parents):
        out[..., j, :] = tf.quat_mul(root if p < 0 else out[..., p, :], local[..., j, :])
    return out


def skeleton_to_bvh(anim: NodeAnimation) -> BvhFile:
    """The same motion as a BVH skeleton: every joint's world position is kept (file units,
    file axes, the root's parent transform applied), the root OFFSET is zero and its position
    channels hold its world position."""
    parents = np.asarray(anim.parents, dtype=int)
    if np.sum(parents < 0) != 1 or parents[0] >= 0:
        raise SceneImportError(f"{anim.source}: the skeleton must have exactly one root, listed first")
    for label, arr in (("translations", anim.translations), ("rotations", anim.rotations)):
        bad = ~np.isfinite(arr).reshape(len(arr), -1).all(axis=1)
        if bad.any():
            raise SceneImportError(f"{anim.source}: non-finite {label} at frame {int(np.argmax(bad))}")
    pos0, rot0, scale = anim.root_transform
    rest_world = _world_rotations(anim.rest_rotations, parents, rot0)
    world = _world_rotations(anim.rotations, parents, rot0)
    # BVH rotations: world rotation relative to the rest pose, made local to the parent's.
    turned = tf.quat_mul(world, tf.quat_conj(rest_world)[None])
    local = turned.copy()
    local[:, 1:] = tf.quat_mul(tf.quat_conj(turned[:, parents[1:]]), turned[:, 1:])
    offsets = np.zeros((len(parents), 3))
    offsets[1:] = scale * tf.quat_rotate(rest_world[parents[1:]], anim.rest_translations[1:])
    moved = scale * tf.quat_rotate(rest_world[None, parents[1:]], anim.translations[:, 1:]) - offsets[1:]
    animated = np.abs(moved).max(axis=0).max(axis=-1) > 1e-6 * max(float(np.abs(offsets).max()), 1e-9)
    root_pos = pos0 + scale * tf.quat_rotate(rot0, anim.translations[:, 0])
    channels, columns = [], []
    for j in range(len(parents)):
        names = _ROTATION_CHANNELS
        if j == 0 or animated[j - 1]:
            names = _POSITION_CHANNELS + _ROTATION_CHANNELS
            columns.append(root_pos if j == 0 else moved[:, j - 1])
        channels.append(names)
        columns.append(np.degrees(tf.quat_to_euler(local[:, j], _ORDER)))
    return BvhFile(
        names=tuple(anim.names), parents=parents, offsets=offsets, channels=tuple(channels),
        end_sites=tuple(None for _ in parents), frame_time=float(anim.frame_time),
        frames=np.concatenate(columns, axis=1), source=anim.source,
    )  # fmt: skip


def subtree(parents: list[int], root: int) -> list[int]:
    """``root`` and its descendants, parents before children (indices into ``parents``)."""
    children: dict[int, list[int]] = {}
    for j, p in enumerate(parents):
        children.setdefault(p, []).append(j)
    out, stack = [], [root]
    while stack:
        j = stack.pop()
        out.append(j)
        stack.extend(reversed(children.get(j, [])))
    return out


def unique_names(names: list[str | None]) -> list[str]:
    """Node names with blanks filled (``node7``) and repeats numbered (``Hips.1``)."""
    seen: dict[str, int] = {}
    out = []
    for i, n in enumerate(names):
        n = n or f"node{i}"
        k = seen.get(n, 0)
        seen[n] = k + 1
        out.append(n if k == 0 else f"{n}.{k}")
    return out
