"""The joint-gap correction (actnet.control.chain) on the real free body."""

from __future__ import annotations

import numpy as np
import pytest

from actnet import transforms as tf
from actnet.control.chain import chain_velocities
from actnet.motion.library import load_clip, prepare


def _pose(seed: int):
    clip = prepare(load_clip("dance"))
    rng = np.random.default_rng(seed)
    t = rng.integers(0, clip.num_frames)
    target_pos, target_quat = clip.positions[t], clip.rotations[t]
    pos = target_pos + rng.normal(0, 0.02, (16, 3))  # joints pulled apart by 2 cm
    quat = tf.quat_mul(tf.rotvec_to_quat(rng.normal(0, 0.1, (16, 3))), target_quat)
    return clip, target_pos, target_quat, pos, quat, rng


def test_after_one_step_every_joint_sits_on_its_parents_segment():
    clip, target_pos, target_quat, pos, quat, rng = _pose(0)
    v, w, dt = rng.normal(0, 1.0, (16, 3)), rng.normal(0, 3.0, (16, 3)), 0.02
    out = chain_velocities(pos, quat, target_pos, target_quat, v, w, dt)
    new_pos = pos + out * dt
    new_quat = tf.quat_mul(tf.rotvec_to_quat(w * dt), quat)
    np.testing.assert_allclose(out[0], v[0])  # the Hips keep their velocity
    gaps = clip.rig.joint_gaps(new_pos, new_quat)
    assert gaps.max() < 1e-9
    assert clip.rig.joint_gaps(pos, quat).max() > 0.01  # they were open before


def test_amount_blends_and_zero_changes_nothing():
    _, target_pos, target_quat, pos, quat, rng = _pose(1)
    v, w = rng.normal(0, 1.0, (16, 3)), rng.normal(0, 3.0, (16, 3))
    np.testing.assert_allclose(chain_velocities(pos, quat, target_pos, target_quat, v, w, 0.02, 0.0), v)
    full = chain_velocities(pos, quat, target_pos, target_quat, v, w, 0.02, 1.0)
    half = chain_velocities(pos, quat, target_pos, target_quat, v, w, 0.02, 0.5)
    assert np.abs(half[1] - 0.5 * (v[1] + full[1])).max() < 1e-12  # the Spine: its parent is the root


def test_network_controller_with_correction_keeps_joints_closed_under_latency():
    from actnet.evaluate.harness import evaluate_run
    from actnet.nn.bundle import resolve_bundle

    clip = prepare(load_clip("kick"), seconds=3.0)
    ev = evaluate_run(clip, resolve_bundle(None), latency_steps=3, gap_correction=0.0, variants=(1.0,))  # the default: 1
    plain, corrected, ref = (ev.outcomes[k].summary for k in ("network", "network@gap1", "compensated"))
    assert corrected["gap_max_m"] < 1e-6 < plain["gap_max_m"]
    assert corrected["pos_err_mean_m"] == pytest.approx(ref["pos_err_mean_m"], rel=0.05)
