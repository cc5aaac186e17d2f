"""Motion clips: the MotionClip container, built-in procedural clips, BVH / FBX / glTF import."""

from .clip import MotionClip, concatenate
from .retarget import load_bvh, load_motion

__all__ = ["MotionClip", "concatenate", "load_bvh", "load_motion"]
