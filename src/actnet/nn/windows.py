"""Input windows for sequence models.

A window for the label of row ``t`` is the ``seq_length`` consecutive feature rows that end
at — and include — row ``t``, all from the same segment (a stretch of one run). Rows before
the segment's first row are padded with that first row (edge padding), exactly as a network
controller pads its history at the start of a run, so every row of a segment can be a
training target.

``thesis_window=True`` reproduces the thesis's ``get_batch``: the window ends one row early
(rows ``t - seq .. t - 1`` predict the label of row ``t``) and windows may cross run
boundaries (row indices taken over the whole split, ignoring where runs start). It is kept
only so its effect can be measured.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class WindowSampler:
    """Windows over a set of row segments of ``X (N, F)`` / ``y (N, L)``.

    Attributes:
        targets: ``(M,)`` rows whose labels are predicted.
        starts: ``(M,)`` first row of each target's segment (for padding).
        seq_length: rows per window.
        thesis_window: the thesis's off-by-one, boundary-crossing windows.
    """

    X: np.ndarray
    y: np.ndarray
    targets: np.ndarray
    starts: np.ndarray
    seq_length: int
    thesis_window: bool = False

    @classmethod
    def from_segments(cls, X: np.ndarray, y: np.ndarray, segments: list[tuple[int, int]], seq_length: int, thesis_window: bool = False) -> "WindowSampler":
        if seq_length < 1:
            raise ValueError(f"seq_length must be >= 1, got {seq_length}")
        if not segments:
            raise ValueError("no rows to sample windows from (empty split)")
        targets = np.concatenate([np.arange(a, b) for a, b in segments])
        starts = np.concatenate([np.full(b - a, a) for a, b in segments])
        if thesis_window:
            # get_batch: index over the split's rows as one array; window = rows [i-seq, i).
            order = targets
            keep = np.arange(len(order)) >= seq_length
            rows_before = np.stack([order[np.arange(len(order)) - k] for k in range(seq_length, 0, -1)], axis=1)
            return _ThesisSampler(X, y, order[keep], starts[keep], seq_length, True, rows_before[keep])
        return cls(X, y, targets, starts, seq_length, False)

    def __len__(self) -> int:
        return len(self.targets)

    def window_rows(self, picks: np.ndarray) -> np.ndarray:
        """``(B, seq)`` row indices of the windows of ``targets[picks]``."""
        t = self.targets[picks][:, None]
        offsets = np.arange(-self.seq_length + 1, 1)[None, :]
        return np.maximum(t + offsets, self.starts[picks][:, None])

    def batch(self, picks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``X (B, seq, F)``, ``y (B, L)`` for ``targets[picks]``."""
        return self.X[self.window_rows(picks)], self.y[self.targets[picks]]

    def sample(self, rng: np.random.Generator, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        """A random batch (with replacement)."""
        return self.batch(rng.integers(0, len(self), size=batch_size))

    def iterate(self, batch_size: int):
        """All windows in order, in batches."""
        for i in range(0, len(self), batch_size):
            yield self.batch(np.arange(i, min(i + batch_size, len(self))))


@dataclass
class _ThesisSampler(WindowSampler):
    rows: np.ndarray = None  # (M, seq) precomputed thesis windows

    def window_rows(self, picks: np.ndarray) -> np.ndarray:
        return self.rows[picks]


class History:
    """The last ``seq_length`` feature rows ``(seq, F)`` float32, oldest first. Until it is
    full, the first row pushed fills the older slots (edge padding, as in training)."""

    def __init__(self, seq_length: int, num_features: int) -> None:
        self.window = np.zeros((seq_length, num_features), dtype=np.float32)
        self.count = 0

    def push(self, row: np.ndarray) -> np.ndarray:
        """Add the newest row; returns the window ``(seq, F)`` (a view, valid until the next push)."""
        if self.count == 0:
            self.window[:] = row
        else:
            self.window[:-1] = self.window[1:]
            self.window[-1] = row
        self.count += 1
        return self.window

    def reset(self) -> None:
        self.count = 0
