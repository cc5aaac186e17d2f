"""``actnet record``: datasets from closed-loop runs (free body: the analytic controller's
velocities; jointed body: a reference controller's torques and assist)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer
from .common import (
    SEED_MAX, USER_ERRORS, MappingOption, RootTranslationOption, ServoStiffness, SkipFirstFrameOption, UnitsOption, UpOption, console, fail, out, positive,
    bvh_options, warn,
)
from ..sim import DEFAULT_SERVO_STIFFNESS

from .simulate import _check_writable
def record(
    clip_specs: Annotated[list[str], typer.Argument(metavar="CLIP...", help="Built-in clip names, bundled clips, motion files (.bvh, .fbx, .glb, .gltf) or folders of them.")],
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
    mapping: MappingOption = "auto",
    units: UnitsOption = "auto",
    up: UpOption = "auto",
    root_translation: RootTranslationOption = "auto",
    skip_first_frame: SkipFirstFrameOption = "auto",
    body: Annotated[str, typer.Option(help="free (the thesis's: analytic controller, velocity labels) or jointed (a reference controller on the jointed body: proprioception features, torque and assist labels; root motion kept).")] = "free",
    controller: Annotated[str, typer.Option(help="Jointed body: the reference controller that labels the rows: inverse-dynamics, pd or contact-inverse-dynamics (assist off).")] = "inverse-dynamics",
    assist: Annotated[str, typer.Option(help="Jointed body: the root assist while recording: off, unlimited, or K (multiples of body weight).")] = "off",
) -> None:
    """Record a dataset: every control step of a closed-loop run becomes a row.

    Free body: every control step of the analytic controller becomes a row of features X (the follower's error against the groundtruth) and labels y (the
    commanded velocities, m/s and rad/s). Jointed body (--body jointed): every control step
    of a reference controller becomes a row of proprioception and next target (X) and the
    applied joint torques and root assist (y); a run ends where the body falls."""
    from ..data.features import FeatureSpec
    from ..data.recorder import RecordOptions, record as record_runs
    from ..data.store import save_dataset
    from ..motion.library import load_clips, prepare
    from ..rig import BONES
    from ..sim import kernels
    from ..sim.dome import DomeOptions
    from ..sim.perturb import PerturbOptions
    from ..sim.scene import SceneOptions

    if body == "jointed":
        from .jointed import refuse_free_body_options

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
            from ..data.jointed_recorder import JointedRecordOptions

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
        bvh = bvh_options(mapping, units, up, root_translation, skip_first_frame)
        _check_writable(out_path, 1)
        loaded = load_clips(clip_specs, bvh, warn=warn)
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


