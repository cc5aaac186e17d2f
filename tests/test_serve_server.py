"""The inference server over real sockets: many sessions, batching, stale-step dropping, every
error code, tokens, the Unity frame, reconnects, broken clients, fuzzing, /health and /stats."""

from __future__ import annotations

import json
import socket
import time
import urllib.request

import numpy as np
import pytest
import torch
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from actnet import unity
from actnet.data.features import FeatureSpec
from actnet.data.scaling import fit_scaler
from actnet.nn.bundle import OnnxRunner
from actnet.nn.export import save_bundle
from actnet.nn.models import ModelConfig, build_model
from actnet.serve import protocol as P
from actnet.serve.client import Client, ServerError
from actnet.serve.server import ServerOptions, ServerThread
from actnet.nn.windows import History

TIMEOUT = 5.0


def make_bundle(path, spec: FeatureSpec, cfg: ModelConfig, seed: int = 0):
    rng = np.random.default_rng(seed)
    xs = fit_scaler("standard", rng.normal(0, rng.uniform(0.01, 2, spec.num_features), (200, spec.num_features)))
    ys = fit_scaler("standard", rng.normal(0, rng.uniform(0.1, 3, spec.num_labels), (200, spec.num_labels)))
    torch.manual_seed(seed)
    return save_bundle(path, build_model(cfg), cfg, spec, xs, ys, dt=0.02)


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    root = tmp_path_factory.mktemp("serve_bundles")
    return {
        "thesis": make_bundle(root / "thesis", FeatureSpec("thesis"), ModelConfig(seq_length=3, rnn_units=(8,), dnn_units=(16,))),
        "rotvec": make_bundle(root / "rotvec", FeatureSpec("rotvec"), ModelConfig(kind="allforone", seq_length=2, dnn_units=(8,))),
    }


@pytest.fixture(scope="module")
def server(bundles):
    with ServerThread(bundles["thesis"], ServerOptions(port=0, max_sessions=64, max_pending=256, hello_timeout=0.5)) as s:
        yield s


@pytest.fixture(scope="module")
def runner(bundles):
    return OnnxRunner(bundles["thesis"])


def rows(rng, n, f=96):
    return rng.normal(0, 0.05, (n, f)).astype(np.float32)


def collect(client: Client, want: int, timeout: float = TIMEOUT) -> list:
    got, deadline = [], time.monotonic() + timeout
    while len(got) < want:
        got += client.recv(max(deadline - time.monotonic(), 0.01))
    return got


def wait_for(pred, timeout=TIMEOUT):
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.01)


def expect_fatal(ws, code: P.ErrorCode):
    """The next message is ERROR ``code``, then the server closes the connection."""
    items = P.decode_message(ws.recv(timeout=TIMEOUT))
    assert isinstance(items[0], P.Error) and items[0].code == code, items
    with pytest.raises(ConnectionClosed):
        ws.recv(timeout=TIMEOUT)


def raw(server, hello: dict | None = None):
    ws = connect(server.url, open_timeout=TIMEOUT, close_timeout=1, compression=None, proxy=None, max_size=None, legacy=True)
    if hello is not None:
        ws.send(P.encode_hello(hello))
        first = P.decode_message(ws.recv(timeout=TIMEOUT))[0]
        assert isinstance(first, P.Hello) and first.type == P.FrameType.WELCOME
    return ws


# ---------------------------------------------------------------------------------------------


def test_welcome_describes_the_bundle(server, bundles):
    with Client(server.url, bundle="thesis", features="thesis") as c:
        w = c.welcome
        assert w["protocol"] == 2 and w["frame"] == "world" and w["dt"] == 0.02 and w["seq_length"] == 3
        assert w["num_features"] == 96 and w["num_outputs"] == 96 and len(w["bones"]) == 16
        assert w["features"]["name"] == "thesis" and len(w["bundle"]["sha256"]) == 64
        with Client(server.url, bundle=w["bundle"]["sha256"][:10]) as c2:
            assert c2.welcome["bundle"] == w["bundle"]


def test_protocol_2_declares_the_free_body_and_its_layouts_protocol_1_does_not(server, runner):
    row = rows(np.random.default_rng(4), 1)[0]
    with Client(server.url, protocol=2, body="free", observation=runner.bundle.spec.feature_columns()) as c2, Client(server.url, protocol=1) as c1:
        w2, w1 = c2.welcome, c1.welcome
        assert w2["body"] == {"kind": "free", "bones": w2["bones"], "control_dt": 0.02}
        assert w2["observation"]["columns"] == runner.bundle.spec.feature_columns() and w2["observation"]["shape"] == [96]
        assert w2["action"]["columns"] == runner.bundle.spec.label_columns() and w2["action"]["shape"] == [96]
        assert w1["protocol"] == 1 and not {"body", "observation", "action"} & set(w1)
        assert {k: v for k, v in w2.items() if k not in ("protocol", "body", "observation", "action")} == {k: v for k, v in w1.items() if k != "protocol"}
        a2, a1 = c2.request(0, 0, row), c1.request(0, 0, row)
        np.testing.assert_array_equal(a2.velocities, a1.velocities)  # the same answer in either version
    ws = raw(server)
    ws.send(P.encode_hello({"protocol": 1}, 1))
    assert P.split_frames(ws.recv(timeout=TIMEOUT))[0].version == 1  # replies in the connection's version
    ws.send(P.encode_state(0, 0, row, 1))
    assert P.split_frames(ws.recv(timeout=TIMEOUT))[0].version == 1
    ws.send(P.encode_state(0, 1, row, 2))  # another version on the same connection
    expect_fatal(ws, P.ErrorCode.BAD_VERSION)
    with pytest.raises(ValueError, match="not part of protocol 1"):
        Client(server.url, protocol=1, body="free")


def test_a_client_falls_back_to_protocol_1_for_a_server_that_speaks_only_it(bundles):
    with ServerThread(bundles["thesis"], ServerOptions(port=0)) as s:
        s.server.model.protocols = (1,)  # as an actnet from before protocol 2
        for layouts in ({}, {"body": "free"}):
            with Client(s.url, **layouts) as c:
                assert c.version == 1 and c.welcome["protocol"] == 1
                assert isinstance(c.request(0, 0, np.zeros(96, np.float32)), P.Action)
        for kwargs in ({"protocol": 2}, {"body": "free", "observation": ["Hips.err_pos.x"]}, {"body": "jointed"}):
            with pytest.raises(ServerError) as info:
                Client(s.url, **kwargs)
            assert info.value.code == P.ErrorCode.BAD_VERSION


def test_many_sessions_many_connections_match_in_process_windows(server, runner):
    rng = np.random.default_rng(1)
    clients = [Client(server.url, timeout=TIMEOUT) for _ in range(3)]
    sessions, steps = 12, 5
    data = rows(rng, len(clients) * sessions * steps).reshape(len(clients), sessions, steps, 96)
    got = {}
    try:
        for t in range(steps):
            for ci, c in enumerate(clients):
                c.send_states([(s, 10 + t, data[ci, s, t]) for s in range(sessions)])
            for ci, c in enumerate(clients):
                for a in collect(c, sessions):
                    assert isinstance(a, P.Action) and a.step == 10 + t
                    got[ci, a.session, t] = a.velocities
    finally:
        for c in clients:
            c.close()
    assert len(got) == len(clients) * sessions * steps
    for ci in range(len(clients)):
        for s in range(sessions):
            h = History(3, 96)
            for t in range(steps):
                want = runner.predict(h.push(data[ci, s, t])[None])[0]
                np.testing.assert_allclose(got[ci, s, t], want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
    stats = server.stats()
    assert stats["mean_batch"] > 1  # frames from several sessions shared ONNX calls
    wait_for(lambda: server.stats()["sessions"] == 0)


def test_stale_steps_are_dropped_and_counted(server):
    rng = np.random.default_rng(2)
    before = server.stats()["dropped"]
    with Client(server.url) as c:
        r = rows(rng, 5)
        c.send_states([(1, 5, r[0]), (1, 5, r[1]), (1, 3, r[2]), (2, 0, r[3])])  # 2 stale for session 1
        got = collect(c, 2)
        assert sorted((a.session, a.step) for a in got) == [(1, 5), (2, 0)]
        a = c.request(1, 6, r[4])
        assert isinstance(a, P.Action) and a.step == 6
        with pytest.raises(TimeoutError):
            c.recv(0.2)  # nothing else came back
    assert server.stats()["dropped"] == before + 2


def test_reset_forgets_the_session(server, runner):
    rng = np.random.default_rng(3)
    r = rows(rng, 3)
    with Client(server.url) as c:
        c.request(0, 1, r[0])
        c.request(0, 2, r[1])
        c.reset(0)
        a = c.request(0, 0, r[2])  # step 0 is new again, and the window restarts
        np.testing.assert_allclose(a.velocities, runner.predict(np.repeat(r[2][None, None], 3, axis=1))[0], rtol=1e-5, atol=1e-6)


def test_rejected_frames_keep_the_connection(server):
    rng = np.random.default_rng(4)
    with Client(server.url) as c:
        bad = rows(rng, 1)[0].copy()
        bad[7] = np.nan
        inf = bad.copy()
        inf[7] = np.inf
        c.send_raw(P.encode_state(1, 0, bad) + P.encode_state(2, 0, inf) + P.encode_state(3, 0, np.zeros(95)) + P.header(P.FrameType.RESET, 3) + b"abc")
        errs = collect(c, 4)
        assert [(e.session, e.code) for e in errs[:3]] == [(1, 6), (2, 6), (3, 5)] and errs[3].code == P.ErrorCode.BAD_LENGTH
        assert isinstance(c.request(1, 0, rows(rng, 1)[0]), P.Action)  # the same session still works


@pytest.mark.parametrize(
    "data, code",
    [
        (b"ACTX" + P.encode_state(0, 0, np.zeros(96))[4:], P.ErrorCode.BAD_MAGIC),
        (P.encode_state(0, 0, np.zeros(96))[:4] + b"\x07" + P.encode_state(0, 0, np.zeros(96))[5:], P.ErrorCode.BAD_VERSION),
        (P.header(42, 0), P.ErrorCode.UNKNOWN_TYPE),
        (P.encode_action(0, 0, np.zeros(96)), P.ErrorCode.UNKNOWN_TYPE),
        (P.encode_state(0, 0, np.zeros(96))[:-3], P.ErrorCode.TRUNCATED),
        (b"\x01\x02", P.ErrorCode.TRUNCATED),
        (P.encode_hello({"protocol": P.VERSION}), P.ErrorCode.BAD_HELLO),  # a second HELLO
        (b"\0" * (P.MAX_MESSAGE_BYTES + 1), P.ErrorCode.TOO_LARGE),
        ("text", P.ErrorCode.TEXT_MESSAGE),
    ],
    ids=["magic", "version", "type", "server-type", "truncated", "short", "hello-twice", "too-large", "text"],
)
def test_protocol_violations_close_the_connection(server, data, code):
    with raw(server, {"protocol": P.VERSION}) as ws:
        ws.send(data)
        expect_fatal(ws, code)
    with Client(server.url) as c:  # the server is fine
        assert isinstance(c.request(0, 0, np.zeros(96, np.float32)), P.Action)


@pytest.mark.parametrize(
    "first, code",
    [
        (P.encode_state(0, 0, np.zeros(96)), P.ErrorCode.NOT_READY),
        (P.header(P.FrameType.HELLO, 3) + b"{x}", P.ErrorCode.BAD_HELLO),
        (P.encode_hello({"frame": "blender"}), P.ErrorCode.BAD_HELLO),
        (P.encode_hello({"bundle": 5}), P.ErrorCode.BAD_HELLO),
        (P.encode_hello({"protocol": 3}), P.ErrorCode.BAD_VERSION),
        (P.encode_hello({"protocol": 1}), P.ErrorCode.BAD_VERSION),  # in a version-2 header
        (P.encode_hello({"protocol": 2}, 1), P.ErrorCode.BAD_VERSION),  # in a version-1 header
        (P.encode_hello({"body": "jointed"}), P.ErrorCode.LAYOUT_MISMATCH),
        (P.encode_hello({"body": {"kind": "free", "bones": ["Hips"]}}), P.ErrorCode.LAYOUT_MISMATCH),
        (P.encode_hello({"observation": ["Hips.err_pos.x"]}), P.ErrorCode.LAYOUT_MISMATCH),
        (P.encode_hello({"action": {"name": "action"}}), P.ErrorCode.LAYOUT_MISMATCH),
        (P.encode_hello({"body": 5}), P.ErrorCode.BAD_HELLO),
        (P.encode_hello({"observation": "features"}), P.ErrorCode.BAD_HELLO),
        (P.encode_hello({"bundle": "0123456789abcdef"}), P.ErrorCode.BUNDLE_MISMATCH),
        (P.encode_hello({"features": "rotvec"}), P.ErrorCode.FEATURES_MISMATCH),
        (P.encode_hello({"features": {"heading_frame": True}}), P.ErrorCode.FEATURES_MISMATCH),
        (P.encode_hello({"features": 5}), P.ErrorCode.BAD_HELLO),
        (P.encode_hello({"features": ["thesis"]}), P.ErrorCode.BAD_HELLO),
        (P.encode_hello({"protocol": "1"}), P.ErrorCode.BAD_HELLO),
        (P.encode_hello({"protocol": True}), P.ErrorCode.BAD_HELLO),
        (P.encode_hello({"protocol": 1.5}), P.ErrorCode.BAD_HELLO),
        (P.encode_hello({"frame": 5}), P.ErrorCode.BAD_HELLO),
        (P.encode_hello({"bundle": ""}), P.ErrorCode.BAD_HELLO),
        (P.encode_hello({"token": 5}), P.ErrorCode.BAD_HELLO),
        (P.header(P.FrameType.HELLO, 400_006) + b'{"a":' + b"[" * 200_000 + b"]" * 200_000 + b"}", P.ErrorCode.BAD_HELLO),
        (P.header(P.FrameType.HELLO, 19) + b'{"bundle":"\\ud800"}', P.ErrorCode.BUNDLE_MISMATCH),
        (None, P.ErrorCode.HELLO_TIMEOUT),
    ],
    ids=["state-first", "json", "frame", "bundle-type", "version", "version-1-in-2", "version-2-in-1", "body-kind", "body-fields", "observation-columns",
         "action-fields", "body-int", "observation-string", "bundle", "features", "features-dict", "features-int",
         "features-list", "protocol-string", "protocol-bool", "protocol-float", "frame-int", "bundle-empty", "token-int", "json-deep", "bundle-surrogate", "timeout"],
)
def test_bad_hellos(server, first, code):
    with raw(server) as ws:
        if first is not None:
            ws.send(first)
        expect_fatal(ws, code)


def test_null_hello_fields_are_absent_ones(server):
    with raw(server) as ws:
        ws.send(P.encode_hello({"protocol": None, "bundle": None, "features": None, "frame": None, "token": None, "extra": [1]}))
        welcome = P.decode_message(ws.recv(timeout=TIMEOUT))[0]
        assert welcome.type == P.FrameType.WELCOME and welcome.data["frame"] == "world"


def test_the_connection_level_session_id_is_reserved(server):
    """Session 0xFFFFFFFF marks connection-level ERRORs, so a STATE or RESET for it is
    rejected (BAD_SESSION, not fatal): its ERROR could not be told from a connection's."""
    before = server.stats()["errors"].get("BAD_SESSION", 0)
    with Client(server.url) as c:
        c.send_raw(P.encode_state(P.NO_SESSION, 3, np.zeros(96)) + P.encode_reset(P.NO_SESSION) + P.encode_state(P.NO_SESSION - 1, 3, np.zeros(96)))
        got = collect(c, 3)
        errors = [x for x in got if isinstance(x, P.Error)]
        assert [(e.code, e.step) for e in errors] == [(P.ErrorCode.BAD_SESSION, 3), (P.ErrorCode.BAD_SESSION, 0)]
        assert not P.ErrorCode.BAD_SESSION.fatal
        assert [(a.session, a.step) for a in got if isinstance(a, P.Action)] == [(P.NO_SESSION - 1, 3)]
        assert isinstance(c.request(0, 0, np.zeros(96, np.float32)), P.Action)  # the connection goes on
    stats = server.stats()
    assert stats["errors"]["BAD_SESSION"] == before + 2


def test_tokens(bundles):
    with ServerThread(bundles["thesis"], ServerOptions(port=0, token="s3cret")) as s:
        for token in (None, "wrong", ""):
            with pytest.raises(ServerError) as info:
                Client(s.url, token=token)
            assert info.value.code == P.ErrorCode.UNAUTHORIZED
        with raw(s) as ws:  # a lone surrogate (valid JSON, not encodable) is a wrong token, not an internal error
            ws.send(P.header(P.FrameType.HELLO, 18) + b'{"token":"\\ud800"}')
            expect_fatal(ws, P.ErrorCode.UNAUTHORIZED)
        with Client(s.url, token="s3cret") as c:
            assert isinstance(c.request(0, 0, np.zeros(96, np.float32)), P.Action)
        assert s.stats()["errors"]["UNAUTHORIZED"] == 4


def test_session_limit_and_flood(bundles):
    with ServerThread(bundles["thesis"], ServerOptions(port=0, max_sessions=2, max_pending=8)) as s:
        with Client(s.url) as c:
            c.send_states([(i, 0, np.zeros(96)) for i in range(3)])
            got = collect(c, 3)
            assert sorted((x.session, type(x).__name__) for x in got) == [(0, "Action"), (1, "Action"), (2, "Error")]
            assert [x.code for x in got if isinstance(x, P.Error)] == [P.ErrorCode.SESSION_LIMIT]
            # A flood: 20 unanswered STATEs in one message; at most 8 are taken.
            c.send_states([(0, 1 + t, np.zeros(96)) for t in range(20)])
            got = collect(c, 20)
            codes = [x.code for x in got if isinstance(x, P.Error)]
            assert len(codes) == 12 and set(codes) == {P.ErrorCode.OVERLOADED}
            assert isinstance(c.request(1, 5, np.zeros(96, np.float32)), P.Action)  # still served


def test_pending_bytes_bound_a_flood(bundles):
    """``max_pending_bytes`` bounds the input windows waiting on a connection (3 rows x 96
    float32 = 1 152 bytes each here), next to the count limit."""
    with ServerThread(bundles["thesis"], ServerOptions(port=0, max_pending=1000, max_pending_bytes=5 * 1152)) as s:
        with Client(s.url) as c:
            c.send_states([(0, t, np.zeros(96)) for t in range(20)])
            got = collect(c, 20)
            codes = [x.code for x in got if isinstance(x, P.Error)]
            assert len(codes) == 15 and set(codes) == {P.ErrorCode.OVERLOADED}
            assert isinstance(c.request(0, 30, np.zeros(96, np.float32)), P.Action)


def test_server_options_are_checked():
    for bad in ({"min_batch": 0}, {"min_batch": 64, "max_batch": 32}, {"batch_budget_ms": 0.0}, {"max_outbox_bytes": 0}, {"max_queue": 0}):
        with pytest.raises(ValueError):
            ServerOptions(**bad)


def test_batches_are_capped_by_the_latency_budget(bundles):
    """With a budget far below one row's inference time the cap is ``min_batch``: bursts of 40
    STATEs on two connections are served 4 rows at a time, every STATE answered."""
    with ServerThread(bundles["thesis"], ServerOptions(port=0, batch_budget_ms=1e-6, min_batch=4)) as s:
        with Client(s.url) as a, Client(s.url) as b:
            a.send_states([(i, 0, np.zeros(96)) for i in range(40)])
            b.send_states([(i, 0, np.zeros(96)) for i in range(40)])
            for c in (a, b):
                got = collect(c, 40)
                assert sorted(x.session for x in got if isinstance(x, P.Action)) == list(range(40))
            stats = s.stats()
            assert stats["largest_batch"] == stats["row_cap"] == 4 and stats["batches"] >= 20
            assert stats["pending"] == 0 and stats["pending_bytes"] == 0 and stats["inference_per_row_ms"] > 0


def test_inference_failure_is_reported_not_fatal(bundles):
    with ServerThread(bundles["thesis"], ServerOptions(port=0)) as s:
        real = s.server.model.runner.predict
        s.server.model.runner.predict = lambda x, check=True: (_ for _ in ()).throw(RuntimeError("boom"))
        with Client(s.url) as c:
            e = c.request(0, 0, np.zeros(96, np.float32))
            assert isinstance(e, P.Error) and e.code == P.ErrorCode.INTERNAL and "boom" in e.message
            s.server.model.runner.predict = real
            assert isinstance(c.request(0, 1, np.zeros(96, np.float32)), P.Action)


@pytest.mark.parametrize("name", ["thesis", "rotvec"])
def test_unity_frame_gives_the_same_action_converted(bundles, name):
    rng = np.random.default_rng(5)
    with ServerThread(bundles[name], ServerOptions(port=0)) as s, Client(s.url) as world, Client(s.url, frame="unity") as uni:
        assert uni.welcome["frame"] == "unity"
        for t in range(4):
            x = rows(rng, 1)[0].reshape(16, 2, 3)
            if name == "thesis":
                x[:, 1] *= 100  # Euler deltas, degrees
            xu = np.concatenate([unity.position_to_unity(x[:, 0]), x[:, 1] if name == "thesis" else unity.axial_to_unity(x[:, 1])], axis=-1)
            a_world = world.request(0, t, x.reshape(-1))
            a_unity = uni.request(0, t, xu.reshape(-1).astype(np.float32))
            y = a_world.velocities.reshape(16, 6).astype(np.float64)
            want = np.concatenate([unity.position_to_unity(y[:, :3]), unity.axial_to_unity(y[:, 3:])], axis=-1)
            np.testing.assert_allclose(a_unity.velocities.reshape(16, 6), want, rtol=1e-5, atol=1e-5 * np.abs(want).max())


def test_reconnect_and_disconnect_mid_frame_leak_nothing(server):
    for _ in range(3):
        with Client(server.url) as c:
            c.send_states([(s, 0, np.zeros(96)) for s in range(5)])
            collect(c, 5)
            assert server.stats()["sessions"] >= 5
    wait_for(lambda: server.stats()["sessions"] == 0 and server.stats()["connections"] == 0)
    # A client that sends half a WebSocket frame and vanishes.
    ws = raw(server, {"protocol": P.VERSION})
    ws.send(P.encode_state(9, 0, np.zeros(96)))
    P.decode_message(ws.recv(timeout=TIMEOUT))
    frame = b"\x82\xfe\x01\x00" + b"\x00" * 4 + b"ACTN"  # masked binary frame of 256 bytes, 8 sent
    ws.socket.sendall(frame)
    ws.socket.shutdown(socket.SHUT_RDWR)
    ws.socket.close()
    wait_for(lambda: server.stats()["sessions"] == 0 and server.stats()["connections"] == 0)
    with Client(server.url) as c:
        assert isinstance(c.request(9, 0, np.zeros(96, np.float32)), P.Action)


def test_fuzz_then_well_formed_clients_are_answered_correctly(server, runner):
    rng = np.random.default_rng(6)
    good = [P.encode_state(1, 3, np.zeros(96)), P.encode_hello({"protocol": P.VERSION}), P.encode_reset(1),
            P.encode_states([(0, 1, np.ones(96)), (2, 2, np.ones(96))]), P.encode_action(0, 0, np.zeros(96))]  # fmt: skip
    sent = reconnects = 0
    ws = raw(server, {"protocol": P.VERSION})
    for i in range(3000):
        kind = i % 4
        if kind == 0:
            data = bytes(rng.integers(0, 256, int(rng.integers(0, 80)), dtype=np.uint8))
        elif kind == 1:
            base = bytearray(good[i % len(good)])
            for _ in range(int(rng.integers(1, 6))):
                base[int(rng.integers(0, len(base)))] = int(rng.integers(0, 256))
            data = bytes(base)
        elif kind == 2:
            base = good[i % len(good)]
            data = base[: int(rng.integers(0, len(base)))]
        else:  # a valid-looking STATE with random values, ids and length
            n = int(rng.choice([96, 95, 0, 97]))
            data = P.encode_state(int(rng.integers(0, 2**32)), int(rng.integers(0, 2**32)), rng.normal(0, 1e3, n).astype(np.float32))
        try:
            ws.send(data)
            sent += 1
        except ConnectionClosed:
            ws = raw(server, {"protocol": P.VERSION})  # a fatal error closed it: reconnect and go on
            reconnects += 1
        try:  # drain replies (the fuzzer must not stall) and notice a close
            while True:
                ws.recv(timeout=0 if i % 20 else 0.01)
        except TimeoutError:
            pass
        except ConnectionClosed:
            ws = raw(server, {"protocol": P.VERSION})
            reconnects += 1
    ws.close()
    assert sent > 2000
    wait_for(lambda: server.stats()["connections"] == 0)
    stats = server.stats()
    # Every close was a fatal error the server counted (frames sent after one went to a
    # closing connection; how many depends on timing, so only the lower bound is checked).
    assert stats["sessions"] == 0 and stats["errors_total"] >= reconnects >= 20, (stats["errors_total"], reconnects)
    # Afterwards: well-formed clients get exactly the in-process answers.
    r = rows(rng, 4)
    with Client(server.url) as a, Client(server.url, frame="unity") as b:
        h = History(3, 96)
        for t in range(4):
            got = a.request(0, t, r[t])
            np.testing.assert_allclose(got.velocities, runner.predict(h.push(r[t])[None])[0], rtol=1e-5, atol=1e-6)
            assert isinstance(b.request(0, t, r[t]), P.Action)


def test_health_and_stats_over_http(server):
    health = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{server.port}/health", timeout=TIMEOUT).read())
    assert health["status"] == "ok" and len(health["sha256"]) == 64
    with Client(server.url) as c:
        c.request(0, 0, np.zeros(96, np.float32))
    stats = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{server.port}/stats", timeout=TIMEOUT).read())
    for key in ("sessions", "frames", "actions", "dropped", "errors", "latency_ms", "inference_ms", "batches"):
        assert key in stats
    assert stats["latency_ms"]["p50"] is not None and stats["frames"] >= 1


@pytest.mark.parametrize("limit", [{"outbox": 4}, {"max_outbox_bytes": 64 << 10}], ids=["messages", "bytes"])
def test_a_client_that_stops_reading_is_disconnected_and_others_are_served(bundles, limit):
    """A client sends STATEs but never reads its ACTIONs: once its outbox is full (in messages
    or in bytes) the server drops it (counted as a stalled disconnect, with the reply bytes
    thrown away), frees its sessions, and keeps serving others."""
    with ServerThread(bundles["thesis"], ServerOptions(port=0, max_pending=100_000, **({"outbox": 100_000} | limit))) as s:
        host, port = s.url.removeprefix("ws://").split(":")
        sock = socket.create_connection((host, int(port)))
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # fill up fast
        with Client(s.url) as healthy:
            ws = connect(s.url, sock=sock, open_timeout=TIMEOUT, compression=None, max_size=None, proxy=None, legacy=True)
            ws.send(P.encode_hello({"protocol": P.VERSION, "frame": "world"}))
            ws.recv(timeout=TIMEOUT)  # WELCOME; from here on it never reads
            row = np.zeros(96, np.float32)
            step, closed, deadline = 0, False, time.monotonic() + 30
            while not closed and time.monotonic() < deadline:
                try:
                    ws.send(P.encode_states([(0, step + i, row) for i in range(50)]))
                except (ConnectionClosed, OSError):
                    closed = True
                step += 50
                if step % 2000 == 0:
                    closed = closed or s.stats()["stalled_disconnects"] == 1
                    time.sleep(0.01)  # let replies pile up in their own batches
            assert closed, "the stalled client was never disconnected"
            assert isinstance(healthy.request(7, 0, row), P.Action), "the other client is still served"
            stats = s.stats()
            assert stats["stalled_disconnects"] == 1 and stats["connections"] == 1 and stats["sessions"] == 1
            assert stats["stalled_bytes"] > 0 and stats["outbox_bytes"] < (64 << 10)
        ws.close()
