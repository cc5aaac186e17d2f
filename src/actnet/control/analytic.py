"""The free body's own controllers: the analytic (deadbeat) controller and the playback of
recorded commands.

Every controller writes ``v (16, 3)`` m/s (velocity of each bone's joint) and
``w (16, 3)`` rad/s (angular velocity), both world frame, into arrays the loop owns.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..rig import BONES
from ..sim import kernels
from ..sim.controllers import Controller, Observation

#: Column names of a commands table: per bone ``[v xyz, w xyz]``, rig order.
COMMAND_COLUMNS: tuple[str, ...] = tuple(
    f"{bone}.{kind}.{axis}" for bone in BONES for kind in ("vel", "angvel") for axis in "xyz"
)


class AnalyticController(Controller):
    """The thesis's deadbeat controller: the velocity that closes the error in one step,
    times ``gain``: ``v = k e_p / dt``, ``w = k rotvec(q_target q^-1) / dt`` (shortest arc).
    Gain 1 reaches the target exactly in one step with fresh state; it has no margin for
    observation latency (1 step: undamped oscillation; 2 steps: divergence)."""

    def __init__(self, gain: float = 1.0) -> None:
        if not np.isfinite(gain) or gain <= 0:
            raise ValueError(f"gain must be positive, got {gain}")
        self.gain = float(gain)
        self.name = "analytic" if gain == 1.0 else f"analytic(gain={gain:g})"

    def command(self, obs: Observation, v_out: np.ndarray, w_out: np.ndarray) -> None:
        kernels.analytic_command(obs.qpos, obs.target_pos, obs.target_quat, self.gain, 1.0 / obs.dt, v_out, w_out)


class PlaybackController(Controller):
    """Replays commanded velocities from a table (the thesis's "via file" mode): row ``t``
    is the command of control step ``t``, ``(T, 16, 6)`` = per bone ``[v xyz, w xyz]``."""

    def __init__(self, commands: np.ndarray, source: str = "<array>") -> None:
        commands = np.asarray(commands, dtype=np.float64)
        if commands.ndim == 2 and commands.shape[1] == 96:
            commands = commands.reshape(-1, 16, 6)
        if commands.ndim != 3 or commands.shape[1:] != (16, 6) or len(commands) == 0:
            raise ValueError(f"{source}: commands must have shape (T, 16, 6) or (T, 96), got {commands.shape}")
        bad = ~np.isfinite(commands).reshape(len(commands), -1).all(axis=1)
        if bad.any():
            raise ValueError(f"{source}: non-finite command at step {int(np.argmax(bad))}")
        self.commands = np.ascontiguousarray(commands)
        self.name = f"playback:{source}"

    @classmethod
    def from_file(cls, path: str | Path) -> "PlaybackController":
        path = Path(path)
        return cls(read_commands(path), source=str(path))

    def max_steps(self) -> int | None:
        return len(self.commands)

    def command(self, obs: Observation, v_out: np.ndarray, w_out: np.ndarray) -> None:
        row = self.commands[obs.step]
        v_out[:] = row[:, :3]
        w_out[:] = row[:, 3:]


def write_commands(path: str | Path, commands: np.ndarray) -> None:
    """Write commands ``(T, 16, 6)`` as CSV: a header row, then per step the step index and
    96 values (:data:`COMMAND_COLUMNS`, 17 significant digits: float64 round-trips exactly).
    Written to a temporary file, then renamed."""
    from ..io import atomic_path

    commands = np.asarray(commands).reshape(len(commands), 96)
    table = np.column_stack([np.arange(len(commands)), commands])
    with atomic_path(path) as tmp:
        np.savetxt(tmp, table, delimiter=",", header="step," + ",".join(COMMAND_COLUMNS), comments="", fmt=["%d"] + ["%.17g"] * 96)


def read_commands(path: str | Path) -> np.ndarray:
    """Read commands ``(T, 16, 6)`` from CSV (header row; first column the step, then 96
    values) or ``.npy`` (``(T, 16, 6)`` or ``(T, 96)``, no pickles)."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a folder: name a commands file (CSV or .npy) in it, e.g. one `simulate --save-commands` wrote")
    if not path.is_file():
        raise FileNotFoundError(f"commands file not found: {path}")
    if path.suffix == ".npy":
        return np.load(path, allow_pickle=False)
    try:
        with path.open() as f:
            header = f.readline().strip().split(",")
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text (CSV) file; commands are CSV or .npy") from None
    if len(header) not in (96, 97):
        raise ValueError(f"{path}: expected 97 columns (step + 96 values) or 96, found {len(header)} in the header")
    try:
        table = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    if table.shape[1] != len(header):
        raise ValueError(f"{path}: rows have {table.shape[1]} values, the header has {len(header)}")
    if len(header) == 97:
        steps = table[:, 0]
        if not np.array_equal(steps, np.arange(len(steps))):
            first = int(np.argmax(steps != np.arange(len(steps))))
            raise ValueError(f"{path}: steps must run 0, 1, 2, ...; row {first + 1} has step {steps[first]:g}")
        table = table[:, 1:]
    return table.reshape(-1, 16, 6)
