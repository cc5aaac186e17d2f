"""``actnet serve-ray``: the inference server on a local Ray instance through Ray Serve's proxy.
Connections spread over the replicas; each connection's sessions stay on its replica (their
windows carry over from step to step); the replies are ONNX Runtime's in-process ones; the
network controller tracks over it as it does in-process; SIGTERM stops it cleanly (checked
when the module's deployment is torn down)."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import urllib.request

import numpy as np
import pytest


from actnet.control.network import NetworkController
from actnet.motion.library import load_clip, prepare
from actnet.nn.bundle import PRETRAINED_BUNDLE, OnnxRunner, load_bundle
from actnet.nn.windows import History
from actnet.serve.client import Client, RemoteController
from actnet.sim.loop import run

from conftest import start_serving

REPLICAS = 2
START_TIMEOUT = 240.0  # s: a local Ray and its Serve proxy take about a minute on 2 cores


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    """``actnet serve-ray`` with 2 replicas on a local Ray: ``(url, process, stderr path)``;
    torn down with SIGTERM, which must stop it with exit status 0."""
    port = _free_port()
    log = tmp_path_factory.mktemp("ray") / "stderr.txt"
    cmd = [sys.executable, "-m", "actnet.cli", "serve-ray", "--replicas", str(REPLICAS), "--replica-cpus", "0.5", "--port", str(port)]
    proc, bound, line = start_serving(cmd, timeout=START_TIMEOUT, stderr=log)
    assert bound == port and f"ws://127.0.0.1:{port}/" in line, line
    try:
        yield f"ws://127.0.0.1:{port}/", proc, log
        # whatever ran before: SIGTERM stops the deployment and Ray, exit status 0
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0, log.read_text()
        assert "actnet serve-ray: stopped" in proc.stdout.read()
        with pytest.raises(Exception):
            Client(f"ws://127.0.0.1:{port}/", timeout=2.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)


def test_connections_spread_and_sessions_stay_on_their_replica(deployment):
    url, _, _ = deployment
    bundle = load_bundle(PRETRAINED_BUNDLE)
    runner = OnnxRunner(bundle)
    rng = np.random.default_rng(0)
    clients = [Client(url) for _ in range(2 * REPLICAS)]  # open together: the proxy balances open requests
    try:
        assert len({c.welcome["worker"] for c in clients}) == REPLICAS
        histories = {(i, s): History(bundle.seq_length, bundle.num_features) for i in range(len(clients)) for s in (3, 9)}
        for step in range(8):
            for i, client in enumerate(clients):
                for session in (3, 9):
                    row = rng.normal(0, 0.01, bundle.num_features).astype(np.float32)
                    reply = client.request(session, step, row)
                    window = histories[i, session].push(row)
                    expected = runner.predict(window[None])[0]
                    assert (reply.session, reply.step) == (session, step)
                    np.testing.assert_allclose(np.asarray(reply.velocities).ravel(), expected, rtol=1e-5, atol=1e-6)
    finally:
        for client in clients:
            client.close()


def test_health_and_stats_answer_through_the_proxy(deployment):
    url, _, _ = deployment
    http = url.replace("ws://", "http://").rstrip("/")
    health = json.loads(urllib.request.urlopen(f"{http}/health", timeout=10).read())
    assert health["status"] == "ok" and health["bundle"] == PRETRAINED_BUNDLE.name
    assert health["sha256"] == load_bundle(PRETRAINED_BUNDLE).meta["sha256"]["onnx"]
    stats = json.loads(urllib.request.urlopen(f"{http}/stats", timeout=10).read())
    assert {"actions", "expired", "deadline_ms"} <= set(stats)


def test_the_network_controller_tracks_over_ray_as_in_process(deployment):
    url, _, _ = deployment
    clip = prepare(load_clip("walk"), seconds=1.0)
    local = run(clip, NetworkController(PRETRAINED_BUNDLE))
    ctrl = RemoteController(url, deadline=10.0)  # wait for every reply: timing is the bench's job
    try:
        remote = run(clip, ctrl)
    finally:
        ctrl.close()
    assert ctrl.summary()["missed_deadlines"] == 0
    np.testing.assert_allclose(remote.commands, local.commands, rtol=1e-4, atol=1e-4 * np.abs(local.commands).max())
    np.testing.assert_allclose(remote.qpos[..., :3], local.qpos[..., :3], atol=1e-5)


def test_a_bad_bundle_is_one_line_before_ray_starts(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "actnet.cli", "serve-ray", str(tmp_path / "missing")], capture_output=True, text=True, timeout=120)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "not a bundle directory" in lines[0], proc.stderr
