import numpy as np
import pytest

from actnet import transforms as tf
from actnet.rig import BONES, CHAIN_CHILD, MASS_FRACTIONS, MIRROR, PARENTS, Rig, bone_indices


def test_canonical_order_and_hierarchy():
    assert BONES[:4] == ("Hips", "Spine", "Chest", "Head")
    assert len(BONES) == 16
    assert PARENTS[0] == -1
    assert all(p < b for b, p in enumerate(PARENTS) if b > 0), "parents precede children"
    assert all(PARENTS[c] == b for b, c in enumerate(CHAIN_CHILD) if c >= 0)


def test_mirror_pairs_are_an_involution_and_swap_sides():
    assert all(MIRROR[MIRROR[b]] == b for b in range(16))
    for b, name in enumerate(BONES):
        other = BONES[MIRROR[b]]
        assert other == name.replace("Left", "#").replace("Right", "Left").replace("#", "Right")


def test_de_leva_mass_fractions():
    assert sum(MASS_FRACTIONS) == pytest.approx(1.0, abs=1e-9)
    rig = Rig.default(body_mass=80.0)
    assert rig.masses.sum() == pytest.approx(80.0)
    assert rig.masses[BONES.index("LeftUpLeg")] == pytest.approx(0.1416 * 80)


def test_default_body_proportions():
    rig = Rig.default(1.75)
    joints = rig.forward_kinematics(rig.offsets[0], tf.quat_identity((16,)))
    top_of_head = joints[3, 2] + rig.segment_ends[3, 2]
    assert top_of_head == pytest.approx(1.75, abs=0.01)
    assert joints[12, 2] > 0 and joints[12, 2] < 0.1, "ankle just above the floor"
    assert joints[4, 1] > 0 > joints[7, 1], "left arm at +y"
    assert np.allclose(joints[[4, 5, 6], 2], joints[4, 2]), "T-pose arms horizontal"
    assert rig.segment_ends[12, 0] > 0, "feet point forward (+x)"


def test_default_rig_scales_with_height():
    a, b = Rig.default(1.5), Rig.default(1.8)
    assert np.allclose(a.offsets * 1.8 / 1.5, b.offsets)
    assert np.allclose(a.radii * 1.8 / 1.5, b.radii)


def test_rest_rig_is_symmetric_and_mirror_invariant():
    joints = Rig.default().forward_kinematics(Rig.default().offsets[0], tf.quat_identity((16,)))
    joints = joints + np.random.default_rng(1).normal(scale=0.01, size=joints.shape)
    rig = Rig.from_rest_joints(joints)
    assert rig.mirrored() == rig


def test_fk_and_gaps():
    rig = Rig.default()
    rng = np.random.default_rng(2)
    rot = tf.normalize(rng.normal(size=(5, 16, 4)))
    pos = rig.forward_kinematics(rng.normal(size=(5, 3)), rot)
    assert np.allclose(rig.joint_gaps(pos, rot), 0.0, atol=1e-12)
    moved = pos.copy()
    moved[:, BONES.index("LeftHand")] += [0.03, 0.04, 0.0]
    gaps = rig.joint_gaps(moved, rot)
    hand_pair = BONES.index("LeftHand") - 1
    assert np.allclose(gaps[:, hand_pair], 0.05)
    # The hand's own child? none: only its pair to the forearm changes.
    assert np.count_nonzero(gaps > 1e-9, axis=1).tolist() == [1] * 5


def test_rig_json_round_trip():
    rig = Rig.default(1.62, 58.0)
    assert Rig.from_dict(rig.to_dict()) == rig


def test_bad_rig_inputs():
    with pytest.raises(ValueError, match="shape"):
        Rig.from_rest_joints(np.zeros((15, 3)))
    with pytest.raises(ValueError, match="implausible body height"):
        Rig.from_rest_joints(np.zeros((16, 3)))
    with pytest.raises(ValueError, match="unknown bone"):
        bone_indices(["Hips", "Tail"])


def test_world_and_local_rotations_are_inverses():
    from actnet import transforms as tf
    from actnet.rig import PARENTS, local_rotations, world_rotations

    rng = np.random.default_rng(5)
    local = tf.rotvec_to_quat(rng.normal(size=(7, 16, 3)))
    world = world_rotations(local)
    for b in range(1, 16):  # the definition, bone by bone
        assert np.allclose(world[:, b], tf.quat_mul(world[:, PARENTS[b]], local[:, b]), atol=1e-12)
    assert np.degrees(tf.quat_between(local_rotations(world), local)).max() < 1e-6
