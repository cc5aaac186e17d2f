"""``actnet evaluate``: a bundle in closed loop against the analytic references."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Optional

import typer

from .common import SEED_MAX, USER_ERRORS, JointServoStiffness, ServoStiffness, cell, console, fail, out, check_latency_fits, positive, report_divergence, run_status, warn_unused_seed
from ..sim import DEFAULT_SERVO_STIFFNESS
from rich.table import Table



def evaluate_command(
    args: Annotated[list[str], typer.Argument(metavar="[BUNDLE] CLIP...", help="A model bundle folder (or 'pretrained', the shipped one of --body; with the free body the default when the first argument is not a bundle, with the jointed body no bundle runs the references alone), then built-in clips, bundled clips, motion files (.bvh, .fbx, .glb, .gltf) or folders.")],
    body: Annotated[str, typer.Option(help="free (the network against the analytic references) or jointed (the jointed body's references side by side: inverse dynamics and stable PD, each with the root assist unlimited and off, the servos on the reference, contact-aware inverse dynamics; with a policy bundle first, its policy too, no assist; 'pretrained' there: the shipped jointed policy).")] = "free",
    latency_steps: Annotated[int, typer.Option(min=0, help="Observation latency in control steps, for every controller.")] = 0,
    dome: Annotated[bool, typer.Option("--dome", help="Throw boxes at the follower (same boxes for every controller).")] = False,
    mirror: Annotated[bool, typer.Option("--mirror/--no-mirror", help="Also evaluate the mirrored copy of every clip.")] = True,
    seconds: Annotated[Optional[float], typer.Option(callback=positive, help="At most this many seconds of each clip (default: whole).")] = None,
    seed: Annotated[Optional[int], typer.Option(min=0, max=SEED_MAX, help="Collider dome seed (with --dome; default 0).", show_default=False)] = None,
    gap_correction: Annotated[float, typer.Option(min=0.0, max=1.0, help="The network controller's joint-gap correction: how much of each bone's linear velocity (all but the Hips) is replaced by the one that keeps its joint on its parent's segment; 0: the network's velocities as they are.")] = 1.0,
    predict: Annotated[bool, typer.Option("--predict/--no-predict", help="Late, the network (free body) or a servo controller made without latency (jointed body: servo, a policy) acts on the present predicted from its commands in flight (default), or on the late observation as it is (the thesis's setting).")] = True,
    servo_stiffness: ServoStiffness = DEFAULT_SERVO_STIFFNESS,
    servo_stiffness_rad: JointServoStiffness = None,
    sequence_minutes: Annotated[Optional[float], typer.Option(callback=positive, help="Instead of one run per clip: one continuous run of the clips (and, with --mirror, their mirrored copies) played one after another with 0.5 s blends, repeated to at least this many minutes.")] = None,
    expert: Annotated[bool, typer.Option("--expert", help="Jointed body: also run the expert, predictive sampling on the servos (--controller mpc; several times slower than real time).")] = False,
    expert_samples: Annotated[Optional[int], typer.Option(min=2, help="With --expert: its candidate plans per control step (--controller mpc:N; default 32); its cost grows with them.", show_default=False)] = None,
    as_json: Annotated[bool, typer.Option("--json", help="One JSON object per run.")] = False,
    report: Annotated[Optional[Path], typer.Option(help="Write error-over-time plots and report.html into this folder.")] = None,
) -> None:
    """Run each clip whole with the bundle's (default: the pretrained bundle's) network controller and, under identical conditions,
    the analytic and the latency-compensated analytic controller; report the metrics of
    `simulate --json` for each and the ratios network / compensated."""
    from ..evaluate.harness import evaluate_run
    from ..evaluate.report import write_report
    from ..motion.library import load_clips, prepare
    from ..nn.bundle import load_bundle
    from ..sim import kernels
    from ..sim.dome import DomeOptions
    from ..control.network import check_latency
    from ..sim.scene import SceneOptions

    if body == "jointed":
        from .jointed import RunSettings, refuse_free_body_options, servo_gains

        refuse_free_body_options(report=report is not None, servo_stiffness=servo_stiffness != DEFAULT_SERVO_STIFFNESS, gap_correction=gap_correction != 1.0)
        dome_seed = warn_unused_seed(seed, dome)
        _evaluate_jointed(args, mirror, seconds, RunSettings(latency_steps=latency_steps, as_json=as_json, dome_seed=dome_seed if dome else None, predict=predict, servo=servo_gains(servo_stiffness_rad)), sequence_minutes, _expert_spec(expert, expert_samples))
    if expert or expert_samples is not None:
        raise typer.BadParameter("the expert drives the jointed body: give --body jointed", param_hint="'--expert'" if expert else "'--expert-samples'")
    if servo_stiffness_rad is not None:
        raise typer.BadParameter("the joints' servos are the jointed body's (--body jointed); the free body's is --servo-stiffness", param_hint="'--servo-stiffness-rad'")
    if body != "free":
        raise typer.BadParameter(f"use free or jointed, got {body!r}", param_hint="'--body'")
    bundle, clip_specs = _split_bundle(args)
    try:
        check_latency(load_bundle(bundle).spec.inflight_steps, latency_steps)
        clips = [prepare(c, seconds=seconds) for c in load_clips(clip_specs)]
        check_latency_fits(latency_steps, clips)
    except USER_ERRORS as exc:
        fail(exc)
    seed = warn_unused_seed(seed, dome)
    runs = [r for c in clips for r in ((c, c.mirror()) if mirror else (c,))]
    if sequence_minutes is not None:
        runs = [_sequence(runs, sequence_minutes)]
    kernels.warm_up()
    evaluations = []
    for i, clip in enumerate(runs):
        try:
            ev = evaluate_run(clip, bundle, latency_steps, DomeOptions(seed=seed + i) if dome else None, predict, SceneOptions(servo_stiffness=servo_stiffness), gap_correction)
        except USER_ERRORS as exc:  # e.g. a model.onnx that ONNX Runtime cannot load
            fail(exc)
        evaluations.append(ev)
        if as_json:
            print(json.dumps(ev.to_dict()), flush=True)
    if not as_json:
        out.print(_table(evaluations))
    if report:
        path = write_report(evaluations, report, f"actnet evaluate: {bundle} (latency {latency_steps} steps{', dome' if dome else ''})")
        console.print(f"report: {path}")
    # The references may diverge (the analytic one does at 2 steps of latency): the table says
    # so. The command fails when the evaluated network's own run diverged.
    raise typer.Exit(report_divergence([ev.outcomes["network"].summary for ev in evaluations]))


def _expert_spec(expert: bool, samples: int | None) -> str | None:
    """The expert's ``--controller`` spec that ``--expert`` and ``--expert-samples`` ask for
    (None: no expert)."""
    if samples is not None and not expert:
        raise typer.BadParameter("--expert-samples sets the expert's candidate plans: give --expert too", param_hint="'--expert-samples'")
    return (f"mpc:{samples}" if samples is not None else "mpc") if expert else None


def _evaluate_jointed(clip_specs: list[str], mirror: bool, seconds: float | None, settings, sequence_minutes: float | None = None, expert: str | None = None) -> None:
    """``[POLICY_BUNDLE] CLIP...``: the references side by side, and the policy where a bundle
    comes first, and the ``expert`` (``mpc`` or ``mpc:N``) where given; with
    ``sequence_minutes``, on one long run of the clips one after another."""
    from .jointed import evaluate_jointed
    from ..motion.library import load_clips
    from ..nn.bundle import resolve_bundle

    policy = None
    if not _names_clips(clip_specs[0]):
        path = resolve_bundle(clip_specs[0], body="jointed")
        if not path.is_dir():
            fail(ValueError(f"{clip_specs[0]!r} is neither a clip (built-in, bundled, motion file or folder) nor a policy bundle folder"))
        if len(clip_specs) < 2:
            fail(ValueError(f"name at least one clip after the policy bundle {clip_specs[0]}"))
        from ..nn.policy_bundle import load_policy_bundle

        try:
            bundle = load_policy_bundle(path)
        except USER_ERRORS as exc:
            fail(exc)
        if settings.servo is None:  # the references on the policy's own servos
            settings = replace(settings, servo=bundle.servo)
        policy, clip_specs = f"network:{path}", clip_specs[1:]
    try:
        clips = [c.first_seconds(seconds) if seconds else c for c in load_clips(clip_specs)]
    except USER_ERRORS as exc:
        fail(exc)
    runs = [r for c in clips for r in ((c, c.mirror()) if mirror else (c,))]
    evaluate_jointed([_sequence(runs, sequence_minutes)] if sequence_minutes is not None else runs, settings, policy, expert)
    raise typer.Exit(0)


def _sequence(runs: list, minutes: float):
    """One clip: ``runs`` one after another (0.5 s blends), repeated to ``minutes``."""
    from ..motion.clip import concatenate

    once = sum(r.duration for r in runs)
    repeats = max(1, int(-(-minutes * 60 // once)))
    return concatenate(runs * repeats, blend_seconds=0.5, name=f"sequence of {len(runs)} clips x {repeats}")


def _split_bundle(args: list[str]) -> tuple[Path, list[str]]:
    """``[BUNDLE] CLIP...``: when the first argument names clips, every argument is a clip and
    the pretrained bundle is evaluated; otherwise the first is the bundle."""
    from ..nn.bundle import SHIPPED_NAMES, resolve_bundle

    first = args[0]
    if _names_clips(first):
        return resolve_bundle(None), args
    if first not in SHIPPED_NAMES and not Path(first).exists():
        fail(ValueError(f"{first!r} is neither a clip (built-in, bundled, motion file or folder) nor a bundle folder"))
    if len(args) < 2:
        fail(ValueError(f"name at least one clip after the bundle {first}"))
    return resolve_bundle(first), args[1:]


def _names_clips(arg: str) -> bool:
    """Whether ``arg`` is a clip (a built-in or bundled name, a motion file, a folder of them)."""
    from ..motion.formats import is_motion_file, motion_files
    from ..motion.library import builtin_names, bundled_clips
    from ..nn.bundle import META_FILE, SHIPPED_NAMES

    path = Path(arg)
    if arg in SHIPPED_NAMES or (path / META_FILE).is_file():
        return False
    return arg in builtin_names() or arg in bundled_clips() or is_motion_file(path) or (path.is_dir() and bool(motion_files(path)))


def _table(evaluations) -> Table:
    """The evaluation table. The ratio is n/a where the compensated reference's error is at
    float precision (no latency: it tracks exactly, so a ratio would divide by rounding noise)."""
    table = Table(title="closed-loop evaluation (ratio: network / compensated; n/a: the reference is exact)")
    for col in ("clip", "controller", "pos err mean m", "rot err mean °", "gap max m", "broken", "ratio pos err"):
        table.add_column(col, justify="left" if col in ("clip", "controller") else "right")
    for ev in evaluations:
        for name, o in ev.outcomes.items():
            s = o.summary
            ratio = "" if name != "network" else cell("{:.2f}", ev.ratios["pos_err_mean_m"])
            table.add_row(ev.clip, o.controller, cell("{:.2e}", s["pos_err_mean_m"]), cell("{:.3f}", s["rot_err_mean_deg"]), cell("{:.3f}", s["gap_max_m"]), run_status(s), ratio)
    return table
