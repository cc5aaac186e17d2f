"""The browser viewer: a local HTTP server for the page built from ``web/`` (three.js), the
rollout files it shows, and live runs streamed to it (``actnet view``, ``actnet simulate --view``)."""

from .server import DEFAULT_PORT, LiveChannel, ViewerServer, view

__all__ = ["DEFAULT_PORT", "LiveChannel", "ViewerServer", "view"]
