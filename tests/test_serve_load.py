"""The server under load, over real sockets on 127.0.0.1, as users run it: ``actnet serve``
in its own process with an LSTM bundle whose 2 000-row batch takes about 400 ms on one core
(some 40 rows fit the default batch budget). One connection's burst must not stall another
connection's 50 Hz steps; the server's memory must stay bounded under bursts and a client
that never reads, and come back near its baseline once they leave; under a load it cannot
carry, it sheds what it cannot answer in time (EXPIRED), loses nothing, and serves a 50 Hz
client normally again once the load is gone. Figures are printed (``pytest -s``)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from actnet.data.features import FeatureSpec
from actnet.nn.models import ModelConfig
from actnet.serve import protocol as P
from actnet.serve.client import Client

from test_serve_server import make_bundle

pytestmark = pytest.mark.skipif(not Path("/proc/self/status").is_file(), reason="reads RSS from /proc")

DT = 0.02  # s, the clients' step
SESSIONS = 1000  # a burst: SESSIONS sessions x 2 steps in one message (within max_sessions, max_pending)
ROW = np.zeros(96, np.float32)


class ServeProcess:
    """``actnet serve BUNDLE --port 0`` in its own process: its URL, /stats and RSS."""

    def __init__(self, bundle: Path, *options: str) -> None:
        cmd = [sys.executable, "-m", "actnet.cli", "serve", str(bundle), "--port", "0", *options]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
        line = first_line(self.proc)  # never hang the suite on a server that does not start
        assert "ws://127.0.0.1:" in line, f"the server did not start: {line!r}"
        self.port = int(line.split("ws://127.0.0.1:")[1].split()[0])
        self.url = f"ws://127.0.0.1:{self.port}"

    def stats(self) -> dict:
        return json.loads(urllib.request.urlopen(f"http://127.0.0.1:{self.port}/stats", timeout=10).read())

    def rss_mb(self) -> float:
        """Resident memory (VmRSS), MB."""
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
        raise AssertionError("no VmRSS")

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)


@pytest.fixture(scope="module")
def lstm_bundle(tmp_path_factory) -> Path:
    cfg = ModelConfig(seq_length=5, rnn_units=(384,), dnn_units=(1024,))
    return make_bundle(tmp_path_factory.mktemp("load") / "lstm384", FeatureSpec("thesis"), cfg)


@pytest.fixture(scope="module")
def served(lstm_bundle):
    """The server with shedding off (``--deadline-ms 0``): every STATE is inferred, however
    late, so the fairness and memory tests see the batching and the bounds alone."""
    server = ServeProcess(lstm_bundle, "--deadline-ms", "0")
    try:
        yield server
    finally:
        server.stop()


def burst(step0: int, sessions: int = SESSIONS, steps: int = 2) -> bytes:
    """One message: ``sessions`` sessions x ``steps`` steps from ``step0`` (steps x sessions STATEs)."""
    return P.encode_states([(s, step0 + k, ROW) for s in range(sessions) for k in range(steps)])


def raw_client(url: str, sock: socket.socket | None = None):
    ws = connect(url, sock=sock, open_timeout=10, close_timeout=1, compression=None, max_size=None, proxy=None, legacy=True)
    ws.send(P.encode_hello({"protocol": P.VERSION}))
    assert P.decode_message(ws.recv(timeout=10))[0].type == P.FrameType.WELCOME
    return ws


def read_replies(ws, want: int, timeout: float = 60.0) -> int:
    """Read until ``want`` reply frames came back; returns the ERRORs among them."""
    got = errors = 0
    deadline = time.monotonic() + timeout
    while got < want:
        for f in P.split_frames(ws.recv(timeout=max(deadline - time.monotonic(), 0.01))):
            got += 1
            errors += f.type == P.FrameType.ERROR
    return errors


#: The burster, run as its own process (no GIL shared with the paced client): it sends a burst
#: (SESSIONS sessions x 2 steps, one message), prints "sending" after the first, reads every
#: reply before sending the next, and stops when its stdin closes (at most 500 bursts); then
#: it prints the bursts fully answered and the ERRORs among the replies.
BURSTER = """
import sys, threading
from websockets.sync.client import connect
from actnet.serve import protocol as P
url, sessions = sys.argv[1], int(sys.argv[2])
stop = threading.Event()
threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
row = bytes(4 * 96)
head = P.header(P.FrameType.STATE, 8 + len(row))
bursts = errors = 0
with connect(url, open_timeout=10, compression=None, max_size=None, proxy=None) as ws:
    ws.send(P.encode_hello({"protocol": P.VERSION}))
    ws.recv(timeout=10)
    while not stop.is_set() and bursts < 500:
        ws.send(b"".join(head + P.IDS.pack(s, 2 * bursts + k) + row for s in range(sessions) for k in range(2)))
        if bursts == 0:
            print("sending", flush=True)
        got = 0
        while got < 2 * sessions:
            for f in P.split_frames(ws.recv(timeout=60)):
                got += 1
                errors += f.type == P.FrameType.ERROR
        bursts += 1
print(bursts, errors, flush=True)
"""


def first_line(proc: subprocess.Popen, timeout: float = 120.0) -> str:
    """The process's first line of output; it is killed if none comes within ``timeout``."""
    guard = threading.Timer(timeout, proc.kill)
    guard.start()
    try:
        return proc.stdout.readline()
    finally:
        guard.cancel()


class Burster:
    """:data:`BURSTER` on its own connection while the ``with`` block runs; ``bursts`` and
    ``errors`` after it."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.bursts = self.errors = -1

    def __enter__(self) -> "Burster":
        self.proc = subprocess.Popen([sys.executable, "-c", BURSTER, self.url, str(SESSIONS)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert first_line(self.proc).strip() == "sending", "the burster did not start"
        return self

    def __exit__(self, *exc) -> None:
        try:
            out, _ = self.proc.communicate(input="", timeout=120)  # closing stdin stops it
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise
        self.bursts, self.errors = (int(v) for v in out.split())


def paced_round_trips(client: Client, steps: int, step0: int) -> np.ndarray:
    """One session at 50 Hz (step t sent at t0 + t·dt): each step's round trip, ms."""
    out = []
    t0 = time.perf_counter()
    for t in range(steps):
        time.sleep(max(t0 + t * DT - time.perf_counter(), 0.0))
        sent = time.perf_counter()
        reply = client.request(0, step0 + t, ROW, timeout=10)
        out.append(time.perf_counter() - sent)
        assert isinstance(reply, P.Action), reply
    return np.asarray(out) * 1e3


def test_a_burst_on_one_connection_does_not_stall_another_clients_steps(served):
    """A client steps one avatar at 50 Hz while another connection bursts 1 000 sessions x 2
    steps (2 000 STATEs in one message) again and again. In one batch, the burst costs
    about 400 ms of inference that the paced client's step waits behind; served a share of a
    latency-budgeted batch at a time, the paced client waits a few budgets at most (the bound
    leaves room for a busy 2-core machine; one 2 000-row batch alone breaks it)."""
    with Client(served.url, timeout=10) as c:
        paced_round_trips(c, 10, 0)  # warm up
        idle = paced_round_trips(c, 50, 100)
        with Burster(served.url) as b:
            during = paced_round_trips(c, 150, 1000)
    print(f"\nfairness: paced client idle p50 {np.median(idle):.2f} max {idle.max():.2f} ms; during {b.bursts} bursts of "
          f"{2 * SESSIONS} STATEs p50 {np.median(during):.2f} p99 {np.percentile(during, 99):.2f} max {during.max():.2f} ms; "
          f"server mean batch {served.stats()['mean_batch']} rows")  # fmt: skip
    assert b.bursts >= 2 and b.errors == 0, "the bursts were served meanwhile, in full"
    assert during.max() < 150.0, f"the paced client waited {during.max():.0f} ms behind another connection's burst"


def test_memory_stays_bounded_and_is_given_back(served):
    """Baseline RSS after a warm-up; then four connections burst 4 096 STATEs each at once
    (read), twice, and a client sends bursts and never reads until it is dropped; RSS is
    sampled throughout. Bounded during; near the baseline again after the clients leave; other
    clients served throughout."""
    with Client(served.url, timeout=10) as c:
        for t in range(20):
            c.send_states([(s, t, ROW) for s in range(64)])
            read_replies(c.ws, 64)
    time.sleep(0.5)
    base = served.rss_mb()
    peak = [base]
    sampling = threading.Event()

    def sample() -> None:
        while not sampling.is_set():
            peak[0] = max(peak[0], served.rss_mb())
            time.sleep(0.01)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:
        stalled_before = served.stats()["stalled_disconnects"]
        clients = [raw_client(served.url) for _ in range(4)]
        for r in range(2):  # 1 024 sessions x 4 steps per connection, in messages of <= 2 000 STATEs
            states = [(s, 10 * r + k, ROW) for s in range(1024) for k in range(4)]
            for ws in clients:
                for i in range(0, len(states), 2000):
                    ws.send(P.encode_states(states[i : i + 2000]))
            for ws in clients:
                assert read_replies(ws, len(states)) == 0
        for ws in clients:
            ws.close()
        dropped, sent = never_reads(served)
        assert dropped, f"a client that never read {sent} bursts was not dropped"
        assert served.stats()["stalled_disconnects"] == stalled_before + 1
    finally:
        sampling.set()
        sampler.join(5)
    after = settle(served, base)
    print(f"\nmemory: server RSS baseline {base:.0f} MB, peak during {peak[0]:.0f} MB (+{peak[0] - base:.0f}), "
          f"after {after:.0f} MB ({after - base:+.0f}); never-reading client dropped after {sent} bursts")  # fmt: skip
    with Client(served.url, timeout=10) as c:
        assert isinstance(c.request(5, 0, ROW), P.Action), "a fresh client is served"
    assert peak[0] < base + 400, f"RSS grew from {base:.0f} to {peak[0]:.0f} MB"
    assert after <= base + max(64.0, 0.15 * base), f"RSS {after:.0f} MB after the clients left, baseline {base:.0f} MB"


def never_reads(served, max_seconds: float = 30.0) -> tuple[bool, int]:
    """A client (small receive buffer) that sends bursts and never reads its replies, while
    another client keeps getting answers; returns (dropped by the server, bursts sent)."""
    sock = socket.create_connection(("127.0.0.1", served.port))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    ws = raw_client(served.url, sock)
    stalled = served.stats()["stalled_disconnects"]
    sent, dropped, deadline = 0, False, time.monotonic() + max_seconds
    with Client(served.url, timeout=10) as other:
        while not dropped and time.monotonic() < deadline:
            try:
                ws.send(burst(2 * sent))
            except (ConnectionClosed, OSError):
                dropped = True
                break
            sent += 1
            if sent % 4 == 0:
                assert isinstance(other.request(0, sent, ROW), P.Action), "another client is served meanwhile"
                dropped = served.stats()["stalled_disconnects"] > stalled
    sock.close()
    return dropped, sent


def settle(served, base: float, seconds: float = 5.0) -> float:
    """RSS (MB) once it is within 16 MB of ``base``, or after ``seconds``."""
    deadline = time.monotonic() + seconds
    while True:
        rss = served.rss_mb()
        if rss <= base + 16 or time.monotonic() > deadline:
            return rss
        time.sleep(0.1)


#: Bursts the overload test sends on one connection: their STATEs stay within max_pending.
BURSTS = 2


def test_overload_is_shed_in_time_and_the_server_recovers(lstm_bundle):
    """Default options (deadline: two control steps). One connection sends 4 000 STATEs at once
    (within max_pending, 4 096: more in flight may rightly be refused OVERLOADED, depending on
    how many the server has answered when they arrive), about 0.8 s of inference: far more
    than can be answered within 40 ms. Every STATE gets
    exactly one reply: an ACTION for what could be answered in time, EXPIRED for the rest (no
    other error, nothing lost). Right after, a client at 50 Hz is served as usual: from its
    second second on, its steps are answered (ACTIONs), not shed."""
    server = ServeProcess(lstm_bundle)
    try:
        ws = raw_client(server.url)
        for b in range(BURSTS):
            ws.send(burst(2 * b))
        actions = expired = other = 0
        deadline = time.monotonic() + 60
        while actions + expired + other < BURSTS * 2 * SESSIONS:
            for item in P.decode_message(ws.recv(timeout=max(deadline - time.monotonic(), 0.01))):
                if isinstance(item, P.Action):
                    actions += 1
                elif isinstance(item, P.Error) and item.code == P.ErrorCode.EXPIRED:
                    expired += 1
                else:
                    other += 1
        ws.close()
        stats = server.stats()
        with Client(server.url, timeout=10) as c:
            replies, rtts = [], []
            t0 = time.perf_counter()
            for t in range(100):
                time.sleep(max(t0 + t * DT - time.perf_counter(), 0.0))
                sent = time.perf_counter()
                replies.append(c.request(0, t, ROW, timeout=10))
                rtts.append((time.perf_counter() - sent) * 1e3)
        print(f"\noverload: {actions} ACTIONs, {expired} EXPIRED of {BURSTS * 2 * SESSIONS} STATEs (deadline {stats['deadline_ms']} ms); "
              f"then 50 Hz: p50 {np.median(rtts):.2f} ms, p99 {np.percentile(rtts, 99):.2f} ms")  # fmt: skip
        assert other == 0 and expired > 0 and actions > 0
        assert stats["expired"] == expired and stats["deadline_ms"] == 40.0
        late = [r for r in replies[50:] if not isinstance(r, P.Action)]
        assert len(late) <= 2, f"{len(late)} of the 50 Hz client's steps in its second second were not answered: {late[:3]}"
    finally:
        server.stop()
