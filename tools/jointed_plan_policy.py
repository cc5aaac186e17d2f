"""A policy that carries its plan, distilled from the expert by DAgger: does it balance where a
policy that outputs only an action does not?

The expert (predictive sampling, :mod:`actnet.control.mpc`) keeps the jointed body up by
committing to a plan (offsets to the servos' reference targets at ``K`` knots over its
horizon) and perturbing it every control step; most of its action comes from that carried
plan, which a policy that sees only the state cannot know (docs/RESULTS.md, "An expert that
carries nothing"). Here the policy carries one too:

- it observes the state (``proprio``, as ``actnet/JointedTrack-v0``) and the plan it carries,
  ``(K, 37)`` in action units (1 = ``scale_rad``), and outputs a new plan: the carried plan
  plus the network's correction;
- it applies the new plan's first step and carries the plan moved on one control step;
- the expert labels every step by perturbing *the plan carried at that step* (its nominal),
  so the label depends on the state, the reference over the expert's horizon, the carried
  plan and the draw (the policy observes the reference one control step ahead);
- round 0: the expert drives (carrying its own plan); round r: the policy drives, the expert
  on a fraction ``beta ** r`` of the steps (its plan then becomes the carried one).

The ablation, on the same rows: a policy that observes the state alone and outputs the
label's first step (as ``actnet distill-jointed`` fits; but from round 1 on, these rows are
the plan-carrying policy's states and labels, not its own). After every round both drive
every clip alone; one JSON line per round (each clip: when it fell, its mean per-joint
error), printed and written to ``--out``.

``--agreement`` runs round 0 alone, planning every row twice with independent draws from the
same state and carried plan: the mean product of the two corrections (label − carried plan)
estimates the part of the correction that the row fixes, the rest being the draw. A policy
fitted to the first draw's corrections, scored against the second's, shows how much of that
part a fit learns (one JSON line per clip, then one of all the rows pooled, with the fit).

    .venv/bin/python tools/jointed_plan_policy.py --clips ../shared/mocap/{002_01,02_01}.bvh --seconds 4 \
        --rounds 3 [--samples 32 --sigma-rad 0.03 --elite 1] [--servo-stiffness-rad 0.2] [--eval-clips ...] --out plan.jsonl
    .venv/bin/python tools/jointed_plan_policy.py --agreement --clips ... --seconds 4 --out agree.jsonl
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from actnet.control.jointed_network import ServoReferenceController
from actnet.control.mpc import MPCConfig, SamplingMPC, _shifted_knots, _spline_weights
from actnet.motion.library import load_clip
from actnet.nn.jointed_distill import VAR_FLOOR, episode_seeds
from actnet.sim.joint_space import joint_reference
from actnet.sim.jointed_body import build_jointed
from actnet.sim.jointed_loop import run_jointed
from actnet.sim.jointed_metrics import summarize_jointed
from actnet.sim.servo import PD_ACTION_RAD, ServoGains


@dataclass
class MLP:
    """A tanh MLP in numpy (for the episodes' workers): ``weights[i] (in, out)``, ``biases[i]
    (out,)``; inputs normalised by ``mean`` and ``inv_std`` (and clipped to ±10)."""

    weights: list
    biases: list
    mean: np.ndarray
    inv_std: np.ndarray

    def __call__(self, x: np.ndarray) -> np.ndarray:
        h = np.clip((x - self.mean) * self.inv_std, -10, 10)
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = h @ w + b
            if i < len(self.weights) - 1:
                h = np.tanh(h)
        return h


@dataclass
class Policy:
    """``carries``: observes ``(state, carried plan)`` and outputs a correction to the carried
    plan ``(K·37,)``; else observes the state and outputs the action ``(37,)``."""

    net: MLP
    carries: bool


class PlanDAgger(ServoReferenceController):
    """The servos driven by the expert or by a :class:`Policy`, the expert labelling each step
    by perturbing the plan carried at that step (see the module docstring).

    Args:
        config: the expert's settings (``knots`` K, ``horizon_steps`` H; the knots must fall on
            whole control steps: H - 1 a multiple of K - 1).
        gains: the servos' gains.
        policy: what drives where the expert does not (None: the expert alone).
        expert_fraction: the chance the expert drives a step (its plan then is the one carried).
        noise_rad: Gaussian noise on the expert's targets where it drives, rad.
        seed: the expert's draws, and independently the noise and the choice of steps.
        label: whether the expert plans (and a row is kept) on the steps it does not drive.
        second_label: each row labelled again by an independent expert (``rows_second``).

    Rows, one per control step labelled, float32: ``rows_obs (O,)`` the state observed,
    ``rows_carried (K·37,)`` the plan carried into the step and ``rows_label (K·37,)`` the
    expert's plan's knots, both in action units (rad / ``scale_rad``), not clipped.
    """

    name = "plan-dagger"
    action_kind = "servo"

    def __init__(self, config: MPCConfig, gains: ServoGains, policy: Policy | None, expert_fraction: float, noise_rad: float, seed: int, label: bool = True, second_label: bool = False) -> None:
        if (config.horizon_steps - 1) % (config.knots - 1):
            raise ValueError(f"the knots must fall on whole control steps: horizon_steps - 1 ({config.horizon_steps - 1}) a multiple of knots - 1 ({config.knots - 1})")
        expert_seed, self.noise_seed = episode_seeds(seed)
        self.expert = SamplingMPC(replace(config, seed=expert_seed), gains)
        self.second_expert = SamplingMPC(replace(config, seed=expert_seed + 1), gains) if second_label else None
        super().__init__(gains, PD_ACTION_RAD)
        self.expert.scale_rad = self.scale_rad
        self.policy, self.expert_fraction, self.noise_rad, self.label = policy, expert_fraction, noise_rad, label

    def reset(self, body, reference) -> None:
        super().reset(body, reference)
        c = self.expert.config
        for expert in (self.expert, self.second_expert):
            if expert is not None:
                expert.reset(body, reference)
        self.spline = _spline_weights(c.knots, c.horizon_steps)  # (H, K)
        self.knot_at = np.round(np.linspace(0, c.horizon_steps - 1, c.knots)).astype(int)  # the knots' control steps
        self.carried = np.zeros((c.knots, body.model.nu))  # rad
        self.rng = np.random.default_rng(self.noise_seed)
        self.rows_obs, self.rows_carried, self.rows_label, self.rows_second = [], [], [], []

    def decide(self, obs) -> None:
        state = self.policy_observation(obs)[0]
        expert_drives = self.policy is None or self.rng.random() < self.expert_fraction
        if self.label or expert_drives:
            first_step = self._label(obs, state)
        if expert_drives:
            self.carried = self.expert.nominal.copy()  # its plan, moved on one step
            noise = self.rng.normal(0.0, self.noise_rad, self.action.shape) if self.noise_rad > 0 else 0.0
            self.action[:] = np.clip(first_step / self.scale_rad, -1, 1) + noise / self.scale_rad
        elif self.policy.carries:
            carried = self.carried / self.scale_rad
            knots = np.clip(carried + self.policy.net(np.concatenate([state, carried.ravel()])[None])[0].reshape(carried.shape), -1, 1)
            self.action[:] = knots[0]
            self.carried = _shifted_knots(self.spline @ (knots * self.scale_rad), len(knots))
        else:
            self.action[:] = np.clip(self.policy.net(state[None])[0], -1, 1)

    def _label(self, obs, state: np.ndarray) -> np.ndarray:
        """Plan from the carried plan (and again, independently, with ``second_label``) and
        keep the row; returns the (first) plan's first step ``(37,)`` rad."""
        frames = np.minimum(obs.step + (np.arange(self.expert.config.horizon_steps) + 1) * self.substeps, self.last)
        plans = [self._plan_from_carried(expert, obs, frames) for expert in (self.expert, self.second_expert) if expert is not None]
        knots = [(p[self.knot_at] / self.scale_rad).ravel().astype(np.float32) for p in plans]
        self.rows_obs.append(state)
        self.rows_carried.append((self.carried / self.scale_rad).ravel().astype(np.float32))
        self.rows_label.append(knots[0])
        if len(knots) > 1:
            self.rows_second.append(knots[1])
        return plans[0][0]

    def _plan_from_carried(self, expert: SamplingMPC, obs, frames: np.ndarray) -> np.ndarray:
        """``(H, 37)`` rad: ``expert``'s plan with the carried plan as its nominal (after it,
        the expert's nominal is that plan moved on one step)."""
        expert.nominal = self.carried.copy()
        return expert.plan(obs, frames)


@dataclass(frozen=True)
class Episode:
    """One episode: ``clip`` (a built-in name or a motion file), its first ``seconds`` (0: all
    of it), and :class:`PlanDAgger`'s settings."""

    clip: str
    seconds: float
    config: MPCConfig
    gains: ServoGains
    policy: Policy | None
    expert_fraction: float
    noise_rad: float
    seed: int
    label: bool = True
    second_label: bool = False


def run_episode(e: Episode) -> dict:
    """Run ``e``: when it fell (s, or None), its mean per-joint error (mm), the seconds driven,
    the wall time, its ``rows`` (``obs (T, O)``, ``carried (T, K·37)``, ``label (T, K·37)``,
    or None) and with ``second_label`` the ``second`` labels ``(T, K·37)``."""
    clip = load_clip(e.clip)
    clip = clip.first_seconds(min(e.seconds, clip.duration)) if e.seconds > 0 else clip
    body = build_jointed(clip.rig, servo=e.gains)
    controller = PlanDAgger(e.config, e.gains, e.policy, e.expert_fraction, e.noise_rad, e.seed, e.label, e.second_label)
    t0 = time.perf_counter()
    traj = run_jointed(body, joint_reference(clip, body), controller)
    s = summarize_jointed(traj)
    n = traj.num_steps
    rows = [np.asarray(r[:n], np.float32) for r in (controller.rows_obs, controller.rows_carried, controller.rows_label)] if controller.rows_obs else None
    second = np.asarray(controller.rows_second[:n], np.float32) if controller.rows_second else None
    return {"clip": Path(e.clip).stem, "fell": s["fell"], "first_fall_s": s["first_fall_s"], "mpjpe_mm": 1e3 * s["mpjpe_m"], "seconds": n * traj.dt, "wall_s": time.perf_counter() - t0, "rows": rows, "second": second}


#: What a report keeps of an episode it ran.
OUTCOME = ("clip", "fell", "first_fall_s", "mpjpe_mm", "seconds")


def run_all(episodes: list[Episode], workers: int) -> list[dict]:
    """:func:`run_episode` of each, in order, in ``workers`` processes."""
    if workers > 1 and len(episodes) > 1:
        with multiprocessing.get_context("spawn").Pool(min(workers, len(episodes))) as pool:
            return pool.map(run_episode, episodes, chunksize=1)
    return [run_episode(e) for e in episodes]


def fit(X: np.ndarray, y: np.ndarray, hidden=(256, 256), epochs: int = 100, obs_noise: float = 0.3, seed: int = 0) -> MLP:
    """An MLP fitted to ``y`` from ``X`` by mean squared error (AdamW, inputs with
    ``obs_noise`` standard deviations of noise, as ``actnet distill-jointed`` fits)."""
    import torch

    torch.manual_seed(seed)
    mean, inv_std = X.mean(0), 1.0 / np.sqrt(np.maximum(X.var(0), VAR_FLOOR))
    sizes = [X.shape[1], *hidden, y.shape[1]]
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(torch.nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(torch.nn.Tanh())
    net = torch.nn.Sequential(*layers)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=epochs)
    tx = torch.from_numpy(np.clip((X - mean) * inv_std, -10, 10).astype(np.float32))
    ty = torch.from_numpy(y.astype(np.float32))
    gen = torch.Generator().manual_seed(seed)
    for _ in range(epochs):
        order = torch.randperm(len(tx), generator=gen)
        for start in range(0, len(tx), 256):
            idx = order[start : start + 256]
            x = tx[idx] + obs_noise * torch.randn(len(idx), tx.shape[1], generator=gen)
            loss = torch.mean((net(x) - ty[idx]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
        sched.step()
    linears = [m for m in net if isinstance(m, torch.nn.Linear)]
    return MLP([m.weight.detach().numpy().T.copy() for m in linears], [m.bias.detach().numpy().copy() for m in linears], mean.astype(np.float32), inv_std.astype(np.float32))


def fit_both(rows: list, knots: int) -> tuple[Policy, Policy, dict]:
    """The plan-carrying policy and the ablation, fitted to the same rows (``knots`` per plan),
    and the mean squares (action units²) of their targets and of their errors on those rows."""
    obs, carried, label = (np.concatenate([r[i] for r in rows]) for i in range(3))
    carrying = Policy(fit(np.concatenate([obs, carried], 1), label - carried), carries=True)
    first = label.reshape(len(label), knots, -1)[:, 0]
    ablation = Policy(fit(obs, first), carries=False)
    return carrying, ablation, {
        "rows": len(obs), "label_ms": float(np.mean(label**2)), "correction_ms": float(np.mean((label - carried) ** 2)), "first_step_ms": float(np.mean(first**2)),
        "plan_fit_mse": float(np.mean((carrying.net(np.concatenate([obs, carried], 1)) - (label - carried)) ** 2)), "action_fit_mse": float(np.mean((ablation.net(obs) - first) ** 2)),
    }  # fmt: skip


def agreement(episodes: list[dict], with_fit: bool = False) -> dict:
    """How much of the corrections the rows of ``episodes`` fix (their rows pooled): the mean
    squares of the first labels' corrections and of the labels, and the mean products of the
    two independent draws' (the part a row fixes); ``with_fit`` also
    ``fit_against_second``: 1 − the mean squared error of a plan-carrying fit to the first
    draw's corrections, scored against the second draw's, over the second's mean square (the
    part a row fixes for a fit that learnt exactly that part; less for one that learnt the
    first draw's noise), and ``fit_against_first``, the same against what it was fitted to."""
    obs, carried, label = (np.concatenate([e["rows"][i] for e in episodes]) for i in range(3))
    second = np.concatenate([e["second"] for e in episodes])
    a, b = label - carried, second - carried
    out = {"rows": len(obs), "correction_ms": float(np.mean(a**2)), "corrections_product": float(np.mean(a * b)), "label_ms": float(np.mean(label**2)), "labels_product": float(np.mean(label * second))}
    if with_fit:
        x = np.concatenate([obs, carried], 1)
        pred = fit(x, a)(x)
        out |= {"fit_against_second": float(1 - np.mean((pred - b) ** 2) / np.mean(b**2)), "fit_against_first": float(1 - np.mean((pred - a) ** 2) / np.mean(a**2))}
    return out


def check_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Refuse settings that cannot run, before the minutes of planning (``--out``'s folder
    included: the results are written at the end of a round)."""
    if not args.out.parent.is_dir() or args.out.is_dir():
        parser.error(f"--out {args.out}: not a file in an existing folder")
    if args.seconds < 0 or args.rounds < 0 or args.workers < 1 or not 0.0 <= args.beta <= 1.0 or args.noise_rad < 0:
        parser.error(f"need --seconds >= 0, --rounds >= 0, --workers >= 1, 0 <= --beta <= 1 and --noise-rad >= 0, got {args.seconds}, {args.rounds}, {args.workers}, {args.beta} and {args.noise_rad}")
    if not args.servo_stiffness_rad > 0:
        parser.error(f"--servo-stiffness-rad must be > 0, got {args.servo_stiffness_rad}")
    try:
        MPCConfig(samples=args.samples, sigma_rad=args.sigma_rad, elite=args.elite, threads=1)
    except ValueError as exc:
        parser.error(str(exc))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", nargs="+", required=True, help="training clips (built-in names or motion files)")
    ap.add_argument("--eval-clips", nargs="*", default=[], help="clips evaluated too, never trained on")
    ap.add_argument("--seconds", type=float, default=4.0, help="each episode's first seconds of its clip (0: whole clips)")
    ap.add_argument("--rounds", type=int, default=3, help="DAgger rounds after the expert's round 0")
    ap.add_argument("--beta", type=float, default=0.5, help="round r lets the expert drive a fraction beta**r of the steps")
    ap.add_argument("--noise-rad", type=float, default=0.005, help="noise on the expert's targets where it drives, rad")
    ap.add_argument("--samples", type=int, default=MPCConfig().samples)
    ap.add_argument("--sigma-rad", type=float, default=MPCConfig().sigma_rad)
    ap.add_argument("--elite", type=int, default=MPCConfig().elite, help="the expert's plan is the mean of its this many cheapest candidates (less noisy labels)")
    ap.add_argument("--servo-stiffness-rad", type=float, default=0.2)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--agreement", action="store_true", help="only round 0, each row labelled twice by independent draws: how much of the expert's correction the row decides")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    check_args(ap, args)
    config = MPCConfig(samples=args.samples, sigma_rad=args.sigma_rad, elite=args.elite, threads=1)
    gains = ServoGains(stiffness_rad=args.servo_stiffness_rad)
    if args.agreement:
        got = run_all([Episode(c, args.seconds, config, gains, None, 1.0, args.noise_rad, args.seed + i, second_label=True) for i, c in enumerate(args.clips)], args.workers)
        with args.out.open("w") as out:
            settings = {"samples": args.samples, "elite": args.elite, "sigma_rad": args.sigma_rad}
            lines = [{"clip": g["clip"], "fell": g["fell"], "first_fall_s": g["first_fall_s"], "seconds": g["seconds"], **agreement([g]), **settings} for g in got]
            lines.append({"clip": "all", **agreement(got, with_fit=True), **settings})  # pooled, with the fit
            for line in lines:
                out.write(json.dumps(line) + "\n")
                print(json.dumps(line), flush=True)
        return
    rows: list = []
    policies = None
    with args.out.open("w") as out:
        for r in range(args.rounds + 1):
            t0 = time.perf_counter()
            fraction = 1.0 if policies is None else args.beta**r
            episodes = [Episode(c, args.seconds, config, gains, policies[0] if policies else None, fraction, args.noise_rad, args.seed + 7919 * r + i) for i, c in enumerate(args.clips)]
            got = run_all(episodes, args.workers)
            rows += [g["rows"] for g in got if g["rows"] is not None]
            carrying, ablation, fit_report = fit_both(rows, config.knots)
            policies = (carrying, ablation)
            report = {"round": r, "expert_fraction": fraction, "driven": [{k: g[k] for k in OUTCOME} for g in got], "fit": fit_report, "label_wall_s": time.perf_counter() - t0}
            for name, policy in (("plan", carrying), ("action", ablation)):
                evals = [Episode(c, args.seconds, config, gains, policy, 0.0, 0.0, args.seed, label=False) for c in args.clips + args.eval_clips]
                report[name] = [{k: g[k] for k in OUTCOME} for g in run_all(evals, args.workers)]
            out.write(json.dumps(report) + "\n")
            out.flush()
            summary = {name: [f"{e['clip']}:{'%.2f' % e['first_fall_s'] if e['fell'] else 'up %.0f' % e['mpjpe_mm']}" for e in report[name]] for name in ("plan", "action")}
            print(json.dumps({"round": r, "fit": fit_report, "driven": [f"{e['clip']}:{'%.2f' % e['first_fall_s'] if e['fell'] else 'up'}" for e in report["driven"]], **summary, "wall_s": round(time.perf_counter() - t0)}), flush=True)


if __name__ == "__main__":
    main()
