"""The recorder: run clips with the analytic controller and turn every step into a row.

Per run (a clip, plain or mirrored) the control loop runs lean — it only stores states —
and features and labels are computed afterwards in bulk, vectorised over all steps. The
follower starts at the clip's first frame and is commanded toward the next frame from step
0 on, so every row has the motion of one step to close (no empty first row).
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from .. import __version__
from .. import transforms as tf
from ..motion.clip import MotionClip
from ..control.analytic import AnalyticController
from ..sim.controllers import Controller
from ..sim.dome import ColliderDome, DomeOptions
from ..sim.loop import Trajectory, run
from ..sim.perturb import PerturbedController, PerturbOptions
from ..sim.scene import SceneOptions
from .features import FeatureSpec, compute_rows
from .store import Dataset

if TYPE_CHECKING:
    from .jointed_recorder import JointedRecordOptions


class RecordingError(ValueError):
    """A row failed validation; the message names the run and step."""


@dataclass(frozen=True)
class RecordOptions:
    """What to record.

    Attributes:
        spec: features to compute.
        mirror: also record each clip's mirror image (the thesis did).
        dt: control step, s.
        dome: throw boxes at the follower (None: off).
        perturb: random pushes while recording (None: off).
        seed: base seed; each run derives its own from (seed, run index, mirrored).
        scene: other physics settings (dt is taken from ``dt``).
        driver: a model bundle whose network controller drives the follower instead of the
            analytic controller (DAgger: the states a network visits, labelled by the
            analytic controller). None: the analytic controller drives.
        expert_fraction: with a driver, the fraction of steps (drawn at random, seeded) on
            which the analytic command is applied instead (DAgger's β).
    """

    spec: FeatureSpec = field(default_factory=FeatureSpec)
    mirror: bool = True
    dt: float = 0.02
    dome: DomeOptions | None = None
    perturb: PerturbOptions | None = None
    seed: int = 0
    scene: SceneOptions = field(default_factory=SceneOptions)
    driver: str | None = None
    expert_fraction: float = 0.0

    def __post_init__(self) -> None:
        if self.spec.inflight_steps:
            raise ValueError("in-flight command inputs cannot be recorded (the analytic controller has none in flight); train them with `actnet unroll --latency-steps N`")

    def to_dict(self) -> dict:
        return {
            "mirror": self.mirror, "dt": self.dt, "seed": self.seed,
            "dome": None if self.dome is None else {**asdict(self.dome), "target_bones": list(self.dome.target_bones)},
            "perturb": None if self.perturb is None else asdict(self.perturb),
            "gravity": list(self.scene.gravity), "self_collision": self.scene.self_collision, "servo_stiffness": self.scene.servo_stiffness,
            **({"driver": self.driver, "expert_fraction": self.expert_fraction} if self.driver else {}),
        }  # fmt: skip

    @classmethod
    def from_dict(cls, d: dict, spec: FeatureSpec, dt: float) -> "RecordOptions":
        """The settings :meth:`to_dict` wrote (a dataset's ``recorder`` meta), for recording
        more rows like them; per-run seeds and a driver are not carried over."""
        perturb = PerturbOptions(**{k: v for k, v in d["perturb"].items() if k != "seed"}) if d.get("perturb") else None
        dome = DomeOptions(**{k: (tuple(v) if k == "target_bones" else v) for k, v in d["dome"].items() if k != "seed"}) if d.get("dome") else None
        scene = SceneOptions(
            gravity=tuple(d.get("gravity", (0.0, 0.0, 0.0))), self_collision=bool(d.get("self_collision", False)),
            # Recordings from before the option existed were made with explicit forces (0).
            servo_stiffness=float(d.get("servo_stiffness", 0.0)),
        )  # fmt: skip
        return cls(spec=spec, dt=dt, mirror=bool(d.get("mirror", True)), perturb=perturb, dome=dome, scene=scene)

    def record_run(self, clip: MotionClip, index: int) -> "RunRows":
        """Record one run of ``clip`` (prepared: resampled to ``dt``)."""
        return record_run(clip, self, index)

    @property
    def meta(self) -> dict:
        """The dataset metadata of a recording with these options."""
        return {"dt": self.dt, "seed": self.seed, "recorder": self.to_dict(), "actnet_version": __version__}


@dataclass
class RunRows:
    """The rows of one run."""

    label: str
    clip: str
    mirrored: bool
    X: np.ndarray
    y: np.ndarray
    contact: np.ndarray
    duration_s: float
    source: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def rows(self) -> int:
        return len(self.X)


def run_seeds(seed: int, index: int, mirrored: bool) -> tuple[int, int]:
    """(dome seed, perturbation seed) of one run, independent of how runs are scheduled."""
    a, b = np.random.SeedSequence([seed, index, int(mirrored)]).generate_state(2)
    return int(a), int(b)


def simulate_for_recording(clip: MotionClip, options: RecordOptions, index: int) -> Trajectory:
    """Run ``clip`` (already at ``options.dt``) for recording; returns the trajectory."""
    dome_seed, perturb_seed = run_seeds(options.seed, index, clip.mirrored)
    hooks, extra = [], ""
    if options.dome is not None:
        dome_opts = DomeOptions(**{**asdict(options.dome), "seed": dome_seed})
        hooks.append(ColliderDome(dome_opts))
        extra = dome_opts.xml()
    scene_opts = SceneOptions(**{**asdict(options.scene), "dt": options.dt, "extra_worldbody": extra})
    controller = AnalyticController() if options.driver is None else _driver(options, perturb_seed)
    if options.perturb is not None:
        controller = PerturbedController(controller, PerturbOptions(**{**asdict(options.perturb), "seed": perturb_seed}), options.dt)
    start = (clip.positions[0], clip.rotations[0])
    return run(clip.slice(1), controller, options=scene_opts, hooks=hooks, start_pose=start)


def _driver(options: RecordOptions, seed: int) -> Controller:
    from ..control.network import NetworkController
    from ..control.switching import MixedController

    return MixedController(NetworkController(options.driver), AnalyticController(), options.expert_fraction, seed)


def rows_from_trajectory(traj: Trajectory, spec: FeatureSpec) -> tuple[np.ndarray, np.ndarray]:
    """(X, y) of every step of ``traj``, in bulk: row t from state s_t and target g_t."""
    return compute_rows(spec, traj.qpos[:-1], traj.qvel[:-1], traj.target_pos, traj.target_quat, traj.dt)


def validate_rows(label: str, X: np.ndarray, y: np.ndarray, moving: "np.ndarray | Callable[[], np.ndarray] | None" = None) -> None:
    """Raise :class:`RecordingError` naming the run and step of the first bad row: a
    non-finite value, or an all-zero feature row at a step where the groundtruth moves
    (``moving (T,)``, or a function computing it only when needed; default: every step) —
    a row that lost the error it should carry."""
    for name, arr in (("features", X), ("labels", y)):
        if np.isfinite(arr.sum()):
            continue
        bad = ~np.isfinite(arr).all(axis=1)
        if bad.any():
            t = int(np.argmax(bad))
            col = int(np.argmax(~np.isfinite(arr[t])))
            raise RecordingError(f"{label}: step {t}: non-finite {name} value in column {col}")
    zero = ~X.any(axis=1)
    if zero.any() and moving is not None:
        zero &= moving() if callable(moving) else moving
    if zero.any():
        t = int(np.argmax(zero))
        raise RecordingError(f"{label}: step {t}: all-zero feature row although the groundtruth moves")


def target_moves(traj: Trajectory, tolerance: float = 1e-9) -> np.ndarray:
    """``(T,)`` whether the groundtruth pose of step t differs from the previous one (for
    step 0: from the follower's start) by more than ``tolerance`` (m or rad) for some bone,
    i.e. whether there is motion to close."""
    prev_pos = np.concatenate([traj.pos[:1], traj.target_pos[:-1]])
    prev_quat = np.concatenate([traj.quat[:1], traj.target_quat[:-1]])
    moved = np.linalg.norm(traj.target_pos - prev_pos, axis=-1) > tolerance
    turned = tf.quat_between(prev_quat, traj.target_quat) > tolerance
    return (moved | turned).any(axis=1)


def record_run(clip: MotionClip, options: RecordOptions, index: int) -> RunRows:
    """Record one run; ``clip`` is prepared (resampled to ``options.dt``)."""
    traj = simulate_for_recording(clip, options, index)
    keep = traj.num_steps
    if traj.diverged_step is not None:
        if options.driver is None:
            raise RecordingError(f"{clip.label}: step {traj.diverged_step}: the simulation diverged (unstable physics)")
        keep = max(traj.diverged_step - 1, 1)  # a network that lost the body: keep the rows before
    X, y = rows_from_trajectory(traj, options.spec)
    X, y = X[:keep], y[:keep]
    validate_rows(clip.label, X, y, lambda: target_moves(traj)[:keep])
    return RunRows(
        label=clip.label, clip=clip.name, mirrored=clip.mirrored,
        X=X.astype(np.float32), y=y.astype(np.float32), contact=traj.contact[:keep].copy(),
        duration_s=keep * traj.dt, source=str(clip.meta.get("source", "")),
    )  # fmt: skip


def _record_job(args):
    clip, options, index = args
    return options.record_run(clip, index)


def record(
    clips: list[MotionClip],
    options: "RecordOptions | JointedRecordOptions" = RecordOptions(),
    workers: int = 1,
    progress: Callable[[RunRows], None] | None = None,
) -> Dataset:
    """Record ``clips`` (prepared; plain and, with ``options.mirror``, mirrored) into a
    dataset: the free body with :class:`RecordOptions`, the jointed body with
    :class:`~actnet.data.jointed_recorder.JointedRecordOptions`. ``workers > 1`` records runs
    in parallel processes; the result is the same."""
    names = _unique_names([c.name for c in clips])
    jobs = []
    for i, (clip, name) in enumerate(zip(clips, names)):
        clip = clip.renamed(name)
        jobs.append((clip, options, i))
        if options.mirror:
            jobs.append((clip.mirror(), options, i))
    results = _map(jobs, workers, progress)
    return _assemble(results, options)


def _map(jobs, workers: int, progress) -> list[RunRows]:
    if workers <= 1 or len(jobs) <= 1:
        out = []
        for job in jobs:
            out.append(_record_job(job))
            if progress:
                progress(out[-1])
        return out
    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else None
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futures = [pool.submit(_record_job, job) for job in jobs]
        out = []
        for fut in futures:
            out.append(fut.result())
            if progress:
                progress(out[-1])
        return out


def _assemble(results: list[RunRows], options) -> Dataset:
    runs = [
        {"clip": r.clip, "mirrored": r.mirrored, "rows": r.rows, "duration_s": round(r.duration_s, 6),
         "contact_rows": int(r.contact.sum()), "source": r.source, **r.extra}
        for r in results
    ]  # fmt: skip
    steps = np.concatenate([np.arange(r.rows, dtype=np.int32) for r in results])
    return Dataset(
        spec=options.spec,
        X=np.concatenate([r.X for r in results]),
        y=np.concatenate([r.y for r in results]),
        runs=runs,
        step=steps,
        time=(steps * options.dt).astype(np.float32),
        contact=np.concatenate([r.contact for r in results]),
        meta=options.meta,
    )


def _unique_names(names: list[str]) -> list[str]:
    seen: dict[str, int] = {}
    out = []
    for n in names:
        seen[n] = seen.get(n, 0) + 1
        out.append(n if seen[n] == 1 else f"{n}#{seen[n]}")
    return out
