"""``actnet train`` and ``actnet bundle …``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer
from .common import SEED_MAX, USER_ERRORS, console, error, fail, out, positive, warn
from rich.table import Table

bundle_app = typer.Typer(no_args_is_help=True, help="Model bundles: bundle.json + weights.safetensors + model.onnx.")


def train_command(
    config: Annotated[Path, typer.Argument(help="Training config (TOML): \\[fixed] options, \\[search] lists, \\[data] split.")],
    data: Annotated[Path, typer.Option("--data", help="Dataset file (Parquet) from `actnet record`, or a folder holding one.")],
    out_dir: Annotated[Path, typer.Option("--out", help="Run folder: log, trials, loss curves, bundle/.")],
    ray: Annotated[Optional[str], typer.Option(help="Run the trials with Ray Tune: 'local' (start Ray here), 'auto' or a cluster ADDRESS.")] = None,
    device: Annotated[str, typer.Option(help="auto (CUDA when present), cpu or cuda.")] = "auto",
    progress: Annotated[bool, typer.Option("--progress/--no-progress", help="Progress bar with the losses.")] = True,
    threads: Annotated[int, typer.Option(min=0, help="PyTorch CPU threads (0: the config's setting, else PyTorch's default).")] = 0,
) -> None:
    """Train networks on a dataset: every combination of the config's search space is one
    trial; the weights with the lowest test loss across all trials become the model bundle."""
    from ..data.store import find_dataset, read_metadata
    from ..nn.config import load_config
    from ..nn.experiment import train

    try:
        cfg = load_config(config)
        data = find_dataset(data)
        read_metadata(data)  # a missing or foreign file fails before the trials start
    except USER_ERRORS as exc:
        fail(exc)
    if threads > 0:
        cfg.threads = threads
    trials = cfg.trials()
    bar = _bar(trials) if progress and not ray else None
    from ..nn.train import TrainingFailed

    try:
        run = train(cfg, data, out_dir, ray=ray, device=device, progress=bar[1] if bar else None)
    except (TrainingFailed, *USER_ERRORS) as exc:
        if bar:
            bar[0].stop()
        fail(exc, code=1 if isinstance(exc, TrainingFailed) else 2)
    finally:
        if bar:
            bar[0].stop()
    out.print((run.folder / "log.txt").read_text())
    out.print(f"run folder: {run.folder}  bundle: {run.bundle}")


def _bar(trials: list[dict]):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    total = sum(int(t["iterations"]) for t in trials)
    bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(), console=console, transient=True)
    task = bar.add_task("training", total=total)
    bar.start()
    done = {"n": 0}

    def update(trial: int, it: int, train_loss: float, test_loss: float) -> None:
        done["n"] += 1
        if it % 10 == 0:
            bar.update(task, completed=done["n"], description=f"trial {trial + 1}/{len(trials)} train {train_loss:.4g} test {test_loss:.4g}")

    return bar, update


@bundle_app.command("check")
def bundle_check(bundle: Annotated[Path, typer.Argument(help="Bundle folder.")]) -> None:
    """Validate a bundle: files, checksums, schema, and that ONNX Runtime reproduces PyTorch."""
    from ..nn.bundle import BundleError
    from ..nn.export import check_bundle

    try:
        report = check_bundle(bundle)
    except (BundleError, FileNotFoundError, ValueError) as exc:
        error(f"invalid bundle: {exc}")
        raise typer.Exit(1) from None
    table = Table(title=f"bundle {bundle}")
    table.add_column("check")
    table.add_column("value")
    for k, v in report.items():
        table.add_row(str(k), str(v))
    out.print(table)


def dagger_command(
    config: Annotated[Path, typer.Argument(help="Training config (TOML), used in every round.")],
    clip_specs: Annotated[list[str], typer.Argument(metavar="CLIP...", help="The clips the dataset was recorded from (only those of the training split are rolled out).")],
    data: Annotated[Path, typer.Option("--data", help="Dataset file (Parquet) from `actnet record`: round 0's training data.")],
    out_dir: Annotated[Path, typer.Option("--out", help="Folder for round<i>/data.parquet and round<i>/run/.")],
    rounds: Annotated[int, typer.Option(min=0, help="DAgger rounds after the first training.")] = 3,
    expert_fraction: Annotated[float, typer.Option(min=0.0, max=1.0, help="β of round 1: the fraction of steps on which the analytic command is applied during a rollout.")] = 0.5,
    decay: Annotated[float, typer.Option(min=0.0, max=1.0, help="β is multiplied by this from round to round.")] = 0.5,
    threads: Annotated[int, typer.Option(min=0, help="PyTorch CPU threads (0: the config's setting).")] = 0,
) -> None:
    """DAgger: train, roll out the bundle on the training clips (its network drives, the
    analytic controller labels every visited state), add those rows, train again; repeat."""
    from ..motion.library import load_clips, prepare
    from ..data.store import find_dataset, read_metadata
    from ..nn.config import load_config
    from ..nn.dagger import dagger

    try:
        cfg = load_config(config)
        data = find_dataset(data)
        dt = float(read_metadata(data)["dt"])  # roll out at the dataset's step
        clips = [prepare(c, dt=dt) for c in load_clips(clip_specs)]
    except USER_ERRORS as exc:
        fail(exc)
    if threads > 0:
        cfg.threads = threads
    try:
        done = dagger(cfg, data, clips, out_dir, rounds, expert_fraction, decay, log=lambda m: console.print(m, highlight=False))
    except USER_ERRORS as exc:
        fail(exc)
    out.print(f"DAgger: {len(done) - 1} rounds; final bundle {done[-1].run.bundle}")


def unroll_command(
    bundle: Annotated[str, typer.Argument(help="The bundle to fine-tune (rotvec features, no velocities), or 'pretrained'.")],
    clip_specs: Annotated[list[str], typer.Argument(metavar="CLIP...", help="Clips the unrolls start in: built-in names, bundled clips, motion files (.bvh, .fbx, .glb, .gltf) or folders.")],
    out_dir: Annotated[Path, typer.Option("--out", help="The fine-tuned bundle folder to write.")],
    mirror: Annotated[bool, typer.Option("--mirror/--no-mirror", help="Also start unrolls in the mirrored copy of every clip.")] = True,
    iterations: Annotated[int, typer.Option(min=1, help="Optimiser steps.")] = 300,
    steps: Annotated[int, typer.Option(min=1, help="Control steps per unroll.")] = 8,
    batch_size: Annotated[int, typer.Option(min=1, help="Unrolls per optimiser step.")] = 32,
    learning_rate: Annotated[float, typer.Option(callback=positive, help="Adam learning rate.")] = 1e-4,
    gap_weight: Annotated[float, typer.Option(min=0.0, help="Weight of the joint-gap penalty (per cm) against position (per cm) and rotation error (per degree); 0: none.")] = 1.0,
    push_m: Annotated[float, typer.Option(min=0.0, help="Standard deviation of each bone's starting position offset, m.")] = 0.01,
    push_deg: Annotated[float, typer.Option(min=0.0, help="Standard deviation of each bone's starting rotation offset, degrees.")] = 5.0,
    latency_steps: Annotated[int, typer.Option(min=0, help="Observation latency of the unrolls, steps. Above 0 the network gets its commands still in flight as inputs (added to a bundle without them, starting with no effect) and learns to compensate the delay itself.")] = 0,
    seed: Annotated[int, typer.Option(min=0, max=SEED_MAX, help="Sampling seed.")] = 0,
    threads: Annotated[int, typer.Option(min=0, help="PyTorch CPU threads (0: PyTorch's default).")] = 0,
) -> None:
    """Fine-tune a bundle on short closed-loop unrolls through a differentiable free-body model
    of the follower, scored on position and rotation error and joint gaps; writes a new bundle."""
    from ..motion.library import load_clips, prepare
    from ..nn.bundle import load_bundle, resolve_bundle
    from ..nn.unroll import UnrollOptions, finetune

    bundle = resolve_bundle(bundle)
    try:
        options = UnrollOptions(
            iterations=iterations, steps=steps, batch_size=batch_size, learning_rate=learning_rate, gap_weight=gap_weight,
            push_m=push_m, push_deg=push_deg, seed=seed, threads=threads, latency_steps=latency_steps,
        )  # fmt: skip
        dt = load_bundle(bundle).dt
        clips = [prepare(c, dt=dt) for c in load_clips(clip_specs)]
        clips = [r for c in clips for r in ((c, c.mirror()) if mirror else (c,))]
        path, scores = finetune(bundle, clips, out_dir, options, log=lambda m: console.print(m, highlight=False))
    except USER_ERRORS as exc:
        fail(exc)
    out.print(f"wrote {path}: unroll score {scores['before_loss']:.4f} -> {scores['after_loss']:.4f} (position {scores['before_pos_err_mm']:.3f} -> {scores['after_pos_err_mm']:.3f} mm, gap {scores['before_gap_mm']:.3f} -> {scores['after_gap_mm']:.3f} mm)")
    if scores["after_loss"] > scores["before_loss"]:
        warn(f"the unroll score got worse ({scores['before_loss']:.4f} -> {scores['after_loss']:.4f}): {path} tracks worse than {bundle} on these unrolls; "
             f"give more --iterations (now {iterations}) or a lower --learning-rate (now {learning_rate:g}), or keep the original")
