"""Inference server latency: round trips over a real socket next to in-process ONNX Runtime.

The server (`actnet serve`, ONNX Runtime with 1 thread) runs in its own process pinned to one
core; the clients (asyncio, this process) on the other. Per model (the shipped pretrained
bundle, B2-shaped ActNet and C9-shaped AllForOne, trained bundles from out/results when
present, else untrained ones of the same shape; and a jointed policy bundle of
``actnet train-jointed``'s default shape, served in protocol 2) and per avatar count: every 20 ms (50 Hz) each connection sends one message
with a STATE per avatar; the round trip of each avatar is the time from that send to the
arrival of its ACTION. Next to it, in-process ``OnnxRunner.predict`` (1 thread) on the same
batch, and the ratio. First the host's own floor: a raw TCP echo at 50 Hz between the same
cores (what any server on this machine pays before doing anything), and the WebSocket
layer's: the same library and event loop as the server, echoing. Then the largest number of avatars served at 50 Hz with p99 < 20 ms and
no lost or shed reply; then overload and recovery: four times that many avatars (at least
64) for a few seconds (ACTIONs in time, EXPIRED shed, lost) and right after one avatar (its
p99: the server is back to normal); with 1 and 2 worker processes (``--workers``), the
largest number of avatars of the shipped bundle; the same through Ray Serve (``actnet
serve-ray``, 1 and 2 replicas on a local Ray); and a soak run (32 B2 avatars at 50 Hz): lost replies and the server's memory.
Then, on the B2-shaped bundle, fairness: one avatar at 50 Hz (its round trip p50 / p99 / max)
alone and while another connection (its own process) bursts 1 000 sessions x 2 steps again
and again; and memory: the server's RSS before, during (peak) and after four connections
burst 4 096 STATEs each and a client that never reads is dropped.

Goals (issue 6): one avatar's p99 within 0.5 ms of in-process inference; >= 64 B2 avatars at
50 Hz; AllForOne (16 bones in one call) far under the 20 ms step.

    .venv/bin/python bench/serve_latency.py [--quick] [--soak SECONDS (600)] [--seconds 5] [--no-load]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from actnet.nn.bundle import load_bundle  # noqa: E402
from actnet.serve.model import served_model  # noqa: E402
from actnet.serve import protocol as P  # noqa: E402
from actnet.serve.client import AsyncClient  # noqa: E402
from actnet.serve.server import run_event_loop  # noqa: E402

DT = 0.02
GOAL_P99_MS = 20.0
BURST_SESSIONS = 1000  # a burst: 1 000 sessions x 2 steps in one message


def shaped_bundle(name: str, tmp: Path) -> Path:
    """``pretrained``: the shipped default bundle. ``policy``: an untrained jointed policy of
    ``actnet train-jointed``'s default shape. Else a trained bundle of that shape from
    out/results, or an untrained one (same shape: latency does not depend on the weights)."""
    if name == "pretrained":
        from actnet.nn.bundle import PRETRAINED_BUNDLE

        return PRETRAINED_BUNDLE
    if name == "policy":
        return policy_bundle(tmp / name)
    for cand in (ROOT / "out/results" / f"{name}_rotvec/bundle", ROOT / "out/results" / f"{name}_thesis/bundle"):
        if (cand / "bundle.json").is_file():
            return cand
    import torch

    from actnet.data.features import FeatureSpec
    from actnet.data.scaling import fit_scaler
    from actnet.nn.export import save_bundle
    from actnet.nn.models import ModelConfig, build_model

    cfg = (ModelConfig(seq_length=5, rnn_units=(512,), dnn_units=(2048,)) if name == "b2"
           else ModelConfig(kind="allforone", seq_length=5, rnn_units=(1024,), dnn_units=(1024, 1024)))  # fmt: skip
    spec = FeatureSpec("rotvec")
    torch.manual_seed(0)
    xs = fit_scaler("none", np.zeros((2, 96)))
    return save_bundle(tmp / name, build_model(cfg), cfg, spec, xs, fit_scaler("none", np.zeros((2, 96))), dt=DT)


def policy_bundle(out: Path) -> Path:
    """An untrained jointed policy bundle of ``actnet train-jointed``'s default shape."""
    import torch

    from actnet.nn.jointed_ppo import PPOConfig, PolicyNet, save_policy_bundle
    from actnet.nn.policy_bundle import expected_layouts
    from actnet.sim.servo import PD_ACTION_RAD, ServoGains

    _, obs, act = expected_layouts()
    torch.manual_seed(0)
    net = PolicyNet(len(obs), len(act), hidden=PPOConfig().hidden)
    return save_policy_bundle(net, out, gains=ServoGains(), control_dt=DT, physics_dt=0.005, scale_rad=PD_ACTION_RAD)


#: The cores this bench may use, read before ``main`` pins itself to the clients' core: an
#: unpinned server gets all of them back (a child inherits its parent's affinity).
ALL_CORES = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []


def on_cores(cmd: list[str], core: int | None) -> list[str]:
    """``cmd`` run on ``core``, or (None) on every core of :data:`ALL_CORES`."""
    cores = [core] if core is not None else ALL_CORES
    return ["taskset", "-c", ",".join(map(str, cores))] + cmd if cores else cmd


class ServerProcess:
    def __init__(self, bundle: Path, core: int | None, workers: int = 1) -> None:
        cmd = on_cores([sys.executable, "-m", "actnet.cli", "serve", str(bundle), "--port", "0", "--workers", str(workers)], core)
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

    stop_timeout = 15.0  # s between SIGTERM and SIGKILL

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(self.stop_timeout)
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
    errors = expired = 0

    async def reader(c: AsyncClient) -> None:
        nonlocal errors, expired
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
                    elif f.type == P.FrameType.ERROR and (e := P.decode_error(f.payload)).code == P.ErrorCode.EXPIRED:
                        sent.pop((e.session, e.step), None)  # shed: answered, with no command
                        expired += 1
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
    pct = (lambda q: float(np.percentile(a, q))) if len(a) else (lambda q: float("nan"))
    return {"avatars": avatars, "connections": nconn, "replies": len(a), "lost": lost, "errors": errors, "expired": expired,
            "p50": pct(50), "p99": pct(99), "max": pct(100)}  # fmt: skip


#: Avatar counts tried in turn for the largest load (fine enough above 64 to resolve a ratio
#: of 1.6 between two runs).
LEVELS = (1, 2, 4, 8, 16, 32, 48, 64, 80, 96, 112, 128, 160, 192, 224, 256, 320, 384, 448, 512)


def max_avatars(url: str, width: int, seconds: float, levels=LEVELS, connections=None) -> int:
    """The largest avatar count of ``levels`` served at 50 Hz with p99 < the goal and nothing
    lost, shed or in error (each level printed). ``connections(n)``: how many connections
    carry ``n`` avatars (default: one per 16 avatars, at most 4)."""
    best = 0
    for n in levels:
        try:
            r = run_event_loop(drive(url, n, seconds, width, connections=connections(n) if connections else None))
        except (TimeoutError, OSError) as exc:  # a connection not even opened in time: past what it carries
            print(f"  {n} avatars: a connection failed to open ({type(exc).__name__}: {exc}) -> over", flush=True)
            break
        ok = r["p99"] < GOAL_P99_MS and r["lost"] == 0 and r["errors"] == 0 and r["expired"] == 0
        print(f"  {n} avatars over {r['connections']} connections: p99 {r['p99']:.2f} ms, lost {r['lost']}, expired {r['expired']} -> {'ok' if ok else 'over'}", flush=True)
        if not ok:
            break
        best = n
    return best


def workers_runs(bundle: Path, seconds: float) -> dict:
    """The largest number of avatars with one and with two worker processes (unpinned: the
    workers and the clients share the machine's cores; the avatars over up to 8 connections)."""
    width = load_bundle(bundle).num_features
    out = {}
    for workers in (1, 2):
        print(f"\nworkers: actnet serve --workers {workers} (unpinned)", flush=True)
        server = ServerProcess(bundle, None, workers)
        try:
            out[workers] = max_avatars(server.url, width, seconds, connections=lambda n: min(n, 8))  # the kernel spreads connections, not avatars
        finally:
            server.stop()
    print(f"largest number of avatars of {bundle.name} at 50 Hz with p99 < {GOAL_P99_MS:g} ms: 1 worker {out[1]}, 2 workers {out[2]} "
          f"(ratio {out[2] / max(out[1], 1):.2f})", flush=True)
    return out


class RayServeProcess(ServerProcess):
    """``actnet serve-ray`` on a local Ray instance (unpinned: Ray's proxy, its replicas and
    the clients share the machine's cores)."""

    stop_timeout = 60.0  # Ray's shutdown takes longer

    def __init__(self, bundle: Path, replicas: int) -> None:
        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            self.port = sock.getsockname()[1]
        cmd = on_cores([sys.executable, "-m", "actnet.cli", "serve-ray", str(bundle), "--port", str(self.port), "--replicas", str(replicas), "--replica-cpus", "0.5"], None)
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
        line = self.proc.stdout.readline()
        if "ws://" not in line:
            raise RuntimeError(f"serve-ray did not start: {line!r}")
        self.url = f"ws://127.0.0.1:{self.port}/"



def ray_runs(bundle: Path, seconds: float) -> dict:
    """The shipped bundle through Ray Serve's proxy (``actnet serve-ray``, 1 and 2 replicas):
    one avatar's round trip, and the largest number of avatars (8 or more per connection, up to
    8 connections)."""
    width = load_bundle(bundle).num_features
    out = {}
    for replicas in (1, 2):
        print(f"\nRay Serve: actnet serve-ray --replicas {replicas} (local Ray, unpinned)", flush=True)
        server = RayServeProcess(bundle, replicas)
        try:
            run_event_loop(drive(server.url, 1, 1.0, width))  # warm up
            one = run_event_loop(drive(server.url, 1, seconds, width))
            print(f"  1 avatar: rtt p50 {one['p50']:.3f} ms, p99 {one['p99']:.3f} ms, lost {one['lost']}", flush=True)
            # Ray's proxy costs per message: 8 or more avatars per connection, up to 8 connections
            out[replicas] = {"one_avatar": one, "max_avatars": max_avatars(server.url, width, seconds, connections=lambda n: max(1, min(8, n // 8)))}
        finally:
            server.stop()
    print(f"largest number of avatars through Ray Serve at 50 Hz with p99 < {GOAL_P99_MS:g} ms: 1 replica {out[1]['max_avatars']}, "
          f"2 replicas {out[2]['max_avatars']}", flush=True)  # fmt: skip
    return out


def overload_then_recovery(url: str, width: int, avatars: int, seconds: float) -> tuple[dict, dict]:
    """``avatars`` at 50 Hz (more than the server can answer in time) for ``seconds``, then one
    avatar for ``seconds``: (the overload run, the one-avatar run)."""
    over = run_event_loop(drive(url, avatars, seconds, width))
    return over, run_event_loop(drive(url, 1, seconds, width))


def burst_message(step0: int, width: int, sessions: range = range(BURST_SESSIONS), steps: int = 2) -> bytes:
    """Sessions x ``steps`` steps from ``step0`` (zero features) in one message, built with
    numpy (a few ms for 2 000 frames: the burster is limited by the server, not by itself)."""
    frame = np.dtype([("head", "S8"), ("length", "<u4"), ("session", "<u4"), ("step", "<u4"), ("x", "<f4", (width,))])
    a = np.zeros(len(sessions) * steps, frame)
    a["head"] = P.header(P.FrameType.STATE, 8 + 4 * width)[:8]
    a["length"] = 8 + 4 * width
    a["session"] = np.repeat(np.asarray(sessions), steps)
    a["step"] = step0 + np.tile(np.arange(steps), len(sessions))
    return a.tobytes()


def raw_client(url: str, sock=None):
    """A blocking connection after HELLO / WELCOME."""
    from websockets.sync.client import connect

    ws = connect(url, sock=sock, open_timeout=10, close_timeout=1, compression=None, max_size=None, proxy=None, legacy=True)
    ws.send(P.encode_hello({"protocol": P.VERSION}))
    ws.recv(timeout=10)  # WELCOME
    return ws


def read_frames(ws, want: int, timeout: float = 120.0) -> None:
    """Read messages until ``want`` frames came back."""
    deadline, got = time.monotonic() + timeout, 0
    while got < want:
        got += len(P.split_frames(ws.recv(timeout=max(deadline - time.monotonic(), 0.01))))


def _burster(url: str, width: int, stop, bursts) -> None:
    """(Its own process, on the clients' core.) Send a burst, read all its replies, send the
    next, until ``stop``."""
    with raw_client(url) as ws:
        k = 0
        while not stop.is_set():
            ws.send(burst_message(2 * k, width))
            read_frames(ws, 2 * BURST_SESSIONS)
            k += 1
            bursts.value = k


def fairness(url: str, width: int, seconds: float) -> dict:
    """One avatar at 50 Hz alone, then while another connection bursts; bursts answered
    meanwhile and their rows per second."""
    import multiprocessing as mp

    idle = run_event_loop(drive(url, 1, seconds, width))
    ctx = mp.get_context("fork")
    stop, bursts = ctx.Event(), ctx.Value("i", 0)
    proc = ctx.Process(target=_burster, args=(url, width, stop, bursts), daemon=True)
    proc.start()
    deadline = time.monotonic() + 60
    while bursts.value < 1 and time.monotonic() < deadline and proc.is_alive():
        time.sleep(0.01)  # the burster is in its stride
    start = bursts.value
    during = run_event_loop(drive(url, 1, seconds, width))
    answered = bursts.value - start
    stop.set()
    proc.join(120)
    return {"idle": idle, "during": during, "bursts": answered, "rows_per_s": answered * 2 * BURST_SESSIONS / seconds}


def never_reads(server: "ServerProcess", width: int, seconds: float = 30.0) -> tuple[int, bool]:
    """A client (small receive buffer) sends bursts and never reads; returns (bursts sent,
    dropped by the server within ``seconds``)."""
    stalled = server.stats()["stalled_disconnects"]
    sock = socket.create_connection(("127.0.0.1", server.port))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    ws = raw_client(server.url, sock)
    sent, dropped, deadline = 0, False, time.monotonic() + seconds
    while not dropped and time.monotonic() < deadline:
        try:
            ws.send(burst_message(2 * sent, width))
        except Exception:  # noqa: BLE001 - the server dropped it
            break
        sent += 1
        if sent % 4 == 0:
            dropped = server.stats()["stalled_disconnects"] > stalled
    sock.close()
    return sent, server.stats()["stalled_disconnects"] > stalled


def memory(server: "ServerProcess", width: int, rounds: int) -> dict:
    """The server's RSS (MB) before, during (peak, sampled every 10 ms) and after: four
    connections burst 1 024 sessions x 4 steps each at once (messages of <= 2 000 STATEs,
    replies read), ``rounds`` times, then a client that never reads until it is dropped."""
    run_event_loop(drive(server.url, 64, 1.0, width))  # warm up
    time.sleep(0.5)
    before = server.rss_mb()
    peak, sampling = [before], threading.Event()

    def sample() -> None:
        while not sampling.is_set():
            peak[0] = max(peak[0], server.rss_mb())
            time.sleep(0.01)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    clients = [raw_client(server.url) for _ in range(4)]
    for r in range(rounds):
        msgs = [burst_message(10 * r, width, range(lo, min(lo + 500, 1024)), steps=4) for lo in range(0, 1024, 500)]
        for ws in clients:
            for m in msgs:
                ws.send(m)
        for ws in clients:
            read_frames(ws, 4096)
    for ws in clients:
        ws.close()
    sent, dropped = never_reads(server, width)
    sampling.set()
    sampler.join(5)
    deadline = time.monotonic() + 5
    while (after := server.rss_mb()) > before + 16 and time.monotonic() < deadline:
        time.sleep(0.1)
    return {"before_mb": before, "peak_mb": peak[0], "after_mb": after, "never_read_bursts": sent, "dropped": dropped}


def inprocess(bundle: Path, avatars: int, seconds: float) -> dict:
    """In-process ONNX Runtime (1 thread) on the same batch, as the server calls it: paced at
    50 Hz like the server sees it (the core idles between calls, caches go cold), and back to
    back."""
    model = served_model(bundle, threads=1)
    x = np.random.default_rng(0).normal(0, 0.01, (avatars, model.seq_length, model.num_inputs)).astype(np.float32)
    for _ in range(3):
        model.predict(x)
    out = {}
    for mode in ("paced", "hot"):
        times: list[float] = []
        start = time.perf_counter()
        while len(times) < 5 or (time.perf_counter() - start < seconds and len(times) < seconds / DT):
            if mode == "paced":
                time.sleep(max(DT - (times[-1] if times else 0), 0))
            t = time.perf_counter()
            model.predict(x)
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


def _websocket_echo_server(sock, core) -> None:
    from websockets.asyncio.server import serve

    if core is not None:
        os.sched_setaffinity(0, {core})

    async def echo(ws) -> None:
        async for message in ws:
            await ws.send(message)

    async def main() -> None:
        async with serve(echo, sock=sock, compression=None) as server:
            await server.serve_forever()

    run_event_loop(main())


def websocket_floor(server_core: int | None, seconds: float, size: int = 8 + 12 + 4 * 96) -> dict:
    """The WebSocket layer's own floor: the same library and event loop as the server, an
    echo of one STATE-sized binary message at 50 Hz (no protocol, no batching, no inference):
    what the round trip costs before the server does anything."""
    import multiprocessing as mp
    import socket as so

    from websockets.asyncio.client import connect

    sock = so.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen()
    proc = mp.get_context("fork").Process(target=_websocket_echo_server, args=(sock, server_core), daemon=True)
    proc.start()

    async def client() -> list[float]:
        times = []
        async with connect(f"ws://127.0.0.1:{sock.getsockname()[1]}", compression=None) as ws:
            msg = b"x" * size
            for _ in range(int(seconds / DT)):
                await asyncio.sleep(DT)
                t = time.perf_counter()
                await ws.send(msg)
                await ws.recv()
                times.append(time.perf_counter() - t)
        return times

    times = run_event_loop(client())
    proc.terminate()
    proc.join(5)
    a = np.asarray(times) * 1e3
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99))}


def load_runs(bundle: Path, server_core: int | None, seconds: float, rounds: int) -> dict:
    """Fairness and memory on a fresh server; prints their tables."""
    width = load_bundle(bundle).num_features
    server = ServerProcess(bundle, server_core)
    try:
        f = fairness(server.url, width, seconds)
        m = memory(server, width, rounds)
        st = server.stats()
    finally:
        server.stop()
    print(f"\nfairness (B2-shaped): one avatar at 50 Hz, alone and while another connection bursts {BURST_SESSIONS} sessions x 2 steps, ms")
    print(f"{'':>18} {'rtt p50':>9} {'rtt p99':>9} {'rtt max':>9} {'lost':>5} {'bursts':>7} {'burst rows/s':>13}")
    for label, r in (("alone", f["idle"]), ("during the bursts", f["during"])):
        extra = f" {f['bursts']:>7} {f['rows_per_s']:>13.0f}" if r is f["during"] else ""
        print(f"{label:>18} {r['p50']:>9.3f} {r['p99']:>9.3f} {r['max']:>9.3f} {r['lost']:>5}{extra}")
    print(f"(server: row cap {st['row_cap']}, inference {st['inference_per_row_ms']:.3f} ms per row, largest batch {st['largest_batch']})")
    print("\nmemory (B2-shaped): server RSS, MB: 4 connections burst 4 096 STATEs each at once "
          f"({rounds}x), then a client that never reads (dropped: {m['dropped']}, after {m['never_read_bursts']} bursts)")  # fmt: skip
    print(f"{'before':>9} {'during':>9} {'after':>9} {'during - before':>16} {'after - before':>15}")
    print(f"{m['before_mb']:>9.1f} {m['peak_mb']:>9.1f} {m['after_mb']:>9.1f} {m['peak_mb'] - m['before_mb']:>+16.1f} {m['after_mb'] - m['before_mb']:>+15.1f}", flush=True)
    return {"fairness": f, "memory": m}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="short runs (1.5 s per level, 20 s soak)")
    ap.add_argument("--seconds", type=float, default=5.0, help="seconds per avatar level")
    ap.add_argument("--soak", type=float, default=600.0, help="soak duration, s (0: skip)")
    ap.add_argument("--models", default="pretrained,b2,c9,policy", help="comma-separated models (pretrained: the shipped bundle; b2, c9: shapes; policy: a jointed policy bundle); '' for the soak alone")
    ap.add_argument("--no-load", action="store_true", help="skip the fairness and memory runs")
    ap.add_argument("--workers", action=argparse.BooleanOptionalAction, default=True, help="the shipped bundle with 1 and 2 worker processes")
    ap.add_argument("--ray", action=argparse.BooleanOptionalAction, default=True, help="the shipped bundle through Ray Serve (actnet serve-ray) with 1 and 2 replicas")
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
    ws_floor = websocket_floor(server_core, max(seconds, 3.0))
    print(f"WebSocket floor (the server's library and event loop, an echo at 50 Hz): p50 {ws_floor['p50']:.3f} ms, p99 {ws_floor['p99']:.3f} ms", flush=True)
    results = {"host_floor": floor, "websocket_floor": ws_floor}
    for name in [m for m in args.models.split(",") if m]:  # --models '' : the soak alone
        bundle = shaped_bundle(name, tmp)
        model = served_model(bundle)
        params = model.bundle.meta.get("params") or model.bundle.meta["architecture"]["params"]
        print(f"\n{name.upper()}-shaped: {bundle} ({model.body_kind} body, {model.welcome_fields()['bundle']['kind']}, {params:,} params)", flush=True)
        server = ServerProcess(bundle, server_core)
        try:
            width = model.num_inputs
            print("round trips over the socket vs in-process predict (paced at 50 Hz; 'hot' = back to back), ms")
            print(f"{'avatars':>8} {'conns':>5} {'rtt p50':>9} {'rtt p99':>9} {'inproc p50':>11} {'inproc p99':>11} {'hot p50':>8} {'p50 ratio':>10} {'p99 - inproc':>13} {'lost':>5}")
            rows = []
            for n in (1, 16, 64, 128):
                ip = inprocess(bundle, n, seconds)
                if ip["hot"]["p50"] > 5 * DT * 1e3:
                    print(f"{n:>8}   skipped: inference alone takes {ip['hot']['p50']:.1f} ms per call (> 5 steps)", flush=True)
                    rows.append({"avatars": n, "inproc": ip, "skipped": True})
                    continue
                r = run_event_loop(drive(server.url, n, seconds, width))
                r["inproc"] = ip
                rows.append(r)
                pc = ip["paced"]
                print(f"{n:>8} {r['connections']:>5} {r['p50']:>9.3f} {r['p99']:>9.3f} {pc['p50']:>11.3f} {pc['p99']:>11.3f} {ip['hot']['p50']:>8.3f} "
                      f"{r['p50'] / pc['p50']:>10.2f} {r['p99'] - pc['p99']:>13.3f} {r['lost']:>5}", flush=True)  # fmt: skip
            best = max_avatars(server.url, width, seconds)
            print(f"largest number of {name.upper()} avatars at 50 Hz with p99 < {GOAL_P99_MS:g} ms: {best}", flush=True)
            over, after = overload_then_recovery(server.url, width, max(4 * best, 64), max(seconds, 3.0))
            print(f"overload: {over['avatars']} avatars at 50 Hz: {over['replies']:,} ACTIONs (p99 {over['p99']:.2f} ms), "
                  f"{over['expired']:,} EXPIRED, lost {over['lost']}, errors {over['errors']}; then 1 avatar: p99 {after['p99']:.2f} ms, "
                  f"expired {after['expired']}, lost {after['lost']}", flush=True)  # fmt: skip
            results[name] = {"levels": rows, "max_avatars": best, "overload": over, "after_overload": after, "server_stats": server.stats()}
        finally:
            server.stop()
    if soak > 0:
        bundle = shaped_bundle("b2", tmp)
        server = ServerProcess(bundle, server_core)
        try:
            run_event_loop(drive(server.url, 32, min(5.0, soak / 4), load_bundle(bundle).num_features))  # warm up
            rss0 = server.rss_mb()
            r = run_event_loop(drive(server.url, 32, soak, load_bundle(bundle).num_features))
            rss1 = server.rss_mb()
            time.sleep(0.5)
            st = server.stats()
            print(f"\nsoak: 32 B2 avatars at 50 Hz for {soak:g} s: {r['replies']:,} ACTIONs, {r['expired']:,} EXPIRED, lost {r['lost']}, errors {r['errors']}, "
                  f"rtt p50 {r['p50']:.3f} ms p99 {r['p99']:.3f} ms; server RSS {rss0:.1f} -> {rss1:.1f} MB "
                  f"({rss1 - rss0:+.1f}); sessions left {st['sessions']} after close", flush=True)  # fmt: skip
            results["soak"] = {**r, "rss_start_mb": rss0, "rss_end_mb": rss1, "seconds": soak}
        finally:
            server.stop()
    if args.workers:
        results["workers"] = workers_runs(shaped_bundle("pretrained", tmp), seconds)
    if args.ray:
        results["ray"] = ray_runs(shaped_bundle("pretrained", tmp), seconds)
    if not args.no_load:
        results |= load_runs(shaped_bundle("b2", tmp), server_core, max(seconds, 3.0), rounds=1 if args.quick else 3)
    (tmp / "serve_latency.json").write_text(json.dumps(results, indent=1, default=float))
    print(f"\nresults: {tmp / 'serve_latency.json'}")


if __name__ == "__main__":
    main()
