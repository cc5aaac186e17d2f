"""The latency-compensated analytic controller: stable where the deadbeat one breaks."""

import numpy as np
import pytest

from actnet.motion.library import load_clip, prepare
from actnet.control.compensated import CompensatedController
from actnet.control.analytic import AnalyticController
from actnet.sim.loop import run
from actnet.sim.metrics import compute_metrics, summarize

from conftest import static_clip


def metrics(clip, controller, latency, **kw):
    traj = run(clip, controller, latency_steps=latency, **kw)
    return traj, summarize(traj, compute_metrics(traj, clip.rig))


@pytest.mark.parametrize("latency", [1, 2, 3])
def test_an_error_is_closed_in_latency_plus_one_steps(latency):
    clip = static_clip(seconds=2.0)
    offset = np.random.default_rng(0).normal(scale=0.02, size=(16, 3))
    traj, s = metrics(clip, CompensatedController(latency), latency, initial_offset=offset)
    err = np.linalg.norm(traj.pos - traj.target_pos[:1], axis=-1).max(axis=1)
    assert err[latency + 1] < 1e-9 and err[-1] < 1e-9 and not s["broken"]


def test_without_latency_it_is_the_analytic_controller():
    clip = prepare(load_clip("dance"), seconds=3.0)
    a, _ = metrics(clip, CompensatedController(0), 0)
    b, _ = metrics(clip, AnalyticController(), 0)
    assert np.allclose(a.commands, b.commands, atol=1e-9)


def test_two_steps_of_latency_on_a_moving_clip():
    clip = prepare(load_clip("dance"))
    _, analytic = metrics(clip, AnalyticController(), 2)
    _, comp = metrics(clip, CompensatedController(2), 2)
    _, comp_flat = metrics(clip, CompensatedController(2, extrapolate=False), 2)
    assert analytic["broken"]
    assert not comp["broken"] and comp["gap_max_m"] < 0.02
    assert comp["pos_err_mean_m"] < comp_flat["pos_err_mean_m"], "extrapolating the target helps"


def test_the_predicted_groundtruth_is_a_connected_body():
    """The target is extrapolated in joint space, so a deadbeat follower that reaches it holds
    together however fast the limbs swing (bone by bone, the kick's shin left the knee)."""
    from actnet import transforms as tf
    from actnet.control.compensated import extrapolate_pose

    from conftest import synthetic_clip

    clip = synthetic_clip(amplitude=2.0)
    pos, quat = extrapolate_pose(clip.positions[9], clip.rotations[9], clip.positions[10], clip.rotations[10], 3)
    assert clip.rig.joint_gaps(pos, quat).max() < 1e-9
    # Constant joint rates: the extrapolated local rotation continues the observed one.
    from actnet.rig import local_rotations

    step = tf.quat_mul(local_rotations(clip.rotations[10]), tf.quat_conj(local_rotations(clip.rotations[9])))
    expected = tf.quat_mul(tf.rotvec_to_quat(3 * tf.quat_to_rotvec(step)), local_rotations(clip.rotations[10]))
    assert np.degrees(tf.quat_between(local_rotations(quat), expected)).max() < 1e-6
    _, s = metrics(prepare(clip), CompensatedController(2), 2)
    assert not s["broken"] and s["gap_max_m"] < 1e-6
