"""``actnet site``: the static site (the viewer with the closed loop in the page)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from .common import UNITS_HELP, USER_ERRORS, fail, out, positive


def site_clips(specs: list[str] | None, units: str = "auto") -> list:
    """The clips a site offers: those named, or every built-in clip."""
    from ..motion.library import BvhOptions, builtin_names, load_clips

    return load_clips(specs or builtin_names(), BvhOptions(units=units))


def site_command(
    out_dir: Annotated[Path, typer.Argument(metavar="OUT/", help="The folder to write: new, empty, or a site written before (its assets/, clips/ and models/ are replaced).")],
    clip: Annotated[Optional[list[str]], typer.Option("--clip", help="A clip the page offers (a motion file or a built-in name; repeatable). Default: every built-in clip.")] = None,
    seconds: Annotated[Optional[float], typer.Option(callback=positive, help="Cut each clip to its first SECONDS.")] = None,
    units: Annotated[str, typer.Option(help=UNITS_HELP)] = "auto",
) -> None:
    """Write the static site: the viewer page that runs the closed loop itself (MuJoCo's
    WebAssembly build; the analytic, compensated and network controllers, the network through
    onnxruntime-web; the collider dome), with its clips and the shipped network bundle. Publish
    the folder on any plain file server (no Python behind it), e.g. `python -m http.server -d
    OUT/`, then open index.html."""
    from ..view.site import write_site

    try:
        clips = site_clips(clip, units)
        write_site(out_dir, clips, seconds=seconds)
    except USER_ERRORS as exc:
        fail(exc)
    out.print(f"wrote {out_dir}: {len(clips)} clip(s) ({', '.join(c.label for c in clips)}); serve it, e.g. python -m http.server -d {out_dir} 8000, then open http://127.0.0.1:8000/")
