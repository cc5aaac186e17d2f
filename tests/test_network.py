"""The network controller: a bundle driving the follower in closed loop, in-process."""

import numpy as np
import pytest

from actnet.data.features import FeatureSpec
from actnet.motion.library import load_clip, prepare
from actnet.control.analytic import AnalyticController
from actnet.sim.loop import run
from actnet.sim.metrics import compute_metrics, summarize
from actnet.control.compensated import CompensatedController
from actnet.nn.windows import History
from actnet.control.network import NetworkController

from conftest import linear_bundle


def test_history_pads_with_the_first_row_then_slides():
    h = History(3, 2)
    assert h.push(np.array([1.0, 1.0])).tolist() == [[1, 1], [1, 1], [1, 1]]
    assert h.push(np.array([2.0, 2.0])).tolist() == [[1, 1], [1, 1], [2, 2]]
    h.push(np.array([3.0, 3.0]))
    assert h.push(np.array([4.0, 4.0])).tolist() == [[2, 2], [3, 3], [4, 4]]
    h.reset()
    assert h.push(np.array([5.0, 5.0]))[0].tolist() == [5, 5]


@pytest.mark.parametrize(
    "spec,kind",
    [(FeatureSpec("rotvec"), "actnet"), (FeatureSpec("rotvec"), "allforone"), (FeatureSpec("rotvec", heading_frame=True), "actnet")],
    ids=["actnet", "allforone", "heading-frame"],
)
def test_an_exact_linear_bundle_tracks_like_the_analytic_controller(tmp_path, spec, kind):
    bundle = linear_bundle(tmp_path / "b", spec, kind)
    clip = prepare(load_clip("dance"), seconds=4.0)
    net = run(clip, NetworkController(bundle))
    ref = run(clip, AnalyticController())
    s = summarize(net, compute_metrics(net, clip.rig))
    assert not s["broken"] and s["pos_err_mean_m"] < 1e-6 and s["rot_err_mean_deg"] < 1e-3
    assert np.allclose(net.commands, ref.commands, rtol=1e-4, atol=1e-4)


def test_bones_outside_a_subset_bundle_are_commanded_analytically(tmp_path):
    spec = FeatureSpec("rotvec", bones=("Hips", "LeftUpLeg"))
    bundle = linear_bundle(tmp_path / "b", spec)
    clip = prepare(load_clip("walk"), seconds=2.0)
    traj = run(clip, NetworkController(bundle))
    assert summarize(traj, compute_metrics(traj, clip.rig))["pos_err_mean_m"] < 1e-6


def test_latency_is_applied_to_the_network_controller(tmp_path):
    bundle = linear_bundle(tmp_path / "b", FeatureSpec("rotvec"))
    clip = prepare(load_clip("walk"), seconds=4.0)
    late = run(clip, NetworkController(bundle, predict=False), latency_steps=2)
    assert summarize(late, compute_metrics(late, clip.rig))["broken"], "the exact deadbeat copy breaks like the analytic one"
    # With the predictor it acts on the predicted present: the compensated controller exactly.
    predicted = run(clip, NetworkController(bundle), latency_steps=2)
    reference = run(clip, CompensatedController(2), latency_steps=2)
    assert not summarize(predicted, compute_metrics(predicted, clip.rig))["broken"]
    np.testing.assert_allclose(predicted.commands, reference.commands, rtol=1e-4, atol=1e-4 * np.abs(reference.commands).max())


def test_the_predictor_keeps_every_command_in_flight_at_long_latency(tmp_path):
    """At 40 steps of latency the predictor still integrates all 40 commands in flight (it
    once kept at most 32): its commands stay the compensated controller's."""
    bundle = linear_bundle(tmp_path / "b", FeatureSpec("rotvec"))
    clip = prepare(load_clip("idle"), seconds=2.0)
    predicted = run(clip, NetworkController(bundle), latency_steps=40)
    reference = run(clip, CompensatedController(40), latency_steps=40)
    np.testing.assert_allclose(predicted.commands, reference.commands, rtol=1e-4, atol=1e-4 * np.abs(reference.commands).max())
