"""The closed loop in a browser tab (`actnet site`): headless Chromium, the page served by a
plain file server, the free body's analytic loop on MuJoCo's WebAssembly build.

Per clip and controller (analytic; the shipped network through onnxruntime-web): the paced
run (50 Hz, one avatar) to its end: steps per second kept, the longest tick spent stepping,
the main thread's long tasks (> 50 ms, PerformanceObserver) and steps the run fell behind by;
then the page's loop unpaced next to the Python loop (`actnet simulate`'s) with the same
controller on the same clip, same machine, and their ratio. Then reading a BVH file dropped on
the page (parsing and retargeting in its motion worker) next to Python's reading of the same
file (`load_clip` and `prepare`: what `actnet simulate FILE.bvh` does before its loop).

Goal (issue: actnet in a browser tab): the page keeps 50 Hz with one avatar.

    .venv/bin/python bench/page_loop.py [--seconds 10] [--clip SPEC ...] [--controller NAME ...]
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


def python_steps_per_second(loaded, seconds: float, controller: str, repeats: int = 3) -> float:
    """Best steps/s of the Python loop on the clip ``loaded`` (read once by the caller)."""
    from actnet.control.analytic import AnalyticController
    from actnet.control.network import NetworkController
    from actnet.motion.library import prepare
    from actnet.nn.bundle import PRETRAINED_BUNDLE
    from actnet.sim.loop import run
    from actnet.view.site import site_scene_options

    clip = prepare(loaded, 0.02, seconds=seconds)
    make = (lambda: NetworkController(PRETRAINED_BUNDLE)) if controller == "network" else AnalyticController
    run(clip, make(), options=site_scene_options())  # compile and warm up
    return max(run(clip, make(), options=site_scene_options()).steps_per_second for _ in range(repeats))


def python_read_seconds(path: str, repeats: int = 3) -> float:
    import time

    from actnet.motion.library import load_clip, prepare

    best = float("inf")
    for _ in range(repeats + 1):  # the first compiles the kinematics kernels (numba)
        t0 = time.perf_counter()
        _ = prepare(load_clip(path), 0.02).positions
        best = min(best, time.perf_counter() - t0)
    return best


def reading_table(browser, server, folder: Path, paths: list[Path]) -> Table:
    """Seconds to read each BVH file in the page's motion worker and in Python (best of 3)."""
    import shutil

    table = Table(title="reading a BVH file: the page's motion worker and Python, best of 3")
    for col in ("file", "frames", "page s", "python s", "page / python"):
        table.add_column(col, justify="right")
    (folder / "bench-mocap").mkdir()
    page = browser.open(f"{server.url}index.html?local=clips/walk.json&speed=5")
    try:
        page.wait("(() => { const l = window.actnetViewer.local; return l.stats && l.stats.steps > 0; })()", 60)
        for path in paths:
            shutil.copyfile(path, folder / "bench-mocap" / path.name)
            timed = f"(async () => {{ const t0 = performance.now(); const c = await window.actnetViewer.local.readMotion('bench-mocap/{path.name}'); return [c.numFrames, (performance.now() - t0) / 1000]; }})()"
            runs = [page.eval(timed, timeout=300) for _ in range(3)]
            seconds, py = min(r[1] for r in runs), python_read_seconds(str(path))
            table.add_row(path.name, str(runs[0][0]), f"{seconds:.2f}", f"{py:.2f}", f"{seconds / py:.2f}")
    finally:
        page.close()
    return table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0, help="seconds of each clip")
    ap.add_argument("--clip", action="append", help="clips (default: walk and a reference mocap clip)")
    ap.add_argument("--controller", action="append", choices=["analytic", "network"], help="controllers (default: both)")
    args = ap.parse_args()
    mocap = REPO.parent / "shared" / "mocap"
    read_files = [p for p in (mocap / "02_01.bvh", mocap / "01_01.bvh") if p.is_file()]
    specs = args.clip or ["walk", str(mocap / "02_01.bvh")]
    from actnet.view.site import SiteServer, write_site
    from actnet.cli.site import site_clips
    from test_view_browser import Browser

    table = Table(title=f"in-page loop (headless Chromium, one avatar, {args.seconds:g} s clips)")
    controllers = args.controller or ["analytic", "network"]
    for col in ("clip", "controller", "steps", "paced steps/s", "longest tick ms", "long tasks", "dropped", "page unpaced steps/s", "python steps/s", "page / python"):
        table.add_column(col, justify="right")
    with tempfile.TemporaryDirectory() as folder:
        extra = [] if "walk" in specs else ["walk"]  # the reading table's page runs walk
        clips = site_clips(specs + extra)
        if len(clips) != len(specs) + len(extra):
            sys.exit("page_loop: give --clip one clip at a time (a clip name or a motion file, not a folder)")
        write_site(folder, clips, seconds=args.seconds)
        browser = Browser()
        try:
            with SiteServer(folder) as server:
                index = json.loads(Path(folder, "clips", "index.json").read_text())["clips"]
                for (clip, entry), controller in ((c, k) for c in zip(clips, index) for k in controllers):
                    page = browser.open(f"{server.url}index.html?local={entry['file']}&controller={controller}")
                    page.wait("(() => { const l = window.actnetViewer && window.actnetViewer.local; return l && l.stats && l.stats.done; })()", args.seconds * 4 + 60)
                    stats = page.eval("window.actnetViewer.local.stats")
                    long_tasks = page.eval("window.__longtasks.slice()")
                    fast = page.eval(f"window.actnetViewer.local.throughput({3000 if controller == 'analytic' else 500})")
                    page.close()
                    py = python_steps_per_second(clip, args.seconds, controller)
                    table.add_row(
                        clip.label, controller, str(stats["steps"]), f"{stats['stepsPerSecond']:.1f}", f"{stats['longestTickMs']:.2f}",
                        f"{len(long_tasks)} (max {max(long_tasks, default=0):.0f} ms)", str(stats["droppedSteps"]),
                        f"{fast:,.0f}", f"{py:,.0f}", f"{fast / py:.2f}",
                    )  # fmt: skip
                reading = reading_table(browser, server, Path(folder), read_files) if read_files else None
        finally:
            browser.close()
    Console(width=200).print(table)
    if reading is None:
        print("no BVH reading table: the reference mocap clips 02_01.bvh and 01_01.bvh are not in ../shared/mocap")
    else:
        Console(width=200).print(reading)


if __name__ == "__main__":
    main()
