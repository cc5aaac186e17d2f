"""Real-time inference: the wire protocol (protocol.py, docs/PROTOCOL.md), the server
(server.py, ``actnet serve``) and the Python clients (client.py)."""

from .protocol import VERSION, ErrorCode, FrameType, ProtocolError

__all__ = ["VERSION", "ErrorCode", "FrameType", "ProtocolError"]
