"""The ``actnet`` command line: one sub-command per stage."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
from .cli_common import SEED_MAX, UNITS_HELP, USER_ERRORS, ActnetGroup, ServoStiffness, console, fail, note, out, cell, check_latency_fits, positive, report_divergence, run_status, warn, warn_unused_seed
from .sim import DEFAULT_SERVO_STIFFNESS
from rich.table import Table

from . import __version__

app = typer.Typer(
    cls=ActnetGroup,
    add_completion=False,
    no_args_is_help=True,
    help=(
        "actnet: physically simulated humanoid avatars that follow motion.\n\n"
        "Units everywhere: metres, seconds, radians (degrees only where a name says _deg); "
        "world frame right-handed, z up; quaternions (w, x, y, z)."
    ),
)


def _version(value: bool) -> None:
    if value:
        print(f"actnet {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version.")] = False,
) -> None:
    """actnet command line."""


@app.command()
def clips() -> None:
    """List the built-in procedural clips and the bundled motion-capture clips."""
    from .motion.library import bundled_clips
    from .motion.procedural import BUILTIN_CLIPS, builtin_clip

    table = Table(title="built-in clips (use the name as CLIP)")
    for col in ("name", "seconds", "description"):
        table.add_column(col)
    for name, text in BUILTIN_CLIPS.items():
        table.add_row(name, f"{builtin_clip(name).duration:.1f}", text)
    for stem, path in bundled_clips().items():
        table.add_row(stem, "", f"bundled motion capture ({path.name}; see CREDITS.md)")
    out.print(table)


def _controller(spec: str, gain: float, deadline_ms: float | None = None):
    from .sim.controllers import AnalyticController, PlaybackController

    if spec == "analytic":
        return AnalyticController(gain)
    if spec.startswith("playback:"):
        return PlaybackController.from_file(spec.split(":", 1)[1])
    if spec == "network" or spec.startswith("network:"):
        from .nn.bundle import resolve_bundle
        from .sim.network import NetworkController

        return NetworkController(resolve_bundle(spec.partition(":")[2]))
    if spec.startswith("remote:"):
        from .serve.client import RemoteController, ServerError
        from .serve.protocol import ErrorCode

        deadline = None if deadline_ms is None else deadline_ms / 1e3
        url, token = spec.split(":", 1)[1], os.environ.get("ACTNET_TOKEN")
        try:
            return RemoteController(url, token=token, deadline=deadline)
        except ServerError as exc:
            if exc.code == ErrorCode.UNAUTHORIZED:
                raise ServerError(exc.error, f"{exc}: the server wants a token; set $ACTNET_TOKEN to it{' (it is set, to another token)' if token else ''}") from None
            raise
    raise typer.BadParameter(f"unknown controller {spec!r}: use 'analytic', 'playback:FILE', 'network', 'network:BUNDLE' or 'remote:ws://HOST:PORT'", param_hint="--controller")


def _skip_option(value: str) -> str | bool:
    mapping = {"auto": "auto", "yes": True, "no": False}
    if value not in mapping:
        raise typer.BadParameter("use auto, yes or no", param_hint="--skip-first-frame")
    return mapping[value]


@app.command()
def simulate(
    clip_specs: Annotated[list[str], typer.Argument(metavar="CLIP...", help="Built-in clip name, bundled clip, .bvh file or folder of .bvh files.")],
    body: Annotated[str, typer.Option(help="free: 16 free rigid bodies, gravity off (the thesis's setting); jointed: one articulated tree on a floor under gravity, root motion kept (controllers inverse-dynamics and pd).")] = "free",
    assist: Annotated[str, typer.Option(help="Jointed body: the root assist wrench on the Hips: off, unlimited, or K (force limit in multiples of body weight).")] = "off",
    mirror: Annotated[bool, typer.Option("--mirror", help="Also run the left/right mirrored copy of every clip.")] = False,
    controller: Annotated[Optional[str], typer.Option(help="Free body: 'analytic' (default), 'playback:FILE' (commands CSV/.npy, see --save-commands), 'network' (the pretrained bundle, in-process), 'network:BUNDLE' or 'remote:ws://HOST:PORT' (an `actnet serve` server, real time; token from $ACTNET_TOKEN). Jointed body: 'inverse-dynamics' (default) or 'pd'.", show_default=False)] = None,
    gain: Annotated[float, typer.Option(max=2.0, callback=positive, help="Analytic controller gain k, in (0, 2] (1 = deadbeat, the thesis; 2 oscillates without decay).")] = 1.0,
    deadline_ms: Annotated[Optional[float], typer.Option(min=0.0, help="With remote: how long each step waits for its ACTION before holding the previous command, ms (default: one step, dt).")] = None,
    latency_steps: Annotated[int, typer.Option(min=0, help="Observation latency in control steps (the controller acts on N-step-old state).")] = 0,
    seconds: Annotated[Optional[float], typer.Option(callback=positive, help="Simulate at most this many seconds of each clip (default: whole clip).")] = None,
    dt: Annotated[float, typer.Option(min=1e-5, max=1.0, help="Control and physics step, seconds.")] = 0.02,
    keep_root_motion: Annotated[bool, typer.Option("--keep-root-motion", help="Keep horizontal root motion (default: play in place).")] = False,
    gravity: Annotated[bool, typer.Option("--gravity", help="Turn gravity on (-9.81 m/s^2 along z); off by default.")] = False,
    self_collision: Annotated[bool, typer.Option("--self-collision", help="Non-adjacent follower segments collide.")] = False,
    servo_stiffness: ServoStiffness = DEFAULT_SERVO_STIFFNESS,
    dome: Annotated[bool, typer.Option("--dome", help="Throw boxes at the follower (the collider dome, default settings; see `actnet record --help`); stored in the rollout.")] = False,
    seed: Annotated[Optional[int], typer.Option(min=0, max=SEED_MAX, help="Random seed of the collider dome (with --dome; default 0).", show_default=False)] = None,
    break_threshold: Annotated[float, typer.Option(callback=positive, help="A joint gap above this many metres counts as broken.")] = 0.05,
    out_path: Annotated[Optional[Path], typer.Option("--out", help="Write a rollout file (a folder when several runs).")] = None,
    save_commands: Annotated[Optional[Path], typer.Option(help="Write the commanded velocities as CSV (a folder when several runs).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object per run instead of a table.")] = False,
    mapping: Annotated[str, typer.Option(help="BVH joint mapping: auto, a preset (mixamo, cmu, cmu131, cc3, humanik) or a JSON file.")] = "auto",
    units: Annotated[str, typer.Option(help=UNITS_HELP)] = "auto",
    up: Annotated[str, typer.Option(help="BVH up axis: auto, y or z.")] = "auto",
    root_translation: Annotated[str, typer.Option(help="BVH root position: auto, absolute (channels) or offset (OFFSET + channels).")] = "auto",
    skip_first_frame: Annotated[str, typer.Option(help="Drop a BVH's first (T-pose) frame: auto, yes or no.")] = "auto",
    body_mass: Annotated[float, typer.Option(min=1.0, max=1000.0, help="Body mass in kg; segment masses follow de Leva (1996).")] = 75.0,
    view: Annotated[bool, typer.Option("--view", help="Stream the runs live to the browser viewer, paced at real time; then keep serving it until Ctrl-C.")] = False,
    no_browser: Annotated[bool, typer.Option("--no-browser", help="With --view: print the viewer's address instead of opening a browser.")] = False,
) -> None:
    """Play clips on the groundtruth avatar and drive the follower with a controller.

    Reports per run: position error against the commanded pose (m), tracking error against the
    current pose (m), rotation error (degrees), the largest joint gap (m), whether and when the
    body broke apart, and throughput (steps/s).
    """
    from .motion.library import BvhOptions, load_clips, prepare
    from .sim.scene import SceneOptions
    from .sim import kernels

    bvh = BvhOptions(mapping=mapping, units=units, up=up, root_translation=root_translation, skip_first_frame=_skip_option(skip_first_frame), body_mass=body_mass)
    if body == "jointed":
        from .cli_jointed import refuse_free_body_options, simulate_jointed

        refuse_free_body_options(gain=gain != 1.0, gravity=gravity, self_collision=self_collision, keep_root_motion=keep_root_motion,
                                 save_commands=save_commands is not None, view=view, no_browser=no_browser, deadline_ms=deadline_ms is not None,
                                 servo_stiffness=servo_stiffness != DEFAULT_SERVO_STIFFNESS, break_threshold=break_threshold != 0.05)  # fmt: skip
        try:
            loaded = load_clips(clip_specs, bvh)
            runs = [c.first_seconds(seconds) if seconds else c for c in loaded]
            runs = [r for c in runs for r in ((c, c.mirror()) if mirror else (c,))]
            _check_writable(out_path, len(runs))
        except USER_ERRORS as exc:
            fail(exc)
        rollouts = _targets(out_path, runs, ".rollout")
        dome_seed = warn_unused_seed(seed, dome)
        simulate_jointed(runs, controller or "inverse-dynamics", assist, latency_steps, dt, as_json, dome_seed if dome else None, rollouts)
    if body != "free":
        raise typer.BadParameter(f"use free or jointed, got {body!r}", param_hint="'--body'")
    if assist != "off":
        raise typer.BadParameter("the root assist is for the jointed body (--body jointed)", param_hint="'--assist'")
    controller = controller or "analytic"
    try:
        ctrl = _controller(controller, gain, deadline_ms)
        ctrl.check_latency(latency_steps)
        loaded = load_clips(clip_specs, bvh)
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
        from .view.live import LiveView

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
    from .sim.dome import ColliderDome, DomeOptions

    return ColliderDome(DomeOptions(seed=seed))


def _simulate_one(clip, ctrl, options, latency_steps, break_threshold, rollout_path, commands_path, live=None, dome=None) -> dict:
    from .sim.controllers import write_commands
    from .sim.loop import run
    from .sim.metrics import compute_metrics, summarize
    from .sim.rollout import write_rollout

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



@app.command()
def record(
    clip_specs: Annotated[list[str], typer.Argument(metavar="CLIP...", help="Built-in clip names, bundled clips, .bvh files or folders of .bvh files.")],
    out_path: Annotated[Path, typer.Option("--out", help="Dataset file to write (Parquet).")],
    features: Annotated[str, typer.Option(help="Feature set: 'thesis' (position error m, Unity Euler deltas deg) or 'rotvec' (m, rad).")] = "rotvec",
    heading_frame: Annotated[bool, typer.Option("--heading-frame", help="Express errors, velocities and labels in the follower's heading frame.")] = False,
    velocities: Annotated[bool, typer.Option("--velocities", help="Append the current linear (m/s) and angular (rad/s) velocity per bone.")] = False,
    bones: Annotated[Optional[str], typer.Option(help="Comma-separated subset of bones to record (default: all 16).")] = None,
    mirror: Annotated[bool, typer.Option("--mirror/--no-mirror", help="Also record the mirrored copy of every clip.")] = True,
    dome: Annotated[bool, typer.Option("--dome", help="Throw boxes at the follower from a hemisphere of spawn points.")] = False,
    dome_radius: Annotated[float, typer.Option(callback=positive, help="Dome radius, m.")] = 1.5,
    dome_points: Annotated[int, typer.Option(min=1, help="Number of Hammersley spawn points.")] = 64,
    box_size: Annotated[float, typer.Option(callback=positive, help="Box edge length, m.")] = 0.15,
    box_mass: Annotated[float, typer.Option(callback=positive, help="Box mass, kg.")] = 2.0,
    box_speed: Annotated[float, typer.Option(callback=positive, help="Box launch speed, m/s.")] = 4.0,
    box_lifetime: Annotated[float, typer.Option(callback=positive, help="Seconds before a box is removed and the next is thrown.")] = 1.0,
    box_targets: Annotated[Optional[str], typer.Option(help="Comma-separated bones the boxes aim at (default: all).")] = None,
    perturb: Annotated[bool, typer.Option("--perturb", help="Random pushes to follower bones while recording.")] = False,
    perturb_rate: Annotated[float, typer.Option(callback=positive, help="Pushes per second.")] = 4.0,
    perturb_linear: Annotated[float, typer.Option(min=0.0, help="Largest pushed linear velocity, m/s.")] = 1.0,
    perturb_angular: Annotated[float, typer.Option(min=0.0, help="Largest pushed angular velocity, rad/s.")] = 6.0,
    servo_stiffness: ServoStiffness = DEFAULT_SERVO_STIFFNESS,
    seed: Annotated[int, typer.Option(min=0, max=SEED_MAX, help="Random seed (dome, pushes).")] = 0,
    seconds: Annotated[Optional[float], typer.Option(callback=positive, help="Record at most this many seconds of each clip.")] = None,
    dt: Annotated[float, typer.Option(min=1e-5, max=1.0, help="Control step, seconds.")] = 0.02,
    keep_root_motion: Annotated[bool, typer.Option("--keep-root-motion", help="Keep horizontal root motion.")] = False,
    workers: Annotated[int, typer.Option(min=1, help="Record runs in this many parallel processes.")] = 1,
    mapping: Annotated[str, typer.Option(help="BVH joint mapping: auto, a preset (mixamo, cmu, cmu131, cc3, humanik) or a JSON file.")] = "auto",
    units: Annotated[str, typer.Option(help=UNITS_HELP)] = "auto",
    up: Annotated[str, typer.Option(help="BVH up axis: auto, y or z.")] = "auto",
    root_translation: Annotated[str, typer.Option(help="BVH root position: auto, absolute (channels) or offset (OFFSET + channels).")] = "auto",
    skip_first_frame: Annotated[str, typer.Option(help="Drop a BVH's first (T-pose) frame: auto, yes or no.")] = "auto",
    body: Annotated[str, typer.Option(help="free (the thesis's: analytic controller, velocity labels) or jointed (a reference controller on the jointed body: proprioception features, torque and assist labels; root motion kept).")] = "free",
    controller: Annotated[str, typer.Option(help="Jointed body: the reference controller that labels the rows, inverse-dynamics or pd.")] = "inverse-dynamics",
    assist: Annotated[str, typer.Option(help="Jointed body: the root assist while recording: off, unlimited, or K (multiples of body weight).")] = "off",
) -> None:
    """Record a dataset. Free body: every control step of the analytic controller becomes a
    row of features X (the follower's error against the groundtruth) and labels y (the
    commanded velocities, m/s and rad/s). Jointed body (--body jointed): every control step
    of a reference controller becomes a row of proprioception and next target (X) and the
    applied joint torques and root assist (y); a run ends where the body falls."""
    from .data.features import FeatureSpec
    from .data.recorder import RecordOptions, record as record_runs
    from .data.store import save_dataset
    from .motion.library import BvhOptions, load_clips, prepare
    from .rig import BONES
    from .sim import kernels
    from .sim.dome import DomeOptions
    from .sim.perturb import PerturbOptions
    from .sim.scene import SceneOptions

    if body == "jointed":
        from .cli_jointed import refuse_free_body_options

        refuse_free_body_options(
            features=features != "rotvec", heading_frame=heading_frame, velocities=velocities, bones=bones is not None,
            dome_radius=dome_radius != 1.5, dome_points=dome_points != 64, box_size=box_size != 0.15, box_mass=box_mass != 2.0,
            box_speed=box_speed != 4.0, box_lifetime=box_lifetime != 1.0, box_targets=box_targets is not None, perturb=perturb,
            servo_stiffness=servo_stiffness != DEFAULT_SERVO_STIFFNESS, keep_root_motion=keep_root_motion,
        )  # fmt: skip
    elif body != "free":
        raise typer.BadParameter(f"use free or jointed, got {body!r}", param_hint="'--body'")
    elif controller != "inverse-dynamics" or assist != "off":
        raise typer.BadParameter("--controller and --assist choose the jointed body's labelling (--body jointed); the free body is labelled by the analytic controller", param_hint="'--body'")
    try:
        if body == "jointed":
            from .data.jointed_recorder import JointedRecordOptions

            options = JointedRecordOptions(controller=controller, assist=assist, mirror=mirror, dome=dome, seed=seed, dt=dt)
            spec = options.spec
        else:
            spec = FeatureSpec(features, heading_frame, velocities, tuple(_names(bones)) if bones else BONES)
        dome_opts = DomeOptions(
            radius=dome_radius, points=dome_points, box_size=box_size, box_mass=box_mass, speed=box_speed,
            lifetime=box_lifetime, target_bones=tuple(_names(box_targets)) if box_targets else BONES,
        ) if dome else None  # fmt: skip
        perturb_opts = PerturbOptions(perturb_rate, perturb_linear, perturb_angular) if perturb else None
        if body == "free":
            options = RecordOptions(spec=spec, mirror=mirror, dt=dt, dome=dome_opts, perturb=perturb_opts, seed=seed, scene=SceneOptions(servo_stiffness=servo_stiffness))
        bvh = BvhOptions(mapping=mapping, units=units, up=up, root_translation=root_translation, skip_first_frame=_skip_option(skip_first_frame))
        _check_writable(out_path, 1)
        loaded = load_clips(clip_specs, bvh)
        if body == "jointed":  # root motion kept; the joint-space reference resamples to the physics step
            clips = [c.first_seconds(seconds) if seconds else c for c in loaded]
        else:
            clips = [prepare(c, dt, in_place=not keep_root_motion, seconds=seconds) for c in loaded]
        kernels.warm_up()
        done = []

        def report(rows) -> None:
            done.append(rows.rows)
            console.print(f"  {rows.label}: {rows.rows} rows", highlight=False)

        import time

        t0 = time.perf_counter()
        dataset = record_runs(clips, options, workers=workers, progress=report)
        elapsed = time.perf_counter() - t0
        save_dataset(dataset, out_path)
    except USER_ERRORS as exc:
        fail(exc)
    seconds_recorded = len(dataset) * dt
    out.print(
        f"wrote {out_path}: {len(dataset)} rows ({seconds_recorded:.1f} s of motion, {len(dataset.runs)} runs), "
        f"{spec.num_features} features, {spec.num_labels} labels; {len(dataset) / elapsed:,.0f} rows/s "
        f"({seconds_recorded / elapsed:,.0f}x real time)"
    )


def _names(text: str | None) -> list[str]:
    return [t.strip() for t in (text or "").split(",") if t.strip()]


@app.command()
def serve(
    bundle: Annotated[Optional[Path], typer.Argument(help="Model bundle directory (actnet train); default: the pretrained bundle.", show_default=False)] = None,
    host: Annotated[str, typer.Option(help="Address to bind (127.0.0.1: this machine only).")] = "127.0.0.1",
    port: Annotated[int, typer.Option(min=0, max=65535, help="Port (0: any free port, printed).")] = 8770,
    token: Annotated[Optional[str], typer.Option(help="Clients must send this token in HELLO (default: $ACTNET_TOKEN, else none).")] = None,
    threads: Annotated[int, typer.Option(min=0, help="ONNX Runtime intra-op threads.")] = 1,
    batch_budget_ms: Annotated[float, typer.Option(callback=positive, help="Largest inference time one batch may take, ms: rows beyond it wait for the next batch, shared round-robin between connections, so one client's burst cannot delay another's step.")] = 10.0,
) -> None:
    """Serve a bundle to many avatars over WebSocket (docs/PROTOCOL.md); GET /health, /stats.
    Stops cleanly on Ctrl-C or SIGTERM."""
    import asyncio

    from .nn.bundle import resolve_bundle
    from .serve.server import ServerOptions, serve_forever

    bundle = resolve_bundle(bundle)

    token = token if token is not None else os.environ.get("ACTNET_TOKEN")
    if host not in ("127.0.0.1", "localhost", "::1") and not token:
        warn(f"binding {host} without a token: anyone who can reach it can use it")

    def ready(server) -> None:
        print(f"actnet serve: {server.bundle.path} on ws://{host}:{server.port} (GET /health, /stats)", flush=True)

    try:
        asyncio.run(serve_forever(bundle, ServerOptions(host=host, port=port, token=token, threads=threads, batch_budget_ms=batch_budget_ms), ready))
    except USER_ERRORS as exc:
        fail(exc)
    print("actnet serve: stopped", flush=True)


#: How many rollouts the viewer shows side by side.
MAX_SIDE_BY_SIDE = 4


@app.command()
def view(
    rollouts: Annotated[list[Path], typer.Argument(metavar="ROLLOUT...", help=f"Rollout files (actnet simulate --out) or folders of them; up to {MAX_SIDE_BY_SIDE}, shown side by side on one timeline.", show_default=False)],
    port: Annotated[int, typer.Option(min=0, max=65535, help="Port to serve on (0: any free port; the default falls back to a free one when taken).")] = 8765,
    host: Annotated[str, typer.Option(help="Address to bind (127.0.0.1: this machine only).")] = "127.0.0.1",
    no_browser: Annotated[bool, typer.Option("--no-browser", help="Print the address instead of opening a browser.")] = False,
) -> None:
    """Show rollouts in the browser viewer (three.js): both avatars, a timeline and the error
    plot. A folder (simulate --out DIR) stands for the rollouts in it. Serves the page locally
    until Ctrl-C."""
    from .view import view as serve_view

    try:
        files = _rollout_files(rollouts)
    except USER_ERRORS as exc:
        fail(exc)
    raise typer.Exit(serve_view(files, host=host, port=port, open_browser=not no_browser, log=console.print))


def _rollout_files(paths: list[Path]) -> list[Path]:
    """The rollout files named, a folder standing for the ``*.rollout`` files in it (sorted)."""
    files: list[Path] = []
    for p in paths:
        if p.is_dir():
            found = sorted(p.glob("*.rollout"))
            if not found:
                raise FileNotFoundError(f"{p} is a folder without .rollout files (actnet simulate --out {p} writes them)")
            files += found
        else:
            files.append(p)
    if len(files) > MAX_SIDE_BY_SIDE:
        names = ", ".join(f.name for f in files[:6]) + (" ..." if len(files) > 6 else "")
        raise ValueError(f"{len(files)} rollouts ({names}): the viewer shows at most {MAX_SIDE_BY_SIDE} side by side; name the files to compare")
    return files


from .cli_data import data_app  # noqa: E402
from .cli_demo import demo_command  # noqa: E402
from .cli_evaluate import evaluate_command  # noqa: E402
from .cli_train import bundle_app, dagger_command, train_command, unroll_command  # noqa: E402
from .cli_ubii import ubii_command  # noqa: E402
from .cli_jointed import export_mjcf_command  # noqa: E402

app.add_typer(data_app, name="data")
app.command("train")(train_command)
app.command("dagger")(dagger_command)
app.command("unroll")(unroll_command)
app.command("demo")(demo_command)
app.command("evaluate")(evaluate_command)
app.add_typer(bundle_app, name="bundle")
app.command("ubii")(ubii_command)
app.command("export-mjcf")(export_mjcf_command)

if __name__ == "__main__":  # pragma: no cover
    app()
