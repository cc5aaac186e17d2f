"""The pretrained bundle shipped in the package: small, valid, and the default of
``simulate --controller network``, ``evaluate CLIP...`` and ``serve``."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from actnet.cli import app
from actnet.nn.bundle import PRETRAINED_BUNDLE, load_bundle, resolve_bundle
from actnet.nn.export import check_bundle
from actnet.serve.client import Client
from actnet.serve.server import ServerOptions, ServerThread


def test_pretrained_bundle_is_small_and_valid():
    size = sum(p.stat().st_size for p in PRETRAINED_BUNDLE.iterdir())
    assert size <= 5 * 1024 * 1024, f"{size / 1e6:.1f} MB"
    bundle = load_bundle(PRETRAINED_BUNDLE)
    assert bundle.spec.name == "rotvec" and len(bundle.spec.bones) == 16 and bundle.dt == 0.02
    assert check_bundle(bundle.path)["max_rel_diff"] < 1e-4
    assert "actnet train configs/pretrained.toml" in (PRETRAINED_BUNDLE / "README.md").read_text()
    assert resolve_bundle(None) == resolve_bundle("pretrained") == PRETRAINED_BUNDLE


def test_network_controller_defaults_to_it_and_tracks():
    res = CliRunner().invoke(app, ["simulate", "dance", "--seconds", "4", "--json", "--controller", "network"])
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout.strip().splitlines()[-1])
    assert s["controller"] == "network:pretrained" and not s["broken"]
    assert s["pos_err_mean_m"] < 3e-3 and s["rot_err_mean_deg"] < 1.0 and s["gap_max_m"] < 0.02


def test_evaluate_without_a_bundle_uses_it():
    res = CliRunner().invoke(app, ["evaluate", "wave", "--seconds", "2", "--no-mirror", "--json", "--latency-steps", "2"])
    assert res.exit_code == 0, res.output
    row = json.loads(res.stdout.strip().splitlines()[-1])
    assert row["network"]["controller"] == "network:pretrained" and not row["network"]["broken"]
    assert row["ratio_network_to_compensated"]["pos_err_mean_m"] < 1.5


def test_server_serves_it():
    with ServerThread(resolve_bundle(None), ServerOptions(port=0)) as s, Client(s.url) as c:
        assert c.welcome["bundle"]["name"] == "pretrained" and c.num_features == 96


def test_serve_command_without_a_bundle():
    import signal
    import sys
    import urllib.request

    from conftest import start_serving

    proc, port, line = start_serving([sys.executable, "-m", "actnet.cli", "serve", "--port", "0"], timeout=60)
    try:
        assert "pretrained on ws://127.0.0.1:" in line, line
        assert json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=5).read())["status"] == "ok"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=15) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
