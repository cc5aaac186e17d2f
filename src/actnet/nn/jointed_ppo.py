"""PPO on ``actnet/JointedTrack-v0`` (PD targets or servo offsets) and the policy bundle it writes.

Training is stable-baselines3's PPO (Schulman et al. 2017) on the task's DeepMimic reward,
with a Gaussian MLP policy over the normalised observation (SB3's ``VecNormalize``: running
mean and variance of the observation, and of the return for the reward's scale). The
episodes start at random frames of the training clips (reference state initialisation, as
DeepMimic) and end at a fall (early termination). The clips come with their mirrors and
time-warps (:func:`augmented_clips`).

The exported network is the policy's mean action with the observation normaliser folded in
(:class:`PolicyNet`), written as a policy bundle (:mod:`actnet.nn.policy_bundle`).

Fine-tuning (``train_ppo(..., init=BUNDLE)``, ``actnet train-jointed --init``): PPO starts
from a policy bundle's network (for example one ``actnet distill-jointed`` wrote): its action
kind, previous-action observation and hidden widths, its mean action as the policy's mean,
its normaliser held fixed (so the policy's function is the bundle's at the start and moves
only by PPO's updates). The value function starts untrained: ``critic_warmup_steps`` trains
it alone first, the policy frozen, so that the first policy updates follow a fitted
advantage rather than a random one.
"""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .. import __version__
from ..sim.servo import ServoGains
from .bundle import BundleError, sha256_file
from .export import _jsonable, _onnx_ops, _write_weights, write_bundle_dir
from .policy_bundle import BATCH_DIM, FORMAT, INPUT_NAME, META_FILE, ONNX_FILE, OPSET, OUTPUT_NAME, SCHEMA_VERSION, WEIGHTS_FILE, PolicyRunner, expected_layouts, load_policy_bundle

#: Largest ``|ONNX Runtime - PyTorch|`` of an action (in [-1, 1]) when a bundle is verified.
ACTION_ATOL = 1e-5


@dataclass(frozen=True)
class PPOConfig:
    """PPO's settings (SB3's names; DeepMimic's discount and GAE).

    Attributes:
        steps: environment steps in all (control steps of 20 ms, over all environments).
        envs: environments stepped side by side (processes when more than one).
        hidden: the policy's and the value function's hidden layer widths (tanh).
        n_steps: steps per environment per update.
        batch_size, epochs, learning_rate, gamma, gae_lambda, clip_range: PPO's own.
        log_std_init: initial log standard deviation of the action (in action units).
        critic_warmup_steps: environment steps at the start in which only the value function
            learns (the policy frozen; for fine-tuning a policy from a bundle).
        seed: seeds the networks and the environments.
    """

    steps: int = 2_000_000
    envs: int = 2
    hidden: tuple[int, ...] = (256, 256)
    n_steps: int = 2048
    batch_size: int = 256
    epochs: int = 5
    learning_rate: float = 5e-5
    gamma: float = 0.95
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    log_std_init: float = -3.0
    critic_warmup_steps: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.critic_warmup_steps < self.steps:
            raise ValueError(f"the critic warm-up (--critic-warmup) must end before training does (--steps {self.steps}), got {self.critic_warmup_steps}")


@dataclass(frozen=True)
class TaskConfig:
    """The task the policy trains on (see :class:`~actnet.envs.jointed_track.JointedTrackEnv`).

    Attributes:
        clips: clip names or paths (default: the built-in clips).
        mirrors: add each clip's mirror image.
        warps: time-warp factors to add each clip at (besides 1).
        latency_steps, dome, episode_seconds, previous_action, lookahead: the task's own.
        action: the action kind, ``"pd"`` or ``"servo"`` (the bundle's ``action.kind``).
        servo: the servos' gains (the bundle's ``body.servo``; softer servos,
            ``stiffness_rad`` above 0.1, make the expert robust to errors in its targets:
            docs/RESULTS.md).
    """

    clips: tuple[str, ...] = ()
    mirrors: bool = True
    warps: tuple[float, ...] = (0.8, 1.25)
    latency_steps: int = 0
    dome: bool = False
    episode_seconds: float = 10.0
    action: str = "pd"
    previous_action: bool = False
    servo: ServoGains = field(default_factory=ServoGains)
    lookahead: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        from ..data.proprio import check_lookahead

        object.__setattr__(self, "lookahead", check_lookahead(self.lookahead))
        if self.action not in ACTION_UNITS:
            raise ValueError(f"the task's action (--action) is one of {', '.join(ACTION_UNITS)} (a policy bundle's kinds), got {self.action!r}")


def augmented_clips(task: TaskConfig) -> list:
    """The training clips: each of ``task.clips`` (or the built-in ones), its mirror, and
    each at ``task.warps``."""
    from ..motion.library import builtin_names, load_clip

    base = [load_clip(c) for c in (task.clips or builtin_names())]
    clips = base + ([c.mirror().renamed(f"{c.name}~mirror") for c in base] if task.mirrors else [])
    return clips + [c.time_warped(w) for c in clips for w in task.warps]


class PolicyNet(nn.Module):
    """The deterministic policy: normalised observation → MLP → action in [-1, 1].

    Args:
        num_obs, num_act: observation and action sizes.
        hidden: hidden layer widths (tanh).
        mean, var: ``(num_obs,)`` the observation normaliser's statistics.
        clip_obs: the normalised observation's bound.
        eps: added to ``var`` before its square root.
    """

    def __init__(self, num_obs: int, num_act: int, hidden=(256, 256), mean=None, var=None, clip_obs: float = 10.0, eps: float = 1e-8) -> None:
        super().__init__()
        mean = np.zeros(num_obs) if mean is None else np.asarray(mean)
        var = np.ones(num_obs) if var is None else np.asarray(var)
        self.register_buffer("obs_mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("obs_inv_std", torch.as_tensor(1.0 / np.sqrt(var + eps), dtype=torch.float32))
        self.clip_obs = float(clip_obs)
        layers, width = [], num_obs
        for h in hidden:
            layers += [nn.Linear(width, h), nn.Tanh()]
            width = h
        self.net = nn.Sequential(*layers, nn.Linear(width, num_act))

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return torch.clamp(self.unclipped(observation), -1.0, 1.0)

    def unclipped(self, observation: torch.Tensor) -> torch.Tensor:
        """The action before its clip to [-1, 1] (what a regression fits: the clip has no
        gradient past its bounds)."""
        x = torch.clamp((observation - self.obs_mean) * self.obs_inv_std, -self.clip_obs, self.clip_obs)
        return self.net(x)


def policy_from_sb3(model, normalizer) -> PolicyNet:
    """:class:`PolicyNet` of a trained SB3 ``PPO`` (MLP policy, tanh) and its ``VecNormalize``."""
    policy = model.policy
    layers = list(policy.mlp_extractor.policy_net)
    linears = [m for m in layers if isinstance(m, nn.Linear)]
    if [type(m) for m in layers] != [nn.Linear, nn.Tanh] * len(linears):
        raise ValueError(f"the policy's network must be Linear and Tanh layers in turn, got {[type(m).__name__ for m in layers]}")
    hidden = tuple(m.out_features for m in linears)
    num_obs, num_act = policy.observation_space.shape[0], policy.action_space.shape[0]
    rms = normalizer.obs_rms
    net = PolicyNet(num_obs, num_act, hidden, rms.mean, rms.var, normalizer.clip_obs, normalizer.epsilon)
    ours = [m for m in net.net if isinstance(m, nn.Linear)]
    for mine, theirs in zip(ours, linears + [policy.action_net]):
        mine.load_state_dict(theirs.state_dict())
    return net.eval()


def save_policy_bundle(net: PolicyNet, out_dir: str | Path, *, gains, control_dt: float, physics_dt: float, scale_rad: float, action_kind: str = "pd", latency_steps: int = 0, previous_action: bool = False, lookahead: tuple[int, ...] = (), metrics: dict | None = None, training: dict | None = None) -> Path:
    """Write ``net`` as a policy bundle at ``out_dir`` (atomically: built and verified beside
    it, then renamed; an existing bundle there is replaced). ``gains``: the body's
    :class:`~actnet.sim.servo.ServoGains`; ``action_kind``: ``"pd"`` or ``"servo"`` (see
    :mod:`actnet.nn.policy_bundle`); ``latency_steps``: how late (control steps) the
    observations it trained on were; ``previous_action``: its observation ends with the
    action decided at the last control step; ``lookahead``: the control steps ahead whose
    reference frames it observes. Returns ``out_dir``."""
    if action_kind not in ACTION_UNITS:
        raise ValueError(f"action_kind must be one of {tuple(ACTION_UNITS)}, got {action_kind!r}")
    out_dir = Path(out_dir)
    check_replaceable(out_dir)
    body, obs_columns, act_columns = expected_layouts(previous_action, lookahead)
    if net.net[0].in_features != len(obs_columns) or net.net[-1].out_features != len(act_columns):
        raise BundleError(f"{out_dir}: the network maps {net.net[0].in_features} to {net.net[-1].out_features}, the jointed body's layouts are {len(obs_columns)} to {len(act_columns)}")

    def build(tmp: Path) -> None:
        _write_weights(net, tmp / WEIGHTS_FILE)
        ops, opset = _export_onnx(net, len(obs_columns), tmp / ONNX_FILE)
        meta = _metadata(net, body | {"servo": asdict(gains), "control_dt": float(control_dt), "physics_dt": float(physics_dt)}, obs_columns, act_columns, scale_rad, action_kind, ops, opset, previous_action)
        meta["observation"]["latency_steps"] = int(latency_steps)
        if lookahead:
            meta["observation"]["lookahead"] = [int(a) for a in lookahead]
        meta |= {"metrics": _jsonable(metrics or {}, "metrics"), "training": _jsonable(training or {}, "training")}
        meta["sha256"] = {"weights": sha256_file(tmp / WEIGHTS_FILE), "onnx": sha256_file(tmp / ONNX_FILE)}
        (tmp / META_FILE).write_text(json.dumps(meta, indent=2, allow_nan=False) + "\n", encoding="utf-8")
        check_policy_bundle(tmp, net)

    return write_bundle_dir(out_dir, build, "the policy bundle")


def check_replaceable(out_dir: Path) -> None:
    """Refuse to write a policy bundle over anything but nothing, an empty folder or a policy
    bundle (a free-body bundle, or any other folder, is kept)."""
    if not out_dir.exists():
        return
    if not out_dir.is_dir():
        raise BundleError(f"{out_dir}: exists and is not a directory; refusing to replace it with a policy bundle")
    if not any(out_dir.iterdir()):
        return
    meta = out_dir / META_FILE
    try:
        kind = json.loads(meta.read_text(encoding="utf-8")).get("format") if meta.is_file() else None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
        kind = None
    if kind != FORMAT:
        raise BundleError(f"{out_dir}: a non-empty directory that is not a policy bundle ({'format ' + repr(kind) if kind else 'no readable ' + META_FILE}); refusing to replace it")


#: ``observation.units`` of a bundle (with the previous action: and the second).
OBSERVATION_UNITS = "raw, as actnet/JointedTrack-v0 observes (actnet.data.proprio; with observation.lookahead, ahead<a>.*: the reference a control steps on, seen from the target); the normaliser is inside model.onnx"
PREVIOUS_ACTION_UNITS = "; then prev.offset.*: the action decided at the last control step (zero at a run's first), as the action's units"

#: ``action.units`` of a bundle, per action kind.
ACTION_UNITS = {
    "pd": "in [-1, 1]: residual PD targets, times scale_rad per joint DOF, on the reference's pose one control step ahead",
    "servo": "in [-1, 1]: offsets, times scale_rad (rad), added to each servo's target on the reference's pose one control step ahead",
}


def _metadata(net: PolicyNet, body: dict, obs_columns: list, act_columns: list, scale_rad: float, action_kind: str, ops: list, opset: int, previous_action: bool) -> dict:
    hidden = [m.out_features for m in net.net if isinstance(m, nn.Linear)][:-1]
    return {
        "schema_version": SCHEMA_VERSION, "format": FORMAT, "body": body,
        "observation": {"name": INPUT_NAME, "shape": [BATCH_DIM, len(obs_columns)], "dtype": "float32", "columns": obs_columns,
                        "units": OBSERVATION_UNITS + (PREVIOUS_ACTION_UNITS if previous_action else "")} | ({"previous_action": True} if previous_action else {}),
        "action": {"name": OUTPUT_NAME, "shape": [BATCH_DIM, len(act_columns)], "dtype": "float32", "columns": act_columns, "kind": action_kind, "scale_rad": float(scale_rad), "units": ACTION_UNITS[action_kind]},
        "architecture": {"kind": "mlp", "hidden": hidden, "activation": "tanh", "params": int(sum(p.numel() for p in net.parameters()))},
        "normalizer": {"clip_obs": net.clip_obs, "mean": net.obs_mean.tolist(), "inv_std": net.obs_inv_std.tolist()},
        "actnet_version": __version__, "onnx_opset": opset, "onnx_ops": ops, "files": {"weights": WEIGHTS_FILE, "onnx": ONNX_FILE},
    }  # fmt: skip


def _export_onnx(net: PolicyNet, num_obs: int, path: Path) -> tuple[list[str], int]:
    import onnx

    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            net.eval(), (torch.zeros(2, num_obs),), str(path), opset_version=OPSET, dynamo=False,
            input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
            dynamic_axes={INPUT_NAME: {0: BATCH_DIM}, OUTPUT_NAME: {0: BATCH_DIM}}, do_constant_folding=True,
        )  # fmt: skip
    proto = onnx.load(str(path))
    proto.producer_name, proto.producer_version = "actnet", __version__
    proto.doc_string = "actnet policy: observation (batch, O) float32 -> action (batch, A) float32 in [-1, 1]"
    onnx.checker.check_model(proto, full_check=True)
    onnx.save(proto, str(path))
    return _onnx_ops(proto, path)


def check_policy_bundle(path: str | Path, net: PolicyNet | None = None, seed: int = 0) -> float:
    """Load the bundle at ``path`` and compare ONNX Runtime with PyTorch (``net``, else the
    bundle's own weights) on observations spread around the normaliser's mean; returns the
    largest difference, raising :class:`BundleError` above :data:`ACTION_ATOL`."""
    bundle = load_policy_bundle(path)
    if net is None:
        net = load_policy_net(bundle)
    rng = np.random.default_rng(seed)
    std = 1.0 / net.obs_inv_std.numpy()
    x = (net.obs_mean.numpy() + rng.normal(size=(7, bundle.num_observations)) * std * 2).astype(np.float32)
    got = PolicyRunner(bundle).predict(x)
    with torch.no_grad():
        want = net(torch.from_numpy(x)).numpy()
    worst = float(np.abs(got - want).max())
    if not worst <= ACTION_ATOL:
        raise BundleError(f"{bundle.onnx_path}: ONNX Runtime differs from PyTorch by {worst:.3g} (> {ACTION_ATOL})")
    return worst


def load_policy_net(bundle) -> PolicyNet:
    """The bundle's :class:`PolicyNet`, from its safetensors weights."""
    from safetensors.torch import load_file

    arch = bundle.meta["architecture"]
    net = PolicyNet(bundle.num_observations, bundle.num_actions, tuple(arch["hidden"]), clip_obs=bundle.meta["normalizer"]["clip_obs"])
    net.load_state_dict(load_file(str(bundle.weights_path)))
    return net.eval()


@dataclass
class TrainResult:
    """What :func:`train_ppo` did: the bundle, the environment steps, the wall time (s), and
    the last episodes' mean length (s) and reward per step."""

    bundle: Path
    steps: int
    wall_seconds: float
    episode_seconds: float | None
    reward_per_step: float | None
    history: list = field(default_factory=list)


def train_ppo(out_dir: str | Path, task: TaskConfig = TaskConfig(), ppo: PPOConfig = PPOConfig(), progress=None, checkpoint_steps: int | None = None, ray: str | None = None, init: str | Path | None = None) -> TrainResult:
    """Train a policy with PPO on ``task`` and write its bundle to ``out_dir``, at the end
    and, with ``checkpoint_steps``, every that many steps on the way (each write atomic: a
    long run stopped early leaves its last bundle). ``progress(steps, episode_seconds,
    reward_per_step)`` is called after every update. With ``ray`` (``local``, ``auto`` or a
    cluster address) the environments step in Ray actors
    (:class:`~actnet.nn.ray_vec_env.RayVecEnv`), else in processes here (one environment:
    in this one). With ``init`` (a policy bundle) PPO fine-tunes its network (module
    docstring); the task's action kind and previous action and ``ppo.hidden`` must be the
    bundle's (:func:`check_init`)."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

    from ..sim.servo import PD_ACTION_RAD

    check_replaceable(Path(out_dir))  # before the hours of training, not after
    clips = augmented_clips(task)
    body = _body_of(clips[0], task.servo)
    start = check_init(init, task, ppo, body) if init is not None else None
    make = [_EnvFactory(clips, task) for _ in range(ppo.envs)]  # PPO seeds them seed, seed + 1, ...
    if ray:
        from .ray_vec_env import RayVecEnv

        venv = RayVecEnv(make, ray)
    else:
        venv = SubprocVecEnv(make, start_method="spawn") if ppo.envs > 1 else DummyVecEnv(make)
    venv = VecNormalize(venv, norm_obs=True, norm_reward=True, gamma=ppo.gamma)
    history: list = []
    saved = [0]

    def save(model, metrics: dict, extra: dict) -> None:
        training = {"algorithm": "PPO (stable-baselines3)", "ppo": asdict(ppo), "task": asdict(task) | {"clips": [c.name for c in clips]}, "steps": int(model.num_timesteps), "history": history, "backend": f"ray ({ray})" if ray else "local"} | extra
        if start is not None:
            training["init"] = {"bundle": str(start.path), "sha256": start.meta["sha256"]}
        net = policy_from_sb3(model, venv)
        save_policy_bundle(net, out_dir, gains=body.servo, control_dt=body.control_dt, physics_dt=float(body.model.opt.timestep), scale_rad=PD_ACTION_RAD, action_kind=task.action, latency_steps=task.latency_steps, previous_action=task.previous_action, lookahead=task.lookahead, metrics=metrics, training=training)

    class Report(BaseCallback):
        def _on_step(self) -> bool:
            return True

        def _on_rollout_start(self) -> None:
            freeze_policy(self.model.policy, self.num_timesteps < ppo.critic_warmup_steps)

        def _on_rollout_end(self) -> None:
            buf = self.model.ep_info_buffer
            length = float(np.mean([e["l"] for e in buf])) * body.control_dt if buf else None
            reward = float(np.mean([e["r"] / max(e["l"], 1) for e in buf])) if buf else None
            history.append({"steps": int(self.num_timesteps), "episode_seconds": length, "reward_per_step": reward})
            if progress:
                progress(self.num_timesteps, length, reward)
            if checkpoint_steps and self.num_timesteps - saved[0] >= checkpoint_steps:
                saved[0] = self.num_timesteps
                save(self.model, {"episode_seconds": length, "reward_per_step": reward}, {"checkpoint": True, "wall_seconds": time.perf_counter() - t0})

    model = PPO(
        "MlpPolicy", venv, n_steps=ppo.n_steps, batch_size=ppo.batch_size, n_epochs=ppo.epochs, learning_rate=ppo.learning_rate,
        gamma=ppo.gamma, gae_lambda=ppo.gae_lambda, clip_range=ppo.clip_range, seed=ppo.seed, device="cpu", verbose=0,
        policy_kwargs={"net_arch": {"pi": list(ppo.hidden), "vf": list(ppo.hidden)}, "activation_fn": nn.Tanh, "log_std_init": ppo.log_std_init},
    )  # fmt: skip
    if start is not None:
        start_from_bundle(model, venv, start)
    t0 = time.perf_counter()
    try:
        model.learn(total_timesteps=ppo.steps, callback=Report())
    finally:
        venv.close()
    wall = time.perf_counter() - t0
    last = history[-1] if history else {"episode_seconds": None, "reward_per_step": None}
    save(model, {"episode_seconds": last["episode_seconds"], "reward_per_step": last["reward_per_step"]}, {"checkpoint": False, "wall_seconds": wall})
    return TrainResult(Path(out_dir), int(model.num_timesteps), wall, last["episode_seconds"], last["reward_per_step"], history)


def check_init(path: str | Path, task: TaskConfig, ppo: PPOConfig, body):
    """The policy bundle at ``path`` to fine-tune, checked against the run (``body``: the
    training body): its action kind, previous-action flag, hidden widths, action scale, servo
    gains and steps must be the run's; raises ``ValueError`` naming the first that differs."""
    from ..sim.servo import PD_ACTION_RAD

    bundle = load_policy_bundle(path)
    meta = bundle.meta
    checks = [
        ("action.kind", bundle.action_kind, task.action, "--action"),
        ("observation.previous_action", bundle.previous_action, task.previous_action, "--previous-action"),
        ("observation.lookahead", bundle.lookahead, task.lookahead, "the task's lookahead"),
        ("observation.latency_steps", bundle.latency_steps, task.latency_steps, "--latency-steps"),
        ("architecture.hidden", tuple(meta["architecture"]["hidden"]), tuple(ppo.hidden), "--hidden"),
        ("action.scale_rad", bundle.action_scale_rad, PD_ACTION_RAD, "JointedTrack-v0's PD_ACTION_RAD"),
        ("body.servo", bundle.gains, body.servo, "--servo-stiffness-rad"),
        ("body.control_dt", meta["body"]["control_dt"], body.control_dt, "the body's control step, s"),
        ("body.physics_dt", meta["body"]["physics_dt"], float(body.model.opt.timestep), "the body's physics step, s"),
    ]
    for field_name, theirs, ours, what in checks:
        if theirs != ours:
            raise ValueError(f"{path}: the bundle's {field_name} is {theirs!r}, the run's ({what}) {ours!r}; fine-tuning needs them equal")
    return bundle


def fixed_stats(mean: np.ndarray, var: np.ndarray):
    """A ``RunningMeanStd`` of ``mean``, ``var`` that does not update: a bundle's normaliser
    held fixed while PPO fine-tunes its network (``VecNormalize.obs_rms``)."""
    from stable_baselines3.common.running_mean_std import RunningMeanStd

    class FixedStats(RunningMeanStd):
        def update(self, arr: np.ndarray) -> None:
            """Keep the statistics (``VecNormalize`` calls it on every step)."""

    stats = FixedStats(shape=np.shape(mean))
    stats.mean, stats.var = np.asarray(mean, np.float64), np.asarray(var, np.float64)
    return stats


def start_from_bundle(model, venv, bundle) -> None:
    """Set SB3 ``model``'s policy mean to ``bundle``'s network and ``venv``'s observation
    normaliser to its normaliser, held fixed, so that the policy's mean action is the
    bundle's (to float32 rounding)."""
    net = load_policy_net(bundle)
    inv_std = net.obs_inv_std.double().numpy()
    venv.obs_rms = fixed_stats(net.obs_mean.double().numpy(), np.maximum(1.0 / inv_std**2 - venv.epsilon, 0.0))
    venv.clip_obs = net.clip_obs
    policy = model.policy
    theirs = [m for m in list(policy.mlp_extractor.policy_net) + [policy.action_net] if isinstance(m, nn.Linear)]
    mine = [m for m in net.net if isinstance(m, nn.Linear)]
    with torch.no_grad():
        for target, source in zip(theirs, mine, strict=True):
            target.weight.copy_(source.weight)
            target.bias.copy_(source.bias)


def freeze_policy(policy, frozen: bool) -> None:
    """Hold SB3 ``policy``'s actor (its network, mean and log std) fixed, or free it: the
    critic warm-up of a fine-tuning run (the optimiser skips parameters with no gradient)."""
    for module in (policy.mlp_extractor.policy_net, policy.action_net):
        for p in module.parameters():
            p.requires_grad_(not frozen)
    policy.log_std.requires_grad_(not frozen)


def _body_of(clip, servo: ServoGains):
    from ..sim.jointed_body import build_jointed

    return build_jointed(clip.rig, servo=servo)


class _EnvFactory:
    """Builds one training environment (picklable, for SB3's subprocesses)."""

    def __init__(self, clips, task: TaskConfig) -> None:
        self.clips, self.task = clips, task

    def __call__(self):
        from stable_baselines3.common.monitor import Monitor

        from ..envs.jointed_track import JointedTrackEnv

        t = self.task
        return Monitor(JointedTrackEnv(self.clips, latency_steps=t.latency_steps, dome=t.dome, episode_seconds=t.episode_seconds, action=t.action, previous_action=t.previous_action, servo=t.servo, lookahead=t.lookahead))
