"""Reading skeletal animation from glTF 2.0 files (``.glb``, ``.gltf``) with pygltflib.

The skeleton is the first skin's joints when the file has skins, else the tree of nodes the
first animation moves; its root's ancestors (an armature or scene node) give a fixed parent
transform. Channels are sampled at the animation's own key spacing (the median gap between
keys): LINEAR keys are interpolated (rotations by slerp), STEP keys held, CUBICSPLINE keys
read at their values. glTF is metres, y up, quaternions ``(x, y, z, w)``; the result is a
:class:`~actnet.motion.skeleton.NodeAnimation` in file axes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import transforms as tf
from .skeleton import NodeAnimation, SceneImportError, subtree, unique_names

_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}
_DTYPES = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_NORMALISE = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}


def _accessor(gltf, blob: bytes, index: int) -> np.ndarray:
    """``(count, components)`` float64 values of accessor ``index`` (normalised integers scaled)."""
    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    dtype = np.dtype(_DTYPES[acc.componentType])
    width = _COMPONENTS[acc.type]
    stride = view.byteStride or dtype.itemsize * width
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    raw = np.frombuffer(blob, dtype=np.uint8, count=stride * (acc.count - 1) + dtype.itemsize * width, offset=start)
    rows = np.lib.stride_tricks.as_strided(raw, shape=(acc.count, dtype.itemsize * width), strides=(stride, 1))
    values = np.ascontiguousarray(rows).view(dtype).reshape(acc.count, width).astype(np.float64)
    if acc.normalized and acc.componentType in _NORMALISE:
        values = np.maximum(values / _NORMALISE[acc.componentType], -1.0)
    return values


def _node_rest(node) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Translation, rotation ``(w, x, y, z)`` and scale of a node's own transform."""
    if node.matrix is not None and any(abs(v - i) > 1e-12 for v, i in zip(node.matrix, np.eye(4).ravel())):
        m = np.asarray(node.matrix, dtype=np.float64).reshape(4, 4).T  # column-major
        scale = np.linalg.norm(m[:3, :3], axis=0)
        return m[:3, 3], tf.matrix_to_quat(m[:3, :3] / scale), scale
    t = np.asarray(node.translation if node.translation is not None else (0, 0, 0), dtype=np.float64)
    x, y, z, w = node.rotation if node.rotation is not None else (0, 0, 0, 1)
    s = np.asarray(node.scale if node.scale is not None else (1, 1, 1), dtype=np.float64)
    return t, tf.normalize(np.array([w, x, y, z], dtype=np.float64)), s


def _sample(times: np.ndarray, values: np.ndarray, mode: str, at: np.ndarray, rotation: bool) -> np.ndarray:
    """Channel values at times ``at`` from keys ``times (K,)``, ``values (K, C)``."""
    if mode == "CUBICSPLINE":
        values = values[1::3]  # (in-tangent, value, out-tangent) per key
    k = np.clip(np.searchsorted(times, at, side="right") - 1, 0, len(times) - 1)
    if mode == "STEP" or len(times) == 1:
        return values[k]
    k = np.minimum(k, len(times) - 2)
    u = np.clip((at - times[k]) / np.maximum(times[k + 1] - times[k], 1e-12), 0.0, 1.0)
    if rotation:
        return tf.slerp(values[k], values[k + 1], u)
    return values[k] + u[:, None] * (values[k + 1] - values[k])


def _skeleton_nodes(gltf, animated: set[int], source: str) -> tuple[int, list[int]]:
    """(root node, its subtree) for the skin's joints or the animated nodes."""
    parent_of = {c: i for i, n in enumerate(gltf.nodes) for c in (n.children or [])}
    members = set(gltf.skins[0].joints) if gltf.skins else animated
    if not members:
        raise SceneImportError(f"{source}: no skin and no animated node: nothing to read as a skeleton")
    roots = [j for j in members if not any(a in members for a in _ancestors(parent_of, j))]
    root = max(roots, key=lambda r: len(subtree(_parent_list(gltf, parent_of), r)))
    return root, subtree(_parent_list(gltf, parent_of), root)


def _ancestors(parent_of: dict[int, int], j: int) -> list[int]:
    out = []
    while j in parent_of:
        j = parent_of[j]
        out.append(j)
    return out


def _parent_list(gltf, parent_of: dict[int, int]) -> list[int]:
    return [parent_of.get(i, -1) for i in range(len(gltf.nodes))]


def _parent_transform(gltf, parent_of: dict[int, int], root: int, source: str) -> tuple[np.ndarray, np.ndarray, float]:
    """World transform of the root's parent (uniform scale only)."""
    pos, rot, scale = np.zeros(3), tf.quat_identity(), 1.0
    for a in reversed(_ancestors(parent_of, root)):
        t, r, s = _node_rest(gltf.nodes[a])
        if np.ptp(s) > 1e-6 * np.max(np.abs(s)):
            raise SceneImportError(f"{source}: node {gltf.nodes[a].name!r} above the skeleton scales unevenly {s.tolist()}")
        pos = pos + scale * tf.quat_rotate(rot, t)
        rot, scale = tf.quat_mul(rot, r), scale * float(s[0])
    return pos, rot, scale


def read_gltf(path: str | Path) -> NodeAnimation:
    """The first animation of the glTF file at ``path`` on its skeleton (file units and axes)."""
    import pygltflib

    path = Path(path)
    try:
        gltf = pygltflib.GLTF2().load(str(path))
    except Exception as exc:  # pygltflib raises whatever its parser meets
        raise SceneImportError(f"{path}: not a readable glTF file ({type(exc).__name__}: {exc})") from None
    if gltf is None or not gltf.animations:
        raise SceneImportError(f"{path}: the file holds no animation")
    gltf.convert_buffers(pygltflib.BufferFormat.BINARYBLOB)
    blob = gltf.binary_blob() or b""
    anim = gltf.animations[0]
    channels = [c for c in anim.channels if c.target.node is not None and c.target.path in ("translation", "rotation")]
    root, nodes = _skeleton_nodes(gltf, {c.target.node for c in channels}, str(path))
    keys = [_accessor(gltf, blob, anim.samplers[c.sampler].input)[:, 0] for c in channels]
    longest = max(keys, key=len)
    if len(longest) < 2:
        raise SceneImportError(f"{path}: the animation has fewer than two keys")
    frame_time = float(np.median(np.diff(longest)))
    start, end = min(k[0] for k in keys), max(k[-1] for k in keys)
    at = start + frame_time * np.arange(int(round((end - start) / frame_time)) + 1)
    index = {n: i for i, n in enumerate(nodes)}
    rest = [_node_rest(gltf.nodes[n]) for n in nodes]
    rest_t = np.array([r[0] for r in rest])
    rest_r = np.array([r[1] for r in rest])
    trans = np.broadcast_to(rest_t, (len(at),) + rest_t.shape).copy()
    rots = np.broadcast_to(rest_r, (len(at),) + rest_r.shape).copy()
    for c, times in zip(channels, keys):
        if c.target.node not in index:
            continue
        sampler = anim.samplers[c.sampler]
        values = _accessor(gltf, blob, sampler.output)
        rotation = c.target.path == "rotation"
        if rotation:
            values = tf.quat_positive(values[:, [3, 0, 1, 2]])
        got = _sample(times, values, sampler.interpolation or "LINEAR", at, rotation)
        (rots if rotation else trans)[:, index[c.target.node]] = got
    parent_of = {c: i for i, n in enumerate(gltf.nodes) for c in (n.children or [])}
    parents = np.array([-1 if n == root else index[parent_of[n]] for n in nodes])
    return NodeAnimation(
        names=tuple(unique_names([gltf.nodes[n].name for n in nodes])), parents=parents,
        rest_translations=rest_t, rest_rotations=rest_r, translations=trans,
        rotations=tf.normalize(rots), frame_time=frame_time,
        root_transform=_parent_transform(gltf, parent_of, root, str(path)), source=str(path),
    )  # fmt: skip
