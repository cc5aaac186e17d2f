"""``actnet ubii`` against a real Ubi Interact master node (tools/ubii-master, Node 14).

The test plays the thesis's Unity client: it registers with the master, publishes avatar
states ``[time step, 96 features]`` in Unity's convention and checks the velocities that
come back against the bundle's in-process output for the same input windows."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from actnet.cli import app

from actnet.data.features import FeatureSpec
from actnet.nn.bundle import OnnxRunner, load_bundle
from actnet.serve.convert import FrameConverter
from actnet.nn.windows import History
from actnet.ubii import messages as M
from actnet.ubii.bridge import TopicRoute, UbiiBridge
from actnet.ubii.client import Record, UbiiClient, parse_master
from actnet.ubii.master import MasterProcess, master_folder

from conftest import linear_bundle

SPEC = FeatureSpec("thesis")  # what the thesis's Unity client sent: 16 bones × [e_p, Euler e_r]


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    """A bundle whose answer depends on the whole input window (random linear weights), so
    a mixed-up window per avatar would show."""
    import torch

    from actnet.nn.export import save_bundle

    path = linear_bundle(tmp_path_factory.mktemp("ubii") / "b", SPEC)
    b = load_bundle(path)
    model = b.torch_model()
    with torch.no_grad():
        torch.manual_seed(0)
        model.core.out.weight.normal_(0.0, 0.05)
    return load_bundle(save_bundle(path.parent / "window", model, b.config, b.spec, b.x_scaler, b.y_scaler, b.dt))


@pytest.fixture(scope="module")
def master():
    if not (master_folder() / "node_modules").is_dir():
        pytest.fail(f"the Ubi master is not installed in {master_folder()}: run `make ubii-master` (make test does)")
    with MasterProcess() as m:
        yield m
        log = m.log_tail(200_000)
    assert "Error" not in log.replace("Storage - Unable to scan directory: Error", ""), log


class Unity:
    """The Unity side: publishes states, collects the answers by topic."""

    def __init__(self, master: MasterProcess, answers: str | list[str]) -> None:
        self.client = UbiiClient(master.address, name="unity-avatar", liveness=0.5)
        self.client.register()
        self.client.subscribe(topics=[answers] if isinstance(answers, str) else answers)
        self.got: list[Record] = []

    def collect(self, n: int, timeout: float = 10.0) -> list[Record]:
        deadline = time.monotonic() + timeout
        while len(self.got) < n and time.monotonic() < deadline:
            self.client.keepalive()
            self.got += self.client.receive(0.05)
        out, self.got = self.got[:n], self.got[n:]
        return out

    def close(self) -> None:
        self.client.close()


def expected(bundle, rows_unity: np.ndarray) -> np.ndarray:
    """In-process answers (Unity frame) for consecutive rows ``(T, 96)`` of one avatar."""
    runner, conv = OnnxRunner(bundle), FrameConverter(bundle.spec, "unity")
    hist = History(bundle.seq_length, bundle.spec.num_features)
    windows = np.stack([hist.push(conv.features_in(r)).copy() for r in rows_unity])
    return conv.velocities_out(runner.predict(windows))


def states(seed: int, n: int) -> np.ndarray:
    """``(n, 96)`` plausible feature rows: mm-scale position errors, degree-scale Euler errors."""
    rng = np.random.default_rng(seed)
    rows = rng.normal(size=(n, 16, 6)) * np.array([0.003] * 3 + [1.5] * 3)
    return rows.reshape(n, 96).astype(np.float32)


@pytest.fixture
def bridge_cli(master, bundle):
    """``actnet ubii`` as a process, serving /avatar/*/state → /avatar/*/action."""
    cmd = [sys.executable, "-m", "actnet.cli", "ubii", str(bundle.path), "--master", master.address,
           "--input-topic", "/avatar/*/state", "--output-topic", "/avatar/*/action", "--liveness", "0.5"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    guard = threading.Timer(120, proc.kill)  # never hang the suite
    guard.start()
    line = proc.stdout.readline()
    assert "as client" in line, line + proc.stderr.read()
    try:
        yield proc, line.split("as client ")[1].split()[0]
    finally:
        guard.cancel()
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)


def msg(step, row) -> np.ndarray:
    """A float_list record ``[step, features]`` (what Unity's float[] becomes)."""
    return np.concatenate([[step], row]).astype(np.float32)


def publish_and_collect(unity: Unity, topic: str, rows: np.ndarray, first_step: int = 0) -> list[Record]:
    for i, row in enumerate(rows):
        unity.client.publish(topic, msg(first_step + i, row))
        time.sleep(0.002)
    return unity.collect(len(rows))


def test_answers_match_in_process_inference_per_avatar(bridge_cli, bundle, master):
    proc, bridge_id = bridge_cli
    unity = Unity(master, ["/avatar/a/action", "/avatar/b/action"])
    try:
        a, b = states(1, 12), states(2, 12)
        for i in range(12):  # two avatars interleaved, each with its own window
            unity.client.publish("/avatar/a/state", msg(i, a[i]))
            unity.client.publish("/avatar/b/state", msg(i, b[i]))
            time.sleep(0.002)
        got = unity.collect(24)
    finally:
        unity.close()
    assert len(got) == 24, f"{len(got)} of 24 answers"
    for topic, rows in (("/avatar/a/action", a), ("/avatar/b/action", b)):
        mine = [r.values for r in got if r.topic == topic]
        assert [int(v[0]) for v in mine] == list(range(12)), "each answer carries its time step"
        np.testing.assert_allclose(np.stack(mine)[:, 1:], expected(bundle, rows), rtol=1e-5, atol=1e-5)
    assert len(got[0].values) == 1 + bundle.num_outputs == 97


def test_stale_and_bad_records_are_not_answered(bridge_cli, master):
    proc, _ = bridge_cli
    unity = Unity(master, "/avatar/c/action")
    try:
        rows = states(3, 4)
        topic = "/avatar/c/state"
        for step, row in ((10, rows[0]), (10, rows[1]), (7, rows[2])):  # a repeat and an older step
            unity.client.publish(topic, msg(step, row))
        unity.client.publish(topic, np.ones(50, np.float32))  # wrong length
        bad = msg(20, rows[3])
        bad[5] = np.nan
        unity.client.publish(topic, bad)
        unity.client.publish(topic, msg(11, rows[3]))
        got = unity.collect(2, timeout=5.0) + unity.collect(1, timeout=1.0)
    finally:
        unity.close()
    assert [int(r.values[0]) for r in got] == [10, 11], "only steps newer than the last answered"
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(15) == 0
    err = proc.stderr.read()
    assert '"stale": 2' in err and '"length": 1' in err and '"non-finite": 1' in err, err


def test_master_restart_is_survived_and_exit_deregisters(bridge_cli, bundle, master):
    proc, bridge_id = bridge_cli
    unity = Unity(master, "/avatar/d/action")
    rows = states(4, 20)
    try:
        first = publish_and_collect(unity, "/avatar/d/state", rows[:5])
        assert [int(r.values[0]) for r in first] == list(range(5))
        master.restart()  # a fresh master: it knows neither client
        deadline = time.monotonic() + 20
        got: list[Record] = []
        step = 5
        while not got and time.monotonic() < deadline:  # Unity re-registers too and keeps sending
            unity.client.keepalive()
            unity.client.publish("/avatar/d/state", msg(step, rows[step % 20]))
            got = unity.client.receive(0.2)
            step += 1
        assert got, "no answer after the master restarted:\n" + master.log_tail()
        assert int(got[0].values[0]) >= 5
    finally:
        unity.close()
    assert master.log_tail(100_000).count(f"New Client with ID {bridge_id} registered") == 2, "the bridge registered again under its id"
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(15) == 0
    deadline = time.monotonic() + 5
    while f"Client with ID {bridge_id} was successfully removed" not in master.log_tail(20_000):
        assert time.monotonic() < deadline, "the bridge did not deregister:\n" + master.log_tail()
        time.sleep(0.05)
    assert '"reconnects": 1' in proc.stderr.read()


@contextlib.contextmanager
def bridge_thread(master, bundle, input_topic: str, output_topic: str):
    """A world-frame bridge serving one topic pair in a thread (the library path), and the
    Unity side subscribed to its answers."""
    bridge = UbiiBridge(bundle, TopicRoute(input_topic, output_topic), frame="world")
    client = UbiiClient(master.address, name=f"bridge{input_topic}")
    client.register()
    bridge.subscribe(client)
    stop = threading.Event()
    thread = threading.Thread(target=bridge.serve, args=(client,), kwargs={"should_stop": stop.is_set}, daemon=True)
    thread.start()
    unity = Unity(master, output_topic)
    try:
        yield bridge, unity
    finally:
        unity.close()
        stop.set()
        thread.join(5)
        client.close()


def test_in_thread_bridge_plain_topic_and_world_frame(master, bundle):
    """The library path: one fixed topic pair, actnet's own frame."""
    rows = states(5, 6)
    with bridge_thread(master, bundle, "/t/in", "/t/out") as (bridge, unity):
        got = publish_and_collect(unity, "/t/in", rows)
    runner = OnnxRunner(bundle)
    hist = History(bundle.seq_length, bundle.spec.num_features)
    want = runner.predict(np.stack([hist.push(r).copy() for r in rows]))
    np.testing.assert_allclose(np.stack([r.values[1:] for r in got]), want, rtol=1e-5, atol=1e-5)
    assert bridge.summary()["avatars"] == 1 and bridge.summary()["answered"] == 6
    assert all(r.values.dtype == np.float32 for r in got)


def test_a_double_list_is_answered_with_a_double_list(master, bundle):
    row = states(7, 1)[0].astype(np.float64)
    with bridge_thread(master, bundle, "/d/in", "/d/out") as (_, unity):
        unity.client.publish("/d/in", np.concatenate([[2**30 + 1], row]))  # beyond float32's exact integers
        got = unity.collect(1)
    assert len(got) == 1 and got[0].values.dtype == np.float64 and got[0].values[0] == 2**30 + 1
    want = OnnxRunner(bundle).predict(History(bundle.seq_length, 96).push(row.astype(np.float32))[None].copy())[0]
    np.testing.assert_allclose(got[0].values[1:], want, rtol=1e-5, atol=1e-6)


def test_unreachable_master_is_a_clear_error(bundle):
    res = subprocess.run([sys.executable, "-m", "actnet.cli", "ubii", str(bundle.path), "--master", "127.0.0.1:1", "--timeout", "0.3"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 1 and "no reply to /services/server_configuration" in res.stderr, res.stderr
    res = CliRunner().invoke(app, ["ubii", str(bundle.path), "--input-topic", "/a/*", "--output-topic", "/b"])
    assert res.exit_code == 2 and "same number of '*'" in res.output, res.output


def test_topic_routes_and_master_addresses():
    route = TopicRoute("/avatar/*/state", "/avatar/*/action")
    assert route.output("/avatar/7/state") == "/avatar/7/action"
    assert route.output("/avatar/7/x/state") is None and route.output("/avatar/7/state2") is None
    assert TopicRoute("/in.x", "/out").output("/inAx") is None, "topic text is literal, not a regexp"
    with pytest.raises(ValueError, match="same"):
        TopicRoute("/a", "/a")
    with pytest.raises(ValueError, match="its own answers"):
        TopicRoute("/avatar/*", "/avatar/*_action")  # /avatar/7_action would be an input again
    TopicRoute("/x/*", "/*/out")  # never an input (the check does not depend on what * stands for)
    assert parse_master("10.0.0.2") == ("10.0.0.2", 8101) and parse_master("host:9000") == ("host", 9000)
    for bad in ("host:x", "host:0", ":8101"):
        with pytest.raises(ValueError, match="--master"):
            parse_master(bad)


def test_shipped_messages_match_the_masters_proto_files():
    """The descriptor set actnet ships is a fresh compile of the master's message-format
    package, and the field numbers actnet relies on are the ones of that version."""
    pytest.importorskip("grpc_tools", reason="grpcio-tools is a dev dependency")
    pkg = master_folder() / "node_modules" / "@tum-far" / "ubii-msg-formats"
    if not pkg.is_dir():
        pytest.fail(f"{pkg} missing: run `make ubii-master`")
    import json

    assert json.loads((pkg / "package.json").read_text())["version"] == M.MSG_FORMATS_VERSION
    fresh = M.load_descriptor_set(M.compile_descriptor_set(pkg / "src"))
    shipped = M.load_descriptor_set()
    assert {f.name: f for f in fresh.file} == {f.name: f for f in shipped.file}

    def number(cls, name):
        return cls.DESCRIPTOR.fields_by_name[name].number

    record = M.TopicData.DESCRIPTOR.fields_by_name["topic_data_record"].message_type
    assert number(M.TopicData, "topic_data_record") == 2 and number(M.TopicData, "error") == 4
    assert record.fields_by_name["topic"].number == 1 and record.fields_by_name["float_list"].number == 26
    assert record.fields_by_name["double_list"].number == 27
    assert number(M.ServiceRequest, "client") == 2 and number(M.ServiceRequest, "topic_subscription") == 4
    assert number(M.ServiceReply, "client") == 3 and number(M.ServiceReply, "error") == 2 and number(M.ServiceReply, "server") == 5


def test_bridge_rules_without_a_master(bundle):
    """handle(): per-topic windows, the stale rule, rejections, and forgetting silent topics."""
    bridge = UbiiBridge(bundle, TopicRoute("/a/*/in", "/a/*/out"), frame="unity", forget_after=1e-6)
    rows = states(6, 3)

    def rec(topic, step, row):
        return Record(topic, np.concatenate([[step], row]).astype(np.float32))

    out = bridge.handle([rec("/a/x/in", 0, rows[0]), rec("/a/x/in", 1, rows[1]), rec("/a/x/in", 1, rows[2]), rec("/other", 5, rows[0])])
    assert [(t, int(v[0])) for t, v in out] == [("/a/x/out", 0), ("/a/x/out", 1)]
    np.testing.assert_allclose(np.stack([v[1:] for _, v in out]), expected(bundle, rows[:2]), rtol=1e-5, atol=1e-6)
    assert bridge.stats.stale == 1 and bridge.stats.records == 3, "the foreign topic is not counted"
    assert bridge.handle([Record("/a/x/in", np.ones(3, np.float32))]) == [] and bridge.stats.rejected == {"length": 1}
    # With forget_after 1 µs the silent topic is forgotten by the next call's sweep.
    again = bridge.handle([rec("/a/x/in", 0, rows[0])])
    assert [int(v[0]) for _, v in again] == [0], "a forgotten topic may count from 0 again"
    np.testing.assert_allclose(again[0][1][1:], expected(bundle, rows[:1])[0], rtol=1e-5, atol=1e-6)
