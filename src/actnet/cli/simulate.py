"""``actnet simulate``: closed-loop runs of clips with a controller, their table and files."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
from .common import (
    SEED_MAX, USER_ERRORS, JointServoStiffness, MappingOption, RootTranslationOption, ServoStiffness, SkipFirstFrameOption, UnitsOption, UpOption, cell, check_latency_fits, console,
    fail, note, out, positive, remote_token, report_divergence, run_status, bvh_options, warn, warn_unused_seed,
)
from ..sim import DEFAULT_SERVO_STIFFNESS
from rich.table import Table

def _controller(spec: str, gain: float, deadline_ms: float | None = None, gap_correction: float = 1.0):
    from ..control.analytic import AnalyticController, PlaybackController

    if spec == "analytic":
        return AnalyticController(gain)
    if spec.startswith("playback:"):
        return PlaybackController.from_file(spec.split(":", 1)[1])
    if spec == "network" or spec.startswith("network:"):
        from ..nn.bundle import resolve_bundle
        from ..control.network import NetworkController

        return NetworkController(resolve_bundle(spec.partition(":")[2]), gap_correction=gap_correction)
    if spec.startswith("remote:"):
        from ..serve.client import RemoteController

        deadline = None if deadline_ms is None else deadline_ms / 1e3
        url = spec.split(":", 1)[1]
        return remote_token(lambda token: RemoteController(url, token=token, deadline=deadline, gap_correction=gap_correction))
    raise typer.BadParameter(f"unknown controller {spec!r}: use 'analytic', 'playback:FILE', 'network', 'network:BUNDLE' or 'remote:ws://HOST:PORT'", param_hint="--controller")


def simulate(
    clip_specs: Annotated[list[str], typer.Argument(metavar="CLIP...", help="Built-in clip name, bundled clip, motion file (.bvh, .fbx, .glb, .gltf) or folder of them.")],
    body: Annotated[str, typer.Option(help="free: 16 free rigid bodies, gravity off (the thesis's setting); jointed: one articulated tree on a floor under gravity, root motion kept (controllers inverse-dynamics, pd and contact-inverse-dynamics).")] = "free",
    assist: Annotated[str, typer.Option(help="Jointed body: the root assist wrench on the Hips: off, unlimited, or K (force limit in multiples of body weight).")] = "off",
    mirror: Annotated[bool, typer.Option("--mirror", help="Also run the left/right mirrored copy of every clip.")] = False,
    controller: Annotated[Optional[str], typer.Option(help="Free body: 'analytic' (default), 'playback:FILE' (commands CSV/.npy, see --save-commands), 'network' (the pretrained bundle, in-process), 'network:BUNDLE' or 'remote:ws://HOST:PORT' (an `actnet serve` server, real time; token from $ACTNET_TOKEN). Jointed body: 'inverse-dynamics' (default), 'pd', 'contact-inverse-dynamics' (no assist: the floor's contact forces carry the body), 'servo' (position servos on the joints, targets the reference itself: a policy's zero action, no assist), 'mpc' (the expert: predictive sampling on the servos, no assist, several times slower than real time; 'mpc:N' with N candidate plans per control step, default 32: more track motion capture more closely, at N/32 times the cost), 'network' (the pretrained policy bundle on the joints' servos, no assist), 'network:BUNDLE' (a policy bundle from `actnet distill-jointed` or `actnet train-jointed`) or 'remote:ws://HOST:PORT' (a policy bundle served by `actnet serve`, real time).", show_default=False)] = None,
    gain: Annotated[float, typer.Option(max=2.0, callback=positive, help="Analytic controller gain k, in (0, 2] (1 = deadbeat, the thesis; 2 oscillates without decay).")] = 1.0,
    deadline_ms: Annotated[Optional[float], typer.Option(min=0.0, help="With remote: how long each step waits for its ACTION before holding the previous command (free body) or action (jointed body), ms (default: one control step).")] = None,
    gap_correction: Annotated[float, typer.Option(min=0.0, max=1.0, help="With network or remote: how much of each bone's linear velocity (all but the Hips) is replaced by the one that keeps its joint on its parent's segment; 0: the network's velocities as they are.")] = 1.0,
    latency_steps: Annotated[int, typer.Option(min=0, help="Observation latency in control steps (the controller acts on N-step-old state).")] = 0,
    seconds: Annotated[Optional[float], typer.Option(callback=positive, help="Simulate at most this many seconds of each clip (default: whole clip).")] = None,
    dt: Annotated[float, typer.Option(min=1e-5, max=1.0, help="Control and physics step, seconds.")] = 0.02,
    keep_root_motion: Annotated[bool, typer.Option("--keep-root-motion", help="Keep horizontal root motion (default: play in place).")] = False,
    gravity: Annotated[bool, typer.Option("--gravity", help="Turn gravity on (-9.81 m/s^2 along z); off by default.")] = False,
    self_collision: Annotated[bool, typer.Option("--self-collision", help="Non-adjacent follower segments collide.")] = False,
    servo_stiffness: ServoStiffness = DEFAULT_SERVO_STIFFNESS,
    servo_stiffness_rad: JointServoStiffness = None,
    dome: Annotated[bool, typer.Option("--dome", help="Throw boxes at the follower (the collider dome, default settings; see `actnet record --help`); stored in the rollout.")] = False,
    seed: Annotated[Optional[int], typer.Option(min=0, max=SEED_MAX, help="Random seed of the collider dome (with --dome; default 0).", show_default=False)] = None,
    break_threshold: Annotated[float, typer.Option(callback=positive, help="A joint gap above this many metres counts as broken.")] = 0.05,
    out_path: Annotated[Optional[Path], typer.Option("--out", help="Write a rollout file (a folder when several runs).")] = None,
    save_commands: Annotated[Optional[Path], typer.Option(help="Write the commanded velocities as CSV (a folder when several runs).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object per run instead of a table.")] = False,
    mapping: MappingOption = "auto",
    units: UnitsOption = "auto",
    up: UpOption = "auto",
    root_translation: RootTranslationOption = "auto",
    skip_first_frame: SkipFirstFrameOption = "auto",
    body_mass: Annotated[float, typer.Option(min=1.0, max=1000.0, help="Body mass in kg; segment masses follow de Leva (1996).")] = 75.0,
    view: Annotated[bool, typer.Option("--view", help="Stream the runs live to the browser viewer, paced at real time; then keep serving it until Ctrl-C.")] = False,
    no_browser: Annotated[bool, typer.Option("--no-browser", help="With --view: print the viewer's address instead of opening a browser.")] = False,
) -> None:
    """Play clips on the groundtruth avatar and drive the follower with a controller.

    Reports per run: position error against the commanded pose (m), tracking error against the
    current pose (m), rotation error (degrees), the largest joint gap (m), whether and when the
    body broke apart, and throughput (steps/s).
    """
    from ..motion.library import load_clips, prepare
    from ..sim.scene import SceneOptions
    from ..sim import kernels

    bvh = bvh_options(mapping, units, up, root_translation, skip_first_frame, body_mass=body_mass)
    if body == "jointed":
        from .jointed import RunSettings, refuse_free_body_options, servo_gains, simulate_jointed

        refuse_free_body_options(gain=gain != 1.0, gravity=gravity, self_collision=self_collision, keep_root_motion=keep_root_motion,
                                 save_commands=save_commands is not None, view=view, no_browser=no_browser,
                                 deadline_ms=deadline_ms is not None and not (controller or "").startswith("remote:"),
                                 servo_stiffness=servo_stiffness != DEFAULT_SERVO_STIFFNESS, break_threshold=break_threshold != 0.05,
                                 gap_correction=gap_correction != 1.0)  # fmt: skip
        try:
            loaded = load_clips(clip_specs, bvh, warn=warn)
            runs = [c.first_seconds(seconds) if seconds else c for c in loaded]
            runs = [r for c in runs for r in ((c, c.mirror()) if mirror else (c,))]
            _check_writable(out_path, len(runs))
        except USER_ERRORS as exc:
            fail(exc)
        rollouts = _targets(out_path, runs, ".rollout")
        dome_seed = warn_unused_seed(seed, dome)
        settings = RunSettings(latency_steps=latency_steps, dt=dt, as_json=as_json, dome_seed=dome_seed if dome else None, deadline_s=None if deadline_ms is None else deadline_ms / 1e3, servo=servo_gains(servo_stiffness_rad))
        simulate_jointed(runs, controller or "inverse-dynamics", assist, settings, rollouts)
    if body != "free":
        raise typer.BadParameter(f"use free or jointed, got {body!r}", param_hint="'--body'")
    if assist != "off":
        raise typer.BadParameter("the root assist is for the jointed body (--body jointed)", param_hint="'--assist'")
    if servo_stiffness_rad is not None:
        raise typer.BadParameter("the joints' servos are the jointed body's (--body jointed); the free body's is --servo-stiffness", param_hint="'--servo-stiffness-rad'")
    controller = controller or "analytic"
    try:
        ctrl = _controller(controller, gain, deadline_ms, gap_correction)
        ctrl.check_latency(latency_steps)
        loaded = load_clips(clip_specs, bvh, warn=warn)
        runs = [prepare(c, dt, in_place=not keep_root_motion, seconds=seconds) for c in loaded]
        check_latency_fits(latency_steps, runs)
        for path in (out_path, save_commands):
            _check_writable(path, len(runs) * (2 if mirror else 1))
    except USER_ERRORS as exc:
        fail(exc)
    limit = ctrl.max_steps()
    if limit is not None and any(c.num_frames > limit for c in runs):
        note(f"the commands file has {limit} steps; longer clips stop there")
    if mirror:
        runs = [r for c in runs for r in (c, c.mirror())]
    rollout_paths, command_paths = _targets(out_path, runs, ".rollout"), _targets(save_commands, runs, ".csv")
    options = SceneOptions(dt=dt, gravity=(0.0, 0.0, -9.81) if gravity else (0.0, 0.0, 0.0), self_collision=self_collision, servo_stiffness=servo_stiffness)
    seed = warn_unused_seed(seed, dome)
    kernels.warm_up()
    summaries = []
    live = None
    if view:
        from ..view.live import LiveView

        live = LiveView.start(open_browser=not no_browser, log=console.print)
    for i, clip in enumerate(runs):
        dome_hook = _dome(seed + i) if dome else None
        summary = _simulate_one(clip, ctrl, options, latency_steps, break_threshold, rollout_paths[i], command_paths[i], live, dome_hook)
        if hasattr(ctrl, "summary"):  # the remote controller: measured round trips, missed deadlines
            summary["remote"] = ctrl.summary()
            if not as_json:
                console.print(f"{clip.label}: remote {summary['remote']}", highlight=False)
        summaries.append(summary)
        if as_json:
            print(json.dumps(summary), flush=True)
    if not as_json:
        out.print(summary_table(summaries))
    status = report_divergence(summaries)
    if live:
        live.serve_until_stopped()
    raise typer.Exit(status)


def _check_writable(path: Path | None, runs: int) -> None:
    """Fail before simulating if an output cannot be written (a folder when several runs)."""
    if path is None:
        return
    folder = path if (runs > 1 or not path.suffix) else path.parent
    folder.mkdir(parents=True, exist_ok=True)
    if not os.access(folder, os.W_OK):
        raise PermissionError(f"cannot write into {folder}")


def _targets(path: Path | None, runs: list, suffix: str) -> list[Path | None]:
    """Where each run's output goes: ``path`` itself for one run named like a file, else one
    file per run in the folder ``path``, named after its clip; runs of the same name (the same
    clip twice, two files called walk.bvh) get ``-2``, ``-3``, ... so none overwrites another."""
    if path is None:
        return [None] * len(runs)
    if len(runs) == 1 and path.suffix:
        return [path]
    stems = [c.name.replace(" ", "_") + ("_mirrored" if c.mirrored else "") for c in runs]
    unique = unique_names(stems)
    renamed = [f"{a} -> {b}{suffix}" for a, b in zip(stems, unique) if a != b]
    if renamed:
        note(f"several runs are named alike; in {path} they are written as {', '.join(renamed)}")
    return [path / f"{name}{suffix}" for name in unique]


def unique_names(names: list[str]) -> list[str]:
    """``names`` with each repeat suffixed ``-2``, ``-3``, ... (never equal to another name)."""
    taken, seen, out = set(names), set(), []
    for name in names:
        candidate, k = name, 1
        while candidate in seen or (candidate != name and candidate in taken):
            k += 1
            candidate = f"{name}-{k}"
        seen.add(candidate)
        out.append(candidate)
    return out


def _dome(seed: int):
    from ..sim.dome import ColliderDome, DomeOptions

    return ColliderDome(DomeOptions(seed=seed))


def _simulate_one(clip, ctrl, options, latency_steps, break_threshold, rollout_path, commands_path, live=None, dome=None) -> dict:
    from ..control.analytic import write_commands
    from ..motion.fidelity import clip_fidelity
    from ..sim.loop import run
    from ..sim.metrics import compute_metrics, summarize
    from ..sim.rollout import write_rollout

    progress = _progress_bar(clip.label, clip.num_frames) if clip.num_frames > 5000 and sys.stderr.isatty() else None
    hooks = [live.hook(clip, ctrl.name, latency_steps, break_threshold)] if live else []
    if dome is not None:
        from dataclasses import replace

        options = replace(options, extra_worldbody=options.extra_worldbody + dome.options.xml())
        hooks.insert(0, dome)
    try:
        traj = run(clip, ctrl, options=options, latency_steps=latency_steps, hooks=hooks, progress=progress and progress[1])
    finally:
        if progress:
            progress[0].stop()
    metrics = compute_metrics(traj, clip.rig, break_threshold)
    summary = summarize(traj, metrics)
    summary["retarget"] = clip_fidelity(clip)
    if live:
        hooks[-1].finish(traj, metrics, summary)
    if rollout_path:
        write_rollout(rollout_path, traj, metrics, clip.rig, summary, dome=dome)
    if commands_path:
        write_commands(commands_path, traj.commands)
    return summary


def _progress_bar(label: str, total: int):
    from rich.progress import Progress

    bar = Progress(console=console, transient=True)
    task = bar.add_task(label, total=total)
    bar.start()
    return bar, lambda done: bar.update(task, completed=done)


def summary_table(summaries: list[dict], title: str = "closed-loop tracking") -> Table:
    """A table of ``summarize`` dicts."""
    table = Table(title=title)
    cols = [
        ("clip", "clip", "{}"), ("controller", "controller", "{}"), ("s", "seconds", "{:.1f}"),
        ("pos err mean m", "pos_err_mean_m", "{:.2e}"), ("track err mean m", "track_err_mean_m", "{:.4f}"),
        ("rot err mean °", "rot_err_mean_deg", "{:.2e}"), ("gap max m", "gap_max_m", "{:.2e}"),
        ("broken", None, run_status), ("steps/s", "steps_per_second", "{:,.0f}"),
    ]  # fmt: skip
    for head, _, _ in cols:
        table.add_column(head, justify="right" if head not in ("clip", "controller") else "left")
    for s in summaries:
        table.add_row(*(fmt(s) if key is None else cell(fmt, s[key]) for _, key, fmt in cols))
    return table



