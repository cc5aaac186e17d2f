"""Writing model bundles (:func:`save_bundle`: the export graph, ONNX export, the check
against PyTorch) and running them in PyTorch (:func:`torch_predict`, :func:`check_bundle`).
The format, and reading and running bundles with ONNX Runtime alone, are in
:mod:`actnet.nn.bundle`."""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from .. import __version__
from ..data.features import FeatureSpec
from ..data.scaling import Scaler
from .bundle import (
    BATCH_DIM, CHECK_BATCHES, CHECK_SEED, FORMAT, INPUT_NAME, META_FILE, ONNX_FILE, OPSET, OUTPUT_NAME, RTOL,
    SCHEMA_VERSION, WEIGHTS_FILE, Bundle, BundleError, OnnxRunner, _check_graph_io, load_bundle, relative_difference,
    sha256_file,
)  # fmt: skip
from .models import ModelConfig, build_model, count_parameters
# ---------------------------------------------------------------------------------------------
# The export graph


class ExportModule(nn.Module):
    """The network with the scalers around it: raw features in, raw velocities out.

    ``forward(x)`` maps raw features ``(batch, seq, F)`` float32 to raw velocities
    ``(batch, L)`` float32 as ``model((x - x_offset) * x_scale) / y_scale + y_offset``; the four
    ``(F,)`` / ``(L,)`` vectors are float32 constant buffers (they become ONNX initializers).
    """

    def __init__(self, model: nn.Module, x_scaler: Scaler, y_scaler: Scaler) -> None:
        super().__init__()
        self.model = model
        for prefix, s in (("x", x_scaler), ("y", y_scaler)):
            self.register_buffer(f"{prefix}_offset", torch.tensor(np.asarray(s.offset, np.float32)))
            self.register_buffer(f"{prefix}_scale", torch.tensor(np.asarray(s.scale, np.float32)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        scaled = (x - self.x_offset) * self.x_scale
        return self.model(scaled) / self.y_scale + self.y_offset


# ---------------------------------------------------------------------------------------------
# Writing


def save_bundle(
    out_dir: str | Path,
    model: nn.Module,
    model_config: ModelConfig,
    spec: FeatureSpec,
    x_scaler: Scaler,
    y_scaler: Scaler,
    dt: float,
    metrics: dict | None = None,
    data_fingerprint: str = "",
    training: dict | None = None,
    verify: bool = True,
) -> Path:
    """Write a bundle directory ``out_dir`` atomically and return its path.

    Args:
        out_dir: the bundle directory; an existing *bundle* there is replaced (a non-empty
            directory without ``bundle.json`` is refused, never deleted).
        model: the trained network (scaled ``(batch, seq, F)`` → scaled ``(batch, L)``); its
            ``state_dict`` is copied into a fresh model built from ``model_config`` (float32,
            CPU, eval mode), so ``model`` itself is left untouched.
        model_config: the architecture (must agree with ``spec``).
        spec: the features the model reads.
        x_scaler: fitted on raw features, ``F`` columns.
        y_scaler: fitted on raw labels, ``L = 6 · bones`` columns.
        dt: the control step (s).
        metrics: JSON-able numbers from the trainer (numpy scalars accepted; NaN / inf are
            written as null so the file stays standard JSON).
        data_fingerprint: :func:`fingerprint` of the training data.
        training: free-form JSON-able provenance (config, trial, iterations ...).
        verify: before publishing, load the temporary bundle and run :func:`check_bundle`
            (ONNX Runtime vs PyTorch); a failure leaves nothing behind.

    Raises:
        BundleError: inconsistent inputs, export or verification failure; ``out_dir`` is then
            unchanged (no half-written bundle, no temporary directory).
    """
    out_dir = Path(out_dir)
    _check_inputs(model_config, spec, x_scaler, y_scaler, dt)
    if out_dir.exists():
        if not out_dir.is_dir():
            raise BundleError(f"{out_dir}: exists and is not a directory; refusing to replace it with a bundle")
        if any(out_dir.iterdir()) and not (out_dir / META_FILE).is_file():
            raise BundleError(f"{out_dir}: a non-empty directory that is not a bundle (no {META_FILE}); refusing to replace it")
    meta_common = {
        "metrics": _jsonable(metrics or {}, "metrics"),
        "data_fingerprint": str(data_fingerprint),
        "training": _jsonable(training or {}, "training"),
    }
    fresh = _fresh_model(model, model_config)

    def build(tmp: Path) -> None:
        _write_weights(fresh, tmp / WEIGHTS_FILE)
        ops, opset = _export_onnx(fresh, x_scaler, y_scaler, model_config, tmp / ONNX_FILE)
        meta = _metadata(model_config, spec, x_scaler, y_scaler, dt, ops, opset, count_parameters(fresh), meta_common)
        meta["sha256"] = {"weights": sha256_file(tmp / WEIGHTS_FILE), "onnx": sha256_file(tmp / ONNX_FILE)}
        (tmp / META_FILE).write_text(json.dumps(meta, indent=2, allow_nan=False) + "\n", encoding="utf-8")
        if verify:
            check_bundle(tmp)

    return write_bundle_dir(out_dir, build, "the bundle")


def write_bundle_dir(out_dir: Path, build, what: str) -> Path:
    """Build a bundle directory with ``build(tmp)`` in a temporary directory beside
    ``out_dir``, then move it into place (:func:`_publish`); on any failure the temporary
    directory goes and ``out_dir`` is as it was. Errors other than :class:`BundleError` are
    wrapped in one that names ``out_dir`` and ``what``."""
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".tmp", dir=out_dir.parent))
    try:
        build(tmp)
        _publish(tmp, out_dir)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, BundleError) or not isinstance(exc, Exception):
            raise
        raise BundleError(f"{out_dir}: saving {what} failed: {type(exc).__name__}: {exc}") from exc
    return out_dir


def _check_inputs(cfg: ModelConfig, spec: FeatureSpec, xs: Scaler, ys: Scaler, dt: float) -> None:
    if not isinstance(cfg, ModelConfig) or not isinstance(spec, FeatureSpec):
        raise BundleError("save_bundle needs a ModelConfig and a FeatureSpec")
    if cfg.num_bones != len(spec.bones) or cfg.per_bone != spec.per_bone:
        raise BundleError(
            f"architecture (num_bones={cfg.num_bones}, per_bone={cfg.per_bone}) does not fit the features "
            f"({len(spec.bones)} bones, {spec.per_bone} values per bone)"
        )
    if np.shape(xs.offset) != (cfg.num_features,) or np.shape(xs.scale) != (cfg.num_features,):
        raise BundleError(f"x scaler has {np.shape(xs.offset)} columns, the model reads F = {cfg.num_features}")
    if np.shape(ys.offset) != (cfg.num_outputs,) or np.shape(ys.scale) != (cfg.num_outputs,):
        raise BundleError(f"y scaler has {np.shape(ys.offset)} columns, the model writes L = {cfg.num_outputs}")
    for name, s in (("x", xs), ("y", ys)):
        if not (np.all(np.isfinite(s.offset)) and np.all(np.isfinite(s.scale)) and np.all(np.asarray(s.scale) != 0)):
            raise BundleError(f"{name} scaler: offset/scale must be finite and scale non-zero")
    if not isinstance(dt, (int, float, np.floating)) or isinstance(dt, bool) or not math.isfinite(dt) or dt <= 0:
        raise BundleError(f"dt must be a positive number of seconds, got {dt!r}")


def _fresh_model(model: nn.Module, cfg: ModelConfig) -> nn.Module:
    """A new CPU float32 eval-mode model of ``cfg`` holding ``model``'s weights (checks that the
    model is the architecture the bundle will claim). ``torch.compile`` and DataParallel /
    DistributedDataParallel wrappers are looked through."""
    model = getattr(model, "_orig_mod", model)
    if isinstance(model, (nn.DataParallel, nn.parallel.DistributedDataParallel)):
        model = model.module
    state = {k: (v.detach().to("cpu", torch.float32) if v.is_floating_point() else v.detach().cpu()) for k, v in model.state_dict().items()}
    return _model_with(cfg, state, "the model's weights do not fit model_config")


def _model_with(cfg: ModelConfig, state: dict, mismatch: str) -> nn.Module:
    """A new eval-mode model of ``cfg`` with ``state`` loaded strictly; a mismatch raises
    :class:`BundleError` starting with ``mismatch``."""
    model = build_model(cfg)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        msg = str(exc).replace("\n", " ")
        raise BundleError(f"{mismatch} ({msg})") from None
    return model.eval()


def _write_weights(model: nn.Module, path: Path) -> None:
    from safetensors.torch import save_file

    state = {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
    save_file(state, str(path), metadata={"format": "pt", "producer": f"actnet {__version__}"})


def _export_onnx(model: nn.Module, xs: Scaler, ys: Scaler, cfg: ModelConfig, path: Path) -> tuple[list[str], int]:
    """Export raw → raw to ``path`` (opset 15, dynamic batch); returns (sorted op types, opset)."""
    import onnx

    wrapper = ExportModule(model, xs, ys).eval()
    # A batch of 2 (not 1) so nothing batch-sized can be mistaken for a broadcastable 1;
    # check_bundle runs batches of 1 and 7 against PyTorch.
    example = torch.zeros(2, cfg.seq_length, cfg.num_features)
    with warnings.catch_warnings(), torch.no_grad():
        # The legacy exporter warns about itself, LSTM internals and constant folding; the
        # result is checked numerically instead.
        warnings.simplefilter("ignore")
        torch.onnx.export(
            wrapper, (example,), str(path), opset_version=OPSET, dynamo=False,
            input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
            dynamic_axes={INPUT_NAME: {0: BATCH_DIM}, OUTPUT_NAME: {0: BATCH_DIM}},
            do_constant_folding=True, export_params=True,
        )  # fmt: skip
    proto = onnx.load(str(path))
    proto.producer_name = "actnet"
    proto.producer_version = __version__
    proto.doc_string = "actnet bundle: raw features (batch, seq, F) float32 -> raw velocities (batch, 6*bones) float32 [v m/s, w rad/s per bone]"
    del proto.metadata_props[:]
    for k, v in (("actnet_format", FORMAT), ("actnet_schema_version", str(SCHEMA_VERSION))):
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.checker.check_model(proto, full_check=True)
    onnx.save(proto, str(path))
    ops, opset = _onnx_ops(proto, path)
    return ops, opset


def _onnx_ops(proto, path: Path) -> tuple[list[str], int]:
    """Op types of ``proto`` after checking they are all standard ONNX ops (default domain,
    defined at the model's opset) and the opset is <= 15."""
    import onnx

    opsets = {o.domain or "ai.onnx": o.version for o in proto.opset_import}
    opset = opsets.get("ai.onnx")
    if opset is None or opset > OPSET:
        raise BundleError(f"{path}: ONNX opset {opset} (need the default domain at opset <= {OPSET})")
    others = sorted(set(opsets) - {"ai.onnx"})
    if others:
        raise BundleError(f"{path}: imports non-standard op domains {others}")
    ops = set()
    for node in _all_nodes(proto.graph):
        if node.domain not in ("", "ai.onnx"):
            raise BundleError(f"{path}: node {node.name!r} uses non-standard op {node.domain}.{node.op_type}")
        try:
            onnx.defs.get_schema(node.op_type, opset, "")
        except onnx.defs.SchemaError:
            raise BundleError(f"{path}: op {node.op_type!r} is not a standard ONNX op at opset {opset}") from None
        ops.add(node.op_type)
    return sorted(ops), int(opset)


def _all_nodes(graph):
    for node in graph.node:
        yield node
        for attr in node.attribute:
            if attr.g is not None and attr.HasField("g"):
                yield from _all_nodes(attr.g)
            for g in attr.graphs:
                yield from _all_nodes(g)


def _metadata(cfg, spec, xs, ys, dt, ops, opset, params, common) -> dict:
    units = spec.units()
    return {
        "schema_version": SCHEMA_VERSION,
        "format": FORMAT,
        "architecture": cfg.to_dict(),
        "features": spec.to_dict(),
        "bones": list(spec.bones),
        "dt": float(dt),
        "seq_length": cfg.seq_length,
        "inputs": {
            "name": INPUT_NAME,
            "shape": [BATCH_DIM, cfg.seq_length, cfg.num_features],
            "dtype": "float32",
            "units": (
                "raw, unscaled features exactly as the dataset stores them (the x scaler is inside "
                "model.onnx); window of seq_length rows, oldest first, the last row is the current "
                f"step; per bone, contiguous, rig order: {', '.join(spec.feature_columns()[: spec.per_bone])} ..."
            ),
            "column_units": {name: units[name] for name, _ in spec.vectors()},
            "columns": spec.feature_columns(),
        },
        "outputs": {
            "name": OUTPUT_NAME,
            "shape": [BATCH_DIM, cfg.num_outputs],
            "dtype": "float32",
            "units": (
                "raw commanded velocities of the current step (the inverse y scaler is inside "
                "model.onnx); per bone [v xyz (m/s), omega xyz (rad/s)], rig order, "
                + ("follower heading frame" if spec.heading_frame else "world frame (z up)")
            ),
            "columns": spec.label_columns(),
        },
        "scalers": {"x": xs.to_dict(), "y": ys.to_dict()},
        **common,
        "actnet_version": __version__,
        "params": int(params),
        "onnx_opset": opset,
        "onnx_ops": ops,
        "files": {"weights": WEIGHTS_FILE, "onnx": ONNX_FILE},
    }


def _publish(tmp: Path, out_dir: Path) -> None:
    """Move the finished ``tmp`` directory to ``out_dir``, replacing an existing bundle there
    (old one moved aside first, put back if the move fails, deleted after)."""
    if not out_dir.exists():
        os.replace(tmp, out_dir)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".old", dir=out_dir.parent))
    os.rmdir(old)
    os.replace(out_dir, old)
    try:
        os.replace(tmp, out_dir)
    except BaseException:
        os.replace(old, out_dir)
        raise
    shutil.rmtree(old, ignore_errors=True)


def _jsonable(value: Any, where: str) -> Any:
    """``value`` as plain JSON types (numpy scalars/arrays, tuples, paths converted; non-finite
    floats become None)."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist(), where)
    if isinstance(value, torch.Tensor):
        return _jsonable(value.detach().cpu().tolist(), where)
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, dict):
        return {str(k): _jsonable(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v, f"{where}[{i}]") for i, v in enumerate(value)]
    raise BundleError(f"{where}: value of type {type(value).__name__} cannot be written to {META_FILE}")


def torch_predict(bundle: Bundle, x: np.ndarray, model: nn.Module | None = None) -> np.ndarray:
    """The PyTorch reference of :meth:`OnnxRunner.predict`: raw ``x (batch, seq, F)`` →
    raw velocities ``(batch, 6·bones)`` float32, scaling done in numpy around the network
    (``model`` defaults to ``bundle.torch_model()``)."""
    model = model if model is not None else bundle.torch_model()
    scaled = bundle.x_scaler.transform(np.ascontiguousarray(x, dtype=np.float32))
    with torch.no_grad():
        out = model(torch.from_numpy(np.ascontiguousarray(scaled))).numpy()
    return bundle.y_scaler.inverse(out.astype(np.float32, copy=False))


def check_bundle(path: str | Path | Bundle) -> dict:
    """Load a bundle and prove that ``model.onnx`` reproduces the PyTorch model.

    Checks: the files and metadata (:func:`load_bundle`), ``onnx.checker``, opset <= 15 and
    standard ops only (and that they are those listed in ``bundle.json``), the declared input
    and output names and shapes (batch dynamic), and, on a fixed seeded batch of raw inputs
    (scaled inputs drawn ~N(0, 1), then mapped back to raw with the x scaler), ONNX Runtime
    against :func:`torch_predict` for batch sizes 1 and 7: per quantity (linear, angular
    velocity), ``max |onnx - torch| <= 1e-5 · max |torch|`` over the batch (:data:`RTOL`,
    :func:`relative_difference`).

    Returns:
        ``{"ok": True, "path", "max_rel_diff", "max_abs_diff", "rtol", "opset", "ops", "params",
        "batch_sizes", "input", "output", "files": {key: {"name", "bytes", "sha256"}}}``.

    Raises:
        BundleError: naming what failed.
    """
    import onnx

    bundle = path if isinstance(path, Bundle) else load_bundle(path)
    onnx_path = bundle.onnx_path
    try:
        proto = onnx.load(str(onnx_path))
        onnx.checker.check_model(proto, full_check=True)
    except Exception as exc:  # protobuf DecodeError, ValidationError, ...
        raise BundleError(f"{onnx_path}: not a valid ONNX model ({type(exc).__name__}: {exc})") from None
    ops, opset = _onnx_ops(proto, onnx_path)
    if not isinstance(bundle.meta["onnx_ops"], list) or ops != sorted(map(str, bundle.meta["onnx_ops"])):
        raise BundleError(f"{bundle.path / META_FILE}: field 'onnx_ops' {bundle.meta['onnx_ops']} differs from the ops in {onnx_path.name} {ops}")
    seq, f = bundle.input_shape
    _check_graph_io(proto.graph.input, INPUT_NAME, [BATCH_DIM, seq, f], onnx_path, "input")
    _check_graph_io(proto.graph.output, OUTPUT_NAME, [BATCH_DIM, bundle.num_outputs], onnx_path, "output")

    runner = OnnxRunner(bundle, threads=1)
    model = bundle.torch_model()
    rng = np.random.default_rng(CHECK_SEED)
    worst = worst_abs = 0.0
    for b in CHECK_BATCHES:
        scaled = rng.standard_normal((b, seq, f))
        raw = bundle.x_scaler.inverse(scaled).astype(np.float32)
        try:
            got = runner.predict(raw)
        except Exception as exc:
            raise BundleError(f"{onnx_path}: ONNX Runtime failed on a batch of {b} ({type(exc).__name__}: {exc})") from None
        want = torch_predict(bundle, raw, model)
        if got.shape != (b, bundle.num_outputs) or got.dtype != np.float32:
            raise BundleError(f"{onnx_path}: output {got.dtype} {got.shape} for a batch of {b}, expected float32 {(b, bundle.num_outputs)}")
        if not np.all(np.isfinite(want)):
            raise BundleError(f"{bundle.weights_path}: PyTorch gives non-finite outputs on the check batch")
        diff = relative_difference(got, want)
        worst = max(worst, diff)
        worst_abs = max(worst_abs, float(np.abs(got.astype(np.float64) - want).max()))
        if not diff <= RTOL:
            raise BundleError(f"{onnx_path}: ONNX Runtime and PyTorch differ on a batch of {b}: relative difference {diff:.3g} > {RTOL:g}")
    return {
        "ok": True,
        "path": str(bundle.path),
        "max_rel_diff": worst,
        "max_abs_diff": worst_abs,
        "rtol": RTOL,
        "opset": opset,
        "ops": ops,
        "params": count_parameters(model),
        "batch_sizes": list(CHECK_BATCHES),
        "input": {"name": INPUT_NAME, "shape": [BATCH_DIM, seq, f]},
        "output": {"name": OUTPUT_NAME, "shape": [BATCH_DIM, bundle.num_outputs]},
        "files": {
            key: {"name": bundle.meta["files"][key], "bytes": (bundle.path / bundle.meta["files"][key]).stat().st_size, "sha256": bundle.meta["sha256"][key]}
            for key in ("weights", "onnx")
        },
    }


def fingerprint(dataset) -> str:
    """Hex sha256 identifying a dataset's content: the feature spec, the shapes and
    little-endian float32 bytes of ``X (N, F)`` and ``y (N, L)``, and the run list (canonical
    JSON). The same data gives the same string on any machine; any changed value, row, run or
    feature definition gives another."""
    h = hashlib.sha256()
    h.update(b"actnet-dataset-fingerprint/1\0")
    h.update(json.dumps(dataset.spec.to_dict(), sort_keys=True, separators=(",", ":")).encode())
    for name, arr in (("X", dataset.X), ("y", dataset.y)):
        a = np.ascontiguousarray(arr, dtype="<f4")
        h.update(f"\0{name}{list(a.shape)}\0".encode())
        h.update(memoryview(a).cast("B"))
    runs = json.dumps(_jsonable(list(dataset.runs), "runs"), sort_keys=True, separators=(",", ":"), allow_nan=False)
    h.update(b"\0runs\0" + runs.encode())
    return h.hexdigest()
