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

This module reads and runs bundles with numpy and ONNX Runtime alone (what a server needs);
writing one, and anything that needs PyTorch, is in :mod:`actnet.nn.export`.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..data.features import FeatureSpec
from ..data.scaling import Scaler
from .architecture import ModelConfig

if TYPE_CHECKING:
    from torch import nn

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
# Bundle (read side)


@dataclass
class BundleFiles:
    """A bundle directory and its parsed ``bundle.json`` (both bundle kinds: this one's and
    :class:`~actnet.nn.policy_bundle.PolicyBundle`).

    Attributes:
        path: the bundle directory.
        meta: the parsed ``bundle.json``.
    """

    path: Path
    meta: dict

    @property
    def onnx_path(self) -> Path:
        return self.path / self.meta["files"]["onnx"]

    @property
    def weights_path(self) -> Path:
        return self.path / self.meta["files"]["weights"]


@dataclass
class Bundle(BundleFiles):
    """A loaded, verified bundle.

    Attributes:
        path: the bundle directory.
        meta: the parsed ``bundle.json``.
        config: the architecture.
        spec: the features the model reads.
        x_scaler: raw features ``(F,)`` columns → network inputs.
        y_scaler: raw velocities ``(L,)`` columns → network outputs.
    """

    config: ModelConfig
    spec: FeatureSpec
    x_scaler: Scaler
    y_scaler: Scaler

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

        from .export import _model_with

        try:
            state = load_file(str(self.weights_path), device="cpu")
        except (SafetensorError, OSError, ValueError) as exc:
            raise BundleError(f"{self.weights_path}: cannot read safetensors weights ({exc})") from None
        return _model_with(self.config, state, f"{self.weights_path}: weights do not fit the architecture in {META_FILE}")


#: The bundle shipped inside the package (configs/pretrained.toml; how it was made:
#: its README.md and docs/RESULTS.md). What ``network``, ``serve`` and ``evaluate`` use
#: when no bundle is named.
PRETRAINED_BUNDLE = Path(__file__).resolve().parents[1] / "data" / "pretrained"

#: The jointed body's policy bundle shipped inside the package (how it was made and what it
#: keeps up: its README.md and docs/RESULTS.md). What ``--body jointed --controller network``
#: runs; ``pretrained-jointed`` names it anywhere a bundle is asked for (``serve``, ``ubii``).
PRETRAINED_JOINTED_BUNDLE = PRETRAINED_BUNDLE.parent / "pretrained-jointed"


#: The names that stand for a shipped bundle where a bundle folder is asked for.
SHIPPED_NAMES = ("pretrained", "pretrained-jointed")


def resolve_bundle(spec: str | Path | None, body: str = "free") -> Path:
    """A bundle folder from a user's argument: None, ``""`` or ``"pretrained"`` → the shipped
    bundle of ``body`` (``free``: :data:`PRETRAINED_BUNDLE`, ``jointed``:
    :data:`PRETRAINED_JOINTED_BUNDLE`); ``"pretrained-jointed"`` → the jointed one; anything
    else is a path."""
    name = "" if spec is None else str(spec)
    if name == "pretrained-jointed" or (body == "jointed" and name in ("", "pretrained")):
        return PRETRAINED_JOINTED_BUNDLE
    if name in ("", "pretrained"):
        return PRETRAINED_BUNDLE
    return Path(spec)


def load_bundle(path: str | Path) -> Bundle:
    """Read and validate the bundle directory ``path`` (files present, sha256s match, schema
    version, shapes consistent). Raises :class:`BundleError` naming the file and field."""
    path = Path(path)
    if not path.is_dir():
        raise BundleError(f"{path}: not a bundle directory (not found or not a directory)")
    meta_path = path / META_FILE
    meta = read_meta(meta_path, "an actnet bundle")

    def bad(fieldname: str, why: str) -> BundleError:
        return BundleError(f"{meta_path}: field '{fieldname}': {why}")

    if meta.get("format") != FORMAT:
        hint = " (a jointed body's policy bundle: give --body jointed where a command takes it)" if meta.get("format") == "actnet-policy" else ""
        raise bad("format", f"expected {FORMAT!r}, got {meta.get('format')!r}{hint}")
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

    check_files(path, meta, bad)
    return Bundle(path=path, meta=meta, config=config, spec=spec, x_scaler=scalers["x"], y_scaler=scalers["y"])


def read_meta(meta_path: Path, what: str) -> dict:
    """The JSON object of a bundle's ``bundle.json`` at ``meta_path`` (``what``: the kind of
    bundle, for the message when it is missing)."""
    if not meta_path.is_file():
        raise BundleError(f"{meta_path}: missing ({meta_path.parent} is not {what})")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BundleError(f"{meta_path}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise BundleError(f"{meta_path}: top level must be a JSON object")
    return meta


def check_files(path: Path, meta: dict, bad) -> None:
    """The weights and ONNX files ``meta`` names are plain files in ``path`` whose sha256s are
    those ``meta`` records (``bad(field, why)`` makes the error of a field)."""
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


def onnx_session(onnx_path: Path, threads: int = 1):
    """An ONNX Runtime CPU session on ``onnx_path``, sequential, ``threads`` intra-op threads."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(threads)
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    try:
        return ort.InferenceSession(str(onnx_path), sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types
        raise BundleError(f"{onnx_path}: ONNX Runtime cannot load it ({exc})") from None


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
# Hashes


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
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
        self.bundle = bundle_or_path if isinstance(bundle_or_path, Bundle) else load_bundle(bundle_or_path)
        self.session = onnx_session(self.bundle.onnx_path, threads)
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


def _check_graph_io(values, name: str, shape: list, path: Path, what: str) -> None:
    if len(values) != 1 or values[0].name != name:
        raise BundleError(f"{path}: expected one graph {what} {name!r}, got {[v.name for v in values]}")
    t = values[0].type.tensor_type
    if t.elem_type != 1:  # onnx.TensorProto.FLOAT
        raise BundleError(f"{path}: graph {what} {name!r} is not float32 (elem_type {t.elem_type})")
    dims = [d.dim_param if d.HasField("dim_param") else (d.dim_value if d.HasField("dim_value") else None) for d in t.shape.dim]
    if dims != shape:
        raise BundleError(f"{path}: graph {what} {name!r} has shape {dims}, expected {shape} (batch dynamic)")
