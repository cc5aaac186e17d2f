"""The switching controller: free → the analytic (or compensated) controller, in contact and
for hold_s after → the network; both see every step."""

from __future__ import annotations

import numpy as np

from actnet.data.features import FeatureSpec
from actnet.evaluate.harness import evaluate_run
from actnet.motion.library import load_clip, prepare
from actnet.control.analytic import AnalyticController
from actnet.sim.dome import ColliderDome, DomeOptions
from actnet.sim.loop import run
from actnet.sim.scene import SceneOptions
from actnet.control.switching import SwitchingController

from conftest import linear_bundle


def test_network_in_charge_only_around_contacts(tmp_path):
    bundle = linear_bundle(tmp_path / "b", FeatureSpec("rotvec"))
    clip = prepare(load_clip("walk"), seconds=4.0)
    dome = DomeOptions(seed=1)
    ctrl = SwitchingController(bundle, hold_s=0.2)
    traj = run(clip, ctrl, options=SceneOptions(extra_worldbody=dome.xml()), hooks=[ColliderDome(dome)])
    contact = traj.contact
    assert contact.any() and 0 < ctrl.network_steps < traj.num_steps
    # The exact linear bundle commands what the analytic controller does, so the run is the
    # analytic one whichever is in charge.
    ref = run(clip, AnalyticController(), options=SceneOptions(extra_worldbody=dome.xml()), hooks=[ColliderDome(dome)])
    np.testing.assert_allclose(traj.commands, ref.commands, rtol=1e-4, atol=1e-4 * np.abs(ref.commands).max())
    # No contact, no network.
    free = SwitchingController(bundle)
    run(clip, free)
    assert free.network_steps == 0


def test_harness_evaluates_it_under_the_dome(tmp_path):
    bundle = linear_bundle(tmp_path / "b", FeatureSpec("rotvec"))
    clip = prepare(load_clip("wave"), seconds=3.0)
    ev = evaluate_run(clip, bundle, dome=DomeOptions(seed=2))
    assert set(ev.outcomes) == {"network", "analytic", "compensated", "switching"}
    s = ev.outcomes["switching"].summary
    assert s["hits"] >= 1 and s["unrecovered_hits"] == 0 and s["recovery_max_s"] is not None
    assert "switching" not in evaluate_run(clip, bundle).outcomes


def test_under_latency_the_free_controller_keeps_predicting(tmp_path):
    """With the compensated controller as the free one and the exact linear bundle (which,
    with its predictor, is the compensated controller too), switching back and forth gives the
    compensated run exactly: both predict from the commands really applied."""
    from actnet.control.compensated import CompensatedController

    bundle = linear_bundle(tmp_path / "b", FeatureSpec("rotvec"))
    clip = prepare(load_clip("walk"), seconds=4.0)
    dome = DomeOptions(seed=1)
    opts = SceneOptions(extra_worldbody=dome.xml())
    ctrl = SwitchingController(bundle, hold_s=0.1, free=CompensatedController(2))
    traj = run(clip, ctrl, options=opts, hooks=[ColliderDome(dome)], latency_steps=2)
    ref = run(clip, CompensatedController(2), options=opts, hooks=[ColliderDome(dome)], latency_steps=2)
    assert 0 < ctrl.network_steps < traj.num_steps
    np.testing.assert_allclose(traj.commands, ref.commands, rtol=1e-4, atol=1e-4 * np.abs(ref.commands).max())


def test_the_network_predicts_from_the_commands_applied_when_it_was_not_chosen(tmp_path):
    """With a free controller that commands otherwise (gain 0.5), the network's predictor holds
    the commands really applied, not its own."""
    from actnet.control.compensated import CompensatedController

    bundle = linear_bundle(tmp_path / "b", FeatureSpec("rotvec"))
    clip = prepare(load_clip("walk"), seconds=2.0)
    ctrl = SwitchingController(bundle, hold_s=0.1, free=CompensatedController(2, gain=0.5))
    traj = run(clip, ctrl, latency_steps=2)  # no contact: the free controller applies every step
    sent = np.stack(ctrl.network.predictor._sent_v[-3:])
    np.testing.assert_allclose(sent, traj.commands[-3:, :, :3], atol=1e-9)
