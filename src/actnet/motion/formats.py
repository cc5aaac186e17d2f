"""Motion files actnet reads, by suffix, all turned into a :class:`~actnet.motion.bvh.BvhFile`.

BVH is parsed directly; FBX (ufbx) and glTF / GLB (pygltflib) are read as node animations and
rewritten as BVH skeletons (:mod:`actnet.motion.skeleton`), so every format goes through the
same mapping presets, unit and axis detection and retargeting.
"""

from __future__ import annotations

from pathlib import Path

from .bvh import BvhFile, read_bvh

#: Suffix -> format name, for the files a clip argument or a folder may hold.
MOTION_SUFFIXES: dict[str, str] = {".bvh": "BVH", ".fbx": "FBX", ".glb": "glTF (binary)", ".gltf": "glTF"}


def is_motion_file(path: str | Path) -> bool:
    """Whether ``path`` has the suffix of a motion file actnet reads (any case)."""
    return Path(path).suffix.lower() in MOTION_SUFFIXES


def motion_files(folder: str | Path) -> list[Path]:
    """The motion files directly in ``folder``, sorted by name."""
    return sorted(p for p in Path(folder).iterdir() if p.is_file() and is_motion_file(p))


def read_motion_file(path: str | Path) -> BvhFile:
    """The skeleton and animation in the file at ``path`` (BVH, FBX, GLB or glTF)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".bvh":
        return read_bvh(path)
    if suffix == ".fbx":
        from .fbx import read_fbx
        from .skeleton import skeleton_to_bvh

        return skeleton_to_bvh(read_fbx(path))
    if suffix in (".glb", ".gltf"):
        from .gltf import read_gltf
        from .skeleton import skeleton_to_bvh

        return skeleton_to_bvh(read_gltf(path))
    raise ValueError(f"{path}: not a motion file actnet reads ({', '.join(MOTION_SUFFIXES)})")
