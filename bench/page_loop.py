"""The closed loop in a browser tab (`actnet site`): headless Chromium, the page served by a
plain file server, the free body's analytic loop on MuJoCo's WebAssembly build.

Per clip: the paced run (50 Hz, one avatar) to its end: steps per second kept, the longest
tick spent stepping, the main thread's long tasks (> 50 ms, PerformanceObserver) and steps
dropped; then the page's loop unpaced next to the Python loop (`actnet simulate`'s) on the
same clip, same machine, and their ratio.

Goal (issue: actnet in a browser tab): the page keeps 50 Hz with one avatar.

    .venv/bin/python bench/page_loop.py [--seconds 10] [--clip SPEC ...]
"""

from __future__ import annotations

import argparse
import sys
import json
import tempfile
from pathlib import Path

from rich.console import Console
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))  # the headless-Chromium driver the browser tests use


def python_steps_per_second(spec: str, seconds: float, repeats: int = 3) -> float:
    from actnet.control.analytic import AnalyticController
    from actnet.motion.library import load_clip, prepare
    from actnet.sim.loop import run

    clip = prepare(load_clip(spec), 0.02, seconds=seconds)
    run(clip, AnalyticController())  # compile and warm up
    return max(run(clip, AnalyticController()).steps_per_second for _ in range(repeats))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0, help="seconds of each clip")
    ap.add_argument("--clip", action="append", help="clips (default: walk and a reference mocap clip)")
    args = ap.parse_args()
    specs = args.clip or ["walk", str(REPO.parent / "shared" / "mocap" / "02_01.bvh")]
    from actnet.view.site import SiteServer, write_site
    from actnet.cli.site import site_clips
    from test_view_browser import Browser

    table = Table(title=f"in-page loop (headless Chromium, one avatar, {args.seconds:g} s clips)")
    for col in ("clip", "steps", "paced steps/s", "longest tick ms", "long tasks", "dropped", "page unpaced steps/s", "python steps/s", "page / python"):
        table.add_column(col, justify="right")
    with tempfile.TemporaryDirectory() as folder:
        clips = site_clips(specs)
        write_site(folder, clips, seconds=args.seconds)
        browser = Browser()
        try:
            with SiteServer(folder) as server:
                index = json.loads(Path(folder, "clips", "index.json").read_text())["clips"]
                for spec, clip, entry in zip(specs, clips, index):
                    page = browser.open(f"{server.url}index.html?local={entry['file']}")
                    page.wait("(() => { const l = window.actnetViewer && window.actnetViewer.local; return l && l.stats && l.stats.done; })()", args.seconds * 4 + 60)
                    stats = page.eval("window.actnetViewer.local.stats")
                    long_tasks = page.eval("window.__longtasks.slice()")
                    fast = page.eval("window.actnetViewer.local.throughput(3000)")
                    page.close()
                    py = python_steps_per_second(spec, args.seconds)
                    table.add_row(
                        clip.label, str(stats["steps"]), f"{stats['stepsPerSecond']:.1f}", f"{stats['longestTickMs']:.2f}",
                        f"{len(long_tasks)} (max {max(long_tasks, default=0):.0f} ms)", str(stats["droppedSteps"]),
                        f"{fast:,.0f}", f"{py:,.0f}", f"{fast / py:.2f}",
                    )  # fmt: skip
        finally:
            browser.close()
    Console(width=200).print(table)


if __name__ == "__main__":
    main()
