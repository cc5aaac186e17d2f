"""Scalers for features and labels, fitted on the training split only.

Every scaler is a per-column affine map ``scaled = (raw - offset) * scale``, so it inverts
exactly (``raw = scaled / scale + offset``), serialises to JSON, and can be folded into an
ONNX graph as one subtraction and one multiplication.

Kinds:

- ``none``: identity.
- ``standard``: per column mean 0, standard deviation 1.
- ``minmax``: per column onto ``[low, high]`` (default ``[0, 1]``; the thesis also used ``[-1, 1]``).
- ``feature``: the thesis's *feature* scaling: one mean and one standard deviation for all
  positional columns and one for all angular columns (per bone, values 0-2 of each group of
  3 are one kind: ``err_pos``/``vel``/``cur_vel`` positional, ``err_rot``/``angvel``/
  ``cur_angvel`` angular).

Columns that do not vary in the training data (spread below 1e-9) get scale 1, not a
division by zero or an amplification of floating-point noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

KINDS = ("none", "standard", "minmax", "feature")


@dataclass(frozen=True)
class Scaler:
    """A fitted per-column affine scaler.

    Attributes:
        kind: one of :data:`KINDS`.
        offset: ``(C,)`` subtracted first.
        scale: ``(C,)`` multiplied after.
        params: how it was configured (e.g. the min-max range).
    """

    kind: str
    offset: np.ndarray
    scale: np.ndarray
    params: dict

    def transform(self, raw: np.ndarray) -> np.ndarray:
        """``(..., C)`` raw values to scaled values (float32 in, float32 out)."""
        return ((raw - self.offset.astype(raw.dtype)) * self.scale.astype(raw.dtype)).astype(raw.dtype, copy=False)

    def inverse(self, scaled: np.ndarray) -> np.ndarray:
        """``(..., C)`` scaled values back to raw values."""
        return (scaled / self.scale.astype(scaled.dtype) + self.offset.astype(scaled.dtype)).astype(scaled.dtype, copy=False)

    def to_dict(self) -> dict:
        return {"kind": self.kind, "params": self.params, "offset": self.offset.tolist(), "scale": self.scale.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "Scaler":
        if d.get("kind") not in KINDS:
            raise ValueError(f"unknown scaler kind {d.get('kind')!r}; expected one of {KINDS}")
        offset, scale = np.asarray(d["offset"], np.float64), np.asarray(d["scale"], np.float64)
        if offset.shape != scale.shape or offset.ndim != 1:
            raise ValueError(f"scaler offset {offset.shape} and scale {scale.shape} must be equal 1-D shapes")
        if not (np.all(np.isfinite(offset)) and np.all(np.isfinite(scale)) and np.all(scale != 0)):
            raise ValueError("scaler offset/scale must be finite and scale non-zero")
        return cls(d["kind"], offset, scale, dict(d.get("params", {})))


def fit_scaler(kind: str, data: np.ndarray, feature_range: tuple[float, float] = (0.0, 1.0)) -> Scaler:
    """Fit a scaler of ``kind`` to ``data (N, C)`` (the training split)."""
    if kind not in KINDS:
        raise ValueError(f"unknown scaler {kind!r}; choose one of {', '.join(KINDS)}")
    data = np.asarray(data, dtype=np.float64)
    if data.ndim != 2 or len(data) == 0:
        raise ValueError(f"scaler data must be a non-empty (N, C) array, got shape {data.shape}")
    c = data.shape[1]
    if kind == "none":
        return Scaler(kind, np.zeros(c), np.ones(c), {})
    if kind == "standard":
        return Scaler(kind, data.mean(axis=0), 1.0 / _safe(data.std(axis=0)), {})
    if kind == "minmax":
        low, high = map(float, feature_range)
        if not high > low:
            raise ValueError(f"min-max range must have high > low, got {feature_range}")
        lo, hi = data.min(axis=0), data.max(axis=0)
        scale = (high - low) / _safe(hi - lo)
        return Scaler(kind, lo - low / scale, scale, {"range": [low, high]})
    groups = angular_columns(c)
    offset, scale = np.empty(c), np.empty(c)
    for mask in (~groups, groups):
        if mask.any():
            values = data[:, mask]
            offset[mask] = values.mean()
            scale[mask] = 1.0 / _safe(np.array(values.std()))
    return Scaler(kind, offset, scale, {})


def angular_columns(num_columns: int) -> np.ndarray:
    """``(C,)`` True for angular columns in the per-bone layout (groups of 3 values alternate
    positional, angular: ``[pos xyz, rot xyz]`` or ``[pos, rot, vel, angvel]``)."""
    if num_columns % 6:
        raise ValueError(f"per-bone layout needs a multiple of 6 columns, got {num_columns}")
    return (np.arange(num_columns) // 3) % 2 == 1


def _safe(spread: np.ndarray) -> np.ndarray:
    """Spread with non-varying columns replaced by 1: a spread below 1e-9 (metres, radians,
    degrees, m/s ...) is floating-point noise, and dividing by it would amplify that noise."""
    spread = np.asarray(spread, dtype=np.float64)
    return np.where(spread > 1e-9, spread, 1.0)
