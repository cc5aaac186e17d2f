"""``actnet crossval``: a training recipe cross-validated by clip, in closed loop."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.table import Table

from .common import SEED_MAX, USER_ERRORS, console, fail, out, positive


def _latencies(value: str) -> tuple[int, ...]:
    try:
        steps = tuple(int(v) for v in value.split(",") if v.strip())
    except ValueError:
        raise typer.BadParameter(f"a comma-separated list of steps like 0,1,2,3, got {value!r}", param_hint="'--latencies'") from None
    if not steps or any(s < 0 or s > 50 for s in steps):
        raise typer.BadParameter(f"steps from 0 to 50, got {value!r}", param_hint="'--latencies'")
    return steps


def _gap_corrections(value: str) -> tuple[float, ...]:
    try:
        amounts = tuple(dict.fromkeys(float(v) for v in value.split(",") if v.strip()))
    except ValueError:
        raise typer.BadParameter(f"a comma-separated list of amounts like 0,1, got {value!r}", param_hint="'--gap-corrections'") from None
    if not amounts or not all(0.0 <= a <= 1.0 for a in amounts):
        raise typer.BadParameter(f"amounts from 0 to 1, got {value!r}", param_hint="'--gap-corrections'")
    return amounts


def crossval_command(
    config: Annotated[Path, typer.Argument(help="Training config (TOML), as for `actnet train`; its [data] split is replaced by the folds.")],
    data: Annotated[Path, typer.Option("--data", help="Dataset file (Parquet) from `actnet record` of the clips to cross-validate on.")],
    out_dir: Annotated[Path, typer.Option("--out", help="Folder: one run folder per fold (fold0/, ...) and crossval.json.")],
    folds: Annotated[int, typer.Option(min=2, max=100, help="Number of folds; a clip and its mirrored copy stay in one.")] = 4,
    latencies: Annotated[str, typer.Option(help="Observation latencies to evaluate, control steps, comma-separated.")] = "0,1,2,3",
    dome: Annotated[bool, typer.Option("--dome/--no-dome", help="Also evaluate under the collider dome (latency 0).")] = True,
    unroll_iterations: Annotated[int, typer.Option(min=0, help="Fine-tune each fold's bundle on this many steps of unrolls of its training clips (`actnet unroll`; 0: no fine-tuning).")] = 300,
    seconds: Annotated[Optional[float], typer.Option(callback=positive, help="Play at most this many seconds of each held-out clip (default: whole).")] = None,
    seed: Annotated[int, typer.Option(min=0, max=SEED_MAX, help="Shuffles the clips into folds; the dome's seed.")] = 0,
    threads: Annotated[int, typer.Option(min=0, help="PyTorch CPU threads (0: PyTorch's default).")] = 1,
    workers: Annotated[int, typer.Option(min=1, max=64, help="Folds run at a time, each in its own process (one core each).")] = 1,
    gap_corrections: Annotated[str, typer.Option(help="Evaluate the network controller with each of these joint-gap corrections (0..1, comma-separated; 0: none), side by side on the same runs.")] = "0,1",
) -> None:
    """Cross-validate a training recipe by clip: per fold, train (and fine-tune) a bundle
    without the fold's clips, then play each of them, plain and mirrored, at every latency and
    under the dome, next to the latency-compensated analytic reference; prints the table and
    writes crossval.json."""
    from ..data.store import find_dataset, read_metadata
    from ..evaluate.crossval import CrossvalOptions, run_crossval
    from ..nn.config import load_config
    from ..nn.train import TrainingFailed
    from ..nn.unroll import UnrollOptions
    from ..sim import kernels

    steps = _latencies(latencies)
    gaps = _gap_corrections(gap_corrections)
    try:
        cfg = load_config(config)
        data = find_dataset(data)
        read_metadata(data)
        options = CrossvalOptions(
            folds=folds, seed=seed, latencies=steps, dome=dome, seconds=seconds, threads=threads, gap_corrections=gaps,
            unroll=UnrollOptions(iterations=unroll_iterations, threads=threads) if unroll_iterations else None,
        )  # fmt: skip
        kernels.warm_up()
        report = run_crossval(cfg, data, out_dir, options, log=lambda m: console.print(m, highlight=False), workers=workers)
    except (TrainingFailed, *USER_ERRORS) as exc:
        fail(exc)
    out.print(summary_table(report["summary"]))
    console.print(f"wrote {Path(out_dir) / 'crossval.json'}", highlight=False)


def summary_table(summary: list[dict]) -> Table:
    """The cross-validation table: per fold and condition, then over all folds."""
    table = Table(title="cross-validation by clip: held-out runs (plain and mirrored)")
    for col in ("fold", "condition", "gap correction", "runs", "network broken", "compensated broken", "analytic broken", "median ratio", "max ratio", "network pos err mm (median)", "network largest gap mm"):
        table.add_column(col)
    for s in summary:
        ratio = lambda v: "n/a" if v is None else f"{v:.3f}"  # noqa: E731
        table.add_row(
            str(s["fold"]), s["condition"], f"{s['gap_correction']:g}", str(s["runs"]), str(s["network_broken"]), str(s["compensated_broken"]),
            str(s["analytic_broken"]), ratio(s["median_ratio"]), ratio(s["max_ratio"]), f"{s['network_pos_err_mm_median']:.3f}", ratio(s["network_gap_max_mm"]),
        )  # fmt: skip
    return table
