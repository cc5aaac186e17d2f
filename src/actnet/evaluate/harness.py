"""Run a network controller and the references on the same clips under identical conditions.

Per run (a clip, plain or mirrored) three controllers play it with the same latency and, with
the collider dome, the same boxes (same seed): the network controller of a bundle, the
analytic (deadbeat) controller and the latency-compensated analytic controller, which is the
reference for what is achievable under that latency; with the dome also the switching
controller (compensated while free, the network in contact). Ratios are network / compensated.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..motion.clip import MotionClip
from ..control.chain import DEFAULT_GAP_CORRECTION
from ..control.compensated import CompensatedController
from ..control.analytic import AnalyticController
from ..sim.controllers import Controller
from ..sim.dome import ColliderDome, DomeOptions
from ..sim.loop import Trajectory, run
from ..sim.metrics import Metrics, compute_metrics, summarize
from ..control.network import NetworkController
from ..sim.scene import SceneOptions
from ..control.switching import SwitchingController

RATIO_KEYS = ("pos_err_mean_m", "rot_err_mean_deg", "gap_max_m", "track_err_mean_m")


@dataclass
class Outcome:
    """One controller on one run."""

    controller: str
    traj: Trajectory
    metrics: Metrics
    summary: dict


@dataclass
class RunEvaluation:
    """All controllers on one run, and the network / reference ratios."""

    clip: str
    outcomes: dict[str, Outcome] = field(default_factory=dict)

    @property
    def ratios(self) -> dict[str, float | None]:
        net, ref = self.outcomes["network"].summary, self.outcomes["compensated"].summary
        return {k: ratio(net[k], ref[k]) for k in RATIO_KEYS}

    def to_dict(self) -> dict:
        return {"clip": self.clip, **{name: o.summary for name, o in self.outcomes.items()}, "ratio_network_to_compensated": self.ratios}


def controllers(
    bundle: str | Path, latency_steps: int, predict: bool = True, switching: bool = False, gap_correction: float = DEFAULT_GAP_CORRECTION, variants: tuple[float, ...] = ()
) -> dict[str, Controller]:
    """The network controller and the references; with ``switching`` also the switching
    controller (the compensated controller while free, the network in contact); per value of
    ``variants`` another network controller with that gap correction (``network@gapG``)."""
    out: dict[str, Controller] = {
        "network": NetworkController(bundle, predict=predict, gap_correction=gap_correction),
        "analytic": AnalyticController(),
        "compensated": CompensatedController(latency_steps),
    }
    for g in variants:
        out[variant_name(g)] = NetworkController(bundle, predict=predict, gap_correction=g)
    if switching:
        out["switching"] = SwitchingController(bundle, predict=predict, free=CompensatedController(latency_steps), gap_correction=gap_correction)
    return out


def evaluate_run(
    clip: MotionClip, bundle: str | Path, latency_steps: int = 0, dome: DomeOptions | None = None, predict: bool = True,
    scene: SceneOptions = SceneOptions(), gap_correction: float = DEFAULT_GAP_CORRECTION, variants: tuple[float, ...] = (),
) -> RunEvaluation:
    """Every controller on ``clip`` (prepared), under identical conditions (``predict``: the
    network controller's latency predictor, see :mod:`actnet.control.network`; ``scene``: the
    physics settings, the dome's box added; ``gap_correction``: the network controller's, see
    :mod:`actnet.control.chain`; ``variants``: more network controllers, one per gap
    correction). With the dome the switching controller (:mod:`actnet.control.switching`) is
    evaluated too."""
    result = RunEvaluation(clip.label)
    ctrls = controllers(bundle, latency_steps, predict, switching=dome is not None, gap_correction=gap_correction, variants=variants)
    for name, ctrl in ctrls.items():
        hooks = [ColliderDome(dome)] if dome else []
        options = replace(scene, extra_worldbody=dome.xml() if dome else "")
        traj = run(clip, ctrl, options=options, latency_steps=latency_steps, hooks=hooks)
        m = compute_metrics(traj, clip.rig)
        result.outcomes[name] = Outcome(ctrl.name, traj, m, summarize(traj, m))
    return result


def ratio(network: float | None, reference: float | None) -> float | None:
    """``network / reference``; ``None`` where either is missing or the reference is at float
    precision (no latency, no contact: it gives no meaningful ratio)."""
    return network / reference if network is not None and reference and reference > 1e-9 else None


def variant_name(gap_correction: float) -> str:
    """The outcome name of the network controller with this gap correction."""
    return f"network@gap{gap_correction:g}"


def group_errors(metrics: Metrics) -> dict[str, np.ndarray]:
    """Mean position error over time ``(T,)`` m per bone group."""
    groups = {"torso and head": [0, 1, 2, 3], "arms": [4, 5, 6, 7, 8, 9], "legs": [10, 11, 12, 13, 14, 15]}
    return {g: metrics.pos_err[:, idx].mean(axis=1) for g, idx in groups.items()}
