"""Error-over-time plots per bone group and an HTML report that embeds them."""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path

import numpy as np

from ..io import atomic_path
from .harness import RunEvaluation, group_errors

COLORS = {"network": "#e07020", "analytic": "#3060d0", "compensated": "#30a050"}


def plot_run(evaluation: RunEvaluation) -> bytes:
    """PNG bytes: per bone group, position error against time for each controller, with a
    marker where a controller's body first broke."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9, 6.5))
    FigureCanvasAgg(fig)
    axes = fig.subplots(3, 1, sharex=True)
    for name, outcome in evaluation.outcomes.items():
        t = (np.arange(outcome.traj.num_steps) + 1) * outcome.traj.dt
        for ax, (group, err) in zip(axes, group_errors(outcome.metrics).items()):
            ax.plot(t, np.maximum(err, 1e-9), lw=1, color=COLORS.get(name), label=outcome.controller)
            ax.set_title(group, fontsize=9)
            ax.set_yscale("log")
            if outcome.summary["first_break_s"] is not None:
                ax.axvline(outcome.summary["first_break_s"], color=COLORS.get(name), ls="--", lw=0.8)
    axes[-1].set_xlabel("time (s)")
    axes[1].set_ylabel("mean position error (m)")
    axes[0].legend(fontsize=8, loc="upper right")
    fig.suptitle(f"{evaluation.clip}: error over time (dashed: first break)", fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    return buf.getvalue()


def write_report(evaluations: list[RunEvaluation], folder: str | Path, title: str) -> Path:
    """Write one PNG per run and ``report.html`` (PNGs embedded) into ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    sections = []
    for ev in evaluations:
        png = plot_run(ev)
        name = ev.clip.replace(" ", "_").replace("(", "").replace(")", "") + ".png"
        with atomic_path(folder / name) as tmp:
            tmp.write_bytes(png)
        sections.append(_section(ev, base64.b64encode(png).decode()))
    with atomic_path(folder / "results.json") as tmp:
        tmp.write_text(json.dumps([e.to_dict() for e in evaluations], indent=1))
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1000px}}table{{border-collapse:collapse;margin:1em 0}}
td,th{{border:1px solid #ccc;padding:3px 8px;text-align:right}}th:first-child,td:first-child{{text-align:left}}
.broken{{color:#c00;font-weight:bold}}</style></head><body><h1>{html.escape(title)}</h1>
<p>Per run: the network controller, the analytic (deadbeat) controller and the latency-compensated analytic
controller under identical conditions. Ratios are network / compensated.</p>{''.join(sections)}</body></html>"""
    path = folder / "report.html"
    with atomic_path(path) as tmp:
        tmp.write_text(page)
    return path


def _section(ev: RunEvaluation, png_b64: str) -> str:
    keys = ("pos_err_mean_m", "rot_err_mean_deg", "gap_max_m", "broken", "first_break_s", "steps_per_second")
    rows = "".join(
        f"<tr><td>{html.escape(o.controller)}</td>" + "".join(_cell(o.summary[k]) for k in keys) + "</tr>" for o in ev.outcomes.values()
    )
    ratios = ", ".join(f"{k}: {v:.2f}" if v is not None else f"{k}: n/a" for k, v in ev.ratios.items())
    head = "".join(f"<th>{k}</th>" for k in ("controller",) + keys)
    return (f"<h2>{html.escape(ev.clip)}</h2><table><tr>{head}</tr>{rows}</table><p>network / compensated: {html.escape(ratios)}</p>"
            f'<img alt="error over time, {html.escape(ev.clip)}" src="data:image/png;base64,{png_b64}" width="900">')  # fmt: skip


def _cell(v) -> str:
    if isinstance(v, bool):
        return f'<td class="{"broken" if v else ""}">{v}</td>'
    if isinstance(v, float):
        return f"<td>{v:.4g}</td>"
    return f"<td>{'' if v is None else v}</td>"
