"""Closed-loop evaluation harness and report, with real bundles."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from actnet.data.features import FeatureSpec
from actnet.evaluate.harness import evaluate_run
from actnet.evaluate.report import write_report
from actnet.motion.library import load_clip, prepare
from actnet.sim.dome import DomeOptions

from conftest import linear_bundle


def test_all_controllers_under_identical_conditions(tmp_path):
    bundle = linear_bundle(tmp_path / "b", FeatureSpec("rotvec"))
    clip = prepare(load_clip("walk"), seconds=3.0)
    ev = evaluate_run(clip, bundle, latency_steps=2, predict=False)
    assert set(ev.outcomes) == {"network", "analytic", "compensated"}
    s = {k: o.summary for k, o in ev.outcomes.items()}
    # The exact linear bundle is the deadbeat controller: without its predictor it breaks with
    # 2 steps of latency exactly like the analytic one; the compensated reference holds together.
    assert s["network"]["broken"] and s["analytic"]["broken"] and not s["compensated"]["broken"]
    assert s["network"]["first_break_s"] == s["analytic"]["first_break_s"]
    assert ev.ratios["pos_err_mean_m"] > 1.0
    # With it (the default), it is the compensated controller: ratio 1.
    assert evaluate_run(clip, bundle, latency_steps=2).ratios["pos_err_mean_m"] == pytest.approx(1.0, rel=1e-3)
    # With the dome every controller meets the same boxes: the first contact is at the same step.
    hit = evaluate_run(clip, bundle, latency_steps=0, dome=DomeOptions(seed=1))
    firsts = {k: int(o.traj.contact.argmax()) for k, o in hit.outcomes.items()}
    assert len(set(firsts.values())) == 1 and firsts["network"] > 0
    path = write_report([ev], tmp_path / "rep", "test")
    page = path.read_text()
    assert "data:image/png;base64," in page and "compensated" in page
    assert json.loads((tmp_path / "rep" / "results.json").read_text())[0]["clip"] == "walk"


def test_cli_evaluate(tmp_path):
    bundle = linear_bundle(tmp_path / "b", FeatureSpec("rotvec"))
    exe = str(Path(sys.executable).with_name("actnet"))
    proc = subprocess.run([exe, "evaluate", str(bundle), "squat", "--seconds", "2", "--json", "--report", str(tmp_path / "r")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    rows = [json.loads(line) for line in proc.stdout.splitlines()]
    assert [r["clip"] for r in rows] == ["squat", "squat (mirrored)"]
    assert rows[0]["network"]["pos_err_mean_m"] < 1e-6 and rows[0]["ratio_network_to_compensated"]["pos_err_mean_m"] is None
    assert (tmp_path / "r" / "report.html").is_file()
    bad = subprocess.run([exe, "evaluate", str(tmp_path / "nobundle"), "walk"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "nobundle" in bad.stderr
