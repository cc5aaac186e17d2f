"""Bad input on the command line: one clear line on stderr, exit status 2, no traceback, no
false success, nothing overwritten. Most cases run the installed `actnet` in a subprocess, as a
user would; the option fuzz parses in-process (hundreds of cases) with the commands' bodies
replaced, since it is about parsing alone."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import typing
import urllib.request
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import typer

from actnet.cli import app
from actnet.data.store import find_dataset, load_dataset

ACTNET = [str(Path(sys.executable).with_name("actnet"))]
REPO = Path(__file__).resolve().parents[1]
PRETRAINED = REPO / "src" / "actnet" / "data" / "pretrained"


def actnet(*args, env=None, timeout=300):
    return subprocess.run(ACTNET + [str(a) for a in args], capture_output=True, text=True, timeout=timeout, env=env)


def one_error_line(proc, *needles: str, code: int = 2) -> str:
    """The process failed with ``code`` and said so in one line naming every needle."""
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == code, (proc.returncode, proc.stdout, proc.stderr)
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert "Traceback" not in proc.stderr
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("hardening") / "walk.parquet"
    proc = actnet("record", "walk", "--seconds", "1", "--no-mirror", "--out", path)
    assert proc.returncode == 0, proc.stderr
    return path


def rewrite(src: Path, dst: Path, edit) -> Path:
    """A copy of dataset ``src`` whose table went through ``edit`` (metadata kept)."""
    table = pq.read_table(src)
    pq.write_table(edit(table).replace_schema_metadata(table.schema.metadata), dst)
    return dst


# ---------------------------------------------------------------- 1. text printed literally
def test_brackets_in_messages_and_paths_are_printed_literally(tmp_path):
    config = tmp_path / "c.toml"
    config.write_text("[fixed]\niterations = 1\n[extra]\n")
    one_error_line(actnet("train", config, "--data", tmp_path / "d.parquet", "--out", tmp_path / "o"), "[fixed], [search], [data]")
    one_error_line(actnet("simulate", "take[red].bvh"), "'take[red].bvh'")
    one_error_line(actnet("simulate", "d[/b]/c.bvh"), "'d[/b]/c.bvh'")
    one_error_line(actnet("serve", "d[/b]"), "d[/b]")
    one_error_line(actnet("view", "d[/b]/x.rollout", "--no-browser"), "d[/b]/x.rollout")
    proc = actnet("bundle", "check", "d[/b]")
    assert proc.returncode == 1 and "d[/b]" in proc.stderr and "Traceback" not in proc.stderr


# ---------------------------------------------------------------- 2. non-finite BVH values
@pytest.mark.parametrize("token", ["nan", "inf", "-inf"])
def test_non_finite_bvh_frames_name_the_file_and_line(tmp_path, token):
    src = (REPO.parent / "shared" / "mocap" / "walk.bvh")
    if not src.is_file():
        pytest.skip(f"reference mocap not found at {src}")
    lines = src.read_text().splitlines()
    first = next(i for i, ln in enumerate(lines) if ln.startswith("Frame Time")) + 1
    values = lines[first + 3].split()
    values[4] = token
    lines[first + 3] = " ".join(values)
    bad = tmp_path / "nan.bvh"
    bad.write_text("\n".join(lines) + "\n")
    one_error_line(actnet("simulate", bad), f"nan.bvh:{first + 4}:", "non-finite value", repr(token))


# ---------------------------------------------------------------- 3. a diverged run fails
def test_a_diverged_run_fails_in_table_and_exit_status(tmp_path):
    src = REPO / "src" / "actnet" / "data" / "clips" / "02_01.bvh"
    lines = src.read_text().splitlines()
    first = next(i for i, ln in enumerate(lines) if ln.startswith("Frame Time")) + 1
    values = lines[first + 20].split()
    values[0] = "1e30"  # the Hips position in one frame
    lines[first + 20] = " ".join(values)
    bad = tmp_path / "far.bvh"
    bad.write_text("\n".join(lines) + "\n")
    proc = actnet("simulate", bad, "--seconds", "2")
    assert proc.returncode == 1 and "DIVERGED at" in proc.stdout
    one_error_line(proc, "1 of 1 runs diverged", code=1)  # MuJoCo's own warning stays quiet
    row = json.loads(actnet("simulate", bad, "--seconds", "2", "--json").stdout)
    assert row["diverged"] and row["diverged_at_s"] is not None


# ---------------------------------------------------------------- 4, 8. datasets
def test_non_finite_dataset_values_name_column_and_row(dataset, tmp_path):
    def poison(table):
        col = table.column_names.index("LeftHand.err_pos.y")
        values = table.column(col).to_numpy().copy()
        values[7] = np.inf
        return table.set_column(col, "LeftHand.err_pos.y", pa.array(values))

    bad = rewrite(dataset, tmp_path / "inf.parquet", poison)
    with pytest.raises(ValueError, match=r"inf\.parquet: non-finite value inf in column 'LeftHand\.err_pos\.y', row 7"):
        load_dataset(bad)
    one_error_line(actnet("data", "stats", bad), "LeftHand.err_pos.y", "row 7")
    one_error_line(actnet("train", REPO / "configs" / "tiny.toml", "--data", bad, "--out", tmp_path / "run"), "non-finite", "row 7")
    assert not (tmp_path / "run").exists()  # refused before any trial ran


def test_damaged_empty_and_mismatched_datasets_name_the_file(dataset, tmp_path):
    raw = dataset.read_bytes()
    damaged = tmp_path / "damaged.parquet"
    damaged.write_bytes(raw[:64] + bytes(len(raw) // 2) + raw[64 + len(raw) // 2 :])  # footer intact, pages not
    one_error_line(actnet("data", "stats", damaged), "damaged.parquet", "damaged")
    empty = rewrite(dataset, tmp_path / "empty.parquet", lambda t: t.slice(0, 0))
    one_error_line(actnet("data", "stats", empty), "empty.parquet: the dataset has no rows")
    short = rewrite(dataset, tmp_path / "short.parquet", lambda t: t.slice(0, 10))
    one_error_line(actnet("data", "stats", short), "short.parquet", "does not match")


def test_config_values_of_the_wrong_type_name_the_key(tmp_path, dataset):
    cases = {
        'threads = "one"\n[fixed]\niterations = 2\n': "threads must be an integer",
        "[fixed]\ndropout = \"x\"\n": "dropout must be a finite number",
        "[fixed]\nlearning_rate = inf\n": "learning_rate must be a finite number",
        "[fixed]\nreg_scale = nan\n": "reg_scale must be a finite number",
        "tensorboard = 1\n[fixed]\niterations = 2\n": "tensorboard must be true or false",
        "": "no training options",
        "[data]\nseed = 1\n": "no training options",
    }
    from actnet.nn.config import load_config

    for i, (text, needle) in enumerate(cases.items()):
        config = tmp_path / f"c{i}.toml"
        config.write_text(text)
        with pytest.raises(ValueError, match=re.escape(needle)) as info:
            load_config(config)
        assert f"c{i}.toml" in str(info.value)
    # `actnet train` prints such a message as one line (one process: each costs seconds).
    one_error_line(actnet("train", tmp_path / "c0.toml", "--data", dataset, "--out", tmp_path / "o"), "c0.toml", cases['threads = "one"\n[fixed]\niterations = 2\n'])


def test_data_section_values_are_checked(tmp_path):
    """[data]: fractions, seed and split checked when the config is read (the message names the
    file and the key; `actnet train` prints it as one line, as above)."""
    from actnet.nn.config import load_config

    cases = {
        "fractions = [0.5, 0.5]": "fractions must be three numbers",
        "fractions = [0.7, 0.2, 0.2]": "adding up to 1",
        "fractions = [0.0, 0.5, 0.5]": "train > 0",
        'fractions = [0.8, "x", 0.1]': "fractions must be three numbers",
        "fractions = [0.8, nan, 0.1]": "fractions must be three numbers",
        "seed = -1": "seed must be an integer >= 0",
        "seed = 1.5": "seed must be an integer >= 0",
        "split = 3": "split must be 'clip' or 'contiguous'",
    }
    for i, (line, needle) in enumerate(cases.items()):
        config = tmp_path / f"d{i}.toml"
        config.write_text(f"[data]\n{line}\n[fixed]\niterations = 2\n")
        with pytest.raises(ValueError, match=re.escape(needle)) as info:
            load_config(config)
        assert f"d{i}.toml: [data]" in str(info.value)


# ---------------------------------------------------------------- 5. one line, not a traceback
def test_a_bundle_onnx_runtime_cannot_load_is_one_line(tmp_path):
    import hashlib
    import shutil

    bundle = tmp_path / "bad_bundle"
    shutil.copytree(PRETRAINED, bundle)
    (bundle / "model.onnx").write_bytes(b"not a model")
    meta = json.loads((bundle / "bundle.json").read_text())
    meta["sha256"]["onnx"] = hashlib.sha256(b"not a model").hexdigest()
    (bundle / "bundle.json").write_text(json.dumps(meta))
    one_error_line(actnet("evaluate", bundle, "walk", "--seconds", "1"), "model.onnx", "ONNX Runtime cannot load it")


def test_remote_controller_errors_are_one_line(tmp_path):
    from actnet.serve.server import ServerOptions, ServerThread

    env = {k: v for k, v in os.environ.items() if k != "ACTNET_TOKEN"}
    with ServerThread(PRETRAINED, ServerOptions(port=0, token="sekrit")) as server:
        one_error_line(actnet("simulate", "walk", "--seconds", "1", "--controller", f"remote:{server.url}", env=env), "UNAUTHORIZED", "token missing", "$ACTNET_TOKEN")
        wrong = env | {"ACTNET_TOKEN": "guess"}
        one_error_line(actnet("simulate", "walk", "--seconds", "1", "--controller", f"remote:{server.url}", env=wrong), "token wrong")
        http = server.url.replace("ws://", "http://")
        one_error_line(actnet("simulate", "walk", "--seconds", "1", "--controller", f"remote:{http}", env=env), "not a WebSocket URL")
    one_error_line(actnet("simulate", "walk", "--controller", "remote:", env=env), "not a WebSocket URL")
    one_error_line(actnet("simulate", "walk", "--controller", f"remote:ws://127.0.0.1:{_free_port()}", env=env), "cannot connect to ws://127.0.0.1:")


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ports_seeds_and_plot_folders_are_checked(tmp_path, dataset):
    one_error_line(actnet("serve", "--port", "99999"), "'--port'")
    one_error_line(actnet("serve", "--port", "-1"), "'--port'")
    one_error_line(actnet("view", "x.rollout", "--port", "99999"), "'--port'")
    one_error_line(actnet("simulate", "walk", "--dome", "--seed", "-3"), "'--seed'")
    one_error_line(actnet("record", "walk", "--out", tmp_path / "x.parquet", "--seed", "-1"), "'--seed'")
    taken = tmp_path / "plots.png"
    taken.write_text("")
    one_error_line(actnet("data", "stats", dataset, "--plots", taken), "--plots", "plots.png")


# ---------------------------------------------------------------- 6. folders
def test_view_opens_the_rollouts_of_a_folder(tmp_path):
    runs = tmp_path / "runs"
    assert actnet("simulate", "idle", "wave", "--seconds", "1", "--out", runs).returncode == 0
    proc = subprocess.Popen(ACTNET + ["view", str(runs), "--no-browser", "--port", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = proc.stdout.readline().split()[-1]
        session = json.loads(urllib.request.urlopen(f"{url}api/session", timeout=10).read())
        assert sorted(r["name"] for r in session["rollouts"]) == ["idle.rollout", "wave.rollout"]
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(10)
    one_error_line(actnet("view", tmp_path, "--no-browser"), "without .rollout files")
    many = tmp_path / "many"
    assert actnet("simulate", "idle", "walk", "wave", "--mirror", "--seconds", "0.5", "--out", many).returncode == 0
    one_error_line(actnet("view", many, "--no-browser"), "6 rollouts", "at most 4")


def test_a_folder_as_dataset(dataset, tmp_path):
    assert find_dataset(dataset.parent) == dataset
    two = tmp_path / "two"
    two.mkdir()
    for name in ("a.parquet", "b.parquet"):
        (two / name).write_bytes(dataset.read_bytes())
    one_error_line(actnet("train", REPO / "configs" / "tiny.toml", "--data", two, "--out", tmp_path / "run"), "is a folder", "a.parquet, b.parquet")
    one_error_line(actnet("data", "stats", tmp_path / "run"), "dataset not found")


# ---------------------------------------------------------------- 7. no silent overwrite
def test_runs_of_the_same_name_get_their_own_files(tmp_path):
    bvh = REPO.parent / "shared" / "mocap" / "walk.bvh"
    clips = ["walk", str(bvh)] if bvh.is_file() else ["walk", "walk"]
    out, cmds = tmp_path / "out", tmp_path / "cmds"
    proc = actnet("simulate", *clips, "walk", "--seconds", "0.5", "--out", out, "--save-commands", cmds)
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in out.iterdir()) == ["walk-2.rollout", "walk-3.rollout", "walk.rollout"]
    assert sorted(p.name for p in cmds.iterdir()) == ["walk-2.csv", "walk-3.csv", "walk.csv"]
    assert "walk -> walk-2.rollout" in proc.stderr


def test_unique_names():
    from actnet.cli import unique_names

    assert unique_names(["a", "a", "a-2", "b"]) == ["a", "a-3", "a-2", "b"]
    assert unique_names(["x", "y"]) == ["x", "y"]


# ---------------------------------------------------------------- 9. values accepted silently
def test_latency_longer_than_the_clip_is_refused():
    one_error_line(actnet("simulate", "walk", "--seconds", "1", "--latency-steps", "1000"), "'--latency-steps'", "50 steps")
    one_error_line(actnet("evaluate", "walk", "--seconds", "1", "--latency-steps", "60"), "'--latency-steps'")


def test_seed_without_dome_warns():
    proc = actnet("simulate", "idle", "--seconds", "0.2", "--seed", "4")
    assert proc.returncode == 0 and "warning: --seed has no effect without --dome" in proc.stderr
    assert "warning" not in actnet("simulate", "idle", "--seconds", "0.2", "--seed", "4", "--dome").stderr


def test_an_unroll_that_got_worse_says_so(tmp_path):
    proc = actnet("unroll", "pretrained", "walk", "--no-mirror", "--iterations", "1", "--steps", "2", "--batch-size", "2", "--learning-rate", "1.0", "--out", tmp_path / "tuned")
    assert proc.returncode == 0, proc.stderr
    assert "warning: the unroll score got worse" in proc.stderr and "--iterations" in proc.stderr


# ---------------------------------------------------------------- 13. help and n/a
def test_units_help_and_evaluate_ratio_at_latency_zero():
    text = " ".join(actnet("simulate", "--help").stdout.split())
    assert "mm" in text and "inch" in text
    proc = actnet("evaluate", "walk", "--seconds", "1", "--no-mirror")
    assert proc.returncode == 0, proc.stderr
    network_row = next(ln for ln in proc.stdout.splitlines() if "network" in ln and "walk" in ln)
    assert network_row.rstrip(" │").endswith("n/a") and "n/a: the reference is exact" in proc.stdout


# ---------------------------------------------------------------- fuzz over numeric options
VALID_ARGS = {
    "simulate": ["walk"], "record": ["walk", "--out", "x.parquet"], "train": ["c.toml", "--data", "d.parquet", "--out", "o"],
    "evaluate": ["walk"], "serve": [], "serve-ray": [], "view": ["x.rollout"], "dagger": ["c.toml", "walk", "--data", "d.parquet", "--out", "o"],
    "unroll": ["pretrained", "walk", "--out", "o"], "demo": [], "ubii": [], "data import-csv": ["x.csv", "y.csv", "--out", "o.parquet"],
    "export-mjcf": ["out.xml"], "site": ["out"], "crossval": ["c.toml", "--data", "d.parquet", "--out", "o"], "train-jointed": ["out"], "distill-jointed": ["out"],
}  # fmt: skip
BAD = {float: ["abc", "nan", "inf", "-inf", "1e999", "-1e30"], int: ["abc", "1.5", "nan", "-10000000000"]}


def _commands(group=None, prefix: str = ""):
    """(name, click command) of every sub-command, nested groups included."""
    group = group or typer.main.get_command(app)
    for name, cmd in group.commands.items():
        if hasattr(cmd, "commands"):
            yield from _commands(cmd, f"{prefix}{name} ")
        else:
            yield f"{prefix}{name}", cmd


def _numeric_options():
    """(command, option flag, int or float) for every numeric option, from the signatures."""
    cases = []
    for name, cmd in _commands():
        hints = typing.get_type_hints(getattr(cmd.callback, "__wrapped__", cmd.callback))
        for param in cmd.params:
            kind = hints.get(param.name)
            kind = next((a for a in typing.get_args(kind) if a in (int, float)), kind)
            if kind in (int, float) and param.opts[0].startswith("--"):
                cases.append((name, param.opts[0], kind))
    return cases


NUMERIC = _numeric_options()


def test_every_command_with_numeric_options_is_fuzzed():
    """A new command's numeric options are fuzzed as soon as it has valid arguments here."""
    assert {c for c, _, _ in NUMERIC} <= set(VALID_ARGS), "give the new command valid arguments in VALID_ARGS"
    assert {"simulate", "record", "train", "evaluate", "serve", "view"} <= {c for c, _, _ in NUMERIC}
    assert len(NUMERIC) > 40


@pytest.mark.parametrize(("command", "option", "kind"), NUMERIC, ids=[f"{c}{o}" for c, o, _ in NUMERIC])
def test_bad_numeric_values_are_one_line_exit_2(command, option, kind, capsys, monkeypatch):
    group = typer.main.get_command(app)
    target = group
    for part in command.split():
        target = target.commands[part]
    monkeypatch.setattr(target, "callback", lambda *a, **k: pytest.fail(f"{command} {option}: a bad value reached the command"))
    for value in BAD[kind]:
        with pytest.raises(SystemExit) as exit_info:
            group.main([*command.split(), *VALID_ARGS[command], option, value], prog_name="actnet")
        err = capsys.readouterr().err
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert exit_info.value.code == 2, (option, value, err)
        assert len(lines) == 1 and lines[0].startswith("error: actnet ") and "Traceback" not in err, (option, value, err)
        assert re.search(re.escape(f"'{option}'"), lines[0]), (option, value, lines[0])
        if value.lstrip("-") in ("nan", "inf"):  # said as what it is, not as out of range
            assert "not a finite number" in lines[0], (option, value, lines[0])


def test_a_playback_folder_and_a_malformed_server_address_name_what_is_wrong(tmp_path):
    one_error_line(actnet("simulate", "walk", "--seconds", "0.2", "--controller", f"playback:{tmp_path}"), "is a folder", str(tmp_path))
    one_error_line(actnet("simulate", "walk", "--seconds", "0.2", "--controller", "remote:ws://[x]:8770"), "ws://[x]:8770")


def test_bvh_options_for_built_in_clips_alone_are_said_to_change_nothing():
    proc = actnet("simulate", "walk", "--seconds", "0.2", "--mapping", "cmu", "--up", "y", "--json")
    assert proc.returncode == 0, proc.stderr
    assert "--mapping, --up read BVH files; walk is a built-in clip, so they change nothing" in proc.stderr
    assert "change nothing" not in actnet("simulate", "walk", "--seconds", "0.2", "--json").stderr
