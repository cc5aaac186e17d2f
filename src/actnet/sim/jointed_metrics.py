"""Metrics of a jointed run (the keys of ``actnet simulate --body jointed --json``).

- ``mpjpe_m``: mean per-joint position error, metres: the mean over control steps
  ``t = 1 .. T`` and the 16 joints of ``|p_t - g_t|`` (follower and reference at the same
  time; world frame). ``mpjpe_local_m``: the same with each pose's Hips subtracted.
- ``fell``, ``first_fall_s``: the body has fallen at the first step where its head is below
  half the reference head's height, or its Hips are more than 0.5 m from the reference's; the
  run ends there (``seconds`` is then the time to the fall).
- ``assist_ratio``: the mean norm of the root-assist force over physics steps, divided by the
  body weight (0: physically plausible, nothing from outside held the body);
  ``assist_impulse_ns``: its integral, N·s.
- ``torque_saturation``: the fraction of joint-DOF physics steps at the DOF's torque limit.
- ``foot_skate_m_s``: the mean horizontal speed of a foot while it stays on the floor (from
  one control step to the next), m/s.
- ``penetration_max_m``: the deepest floor penetration at the run's control steps, m.
- ``hits``, ``hits_then_fell``: under the collider dome, the contact episodes of a thrown box
  with the body while it was still up, and how many of them the body fell after (within
  :data:`HIT_FALL_WINDOW_S`, 2 s, of the hit's end, or before the next hit).
- ``joint_gap``: a jointed body cannot come apart: its joint gap is zero by construction
  (``gap_max_m`` and ``broken`` keep their free-body meaning and are ``null``).
"""

from __future__ import annotations

import numpy as np

from .jointed_loop import JointedTrajectory
from .metrics import contact_episodes

FALL_HEAD_FRACTION = 0.5
FALL_ROOT_DISTANCE_M = 0.5
HEAD, LEFT_FOOT, RIGHT_FOOT = 3, 12, 15


def fall_mask(pos: np.ndarray, target_pos: np.ndarray) -> np.ndarray:
    """``(...)`` whether bones at ``pos (..., 16, 3)`` m count as fallen against the
    reference's ``target_pos (..., 16, 3)``: the head below half the reference head's height,
    or the Hips more than 0.5 m from the reference's."""
    head_low = pos[..., HEAD, 2] < FALL_HEAD_FRACTION * target_pos[..., HEAD, 2]
    root_off = np.linalg.norm(pos[..., 0, :] - target_pos[..., 0, :], axis=-1) > FALL_ROOT_DISTANCE_M
    return head_low | root_off


def fallen(traj: JointedTrajectory) -> np.ndarray:
    """``(T+1,)`` whether the body counts as fallen at each state."""
    return fall_mask(traj.pos, traj.target_pos)


def foot_skate(traj: JointedTrajectory) -> float:
    """Mean horizontal foot speed while the foot stays on the floor, m/s (0 if it never does)."""
    speeds = []
    for i, bone in enumerate((LEFT_FOOT, RIGHT_FOOT)):
        planted = traj.foot_contact[:-1, i] & traj.foot_contact[1:, i]
        step = np.linalg.norm(np.diff(traj.pos[:, bone, :2], axis=0), axis=-1) / traj.dt
        speeds.append(step[planted])
    both = np.concatenate(speeds)
    return float(both.mean()) if len(both) else 0.0


#: A fall this soon after a hit (s; or before the next hit) counts as the hit's.
HIT_FALL_WINDOW_S = 2.0


def hits_then_falls(contact: np.ndarray, fell: np.ndarray, dt: float, window: float = HIT_FALL_WINDOW_S) -> tuple[int, int]:
    """``(hits, hits followed by a fall)``: contact episodes of ``contact (T,)`` (a thrown
    box touching the body) on a body still up when they start, and of those the ones after
    which the body is fallen (``fell (T+1,)``, per state) within ``window`` seconds of the
    hit's end or before the next hit, whichever comes first."""
    fell = np.asarray(fell, dtype=bool)
    starts, ends = contact_episodes(contact)
    hits = falls = 0
    for i, (start, end) in enumerate(zip(starts, ends)):
        if fell[start]:
            continue
        hits += 1
        until = min(end + int(round(window / dt)), starts[i + 1] if i + 1 < len(starts) else len(fell) - 1)
        falls += bool(fell[start + 1 : until + 1].any())
    return hits, falls


def summarize_jointed(traj: JointedTrajectory) -> dict:
    """The per-run summary (units in the key names; see the module docstring)."""
    err = np.linalg.norm(traj.pos[1:] - traj.target_pos[1:], axis=-1)
    local = (traj.pos[1:] - traj.pos[1:, :1]) - (traj.target_pos[1:] - traj.target_pos[1:, :1])
    fell = fallen(traj)
    if traj.fell_step is not None:  # the loop ended the run there
        fell[traj.fell_step :] = True
    hits, hit_falls = hits_then_falls(traj.external_contact, fell, traj.dt)
    summary = {
        "clip": traj.name,
        "body": "jointed",
        "controller": traj.controller,
        "assist": traj.assist,
        "latency_steps": traj.latency_steps,
        "steps": traj.num_steps,
        "seconds": round(traj.num_steps * traj.dt, 6),
        "physics_dt": traj.physics_dt,
        "steps_per_second": round(traj.steps_per_second, 1),
        "realtime_factor": round(traj.steps_per_second * traj.dt, 1),
        "mpjpe_m": float(err.mean()),
        "mpjpe_max_m": float(err.max()),
        "mpjpe_local_m": float(np.linalg.norm(local, axis=-1).mean()),
        "fell": bool(fell.any()),
        "first_fall_s": round(float(np.argmax(fell)) * traj.dt, 6) if fell.any() else None,
        "assist_ratio": traj.assist_force_mean_n / traj.weight_n,
        "assist_impulse_ns": traj.assist_impulse_ns,
        "torque_saturation": traj.saturated_fraction,
        "foot_skate_m_s": foot_skate(traj),
        "penetration_max_m": traj.penetration_max_m,
        "joint_gap": "zero by construction (jointed body)",
        "gap_max_m": None,
        "broken": None,
        "first_break_s": None,
        "contact_steps": int(traj.external_contact.sum()),
        "hits": hits,
        "hits_then_fell": hit_falls,
        "diverged": traj.diverged_step is not None,
        "diverged_at_s": None if traj.diverged_step is None else round(traj.diverged_step * traj.dt, 6),
    }
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in summary.items()}
