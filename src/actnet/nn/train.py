"""Training: one trial per combination of the search space, best weights across all trials.

A trial runs a fixed number of iterations; each is a training step (Adam) on a random batch
of windows of the train split and a test step on a random batch of the test split. Every
``eval_every`` iterations the whole test split is evaluated; the weights with the lowest
whole-test loss across *all* trials are the result (the thesis's ``compareLoss``). With
``early_stopping = N`` a trial stops after N evaluations without improving its own best.

Trials are independent (:func:`run_trial` returns its history and its best weights), so a
local loop and a Ray Tune cluster give the same results; the global best and the thesis-style
"Saving weights" log lines are derived afterwards from the trial histories, in trial order.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from ..data.scaling import Scaler, fit_scaler
from ..data.splits import Splits
from ..data.store import Dataset
from .models import ModelConfig, build_model, regularization
from .windows import WindowSampler

EVAL_BATCH = 4096


@dataclass
class PreparedData:
    """A dataset and its splits, as every trial needs them."""

    dataset: Dataset
    splits: Splits

    def rows(self, name: str) -> np.ndarray:
        return self.splits.rows(name)

    def segments(self, name: str) -> list[tuple[int, int]]:
        return self.splits.segments(name)


@dataclass
class TrialResult:
    """What one trial produced.

    Attributes:
        trial: index in the search space.
        params: the trial's options.
        evals: per evaluation ``{"iteration", "train_loss", "test_batch_loss", "test_loss"}``
            (train_loss: mean over the iterations since the last evaluation).
        train_curve, test_curve: per-iteration batch losses.
        best_loss, best_iteration: the trial's lowest whole-test loss and when.
        best_state: state dict at that point (CPU tensors).
        seconds: wall time.
        stopped_early: whether early stopping ended it.
    """

    trial: int
    params: dict
    evals: list[dict] = field(default_factory=list)
    train_curve: list[float] = field(default_factory=list)
    test_curve: list[float] = field(default_factory=list)
    best_loss: float = float("inf")
    best_iteration: int = -1
    best_state: dict | None = None
    seconds: float = 0.0
    stopped_early: bool = False


def model_config(params: dict, dataset: Dataset) -> ModelConfig:
    """The architecture of a trial, sized from the dataset's feature spec."""
    return ModelConfig(
        kind=params["model"], num_bones=len(dataset.spec.bones), per_bone=dataset.spec.per_bone,
        seq_length=int(params["seq_length"]), cnn_units=params["cnn_units"], cnn_kernel=int(params["cnn_kernel"]),
        pooling=bool(params["pooling"]), rnn_units=params["rnn_units"], dnn_units=params["dnn_units"],
        activation=params["activation"], dropout=float(params["dropout"]), batch_norm=bool(params["batch_norm"]),
        kernel_regularizer=params["kernel_regularizer"], activity_regularizer=params["activity_regularizer"],
        reg_scale=float(params["reg_scale"]), bone_identity=bool(params["bone_identity"]),
    )  # fmt: skip


def fit_scalers(params: dict, data: PreparedData) -> tuple[Scaler, Scaler]:
    """x and y scalers fitted on the training split only."""
    train = data.rows("train")
    rng = tuple(params["minmax_range"])
    return (
        fit_scaler(params["x_scaler"], data.dataset.X[train], rng),
        fit_scaler(params["y_scaler"], data.dataset.y[train], rng),
    )


def loss_function(name: str) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    if name == "l2":
        return torch.nn.functional.mse_loss
    if name == "l1":
        return torch.nn.functional.l1_loss
    raise ValueError(f"loss must be 'l1' or 'l2', got {name!r}")


def pick_device(name: str = "auto") -> torch.device:
    """CPU by default, CUDA when present (``name``: auto / cpu / cuda)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name not in ("cpu", "cuda"):
        raise ValueError(f"device must be auto, cpu or cuda, got {name!r}")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("device cuda requested but no CUDA device is available")
    return torch.device(name)


def samplers(params: dict, data: PreparedData, x_scaler: Scaler, y_scaler: Scaler) -> dict[str, WindowSampler]:
    """Window samplers over the scaled train / test / performance splits. A split with a
    fraction of 0 falls back to the one before it (performance → test → train): with
    ``fractions = [1, 0, 0]`` every clip is trained on and the checkpoint is chosen by the
    training loss (for a model meant to ship, not to be measured)."""
    X = x_scaler.transform(data.dataset.X)
    y = y_scaler.transform(data.dataset.y)
    seq, thesis = int(params["seq_length"]), bool(params["thesis_window"])
    segs = {name: data.segments(name) for name in ("train", "test", "performance")}
    segs["test"] = segs["test"] or segs["train"]
    segs["performance"] = segs["performance"] or segs["test"]
    return {name: WindowSampler.from_segments(X, y, seg, seq, thesis) for name, seg in segs.items()}


def run_trial(trial: int, params: dict, data: PreparedData, device: torch.device | None = None, progress: Callable[[int, float, float], None] | None = None) -> TrialResult:
    """Train one trial; deterministic on CPU for a given ``params['seed']`` and trial index."""
    device = device or pick_device()
    seed = int(params["seed"]) * 1000 + trial
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    x_scaler, y_scaler = fit_scalers(params, data)
    sets = samplers(params, data, x_scaler, y_scaler)
    model = build_model(model_config(params, data.dataset)).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=float(params["learning_rate"]))
    loss_fn = loss_function(params["loss"])
    result = TrialResult(trial, dict(params))
    iterations, every, patience = int(params["iterations"]), max(1, int(params["eval_every"])), int(params["early_stopping"])
    bs = int(params["batch_size"])
    stale, since = 0, []
    t0 = time.perf_counter()
    for it in range(1, iterations + 1):
        train_loss = _train_step(model, opt, loss_fn, sets["train"].sample(rng, bs), device)
        test_loss = _test_step(model, loss_fn, sets["test"].sample(rng, bs), device)
        result.train_curve.append(train_loss)
        result.test_curve.append(test_loss)
        since.append(train_loss)
        if progress:
            progress(it, train_loss, test_loss)
        if it % every == 0 or it == iterations:
            full = evaluate_loss(model, loss_fn, sets["test"], device)
            result.evals.append({"iteration": it, "train_loss": float(np.mean(since)), "test_batch_loss": test_loss, "test_loss": full})
            since = []
            if full < result.best_loss:
                result.best_loss, result.best_iteration, stale = full, it, 0
                result.best_state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
            else:
                stale += 1
                if patience and stale >= patience:
                    result.stopped_early = True
                    break
    result.seconds = time.perf_counter() - t0
    return result


def _train_step(model, opt, loss_fn, batch, device) -> float:
    model.train()
    xb, yb = (torch.from_numpy(a).to(device) for a in batch)
    loss = loss_fn(model(xb), yb) + regularization(model)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return float(loss.detach())


@torch.no_grad()
def _test_step(model, loss_fn, batch, device) -> float:
    model.eval()
    xb, yb = (torch.from_numpy(a).to(device) for a in batch)
    return float(loss_fn(model(xb), yb))


@torch.no_grad()
def predict(model: torch.nn.Module, sampler: WindowSampler, device: torch.device) -> tuple[np.ndarray, np.ndarray]:
    """(predictions, labels) over every window of ``sampler``, scaled units."""
    model.eval()
    preds, labels = [], []
    for xb, yb in sampler.iterate(EVAL_BATCH):
        preds.append(model(torch.from_numpy(xb).to(device)).cpu().numpy())
        labels.append(yb)
    return np.concatenate(preds), np.concatenate(labels)


def evaluate_loss(model, loss_fn, sampler: WindowSampler, device) -> float:
    """Mean loss over the whole split (scaled units, no regularisation)."""
    pred, y = predict(model, sampler, device)
    return float(loss_fn(torch.from_numpy(pred), torch.from_numpy(y)))


def performance_metrics(model, params: dict, data: PreparedData, device: torch.device | None = None) -> dict:
    """The thesis's performance-split report: loss (scaled; ``l2_loss`` is the mean squared
    error whatever the trial's loss, the thesis's "Total L2 Test Loss"), total MAE in original units
    ("post-scaled"), MAE per feature ``[v x, v y, v z, w x, w y, w z]`` (mean over bones) and
    per bone; ``split`` names the rows measured (``"train"`` or ``"test"`` when the
    performance split is empty, see :func:`samplers`)."""
    device = device or pick_device()
    x_scaler, y_scaler = fit_scalers(params, data)
    sampler = samplers(params, data, x_scaler, y_scaler)["performance"]
    pred, y = predict(model.to(device), sampler, device)
    pred_t, y_t = torch.from_numpy(pred), torch.from_numpy(y)
    loss = float(loss_function(params["loss"])(pred_t, y_t))
    err = np.abs(y_scaler.inverse(pred.astype(np.float64)) - y_scaler.inverse(y.astype(np.float64)))
    per = err.reshape(len(err), -1, 6)
    bones = list(data.dataset.spec.bones)
    return {
        "loss": loss,
        "loss_kind": params["loss"],
        "l2_loss": float(loss_function("l2")(pred_t, y_t)),
        "rows": int(len(err)),
        "split": next(name for name in ("performance", "test", "train") if data.segments(name)),
        "mae": float(err.mean()),
        "mae_features": per.mean(axis=(0, 1)).tolist(),
        "mae_per_bone": {b: float(per[:, i].mean()) for i, b in enumerate(bones)},
        "mae_per_bone_feature": {b: per[:, i].mean(axis=0).tolist() for i, b in enumerate(bones)},
    }


class TrainingFailed(RuntimeError):
    """Every trial of a training run failed (its losses never finite)."""


def best_trial(results: list[TrialResult]) -> TrialResult:
    """The trial with the lowest whole-test loss (the first on ties)."""
    done = [r for r in results if r.best_state is not None]
    if not done:
        raise TrainingFailed("no trial produced finite weights: every trial's loss went to NaN or infinity (a learning rate or regularisation too large?)")
    return min(done, key=lambda r: (r.best_loss, r.trial))


def saving_events(results: list[TrialResult]) -> list[tuple[TrialResult, dict]]:
    """The evaluations that improved the best loss across all trials, in trial order (the
    moments the thesis's compareLoss saved weights)."""
    best, events = float("inf"), []
    for r in sorted(results, key=lambda r: r.trial):
        for e in r.evals:
            if e["test_loss"] < best:
                best = e["test_loss"]
                events.append((r, e))
    return events


def restore(result: TrialResult, data: PreparedData) -> torch.nn.Module:
    """The trial's best model (CPU, eval mode)."""
    model = build_model(model_config(result.params, data.dataset))
    model.load_state_dict(copy.deepcopy(result.best_state))
    return model.eval()
