"""actnet: physically simulated humanoid avatars that follow motion."""

__version__ = "0.1.0"
