"""Unroll fine-tuning: the differentiable free-body model against the real definitions
(numpy features, MuJoCo physics, the rig's joint gaps) and a real fine-tuning run."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest
import torch

from actnet import transforms as tf
from actnet.data.features import FeatureSpec, compute_rows
from actnet.nn.bundle import check_bundle, load_bundle, save_bundle
from actnet.nn.unroll import (
    FreeBodyModel,
    UnrollOptions,
    UnrollSampler,
    finetune,
    joint_gaps,
    qmul,
    qrotate,
    quat_to_rotvec,
    rotvec_to_quat,
    unroll_loss,
    _trainable,
)
from actnet.sim.actuation import VelocityActuation
from actnet.sim.scene import build_scene

from conftest import linear_bundle, synthetic_clip

RNG = np.random.default_rng(3)


def _pushed(clip, n: int, metres: float = 0.02, radians: float = 0.3):
    pos = clip.positions[:n] + RNG.normal(0, metres, (n, 16, 3))
    quat = tf.quat_mul(tf.rotvec_to_quat(RNG.normal(0, radians, (n, 16, 3))), clip.rotations[:n])
    return pos, quat


def test_rotation_maths_match_the_numpy_transforms():
    rv = np.concatenate([RNG.normal(0, 1.0, (50, 3)), RNG.normal(0, 1e-9, (5, 3)), np.zeros((1, 3))])
    rv[:5] *= 3.1 / np.linalg.norm(rv[:5], axis=-1, keepdims=True)  # near pi
    q = tf.rotvec_to_quat(rv)
    assert np.allclose(rotvec_to_quat(torch.tensor(rv)).numpy(), q, atol=1e-12)
    assert np.allclose(quat_to_rotvec(torch.tensor(q)).numpy(), tf.quat_to_rotvec(q), atol=1e-9)
    other = tf.rotvec_to_quat(RNG.normal(0, 1.0, (56, 3)))
    assert np.allclose(qmul(torch.tensor(q), torch.tensor(other)).numpy(), tf.quat_mul(q, other), atol=1e-12)
    v = RNG.normal(size=(56, 3))
    assert np.allclose(qrotate(torch.tensor(q), torch.tensor(v)).numpy(), tf.quat_rotate(q, v), atol=1e-12)


def test_gradients_are_finite_at_zero_rotation():
    r = torch.zeros(4, 3, dtype=torch.float64, requires_grad=True)
    quat_to_rotvec(rotvec_to_quat(r)).sum().backward()
    assert torch.isfinite(r.grad).all()


@pytest.mark.parametrize("spec", [FeatureSpec("rotvec"), FeatureSpec("rotvec", heading_frame=True), FeatureSpec("rotvec", bones=("Hips", "Spine", "LeftArm", "RightArm"))])
def test_features_equal_the_recorders(spec):
    clip = synthetic_clip()
    pos, quat = _pushed(clip, 60)
    qpos = np.concatenate([pos, quat], axis=-1)
    X, _ = compute_rows(spec, qpos, np.zeros((60, 16, 6)), clip.positions[1:61], clip.rotations[1:61])
    body = FreeBodyModel(spec, 0.02)
    ours = body.features(*(torch.tensor(a) for a in (pos, quat, clip.positions[1:61], clip.rotations[1:61])))
    assert np.abs(ours.numpy() - X).max() < 1e-12


@pytest.mark.parametrize("heading", [False, True])
def test_a_step_matches_mujoco(heading):
    """The model's next state is where MuJoCo's actuated free bodies go."""
    clip = synthetic_clip()
    spec = FeatureSpec("rotvec", heading_frame=heading)
    scene = build_scene(clip.rig)
    pos, quat = _pushed(clip, 1)
    scene.reset(pos[0], quat[0])
    y = RNG.normal(0, 1.0, (1, 96))
    body = FreeBodyModel(spec, scene.model.opt.timestep)
    new_pos, new_quat = body.step(torch.tensor(pos), torch.tensor(quat), torch.tensor(y), torch.tensor(pos), torch.tensor(quat))
    world = y.reshape(16, 6)
    if heading:
        from actnet.data.features import labels_to_world

        world = labels_to_world(spec, y, quat[:, 0])[0]
    act = VelocityActuation(scene)
    mujoco.mj_step1(scene.model, scene.data)
    act.apply(world[:, :3], world[:, 3:])
    mujoco.mj_step2(scene.model, scene.data)
    assert np.abs(new_pos.numpy()[0] - scene.follower_qpos[:, :3]).max() < 1e-9
    assert np.degrees(tf.quat_between(new_quat.numpy()[0], scene.follower_qpos[:, 3:])).max() < 1e-6


def test_joint_gaps_equal_the_rigs():
    clip = synthetic_clip()
    pos, quat = _pushed(clip, 20)
    ours = joint_gaps(torch.tensor(pos), torch.tensor(quat), torch.tensor(clip.rig.offsets).expand(20, 16, 3))
    assert np.abs(ours.numpy() - clip.rig.joint_gaps(pos, quat)).max() < 1e-12


def test_the_analytic_controller_scores_zero(tmp_path):
    """A bundle that is exactly y = X / dt closes every pushed error in one step."""
    spec = FeatureSpec("rotvec")
    bundle = load_bundle(linear_bundle(tmp_path / "b", spec))
    body = FreeBodyModel(spec, bundle.dt)
    batch = UnrollSampler([synthetic_clip()], body, bundle.seq_length, UnrollOptions(steps=4)).sample(np.random.default_rng(0), 8)
    assert batch.window.shape == (8, bundle.seq_length - 1, 96) and batch.target_pos.shape == (8, 4, 16, 3)
    loss, parts = unroll_loss(_trainable(bundle), body, batch, gap_weight=1.0)
    assert parts["pos_err_mm"] < 1e-3 and parts["gap_mm"] < 1e-3 and parts["rot_err_deg"] < 1e-3
    assert loss.item() < 1e-3


def test_finetuning_lowers_the_unroll_score_and_writes_a_valid_bundle(tmp_path):
    spec = FeatureSpec("rotvec")
    exact = load_bundle(linear_bundle(tmp_path / "exact", spec))
    model = exact.torch_model()
    torch.manual_seed(0)
    with torch.no_grad():
        model.core.out.weight.mul_(0.8).add_(0.5 * torch.randn_like(model.core.out.weight))
    spoiled = save_bundle(tmp_path / "spoiled", model, exact.config, spec, exact.x_scaler, exact.y_scaler, exact.dt)
    opts = UnrollOptions(iterations=30, steps=4, batch_size=8, learning_rate=1e-2, seed=1)
    path, scores = finetune(spoiled, [synthetic_clip(), synthetic_clip(amplitude=0.4)], tmp_path / "tuned", opts)
    assert scores["after_loss"] < 0.8 * scores["before_loss"]
    assert check_bundle(path)["ok"]
    meta = json.loads((path / "bundle.json").read_text())
    assert meta["training"]["unroll"]["iterations"] == 30
    assert meta["training"]["unroll"]["base_onnx_sha256"] == load_bundle(spoiled).meta["sha256"]["onnx"]
    assert meta["metrics"]["unroll_after_loss"] == pytest.approx(scores["after_loss"])


def test_bad_bundles_and_options_are_refused(tmp_path):
    with pytest.raises(ValueError, match="rotvec"):
        FreeBodyModel(FeatureSpec("thesis"), 0.02)
    with pytest.raises(ValueError, match="velocities"):
        FreeBodyModel(FeatureSpec("rotvec", velocities=True), 0.02)
    with pytest.raises(ValueError, match="steps"):
        UnrollOptions(steps=0)
    with pytest.raises(ValueError, match="gap_weight"):
        UnrollOptions(gap_weight=float("nan"))
    body = FreeBodyModel(FeatureSpec("rotvec"), 0.02)
    with pytest.raises(ValueError, match="at least"):
        UnrollSampler([synthetic_clip(seconds=0.1)], body, 3, UnrollOptions())
