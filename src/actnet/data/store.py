"""Datasets on disk: one Parquet file, readable columns, float32 values, JSON metadata.

Columns, one row per control step, runs (a clip, plain or mirrored) one after another:

    clip (string)  mirrored (bool)  step (int32)  time (float32, s)  contact (bool)
    <bone>.err_pos.x ...            features X, see actnet.data.features
    <bone>.vel.x ... <bone>.angvel.z   labels y (m/s, rad/s)

or, for the jointed body, the columns of actnet.data.proprio (``q.Spine.w`` ... features,
``tau.Spine.x`` ... ``assist.torque.z`` labels).

The schema metadata key ``actnet`` holds JSON: format and version, the feature spec, bone
order, dt, the runs (clip, mirrored, rows, duration), seed, recorder options, actnet version.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .. import __version__
from ..io import atomic_path
from .features import FeatureSpec
from .proprio import JointedFeatureSpec

FORMAT = "actnet-dataset"
VERSION = 1
META_KEY = b"actnet"


@dataclass
class Dataset:
    """Rows of one or more runs.

    Attributes:
        spec: the features' definition (``spec.body``: ``"free"`` or ``"jointed"``).
        X: ``(N, F)`` float32 features.
        y: ``(N, L)`` float32 labels (free body: ``6·bones`` velocities; jointed: torques and assist).
        runs: per run ``{"clip", "mirrored", "rows", "duration_s", ...}``, in row order.
        step: ``(N,)`` int32 control step within the run.
        time: ``(N,)`` float32 seconds within the run.
        contact: ``(N,)`` bool, the follower touched an external object at this step.
        meta: dt, seed, recorder options, ...
    """

    spec: FeatureSpec | JointedFeatureSpec
    X: np.ndarray
    y: np.ndarray
    runs: list[dict]
    step: np.ndarray
    time: np.ndarray
    contact: np.ndarray
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.X)
        if self.X.shape != (n, self.spec.num_features):
            raise ValueError(f"X has shape {self.X.shape}, expected ({n}, {self.spec.num_features}) for {self.spec.name}")
        if self.y.shape != (n, self.spec.num_labels):
            raise ValueError(f"y has shape {self.y.shape}, expected ({n}, {self.spec.num_labels})")
        if sum(r["rows"] for r in self.runs) != n:
            raise ValueError(f"runs hold {sum(r['rows'] for r in self.runs)} rows, the arrays {n}")

    def __len__(self) -> int:
        return len(self.X)

    @property
    def boundaries(self) -> np.ndarray:
        """``(runs + 1,)`` row offsets: run ``i`` is rows ``[b[i], b[i+1])``."""
        return np.concatenate([[0], np.cumsum([r["rows"] for r in self.runs])]).astype(np.int64)

    @property
    def run_index(self) -> np.ndarray:
        """``(N,)`` the run each row belongs to."""
        return np.repeat(np.arange(len(self.runs)), [r["rows"] for r in self.runs])

    @property
    def dt(self) -> float:
        return float(self.meta.get("dt", 0.02))

    def run_label(self, i: int) -> str:
        r = self.runs[i]
        return f"{r['clip']} (mirrored)" if r["mirrored"] else r["clip"]


def concat_datasets(first: Dataset, *more: Dataset) -> Dataset:
    """The runs of ``first`` followed by those of ``more`` (same features and dt); the meta is
    ``first``'s, with the others' recorder options listed under ``"appended"``."""
    for d in more:
        if d.spec.to_dict() != first.spec.to_dict():
            raise ValueError(f"cannot concatenate datasets of different features or labels ({first.spec.to_dict()} and {d.spec.to_dict()})")
        if abs(d.dt - first.dt) > 1e-12:
            raise ValueError(f"cannot concatenate datasets of different dt ({first.dt} and {d.dt})")
    parts = (first, *more)
    meta = {**first.meta, "appended": first.meta.get("appended", []) + [d.meta.get("recorder", {}) for d in more]}
    return Dataset(
        spec=first.spec, X=np.concatenate([d.X for d in parts]), y=np.concatenate([d.y for d in parts]),
        runs=[r for d in parts for r in d.runs], step=np.concatenate([d.step for d in parts]),
        time=np.concatenate([d.time for d in parts]), contact=np.concatenate([d.contact for d in parts]), meta=meta,
    )  # fmt: skip


def save_dataset(dataset: Dataset, path: str | Path) -> Path:
    """Write ``dataset`` as Parquet (temporary file, then rename)."""
    spec = dataset.spec
    runs = dataset.runs
    clip = np.repeat(np.array([r["clip"] for r in runs], dtype=object), [r["rows"] for r in runs])
    mirrored = np.repeat(np.array([bool(r["mirrored"]) for r in runs]), [r["rows"] for r in runs])
    columns = {
        "clip": pa.array(clip, pa.string()).dictionary_encode(),
        "mirrored": pa.array(mirrored, pa.bool_()),
        "step": pa.array(dataset.step.astype(np.int32)),
        "time": pa.array(dataset.time.astype(np.float32)),
        "contact": pa.array(dataset.contact.astype(bool)),
    }
    X, y = np.asarray(dataset.X, np.float32), np.asarray(dataset.y, np.float32)
    for j, name in enumerate(spec.feature_columns()):
        columns[name] = pa.array(X[:, j])
    for j, name in enumerate(spec.label_columns()):
        columns[name] = pa.array(y[:, j])
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "features": spec.to_dict(),
        "bones": list(spec.bones),
        "runs": runs,
        "actnet_version": __version__,
        **{k: v for k, v in dataset.meta.items() if k not in ("format", "version", "features", "bones", "runs")},
    }
    table = pa.table(columns).replace_schema_metadata({META_KEY: json.dumps(meta).encode()})
    path = Path(path)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    return path


def read_metadata(path: str | Path) -> dict:
    """The ``actnet`` metadata of a dataset file, without reading its rows."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a folder, not a dataset file: {_parquet_hint(path)}")
    if not path.is_file():
        raise FileNotFoundError(f"dataset not found: {path}")
    try:
        schema = pq.read_schema(path)
    except (pa.ArrowException, OSError) as exc:
        raise ValueError(f"{path}: not a Parquet file ({_one_line(exc)})") from None
    raw = (schema.metadata or {}).get(META_KEY)
    if raw is None:
        raise ValueError(f"{path}: Parquet file without actnet metadata (not an actnet dataset)")
    meta = json.loads(raw)
    if meta.get("format") != FORMAT or int(meta.get("version", -1)) != VERSION:
        raise ValueError(f"{path}: unsupported dataset format {meta.get('format')!r} version {meta.get('version')}")
    return meta


def load_dataset(path: str | Path) -> Dataset:
    """Read a dataset: X, y as float32 matrices (one copy from the columnar file)."""
    meta = read_metadata(path)
    spec = spec_from_dict(meta["features"])
    try:
        table = pq.read_table(path)
    except (pa.ArrowException, OSError) as exc:  # a file damaged after its footer was written
        raise ValueError(f"{path}: the dataset's rows cannot be read, the file is damaged ({_one_line(exc)})") from None
    if table.num_rows == 0:
        raise ValueError(f"{path}: the dataset has no rows")
    missing = [c for c in ["step", "time", "contact"] + spec.feature_columns() + spec.label_columns() if c not in table.column_names]
    if missing:
        raise ValueError(f"{path}: missing columns {missing[:6]}{' ...' if len(missing) > 6 else ''}")
    X = _matrix(table, spec.feature_columns())
    y = _matrix(table, spec.label_columns())
    for values, names in ((X, spec.feature_columns()), (y, spec.label_columns())):
        _check_finite(path, values, names, table)
    try:
        return Dataset(
            spec=spec, X=X, y=y, runs=meta["runs"],
            step=table.column("step").to_numpy().astype(np.int32),
            time=table.column("time").to_numpy().astype(np.float32),
            contact=table.column("contact").to_numpy(zero_copy_only=False).astype(bool),
            meta={k: v for k, v in meta.items() if k not in ("runs", "features")},
        )  # fmt: skip
    except ValueError as exc:
        raise ValueError(f"{path}: {exc} (the metadata does not match the rows: file edited or truncated?)") from None


def spec_from_dict(d: dict) -> FeatureSpec | JointedFeatureSpec:
    """The feature spec a dataset's metadata describes (its ``body``: free if absent)."""
    body = d.get("body", "free")
    if body == "jointed":
        return JointedFeatureSpec.from_dict(d)
    if body != "free":
        raise ValueError(f"features for an unknown body {body!r} (this actnet has free and jointed)")
    return FeatureSpec.from_dict(d)


def find_dataset(path: str | Path) -> Path:
    """``path`` itself, or the one ``.parquet`` file in the folder ``path`` (a run folder)."""
    path = Path(path)
    if path.is_dir():
        found = sorted(path.glob("*.parquet"))
        if len(found) != 1:
            raise IsADirectoryError(f"{path} is a folder, not a dataset file: {_parquet_hint(path)}")
        return found[0]
    return path


def _parquet_hint(folder: Path) -> str:
    found = sorted(p.name for p in folder.glob("*.parquet"))
    if not found:
        return "it holds no .parquet file"
    return f"name one of its .parquet files ({', '.join(found[:5])}{' ...' if len(found) > 5 else ''})"


def _check_finite(path: Path, values: np.ndarray, names: list[str], table: pa.Table) -> None:
    """Refuse NaN or infinity in a dataset, naming the first bad column and row."""
    bad = ~np.isfinite(values)
    if not bad.any():
        return
    row, col = np.argwhere(bad)[0]
    clip = table.column("clip")[int(row)].as_py() if "clip" in table.column_names else "?"
    raise ValueError(
        f"{path}: non-finite value {values[row, col]} in column {names[col]!r}, row {row} (clip {clip!r}); "
        f"{int(bad.sum())} non-finite values in all"
    )


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def _matrix(table: pa.Table, names: list[str]) -> np.ndarray:
    out = np.empty((table.num_rows, len(names)), dtype=np.float32)
    for j, name in enumerate(names):
        out[:, j] = table.column(name).to_numpy()
    return out
