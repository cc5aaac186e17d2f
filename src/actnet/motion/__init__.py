"""Motion clips: the MotionClip container, built-in procedural clips, BVH import."""

from .clip import MotionClip, concatenate

__all__ = ["MotionClip", "concatenate"]
