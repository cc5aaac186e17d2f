"""Closed-loop metrics of a :class:`~actnet.sim.loop.Trajectory`.

- ``pos_err[t, b]``: |s_{t+1} - g_t|, m — the follower after step t against the pose it was
  commanded toward (the thesis's correctness criterion: s_{t+1} = g_t).
- ``track_err[t, b]``: |s_t - g_t|, m — against the pose the groundtruth shows at the same
  time (includes the one-step lag).
- ``rot_err[t, b]``: angle of q(s_{t+1}) q(g_t)^-1, degrees.
- ``gap[t, j]``: joint gap of s_{t+1} for each parent-child pair (15), m: the distance between
  the child's joint and where its parent's segment places it.
- broken: any gap above ``break_threshold`` (default 5 cm); ``first_break_s`` is the time
  ``(t + 1) dt`` of the first such state.
- hits: contact episodes (runs of steps in contact, e.g. a box of the collider dome);
  recovery: the time from the end of a hit until every bone's ``pos_err`` is below
  ``RECOVERY_THRESHOLD_M`` (1 cm) again; ``recovery_max_s`` is the longest over the hits that
  recovered, ``unrecovered_hits`` counts those that never did before the run ended.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import transforms as tf
from ..rig import PARENTS, Rig
from . import kernels
from .loop import Trajectory

DEFAULT_BREAK_THRESHOLD_M = 0.05
RECOVERY_THRESHOLD_M = 0.01


def contact_episodes(contact: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(starts, ends)`` of the runs of steps in contact of ``contact (T,)``: episode ``i``
    covers steps ``starts[i] .. ends[i] - 1``."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], np.asarray(contact, dtype=bool).astype(np.int8), [0]])))
    return edges[::2], edges[1::2]


def hit_recoveries(contact: np.ndarray, pos_err: np.ndarray, dt: float, threshold: float = RECOVERY_THRESHOLD_M) -> list[float | None]:
    """Per contact episode of ``contact (T,)``: seconds from its last contact step until
    ``pos_err (T, 16)`` is below ``threshold`` for every bone (0 if it already is), or None
    if that never happens before the next hit or the end of the run."""
    contact = np.asarray(contact, dtype=bool)
    good = np.asarray(pos_err).max(axis=1) < threshold
    starts, ends = contact_episodes(contact)
    out: list[float | None] = []
    for i, end in enumerate(ends):
        until = starts[i + 1] if i + 1 < len(starts) else len(contact)
        ok = np.flatnonzero(good[end - 1 : until])
        out.append(None if len(ok) == 0 else float(ok[0] * dt))
    return out


@dataclass
class Metrics:
    """Per-step error arrays and the thresholds used; see the module docstring."""

    pos_err: np.ndarray  # (T, 16) m
    track_err: np.ndarray  # (T, 16) m
    rot_err: np.ndarray  # (T, 16) degrees
    gap: np.ndarray  # (T, 15) m
    break_threshold: float
    dt: float

    @property
    def broken_steps(self) -> np.ndarray:
        """``(T,)`` whether the state after step t has a gap above the threshold."""
        return self.gap.max(axis=1) > self.break_threshold

    @property
    def first_break_s(self) -> float | None:
        broken = self.broken_steps
        return float((np.argmax(broken) + 1) * self.dt) if broken.any() else None


def compute_metrics(traj: Trajectory, rig: Rig, break_threshold: float = DEFAULT_BREAK_THRESHOLD_M) -> Metrics:
    """Metrics over all steps of ``traj`` for a follower built from ``rig`` (one compiled
    pass; equal to :func:`reference_metrics`)."""
    n = traj.num_steps
    pos_err, track_err, rot_err = np.empty((n, 16)), np.empty((n, 16)), np.empty((n, 16))
    gap = np.empty((n, 15))
    kernels.tracking_errors(
        np.ascontiguousarray(traj.qpos), traj.target_pos, traj.target_quat, np.ascontiguousarray(rig.offsets),
        np.asarray(PARENTS, dtype=np.int64), pos_err, track_err, rot_err, gap,
    )  # fmt: skip
    return Metrics(pos_err, track_err, rot_err, gap, break_threshold, traj.dt)


def reference_metrics(traj: Trajectory, rig: Rig, break_threshold: float = DEFAULT_BREAK_THRESHOLD_M) -> Metrics:
    """The same metrics written with the vectorised rotation maths (slower; the definition)."""
    after_pos, after_quat = traj.pos[1:], traj.quat[1:]
    pos_err = np.linalg.norm(after_pos - traj.target_pos, axis=-1)
    track_err = np.linalg.norm(traj.pos[:-1] - traj.target_pos, axis=-1)
    rot_err = np.degrees(tf.quat_between(traj.target_quat, after_quat))
    gap = rig.joint_gaps(after_pos, after_quat)
    return Metrics(pos_err, track_err, rot_err, gap, break_threshold, traj.dt)


def _hit_summary(traj: Trajectory, metrics: Metrics) -> dict:
    rec = hit_recoveries(traj.contact[: len(metrics.pos_err)], metrics.pos_err, metrics.dt)
    done = [r for r in rec if r is not None]
    return {"hits": len(rec), "recovery_max_s": max(done) if done else None, "unrecovered_hits": len(rec) - len(done)}


def summarize(traj: Trajectory, metrics: Metrics) -> dict:
    """The per-run summary of ``actnet simulate --json`` (units in the key names)."""
    first_break = metrics.first_break_s
    summary = {
        "clip": traj.name,
        "controller": traj.controller,
        "latency_steps": traj.latency_steps,
        "steps": traj.num_steps,
        "seconds": round(traj.num_steps * traj.dt, 6),
        "steps_per_second": round(traj.steps_per_second, 1),
        "realtime_factor": round(traj.steps_per_second * traj.dt, 1),
        "pos_err_mean_m": float(metrics.pos_err.mean()),
        "pos_err_max_m": float(metrics.pos_err.max()),
        "track_err_mean_m": float(metrics.track_err.mean()),
        "rot_err_mean_deg": float(metrics.rot_err.mean()),
        "rot_err_max_deg": float(metrics.rot_err.max()),
        "gap_max_m": float(metrics.gap.max()),
        "break_threshold_m": metrics.break_threshold,
        "broken": first_break is not None,
        "first_break_s": first_break,
        "contact_steps": int(traj.contact.sum()),
        **_hit_summary(traj, metrics),
        "diverged": traj.diverged_step is not None,
        "diverged_at_s": None if traj.diverged_step is None else round(traj.diverged_step * traj.dt, 6),
    }
    # JSON has no NaN/Infinity: a non-finite value (a run that flew apart) becomes null.
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in summary.items()}
