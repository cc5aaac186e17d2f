"""Summary statistics and histograms of a dataset's features X and labels y.

- :func:`feature_stats`: per column of X and y, mean / std / min / max (float64 accumulation,
  in chunks, so a large float32 dataset is not copied to float64 whole).
- :func:`pooled_bone_stats`: the "AllForOne" view, where one small network serves every bone:
  each per-bone quantity (``err_pos.x``, ..., and the labels ``vel.x``, ...) pooled over all
  bones of the spec.
- :func:`plot_histograms`: PNG histograms (matplotlib, Agg) of chosen bones, the pooled view
  and the labels.

Units follow the feature spec (:meth:`FeatureSpec.units`): m, deg or rad, m/s, rad/s.
Standard deviations are population ones (``ddof=0``, numpy's default).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..io import atomic_path
from .features import FeatureSpec
from .store import Dataset

_CHUNK = 65536


def column_moments(a: np.ndarray) -> dict[str, np.ndarray]:
    """Per column of ``a (N, C)``: ``mean, std, min, max`` as ``(C,)`` float64 arrays.

    Accumulates in float64 over chunks of rows, merging chunk means and squared deviations
    (Chan et al.'s parallel update), so it is exact to float64 rounding and never holds a
    float64 copy of ``a``. Raises ValueError for zero rows.
    """
    a = np.asarray(a)
    if a.ndim != 2 or len(a) == 0:
        raise ValueError(f"statistics need a non-empty (rows, columns) array, got shape {a.shape}")
    n = 0
    mean = np.zeros(a.shape[1])
    m2 = np.zeros(a.shape[1])
    lo = np.full(a.shape[1], np.inf)
    hi = np.full(a.shape[1], -np.inf)
    for s in range(0, len(a), _CHUNK):
        c = a[s : s + _CHUNK].astype(np.float64)
        k = len(c)
        cm = c.mean(axis=0)
        cm2 = ((c - cm) ** 2).sum(axis=0)
        delta = cm - mean
        m2 += cm2 + delta**2 * n * k / (n + k)
        mean += delta * k / (n + k)
        n += k
        lo, hi = np.minimum(lo, c.min(axis=0)), np.maximum(hi, c.max(axis=0))
    return {"mean": mean, "std": np.sqrt(m2 / n), "min": lo, "max": hi}


def _rows(names: list[str], kinds: list[str], units: list[str], m: dict[str, np.ndarray]) -> list[dict]:
    return [
        {"name": nm, "kind": kd, "unit": un, **{k: float(m[k][j]) for k in ("mean", "std", "min", "max")}}
        for j, (nm, kd, un) in enumerate(zip(names, kinds, units))
    ]


def _unit(spec: FeatureSpec, column: str) -> str:
    """Unit of a column name ``<Bone>.<quantity>.<axis>`` or ``<quantity>.<axis>`` (a jointed
    dataset's columns: see :meth:`~actnet.data.proprio.JointedFeatureSpec.unit`)."""
    if spec.body == "jointed":
        return spec.unit(column)
    return spec.units()[column.split(".")[-2]]


def feature_stats(dataset: Dataset) -> list[dict]:
    """Per column of X, then of y: ``{"name", "kind" ("feature"/"label"), "unit", "mean",
    "std", "min", "max"}`` (floats, in the column's unit)."""
    spec = dataset.spec
    out = []
    for kind, arr, names in (("feature", dataset.X, spec.feature_columns()), ("label", dataset.y, spec.label_columns())):
        out += _rows(names, [kind] * len(names), [_unit(spec, n) for n in names], column_moments(arr))
    return out


def per_bone_names(spec: FeatureSpec) -> tuple[list[str], list[str]]:
    """The per-bone quantities of X (6 or 12, e.g. ``err_pos.x``) and of y (6, ``vel.x`` ...)."""
    strip = lambda cols: [c.split(".", 1)[1] for c in cols[: len(cols) // len(spec.bones)]]  # noqa: E731
    return strip(spec.feature_columns()), strip(spec.label_columns())


def pooled(dataset: Dataset) -> tuple[np.ndarray, np.ndarray]:
    """X as ``(N·bones, per_bone)`` and y as ``(N·bones, 6)``: every bone's row is a sample
    (views, no copy, for C-contiguous arrays)."""
    spec = dataset.spec
    return np.asarray(dataset.X).reshape(-1, spec.per_bone), np.asarray(dataset.y).reshape(-1, 6)


def pooled_bone_stats(dataset: Dataset) -> list[dict]:
    """The "AllForOne" view: per per-bone quantity, statistics over all bones and rows.

    Returns the 6 (or 12 with velocities) feature quantities, then the 6 label quantities:
    ``{"name" (e.g. "err_pos.x"), "kind", "unit", "mean", "std", "min", "max"}``.
    """
    spec = dataset.spec
    xs, ys = pooled(dataset)
    xn, yn = per_bone_names(spec)
    out = _rows(xn, ["feature"] * len(xn), [_unit(spec, n) for n in xn], column_moments(xs))
    return out + _rows(yn, ["label"] * len(yn), [_unit(spec, n) for n in yn], column_moments(ys))


# ----------------------------------------------------------------------------- histograms


def plot_histograms(
    dataset: Dataset, out_dir: str | Path, bones: Sequence[str] = ("Hips", "LeftFoot", "Head"), bins: int = 100
) -> list[Path]:
    """Write PNG histograms to ``out_dir`` and return their paths:

    - ``hist_X_<bone>.png`` per listed bone: its 6 (or 12) features, one subplot each;
    - ``hist_X_pooled.png``: the per-bone features pooled over all bones of the spec;
    - ``hist_y.png``: the labels (6 per bone) of the listed bones.

    Bones not in the dataset's spec are skipped with a warning; with none left, only the
    pooled figure is written. Non-finite values are left out of the histograms.
    """
    if len(dataset) == 0:
        raise ValueError("cannot plot histograms of an empty dataset (0 rows)")
    if dataset.spec.body != "free":
        raise ValueError("histograms are drawn of the free body's per-bone features; a jointed dataset has its statistics printed only")
    spec, out_dir = dataset.spec, Path(out_dir)
    present = [b for b in bones if b in spec.bones]
    missing = [b for b in bones if b not in spec.bones]
    if missing:
        warnings.warn(f"histograms: bones {missing} are not in the dataset (its bones: {list(spec.bones)}); skipped", stacklevel=2)
    paths = [_bone_figure(dataset, b, bins, out_dir / f"hist_X_{b}.png") for b in present]
    paths.append(_pooled_figure(dataset, bins, out_dir / "hist_X_pooled.png"))
    if present:
        paths.append(_label_figure(dataset, present, bins, out_dir / "hist_y.png"))
    return paths


def _bone_figure(dataset: Dataset, bone: str, bins: int, path: Path) -> Path:
    spec = dataset.spec
    j = spec.bones.index(bone) * spec.per_bone
    cols = spec.feature_columns()[j : j + spec.per_bone]
    data = np.asarray(dataset.X)[:, j : j + spec.per_bone]
    title = f"{bone}: features X ({spec.name}, {len(dataset)} rows)"
    return _grid_figure(data, [c.split(".", 1)[1] for c in cols], spec, bins, 3, title, path)


def _pooled_figure(dataset: Dataset, bins: int, path: Path) -> Path:
    spec = dataset.spec
    xs, _ = pooled(dataset)
    title = f"all {len(spec.bones)} bones pooled: features X ({spec.name}, {len(xs)} bone-rows)"
    return _grid_figure(xs, per_bone_names(spec)[0], spec, bins, 3, title, path)


def _label_figure(dataset: Dataset, bones: list[str], bins: int, path: Path) -> Path:
    spec = dataset.spec
    idx = np.concatenate([np.arange(6) + 6 * spec.bones.index(b) for b in bones])
    names = [spec.label_columns()[i] for i in idx]
    title = f"labels y (commanded velocities), {len(dataset)} rows"
    return _grid_figure(np.asarray(dataset.y)[:, idx], names, spec, bins, 6, title, path)


def _grid_figure(data: np.ndarray, names: list[str], spec: FeatureSpec, bins: int, ncols: int, title: str, path: Path) -> Path:
    """One histogram per column of ``data (N, C)`` on a grid ``ncols`` wide, saved as PNG."""
    nrows = -(-len(names) // ncols)
    fig = Figure(figsize=(3.2 * ncols, 2.4 * nrows + 0.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    for k, ax in enumerate(axes.flat):
        if k >= len(names):
            ax.set_visible(False)
            continue
        _histogram(ax, data[:, k], bins)
        unit = _unit(spec, names[k])
        ax.set_title(f"{names[k]} [{unit}]", fontsize=9)
        ax.set_xlabel(unit, fontsize=8)
        ax.tick_params(labelsize=7)
    fig.suptitle(title, fontsize=10)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=80)
    return path


def _histogram(ax, values: np.ndarray, bins: int) -> None:
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        ax.text(0.5, 0.5, "no finite values", ha="center", va="center", transform=ax.transAxes)
        return
    counts, edges = np.histogram(v, bins=bins)
    ax.stairs(counts, edges, fill=True)
