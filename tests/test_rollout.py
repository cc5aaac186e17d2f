import json
import struct

import numpy as np
import pytest

from actnet.control.analytic import AnalyticController
from actnet.sim.loop import run
from actnet.sim.metrics import compute_metrics, summarize
from actnet.sim.rollout import MAGIC, read_rollout, write_rollout

from conftest import synthetic_clip


@pytest.fixture
def written(tmp_path):
    clip = synthetic_clip(seconds=2.0)
    traj = run(clip, AnalyticController(0.5), latency_steps=1)
    metrics = compute_metrics(traj, clip.rig)
    path = write_rollout(tmp_path / "run.rollout", traj, metrics, clip.rig, summarize(traj, metrics))
    return path, clip, traj, metrics


def test_round_trip(written):
    path, clip, traj, metrics = written
    r = read_rollout(path)
    assert len(r) == traj.num_steps + 1
    assert r.header["bones"][0] == "Hips" and r.dt == pytest.approx(0.02)
    assert r.rig == clip.rig
    assert np.allclose(r.frames["follower_pos"], traj.pos, atol=1e-6)
    assert np.allclose(r.frames["groundtruth_quat"][:-1], traj.target_quat, atol=1e-6)
    assert np.allclose(r.frames["pos_err"][1:], metrics.pos_err, atol=1e-6)
    assert np.allclose(r.frames["gap"][1:], metrics.gap, atol=1e-6)
    assert r.frames["time"][-1] == pytest.approx(traj.num_steps * 0.02)
    assert r.header["summary"]["clip"] == "synthetic"


def test_layout_is_as_documented(written):
    path = written[0]
    raw = path.read_bytes()
    magic, version, hlen = struct.unpack("<8sII", raw[:16])
    assert magic == MAGIC and version == 1
    assert (16 + hlen) % 8 == 0
    header = json.loads(raw[16 : 16 + hlen])
    floats_per_frame = sum(int(np.prod(f["shape"])) for f in header["fields"])
    assert len(raw) == 16 + hlen + 4 * floats_per_frame * header["num_frames"]
    first = np.frombuffer(raw, "<f4", count=floats_per_frame, offset=16 + hlen)
    assert first[0] == 0.0  # time of frame 0


def test_corrupt_files_give_clear_errors(written, tmp_path):
    path = written[0]
    raw = path.read_bytes()
    cases = {
        "short.rollout": (raw[:10], "too short"),
        "magic.rollout": (b"NOTROLL\0" + raw[8:], "not a rollout file"),
        "trunc.rollout": (raw[:-100], "truncated or corrupt"),
        "version.rollout": (raw[:8] + struct.pack("<I", 99) + raw[12:], "version 99"),
        "header.rollout": (raw[:16] + b"{" * 20 + raw[36:], "corrupt header"),
    }
    for name, (data, message) in cases.items():
        p = tmp_path / name
        p.write_bytes(data)
        with pytest.raises(ValueError, match=message):
            read_rollout(p)
    with pytest.raises(FileNotFoundError):
        read_rollout(tmp_path / "none.rollout")


def test_failed_write_leaves_nothing(tmp_path):
    from actnet.io import atomic_path

    target = tmp_path / "sub" / "x.rollout"
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("disk full")
    assert not target.exists()
    assert list(target.parent.iterdir()) == []
    with atomic_path(target) as tmp:
        tmp.write_bytes(b"whole")
    assert target.read_bytes() == b"whole"
