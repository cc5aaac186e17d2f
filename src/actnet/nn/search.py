"""Running the trials of a search: in this process, or on a Ray cluster with Ray Tune.

Both backends call :func:`actnet.nn.train.run_trial` for every trial and return the same
:class:`~actnet.nn.train.TrialResult` list (trial order), so everything derived from it —
the best weights, the log, the files — is the same.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from .train import PreparedData, TrialResult, pick_device, run_trial


def run_local(trials: list[dict], data: PreparedData, device: str = "auto", progress: Callable[[int, int, float, float], None] | None = None) -> list[TrialResult]:
    """Run the trials one after another in this process."""
    dev = pick_device(device)
    results = []
    for i, params in enumerate(trials):
        cb = (lambda it, tr, te, i=i: progress(i, it, tr, te)) if progress else None
        results.append(run_trial(i, params, data, dev, cb))
    return results


def run_ray(trials: list[dict], data: PreparedData, address: str = "local", device: str = "auto", cpus_per_trial: float = 1.0) -> list[TrialResult]:
    """Run the trials with Ray Tune.

    ``address``: ``local`` starts a Ray instance on this machine; ``auto`` connects to the
    running cluster (Ray's own ``auto``); anything else is a cluster address
    (``HOST:PORT`` or ``ray://HOST:PORT``). Each trial is one Tune trial; its history and best
    weights come back through a Tune checkpoint.
    """
    import ray
    from ray import tune

    started = False
    storage = tempfile.mkdtemp(prefix="actnet-ray-")
    if not ray.is_initialized():
        ray.init(address=None if address == "local" else address, include_dashboard=False, log_to_driver=False, configure_logging=False)
        started = True
    try:
        trainable = tune.with_resources(tune.with_parameters(_ray_trial, trials=trials, data=data, device=device), {"cpu": cpus_per_trial})
        tuner = tune.Tuner(
            trainable,
            param_space={"trial": tune.grid_search(list(range(len(trials))))},
            tune_config=tune.TuneConfig(metric="best_loss", mode="min"),
            run_config=tune.RunConfig(storage_path=storage, name="actnet", verbose=0),
        )
        grid = tuner.fit()
        results = []
        for res in grid:
            if res.error:
                raise RuntimeError(f"Ray trial failed: {res.error}")
            with res.checkpoint.as_directory() as ckpt:
                results.append(_load_result(Path(ckpt)))
        return sorted(results, key=lambda r: r.trial)
    finally:
        if started:
            ray.shutdown()
        shutil.rmtree(storage, ignore_errors=True)


def _ray_trial(config: dict, trials: list[dict], data: PreparedData, device: str) -> None:  # pragma: no cover - runs in Ray workers
    from ray import tune

    i = int(config["trial"])
    result = run_trial(i, trials[i], data, pick_device(device))
    with tempfile.TemporaryDirectory() as tmp:
        _save_result(result, Path(tmp))
        tune.report({"best_loss": result.best_loss, "trial": i}, checkpoint=tune.Checkpoint.from_directory(tmp))


def _save_result(result: TrialResult, folder: Path) -> None:
    """A trial result as JSON + safetensors (no pickles)."""
    from safetensors.torch import save_file

    meta = {k: getattr(result, k) for k in ("trial", "params", "evals", "train_curve", "test_curve", "best_loss", "best_iteration", "seconds", "stopped_early")}
    (folder / "result.json").write_text(json.dumps(meta))
    if result.best_state is not None:
        save_file({k: v.contiguous() for k, v in result.best_state.items()}, str(folder / "best.safetensors"))


def _load_result(folder: Path) -> TrialResult:
    from safetensors.torch import load_file

    meta = json.loads((folder / "result.json").read_text())
    weights = folder / "best.safetensors"
    return TrialResult(**meta, best_state=load_file(str(weights)) if weights.exists() else None)
