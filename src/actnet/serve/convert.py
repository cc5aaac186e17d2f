"""Frame conventions at the server's boundary: a ``frame: "unity"`` session sends features and
receives velocities in Unity's convention; the server converts with :mod:`actnet.unity`
(the only module that knows Unity's axes) and runs the model in actnet's frame.

Per bone, features of a unity session:

- ``err_pos`` xyz: Unity axes (x right, y up, z forward), metres (polar: ``C p``);
- ``err_rot`` xyz: for a ``thesis`` bundle the thesis's Unity Euler deltas in degrees —
  already Unity's quantity, passed through unchanged; for a ``rotvec`` bundle the rotation
  vector in Unity axes (axial: ``-C r``), radians;
- with velocities, ``cur_vel`` polar and ``cur_angvel`` axial in Unity axes.

Returned velocities: ``v`` in Unity axes (polar), ``ω`` as Unity angular velocity (axial).
For heading-frame bundles the same maps apply to the heading frame's axes; the client turns
the result back by its Hips yaw, as with a world-frame session.
"""

from __future__ import annotations

import numpy as np

from .. import unity
from ..data.features import FeatureSpec

FRAMES = ("world", "unity")


class FrameConverter:
    def __init__(self, spec: FeatureSpec, frame: str) -> None:
        if frame not in FRAMES:
            raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
        self.spec = spec
        self.frame = frame
        self.identity = frame == "world"
        self.kinds = [kind for _, kind in spec.vectors()]

    def features_in(self, row: np.ndarray) -> np.ndarray:
        """One client feature row ``(F,)`` → actnet's frame, float32."""
        return row if self.identity else self._map(row, {"polar": unity.position_from_unity, "axial": unity.axial_from_unity})

    def features_out(self, row: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`features_in` (what a unity client sends for an actnet-frame row)."""
        return row if self.identity else self._map(row, {"polar": unity.position_to_unity, "axial": unity.axial_to_unity})

    def _map(self, row: np.ndarray, convert: dict) -> np.ndarray:
        """Apply ``convert[kind]`` to each 3-vector of the row; Euler deltas pass unchanged."""
        per = np.asarray(row, dtype=np.float64).reshape(len(self.spec.bones), len(self.kinds), 3)
        out = np.empty_like(per)
        for i, kind in enumerate(self.kinds):
            out[:, i] = per[:, i] if kind == "euler" else convert[kind](per[:, i])
        return out.reshape(-1).astype(np.float32)

    def velocities_out(self, y: np.ndarray) -> np.ndarray:
        """Predicted velocities ``(..., 6·bones)`` in actnet's frame → the session's frame."""
        return y if self.identity else _map_velocities(y, unity.position_to_unity, unity.axial_to_unity)

    def velocities_in(self, y: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`velocities_out`."""
        return y if self.identity else _map_velocities(y, unity.position_from_unity, unity.axial_from_unity)


def _map_velocities(y: np.ndarray, linear, angular) -> np.ndarray:
    """``[v xyz, ω xyz]`` per bone of ``y (..., 6·bones)``: ``linear`` on v, ``angular`` on ω; float32."""
    per = np.asarray(y, dtype=np.float64).reshape(*y.shape[:-1], -1, 6)
    out = np.concatenate([linear(per[..., :3]), angular(per[..., 3:])], axis=-1)
    return out.reshape(y.shape).astype(np.float32)
