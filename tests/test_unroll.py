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
from actnet.nn.export import ExportModule, check_bundle, save_bundle
from actnet.nn.bundle import OnnxRunner, load_bundle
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
    with_inflight_inputs,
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
    tp, tq = torch.tensor(pos), torch.tensor(quat)
    cmd = body.command(torch.tensor(y), tq, tp, tq, tp, tq)
    new_pos, new_quat = body.step(tp, tq, cmd)
    world = y.reshape(16, 6)
    if heading:
        from actnet.data.features import labels_to_world

        world = labels_to_world(spec, y, quat[:, 0])[0]
    assert np.abs(cmd.numpy()[0] - world).max() < 1e-12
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
    assert batch.pre_pos.shape == (8, bundle.seq_length - 1, 16, 3) and batch.target_pos.shape == (8, 4, 16, 3)
    loss, parts = unroll_loss(ExportModule(bundle.torch_model(), bundle.x_scaler, bundle.y_scaler), body, batch, gap_weight=1.0)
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


# ------------------------------------------------------------------------------------------
# In-flight command inputs (latency made learnable)


def test_inflight_features_layout_and_mirror():
    from actnet.data.features import mirror_features

    clip = synthetic_clip()
    spec = FeatureSpec("rotvec", inflight_steps=2)
    assert spec.per_bone == 18 and spec.feature_columns()[6:9] == ["Hips.inflight0_vel.x", "Hips.inflight0_vel.y", "Hips.inflight0_vel.z"]
    assert FeatureSpec.from_dict(spec.to_dict()) == spec
    pos, quat = _pushed(clip, 10)
    qpos = np.concatenate([pos, quat], axis=-1)
    cmds = RNG.normal(size=(10, 2, 16, 6))
    X, _ = compute_rows(spec, qpos, np.zeros((10, 16, 6)), clip.positions[1:11], clip.rotations[1:11], inflight=cmds)
    per = X.reshape(10, 16, 18)
    assert np.array_equal(per[:, :, 6:12], cmds[:, 0]) and np.array_equal(per[:, :, 12:], cmds[:, 1])
    ours = FreeBodyModel(spec, 0.02).features(*(torch.tensor(a) for a in (pos, quat, clip.positions[1:11], clip.rotations[1:11])), inflight=torch.tensor(cmds))
    assert np.abs(ours.numpy() - X).max() < 1e-12
    assert np.allclose(mirror_features(spec, mirror_features(spec, X)), X)
    with pytest.raises(ValueError, match="in-flight"):
        compute_rows(spec, qpos, np.zeros((10, 16, 6)), clip.positions[1:11], clip.rotations[1:11])


def test_inflight_inputs_cannot_be_recorded():
    from actnet.data.recorder import RecordOptions

    with pytest.raises(ValueError, match="unroll"):
        RecordOptions(spec=FeatureSpec("rotvec", inflight_steps=2))


@pytest.mark.parametrize("kind,rnn", [("allforone", (8,)), ("actnet", ()), ("allforone", ())])
def test_added_inflight_inputs_start_with_no_effect(tmp_path, kind, rnn):
    from actnet.data.scaling import fit_scaler
    from actnet.nn.models import ModelConfig, build_model

    spec = FeatureSpec("rotvec")
    cfg = ModelConfig(kind=kind, per_bone=6, seq_length=3, rnn_units=rnn, dnn_units=(16,), bone_identity=kind == "allforone")
    xs = fit_scaler("standard", RNG.normal(size=(50, 96)))
    ys = fit_scaler("standard", RNG.normal(size=(50, 96)))
    bundle = load_bundle(save_bundle(tmp_path / "b", build_model(cfg), cfg, spec, xs, ys, 0.02))
    model, cfg2, spec2, xs2 = with_inflight_inputs(bundle, 2)
    assert spec2.inflight_steps == 2 and cfg2.per_bone == 18
    X = RNG.normal(size=(4, 3, 16, 6))
    wide = np.concatenate([X, RNG.normal(size=(4, 3, 16, 12))], axis=-1).reshape(4, 3, -1)
    a = ExportModule(bundle.torch_model(), xs, ys)(torch.tensor(X.reshape(4, 3, -1), dtype=torch.float32))
    b = ExportModule(model, xs2, ys)(torch.tensor(wide, dtype=torch.float32))
    assert torch.allclose(a, b, atol=1e-5)
    assert np.allclose(xs2.scale.reshape(16, 18)[:, 6:12], ys.scale.reshape(16, 6))


def test_a_latency_bundle_learns_and_drives_the_network_controller(tmp_path):
    """Fine-tuning at 2 steps of latency adds the in-flight inputs, lowers the score, and the
    bundle runs in the network controller on the late observation and its own commands."""
    from actnet.motion.library import prepare
    from actnet.sim.loop import run
    from actnet.control.network import NetworkController

    spec = FeatureSpec("rotvec")
    base = linear_bundle(tmp_path / "exact", spec)
    opts = UnrollOptions(iterations=25, steps=6, batch_size=8, learning_rate=3e-3, latency_steps=2, seed=2)
    clips = [synthetic_clip(amplitude=0.3)]
    path, scores = finetune(base, clips, tmp_path / "latency", opts)
    assert scores["after_loss"] < scores["before_loss"]
    tuned = load_bundle(path)
    assert tuned.spec.inflight_steps == 2 and tuned.config.per_bone == 18
    ctrl = NetworkController(path)
    assert ctrl.predictor is None
    traj = run(prepare(clips[0], seconds=1.0), ctrl, latency_steps=2)
    # The controller's rows carry its own last two commands (world frame, oldest first).
    assert np.allclose(ctrl.sent.commands, traj.commands[-2:].reshape(2, 16, 6), atol=1e-6)
    assert np.isfinite(traj.qpos).all()
    with pytest.raises(ValueError, match="latency_steps 2"):
        finetune(path, clips, tmp_path / "again", UnrollOptions(iterations=1))
    assert OnnxRunner(tuned).predict(np.zeros((1, 3, 16 * 18), np.float32)).shape == (1, 96)
    # Trained for 2 steps of latency: another latency is refused, not fed other inputs.
    with pytest.raises(ValueError, match="2 steps of latency"):
        run(prepare(clips[0], seconds=0.5), NetworkController(path), latency_steps=0)


def test_inflight_columns_convert_to_unity_and_back():
    from actnet.serve.convert import FrameConverter

    conv = FrameConverter(FeatureSpec("rotvec", inflight_steps=2), "unity")
    row = RNG.normal(size=16 * 18).astype(np.float32)
    assert np.allclose(conv.features_in(conv.features_out(row)), row, atol=1e-6)
    # The command columns are velocities: converted like the outputs.
    per = conv.features_out(row).reshape(16, 18)
    assert np.allclose(per[:, 6:12].reshape(-1), conv.velocities_out(row.reshape(16, 18)[:, 6:12].reshape(-1)), atol=1e-6)


def test_commands_refuse_an_inflight_bundle_at_another_latency(tmp_path):
    from typer.testing import CliRunner

    from actnet.cli import app

    base = linear_bundle(tmp_path / "exact", FeatureSpec("rotvec"))
    path, _ = finetune(base, [synthetic_clip()], tmp_path / "l1", UnrollOptions(iterations=1, steps=2, batch_size=2, latency_steps=1))
    for args in (["evaluate", str(path), "walk", "--seconds", "0.5"], ["simulate", "walk", "--seconds", "0.5", "--controller", f"network:{path}"]):
        res = CliRunner().invoke(app, args)
        assert res.exit_code == 2 and "trained for 1 steps of latency" in res.output, res.output
    res = CliRunner().invoke(app, ["simulate", "walk", "--seconds", "0.5", "--controller", f"network:{path}", "--latency-steps", "1", "--json"])
    assert res.exit_code == 0, res.output
