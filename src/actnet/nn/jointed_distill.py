"""Distilling the expert into a policy of the jointed body: DAgger on predictive sampling.

The expert (:class:`~actnet.control.mpc.SamplingMPC`, ``--controller mpc``) keeps the body up
with no assist but plans 32 rollouts of 0.5 s every 20 ms control step; a policy is one
forward pass. Distillation follows MoCapAct's recipe (Wagener et al. 2022), DAgger (Ross,
Gordon & Bagnell 2011) with the noise of DART (Laskey et al. 2017):

- **round 0**: the expert drives every training clip (its mirrors and time-warps with it),
  with Gaussian noise of ``noise_rad`` on the targets it sends (on every step it drives, in
  every round), so the states it visits include those a little off its own path; at every
  control step the observation (:func:`actnet.data.proprio.observe`, as the policy will see
  it) and the expert's action (clean, as planned) are a row;
- **round r >= 1**: the last round's policy drives, the expert acting instead on a fraction
  ``beta ** r`` of the control steps chosen at random; the expert still plans at every step
  the policy visits, and its action labels the row. With ``takeover_m`` the expert also takes
  over whenever the body's Hips stray that far from the reference's and drives for
  ``takeover_steps`` control steps from there (HG-DAgger's intervention, Kelly et al. 2019): the policy's
  episodes go on past the point where it would fall, and the states it strays into are
  labelled with the way back. Episodes start at the clip's start and
  every ``segment_seconds`` after it, so an early fall does not hide the rest of a clip. Rows
  of all rounds are kept;
- after each round, an MLP (:class:`~actnet.nn.jointed_ppo.PolicyNet`) is fitted to all rows
  by mean squared error and written as a policy bundle of action kind ``"servo"``
  (:mod:`actnet.nn.policy_bundle`), which the next round drives with.

A run that falls ends there (the expert's labels of a fallen body teach nothing). Episodes are
independent, so they run in worker processes here (one MuJoCo thread each) or, with ``ray``,
as Ray tasks anywhere on a cluster.
"""

from __future__ import annotations

import contextlib
import tempfile
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from ..control.jointed_network import JointedPolicyController, ServoReferenceController
from ..control.mpc import MPCConfig, SamplingMPC
from ..sim.jointed_loop import JointObservation
from ..sim.servo import PD_ACTION_RAD, ServoGains
from .policy_bundle import META_FILE

#: The normaliser's smallest variance per observation column (a column constant in the rows,
#: such as a joint the clips never move, must not be scaled up without bound).
VAR_FLOOR = 1e-4


@dataclass(frozen=True)
class DistillConfig:
    """DAgger's settings (see the module docstring).

    Attributes:
        rounds: rounds to run (round 0 is the expert's alone; 0 rounds: only refit the rows
            a run resumes from).
        beta: round ``r`` lets the expert act on a fraction ``beta ** r`` of its steps.
        noise_rad: standard deviation of the noise on the expert's targets wherever it drives, rad.
        hidden: the policy's hidden layer widths (tanh).
        epochs, batch_size, learning_rate, weight_decay: the fit's (AdamW, mean squared
            error).
        obs_noise: the fit adds Gaussian noise of this many standard deviations (of each
            observation column) to its inputs: the policy must answer near the states it
            was shown, not only on them (refitting the same rows, it stays up on 1 of the 12
            built-in clips it was trained on without it, on 5 with 0.3: docs/RESULTS.md).
        workers: worker processes for the episodes (each runs the expert on one thread).
        seed: seeds the episodes and the fits.
        mpc: the expert's settings (its ``threads`` per episode).
        scale_rad: what an action of 1 moves a servo's target by, rad.
        segment_seconds: rounds after the first also start an episode every this many
            seconds of each clip (:func:`episode_clips`; 0: whole clips only).
        previous_action: the policy observes the action decided at the last control step
            too (:class:`~actnet.data.proprio.JointedFeatureSpec`); meant with the expert's
            ``nominal="anchored"`` (or ``"hold"``), whose answer then starts from that action.
        takeover_m: in every round a policy drives, the expert takes over where the body's Hips
            are farther than this from the reference's (m; 0: never), and drives for
            ``takeover_steps`` control steps from that step on (the last time they were).
        lookahead: the control steps ahead whose reference frames the policy observes too
            (``ahead<a>.*``, :class:`~actnet.data.proprio.JointedFeatureSpec`): the motion
            coming, which the expert plans against over its horizon.
    """

    rounds: int = 4
    beta: float = 0.5
    noise_rad: float = 0.005
    hidden: tuple[int, ...] = (256, 256)
    epochs: int = 100
    batch_size: int = 256
    learning_rate: float = 1e-3
    weight_decay: float = 0.01
    obs_noise: float = 0.3
    workers: int = 2
    seed: int = 0
    mpc: MPCConfig = field(default_factory=lambda: MPCConfig(threads=1))
    scale_rad: float = PD_ACTION_RAD  # the servo offsets' unit, as JointedTrack-v0's PD action
    segment_seconds: float = 2.0
    previous_action: bool = False
    lookahead: tuple[int, ...] = ()
    takeover_m: float = 0.0
    takeover_steps: int = 25

    def __post_init__(self) -> None:
        from ..data.proprio import check_lookahead

        if not (self.takeover_m >= 0.0 and self.takeover_steps >= 1):
            raise ValueError(f"need takeover_m >= 0 and takeover_steps >= 1, got {self.takeover_m}, {self.takeover_steps}")

        object.__setattr__(self, "lookahead", check_lookahead(self.lookahead))
        if self.rounds < 0 or self.workers < 1 or self.epochs < 1 or self.batch_size < 1:
            raise ValueError(f"rounds must be >= 0, workers, epochs and batch_size >= 1, got {self.rounds}, {self.workers}, {self.epochs}, {self.batch_size}")
        if not (0.0 <= self.beta <= 1.0) or not (self.noise_rad >= 0.0 and self.segment_seconds >= 0.0) or not (self.scale_rad > 0.0 and self.learning_rate > 0.0):
            raise ValueError(f"need 0 <= beta <= 1, noise_rad >= 0, segment_seconds >= 0, scale_rad > 0 and learning_rate > 0, got {self}")


@dataclass(frozen=True)
class EpisodeTask:
    """One labelled episode: ``clip`` (a :class:`~actnet.motion.clip.MotionClip`) driven by
    the policy bundle whose files are ``bundle`` (file name -> bytes, so that a worker on
    another machine needs no shared disk; None: the expert alone), the expert acting on a
    fraction ``expert_fraction`` of the steps, its targets with noise ``noise_rad``; ``seed``
    seeds the expert's samples and, independently, the noise and the choice of steps; with
    ``previous_action`` the rows' observations end with the action decided at the last step;
    ``lookahead``: the control steps ahead whose reference frames they hold; ``takeover_m``,
    ``takeover_steps``: the expert's takeover (:class:`DistillConfig`); ``servo`` the servos' gains (the body's, the expert's and the policy's)."""

    clip: object
    bundle: dict[str, bytes] | None
    expert_fraction: float
    noise_rad: float
    seed: int
    mpc: MPCConfig
    scale_rad: float
    previous_action: bool = False
    servo: ServoGains = field(default_factory=ServoGains)
    lookahead: tuple[int, ...] = ()
    takeover_m: float = 0.0
    takeover_steps: int = 25


@dataclass
class EpisodeRows:
    """What one episode gave: ``X (T, O)`` observations (O = 151; 55 more per lookahead step, 37 more with the previous action) and ``y (T, 37)`` the expert's
    actions (in [-1, 1]) at its ``T`` control steps, float32; the clip's name and whether it
    is a mirror image, its length (control steps), the step it fell at (or None), the wall
    time (s) and the control steps the expert drove."""

    clip: str
    mirrored: bool
    X: np.ndarray
    y: np.ndarray
    clip_steps: int
    fell_step: int | None
    wall_seconds: float
    expert_steps: int = 0


def label_episode(task: EpisodeTask) -> EpisodeRows:
    """Run ``task`` (see :class:`EpisodeTask`) and return its rows."""
    from ..sim.joint_space import joint_reference
    from ..sim.jointed_body import build_jointed
    from ..sim.jointed_loop import run_jointed

    body = build_jointed(task.clip.rig, servo=task.servo)
    reference = joint_reference(task.clip, body)
    with tempfile.TemporaryDirectory(prefix="actnet-dagger-") as folder:
        if task.bundle is not None:
            for name, data in task.bundle.items():
                (Path(folder) / name).write_bytes(data)
        controller = DAggerController(task, folder if task.bundle is not None else None)
    t0 = time.perf_counter()
    traj = run_jointed(body, reference, controller)
    n = len(controller.rows_X)
    X = np.asarray(controller.rows_X, np.float32).reshape(n, -1)
    y = np.asarray(controller.rows_y, np.float32).reshape(n, -1)
    steps = (reference.num_frames - 1) // controller.substeps
    fell = traj.fell_step if traj.fell_step is not None else traj.diverged_step  # either way the run ended early
    name = task.clip.name.removesuffix(MIRROR_SUFFIX) if task.clip.mirrored else task.clip.name
    return EpisodeRows(name, bool(task.clip.mirrored), X[: traj.num_steps], y[: traj.num_steps], steps, fell, time.perf_counter() - t0, controller.expert_steps)


#: :func:`~actnet.nn.jointed_ppo.augmented_clips` names a mirror image ``<name>~mirror``.
MIRROR_SUFFIX = "~mirror"


def bundle_files(path: str | Path) -> dict[str, bytes]:
    """The files of the policy bundle at ``path`` (checked on loading), by name."""
    from .policy_bundle import load_policy_bundle

    bundle = load_policy_bundle(path)
    return {p.name: p.read_bytes() for p in (bundle.path / META_FILE, bundle.weights_path, bundle.onnx_path)}


class DAggerController(ServoReferenceController):
    """The servos driven by a policy or by the expert, the expert labelling every step.

    At each control step: the expert plans from the state (its action is the row's label),
    then either the expert (with probability ``task.expert_fraction``, or while it has taken
    over: ``task.takeover_m``; its action plus Gaussian noise of ``task.noise_rad``) or the
    policy drives the step. The action decided at
    the last control step, whoever decided it (without the noise: that is a disturbance of
    the body, not a decision), is what both the expert (its ``"anchored"`` or ``"hold"``
    nominal) and the policy (its previous action, if it observes one) start from."""

    name = "dagger"
    action_kind = "servo"

    def __init__(self, task: EpisodeTask, bundle_path: str | Path | None = None) -> None:
        expert_seed, self.noise_seed = episode_seeds(task.seed)
        self.expert = SamplingMPC(replace(task.mpc, seed=expert_seed), task.servo)
        self.policy = JointedPolicyController(bundle_path) if bundle_path is not None else None
        if self.policy is not None:
            _check_policy(self.policy, task.scale_rad, task.previous_action, task.servo, task.lookahead)
        super().__init__(self.expert.gains, task.scale_rad)
        self.expert.scale_rad = task.scale_rad
        self.previous_action, self.lookahead = task.previous_action, task.lookahead
        self.task = task
        self.rows_X: list[np.ndarray] = []
        self.rows_y: list[np.ndarray] = []

    def reset(self, body, reference) -> None:
        super().reset(body, reference)
        self.expert.reset(body, reference)
        if self.policy is not None:
            self.policy.reset(body, reference)
        self.rng = np.random.default_rng(self.noise_seed)
        self.rows_X, self.rows_y = [], []
        self.expert_steps = self.takeover_left = 0
        self.decided = np.zeros_like(self.action)  # the last step's decision, without the noise

    def last_decision(self) -> np.ndarray:
        return self.decided

    def decide(self, obs: JointObservation) -> None:
        self.expert.action[:] = self.decided  # the last step's decision: the "anchored" or "hold" nominal
        self.expert.decide(obs)
        label = np.clip(self.expert.action, -1.0, 1.0)
        self.rows_X.append(self.policy_observation(obs)[0])
        self.rows_y.append(label)
        if self.policy is None or self._taken_over(obs) or self.rng.random() < self.task.expert_fraction:
            self.expert_steps += 1
            noise = self.rng.normal(0.0, self.task.noise_rad, self.action.shape) if self.task.noise_rad > 0 else 0.0
            self.decided[:] = label
            self.action[:] = label + noise / self.scale_rad  # the label as applied: within the policy's range
        else:
            self.policy.action[:] = self.decided  # its previous action: the last step's decision
            self.policy.decide(obs)
            self.decided[:] = self.action[:] = self.policy.action

    def _taken_over(self, obs: JointObservation) -> bool:
        """Whether the expert drives this step by its takeover: the observed Hips farther than
        ``takeover_m`` from the reference's at that step, or fewer than ``takeover_steps``
        control steps since they were."""
        if self.task.takeover_m > 0:
            reference = self.reference.qpos[min(obs.observed_step, self.last), :3]
            if np.linalg.norm(obs.qpos[:3] - reference) > self.task.takeover_m:
                self.takeover_left = self.task.takeover_steps
        if self.takeover_left == 0:
            return False
        self.takeover_left -= 1
        return True


def episode_seeds(seed: int) -> tuple[int, int]:
    """An episode's two independent seeds from its ``seed``: the expert's samples', and the
    noise's and the choice of steps'."""
    expert, noise = np.random.SeedSequence(seed).generate_state(2)
    return int(expert), int(noise)


def _check_policy(policy: JointedPolicyController, scale_rad: float, previous_action: bool, servo: ServoGains, lookahead: tuple[int, ...] = ()) -> None:
    """Refuse a policy DAgger cannot drive with: another action kind, scale or servo gains,
    trained late, or observing otherwise than the rows (``previous_action``, ``lookahead``)."""
    if policy.lookahead != lookahead:
        raise ValueError(f"{policy.name}: it looks ahead {list(policy.lookahead)} control steps; this distillation's rows {list(lookahead)} (--lookahead)")
    if policy.action_kind != "servo":
        raise ValueError(f"{policy.name}: DAgger drives with servo-offset policies, this one's actions are {policy.action_kind!r}")
    if abs(policy.scale_rad - scale_rad) > 1e-12 or policy.latency_steps:
        raise ValueError(f"{policy.name}: acts at scale {policy.scale_rad} rad with latency {policy.latency_steps}; DAgger labels at scale {scale_rad} rad and latency 0")
    if policy.previous_action != previous_action:
        raise ValueError(f"{policy.name}: its observation {'ends' if policy.previous_action else 'does not end'} with the previous action; this distillation's {'does' if previous_action else 'does not'}")
    if policy.gains != servo:
        raise ValueError(f"{policy.name}: drives servos {policy.gains}; this distillation's are {servo}")


def run_episodes(tasks: list[EpisodeTask], workers: int = 1, ray: str | None = None) -> list[EpisodeRows]:
    """:func:`label_episode` of every task, in order: here (``workers == 1``), in that many
    worker processes, or as Ray tasks (``ray``: ``local``, ``auto`` or a cluster address;
    one CPU per expert thread)."""
    if ray:
        import ray as ray_module

        from .ray_vec_env import init_ray

        connected = init_ray(ray)
        try:
            remote = ray_module.remote(num_cpus=tasks[0].mpc.threads if tasks else 1)(label_episode)
            return list(ray_module.get([remote.remote(t) for t in tasks]))
        finally:
            if connected:  # this call connected: it disconnects (distill connects once for all rounds)
                ray_module.shutdown()
    if workers > 1 and len(tasks) > 1:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(min(workers, len(tasks))) as pool:  # leaving it early terminates the workers
            rows = pool.map(label_episode, tasks, chunksize=1)
            pool.close()  # done: the workers exit on their own, their queues' semaphores released
            pool.join()
            return rows
    return [label_episode(t) for t in tasks]


def fit_policy(X: np.ndarray, y: np.ndarray, config: DistillConfig, progress: Callable[[int, float], None] | None = None):
    """A :class:`~actnet.nn.jointed_ppo.PolicyNet` fitted to observations ``X (N, O)`` and
    actions ``y (N, 37)`` in [-1, 1] by mean squared error (AdamW, ``config.epochs`` over the
    rows in shuffled minibatches, inputs with ``config.obs_noise`` noise); its normaliser is
    the rows' mean and variance (at least :data:`VAR_FLOOR`). Returns the network and its
    mean squared error on the rows as they are."""
    import torch

    from .jointed_ppo import PolicyNet

    torch.manual_seed(config.seed)
    net = PolicyNet(X.shape[1], y.shape[1], config.hidden, X.mean(axis=0), np.maximum(X.var(axis=0), VAR_FLOOR))
    opt = torch.optim.AdamW(net.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    noise_std = config.obs_noise / net.obs_inv_std  # (O,) raw units
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=config.epochs)
    tx, ty = torch.from_numpy(np.asarray(X, np.float32)), torch.from_numpy(np.asarray(y, np.float32))
    gen = torch.Generator().manual_seed(config.seed)
    net.train()
    for epoch in range(config.epochs):
        order = torch.randperm(len(tx), generator=gen)
        total = 0.0
        for start in range(0, len(tx), config.batch_size):
            idx = order[start : start + config.batch_size]
            x = tx[idx] + noise_std * torch.randn(len(idx), tx.shape[1], generator=gen) if config.obs_noise > 0 else tx[idx]
            loss = torch.mean((net.unclipped(x) - ty[idx]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        sched.step()
        if progress:
            progress(epoch + 1, total / len(tx))
    with torch.no_grad():
        mse = float(torch.mean((net.eval()(tx) - ty) ** 2))
    return net, mse


@dataclass
class RoundReport:
    """One DAgger round: its index, the expert's fraction of the steps, the episodes run, the
    rows it added and the rows in all, the episodes that fell, the seconds of motion driven
    of the seconds the clips hold, the fit's last loss, the round's wall time (s), and the
    fraction of its steps the expert drove (chosen at random or taken over)."""

    index: int
    expert_fraction: float
    episodes: int
    rows_added: int
    rows_total: int
    fell: int
    seconds_driven: float
    clip_seconds: float
    loss: float
    wall_seconds: float
    expert_share: float = 0.0


def distill(out_dir: str | Path, task, config: DistillConfig = DistillConfig(), dataset_path: str | Path | None = None, ray: str | None = None, progress: Callable[[RoundReport], None] | None = None, resume: str | Path | None = None) -> list[RoundReport]:
    """DAgger (see the module docstring) on the clips of ``task`` (a
    :class:`~actnet.nn.jointed_ppo.TaskConfig`: clips, mirrors, time-warps); after every round
    the policy bundle at ``out_dir`` and, with ``dataset_path``, the rows so far (a Parquet
    dataset, labels ``servo_action``) are written, each atomically. With ``resume`` (such a
    dataset) its rows come first: a policy fitted to them is written and drives the next
    round, and ``config.rounds`` more rounds follow (none: a refit with other settings). ``progress`` gets each round's
    :class:`RoundReport`. Returns them all."""
    from .jointed_ppo import _body_of, augmented_clips, check_replaceable

    out_dir = Path(out_dir)
    check_replaceable(out_dir)  # before the hours of planning, not after
    if config.rounds == 0 and resume is None:
        raise ValueError("0 rounds only refit the rows of a run resumed from (give resume)")
    if task.latency_steps or task.dome or task.episode_seconds != type(task)().episode_seconds:
        raise ValueError("distillation runs whole clips at latency 0 without the dome: leave latency_steps, dome and episode_seconds at their defaults")
    if task.action != type(task)().action or task.previous_action or task.lookahead:
        raise ValueError("distillation's action is the expert's (servo offsets) and its observation is set by DistillConfig.previous_action and DistillConfig.lookahead: leave the task's action, previous_action and lookahead at their defaults")
    if dataset_path is not None:
        check_dataset_path(Path(dataset_path))
    clips = augmented_clips(task)
    body = _body_of(clips[0], task.servo)
    rows = ExpertRows.load(resume, config.scale_rad, body.control_dt, config.previous_action, task.servo, config.lookahead) if resume is not None else ExpertRows()
    first = rows.next_round
    reports: list[RoundReport] = []

    def write(net, loss: float) -> None:
        training = {"algorithm": "DAgger on predictive sampling (actnet distill-jointed)", "distill": _jsonable_config(config), "task": {"clips": [c.name for c in clips], "mirrors": task.mirrors, "warps": list(task.warps), "servo": asdict(task.servo)}, "rounds": [asdict(x) for x in reports], "resumed_from": Path(resume).name if resume is not None else None, "backend": f"ray ({ray})" if ray else f"{config.workers} worker process(es)"}
        if dataset_path is not None:
            rows.save(dataset_path, body.control_dt, config.scale_rad, training, config.previous_action, task.servo, config.lookahead)
        save_policy_bundle_servo(net, out_dir, body, config, loss, training)

    if first:
        write(*fit_policy(*rows.arrays(), config))  # the policy that drives the first new round
    with _ray_connection(ray):
        for r in range(first, first + config.rounds):
            t0 = time.perf_counter()
            fraction = config.beta**r
            files = bundle_files(out_dir) if r else None
            segments = episode_clips(clips, config.segment_seconds if r else 0.0)
            tasks = [EpisodeTask(c, files, fraction, config.noise_rad, config.seed + 7919 * r + i, config.mpc, config.scale_rad, config.previous_action, task.servo, config.lookahead, config.takeover_m, config.takeover_steps) for i, (c, _) in enumerate(segments)]
            got = run_episodes(tasks, config.workers, ray)
            rows.add(got, [start for _, start in segments], r)
            net, loss = fit_policy(*rows.arrays(), config)
            added = sum(len(e.X) for e in got)
            reports.append(RoundReport(
                r, fraction, len(got), added, len(rows), sum(e.fell_step is not None for e in got),
                added * body.control_dt, sum(e.clip_steps for e in got) * body.control_dt, loss, time.perf_counter() - t0,
                sum(e.expert_steps for e in got) / max(added, 1),
            ))  # fmt: skip
            write(net, loss)
            if progress:
                progress(reports[-1])
    return reports


@contextlib.contextmanager
def _ray_connection(ray: str | None):
    """Connected to Ray for the block (with ``ray``: every round's episodes on one
    connection), and disconnected after it if this connected."""
    if not ray:
        yield
        return
    import ray as ray_module

    from .ray_vec_env import init_ray

    connected = init_ray(ray)
    try:
        yield
    finally:
        if connected:
            ray_module.shutdown()


@dataclass
class ExpertRows:
    """The labelled episodes of a distillation so far, with each one's start in its clip (s)
    and its round."""

    episodes: list[EpisodeRows] = field(default_factory=list)
    starts: list[float] = field(default_factory=list)
    rounds: list[int] = field(default_factory=list)

    def __len__(self) -> int:
        return sum(len(e.X) for e in self.episodes)

    @property
    def next_round(self) -> int:
        return max(self.rounds) + 1 if self.rounds else 0

    def add(self, episodes: list[EpisodeRows], starts: list[float], round_index: int) -> None:
        self.episodes += episodes
        self.starts += starts
        self.rounds += [round_index] * len(episodes)

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """``X (N, O)``, ``y (N, 37)`` float32: every row."""
        return np.concatenate([e.X for e in self.episodes]), np.concatenate([e.y for e in self.episodes])

    def save(self, path: str | Path, dt: float, scale_rad: float, training: dict, previous_action: bool = False, servo: ServoGains = ServoGains(), lookahead: tuple[int, ...] = ()) -> Path:
        """Write the rows as an actnet dataset (Parquet, atomically): features ``proprio``
        (with ``lookahead``'s frames; with ``previous_action``, ending with the last step's decision), labels ``servo_action``; one run per episode (``runs[i]``: its ``round``, ``start_s``
        in its clip and ``fell_s``); ``meta.scale_rad`` the actions' scale, ``meta.servo``
        the servos' gains the expert labelled on."""
        from ..data.proprio import JointedFeatureSpec
        from ..data.store import Dataset, save_dataset

        runs = [
            {"clip": e.clip, "mirrored": e.mirrored, "rows": len(e.X), "duration_s": len(e.X) * dt, "round": k, "start_s": start, "fell_s": None if e.fell_step is None else e.fell_step * dt}
            for e, k, start in zip(self.episodes, self.rounds, self.starts)
        ]  # fmt: skip
        steps = np.concatenate([np.arange(len(e.X)) for e in self.episodes]).astype(np.int32)
        X, y = self.arrays()
        data = Dataset(
            spec=JointedFeatureSpec(labels="servo_action", previous_action=previous_action, lookahead=lookahead), X=X, y=y, runs=runs, step=steps, time=(steps * dt).astype(np.float32),
            contact=np.zeros(len(steps), bool), meta={"dt": dt, "scale_rad": scale_rad, "servo": asdict(servo), "recorder": {"distill": training}},
        )  # fmt: skip
        return save_dataset(data, path)

    @classmethod
    def load(cls, path: str | Path, scale_rad: float, dt: float, previous_action: bool = False, servo: ServoGains = ServoGains(), lookahead: tuple[int, ...] = ()) -> "ExpertRows":
        """The rows of a dataset :meth:`save` wrote, refused when its labels, action scale,
        control step, observation (``previous_action``, ``lookahead``) or servo gains are not these (a
        dataset without ``meta.servo`` was labelled on the default gains)."""
        from ..data.store import load_dataset

        data = load_dataset(path)
        if data.spec.body != "jointed" or getattr(data.spec, "labels", None) != "servo_action":
            raise ValueError(f"{path}: not a dataset of the expert's actions (labels servo_action, as distill-jointed writes)")
        if data.meta.get("scale_rad") != scale_rad or abs(data.dt - dt) > 1e-12:
            raise ValueError(f"{path}: actions at scale {data.meta.get('scale_rad')} rad and dt {data.dt} s; this distillation's are {scale_rad} and {dt}")
        if data.spec.previous_action != previous_action:
            raise ValueError(f"{path}: its observations {'end' if data.spec.previous_action else 'do not end'} with the previous action; this distillation's {'do' if previous_action else 'do not'} (--previous-action)")
        if data.spec.lookahead != lookahead:
            raise ValueError(f"{path}: its observations look ahead {list(data.spec.lookahead)} control steps; this distillation's {list(lookahead)} (--lookahead)")
        theirs = dataset_servo(path, data.meta.get("servo"))
        if theirs != servo:
            raise ValueError(f"{path}: labelled on servos {theirs}; this distillation's are {servo} (--servo-stiffness-rad)")
        rows, b = cls(), data.boundaries
        for i, r in enumerate(data.runs):
            fell = None if r.get("fell_s") is None else round(r["fell_s"] / dt)
            episode = EpisodeRows(r["clip"], bool(r["mirrored"]), data.X[b[i] : b[i + 1]], data.y[b[i] : b[i + 1]], int(r["rows"]), fell, 0.0)
            rows.add([episode], [float(r.get("start_s", 0.0))], int(r.get("round", 0)))
        return rows


def dataset_servo(path, meta) -> ServoGains:
    """A dataset's ``meta.servo`` as gains (absent: the default ones, which datasets written
    before it was recorded were labelled on)."""
    if meta is None:
        return ServoGains()
    try:
        return ServoGains(**meta)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: meta.servo must hold positive stiffness_rad and damping_s, got {meta!r}") from None


#: The shortest episode :func:`episode_clips` cuts, s.
MIN_SEGMENT_S = 1.0


def episode_clips(clips: list, segment_seconds: float) -> list[tuple[object, float]]:
    """``(clip, start_s)`` per episode: each clip whole, and with ``segment_seconds > 0`` also
    from every ``segment_seconds`` on to its end (at least :data:`MIN_SEGMENT_S` long), so that
    a policy that falls early still meets, and is labelled on, the clip's later motion (as
    DeepMimic's reference state initialisation)."""
    out = []
    for clip in clips:
        out.append((clip, 0.0))
        if segment_seconds <= 0:
            continue
        start = segment_seconds
        while clip.duration - start >= MIN_SEGMENT_S:
            out.append((clip.slice(int(round(start * clip.fps))), start))
            start += segment_seconds
    return out


def check_dataset_path(path: Path) -> None:
    """Refuse a dataset path that cannot be written: a folder, or in a folder that is not there."""
    if path.is_dir():
        raise IsADirectoryError(f"{path}: a folder; the dataset is a Parquet file (name one, e.g. {path / 'rows.parquet'})")
    if not path.parent.is_dir():
        raise FileNotFoundError(f"{path}: the folder {path.parent} does not exist")


def _jsonable_config(config: DistillConfig) -> dict:
    return asdict(config) | {"hidden": list(config.hidden), "lookahead": list(config.lookahead)}


def save_policy_bundle_servo(net, out_dir: Path, body, config: DistillConfig, loss: float, training: dict) -> Path:
    """Write ``net`` as a policy bundle of action kind ``"servo"`` for ``body``."""
    from .jointed_ppo import save_policy_bundle

    return save_policy_bundle(
        net, out_dir, gains=body.servo, control_dt=body.control_dt, physics_dt=float(body.model.opt.timestep),
        scale_rad=config.scale_rad, action_kind="servo", previous_action=config.previous_action, lookahead=config.lookahead, metrics={"fit_mse": loss}, training=training,
    )  # fmt: skip
