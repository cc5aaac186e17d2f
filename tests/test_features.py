"""Features and labels, checked against values computed by hand."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from actnet import transforms as tf
from actnet import unity
from actnet.data.features import (
    FeatureSpec, compute_features, compute_labels, heading_quat, labels_to_world, mirror_features, mirror_labels,
)  # fmt: skip
from actnet.rig import BONES, MIRROR


def state(pos=None, quat=None, qvel=None, n=1):
    qpos = np.zeros((n, 16, 7))
    qpos[..., 3] = 1.0
    if pos is not None:
        qpos[..., :3] = pos
    if quat is not None:
        qpos[..., 3:] = quat
    return qpos, (np.zeros((n, 16, 6)) if qvel is None else qvel)


def targets(pos=None, quat=None, n=1):
    tp = np.zeros((n, 16, 3)) if pos is None else np.broadcast_to(pos, (n, 16, 3)).copy()
    tq = tf.quat_identity((n, 16)) if quat is None else np.broadcast_to(quat, (n, 16, 4)).copy()
    return tp, tq


def test_column_names_and_sizes():
    spec = FeatureSpec("thesis")
    assert spec.num_features == 96 and spec.num_labels == 96
    assert spec.feature_columns()[:7] == [
        "Hips.err_pos.x", "Hips.err_pos.y", "Hips.err_pos.z", "Hips.err_rot.x", "Hips.err_rot.y", "Hips.err_rot.z", "Spine.err_pos.x",
    ]  # fmt: skip
    assert spec.label_columns()[:4] == ["Hips.vel.x", "Hips.vel.y", "Hips.vel.z", "Hips.angvel.x"]
    mv = FeatureSpec("rotvec", velocities=True, bones=("Hips", "LeftUpLeg"))
    assert mv.num_features == 24 and mv.num_labels == 12 and mv.feature_columns()[6] == "Hips.cur_vel.x"
    with pytest.raises(ValueError, match="unknown feature set"):
        FeatureSpec("euler")
    with pytest.raises(ValueError, match="rig order"):
        FeatureSpec(bones=("LeftUpLeg", "Hips"))
    assert FeatureSpec.from_dict(mv.to_dict()) == mv


def test_position_error_and_linear_label_by_hand():
    qpos, qvel = state(pos=[0.1, 0.2, 0.3])
    tp, tq = targets(pos=[0.4, 0.2, 0.1])
    X = compute_features(FeatureSpec("rotvec"), qpos, qvel, tp, tq)
    assert np.allclose(X[0, :3], [0.3, 0.0, -0.2])
    y = compute_labels(FeatureSpec("rotvec"), qpos, tp, tq, dt=0.02)
    assert np.allclose(y[0, :3], [15.0, 0.0, -10.0])


def test_yaw_left_by_hand():
    """Target turned 90 degrees to the left (about +z). In Unity (y up, left-handed) that is
    -90 degrees about y: eulerAngles (0, 270, 0), DeltaAngle(0, 270) = -90."""
    q = tf.axis_angle_quat("Z", np.pi / 2)
    qpos, qvel = state()
    tp, tq = targets(quat=q)
    rv = compute_features(FeatureSpec("rotvec"), qpos, qvel, tp, tq)
    assert np.allclose(rv[0, 3:6], [0, 0, np.pi / 2])
    th = compute_features(FeatureSpec("thesis"), qpos, qvel, tp, tq)
    assert np.allclose(th[0, 3:6], [0, -90, 0])
    assert np.allclose(unity.unity_euler(q), [0, 270, 0])
    y = compute_labels(FeatureSpec("thesis"), qpos, tp, tq, 0.02)
    assert np.allclose(y[0, 3:6], [0, 0, np.pi / 2 / 0.02])


def test_euler_differences_and_rotation_vector_disagree():
    """Target = Unity Euler (80, 0, 90): per-axis deltas say (80, 0, 90) degrees, 120.4 degrees
    in all, but the rotation is Rx(80) Rz(90): one turn of 2 acos(cos 40 cos 45) = 114.4 degrees
    about another axis."""
    q_unity = unity.quat_from_unity_euler(np.array([80.0, 0.0, 90.0]))
    q = unity.quat_from_unity(q_unity)
    qpos, qvel = state()
    tp, tq = targets(quat=q)
    th = compute_features(FeatureSpec("thesis"), qpos, qvel, tp, tq)[0, 3:6]
    rv = compute_features(FeatureSpec("rotvec"), qpos, qvel, tp, tq)[0, 3:6]
    assert np.allclose(th, [80, 0, 90])
    angle = np.degrees(np.linalg.norm(rv))
    assert angle == pytest.approx(np.degrees(2 * np.arccos(np.cos(np.radians(40)) * np.cos(np.radians(45)))), abs=1e-9)
    assert angle == pytest.approx(114.4, abs=0.1)
    axis_from_euler = unity.axial_from_unity(np.radians(th)) / np.linalg.norm(th)
    cos = np.dot(axis_from_euler / np.linalg.norm(axis_from_euler), rv / np.linalg.norm(rv))
    assert cos < 0.99, "the per-axis deltas point elsewhere than the true rotation axis"


def test_delta_angle_matches_unity():
    assert unity.delta_angle(350.0, 10.0) == pytest.approx(20.0)
    assert unity.delta_angle(10.0, 350.0) == pytest.approx(-20.0)
    assert unity.delta_angle(0.0, 180.0) == pytest.approx(180.0)
    assert unity.delta_angle(180.0, 0.0) == pytest.approx(180.0)


@settings(max_examples=30, deadline=None)
@given(st.floats(-np.pi, np.pi))
def test_heading_frame_makes_features_facing_invariant(yaw):
    rng = np.random.default_rng(0)
    qpos, qvel = state(pos=rng.normal(size=(1, 16, 3)), quat=tf.normalize(rng.normal(size=(1, 16, 4))), qvel=rng.normal(size=(1, 16, 6)))
    tp, tq = targets(pos=rng.normal(size=(1, 16, 3)), quat=tf.normalize(rng.normal(size=(1, 16, 4))))
    h = tf.axis_angle_quat("Z", yaw)
    turned = qpos.copy()
    turned[..., :3] = tf.quat_rotate(h, qpos[..., :3])
    turned[..., 3:] = tf.quat_mul(h, qpos[..., 3:])
    t_tp, t_tq = tf.quat_rotate(h, tp), tf.quat_mul(h, tq)
    t_qvel = qvel.copy()
    t_qvel[..., :3] = tf.quat_rotate(h, qvel[..., :3])  # world-frame linear part turns; body-frame angular does not
    for name in ("rotvec", "thesis"):
        spec = FeatureSpec(name, heading_frame=True, velocities=True)
        a = compute_features(spec, qpos, qvel, tp, tq)
        b = compute_features(spec, turned, t_qvel, t_tp, t_tq)
        if name == "thesis":
            # Euler deltas may differ by whole turns; delta_angle of equal values is 0 for every column.
            assert np.allclose(unity.delta_angle(a, b), 0, atol=1e-6)
        else:
            assert np.allclose(a, b, atol=1e-9)
        y = compute_labels(spec, turned, t_tp, t_tq, 0.02)
        assert np.allclose(y, compute_labels(spec, qpos, tp, tq, 0.02), atol=1e-7)
        world = labels_to_world(spec, y, turned[:, 0, 3:])
        assert np.allclose(world, compute_labels(FeatureSpec(name), turned, t_tp, t_tq, 0.02).reshape(1, 16, 6), atol=1e-7)


def test_heading_quat_is_yaw_only():
    q = tf.quat_mul(tf.axis_angle_quat("Z", 0.7), tf.axis_angle_quat("Y", 0.4))
    h = heading_quat(q)
    assert np.allclose(h, tf.axis_angle_quat("Z", 0.7))


def test_velocity_features_are_world_frame():
    qvel = np.zeros((1, 16, 6))
    qvel[0, 0, 3:] = [0.0, 0.0, 2.0]  # body-frame spin about the body's z
    quat = tf.axis_angle_quat("X", np.pi / 2)  # body z now points along world -y
    qpos, _ = state(quat=quat)
    tp, tq = targets()
    X = compute_features(FeatureSpec("rotvec", velocities=True), qpos, qvel, tp, tq)
    assert np.allclose(X[0, 9:12], [0, -2.0, 0])


def test_bone_subset():
    spec = FeatureSpec("rotvec", bones=("Hips", "LeftUpLeg"))
    qpos, qvel = state(pos=np.arange(48.0).reshape(1, 16, 3) / 100)
    tp, tq = targets()
    X = compute_features(spec, qpos, qvel, tp, tq)
    assert X.shape == (1, 12)
    assert np.allclose(X[0, 6:9], -qpos[0, BONES.index("LeftUpLeg"), :3])


def test_mirror_of_rows_is_the_rows_of_the_mirror_image():
    rng = np.random.default_rng(3)
    qpos, qvel = state(pos=rng.normal(size=(4, 16, 3)), quat=tf.normalize(rng.normal(size=(4, 16, 4))), qvel=rng.normal(size=(4, 16, 6)), n=4)
    tp, tq = targets(pos=rng.normal(size=(4, 16, 3)), quat=tf.normalize(rng.normal(size=(4, 16, 4))), n=4)
    s = np.array([1.0, -1.0, 1.0])
    qs = np.array([1.0, -1.0, 1.0, -1.0])
    m = list(MIRROR)
    mq = np.concatenate([qpos[:, m, :3] * s, qpos[:, m, 3:] * qs], -1)
    mv = np.concatenate([qvel[:, m, :3] * s, qvel[:, m, 3:] * -s], -1)  # body-frame axial
    for spec in (FeatureSpec("rotvec", velocities=True), FeatureSpec("thesis"), FeatureSpec("rotvec", heading_frame=True)):
        a = mirror_features(spec, compute_features(spec, qpos, qvel, tp, tq))
        b = compute_features(spec, mq, mv, tp[:, m] * s, tq[:, m] * qs)
        d = unity.delta_angle(a, b) if spec.name == "thesis" else a - b
        assert np.allclose(d, 0, atol=1e-6), spec
        la = mirror_labels(spec, compute_labels(spec, qpos, tp, tq, 0.02))
        assert np.allclose(la, compute_labels(spec, mq, tp[:, m] * s, tq[:, m] * qs, 0.02), atol=1e-6)
    with pytest.raises(ValueError, match="mirroring"):
        mirror_features(FeatureSpec(bones=("Hips", "LeftUpLeg")), np.zeros((1, 12)))
