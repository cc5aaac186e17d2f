import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from actnet import transforms as tf

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
quats = arrays(np.float64, (4,), elements=st.floats(-1, 1)).filter(lambda q: np.linalg.norm(q) > 1e-3).map(tf.normalize)
vec3 = arrays(np.float64, (3,), elements=st.floats(-10, 10))
rotvecs = arrays(np.float64, (3,), elements=st.floats(-3, 3)).filter(lambda r: np.linalg.norm(r) < np.pi - 1e-3)
ORDERS = ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"]


def same_rotation(a, b, tol=1e-9):
    """q and -q are the same rotation."""
    return abs(abs(float(np.dot(a, b))) - 1.0) < tol


@given(quats, quats, vec3)
def test_mul_composes_rotations(a, b, v):
    assert np.allclose(tf.quat_rotate(tf.quat_mul(a, b), v), tf.quat_rotate(a, tf.quat_rotate(b, v)), atol=1e-9)


@given(quats, vec3)
def test_matrix_matches_rotate(q, v):
    assert np.allclose(tf.quat_to_matrix(q) @ v, tf.quat_rotate(q, v), atol=1e-9)


@given(quats)
def test_matrix_quat_round_trip(q):
    assert same_rotation(tf.matrix_to_quat(tf.quat_to_matrix(q)), q, 1e-8)


@given(rotvecs)
def test_rotvec_round_trip(r):
    assert np.allclose(tf.quat_to_rotvec(tf.rotvec_to_quat(r)), r, atol=1e-9)


@given(quats)
def test_quat_rotvec_round_trip_is_shortest_arc(q):
    r = tf.quat_to_rotvec(q)
    assert np.linalg.norm(r) <= np.pi + 1e-9
    assert same_rotation(tf.rotvec_to_quat(r), q, 1e-8)


def test_rotvec_small_angles_are_exact():
    r = np.array([1e-10, -2e-10, 3e-11])
    assert np.allclose(tf.quat_to_rotvec(tf.rotvec_to_quat(r)), r, rtol=1e-6, atol=0)


@given(quats)
def test_conj_is_inverse(q):
    assert np.allclose(tf.quat_positive(tf.quat_mul(q, tf.quat_conj(q))), [1, 0, 0, 0], atol=1e-12)


@given(arrays(np.float64, (3,), elements=st.floats(-1.5, 1.5)), st.sampled_from(ORDERS))
def test_euler_round_trip(angles, order):
    q = tf.euler_to_quat(angles, order)
    back = tf.quat_to_euler(q, order)
    assert same_rotation(tf.euler_to_quat(back, order), q, 1e-8)
    assert np.allclose(back, angles, atol=1e-7)


@pytest.mark.parametrize("order", ORDERS)
def test_euler_is_intrinsic_in_listed_order(order):
    angles = np.array([0.3, -0.5, 0.9])
    expected = np.eye(3)
    for axis, a in zip(order, angles):
        expected = expected @ tf.quat_to_matrix(tf.axis_angle_quat(axis, a))
    assert np.allclose(tf.quat_to_matrix(tf.euler_to_quat(angles, order)), expected)


@pytest.mark.parametrize("order", ORDERS)
def test_euler_gimbal_lock_still_round_trips(order):
    q = tf.euler_to_quat(np.array([0.4, np.pi / 2, -0.2]), order)
    assert same_rotation(tf.euler_to_quat(tf.quat_to_euler(q, order), order), q, 1e-7)


def test_bad_euler_order():
    with pytest.raises(ValueError, match="permutation"):
        tf.euler_to_quat(np.zeros(3), "XXY")


@given(vec3.filter(lambda v: np.linalg.norm(v) > 1e-3), vec3.filter(lambda v: np.linalg.norm(v) > 1e-3))
@example(np.array([1.0, 1e-5, 1e-5]), np.array([-1.0, 0.0, 0.0]))  # nearly opposite
def test_from_two_vectors(a, b):
    q = tf.quat_from_two_vectors(a, b)
    assert np.allclose(tf.quat_rotate(q, tf.normalize(a)), tf.normalize(b), atol=1e-7)


def test_from_two_vectors_opposite():
    a = np.array([0.0, 0.0, 1.0])
    q = tf.quat_from_two_vectors(a, -a)
    assert np.allclose(tf.quat_rotate(q, a), -a, atol=1e-12)


@given(quats, quats, st.floats(0, 1))
def test_slerp_endpoints_and_constant_speed(a, b, t):
    assert same_rotation(tf.slerp(a, b, 0.0), a, 1e-8)
    assert same_rotation(tf.slerp(a, b, 1.0), b, 1e-8)
    total = tf.quat_between(a, b)
    part = tf.quat_between(a, tf.slerp(a, b, t))
    assert part == pytest.approx(t * total, abs=1e-6)


def test_frame_from_axes_is_rotation():
    rng = np.random.default_rng(0)
    for p_axis, s_axis in [(0, 1), (1, 0), (2, 0), (0, 2), (1, 2), (2, 1)]:
        m = tf.frame_from_axes(rng.normal(size=3), rng.normal(size=3), p_axis, s_axis)
        assert np.allclose(m.T @ m, np.eye(3), atol=1e-12)
        assert np.linalg.det(m) == pytest.approx(1.0)


def test_normalize_zero_raises():
    with pytest.raises(ValueError, match="zero-length"):
        tf.normalize(np.zeros(4))
