"""Training on a real recorded dataset: loss falls, the best checkpoint wins, files, Ray."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from actnet.data.recorder import RecordOptions, record
from actnet.data.store import save_dataset
from actnet.motion.library import load_clip, prepare
from actnet.nn.config import TrainConfig, load_config
from actnet.nn.experiment import prepare_data, train
from actnet.nn.search import run_local
from actnet.nn.train import best_trial, saving_events

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def dataset_path(tmp_path_factory):
    clips = [prepare(load_clip(n), seconds=3.0) for n in ("walk", "squat", "wave", "dance", "idle", "run")]
    torch.set_num_threads(1)
    return save_dataset(record(clips, RecordOptions()), tmp_path_factory.mktemp("data") / "tiny.parquet")


def tiny(**fixed):
    base = {"iterations": 120, "eval_every": 30, "batch_size": 64, "dnn_units": [32]}
    base.update(fixed)
    return TrainConfig(fixed=base, search={"learning_rate": [3e-3, 1e-3]})


@pytest.mark.parametrize(
    "fixed",
    [
        {"model": "actnet"},
        {"model": "actnet", "seq_length": 3, "rnn_units": [16]},
        {"model": "actnet", "seq_length": 4, "cnn_units": [8], "pooling": True, "rnn_units": [16]},
        {"model": "allforone", "seq_length": 2, "rnn_units": [16], "bone_identity": True},
    ],
    ids=["dense", "lstm", "conv+lstm", "allforone"],
)
def test_loss_falls_for_every_kind(dataset_path, fixed):
    cfg = tiny(**fixed)
    data = prepare_data(dataset_path, cfg)
    results = run_local(cfg.trials(), data, device="cpu")
    for r in results:
        first, last = np.mean(r.train_curve[:10]), np.mean(r.train_curve[-10:])
        assert last < 0.7 * first, (fixed, first, last)


def test_best_checkpoint_is_the_lowest_test_loss_across_trials(dataset_path):
    cfg = TrainConfig(fixed={"iterations": 90, "eval_every": 15, "batch_size": 64, "dnn_units": [32]}, search={"learning_rate": [1e-2, 1e-3, 1e-4]})
    data = prepare_data(dataset_path, cfg)
    results = run_local(cfg.trials(), data, device="cpu")
    best = best_trial(results)
    all_evals = [(e["test_loss"], r.trial, e["iteration"]) for r in results for e in r.evals]
    lowest = min(all_evals)
    assert (best.best_loss, best.trial, best.best_iteration) == lowest
    last_save = saving_events(results)[-1]
    assert last_save[0].trial == best.trial and last_save[1]["iteration"] == best.best_iteration
    # The saved state is the one of that evaluation: re-evaluating it gives the same loss.
    from actnet.nn.train import evaluate_loss, fit_scalers, loss_function, restore, samplers

    model = restore(best, data)
    xs, ys = fit_scalers(best.params, data)
    loss = evaluate_loss(model, loss_function(best.params["loss"]), samplers(best.params, data, xs, ys)["test"], torch.device("cpu"))
    assert loss == pytest.approx(best.best_loss, rel=1e-5)


def test_training_is_reproducible_on_cpu(dataset_path):
    cfg = tiny()
    data = prepare_data(dataset_path, cfg)
    a = run_local(cfg.trials()[:1], data, device="cpu")[0]
    b = run_local(cfg.trials()[:1], data, device="cpu")[0]
    assert a.train_curve == b.train_curve and a.evals == b.evals


def test_early_stopping_stops_a_trial(dataset_path):
    cfg = TrainConfig(fixed={"iterations": 400, "eval_every": 5, "early_stopping": 2, "learning_rate": 0.3, "dnn_units": [32]})
    results = run_local(cfg.trials(), prepare_data(dataset_path, cfg), device="cpu")
    assert results[0].stopped_early and len(results[0].train_curve) < 400


def test_train_writes_the_run_folder(dataset_path, tmp_path):
    run = train(tiny(seq_length=2, rnn_units=[16]), dataset_path, tmp_path / "run", device="cpu")
    log = (tmp_path / "run" / "log.txt").read_text()
    assert "Saving weights with lr=" in log and ", iter=" in log and "test loss=" in log
    assert "Total L2 Test Loss:" in log and "Total POSTSCALED MAE:" in log and "Total POSTSCALED MAE Features: [" in log
    lines = (tmp_path / "run" / "trials.jsonl").read_text().splitlines()
    assert len(lines) == 2 * 4 and {"trial", "iteration", "train_loss", "test_loss"} <= set(json.loads(lines[0]))
    png = (tmp_path / "run" / "loss_curves.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert len(summary["performance"]["mae_features"]) == 6 and summary["performance"]["mae"] > 0
    assert set(summary["performance"]["mae_per_bone"]) >= {"Hips", "RightFoot"}
    from actnet.nn.export import check_bundle
    from actnet.nn.bundle import load_bundle

    assert check_bundle(run.bundle)["ok"]
    b = load_bundle(run.bundle)
    assert b.meta["training"]["trial"] == run.best.trial and b.meta["seq_length"] == 2


def test_thesis_window_option_changes_the_windows(dataset_path):
    from actnet.nn.train import fit_scalers, samplers

    cfg = tiny(seq_length=3, thesis_window=True)
    data = prepare_data(dataset_path, cfg)
    params = cfg.trials()[0]
    xs, ys = fit_scalers(params, data)
    s = samplers(params, data, xs, ys)["train"]
    rows = s.window_rows(np.arange(len(s)))
    assert (rows[:, -1] == s.targets - 1).all()


def test_tensorboard_events(dataset_path, tmp_path):
    cfg = TrainConfig(fixed={"iterations": 20, "eval_every": 10, "dnn_units": [16]}, tensorboard=True)
    train(cfg, dataset_path, tmp_path / "run", device="cpu")
    assert list((tmp_path / "run" / "tensorboard").rglob("events.out.tfevents.*"))


def test_config_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[fixed]\nlearning_rat = 0.1\n")
    with pytest.raises(ValueError, match="unknown options"):
        load_config(bad)
    bad.write_text("[search]\nlearning_rate = 0.1\n")
    with pytest.raises(ValueError, match="non-empty list"):
        load_config(bad)
    bad.write_text("[fixed\n")
    with pytest.raises(ValueError, match="bad.toml"):
        load_config(bad)
    cfg = load_config(REPO / "configs" / "tiny.toml")
    assert len(cfg.trials()) == 2
    for name in ("b2.toml", "c9.toml", "b2_thesis_window.toml"):
        assert load_config(REPO / "configs" / name).trials()


def test_ray_backend_gives_the_same_results(dataset_path, tmp_path):
    cfg = TrainConfig(fixed={"iterations": 40, "eval_every": 20, "batch_size": 32, "dnn_units": [16]}, search={"learning_rate": [3e-3, 1e-3]})
    local = train(cfg, dataset_path, tmp_path / "local", device="cpu")
    remote = train(cfg, dataset_path, tmp_path / "ray", ray="local", device="cpu")
    assert [r.evals for r in remote.results] == [r.evals for r in local.results]
    assert remote.best.trial == local.best.trial
    assert (tmp_path / "ray" / "log.txt").read_text() == (tmp_path / "local" / "log.txt").read_text()


def test_cli_train(dataset_path, tmp_path):
    exe = str(Path(sys.executable).with_name("actnet"))
    proc = subprocess.run([exe, "train", str(REPO / "configs" / "tiny.toml"), "--data", str(dataset_path), "--out", str(tmp_path / "run"), "--no-progress"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "Total POSTSCALED MAE" in proc.stdout
    check = subprocess.run([exe, "bundle", "check", str(tmp_path / "run" / "bundle")], capture_output=True, text=True, timeout=300)
    assert check.returncode == 0, check.stderr
    bad = subprocess.run([exe, "train", str(REPO / "configs" / "tiny.toml"), "--data", str(tmp_path / "none.parquet"), "--out", str(tmp_path / "x")],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "none.parquet" in bad.stderr


def test_bad_trial_options_fail_before_training(tmp_path):
    for fixed, message in [({"iterations": 0}, "iterations"), ({"batch_size": "big"}, "batch_size"), ({"model": "cnn"}, "model"),
                           ({"x_scaler": "robust"}, "x_scaler"), ({"dnn_units": [0]}, "dnn_units"), ({"learning_rate": -1}, "learning_rate")]:
        with pytest.raises(ValueError, match=message):
            TrainConfig(fixed=fixed).validate()
    with pytest.raises(ValueError, match="device"):
        train(TrainConfig(), tmp_path / "none.parquet", tmp_path / "out", device="gpu")


def test_training_on_every_clip(dataset_path, tmp_path):
    """fractions [1, 0, 0]: no held-out clips; test and performance fall back to the training
    split (a model to ship, not to measure)."""
    cfg = tiny(seq_length=2, rnn_units=[8])
    cfg.data = {**cfg.data, "fractions": [1.0, 0.0, 0.0]}
    run = train(cfg, dataset_path, tmp_path / "run", device="cpu")
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["rows"]["test"] == summary["rows"]["performance"] == 0
    assert len(summary["splits"]["clips"]["train"]) == 6 and np.isfinite(run.best.best_loss)
    assert summary["performance"]["split"] == "train" and "(the train split" in (tmp_path / "run" / "log.txt").read_text()
