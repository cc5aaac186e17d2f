"""Serving a jointed-body policy bundle: ``actnet serve`` in protocol 2 (the WELCOME declares
the body and the observation and action layouts; a client expecting others is refused), the
remote controller driving the servos over a real socket exactly as the bundle does
in-process, the CLI end to end, and the Ubi bridge."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import edited_bundle, run_remote_jointed
import torch

from actnet.control.jointed_network import JointedPolicyController
from actnet.motion.library import load_clip
from actnet.nn.jointed_ppo import PolicyNet, save_policy_bundle
from actnet.nn.policy_bundle import PolicyRunner, expected_layouts
from actnet.serve import protocol as P
from actnet.serve.client import Client, RemoteController, ServerError
from actnet.serve.remote_jointed import RemoteJointedController
from actnet.serve.server import ServerOptions, ServerThread
from actnet.sim.joint_space import joint_reference
from actnet.sim.jointed_body import build_jointed
from actnet.sim.jointed_loop import run_jointed
from actnet.sim.servo import PD_ACTION_RAD, ServoGains
from actnet.ubii.bridge import TopicRoute, UbiiBridge
from actnet.ubii.client import Record

ACTNET = [str(Path(sys.executable).with_name("actnet"))]
TIMEOUT = 10.0
_, OBSERVATION, ACTION = expected_layouts()


@pytest.fixture(scope="module")
def policy(tmp_path_factory) -> Path:
    """A policy bundle of a small random network (its actions are far from zero)."""
    torch.manual_seed(0)
    net = PolicyNet(len(OBSERVATION), len(ACTION), hidden=(32,))
    body = build_jointed(load_clip("idle").rig, servo=ServoGains())
    out = tmp_path_factory.mktemp("served") / "policy"
    return save_policy_bundle(net, out, gains=ServoGains(), control_dt=body.control_dt, physics_dt=float(body.model.opt.timestep), scale_rad=PD_ACTION_RAD)


@pytest.fixture(scope="module")
def server(policy):
    with ServerThread(policy, ServerOptions(port=0, hello_timeout=1.0, deadline_ms=0)) as s:  # never shed: the tests compare every step
        yield s


def observations(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(0, 0.5, (n, len(OBSERVATION))).astype(np.float32)


def test_the_welcome_declares_the_jointed_body_and_the_layouts(server, policy):
    with Client(server.url, body="jointed", observation=OBSERVATION, action=ACTION) as c:
        w = c.welcome
    assert w["protocol"] == 2 and w["frame"] == "world" and w["seq_length"] == 1 and w["features"] is None
    assert w["bundle"]["name"] == "policy" and w["bundle"]["format"] == "actnet-policy" and len(w["bundle"]["sha256"]) == 64
    assert w["body"]["kind"] == "jointed" and w["body"]["servo"] == {"stiffness_rad": 0.1, "damping_s": 0.1} and w["dt"] == w["body"]["control_dt"]
    assert w["observation"]["columns"] == OBSERVATION and w["observation"]["shape"] == [151] == [w["num_features"]]
    assert w["action"]["columns"] == ACTION and w["action"]["shape"] == [37] == [w["num_outputs"]] and w["action"]["scale_rad"] == PD_ACTION_RAD


def test_actions_over_the_socket_are_the_bundles_in_process(server, policy):
    x = observations(24)
    want = PolicyRunner(policy).predict(x)
    assert np.abs(want).max() > 0.1
    with Client(server.url, timeout=TIMEOUT) as c:
        c.send_states([(s, 0, x[s]) for s in range(12)])  # one message, twelve avatars: one batch
        got = {}
        while len(got) < 12:
            got |= {a.session: a.velocities for a in c.recv() if isinstance(a, P.Action)}
        for s in range(12, 24):
            a = c.request(s, 0, x[s])
            assert isinstance(a, P.Action) and a.step == 0
            got[s] = a.velocities
    np.testing.assert_allclose(np.array([got[s] for s in range(24)]), want, rtol=0, atol=1e-6)


@pytest.mark.parametrize(
    "hello, header, code, says",
    [
        ({"protocol": 1}, 1, P.ErrorCode.BAD_VERSION, "served in protocol 2"),
        ({"body": "free"}, 2, P.ErrorCode.LAYOUT_MISMATCH, "drives the jointed body, not 'free'"),
        ({"body": {"kind": "jointed", "root": "Pelvis"}}, 2, P.ErrorCode.LAYOUT_MISMATCH, "body.root"),
        ({"observation": OBSERVATION[:-1]}, 2, P.ErrorCode.LAYOUT_MISMATCH, "150 columns"),
        ({"action": ["offset.Hips.x", *ACTION[1:]]}, 2, P.ErrorCode.LAYOUT_MISMATCH, "column 0 'offset.Hips.x'"),
        ({"frame": "unity"}, 2, P.ErrorCode.LAYOUT_MISMATCH, "frame world"),
        ({"features": "rotvec"}, 2, P.ErrorCode.FEATURES_MISMATCH, "observation, no feature set"),
    ],
    ids=["protocol-1", "free-body", "root", "observation", "action", "unity", "features"],
)
def test_a_client_expecting_another_body_or_layout_is_refused(server, hello, header, code, says):
    from websockets.sync.client import connect

    with connect(server.url, open_timeout=TIMEOUT, proxy=None) as ws:
        ws.send(P.encode_hello(hello, header))
        (err,) = P.decode_message(ws.recv(timeout=TIMEOUT))
        assert isinstance(err, P.Error) and err.code == code and says in err.message, err
    with Client(server.url) as c:  # the server is fine
        assert isinstance(c.request(0, 0, observations(1)[0]), P.Action)


def test_bad_states_are_rejected_and_the_session_goes_on(server):
    with Client(server.url, timeout=TIMEOUT) as c:
        bad = observations(1)[0].copy()
        bad[7] = np.nan
        assert c.request(1, 0, bad).code == P.ErrorCode.NON_FINITE
        assert c.request(1, 0, np.zeros(96, np.float32)).code == P.ErrorCode.BAD_LENGTH
        assert isinstance(c.request(1, 0, observations(1)[0]), P.Action)


def test_each_body_s_client_is_refused_by_the_other_body_s_server(server):
    with pytest.raises(ServerError) as info:
        RemoteController(server.url)
    assert info.value.code == P.ErrorCode.LAYOUT_MISMATCH
    from actnet.nn.bundle import PRETRAINED_BUNDLE

    with ServerThread(PRETRAINED_BUNDLE, ServerOptions(port=0)) as free:
        with pytest.raises(ServerError) as info:
            RemoteJointedController(free.url)
        assert info.value.code == P.ErrorCode.LAYOUT_MISMATCH and "body.kind: this server's is 'free', not 'jointed'" in str(info.value)


def test_the_remote_controller_refuses_a_policy_made_for_another_jointed_body(policy, tmp_path):
    """The server does not know this actnet's body (no MuJoCo needed): the client checks the
    bundle's body (kind, root, joints, observation set) in its HELLO."""
    other = edited_bundle(policy, tmp_path / "other", "body.observation_set", "proprio/999")
    with ServerThread(other, ServerOptions(port=0)) as s:
        with pytest.raises(ServerError) as info:
            RemoteJointedController(s.url)
    assert info.value.code == P.ErrorCode.LAYOUT_MISMATCH and "body.observation_set" in str(info.value)


@pytest.mark.parametrize("latency", [0, 2])
def test_the_served_policy_takes_the_in_process_policys_steps(server, policy, latency):
    clip = load_clip("squat").first_seconds(1.5)
    body = build_jointed(clip.rig, servo=ServoGains())
    reference = joint_reference(clip, body)
    here = run_jointed(body, reference, JointedPolicyController(policy), latency_steps=latency)
    there, remote = run_remote_jointed(server.url, body, reference, TIMEOUT, latency)
    summary = remote.summary()
    assert there.num_steps == here.num_steps > 10 and np.abs(there.qpos - here.qpos).max() <= 1e-9
    assert summary["steps"] >= there.num_steps // round(body.control_dt / float(body.model.opt.timestep)) and summary["missed_deadlines"] == 0


def test_actnet_serve_and_simulate_remote_end_to_end(policy):
    env = os.environ | {"ACTNET_TOKEN": "s3cret"}
    proc = subprocess.Popen(ACTNET + ["serve", str(policy), "--port", "0", "--deadline-ms", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = proc.stdout.readline()
        assert "actnet serve:" in line and "policy" in line, line + proc.stderr.read()
        url = line.split(" on ", 1)[1].split()[0]
        args = ["simulate", "idle", "--body", "jointed", "--seconds", "1", "--json"]
        remote = subprocess.run(ACTNET + args + ["--controller", f"remote:{url}", "--deadline-ms", "2000"], capture_output=True, text=True, timeout=120, env=env)
        local = subprocess.run(ACTNET + args + ["--controller", f"network:{policy}"], capture_output=True, text=True, timeout=120)
        assert remote.returncode in (0, 1) and local.returncode in (0, 1), remote.stderr + local.stderr
        (r,) = [json.loads(x) for x in remote.stdout.splitlines() if x.startswith("{")]
        (n,) = [json.loads(x) for x in local.stdout.splitlines() if x.startswith("{")]
        assert r["controller"] == f"remote:{url}" and r["remote"]["missed_deadlines"] == 0 and r["remote"]["steps"] >= 10
        assert r["mpjpe_m"] == n["mpjpe_m"] and r["seconds"] == n["seconds"] and r["first_fall_s"] == n["first_fall_s"]
        bad = subprocess.run(ACTNET + args + ["--controller", f"remote:{url}", "--assist", "1"], capture_output=True, text=True, timeout=120, env=env)
        assert bad.returncode == 2 and "--assist off" in bad.stderr
        unauthorized = subprocess.run(ACTNET + args + ["--controller", f"remote:{url}"], capture_output=True, text=True, timeout=120, env=env | {"ACTNET_TOKEN": "wrong"})
        assert unauthorized.returncode == 2 and "set $ACTNET_TOKEN" in unauthorized.stderr, unauthorized.stderr
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)


def test_the_ubii_bridge_answers_observations_with_actions(policy):
    bridge = UbiiBridge(policy, TopicRoute("/avatar/*/obs", "/avatar/*/action"))
    assert bridge.converter.frame == "world"
    x = observations(3, seed=2)
    answers = bridge.handle([Record(f"/avatar/{i}/obs", np.concatenate([[5], x[i]]).astype(np.float32)) for i in range(3)])
    want = PolicyRunner(policy).predict(x)
    assert [t for t, _ in answers] == [f"/avatar/{i}/action" for i in range(3)]
    np.testing.assert_allclose(np.array([a[1:] for _, a in answers]), want, atol=1e-6)
    assert all(a[0] == 5 for _, a in answers)
    assert bridge.handle([Record("/avatar/0/obs", np.ones(97, np.float32))]) == [] and bridge.stats.rejected == {"length": 1}
    with pytest.raises(ValueError, match="actnet's frame only"):
        UbiiBridge(policy, TopicRoute("/a", "/b"), frame="unity")


def test_a_malformed_policy_bundle_is_refused_before_serving(policy, tmp_path):
    from actnet.nn.bundle import BundleError
    from actnet.serve.model import served_model

    for field, value, says in (("action.columns", "offset", "action.columns"), ("body.joints", None, "must name its root"), ("body.kind", "free", "body.kind")):
        copy = edited_bundle(policy, tmp_path / field, field, value)
        with pytest.raises(BundleError, match=says):
            served_model(copy)
