"""Datasets as the thesis's CSV files: ``X.csv`` (features), ``y.csv`` (labels), ``runs.json``.

Layout of each CSV file (comma separated, one line per control step, runs one after another):

    step,Hips.err_pos.x,Hips.err_pos.y,...        header: "step" + actnet's column names
    0,0.0123456789,...                            the step within its run (integer), then values

Values are written with ``%.9g``, which round-trips float32 exactly. Units are those of the
feature spec (see :mod:`actnet.data.features`): metres, degrees (``thesis``) or radians
(``rotvec``), m/s, rad/s.

``runs.json`` beside the CSV files holds what the CSV layout cannot: the runs (clip, mirrored,
rows, duration_s, ...), the feature spec, the dataset's meta (dt, seed, ...), the rows where the
follower touched something (``contact_ranges``, half-open row ranges) and, when it is not ``step · dt``, the time column.

:func:`import_csv` also reads files without ``runs.json`` (the thesis's own files): runs start
wherever the step does not increase by exactly 1 (named ``run000``, ``run001``, ...), the
feature spec comes from the header names when they are actnet's, else from the column count
(96 feature columns = 16 bones × 6, 192 = 16 bones × 12 with velocities).
"""

from __future__ import annotations

import csv
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv

from ..io import atomic_path
from ..rig import BONE_INDEX, BONES
from .features import FeatureSpec
from .store import Dataset

SIDECAR = "runs.json"
SIDECAR_FORMAT = "actnet-csv"
SIDECAR_VERSION = 1
_CHUNK = 8192
_X_KINDS = ("err_pos", "err_rot", "cur_vel", "cur_angvel")
_Y_KINDS = ("vel", "angvel")


# ----------------------------------------------------------------------------- export


def export_csv(dataset: Dataset, out_dir: str | Path) -> tuple[Path, Path]:
    """Write ``dataset`` as ``out_dir/X.csv``, ``out_dir/y.csv`` and ``out_dir/runs.json``.

    Each file is written to a temporary file and renamed when complete. Returns the paths of
    ``X.csv`` and ``y.csv``. Raises ValueError if X or y holds NaN or Inf (the format, like the
    importer, admits finite values only).
    """
    out_dir = Path(out_dir)
    spec = dataset.spec
    step = np.asarray(dataset.step).astype(np.int64)
    x_path, y_path = out_dir / "X.csv", out_dir / "y.csv"
    for name, arr, cols in (("X", dataset.X, spec.feature_columns()), ("y", dataset.y, spec.label_columns())):
        _check_finite_export(name, np.asarray(arr), cols)
    sidecar = _dumps(_sidecar(dataset, x_path.name, y_path.name))  # fails before any file is written
    _write_matrix(x_path, step, np.asarray(dataset.X, np.float32), spec.feature_columns())
    _write_matrix(y_path, step, np.asarray(dataset.y, np.float32), spec.label_columns())
    with atomic_path(out_dir / SIDECAR) as tmp:
        tmp.write_text(sidecar)
    return x_path, y_path


def _check_finite_export(name: str, arr: np.ndarray, cols: list[str]) -> None:
    bad = np.argwhere(~np.isfinite(arr))
    if len(bad):
        r, c = (int(v) for v in bad[0])
        raise ValueError(f"{name} row {r}, column {cols[c]!r} is {arr[r, c]}: CSV export admits finite values only ({len(bad)} such values)")


def _write_matrix(path: Path, step: np.ndarray, values: np.ndarray, columns: list[str]) -> None:
    """One CSV file: header ``step,<columns>``, then ``step, values (%.9g)`` per row."""
    fmt = "%d" + ",%.9g" * values.shape[1] + "\n"
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        f.write(",".join(["step", *columns]) + "\n")
        for s in range(0, len(values), _CHUNK):
            rows = values[s : s + _CHUNK].tolist()
            f.write("".join(fmt % (k, *r) for k, r in zip(step[s : s + _CHUNK].tolist(), rows)))


def _sidecar(dataset: Dataset, x_name: str, y_name: str) -> dict:
    step = np.asarray(dataset.step).astype(np.int64)
    time = np.asarray(dataset.time, np.float32)
    default_time = (step * dataset.dt).astype(np.float32)
    return {
        "format": SIDECAR_FORMAT,
        "version": SIDECAR_VERSION,
        "files": {"X": x_name, "y": y_name},
        "rows": len(dataset),
        "features": dataset.spec.to_dict(),
        "runs": dataset.runs,
        "meta": dataset.meta,
        "contact_ranges": _ranges(np.asarray(dataset.contact, bool)),
        "time": "step*dt" if np.array_equal(time, default_time) else time.astype(np.float64).tolist(),
    }


def _ranges(mask: np.ndarray) -> list[list[int]]:
    """Half-open ``[start, stop]`` row ranges where ``mask (N,)`` is True."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return edges.reshape(-1, 2).tolist()


def _dumps(side: dict) -> str:
    """JSON with one line per top-level key, and one line per item of a top-level list."""
    dump = lambda v: json.dumps(v, default=_json_default)  # noqa: E731
    lines = []
    for k, v in side.items():
        if isinstance(v, list) and v:
            v = "[\n  " + ",\n  ".join(dump(i) for i in v) + "\n ]"
        else:
            v = dump(v)
        lines.append(f" {json.dumps(k)}: {v}")
    return "{\n" + ",\n".join(lines) + "\n}\n"


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"runs.json: cannot store {type(o).__name__} value {o!r}")


# ----------------------------------------------------------------------------- import


def import_csv(
    x_path: str | Path, y_path: str | Path, features: str | FeatureSpec | None = None, dt: float | None = None
) -> Dataset:
    """Read ``X.csv`` and ``y.csv`` (the layout :func:`export_csv` writes, or the thesis's).

    Args:
        x_path, y_path: the feature and label files. A header line is optional: a first line
            of numbers only is data.
        features: the feature set (``"thesis"`` or ``"rotvec"``) of files without ``runs.json``,
            default ``"thesis"`` (the CSV layout is the thesis's). A :class:`FeatureSpec` also
            fixes ``heading_frame`` (assumed False otherwise: the files cannot tell), or the
            bones of files with foreign column names; its bones and velocities must match the
            files. With ``runs.json`` it must agree with the spec stored there.
        dt: control step (s) of files without ``runs.json``, default 0.02; it sets ``time =
            step · dt`` and the runs' ``duration_s``. With ``runs.json`` it must agree.

    Returns:
        The dataset: X ``(N, F)``, y ``(N, 6·bones)`` float32, step ``(N,)`` int32, time ``(N,)``
        float32 (s), contact ``(N,)`` bool (all False without ``runs.json``).

    Raises:
        FileNotFoundError: a file is missing.
        ValueError: naming file, line and column: a non-numeric, NaN or Inf value, a wrong
            column count, a non-integer step, different row counts or steps in X and y, a
            header or ``runs.json`` that does not fit.
    """
    xt, yt = _read_table(Path(x_path)), _read_table(Path(y_path))
    _check_pair(xt, yt)
    sidecar_path = xt.path.parent / SIDECAR
    if sidecar_path.is_file():
        return _with_sidecar(sidecar_path, xt, yt, features, dt)
    spec = _infer_spec(xt, yt, features)
    dt = 0.02 if dt is None else _check_dt(dt)
    step = xt.step
    return Dataset(
        spec=spec, X=xt.values, y=yt.values, runs=_infer_runs(step, dt), step=step.astype(np.int32),
        time=(step * dt).astype(np.float32), contact=np.zeros(len(step), dtype=bool),
        meta={"dt": dt, "source": {"X": str(xt.path), "y": str(yt.path)}},
    )  # fmt: skip


@dataclass
class _Table:
    """One CSV file read: ``header`` (stripped names after the step column, None if the file
    has no header line), ``step`` ``(N,)`` int64, ``values`` ``(N, C)`` float32."""

    path: Path
    header: list[str] | None
    step: np.ndarray
    values: np.ndarray

    def line_of_row(self, r: int) -> int:
        """The 1-based line of data row ``r`` (skipping blank lines, as the reader does)."""
        return _line_of_row(self.path, r, self.header is not None)

    def column(self, j: int) -> str:
        """``column 3 (Hips.err_pos.y)`` for 0-based column ``j`` (0 is the step)."""
        return _column_label(j, None if self.header is None else ["step", *self.header])


def _check_dt(dt: float) -> float:
    dt = float(dt)
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt}")
    return dt


def _read_table(path: Path) -> _Table:
    """Read one CSV file (fast path: pyarrow; on failure a line scan names the bad cell)."""
    if not path.is_file():
        raise FileNotFoundError(f"CSV file not found: {path}")
    first = _first_line(path)
    has_header = not all(_is_number(v) for v in first)
    ncols = len(first)
    if ncols < 2:
        raise ValueError(f"{path} line 1: {ncols} column(s); expected a step column and at least one value column")
    names = [f"c{j}" for j in range(ncols)]
    types = {n: (pa.float64() if j == 0 else pa.float32()) for j, n in enumerate(names)}
    try:
        table = pacsv.read_csv(
            path,
            read_options=pacsv.ReadOptions(column_names=names, skip_rows=1 if has_header else 0),
            convert_options=pacsv.ConvertOptions(column_types=types, null_values=[], strings_can_be_null=False, quoted_strings_can_be_null=False),
        )  # fmt: skip
    except pa.ArrowInvalid as exc:
        _locate_error(path, ncols, first if has_header else None)
        raise ValueError(f"{path}: cannot read CSV ({exc})") from None
    values = np.empty((table.num_rows, ncols - 1), dtype=np.float32)
    for j in range(1, ncols):
        values[:, j - 1] = table.column(j).to_numpy()
    raw_step = table.column(0).to_numpy()
    t = _Table(path, [h.strip() for h in first[1:]] if has_header else None, np.zeros(0, np.int64), values)
    _check_values(t, raw_step)
    t.step = raw_step.astype(np.int64)
    return t


def _first_line(path: Path) -> list[str]:
    with open(path, newline="", encoding="utf-8-sig") as f:
        row = next(csv.reader(f), None)
    if row is None:
        raise ValueError(f"{path}: file is empty (expected a header or data line)")
    return row


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def _column_label(j: int, header: list[str] | None) -> str:
    """``column 3 (Hips.err_pos.y)`` for 0-based column ``j`` of a full header row."""
    name = f" ({header[j].strip()})" if header is not None and j < len(header) else ""
    return f"column {j + 1}{name}"


def _check_values(t: _Table, step: np.ndarray) -> None:
    """Raise naming the first non-integer step, or NaN / Inf value."""
    bad = ~np.isfinite(step) | (step != np.round(step)) | (np.abs(step) > np.iinfo(np.int32).max)
    if bad.any():
        r = int(np.argmax(bad))
        raise ValueError(f"{t.path} line {t.line_of_row(r)}, {t.column(0)}: step {float(step[r])!r} is not an integer")
    bad_rows = ~np.isfinite(t.values).all(axis=1)
    if bad_rows.any():
        r = int(np.argmax(bad_rows))
        c = int(np.argmax(~np.isfinite(t.values[r])))
        raise ValueError(
            f"{t.path} line {t.line_of_row(r)}, {t.column(c + 1)}: value {t.values[r, c]} is not finite "
            "(NaN, Inf, or beyond float32's range)"
        )


def _data_rows(path: Path, has_header: bool):
    """``(line, fields)`` of each non-blank data line (slow; for error reports only)."""
    with open(path, newline="", encoding="utf-8-sig") as f:
        reader = csv.reader(f)
        for row in reader:
            if reader.line_num == 1 and has_header:
                continue
            if row:
                yield reader.line_num, row


def _line_of_row(path: Path, r: int, has_header: bool) -> int:
    for i, (line, _) in enumerate(_data_rows(path, has_header)):
        if i == r:
            return line
    return -1


def _locate_error(path: Path, ncols: int, header: list[str] | None) -> None:
    """Raise ValueError at the first malformed cell of ``path``."""
    for line, row in _data_rows(path, header is not None):
        if len(row) != ncols:
            raise ValueError(f"{path} line {line}: {len(row)} columns, expected {ncols} (as in line 1)")
        for j, v in enumerate(row):
            if not _is_number(v):
                raise ValueError(f"{path} line {line}, {_column_label(j, header)}: {v!r} is not a number")


def _check_pair(xt: _Table, yt: _Table) -> None:
    """X and y must have the same rows and the same step column."""
    if len(xt.step) != len(yt.step):
        raise ValueError(f"{xt.path} has {len(xt.step)} data rows but {yt.path} has {len(yt.step)}; they must match row for row")
    diff = np.flatnonzero(xt.step != yt.step)
    if len(diff):
        r = int(diff[0])
        raise ValueError(
            f"step column differs at data row {r}: {xt.path} line {xt.line_of_row(r)}, column 1 has {xt.step[r]}; "
            f"{yt.path} line {yt.line_of_row(r)}, column 1 has {yt.step[r]}"
        )


def _infer_runs(step: np.ndarray, dt: float) -> list[dict]:
    """Runs start at row 0 and wherever the step does not increase by exactly 1."""
    if len(step) == 0:
        return []
    starts = np.concatenate([[0], np.flatnonzero(np.diff(step) != 1) + 1, [len(step)]])
    rows = np.diff(starts)
    return [{"clip": f"run{i:03d}", "mirrored": False, "rows": int(n), "duration_s": float(n * dt)} for i, n in enumerate(rows)]


# ----------------------------------------------------------------------------- feature spec


_NAME = re.compile(r"^(\w+)\.(\w+)\.([xyz])$")


def _parse_names(path: Path, names: list[str], kinds: tuple[str, ...]) -> list[tuple[str, str]] | None:
    """``[(bone, kind), ...]`` if ``names`` are actnet column names, None if none of them is;
    raises naming the column if only some are."""
    parsed = []
    for j, name in enumerate(names):
        m = _NAME.match(name)
        ok = m is not None and m.group(1) in BONE_INDEX and m.group(2) in kinds
        parsed.append((m.group(1), m.group(2)) if ok else None)
    if all(p is None for p in parsed):
        return None
    for j, p in enumerate(parsed):
        if p is None:
            raise ValueError(
                f"{path} line 1, column {j + 2}: header {names[j]!r} is not an actnet column name "
                f"(<Bone>.<{'|'.join(kinds)}>.<x|y|z>, bones {list(BONES)}) like the other columns"
            )
    return parsed  # type: ignore[return-value]


def _infer_spec(xt: _Table, yt: _Table, features) -> FeatureSpec:
    """The feature spec of files without ``runs.json``: from actnet header names, else from
    the X column count (or ``features`` if a FeatureSpec); checked against the y columns."""
    name, heading = _features_arg(features)
    parsed = _parse_names(xt.path, xt.header, _X_KINDS) if xt.header is not None else None
    if parsed is not None:
        bones = tuple(dict.fromkeys(b for b, _ in parsed))
        velocities = any(k in ("cur_vel", "cur_angvel") for _, k in parsed)
        spec = _make_spec(xt.path, name, heading, velocities, bones)
        _check_names(xt.path, xt.header, spec.feature_columns())
    else:
        spec = _spec_from_count(xt.path, xt.values.shape[1], name, heading, features)
    if isinstance(features, FeatureSpec) and (features.bones, features.velocities) != (spec.bones, spec.velocities):
        raise ValueError(
            f"{xt.path}: the columns hold bones {list(spec.bones)}, velocities={spec.velocities}; "
            f"features= says bones {list(features.bones)}, velocities={features.velocities}"
        )
    _check_y(yt, spec)
    return spec


def _features_arg(features) -> tuple[str, bool]:
    """(feature set name, heading_frame) from the ``features`` argument."""
    if features is None:
        return "thesis", False
    if isinstance(features, FeatureSpec):
        return features.name, features.heading_frame
    return FeatureSpec(str(features)).name, False


def _make_spec(path: Path, name: str, heading: bool, velocities: bool, bones: tuple[str, ...]) -> FeatureSpec:
    try:
        return FeatureSpec(name, heading_frame=heading, velocities=velocities, bones=bones)
    except ValueError as exc:
        raise ValueError(f"{path} line 1: header bones do not form a feature spec: {exc}") from None


def _check_names(path: Path, names: list[str], expected: list[str]) -> None:
    """Header names (after the step column) must equal the spec's columns, in order."""
    if len(names) != len(expected):
        raise ValueError(f"{path} line 1: {len(names) + 1} columns, expected {len(expected) + 1} (step, {expected[0]}, ..., {expected[-1]})")
    for j, (got, want) in enumerate(zip(names, expected)):
        if got != want:
            raise ValueError(f"{path} line 1, column {j + 2}: header {got!r}, expected {want!r} (per bone, in rig order)")


def _spec_from_count(path: Path, n: int, name: str, heading: bool, features) -> FeatureSpec:
    """Spec of X files with foreign (or no) column names, from their ``n`` value columns:
    ``features`` if a FeatureSpec, else 96 → 16 bones × 6, 192 → 16 bones × 12 (velocities)."""
    if isinstance(features, FeatureSpec):
        spec = features
    elif n in (96, 192):
        spec = FeatureSpec(name, heading_frame=heading, velocities=n == 192)
    else:
        raise ValueError(
            f"{path} line 1: {n} feature columns after the step column; without actnet header names or runs.json "
            "only 96 (16 bones × 6) or 192 (16 bones × 12, with velocities) can be read; pass features=FeatureSpec(...)"
        )
    if spec.num_features != n:
        raise ValueError(f"{path} line 1: {n} feature columns after the step column, the feature spec {spec} has {spec.num_features}")
    return spec


def _check_y(yt: _Table, spec: FeatureSpec) -> None:
    """y's columns must be the spec's labels: by name if actnet's, else by count."""
    expected = spec.label_columns()
    if yt.header is not None and _parse_names(yt.path, yt.header, _Y_KINDS) is not None:
        _check_names(yt.path, yt.header, expected)
    elif yt.values.shape[1] != len(expected):
        raise ValueError(
            f"{yt.path} line 1: {yt.values.shape[1]} label columns after the step column, expected {len(expected)} "
            f"(6 per bone × {len(spec.bones)} bones)"
        )


# ----------------------------------------------------------------------------- runs.json


def _with_sidecar(sidecar_path: Path, xt: _Table, yt: _Table, features, dt) -> Dataset:
    """The dataset from the CSV arrays and ``runs.json``."""
    side = _load_sidecar(sidecar_path)
    spec = _sidecar_spec(sidecar_path, side)
    _check_against_sidecar(sidecar_path, spec, side, features, dt, len(xt.step))
    for t, expected in ((xt, spec.feature_columns()), (yt, spec.label_columns())):
        if t.header is not None:
            _check_names(t.path, t.header, expected)
        elif t.values.shape[1] != len(expected):
            raise ValueError(f"{t.path}: {t.values.shape[1]} value columns, {sidecar_path} says {len(expected)}")
    meta = dict(side.get("meta", {}))
    time = _sidecar_time(sidecar_path, side, xt.step, float(meta.get("dt", 0.02)))
    contact = _sidecar_contact(sidecar_path, side, len(xt.step))
    try:
        return Dataset(spec=spec, X=xt.values, y=yt.values, runs=side["runs"], step=xt.step.astype(np.int32), time=time, contact=contact, meta=meta)
    except ValueError as exc:
        raise ValueError(f"{sidecar_path}: does not fit {xt.path}: {exc}") from None


def _sidecar_contact(path: Path, side: dict, n: int) -> np.ndarray:
    """``(N,)`` bool from the ``contact_ranges`` ``[[start, stop], ...]`` of ``runs.json``."""
    contact = np.zeros(n, dtype=bool)
    for i, r in enumerate(side.get("contact_ranges", [])):
        if not (isinstance(r, list) and len(r) == 2 and 0 <= r[0] < r[1] <= n):
            raise ValueError(f"{path}: contact_ranges[{i}] = {r!r} is not a row range [start, stop] within 0..{n}")
        contact[r[0] : r[1]] = True
    return contact


def _load_sidecar(path: Path) -> dict:
    try:
        side = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} line {exc.lineno}, column {exc.colno}: invalid JSON ({exc.msg})") from None
    if not isinstance(side, dict) or side.get("format") != SIDECAR_FORMAT or int(side.get("version", -1)) != SIDECAR_VERSION:
        raise ValueError(f"{path}: not an actnet CSV sidecar (format {SIDECAR_FORMAT!r} version {SIDECAR_VERSION})")
    for key in ("features", "runs", "rows"):
        if key not in side:
            raise ValueError(f"{path}: missing key {key!r}")
    return side


def _sidecar_spec(path: Path, side: dict) -> FeatureSpec:
    try:
        return FeatureSpec.from_dict(side["features"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: bad 'features' entry: {exc}") from None


def _check_against_sidecar(path: Path, spec: FeatureSpec, side: dict, features, dt, rows: int) -> None:
    if int(side["rows"]) != rows:
        raise ValueError(f"{path} says {side['rows']} rows, the CSV files hold {rows}: the sidecar belongs to other files")
    if features is not None:
        want = features if isinstance(features, FeatureSpec) else FeatureSpec(str(features), spec.heading_frame, spec.velocities, spec.bones)
        if want != spec:
            raise ValueError(f"features={features!r} disagrees with {path}, which says {spec}")
    side_dt = float(side.get("meta", {}).get("dt", 0.02))
    if dt is not None and not math.isclose(float(dt), side_dt, rel_tol=1e-9):
        raise ValueError(f"dt={dt} disagrees with {path}, which says dt={side_dt}")


def _sidecar_time(path: Path, side: dict, step: np.ndarray, dt: float) -> np.ndarray:
    raw = side.get("time", "step*dt")
    if raw == "step*dt":
        return (step * dt).astype(np.float32)
    time = np.asarray(raw, dtype=np.float32)
    if time.shape != step.shape:
        raise ValueError(f"{path}: 'time' has {time.size} values, the CSV files hold {len(step)} rows")
    return time
