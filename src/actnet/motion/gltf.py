"""Reading skeletal animation from glTF 2.0 files (``.glb``, ``.gltf``) with pygltflib.

The skeleton is the joints of the skin the first animation moves most when the file has
skins, else the tree of nodes that animation moves; its root's ancestors (an armature or scene
node, not animated) give a fixed parent transform. Channels are sampled at the animation's own
key spacing (the smallest gap between keys of the skeleton's channels): LINEAR keys are
interpolated (rotations by slerp), STEP keys held, CUBICSPLINE keys taken at their values and
interpolated linearly between them (the tangents are dropped). Skeleton nodes must not scale.
glTF is metres, y up, quaternions ``(x, y, z, w)``; the result is a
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


def _buffers(gltf, path: Path) -> list[bytes]:
    """The bytes of every buffer: the GLB's own chunk, a data URI or a file beside ``path``."""
    from urllib.parse import unquote

    out = []
    for i, b in enumerate(gltf.buffers):
        try:
            if b.uri is None:
                out.append(gltf.binary_blob() or b"")
            elif b.uri.startswith("data:"):
                out.append(gltf.get_data_from_buffer_uri(b.uri))
            else:
                out.append((path.parent / unquote(b.uri)).read_bytes())
        except (OSError, ValueError) as exc:
            raise SceneImportError(f"{path}: buffer {i} ({b.uri or 'GLB chunk'}) cannot be read ({exc})") from None
    return out


def _accessor(gltf, buffers: list[bytes], index: int, source: str = "") -> np.ndarray:
    """``(count, components)`` float64 values of accessor ``index`` (normalised integers scaled)."""
    acc = gltf.accessors[index]
    if acc.bufferView is None or acc.sparse is not None or acc.componentType not in _DTYPES or acc.type not in _COMPONENTS:
        raise SceneImportError(f"{source}: accessor {index}: sparse, empty or of an unknown type; actnet reads plain accessors")
    view = gltf.bufferViews[acc.bufferView]
    dtype = np.dtype(_DTYPES[acc.componentType])
    width = _COMPONENTS[acc.type]
    stride = view.byteStride or dtype.itemsize * width
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    blob = buffers[view.buffer] if 0 <= view.buffer < len(buffers) else b""
    need = stride * (acc.count - 1) + dtype.itemsize * width if acc.count else 0
    if acc.count < 1 or start + need > len(blob):
        raise SceneImportError(f"{source}: accessor {index}: {acc.count} values at byte {start} do not fit buffer {view.buffer} ({len(blob)} bytes)")
    raw = np.frombuffer(blob, dtype=np.uint8, count=need, offset=start)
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
    members = set(max(gltf.skins, key=lambda s: len(animated & set(s.joints))).joints) if gltf.skins else animated
    if not members:
        raise SceneImportError(f"{source}: no skin and no animated node: nothing to read as a skeleton")
    parents = [parent_of.get(i, -1) for i in range(len(gltf.nodes))]
    roots = [j for j in members if not any(a in members for a in _ancestors(parent_of, j))]
    root = max(roots, key=lambda r: len(subtree(parents, r)))
    return root, subtree(parents, root)


def _ancestors(parent_of: dict[int, int], j: int) -> list[int]:
    out = []
    while j in parent_of:
        j = parent_of[j]
        out.append(j)
    return out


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


def _check_static_and_unscaled(gltf, anim, nodes: list[int], ancestors: list[int], buffers: list[bytes], source: str) -> None:
    """Refuse what the reader does not follow: an animated node above the skeleton (its motion
    would be lost) and a skeleton node that scales (its children would be misplaced)."""
    for c in anim.channels:
        if c.target.node in ancestors and c.target.path in ("translation", "rotation", "scale"):
            raise SceneImportError(f"{source}: node {gltf.nodes[c.target.node].name!r} above the skeleton is animated ({c.target.path}); bake its motion into the skeleton's root")
        if c.target.node in nodes and c.target.path == "scale":
            values = _accessor(gltf, buffers, anim.samplers[c.sampler].output, source)
            if np.abs(values - 1.0).max() > 1e-4:
                raise SceneImportError(f"{source}: skeleton node {gltf.nodes[c.target.node].name!r} scales (animated scale up to {np.abs(values).max():.4g}); actnet reads unscaled skeletons")
    for n in nodes:
        scale = _node_rest(gltf.nodes[n])[2]
        if np.abs(scale - 1.0).max() > 1e-4:
            raise SceneImportError(f"{source}: skeleton node {gltf.nodes[n].name!r} has scale {scale.tolist()}; actnet reads unscaled skeletons")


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
    buffers = _buffers(gltf, path)
    anim = gltf.animations[0]
    moving = [c for c in anim.channels if c.target.node is not None and c.target.path in ("translation", "rotation")]
    root, nodes = _skeleton_nodes(gltf, {c.target.node for c in moving}, str(path))
    parent_of = {c: i for i, n in enumerate(gltf.nodes) for c in (n.children or [])}
    _check_static_and_unscaled(gltf, anim, nodes, _ancestors(parent_of, root), buffers, str(path))
    index = {n: i for i, n in enumerate(nodes)}
    channels = [c for c in moving if c.target.node in index]
    keys = [_accessor(gltf, buffers, anim.samplers[c.sampler].input, str(path))[:, 0] for c in channels]
    gaps = np.concatenate([np.diff(k) for k in keys]) if keys else np.zeros(0)
    gaps = gaps[gaps > 1e-6]
    if not len(gaps):
        raise SceneImportError(f"{path}: the animation moves the skeleton at fewer than two distinct times")
    frame_time = max(float(gaps.min()), 1e-3)
    start, end = min(k[0] for k in keys), max(k[-1] for k in keys)
    count = int(round((end - start) / frame_time)) + 1
    if count > 1_000_000:
        raise SceneImportError(f"{path}: {count} frames of {frame_time:g} s: keys too dense or the animation too long")
    at = start + frame_time * np.arange(count)
    rest = [_node_rest(gltf.nodes[n]) for n in nodes]
    rest_t = np.array([r[0] for r in rest])
    rest_r = np.array([r[1] for r in rest])
    trans = np.broadcast_to(rest_t, (len(at),) + rest_t.shape).copy()
    rots = np.broadcast_to(rest_r, (len(at),) + rest_r.shape).copy()
    for c, times in zip(channels, keys):
        sampler = anim.samplers[c.sampler]
        values = _accessor(gltf, buffers, sampler.output, str(path))
        rotation = c.target.path == "rotation"
        if rotation:
            values = tf.quat_positive(values[:, [3, 0, 1, 2]])
        got = _sample(times, values, sampler.interpolation or "LINEAR", at, rotation)
        (rots if rotation else trans)[:, index[c.target.node]] = got
    parents = np.array([-1 if n == root else index[parent_of[n]] for n in nodes])
    return NodeAnimation(
        names=tuple(unique_names([gltf.nodes[n].name for n in nodes])), parents=parents,
        rest_translations=rest_t, rest_rotations=rest_r, translations=trans,
        rotations=tf.normalize(rots), frame_time=frame_time,
        root_transform=_parent_transform(gltf, parent_of, root, str(path)), source=str(path),
    )  # fmt: skip
