"""Finding clips by name: built-in procedural clips, bundled CMU clips, BVH files, folders."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from .clip import MotionClip


@dataclass(frozen=True)
class BvhOptions:
    """How to read BVH files (see :func:`actnet.motion.retarget.load_bvh`); ``body_mass`` (kg) also
    sizes the default body of the built-in clips."""

    mapping: str = "auto"
    units: str = "auto"
    up: str = "auto"
    root_translation: str = "auto"
    skip_first_frame: str | bool = "auto"
    body_mass: float = 75.0
    extra: dict = field(default_factory=dict)

    def given(self) -> list[str]:
        """The reading options set to something else than their default (``body_mass`` is not
        one: it sizes built-in clips too)."""
        default = BvhOptions()
        return [name for name in ("mapping", "units", "up", "root_translation", "skip_first_frame") if getattr(self, name) != getattr(default, name)]

    def kwargs(self) -> dict:
        return dict(
            mapping=self.mapping, units=self.units, up=self.up, root_translation=self.root_translation,
            skip_first_frame=self.skip_first_frame, body_mass=self.body_mass, **self.extra,
        )  # fmt: skip


def builtin_names() -> list[str]:
    """Names of the built-in procedural clips."""
    from .procedural import BUILTIN_CLIPS

    return list(BUILTIN_CLIPS)


def bundled_clips() -> dict[str, Path]:
    """Bundled BVH clips shipped with the package, by file stem."""
    from .bvh import bundled_clip_paths

    return {p.stem: p for p in bundled_clip_paths()}


def resolve_clip_paths(spec: str) -> list[str | Path]:
    """Expand one clip spec into built-in names and BVH paths.

    ``spec`` is a built-in clip name, a bundled clip stem (e.g. ``02_01``), a motion file
    (``.bvh``, ``.fbx``, ``.glb``, ``.gltf``), or a folder (its motion files, sorted). Raises
    ``ValueError`` listing what is available.
    """
    from .formats import MOTION_SUFFIXES, is_motion_file, motion_files

    if spec in builtin_names():
        return [spec]
    bundled = bundled_clips()
    if spec in bundled:
        return [bundled[spec]]
    path = Path(spec)
    if path.is_dir():
        files = motion_files(path)
        if not files:
            raise ValueError(f"folder {path} holds no motion files ({', '.join(MOTION_SUFFIXES)})")
        return files
    if path.is_file():
        if not is_motion_file(path):
            raise ValueError(f"{path}: not a motion file ({', '.join(MOTION_SUFFIXES)})")
        return [path]
    raise ValueError(
        f"unknown clip {spec!r}: not a built-in clip ({', '.join(builtin_names())}), "
        f"a bundled clip ({', '.join(bundled)}), a motion file ({', '.join(MOTION_SUFFIXES)}) or a folder"
    )


def load_clip(spec: str | Path, bvh: BvhOptions = BvhOptions()) -> MotionClip:
    """Load one clip: a built-in name or a motion file's path (native frame rate, root motion kept)."""
    if isinstance(spec, str) and spec in builtin_names():
        from ..rig import Rig
        from .procedural import builtin_clip

        return builtin_clip(spec, rig=Rig.default(body_mass=bvh.body_mass))
    from .retarget import load_motion

    return load_motion(Path(spec), **bvh.kwargs())


def load_clips(specs: list[str], bvh: BvhOptions = BvhOptions(), warn: Callable[[str], None] | None = None) -> list[MotionClip]:
    """Load every clip that ``specs`` name (folders expand to their motion files). ``warn`` is
    told when reading options were given but no clip is a file (they change nothing)."""
    paths = [p for spec in specs for p in resolve_clip_paths(spec)]
    if warn is not None and bvh.given() and all(isinstance(p, str) for p in paths):
        options = ", ".join("--" + name.replace("_", "-") for name in bvh.given())
        warn(f"{options} read BVH files; {', '.join(map(str, paths))} {'is a built-in clip' if len(paths) == 1 else 'are built-in clips'}, so {'it changes' if len(bvh.given()) == 1 else 'they change'} nothing")
    return [load_clip(p, bvh) for p in paths]


def prepare(clip: MotionClip, dt: float = 0.02, in_place: bool = True, seconds: float | None = None) -> MotionClip:
    """Ready a clip for simulation: resample to ``dt``, optionally remove horizontal root
    motion (the thesis played clips in place) and cut to ``seconds``."""
    if seconds is not None and not seconds > 0:
        raise ValueError(f"seconds must be positive, got {seconds}")
    clip = clip.resample(dt)
    if in_place:
        clip = clip.without_root_motion()
    if seconds is not None:
        clip = clip.first_seconds(seconds)
    return clip
