"""``actnet/Track-v0``: the thesis's task on the free body (16 free rigid bodies, gravity off).

One environment step is one control step (20 ms). At step ``t`` the groundtruth shows pose
``g_t``; the observation is the thesis's feature row of the follower's state against it (the
``rotvec`` features: per bone the position error, m, and the rotation error as a rotation
vector, rad; ``(96,)``, or ``(seq_length, 96)`` for a window of the last rows, edge-padded
as the network controller does). The action is the 96 commanded velocities (per bone
``v`` m/s and ``w`` rad/s, world frame, rig order), bounded by ``MAX_LINEAR_M_S`` and
``MAX_ANGULAR_RAD_S``; the actuation reaches them exactly, so ``action = observation / dt``
(the analytic controller) puts the follower on the groundtruth.

Reward, each term in [0, 1], of the state after the step against the pose it was commanded
toward: rotation 0.65 ``exp(-2 sum_b angle_b^2)`` (rad), position 0.35
``exp(-40 sum_b |p_b - g_b|^2)`` (m). The episode ends (terminated) when the body breaks (a
joint gap above 5 cm), or is truncated at the clip's end or after ``episode_seconds``.
Episodes start at a random frame of a random clip (played in place), the follower on it.
"""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np

from .. import transforms as tf
from ..data.features import FeatureSpec
from ..motion.clip import MotionClip
from ..motion.library import builtin_names, load_clip, prepare
from ..sim import kernels
from ..sim.actuation import VelocityActuation
from ..sim.dome import ColliderDome, DomeOptions
from ..sim.metrics import DEFAULT_BREAK_THRESHOLD_M
from ..control.network import compute_rows
from ..sim.scene import SceneOptions, build_scene

MAX_LINEAR_M_S = 10.0
MAX_ANGULAR_RAD_S = 60.0


class TrackEnv(gym.Env):
    """The free-body tracking task (see the module docstring).

    Args:
        clips: clip names or paths, or :class:`MotionClip` objects (default: the built-in clips).
        seq_length: rows in the observation window (1: a single row ``(96,)``).
        latency_steps: the observation is this many steps old.
        dome: throw the collider dome's boxes at the follower.
        episode_seconds: longest episode, s.
    """

    metadata = {"render_modes": []}

    def __init__(self, clips=None, seq_length: int = 1, latency_steps: int = 0, dome: bool = False, episode_seconds: float = 10.0) -> None:
        if seq_length < 1 or latency_steps < 0 or not episode_seconds > 0:
            raise ValueError("seq_length must be >= 1, latency_steps >= 0 and episode_seconds > 0")
        self.seq_length, self.latency_steps, self.episode_seconds = seq_length, latency_steps, episode_seconds
        self.spec_features = FeatureSpec("rotvec")
        self.options = SceneOptions(extra_worldbody=DomeOptions().xml() if dome else "")
        self._dome = dome
        self._clips = [prepare(c if isinstance(c, MotionClip) else load_clip(c), self.options.dt) for c in (clips or builtin_names())]
        self._scenes = {}
        kernels.warm_up()
        width = self.spec_features.num_features
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (width,) if seq_length == 1 else (seq_length, width), np.float32)
        limit = np.tile(np.r_[np.full(3, MAX_LINEAR_M_S), np.full(3, MAX_ANGULAR_RAD_S)], 16).astype(np.float32)
        self.action_space = gym.spaces.Box(-limit, limit, dtype=np.float32)

    def _scene(self, clip: MotionClip):
        key = id(clip)
        if key not in self._scenes:
            scene = build_scene(clip.rig, self.options)
            self._scenes[key] = (scene, VelocityActuation(scene))
        return self._scenes[key]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.clip = self._clips[int(self.np_random.integers(len(self._clips)))]
        if self.clip.num_frames < 3:
            raise ValueError(f"{self.clip.label} is too short for an episode")
        self.scene, self.actuation = self._scene(self.clip)
        self.start = 0 if (options or {}).get("from_start") else int(self.np_random.integers(0, self.clip.num_frames - 2))
        self.t = 0
        self.limit_steps = min(self.clip.num_frames - 1 - self.start, round(self.episode_seconds / self.options.dt))
        self.scene.reset(self.clip.positions[self.start], self.clip.rotations[self.start])
        self._hook = None
        if self._dome:
            self._hook = ColliderDome(DomeOptions(seed=int(self.np_random.integers(2**31))))
            self._hook.reset(self.limit_steps + 1, self.scene)
        row = self._row()
        self._rows = [row] * (self.seq_length + self.latency_steps)
        return self._observation(), {"clip": self.clip.label, "start_step": self.start}

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(16, 6), -self.action_space.high.reshape(16, 6), self.action_space.high.reshape(16, 6))
        m, d = self.scene.model, self.scene.data
        frame = self.start + self.t
        if self._hook is not None:
            self._hook(self.t, self.scene)
        mujoco.mj_step1(m, d)
        self.actuation.apply(action[:, :3], action[:, 3:])
        mujoco.mj_step2(m, d)
        self.t += 1
        pos, quat = self.scene.follower_qpos[:, :3], self.scene.follower_qpos[:, 3:]
        target_pos, target_quat = self.clip.positions[frame], self.clip.rotations[frame]
        angle = tf.quat_angle(tf.quat_mul(target_quat, tf.quat_conj(quat)))
        terms = {"rotation": float(np.exp(-2.0 * np.sum(angle**2))), "position": float(np.exp(-40.0 * np.sum((pos - target_pos) ** 2)))}
        diverged = bool(d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number) or not np.isfinite(d.qpos).all()
        broken = diverged or float(self.clip.rig.joint_gaps(pos, quat).max()) > DEFAULT_BREAK_THRESHOLD_M
        self._rows = self._rows[1:] + [self._row()]
        reward = 0.0 if diverged else 0.65 * terms["rotation"] + 0.35 * terms["position"]
        truncated = self.t >= self.limit_steps and not broken
        return self._observation(), reward, broken, truncated, {"reward_terms": terms, "diverged": diverged}

    def _row(self) -> np.ndarray:
        """The feature row of the current state against the groundtruth it is to reach."""
        frame = min(self.start + self.t, self.clip.num_frames - 1)
        x, _ = compute_rows(self.spec_features, self.scene.follower_qpos, self.scene.follower_qvel, self.clip.positions[frame], self.clip.rotations[frame])
        return np.nan_to_num(x.astype(np.float32).reshape(-1), nan=0.0, posinf=0.0, neginf=0.0)  # a diverged state ends the episode (info["diverged"])

    def _observation(self) -> np.ndarray:
        window = self._rows[: self.seq_length]  # the rows end latency_steps before the newest
        return (window[-1] if self.seq_length == 1 else np.stack(window)).copy()
