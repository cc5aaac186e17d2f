"""`actnet serve --workers N`: N server processes on one port (SO_REUSEPORT). Real processes,
real sockets: connections spread over the workers, each connection's sessions stay on its
worker and are answered as by one server, and the whole group stops on SIGTERM."""

from __future__ import annotations

import signal
import sys

import numpy as np
import pytest

from actnet.nn.bundle import PRETRAINED_BUNDLE, OnnxRunner, load_bundle
from actnet.serve import protocol as P
from actnet.serve.client import Client

from conftest import start_serving


@pytest.fixture(scope="module")
def two_workers():
    proc, port, line = start_serving([sys.executable, "-m", "actnet.cli", "serve", "--workers", "2", "--port", "0"])
    assert "2 workers" in line, line
    pids = [int(p) for p in line.split("(pids ")[1].rstrip(")\n").split()]
    yield proc, port, pids
    if proc.poll() is None:
        proc.kill()


def test_connections_spread_over_the_workers_and_are_answered(two_workers):
    proc, port, pids = two_workers
    bundle = load_bundle(PRETRAINED_BUNDLE)
    runner = OnnxRunner(bundle)
    rng = np.random.default_rng(1)
    seen = set()
    clients = [Client(f"ws://127.0.0.1:{port}") for _ in range(16)]
    try:
        for i, c in enumerate(clients):
            seen.add(c.welcome["worker"])
            row = rng.normal(0, 0.01, bundle.num_features).astype(np.float32)
            for step in range(3):  # the same session on the same connection: one worker keeps its window
                reply = c.request(7, step, row)
                assert isinstance(reply, P.Action), reply
            window = np.repeat(row[None], bundle.seq_length, axis=0)
            np.testing.assert_allclose(reply.velocities, runner.predict(window[None])[0], rtol=1e-5, atol=1e-6)
    finally:
        for c in clients:
            c.close()
    assert seen == set(pids), f"16 connections reached workers {seen} of {pids}"


def test_sigterm_stops_every_worker(two_workers):
    proc, _, pids = two_workers
    proc.send_signal(signal.SIGINT)  # Ctrl-C, and a supervisor's SIGTERM right after it
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 0, proc.stderr.read()
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            import os

            os.kill(pid, 0)
