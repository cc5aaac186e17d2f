"""MotionClip: the 16 bones' world transforms over time, on a rig.

A clip's positions are always the rig's forward kinematics of its Hips trajectory and bone
rotations, so a groundtruth avatar playing it is a rigid, connected body (joint gaps 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .. import transforms as tf
from ..rig import MIRROR_POLAR, MIRROR_QUAT, NUM_BONES, Rig, mirror_bones


@dataclass(frozen=True, eq=False)
class MotionClip:
    """A motion on the 16-bone rig.

    Attributes:
        name: a label (file stem or built-in clip name).
        fps: frames per second of the samples.
        root_positions: ``(T, 3)`` metres, world frame (z up): the Hips joint.
        rotations: ``(T, 16, 4)`` unit quaternions ``(w, x, y, z)``, world frame, canonical
            bone frames (identity = the rig's T-pose).
        rig: the body the motion is played on.
        mirrored: whether this is the left/right mirror image of the source.
        meta: free-form provenance (source file, import options, ...).
    """

    name: str
    fps: float
    root_positions: np.ndarray
    rotations: np.ndarray
    rig: Rig = field(default_factory=Rig.default)
    mirrored: bool = False
    meta: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        root = np.asarray(self.root_positions, dtype=np.float64)
        rot = np.asarray(self.rotations, dtype=np.float64)
        if rot.ndim != 3 or rot.shape[1:] != (NUM_BONES, 4) or rot.shape[0] < 1:
            raise ValueError(f"clip {self.name!r}: rotations must have shape (T, 16, 4), got {rot.shape}")
        if root.shape != (rot.shape[0], 3):
            raise ValueError(f"clip {self.name!r}: root_positions must have shape ({rot.shape[0]}, 3), got {root.shape}")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"clip {self.name!r}: fps must be positive, got {self.fps}")
        for label, arr in (("root_positions", root), ("rotations", rot)):
            bad = ~np.isfinite(arr).reshape(arr.shape[0], -1).all(axis=1)
            if bad.any():
                raise ValueError(f"clip {self.name!r}: non-finite {label} at frame {int(np.argmax(bad))}")
        norms = np.linalg.norm(rot, axis=-1)
        if np.any(norms < 1e-6):
            frame = int(np.argmax((norms < 1e-6).any(axis=1)))
            raise ValueError(f"clip {self.name!r}: zero quaternion at frame {frame}")
        if np.any(np.abs(norms - 1.0) > 1e-12):
            rot = rot / norms[..., None]
        # Keep quaternion signs continuous over time (q and -q are one rotation).
        rot = _continuous_signs(rot)
        for arr in (root, rot):
            arr.setflags(write=False)
        object.__setattr__(self, "root_positions", root)
        object.__setattr__(self, "rotations", rot)
        object.__setattr__(self, "fps", float(self.fps))

    # ------------------------------------------------------------------ views
    @property
    def num_frames(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def duration(self) -> float:
        """Seconds from the first to one frame past the last sample (``T / fps``)."""
        return self.num_frames / self.fps

    @property
    def positions(self) -> np.ndarray:
        """``(T, 16, 3)`` metres, world frame: every bone's joint, by forward kinematics."""
        cached = self.__dict__.get("_positions")
        if cached is None:
            cached = self.rig.forward_kinematics(self.root_positions, self.rotations)
            cached.setflags(write=False)
            object.__setattr__(self, "_positions", cached)
        return cached

    @property
    def label(self) -> str:
        """Name with a ``(mirrored)`` suffix for mirror images."""
        return f"{self.name} (mirrored)" if self.mirrored else self.name

    def _replace(self, **changes) -> "MotionClip":
        fields = dict(
            name=self.name, fps=self.fps, root_positions=self.root_positions, rotations=self.rotations,
            rig=self.rig, mirrored=self.mirrored, meta=dict(self.meta),
        )  # fmt: skip
        fields.update(changes)
        return MotionClip(**fields)

    # ------------------------------------------------------------------ operations
    def resample(self, dt: float) -> "MotionClip":
        """The clip sampled every ``dt`` seconds from its first frame: linear interpolation of
        the root, slerp of rotations. Covers ``[0, duration - 1/fps]``."""
        if not dt > 0:
            raise ValueError(f"dt must be positive, got {dt}")
        last = (self.num_frames - 1) / self.fps
        n = int(np.floor(last / dt + 1e-9)) + 1
        times = np.arange(n) * dt
        x = times * self.fps
        i0 = np.minimum(np.floor(x).astype(int), self.num_frames - 1)
        i1 = np.minimum(i0 + 1, self.num_frames - 1)
        w = (x - i0)[:, None]
        root = (1.0 - w) * self.root_positions[i0] + w * self.root_positions[i1]
        rot = tf.slerp(self.rotations[i0], self.rotations[i1], np.broadcast_to(w, (n, NUM_BONES)))
        return self._replace(fps=1.0 / dt, root_positions=root, rotations=rot)

    def without_root_motion(self, window_seconds: float = 1.0) -> "MotionClip":
        """The clip played in place, as the thesis did: the horizontal travel of the root (the
        Hips trajectory averaged over ``window_seconds``, a centred moving average) is
        removed, so the body stays over the origin while the Hips keep their sway around it.
        Height and all rotations are kept. ``window_seconds = 0`` pins the Hips at x = y = 0."""
        root = self.root_positions.copy()
        root[:, :2] -= _travel(self.root_positions[:, :2], int(round(window_seconds * self.fps)))
        return self._replace(root_positions=root)

    def mirror(self) -> "MotionClip":
        """The left/right mirror image across the world x-z plane (y -> -y), with left and right
        bones swapped. Mirroring twice gives the original clip."""
        return self._replace(
            root_positions=self.root_positions * MIRROR_POLAR,
            rotations=mirror_bones(self.rotations, MIRROR_QUAT),
            rig=self.rig.mirrored(),
            mirrored=not self.mirrored,
        )

    def time_warped(self, factor: float) -> "MotionClip":
        """The same frames played ``factor`` times as fast (``factor > 1``: faster), named
        ``<name>@<factor>x``."""
        if not (np.isfinite(factor) and factor > 0):
            raise ValueError(f"a time-warp factor must be a positive number, got {factor}")
        return self._replace(fps=self.fps * factor, name=f"{self.name}@{factor:g}x")

    def renamed(self, name: str) -> "MotionClip":
        return self._replace(name=name)

    def with_rig(self, rig: Rig) -> "MotionClip":
        """The same Hips trajectory and rotations played on another body."""
        return self._replace(rig=rig)

    def slice(self, start: int = 0, stop: int | None = None) -> "MotionClip":
        """Frames ``[start, stop)``."""
        root = self.root_positions[start:stop]
        if len(root) == 0:
            raise ValueError(f"clip {self.name!r}: empty slice [{start}:{stop}] of {self.num_frames} frames")
        out = self._replace(root_positions=root, rotations=self.rotations[start:stop])
        cached = self.__dict__.get("_positions")
        if cached is not None:
            object.__setattr__(out, "_positions", cached[start:stop])
        return out

    def first_seconds(self, seconds: float) -> "MotionClip":
        """At most the first ``seconds`` of the clip (at least one frame)."""
        return self.slice(0, max(1, int(round(seconds * self.fps))))


def concatenate(clips: list[MotionClip], blend_seconds: float = 0.0, name: str | None = None) -> MotionClip:
    """Play ``clips`` one after another on the first clip's rig and frame rate.

    Every clip must have the same fps (resample first). With ``blend_seconds > 0`` a
    transition of that length is inserted between clips: the root is interpolated linearly
    and rotations by slerp (smooth-step timing) from the last pose of one clip to the first
    pose of the next, so the sequence has no jumps.
    """
    if not clips:
        raise ValueError("concatenate needs at least one clip")
    fps = clips[0].fps
    for c in clips:
        if abs(c.fps - fps) > 1e-6 * fps:
            raise ValueError(f"clip {c.name!r} has fps {c.fps}, expected {fps}: resample first")
    n_blend = int(round(blend_seconds * fps))
    roots, rots = [clips[0].root_positions], [clips[0].rotations]
    for c in clips[1:]:
        if n_blend > 0:
            s = (np.arange(1, n_blend + 1) / (n_blend + 1))
            s = s * s * (3.0 - 2.0 * s)
            a_root, b_root = roots[-1][-1], c.root_positions[0]
            roots.append((1 - s)[:, None] * a_root + s[:, None] * b_root)
            a_rot = np.broadcast_to(rots[-1][-1], (n_blend, NUM_BONES, 4))
            b_rot = np.broadcast_to(c.rotations[0], (n_blend, NUM_BONES, 4))
            rots.append(tf.slerp(a_rot, b_rot, np.broadcast_to(s[:, None], (n_blend, NUM_BONES))))
        roots.append(c.root_positions)
        rots.append(c.rotations)
    label = name or " + ".join(c.label for c in clips)
    return MotionClip(
        name=label, fps=fps, root_positions=np.concatenate(roots), rotations=np.concatenate(rots),
        rig=clips[0].rig, meta={"sequence": [c.label for c in clips], "blend_seconds": blend_seconds},
    )  # fmt: skip


def _travel(xy: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average ``(T, 2)`` of ``xy`` over ``window`` frames. The ends are padded
    by odd reflection, so a straight-line trajectory is reproduced exactly (no drift left)."""
    n = len(xy)
    window = min(window, n if n % 2 else n - 1)
    if window <= 1:
        return xy.copy()
    half = window // 2
    head = 2 * xy[0] - xy[half:0:-1]
    tail = 2 * xy[-1] - xy[-2 : -half - 2 : -1]
    padded = np.concatenate([head, xy, tail])
    kernel = np.ones(2 * half + 1) / (2 * half + 1)
    return np.stack([np.convolve(padded[:, i], kernel, mode="valid") for i in range(2)], axis=-1)


def _continuous_signs(rot: np.ndarray) -> np.ndarray:
    """Flip quaternion signs so consecutive frames have a non-negative dot product."""
    if rot.shape[0] < 2:
        return rot
    dots = np.sum(rot[1:] * rot[:-1], axis=-1)
    flips = np.cumsum(dots < 0.0, axis=0) % 2
    sign = np.concatenate([np.ones((1, rot.shape[1])), 1.0 - 2.0 * flips], axis=0)
    return rot * sign[..., None]
