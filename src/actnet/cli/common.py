"""What every ``actnet`` sub-command shares: the consoles and how bad input is reported.

Every message is printed literally: the consoles interpret no Rich markup and no emoji codes,
so brackets in a path or an error message (``take[red].bvh``, ``[fixed]``) reach the user as
they are. Bad input ends in one line on stderr (``error: ...``) and exit status 2, never a
traceback: :class:`ActnetGroup` turns command-line errors into that line, and commands catch
:data:`USER_ERRORS` around their work and call :func:`fail`.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import typing
from typing import Annotated, Any, NoReturn, Optional

import typer
from rich.console import Console
from rich.text import Text
from typer.core import TyperGroup

# MuJoCo's own warnings (actnet.mujoco's log) stay quiet on the command line: a run that went
# unstable is detected from MuJoCo's warning counters and reported as one line of ours.
logging.getLogger("actnet.mujoco").addHandler(logging.NullHandler())
logging.getLogger("actnet.mujoco").propagate = False

_LITERAL = dict(markup=False, emoji=False, soft_wrap=True)
#: Messages and progress go to stderr.
console = Console(stderr=True, highlight=False, **_LITERAL)
#: Results go to stdout; tables keep every digit when stdout is a file or a pipe (rich would
#: fall back to 80 columns).
out = Console(width=None if sys.stdout.isatty() else 200, **_LITERAL)

#: Errors caused by the user's input or files (actnet's own errors are ValueError subclasses):
#: reported as one line, exit status 2, no traceback.
USER_ERRORS = (ValueError, OSError)

#: Largest accepted random seed (numpy's and MuJoCo's seeds are 32-bit).
SEED_MAX = 2**32 - 1

#: Exit status of a command whose input was fine but whose run failed (a diverged simulation).
RUN_FAILED = 1


#: ``--servo-stiffness``, shared by the commands that build a scene.
ServoStiffness = Annotated[
    float,
    typer.Option(
        min=0.0,
        help="How hard follower bones resist pushes within a step (a box, a collision), in multiples of the deadbeat gain: "
        "implicit damping k*M/dt with the matching force, so without contact the commanded velocity is still reached exactly. "
        "0: the thesis's explicit forces.",
    ),
]

#: ``--servo-stiffness-rad``, the jointed body's servo softness, shared by the commands that build it with servos.
JointServoStiffness = Annotated[
    Optional[float],
    typer.Option(
        "--servo-stiffness-rad",
        min=0.01,
        max=10.0,
        show_default=False,
        help="Jointed body: the servos' softness, the joint error at which a servo reaches its torque limit, rad "
        "(Kp = limit / S, Kv = 0.1 s * Kp; larger: softer). Default 0.1, or that of the policy bundle or dataset the command starts from. "
        "Not the free body's --servo-stiffness.",
    ),
]

#: ``--units`` of the BVH reader, shared by the commands that load clips.
UNITS_HELP = "BVH units: auto, m, cm, mm, inch, cmu (1/0.45 inch, 0.0564 m) or metres per unit (a number)."
#: How motion files are read (:class:`actnet.motion.library.BvhOptions`), shared by the commands that load clips.
MappingOption = Annotated[str, typer.Option(help="Joint mapping of motion files: auto, a preset (mixamo, cmu, cmu131, cc3, humanik) or a JSON file.")]
UnitsOption = Annotated[str, typer.Option(help=UNITS_HELP)]
UpOption = Annotated[str, typer.Option(help="Up axis of motion files: auto, y or z.")]
RootTranslationOption = Annotated[str, typer.Option(help="BVH root position: auto, absolute (channels) or offset (OFFSET + channels).")]
SkipFirstFrameOption = Annotated[str, typer.Option(help="Drop a BVH's first (T-pose) frame: auto, yes or no.")]


def bvh_options(mapping: str, units: str, up: str, root_translation: str, skip_first_frame: str, **extra):
    """The :class:`actnet.motion.library.BvhOptions` of the reading options given on the command
    line (``skip_first_frame``: auto, yes or no); ``extra``: its other fields (``body_mass``)."""
    from ..motion.library import BvhOptions

    choices = {"auto": "auto", "yes": True, "no": False}
    if skip_first_frame not in choices:
        raise typer.BadParameter("use auto, yes or no", param_hint="--skip-first-frame")
    return BvhOptions(mapping=mapping, units=units, up=up, root_translation=root_translation, skip_first_frame=choices[skip_first_frame], **extra)


def _labelled(label: str, style: str, message: object) -> Text:
    return Text.assemble((label, style), str(message))


def error(message: object) -> None:
    """Print ``error: message`` on stderr, literally."""
    console.print(_labelled("error: ", "red", message))


def warn(message: object) -> None:
    """Print ``warning: message`` on stderr, literally."""
    console.print(_labelled("warning: ", "yellow", message))


def note(message: object) -> None:
    """Print ``note: message`` on stderr, literally."""
    console.print(_labelled("note: ", "yellow", message))


def positive(value: float | None) -> float | None:
    """Option callback: the value (when given) must be greater than 0."""
    if value is not None and not value > 0:
        raise typer.BadParameter(f"{value:g} is not greater than 0")
    return value


def check_latency_fits(latency_steps: int, clips: list) -> None:
    """Refuse a ``--latency-steps`` as long as a clip: its controller would see nothing."""
    short = min(clips, key=lambda c: c.num_frames, default=None)
    if short is not None and latency_steps >= short.num_frames:
        raise typer.BadParameter(f"{latency_steps} steps is not shorter than clip {short.label} ({short.num_frames} steps at this dt)", param_hint="'--latency-steps'")


def warn_unused_seed(seed: int | None, dome: bool) -> int:
    """``--seed`` only seeds the collider dome: warn when it is given without ``--dome``.
    Returns the seed to use (0 when not given)."""
    if seed is not None and not dome:
        warn("--seed has no effect without --dome (it seeds the collider dome)")
    return seed or 0


def cell(fmt: str, value: object) -> str:
    """``value`` formatted for a table, or ``n/a`` where it is null (a metric a run that flew
    apart has none of, a ratio to an exact reference)."""
    return "n/a" if value is None else fmt.format(value)


def run_status(summary: dict) -> str:
    """A run's outcome for a table: ``no`` (held together, or stayed up), ``at T s`` (the free
    body's first joint gap above the threshold, the jointed body's fall) or ``DIVERGED at T
    s`` (the physics went unstable: a failed run)."""
    if summary.get("diverged"):
        return f"DIVERGED at {summary['diverged_at_s']:.2f} s"
    first = summary["first_fall_s"] if summary.get("body") == "jointed" else summary["first_break_s"]
    return "no" if first is None else f"at {first:.2f} s"


def report_divergence(summaries: list[dict]) -> int:
    """Print one line naming the diverged runs; the exit status (0, or :data:`RUN_FAILED`)."""
    diverged = [s for s in summaries if s.get("diverged")]
    if not diverged:
        return 0
    runs = ", ".join(f"{s['clip']} ({s['controller']}) at {s['diverged_at_s']:.2f} s" for s in diverged)
    error(f"{len(diverged)} of {len(summaries)} runs diverged (unstable physics, the body flew apart): {runs}")
    return RUN_FAILED


def fail(exc: BaseException | str, code: int = 2) -> NoReturn:
    """Report ``exc`` as one line and exit with ``code`` (2: bad input)."""
    error(exc)
    raise typer.Exit(code) from None


#: The command-line errors of the click that typer runs on (typer may ship its own copy).
ClickException = next(c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException")


def _finite_params(command: Any) -> None:
    """Make every float parameter of ``command`` (and its sub-commands) refuse NaN and
    infinities, which pass every range check."""
    for param in command.params:
        param.process_value = _refusing_non_finite(param, param.process_value)
    for sub in getattr(command, "commands", {}).values():
        _finite_params(sub)


def _is_numeric(param: Any) -> bool:
    """Whether a parameter takes numbers (typer's type descriptor, or click's type)."""
    descriptor = getattr(param, "type_descriptor", None)
    if descriptor is not None:
        annotation = descriptor.annotation
        return annotation in (float, int) or any(a in (float, int) for a in typing.get_args(annotation))
    return type(getattr(param, "type", None)).__name__ in ("FloatParamType", "FloatRange", "IntParamType", "IntRange")


def _refusing_non_finite(param: Any, process_value):
    numeric = _is_numeric(param)

    def checked(ctx: Any, value: Any) -> Any:
        for raw in value if numeric and isinstance(value, (list, tuple)) else (value,) if numeric else ():  # before any range check
            if isinstance(raw, str) and raw.strip().lower().lstrip("+-") in ("nan", "inf", "infinity"):
                raise typer.BadParameter(f"{raw!r} is not a finite number", ctx=ctx, param=param)
        value = process_value(ctx, value)
        for v in value if isinstance(value, (list, tuple)) else (value,):
            if isinstance(v, float) and not math.isfinite(v):
                raise typer.BadParameter(f"{v!r} is not a finite number", ctx=ctx, param=param)
        return value

    return checked


class ActnetGroup(TyperGroup):
    """The top-level command group: no NaN or infinity in any float option, and every command-line
    error (bad option value, missing argument, unknown option) as one line on stderr."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        _finite_params(self)

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode: bool = True, **extra: Any) -> Any:
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except ClickException as exc:
            if type(exc).__name__ != "NoArgsIsHelpError":  # that one already printed the help
                error(one_line(exc))
            sys.exit(exc.exit_code)
        except typer.Abort:
            error("aborted")
            sys.exit(130)
        except ModuleNotFoundError as exc:  # an install without the extra this command needs
            extra = EXTRAS.get((exc.name or "").split(".")[0])
            if extra is None or os.environ.get("ACTNET_DEBUG"):
                raise
            words = [a for a in (sys.argv[1:] if args is None else list(args)) if not a.startswith("-")]
            command = f"actnet {words[0]}" if words else "actnet"
            error(f"{command} needs {exc.name.split('.')[0]}, from the {extra!r} extra: pip install 'actnet[{extra}]' (or 'actnet[all]')")
            sys.exit(1)
        except USER_ERRORS as exc:  # a last line of defence: no traceback for bad input
            if os.environ.get("ACTNET_DEBUG"):
                raise
            error(f"{exc} (ACTNET_DEBUG=1 shows where)")
            sys.exit(2)
        sys.exit(rv if isinstance(rv, int) else 0)


#: The optional dependency groups of pyproject.toml, by the module a command imports: the
#: base install is the command line alone; ``serve`` runs bundles (ONNX Runtime, WebSocket,
#: Ubi Interact); ``sim`` the physics, datasets and environments; ``train`` the networks;
#: ``cluster`` serving on Ray (Ray Serve).
EXTRAS = {
    "onnxruntime": "serve", "websockets": "serve", "zmq": "serve", "google": "serve",
    "mujoco": "sim", "numba": "sim", "pyarrow": "sim", "matplotlib": "sim", "gymnasium": "sim",
    "ufbx": "sim", "pygltflib": "sim",
    "torch": "train", "onnx": "train", "safetensors": "train", "ray": "train", "tensorboard": "train", "stable_baselines3": "train",
    "fastapi": "cluster", "starlette": "cluster",
}  # fmt: skip


def one_line(exc: Any) -> str:
    """A command-line error as one line: the command, what is wrong, where to read more."""
    ctx = getattr(exc, "ctx", None)
    message = " ".join(exc.format_message().split())
    if ctx is None:
        return message
    return f"{ctx.command_path}: {message} (see {ctx.command_path} --help)"


def remote_token(connect):
    """``connect(token)`` with the token from ``$ACTNET_TOKEN`` (None when unset); a server
    that refuses it says how to give the right one."""
    from ..serve.client import ServerError
    from ..serve.protocol import ErrorCode

    token = os.environ.get("ACTNET_TOKEN")
    try:
        return connect(token)
    except ServerError as exc:
        if exc.code == ErrorCode.UNAUTHORIZED:
            raise ServerError(exc.error, f"{exc}: the server wants a token; set $ACTNET_TOKEN to it{' (it is set, to another token)' if token else ''}") from None
        raise
