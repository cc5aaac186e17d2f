"""Round trips through a real Ubi Interact master next to actnet's own server, same bundle.

Three paths for a B2-shaped bundle (trained from out/results when present, else untrained of
the same shape), each at 50 Hz for 1 and 16 avatars:

- ``ubii``: this process is the Unity side (a Ubi client): it publishes ``[time step, 96
  features]`` per avatar on ``/bench/<case>-<i>/state`` through the master (tools/ubii-master,
  Node 14) to ``actnet ubii`` (its own process), which answers on ``/bench/<case>-<i>/action``
  through the master again;
- ``actnet serve``: the same states as STATE frames over actnet's WebSocket protocol;
- ``in-process``: ``OnnxRunner.predict`` on the same batch, paced at 50 Hz.

The round trip of an avatar is the time from its send to the arrival of its answer. The
ratio column is p50 / p99 of the path over actnet serve's.

    .venv/bin/python bench/ubii_latency.py [--seconds 10]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "bench"))

from serve_latency import DT, ServerProcess, drive, inprocess, shaped_bundle  # noqa: E402

from actnet.nn.bundle import load_bundle  # noqa: E402
from actnet.ubii.client import UbiiClient  # noqa: E402
from actnet.ubii.master import MasterProcess  # noqa: E402


def start_bridge(bundle: Path, master: MasterProcess) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "actnet.cli", "ubii", str(bundle), "--master", master.address,
           "--input-topic", "/bench/*/state", "--output-topic", "/bench/*/action", "--frame", "world"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    line = proc.stdout.readline()
    if "as client" not in line:
        raise RuntimeError(f"actnet ubii did not start: {line!r} {proc.stderr.read()}")
    return proc


def drive_ubii(master: MasterProcess, avatars: int, seconds: float, width: int) -> dict:
    """``avatars`` avatars at 50 Hz through the master; round trips (ms) and lost answers."""
    unity = UbiiClient(master.address, name="bench-unity")
    unity.register()
    unity.subscribe(regexps=["^/bench/[^/]+/action$"])
    time.sleep(0.3)
    row = np.random.default_rng(0).normal(0, 0.01, width).astype(np.float32)
    sent: dict[tuple[str, int], float] = {}
    rtts: list[float] = []

    def take(timeout: float) -> None:
        for rec in unity.receive(timeout):
            t = sent.pop((rec.topic, int(rec.values[0])), None)
            if t is not None:
                rtts.append(time.perf_counter() - t)

    warm = 25  # half a second to warm up; not counted
    steps = warm + int(round(seconds / DT))
    t0 = time.perf_counter()
    for k in range(steps):
        while (left := t0 + k * DT - time.perf_counter()) > 0:
            take(left)
        for i in range(avatars):
            if k >= warm:
                sent[(f"/bench/{avatars}-{i}/action", k)] = time.perf_counter()
            unity.publish(f"/bench/{avatars}-{i}/state", np.concatenate([[k], row]).astype(np.float32))  # a float_list, as Unity sends
    deadline = time.perf_counter() + 2.0
    while sent and time.perf_counter() < deadline:
        take(0.05)
    unity.close()
    a = np.asarray(rtts) * 1e3
    return {"replies": len(a), "lost": len(sent), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="measured seconds per case")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="ubii-bench-"))
    bundle = shaped_bundle("b2", tmp)
    print(f"bundle: {bundle}; {args.seconds:g} s per case at 50 Hz; {os.cpu_count()} cores", flush=True)
    rows = []
    with MasterProcess() as master:
        bridge = start_bridge(bundle, master)
        server = ServerProcess(bundle, core=None)
        width = load_bundle(bundle).num_features
        try:
            for avatars in (1, 16):
                u = drive_ubii(master, avatars, args.seconds, width)
                s = asyncio.run(drive(server.url, avatars, args.seconds, width, connections=1))
                p = inprocess(bundle, avatars, min(args.seconds, 5.0))["paced"]
                rows.append((avatars, u, s, p))
        finally:
            server.stop()
            bridge.terminate()
            try:
                bridge.wait(15)
            except subprocess.TimeoutExpired:
                bridge.kill()
    print()
    print("| avatars | path | replies | lost | p50 ms | p99 ms | ratio p50 / p99 to actnet serve |")
    print("|---|---|---|---|---|---|---|")
    for avatars, u, s, p in rows:
        print(f"| {avatars} | ubii (master + actnet ubii) | {u['replies']} | {u['lost']} | {u['p50']:.2f} | {u['p99']:.2f} | {u['p50'] / s['p50']:.2f} / {u['p99'] / s['p99']:.2f} |")
        print(f"| {avatars} | actnet serve | {s['replies']} | {s['lost']} | {s['p50']:.2f} | {s['p99']:.2f} | 1.00 / 1.00 |")
        print(f"| {avatars} | in-process predict | | | {p['p50']:.2f} | {p['p99']:.2f} | {p['p50'] / s['p50']:.2f} / {p['p99'] / s['p99']:.2f} |")


if __name__ == "__main__":
    main()
