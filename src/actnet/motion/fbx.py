"""Reading skeletal animation from FBX files (binary or ASCII) with the ufbx bindings.

The skeleton is the largest tree of limb (bone) nodes; the nodes above its root (an armature,
the scene root with the file's unit scale) give a fixed parent transform. The first animation
stack is sampled at the file's frame rate from its first to its last time, each bone's local
transform evaluated by ufbx (pre- and post-rotations, pivots and rotation orders included).
The result is a :class:`~actnet.motion.skeleton.NodeAnimation` in the file's axes, in metres
by the file's own unit setting (``UnitScaleFactor``: centimetres for most tools).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import transforms as tf
from .skeleton import NodeAnimation, SceneImportError, subtree, unique_names


def _quat(q) -> np.ndarray:
    return np.array([q.w, q.x, q.y, q.z], dtype=np.float64)


def _vec(v) -> np.ndarray:
    return np.array([v.x, v.y, v.z], dtype=np.float64)


def _parent_transform(node, unit_m: float, source: str) -> tuple[np.ndarray, np.ndarray, float]:
    """World transform ``(position, rotation, uniform scale)`` of ``node`` (the root's parent),
    in metres: ``unit_m`` is the file's metres per unit."""
    if node is None:
        return np.zeros(3), tf.quat_identity(), unit_m
    m = node.node_to_world
    cols = np.array([_vec(m.c0), _vec(m.c1), _vec(m.c2)]).T
    scale = np.linalg.norm(cols, axis=0)
    if np.ptp(scale) > 1e-6 * scale.max():
        raise SceneImportError(f"{source}: node {node.name!r} above the skeleton scales unevenly {scale.tolist()}")
    return unit_m * _vec(m.c3), tf.matrix_to_quat(cols / scale), unit_m * float(scale[0])


def _check_static_parents(node, anim, times: np.ndarray, source: str) -> None:
    """Refuse an animated node above the skeleton: its motion would be lost."""
    while node is not None and not node.is_root:
        for t in (times[0], times[len(times) // 2], times[-1]):
            x, rest = node.evaluate_transform(anim, float(t)), node.local_transform
            moved = np.abs(_vec(x.translation) - _vec(rest.translation)).max() > 1e-6 * max(1.0, np.abs(_vec(rest.translation)).max())
            if moved or abs(abs(np.dot(_quat(x.rotation), _quat(rest.rotation))) - 1.0) > 1e-9:
                raise SceneImportError(f"{source}: node {node.name!r} above the skeleton is animated; bake its motion into the skeleton's root")
        node = node.parent


def read_fbx(path: str | Path) -> NodeAnimation:
    """The first animation stack of the FBX file at ``path`` on its skeleton."""
    import ufbx

    path = Path(path)
    try:
        scene = ufbx.load_file(str(path), ignore_geometry=True)
    except Exception as exc:  # ufbx raises its own error types
        raise SceneImportError(f"{path}: not a readable FBX file ({type(exc).__name__}: {exc})") from None
    nodes = [scene.nodes[i] for i in range(len(scene.nodes))]
    ids = {n.element_id: i for i, n in enumerate(nodes)}
    is_bone = [n.bone is not None for n in nodes]
    parents = [ids[n.parent.element_id] if n.parent is not None else -1 for n in nodes]
    roots = [i for i in range(len(nodes)) if is_bone[i] and not (parents[i] >= 0 and is_bone[parents[i]])]
    if not roots:
        raise SceneImportError(f"{path}: the file holds no skeleton (no bone nodes)")
    bone_parents = [p if is_bone[i] else -2 for i, p in enumerate(parents)]
    root = max(roots, key=lambda r: len(subtree(bone_parents, r)))
    members = subtree(bone_parents, root)
    if len(scene.anim_stacks) == 0:
        raise SceneImportError(f"{path}: the file holds no animation")
    stack = scene.anim_stacks[0]
    fps = float(scene.settings.frames_per_second)
    if not fps > 0:
        raise SceneImportError(f"{path}: the file states no frame rate")
    count = int(round((stack.time_end - stack.time_begin) * fps)) + 1
    if count < 2:
        raise SceneImportError(f"{path}: the animation ({stack.name!r}) is shorter than two frames")
    times = stack.time_begin + np.arange(count) / fps
    _check_static_parents(nodes[root].parent, stack.anim, times, str(path))
    trans = np.empty((count, len(members), 3))
    rots = np.empty((count, len(members), 4))
    for j, i in enumerate(members):
        node = nodes[i]
        for f, t in enumerate(times):
            x = node.evaluate_transform(stack.anim, float(t))
            trans[f, j], rots[f, j] = _vec(x.translation), _quat(x.rotation)
            if abs(x.scale.x - 1.0) > 1e-4 or abs(x.scale.y - 1.0) > 1e-4 or abs(x.scale.z - 1.0) > 1e-4:
                raise SceneImportError(f"{path}: bone {node.name!r} scales ({x.scale.x:.4g}, {x.scale.y:.4g}, {x.scale.z:.4g}) at {t:.3f} s; actnet reads unscaled skeletons")
    index = {i: j for j, i in enumerate(members)}
    unit_m = float(scene.settings.unit_meters) if scene.settings.unit_meters > 0 else 1.0
    rest = [nodes[i].local_transform for i in members]
    return NodeAnimation(
        names=tuple(unique_names([nodes[i].name for i in members])),
        parents=np.array([-1 if i == root else index[parents[i]] for i in members]),
        rest_translations=np.array([_vec(x.translation) for x in rest]),
        rest_rotations=tf.normalize(np.array([_quat(x.rotation) for x in rest])),
        translations=trans, rotations=tf.normalize(rots), frame_time=1.0 / fps,
        root_transform=_parent_transform(nodes[root].parent, unit_m, str(path)), source=str(path),
    )  # fmt: skip
