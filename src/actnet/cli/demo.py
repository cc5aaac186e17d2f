"""``actnet demo``: the main job on built-in clips, end to end."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated

import typer
from .common import out


def demo_command(
    out_dir: Annotated[Path, typer.Option("--out", help="Folder for the demo's dataset and training run.")] = Path("out/demo"),
    config: Annotated[Path, typer.Option(help="Training config (TOML).")] = Path("configs/demo.toml"),
    unroll_iterations: Annotated[int, typer.Option(min=1, help="Optimiser steps of the unroll fine-tuning.")] = 200,
) -> None:
    """The whole pipeline on the built-in clips: simulate every clip (plain and mirrored) with
    the analytic controller, record a dataset from them (perturbed), train a small model, check
    its bundle, fine-tune it on closed-loop unrolls of its training clips, and evaluate both in
    closed loop on the clips they never saw (plain and mirrored) against the analytic
    references (summary table, OUT/report/report.html); then runs the pretrained policy of the
    jointed body on the built-in clips under gravity with no assist."""
    from .simulate import _simulate_one, summary_table
    from .evaluate import _table as _evaluation_table
    from ..evaluate.harness import evaluate_run
    from ..evaluate.report import write_report
    from ..data.recorder import RecordOptions, record
    from ..data.store import save_dataset
    from ..motion.library import builtin_names, load_clip, prepare
    from ..nn.export import check_bundle
    from ..nn.config import load_config
    from ..nn.experiment import train
    from ..nn.unroll import UnrollOptions, finetune
    from ..sim import kernels
    from ..control.analytic import AnalyticController
    from ..control.network import NetworkController
    from ..sim.perturb import PerturbOptions
    from ..sim.scene import SceneOptions

    t0 = time.perf_counter()
    try:
        train_config = load_config(config)  # fail before the work, not after it
    except (ValueError, FileNotFoundError) as exc:
        raise typer.BadParameter(f"{exc} (run the demo from the checkout, or pass --config)", param_hint="--config") from None
    kernels.warm_up()
    clips = [prepare(load_clip(name)) for name in builtin_names()]
    summaries = [_simulate_one(c, AnalyticController(), SceneOptions(), 0, 0.05, None, None) for clip in clips for c in (clip, clip.mirror())]
    out.print(summary_table(summaries, title="1. analytic controller, built-in clips"))
    broken = [s["clip"] for s in summaries if s["broken"]]
    out.print(f"{len(summaries)} runs, {'none' if not broken else ', '.join(broken)} broken.\n")

    dataset = record(clips, RecordOptions(perturb=PerturbOptions()))
    path = save_dataset(dataset, out_dir / "data.parquet")
    out.print(f"2. recorded {path}: {len(dataset)} rows from {len(dataset.runs)} runs (rotvec features, perturbed)\n")

    run = train(train_config, path, out_dir / "run")
    out.print(f"3. trained {config} -> {run.folder}")
    out.print((run.folder / "log.txt").read_text())
    report = check_bundle(run.bundle)
    out.print(f"4. bundle {run.bundle}: ONNX Runtime matches PyTorch (max relative difference {report['max_rel_diff']:.1e}), opset {report['opset']}\n")

    held_out = _held_out_clips(run.folder)
    training_clips = [c for c in clips if c.name not in held_out]
    tuned, scores = finetune(run.bundle, [r for c in training_clips for r in (c, c.mirror())], out_dir / "unroll", UnrollOptions(iterations=unroll_iterations))
    out.print(f"5. fine-tuned on closed-loop unrolls of the {len(training_clips)} training clips -> {tuned}: unroll score {scores['before_loss']:.3f} -> {scores['after_loss']:.3f} "
              f"(position {scores['before_pos_err_mm']:.3f} -> {scores['after_pos_err_mm']:.3f} mm, gap {scores['before_gap_mm']:.3f} -> {scores['after_gap_mm']:.3f} mm)\n")  # fmt: skip

    prepared = {c.name: c for c in clips}
    runs = [c for name in held_out for c in (prepared[name], prepared[name].mirror())]
    trained = [_simulate_one(c, NetworkController(run.bundle), SceneOptions(), 0, 0.05, None, None) for c in runs]
    evaluations = [evaluate_run(c, tuned) for c in runs]
    report_path = write_report(evaluations, out_dir / "report", f"actnet demo: {tuned} on held-out clips")
    out.print(_evaluation_table(evaluations))
    out.print(f"6. closed loop on the held-out clips {', '.join(held_out)} (plain and mirrored):")
    for name, net in (("trained", trained), ("fine-tuned", [ev.outcomes["network"].summary for ev in evaluations])):
        broken = sum(s["broken"] for s in net)
        out.print(f"   {name}: {len(net) - broken} of {len(net)} runs hold together; position error {max(s['pos_err_mean_m'] for s in net) * 1e3:.2f} mm at most "
                  f"(mean per run), largest joint gap {max(s['gap_max_m'] for s in net) * 100:.2f} cm")  # fmt: skip
    out.print(f"report: {report_path}\n")
    _jointed_step([load_clip(name) for name in builtin_names()])
    out.print(f"demo done in {time.perf_counter() - t0:.0f} s")


def _jointed_step(clips: list) -> None:
    """Step 7: the pretrained jointed policy on ``clips`` under gravity, no assist."""
    from .jointed import RunSettings, run_all, jointed_table

    summaries = run_all(clips, [("network", "off")], RunSettings())
    out.print(jointed_table(summaries, title="7. jointed body under gravity, no assist: the pretrained policy"))
    up = [s for s in summaries if not s["fell"]]
    mean = f"; mean per-joint position error of those {sum(s['mpjpe_m'] for s in up) / len(up) * 1e3:.1f} mm" if up else ""
    out.print(f"{len(up)} of {len(summaries)} runs stay up{mean} (what it keeps up and what not: docs/RESULTS.md)")


def _held_out_clips(run_folder: Path) -> list[str]:
    """The clips of the run's test and performance splits (never trained on)."""
    clips = json.loads((run_folder / "summary.json").read_text())["splits"]["clips"]
    return sorted(set(clips["test"]) | set(clips["performance"]))
