"""The actnet wire protocol, versions 1 and 2 (docs/PROTOCOL.md is the reference; the golden
vectors in tests/data/protocol/ pin the bytes).

Every WebSocket message is binary and holds one or more *frames* back to back. A frame is a
12-byte header and a payload, all little-endian::

    offset size  field
    0      4     magic    b"ACTN"
    4      1     version  1 or 2 (one per connection: its HELLO's)
    5      1     type     FrameType
    6      2     flags    0 (reserved; must be 0)
    8      4     length   payload bytes that follow the header

Payloads:

- HELLO (client → server), WELCOME (server → client): UTF-8 JSON object (version 2 adds the
  body and the observation and action layouts; see docs/PROTOCOL.md).
- STATE (client → server): ``session u32, step u32, features f32[F]`` (version 2: the
  observation, ``f32[O]``).
- ACTION (server → client): ``session u32, step u32, velocities f32[L]`` (version 2: the
  action, ``f32[A]``).
- ERROR (server → client): ``session u32, step u32, code u16, reserved u16, message utf-8``
  (session ``0xFFFFFFFF`` for a connection-level error; that id is reserved, never a session).
- RESET (client → server): ``session u32``: forget the session's window and last step.

This module only encodes and decodes; the server's semantics live in server.py.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

MAGIC = b"ACTN"
#: The newest version (what actnet's own clients speak); every version in :data:`VERSIONS`
#: is served. Version 2 declares the body and the observation/action layouts in HELLO and
#: WELCOME; its frames are version 1's.
VERSION = 2
VERSIONS = (1, 2)
HEADER = struct.Struct("<4sBBHI")
HEADER_SIZE = HEADER.size  # 12
IDS = struct.Struct("<II")
ERROR_HEAD = struct.Struct("<IIHH")
NO_SESSION = 0xFFFFFFFF  # connection-level errors; a STATE or RESET with it is BAD_SESSION
MAX_U32 = 0xFFFFFFFF

#: Largest message the server reads (bytes); larger ones get ERROR TOO_LARGE and a close.
MAX_MESSAGE_BYTES = 1 << 20


class FrameType(IntEnum):
    HELLO = 1
    WELCOME = 2
    STATE = 3
    ACTION = 4
    ERROR = 5
    RESET = 6


class ErrorCode(IntEnum):
    """ERROR frame codes. ``fatal`` ones are followed by the server closing the connection."""

    BAD_MAGIC = 1  # fatal: the frame does not start with b"ACTN"
    BAD_VERSION = 2  # fatal: protocol version not supported
    UNKNOWN_TYPE = 3  # fatal: frame type unknown, or not one a client may send
    TRUNCATED = 4  # fatal: header incomplete or its length runs past the message end, or flags != 0
    BAD_LENGTH = 5  # the STATE/RESET payload has the wrong size for this bundle (frame rejected)
    NON_FINITE = 6  # NaN or Inf in the features (frame rejected)
    TOO_LARGE = 7  # fatal: message larger than max_message_bytes
    NOT_READY = 8  # fatal: a STATE or RESET before HELLO
    BAD_HELLO = 9  # fatal: HELLO not a JSON object, a field of the wrong type, an unsupported frame, or a second HELLO
    UNAUTHORIZED = 10  # fatal: token missing or wrong
    BUNDLE_MISMATCH = 11  # fatal: the client expects another bundle
    FEATURES_MISMATCH = 12  # fatal: the client expects another feature set
    SESSION_LIMIT = 13  # too many sessions on this connection (frame rejected)
    OVERLOADED = 14  # too many unanswered STATEs on this connection (flood; frame rejected)
    TEXT_MESSAGE = 15  # fatal: a WebSocket text message (the protocol is binary)
    INTERNAL = 16  # inference failed (frame rejected)
    HELLO_TIMEOUT = 17  # fatal: no HELLO within the server's hello timeout
    BAD_SESSION = 18  # a STATE or RESET for session 0xFFFFFFFF, the reserved id (frame rejected)
    EXPIRED = 19  # the STATE could not be answered before its deadline (overload; shed unanswered)
    LAYOUT_MISMATCH = 20  # fatal: the client expects another body, observation or action layout (version 2)

    @property
    def fatal(self) -> bool:
        return self in _FATAL


_FATAL = {
    ErrorCode.BAD_MAGIC, ErrorCode.BAD_VERSION, ErrorCode.UNKNOWN_TYPE, ErrorCode.TRUNCATED,
    ErrorCode.TOO_LARGE, ErrorCode.NOT_READY, ErrorCode.BAD_HELLO, ErrorCode.UNAUTHORIZED,
    ErrorCode.BUNDLE_MISMATCH, ErrorCode.FEATURES_MISMATCH, ErrorCode.TEXT_MESSAGE, ErrorCode.HELLO_TIMEOUT,
    ErrorCode.LAYOUT_MISMATCH,
}  # fmt: skip

#: WebSocket close codes the server uses after a fatal error.
CLOSE_PROTOCOL = 1002
CLOSE_POLICY = 1008
CLOSE_TOO_BIG = 1009


class ProtocolError(Exception):
    """A frame or message that cannot be decoded (or a rejected frame); carries the code."""

    def __init__(self, code: ErrorCode, message: str, session: int = NO_SESSION, step: int = 0) -> None:
        super().__init__(f"{code.name}: {message}")
        self.code = ErrorCode(code)
        self.message = message
        self.session = session
        self.step = step


@dataclass
class Frame:
    """One decoded frame: its type, raw payload bytes and header version."""

    type: int
    payload: bytes
    version: int = VERSION


@dataclass
class State:
    session: int
    step: int
    features: np.ndarray  # (F,) float32


@dataclass
class Action:
    session: int
    step: int
    velocities: np.ndarray  # (L,) float32: a free-body bundle's velocities, a policy's action

    @property
    def values(self) -> np.ndarray:
        """The ACTION's row, whatever the bundle (``velocities`` of a free-body bundle, the
        action of a policy bundle)."""
        return self.velocities


@dataclass
class Error:
    session: int
    step: int
    code: int
    message: str = ""

    @property
    def name(self) -> str:
        try:
            return ErrorCode(self.code).name
        except ValueError:
            return f"CODE_{self.code}"


@dataclass
class Hello:
    """A HELLO or WELCOME: the JSON object."""

    type: int
    data: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------
# Encoding


def header(frame_type: int, length: int, version: int = VERSION) -> bytes:
    """A frame header (``version``: the connection's protocol version)."""
    return HEADER.pack(MAGIC, version, int(frame_type), 0, length)


def encode_json(frame_type: int, data: dict, version: int = VERSION) -> bytes:
    """HELLO / WELCOME: compact JSON (``separators=(",", ":")``, key order kept, UTF-8)."""
    body = json.dumps(data, separators=(",", ":"), ensure_ascii=False, allow_nan=False).encode("utf-8")
    return header(frame_type, len(body), version) + body


def encode_hello(data: dict, version: int = VERSION) -> bytes:
    return encode_json(FrameType.HELLO, data, version)


def encode_welcome(data: dict, version: int = VERSION) -> bytes:
    return encode_json(FrameType.WELCOME, data, version)


def _vector_frame(frame_type: int, session: int, step: int, values, version: int) -> bytes:
    v = np.ascontiguousarray(values, dtype="<f4").reshape(-1)
    body = v.tobytes()
    return header(frame_type, IDS.size + len(body), version) + IDS.pack(session, step) + body


def encode_state(session: int, step: int, features, version: int = VERSION) -> bytes:
    return _vector_frame(FrameType.STATE, session, step, features, version)


def encode_action(session: int, step: int, velocities, version: int = VERSION) -> bytes:
    return _vector_frame(FrameType.ACTION, session, step, velocities, version)


def encode_error(session: int, step: int, code: int, message: str = "", version: int = VERSION) -> bytes:
    """ERROR frame; the message is cut to 1 024 bytes (what cannot be UTF-8, a lone surrogate
    echoed from a client's JSON, becomes ``?``)."""
    text = message.encode("utf-8", "replace")[:1024]
    return header(FrameType.ERROR, ERROR_HEAD.size + len(text), version) + ERROR_HEAD.pack(session, step, int(code), 0) + text


def encode_reset(session: int, version: int = VERSION) -> bytes:
    return header(FrameType.RESET, 4, version) + struct.pack("<I", session)


def encode_states(session_steps_features, version: int = VERSION) -> bytes:
    """Several STATE frames in one message: an iterable of ``(session, step, features)``."""
    return b"".join(encode_state(s, t, f, version) for s, t, f in session_steps_features)


# ---------------------------------------------------------------------------------------------
# Decoding


def split_frames(message: bytes) -> list[Frame]:
    """The frames of one message. Raises :class:`ProtocolError` (fatal codes) on a bad
    magic, version, flags or length; frame types are not checked here."""
    if isinstance(message, str):
        raise ProtocolError(ErrorCode.TEXT_MESSAGE, "text messages are not part of the protocol; send binary")
    buf = memoryview(message)
    frames: list[Frame] = []
    off, n = 0, len(buf)
    if n == 0:
        raise ProtocolError(ErrorCode.TRUNCATED, "empty message")
    while off < n:
        if n - off < HEADER_SIZE:
            raise ProtocolError(ErrorCode.TRUNCATED, f"{n - off} bytes left at offset {off}, a header has {HEADER_SIZE}")
        magic, version, ftype, flags, length = HEADER.unpack_from(buf, off)
        if magic != MAGIC:
            raise ProtocolError(ErrorCode.BAD_MAGIC, f"bad magic {bytes(magic)!r} at offset {off}")
        if version not in VERSIONS:
            raise ProtocolError(ErrorCode.BAD_VERSION, f"protocol version {version} not supported (this actnet speaks {', '.join(map(str, VERSIONS))})")
        if flags != 0:
            raise ProtocolError(ErrorCode.TRUNCATED, f"flags must be 0, got {flags}")
        off += HEADER_SIZE
        if length > n - off:
            raise ProtocolError(ErrorCode.TRUNCATED, f"frame length {length} runs past the message end ({n - off} bytes left)")
        frames.append(Frame(ftype, bytes(buf[off : off + length]), version))
        off += length
    return frames


def decode_vector(payload: bytes, width: int | None = None) -> tuple[int, int, np.ndarray]:
    """``(session, step, values f32)`` of a STATE or ACTION payload. With ``width``, a payload
    of another size raises BAD_LENGTH (carrying the session and step when readable)."""
    if len(payload) < IDS.size or (len(payload) - IDS.size) % 4:
        session, step = IDS.unpack_from(payload) if len(payload) >= IDS.size else (NO_SESSION, 0)
        raise ProtocolError(ErrorCode.BAD_LENGTH, f"payload of {len(payload)} bytes is not 8 + 4·n", session, step)
    session, step = IDS.unpack_from(payload)
    values = np.frombuffer(payload, dtype="<f4", offset=IDS.size)
    if width is not None and len(values) != width:
        raise ProtocolError(ErrorCode.BAD_LENGTH, f"{len(values)} values, this bundle takes {width} ({8 + 4 * width}-byte payload)", session, step)
    return session, step, values


def decode_reset(payload: bytes) -> int:
    if len(payload) != 4:
        raise ProtocolError(ErrorCode.BAD_LENGTH, f"RESET payload must be 4 bytes, got {len(payload)}")
    return struct.unpack("<I", payload)[0]


def decode_json(payload: bytes) -> dict:
    try:
        data = json.loads(payload.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ProtocolError(ErrorCode.BAD_HELLO, f"not UTF-8 JSON ({exc})") from None
    except RecursionError:
        raise ProtocolError(ErrorCode.BAD_HELLO, "JSON nested too deeply") from None
    if not isinstance(data, dict):
        raise ProtocolError(ErrorCode.BAD_HELLO, "must be a JSON object")
    return data


def decode_error(payload: bytes) -> Error:
    if len(payload) < ERROR_HEAD.size:
        raise ProtocolError(ErrorCode.BAD_LENGTH, f"ERROR payload of {len(payload)} bytes, at least {ERROR_HEAD.size}")
    session, step, code, _ = ERROR_HEAD.unpack_from(payload)
    return Error(session, step, code, payload[ERROR_HEAD.size :].decode("utf-8", errors="replace"))


def decode_message(message: bytes) -> list:
    """Every frame of a message as :class:`Hello` / :class:`State` / :class:`Action` /
    :class:`Error` / ``("reset", session)`` objects (what a client or a test reads)."""
    out: list = []
    for f in split_frames(message):
        if f.type in (FrameType.HELLO, FrameType.WELCOME):
            out.append(Hello(f.type, decode_json(f.payload)))
        elif f.type == FrameType.STATE:
            out.append(State(*decode_vector(f.payload)))
        elif f.type == FrameType.ACTION:
            out.append(Action(*decode_vector(f.payload)))
        elif f.type == FrameType.ERROR:
            out.append(decode_error(f.payload))
        elif f.type == FrameType.RESET:
            out.append(("reset", decode_reset(f.payload)))
        else:
            raise ProtocolError(ErrorCode.UNKNOWN_TYPE, f"unknown frame type {f.type}")
    return out
