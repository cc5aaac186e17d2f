"""``actnet demo``: the whole pipeline on the built-in clips (with the tiny config for speed):
simulate, record, train, check the bundle, fine-tune on unrolls, evaluate on the held-out
clips, write the report."""

from __future__ import annotations

import json
import re
from pathlib import Path

from typer.testing import CliRunner

from actnet.cli import app

ROOT = Path(__file__).resolve().parents[1]


def test_demo_runs_the_whole_pipeline(tmp_path):
    res = CliRunner().invoke(app, ["demo", "--out", str(tmp_path), "--config", str(ROOT / "configs" / "tiny.toml"), "--unroll-iterations", "5"])
    assert res.exit_code == 0, res.output
    text = res.stdout
    for step in ("1. analytic controller", "2. recorded", "3. trained", "4. bundle", "5. fine-tuned on closed-loop unrolls", "6. closed loop on the held-out clips", "trained:", "fine-tuned:", "7. jointed body under gravity"):
        assert step in text, f"missing {step!r}"
    up, runs = map(int, re.search(r"(\d+) of (\d+) runs stay up", text).groups())
    assert runs == 12 and up >= 6, text  # the pretrained jointed policy keeps 7 built-in clips up (docs/RESULTS.md, "The references' ends")
    held_out = json.loads((tmp_path / "run" / "summary.json").read_text())["splits"]["clips"]
    names = sorted(set(held_out["test"]) | set(held_out["performance"]))
    assert names and not set(names) & set(held_out["train"])
    html = (tmp_path / "report" / "report.html").read_text()
    for name in names:
        assert name in html and f"{name} (mirrored)" in text
    assert "demo done in" in text
    tuned = json.loads((tmp_path / "unroll" / "bundle.json").read_text())
    assert tuned["training"]["unroll"]["iterations"] == 5
    assert not set(tuned["training"]["unroll"]["clips"]) & {n for name in names for n in (name, f"{name} (mirrored)")}
