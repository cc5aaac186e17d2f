"""``actnet train``: a whole training run, from a config and a dataset to a model bundle.

Output folder::

    log.txt            the thesis's log shape: special params, search space, "Saving weights
                       with ..." lines, the performance block
    trials.jsonl       one JSON object per evaluation of every trial
    loss_curves.png    train and test loss against iterations, per trial
    summary.json       best trial, its options, performance-split metrics, timings
    bundle/            the best model: bundle.json, weights.safetensors, model.onnx
    tensorboard/       event files (with ``tensorboard = true`` in the config)
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..data.splits import Splits, split_dataset
from ..data.store import load_dataset
from ..io import atomic_path
from .config import TrainConfig, trial_summary
from .search import run_local, run_ray
from .train import PreparedData, TrialResult, best_trial, pick_device, fit_scalers, model_config, performance_metrics, restore, saving_events


@dataclass
class RunOutput:
    """Where things were written and the headline numbers."""

    folder: Path
    bundle: Path
    best: TrialResult
    performance: dict
    results: list[TrialResult]


def prepare_data(dataset_path: str | Path, config: TrainConfig, splits: Splits | None = None) -> PreparedData:
    """Load the dataset and split it as the config says (or as ``splits`` says, checked
    against the dataset)."""
    ds = load_dataset(dataset_path)
    if ds.spec.body != "free":
        raise ValueError(f"{dataset_path}: a {ds.spec.body}-body dataset; `actnet train` trains the free body's velocity networks from free-body datasets")
    if splits is not None:
        splits.check(ds)
        return PreparedData(ds, splits)
    d = config.data
    splits = split_dataset(ds, fractions=tuple(d["fractions"]), seed=int(d["seed"]), contiguous=d["split"] == "contiguous")
    return PreparedData(ds, splits)


def train(
    config: TrainConfig,
    dataset_path: str | Path,
    out_dir: str | Path,
    ray: str | None = None,
    device: str = "auto",
    progress: Callable[[int, int, float, float], None] | None = None,
    splits: Splits | None = None,
) -> RunOutput:
    """Run every trial of ``config`` on the dataset and write the run folder (``splits``:
    instead of the config's ``[data]`` split, e.g. one fold of a cross-validation)."""
    from .export import fingerprint, save_bundle

    config.validate()
    dev = pick_device(device)  # fail before any work on a bad device name
    data = prepare_data(dataset_path, config, splits)  # a bad dataset fails before the run folder exists
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if config.threads > 0:
        torch.set_num_threads(config.threads)
    trials = config.trials()
    t0 = time.perf_counter()
    results = run_ray(trials, data, ray, dev.type) if ray else run_local(trials, data, dev.type, progress)
    seconds = time.perf_counter() - t0
    best = best_trial(results)
    model = restore(best, data)
    perf = performance_metrics(model, best.params, data, torch.device("cpu"))
    x_scaler, y_scaler = fit_scalers(best.params, data)
    cfg = model_config(best.params, data.dataset)
    training = {"config": config.to_dict(), "trial": best.trial, "params": best.params, "best_iteration": best.best_iteration,
                "test_loss": best.best_loss, "splits": data.splits.to_dict(), "dataset": str(dataset_path), "backend": "ray" if ray else "local"}
    bundle = save_bundle(out / "bundle", model, cfg, data.dataset.spec, x_scaler, y_scaler, data.dataset.dt,
                         metrics={"performance": perf, "test_loss": best.best_loss}, data_fingerprint=fingerprint(data.dataset), training=training)  # fmt: skip
    _write_outputs(out, config, data, results, best, perf, seconds)
    return RunOutput(out, bundle, best, perf, results)


def _write_outputs(out: Path, config: TrainConfig, data: PreparedData, results, best: TrialResult, perf: dict, seconds: float) -> None:
    _write_text(out / "log.txt", thesis_log(config, results, best, perf))
    _write_text(out / "trials.jsonl", "".join(json.dumps({"trial": r.trial, **e, "params": _short(r.params)}) + "\n" for r in results for e in r.evals))
    summary = {
        "best_trial": best.trial, "best_iteration": best.best_iteration, "test_loss": best.best_loss, "params": best.params,
        "performance": perf, "trials": len(results), "seconds": seconds, "rows": {n: len(data.rows(n)) for n in ("train", "test", "performance")},
        "splits": data.splits.to_dict()["info"] if "info" in data.splits.to_dict() else {},
    }  # fmt: skip
    _write_text(out / "summary.json", json.dumps(summary, indent=2, default=str))
    plot_loss_curves(results, out / "loss_curves.png")
    if config.tensorboard:
        write_tensorboard(results, out / "tensorboard")


def thesis_log(config: TrainConfig, results: list[TrialResult], best: TrialResult, perf: dict) -> str:
    """The log in the thesis's shape."""
    lines = ["Special params: " + ", ".join(f"{k}={v}" for k, v in config.fixed.items())]
    lines.append("Search space: " + ", ".join(f"{k}={v}" for k, v in config.search.items()))
    lines.append(f"Trials: {len(results)}")
    for r, e in saving_events(results):
        lines.append(f"Saving weights with {trial_summary(r.params)}, iter={e['iteration']}, test loss={e['test_loss']:.6g}")
    lines.append(f"Best: trial {best.trial} ({trial_summary(best.params)}), iter={best.best_iteration}, test loss={best.best_loss:.6g}")
    lines.append(f"Performance set: {perf['rows']} rows" + ("" if perf.get("split", "performance") == "performance" else f" (the {perf['split']} split: the performance split is empty)"))
    lines.append(f"Total L2 Test Loss: {perf['l2_loss']:.6g}")
    lines.append(f"Total POSTSCALED MAE: {perf['mae']:.4f}")
    lines.append("Total POSTSCALED MAE Features: [" + " ".join(f"{v:.4f}" for v in perf["mae_features"]) + "]")
    lines.append("POSTSCALED MAE per bone: " + ", ".join(f"{b}={v:.4f}" for b, v in perf["mae_per_bone"].items()))
    return "\n".join(lines) + "\n"


def plot_loss_curves(results: list[TrialResult], path: Path) -> None:
    """Train and test batch loss against iterations (smoothed), one colour per trial."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 4.5))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for r in results:
        it = np.arange(1, len(r.train_curve) + 1)
        line = ax.plot(it, _smooth(r.train_curve), lw=1, label=f"trial {r.trial} train")[0]
        ax.plot(it, _smooth(r.test_curve), lw=1, ls="--", color=line.get_color(), label=f"trial {r.trial} test")
        if r.evals:
            ax.plot([e["iteration"] for e in r.evals], [e["test_loss"] for e in r.evals], "o", ms=3, color=line.get_color())
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss (scaled units)")
    ax.set_title("loss curves (dots: whole test split)")
    if len(results) <= 6:
        ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)


def write_tensorboard(results: list[TrialResult], folder: Path) -> None:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as exc:  # pragma: no cover - tensorboard is a dependency
        raise RuntimeError("tensorboard = true needs the tensorboard package") from exc
    for r in results:
        with SummaryWriter(str(folder / f"trial{r.trial:03d}")) as w:
            for i, (a, b) in enumerate(zip(r.train_curve, r.test_curve), start=1):
                w.add_scalar("loss/train", a, i)
                w.add_scalar("loss/test_batch", b, i)
            for e in r.evals:
                w.add_scalar("loss/test", e["test_loss"], e["iteration"])


def _smooth(values: list[float], width: int = 20) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64)
    if len(v) < width:
        return v
    c = np.cumsum(np.insert(v, 0, 0.0))
    head = c[1:width] / np.arange(1, width)
    return np.concatenate([head, (c[width:] - c[:-width]) / width])


def _short(params: dict) -> dict:
    keys = ("model", "learning_rate", "batch_size", "seq_length", "cnn_units", "rnn_units", "dnn_units", "dropout", "reg_scale", "loss", "x_scaler", "y_scaler")
    return {k: params[k] for k in keys}


def _write_text(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
