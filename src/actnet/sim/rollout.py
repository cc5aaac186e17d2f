"""Rollout files: both avatars' transforms and the errors per step, for viewers and evaluation.

Layout (little-endian; see ``docs/ROLLOUT.md``)::

    bytes 0..7    magic  b"ACTROLL\\0"
    bytes 8..11   uint32 format version (1)
    bytes 12..15  uint32 header length H (JSON, UTF-8, space-padded so 16 + H is a multiple of 8)
    bytes 16..    header JSON: dt, num_frames, bones, parents, rig, clip, controller,
                  latency_steps, summary, fields [{name, shape, unit}]
    16 + H ..     num_frames frames; a frame is the header's fields in order, float32

Frame ``i`` (``i = 0 .. T``) is time ``i·dt``: the groundtruth pose g_i (g_{T-1} for the
last frame), the follower state s_i, and the errors of s_i: position and rotation error
against g_{i-1} (the pose the controller was commanded toward; 0 at frame 0) and the 15
joint gaps.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io import atomic_path
from ..rig import BONES, PARENTS, Rig
from .loop import Trajectory
from .metrics import Metrics

MAGIC = b"ACTROLL\0"
VERSION = 1
_PREFIX = struct.Struct("<8sII")

#: Frame fields: name -> (shape, unit).
FIELDS: dict[str, tuple[tuple[int, ...], str]] = {
    "time": ((), "s"),
    "groundtruth_pos": ((16, 3), "m"),
    "groundtruth_quat": ((16, 4), "wxyz"),
    "follower_pos": ((16, 3), "m"),
    "follower_quat": ((16, 4), "wxyz"),
    "pos_err": ((16,), "m"),
    "rot_err": ((16,), "deg"),
    "gap": ((15,), "m"),
    "contact": ((), "bool"),
}


def frame_dtype(fields: list[dict]) -> np.dtype:
    """The numpy structured dtype of one frame for header ``fields``."""
    return np.dtype([(f["name"], "<f4", tuple(f["shape"])) for f in fields])


@dataclass
class Rollout:
    """A rollout read from disk: ``header`` (dict) and ``frames`` (structured array (T+1,),
    memory-mapped; index by field name, e.g. ``frames["follower_pos"]`` -> (T+1, 16, 3))."""

    header: dict
    frames: np.ndarray

    @property
    def rig(self) -> Rig:
        return Rig.from_dict(self.header["rig"])

    @property
    def dt(self) -> float:
        return float(self.header["dt"])

    def __len__(self) -> int:
        return len(self.frames)


def _fields(box_qpos: np.ndarray | None) -> list[dict]:
    fields = [{"name": k, "shape": list(v[0]), "unit": v[1]} for k, v in FIELDS.items()]
    if box_qpos is not None:
        at = next(i for i, f in enumerate(fields) if f["name"] == "pos_err")
        fields.insert(at, {"name": "box_qpos", "shape": [7], "unit": "m, wxyz"})
    return fields


def trajectory_frames(traj: Trajectory, metrics: Metrics, box_qpos: np.ndarray | None = None) -> np.ndarray:
    """Frames ``(T+1,)`` of the structured frame dtype from a run and its metrics; with
    ``box_qpos (T, 7)`` (the collider dome's box at the start of each step) also that field."""
    n = traj.num_steps
    frames = np.zeros(n + 1, dtype=frame_dtype(_fields(box_qpos)))
    gt = np.minimum(np.arange(n + 1), n - 1)
    frames["time"] = np.arange(n + 1) * traj.dt
    frames["groundtruth_pos"] = traj.target_pos[gt]
    frames["groundtruth_quat"] = traj.target_quat[gt]
    frames["follower_pos"] = traj.pos
    frames["follower_quat"] = traj.quat
    frames["pos_err"][1:] = metrics.pos_err
    frames["rot_err"][1:] = metrics.rot_err
    frames["gap"][1:] = metrics.gap
    frames["gap"][0] = 0.0
    frames["contact"][1:] = traj.contact
    if box_qpos is not None:
        frames["box_qpos"] = box_qpos[np.minimum(np.arange(n + 1), len(box_qpos) - 1)]
    return frames


def write_rollout(path: str | Path, traj: Trajectory, metrics: Metrics, rig: Rig, summary: dict | None = None, dome=None) -> Path:
    """Write a rollout file (atomically: temporary file, then rename). Returns ``path``.
    With ``dome`` (a :class:`~actnet.sim.dome.ColliderDome` that ran as a hook) the box pose of
    every frame is stored too (field ``box_qpos``, header ``dome``)."""
    box = None if dome is None else dome.box_qpos[: traj.num_steps]
    frames = trajectory_frames(traj, metrics, box)
    header = {
        "format": "actnet-rollout",
        "version": VERSION,
        "dt": traj.dt,
        "num_frames": len(frames),
        "bones": list(BONES),
        "parents": list(PARENTS),
        "rig": rig.to_dict(),
        "clip": traj.name,
        "controller": traj.controller,
        "latency_steps": traj.latency_steps,
        "break_threshold_m": metrics.break_threshold,
        "summary": summary or {},
        "fields": _fields(box),
    }
    return _write(path, header, frames, dome)


def write_jointed_rollout(path: str | Path, traj, rig: Rig, summary: dict | None = None, dome=None) -> Path:
    """Write a jointed body's run (a :class:`~actnet.sim.jointed_loop.JointedTrajectory`) as a
    rollout file: the same frame fields, with the errors of frame ``i`` against the reference
    at the same time (a jointed run has no one-step lag), ``gap`` 0 (a tree cannot come
    apart), and the applied joint ``torque (nv - 6,)`` N·m and root ``assist (6,)`` wrench of
    the step that led to the frame (0 at frame 0). The header says ``body: "jointed"`` and
    holds the joint DOFs' ``torque_limit`` (N·m), the body's ``weight_n`` (N) and its ``feet``
    boxes."""
    from .. import transforms as tf
    from .jointed_body import torque_limits

    n = traj.num_steps
    box = None if dome is None else dome.box_qpos[:n]
    fields = _fields(box) + [{"name": "torque", "shape": [traj.torque.shape[1]], "unit": "N m"}, {"name": "assist", "shape": [6], "unit": "N, N m"}]
    frames = np.zeros(n + 1, dtype=frame_dtype(fields))
    frames["time"] = np.arange(n + 1) * traj.dt
    frames["groundtruth_pos"], frames["groundtruth_quat"] = traj.target_pos, traj.target_quat
    frames["follower_pos"], frames["follower_quat"] = traj.pos, traj.quat
    frames["pos_err"] = np.linalg.norm(traj.pos - traj.target_pos, axis=-1)
    frames["rot_err"] = np.degrees(tf.quat_between(traj.target_quat, traj.quat))
    frames["contact"][1:] = traj.external_contact
    frames["torque"][1:], frames["assist"][1:] = traj.torque, traj.assist_wrench
    if box is not None:
        frames["box_qpos"] = box[np.minimum(np.arange(n + 1), len(box) - 1)]
    header = {
        "format": "actnet-rollout", "version": VERSION, "body": "jointed", "dt": traj.dt, "physics_dt": traj.physics_dt,
        "num_frames": len(frames), "bones": list(BONES), "parents": list(PARENTS), "rig": rig.to_dict(), "clip": traj.name,
        "controller": traj.controller, "assist": traj.assist, "latency_steps": traj.latency_steps, "summary": summary or {}, "fields": fields,
        "torque_limit": [round(float(v), 6) for v in torque_limits(rig)], "weight_n": round(float(traj.weight_n), 6), "feet": _feet(rig),
    }  # fmt: skip
    return _write(path, header, frames, dome)


def _feet(rig: Rig) -> dict:
    """The jointed body's foot boxes in their bone frames (a viewer draws them instead of
    capsules): ``{bone: {"centre": (3,) m, "half": (3,) m}}``."""
    from .jointed_body import FOOT_BONES, foot_box

    out = {}
    for name in FOOT_BONES:
        centre, half = foot_box(rig, BONES.index(name))
        out[name] = {"centre": [round(float(v), 6) for v in centre], "half": [round(float(v), 6) for v in half]}
    return out


def _write(path: str | Path, header: dict, frames: np.ndarray, dome) -> Path:
    if dome is not None:
        o = dome.options
        header["dome"] = {"box_size": o.box_size, "box_mass": o.box_mass, "radius": o.radius, "points": o.points,
                          "speed": o.speed, "lifetime": o.lifetime, "seed": o.seed, "launches": [[s, b] for s, b in dome.launches]}  # fmt: skip
    text = json.dumps(header, separators=(",", ":"), allow_nan=False).encode()
    text += b" " * (-(_PREFIX.size + len(text)) % 8)
    path = Path(path)
    with atomic_path(path) as tmp:
        with tmp.open("wb") as f:
            f.write(_PREFIX.pack(MAGIC, VERSION, len(text)))
            f.write(text)
            f.write(frames.tobytes())
    return path


def read_rollout(path: str | Path) -> Rollout:
    """Read a rollout file; raises ``ValueError`` naming the file and what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"rollout file not found: {path}")
    size = path.stat().st_size
    with path.open("rb") as f:
        prefix = f.read(_PREFIX.size)
        if len(prefix) < _PREFIX.size:
            raise ValueError(f"{path}: too short to be a rollout file ({size} bytes)")
        magic, version, header_len = _PREFIX.unpack(prefix)
        if magic != MAGIC:
            raise ValueError(f"{path}: not a rollout file (magic {magic!r}, expected {MAGIC!r})")
        if version != VERSION:
            raise ValueError(f"{path}: rollout format version {version} is not supported (this actnet reads {VERSION})")
        if _PREFIX.size + header_len > size:
            raise ValueError(f"{path}: header length {header_len} runs past the end of the file ({size} bytes)")
        try:
            header = json.loads(f.read(header_len).decode())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: corrupt header: {exc}") from None
    dtype = frame_dtype(header["fields"])
    offset = _PREFIX.size + header_len
    expected = offset + dtype.itemsize * int(header["num_frames"])
    if size != expected:
        raise ValueError(
            f"{path}: {size} bytes, expected {expected} for {header['num_frames']} frames of {dtype.itemsize} bytes "
            "(truncated or corrupt)"
        )
    frames = np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=(int(header["num_frames"]),))
    return Rollout(header, frames)
