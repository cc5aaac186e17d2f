"""Model bundles: a trained network as a directory that other programs can run.

A bundle is a directory of three files::

    bundle.json           what the model is: architecture, features, bones, dt, scalers,
                          input/output names, shapes and units, metrics, provenance, sha256s
    weights.safetensors   the PyTorch ``state_dict`` (float32, CPU; no pickle)
    model.onnx            ONNX opset 15, standard ops only (Unity Sentis, Unreal NNE, browsers,
                          ONNX Runtime), with the scalers folded in

``model.onnx`` takes **raw** features ``features (batch, seq, F)`` float32, exactly as a
dataset stores them (``F = per_bone · bones``, per bone ``[e_p xyz (m), e_r xyz (rad, or deg
for the thesis set)]`` then, with velocities, ``[v xyz (m/s), ω xyz (rad/s)]``), and returns
**raw** commanded velocities ``velocities (batch, 6 · bones)``, per bone ``[v xyz (m/s),
ω xyz (rad/s)]``. The batch dimension is dynamic. The graph computes::

    velocities = net((features - x_offset) * x_scale) / y_scale + y_offset

(the same float32 operations, in the same order, as :meth:`Scaler.transform` and
:meth:`Scaler.inverse`), so an engine needs no scaler code.

Writing is atomic at the directory level: the bundle is built and verified (ONNX Runtime
against PyTorch) in a temporary directory beside the destination and then renamed into place.

Loading never unpickles anything: weights come from safetensors, metadata from JSON, and every
file is checked against the sha256 recorded in ``bundle.json``.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from .. import __version__
from ..data.features import FeatureSpec
from ..data.scaling import Scaler
from .models import ModelConfig, build_model, count_parameters

SCHEMA_VERSION = 1
FORMAT = "actnet-bundle"
OPSET = 15
META_FILE = "bundle.json"
WEIGHTS_FILE = "weights.safetensors"
ONNX_FILE = "model.onnx"
INPUT_NAME = "features"
OUTPUT_NAME = "velocities"
BATCH_DIM = "batch"

#: Tolerance of :func:`check_bundle`. The outputs are split into their two quantities,
#: linear velocities (m/s, columns ``[v xyz]`` of every bone) and angular velocities (rad/s,
#: ``[ω xyz]``); for each, the largest absolute difference between ONNX Runtime and PyTorch
#: over the whole checked batch, divided by the largest PyTorch magnitude of that quantity in
#: the batch (the output scale), must be ``<= RTOL``:
#:
#:     max_{i in g} |onnx_i - torch_i|  <=  RTOL · max_{i in g} |torch_i|   for g in (v, ω)
#:
#: An element-wise relative bound (``|a - b| <= rtol·(|b| + 1e-3·max|b|)``) is not usable in
#: float32: outputs near zero are sums that cancel, and carry rounding errors of the size of
#: their terms (measured 1e-4 to 1.5e-4 in that measure for untrained dense and LSTM nets,
#: while the scale-relative difference was 0.5e-7 to 3.5e-7).
RTOL = 1e-5
CHECK_BATCHES = (1, 7)
CHECK_SEED = 0

REQUIRED_FIELDS = (
    "schema_version", "format", "architecture", "features", "bones", "dt", "seq_length",
    "inputs", "outputs", "scalers", "metrics", "data_fingerprint", "training",
    "actnet_version", "files", "sha256", "onnx_opset", "onnx_ops",
)  # fmt: skip


class BundleError(ValueError):
    """A bundle cannot be written, read or trusted; the message names the file and field."""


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
# Bundle (read side)


@dataclass
class Bundle:
    """A loaded, verified bundle.

    Attributes:
        path: the bundle directory.
        meta: the parsed ``bundle.json``.
        config: the architecture.
        spec: the features the model reads.
        x_scaler: raw features ``(F,)`` columns → network inputs.
        y_scaler: raw velocities ``(L,)`` columns → network outputs.
    """

    path: Path
    meta: dict
    config: ModelConfig
    spec: FeatureSpec
    x_scaler: Scaler
    y_scaler: Scaler

    @property
    def onnx_path(self) -> Path:
        return self.path / self.meta["files"]["onnx"]

    @property
    def weights_path(self) -> Path:
        return self.path / self.meta["files"]["weights"]

    @property
    def dt(self) -> float:
        """Control step the model was trained for (s)."""
        return float(self.meta["dt"])

    @property
    def seq_length(self) -> int:
        return self.config.seq_length

    @property
    def bones(self) -> tuple[str, ...]:
        return self.spec.bones

    @property
    def num_features(self) -> int:
        """``F``, the last input dimension."""
        return self.config.num_features

    @property
    def num_outputs(self) -> int:
        """``L = 6 · bones``, the output width."""
        return self.config.num_outputs

    @property
    def input_shape(self) -> tuple[int, int]:
        """``(seq, F)`` of one sample."""
        return (self.config.seq_length, self.config.num_features)

    def torch_model(self) -> nn.Module:
        """A new ``nn.Module`` (eval mode, CPU, float32) built from the architecture with the
        bundle's weights (safetensors; never pickle). It maps **scaled** inputs to **scaled**
        outputs; see :func:`torch_predict` for raw in, raw out."""
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        try:
            state = load_file(str(self.weights_path), device="cpu")
        except (SafetensorError, OSError, ValueError) as exc:
            raise BundleError(f"{self.weights_path}: cannot read safetensors weights ({exc})") from None
        return _model_with(self.config, state, f"{self.weights_path}: weights do not fit the architecture in {META_FILE}")


#: The bundle shipped inside the package (configs/pretrained.toml; how it was made:
#: its README.md and docs/RESULTS.md). What ``network``, ``serve`` and ``evaluate`` use
#: when no bundle is named.
PRETRAINED_BUNDLE = Path(__file__).resolve().parents[1] / "data" / "pretrained"


def resolve_bundle(spec: str | Path | None) -> Path:
    """A bundle folder from a user's argument: None, ``""`` or ``"pretrained"`` → the shipped
    :data:`PRETRAINED_BUNDLE`; anything else is a path."""
    if spec is None or str(spec) in ("", "pretrained"):
        return PRETRAINED_BUNDLE
    return Path(spec)


def load_bundle(path: str | Path) -> Bundle:
    """Read and validate the bundle directory ``path`` (files present, sha256s match, schema
    version, shapes consistent). Raises :class:`BundleError` naming the file and field."""
    path = Path(path)
    if not path.is_dir():
        raise BundleError(f"{path}: not a bundle directory (not found or not a directory)")
    meta_path = path / META_FILE
    if not meta_path.is_file():
        raise BundleError(f"{meta_path}: missing ({path} is not an actnet bundle)")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BundleError(f"{meta_path}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise BundleError(f"{meta_path}: top level must be a JSON object")

    def bad(fieldname: str, why: str) -> BundleError:
        return BundleError(f"{meta_path}: field '{fieldname}': {why}")

    if meta.get("format") != FORMAT:
        raise bad("format", f"expected {FORMAT!r}, got {meta.get('format')!r}")
    if "schema_version" not in meta:
        raise bad("schema_version", "missing")
    if meta["schema_version"] != SCHEMA_VERSION or isinstance(meta["schema_version"], bool):
        raise bad("schema_version", f"version {meta['schema_version']!r} is not supported (this actnet reads {SCHEMA_VERSION})")
    missing = [k for k in REQUIRED_FIELDS if k not in meta]
    if missing:
        raise BundleError(f"{meta_path}: missing field(s) {', '.join(repr(m) for m in missing)}")

    try:
        config = ModelConfig.from_dict(meta["architecture"])
    except (TypeError, ValueError, AttributeError) as exc:
        raise bad("architecture", str(exc)) from None
    try:
        spec = FeatureSpec.from_dict(meta["features"])
    except (TypeError, ValueError, KeyError, AttributeError) as exc:
        raise bad("features", f"{type(exc).__name__}: {exc}") from None
    scalers = {}
    for name in ("x", "y"):
        try:
            scalers[name] = Scaler.from_dict(meta["scalers"][name])
        except (TypeError, ValueError, KeyError) as exc:
            raise bad(f"scalers.{name}", f"{type(exc).__name__}: {exc}") from None

    # Consistency of shapes.
    if list(meta["bones"]) != list(spec.bones):
        raise bad("bones", f"{meta['bones']} differ from features.bones {list(spec.bones)}")
    if config.num_bones != len(spec.bones):
        raise bad("architecture.num_bones", f"{config.num_bones} but {len(spec.bones)} bones in features")
    if config.per_bone != spec.per_bone:
        raise bad("architecture.per_bone", f"{config.per_bone} but the feature set has {spec.per_bone} values per bone")
    if meta["seq_length"] != config.seq_length:
        raise bad("seq_length", f"{meta['seq_length']} but architecture.seq_length is {config.seq_length}")
    f, n_out = config.num_features, config.num_outputs
    _expect_io(meta, "inputs", INPUT_NAME, [BATCH_DIM, config.seq_length, f], bad)
    _expect_io(meta, "outputs", OUTPUT_NAME, [BATCH_DIM, n_out], bad)
    if scalers["x"].offset.shape != (f,):
        raise bad("scalers.x", f"{scalers['x'].offset.shape[0]} columns, expected F = {f}")
    if scalers["y"].offset.shape != (n_out,):
        raise bad("scalers.y", f"{scalers['y'].offset.shape[0]} columns, expected 6·bones = {n_out}")
    dt = meta["dt"]
    if not isinstance(dt, (int, float)) or isinstance(dt, bool) or not math.isfinite(dt) or dt <= 0:
        raise bad("dt", f"must be a positive number of seconds, got {dt!r}")
    if not isinstance(meta["onnx_opset"], int) or meta["onnx_opset"] > OPSET:
        raise bad("onnx_opset", f"must be an integer <= {OPSET}, got {meta['onnx_opset']!r}")

    # Files and their hashes.
    files, hashes = meta["files"], meta["sha256"]
    if not isinstance(files, dict) or not isinstance(hashes, dict):
        raise bad("files", "'files' and 'sha256' must be objects")
    for key, default in (("weights", WEIGHTS_FILE), ("onnx", ONNX_FILE)):
        name = files.get(key)
        if not isinstance(name, str) or not name or Path(name).name != name:
            raise bad(f"files.{key}", f"must be a plain file name inside the bundle (e.g. {default!r}), got {name!r}")
        file = path / name
        if not file.is_file():
            raise BundleError(f"{file}: missing (named by {META_FILE} field 'files.{key}')")
        want = hashes.get(key)
        if not isinstance(want, str):
            raise bad(f"sha256.{key}", "missing")
        got = sha256_file(file)
        if got != want.lower():
            raise BundleError(f"{file}: sha256 mismatch: the file has {got}, {META_FILE} field 'sha256.{key}' records {want} (file changed or truncated)")
    return Bundle(path=path, meta=meta, config=config, spec=spec, x_scaler=scalers["x"], y_scaler=scalers["y"])


def _expect_io(meta: dict, key: str, name: str, shape: list, bad) -> None:
    io = meta[key]
    if not isinstance(io, dict):
        raise bad(key, "must be an object")
    if io.get("name") != name:
        raise bad(f"{key}.name", f"expected {name!r}, got {io.get('name')!r}")
    if io.get("shape") != shape:
        raise bad(f"{key}.shape", f"{io.get('shape')} inconsistent with the architecture, expected {shape}")
    if io.get("dtype") != "float32":
        raise bad(f"{key}.dtype", f"expected 'float32', got {io.get('dtype')!r}")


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

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".tmp", dir=out_dir.parent))
    try:
        _write_weights(fresh, tmp / WEIGHTS_FILE)
        ops, opset = _export_onnx(fresh, x_scaler, y_scaler, model_config, tmp / ONNX_FILE)
        meta = _metadata(model_config, spec, x_scaler, y_scaler, dt, ops, opset, count_parameters(fresh), meta_common)
        meta["sha256"] = {"weights": sha256_file(tmp / WEIGHTS_FILE), "onnx": sha256_file(tmp / ONNX_FILE)}
        (tmp / META_FILE).write_text(json.dumps(meta, indent=2, allow_nan=False) + "\n", encoding="utf-8")
        if verify:
            check_bundle(tmp)
        _publish(tmp, out_dir)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, BundleError) or not isinstance(exc, Exception):
            raise
        raise BundleError(f"{out_dir}: saving the bundle failed: {type(exc).__name__}: {exc}") from exc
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


# ---------------------------------------------------------------------------------------------
# Hashes


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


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


# ---------------------------------------------------------------------------------------------
# Inference


class OnnxRunner:
    """ONNX Runtime inference on a bundle's ``model.onnx`` (CPU), raw in, raw out.

    One session, created once; :meth:`predict` is safe to call from several threads (ONNX
    Runtime's ``run`` is). Per call it checks the shape and finiteness of the input and calls
    ``run`` with a prebuilt output list and input name.

    Args:
        bundle_or_path: a :class:`Bundle` or a bundle directory (loaded and verified).
        threads: ONNX Runtime intra-op threads (1: no thread pool, best for many small calls
            and for many avatars served by several processes; 0: ONNX Runtime's default, one
            per physical core).
    """

    def __init__(self, bundle_or_path: Bundle | str | Path, threads: int = 1) -> None:
        import onnxruntime as ort

        self.bundle = bundle_or_path if isinstance(bundle_or_path, Bundle) else load_bundle(bundle_or_path)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(self.bundle.onnx_path), sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types
            raise BundleError(f"{self.bundle.onnx_path}: ONNX Runtime cannot load it ({exc})") from None
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        if len(inputs) != 1 or len(outputs) != 1:
            raise BundleError(f"{self.bundle.onnx_path}: expected one input and one output, got {len(inputs)} and {len(outputs)}")
        self.input_name = inputs[0].name
        self._outputs = [outputs[0].name]
        self.seq_length, self.num_features = self.bundle.input_shape
        self.num_outputs = self.bundle.num_outputs
        self._tail = (self.seq_length, self.num_features)

    def predict(self, x: np.ndarray, check_finite: bool = True) -> np.ndarray:
        """Velocities ``(batch, 6·bones)`` float32 (m/s, rad/s) for raw feature windows
        ``x (batch, seq, F)`` (float32; other float dtypes are converted)."""
        if x.dtype != np.float32 or not x.flags.c_contiguous:
            x = np.ascontiguousarray(x, dtype=np.float32)
        if x.ndim != 3 or x.shape[1:] != self._tail or x.shape[0] < 1:
            raise ValueError(f"input must have shape (batch, {self.seq_length}, {self.num_features}) with batch >= 1, got {x.shape}")
        if check_finite and not np.isfinite(x).all():
            bad = np.argwhere(~np.isfinite(x))[0]
            raise ValueError(f"input holds non-finite values (first at index {tuple(int(i) for i in bad)}: {x[tuple(bad)]})")
        return self.session.run(self._outputs, {self.input_name: x})[0]

    __call__ = predict


def torch_predict(bundle: Bundle, x: np.ndarray, model: nn.Module | None = None) -> np.ndarray:
    """The PyTorch reference of :meth:`OnnxRunner.predict`: raw ``x (batch, seq, F)`` →
    raw velocities ``(batch, 6·bones)`` float32, scaling done in numpy around the network
    (``model`` defaults to ``bundle.torch_model()``)."""
    model = model if model is not None else bundle.torch_model()
    scaled = bundle.x_scaler.transform(np.ascontiguousarray(x, dtype=np.float32))
    with torch.no_grad():
        out = model(torch.from_numpy(np.ascontiguousarray(scaled))).numpy()
    return bundle.y_scaler.inverse(out.astype(np.float32, copy=False))


def relative_difference(a: np.ndarray, b: np.ndarray) -> float:
    """Scale-relative difference of outputs ``a`` and reference ``b``, both ``(batch, 6·bones)``:
    for the linear (m/s) and the angular (rad/s) columns separately, ``max |a - b|`` over the
    batch divided by ``max |b|`` over the batch; the larger of the two (see :data:`RTOL`).
    Computed in float64; a quantity whose reference is all zero counts ``max |a - b| / 1e-30``."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape or b.ndim != 2 or b.shape[1] % 6:
        raise ValueError(f"outputs must be equal (batch, 6·bones) shapes, got {a.shape} and {b.shape}")
    angular = (np.arange(b.shape[1]) // 3) % 2 == 1
    worst = 0.0
    for cols in (~angular, angular):
        scale = max(float(np.abs(b[:, cols]).max()), 1e-30)
        worst = max(worst, float(np.abs(a[:, cols] - b[:, cols]).max()) / scale)
    return worst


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


def _check_graph_io(values, name: str, shape: list, path: Path, what: str) -> None:
    if len(values) != 1 or values[0].name != name:
        raise BundleError(f"{path}: expected one graph {what} {name!r}, got {[v.name for v in values]}")
    t = values[0].type.tensor_type
    if t.elem_type != 1:  # onnx.TensorProto.FLOAT
        raise BundleError(f"{path}: graph {what} {name!r} is not float32 (elem_type {t.elem_type})")
    dims = [d.dim_param if d.HasField("dim_param") else (d.dim_value if d.HasField("dim_value") else None) for d in t.shape.dim]
    if dims != shape:
        raise BundleError(f"{path}: graph {what} {name!r} has shape {dims}, expected {shape} (batch dynamic)")
