"""``actnet train-jointed``: PPO on ``actnet/JointedTrack-v0`` (PD targets or servo offsets, from
scratch or fine-tuning a bundle), written as a policy bundle."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Optional

import typer

from .common import SEED_MAX, USER_ERRORS, JointServoStiffness, fail, out


def train_jointed_command(
    out_dir: Annotated[Path, typer.Argument(metavar="OUT", help="The policy bundle folder to write (replaced if it holds one).")],
    clip: Annotated[Optional[list[str]], typer.Option("--clip", help="A training clip (built-in, bundled, motion file or folder); repeat it. Default: the built-in clips.", show_default=False)] = None,
    steps: Annotated[int, typer.Option(min=1, help="Environment steps in all (20 ms control steps over all environments).")] = 2_000_000,
    envs: Annotated[int, typer.Option(min=1, max=64, help="Environments stepped side by side (one process each when more than one).")] = 2,
    hidden: Annotated[Optional[str], typer.Option(help="Hidden layer widths of the policy and the value function, comma-separated (default: 256,256, or --init's).", show_default=False)] = None,
    n_steps: Annotated[int, typer.Option(min=8, help="Steps per environment per PPO update.")] = 2048,
    batch_size: Annotated[int, typer.Option(min=8, help="PPO minibatch size.")] = 256,
    epochs: Annotated[int, typer.Option(min=1, help="PPO epochs per update.")] = 5,
    gamma: Annotated[float, typer.Option(min=0.5, max=0.9999, help="Discount per 20 ms control step (0.99: a horizon of about 2 s).")] = 0.95,
    learning_rate: Annotated[float, typer.Option(min=1e-7, max=1e-2, help="Adam's learning rate.")] = 5e-5,
    log_std: Annotated[float, typer.Option(min=-5.0, max=1.0, help="Initial log standard deviation of the exploration noise, in action units (1 = PD_ACTION_RAD); the servos are stiff, and noise of 0.05 (-3.0) already halves the zero action's episodes.")] = -3.0,
    mirrors: Annotated[bool, typer.Option("--mirrors/--no-mirrors", help="Also train on each clip's mirror image.")] = True,
    warps: Annotated[str, typer.Option(help="Time-warp factors each clip is also played at, comma-separated ('' for none).")] = "0.8,1.25",
    latency_steps: Annotated[int, typer.Option(min=0, help="Observation latency in control steps.")] = 0,
    dome: Annotated[bool, typer.Option("--dome", help="Throw the collider dome's boxes at the body during training.")] = False,
    episode_seconds: Annotated[float, typer.Option(min=0.1, help="Longest episode, s.")] = 10.0,
    seed: Annotated[int, typer.Option(min=0, max=SEED_MAX, help="Seeds the networks and the environments.")] = 0,
    ray: Annotated[Optional[str], typer.Option(help="Step the environments in Ray actors: 'local' (start Ray here), 'auto' or a cluster ADDRESS; PPO's updates stay here.")] = None,
    checkpoint_steps: Annotated[Optional[int], typer.Option(min=1, help="Also write the bundle every this many steps (a run stopped early keeps its last one).", show_default=False)] = None,
    init: Annotated[Optional[Path], typer.Option(help="Fine-tune this policy bundle (e.g. one distill-jointed wrote; 'pretrained': the shipped one): PPO starts from its network and holds its normaliser; --action, --previous-action, --hidden and --servo-stiffness-rad default to its own.", show_default=False)] = None,
    action: Annotated[Optional[str], typer.Option(help="The action: 'pd' (residual PD targets) or 'servo' (offsets to the servos' targets, distill-jointed's); default: pd, or --init's.", show_default=False)] = None,
    previous_action: Annotated[Optional[bool], typer.Option("--previous-action/--no-previous-action", help="The policy also observes its last action (default: no, or --init's).", show_default=False)] = None,
    critic_warmup: Annotated[int, typer.Option(min=0, help="Environment steps at the start in which only the value function learns, the policy held (for --init; in whole updates of --n-steps x --envs steps, ending before --steps).")] = 0,
    servo_stiffness_rad: JointServoStiffness = None,
) -> None:
    """Train a policy for the jointed body with PPO (stable-baselines3) on the DeepMimic reward
    of actnet/JointedTrack-v0, acting through the joints' servos (PD targets or servo offsets)
    with no assist; write it as a policy
    bundle (bundle.json + weights.safetensors + model.onnx) that `simulate --body jointed
    --controller network:OUT` and `evaluate --body jointed OUT CLIP...` run. With --init,
    fine-tune a bundle's policy (a distilled one, say) on its own closed loop."""
    from ..nn.jointed_ppo import PPOConfig, TaskConfig, train_ppo
    from ..sim.servo import ServoGains

    try:
        if init is not None:
            from ..nn.bundle import resolve_bundle

            init = resolve_bundle(init, body="jointed")  # 'pretrained': the shipped policy
        start = _init_layout(init) if init is not None else {"action": "pd", "previous_action": False, "hidden": "256,256", "servo": ServoGains(), "lookahead": ()}
        servo = start["servo"] if servo_stiffness_rad is None else replace(start["servo"], stiffness_rad=servo_stiffness_rad)
        task = TaskConfig(clips=tuple(clip or ()), mirrors=mirrors, warps=_floats(warps, "--warps"), latency_steps=latency_steps, dome=dome, episode_seconds=episode_seconds, action=action or start["action"], previous_action=start["previous_action"] if previous_action is None else previous_action, servo=servo, lookahead=start["lookahead"])
        ppo = PPOConfig(steps=steps, envs=envs, hidden=_widths(start["hidden"] if hidden is None else hidden), n_steps=n_steps, batch_size=batch_size, epochs=epochs, gamma=gamma, learning_rate=learning_rate, log_std_init=log_std, critic_warmup_steps=critic_warmup, seed=seed)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None

    def progress(done: int, seconds: float | None, reward: float | None) -> None:
        length = "-" if seconds is None else f"{seconds:.2f} s"
        per_step = "-" if reward is None else f"{reward:.3f}"
        out.print(f"{done:>10,} steps  episode {length}  reward/step {per_step}")

    try:
        result = train_ppo(out_dir, task, ppo, progress, checkpoint_steps, ray, init)
    except USER_ERRORS as exc:
        fail(exc)
    out.print(f"wrote {result.bundle}: {result.steps:,} steps in {result.wall_seconds:.0f} s ({result.steps / result.wall_seconds:,.0f} steps/s)")


def _init_layout(path: Path) -> dict:
    """``--init``'s action kind, previous-action flag, lookahead, hidden widths (``--hidden``'s form) and
    servo gains, the defaults of the options left out."""
    from ..nn.policy_bundle import load_policy_bundle

    bundle = load_policy_bundle(path)
    hidden = ",".join(str(w) for w in bundle.meta["architecture"]["hidden"])
    return {"action": bundle.action_kind, "previous_action": bundle.previous_action, "hidden": hidden, "servo": bundle.gains, "lookahead": bundle.lookahead}


def _resumed_servo(resume: Path | None):
    """The gains of the dataset ``--resume`` names (the default ones without it)."""
    from ..nn.jointed_distill import dataset_servo
    from ..sim.servo import ServoGains

    if resume is None:
        return ServoGains()
    from ..data.store import load_dataset

    try:
        return dataset_servo(resume, load_dataset(resume).meta.get("servo"))
    except USER_ERRORS as exc:
        fail(exc)


def _floats(text: str, option: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ValueError(f"{option}: comma-separated numbers, got {text!r}") from None
    if any(not (math.isfinite(v) and v > 0) for v in values):
        raise ValueError(f"{option}: every value must be a finite positive number, got {text!r}")
    return values


#: The widest hidden layer ``--hidden`` takes.
MAX_WIDTH = 4096


def _widths(text: str) -> tuple[int, ...]:
    """``--hidden``: one or more whole layer widths in [1, MAX_WIDTH]."""
    try:
        widths = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--hidden: comma-separated whole numbers (layer widths), got {text!r}") from None
    if not all(1 <= w <= MAX_WIDTH for w in widths):
        raise ValueError(f"--hidden: every width must be in [1, {MAX_WIDTH}], got {text!r}")
    return widths


def _steps(text: str, option: str) -> tuple[int, ...]:
    """``'3,10'`` as ``(3, 10)`` (``''``: none)."""
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ValueError(f"{option}: whole numbers of control steps, comma-separated, got {text!r}") from None


def distill_jointed_command(
    out_dir: Annotated[Path, typer.Argument(metavar="OUT", help="The policy bundle folder to write after every round (replaced if it holds one).")],
    clip: Annotated[Optional[list[str]], typer.Option("--clip", help="A training clip (built-in, bundled, motion file or folder); repeat it. Default: the built-in clips.", show_default=False)] = None,
    rounds: Annotated[int, typer.Option(min=0, max=100, help="DAgger rounds to run (round 0: the expert drives alone; 0 with --resume: only refit its rows).")] = 4,
    beta: Annotated[float, typer.Option(min=0.0, max=1.0, help="Round r lets the expert drive a fraction beta^r of the steps, the policy the rest.")] = 0.5,
    noise: Annotated[float, typer.Option(min=0.0, max=1.0, help="Gaussian noise on the expert's servo targets where it drives, rad (DART; on the default servos 0.02 fells it on every moving clip measured, on servos of 0.2 rad it does not: docs/RESULTS.md).")] = 0.005,
    hidden: Annotated[str, typer.Option(help="Hidden layer widths of the policy, comma-separated.")] = "256,256",
    epochs: Annotated[int, typer.Option(min=1, help="Epochs of the fit after every round (over all rows so far).")] = 100,
    obs_noise: Annotated[float, typer.Option(min=0.0, max=10.0, help="The fit's input noise, in standard deviations of each observation column.")] = 0.3,
    weight_decay: Annotated[float, typer.Option(min=0.0, max=1.0, help="The fit's weight decay (AdamW).")] = 0.01,
    batch_size: Annotated[int, typer.Option(min=1, help="The fit's minibatch size.")] = 256,
    learning_rate: Annotated[float, typer.Option(min=1e-7, max=1.0, help="Adam's learning rate (cosine decay over the epochs).")] = 1e-3,
    samples: Annotated[int, typer.Option(min=2, help="The expert's candidate plans per control step.")] = 32,
    horizon: Annotated[int, typer.Option(min=1, help="The expert's horizon, control steps.")] = 25,
    sigma: Annotated[float, typer.Option(min=0.0, max=1.0, help="The expert's perturbation of its plan's knots, rad (one standard deviation per servo; see MPCConfig.sigma_rad).")] = 0.03,
    effort_cost: Annotated[float, typer.Option(min=0.0, help="The expert's cost of its plans' mean squared offset, m² per rad² (see MPCConfig).")] = 0.3,
    elite: Annotated[int, typer.Option(min=1, help="The expert's plan is the mean of its this many cheapest candidates (1: the cheapest alone; see MPCConfig).")] = 1,
    nominal: Annotated[str, typer.Option(help="What the expert's candidates perturb: 'plan' (its last best plan, moved on one step), 'anchored' (that plan shifted to start at the action decided at the last step, whoever chose it: what a policy observing --previous-action can follow), 'hold' (that action held) or 'zero' (the servos on the reference: nothing carried from step to step, so its action depends on the state, the time and the draw alone); see MPCConfig.")] = "plan",
    iterations: Annotated[int, typer.Option(min=1, max=64, help="The expert's rounds of sampling per control step, --samples candidates each, each round perturbing the last round's best by half the last's --sigma (see MPCConfig.iterations).")] = 1,
    servo_stiffness_rad: JointServoStiffness = None,
    rollout_noise: Annotated[float, typer.Option(min=0.0, max=1.0, help="Gaussian noise on the servo targets in the expert's rollouts, rad, the same draw for all its candidates: meant to pick plans robust to such errors (one draw at 0.005 did not help: docs/RESULTS.md; see MPCConfig).")] = 0.0,
    previous_action: Annotated[bool, typer.Option("--previous-action/--no-previous-action", help="The policy also observes the action decided at the last control step (with --nominal anchored or hold).")] = False,
    takeover: Annotated[float, typer.Option(min=0.0, max=10.0, help="In every round a policy drives: the expert takes over where the body's Hips stray this far from the reference's, m (0: never), and drives --takeover-steps control steps from there (HG-DAgger).")] = 0.0,
    takeover_steps: Annotated[int, typer.Option(min=1, help="Control steps the expert drives after the body strayed (--takeover).")] = 25,
    lookahead: Annotated[str, typer.Option(help="The policy also observes the reference this many control steps ahead, comma-separated, each at least 2 (e.g. '3,10'; '' for none): the motion coming, which the expert plans against. actnet's remote client (--controller remote:) computes only the observation with no lookahead or with 3,10.")] = "",
    segment_seconds: Annotated[float, typer.Option(min=0.0, help="Rounds after the first also start an episode every this many seconds of each clip, s (0: whole clips only).")] = 2.0,
    workers: Annotated[int, typer.Option(min=1, max=256, help="Episodes side by side in worker processes (the expert on one thread each).")] = 2,
    mirrors: Annotated[bool, typer.Option("--mirrors/--no-mirrors", help="Also train on each clip's mirror image.")] = True,
    warps: Annotated[str, typer.Option(help="Time-warp factors each clip is also played at, comma-separated ('' for none).")] = "",
    dataset: Annotated[Optional[Path], typer.Option(help="Also write the rows (observations and the expert's actions) as a Parquet dataset here, after every round.", show_default=False)] = None,
    resume: Annotated[Optional[Path], typer.Option(help="Start from the rows of a dataset an earlier run wrote (--dataset): a policy fitted to them drives the next round, then --rounds more.", show_default=False)] = None,
    seed: Annotated[int, typer.Option(min=0, max=SEED_MAX, help="Seeds the expert's samples, the noise and the fits.")] = 0,
    ray: Annotated[Optional[str], typer.Option(help="Run the episodes as Ray tasks: 'local' (start Ray here), 'auto' or a cluster ADDRESS; the fits stay here.")] = None,
) -> None:
    """Distil the expert (`--controller mpc`: predictive sampling on the servos) into a policy
    with DAgger: the expert drives the clips, then each round's policy drives while the expert
    labels every state it visits; after every round an MLP is fitted to all rows and written as
    a policy bundle (action kind "servo") that `simulate --body jointed --controller
    network:OUT`, `evaluate --body jointed OUT` and `actnet serve OUT` run."""
    from ..control.mpc import MPCConfig
    from ..nn.jointed_distill import DistillConfig, distill
    from ..nn.jointed_ppo import TaskConfig
    from ..sim.servo import ServoGains

    try:
        servo = _resumed_servo(resume) if servo_stiffness_rad is None else ServoGains(stiffness_rad=servo_stiffness_rad)
        task = TaskConfig(clips=tuple(clip or ()), mirrors=mirrors, warps=_floats(warps, "--warps"), servo=servo)
        config = DistillConfig(rounds=rounds, beta=beta, noise_rad=noise, hidden=_widths(hidden), epochs=epochs, batch_size=batch_size, learning_rate=learning_rate, weight_decay=weight_decay, obs_noise=obs_noise, workers=workers, seed=seed, segment_seconds=segment_seconds, previous_action=previous_action, lookahead=_steps(lookahead, "--lookahead"), takeover_m=takeover, takeover_steps=takeover_steps, mpc=MPCConfig(samples=samples, horizon_steps=horizon, sigma_rad=sigma, effort_cost=effort_cost, elite=elite, nominal=nominal, iterations=iterations, rollout_noise_rad=rollout_noise, threads=1, seed=seed))
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None

    def progress(r) -> None:
        out.print(
            f"round {r.index}: expert on {r.expert_fraction:.0%} of steps ({r.expert_share:.0%} driven); {r.episodes} episode{'s' if r.episodes != 1 else ''}, {r.fell} fell, drove {r.seconds_driven:.1f} of {r.clip_seconds:.1f} s; "
            f"{r.rows_added:,} rows (total {r.rows_total:,}); fit mse {r.loss:.5f}; {r.wall_seconds:.0f} s"
        )

    import signal
    import sys

    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # a stop that unwinds: the worker processes end with it
    try:
        distill(out_dir, task, config, dataset, ray, progress, resume)
    except USER_ERRORS as exc:
        fail(exc)
    out.print(f"wrote {out_dir}")
