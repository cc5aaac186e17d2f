"""Shared fixtures: the developer mocap folder and small clips."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings

from actnet import transforms as tf
from actnet.motion import MotionClip
from actnet.rig import Rig

# Property tests draw the same examples on every run (a green main stays green); search new
# ones with `pytest --hypothesis-profile=explore`.
settings.register_profile("default", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile("default")

REPO = Path(__file__).resolve().parents[1]
SHARED_MOCAP = REPO.parent / "shared" / "mocap"


def shared_mocap_files() -> list[Path]:
    """The developer set of real BVH clips beside the checkout (empty if absent)."""
    return sorted(SHARED_MOCAP.glob("*.bvh")) if SHARED_MOCAP.is_dir() else []


@pytest.fixture
def mocap_files() -> list[Path]:
    files = shared_mocap_files()
    if not files:
        pytest.skip(f"real mocap clips not found in {SHARED_MOCAP}")
    return files


def synthetic_clip(seconds: float = 4.0, fps: float = 50.0, amplitude: float = 0.8, rig: Rig | None = None) -> MotionClip:
    """A smooth clip where every bone turns independently (sums of sinusoids)."""
    rig = rig or Rig.default()
    t = np.arange(int(seconds * fps)) / fps
    b = np.arange(16)[None, :]
    rv = amplitude * np.stack(
        [np.sin(1.3 * t[:, None] + b), np.sin(0.7 * t[:, None] + 2 * b), np.sin(2.1 * t[:, None] + 0.3 * b)], axis=-1
    )
    root = np.stack([0.3 * np.sin(t), 0.2 * np.cos(0.5 * t), rig.offsets[0, 2] + 0.05 * np.sin(3 * t)], axis=-1)
    return MotionClip("synthetic", fps, root, tf.rotvec_to_quat(rv), rig)


def static_clip(seconds: float = 6.0, fps: float = 50.0) -> MotionClip:
    """The rest pose held still."""
    rig = Rig.default()
    n = int(seconds * fps)
    return MotionClip("static", fps, np.tile(rig.offsets[0], (n, 1)), tf.quat_identity((n, 16)), rig)


def linear_bundle(path, spec, kind: str = "actnet", dt: float = 0.02):
    """A bundle whose network is exactly the analytic controller for rotvec features:
    y = X / dt (per bone, the 6 outputs are the 6 inputs divided by dt)."""
    import torch

    from actnet.data.scaling import fit_scaler
    from actnet.nn.export import save_bundle
    from actnet.nn.models import ModelConfig, build_model

    nb = len(spec.bones)
    cfg = ModelConfig(kind=kind, num_bones=nb, per_bone=spec.per_bone, seq_length=3, dnn_units=())
    model = build_model(cfg)
    with torch.no_grad():
        w = model.core.out.weight
        w.zero_()
        model.core.out.bias.zero_()
        last = (cfg.seq_length - 1) * (spec.per_bone if kind == "allforone" else spec.num_features)  # the newest row
        if kind == "allforone":
            w[:, last : last + 6] = torch.eye(6) / dt
        else:
            for i in range(spec.num_features):
                w[i, last + i] = 1.0 / dt
    none_x = fit_scaler("none", np.zeros((2, spec.num_features)))
    none_y = fit_scaler("none", np.zeros((2, spec.num_labels)))
    return save_bundle(path, model, cfg, spec, none_x, none_y, dt)


def start_serving(cmd: list[str], timeout: float = 120.0, stderr=None):
    """Start ``actnet serve`` (``cmd``, its own process) and wait for its address line:
    ``(process, port, line)``. The process is killed if no line comes within ``timeout``
    (never hang the suite); the caller stops it. ``stderr``: a path to write the process's
    stderr to (a chatty one, such as Ray's, would fill a pipe), else a pipe."""
    import subprocess
    import threading

    if stderr is None:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    else:
        with open(stderr, "w") as err:
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True)
    guard = threading.Timer(timeout, proc.kill)
    guard.start()
    try:
        line = proc.stdout.readline()
    finally:
        guard.cancel()
    assert "ws://127.0.0.1:" in line, line + (proc.stderr.read() if stderr is None else Path(stderr).read_text())
    return proc, int(line.split("ws://127.0.0.1:")[1].split()[0].rstrip("/")), line


def jointed_clip(seconds: float = 1.0, name: str = "wave"):
    """The first ``seconds`` of built-in clip ``name``, a jointed body with the default
    servos for its rig, and its joint-space reference: ``(clip, body, reference)``."""
    from actnet.motion.library import load_clip
    from actnet.sim.joint_space import joint_reference
    from actnet.sim.jointed_body import build_jointed
    from actnet.sim.servo import ServoGains

    clip = load_clip(name).first_seconds(seconds)
    body = build_jointed(clip.rig, servo=ServoGains())
    return clip, body, joint_reference(clip, body)


def edited_bundle(bundle: Path, out: Path, field: str, value) -> Path:
    """A copy at ``out`` of the bundle folder ``bundle`` whose ``bundle.json`` has ``field``
    (a dotted path, e.g. ``"observation.lookahead"``) set to ``value``."""
    import json
    import shutil

    shutil.copytree(bundle, out)
    meta = json.loads((out / "bundle.json").read_text())
    *parents, key = field.split(".")
    node = meta
    for name in parents:
        node = node[name]
    node[key] = value
    (out / "bundle.json").write_text(json.dumps(meta))
    return out


def random_servo_policy(out, seed: int, hidden: tuple[int, ...] = (32,), previous_action: bool = False, scale_rad: float = 0.1, gains=None, lookahead: tuple[int, ...] = ()):
    """A servo-offset policy bundle at ``out`` of a small random network (seeded; its actions
    far from zero), observing the previous action or not and the reference ``lookahead``
    control steps ahead; an action of 1 is ``scale_rad``; on servos of ``gains`` (default:
    the default ones)."""
    import torch

    from actnet.nn.jointed_ppo import PolicyNet, save_policy_bundle
    from actnet.nn.policy_bundle import expected_layouts

    _, body, _ = jointed_clip(0.2)
    _, observation, action = expected_layouts(previous_action, lookahead)
    torch.manual_seed(seed)
    net = PolicyNet(len(observation), len(action), hidden=hidden)
    dt = float(body.model.opt.timestep)
    return save_policy_bundle(net, out, gains=gains or body.servo, control_dt=body.control_dt, physics_dt=dt, scale_rad=scale_rad, action_kind="servo", previous_action=previous_action, lookahead=lookahead)


def run_remote_jointed(url: str, body, reference, deadline: float = 10.0, latency_steps: int = 0):
    """Run ``reference`` on ``body`` with the policy served at ``url``, unpaced; returns the
    trajectory and the (closed) :class:`~actnet.serve.remote_jointed.RemoteJointedController`,
    whose WELCOME fields and round-trip summary stay readable."""
    from actnet.serve.remote_jointed import RemoteJointedController
    from actnet.sim.jointed_loop import run_jointed

    remote = RemoteJointedController(url, pace=False, deadline=deadline)
    try:
        return run_jointed(body, reference, remote, latency_steps=latency_steps), remote
    finally:
        remote.close()
