"""Built-in procedural clips: shape, smoothness, human joint ranges, floor contact, symmetry."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from actnet import transforms as tf
from actnet.motion import MotionClip
from actnet.motion.procedural import BUILTIN_CLIPS, builtin_clip
from actnet.rig import BONE_INDEX as B
from actnet.rig import REST_DIRECTIONS, Rig

NAMES = sorted(BUILTIN_CLIPS)
REQUIRED = {"idle", "walk", "run", "reach_left", "reach_right", "squat", "jumping_jacks", "dance", "wave"}

# Honest limits, measured on every clip at 30, 50 and 120 Hz (worst: run, punch, kick).
MAX_ANGULAR_VELOCITY = 15.0  # rad/s (measured max 11.3, punch forearm)
MAX_ANGULAR_ACCELERATION = 300.0  # rad/s^2 (measured max 230, run thigh)
MAX_ROOT_SPEED = 2.0  # m/s (measured max 1.3, run)
MAX_ROOT_ACCELERATION = 40.0  # m/s^2 (measured max 27, run hops)


@functools.cache
def clip(name: str, fps: float = 50.0, seconds: float | None = None) -> MotionClip:
    return builtin_clip(name, fps=fps, seconds=seconds)


@functools.cache
def twice(name: str, fps: float = 50.0) -> MotionClip:
    """Two loops of the clip, so the loop seam is inside the clip."""
    return builtin_clip(name, fps=fps, seconds=2.0 * clip(name).meta["loop_seconds"])


def angular_velocity(rot: np.ndarray, fps: float) -> np.ndarray:
    """World angular velocity ``(T-1, 16, 3)`` rad/s from consecutive frames."""
    return tf.quat_to_rotvec(tf.quat_mul(rot[1:], tf.quat_conj(rot[:-1]))) * fps


def local(c: MotionClip, bone: str, parent: str) -> np.ndarray:
    return tf.quat_mul(tf.quat_conj(c.rotations[:, B[parent]]), c.rotations[:, B[bone]])


def segment_angle(c: MotionClip, a: str, b: str, c_: str) -> np.ndarray:
    """Angle (radians) between segment a->b and segment b->c_ (0 = straight)."""
    p = c.positions
    u = tf.normalize(p[:, B[b]] - p[:, B[a]])
    v = tf.normalize(p[:, B[c_]] - p[:, B[b]])
    return np.arccos(np.clip(np.sum(u * v, axis=-1), -1.0, 1.0))


def foot_points(c: MotionClip) -> np.ndarray:
    """Ankle and toe of both feet ``(T, 4, 3)``."""
    feet = [B["LeftFoot"], B["RightFoot"]]
    ankle = c.positions[:, feet]
    toe = ankle + tf.quat_rotate(c.rotations[:, feet], c.rig.segment_ends[feet])
    return np.concatenate([ankle, toe], axis=1)


def rest_foot_heights(rig: Rig) -> np.ndarray:
    ident = tf.quat_identity((1, 16))
    rest = MotionClip("rest", 50.0, rig.offsets[0][None], ident, rig=rig)
    return foot_points(rest)[0, :, 2]


# ---------------------------------------------------------------------------- catalogue, API
def test_catalogue():
    assert len(BUILTIN_CLIPS) >= 8
    assert REQUIRED <= set(BUILTIN_CLIPS)
    assert all(isinstance(v, str) and v and "\n" not in v for v in BUILTIN_CLIPS.values())


def test_unknown_name_lists_available():
    with pytest.raises(ValueError) as e:
        builtin_clip("moonwalk")
    for name in ("walk", "squat", "wave"):
        assert name in str(e.value)


@pytest.mark.parametrize("kwargs", [{"fps": 0.0}, {"fps": -5.0}, {"seconds": 0.0}, {"seconds": float("nan")}])
def test_bad_arguments(kwargs):
    with pytest.raises(ValueError):
        builtin_clip("walk", **kwargs)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("fps", [50.0, 30.0])
def test_builds(name, fps):
    c = clip(name, fps)
    default = c.meta["default_seconds"]
    assert 3.0 <= default <= 10.0
    assert c.name == name and not c.mirrored and c.fps == fps
    assert c.num_frames == round(default * fps)
    assert c.rotations.shape == (c.num_frames, 16, 4)
    assert np.allclose(np.linalg.norm(c.rotations, axis=-1), 1.0, atol=1e-12)
    assert np.all(np.isfinite(c.root_positions))
    period = c.meta["period"]
    if period is not None:  # cyclic clips hold a whole number of cycles
        cycles = default / period
        assert abs(cycles - round(cycles)) < 1e-9 and round(cycles) >= 1


@pytest.mark.parametrize("name", NAMES)
def test_joint_gaps_zero(name):
    c = clip(name)
    assert np.max(c.rig.joint_gaps(c.positions, c.rotations)) < 1e-9


def test_seconds_override_and_repeat():
    assert builtin_clip("walk", seconds=1.5).num_frames == 75
    assert builtin_clip("walk", seconds=1.5, fps=30).num_frames == 45
    assert builtin_clip("squat", seconds=0.001).num_frames == 1
    # Longer than the natural length: the motion repeats.
    for name in ("walk", "reach_left"):
        c, two = clip(name), twice(name)
        n = c.num_frames
        assert two.num_frames == 2 * n
        np.testing.assert_allclose(two.rotations[n:], c.rotations, atol=1e-9)
        np.testing.assert_allclose(two.root_positions[n:], c.root_positions, atol=1e-9)


def test_deterministic():
    for name in NAMES:
        a = builtin_clip(name)
        b = builtin_clip(name)
        assert a.rotations.tobytes() == b.rotations.tobytes()
        assert a.root_positions.tobytes() == b.root_positions.tobytes()


@settings(max_examples=12, deadline=None)
@given(name=st.sampled_from(NAMES), fps=st.sampled_from([20.0, 25.0, 40.0, 60.0, 100.0]))
def test_pose_depends_on_time_not_frame_rate(name, fps):
    """Frame i is the pose at i / fps seconds, whatever the rate."""
    a = builtin_clip(name, fps=fps, seconds=2.0)
    b = builtin_clip(name, fps=2.0 * fps, seconds=2.0)
    np.testing.assert_allclose(b.rotations[::2], a.rotations, atol=1e-9)
    np.testing.assert_allclose(b.root_positions[::2], a.root_positions, atol=1e-9)


def test_other_rig():
    rig = Rig.default(height=1.55)
    c = builtin_clip("squat", rig=rig)
    assert c.rig == rig
    low = foot_points(c)[..., 2] - rest_foot_heights(rig)
    assert np.all(low.min(axis=1) > -0.01) and np.all(low.min(axis=1) < 0.01)


# ---------------------------------------------------------------------------- smoothness, loops
@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("fps", [50.0, 30.0])
def test_smooth_including_the_loop_seam(name, fps):
    c = twice(name, fps)
    w = angular_velocity(c.rotations, fps)
    acc = np.diff(w, axis=0) * fps
    assert np.linalg.norm(w, axis=-1).max() < MAX_ANGULAR_VELOCITY
    assert np.linalg.norm(acc, axis=-1).max() < MAX_ANGULAR_ACCELERATION
    v = np.diff(c.root_positions, axis=0) * fps
    assert np.linalg.norm(v, axis=-1).max() < MAX_ROOT_SPEED
    assert np.linalg.norm(np.diff(v, axis=0) * fps, axis=-1).max() < MAX_ROOT_ACCELERATION


@pytest.mark.parametrize("name", NAMES)
def test_loops(name):
    c = clip(name)
    n = c.num_frames
    extra = builtin_clip(name, seconds=(n + 1) / c.fps)
    assert extra.num_frames == n + 1
    assert np.max(tf.quat_between(extra.rotations[n], c.rotations[0])) < 1e-9
    assert np.max(np.abs(extra.root_positions[n] - c.root_positions[0])) < 1e-9


# ---------------------------------------------------------------------------- human ranges
@pytest.mark.parametrize("name", NAMES)
def test_joint_ranges(name):
    c = clip(name)
    deg = np.deg2rad
    for side in ("Left", "Right"):
        # Knee: 0..150 degrees between thigh and shank, and the shank folds backward only.
        knee = segment_angle(c, f"{side}UpLeg", f"{side}Leg", f"{side}Foot")
        assert knee.max() < deg(150)
        shank = tf.quat_rotate(local(c, f"{side}Leg", f"{side}UpLeg"), REST_DIRECTIONS[B[f"{side}Leg"]])
        assert shank[:, 0].max() < 1e-9  # -x in the thigh's frame = behind
        # Elbow: 0..150 degrees, bending forward (toward the arm frame's +x) only.
        elbow = segment_angle(c, f"{side}Arm", f"{side}ForeArm", f"{side}Hand")
        assert elbow.max() < deg(150)
        fore = tf.quat_rotate(local(c, f"{side}ForeArm", f"{side}Arm"), REST_DIRECTIONS[B[f"{side}ForeArm"]])
        assert fore[:, 0].min() > -1e-9
        # Hip: the thigh within 130 degrees of the pelvis' down axis; ankle and wrist small.
        assert tf.quat_angle(local(c, f"{side}UpLeg", "Hips")).max() < deg(130)
        assert tf.quat_angle(local(c, f"{side}Foot", f"{side}Leg")).max() < deg(60)
        assert tf.quat_angle(local(c, f"{side}Hand", f"{side}ForeArm")).max() < deg(60)
    assert tf.quat_angle(local(c, "Head", "Chest")).max() < deg(80)
    assert tf.quat_angle(local(c, "Spine", "Hips")).max() < deg(45)
    assert tf.quat_angle(local(c, "Chest", "Spine")).max() < deg(45)
    # The trunk stays roughly upright (no lying down, no flips).
    up = tf.quat_rotate(c.rotations[:, B["Chest"]], np.array([0.0, 0.0, 1.0]))
    assert up[:, 2].min() > np.cos(deg(60))


# ---------------------------------------------------------------------------- floor, place
@pytest.mark.parametrize("name", NAMES)
def test_feet_on_the_floor_and_in_place(name):
    c = clip(name)
    lowest = (foot_points(c)[..., 2] - rest_foot_heights(c.rig)).min(axis=1)  # m above rest
    assert lowest.min() > -0.01  # never sinks into the floor (soft contact: a few mm)
    assert np.mean(lowest < 0.01) > 0.3  # mostly standing on it (hops and flights aside)
    assert lowest.max() < 0.15  # hops stay small
    assert c.positions[..., 2].min() > 0.03  # nothing else touches the floor
    assert np.linalg.norm(c.root_positions[:, :2], axis=-1).max() < 0.2


# ---------------------------------------------------------------------------- symmetry
def assert_same_motion(a: MotionClip, b: MotionClip) -> None:
    assert np.max(tf.quat_between(a.rotations, b.rotations)) < 1e-9
    np.testing.assert_allclose(a.root_positions, b.root_positions, atol=1e-9)


def test_reach_right_mirrors_reach_left():
    left, right = clip("reach_left"), clip("reach_right")
    mirrored = left.mirror()
    assert right.name == "reach_right" and not right.mirrored and right.rig == left.rig
    assert_same_motion(right, mirrored)
    assert "right" in BUILTIN_CLIPS["reach_right"]


@pytest.mark.parametrize("name", ["squat", "jumping_jacks"])
def test_symmetric_clips_are_their_own_mirror(name):
    assert_same_motion(clip(name).mirror(), clip(name))


@pytest.mark.parametrize("name", ["walk", "run"])
def test_gaits_mirror_after_half_a_stride(name):
    period = clip(name).meta["period"]
    fps = 40.0 / period  # half a stride = 20 frames
    c = builtin_clip(name, fps=fps)
    shifted = builtin_clip(name, fps=fps, seconds=c.duration + 20 / fps).slice(20)
    assert_same_motion(c.mirror(), shifted)


# ---------------------------------------------------------------------------- what they show
def test_walk_feet_alternate():
    c = clip("walk")
    pts = foot_points(c)[..., 2] - rest_foot_heights(c.rig)
    left, right = pts[:, [0, 2]].min(axis=1), pts[:, [1, 3]].min(axis=1)
    assert left.max() > 0.05 and right.max() > 0.05
    assert np.minimum(left, right).max() < 0.01  # never both feet up
    period = round(c.meta["period"] * c.fps)
    phase = np.arange(c.num_frames) % period
    assert np.all(right[phase < period // 2] < 0.01)  # left lifts in the first half-stride
    assert np.all(left[phase >= period // 2] < 0.01)


def test_run_has_flight_and_high_knees():
    c = clip("run")
    lowest = (foot_points(c)[..., 2] - rest_foot_heights(c.rig)).min(axis=1)
    assert lowest.max() > 0.02
    knee = segment_angle(c, "LeftUpLeg", "LeftLeg", "LeftFoot")
    assert knee.max() > np.deg2rad(80)


def test_squat_hips_down_knees_forward_feet_planted():
    c = clip("squat")
    p = c.positions
    bottom = int(np.argmin(c.root_positions[:, 2]))
    assert c.root_positions[0, 2] - c.root_positions[bottom, 2] > 0.25
    for side in ("Left", "Right"):
        assert p[bottom, B[f"{side}Leg"], 0] > p[bottom, B[f"{side}Foot"], 0] + 0.1  # knee ahead
        ankle = p[:, B[f"{side}Foot"], :2]
        assert np.linalg.norm(ankle - ankle[0], axis=-1).max() < 0.02
    assert c.root_positions[bottom, 0] < c.root_positions[0, 0] - 0.05  # hips go back


def test_wave_hand_above_head():
    c = clip("wave")
    p = c.positions
    head_top = p[:, B["Head"], 2] + c.rig.segment_ends[B["Head"], 2]
    above = p[:, B["RightHand"], 2] > head_top
    assert above.mean() > 0.4
    assert np.all(p[:, B["LeftHand"], 2] < p[:, B["LeftArm"], 2])
    # The hand moves side to side while up (the wave), several times.
    y = p[above, B["RightHand"], 1]
    assert y.max() - y.min() > 0.1
    crossings = np.sum(np.diff(np.sign(y - y.mean())) != 0)
    assert crossings >= 6


def test_reach_left_reaches_forward_left():
    c = clip("reach_left")
    p = c.positions
    hand = p[:, B["LeftHand"]] - p[:, B["LeftArm"]]
    far = int(np.argmax(np.linalg.norm(hand[:, :2], axis=-1)))
    assert hand[far, 0] > 0.3 and hand[far, 1] > 0.1 and abs(hand[far, 2]) < 0.25
    assert np.all(p[:, B["RightHand"], 2] < p[:, B["RightArm"], 2])


def test_jumping_jacks_hop_with_arms_overhead():
    c = clip("jumping_jacks")
    p = c.positions
    lowest = (foot_points(c)[..., 2] - rest_foot_heights(c.rig)).min(axis=1)
    assert lowest.max() > 0.04
    head_top = p[:, B["Head"], 2] + c.rig.segment_ends[B["Head"], 2]
    assert np.any((p[:, B["LeftHand"], 2] > head_top) & (p[:, B["RightHand"], 2] > head_top))
    stance = p[:, B["LeftFoot"], 1] - p[:, B["RightFoot"], 1]
    assert stance.max() - stance.min() > 0.3


def test_dance_moves_the_whole_body():
    c = clip("dance")
    w = np.linalg.norm(angular_velocity(c.rotations, c.fps), axis=-1)
    assert np.all(w.max(axis=0) > 0.3)  # every bone moves
    assert np.ptp(c.root_positions[:, 1]) > 0.05  # weight shifts side to side
