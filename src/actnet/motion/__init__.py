"""Motion clips: the MotionClip container, built-in procedural clips, BVH import."""

from .clip import MotionClip, concatenate
from .retarget import load_bvh

__all__ = ["MotionClip", "concatenate", "load_bvh"]
