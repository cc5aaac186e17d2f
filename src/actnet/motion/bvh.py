"""BVH reading: our own parser and the forward kinematics of a BVH skeleton.

The parser reads the text as a stream of whitespace-separated tokens, so line endings (LF,
CRLF, CR, mixed), indentation (tabs, spaces, none) and where lines break do not matter;
line numbers are kept only to make error messages point at the problem. Everything here is
in the file's own units and axes; :mod:`actnet.motion.retarget` converts to actnet's world
frame and rig (:func:`actnet.motion.retarget.load_bvh`).

Channel semantics. Each joint's local rotation is the product of its rotation channels in the
order they are listed (intrinsic rotations: ``Zrotation Xrotation Yrotation`` means
``R = Rz @ Rx @ Ry``), angles in degrees. Position channels set the joint's local translation
according to ``root_translation``: ``"offset"`` adds them to the joint's OFFSET (CMU, CC3
files), ``"absolute"`` lets them replace the OFFSET on the axes they name (MASS files).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from .. import transforms as tf

__all__ = [
    "BvhFile",
    "BvhParseError",
    "bundled_clip_paths",
    "parse_bvh",
    "read_bvh",
]

_POSITION = {"xposition": 0, "yposition": 1, "zposition": 2}
_ROTATION = {"xrotation": "X", "yrotation": "Y", "zrotation": "Z"}
_TOKEN = re.compile(r"[{}]|[^\s{}]+")
TranslationMode = str  # "offset" | "absolute"


class BvhParseError(ValueError):
    """Malformed BVH text; the message names the source and the line."""


@dataclass(frozen=True, eq=False)
class BvhFile:
    """The contents of a BVH file, in file units and file axes.

    Attributes:
        names: joint names in hierarchy (depth-first) order, ``J`` of them.
        parents: ``(J,)`` index of each joint's parent, ``-1`` for roots; parents precede children.
        offsets: ``(J, 3)`` OFFSET of each joint relative to its parent, file units.
        channels: per joint, its channel names as written (e.g. ``("Zrotation", "Xrotation")``).
        end_sites: per joint, the ``(3,)`` OFFSET of its ``End Site`` or ``None``.
        frame_time: seconds per frame, exactly as written (``0.016667`` -> fps 59.9988).
        frames: ``(F, C)`` float64 channel values (degrees for rotations, file units for positions).
        source: file path or label used in messages.
    """

    names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray
    channels: tuple[tuple[str, ...], ...]
    end_sites: tuple[np.ndarray | None, ...]
    frame_time: float
    frames: np.ndarray
    source: str = "<string>"

    # ------------------------------------------------------------------ views
    @property
    def num_joints(self) -> int:
        return len(self.names)

    @property
    def num_frames(self) -> int:
        return int(self.frames.shape[0])

    @property
    def num_channels(self) -> int:
        return int(self.frames.shape[1])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    @property
    def channel_starts(self) -> np.ndarray:
        """``(J,)`` column in :attr:`frames` of each joint's first channel."""
        counts = np.array([len(c) for c in self.channels], dtype=int)
        return np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(int)

    def index(self, name: str) -> int:
        """Index of joint ``name``; raises ``KeyError`` listing the joints."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"{self.source}: no joint {name!r}; joints are {list(self.names)}") from None

    def children(self, j: int) -> list[int]:
        """Direct children of joint ``j``."""
        return [int(c) for c in np.flatnonzero(self.parents == j)]

    def channel_values(self, joint: int, channel: str, frames: np.ndarray | None = None) -> np.ndarray | None:
        """``(F,)`` values of one named channel of ``joint`` (``None`` if the joint lacks it)."""
        lowered = [c.lower() for c in self.channels[joint]]
        if channel.lower() not in lowered:
            return None
        col = self.channel_starts[joint] + lowered.index(channel.lower())
        data = self.frames if frames is None else frames
        return data[:, col]

    # ------------------------------------------------------------------ kinematics
    def local_transforms(
        self, frames: np.ndarray | None = None, root_translation: TranslationMode = "offset"
    ) -> tuple[np.ndarray, np.ndarray]:
        """Local translations ``(F, J, 3)`` (file units) and rotations ``(F, J, 4)`` of every
        joint relative to its parent, from channel values ``frames (F, C)`` (default: all frames)."""
        if root_translation not in ("offset", "absolute"):
            raise ValueError(f"root_translation must be 'offset' or 'absolute', got {root_translation!r}")
        data = self.frames if frames is None else np.atleast_2d(np.asarray(frames, dtype=np.float64))
        if data.shape[1] != self.num_channels:
            raise ValueError(f"frames must have {self.num_channels} columns, got {data.shape[1]}")
        n = data.shape[0]
        trans = np.broadcast_to(self.offsets, (n, self.num_joints, 3)).copy()
        rots = tf.quat_identity((n, self.num_joints))
        starts = self.channel_starts
        for j, chans in enumerate(self.channels):
            q = None
            for k, name in enumerate(chans):
                col = data[:, starts[j] + k]
                key = name.lower()
                if key in _ROTATION:
                    step = tf.axis_angle_quat(_ROTATION[key], np.radians(col))
                    q = step if q is None else tf.quat_mul(q, step)
                elif root_translation == "offset":
                    trans[:, j, _POSITION[key]] += col
                else:
                    trans[:, j, _POSITION[key]] = col
            if q is not None:
                rots[:, j] = q
        return trans, rots

    def world_transforms(
        self, frames: np.ndarray | None = None, root_translation: TranslationMode = "offset"
    ) -> tuple[np.ndarray, np.ndarray]:
        """Forward kinematics: world positions ``(F, J, 3)`` (file units, file axes) and world
        rotations ``(F, J, 4)`` of every joint, from ``frames (F, C)`` (default: all frames)."""
        trans, local = self.local_transforms(frames, root_translation)
        return self._chain(trans, local)

    def rest_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World positions ``(J, 3)`` and rotations ``(J, 4)`` with every channel zero (OFFSETs kept)."""
        pos, rot = self.world_transforms(np.zeros((1, self.num_channels)), "offset")
        return pos[0], rot[0]

    def end_site_positions(self, positions: np.ndarray, rotations: np.ndarray) -> np.ndarray:
        """World positions ``(..., J, 3)`` of each joint's End Site (NaN where it has none),
        from world transforms ``(..., J, 3)`` / ``(..., J, 4)``."""
        ends = np.array([np.full(3, np.nan) if e is None else e for e in self.end_sites])
        return positions + tf.quat_rotate(rotations, np.broadcast_to(ends, positions.shape))

    def _chain(self, trans: np.ndarray, local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos = np.empty_like(trans)
        rot = np.empty_like(local)
        for j, p in enumerate(self.parents):
            if p < 0:
                pos[:, j], rot[:, j] = trans[:, j], local[:, j]
            else:
                pos[:, j] = pos[:, p] + tf.quat_rotate(rot[:, p], trans[:, j])
                rot[:, j] = tf.quat_mul(rot[:, p], local[:, j])
        return pos, rot


# ---------------------------------------------------------------------- parsing
class _Tokens:
    """Token stream with line numbers over the header part of a BVH text."""

    def __init__(self, lines: list[str], source: str) -> None:
        self.lines = lines
        self.source = source
        self.line_no = 0  # index of the next line to tokenise
        self.buf: list[tuple[str, int]] = []
        self.pos = 0

    def _fill(self) -> bool:
        while self.pos >= len(self.buf):
            if self.line_no >= len(self.lines):
                return False
            line = self.lines[self.line_no]
            self.line_no += 1
            self.buf = [(m.group(), self.line_no) for m in _TOKEN.finditer(line)]
            self.pos = 0
        return True

    def peek(self) -> str | None:
        return self.buf[self.pos][0] if self._fill() else None

    @property
    def line(self) -> int:
        """Line of the next token (or the last line at the end of the text)."""
        return self.buf[self.pos][1] if self._fill() else len(self.lines)

    def next(self, what: str) -> str:
        if not self._fill():
            self.fail(f"unexpected end of file, expected {what}")
        tok = self.buf[self.pos][0]
        self.pos += 1
        return tok

    def expect(self, word: str) -> None:
        line = self.line
        tok = self.next(repr(word))
        if tok.upper() != word.upper():
            self.fail(f"expected {word!r}, found {tok!r}", line)

    def number(self, what: str, kind: type = float) -> float:
        line = self.line
        tok = self.next(what)
        try:
            value = kind(tok)
        except ValueError:
            self.fail(f"expected {what}, found {tok!r}", line)
        if not math.isfinite(value):
            self.fail(f"non-finite value {tok!r} for {what}", line)
        return value

    def rest(self) -> tuple[list[str], int]:
        """The unread tokens of the current line and the index of the line after it."""
        left = [t for t, _ in self.buf[self.pos:]] if self.pos < len(self.buf) else []
        return left, self.line_no

    def fail(self, message: str, line: int | None = None) -> None:
        raise BvhParseError(f"{self.source}:{self.line if line is None else line}: {message}")


@dataclass
class _Skeleton:
    names: list[str]
    parents: list[int]
    offsets: list[list[float]]
    channels: list[tuple[str, ...]]
    end_sites: list[np.ndarray | None]


def parse_bvh(text: str, source: str = "<string>") -> BvhFile:
    """Parse BVH ``text``; ``source`` names it in error messages. Raises :class:`BvhParseError`."""
    lines = text.splitlines()
    toks = _Tokens(lines, source)
    toks.expect("HIERARCHY")
    skel = _Skeleton([], [], [], [], [])
    while toks.peek() is not None and toks.peek().upper() == "ROOT":
        toks.next("ROOT")
        _parse_joint(toks, skel, parent=-1)
    if not skel.names:
        toks.fail("expected ROOT")
    if toks.peek() is None:
        toks.fail("missing MOTION section")
    if toks.peek() == "}":
        toks.fail("unbalanced braces: extra '}' after the hierarchy")
    if toks.peek().upper() != "MOTION":
        toks.fail(f"expected MOTION (or another ROOT), found {toks.peek()!r}")
    toks.next("MOTION")
    n_frames, frame_time = _parse_motion_header(toks)
    n_channels = sum(len(c) for c in skel.channels)
    frames = _parse_frames(toks, n_frames, n_channels, source)
    return BvhFile(
        names=tuple(skel.names),
        parents=np.asarray(skel.parents, dtype=int),
        offsets=np.asarray(skel.offsets, dtype=np.float64).reshape(-1, 3),
        channels=tuple(skel.channels),
        end_sites=tuple(skel.end_sites),
        frame_time=frame_time,
        frames=frames,
        source=source,
    )


def read_bvh(path: str | Path) -> BvhFile:
    """Read and parse the BVH file at ``path`` (any line endings; UTF-8, Latin-1 tolerated)."""
    path = Path(path)
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    return parse_bvh(text, source=str(path))


def _parse_joint(toks: _Tokens, skel: _Skeleton, parent: int) -> None:
    """Parse ``name { OFFSET ... CHANNELS ... children }`` after ROOT/JOINT."""
    line = toks.line
    name_parts = []
    while toks.peek() not in (None, "{"):
        name_parts.append(toks.next("joint name"))
    if not name_parts:
        toks.fail("joint without a name", line)
    name = " ".join(name_parts)
    if name in skel.names:
        toks.fail(f"duplicate joint name {name!r}", line)
    toks.expect("{")
    index = len(skel.names)
    skel.names.append(name)
    skel.parents.append(parent)
    skel.end_sites.append(None)
    toks.expect("OFFSET")
    skel.offsets.append([toks.number(f"OFFSET value of {name!r}") for _ in range(3)])
    chans: tuple[str, ...] = ()
    if toks.peek() is not None and toks.peek().upper() == "CHANNELS":
        chans = _parse_channels(toks, name)
    skel.channels.append(chans)
    while True:
        line = toks.line
        tok = toks.next(f"'}}' closing joint {name!r}")
        key = tok.upper()
        if tok == "}":
            return
        if key == "JOINT":
            _parse_joint(toks, skel, parent=index)
        elif key == "END":
            _parse_end_site(toks, skel, index, line)
        elif key in ("ROOT", "MOTION", "HIERARCHY"):
            toks.fail(f"unbalanced braces: {tok!r} inside joint {name!r} (missing '}}')", line)
        else:
            toks.fail(f"unexpected {tok!r} in joint {name!r}", line)


def _parse_channels(toks: _Tokens, name: str) -> tuple[str, ...]:
    toks.next("CHANNELS")
    count = int(toks.number(f"channel count of {name!r}", int))
    if count < 0:
        toks.fail(f"negative channel count {count} for joint {name!r}")
    chans = []
    for _ in range(count):
        line = toks.line
        ch = toks.next(f"channel name of {name!r}")
        if ch.lower() not in _POSITION and ch.lower() not in _ROTATION:
            toks.fail(f"joint {name!r}: unknown channel {ch!r} (CHANNELS {count} lists fewer names?)", line)
        chans.append(ch)
    return tuple(chans)


def _parse_end_site(toks: _Tokens, skel: _Skeleton, joint: int, line: int) -> None:
    toks.expect("Site")
    if skel.end_sites[joint] is not None:
        toks.fail(f"joint {skel.names[joint]!r} has a second End Site", line)
    toks.expect("{")
    toks.expect("OFFSET")
    skel.end_sites[joint] = np.array([toks.number("End Site OFFSET value") for _ in range(3)])
    toks.expect("}")


def _label(toks: _Tokens, word: str, shown: str, before: str) -> None:
    """The label ``word`` (any case) followed by a colon, attached or separate."""
    line = toks.line
    tok = toks.next(shown)
    if tok.rstrip(":").upper() != word:
        toks.fail(f"expected {shown}, found '{before}{tok}'", line)
    if not tok.endswith(":"):
        toks.expect(":")


def _parse_motion_header(toks: _Tokens) -> tuple[int, float]:
    """``Frames: N`` and ``Frame Time: dt``, colons attached or separate."""
    _label(toks, "FRAMES", "'Frames:'", "")
    n_frames = int(toks.number("frame count", int))
    if n_frames < 0:
        toks.fail(f"negative frame count {n_frames}")
    toks.expect("Frame")
    _label(toks, "TIME", "'Frame Time:'", "Frame ")
    line = toks.line
    frame_time = toks.number("frame time (seconds)")
    if not (np.isfinite(frame_time) and frame_time > 0):
        toks.fail(f"frame time must be positive, got {frame_time}", line)
    return n_frames, frame_time


def _parse_frames(toks: _Tokens, n_frames: int, n_channels: int, source: str) -> np.ndarray:
    """The ``(F, C)`` motion data after the header: a token stream (rows may wrap lines)."""
    first, next_line = toks.rest()
    body = toks.lines[next_line:]
    values = first + " ".join(body).split()
    try:
        data = np.array(values, dtype=np.float64)
    except ValueError:
        _fail_non_numeric(first, body, next_line, source)
    if not np.isfinite(data).all():
        _fail_non_finite(first, body, next_line, source)
    if n_channels == 0:
        if data.size:
            raise BvhParseError(f"{source}: the skeleton has no channels but the MOTION section has values")
        return np.zeros((n_frames, 0))
    if data.size == n_frames * n_channels:
        return data.reshape(n_frames, n_channels)
    _fail_count(first, body, next_line, n_frames, n_channels, data.size, source)
    raise AssertionError  # unreachable


def _fail_non_numeric(first: list[str], body: list[str], next_line: int, source: str) -> None:
    for offset, toks in enumerate([first] + [ln.split() for ln in body]):
        for t in toks:
            try:
                float(t)
            except ValueError:
                line = next_line + offset
                raise BvhParseError(f"{source}:{line}: non-numeric value {t!r} in frame data") from None


def _fail_non_finite(first: list[str], body: list[str], next_line: int, source: str) -> None:
    for offset, toks in enumerate([first] + [ln.split() for ln in body]):
        for t in toks:
            if not math.isfinite(float(t)):
                raise BvhParseError(f"{source}:{next_line + offset}: non-finite value {t!r} in frame data")


def _fail_count(first, body, next_line, n_frames, n_channels, found, source) -> None:
    """Explain a value-count mismatch: name the first odd row when rows are mostly one frame
    per line, otherwise compare the declared and found frame counts."""
    counts = [len(first)] + [len(ln.split()) for ln in body]
    rows = [(next_line + k, c) for k, c in enumerate(counts) if c > 0]
    bad = [(ln, c) for ln, c in rows if c != n_channels]
    if bad and len(bad) <= len(rows) // 2:
        ln, c = bad[0]
        raise BvhParseError(f"{source}:{ln}: frame row has {c} values, expected {n_channels} (one per channel)")
    if found % n_channels == 0:
        raise BvhParseError(
            f"{source}: frame count mismatch: 'Frames: {n_frames}' declared but "
            f"{found // n_channels} frames of {n_channels} channels found"
        )
    raise BvhParseError(
        f"{source}: {found} frame values is not a whole number of {n_channels}-channel frames "
        f"(expected {n_frames} x {n_channels} = {n_frames * n_channels})"
    )


# ---------------------------------------------------------------------- entry points
def bundled_clip_paths() -> list[Path]:
    """Paths of the BVH clips shipped with actnet (``actnet/data/clips/*.bvh``), sorted."""
    root = resources.files("actnet").joinpath("data", "clips")
    try:
        folder = Path(str(root))
    except TypeError:  # pragma: no cover - non-filesystem resources
        folder = Path(__file__).resolve().parents[1] / "data" / "clips"
    if not folder.is_dir():
        folder = Path(__file__).resolve().parents[1] / "data" / "clips"
    return sorted(folder.glob("*.bvh"))
