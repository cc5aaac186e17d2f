"""BVH retargeting onto the 16-bone rig (actnet.motion.retarget), on the real developer clips
in ../shared/mocap (skipped where absent) and on the clips bundled with the package."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import pytest

from actnet import transforms as tf
from actnet.motion.bvh import bundled_clip_paths, parse_bvh, read_bvh
from actnet.motion.retarget import load_bvh
from actnet.motion.clip import MotionClip
from actnet.motion.retarget import CMU_UNIT_M, MappingError, PRESETS, detect_preset, retarget, source_positions
from actnet.rig import BONE_INDEX, BONES, CHAIN_CHILD, MIRROR

MOCAP = Path(__file__).resolve().parents[2] / "shared" / "mocap"

#: file -> (preset, units, up, root_translation, skipped first frame, frame time), from SOURCES.md.
EXPECTED = {
    **{f: ("cc3", "cm", "y", "offset", False, 0.016667) for f in
       ("002_01", "002_04", "002_05", "002_09", "005_02", "005_12", "006_02", "006_10", "007_01")},
    "007_04": ("cc3", "cm", "y", "offset", True, 0.016667),
    "01_01": ("cmu", "cmu", "y", "offset", True, 0.0083333),
    "02_01": ("cmu", "cmu", "y", "offset", True, 0.0083333),
    "131_01": ("cmu131", "cmu", "y", "offset", False, 0.0083333),
    "131_03": ("cmu131", "cmu", "y", "offset", False, 0.0083333),
    **{f: ("humanik", "cm", "y", "absolute", False, 0.00833333) for f in ("dance", "kick", "walk")},
}  # fmt: skip

ARMS = [BONE_INDEX[f"{s}{b}"] for s in ("Left", "Right") for b in ("Arm", "ForeArm")]
LEGS = [BONE_INDEX[f"{s}{b}"] for s in ("Left", "Right") for b in ("UpLeg", "Leg")]
HANDS = [BONE_INDEX["LeftHand"], BONE_INDEX["RightHand"]]
FEET = [BONE_INDEX["LeftFoot"], BONE_INDEX["RightFoot"]]


def _mocap(stem: str) -> Path:
    path = MOCAP / f"{stem}.bvh"
    if not path.is_file():
        pytest.skip(f"real mocap clip {path} not found (the developer set lives in ../shared/mocap)")
    return path


def _bundled(stem: str) -> Path:
    return next(p for p in bundled_clip_paths() if p.stem == stem)


@functools.lru_cache(maxsize=None)
def _load(path: Path, **options) -> MotionClip:
    return load_bvh(path, **options)


def _segment_directions(clip: MotionClip) -> np.ndarray:
    """``(T, 16, 3)`` world direction of each bone's segment."""
    d = tf.normalize(clip.rig.segment_ends)
    return tf.quat_rotate(clip.rotations, np.broadcast_to(d, clip.rotations.shape[:-1] + (3,)))


def _without_heading(q: np.ndarray) -> np.ndarray:
    """Rotations ``(16, 4)`` of one frame with the Hips' heading (yaw) removed."""
    fwd = tf.quat_rotate(q[0], np.array([1.0, 0.0, 0.0]))
    return tf.quat_mul(tf.axis_angle_quat("Z", -np.arctan2(fwd[1], fwd[0])), q)


# ---------------------------------------------------------------------- every real clip
@pytest.mark.parametrize("stem", sorted(EXPECTED))
def test_real_clip_imports(stem):
    path = _mocap(stem)
    clip = _load(path)
    preset, units, up, root, skipped, frame_time = EXPECTED[stem]
    m = clip.meta
    assert (m["preset"], m["units"], m["up"], m["root_translation"], m["skipped_first_frame"]) == (preset, units, up, root, skipped)
    assert clip.fps == pytest.approx(1.0 / frame_time, rel=1e-12)
    assert clip.num_frames == m["source_frames"] - int(skipped)
    assert 1.4 < clip.rig.height < 2.1
    pos = clip.positions
    # Feet on the source's floor (z = 0): the lowest ankle over the clip is 2-20 cm up.
    assert 0.02 < pos[:, FEET, 2].min() < 0.20
    # Upright at the (possibly skipped-to) first frame.
    assert pos[0, BONE_INDEX["Head"], 2] - pos[0, 0, 2] > 0.3
    assert 0.6 < pos[:, 0, 2].mean() < 1.3
    np.testing.assert_allclose(np.linalg.norm(clip.rotations, axis=-1), 1.0, atol=1e-12)
    assert clip.rig.joint_gaps(pos, clip.rotations).max() < 1e-9
    # The rig's forward kinematics follows the source skeleton's joints closely.
    err = np.linalg.norm(pos - source_positions(read_bvh(path), m), axis=-1)
    assert err.mean() < 0.02 and err.max() < 0.08


def test_every_developer_clip_is_listed():
    if not MOCAP.is_dir():
        pytest.skip(f"{MOCAP} not found")
    assert {p.stem for p in MOCAP.glob("*.bvh")} == set(EXPECTED)


def test_long_clip_imports_whole():
    path = _mocap("01_01")  # 23 s at 120 fps, 2752 frames
    clip = load_bvh(path)
    assert clip.num_frames >= 2750 and np.isfinite(clip.positions).all()


@pytest.mark.parametrize("stem", sorted(EXPECTED))
def test_knees_bend_backward_and_elbows_forward(stem):
    """Twist sanity for every convention (CMU-131 rests with its arms down, CC3 with every limb
    pointing up): in the canonical upper-limb frames the lower limb bends the anatomical way."""
    clip = _load(_mocap(stem))
    for bone, sign in [(b, -1.0) for b in (10, 13)] + [(b, 1.0) for b in (4, 7)]:
        child = CHAIN_CHILD[bone]
        lower = _segment_directions(clip)[:, child]
        local = tf.quat_rotate(tf.quat_conj(clip.rotations[:, bone]), lower)
        e = tf.normalize(clip.rig.segment_ends[bone])
        bend = (local - (local @ e)[:, None] * e).mean(axis=0)
        assert sign * bend[0] > 0.2, (BONES[bone], bend)
        assert abs(bend[1]) < 0.1, (BONES[bone], bend)


# ---------------------------------------------------------------------- bundled clips
@pytest.mark.parametrize("stem", ["02_01", "131_01"])
def test_bundled_clip_imports(stem):
    clip = _load(_bundled(stem))
    assert clip.name == stem and clip.fps == pytest.approx(120.0, rel=1e-5)
    assert clip.meta["preset"] == {"02_01": "cmu", "131_01": "cmu131"}[stem]
    assert 1.4 < clip.rig.height < 2.1
    assert clip.rig.joint_gaps(clip.positions, clip.rotations).max() < 1e-9


def test_t_pose_frame_is_near_identity():
    """CMU-MB frame 0 is cgspeed's T-pose: all channels zero except the legs (straightened from
    the rest pose's 20-degree splay), the arms (8 degrees down) and the neck (16 degrees of
    pitch). Canonical rotations there are identity up to heading and those known deltas; the
    Spine and Chest may bend a few degrees more, as the position fit places the head and
    shoulders of a frame whose neck and clavicles differ from the clip's average."""
    clip = _load(_bundled("02_01"), skip_first_frame=False)
    assert clip.num_frames == 344 and not clip.meta["skipped_first_frame"]
    q = _without_heading(clip.rotations[0])
    ang = np.degrees(tf.quat_angle(q))
    rv = np.degrees(tf.quat_to_rotvec(q))
    for b in [0, *LEGS, *FEET]:
        assert ang[b] < 3.0, (BONES[b], ang[b])
    assert ang[BONE_INDEX["Spine"]] < 8.0
    assert ang[BONE_INDEX["Chest"]] < 6.0  # the neck's pose swings the Chest -> Head segment
    for b in (4, 5, 6):
        assert rv[b, 0] == pytest.approx(-8.0, abs=1.0) and ang[b] == pytest.approx(8.0, abs=1.5)
        assert rv[MIRROR[b], 0] == pytest.approx(8.0, abs=1.0) and ang[MIRROR[b]] == pytest.approx(8.0, abs=1.5)
    assert rv[BONE_INDEX["Head"], 1] == pytest.approx(16.0, abs=2.5)


# ---------------------------------------------------------------------- the same trial, two skeletons
def _align_in_time_and_heading(a: MotionClip, b: MotionClip, max_shift: int = 30):
    """Best frame offset and one global yaw mapping ``a``'s segment directions onto ``b``'s."""
    da, db = _segment_directions(a), _segment_directions(b)
    best = None
    for off in range(-max_shift, max_shift + 1):
        ia = np.arange(len(da))
        ib = ia + off
        ok = (ib >= 0) & (ib < len(db))
        ia, ib = ia[ok], ib[ok]
        x, y = da[ia], db[ib]
        yaw = np.arctan2(np.sum(x[..., 0] * y[..., 1] - x[..., 1] * y[..., 0]), np.sum(x[..., 0] * y[..., 0] + x[..., 1] * y[..., 1]))
        qz = tf.axis_angle_quat("Z", yaw)
        ang = np.degrees(np.arccos(np.clip(np.sum(tf.quat_rotate(qz, x) * y, axis=-1), -1.0, 1.0)))
        if best is None or ang.mean() < best[0].mean():
            full = np.degrees(tf.quat_between(tf.quat_mul(qz, a.rotations[ia]), b.rotations[ib]))
            best = (ang, full, off)
    return best


def test_cmu_mb_and_cc3_agree_on_the_same_trial():
    """02_01.bvh (CMU-MB, 120 fps) and 002_01.bvh (CC3, 60 fps) are both CMU trial 02_01.

    Measured at 60 Hz (best frame offset -1, yaw -0.2 deg), mean / max degrees. Segment
    directions: Arm/ForeArm/UpLeg/Leg 0.6-2.0 / 1.2-3.5, Head 2.8 / 3.4, Chest 3.5 / 6.6, Hands
    8.3-10.6 / 11.8-13.7, Feet 7.5-9.9 / 10.8-13.6. Whole rotations: Hips 2.9 / 3.6, Spine
    2.5 / 3.0, Head 2.9 / 3.5, limbs 1.4-2.1 / 3.0-5.9, Hands 8.6-11.2 / 12.1-13.9, Feet
    7.4-9.6 / 9.7-12.6, Chest 7.8 / 12.4 (a constant pitch between the two conversions' chest
    frames, not checked). The Hips and Spine *segments* differ by a constant 20 and 11 degrees:
    CMU-MB puts its first spine joints almost straight above the hips, CC3's Waist/Spine01
    lean forward; their bone frames agree (the whole-rotation numbers)."""
    a = _load(_mocap("02_01")).resample(1 / 60)
    b = _load(_mocap("002_01")).resample(1 / 60)
    seg, full, _ = _align_in_time_and_heading(a, b)
    limits = {**{k: (3.0, 5.0) for k in ARMS + LEGS}, 3: (4.0, 5.0), 2: (5.0, 9.0),
              **{k: (13.0, 16.0) for k in HANDS}, **{k: (12.0, 15.0) for k in FEET}}  # fmt: skip
    for k, (mean, peak) in limits.items():
        assert seg[:, k].mean() < mean and seg[:, k].max() < peak, (BONES[k], seg[:, k].mean(), seg[:, k].max())
    limits = {**{k: (4.0, 7.0) for k in [0, 1, 3, *ARMS, *LEGS]}, **{k: (13.0, 16.0) for k in HANDS},
              **{k: (11.0, 15.0) for k in FEET}}  # fmt: skip
    for k, (mean, peak) in limits.items():
        assert full[:, k].mean() < mean and full[:, k].max() < peak, (BONES[k], full[:, k].mean(), full[:, k].max())


# ---------------------------------------------------------------------- options
def test_up_axis_z_gives_the_same_motion_turned():
    """The bundled CMU clip under an extra root turned +90 degrees about x is a z-up file (and
    has position channels on a non-root joint): same motion, turned 90 degrees about z."""
    text = _bundled("02_01").read_text()
    head, motion = text.split("MOTION", 1)
    head = head.replace("ROOT Hips", "ROOT Turn\n{\nOFFSET 0 0 0\nCHANNELS 3 Xrotation Yrotation Zrotation\nJOINT Hips", 1) + "}\n"
    lines = motion.strip().split("\n")
    rows = [f"90 0 0 {ln}" for ln in lines[2:]]
    zup = parse_bvh(head + "MOTION\n" + "\n".join(lines[:2] + rows) + "\n", "02_01_zup.bvh")
    turned = retarget(zup)
    plain = _load(_bundled("02_01"))
    assert turned.meta["up"] == "z" and turned.meta["preset"] == "cmu"
    qz = tf.axis_angle_quat("Z", np.pi / 2)
    np.testing.assert_allclose(tf.quat_rotate(qz, turned.root_positions), plain.root_positions, atol=1e-9)
    assert np.degrees(tf.quat_between(tf.quat_mul(qz, turned.rotations), plain.rotations)).max() < 1e-5
    assert turned.rig == plain.rig


def test_overrides():
    path = _bundled("02_01")
    auto = _load(path)
    scaled = load_bvh(path, units=CMU_UNIT_M, up="y", root_translation="offset", skip_first_frame=True)
    np.testing.assert_allclose(scaled.rotations, auto.rotations)
    assert scaled.meta["units"] == f"{CMU_UNIT_M:g} m"
    assert load_bvh(path, units="0.056444").meta["metres_per_unit"] == CMU_UNIT_M
    with pytest.raises(ValueError, match="units"):
        load_bvh(path, units="furlong")
    with pytest.raises(ValueError, match=r"units 1e\+300 m per unit make the ankle-to-head path"):
        load_bvh(path, units="1e300")  # a mistyped scale: one clear error, no overflow
    with pytest.raises(ValueError, match="up"):
        load_bvh(path, up="x")
    with pytest.raises(ValueError, match="skip_first_frame"):
        load_bvh(path, skip_first_frame="no")


def test_root_translation_override():
    path = _mocap("dance")
    absolute = _load(path)
    offset = load_bvh(path, root_translation="offset")
    assert offset.meta["root_translation"] == "offset"
    root_offset_m = read_bvh(path).offsets[0] * 0.01  # (x, y up, z) in cm
    lift = offset.root_positions[:, 2] - absolute.root_positions[:, 2]
    np.testing.assert_allclose(lift, root_offset_m[1], atol=1e-9)


# ---------------------------------------------------------------------- mappings
def test_presets_detected_from_names():
    assert detect_preset(read_bvh(_bundled("02_01"))) == "cmu"
    assert detect_preset(read_bvh(_bundled("131_01"))) == "cmu131"
    for preset in PRESETS.values():
        assert set(preset.bones) == set(BONES)


def _renamed(text: str, rename) -> str:
    head, motion = text.split("MOTION", 1)
    out = []
    for ln in head.split("\n"):
        parts = ln.split()
        if len(parts) == 2 and parts[0] in ("ROOT", "JOINT"):
            ln = ln.replace(parts[1], rename(parts[1]))
        out.append(ln)
    return "\n".join(out) + "MOTION" + motion


@pytest.mark.parametrize("prefix,preset", [("mixamorig:", "mixamo"), ("Character1_", "humanik")])
def test_prefixed_names(prefix, preset):
    """Mixamo (``mixamorig:``) and HumanIK (``Character1_``) style names of a CMU-MB skeleton."""
    text = _bundled("02_01").read_text()
    clip = retarget(parse_bvh(_renamed(text, lambda n: prefix + n)), mapping=preset)
    plain = _load(_bundled("02_01"))
    assert clip.meta["preset"] == preset and clip.meta["mapping"]["Chest"] == prefix + "Spine1"
    np.testing.assert_allclose(clip.rotations, plain.rotations, atol=1e-12)
    auto = retarget(parse_bvh(_renamed(text, lambda n: prefix + n)))
    np.testing.assert_allclose(auto.rotations, plain.rotations, atol=1e-12)


def test_unmappable_file_names_missing_bones_and_joints():
    text = """HIERARCHY
ROOT pelvis
{ OFFSET 0 0 0 CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT torso { OFFSET 0 10 0 CHANNELS 3 Zrotation Yrotation Xrotation End Site { OFFSET 0 10 0 } }
}
MOTION
Frames: 1
Frame Time: 0.01
0 0 0 0 0 0 0 0 0
"""
    with pytest.raises(MappingError) as info:
        retarget(parse_bvh(text, "odd.bvh"))
    msg = str(info.value)
    assert msg.startswith("odd.bvh") and "missing rig bone(s)" in msg
    assert "LeftForeArm" in msg and "Head" in msg and "['pelvis', 'torso']" in msg


def test_wrong_preset_names_missing_bones():
    with pytest.raises(MappingError, match=r"preset 'cc3' is missing rig bone\(s\) Hips \(CC_Base_Hip\)"):
        load_bvh(_bundled("02_01"), mapping="cc3")


CMU_MAP = {
    "Hips": "Hips", "Spine": "Spine", "Chest": "Spine1", "Head": "Head",
    **{f"{s}{b}": f"{s}{b}" for s in ("Left", "Right") for b in ("Arm", "ForeArm", "Hand", "UpLeg", "Leg", "Foot")},
}  # fmt: skip


def test_user_mapping_file(tmp_path):
    path = tmp_path / "mapping.json"
    path.write_text(json.dumps(CMU_MAP))
    clip = load_bvh(_bundled("02_01"), mapping=path)
    plain = _load(_bundled("02_01"))
    assert clip.meta["preset"] == "user" and clip.meta["tips"] == plain.meta["tips"]
    np.testing.assert_allclose(clip.rotations, plain.rotations, atol=1e-12)
    assert clip.rig == plain.rig


def test_user_mapping_errors(tmp_path):
    bvh = read_bvh(_bundled("02_01"))
    partial = {k: v for k, v in CMU_MAP.items() if k != "LeftFoot"}
    with pytest.raises(MappingError, match=r"missing rig bone\(s\) \['LeftFoot'\]") as info:
        retarget(bvh, mapping=partial)
    assert "'LeftToeBase'" in str(info.value)  # the file's joints are listed
    with pytest.raises(MappingError, match="joints not in the file {'Head': 'Skull'}"):
        retarget(bvh, mapping={**CMU_MAP, "Head": "Skull"})
    with pytest.raises(MappingError, match="unknown keys \\['Tail'\\]"):
        retarget(bvh, mapping={**CMU_MAP, "Tail": "Hips"})
    with pytest.raises(MappingError, match="JSON file"):
        retarget(bvh, mapping=str(tmp_path / "absent.json"))


# ---------------------------------------------------------------------- mirroring
def test_mirror_of_bvh_clip_is_valid():
    clip = _load(_bundled("131_01"))
    m = clip.mirror()
    # The rig keeps the capture's own left/right lengths, so the mirror plays on the mirrored rig.
    assert m.mirrored and m.rig == clip.rig.mirrored() and m.rig != clip.rig
    assert m.mirror().rig == clip.rig
    assert m.rig.joint_gaps(m.positions, m.rotations).max() < 1e-9
    np.testing.assert_allclose(m.positions, clip.positions[:, list(MIRROR)] * np.array([1.0, -1.0, 1.0]), atol=1e-9)
    back = m.mirror()
    np.testing.assert_allclose(back.rotations, clip.rotations, atol=1e-12)
    np.testing.assert_allclose(back.root_positions, clip.root_positions, atol=1e-12)
