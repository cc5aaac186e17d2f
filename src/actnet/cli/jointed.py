"""``actnet simulate --body jointed`` and ``actnet export-mjcf``: the jointed avatar on a floor."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.table import Table

from .common import USER_ERRORS, UnitsOption, cell, fail, out, remote_token, report_divergence, run_status, warn

@dataclass(frozen=True)
class RunSettings:
    """How :func:`simulate_jointed` and :func:`evaluate_jointed` run each clip.

    Attributes:
        latency_steps: control steps the controller sees the state late.
        dt: control step, s.
        as_json: print one JSON line per run.
        dome_seed: the collider dome's seed (clip ``i`` gets ``dome_seed + i``); None: no dome.
        deadline_s: how long a remote controller waits for each step's action (None: a step).
        predict: late, a servo controller made without latency decides on the predicted present.
        servo: the gains of ``servo`` and ``mpc`` (:class:`~actnet.sim.servo.ServoGains`'s
            fields; None: the default ones); a policy's own must equal them.
    """

    latency_steps: int = 0
    dt: float = 0.02
    as_json: bool = False
    dome_seed: int | None = None
    deadline_s: float | None = None
    predict: bool = True
    servo: dict | None = None


def servo_gains(stiffness_rad: float | None) -> dict | None:
    """``--servo-stiffness-rad``'s gains as :attr:`RunSettings.servo` (None: not given)."""
    if stiffness_rad is None:
        return None
    from ..sim.servo import ServoGains

    return asdict(ServoGains(stiffness_rad=stiffness_rad))


def jointed_controller(spec: str, assist, delay_steps: int = 0, deadline_s: float | None = None, predict: bool = True, servo: dict | None = None):
    """The controller ``spec`` names: a reference controller, ``delay_steps`` physics steps
    late (see :func:`actnet.control.jointed.reference_controller`), ``network:BUNDLE``, a
    policy bundle on servos (:mod:`actnet.control.jointed_network`; no assist; ``network``
    alone: the pretrained one, :data:`actnet.nn.bundle.PRETRAINED_JOINTED_BUNDLE`), or
    ``remote:URL``, a policy served by ``actnet serve`` (waiting ``deadline_s`` per step); ``servo``: the
    servos' gains of ``servo`` and ``mpc``, which a policy's must equal (None: the default
    ones for those, a policy's own for it). Late, a servo controller made without latency decides on the predicted present
    (:class:`actnet.control.predicted.PredictedServoController`), as contact-aware inverse
    dynamics does, unless ``predict`` is off; a
    policy trained with latency (``actnet train-jointed --latency-steps``) sees the late state
    it was trained on."""
    from ..control.jointed import reference_controller

    try:
        if spec in ("servo", "mpc", "network") or spec.startswith(("network:", "remote:", "mpc:")):
            if assist.limit != 0:
                raise ValueError(f"{spec.partition(':')[0]} drives the body through the joints' servos alone: give --assist off, not {assist.label}")
            controller = _servo_controller(spec, deadline_s, servo)
            if predict and delay_steps and controller.latency_steps == 0:
                from ..control.predicted import PredictedServoController

                return PredictedServoController(controller, delay_steps)
            return controller
        return reference_controller(spec, assist, delay_steps if predict else 0)  # its delay: the predictor's
    except ValueError as exc:  # BundleError included
        raise typer.BadParameter(str(exc), param_hint="'--controller'") from None


def _servo_controller(spec: str, deadline_s: float | None = None, servo: dict | None = None):
    """``servo`` (the servos on the reference), ``mpc`` or ``mpc:N`` (predictive sampling on
    them, with ``N`` candidate plans per control step; default 32),
    ``network:BUNDLE`` (a policy on them) or ``remote:URL`` (a served policy on them), on
    servos of gains ``servo`` (None: the default ones, or the policy's)."""
    from ..sim.servo import ServoGains

    gains = ServoGains(**servo) if servo is not None else None
    controller = _servo_controller_of(spec, deadline_s, gains or ServoGains())
    if gains is not None and controller.gains != gains:
        getattr(controller, "close", lambda: None)()  # a remote policy's connection
        raise typer.BadParameter(f"{spec} drives servos of stiffness {controller.gains.stiffness_rad} rad, damping {controller.gains.damping_s} s; --servo-stiffness-rad asks for {gains.stiffness_rad} rad (leave it out: a policy brings its own)", param_hint="'--servo-stiffness-rad'")
    return controller


def _servo_controller_of(spec: str, deadline_s: float | None, gains):
    """:func:`_servo_controller`'s controller; ``gains`` those of ``servo`` and ``mpc``."""
    from ..control.jointed_network import JointedPolicyController, ServoReferenceController

    if spec == "servo":
        return ServoReferenceController(gains)
    if spec == "mpc" or spec.startswith("mpc:"):
        from ..control.mpc import MPCConfig, SamplingMPC

        return SamplingMPC(MPCConfig(samples=mpc_samples(spec)), gains=gains)
    if spec.startswith("remote:"):
        from ..serve.remote_jointed import RemoteJointedController

        url = spec.partition(":")[2]
        return remote_token(lambda token: RemoteJointedController(url, token=token, deadline=deadline_s))
    from ..nn.bundle import resolve_bundle

    return JointedPolicyController(resolve_bundle(spec.partition(":")[2], body="jointed"))


def mpc_samples(spec: str) -> int:
    """The candidate plans per control step that ``mpc`` (32) or ``mpc:N`` (``N``) names;
    raises ValueError unless ``N`` is a whole number of at least 2."""
    from ..control.mpc import MPCConfig

    text = spec.partition(":")[2]
    if spec == "mpc":
        return MPCConfig().samples
    if not (text.isascii() and text.isdigit()) or int(text) < 2:
        raise ValueError(f"{spec}: mpc:N takes N, the expert's candidate plans per control step, a whole number of at least 2")
    return int(text)


def _warn_latency(controller, latency_steps: int) -> None:
    """Warn when a policy trained late (``latency_steps`` of its bundle) runs at another latency."""
    trained = getattr(controller, "latency_steps", 0)
    if trained and trained != latency_steps:
        warn(f"{controller.name} was trained on states {trained} control steps late and runs at --latency-steps {latency_steps}: it sees them late by another amount than it learned")


def refuse_free_body_options(**given: bool) -> None:
    """Options of the free body that the jointed body does not take (yet) are an error."""
    wrong = [f"--{name.replace('_', '-')}" for name, on in given.items() if on]
    if wrong:
        raise typer.BadParameter(f"{', '.join(wrong)} {'is' if len(wrong) == 1 else 'are'} for the free body; the jointed body does not take {'it' if len(wrong) == 1 else 'them'}", param_hint="'--body'")


#: The reference runs ``actnet evaluate --body jointed`` puts side by side: (controller, assist).
REFERENCE_RUNS = (("inverse-dynamics", "unlimited"), ("inverse-dynamics", "off"), ("pd", "unlimited"), ("pd", "off"), ("servo", "off"), ("contact-inverse-dynamics", "off"))


def simulate_jointed(clips: list, controller_spec: str, assist_text: str, settings: RunSettings, rollouts: list | None = None) -> None:
    """Run every clip (root motion kept, grounded) on the jointed body, writing a rollout per
    run where ``rollouts`` names one; print the summaries; exit 1 if a run diverged."""
    summaries = run_all(clips, [(controller_spec, assist_text)], settings, rollouts)
    if not settings.as_json:
        out.print(jointed_table(summaries))
    raise typer.Exit(report_divergence(summaries))


def evaluate_jointed(clips: list, settings: RunSettings, policy: str | None = None, expert: str | None = None) -> None:
    """The jointed body's references side by side on every clip (:data:`REFERENCE_RUNS`): the
    gap a learned controller must close; with ``policy`` (``network:BUNDLE``) that policy
    first, with no assist, and with ``expert`` (``mpc`` or ``mpc:N``) predictive sampling after it. A run
    that falls or diverges is a result, not a failure of the command."""
    runs = ([(policy, "off")] if policy else []) + ([(expert, "off")] if expert else []) + list(REFERENCE_RUNS)
    summaries = run_all(clips, runs, settings)
    if not settings.as_json:
        out.print(jointed_table(summaries, title=f"jointed body: {'the policy beside ' if policy else ''}the references"))


def run_all(clips: list, runs, settings: RunSettings, rollouts: list | None = None) -> list[dict]:
    """Each clip with each ``(controller, assist)``; one JSON line per run with ``as_json``.
    Under the dome, the same boxes fly at every run of a clip; ``rollouts``: a rollout path
    (or None) per run, in order."""
    from ..sim import kernels
    from ..sim.jointed_loop import Assist

    try:
        assists = [Assist.parse(a) for _, a in runs]
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="'--assist'") from None
    kernels.warm_up()
    summaries = []
    policies: dict = {}  # network:BUNDLE and remote:URL controllers, loaded or connected once
    try:
        _run_clips(clips, runs, assists, settings, rollouts, policies, summaries)
    finally:
        for controller in policies.values():
            getattr(controller, "close", lambda: None)()
    return summaries


def _run_clips(clips, runs, assists, settings: RunSettings, rollouts, policies: dict, summaries: list) -> None:
    """:func:`run_all`'s loop: append each run's summary to ``summaries``."""
    from ..motion.fidelity import clip_fidelity
    from ..sim.dome import ColliderDome, DomeOptions
    from ..sim.joint_space import joint_reference
    from ..sim.jointed_body import JointedOptions, build_jointed
    from ..sim.jointed_loop import run_jointed
    from ..sim.jointed_metrics import summarize_jointed
    from ..sim.rollout import write_jointed_rollout

    dt, dome_seed = settings.dt, settings.dome_seed
    for i, clip in enumerate(clips):
        try:
            dome = None if dome_seed is None else DomeOptions(seed=dome_seed + i)
            options = JointedOptions(control_dt=dt)
            delay = settings.latency_steps * round(dt / options.physics_dt)  # physics steps
            bodies: dict = {}  # servo gains (None: motors) -> (body, reference)
            for (spec, _), assist in zip(runs, assists):
                hooks = [ColliderDome(dome)] if dome else []
                controller = policies.get(spec)
                if controller is None:
                    controller = jointed_controller(spec, assist, delay, settings.deadline_s, settings.predict, settings.servo)
                    _warn_latency(controller, settings.latency_steps)
                if spec == "network" or spec.startswith(("network:", "remote:")):
                    policies[spec] = controller
                servo = getattr(controller, "gains", None)
                if servo not in bodies:
                    body = build_jointed(clip.rig, options, extra_worldbody=dome.xml() if dome else "", servo=servo)
                    bodies[servo] = (body, joint_reference(clip, body))
                body, reference = bodies[servo]
                traj = run_jointed(body, reference, controller, dt=dt, latency_steps=settings.latency_steps, assist=assist, hooks=hooks)
                summaries.append(summarize_jointed(traj) | {"servo": asdict(servo) if servo else None, "reference": reference.report, "retarget": clip_fidelity(clip)})
                if hasattr(controller, "summary"):  # a remote policy: round trips, missed deadlines
                    summaries[-1]["remote"] = controller.summary()
                path = rollouts[len(summaries) - 1] if rollouts else None
                if path is not None:
                    write_jointed_rollout(path, traj, clip.rig, summaries[-1], dome=hooks[0] if hooks else None)
                if settings.as_json:
                    print(json.dumps(summaries[-1]), flush=True)
        except USER_ERRORS as exc:
            fail(exc)
    return summaries


def jointed_table(summaries: list[dict], title: str = "jointed body: tracking under gravity") -> Table:
    """A table of :func:`~actnet.sim.jointed_metrics.summarize_jointed` dicts."""
    table = Table(title=title)
    cols = [
        ("clip", lambda s: s["clip"]), ("controller", lambda s: s["controller"]), ("assist", lambda s: s["assist"]),
        ("s", lambda s: f"{s['seconds']:.1f}"), ("mpjpe mm", lambda s: cell("{:.3f}", _mm(s["mpjpe_m"]))),
        ("local mm", lambda s: cell("{:.3f}", _mm(s["mpjpe_local_m"]))), ("fell", run_status),
        ("hits: fell after", lambda s: f"{s['hits_then_fell']} of {s['hits']}" if s.get("hits") else "-"),
        ("assist ratio", lambda s: cell("{:.3f}", s["assist_ratio"])), ("torque sat", lambda s: f"{s['torque_saturation']:.3f}"),
        ("foot skate m/s", lambda s: cell("{:.3f}", s["foot_skate_m_s"])), ("steps/s", lambda s: f"{s['steps_per_second']:,.0f}"),
    ]  # fmt: skip
    for head, _ in cols:
        table.add_column(head, justify="left" if head in ("clip", "controller", "assist") else "right")
    for s in summaries:
        table.add_row(*(fmt(s) for _, fmt in cols))
    return table


def _mm(metres: float | None) -> float | None:
    return None if metres is None else metres * 1e3


def export_mjcf_command(
    out_path: Annotated[Path, typer.Argument(metavar="OUT.xml", help="The MJCF file to write.")],
    body: Annotated[str, typer.Option(help="free (16 free rigid bodies, the thesis's) or jointed (one tree on a floor, under gravity).")] = "jointed",
    clip: Annotated[Optional[str], typer.Option(help="Size the body from this clip's skeleton (a motion file or a clip name); default: the default rig.")] = None,
    body_mass: Annotated[float, typer.Option(min=1.0, max=1000.0, help="Body mass in kg (de Leva 1996 segment masses).")] = 75.0,
    units: UnitsOption = "auto",
    servo: Annotated[bool, typer.Option("--servo", help="Jointed body: position servos on the joints (ctrl: target angles, rad, within each joint's range; JointedTrack-v0's action='pd') instead of torque motors.")] = False,
) -> None:
    """Write the avatar's MuJoCo model. The jointed one loads in MuJoCo's own viewer
    (`python -m mujoco.viewer --mjcf OUT.xml`), with a motor on every joint DOF (ctrl in
    [-1, 1] times the joint's torque limit), or with --servo a position servo (ctrl: the
    DOF's target coordinate, rad)."""
    from ..io import atomic_path
    from ..motion.library import BvhOptions, load_clip
    from ..rig import Rig
    import mujoco

    from ..sim.jointed_body import JointedOptions, jointed_xml
    from ..sim.scene import SceneOptions, scene_xml
    from ..sim.servo import ServoGains

    if body not in ("free", "jointed"):
        raise typer.BadParameter(f"use free or jointed, got {body!r}", param_hint="'--body'")
    if servo and body != "jointed":
        raise typer.BadParameter("servos drive the jointed body's joints: give --body jointed", param_hint="'--servo'")
    gains = ServoGains() if servo else None
    try:
        rig = load_clip(clip, BvhOptions(units=units, body_mass=body_mass)).rig if clip else Rig.default(body_mass=body_mass)
        xml = jointed_xml(rig, JointedOptions(), servo=gains, servo_ctrl_limited=True) if body == "jointed" else scene_xml(rig, SceneOptions())
        mujoco.MjModel.from_xml_string(xml)  # what is written compiles
        with atomic_path(out_path) as tmp:
            tmp.write_text(xml)
    except USER_ERRORS as exc:
        fail(exc)
    out.print(f"wrote {out_path}: the {body} body{' with servos' if servo else ''} ({rig.height:.2f} m, {float(rig.masses.sum()):.1f} kg); view it with: python -m mujoco.viewer --mjcf {out_path}")
