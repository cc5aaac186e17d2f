"""``actnet site``: the static site (the viewer with the closed loop in the page)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import typer

from .common import (
    USER_ERRORS, MappingOption, RootTranslationOption, SkipFirstFrameOption, UnitsOption, UpOption, fail, out, positive, bvh_options, warn,
)

if TYPE_CHECKING:
    from ..motion.library import BvhOptions


def site_clips(specs: list[str] | None, bvh: "BvhOptions | None" = None) -> list:
    """The clips a site offers: those named, or every built-in clip (motion files read with
    ``bvh``, a :class:`actnet.motion.library.BvhOptions`)."""
    from ..motion.library import BvhOptions, builtin_names, load_clips

    return load_clips(specs or builtin_names(), bvh or BvhOptions(), warn=warn)


def site_command(
    out_dir: Annotated[Path, typer.Argument(metavar="OUT/", help="The folder to write: new, empty, or a site written before (its assets/, clips/ and models/ are replaced).")],
    clip: Annotated[Optional[list[str]], typer.Option("--clip", help="A clip the page offers (a motion file or a built-in name; repeatable). Default: every built-in clip.")] = None,
    seconds: Annotated[Optional[float], typer.Option(callback=positive, help="Cut each clip to its first SECONDS.")] = None,
    mapping: MappingOption = "auto",
    units: UnitsOption = "auto",
    up: UpOption = "auto",
    root_translation: RootTranslationOption = "auto",
    skip_first_frame: SkipFirstFrameOption = "auto",
) -> None:
    """Write the static site: the viewer page that runs the closed loop itself (MuJoCo's
    WebAssembly build; the analytic, compensated and network controllers, the network through
    onnxruntime-web; the collider dome), with its clips and the shipped network bundle. Publish
    the folder on any plain file server (no Python behind it), e.g. `python -m http.server -d
    OUT/`, then open index.html. A BVH file dropped on the page is read there with every
    reading option on auto; files that need these options go in with --clip."""
    from ..view.site import write_site

    try:
        bvh = bvh_options(mapping, units, up, root_translation, skip_first_frame)
        clips = site_clips(clip, bvh)
        write_site(out_dir, clips, seconds=seconds)
    except USER_ERRORS as exc:
        fail(exc)
    out.print(f"wrote {out_dir}: {len(clips)} clip(s) ({', '.join(c.label for c in clips)}); serve it, e.g. python -m http.server -d {out_dir} 8000, then open http://127.0.0.1:8000/")
