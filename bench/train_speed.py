"""Training throughput: samples/s of actnet's trainer on the B2-shaped ActNet (LSTM 512,
dense 2048, windows of 5, batch 512) next to a bare PyTorch loop over the same model and the
same batches, and the ratio (goal >= 0.9).

Steady state on both sides (set-up and the final evaluation excluded). Both sides do what
one iteration of a trial does — an Adam step on a training batch and a
forward pass on a test batch — so the ratio is the cost of actnet's bookkeeping (window
sampling, scaling, losses, regularisation, history). Run on the CPU here; pass
``--device cuda`` on a GPU machine.

    .venv/bin/python bench/train_speed.py [--iterations 20] [--threads 2]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from rich.console import Console
from rich.table import Table


def synthetic_data(rows: int = 20000, seed: int = 0):
    """A dataset with the B2 layout (16 bones, 6 features, 6 labels) and run boundaries."""
    from actnet.data.features import FeatureSpec
    from actnet.data.splits import split_dataset
    from actnet.data.store import Dataset
    from actnet.nn.train import PreparedData

    rng = np.random.default_rng(seed)
    runs = [{"clip": f"clip{i:02d}", "mirrored": m, "rows": rows // 40, "duration_s": rows // 40 * 0.02} for i in range(20) for m in (False, True)]
    n = sum(r["rows"] for r in runs)
    X = rng.normal(size=(n, 96)).astype(np.float32)
    y = (X @ rng.normal(size=(96, 96)) * 0.1).astype(np.float32)
    step = np.concatenate([np.arange(r["rows"]) for r in runs]).astype(np.int32)
    ds = Dataset(FeatureSpec("thesis"), X, y, runs, step, step * 0.02, np.zeros(n, bool), {"dt": 0.02})
    return PreparedData(ds, split_dataset(ds))


def actnet_rate(params: dict, data, device: torch.device) -> float:
    """Steady-state samples/s of ``run_trial``: two trials of N and 2N iterations, the
    difference divided by N iterations, so the one-off set-up (scalers, model) and the final
    whole-test evaluation cancel out."""
    from actnet.nn.train import run_trial

    def timed(iterations: int) -> float:
        t0 = time.perf_counter()
        run_trial(0, {**params, "iterations": iterations}, data, device)
        return time.perf_counter() - t0

    n = params["iterations"]
    return n * params["batch_size"] / (timed(2 * n) - timed(n))


def bare_rate(params: dict, data, device: torch.device) -> float:
    """The same model and batches, drawn beforehand, in a minimal PyTorch loop."""
    from actnet.nn.train import fit_scalers, model_config, samplers
    from actnet.nn.models import build_model

    xs, ys = fit_scalers(params, data)
    sets = samplers(params, data, xs, ys)
    rng = np.random.default_rng(0)
    bs = params["batch_size"]
    batches = [(sets["train"].sample(rng, bs), sets["test"].sample(rng, bs)) for _ in range(params["iterations"])]
    batches = [tuple(torch.from_numpy(a).to(device) for a in (*tr, *te)) for tr, te in batches]
    model = build_model(model_config(params, data.dataset)).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=params["learning_rate"])
    loss_fn = torch.nn.functional.l1_loss
    t0 = time.perf_counter()
    for xb, yb, xt, yt in batches:
        model.train()
        loss = loss_fn(model(xb), yb)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        model.eval()
        with torch.no_grad():
            loss_fn(model(xt), yt)
    if device.type == "cuda":
        torch.cuda.synchronize()
    return params["iterations"] * bs / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=0, help="PyTorch CPU threads (0: its default)")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    from actnet.nn.config import DEFAULTS

    params = {**DEFAULTS, "model": "actnet", "seq_length": 5, "rnn_units": [512], "dnn_units": [2048], "batch_size": 512,
              "x_scaler": "feature", "y_scaler": "feature", "loss": "l1", "iterations": args.iterations, "eval_every": 10**9}
    data = synthetic_data()
    device = torch.device(args.device)
    warm = {**params, "iterations": 2}
    actnet_rate(warm, data, device)
    bare_rate(warm, data, device)
    ours, bare = [], []
    for _ in range(args.repeats):  # interleaved
        bare.append(bare_rate(params, data, device))
        ours.append(actnet_rate(params, data, device))
    o, b = float(np.median(ours)), float(np.median(bare))
    table = Table(title=f"train_speed: B2 shape (LSTM 512, dense 2048, seq 5, batch 512), {args.iterations} iterations, median of {args.repeats}, {device}, {torch.get_num_threads()} threads")
    for col in ("loop", "samples/s", "ratio to bare", "goal", "met"):
        table.add_column(col, justify="left" if col == "loop" else "right")
    table.add_row("bare PyTorch (train step + test forward)", f"{b:,.0f}", "1.00", "", "")
    table.add_row("actnet trainer (run_trial)", f"{o:,.0f}", f"{o / b:.2f}", ">= 0.90", "yes" if o / b >= 0.9 else "NO")
    Console(width=160).print(table)


if __name__ == "__main__":
    main()
