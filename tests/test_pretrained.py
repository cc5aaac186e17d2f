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


# The jointed body's pretrained policy (src/actnet/data/pretrained-jointed/).


def test_pretrained_jointed_policy_is_small_and_valid():
    from actnet.nn.bundle import PRETRAINED_JOINTED_BUNDLE
    from actnet.nn.jointed_ppo import check_policy_bundle
    from actnet.nn.policy_bundle import load_policy_bundle

    size = sum(p.stat().st_size for p in PRETRAINED_JOINTED_BUNDLE.iterdir())
    assert size <= 5 * 1024 * 1024, f"{size / 1e6:.1f} MB"
    bundle = load_policy_bundle(PRETRAINED_JOINTED_BUNDLE)  # sha256s, layouts against this body
    assert bundle.meta["action"]["kind"] == "servo" and bundle.latency_steps == 0
    assert check_policy_bundle(PRETRAINED_JOINTED_BUNDLE) < 1e-4  # ONNX Runtime against PyTorch
    assert "actnet distill-jointed" in (PRETRAINED_JOINTED_BUNDLE / "README.md").read_text()
    assert resolve_bundle(None, body="jointed") == resolve_bundle("pretrained", body="jointed") == resolve_bundle("pretrained-jointed") == PRETRAINED_JOINTED_BUNDLE
    assert resolve_bundle("pretrained-jointed", body="free") == PRETRAINED_JOINTED_BUNDLE and resolve_bundle(None) == PRETRAINED_BUNDLE


def test_jointed_network_controller_defaults_to_it_and_keeps_idle_up():
    from actnet.nn.bundle import PRETRAINED_JOINTED_BUNDLE

    gains = json.loads((PRETRAINED_JOINTED_BUNDLE / "bundle.json").read_text())["body"]["servo"]
    res = CliRunner().invoke(app, ["simulate", "idle", "reach_left", "--body", "jointed", "--controller", "network", "--seconds", "3", "--json"])
    assert res.exit_code == 0, res.output
    runs = [json.loads(x) for x in res.stdout.splitlines() if x.startswith("{")]
    assert [r["clip"] for r in runs] == ["idle", "reach_left"]
    for r in runs:  # under gravity, no assist, on the bundle's own servos
        assert r["controller"] == "network:pretrained-jointed" and r["assist"] == "off" and r["servo"] == gains
        assert not r["fell"] and r["mpjpe_m"] < 0.04, r
    named = CliRunner().invoke(app, ["simulate", "idle", "--body", "jointed", "--controller", "network:pretrained", "--seconds", "0.5", "--json"])
    assert named.exit_code == 0 and json.loads(named.stdout.splitlines()[-1])["controller"] == "network:pretrained-jointed", named.output


def test_evaluate_jointed_takes_it_by_name_and_serve_serves_it():
    res = CliRunner().invoke(app, ["evaluate", "--body", "jointed", "pretrained", "idle", "--seconds", "0.5", "--no-mirror", "--json"])
    assert res.exit_code == 0, res.output
    runs = [json.loads(x) for x in res.stdout.splitlines() if x.startswith("{")]
    assert runs[0]["controller"] == "network:pretrained-jointed" and runs[1]["controller"] == "inverse-dynamics"
    with ServerThread(resolve_bundle("pretrained-jointed"), ServerOptions(port=0)) as s, Client(s.url, body="jointed") as c:
        assert c.welcome["bundle"]["name"] == "pretrained-jointed" and c.welcome["body"]["kind"] == "jointed" and c.num_outputs == 37
    wrong = CliRunner().invoke(app, ["evaluate", "pretrained-jointed", "idle", "--seconds", "0.5"])
    assert wrong.exit_code != 0 and "--body jointed" in wrong.output
