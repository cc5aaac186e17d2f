"""``actnet evaluate``: a bundle in closed loop against the analytic references."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console

from .cli_common import USER_ERRORS, console, fail
from rich.table import Table



def evaluate_command(
    bundle: Annotated[Path, typer.Argument(help="Model bundle folder.")],
    clip_specs: Annotated[list[str], typer.Argument(metavar="CLIP...", help="Built-in clips, bundled clips, .bvh files or folders.")],
    latency_steps: Annotated[int, typer.Option(min=0, help="Observation latency in control steps, for every controller.")] = 0,
    dome: Annotated[bool, typer.Option("--dome", help="Throw boxes at the follower (same boxes for every controller).")] = False,
    mirror: Annotated[bool, typer.Option("--mirror/--no-mirror", help="Also evaluate the mirrored copy of every clip.")] = True,
    seconds: Annotated[Optional[float], typer.Option(help="At most this many seconds of each clip (default: whole).")] = None,
    seed: Annotated[int, typer.Option(help="Collider dome seed.")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object per run.")] = False,
    report: Annotated[Optional[Path], typer.Option(help="Write error-over-time plots and report.html into this folder.")] = None,
) -> None:
    """Run each clip whole with the bundle's network controller and, under identical conditions,
    the analytic and the latency-compensated analytic controller; report the metrics of
    `simulate --json` for each and the ratios network / compensated."""
    from .evaluate.harness import evaluate_run
    from .evaluate.report import write_report
    from .motion.library import load_clips, prepare
    from .nn.bundle import load_bundle
    from .sim import kernels
    from .sim.dome import DomeOptions

    try:
        load_bundle(bundle)
        clips = [prepare(c, seconds=seconds) for c in load_clips(clip_specs)]
    except USER_ERRORS as exc:
        fail(exc)
    runs = [r for c in clips for r in ((c, c.mirror()) if mirror else (c,))]
    kernels.warm_up()
    evaluations = []
    for i, clip in enumerate(runs):
        ev = evaluate_run(clip, bundle, latency_steps, DomeOptions(seed=seed + i) if dome else None)
        evaluations.append(ev)
        if as_json:
            print(json.dumps(ev.to_dict()), flush=True)
    if not as_json:
        Console(width=200).print(_table(evaluations))
    if report:
        path = write_report(evaluations, report, f"actnet evaluate: {bundle} (latency {latency_steps} steps{', dome' if dome else ''})")
        console.print(f"report: {path}")


def _table(evaluations) -> Table:
    table = Table(title="closed-loop evaluation (ratio: network / compensated)")
    for col in ("clip", "controller", "pos err mean m", "rot err mean °", "gap max m", "broken", "first break s", "ratio pos err"):
        table.add_column(col, justify="left" if col in ("clip", "controller") else "right")
    for ev in evaluations:
        for name, o in ev.outcomes.items():
            s = o.summary
            ratio = ev.ratios["pos_err_mean_m"] if name == "network" else None
            table.add_row(ev.clip, o.controller, f"{s['pos_err_mean_m']:.2e}", f"{s['rot_err_mean_deg']:.3f}", f"{s['gap_max_m']:.3f}",
                          str(s["broken"]), "" if s["first_break_s"] is None else f"{s['first_break_s']:.2f}", "" if ratio is None else f"{ratio:.2f}")  # fmt: skip
    return table
