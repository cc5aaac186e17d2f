"""The ``actnet`` command: the top-level app, ``clips``, ``serve`` and ``view``, and where
every other sub-command is registered (each lives in its own module of this package)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Optional

import typer
from .common import error, USER_ERRORS, ActnetGroup, console, fail, out, positive, warn
from rich.table import Table

from .. import __version__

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


def clips(
    specs: Annotated[Optional[list[str]], typer.Argument(metavar="[CLIP...]", help="With --fidelity: motion files, bundled clips or folders to measure.", show_default=False)] = None,
    fidelity: Annotated[bool, typer.Option("--fidelity", help="Measure how closely each clip's rig keeps its source's joints: residual per joint and pairwise distance errors, mm.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="With --fidelity: one JSON object per clip (every joint's mean and max residual).")] = False,
) -> None:
    """List the built-in procedural clips and the bundled motion-capture clips; with
    --fidelity, measure the retargeting of the clips named."""
    from ..motion.library import bundled_clips
    from ..motion.procedural import BUILTIN_CLIPS, builtin_clip

    if fidelity or specs:
        if not (fidelity and specs):
            fail(ValueError("name clips together with --fidelity (actnet clips --fidelity CLIP...)"))
        _fidelity_table(specs, as_json)
        return
    table = Table(title="built-in clips (use the name as CLIP)")
    for col in ("name", "seconds", "description"):
        table.add_column(col)
    for name, text in BUILTIN_CLIPS.items():
        table.add_row(name, f"{builtin_clip(name).duration:.1f}", text)
    for stem, path in bundled_clips().items():
        table.add_row(stem, "", f"bundled motion capture ({path.name}; see CREDITS.md)")
    out.print(table)


def _fidelity_table(specs: list[str], as_json: bool) -> None:
    """Print the retargeting fidelity of every file ``specs`` name (built-in clips have none)."""
    import json

    from ..motion.fidelity import MEASURED_JOINTS
    from ..motion.library import load_clip, resolve_clip_paths

    try:
        paths = [p for spec in specs for p in resolve_clip_paths(spec)]
        if any(isinstance(p, str) for p in paths):
            raise ValueError(f"built-in clips are made on the rig, nothing is retargeted: {', '.join(p for p in paths if isinstance(p, str))}")
        loaded = [(p, load_clip(p)) for p in paths]
    except USER_ERRORS as exc:
        fail(exc)
    table = Table(title="retargeting fidelity (mm): rig joints against the source's, pairwise distances among 14 joints")
    for col in ("clip", "format", "preset", "frames", "residual mean", "residual max (joint)", "distance median", "p99", "max"):
        table.add_column(col)
    for path, clip in loaded:
        f = clip.meta["fidelity"]
        if as_json:
            print(json.dumps({"clip": str(path), "format": clip.meta.get("format"), "preset": clip.meta["preset"], "frames": clip.num_frames, **f}), flush=True)
            continue
        mean = sum(f["residual_mm"]["mean"][b] for b in MEASURED_JOINTS) / len(MEASURED_JOINTS)
        worst = max(MEASURED_JOINTS, key=lambda b: f["residual_mm"]["max"][b])
        d = f["distance_error_mm"]
        table.add_row(
            str(path), clip.meta.get("format", ""), clip.meta["preset"], str(clip.num_frames), f"{mean:.2f}",
            f"{f['residual_mm']['max'][worst]:.1f} ({worst})", f"{d['median']:.2f}", f"{d['p99']:.1f}", f"{d['max']:.1f}",
        )  # fmt: skip
    if not as_json:
        out.print(table)


def _serving_token(host: str, token: str | None) -> str | None:
    """The clients' token: ``token``, else ``$ACTNET_TOKEN``, else none (a warning when a
    server without one binds beyond this machine)."""
    token = token if token is not None else os.environ.get("ACTNET_TOKEN")
    if host not in ("127.0.0.1", "localhost", "::1") and not token:
        warn(f"binding {host} without a token: anyone who can reach it can use it")
    return token


def serve(
    bundle: Annotated[Optional[Path], typer.Argument(help="Model bundle directory: a free-body bundle (actnet train) or a jointed-body policy bundle (actnet distill-jointed or train-jointed, served in protocol 2); default: the pretrained free-body bundle (pretrained-jointed: the jointed one).", show_default=False)] = None,
    host: Annotated[str, typer.Option(help="Address to bind (127.0.0.1: this machine only).")] = "127.0.0.1",
    port: Annotated[int, typer.Option(min=0, max=65535, help="Port (0: any free port, printed).")] = 8770,
    token: Annotated[Optional[str], typer.Option(help="Clients must send this token in HELLO (default: $ACTNET_TOKEN, else none).")] = None,
    threads: Annotated[int, typer.Option(min=0, help="ONNX Runtime intra-op threads.")] = 1,
    batch_budget_ms: Annotated[float, typer.Option(callback=positive, help="Largest inference time one batch may take, ms: rows beyond it wait for the next batch, shared round-robin between connections, so one client's burst cannot delay another's step.")] = 10.0,
    deadline_ms: Annotated[Optional[float], typer.Option(min=0.0, help="A STATE whose answer would come back later than this after it arrived is shed with an EXPIRED error instead of inferred (overload), ms; default: two of the bundle's control steps (40 ms at 50 Hz); 0: never shed.", show_default=False)] = None,
    workers: Annotated[int, typer.Option(min=1, max=256, help="Server processes sharing the port (SO_REUSEPORT), one core each; a connection and its sessions stay on one.")] = 1,
) -> None:
    """Serve a bundle to many avatars over WebSocket (docs/PROTOCOL.md); GET /health, /stats.
    Stops cleanly on Ctrl-C or SIGTERM."""

    from ..nn.bundle import resolve_bundle
    from ..serve.server import ServerOptions, run_event_loop, serve_forever

    bundle = resolve_bundle(bundle)

    token = _serving_token(host, token)

    def ready(server) -> None:
        print(f"actnet serve: {server.bundle.path} on ws://{host}:{server.port} (GET /health, /stats)", flush=True)

    status = 0
    try:
        options = ServerOptions(host=host, port=port, token=token, threads=threads, batch_budget_ms=batch_budget_ms, deadline_ms=deadline_ms)
        if workers == 1:
            run_event_loop(serve_forever(bundle, options, ready))
        else:
            from ..serve.model import load_served_bundle
            from ..serve.workers import serve_workers

            path = load_served_bundle(bundle).path  # a bad bundle is one error here, not one per worker

            def workers_ready(bound: int, pids: list[int]) -> None:
                print(f"actnet serve: {path} on ws://{host}:{bound} (GET /health, /stats), {len(pids)} workers (pids {' '.join(map(str, pids))})", flush=True)

            status = serve_workers(path, options, workers, workers_ready)
    except USER_ERRORS as exc:
        fail(exc)
    if status:
        error("actnet serve: a worker died; the others were stopped")
        raise typer.Exit(1)
    print("actnet serve: stopped", flush=True)


def serve_ray(
    bundle: Annotated[Optional[Path], typer.Argument(help="Model bundle directory: a free-body bundle (actnet train) or a jointed-body policy bundle (actnet distill-jointed or train-jointed); default: the pretrained free-body bundle (pretrained-jointed: the jointed one). Only this machine needs it: it travels to the replicas.", show_default=False)] = None,
    replicas: Annotated[int, typer.Option(min=1, max=4096, help="Server replicas across the cluster; a connection and its sessions stay on one.")] = 1,
    replica_cpus: Annotated[float, typer.Option(callback=positive, help="CPUs Ray reserves per replica.")] = 1.0,
    address: Annotated[Optional[str], typer.Option(help="Ray cluster to deploy on ('auto': the one this machine joined with `ray start`; default: start a local Ray).", show_default=False)] = None,
    host: Annotated[str, typer.Option(help="Address Ray Serve's proxy binds (127.0.0.1: this machine only).")] = "127.0.0.1",
    port: Annotated[int, typer.Option(min=1, max=65535, help="Port of Ray Serve's proxy.")] = 8000,
    token: Annotated[Optional[str], typer.Option(help="Clients must send this token in HELLO (default: $ACTNET_TOKEN, else none).")] = None,
    threads: Annotated[int, typer.Option(min=0, help="ONNX Runtime intra-op threads per replica.")] = 1,
    batch_budget_ms: Annotated[float, typer.Option(callback=positive, help="Largest inference time one batch may take, ms (as actnet serve).")] = 10.0,
    deadline_ms: Annotated[Optional[float], typer.Option(min=0.0, help="Shed STATEs not answerable this long after they arrived, ms (as actnet serve); default: two control steps.", show_default=False)] = None,
) -> None:
    """Serve a bundle on a Ray cluster through Ray Serve: the same protocol on
    ws://HOST:PORT/ (GET /health, /stats per replica). Stops on Ctrl-C or SIGTERM."""
    from ..nn.bundle import resolve_bundle
    from ..serve.model import load_served_bundle
    from ..signals import StopFlag
    from ..serve.server import ServerOptions

    try:
        bundle = load_served_bundle(resolve_bundle(bundle)).path  # a bad bundle fails before Ray is imported
    except USER_ERRORS as exc:
        fail(exc)
    try:
        from ..serve import ray_app
    except ImportError as exc:
        fail(f"actnet serve-ray needs Ray Serve ({exc.name or exc}): pip install 'actnet[cluster]'", code=1)
    token = _serving_token(host, token)
    stop = StopFlag()

    def ready(bound: int) -> None:
        stop.install()  # after ray.init, which installs its own handlers
        where = address or "a local Ray"
        print(f"actnet serve-ray: {bundle} on ws://{host}:{bound}/ (GET /health, /stats), {replicas} replicas on {where}", flush=True)

    try:
        options = ServerOptions(host=host, port=port, token=token, threads=threads, batch_budget_ms=batch_budget_ms, deadline_ms=deadline_ms)
        ray_app.run(bundle, options, replicas, replica_cpus, address, ready, stop.is_set)
    except USER_ERRORS as exc:
        fail(exc)
    except KeyboardInterrupt:  # Ctrl-C while Ray starts
        fail("actnet serve-ray: interrupted while starting", code=1)
    except Exception as exc:  # noqa: BLE001 - Ray's own errors (a replica failed to start, the port taken)
        fail(f"actnet serve-ray: Ray Serve: {' '.join(str(exc).split())[:500]}", code=1)
    print("actnet serve-ray: stopped", flush=True)


#: How many rollouts the viewer shows side by side.
MAX_SIDE_BY_SIDE = 4


def view(
    rollouts: Annotated[Optional[list[Path]], typer.Argument(metavar="ROLLOUT...", help=f"Rollout files (actnet simulate --out) or folders of them; up to {MAX_SIDE_BY_SIDE}, shown side by side on one timeline.", show_default=False)] = None,
    local: Annotated[bool, typer.Option("--local", help="Run the closed loop in the page instead (MuJoCo's WebAssembly build): the static site of `actnet site`, with the built-in clips or those given by --clip, served from a temporary folder.")] = False,
    clip: Annotated[Optional[list[str]], typer.Option("--clip", help="With --local: a clip to offer (a motion file or a built-in name; repeatable).")] = None,
    port: Annotated[int, typer.Option(min=0, max=65535, help="Port to serve on (0: any free port; the default falls back to a free one when taken).")] = 8765,
    host: Annotated[str, typer.Option(help="Address to bind (127.0.0.1: this machine only).")] = "127.0.0.1",
    no_browser: Annotated[bool, typer.Option("--no-browser", help="Print the address instead of opening a browser.")] = False,
) -> None:
    """Show rollouts in the browser viewer (three.js): both avatars, a timeline and the error
    plot. A folder (simulate --out DIR) stands for the rollouts in it. Serves the page locally
    until Ctrl-C. With --local the page runs the loop itself."""
    from ..view import view as serve_view

    if local:
        if rollouts:
            fail(ValueError("--local runs clips in the page: name them with --clip, not as rollout files"))
        raise typer.Exit(_view_local(clip, host, port, not no_browser))
    if clip:
        fail(ValueError("--clip goes with --local"))
    if not rollouts:
        fail(ValueError("name a rollout file to show (actnet view FILE), or run clips in the page with --local"))
    try:
        files = _rollout_files(rollouts)
    except USER_ERRORS as exc:
        fail(exc)
    raise typer.Exit(serve_view(files, host=host, port=port, open_browser=not no_browser, log=console.print))


def _view_local(specs: list[str] | None, host: str, port: int, open_browser: bool) -> int:
    """Write the static site into a temporary folder and serve it until Ctrl-C."""
    import tempfile

    from ..view.server import DEFAULT_PORT, open_in_browser, stop_signals, wait_for
    from ..view.site import SiteServer, write_site
    from .site import site_clips

    with tempfile.TemporaryDirectory(prefix="actnet-site-") as folder:
        try:
            clips = site_clips(specs)
            write_site(folder, clips)
            server = SiteServer(folder, host, port, fallback=port == DEFAULT_PORT)
        except USER_ERRORS as exc:
            fail(exc)
        with stop_signals() as stop, server:
            print(f"actnet viewer: {server.url}", flush=True)
            console.print(f"serving {len(clips)} clip(s) from {folder}; Ctrl-C to stop")
            if open_browser:
                open_in_browser(server.url, console.print)
            wait_for(stop)
    return 0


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



from .simulate import simulate  # noqa: E402
from .record import record  # noqa: E402
from .data import data_app  # noqa: E402
from .demo import demo_command  # noqa: E402
from .evaluate import evaluate_command  # noqa: E402
from .crossval import crossval_command  # noqa: E402
from .train import bundle_app, dagger_command, train_command, unroll_command  # noqa: E402
from .ubii import ubii_command  # noqa: E402
from .jointed import export_mjcf_command  # noqa: E402
from .train_jointed import distill_jointed_command, train_jointed_command  # noqa: E402
from .site import site_command  # noqa: E402

app.command()(clips)
app.command()(simulate)
app.command()(record)
app.command()(serve)
app.command("serve-ray")(serve_ray)
app.command()(view)
app.add_typer(data_app, name="data")
app.command("train")(train_command)
app.command("train-jointed")(train_jointed_command)
app.command("distill-jointed")(distill_jointed_command)
app.command("dagger")(dagger_command)
app.command("unroll")(unroll_command)
app.command("demo")(demo_command)
app.command("evaluate")(evaluate_command)
app.command("crossval")(crossval_command)
app.add_typer(bundle_app, name="bundle")
app.command("ubii")(ubii_command)
app.command("export-mjcf")(export_mjcf_command)
app.command("site")(site_command)

if __name__ == "__main__":  # pragma: no cover
    app()
