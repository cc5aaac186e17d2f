"""FBX and glTF / GLB input (actnet.motion.fbx, .gltf, .skeleton, .formats): files written by
Blender's exporters from the reference BVH clips (tests/data/formats, see its README) read back
as the BVH they came from, through the same presets and retargeting."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pygltflib
import pytest

from actnet.motion.bvh import read_bvh
from actnet.motion.formats import read_motion_file
from actnet.motion.library import resolve_clip_paths
from actnet.motion.retarget import load_motion, retarget
from actnet.motion.skeleton import SceneImportError

FORMATS = Path(__file__).parent / "data" / "formats"
MOCAP = Path(__file__).resolve().parents[2] / "shared" / "mocap"
FILES = sorted(p for p in FORMATS.iterdir() if p.suffix in (".fbx", ".glb"))


def _source(path: Path) -> Path:
    bvh = MOCAP / f"{path.stem}.bvh"
    if not bvh.is_file():
        pytest.skip(f"{bvh} not found (the reference mocap set lives in ../shared/mocap)")
    return bvh


def _bvh_cut(path: Path, frames: int):
    """The source BVH, first ``frames`` frames (what the fixture holds)."""
    bvh = read_bvh(_source(path))
    return dataclasses.replace(bvh, frames=bvh.frames[:frames])


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.name)
def test_joints_are_where_the_bvh_puts_them(path):
    """Every joint's world position, frame by frame, by name (file units and axes)."""
    read = read_motion_file(path)
    bvh = _bvh_cut(path, read.num_frames)
    assert read.frame_time == pytest.approx(bvh.frame_time, rel=1e-4)
    ours, _ = read.world_transforms()
    theirs, _ = bvh.world_transforms(None, retarget(bvh).meta["root_translation"])  # MASS: absolute
    assert set(read.names) == set(bvh.names)
    idx = [bvh.index(n) for n in read.names]
    scale = float(np.linalg.norm(theirs[0, 1:] - theirs[0, :1], axis=-1).max())  # the body's size
    np.testing.assert_allclose(ours, theirs[:, idx], atol=1e-5 * scale)


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.name)
def test_imported_clip_matches_its_bvh_within_a_millimetre(path):
    clip = load_motion(path)
    bvh = _bvh_cut(path, read_motion_file(path).num_frames)
    ref = retarget(bvh, name=path.stem)
    for key in ("preset", "units", "up", "skipped_first_frame", "mapping"):
        assert clip.meta[key] == ref.meta[key], key
    assert clip.meta["root_translation"] == "offset"  # the root's world position, OFFSET zero
    assert clip.meta["format"] == {".fbx": "FBX", ".glb": "glTF (binary)"}[path.suffix]
    assert clip.num_frames == ref.num_frames and clip.fps == pytest.approx(ref.fps, rel=1e-4)
    err = np.linalg.norm(clip.positions - ref.positions, axis=-1)
    assert err.max() <= 1e-3, f"{path.name}: {1000 * err.max():.3f} mm"


def test_gltf_text_file_with_embedded_buffers(tmp_path):
    glb = FORMATS / "walk.glb"
    gltf = pygltflib.GLTF2().load(str(glb))
    gltf.convert_buffers(pygltflib.BufferFormat.DATAURI)
    text = tmp_path / "walk.gltf"
    gltf.save_json(str(text))
    a, b = load_motion(text), load_motion(glb)
    assert a.meta["format"] == "glTF"
    np.testing.assert_allclose(a.positions, b.positions, atol=1e-9)


def test_folders_list_every_format(tmp_path):
    assert resolve_clip_paths(str(FORMATS)) == FILES
    (tmp_path / "notes.txt").write_text("not motion")
    with pytest.raises(ValueError, match=r"holds no motion files \(\.bvh, \.fbx, \.glb, \.gltf\)"):
        resolve_clip_paths(str(tmp_path))


@pytest.mark.parametrize("suffix", [".fbx", ".glb", ".gltf"])
def test_unreadable_files_name_the_file(tmp_path, suffix):
    bad = tmp_path / f"broken{suffix}"
    bad.write_bytes(b"\x00\x01 this is not a scene file")
    with pytest.raises(SceneImportError, match="broken"):
        load_motion(bad)


def test_gltf_without_animation_is_refused(tmp_path):
    gltf = pygltflib.GLTF2().load(str(FORMATS / "walk.glb"))
    gltf.animations = []
    still = tmp_path / "still.glb"
    gltf.save_binary(str(still))
    with pytest.raises(SceneImportError, match="still.glb: the file holds no animation"):
        load_motion(still)


def _actnet(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "actnet.cli", *args], capture_output=True, text=True, timeout=300)


def test_simulate_reads_fbx_and_reports_the_retargeting(tmp_path):
    res = _actnet("simulate", str(FORMATS / "walk.fbx"), "--json")
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout.splitlines()[-1])
    fidelity = summary["retarget"]
    assert set(fidelity["residual_mm"]["mean"]) >= {"Hips", "Head", "LeftHand"}
    assert 0 <= fidelity["distance_error_mm"]["median"] <= fidelity["distance_error_mm"]["p99"] <= fidelity["distance_error_mm"]["max"]
    assert not summary["diverged"]


def test_clips_fidelity_table_and_bad_file(tmp_path):
    res = _actnet("clips", "--fidelity", str(FORMATS / "02_01.glb"), "02_01")
    assert res.returncode == 0, res.stderr
    assert "02_01.glb" in res.stdout and "glTF (binary)" in res.stdout and "cmu" in res.stdout
    bad = tmp_path / "broken.fbx"
    bad.write_bytes(b"garbage")
    res = _actnet("simulate", str(bad))
    assert res.returncode == 2 and "broken.fbx: not a readable FBX file" in res.stderr
    assert "Traceback" not in res.stderr


def test_record_and_evaluate_take_scene_files(tmp_path):
    data = tmp_path / "formats.parquet"
    res = _actnet("record", str(FORMATS / "walk.glb"), str(FORMATS / "02_01.fbx"), "--out", str(data))
    assert res.returncode == 0, res.stderr
    import pyarrow.parquet as pq

    clips = set(pq.read_table(data, columns=["clip"]).column("clip").to_pylist())
    assert {"walk", "02_01"} <= {c.split(" ")[0] for c in clips}
    res = _actnet("evaluate", str(FORMATS / "walk.fbx"), "--json")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout.splitlines()[-1])["clip"].startswith("walk")


def _edited_glb(tmp_path, name: str, edit) -> Path:
    gltf = pygltflib.GLTF2().load(str(FORMATS / "walk.glb"))
    edit(gltf)
    out = tmp_path / name
    gltf.save_binary(str(out))
    return out


def _joint(gltf, name: str) -> int:
    return next(i for i, n in enumerate(gltf.nodes) if n.name == name)


def test_what_the_reader_cannot_follow_is_refused(tmp_path):
    def scaled(g):
        g.nodes[_joint(g, "Character1_LeftArm")].scale = [2.0, 2.0, 2.0]

    with pytest.raises(SceneImportError, match="scaled.glb: skeleton node 'Character1_LeftArm' has scale"):
        load_motion(_edited_glb(tmp_path, "scaled.glb", scaled))

    def parent_moves(g):
        hips = _joint(g, "Character1_Hips")
        parent = next(i for i, n in enumerate(g.nodes) if hips in (n.children or []))
        channel = next(c for c in g.animations[0].channels if c.target.node == hips and c.target.path == "translation")
        g.animations[0].channels.append(pygltflib.AnimationChannel(sampler=channel.sampler, target=pygltflib.AnimationChannelTarget(node=parent, path="translation")))

    with pytest.raises(SceneImportError, match="above the skeleton is animated"):
        load_motion(_edited_glb(tmp_path, "moving_parent.glb", parent_moves))
    with pytest.raises(ValueError, match="'absolute' is for BVH files"):
        load_motion(FORMATS / "walk.glb", root_translation="absolute")
