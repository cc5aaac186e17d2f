"""The control loop: play a clip on the groundtruth, drive the follower with a controller.

Step ``t`` (``t = 0 .. T-1``): the groundtruth shows pose ``g_t``; the controller sees the
follower state ``s_k`` and the groundtruth pose ``g_k`` with ``k = max(t - latency, 0)``,
and commands velocities; actuation turns them into forces; one physics step gives
``s_{t+1}``. With no latency and no contact the analytic controller puts ``s_{t+1}`` exactly
at ``g_t`` (the follower runs one step behind the groundtruth).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from ..motion.clip import MotionClip
from . import kernels
from .actuation import VelocityActuation
from .controllers import Controller, Observation
from .scene import Scene, SceneOptions, build_scene

#: A per-step hook, called as ``hook(step, scene)`` before the physics of that step (used to
#: spawn and push external objects). A hook with a ``reset(num_steps, scene)`` method has it
#: called once before the run.
StepHook = Callable[[int, Scene], None]


@dataclass
class Trajectory:
    """Everything a run produced; arrays in rig order, world frame.

    Attributes:
        name: clip label.
        controller: controller name.
        dt: control step, s.
        latency_steps: observation latency, steps.
        target_pos: ``(T, 16, 3)`` m, groundtruth pose ``g_t`` commanded at step t.
        target_quat: ``(T, 16, 4)``.
        qpos: ``(T+1, 16, 7)`` follower states ``s_0 .. s_T``: joint position m, quaternion.
        qvel: ``(T+1, 16, 6)`` follower velocities: linear m/s world, angular rad/s body frame.
        commands: ``(T, 16, 6)`` commanded ``[v xyz m/s, w xyz rad/s]`` per step, world frame.
        contact: ``(T,)`` whether the follower touched anything during step t.
        wall_seconds: time spent in the loop, s.
        diverged_step: the step at which the physics became unstable (MuJoCo's bad-acceleration
            warning, after which it resets its state), or None; the arrays end there.
    """

    name: str
    controller: str
    dt: float
    latency_steps: int
    target_pos: np.ndarray
    target_quat: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    commands: np.ndarray
    contact: np.ndarray
    wall_seconds: float
    diverged_step: int | None = None

    @property
    def num_steps(self) -> int:
        return int(self.target_pos.shape[0])

    @property
    def pos(self) -> np.ndarray:
        """``(T+1, 16, 3)`` m, follower joints."""
        return self.qpos[..., :3]

    @property
    def quat(self) -> np.ndarray:
        """``(T+1, 16, 4)``, follower orientations."""
        return self.qpos[..., 3:]

    def truncated(self, steps: int) -> "Trajectory":
        """The first ``steps`` steps (states ``s_0 .. s_steps``)."""
        return Trajectory(
            self.name, self.controller, self.dt, self.latency_steps, self.target_pos[:steps], self.target_quat[:steps],
            self.qpos[: steps + 1], self.qvel[: steps + 1], self.commands[:steps], self.contact[:steps],
            self.wall_seconds, self.diverged_step,
        )  # fmt: skip

    @property
    def steps_per_second(self) -> float:
        return self.num_steps / self.wall_seconds if self.wall_seconds > 0 else float("inf")


def run(
    clip: MotionClip,
    controller: Controller,
    *,
    options: SceneOptions = SceneOptions(),
    latency_steps: int = 0,
    scene: Scene | None = None,
    hooks: Sequence[StepHook] = (),
    progress: Callable[[int], None] | None = None,
    initial_offset: np.ndarray | None = None,
    start_pose: tuple[np.ndarray, np.ndarray] | None = None,
) -> Trajectory:
    """Run ``clip`` (resampled to the scene's dt if needed) with ``controller``.

    Args:
        latency_steps: the controller acts on the state and target ``latency_steps`` old.
        scene: reuse a scene built for ``clip.rig`` (default: build one from ``options``).
        hooks: per-step callbacks (see :data:`StepHook`).
        progress: called with the number of steps done, every 500 steps and at the end.
        initial_offset: ``(16, 3)`` m added to the follower's starting positions (to give the
            controller an error to correct).
        start_pose: the follower's starting ``(positions (16, 3), rotations (16, 4))``;
            default: the clip's first frame (so step 0 commands no motion).
    """
    if latency_steps < 0:
        raise ValueError(f"latency_steps must be >= 0, got {latency_steps}")
    scene = scene or build_scene(clip.rig, options)
    dt = float(scene.model.opt.timestep)
    if abs(clip.fps * dt - 1.0) > 1e-9:
        clip = clip.resample(dt)
    n = clip.num_frames
    limit = controller.max_steps()
    if limit is not None:
        n = min(n, limit)
    if latency_steps >= n:
        raise ValueError(f"a latency of {latency_steps} steps does not fit {clip.label} ({n} steps): the controller would never see the run")
    target_pos = np.ascontiguousarray(clip.positions[:n])
    target_quat = np.ascontiguousarray(clip.rotations[:n])
    start_pos, start_quat = (target_pos[0], target_quat[0]) if start_pose is None else start_pose
    if initial_offset is not None:
        start_pos = start_pos + np.asarray(initial_offset)
    scene.reset(start_pos, start_quat)
    traj = _allocate(clip.label, controller.name, dt, latency_steps, target_pos, target_quat)
    controller.check_latency(latency_steps)
    controller.reset(n)
    for hook in hooks:
        if hasattr(hook, "reset"):
            hook.reset(n, scene)
    t0 = time.perf_counter()
    _step_all(scene, controller, traj, latency_steps, hooks, progress)
    traj.wall_seconds = time.perf_counter() - t0
    return _cut_at_divergence(traj, scene)


def _cut_at_divergence(traj: Trajectory, scene: Scene) -> Trajectory:
    """If MuJoCo met a bad (huge or non-finite) acceleration it reset its state and went on;
    keep the run up to that step and mark it diverged."""
    if scene.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number == 0:
        return traj
    qpos0 = scene.model.qpos0[: 16 * 7].reshape(16, 7)
    reset = np.all(traj.qpos[1:] == qpos0, axis=(1, 2)) | ~np.isfinite(traj.qpos[1:]).all(axis=(1, 2))
    step = int(np.argmax(reset)) if reset.any() else traj.num_steps - 1
    out = traj.truncated(max(step, 1))
    out.diverged_step = step
    return out


def _allocate(name, controller, dt, latency, target_pos, target_quat) -> Trajectory:
    n = len(target_pos)
    return Trajectory(
        name=name, controller=controller, dt=dt, latency_steps=latency,
        target_pos=target_pos, target_quat=target_quat,
        qpos=np.empty((n + 1, 16, 7)), qvel=np.empty((n + 1, 16, 6)),
        commands=np.empty((n, 16, 6)), contact=np.zeros(n, dtype=bool), wall_seconds=0.0,
    )  # fmt: skip


def _step_all(scene: Scene, controller: Controller, traj: Trajectory, latency: int, hooks, progress) -> None:
    """The hot loop: kept flat, every array preallocated, no per-step allocation."""
    m, d = scene.model, scene.data
    qpos_now, qvel_now = scene.follower_qpos, scene.follower_qvel
    mocap_pos = d.mocap_pos[scene.groundtruth_mocap_ids[0] : scene.groundtruth_mocap_ids[0] + 16]
    mocap_quat = d.mocap_quat[scene.groundtruth_mocap_ids[0] : scene.groundtruth_mocap_ids[0] + 16]
    if not np.array_equal(scene.groundtruth_mocap_ids, scene.groundtruth_mocap_ids[0] + np.arange(16)):
        raise RuntimeError("groundtruth mocap bodies must be contiguous")
    actuation = VelocityActuation(scene)
    qpos, qvel, tpos, tquat = traj.qpos, traj.qvel, traj.target_pos, traj.target_quat
    v_all = np.zeros((traj.num_steps, 16, 3))
    w_all = np.zeros((traj.num_steps, 16, 3))
    record = kernels.record_and_pose
    record(qpos, qvel, 0, qpos_now, qvel_now, tpos, tquat, mocap_pos, mocap_quat)
    obs = Observation(traj.dt)
    step1, step2 = mujoco.mj_step1, mujoco.mj_step2
    command, apply = controller.command, actuation.apply
    contact = traj.contact
    for t in range(traj.num_steps):  # the groundtruth is posed at step t (record_and_pose)
        for hook in hooks:
            hook(t, scene)
        step1(m, d)
        k = t - latency if t > latency else 0
        obs.step = t
        obs.observed_step = k
        obs.qpos = qpos[k]
        obs.qvel = qvel[k]
        obs.target_pos = tpos[k]
        obs.target_quat = tquat[k]
        obs.contact = bool(contact[k - 1]) if k > 0 else False
        v, w = v_all[t], w_all[t]
        command(obs, v, w)
        apply(v, w)
        step2(m, d)
        record(qpos, qvel, t + 1, qpos_now, qvel_now, tpos, tquat, mocap_pos, mocap_quat)  # and poses step t + 1
        if d.ncon:
            contact[t] = True
        if progress is not None and t % 500 == 499:
            progress(t + 1)
    if progress is not None:
        progress(traj.num_steps)
    traj.commands[:, :, :3] = v_all
    traj.commands[:, :, 3:] = w_all
    actuation.clear()
