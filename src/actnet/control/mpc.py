"""Model-predictive control of the jointed body on its servos: predictive sampling (the
simplest planner of MuJoCo MPC) over MuJoCo's own rollouts, with no assist.

A plan is, per control step of a horizon of ``H`` steps, offsets ``delta (nu,)`` rad added to
the servos' targets on the reference (the zero plan is the servos on the reference,
``--controller servo``); it is a piecewise-linear spline through ``K`` knots spread over the
horizon. Once per control step, from the state it sees:

1. candidates: the nominal plan, the zero plan, and ``N - 2`` Gaussian perturbations of the
   nominal (``sigma_rad`` per knot and servo). The nominal is the last step's best plan moved
   on one control step (``nominal="plan"``); that plan shifted to start at the action decided
   at the last control step (``"anchored"``: for a distillation, where a policy may have
   decided that action); that action held over the horizon (``"hold"``); or the zero plan
   (``"zero"``: nothing carried from step to step). The expert's action is mostly its
   nominal's first step (docs/RESULTS.md, "What the expert's action depends on"): anchored or
   held, that first step is an action a policy can observe (the anchored plan's shape over the
   horizon it cannot; holding carries none, and plans worse); from the zero plan the action
   is a function of the state, the time (where the reference is) and the draw alone. With
   ``iterations`` R > 1 the step samples R rounds: each round's candidates perturb the last
   round's best (the mean of its ``elite`` cheapest), with perturbations
   :data:`ITERATION_SHRINK` times the last's, so a planner that carries nothing can still
   refine its plan within the step;
2. each is rolled out ``H`` control steps in MuJoCo (``mujoco.rollout``, in C, across
   threads), from the present state of the whole model: a box of the collider dome already
   in flight is in the prediction (with ``rollout_noise_rad``, all under one draw of noise
   on their targets);
3. cost of a rollout: over the horizon's control steps, the mean squared distance of the 16
   bones from the reference's at that time (m²), plus ``fall_cost`` for each step the body
   counts as fallen (:func:`~actnet.sim.jointed_metrics.fall_mask`), plus ``effort_cost``
   times the plan's mean squared offset (rad²);
4. the cheapest plan's first step (of the last round) goes to the servos (with ``elite``
   K > 1: the mean of the K cheapest plans, the cross-entropy method's update); that plan,
   moved on one step, is what the next step's ``"plan"`` and ``"anchored"`` nominals start
   from (``"hold"`` and ``"zero"`` do not use it).

That first step is :meth:`SamplingMPC.decide`'s action, of the kind ``"servo"`` (offsets to
the servos' reference targets in units of ``scale_rad``, :func:`~actnet.sim.servo.offset_targets`):
the action a policy distilled from it (:mod:`actnet.nn.jointed_distill`) learns.

It plans with the same model it acts on, so its predictions are exact but for what it cannot
know (a box thrown later). It is slower than real time (32 rollouts of 0.5 s per 20 ms step:
figures in docs/RESULTS.md), an expert for a policy to learn from, not a controller for 50 Hz.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from ..sim.joint_space import JointReference
from .jointed_network import ServoReferenceController
from ..sim.jointed_body import JointedBody
from ..sim.jointed_loop import JointObservation
from ..sim.jointed_metrics import fall_mask
from ..sim.servo import ServoGains, servo_targets


#: What the candidates perturb (:attr:`MPCConfig.nominal`).
NOMINALS = ("plan", "anchored", "hold", "zero")

#: How much smaller each round's perturbations are than the last's (:attr:`MPCConfig.iterations`).
ITERATION_SHRINK = 0.5


@dataclass(frozen=True)
class MPCConfig:
    """Predictive sampling's settings.

    Attributes:
        samples: candidate plans per round of sampling (N, at least 2: the nominal and
            zero; one round per control step unless ``iterations`` says more).
        horizon_steps: control steps each candidate is rolled out (H; 25: 0.5 s at 50 Hz).
        knots: spline knots over the horizon (K, at least 2).
        sigma_rad: standard deviation of a knot's perturbation, rad per servo.
        fall_cost: added to a rollout's cost for each control step fallen (m² units).
        effort_cost: weight of a plan's mean squared offset (rad²) per control step, in m²
            per rad²: it keeps the offsets near zero where the reference's own targets do.
            Without it (0) the offsets wander (0.36 to 0.55 of 0.5 rad RMS on the walk, squat
            and dance) and track worse (walk 103 mm against 29 mm at 0.3: docs/RESULTS.md).
        elite: how many of the cheapest candidates the plan averages (1: the cheapest alone,
            predictive sampling; more: the mean of the ``elite`` cheapest, the cross-entropy
            method's update, which moves the plan less from one step to the next).
        nominal: what the candidates perturb: ``"plan"``, the last step's best plan moved on
            one control step; ``"anchored"``, that plan shifted by a constant so that it
            starts at the action in :attr:`SamplingMPC.action` when it plans (the one decided
            at the last control step; a distillation puts there the last step's decision,
            whoever made it, without its noise); ``"hold"``, that action held over the
            horizon; ``"zero"``, the zero plan (the servos on the reference), every step.
        iterations: rounds of sampling per control step (R, at least 1), ``samples``
            candidates each: a round perturbs the last round's best plan (the mean of its
            ``elite`` cheapest) by :data:`ITERATION_SHRINK` times the last round's
            ``sigma_rad``. R rounds cost R times the rollouts of one.
        rollout_noise_rad: standard deviation of Gaussian noise on every candidate's servo
            targets in its rollout, rad, drawn per control step and servo, the same draw for
            all candidates (common random numbers: they are compared on the same
            disturbance); 0: none. Meant to pick plans robust to errors of that size in what
            is applied, such as a policy's imitation error (one draw at 0.005 rad did not
            help: docs/RESULTS.md).
        threads: MuJoCo rollout threads.
        seed: the perturbations' random seed (a run is reproducible).
    """

    samples: int = 32
    horizon_steps: int = 25
    knots: int = 3
    sigma_rad: float = 0.03
    fall_cost: float = 1.0
    effort_cost: float = 0.3
    elite: int = 1
    nominal: str = "plan"
    rollout_noise_rad: float = 0.0
    iterations: int = 1
    threads: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        if self.samples < 2 or self.horizon_steps < 1 or self.knots < 2 or self.threads < 1 or self.iterations < 1 or not 1 <= self.elite <= self.samples:
            raise ValueError(f"need samples >= 2, horizon_steps >= 1, knots >= 2, threads >= 1, iterations >= 1, 1 <= elite <= samples, got {self}")
        if not (self.sigma_rad >= 0 and self.fall_cost >= 0 and self.effort_cost >= 0 and self.rollout_noise_rad >= 0):
            raise ValueError(f"sigma_rad, fall_cost, effort_cost and rollout_noise_rad must be >= 0, got {self.sigma_rad}, {self.fall_cost}, {self.effort_cost} and {self.rollout_noise_rad}")
        if self.nominal not in NOMINALS:
            raise ValueError(f"nominal must be one of {', '.join(NOMINALS)}, got {self.nominal!r}")


class SamplingMPC(ServoReferenceController):
    """The servos driven by predictive sampling (see the module docstring; ``--controller mpc``).

    Args:
        config: the planner's settings.
        gains: the servos' gains (the body must carry them).
    """

    name = "mpc"
    action_kind = "servo"  # its plans are offsets to the servos' targets on the reference

    def __init__(self, config: MPCConfig = MPCConfig(), gains: ServoGains = ServoGains()) -> None:
        super().__init__(gains)
        self.config = config
        if config.samples != MPCConfig.samples:  # as --controller names it (mpc:N sets the samples alone)
            self.name = f"mpc:{config.samples}"

    def reset(self, body: JointedBody, reference: JointReference) -> None:
        super().reset(body, reference)  # the gains checked; substeps, last frame
        c, m = self.config, body.model
        self.reference_ctrl = np.zeros((reference.num_frames, m.nu))  # the servos on the reference, per physics frame
        for k in range(reference.num_frames):
            servo_targets(body, reference.qpos[k], reference.qvel[k], self.reference_ctrl[k])
        self.nominal = np.zeros((c.knots, m.nu))
        self.rng = np.random.default_rng(c.seed)
        self.spline = _spline_weights(c.knots, c.horizon_steps)  # (H, K)
        self.datas = [mujoco.MjData(m) for _ in range(c.threads)]
        self.scratch = mujoco.MjData(m)
        self.spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self.state = np.empty(mujoco.mj_stateSize(m, self.spec))
        self.costs: list[float] = []  # the last round's cheapest candidate's cost (not the elite mean's), per plan

    def decide(self, obs: JointObservation) -> None:
        """The plan's first step (:meth:`plan`), as a servo-offset action (rad / ``scale_rad``)."""
        frames = np.minimum(obs.step + (np.arange(self.config.horizon_steps) + 1) * self.substeps, self.last)
        self.action[:] = self.plan(obs, frames)[0] / self.scale_rad

    def plan(self, obs: JointObservation, frames: np.ndarray) -> np.ndarray:
        """The last round's cheapest candidate's offsets ``(H, nu)`` rad (the mean of the ``elite``
        cheapest) for the control steps ending at the reference's physics frames
        ``frames (H,)``; keeps it as the next nominal."""
        c = self.config
        if c.nominal == "hold":
            self.nominal[:] = self.action * self.scale_rad  # the action decided at the last control step
        elif c.nominal == "anchored":
            self.nominal += self.action * self.scale_rad - self.nominal[0]
        elif c.nominal == "zero":
            self.nominal[:] = 0.0
        centre, disturbance = self.nominal, None
        for r in range(c.iterations):
            knots = np.repeat(centre[None], c.samples, axis=0)
            knots[2:] += c.sigma_rad * ITERATION_SHRINK**r * self.rng.standard_normal(knots[2:].shape)
            knots[1] = 0.0  # the servos on the reference
            plans = np.einsum("hk,nku->nhu", self.spline, knots)  # (N, H, nu)
            if disturbance is None and c.rollout_noise_rad > 0:  # one disturbance for all candidates, all rounds
                disturbance = c.rollout_noise_rad * self.rng.standard_normal(plans.shape[1:])
            cost = self._plan_costs(obs, frames, plans, disturbance)
            best = np.argsort(cost, kind="stable")[: c.elite]
            centre = knots[best].mean(axis=0)
        self.costs.append(float(cost[best[0]]))
        plan = plans[best[0]] if c.elite == 1 else plans[best].mean(axis=0)
        self.nominal = _shifted_knots(plan, c.knots)
        return plan

    def _plan_costs(self, obs: JointObservation, frames: np.ndarray, plans: np.ndarray, disturbance: np.ndarray | None) -> np.ndarray:
        """``(N,)`` the cost of each plan ``(N, H, nu)`` rad rolled out from the observed
        state, with ``disturbance (H, nu)`` rad on every candidate's targets (or none): the
        tracking cost of :meth:`_costs` (m², with ``fall_cost`` per fallen step) plus
        ``effort_cost`` times the plan's mean squared offset (rad²), summed over the horizon."""
        targets = self.reference_ctrl[frames][None] + plans
        if disturbance is not None:
            targets = targets + disturbance
        states = self._rollouts(obs, np.repeat(targets, self.substeps, axis=1))
        return self._costs(states, frames) + self.config.effort_cost * np.mean(plans**2, axis=2).sum(axis=1)

    def _rollouts(self, obs: JointObservation, ctrl: np.ndarray) -> np.ndarray:
        """``(N, H·substeps, nstate)`` full-physics states of the candidates' rollouts from
        the observed state of the whole model."""
        from mujoco import rollout

        m, d = self.body.model, self.scratch
        d.qpos[:], d.qvel[:] = obs.qpos, obs.qvel
        mujoco.mj_getState(m, d, self.state, self.spec)
        warm = obs.live.qacc_warmstart if obs.live is not None else None
        states, _ = rollout.rollout(m, self.datas, np.tile(self.state, (len(ctrl), 1)), ctrl, initial_warmstart=warm)
        return states

    def _costs(self, states: np.ndarray, frames: np.ndarray) -> np.ndarray:
        """``(N,)`` each rollout's cost: per control step, the bones' mean squared distance
        from the reference's (m²), plus ``fall_cost`` when fallen."""
        m, d, body = self.body.model, self.scratch, self.body
        n, h = len(states), len(frames)
        pos = np.empty((n, h, 16, 3))
        ends = states[:, self.substeps - 1 :: self.substeps, 1 : 1 + m.nq]  # qpos at each control step's end
        for i in range(n):
            for j in range(h):
                d.qpos[:] = ends[i, j]
                mujoco.mj_kinematics(m, d)
                pos[i, j] = d.xpos[body.body_ids]
        target = self.reference.positions[frames][None]
        err = np.mean(np.sum((pos - target) ** 2, axis=-1), axis=-1)  # (N, H) m²
        return (err + self.config.fall_cost * fall_mask(pos, target)).sum(axis=1)


def _spline_weights(knots: int, steps: int) -> np.ndarray:
    """``(steps, knots)``: the weights of a piecewise-linear spline through ``knots`` evenly
    spread over control steps ``0 .. steps - 1``."""
    at = np.linspace(0, steps - 1, knots) if steps > 1 else np.zeros(knots)
    w = np.zeros((steps, knots))
    for i in range(steps):
        j = min(int(np.searchsorted(at, i, side="right")) - 1, knots - 2)
        span = at[j + 1] - at[j]
        a = (i - at[j]) / span if span > 0 else 0.0
        w[i, j], w[i, j + 1] = 1 - a, a
    return w


def _shifted_knots(plan: np.ndarray, knots: int) -> np.ndarray:
    """``(knots, nu)``: the knots of ``plan (H, nu)`` moved on one control step (the last
    step held)."""
    h = len(plan)
    at = np.linspace(0, h - 1, knots) if h > 1 else np.zeros(knots)
    idx = np.minimum(np.round(at).astype(int) + 1, h - 1)
    return plan[idx].copy()
