"""``actnet/JointedTrack-v0``: track a clip with the jointed body under gravity, by joint
torques, by PD targets or by offsets to the servos' targets.

One environment step is one 20 ms control step: the action is held over the physics steps
in it (4 of 5 ms). An episode starts at a random frame of a random clip, on the reference's
state there, and ends when the body falls (terminated) or the clip or ``episode_seconds`` ends
(truncated).

Action (``action=``):

- ``"torque"`` (default): ``(nv - 6,)`` normalised joint torques in [-1, 1] (times each
  DOF's limit, N·m), held over the step.
- ``"pd"``: ``(nv - 6,)`` PD targets as residuals on the reference: offsets from its pose at
  the end of the step, in [-1, 1] times ``PD_ACTION_RAD`` per joint DOF (a ball joint's
  target is the reference's rotation turned by that rotation vector, in the bone's frame),
  brought inside the joint limits; the joints carry position servos (:mod:`actnet.sim.servo`:
  gains from the torque limits, damping integrated implicitly, forces clipped to the limits)
  that track the target, with the reference's velocity, every physics step. The zero action
  is the servo on the reference, so a policy learns corrections to it. (DeepMimic and
  MoCapAct act through PD targets too, as absolute targets with no velocity term.) With
  ``latency_steps`` the observation is late but the servos' base is the reference at the
  present step: the motion to track is known ahead, only the body's state arrives late.
- ``"servo"``: ``(nu,)`` offsets in [-1, 1] times ``PD_ACTION_RAD`` added to each servo's
  target on the reference's pose at the end of the step (:func:`actnet.sim.servo.offset_targets`),
  on the same servos: the action the expert (``--controller mpc``) plans in and that
  ``actnet distill-jointed`` writes, so PPO can fine-tune a distilled policy.

``info["torque"]`` is the step's mean joint torque ``(nv - 6,)`` N·m (the servos' forces with
``"pd"`` and ``"servo"``), for effort penalties.

Either way, with ``assist = K > 0``, 6 more for the root assist (force: times K x body weight;
torque: times K x body weight x half the height).

Observation ``(151,)`` float32: the body's proprioception and its next target in the heading
frame (the root's yaw removed), as :mod:`actnet.data.proprio` defines them (the columns of a
jointed dataset): joint positions and velocities, the root's height, tilt and velocities,
and the reference's joint positions, root position and rotation one control step later.
With ``previous_action`` (``(188,)``) it ends with the action of the last step, clipped to
[-1, 1] (zero at an episode's start; not with an assist), as a bundle's
``observation.previous_action`` policy observes it.

With ``lookahead`` (control steps, e.g. ``(3, 10)``) the reference that many steps on is
observed after the target, 55 columns each (``ahead<a>.*``: the motion coming, against the
target), as a bundle's ``observation.lookahead`` policy observes it.

With ``latency_steps`` the observation is that many control steps old (the previous action
is not: the policy knows what it decided).

Reward (DeepMimic's, Peng et al. 2018, with its weights), each term in [0, 1], at the state
after the step against the reference at the same time:

- pose, 0.65: ``exp(-2 sum_j |q_j ⊖ q*_j|^2)`` over the joints (rotation angles, rad);
- velocity, 0.1: ``exp(-0.1 sum_j |v_j - v*_j|^2)`` over the joint DOFs (rad/s);
- end effectors, 0.15: ``exp(-40 sum_e |p_e - p*_e|^2)``, head, hands and feet relative to
  the Hips (m);
- root, 0.1: ``exp(-10 |p_root - p*_root|^2)`` (m).
"""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np

from ..data import proprio
from ..motion.clip import MotionClip
from ..motion.library import builtin_names, load_clip
from ..rig import BONE_INDEX
from ..sim import kernels
from ..sim.dome import ColliderDome, DomeOptions
from ..sim.joint_space import JointReference, joint_reference
from ..sim.jointed_body import JointedBody, build_jointed
from ..sim.jointed_loop import Assist, has_fallen
from ..sim.servo import ACTION_TARGETS, PD_ACTION_RAD, ServoGains

END_EFFECTORS = tuple(BONE_INDEX[b] for b in ("Head", "LeftHand", "RightHand", "LeftFoot", "RightFoot"))
REWARD_WEIGHTS = {"pose": 0.65, "velocity": 0.1, "end_effectors": 0.15, "root": 0.1}
ACTIONS = ("torque", "pd", "servo")


class JointedTrackEnv(gym.Env):
    """The jointed tracking task (see the module docstring).

    Args:
        clips: clip names or paths, or :class:`MotionClip` objects (default: the built-in clips).
        latency_steps: observation latency, control steps.
        dome: throw the collider dome's boxes at the body.
        assist: ``"off"`` or K (multiples of body weight); an unlimited assist has no scale
            for a normalised action.
        episode_seconds: longest episode, s.
        action: ``"torque"``, ``"pd"`` or ``"servo"`` (see the module docstring).
        previous_action: the observation ends with the last step's action.
        lookahead: the control steps ahead whose reference frames the observation holds.
        servo: the servos' gains for ``"pd"`` and ``"servo"`` (default
            :class:`~actnet.sim.servo.ServoGains`: a joint at its torque limit at 0.1 rad).
    """

    metadata = {"render_modes": []}

    def __init__(self, clips=None, latency_steps: int = 0, dome: bool = False, assist: str | float = "off", episode_seconds: float = 10.0, action: str = "torque", previous_action: bool = False, servo: ServoGains | None = None, lookahead: tuple[int, ...] = ()) -> None:
        if action not in ACTIONS:
            raise ValueError(f"JointedTrack-v0's action is one of {', '.join(ACTIONS)}, got {action!r}")
        if servo is not None and action == "torque":
            raise ValueError("JointedTrack-v0's servo gains are for action 'pd' or 'servo'; action 'torque' drives motors")
        self.action_kind = action
        self.servo = None if action == "torque" else servo or ServoGains()
        self.assist = Assist.parse(str(assist))
        if self.assist.limit is None:
            raise ValueError("JointedTrack-v0 takes assist 'off' or a number K: an unlimited assist has no scale for a normalised action")
        if previous_action and self.assist.limit:
            raise ValueError("JointedTrack-v0's previous_action observes the joints' action, so it takes assist 'off'")
        self.previous_action = bool(previous_action)
        self.lookahead = proprio.check_lookahead(lookahead)
        if latency_steps < 0 or not episode_seconds > 0:
            raise ValueError("latency_steps must be >= 0 and episode_seconds > 0")
        self.latency_steps, self.episode_seconds = latency_steps, episode_seconds
        self._dome = DomeOptions() if dome else None
        loaded = [c if isinstance(c, MotionClip) else load_clip(c) for c in (clips or builtin_names())]
        self._tasks = [self._prepare(c) for c in loaded]
        body = self._tasks[0][0]
        self._substeps = round(body.control_dt / body.model.opt.timestep)
        n_act = body.nv - 6 + (6 if self.assist.limit else 0)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (n_act,), np.float32)
        self._previous = np.zeros(n_act, dtype=np.float32)
        size = len(self._observe_now(body, self._tasks[0][1], 0)) + (n_act if self.previous_action else 0)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (size,), np.float32)

    def _prepare(self, clip: MotionClip) -> tuple[JointedBody, JointReference]:
        body = build_jointed(clip.rig, extra_worldbody=self._dome.xml() if self._dome else "", servo=self.servo)
        return body, joint_reference(clip, body)

    # ---------------------------------------------------------------- Gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.body, self.reference = self._tasks[int(self.np_random.integers(len(self._tasks)))]
        steps = (self.reference.num_frames - 1) // self._substeps
        if steps < 2:
            raise ValueError(f"{self.reference.name} is too short for an episode")
        self.start = int(self.np_random.integers(0, max(steps - 1, 1))) if not (options or {}).get("from_start") else 0
        self.t = 0
        self.limit_steps = min(steps - self.start, round(self.episode_seconds / self.body.control_dt))
        m, d = self.body.model, self.body.data
        mujoco.mj_resetData(m, d)
        k = self.start * self._substeps
        d.qpos[: self.body.nq] = self.reference.qpos[k]
        d.qvel[: self.body.nv] = self.reference.qvel[k]
        mujoco.mj_forward(m, d)
        self._hook = None
        if self._dome:
            self._hook = ColliderDome(DomeOptions(seed=int(self.np_random.integers(2**31))))
            self._hook.reset(self.limit_steps, self.body)
        self._torque = np.zeros(self.body.nv - 6)
        self._wrench = np.zeros(6)
        self._sums = (np.zeros(self.body.nv - 6), np.zeros(6))
        first = self._observe_now(self.body, self.reference, self._frame())
        self._history = [first] * (self.latency_steps + 1)
        self._previous[:] = 0.0
        return self._observation(), {"clip": self.reference.name, "start_step": self.start}

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        body, m, d = self.body, self.body.model, self.body.data
        n = body.nv - 6
        if self.action_kind != "torque":
            self._servo_targets(action[:n])
        else:
            self._torque[:] = action[:n] * body.torque_limit
        self._wrench[:] = 0.0
        if self.assist.limit:
            force = self.assist.limit * body.weight_n
            self._wrench[:3] = action[n : n + 3] * force
            self._wrench[3:] = action[n + 3 :] * force * 0.5 * body.rig.height
        if self._hook is not None:
            self._hook.before_step(self.t, body)
        applied = np.zeros(n)
        for _ in range(self._substeps):
            mujoco.mj_step1(m, d)
            kernels.apply_torques(self._torque, self._wrench, body.torque_limit, d.qfrc_applied, *self._sums)
            mujoco.mj_step2(m, d)
            applied += d.actuator_force if self.action_kind != "torque" else self._torque
        self.t += 1
        frame = self._frame()
        diverged = bool(d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)
        fell = has_fallen(body, self.reference.positions[min(frame, self.reference.num_frames - 1)]) or diverged  # runs the kinematics
        terms = tracking_reward(body, self.reference, frame)
        self._history = self._history[1:] + [self._observe_now(body, self.reference, frame)]
        self._previous[:] = action
        reward = 0.0 if diverged else float(sum(REWARD_WEIGHTS[k] * v for k, v in terms.items()))
        truncated = self.t >= self.limit_steps and not fell
        info = {"reward_terms": terms, "diverged": diverged, "torque": applied / self._substeps}
        return self._observation(), reward, fell, truncated, info

    # ---------------------------------------------------------------- parts
    def _servo_targets(self, action: np.ndarray) -> None:
        """Set the servos' ``ctrl`` for ``action (nu,)`` (``pd`` or ``servo``, times
        :data:`PD_ACTION_RAD`) on the reference's pose at the end of the step, with its velocity."""
        k = min(self._frame() + self._substeps, self.reference.num_frames - 1)
        ACTION_TARGETS[self.action_kind](self.body, self.reference.qpos[k], self.reference.qvel[k], action, PD_ACTION_RAD, self.body.data.ctrl)

    def _observation(self) -> np.ndarray:
        """What the policy sees now: the observation ``latency_steps`` late, with the last
        action after it when ``previous_action``."""
        late = self._history[0]
        return np.concatenate([late, self._previous]) if self.previous_action else late.copy()

    def _frame(self) -> int:
        """The reference frame (physics step) of the current state."""
        return (self.start + self.t) * self._substeps

    def _observe_now(self, body: JointedBody, reference: JointReference, frame: int) -> np.ndarray:
        """The observation of the current state (see the module docstring)."""
        d = body.data
        last = reference.num_frames - 1
        target = reference.qpos[min(frame + self._substeps, last)]
        ahead = reference.qpos[[min(frame + a * self._substeps, last) for a in self.lookahead]][None] if self.lookahead else None
        return proprio.observe(d.qpos[None, : body.nq], d.qvel[None, : body.nv], target[None], ahead_qpos=ahead)[0].astype(np.float32)


def tracking_reward(body: JointedBody, reference: JointReference, frame: int) -> dict[str, float]:
    """The four reward terms of the current state (kinematics computed) against reference
    frame ``frame`` (see the module docstring)."""
    d, m = body.data, body.model
    frame = min(frame, reference.num_frames - 1)
    full = body.full_qpos(reference.qpos[frame])
    diff = np.zeros(m.nv)
    mujoco.mj_differentiatePos(m, diff, 1.0, d.qpos, full)
    pose = float(np.sum(diff[6 : body.nv] ** 2))  # a ball joint's 3 entries: its rotation vector
    vel = float(np.sum((d.qvel[6 : body.nv] - reference.qvel[frame][6:]) ** 2))
    pos = d.xpos[body.body_ids]
    ref_pos = reference.positions[frame]
    ends = (pos[list(END_EFFECTORS)] - pos[0]) - (ref_pos[list(END_EFFECTORS)] - ref_pos[0])
    root = float(np.sum((pos[0] - ref_pos[0]) ** 2))
    return {
        "pose": float(np.exp(-2.0 * pose)),
        "velocity": float(np.exp(-0.1 * vel)),
        "end_effectors": float(np.exp(-40.0 * np.sum(ends**2))),
        "root": float(np.exp(-10.0 * root)),
    }
