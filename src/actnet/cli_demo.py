"""``actnet demo``: the main job on built-in clips, end to end."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer
from .cli_common import out


def demo_command(
    out_dir: Annotated[Path, typer.Option("--out", help="Folder for the demo's dataset and training run.")] = Path("out/demo"),
    config: Annotated[Path, typer.Option(help="Training config (TOML).")] = Path("configs/tiny.toml"),
) -> None:
    """The main job on the built-in clips: simulate every clip (plain and mirrored) with the
    analytic controller, record a dataset from them, train a tiny model and check its bundle."""
    from .cli import _simulate_one, summary_table
    from .data.recorder import RecordOptions, record
    from .data.store import save_dataset
    from .motion.library import builtin_names, load_clip, prepare
    from .nn.bundle import check_bundle
    from .nn.config import load_config
    from .nn.experiment import train
    from .sim import kernels
    from .sim.controllers import AnalyticController
    from .sim.perturb import PerturbOptions
    from .sim.scene import SceneOptions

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
    out.print(f"4. bundle {run.bundle}: ONNX Runtime matches PyTorch (max relative difference {report['max_rel_diff']:.1e}), opset {report['opset']}")
    out.print(f"demo done in {time.perf_counter() - t0:.0f} s")
