"""`actnet serve` from the lean install: the serving path (the command line, bundle reading,
ONNX Runtime inference, the WebSocket server) imports none of PyTorch, numba, MuJoCo, Ray,
pyarrow, matplotlib, Gymnasium, safetensors or onnx. The server runs in a process where those
imports fail, and answers a real client over a real socket."""

from __future__ import annotations

import json
import subprocess
import sys
import urllib.request

import numpy as np

from actnet.nn.bundle import PRETRAINED_BUNDLE, OnnxRunner, load_bundle
from actnet.serve.client import Client

from conftest import start_serving

#: What the `serve` extra leaves out (pip install 'actnet[serve]').
HEAVY = ("torch", "numba", "mujoco", "ray", "pyarrow", "matplotlib", "gymnasium", "safetensors", "onnx", "tensorboard")

BLOCKED = f"""
import sys, importlib.abc
BLOCKED = {HEAVY!r}
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"{{name}} is blocked: not in the lean install", name=name)
        return None
sys.meta_path.insert(0, Block())
sys.argv = ["actnet", "serve", BUNDLE, "--port", "0"]
import runpy
runpy.run_module("actnet.cli", run_name="__main__")
"""
BLOCKED_SERVE = BLOCKED.replace("BUNDLE", repr(str(PRETRAINED_BUNDLE)))


def test_serve_runs_without_the_heavy_dependencies():
    proc, port, _ = start_serving([sys.executable, "-c", BLOCKED_SERVE], timeout=90)
    try:
        health = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=5).read())
        assert health["status"] == "ok"
        bundle = load_bundle(PRETRAINED_BUNDLE)
        rng = np.random.default_rng(0)
        rows = rng.normal(0, 0.01, (3, bundle.num_features)).astype(np.float32)
        with Client(f"ws://127.0.0.1:{port}") as c:
            replies = [c.request(0, step, row) for step, row in enumerate(rows)]
        runner = OnnxRunner(bundle)
        window = np.repeat(rows[:1], bundle.seq_length, axis=0)  # edge padding, as the server's history
        expected = runner.predict(window[None])[0]
        np.testing.assert_allclose(np.asarray(replies[0].velocities).ravel(), expected, rtol=1e-5, atol=1e-6)
        proc.terminate()
        assert proc.wait(timeout=15) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()


def test_a_jointed_policy_is_served_without_the_heavy_dependencies(tmp_path):
    """No MuJoCo on the serving machine: the server declares the bundle's own layouts, the
    client (which has the body) checks them in its HELLO."""
    import torch

    from actnet.nn.jointed_ppo import PolicyNet, save_policy_bundle
    from actnet.nn.policy_bundle import PolicyRunner, expected_layouts
    from actnet.sim.servo import ServoGains

    _, observation, action = expected_layouts()
    torch.manual_seed(1)
    policy = save_policy_bundle(PolicyNet(len(observation), len(action), hidden=(16,)), tmp_path / "policy", gains=ServoGains(), control_dt=0.02, physics_dt=0.005, scale_rad=0.5)
    proc, port, _ = start_serving([sys.executable, "-c", BLOCKED.replace("BUNDLE", repr(str(policy)))], timeout=90)
    try:
        x = np.random.default_rng(2).normal(0, 0.3, len(observation)).astype(np.float32)
        with Client(f"ws://127.0.0.1:{port}", body="jointed", observation=observation, action=action) as c:
            assert c.welcome["body"]["kind"] == "jointed"
            reply = c.request(0, 0, x)
        np.testing.assert_allclose(reply.velocities, PolicyRunner(policy).predict(x[None])[0], atol=1e-6)
        proc.terminate()
        assert proc.wait(timeout=15) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()


def test_a_command_without_its_extra_says_which_to_install():
    code = BLOCKED_SERVE.replace(f'sys.argv = ["actnet", "serve", {str(PRETRAINED_BUNDLE)!r}, "--port", "0"]', 'sys.argv = ["actnet", "simulate", "walk", "--seconds", "0.1"]')
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "actnet simulate needs" in lines[0] and "actnet[sim]" in lines[0], proc.stderr
