"""Model bundles: save → load → ONNX Runtime equals PyTorch (raw in, raw out), no pickle,
tampering detected, atomic saves, dataset fingerprints."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from actnet.data.features import FeatureSpec
from actnet.data.scaling import fit_scaler
from actnet.data.store import Dataset
from actnet.nn import bundle as bundle_mod
from actnet.nn import export as export_mod
from actnet.nn.bundle import RTOL, BundleError, OnnxRunner, load_bundle, relative_difference
from actnet.nn.export import check_bundle, fingerprint, save_bundle, torch_predict
from actnet.nn.models import ModelConfig, build_model, count_parameters

SUBSET = FeatureSpec("thesis", bones=("Hips", "LeftUpLeg"))
VELOCITIES = FeatureSpec("rotvec", velocities=True, bones=("Hips", "Spine", "LeftUpLeg", "RightUpLeg"))
FULL = FeatureSpec("rotvec")

#: Standard ONNX ops the exporter may use for these architectures (all in Unity Sentis's and
#: ONNX Runtime's supported lists); a new op type here needs checking against the engines.
KNOWN_OPS = {
    "Add", "BatchNormalization", "Cast", "Concat", "Constant", "ConstantOfShape", "Conv", "Div", "Equal",
    "Expand", "Gather", "Gemm", "Identity", "LSTM", "MatMul", "MaxPool", "Mul", "Pad", "Relu",
    "Reshape", "Shape", "Sigmoid", "Slice", "Squeeze", "Sub", "Tanh", "Transpose", "Unsqueeze", "Where",
}  # fmt: skip

# (id, spec, config, x scaler kind, y scaler kind)
CASES = [
    ("dense-seq1", FULL, ModelConfig(seq_length=1, dnn_units=(16, 12)), "standard", "minmax"),
    ("lstm-seq5", FULL, ModelConfig(seq_length=5, rnn_units=(8, 6), dnn_units=(16,), activation="tanh"), "feature", "standard"),
    ("conv-lstm-pool", FULL, ModelConfig(seq_length=5, cnn_units=(6, 5), pooling=True, rnn_units=(8,), dnn_units=(12,)), "minmax", "feature"),
    ("allforone", FULL, ModelConfig(kind="allforone", seq_length=3, rnn_units=(8,), dnn_units=(8,)), "none", "standard"),
    ("allforone-identity-bn", FULL, ModelConfig(kind="allforone", seq_length=2, dnn_units=(8, 8), bone_identity=True, batch_norm=True, dropout=0.3, activation="sigmoid"), "standard", "none"),
    ("subset-2-bones", SUBSET, ModelConfig(num_bones=2, seq_length=4, cnn_units=(4,), rnn_units=(5,), dnn_units=(7,)), "standard", "standard"),
    ("velocities", VELOCITIES, ModelConfig(num_bones=4, per_bone=12, seq_length=3, rnn_units=(6,), dnn_units=(10,)), "feature", "minmax"),
    ("allforone-velocities", VELOCITIES, ModelConfig(kind="allforone", num_bones=4, per_bone=12, seq_length=2, cnn_units=(4,), dnn_units=(6,), bone_identity=True), "standard", "standard"),
]  # fmt: skip


def scaler(kind: str, columns: int, rng: np.random.Generator):
    """A non-trivial fitted scaler: columns with different means and spreads."""
    data = rng.normal(rng.uniform(-2, 2, columns), rng.uniform(0.05, 5, columns), size=(200, columns))
    return fit_scaler(kind, data, feature_range=(-1.0, 1.0) if kind == "minmax" else (0.0, 1.0))


def make_model(cfg: ModelConfig, seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    model = build_model(cfg)
    with torch.no_grad():  # non-trivial batch-norm statistics
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm1d):
                m.running_mean.uniform_(-1, 1)
                m.running_var.uniform_(0.5, 2)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.5, 0.5)
    return model


def write(tmp_path: Path, case=CASES[1], name: str = "bundle", seed: int = 0, **kwargs):
    _, spec, cfg, xk, yk = case
    rng = np.random.default_rng(seed)
    xs, ys = scaler(xk, spec.num_features, rng), scaler(yk, spec.num_labels, rng)
    model = make_model(cfg, seed)
    path = save_bundle(tmp_path / name, model, cfg, spec, xs, ys, dt=0.02, **kwargs)
    return path, model, xs, ys


def raw_inputs(xs, batch: int, seq: int, rng: np.random.Generator) -> np.ndarray:
    return xs.inverse(rng.standard_normal((batch, seq, len(xs.offset)))).astype(np.float32)


def reference(model, xs, ys, x: np.ndarray) -> np.ndarray:
    """PyTorch with the scaling done in numpy around it."""
    model.eval()
    with torch.no_grad():
        out = model(torch.from_numpy(xs.transform(x))).numpy()
    return ys.inverse(out)


# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_round_trip_onnx_equals_pytorch(tmp_path, case):
    _, spec, cfg, _, _ = case
    path, model, xs, ys = write(tmp_path, case)
    b = load_bundle(path)
    assert b.config == cfg and b.spec == spec
    np.testing.assert_array_equal(b.x_scaler.offset, xs.offset)
    np.testing.assert_array_equal(b.y_scaler.scale, ys.scale)
    runner = OnnxRunner(b)
    rng = np.random.default_rng(1)
    for batch in (1, 7, 33):
        x = raw_inputs(xs, batch, cfg.seq_length, rng)
        got = runner.predict(x)
        want = reference(model, xs, ys, x)
        assert got.shape == (batch, 6 * len(spec.bones)) and got.dtype == np.float32
        assert relative_difference(got, want) <= RTOL
        np.testing.assert_allclose(torch_predict(b, x), want, rtol=1e-6, atol=1e-6 * np.abs(want).max())
    report = check_bundle(path)
    assert report["ok"] and report["max_rel_diff"] <= RTOL
    assert report["opset"] <= 15 and report["params"] == count_parameters(model)
    assert set(report["ops"]) <= KNOWN_OPS, f"new ONNX op types {set(report['ops']) - KNOWN_OPS}"
    assert report["ops"] == b.meta["onnx_ops"]


def test_metadata(tmp_path):
    metrics = {"val_loss": np.float32(0.125), "epochs": np.int64(3), "diverged": float("nan"), "curve": np.arange(3.0)}
    training = {"config": {"lr": 1e-3, "units": (8, 6)}, "trial": "t1", "data": Path("/x/y.parquet")}
    path, model, xs, ys = write(tmp_path, metrics=metrics, data_fingerprint="abc", training=training)
    text = (path / "bundle.json").read_text()
    assert "NaN" not in text  # standard JSON for browsers
    meta = json.loads(text)
    cfg = CASES[1][2]
    assert meta["schema_version"] == 1 and meta["format"] == "actnet-bundle"
    assert meta["architecture"] == cfg.to_dict() and meta["features"] == FULL.to_dict()
    assert meta["bones"] == list(FULL.bones) and meta["dt"] == 0.02 and meta["seq_length"] == 5
    assert meta["inputs"]["name"] == "features" and meta["inputs"]["shape"] == ["batch", 5, 96]
    assert meta["outputs"]["name"] == "velocities" and meta["outputs"]["shape"] == ["batch", 96]
    assert meta["inputs"]["dtype"] == meta["outputs"]["dtype"] == "float32"
    assert meta["inputs"]["columns"] == FULL.feature_columns() and meta["outputs"]["columns"] == FULL.label_columns()
    assert meta["scalers"]["x"] == xs.to_dict() and meta["scalers"]["y"] == ys.to_dict()
    assert meta["metrics"] == {"val_loss": 0.125, "epochs": 3, "diverged": None, "curve": [0.0, 1.0, 2.0]}
    assert meta["training"] == {"config": {"lr": 1e-3, "units": [8, 6]}, "trial": "t1", "data": "/x/y.parquet"}
    assert meta["data_fingerprint"] == "abc" and meta["actnet_version"]
    assert meta["files"] == {"weights": "weights.safetensors", "onnx": "model.onnx"}
    assert meta["sha256"]["onnx"] == bundle_mod.sha256_file(path / "model.onnx")
    assert meta["onnx_opset"] == 15 and "LSTM" in meta["onnx_ops"]
    assert sorted(p.name for p in path.iterdir()) == ["bundle.json", "model.onnx", "weights.safetensors"]
    proto = onnx.load(str(path / "model.onnx"))
    assert [o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")] == [15]
    assert proto.graph.input[0].type.tensor_type.shape.dim[0].dim_param == "batch"


def test_no_pickle(tmp_path, monkeypatch):
    path, model, xs, _ = write(tmp_path)
    head = (path / "weights.safetensors").read_bytes()[:64]
    assert not head.startswith(b"PK") and not head.startswith(b"\x80")  # neither torch zip nor pickle

    def forbidden(*args, **kwargs):
        raise AssertionError("unpickling is forbidden")

    monkeypatch.setattr(torch, "load", forbidden)
    monkeypatch.setattr(pickle, "load", forbidden)
    monkeypatch.setattr(pickle, "loads", forbidden)
    b = load_bundle(path)
    net = b.torch_model()
    for k, v in model.state_dict().items():
        assert torch.equal(net.state_dict()[k], v)
    assert check_bundle(path)["ok"]
    OnnxRunner(path).predict(raw_inputs(xs, 2, 5, np.random.default_rng(0)))


def test_save_leaves_model_untouched(tmp_path):
    _, spec, cfg, _, _ = CASES[4]  # dropout + batch norm
    model = make_model(cfg).train()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    xs, ys = fit_scaler("none", np.zeros((2, 96))), fit_scaler("none", np.zeros((2, 96)))
    save_bundle(tmp_path / "b", model, cfg, spec, xs, ys, dt=0.02)
    assert model.training
    for k, v in model.state_dict().items():
        assert torch.equal(before[k], v)


# ---------------------------------------------------------------------------------------------
# Tampering


def edit_meta(path: Path, fn) -> None:
    meta = json.loads((path / "bundle.json").read_text())
    fn(meta)
    (path / "bundle.json").write_text(json.dumps(meta))


def test_changed_weights_sha_mismatch(tmp_path):
    path, *_ = write(tmp_path)
    data = bytearray((path / "weights.safetensors").read_bytes())
    data[-3] ^= 0xFF
    (path / "weights.safetensors").write_bytes(bytes(data))
    with pytest.raises(BundleError, match=r"weights\.safetensors.*sha256 mismatch"):
        load_bundle(path)


def test_truncated_onnx(tmp_path):
    path, *_ = write(tmp_path)
    onnx_file = path / "model.onnx"
    onnx_file.write_bytes(onnx_file.read_bytes()[: onnx_file.stat().st_size // 2])
    with pytest.raises(BundleError, match=r"model\.onnx.*sha256 mismatch"):
        load_bundle(path)
    # Even with a matching hash it is caught as an invalid model.
    edit_meta(path, lambda m: m["sha256"].update(onnx=bundle_mod.sha256_file(onnx_file)))
    with pytest.raises(BundleError, match=r"model\.onnx: not a valid ONNX model"):
        check_bundle(path)


@pytest.mark.parametrize("field", ["scalers", "architecture", "files", "sha256", "inputs"])
def test_missing_field(tmp_path, field):
    path, *_ = write(tmp_path)
    edit_meta(path, lambda m: m.pop(field))
    with pytest.raises(BundleError, match=rf"bundle\.json: missing field\(s\) '{field}'"):
        load_bundle(path)


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda m: m.update(schema_version=2), r"'schema_version': version 2 is not supported"),
        (lambda m: m.update(format="other"), r"'format'"),
        (lambda m: m["architecture"].update(num_bones=15), r"'architecture.num_bones'"),
        (lambda m: m["architecture"].update(per_bone=12), r"'architecture.per_bone'"),
        (lambda m: m["architecture"].update(wings=2), r"'architecture'.*unknown model options"),
        (lambda m: m.update(seq_length=4), r"'seq_length'"),
        (lambda m: m["inputs"].update(shape=["batch", 5, 95]), r"'inputs.shape'"),
        (lambda m: m["outputs"].update(shape=["batch", 90]), r"'outputs.shape'"),
        (lambda m: m["scalers"]["y"].update(offset=[0.0] * 90, scale=[1.0] * 90), r"'scalers.y'.*90 columns"),
        (lambda m: m["scalers"]["x"].update(scale=[0.0] * 96), r"'scalers.x'.*non-zero"),
        (lambda m: m.update(dt=-1), r"'dt'"),
        (lambda m: m.update(bones=["Hips"]), r"'bones'"),
        (lambda m: m["files"].update(onnx="../model.onnx"), r"'files.onnx'"),
        (lambda m: m["sha256"].pop("weights"), r"'sha256.weights'"),
    ],
    ids=lambda v: v.split("'")[1] if isinstance(v, str) else None,
)
def test_inconsistent_metadata(tmp_path, edit, message):
    """Each edit gives a BundleError naming bundle.json and the field."""
    path, *_ = write(tmp_path)
    edit_meta(path, edit)
    with pytest.raises(BundleError, match=r"bundle\.json: field " + message):
        load_bundle(path)


def test_missing_files_and_bad_json(tmp_path):
    path, *_ = write(tmp_path)
    (path / "model.onnx").unlink()
    with pytest.raises(BundleError, match=r"model\.onnx: missing"):
        load_bundle(path)
    (path / "bundle.json").write_text("{not json")
    with pytest.raises(BundleError, match=r"bundle\.json: not valid JSON"):
        load_bundle(path)
    (path / "bundle.json").unlink()
    with pytest.raises(BundleError, match=r"bundle\.json: missing"):
        load_bundle(path)
    with pytest.raises(BundleError, match="not a bundle directory"):
        load_bundle(tmp_path / "nowhere")


def test_weights_not_fitting_architecture(tmp_path):
    path, *_ = write(tmp_path)
    edit_meta(path, lambda m: m["architecture"].update(dnn_units=[17]))
    b = load_bundle(path)  # the metadata alone is consistent
    with pytest.raises(BundleError, match=r"weights\.safetensors: weights do not fit the architecture"):
        b.torch_model()


# ---------------------------------------------------------------------------------------------
# Atomic saves


def test_failed_save_leaves_nothing(tmp_path, monkeypatch):
    _, spec, cfg, _, _ = CASES[1]
    xs, ys = scaler("standard", 96, np.random.default_rng(0)), scaler("standard", 96, np.random.default_rng(1))
    # The model is not the architecture claimed.
    with pytest.raises(BundleError, match="do not fit model_config"):
        save_bundle(tmp_path / "b", make_model(ModelConfig(seq_length=5, rnn_units=(9,))), cfg, spec, xs, ys, dt=0.02)
    # The spec does not fit the architecture.
    with pytest.raises(BundleError, match="does not fit the features"):
        save_bundle(tmp_path / "b", make_model(cfg), cfg, SUBSET, xs, ys, dt=0.02)
    with pytest.raises(BundleError, match="metrics.bad"):
        save_bundle(tmp_path / "b", make_model(cfg), cfg, spec, xs, ys, dt=0.02, metrics={"bad": object()})
    assert list(tmp_path.iterdir()) == []

    # Failure after the weights were written, during the export.
    def broken_export(*args, **kwargs):
        raise RuntimeError("exporter exploded")

    monkeypatch.setattr(torch.onnx, "export", broken_export)
    with pytest.raises(BundleError, match="exporter exploded"):
        save_bundle(tmp_path / "b", make_model(cfg), cfg, spec, xs, ys, dt=0.02)
    assert list(tmp_path.iterdir()) == []


def test_failed_verification_leaves_nothing(tmp_path, monkeypatch):
    monkeypatch.setattr(export_mod, "RTOL", -1.0)  # nothing can pass
    with pytest.raises(BundleError, match="ONNX Runtime and PyTorch differ"):
        write(tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_replace_existing_bundle(tmp_path, monkeypatch):
    path, *_ = write(tmp_path, seed=0)
    old_sha = load_bundle(path).meta["sha256"]["weights"]
    write(tmp_path, seed=1)  # replaced
    new = load_bundle(path)
    assert new.meta["sha256"]["weights"] != old_sha
    assert [p.name for p in tmp_path.iterdir()] == ["bundle"]  # no temporary leftovers
    # A failing save keeps the previous bundle intact.
    monkeypatch.setattr(export_mod, "RTOL", -1.0)
    with pytest.raises(BundleError):
        write(tmp_path, seed=2)
    assert load_bundle(path).meta["sha256"] == new.meta["sha256"]
    assert [p.name for p in tmp_path.iterdir()] == ["bundle"]


def test_refuses_to_replace_other_directory(tmp_path):
    (tmp_path / "precious").mkdir()
    (tmp_path / "precious" / "notes.txt").write_text("keep me")
    with pytest.raises(BundleError, match="not a bundle"):
        write(tmp_path, name="precious")
    assert (tmp_path / "precious" / "notes.txt").read_text() == "keep me"
    (tmp_path / "afile").write_text("x")
    with pytest.raises(BundleError, match="not a directory"):
        write(tmp_path, name="afile")


# ---------------------------------------------------------------------------------------------
# Runner


def test_runner_validates_input(tmp_path):
    path, model, xs, ys = write(tmp_path)
    runner = OnnxRunner(path, threads=1)
    x = raw_inputs(xs, 3, 5, np.random.default_rng(0))
    np.testing.assert_array_equal(runner.predict(x.astype(np.float64)), runner.predict(x))
    np.testing.assert_array_equal(runner.predict(np.asfortranarray(x)), runner.predict(x))
    for bad in (x[0], x[:, :4], x[..., :95], x[:0]):
        with pytest.raises(ValueError, match=r"shape \(batch, 5, 96\)"):
            runner.predict(bad)
    x[1, 2, 3] = np.nan
    with pytest.raises(ValueError, match=r"non-finite.*\(1, 2, 3\)"):
        runner.predict(x)


def test_relative_difference_definition():
    b = np.zeros((2, 12))
    b[:, :3], b[:, 3:6] = 10.0, 0.1  # bone 0: v ~ 10 m/s, ω ~ 0.1 rad/s
    a = b.copy()
    a[0, 0] += 1e-5  # 1e-6 of the linear scale
    assert relative_difference(a, b) == pytest.approx(1e-6)
    a[1, 10] += 1e-5  # angular column of bone 1: 1e-4 of the angular scale
    assert relative_difference(a, b) == pytest.approx(1e-4)


# ---------------------------------------------------------------------------------------------
# Fingerprints


def tiny_dataset(spec=SUBSET) -> Dataset:
    n = 6
    runs = [{"clip": "a", "mirrored": False, "rows": 4, "duration_s": 0.08}, {"clip": "a", "mirrored": True, "rows": 2, "duration_s": 0.04}]
    step = np.array([0, 1, 2, 3, 0, 1], np.int32)
    return Dataset(
        spec=spec, X=np.arange(n * spec.num_features, dtype=np.float32).reshape(n, -1) / 7,
        y=np.arange(n * spec.num_labels, dtype=np.float32).reshape(n, -1) / 3, runs=runs, step=step,
        time=step * np.float32(0.02), contact=np.zeros(n, bool), meta={"dt": 0.02},
    )  # fmt: skip


def test_fingerprint_stable_and_sensitive():
    ds = tiny_dataset()
    fp = fingerprint(ds)
    assert len(fp) == 64 and fp == fingerprint(tiny_dataset())
    # Fixed value: the same bytes give the same fingerprint on every machine and version.
    assert fp == GOLDEN_FINGERPRINT
    # Dtype / memory layout of the same values do not matter.
    same = tiny_dataset()
    same.X = np.asfortranarray(same.X.astype(np.float64))
    assert fingerprint(same) == fp
    # Any change does.
    changed = []
    d = tiny_dataset()
    d.X[3, 5] += 1e-3
    changed.append(d)
    d = tiny_dataset()
    d.y[0, 0] = -d.y[0, 0] - 1
    changed.append(d)
    d = tiny_dataset()
    d.runs[1]["clip"] = "b"
    changed.append(d)
    d = tiny_dataset()
    d.runs[0]["rows"], d.runs[1]["rows"] = 3, 3
    changed.append(d)
    spec = FeatureSpec("rotvec", bones=SUBSET.bones)  # same shapes, other features
    changed.append(tiny_dataset(spec))
    fps = [fingerprint(c) for c in changed]
    assert fp not in fps and len(set(fps)) == len(fps)


GOLDEN_FINGERPRINT = "7efa69070187cfdae72a4bc91eb3cb0dd78021b6d70d85b517248c6b6710ec43"


def test_wrapped_models(tmp_path):
    """torch.compile / DataParallel wrappers save as the plain architecture."""

    class Compiled(torch.nn.Module):  # what torch.compile returns, without its import cost
        def __init__(self, m):
            super().__init__()
            self._orig_mod = m

    _, spec, cfg, _, _ = CASES[0]
    model = make_model(cfg)
    xs, ys = fit_scaler("none", np.zeros((2, 96))), fit_scaler("none", np.zeros((2, 96)))
    for i, wrapped in enumerate((Compiled(model), torch.nn.DataParallel(model))):
        assert set(wrapped.state_dict()) != set(model.state_dict())
        b = load_bundle(save_bundle(tmp_path / f"b{i}", wrapped, cfg, spec, xs, ys, dt=0.02))
        assert set(b.torch_model().state_dict()) == set(model.state_dict())
