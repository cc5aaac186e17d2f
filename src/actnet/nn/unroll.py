"""Fine-tuning a bundle on short closed-loop unrolls through a differentiable free-body model.

Supervised training shows the network states recorded under the analytic controller; in
closed loop it meets the states its own errors create. Here the network drives a model of the
follower that PyTorch can differentiate: gravity off and no joints make every bone a free
body that the actuation brings exactly to the commanded velocity, so one control step is

    p' = p + v dt,    q' = exp(ω dt) q          (world frame, as the physics does it)

and the features of the next step follow from the new state and the next target. An unroll
starts from a tracked state pushed off the target (random per-bone offsets and rotations),
runs ``steps`` control steps with the network in the loop (its input window filled by its own
rows) and is scored on every state it reaches: the position error (cm) and rotation error
(degrees) against the pose each command was for, plus ``gap_weight`` times the joint gaps (cm),
the thesis's proposed penalty on bones drifting apart. Gradients flow through the states, so a
command is also judged by what it does to the later inputs. The analytic controller scores 0.

Only ``rotvec`` bundles without velocity features are supported (the thesis features are not
differentiable: per-axis Euler deltas wrap). Bones the bundle does not model follow their
target exactly, as the network controller's analytic fallback makes them.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..data.features import MAX_INFLIGHT_STEPS, FeatureSpec
from ..data.scaling import Scaler
from ..motion.clip import MotionClip
from ..rig import PARENTS
from .bundle import PRETRAINED_BUNDLE, Bundle, load_bundle
from .export import ExportModule, save_bundle
from .models import ModelConfig, build_model

_PARENTS = torch.tensor(PARENTS[1:])
_CM, _DEG = 0.01, math.radians(1.0)


@dataclass(frozen=True)
class UnrollOptions:
    """Fine-tuning settings.

    Attributes:
        iterations: optimiser steps.
        steps: control steps per unroll (each 0.02 s at the bundle's dt).
        batch_size: unrolls per optimiser step.
        learning_rate: Adam's.
        gap_weight: weight of the joint-gap term (per cm) against the tracking terms (per cm
            and per degree).
        push_m: standard deviation of the starting position offset of each bone, m.
        push_deg: standard deviation of the starting rotation offset of each bone, degrees.
        seed: sampling and initialisation seed.
        threads: PyTorch CPU threads (0: leave as is).
        latency_steps: observation latency of the unrolls, control steps. Above 0 the
            network gets the commands still in flight as inputs (``FeatureSpec.inflight_steps``;
            a bundle without them gets them added, their weights zero, so it starts out as
            the base network acting on the late observation) and learns the compensation.
    """

    iterations: int = 300
    steps: int = 8
    batch_size: int = 32
    learning_rate: float = 1e-4
    gap_weight: float = 1.0
    push_m: float = 0.01
    push_deg: float = 5.0
    seed: int = 0
    threads: int = 0
    latency_steps: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.latency_steps <= MAX_INFLIGHT_STEPS:
            raise ValueError(f"unroll latency_steps must be in 0..{MAX_INFLIGHT_STEPS}, got {self.latency_steps}")
        for name in ("iterations", "steps", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"unroll {name} must be >= 1, got {getattr(self, name)}")
        if not self.learning_rate > 0:
            raise ValueError(f"unroll learning_rate must be positive, got {self.learning_rate}")
        for name in ("gap_weight", "push_m", "push_deg"):
            if not 0 <= getattr(self, name) < math.inf:
                raise ValueError(f"unroll {name} must be a finite number >= 0, got {getattr(self, name)}")


# ------------------------------------------------------------------------------------------
# Rotation maths in PyTorch (unit quaternions w, x, y, z; float64), as in actnet.transforms


def qmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a * b`` of ``(..., 4)`` quaternions."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw],
        dim=-1,
    )


def qconj(q: torch.Tensor) -> torch.Tensor:
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def qrotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors ``v (..., 3)`` by ``q (..., 4)``."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * torch.cross(u, v, dim=-1)
    return v + w * t + torch.cross(u, t, dim=-1)


def _safe_norm(v: torch.Tensor) -> torch.Tensor:
    """``|v|`` over the last axis with a finite gradient at 0."""
    return torch.sqrt(torch.clamp((v * v).sum(-1, keepdim=True), min=1e-30))


def rotvec_to_quat(r: torch.Tensor) -> torch.Tensor:
    """Unit quaternions ``(..., 4)`` of rotation vectors ``(..., 3)`` (radians)."""
    angle = _safe_norm(r)
    # sin(a/2)/a = sinc(a / 2π) / 2, smooth at 0 (torch.sinc(x) = sin(πx)/(πx)).
    return torch.cat([torch.cos(angle / 2), 0.5 * torch.sinc(angle / (2 * math.pi)) * r], dim=-1)


def quat_to_rotvec(q: torch.Tensor) -> torch.Tensor:
    """Shortest-arc rotation vectors ``(..., 3)`` of ``q (..., 4)``."""
    q = torch.where(q[..., :1] < 0, -q, q)
    s = _safe_norm(q[..., 1:])
    angle = 2.0 * torch.atan2(s, q[..., :1])
    return q[..., 1:] * (angle / s)


def heading(hips_quat: torch.Tensor) -> torch.Tensor:
    """Yaw-only quaternions ``(..., 4)`` of Hips rotations (see ``features.heading_quat``)."""
    fwd = qrotate(hips_quat, hips_quat.new_tensor([1.0, 0.0, 0.0]).expand(hips_quat.shape[:-1] + (3,)))
    half = 0.5 * torch.atan2(fwd[..., 1], fwd[..., 0])
    zero = torch.zeros_like(half)
    return torch.stack([torch.cos(half), zero, zero, torch.sin(half)], dim=-1)


# ------------------------------------------------------------------------------------------
# The free-body model


class FreeBodyModel:
    """Features, commands and one control step of the follower, differentiable.

    Args:
        spec: the bundle's features (``rotvec``, no velocities; in-flight commands allowed).
        dt: control step, s.
    """

    def __init__(self, spec: FeatureSpec, dt: float) -> None:
        if spec.name != "rotvec" or spec.velocities:
            raise ValueError(f"unroll fine-tuning needs a 'rotvec' bundle without velocity features, got {spec.name!r}{' with velocities' if spec.velocities else ''}")
        if spec.inflight_steps and len(spec.bones) < 16:
            raise ValueError("in-flight command inputs need a bundle of all 16 bones")
        self.spec, self.dt = spec, float(dt)
        self.idx = torch.tensor(spec.bone_indices)

    def features(self, pos: torch.Tensor, quat: torch.Tensor, tpos: torch.Tensor, tquat: torch.Tensor, inflight: torch.Tensor | None = None) -> torch.Tensor:
        """Feature rows ``(B, F)`` of states ``(B, 16, 3)``, ``(B, 16, 4)`` against targets of
        the same shapes, with the last commands ``inflight (B, N, 16, 6)`` (world frame) when
        the spec has them (``data.features.compute_rows``)."""
        parts = [tpos[:, self.idx] - pos[:, self.idx], quat_to_rotvec(qmul(tquat[:, self.idx], qconj(quat[:, self.idx])))]
        for i in range(self.spec.inflight_steps):
            parts += [inflight[:, i, self.idx, :3], inflight[:, i, self.idx, 3:]]
        if self.spec.heading_frame:
            h = qconj(heading(quat[:, 0]))[:, None].expand(-1, len(self.idx), -1)
            parts = [qrotate(h, v) for v in parts]
        return torch.cat(parts, dim=-1).reshape(len(pos), -1)

    def command(self, y: torch.Tensor, observed_quat: torch.Tensor, pos: torch.Tensor, quat: torch.Tensor, tpos: torch.Tensor, tquat: torch.Tensor) -> torch.Tensor:
        """World-frame commands ``(B, 16, 6)`` from the network's ``y (B, 6·bones)`` (heading
        frame of the observed Hips, ``observed_quat (B, 16, 4)``); bones the bundle does not
        model get the analytic command from ``pos, quat`` to ``tpos, tquat``."""
        y = y.reshape(len(pos), len(self.idx), 6)
        v, w = y[..., :3], y[..., 3:]
        if self.spec.heading_frame:
            h = heading(observed_quat[:, 0])[:, None].expand(-1, len(self.idx), -1)
            v, w = qrotate(h, v), qrotate(h, w)
        if len(self.idx) == 16:
            return torch.cat([v, w], dim=-1)
        cmd = torch.cat([(tpos - pos) / self.dt, quat_to_rotvec(qmul(tquat, qconj(quat))) / self.dt], dim=-1)
        cmd[:, self.idx] = torch.cat([v, w], dim=-1)
        return cmd

    def step(self, pos: torch.Tensor, quat: torch.Tensor, cmd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The state after the world-frame commands ``cmd (B, 16, 6)``."""
        q = qmul(rotvec_to_quat(cmd[..., 3:] * self.dt), quat)
        return pos + cmd[..., :3] * self.dt, q / torch.linalg.norm(q, dim=-1, keepdim=True)

    def tracked_command(self, prev_pos: torch.Tensor, prev_quat: torch.Tensor, pos: torch.Tensor, quat: torch.Tensor) -> torch.Tensor:
        """The command ``(..., 16, 6)`` that moves a follower on pose ``prev`` onto pose ``pos,
        quat`` in one step (perfect tracking)."""
        return torch.cat([(pos - prev_pos) / self.dt, quat_to_rotvec(qmul(quat, qconj(prev_quat))) / self.dt], dim=-1)


def joint_gaps(pos: torch.Tensor, quat: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """Joint gaps ``(B, 15)`` m of states ``(B, 16, 3/4)`` for rig offsets ``(B, 16, 3)``
    (``Rig.joint_gaps``)."""
    expected = pos[:, _PARENTS] + qrotate(quat[:, _PARENTS], offsets[:, 1:])
    return _safe_norm(pos[:, 1:] - expected)[..., 0]


# ------------------------------------------------------------------------------------------
# Unrolls


@dataclass
class UnrollBatch:
    """Starting points of ``B`` unrolls: the ``P = seq - 1 + latency`` tracked steps before
    (the follower on the previous frame's pose, commanded onto the next), the pushed starting
    state, the targets of the ``K`` steps and the rigs' offsets."""

    pre_pos: torch.Tensor  # (B, P, 16, 3) m, follower
    pre_quat: torch.Tensor  # (B, P, 16, 4)
    pre_target_pos: torch.Tensor  # (B, P, 16, 3) m
    pre_target_quat: torch.Tensor  # (B, P, 16, 4)
    pos: torch.Tensor  # (B, 16, 3) m
    quat: torch.Tensor  # (B, 16, 4)
    target_pos: torch.Tensor  # (B, K, 16, 3) m
    target_quat: torch.Tensor  # (B, K, 16, 4)
    offsets: torch.Tensor  # (B, 16, 3) m


class UnrollSampler:
    """Draws unroll starting points from clips (prepared at the bundle's dt)."""

    def __init__(self, clips: list[MotionClip], body: FreeBodyModel, seq_length: int, options: UnrollOptions) -> None:
        self.body, self.options = body, options
        self.steps, self.pre = options.steps, seq_length - 1 + options.latency_steps
        need = self.pre + options.steps + 1
        self.clips = [c for c in clips if c.num_frames >= need]
        if not self.clips:
            raise ValueError(f"unroll fine-tuning needs a clip of at least {need} frames ({need * body.dt:.2f} s)")
        for c in self.clips:
            if abs(c.fps * body.dt - 1.0) > 1e-9:
                raise ValueError(f"clip {c.label!r} is at {c.fps:g} frames/s; the bundle's step is {body.dt:g} s (prepare the clips at its dt)")
        self.pos = [torch.tensor(np.asarray(c.positions, dtype=np.float64)) for c in self.clips]
        self.quat = [torch.tensor(np.asarray(c.rotations, dtype=np.float64)) for c in self.clips]
        self.offsets = [torch.tensor(np.asarray(c.rig.offsets, dtype=np.float64)) for c in self.clips]
        weights = np.array([c.num_frames - need + 1 for c in self.clips], dtype=np.float64)
        self.weights = weights / weights.sum()

    def sample(self, rng: np.random.Generator, batch_size: int) -> UnrollBatch:
        picks = rng.choice(len(self.clips), size=batch_size, p=self.weights)
        parts = [self._one(int(c), rng) for c in picks]
        return UnrollBatch(*(torch.stack(x) for x in zip(*parts)))

    def _one(self, c: int, rng: np.random.Generator):
        pos, quat, k = self.pos[c], self.quat[c], self.steps
        t0 = int(rng.integers(self.pre + 1, len(pos) - k + 1))  # first commanded target: frame t0
        pre = torch.arange(t0 - self.pre, t0)
        push_p = torch.from_numpy(rng.normal(0.0, self.options.push_m, size=(16, 3)))
        push_r = torch.from_numpy(rng.normal(0.0, math.radians(self.options.push_deg), size=(16, 3)))
        start_q = qmul(rotvec_to_quat(push_r), quat[t0 - 1])
        return pos[pre - 1], quat[pre - 1], pos[pre], quat[pre], pos[t0 - 1] + push_p, start_q, pos[t0 : t0 + k], quat[t0 : t0 + k], self.offsets[c]


def unroll_loss(net: ExportModule, body: FreeBodyModel, batch: UnrollBatch, gap_weight: float, latency_steps: int = 0) -> tuple[torch.Tensor, dict[str, float]]:
    """Mean per-step score of the unrolls (see the module docstring) and its parts: position
    error (mm), rotation error (degrees), joint gap (mm), all means over steps and bones.

    With ``latency_steps = N`` the network acts at step t on the state and target of step
    ``t - N`` (and, if its features have them, its commands of steps ``t - N .. t - 1``)."""
    n, seq = latency_steps, batch.pre_pos.shape[1] - latency_steps + 1
    if n and len(body.idx) < 16:
        raise ValueError("unrolls with latency need a bundle of all 16 bones (the analytic fallback of the others would act on late observations)")
    # Per step: (follower pos, quat, target pos, quat) and the command given, oldest first.
    states = list(zip(batch.pre_pos.unbind(1), batch.pre_quat.unbind(1), batch.pre_target_pos.unbind(1), batch.pre_target_quat.unbind(1)))
    commands = [body.tracked_command(p, q, tp, tq) for p, q, tp, tq in states]

    def row(t: int) -> torch.Tensor:  # the network's input row at step index t
        inflight = torch.stack(commands[t - n : t], dim=1) if body.spec.inflight_steps else None
        return body.features(*states[t - n], inflight=inflight).float()

    rows = [row(t) for t in range(n, n + seq - 1)]  # the window before the first step
    pos, quat = batch.pos, batch.quat
    pos_terms, rot_terms, gap_terms = [], [], []
    for k in range(batch.target_pos.shape[1]):
        tpos, tquat = batch.target_pos[:, k], batch.target_quat[:, k]
        states.append((pos, quat, tpos, tquat))
        rows.append(row(len(states) - 1))
        cmd = body.command(net(torch.stack(rows[-seq:], dim=1)).double(), states[-1 - n][1], pos, quat, tpos, tquat)
        commands.append(cmd)
        pos, quat = body.step(pos, quat, cmd)
        pos_terms.append(_safe_norm(tpos - pos)[..., 0])
        rot_terms.append(_safe_norm(quat_to_rotvec(qmul(tquat, qconj(quat))))[..., 0])
        gap_terms.append(joint_gaps(pos, quat, batch.offsets))
    e_p, e_r, gap = torch.stack(pos_terms).mean(), torch.stack(rot_terms).mean(), torch.stack(gap_terms).mean()
    loss = e_p / _CM + e_r / _DEG + gap_weight * gap / _CM
    return loss, {"pos_err_mm": 1e3 * e_p.item(), "rot_err_deg": math.degrees(e_r.item()), "gap_mm": 1e3 * gap.item()}


def finetune(
    bundle_path: str | Path,
    clips: list[MotionClip],
    out_dir: str | Path,
    options: UnrollOptions = UnrollOptions(),
    log: Callable[[str], None] = lambda message: None,
) -> tuple[Path, dict]:
    """Fine-tune the bundle at ``bundle_path`` on unrolls from ``clips`` (prepared at its dt)
    and write the result as a new bundle ``out_dir``; returns its path and the scores on a
    fixed set of held-back unrolls before and after (``before_*``, ``after_*``)."""
    bundle = load_bundle(bundle_path)
    if options.threads > 0:
        torch.set_num_threads(options.threads)
    torch.manual_seed(options.seed)
    rng = np.random.default_rng(options.seed)
    n = options.latency_steps
    if bundle.spec.inflight_steps and bundle.spec.inflight_steps != n:
        raise ValueError(f"{bundle_path}: the bundle has {bundle.spec.inflight_steps} in-flight command inputs; fine-tune it with latency_steps {bundle.spec.inflight_steps}, not {n}")
    model, config, spec, x_scaler = with_inflight_inputs(bundle, n) if n and not bundle.spec.inflight_steps else (bundle.torch_model(), bundle.config, bundle.spec, bundle.x_scaler)
    body = FreeBodyModel(spec, bundle.dt)
    sampler = UnrollSampler(clips, body, bundle.seq_length, options)
    probe = sampler.sample(np.random.default_rng(options.seed + 1), 4 * options.batch_size)
    net = ExportModule(model, x_scaler, bundle.y_scaler)
    before = _score(net, body, probe, options)
    log(f"unroll fine-tuning: {len(sampler.clips)} clips, {options.iterations} iterations of {options.batch_size} unrolls x {options.steps} steps; before: {_fmt(before)}")
    opt = torch.optim.Adam(net.model.parameters(), lr=options.learning_rate)
    t0 = time.perf_counter()
    # Eval mode throughout: no dropout inside the unroll, batch-norm statistics stay those of
    # the recorded data (gradients flow all the same).
    net.model.eval()
    for it in range(1, options.iterations + 1):
        loss, _ = unroll_loss(net, body, sampler.sample(rng, options.batch_size), options.gap_weight, n)
        if not torch.isfinite(loss):
            raise ValueError(f"unroll loss is not finite at iteration {it}; lower --learning-rate")
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.model.parameters(), 1.0)
        opt.step()
        if it % max(1, options.iterations // 5) == 0 or it == options.iterations:
            after = _score(net, body, probe, options)
            log(f"  iteration {it}: {_fmt(after)} ({time.perf_counter() - t0:.0f} s)")
    scores = {**{f"before_{k}": v for k, v in before.items()}, **{f"after_{k}": v for k, v in after.items()}}
    base_training = bundle.meta.get("training", {})
    unroll = {**asdict(options), "base_bundle": _bundle_name(bundle_path), "base_onnx_sha256": bundle.meta["sha256"]["onnx"], "base_metrics": bundle.meta.get("metrics", {}), "clips": [c.label for c in sampler.clips], **scores}
    if "unroll" in base_training:  # fine-tuned before: keep the chain
        unroll["previous"] = base_training["unroll"]
    training = {**base_training, "unroll": unroll}
    metrics = {f"unroll_{k}": v for k, v in scores.items()}  # the base's metrics describe another network
    path = save_bundle(out_dir, net.model.eval(), config, spec, x_scaler, bundle.y_scaler, bundle.dt, metrics=metrics, data_fingerprint=bundle.meta.get("data_fingerprint", ""), training=training)
    return path, scores


def _bundle_name(path: str | Path) -> str:
    """How provenance names a base bundle: "pretrained" for the shipped one, else the path given."""
    return "pretrained" if Path(path).resolve() == PRETRAINED_BUNDLE.resolve() else str(path)


def with_inflight_inputs(bundle: Bundle, steps: int) -> tuple[torch.nn.Module, ModelConfig, FeatureSpec, Scaler]:
    """The bundle's network, architecture, features and x scaler with ``steps`` in-flight
    commands added to every bone's inputs: the new inputs' first-layer weights are zero (the
    network computes what it did), and they are scaled like the labels (same units)."""
    spec = replace(bundle.spec, inflight_steps=steps)
    config = replace(bundle.config, per_bone=spec.per_bone)
    old_per, new_per, nb = bundle.config.per_bone, spec.per_bone, config.num_bones
    if config.kind == "allforone":  # per bone: features, then the optional one-hot bone id
        cols = list(range(old_per)) + [new_per + i for i in range(nb if config.bone_identity else 0)]
    else:  # every bone's features, contiguous
        cols = [b * new_per + j for b in range(nb) for j in range(old_per)]
    old_state = bundle.torch_model().state_dict()
    model = build_model(config)
    state = model.state_dict()
    first = _first_layer_weight(config)
    for key, value in old_state.items():
        if key != first:
            state[key] = value
    width = state[first].shape[1] // (1 if config.cnn_units or config.rnn_units else config.seq_length)
    flat = cols if config.cnn_units or config.rnn_units else [s * width + c for s in range(config.seq_length) for c in cols]
    state[first] = torch.zeros_like(state[first])
    state[first][:, flat] = old_state[first]
    model.load_state_dict(state)
    # The x scaler: old columns as they were; a command column like its label column.
    xs, ys = bundle.x_scaler, bundle.y_scaler
    new_cols = [b * new_per + j for b in range(nb) for j in range(old_per)]
    offset, scale = np.zeros(spec.num_features), np.ones(spec.num_features)
    offset[new_cols], scale[new_cols] = xs.offset, xs.scale
    for b in range(nb):
        for i in range(steps):
            at = b * new_per + old_per + 6 * i
            offset[at : at + 6], scale[at : at + 6] = ys.offset[6 * b : 6 * b + 6], ys.scale[6 * b : 6 * b + 6]
    return model.eval(), config, spec, Scaler(xs.kind, offset, scale, dict(xs.params))


def _first_layer_weight(config: ModelConfig) -> str:
    """The key of the weight that reads the network's inputs."""
    if config.cnn_units:
        return "core.convs.0.weight"
    if config.rnn_units:
        return "core.lstms.0.weight_ih_l0"
    return "core.dense.0.weight" if config.dnn_units else "core.out.weight"


def _score(net: ExportModule, body: FreeBodyModel, batch: UnrollBatch, options: UnrollOptions) -> dict[str, float]:
    with torch.no_grad():
        loss, parts = unroll_loss(net, body, batch, options.gap_weight, options.latency_steps)
    return {"loss": float(loss), **parts}


def _fmt(score: dict[str, float]) -> str:
    return f"loss {score['loss']:.4f}, position {score['pos_err_mm']:.3f} mm, rotation {score['rot_err_deg']:.3f} deg, gap {score['gap_mm']:.3f} mm"
