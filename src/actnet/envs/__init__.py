"""Gymnasium environments over actnet's bodies, registered on import:

- ``actnet/Track-v0``: the free body (the thesis's task): commanded velocities from the
  feature window (:mod:`actnet.envs.track`);
- ``actnet/JointedTrack-v0``: the jointed body tracks a clip under gravity by joint torques
  or PD targets (:mod:`actnet.envs.jointed_track`).
"""

from gymnasium.envs.registration import register

from .jointed_track import JointedTrackEnv
from .track import TrackEnv

register(id="actnet/Track-v0", entry_point="actnet.envs.track:TrackEnv")
register(id="actnet/JointedTrack-v0", entry_point="actnet.envs.jointed_track:JointedTrackEnv")

__all__ = ["JointedTrackEnv", "TrackEnv"]
