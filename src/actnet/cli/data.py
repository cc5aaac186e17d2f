"""``actnet data …``: inspect and convert datasets."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer
from .common import USER_ERRORS, fail, out, positive
from rich.table import Table

data_app = typer.Typer(no_args_is_help=True, help="Inspect and convert datasets (Parquet <-> the thesis's CSV layout).")


@data_app.command("export-csv")
def export_csv_cmd(
    dataset: Annotated[Path, typer.Argument(help="Dataset file (Parquet).")],
    out_dir: Annotated[Path, typer.Argument(help="Folder for X.csv, y.csv and runs.json.")],
) -> None:
    """Write the thesis layout: X.csv and y.csv (header row, first column the time step),
    plus runs.json with the run boundaries and feature spec."""
    from ..data.csv_io import export_csv
    from ..data.store import load_dataset

    try:
        x_path, y_path = export_csv(load_dataset(dataset), out_dir)
    except USER_ERRORS as exc:
        fail(exc)
    out.print(f"wrote {x_path} and {y_path}")


@data_app.command("import-csv")
def import_csv_cmd(
    x_csv: Annotated[Path, typer.Argument(help="Features file (thesis layout).")],
    y_csv: Annotated[Path, typer.Argument(help="Labels file (thesis layout).")],
    out_path: Annotated[Path, typer.Option("--out", help="Dataset file to write (Parquet).")],
    features: Annotated[Optional[str], typer.Option(help="Feature set of files without runs.json: thesis (default) or rotvec.")] = None,
    dt: Annotated[Optional[float], typer.Option(callback=positive, help="Control step of files without runs.json, seconds (default 0.02).")] = None,
) -> None:
    """Read X/y CSV files in the thesis layout (run boundaries from runs.json, or where the
    step column restarts) into a dataset."""
    from ..data.csv_io import import_csv
    from ..data.store import save_dataset

    try:
        ds = import_csv(x_csv, y_csv, features=features, dt=dt)
        save_dataset(ds, out_path)
    except USER_ERRORS as exc:
        fail(exc)
    out.print(f"wrote {out_path}: {len(ds)} rows, {len(ds.runs)} runs, features {ds.spec.name} ({ds.spec.num_features} columns)")


@data_app.command("stats")
def stats_cmd(
    dataset: Annotated[Path, typer.Argument(help="Dataset file (Parquet).")],
    plots: Annotated[Optional[Path], typer.Option(help="Write histogram PNGs into this folder.")] = None,
    bones: Annotated[str, typer.Option(help="Bones to plot, comma-separated.")] = "Hips,LeftFoot,Head",
    all_columns: Annotated[bool, typer.Option("--all", help="Print every column, not only the pooled per-bone view.")] = False,
) -> None:
    """Per-feature mean, std, min and max (and histograms with --plots)."""
    from ..data.stats import feature_stats, plot_histograms, pooled_bone_stats
    from ..data.store import load_dataset

    if plots is not None and plots.exists() and not plots.is_dir():
        fail(f"--plots {plots}: a file of that name exists; name a folder for the histogram PNGs")
    try:
        ds = load_dataset(dataset)
    except USER_ERRORS as exc:
        fail(exc)
    out.print(f"{dataset}: {len(ds)} rows, {len(ds.runs)} runs, {ds.spec.body} body, features {ds.spec.name} v{ds.spec.version}, dt {ds.dt} s, {int(ds.contact.sum())} contact rows")
    if ds.spec.body == "free":
        out.print(_table("pooled over bones (the AllForOne view)", pooled_bone_stats(ds)))
    shown = [b.strip() for b in bones.split(",") if b.strip()]
    unknown = [b for b in shown if b not in ds.spec.bones]
    if unknown:
        fail(ValueError(f"bones {unknown} are not in this dataset (it has {list(ds.spec.bones)})"))
    rows = feature_stats(ds)
    if not all_columns:
        rows = [r for r in rows if _shown(r["name"], shown, ds.spec)]
    out.print(_table("per column" if all_columns else f"per column, bones {bones}", rows))
    if plots:
        paths = plot_histograms(ds, plots, bones=tuple(b.strip() for b in bones.split(",")))
        out.print(f"wrote {len(paths)} histogram PNGs to {plots}")


def _shown(column: str, bones: list[str], spec) -> bool:
    """Whether ``column`` belongs to one of ``bones``: a free body's column starts with its
    bone; a jointed body's names it among its parts, and its root and assist columns (no bone
    named) are always shown."""
    parts = column.split(".")
    if spec.body == "free":
        return parts[0] in bones
    named = [p for p in parts if p in spec.bones]
    return not named or named[0] in bones


def _table(title: str, rows: list[dict]) -> Table:
    table = Table(title=title)
    for col in ("name", "unit", "mean", "std", "min", "max"):
        table.add_column(col, justify="left" if col in ("name", "unit") else "right")
    for r in rows:
        table.add_row(r["name"], r.get("unit", ""), *(f"{r[k]:.5g}" for k in ("mean", "std", "min", "max")))
    return table
