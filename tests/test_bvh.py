"""BVH parser and BVH forward kinematics (actnet.motion.bvh), on small hand-written files."""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from actnet.motion.bvh import BvhParseError, bundled_clip_paths, parse_bvh, read_bvh

# A root with 6 channels (rotations ZXY), a chest with ZYX and an End Site, and a leg whose
# 6 channels put position channels on a non-root joint (rotations XYZ).
TINY = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Chest
  {
    OFFSET 0 10 0
    CHANNELS 3 Zrotation Yrotation Xrotation
    End Site
    {
      OFFSET 0 5 0
    }
  }
  JOINT Leg
  {
    OFFSET 2 -1 0
    CHANNELS 6 Xposition Yposition Zposition Xrotation Yrotation Zrotation
    End Site
    {
      OFFSET 0 -8 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.016667
0 0 0 0 0 0 0 0 0 0 0 0 0 0 0
1 2 3 90 0 0 0 0 90 0.5 0 0 0 0 0
"""


def _tokens(text: str) -> list[str]:
    return re.findall(r"[{}]|[^\s{}]+", text)


def _same(a, b) -> None:
    assert a.names == b.names
    np.testing.assert_array_equal(a.parents, b.parents)
    np.testing.assert_array_equal(a.offsets, b.offsets)
    assert a.channels == b.channels
    assert [None if e is None else tuple(e) for e in a.end_sites] == [None if e is None else tuple(e) for e in b.end_sites]
    assert a.frame_time == b.frame_time
    np.testing.assert_array_equal(a.frames, b.frames)


def _rx(d):
    a = np.radians(d)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def _ry(d):
    a = np.radians(d)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def _rz(d):
    a = np.radians(d)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


# ---------------------------------------------------------------------- parsing
def test_parse_tiny_structure():
    b = parse_bvh(TINY, "tiny.bvh")
    assert b.names == ("Hips", "Chest", "Leg")
    assert b.parents.tolist() == [-1, 0, 0]
    np.testing.assert_array_equal(b.offsets, [[0, 0, 0], [0, 10, 0], [2, -1, 0]])
    assert b.channels[0] == ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
    assert b.channels[1] == ("Zrotation", "Yrotation", "Xrotation")
    assert b.end_sites[0] is None
    np.testing.assert_array_equal(b.end_sites[1], [0, 5, 0])
    assert b.frames.shape == (2, 15) and b.frames.dtype == np.float64
    assert b.frame_time == 0.016667
    assert b.fps == pytest.approx(59.9988, abs=1e-4)
    assert b.source == "tiny.bvh"
    assert b.channel_starts.tolist() == [0, 6, 9]


@pytest.mark.parametrize(
    "variant",
    [
        lambda t: t.replace("\n", "\r\n"),  # CRLF
        lambda t: "".join(ln + ("\r\n" if i % 2 else "\n") for i, ln in enumerate(t.split("\n"))),  # mixed
        lambda t: t.replace("\n", "\r"),  # old Mac CR
        lambda t: "\n".join("\t" * (len(ln) - len(ln.lstrip())) + ln.strip() for ln in t.split("\n")),  # tabs
        lambda t: "\n".join(ln.strip() for ln in t.split("\n")),  # unindented
        lambda t: t.replace("OFFSET 0 10 0", "OFFSET\n0\n10 0").replace("End Site", "End\n   Site"),
        lambda t: t.replace("Frame Time: 0.016667", "Frame\nTime:\n0.016667").replace("Frames: 2", "Frames :\n2"),
        lambda t: t.replace("1 2 3 90 0 0", "1 2 3\n90 0 0"),  # a frame row wrapped over two lines
        lambda t: "\n" + t + "\n\n  \n",  # leading and trailing blank lines
    ],
    ids=["crlf", "mixed", "cr", "tabs", "unindented", "split-tokens", "split-header", "wrapped-row", "trailing-blank"],
)
def test_whitespace_and_line_endings_do_not_matter(variant):
    _same(parse_bvh(variant(TINY)), parse_bvh(TINY))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.sampled_from([" ", "\t", "\n", "\r\n", "\r", " \t ", "\n\n"]), min_size=1, max_size=400))
def test_any_whitespace_between_tokens(seps):
    """The file is a token stream: any mix of separators gives the same parse."""
    toks = _tokens(TINY)
    text = "".join(t + seps[i % len(seps)] for i, t in enumerate(toks))
    _same(parse_bvh(text), parse_bvh(TINY))


def test_channel_counts_other_than_3_and_6():
    text = """HIERARCHY
ROOT A
{
OFFSET 0 0 0
CHANNELS 4 Yposition Yrotation Xrotation Zrotation
JOINT B
{
OFFSET 1 0 0
CHANNELS 1 Zrotation
JOINT C
{
OFFSET 1 0 0
CHANNELS 0
End Site
{
OFFSET 1 0 0
}
}
}
}
MOTION
Frames: 1
Frame Time: 0.1
5 0 0 0 90
"""
    b = parse_bvh(text)
    assert [len(c) for c in b.channels] == [4, 1, 0]
    pos, _ = b.world_transforms()
    np.testing.assert_allclose(pos[0], [[0, 5, 0], [1, 5, 0], [1, 6, 0]], atol=1e-12)


def test_joint_names_with_spaces_and_multiple_roots():
    header = TINY[: TINY.index("MOTION")].replace("JOINT Chest", "JOINT Upper Body")
    text = header + "ROOT Prop\n{ OFFSET 1 1 1 CHANNELS 1 Xrotation }\nMOTION\nFrames: 1\nFrame Time: 0.1\n" + "0 " * 16
    b = parse_bvh(text)
    assert b.names == ("Hips", "Upper Body", "Leg", "Prop")
    assert b.parents.tolist() == [-1, 0, 0, -1]


# ---------------------------------------------------------------------- errors
def _line_of(text: str, needle: str) -> int:
    """1-based line number of the first line containing ``needle``."""
    return next(i for i, ln in enumerate(text.split("\n"), 1) if needle in ln)


def _error(text: str, source: str = "bad.bvh") -> str:
    with pytest.raises(BvhParseError) as info:
        parse_bvh(text, source)
    msg = str(info.value)
    assert msg.startswith(source)
    return msg


def test_error_unbalanced_braces_missing_close():
    text = TINY.replace("      OFFSET 0 -8 0\n    }\n  }\n}", "      OFFSET 0 -8 0\n    }\n  }")
    msg = _error(text)
    assert "unbalanced" in msg and "MOTION" in msg and f":{_line_of(text, 'MOTION')}:" in msg


def test_error_unbalanced_braces_extra_close():
    text = TINY.replace("MOTION", "}\nMOTION")
    msg = _error(text)
    assert "unbalanced braces: extra '}'" in msg and f":{_line_of(text, 'MOTION') - 1}:" in msg


def test_error_wrong_number_of_values_in_row():
    text = TINY.replace("1 2 3 90 0 0 0 0 90 0.5 0 0 0 0 0", "1 2 3 90 0 0 0 0 90 0.5 0 0 0 0")
    msg = _error(text)
    assert f":{_line_of(text, '1 2 3 90')}:" in msg and "14 values" in msg and "expected 15" in msg


def test_error_non_numeric_value():
    text = TINY.replace("1 2 3 90", "1 2 x3 90")
    msg = _error(text)
    assert f":{_line_of(text, 'x3')}:" in msg and "'x3'" in msg


def test_error_non_numeric_offset_names_line():
    text = TINY.replace("OFFSET 2 -1 0", "OFFSET 2 -1 zero")
    msg = _error(text)
    assert f":{_line_of(text, 'zero')}:" in msg and "'zero'" in msg and "OFFSET" in msg


def test_error_missing_motion():
    msg = _error(TINY[: TINY.index("MOTION")])
    assert "missing MOTION" in msg


def test_error_frame_count_mismatch_short_file():
    msg = _error(TINY.replace("Frames: 2", "Frames: 3"))
    assert "frame count mismatch" in msg and "Frames: 3" in msg and "2 frames" in msg


def test_error_frame_count_mismatch_long_file():
    msg = _error(TINY.replace("Frames: 2", "Frames: 1"))
    assert "Frames: 1" in msg and "2 frames" in msg


def test_error_unknown_channel_and_bad_header():
    assert "unknown channel 'Wrotation'" in _error(TINY.replace("Zrotation Yrotation Xrotation", "Zrotation Wrotation Xrotation"))
    assert "HIERARCHY" in _error(TINY.replace("HIERARCHY", "HIERARCHIE"))
    assert "Frame Time" in _error(TINY.replace("Frame Time:", "Frame Rate:"))
    assert "frame time must be positive" in _error(TINY.replace("0.016667", "0"))
    assert "End Site" in _error(TINY.replace("      OFFSET 0 5 0\n    }", "      OFFSET 0 5 0\n    }\n    End Site\n    {\n OFFSET 0 1 0\n }"))
    assert "duplicate joint name 'Hips'" in _error(TINY.replace("JOINT Leg", "JOINT Hips"))


def test_read_bvh_names_the_file(tmp_path):
    path = tmp_path / "broken.bvh"
    path.write_bytes(TINY.replace("Frames: 2", "Frames: 5").replace("\n", "\r\n").encode())
    with pytest.raises(BvhParseError, match=re.escape(str(path))):
        read_bvh(path)
    good = tmp_path / "good.bvh"
    good.write_bytes(TINY.replace("\n", "\r\n").encode())
    _same(read_bvh(good), parse_bvh(TINY))


# ---------------------------------------------------------------------- kinematics
def test_forward_kinematics_by_hand():
    b = parse_bvh(TINY)
    pos, rot = b.world_transforms()
    # Frame 0: all channels zero = the rest pose (OFFSETs only).
    np.testing.assert_allclose(pos[0], [[0, 0, 0], [0, 10, 0], [2, -1, 0]], atol=1e-12)
    rest_pos, rest_rot = b.rest_pose()
    np.testing.assert_allclose(rest_pos, pos[0], atol=1e-12)
    np.testing.assert_allclose(rest_rot, [[1, 0, 0, 0]] * 3, atol=1e-12)
    # Frame 1: hips at (1,2,3) turned 90 deg about z; chest turned 90 deg about its x;
    # leg position channels (0.5, 0, 0) added to its OFFSET (2, -1, 0).
    np.testing.assert_allclose(pos[1, 0], [1, 2, 3], atol=1e-12)
    np.testing.assert_allclose(pos[1, 1], [1 - 10, 2, 3], atol=1e-12)
    np.testing.assert_allclose(pos[1, 2], [1 + 1, 2 + 2.5, 3], atol=1e-12)
    ends = b.end_site_positions(pos, rot)
    np.testing.assert_allclose(ends[1, 1], [-9, 2, 3 + 5], atol=1e-12)  # Rz(90) Rx(90) (0,5,0) = (0,0,5)
    np.testing.assert_allclose(ends[1, 2], [2 + 8, 4.5, 3], atol=1e-12)  # Rz(90) (0,-8,0) = (8,0,0)
    assert np.isnan(ends[1, 0]).all()


def test_absolute_position_channels_replace_offset():
    b = parse_bvh(TINY)
    pos, _ = b.world_transforms(root_translation="absolute")
    np.testing.assert_allclose(pos[1, 2], [1 + 0.0, 2 + 0.5, 3], atol=1e-12)  # Rz(90) (0.5,0,0) = (0,0.5,0)
    np.testing.assert_allclose(pos[0, 2], [0, 0, 0], atol=1e-12)
    with pytest.raises(ValueError, match="root_translation"):
        b.world_transforms(root_translation="replace")


@settings(max_examples=40, deadline=None)
@given(
    st.permutations(["X", "Y", "Z"]),
    st.lists(st.floats(-180, 180, allow_nan=False), min_size=3, max_size=3),
)
def test_rotation_channels_are_intrinsic_in_listed_order(order, angles):
    """``CHANNELS 3 Arot Brot Crot`` with values (a, b, c) gives R = R_A(a) R_B(b) R_C(c)."""
    text = TINY.replace("Zrotation Yrotation Xrotation", " ".join(f"{a}rotation" for a in order))
    row1 = [0, 0, 0, 0, 0, 0, *angles, 0, 0, 0, 0, 0, 0]
    text = text[: text.index("0 0 0 0 0 0 0 0 0 0 0 0 0 0 0")] + "0 " * 15 + "\n" + " ".join(map(repr, row1)) + "\n"
    b = parse_bvh(text)
    pos, _ = b.world_transforms()
    mats = {"X": _rx, "Y": _ry, "Z": _rz}
    r = mats[order[0]](angles[0]) @ mats[order[1]](angles[1]) @ mats[order[2]](angles[2])
    np.testing.assert_allclose(b.end_site_positions(*b.world_transforms())[1, 1], pos[1, 1] + r @ [0, 5, 0], atol=1e-9)


def test_channel_values_and_frames_argument():
    b = parse_bvh(TINY)
    np.testing.assert_array_equal(b.channel_values(0, "zrotation"), [0, 90])
    assert b.channel_values(1, "Xposition") is None
    pos, _ = b.world_transforms(b.frames[1:])
    assert pos.shape == (1, 3, 3)
    with pytest.raises(ValueError, match="15 columns"):
        b.world_transforms(np.zeros((1, 4)))


def test_bundled_clips_parse():
    paths = bundled_clip_paths()
    assert {p.name for p in paths} >= {"02_01.bvh", "131_01.bvh"}
    for p in paths:
        b = read_bvh(p)
        assert b.num_frames > 100 and b.num_joints == 31
    assert (paths[0].parent / "CREDITS.md").is_file()


def test_mixed_line_endings_of_real_file_kept():
    """131_01.bvh is shipped byte-for-byte, mixed CRLF/LF line ends included."""
    raw = next(p for p in bundled_clip_paths() if p.name == "131_01.bvh").read_bytes()
    assert b"\r\n" in raw and re.search(rb"[^\r]\n", raw)
    b = parse_bvh(raw.decode())
    assert b.num_frames == 994 and b.frame_time == 0.0083333
    assert b.channels[b.index("LeftShoulder")] == ("Zrotation", "Xrotation", "Yrotation")
    assert b.channels[b.index("LeftHip")] == ("Zrotation", "Yrotation", "Xrotation")
