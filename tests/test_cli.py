"""The command line, run as a user would: the installed `actnet` entry point in a subprocess."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from actnet.sim.rollout import read_rollout

ACTNET = [str(Path(sys.executable).with_name("actnet"))]


def actnet(*args, check=True):
    proc = subprocess.run(ACTNET + list(args), capture_output=True, text=True, timeout=300)
    if check and proc.returncode != 0:
        raise AssertionError(f"actnet {' '.join(args)} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc


def test_help_explains_units():
    text = actnet("simulate", "--help").stdout
    assert "metres" in text or "m/s" in text or "degrees" in text
    assert "--latency-steps" in text and "--controller" in text


def test_clips_lists_builtins():
    text = actnet("clips").stdout
    for name in ("idle", "walk", "squat", "wave"):
        assert name in text


def test_simulate_json_has_the_documented_keys(tmp_path):
    proc = actnet("simulate", "walk", "wave", "--mirror", "--seconds", "2", "--json")
    rows = [json.loads(line) for line in proc.stdout.splitlines()]
    assert [r["clip"] for r in rows] == ["walk", "walk (mirrored)", "wave", "wave (mirrored)"]
    keys = {"clip", "controller", "steps", "seconds", "steps_per_second", "pos_err_mean_m", "pos_err_max_m",
            "track_err_mean_m", "rot_err_mean_deg", "rot_err_max_deg", "gap_max_m", "broken", "first_break_s"}
    for r in rows:
        assert keys <= set(r)
        assert r["steps"] == 100 and r["seconds"] == pytest.approx(2.0)
        assert r["pos_err_mean_m"] < 1e-4 and not r["broken"]


def test_simulate_writes_rollout_and_commands_and_playback_reproduces(tmp_path):
    roll, cmds = tmp_path / "walk.rollout", tmp_path / "walk.csv"
    actnet("simulate", "walk", "--seconds", "3", "--out", str(roll), "--save-commands", str(cmds), "--json")
    r = read_rollout(roll)
    assert len(r) == 151
    replay = tmp_path / "replay.rollout"
    out = actnet("simulate", "walk", "--seconds", "3", "--controller", f"playback:{cmds}", "--out", str(replay), "--json")
    row = json.loads(out.stdout)
    assert row["controller"].startswith("playback:")
    assert np.allclose(read_rollout(replay).frames["follower_pos"], r.frames["follower_pos"], atol=1e-5)


def test_latency_two_is_reported_broken_and_diverged_runs_fail():
    proc = actnet("simulate", "walk", "--seconds", "4", "--latency-steps", "2", "--json", check=False)
    row = json.loads(proc.stdout)
    assert row["broken"] and row["first_break_s"] is not None
    assert row["diverged"] and row["diverged_at_s"] > 0
    assert proc.returncode == 1 and "1 of 1 runs diverged" in proc.stderr and "walk (analytic)" in proc.stderr
    table = actnet("simulate", "walk", "--seconds", "4", "--latency-steps", "2", check=False)
    assert table.returncode == 1 and "DIVERGED at" in table.stdout


def test_table_output_and_several_rollouts(tmp_path):
    proc = actnet("simulate", "idle", "squat", "--seconds", "1", "--out", str(tmp_path / "runs"))
    assert "closed-loop tracking" in proc.stdout
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == ["idle.rollout", "squat.rollout"]


def test_bad_input_is_a_clear_error(tmp_path):
    proc = actnet("simulate", "no_such_clip", check=False)
    assert proc.returncode == 2 and "unknown clip" in proc.stderr and "walk" in proc.stderr
    proc = actnet("simulate", "walk", "--controller", "magic", check=False)
    assert proc.returncode != 0 and "unknown controller" in proc.stderr
    bad = tmp_path / "bad.bvh"
    bad.write_text("HIERARCHY\nROOT Hips\n{\n")
    proc = actnet("simulate", str(bad), check=False)
    assert proc.returncode == 2 and "bad.bvh" in proc.stderr


def test_simulate_with_the_dome_stores_the_boxes(tmp_path):
    path = tmp_path / "dome.rollout"
    row = json.loads(actnet("simulate", "walk", "--seconds", "4", "--dome", "--out", str(path), "--json").stdout)
    assert row["contact_steps"] > 0 and not row["broken"]
    r = read_rollout(path)
    assert r.header["dome"]["box_size"] == 0.15 and len(r.header["dome"]["launches"]) == 4
    boxes = r.frames["box_qpos"]
    assert boxes.shape == (201, 7)
    launch = r.header["dome"]["launches"][1][0]
    assert np.linalg.norm(boxes[launch, :3] * [1, 1, 0] - r.frames["follower_pos"][launch, 0] * [1, 1, 0]) <= 1.5 + 1e-4
