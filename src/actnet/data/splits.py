"""Train / test / performance splits of a dataset, as row segments that never cross runs.

A split is a list of half-open row segments ``(start, stop)`` into a
:class:`~actnet.data.store.Dataset`; every segment lies inside a single run (a clip, plain or
mirrored), so windows cut from a segment never mix two clips.

Two ways to split:

- by clip (default): a clip and its mirrored copy (same ``clip`` name) form one *group* and
  always land in the same split, so the test set never holds the mirror image of a training
  clip; repeats, which the recorder names ``walk#2``, ``walk#3``, join ``walk``'s group.
  Groups are shuffled with the seed and dealt out greedily, each to the split whose row count
  is furthest below its target, so row counts approximate the fractions (to within about one
  group's size).
- contiguous (the thesis's way): rows in file order, the first 80 % train, the next 10 % test,
  the last 10 % performance. Cut points may fall inside a run; segments are also cut at run
  boundaries.

The three names follow the thesis: ``train`` fits the weights, ``test`` picks models and
stops training, ``performance`` is held out for the final numbers.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .store import Dataset

SPLIT_NAMES: tuple[str, str, str] = ("train", "test", "performance")
FORMAT = "actnet-splits"
VERSION = 1

Segment = tuple[int, int]
_REPEAT = re.compile(r"#\d+$")


@dataclass
class Splits:
    """Row segments of the three splits.

    Attributes:
        train, test, performance: half-open row segments ``(start, stop)``, sorted by start,
            each inside one run of the dataset.
        info: how the split was made (mode, seed, fractions, the clips of each split); JSON-able.
    """

    train: list[Segment] = field(default_factory=list)
    test: list[Segment] = field(default_factory=list)
    performance: list[Segment] = field(default_factory=list)
    info: dict = field(default_factory=dict)

    def segments(self, name: str) -> list[Segment]:
        """The segments of split ``name`` (``train``, ``test`` or ``performance``)."""
        if name not in SPLIT_NAMES:
            raise ValueError(f"unknown split {name!r}; choose one of {list(SPLIT_NAMES)}")
        return getattr(self, name)

    def rows(self, name: str) -> np.ndarray:
        """``(n,)`` int64 row indices of split ``name``, in row order."""
        segs = self.segments(name)
        if not segs:
            return np.zeros(0, dtype=np.int64)
        return np.concatenate([np.arange(a, b, dtype=np.int64) for a, b in segs])

    def sizes(self) -> dict[str, int]:
        """Rows per split."""
        return {n: sum(b - a for a, b in self.segments(n)) for n in SPLIT_NAMES}

    def check(self, dataset: Dataset) -> None:
        """Raise ValueError unless every segment lies inside one run of ``dataset`` and no row
        is in two segments."""
        bounds = dataset.boundaries
        taken = np.zeros(len(dataset), dtype=bool)
        for name in SPLIT_NAMES:
            for a, b in self.segments(name):
                _check_segment(name, a, b, bounds)
                if taken[a:b].any():
                    raise ValueError(f"split {name!r} segment ({a}, {b}) overlaps another segment")
                taken[a:b] = True

    def to_dict(self) -> dict:
        """A JSON-able dict (segments as ``[start, stop]`` lists)."""
        d: dict = {"format": FORMAT, "version": VERSION}
        for name in SPLIT_NAMES:
            d[name] = [[int(a), int(b)] for a, b in self.segments(name)]
        d["info"] = self.info
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Splits":
        """Inverse of :meth:`to_dict`; raises ValueError naming the malformed entry."""
        if d.get("format", FORMAT) != FORMAT or int(d.get("version", VERSION)) != VERSION:
            raise ValueError(f"unsupported splits format {d.get('format')!r} version {d.get('version')}")
        parts = {name: _parse_segments(name, d.get(name, [])) for name in SPLIT_NAMES}
        return cls(**parts, info=dict(d.get("info", {})))


def split_dataset(
    dataset: Dataset, fractions: Sequence[float] = (0.8, 0.1, 0.1), seed: int = 0, contiguous: bool = False
) -> Splits:
    """Split ``dataset`` into train / test / performance row segments.

    Args:
        dataset: the rows; its ``runs`` define the segments' boundaries.
        fractions: ``(train, test, performance)`` shares of the rows, each >= 0, summing to 1.
        seed: seeds the shuffle of clip groups (ignored when ``contiguous``).
        contiguous: the thesis's way (file order) instead of by clip.

    Raises:
        ValueError: bad fractions; an empty dataset; fewer clip groups than splits with a
            non-zero fraction (a clip and its mirror cannot be divided); a contiguous split
            too small to give a row to each split with a non-zero fraction.
    """
    fr = _check_fractions(fractions)
    if len(dataset) == 0:
        raise ValueError("cannot split an empty dataset (0 rows)")
    if contiguous:
        return _split_contiguous(dataset, fr)
    pinned = dataset.meta.get(PINNED_SPLIT_KEY)
    if pinned is not None:
        return _split_pinned(dataset, pinned, fr, seed)
    return _split_by_clip(dataset, fr, seed)


#: Dataset meta key: ``{split: [clip group, ...]}``, a clip split fixed by whoever made the
#: dataset (``actnet dagger`` keeps the first round's split, so rows added to the training
#: clips cannot move another clip out of its split).
PINNED_SPLIT_KEY = "clip_split"


def _split_pinned(dataset: Dataset, pinned: dict, fr: tuple[float, float, float], seed: int) -> Splits:
    where = {g: name for name in SPLIT_NAMES for g in pinned.get(name, [])}
    groups = _groups(dataset)
    missing = sorted(set(groups) - set(where))
    if missing:
        raise ValueError(f"the dataset pins its clip split ({PINNED_SPLIT_KEY!r}) but not for the clip group(s) {missing}")
    b = dataset.boundaries
    out: dict[str, list[Segment]] = {n: [] for n in SPLIT_NAMES}
    for name, runs in groups.items():
        out[where[name]] += [(int(b[i]), int(b[i + 1])) for i in runs]
    clips = {n: sorted(g for g in groups if where[g] == n) for n in SPLIT_NAMES}
    info = {"mode": "clip", "seed": int(seed), "fractions": list(fr), "clips": clips, "pinned": True}
    return Splits(**{n: sorted(seg) for n, seg in out.items()}, info=info)


def _check_fractions(fractions: Sequence[float]) -> tuple[float, float, float]:
    fr = tuple(float(f) for f in fractions)
    if len(fr) != 3:
        raise ValueError(f"fractions must be 3 numbers (train, test, performance), got {list(fractions)}")
    if not all(math.isfinite(f) and f >= 0 for f in fr):
        raise ValueError(f"fractions must be finite and non-negative, got {list(fr)}")
    if abs(sum(fr) - 1.0) > 1e-6:
        raise ValueError(f"fractions must sum to 1, got {list(fr)} (sum {sum(fr):.6g})")
    return fr  # type: ignore[return-value]


def _run_segments(dataset: Dataset) -> list[Segment]:
    """One segment per non-empty run."""
    b = dataset.boundaries
    return [(int(b[i]), int(b[i + 1])) for i in range(len(dataset.runs)) if b[i + 1] > b[i]]


def group_key(clip: str) -> str:
    """The group of a run's clip name: the name without a ``#<n>`` suffix (the recorder names
    a second recording of the same clip ``walk#2``; it must land in ``walk``'s split, or the
    same motion would be in training and test)."""
    return _REPEAT.sub("", str(clip))


def _groups(dataset: Dataset) -> dict[str, list[int]]:
    """Run indices per clip group (a clip, its mirror and its repeats), in first-seen order."""
    groups: dict[str, list[int]] = {}
    for i, run in enumerate(dataset.runs):
        if run["rows"] > 0:
            groups.setdefault(group_key(run["clip"]), []).append(i)
    return groups


def _split_by_clip(dataset: Dataset, fr: tuple[float, float, float], seed: int) -> Splits:
    groups = _groups(dataset)
    names = list(groups)
    active = [k for k in range(3) if fr[k] > 0]
    if len(names) < len(active):
        raise ValueError(
            f"cannot split by clip: the dataset has {len(names)} clip group(s) {names} but "
            f"{len(active)} splits with a non-zero fraction {dict(zip(SPLIT_NAMES, fr))}; a clip and its "
            "mirrored copy always stay together, so each split needs its own clip. Record more clips, "
            "set a fraction to 0, or split by rows ([data] split = \"contiguous\" in a training config, contiguous=True in Python)"
        )
    b = dataset.boundaries
    sizes = {n: int(sum(b[i + 1] - b[i] for i in groups[n])) for n in names}
    order = [names[k] for k in np.random.default_rng(seed).permutation(len(names))]
    assigned = _deal(order, sizes, fr, active)
    out: dict[str, list[Segment]] = {n: [] for n in SPLIT_NAMES}
    clips: dict[str, list[str]] = {n: [] for n in SPLIT_NAMES}
    for name, k in assigned.items():
        split = SPLIT_NAMES[k]
        clips[split].append(name)
        out[split] += [(int(b[i]), int(b[i + 1])) for i in groups[name]]
    info = {"mode": "clip", "seed": int(seed), "fractions": list(fr), "clips": {n: sorted(c) for n, c in clips.items()}}
    return Splits(**{n: sorted(s) for n, s in out.items()}, info=info)


def _deal(order: list[str], sizes: dict[str, int], fr: tuple[float, ...], active: list[int]) -> dict[str, int]:
    """Assign groups, in ``order``, to the split with the largest row deficit (target minus
    rows so far); once as many groups remain as splits are still empty, each empty split is
    given one, so every split with a non-zero fraction gets at least one group."""
    total = sum(sizes.values())
    target = [f * total for f in fr]
    have = [0, 0, 0]
    assigned: dict[str, int] = {}
    for pos, name in enumerate(order):
        empty = [k for k in active if have[k] == 0]
        remaining = len(order) - pos
        candidates = empty if remaining <= len(empty) else active
        k = max(candidates, key=lambda k: (target[k] - have[k], -k))
        assigned[name] = k
        have[k] += sizes[name]
    return assigned


def _split_contiguous(dataset: Dataset, fr: tuple[float, float, float]) -> Splits:
    n = len(dataset)
    c1 = int(round(fr[0] * n))
    c2 = max(c1, int(round((fr[0] + fr[1]) * n)))
    cuts = {"train": (0, c1), "test": (c1, c2), "performance": (c2, n)}
    out: dict[str, list[Segment]] = {}
    for k, name in enumerate(SPLIT_NAMES):
        lo, hi = cuts[name]
        if fr[k] > 0 and hi <= lo:
            raise ValueError(f"contiguous split: {n} rows are too few to give split {name!r} (fraction {fr[k]}) a row")
        out[name] = [(max(a, lo), min(b, hi)) for a, b in _run_segments(dataset) if min(b, hi) > max(a, lo)]
    info = {"mode": "contiguous", "fractions": list(fr), "cuts": [c1, c2]}
    return Splits(**out, info=info)


def _check_segment(name: str, a: int, b: int, bounds: np.ndarray) -> None:
    n = int(bounds[-1])
    if not (0 <= a < b <= n):
        raise ValueError(f"split {name!r} segment ({a}, {b}) is empty or outside the dataset's {n} rows")
    run = int(np.searchsorted(bounds, a, side="right")) - 1
    if b > bounds[run + 1]:
        raise ValueError(f"split {name!r} segment ({a}, {b}) crosses the end of run {run} at row {int(bounds[run + 1])}")


def _parse_segments(name: str, raw) -> list[Segment]:
    if not isinstance(raw, list):
        raise ValueError(f"splits[{name!r}] must be a list of [start, stop] pairs, got {type(raw).__name__}")
    segs: list[Segment] = []
    for i, s in enumerate(raw):
        if not (isinstance(s, (list, tuple)) and len(s) == 2 and all(isinstance(v, int) and not isinstance(v, bool) for v in s)):
            raise ValueError(f"splits[{name!r}][{i}] must be [start, stop] integers, got {s!r}")
        if not 0 <= s[0] < s[1]:
            raise ValueError(f"splits[{name!r}][{i}] = {list(s)} is not a non-empty half-open row range")
        segs.append((int(s[0]), int(s[1])))
    return segs


def clip_folds(dataset: Dataset, folds: int, seed: int = 0) -> list[list[str]]:
    """The dataset's clip groups (a clip with its mirror and repeats) dealt into ``folds``
    folds of about equal rows: groups shuffled with ``seed``, each given to the fold with the
    fewest rows so far. Raises ValueError when there are fewer groups than folds."""
    groups = _groups(dataset)
    if folds < 2 or len(groups) < folds:
        raise ValueError(f"cross-validation needs at least 2 folds and a clip group per fold: {folds} folds of {len(groups)} clip group(s) {list(groups)}")
    b = dataset.boundaries
    sizes = {n: int(sum(b[i + 1] - b[i] for i in runs)) for n, runs in groups.items()}
    names = list(groups)
    order = [names[k] for k in np.random.default_rng(seed).permutation(len(names))]
    out: list[list[str]] = [[] for _ in range(folds)]
    rows = [0] * folds
    for pos, name in enumerate(order):
        empty = [k for k in range(folds) if not out[k]]
        k = empty[0] if len(order) - pos <= len(empty) else min(range(folds), key=lambda k: (rows[k], k))
        out[k].append(name)
        rows[k] += sizes[name]
    return [sorted(f) for f in out]


def held_out_split(dataset: Dataset, held_out: Sequence[str], seed: int = 0) -> Splits:
    """Train on every clip group but ``held_out``, which becomes the performance split (no
    test split: checkpoints are chosen by the training loss)."""
    groups = set(_groups(dataset))
    unknown = sorted(set(held_out) - groups)
    if unknown:
        raise ValueError(f"clip group(s) {unknown} are not in the dataset (it has {sorted(groups)})")
    pinned = {"train": sorted(groups - set(held_out)), "performance": sorted(held_out)}
    return _split_pinned(dataset, pinned, (1.0, 0.0, 0.0), seed)
