"""``simulate --controller remote:``: a trained bundle served over a socket drives the
follower in real time and tracks as well as the in-process network controller; and
``actnet serve`` as a process (health, clean shutdown on SIGTERM)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from actnet.cli import app
from actnet.data.recorder import RecordOptions, record
from actnet.data.store import save_dataset
from actnet.motion.library import load_clip, prepare
from actnet.nn.config import load_config
from actnet.nn.experiment import train
from actnet.serve.client import RemoteController
from actnet.serve.server import ServerOptions, ServerThread
from actnet.sim.loop import run
from actnet.sim.metrics import compute_metrics, summarize
from actnet.control.network import NetworkController

ROOT = Path(__file__).resolve().parents[1]
SECONDS = 2.0


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("remote")
    torch.set_num_threads(1)
    clips = [prepare(load_clip(n), seconds=3.0) for n in ("walk", "wave", "squat")]
    data = save_dataset(record(clips, RecordOptions()), root / "tiny.parquet")
    return train(load_config(ROOT / "configs" / "tiny.toml"), data, root / "run").bundle


def test_remote_tracks_like_in_process_at_the_same_latency(trained):
    clip = prepare(load_clip("walk"), seconds=SECONDS)
    local = run(clip, NetworkController(trained))
    with ServerThread(trained, ServerOptions(port=0)) as s:
        ctrl = RemoteController(s.url, deadline=10.0)  # wait for every reply: timing is the bench's job
        try:
            t0 = time.perf_counter()
            remote = run(clip, ctrl)
            wall = time.perf_counter() - t0
        finally:
            ctrl.close()
    stats = ctrl.summary()
    assert wall >= (clip.num_frames - 1) * 0.02 * 0.95  # paced at real time
    assert stats["steps"] == clip.num_frames and stats["missed_deadlines"] == 0 and stats["late_replies"] == 0, stats
    assert len(ctrl.stats.round_trips) == clip.num_frames and stats["rtt_p50_ms"] > 0
    m_local = summarize(local, compute_metrics(local, clip.rig))
    m_remote = summarize(remote, compute_metrics(remote, clip.rig))
    # the same commands, step for step
    np.testing.assert_allclose(remote.commands, local.commands, rtol=1e-4, atol=1e-4 * np.abs(local.commands).max())
    assert m_remote["pos_err_mean_m"] <= m_local["pos_err_mean_m"] * 1.05 + 1e-6
    assert not m_remote["broken"] or m_local["broken"]


def test_a_missed_deadline_holds_the_previous_command(trained):
    """With no time to answer, every step misses its deadline: the follower holds its
    (zero) command; replies that come back late are discarded."""
    clip = prepare(load_clip("walk"), seconds=0.5)
    with ServerThread(trained, ServerOptions(port=0)) as s:
        ctrl = RemoteController(s.url, deadline=0.0, pace=False)
        try:
            traj = run(clip, ctrl)
        finally:
            ctrl.close()
    stats = ctrl.summary()
    assert stats["missed_deadlines"] == stats["steps"] == clip.num_frames and stats["rtt_p50_ms"] is None
    assert not np.any(traj.commands), "nothing arrived in time, so nothing was commanded"


def test_simulate_cli_remote_and_network(trained):
    with ServerThread(trained, ServerOptions(port=0)) as s:
        res = CliRunner().invoke(app, ["simulate", "wave", "--seconds", "1", "--json", "--controller", f"remote:{s.url}", "--deadline-ms", "10000"])
    assert res.exit_code == 0, res.output
    remote = json.loads(res.stdout.strip().splitlines()[-1])
    assert remote["controller"].startswith("remote:ws://") and remote["remote"]["steps"] == remote["steps"]
    assert remote["remote"]["missed_deadlines"] == 0
    res = CliRunner().invoke(app, ["simulate", "wave", "--seconds", "1", "--json", "--controller", f"network:{trained}"])
    assert res.exit_code == 0, res.output
    local = json.loads(res.stdout.strip().splitlines()[-1])
    assert abs(local["pos_err_mean_m"] - remote["pos_err_mean_m"]) <= 0.05 * local["pos_err_mean_m"] + 1e-6


def test_serve_command_health_and_sigterm(trained):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "actnet.cli", "serve", str(trained), "--port", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    import threading

    guard = threading.Timer(60, proc.kill)  # never hang the suite
    guard.start()
    try:
        line = proc.stdout.readline()  # blocks until ready (bounded by the timeout below via poll)
        assert "ws://127.0.0.1:" in line, line + proc.stderr.read()
        port = int(line.split("ws://127.0.0.1:")[1].split()[0])
        health = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=5).read())
        assert health["status"] == "ok"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=15) == 0
        assert "stopped" in proc.stdout.read()
    finally:
        guard.cancel()
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


def test_a_bundle_with_inflight_inputs_is_served_like_in_process(tmp_path):
    """A bundle that reads its last commands (trained at 1 step of latency): the remote
    controller sends its own last commands with each row, and the server's answers drive the
    follower step for step as the in-process controller does."""
    from actnet.data.features import FeatureSpec
    from actnet.nn.unroll import UnrollOptions, finetune

    from conftest import linear_bundle, synthetic_clip

    base = linear_bundle(tmp_path / "exact", FeatureSpec("rotvec"))
    bundle, _ = finetune(base, [synthetic_clip()], tmp_path / "l1", UnrollOptions(iterations=3, steps=3, batch_size=4, learning_rate=1e-2, latency_steps=1))
    clip = prepare(load_clip("walk"), seconds=1.0)
    local = run(clip, NetworkController(bundle), latency_steps=1)
    with ServerThread(bundle, ServerOptions(port=0)) as s:
        ctrl = RemoteController(s.url, deadline=10.0, pace=False)
        try:
            assert ctrl.spec.inflight_steps == 1
            remote = run(clip, ctrl, latency_steps=1)
        finally:
            ctrl.close()
    assert ctrl.summary()["missed_deadlines"] == 0
    np.testing.assert_allclose(remote.commands, local.commands, rtol=1e-4, atol=1e-4 * np.abs(local.commands).max())
