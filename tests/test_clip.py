import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from actnet import transforms as tf
from actnet.motion import MotionClip, concatenate
from actnet.rig import Rig

from conftest import synthetic_clip


def test_positions_are_rig_fk_and_connected():
    clip = synthetic_clip()
    assert clip.positions.shape == (clip.num_frames, 16, 3)
    assert np.allclose(clip.rig.joint_gaps(clip.positions, clip.rotations), 0, atol=1e-12)


def test_validation_errors_name_the_problem():
    rig = Rig.default()
    with pytest.raises(ValueError, match="shape"):
        MotionClip("x", 50, np.zeros((3, 3)), np.zeros((3, 15, 4)), rig)
    rot = tf.quat_identity((3, 16))
    with pytest.raises(ValueError, match="fps"):
        MotionClip("x", 0, np.zeros((3, 3)), rot, rig)
    bad = np.zeros((3, 3))
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="frame 2"):
        MotionClip("x", 50, bad, rot, rig)
    zero = rot.copy()
    zero[1, 4] = 0
    with pytest.raises(ValueError, match="zero quaternion at frame 1"):
        MotionClip("x", 50, np.zeros((3, 3)), zero, rig)


def test_quaternions_are_normalised_and_sign_continuous():
    clip = synthetic_clip()
    rot = clip.rotations.copy()
    rot[::2] *= -2.0
    c = MotionClip("x", clip.fps, clip.root_positions, rot, clip.rig)
    assert np.allclose(np.linalg.norm(c.rotations, axis=-1), 1)
    assert np.all(np.sum(c.rotations[1:] * c.rotations[:-1], axis=-1) >= 0)


@settings(max_examples=20, deadline=None)
@given(st.floats(0.3, 2.5))
def test_mirror_twice_is_identity(amplitude):
    clip = synthetic_clip(seconds=1.0, amplitude=amplitude)
    twice = clip.mirror().mirror()
    assert np.allclose(twice.rotations, clip.rotations, atol=1e-12)
    assert np.allclose(twice.positions, clip.positions, atol=1e-12)
    assert twice.mirrored is False and clip.mirror().mirrored is True


def test_mirror_is_the_reflection_of_positions():
    clip = synthetic_clip(seconds=1.0)
    m = clip.mirror()
    from actnet.rig import MIRROR

    expected = clip.positions[:, list(MIRROR)] * [1, -1, 1]
    assert np.allclose(m.positions, expected, atol=1e-12)
    # Mirrored rotations are proper rotations that reflect every segment direction.
    seg = m.rig.segment_ends
    d_m = tf.quat_rotate(m.rotations, seg)
    d_o = tf.quat_rotate(clip.rotations, clip.rig.segment_ends)[:, list(MIRROR)] * [1, -1, 1]
    assert np.allclose(d_m, d_o, atol=1e-12)
    assert m.label.endswith("(mirrored)")


def test_resample_keeps_samples_and_slerps_between():
    clip = synthetic_clip(seconds=2.0, fps=100.0)
    half = clip.resample(0.02)
    assert half.fps == pytest.approx(50.0)
    assert np.allclose(half.rotations, clip.rotations[::2], atol=1e-12)
    up = clip.resample(0.005)
    mid = up.rotations[1::2][: clip.num_frames - 1]
    expected = tf.slerp(clip.rotations[:-1], clip.rotations[1:], 0.5)
    assert np.allclose(np.abs(np.sum(mid * expected, -1)), 1, atol=1e-12)
    assert up.num_frames == 2 * clip.num_frames - 1


def test_without_root_motion_removes_travel_and_keeps_sway():
    clip = synthetic_clip(seconds=6.0)
    t = np.arange(clip.num_frames) / clip.fps
    sway = 0.04 * np.sin(2 * np.pi * 1.5 * t)  # 1.5 Hz, whole cycles per second
    root = clip.root_positions.copy()
    root[:, 0] = 0.8 * t + 0.3  # walking forward at 0.8 m/s
    root[:, 1] = -0.2 * t + sway
    walking = MotionClip("walk", clip.fps, root, clip.rotations, clip.rig)
    still = walking.without_root_motion(window_seconds=2.0)
    assert np.allclose(still.root_positions[:, 0], 0, atol=1e-9), "straight travel removed exactly"
    inner = slice(50, -50)
    assert np.allclose(still.root_positions[inner, 1], sway[inner], atol=2e-3), "sway kept"
    assert np.allclose(still.root_positions[:, 2], root[:, 2])
    assert np.array_equal(still.rotations, walking.rotations)
    pinned = walking.without_root_motion(window_seconds=0)
    assert np.allclose(pinned.root_positions[:, :2], 0)


def test_concatenate_with_blend_has_no_jumps():
    a = synthetic_clip(seconds=1.0, amplitude=0.5)
    b = synthetic_clip(seconds=1.0, amplitude=1.5)
    plain = concatenate([a, b])
    assert plain.num_frames == a.num_frames + b.num_frames
    blended = concatenate([a, b], blend_seconds=0.4)
    assert blended.num_frames == a.num_frames + b.num_frames + 20
    step = tf.quat_between(blended.rotations[:-1], blended.rotations[1:])
    jump = tf.quat_between(a.rotations[-1], b.rotations[0])
    assert step.max() < 0.35 * jump.max()
    with pytest.raises(ValueError, match="resample"):
        concatenate([a, a.resample(0.01)])


def test_slice_and_first_seconds():
    clip = synthetic_clip(seconds=4.0)
    assert clip.first_seconds(1.0).num_frames == 50
    with pytest.raises(ValueError, match="empty"):
        clip.slice(500)
