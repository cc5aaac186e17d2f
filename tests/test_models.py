"""Networks, scalers and windows."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from actnet.data.scaling import KINDS, Scaler, angular_columns, fit_scaler
from actnet.nn.models import ModelConfig, build_model, count_parameters, regularization
from actnet.nn.windows import WindowSampler

KINDS_OF_NETS = {
    "dense": ModelConfig(dnn_units=(32, 32)),
    "lstm": ModelConfig(seq_length=4, rnn_units=(16, 8), dnn_units=(32,)),
    "conv+lstm": ModelConfig(seq_length=5, cnn_units=(8, 8), pooling=True, rnn_units=(16,), dnn_units=(32,), batch_norm=True, dropout=0.2),
    "allforone": ModelConfig(kind="allforone", seq_length=3, rnn_units=(16,), dnn_units=(16,)),
    "allforone+id": ModelConfig(kind="allforone", seq_length=3, rnn_units=(16,), dnn_units=(16,), bone_identity=True),
}


@pytest.mark.parametrize("name", list(KINDS_OF_NETS))
def test_shapes(name):
    cfg = KINDS_OF_NETS[name]
    model = build_model(cfg).eval()
    out = model(torch.randn(5, cfg.seq_length, cfg.num_features))
    assert out.shape == (5, 96)


def test_subset_and_velocity_layouts():
    cfg = ModelConfig(num_bones=2, per_bone=12, seq_length=2, rnn_units=(8,), dnn_units=(8,))
    assert build_model(cfg)(torch.randn(3, 2, 24)).shape == (3, 12)
    afo = ModelConfig(kind="allforone", num_bones=2, per_bone=12, dnn_units=(8,))
    assert build_model(afo)(torch.randn(3, 1, 24)).shape == (3, 12)


def test_allforone_is_one_net_shared_by_all_bones():
    cfg = KINDS_OF_NETS["allforone"]
    model = build_model(cfg).eval()
    x = torch.randn(4, cfg.seq_length, 96)
    perm = torch.randperm(16)
    x_perm = x.reshape(4, cfg.seq_length, 16, 6)[:, :, perm].reshape(4, cfg.seq_length, 96)
    y, y_perm = model(x).reshape(4, 16, 6), model(x_perm).reshape(4, 16, 6)
    assert torch.allclose(y[:, perm], y_perm, atol=1e-6), "same weights for every bone"
    # Its parameter count does not grow with the number of bones.
    assert count_parameters(model) == count_parameters(build_model(ModelConfig(**{**cfg.to_dict(), "num_bones": 2})))
    ident = build_model(KINDS_OF_NETS["allforone+id"]).eval()
    y2, y2p = ident(x).reshape(4, 16, 6), ident(x_perm).reshape(4, 16, 6)
    assert not torch.allclose(y2[:, perm], y2p, atol=1e-4), "with bone identity the bones differ"


def test_regularization_penalties():
    x = torch.randn(8, 1, 96)
    for reg in ("l1", "l2", "l1l2"):
        m = build_model(ModelConfig(dnn_units=(16,), kernel_regularizer=reg, reg_scale=0.1))
        m(x)
        w = m.core.dense[0].weight
        expected = {"l1": w.abs().sum(), "l2": (w * w).sum(), "l1l2": w.abs().sum() + (w * w).sum()}[reg]
        assert torch.allclose(regularization(m), 0.1 * expected)
    m = build_model(ModelConfig(dnn_units=(16,), activity_regularizer="l2", reg_scale=1.0))
    m(x)
    a = m.core.activations[0]
    assert torch.allclose(regularization(m), (a * a).sum() / 8)
    assert regularization(build_model(ModelConfig())) == 0


def test_config_validation_and_round_trip():
    cfg = KINDS_OF_NETS["conv+lstm"]
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="activation"):
        ModelConfig(activation="gelu")
    with pytest.raises(ValueError, match="unknown model options"):
        ModelConfig.from_dict({"kind": "actnet", "layers": 3})


@settings(max_examples=30, deadline=None)
@given(st.sampled_from(KINDS), arrays(np.float64, (40, 12), elements=st.floats(-1e3, 1e3)))
def test_scalers_invert_exactly(kind, data):
    s = fit_scaler(kind, data, (-1.0, 1.0))
    back = s.inverse(s.transform(data))
    assert np.allclose(back, data, rtol=1e-9, atol=1e-9 * (1 + np.abs(data).max()))
    again = Scaler.from_dict(s.to_dict())
    assert np.array_equal(again.transform(data), s.transform(data))


def test_scaler_definitions():
    rng = np.random.default_rng(0)
    data = rng.normal(size=(500, 12)) * np.arange(1, 13) + np.arange(12)
    st_ = fit_scaler("standard", data).transform(data)
    assert np.allclose(st_.mean(0), 0, atol=1e-9) and np.allclose(st_.std(0), 1)
    mm = fit_scaler("minmax", data, (-1, 1)).transform(data)
    assert np.allclose(mm.min(0), -1) and np.allclose(mm.max(0), 1)
    fe = fit_scaler("feature", data).transform(data)
    ang = angular_columns(12)
    assert ang.tolist() == [False] * 3 + [True] * 3 + [False] * 3 + [True] * 3
    for mask in (ang, ~ang):
        assert fe[:, mask].mean() == pytest.approx(0, abs=1e-9) and fe[:, mask].std() == pytest.approx(1)
    const = fit_scaler("standard", np.ones((10, 6)))
    assert np.all(np.isfinite(const.transform(np.ones((2, 6)))))
    with pytest.raises(ValueError, match="unknown scaler"):
        fit_scaler("robust", data)
    with pytest.raises(ValueError, match="scale non-zero"):
        Scaler.from_dict({"kind": "standard", "offset": [0.0], "scale": [0.0]})


def test_windows_end_at_and_include_the_target_row_and_never_cross_runs():
    X = np.arange(20, dtype=np.float32)[:, None].repeat(6, 1)
    y = np.arange(20, dtype=np.float32)[:, None].repeat(6, 1)
    segments = [(0, 8), (8, 20)]
    s = WindowSampler.from_segments(X, y, segments, seq_length=3)
    assert len(s) == 20
    rows = s.window_rows(np.arange(20))
    assert (rows[:, -1] == s.targets).all(), "the window ends at the target row"
    assert rows[8].tolist() == [8, 8, 8] and rows[9].tolist() == [8, 8, 9], "padded with the run's first row"
    assert rows[0].tolist() == [0, 0, 0] and rows[7].tolist() == [5, 6, 7]
    for r, t in zip(rows, s.targets):
        seg = 0 if t < 8 else 1
        assert all(segments[seg][0] <= i <= t for i in r)
    xb, yb = s.batch(np.array([10]))
    assert xb[0, :, 0].tolist() == [8, 9, 10] and yb[0, 0] == 10


def test_thesis_window_is_one_row_early_and_crosses_runs():
    X = np.arange(20, dtype=np.float32)[:, None].repeat(6, 1)
    s = WindowSampler.from_segments(X, X, [(0, 8), (8, 20)], seq_length=3, thesis_window=True)
    rows = s.window_rows(np.arange(len(s)))
    assert (rows[:, -1] == s.targets - 1).all(), "the window ends one row before the target"
    crossing = [r for r, t in zip(rows, s.targets) if t >= 8 and r[0] < 8]
    assert crossing, "thesis windows cross run boundaries"
