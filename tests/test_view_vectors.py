"""Test vectors for the rollout format, shared by the Python writer/reader and the viewer's
TypeScript decoder (web/test/*.test.ts): the same bytes are decoded in both languages.

``tests/data/tiny.rollout`` is a real (tiny) run written by :func:`write_rollout`;
``tests/data/tiny_dome.rollout`` is the same run with a future field (``box_qpos``, (7,) per
frame, inserted before ``pos_err``) and a header ``dome.box_size``, to check that readers look
fields up by name. ``tests/data/tiny.expected.json`` holds the decoded values and, for a few
corruptions of the bytes, a phrase both readers' error messages contain.

Regenerate (after a deliberate format change) with ``.venv/bin/python tests/test_view_vectors.py``.
"""

from __future__ import annotations

import json
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from actnet.control.analytic import AnalyticController
from actnet.sim.loop import run  # noqa: E402
from actnet.sim.metrics import compute_metrics, summarize  # noqa: E402
from actnet.sim.rollout import MAGIC, frame_dtype, read_rollout, write_rollout  # noqa: E402

from conftest import synthetic_clip  # noqa: E402

DATA = Path(__file__).resolve().parent / "data"
TINY, DOME, EXPECTED = DATA / "tiny.rollout", DATA / "tiny_dome.rollout", DATA / "tiny.expected.json"
#: Summary keys that depend on the wall clock; fixed to 0 in the vectors.
_CLOCK_KEYS = ("steps_per_second", "realtime_factor")
_SAMPLE_FRAMES = (0, 1, 3, -1)

#: Corruptions of tiny.rollout and a phrase the error message must contain (both languages).
CORRUPTIONS = [
    {"name": "short", "recipe": {"keep": 10}, "phrase": "too short"},
    {"name": "magic", "recipe": {"set": [0, [78, 79, 84]]}, "phrase": "not a rollout file"},
    {"name": "version", "recipe": {"set": [8, [99, 0, 0, 0]]}, "phrase": "version 99"},
    {"name": "header_length", "recipe": {"set": [12, [255, 255, 255, 0]]}, "phrase": "runs past the end"},
    {"name": "header_json", "recipe": {"set": [16, [123] * 20]}, "phrase": "corrupt header"},
    {"name": "truncated", "recipe": {"keep": -100}, "phrase": "truncated or corrupt"},
    {"name": "extra_bytes", "recipe": {"append": 12}, "phrase": "truncated or corrupt"},
]


def _tiny_run():
    clip = synthetic_clip(seconds=0.12)  # 6 frames of 50 Hz motion -> 6 steps, 7 rollout frames
    offset = np.zeros((16, 3))
    offset[6] = [0.0, 0.2, 0.0]  # LeftHand off by 20 cm: a broken body at the start
    traj = run(clip, AnalyticController(0.5), latency_steps=1, initial_offset=offset)
    metrics = compute_metrics(traj, clip.rig)
    summary = summarize(traj, metrics)
    summary.update({k: 0.0 for k in _CLOCK_KEYS})
    return traj, metrics, clip.rig, summary


def _dome_variant(src: Path, dst: Path) -> None:
    """``src`` with a ``box_qpos`` field before ``pos_err`` and a ``dome`` header entry."""
    r = read_rollout(src)
    header = dict(r.header)
    fields = list(header["fields"])
    at = [f["name"] for f in fields].index("pos_err")
    fields.insert(at, {"name": "box_qpos", "shape": [7], "unit": "m, wxyz"})
    header["fields"] = fields
    header["dome"] = {"box_size": 0.15, "radius": 1.5}
    frames = np.zeros(len(r.frames), dtype=frame_dtype(fields))
    for name in r.frames.dtype.names:
        frames[name] = r.frames[name]
    n = len(frames)
    frames["box_qpos"] = [0.0, 0.0, -100.0, 1.0, 0.0, 0.0, 0.0]  # parked
    for i in range(2, n):  # a box flying toward the body from frame 2
        angle = 0.3 * i
        frames["box_qpos"][i] = [1.2 - 0.1 * i, 0.2, 1.0, np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)]
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-(16 + len(text)) % 8)
    dst.write_bytes(struct.pack("<8sII", MAGIC, 1, len(text)) + text + frames.tobytes())


def _expected(path: Path) -> dict:
    r = read_rollout(path)
    n = len(r.frames)
    fields = r.header["fields"]
    frames = {str(i % n): {f["name"]: np.asarray(r.frames[f["name"]][i], dtype=np.float64).ravel().tolist() for f in fields} for i in _SAMPLE_FRAMES}
    return {
        "size": path.stat().st_size,
        "num_frames": n,
        "dt": r.header["dt"],
        "floats_per_frame": sum(int(np.prod(f["shape"])) for f in fields),
        "fields": [f["name"] for f in fields],
        "header": {k: r.header.get(k) for k in ("clip", "controller", "latency_steps", "break_threshold_m", "bones", "dome")},
        "segment_ends": r.header["rig"]["segment_ends"],
        "frames": frames,
        "max_pos_err": r.frames["pos_err"].astype(np.float64).max(axis=1).tolist(),
        "max_gap": r.frames["gap"].astype(np.float64).max(axis=1).tolist(),
    }


def write_vectors(folder: Path = DATA) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    traj, metrics, rig, summary = _tiny_run()
    tiny = write_rollout(folder / TINY.name, traj, metrics, rig, summary)
    _dome_variant(tiny, folder / DOME.name)
    expected = {
        "about": "Decoded values of the rollout test vectors; written by tests/test_view_vectors.py, read by web/test/*.test.ts",
        "files": {p.name: _expected(p) for p in (tiny, folder / DOME.name)},
        "corruptions": CORRUPTIONS,
    }
    (folder / EXPECTED.name).write_text(json.dumps(expected, indent=1) + "\n")


def corrupt(raw: bytes, recipe: dict) -> bytes:
    if "keep" in recipe:
        return raw[: recipe["keep"]]
    if "append" in recipe:
        return raw + bytes(recipe["append"])
    at, values = recipe["set"]
    return raw[:at] + bytes(values) + raw[at + len(values) :]


# ---------------------------------------------------------------------------------- tests
def test_vectors_exist_and_python_reads_them():
    expected = json.loads(EXPECTED.read_text())
    for name, exp in expected["files"].items():
        r = read_rollout(DATA / name)
        assert len(r) == exp["num_frames"] and (DATA / name).stat().st_size == exp["size"]
        assert [f["name"] for f in r.header["fields"]] == exp["fields"]
        for i, values in exp["frames"].items():
            for field, flat in values.items():
                assert np.array_equal(np.asarray(r.frames[field][int(i)], dtype=np.float64).ravel(), flat), (name, i, field)
    # The run is small but not trivial: errors and a broken body at the start.
    tiny = expected["files"]["tiny.rollout"]
    assert tiny["num_frames"] == 7 and max(tiny["max_gap"]) > 0.05 and max(tiny["max_pos_err"]) > 0


def test_vectors_match_what_the_writer_writes_now(tmp_path):
    """If this fails the writer changed: regenerate the vectors (see the module docstring) so
    the TypeScript decoder is tested against the new bytes."""
    write_vectors(tmp_path)
    for name in (TINY.name, DOME.name):
        new, old = read_rollout(tmp_path / name), read_rollout(DATA / name)
        assert new.header["fields"] == old.header["fields"], f"{name}: the frame layout changed; regenerate the vectors"
        assert {k: v for k, v in new.header.items() if k != "summary"} == {k: v for k, v in old.header.items() if k != "summary"}
        for field in new.frames.dtype.names:
            assert np.allclose(new.frames[field], old.frames[field], atol=1e-5), f"{name}: {field} changed; regenerate the vectors"


@pytest.mark.parametrize("case", CORRUPTIONS, ids=[c["name"] for c in CORRUPTIONS])
def test_corruptions_give_the_documented_errors(case, tmp_path):
    path = tmp_path / f"{case['name']}.rollout"
    path.write_bytes(corrupt(TINY.read_bytes(), case["recipe"]))
    with pytest.raises(ValueError, match=case["phrase"]):
        read_rollout(path)


if __name__ == "__main__":
    write_vectors()
    print(f"wrote {TINY}, {DOME}, {EXPECTED}")
