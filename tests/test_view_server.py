"""The viewer's HTTP server (Range requests, session, static files, live events) and the live
hook, over real sockets; the `actnet view` command as a user runs it."""

from __future__ import annotations

import base64
import http.client
import json
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from actnet.control.analytic import AnalyticController
from actnet.sim.loop import run
from actnet.sim.metrics import compute_metrics, summarize
from actnet.sim.rollout import frame_dtype, trajectory_frames
from actnet.view.live import LiveHook
from actnet.view.server import DEFAULT_PORT, LiveChannel, ViewerServer, parse_range

from conftest import synthetic_clip

DATA = Path(__file__).resolve().parent / "data"
TINY = DATA / "tiny.rollout"
ACTNET = str(Path(sys.executable).with_name("actnet"))


def get(url: str, headers: dict | None = None, method: str = "GET"):
    req = urllib.request.Request(url, headers=headers or {}, method=method)
    try:
        with urllib.request.urlopen(req, timeout=10) as res:
            return res.status, dict(res.headers), res.read()
    except urllib.error.HTTPError as exc:
        return exc.code, dict(exc.headers), exc.read()


@pytest.fixture
def server():
    with ViewerServer([TINY], port=0) as s:
        yield s


def test_parse_range():
    assert parse_range("bytes=0-99", 1000) == (0, 99)
    assert parse_range("bytes=900-", 1000) == (900, 999)
    assert parse_range("bytes=-100", 1000) == (900, 999)
    assert parse_range("bytes=990-5000", 1000) == (990, 999)
    assert parse_range("bytes=1000-", 1000) is None
    assert parse_range("bytes=5-4", 1000) is None
    assert parse_range("items=0-1", 1000) is False
    assert parse_range("bytes=0-1,5-6", 1000) is False


def test_serves_rollouts_with_range_requests(server):
    raw = TINY.read_bytes()
    url = server.url + "rollouts/0/tiny.rollout"
    status, headers, body = get(url)
    assert status == 200 and body == raw and headers["Accept-Ranges"] == "bytes"
    assert int(headers["Content-Length"]) == len(raw)
    status, headers, body = get(url, {"Range": "bytes=16-1039"})
    assert status == 206 and body == raw[16:1040] and headers["Content-Range"] == f"bytes 16-1039/{len(raw)}"
    status, _, body = get(url, {"Range": "bytes=-1092"})  # the last frame
    assert status == 206 and body == raw[-1092:]
    status, headers, _ = get(url, {"Range": f"bytes={len(raw)}-"})
    assert status == 416 and headers["Content-Range"] == f"bytes */{len(raw)}"
    status, headers, body = get(url, method="HEAD")
    assert status == 200 and body == b"" and int(headers["Content-Length"]) == len(raw)


def test_session_static_files_and_not_found(server):
    status, headers, body = get(server.url + "api/session")
    session = json.loads(body)
    assert status == 200 and session["live"] is None
    assert session["rollouts"] == [{"url": "rollouts/0/tiny.rollout", "name": "tiny.rollout"}]
    status, headers, body = get(server.url)
    assert status == 200 and headers["Content-Type"].startswith("text/html") and b"actnet viewer" in body
    if server.built:
        status, headers, body = get(server.url + "assets/viewer.js")
        assert status == 200 and "javascript" in headers["Content-Type"] and len(body) > 10_000
    for path in ("rollouts/1/x.rollout", "nothing", "assets/../server.py", "assets/%2e%2e/server.py", "assets/../../cli.py"):
        status, _, body = get(server.url + path)
        assert status == 404, path
    assert server.httpd.server_address[0] == "127.0.0.1"


def test_page_says_when_it_is_not_built(tmp_path):
    with ViewerServer([TINY], port=0, static_dir=tmp_path) as s:
        status, _, body = get(s.url)
        assert status == 200 and b"make web" in body


def test_default_port_falls_back_to_a_free_one():
    blocker = socket.socket()
    blocker.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as servers do (TIME_WAIT)
    try:
        blocker.bind(("127.0.0.1", DEFAULT_PORT))
        blocker.listen()
    except OSError:
        pass  # taken already: the same situation
    try:
        with ViewerServer([TINY]) as s:
            assert s.port != DEFAULT_PORT
            assert get(s.url + "api/session")[0] == 200
    finally:
        blocker.close()


def _events(channel: LiveChannel) -> list[tuple[str, str]]:
    backlog, q = channel.subscribe()
    out = []
    for message in backlog:
        out.append(message)
    while True:
        try:
            m = q.get_nowait()
        except Exception:
            break
        if m is None:
            break
        out.append(m)
    channel.unsubscribe(q)
    parsed = []
    for m in out:
        lines = m.decode().strip().split("\n")
        parsed.append((lines[0].removeprefix("event: "), lines[1].removeprefix("data: ")))
    return parsed


def test_live_hook_publishes_the_frames_of_the_rollout_file():
    """The live feed carries, frame by frame, what the rollout file would hold."""
    clip = synthetic_clip(seconds=0.6)
    channel = LiveChannel()
    offset = np.zeros((16, 3))
    offset[9] = [0.0, -0.1, 0.05]
    hook = LiveHook(channel, clip.rig, clip=clip.label, controller="analytic(gain=0.5)", latency_steps=1, realtime=False)
    traj = run(clip, AnalyticController(0.5), latency_steps=1, hooks=[hook], initial_offset=offset)
    metrics = compute_metrics(traj, clip.rig)
    hook.finish(traj, metrics, summarize(traj, metrics))
    events = _events(channel)
    assert [e for e, _ in events[:1]] == ["run"] and events[-1][0] == "end"
    header = json.loads(events[0][1])
    assert header["num_frames"] == traj.num_steps + 1 and header["dt"] == pytest.approx(0.02)
    assert header["rig"]["segment_ends"] == clip.rig.to_dict()["segment_ends"]
    dtype = frame_dtype(header["fields"])
    frames = np.concatenate([np.frombuffer(base64.b64decode(d), dtype=dtype) for e, d in events if e == "frames"])
    want = trajectory_frames(traj, metrics)
    assert len(frames) == len(want) == traj.num_steps + 1
    for name in dtype.names:
        assert np.allclose(frames[name], want[name], atol=2e-5), name
    assert frames["gap"].max() > 0.01 and frames["pos_err"].max() > 0.01, "a run with real errors"
    assert json.loads(events[-1][1])["steps"] == traj.num_steps


def test_live_hook_paces_the_run_at_real_time():
    clip = synthetic_clip(seconds=0.5)
    channel = LiveChannel()
    hook = LiveHook(channel, clip.rig, clip="c", controller="analytic")
    t0 = time.perf_counter()
    traj = run(clip, AnalyticController(), hooks=[hook])
    elapsed = time.perf_counter() - t0
    assert elapsed >= (traj.num_steps - 1) * 0.02 - 1e-3
    assert hook.frames_sent == traj.num_steps
    t0 = time.perf_counter()
    run(clip, AnalyticController())
    assert time.perf_counter() - t0 < elapsed / 2, "without the hook the loop is not paced"


def test_live_events_over_http_backlog_and_stop():
    channel = LiveChannel()
    with ViewerServer(port=0, live=channel) as s:
        channel.publish("run", '{"a":1}', new_run=True)
        channel.publish("frames", "AAAA")
        conn = http.client.HTTPConnection("127.0.0.1", s.port, timeout=10)
        conn.request("GET", "/live/events")
        res = conn.getresponse()
        assert res.status == 200 and res.getheader("Content-Type") == "text/event-stream"
        assert json.loads(get(s.url + "api/session")[2])["live"] == "live/events"
        got = b""
        while b"data: AAAA" not in got:  # the backlog
            got += res.read1(4096)
        channel.publish("frames", "BBBB")
        while b"data: BBBB" not in got:  # then live
            got += res.read1(4096)
        assert channel.subscribers == 1
    # Stopping the server ends the stream with a "bye" event.
    rest = res.read()
    assert b"event: bye" in got + rest
    conn.close()


def test_view_refuses_when_no_file_is_a_rollout(tmp_path):
    garbage = tmp_path / "garbage.rollout"
    garbage.write_bytes(b"not a rollout at all, nothing to show")
    proc = subprocess.run([ACTNET, "view", str(garbage), "--no-browser", "--port", "0"], capture_output=True, text=True, timeout=60)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "garbage.rollout" in lines[0] and "not a rollout file" in lines[0], proc.stderr


def test_view_command_missing_file_and_clean_stop(tmp_path):
    proc = subprocess.run([ACTNET, "view", str(tmp_path / "nope.rollout"), "--no-browser"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "not found" in proc.stderr
    proc = subprocess.Popen([ACTNET, "view", str(TINY), "--no-browser", "--port", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("actnet viewer: http://127.0.0.1:"), line
        url = line.split()[-1]
        assert get(url + "rollouts/0/tiny.rollout")[2] == TINY.read_bytes()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0
        assert "stopped" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()


def test_simulate_view_stops_cleanly_on_a_signal_during_the_run():
    proc = subprocess.Popen(
        [ACTNET, "simulate", "walk", "--seconds", "20", "--view", "--no-browser"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        line = ""
        while "actnet viewer:" not in line:
            line = proc.stderr.readline()
            assert line, "no address printed"
        port = int(line.split("http://127.0.0.1:")[1].split("/")[0])
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        conn.request("GET", "/live/events")  # a viewer: the run starts
        res = conn.getresponse()
        got = b""
        while got.count(b"event: frames") < 10:
            got += res.read1(65536)
        assert b"event: run" in got
        t0 = time.perf_counter()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 128 + signal.SIGTERM
        assert time.perf_counter() - t0 < 3, "stopped at the next step, not at the end of the 20 s run"
        err = proc.stderr.read()
        assert "Traceback" not in err and "stopped" in err
        assert b"event: bye" in got + res.read(), "the page is told the server stops"
        conn.close()
    finally:
        if proc.poll() is None:
            proc.kill()
