"""Serving start-up: the time from launching ``actnet serve`` to its first ``/health`` answer,
and the server's resident memory at rest, side by side:

- ``actnet serve``: the serving path as it is (ONNX Runtime and numpy; no PyTorch imported);
- the same server with PyTorch imported first (what every server process paid while the
  bundle reader imported PyTorch);
- with ``--lean-python PATH``: ``actnet serve`` from a lean install (``pip install
  'actnet[serve]'``: no PyTorch, numba or MuJoCo installed at all), e.g. made by
  ``uv venv /tmp/lean && uv pip install --python /tmp/lean/bin/python -e '.[serve]'``.

Each is the median of ``--repeats`` starts with the shipped bundle.

    .venv/bin/python bench/serve_start.py [--repeats 3] [--lean-python /tmp/lean/bin/python]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

PREFIX = "import runpy, sys; sys.argv = ['actnet', 'serve', '--port', '0']; "
CASES = {
    "actnet serve (no torch imported)": PREFIX + "runpy.run_module('actnet.cli', run_name='__main__')",
    "the same, PyTorch imported first": "import torch; " + PREFIX + "runpy.run_module('actnet.cli', run_name='__main__')",
}


def start_once(python: str, code: str, timeout: float = 120.0) -> tuple[float, float]:
    """(seconds from launch to /health, RSS MB one second later) of one server process."""
    t0 = time.perf_counter()
    proc = subprocess.Popen([python, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        if "ws://127.0.0.1:" not in line:
            raise RuntimeError(f"the server did not start: {line}{proc.stderr.read()}")
        port = int(line.split("ws://127.0.0.1:")[1].split()[0])
        while True:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2).read()
                break
            except OSError:
                if time.perf_counter() - t0 > timeout:
                    raise
                time.sleep(0.01)
        started = time.perf_counter() - t0
        time.sleep(1.0)
        return started, rss_mb(proc.pid)
    finally:
        proc.terminate()
        proc.wait(timeout=15)


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--lean-python", help="the python of a lean install (pip install 'actnet[serve]')")
    args = ap.parse_args()
    runs = [(name, sys.executable, code) for name, code in CASES.items()]
    if args.lean_python:
        runs.append(("lean install (actnet[serve])", args.lean_python, CASES["actnet serve (no torch imported)"]))
    print(f"serve start-up, the shipped bundle, median of {args.repeats}")
    print(f"{'case':<36} {'start to /health s':>19} {'RSS at rest MB':>15}")
    rows = {}
    for name, python, code in runs:
        got = [start_once(python, code) for _ in range(args.repeats)]
        rows[name] = (statistics.median(g[0] for g in got), statistics.median(g[1] for g in got))
        print(f"{name:<36} {rows[name][0]:>19.2f} {rows[name][1]:>15.0f}", flush=True)
    base, torch_first = rows["actnet serve (no torch imported)"], rows["the same, PyTorch imported first"]
    print(f"ratios (no torch / torch first): start {base[0] / torch_first[0]:.2f}, RSS {base[1] / torch_first[1]:.2f}")


if __name__ == "__main__":
    main()
