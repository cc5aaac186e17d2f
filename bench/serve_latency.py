"""Inference server latency: round trips over a real socket next to in-process ONNX Runtime.

The server (`actnet serve`, ONNX Runtime with 1 thread) runs in its own process pinned to one
core; the clients (asyncio, this process) on the other. Per model (B2-shaped ActNet and
C9-shaped AllForOne, trained bundles from out/results when present, else untrained ones of
the same shape) and per avatar count: every 20 ms (50 Hz) each connection sends one message
with a STATE per avatar; the round trip of each avatar is the time from that send to the
arrival of its ACTION. Next to it, in-process ``OnnxRunner.predict`` (1 thread) on the same
batch, and the ratio. First the host's own floor: a raw TCP echo at 50 Hz between the same
cores (what any server on this machine pays before doing anything). Then the largest number of avatars served at 50 Hz with p99 < 20 ms and
no lost reply, and a soak run (32 B2 avatars at 50 Hz): lost replies and the server's memory.

Goals (issue 6): one avatar's p99 within 0.5 ms of in-process inference; >= 64 B2 avatars at
50 Hz; AllForOne (16 bones in one call) far under the 20 ms step.

    .venv/bin/python bench/serve_latency.py [--quick] [--soak SECONDS (600)] [--seconds 5]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from actnet.nn.bundle import OnnxRunner, load_bundle  # noqa: E402
from actnet.serve import protocol as P  # noqa: E402
from actnet.serve.client import AsyncClient  # noqa: E402

DT = 0.02
GOAL_P99_MS = 20.0


def shaped_bundle(name: str, tmp: Path) -> Path:
    """A trained bundle of that shape from out/results, else an untrained one (same shape:
    latency does not depend on the weights)."""
    for cand in (ROOT / "out/results" / f"{name}_rotvec/bundle", ROOT / "out/results" / f"{name}_thesis/bundle"):
        if (cand / "bundle.json").is_file():
            return cand
    import torch

    from actnet.data.features import FeatureSpec
    from actnet.data.scaling import fit_scaler
    from actnet.nn.bundle import save_bundle
    from actnet.nn.models import ModelConfig, build_model

    cfg = (ModelConfig(seq_length=5, rnn_units=(512,), dnn_units=(2048,)) if name == "b2"
           else ModelConfig(kind="allforone", seq_length=5, rnn_units=(1024,), dnn_units=(1024, 1024)))  # fmt: skip
    spec = FeatureSpec("rotvec")
    torch.manual_seed(0)
    xs = fit_scaler("none", np.zeros((2, 96)))
    return save_bundle(tmp / name, build_model(cfg), cfg, spec, xs, fit_scaler("none", np.zeros((2, 96))), dt=DT)


class ServerProcess:
    def __init__(self, bundle: Path, core: int | None) -> None:
        cmd = [sys.executable, "-m", "actnet.cli", "serve", str(bundle), "--port", "0"]
        if core is not None:
            cmd = ["taskset", "-c", str(core)] + cmd
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
        line = self.proc.stdout.readline()
        if "ws://" not in line:
            raise RuntimeError(f"server did not start: {line!r}")
        self.port = int(line.split("ws://127.0.0.1:")[1].split()[0])
        self.url = f"ws://127.0.0.1:{self.port}"

    def stats(self) -> dict:
        return json.loads(urllib.request.urlopen(f"http://127.0.0.1:{self.port}/stats", timeout=5).read())

    def rss_mb(self) -> float:
        pid = self.proc.pid
        try:  # taskset execs the server in place: same pid
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
        except OSError:
            pass
        return float("nan")

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()


async def drive(url: str, avatars: int, seconds: float, width: int, connections: int | None = None) -> dict:
    """N avatars at 50 Hz for ``seconds``; returns round trips (ms) and lost replies."""
    nconn = connections or max(1, min(4, avatars // 16 or 1))
    clients = [await AsyncClient.connect(url) for _ in range(nconn)]
    groups = [list(range(i, avatars, nconn)) for i in range(nconn)]
    rng = np.random.default_rng(0)
    row = rng.normal(0, 0.01, width).astype(np.float32)
    sent: dict[tuple[int, int], float] = {}
    rtts: list[float] = []
    errors = 0

    async def reader(c: AsyncClient) -> None:
        nonlocal errors
        try:
            while True:
                msg = await c.ws.recv()
                now = time.perf_counter()
                for f in P.split_frames(msg):
                    if f.type == P.FrameType.ACTION:
                        sid, step = P.IDS.unpack_from(f.payload)
                        t = sent.pop((sid, step), None)
                        if t is not None:
                            rtts.append(now - t)
                    else:
                        errors += 1
        except Exception:  # noqa: BLE001 - closed at the end
            pass

    readers = [asyncio.create_task(reader(c)) for c in clients]
    body = row.tobytes()
    t0 = time.perf_counter()
    steps = int(round(seconds / DT))
    for k in range(steps):
        wait = t0 + k * DT - time.perf_counter()
        if wait > 0:
            await asyncio.sleep(wait)
        for c, g in zip(clients, groups):
            msg = b"".join(P.header(P.FrameType.STATE, 8 + len(body)) + P.IDS.pack(s, k) + body for s in g)
            now = time.perf_counter()
            for s in g:
                sent[(s, k)] = now
            await c.ws.send(msg)
    deadline = time.perf_counter() + 2.0
    while sent and time.perf_counter() < deadline:
        await asyncio.sleep(0.01)
    lost = len(sent)
    for c in clients:
        await c.close()
    for r in readers:
        r.cancel()
    a = np.asarray(rtts) * 1e3
    return {"avatars": avatars, "connections": nconn, "replies": len(a), "lost": lost, "errors": errors,
            "p50": float(np.percentile(a, 50)) if len(a) else float("nan"), "p99": float(np.percentile(a, 99)) if len(a) else float("nan")}  # fmt: skip


def inprocess(bundle: Path, avatars: int, seconds: float) -> dict:
    """In-process ``predict`` (1 thread) on the same batch: paced at 50 Hz like the server
    sees it (the core idles between calls, caches go cold), and back to back."""
    b = load_bundle(bundle)
    runner = OnnxRunner(b, threads=1)
    x = np.random.default_rng(0).normal(0, 0.01, (avatars, *b.input_shape)).astype(np.float32)
    for _ in range(3):
        runner.predict(x)
    out = {}
    for mode in ("paced", "hot"):
        times: list[float] = []
        start = time.perf_counter()
        while len(times) < 5 or (time.perf_counter() - start < seconds and len(times) < seconds / DT):
            if mode == "paced":
                time.sleep(max(DT - (times[-1] if times else 0), 0))
            t = time.perf_counter()
            runner.predict(x)
            times.append(time.perf_counter() - t)
        a = np.asarray(times) * 1e3
        out[mode] = {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99))}
    return out


def _echo_server(sock, core) -> None:
    import socket as so

    if core is not None:
        os.sched_setaffinity(0, {core})
    conn, _ = sock.accept()
    conn.setsockopt(so.IPPROTO_TCP, so.TCP_NODELAY, 1)
    while data := conn.recv(65536):
        conn.sendall(data)


def host_floor(server_core: int | None, seconds: float, size: int = 8 + 12 + 4 * 96) -> dict:
    """The host's own floor: a raw TCP echo of one STATE-sized message at 50 Hz between the
    same two cores (a process each, no WebSocket, no Python event loop, no inference)."""
    import multiprocessing as mp
    import socket as so

    sock = so.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen()
    proc = mp.get_context("fork").Process(target=_echo_server, args=(sock, server_core), daemon=True)
    proc.start()
    c = so.create_connection(sock.getsockname())
    c.setsockopt(so.IPPROTO_TCP, so.TCP_NODELAY, 1)
    msg, times = b"x" * size, []
    for _ in range(int(seconds / DT)):
        time.sleep(DT)
        t = time.perf_counter()
        c.sendall(msg)
        got = 0
        while got < size:
            got += len(c.recv(65536))
        times.append(time.perf_counter() - t)
    c.close()
    proc.join(5)
    a = np.asarray(times) * 1e3
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="short runs (1.5 s per level, 20 s soak)")
    ap.add_argument("--seconds", type=float, default=5.0, help="seconds per avatar level")
    ap.add_argument("--soak", type=float, default=600.0, help="soak duration, s (0: skip)")
    ap.add_argument("--models", default="b2,c9", help="comma-separated model shapes (b2, c9); '' for the soak alone")
    args = ap.parse_args()
    seconds = 1.5 if args.quick else args.seconds
    soak = min(args.soak, 20.0) if args.quick else args.soak
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    server_core = cores[0] if len(cores) >= 2 else None
    if len(cores) >= 2:
        os.sched_setaffinity(0, {cores[1]})
    print(f"serve latency: server pinned to core {server_core}, clients on core {cores[1] if len(cores) >= 2 else '-'}; "
          f"ONNX Runtime 1 thread; {seconds:g} s per level at 50 Hz", flush=True)  # fmt: skip
    tmp = Path(tempfile.mkdtemp(prefix="actnet-bench-"))
    floor = host_floor(server_core, max(seconds, 3.0))
    print(f"host floor (raw TCP echo at 50 Hz, same cores): p50 {floor['p50']:.3f} ms, p99 {floor['p99']:.3f} ms", flush=True)
    results = {"host_floor": floor}
    for name in [m for m in args.models.split(",") if m]:  # --models '' : the soak alone
        bundle = shaped_bundle(name, tmp)
        meta = load_bundle(bundle)
        print(f"\n{name.upper()}-shaped: {bundle} ({meta.config.kind}, {meta.meta.get('params'):,} params)", flush=True)
        server = ServerProcess(bundle, server_core)
        try:
            width = meta.num_features
            print("round trips over the socket vs in-process predict (paced at 50 Hz; 'hot' = back to back), ms")
            print(f"{'avatars':>8} {'conns':>5} {'rtt p50':>9} {'rtt p99':>9} {'inproc p50':>11} {'inproc p99':>11} {'hot p50':>8} {'p50 ratio':>10} {'p99 - inproc':>13} {'lost':>5}")
            rows = []
            for n in (1, 16, 64, 128):
                ip = inprocess(bundle, n, seconds)
                if ip["hot"]["p50"] > 5 * DT * 1e3:
                    print(f"{n:>8}   skipped: inference alone takes {ip['hot']['p50']:.1f} ms per call (> 5 steps)", flush=True)
                    rows.append({"avatars": n, "inproc": ip, "skipped": True})
                    continue
                r = asyncio.run(drive(server.url, n, seconds, width))
                r["inproc"] = ip
                rows.append(r)
                pc = ip["paced"]
                print(f"{n:>8} {r['connections']:>5} {r['p50']:>9.3f} {r['p99']:>9.3f} {pc['p50']:>11.3f} {pc['p99']:>11.3f} {ip['hot']['p50']:>8.3f} "
                      f"{r['p50'] / pc['p50']:>10.2f} {r['p99'] - pc['p99']:>13.3f} {r['lost']:>5}", flush=True)  # fmt: skip
            best = 0
            for n in (1, 2, 4, 8, 16, 32, 48, 64, 96, 128, 192, 256, 384, 512):
                r = asyncio.run(drive(server.url, n, seconds, width))
                ok = r["p99"] < GOAL_P99_MS and r["lost"] == 0 and r["errors"] == 0
                print(f"  {n} avatars: p99 {r['p99']:.2f} ms, lost {r['lost']} -> {'ok' if ok else 'over'}", flush=True)
                if not ok:
                    break
                best = n
            print(f"largest number of {name.upper()} avatars at 50 Hz with p99 < {GOAL_P99_MS:g} ms: {best}", flush=True)
            results[name] = {"levels": rows, "max_avatars": best, "server_stats": server.stats()}
        finally:
            server.stop()
    if soak > 0:
        bundle = shaped_bundle("b2", tmp)
        server = ServerProcess(bundle, server_core)
        try:
            asyncio.run(drive(server.url, 32, min(5.0, soak / 4), load_bundle(bundle).num_features))  # warm up
            rss0 = server.rss_mb()
            r = asyncio.run(drive(server.url, 32, soak, load_bundle(bundle).num_features))
            rss1 = server.rss_mb()
            time.sleep(0.5)
            st = server.stats()
            print(f"\nsoak: 32 B2 avatars at 50 Hz for {soak:g} s: {r['replies']:,} replies, lost {r['lost']}, errors {r['errors']}, "
                  f"rtt p50 {r['p50']:.3f} ms p99 {r['p99']:.3f} ms; server RSS {rss0:.1f} -> {rss1:.1f} MB "
                  f"({rss1 - rss0:+.1f}); sessions left {st['sessions']} after close", flush=True)  # fmt: skip
            results["soak"] = {**r, "rss_start_mb": rss0, "rss_end_mb": rss1, "seconds": soak}
        finally:
            server.stop()
    (tmp / "serve_latency.json").write_text(json.dumps(results, indent=1, default=float))
    print(f"\nresults: {tmp / 'serve_latency.json'}")


if __name__ == "__main__":
    main()
