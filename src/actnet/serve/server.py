"""The real-time inference server: many avatars (sessions) over many WebSocket connections,
batched into ONNX Runtime calls.

- Each connection starts with HELLO → WELCOME; then messages of STATE frames (one or more
  per message). Every STATE goes into its session's window (the server keeps the last
  ``seq_length`` rows per session, edge-padded like training and the in-process controller)
  and the window joins its connection's queue of pending STATEs. A large message is read in
  chunks of :data:`CHUNK_FRAMES` frames, giving the event loop back in between, so decoding
  one client's burst does not hold up the others.
- A batcher task assembles each batch round-robin over the connections with pending STATEs
  (each gets an equal share; what one leaves unused goes to the others; the next batch starts
  with the next connection) and caps it by a latency budget: ``batch_budget_ms`` divided by
  the measured inference time per row (an exponential moving average), clamped to
  [``min_batch``, ``max_batch``] rows. So one client's burst is served a share at a time and
  cannot delay another client's step by more than about two budgets. Each batch is one
  ``predict`` in a thread pool (the event loop never blocks on inference; AllForOne bundles
  fold the bones into the batch inside the graph); each STATE is answered by an ACTION of the
  same session and step, one message per connection per batch.
- A STATE whose step is not newer than the last one accepted for its session is dropped
  (counted: ``dropped`` in /stats), as in the thesis.
- Broken input gets an ERROR frame; fatal ones close the connection (see protocol.ErrorCode).
  Pending work is bounded per connection in STATEs and bytes (``max_pending``,
  ``max_pending_bytes``: beyond them a STATE gets OVERLOADED). A client that does not read its
  replies (its outbox passes ``outbox`` messages or ``max_outbox_bytes``) is disconnected
  and counted (``stalled_disconnects``, ``stalled_bytes``). Nothing a client sends affects
  other sessions; sessions die with their connection, and when a connection closes the
  server hands freed heap memory back to the OS (glibc ``malloc_trim``; a no-op elsewhere).
- ``GET /health`` and ``GET /stats`` are served on the same port (JSON).

Options (:class:`ServerOptions`; defaults in brackets): ``host`` [127.0.0.1], ``port``
[8770], ``token`` [none], ``threads`` ONNX Runtime intra-op threads [1], ``max_sessions``
per connection [1024], ``max_pending`` unanswered STATEs per connection [4096],
``max_pending_bytes`` their input windows per connection [16 MiB], ``max_message_bytes``
[1 MiB], ``outbox`` reply messages queued per connection [1024], ``max_outbox_bytes`` reply
bytes queued per connection [4 MiB], ``max_queue`` incoming messages buffered per connection
by the WebSocket layer [4], ``hello_timeout`` s [10], ``ping_interval`` / ``ping_timeout`` s
[20 / 20], ``batch_budget_ms`` inference time per batch, ms [10], ``min_batch`` / ``max_batch``
rows per batch [16 / 8192], ``deadline_ms`` how long after its arrival a STATE's answer is
still useful [two of the bundle's control steps, 40 ms at 50 Hz; 0: never shed].

Overload: when a batch is taken, a STATE whose answer would come back after its deadline (it
waited, and this batch's inference takes the measured time) is not inferred: it gets an
EXPIRED ERROR (non-fatal), so the server spends its time on the STATEs it can still answer in
time, and the queues empty as soon as the load drops.
"""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import gc
import hmac
import json
import logging
import os
import signal
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Response

from .. import __version__
from ..nn.bundle import Bundle
from ..nn.policy_bundle import PolicyBundle, first_difference
from ..nn.windows import History
from . import protocol as P
from .convert import FRAMES, FrameConverter
from .model import ServedModel, served_model

log = logging.getLogger("actnet.serve")


@dataclass
class ServerOptions:
    """Server settings (see the module docstring for what each bounds)."""

    host: str = "127.0.0.1"
    port: int = 8770
    token: str | None = None
    threads: int = 1  # ONNX Runtime intra-op threads
    max_sessions: int = 1024  # per connection
    max_pending: int = 4096  # unanswered STATEs per connection (more: OVERLOADED)
    max_pending_bytes: int = 16 << 20  # bytes of their input windows per connection (more: OVERLOADED)
    max_message_bytes: int = P.MAX_MESSAGE_BYTES
    outbox: int = 1024  # reply messages queued per connection before it counts as stalled
    max_outbox_bytes: int = 4 << 20  # reply bytes queued per connection before it counts as stalled
    max_queue: int = 4  # incoming messages the WebSocket layer buffers per connection
    hello_timeout: float = 10.0  # s
    ping_interval: float | None = 20.0  # s
    ping_timeout: float | None = 20.0  # s
    batch_budget_ms: float = 10.0  # inference time per batch, ms (turned into a row cap)
    min_batch: int = 16  # rows per batch, at least (when the budget allows fewer)
    max_batch: int = 8192  # rows per ONNX call, at most
    deadline_ms: float | None = None  # a STATE's answer is due this long after it arrived (None: DEADLINE_STEPS control steps; 0: never shed)
    reuse_port: bool = False  # bind with SO_REUSEPORT: several worker processes share the port (serve/workers.py)

    def __post_init__(self) -> None:
        if not self.batch_budget_ms > 0:
            raise ValueError(f"batch_budget_ms must be > 0, got {self.batch_budget_ms}")
        if self.deadline_ms is not None and not self.deadline_ms >= 0:
            raise ValueError(f"deadline_ms must be >= 0, got {self.deadline_ms}")
        if not 1 <= self.min_batch <= self.max_batch:
            raise ValueError(f"need 1 <= min_batch <= max_batch, got {self.min_batch} and {self.max_batch}")
        for name in ("max_pending", "max_pending_bytes", "outbox", "max_outbox_bytes", "max_queue"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


#: A STATE's answer is useful for this many control steps after the STATE arrived (the
#: default ``deadline_ms``): a client one step late can still use it, one later cannot.
DEADLINE_STEPS = 2
#: A batch whose inference should take at most this long (s, at the measured cost) runs on
#: the event loop itself: handing it to the inference thread and back costs more than that.
INLINE_INFERENCE_S = 0.5e-3
#: Frames of one message decoded before the connection gives the event loop back.
CHUNK_FRAMES = 64
#: Weight of the newest batch in the moving average of inference time per row.
PER_ROW_EMA = 0.2
#: Seconds after a connection closes before freed heap memory is handed back to the OS (its
#: last batch and the WebSocket layer's buffers are released by then).
TRIM_DELAY = 0.25


def _malloc_trim() -> Callable[[], object]:
    """glibc's ``malloc_trim(0)``, which gives freed heap memory back to the OS (glibc keeps
    it otherwise); a no-op where the C library has none (musl, macOS, Windows)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError, TypeError):
        return lambda: None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return lambda: trim(0)


class _Session:
    __slots__ = ("id", "history", "last_step")

    def __init__(self, sid: int, seq: int, width: int) -> None:
        self.id = sid
        self.history = History(seq, width)
        self.last_step = -1


class _Conn:
    """One connection: its sessions, its queue of pending STATEs ``(session, step, window,
    t_received)`` waiting for a batch, and its outbox of reply messages; ``pending`` and
    ``pending_bytes`` count STATEs not yet answered (queued or in a running batch)."""

    def __init__(self, ws: ServerConnection, outbox: int) -> None:
        self.ws = ws
        self.sessions: dict[int, _Session] = {}
        self.converter: FrameConverter | None = None
        self.version = P.VERSIONS[0]  # the protocol version of its HELLO (the oldest until then: any client reads it)
        self.queue: deque = deque()
        self.scheduled = False  # in the server's round-robin of connections with queued STATEs
        self.pending = 0
        self.pending_bytes = 0
        self.outbox: asyncio.Queue = asyncio.Queue(maxsize=outbox)
        self.outbox_bytes = 0  # queued, or handed to the WebSocket layer and not yet written
        self.closed = False


class Stats:
    def __init__(self) -> None:
        self.started = time.time()
        self.connections_total = 0
        self.frames = 0  # STATE frames received
        self.actions = 0
        self.dropped = 0  # stale steps
        self.errors: dict[str, int] = {}
        self.batches = 0
        self.batch_rows = 0
        self.stalled = 0
        self.stalled_bytes = 0  # reply bytes thrown away with stalled clients
        self.largest_batch = 0
        self.latency = deque(maxlen=20000)  # s, receive → reply queued
        self.inference = deque(maxlen=5000)  # s per ONNX call

    def error(self, code: P.ErrorCode) -> None:
        self.errors[code.name] = self.errors.get(code.name, 0) + 1


def _pct(values, qs=(50, 90, 99, 99.9)) -> dict:
    if not values:
        return {f"p{q:g}": None for q in qs} | {"n": 0}
    a = np.asarray(values) * 1e3
    return {f"p{q:g}": round(float(np.percentile(a, q)), 4) for q in qs} | {"max": round(float(a.max()), 4), "n": len(a)}


class InferenceServer:
    """The server; ``await start()`` / ``await stop()``, or :func:`serve_forever`."""

    def __init__(self, bundle: Bundle | PolicyBundle | ServedModel | str | Path, options: ServerOptions = ServerOptions()) -> None:
        self.model = served_model(bundle, options.threads)
        self.bundle = self.model.bundle
        self.options = options
        self.width = self.model.num_inputs
        self.seq = self.model.seq_length
        self.window_bytes = self.seq * self.width * 4  # one pending STATE's input window
        self.sha256 = self.model.sha256
        self.layouts = self.model.layouts()  # what protocol 2 declares, built once (read at every HELLO)
        self.stats = Stats()
        self.conns: set[_Conn] = set()
        self._ready: deque[_Conn] = deque()  # connections with queued STATEs, next to serve first
        self._wake: asyncio.Event | None = None
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="actnet-infer")
        self._server = None
        self._batcher: asyncio.Task | None = None
        self._trim = _malloc_trim()
        self._trim_at: asyncio.TimerHandle | None = None
        self.port: int | None = None
        # s: a call's fixed cost, and the moving average of the cost of each further row
        self._per_call, self._per_row = self._measure_call_cost()
        deadline_ms = DEADLINE_STEPS * self.model.dt * 1e3 if options.deadline_ms is None else options.deadline_ms
        self.deadline = deadline_ms * 1e-3 if deadline_ms > 0 else None  # s, or never shed

    def _measure_call_cost(self) -> tuple[float, float]:
        """Inference cost as ``fixed + rows x per_row`` (s), from the fastest of a few calls of
        1 and of 64 rows after a warm-up: ONNX Runtime's fixed cost per call is several
        times a row's, so time / rows of a small batch would overstate a row's cost."""
        x = np.zeros((64, self.seq, self.width), np.float32)
        self.model.predict(x[:1])  # warm up
        times = {}
        for n in (1, 64):
            samples = []
            for _ in range(3):
                t0 = time.perf_counter()
                self.model.predict(x[:n])
                samples.append(time.perf_counter() - t0)
            times[n] = min(samples)
        per_row = max((times[64] - times[1]) / 63, 1e-9)
        return max(times[1] - per_row, 0.0), per_row

    def row_cap(self) -> int:
        """Rows the next batch may take: what fits in ``batch_budget_ms`` after the fixed cost
        of a call, at the measured cost per row, clamped to [``min_batch``, ``max_batch``];
        and never more than a batch that ends within the deadline (at least one row), so a
        slow model's batches stay small enough to answer in time."""
        o = self.options
        cap = max(o.min_batch, min(o.max_batch, int((o.batch_budget_ms * 1e-3 - self._per_call) / self._per_row)))
        if self.deadline is not None:
            cap = max(1, min(cap, int((self.deadline - self._per_call) / self._per_row)))
        return cap

    # -- lifecycle ------------------------------------------------------------------------------

    async def start(self) -> "InferenceServer":
        """Start batching and listen on ``options.host:port`` (``self.port``: the port bound)."""
        o = self.options
        self.start_batching()
        self._server = await serve(
            self.handle, o.host, o.port, process_request=self._http, compression=None,
            max_size=4 * o.max_message_bytes, max_queue=o.max_queue, ping_interval=o.ping_interval,
            ping_timeout=o.ping_timeout, close_timeout=2, logger=log, reuse_port=o.reuse_port,
        )  # fmt: skip
        self.port = self._server.sockets[0].getsockname()[1]
        return self

    def start_batching(self) -> None:
        """Start the batcher on the running event loop (idempotent). :meth:`start` calls it;
        a host that brings its own WebSocket connections (:mod:`actnet.serve.ray_app`) calls
        it and then :meth:`handle` per connection."""
        if self._batcher is None:
            self._wake = asyncio.Event()
            self._batcher = asyncio.create_task(self._batch_loop())

    @property
    def batcher_failed(self) -> bool:
        """Whether the batcher started and then stopped (nothing would be answered)."""
        return self._batcher is not None and self._batcher.done()

    def batcher_error(self) -> BaseException | None:
        """What stopped the batcher (None while it runs, or if it was cancelled)."""
        if not self.batcher_failed or self._batcher.cancelled():
            return None
        return self._batcher.exception()

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
        if self._batcher is not None:
            self._batcher.cancel()
            try:
                await self._batcher
            except asyncio.CancelledError:
                pass
        if self._trim_at is not None:
            self._trim_at.cancel()
        self._pool.shutdown(wait=True)

    def welcome(self, frame: str, version: int = P.VERSION) -> dict:
        """The WELCOME of a session in ``frame`` speaking protocol ``version`` (2 adds the
        body and the observation and action layouts)."""
        o = self.options
        fields = self.model.welcome_fields()
        welcome = {"protocol": version, "server": f"actnet {__version__}", "bundle": fields.pop("bundle"), "features": fields.pop("features"), "frame": frame,
                   "bones": fields.pop("bones"), "dt": self.model.dt, **fields,
                   "max_sessions": o.max_sessions, "max_pending": o.max_pending, "max_message_bytes": o.max_message_bytes, "worker": os.getpid()}  # fmt: skip
        return welcome | self.layouts if version >= 2 else welcome

    # -- HTTP ------------------------------------------------------------------------------------

    def _http(self, connection, request):
        path = request.path.split("?", 1)[0]
        if path == "/health":
            body = self.health_dict()
        elif path == "/stats":
            body = self.stats_dict()
        else:
            return None
        data = json.dumps(body).encode()
        headers = Headers([("Content-Type", "application/json"), ("Content-Length", str(len(data))), ("Connection", "close")])
        return Response(200, "OK", headers, data)

    def health_dict(self) -> dict:
        """``GET /health``: the bundle served, uptime (s) and this worker's process id."""
        return {"status": "ok", "bundle": self.model.name, "sha256": self.sha256, "uptime_s": round(time.time() - self.stats.started, 3), "worker": os.getpid()}

    def stats_dict(self) -> dict:
        s = self.stats
        return {
            "uptime_s": round(time.time() - s.started, 3),
            "connections": len(self.conns),
            "connections_total": s.connections_total,
            "sessions": sum(len(c.sessions) for c in self.conns),
            "frames": s.frames,
            "actions": s.actions,
            "dropped": s.dropped,
            "errors": dict(s.errors),
            "errors_total": sum(s.errors.values()),
            "stalled_disconnects": s.stalled,
            "stalled_bytes": s.stalled_bytes,
            "pending": sum(c.pending for c in self.conns),
            "pending_bytes": sum(c.pending_bytes for c in self.conns),
            "outbox_bytes": sum(c.outbox_bytes for c in self.conns),
            "batches": s.batches,
            "mean_batch": round(s.batch_rows / s.batches, 3) if s.batches else None,
            "largest_batch": s.largest_batch,
            "row_cap": self.row_cap(),
            "deadline_ms": None if self.deadline is None else round(self.deadline * 1e3, 3),
            "expired": s.errors.get(P.ErrorCode.EXPIRED.name, 0),
            "inference_per_call_ms": round(self._per_call * 1e3, 5),
            "inference_per_row_ms": round(self._per_row * 1e3, 5),
            "latency_ms": _pct(list(s.latency)),
            "inference_ms": _pct(list(s.inference)),
        }

    # -- connections -----------------------------------------------------------------------------

    async def handle(self, ws: ServerConnection) -> None:
        """Serve one WebSocket connection until it closes: a ``websockets`` server connection,
        or anything with its ``recv``, ``send``, ``close`` and async iteration that raises
        ``ConnectionClosed`` when the peer is gone, and ``abort()`` to drop a client that does
        not read (:class:`actnet.serve.ray_app.StarletteConnection`)."""
        conn = _Conn(ws, self.options.outbox)
        self.conns.add(conn)
        self.stats.connections_total += 1
        writer = asyncio.create_task(self._writer(conn))
        try:
            try:
                first = await asyncio.wait_for(ws.recv(), self.options.hello_timeout)
            except asyncio.TimeoutError:
                raise P.ProtocolError(P.ErrorCode.HELLO_TIMEOUT, f"no HELLO within {self.options.hello_timeout:g} s") from None
            await self._frames(conn, self._hello(conn, first), time.perf_counter())
            async for message in ws:
                await self._on_message(conn, message)
        except P.ProtocolError as exc:
            await self._fatal(conn, exc)
        except ConnectionClosed:
            pass
        except Exception:  # never let one connection take the server down
            log.exception("connection handler failed")
            await self._fatal(conn, P.ProtocolError(P.ErrorCode.INTERNAL, "internal error"))
        finally:
            self._release(conn)
            writer.cancel()

    def _release(self, conn: _Conn) -> None:
        """Forget a connection that closed or was dropped (idempotent): its sessions, queued
        STATEs and queued replies; then schedule handing freed heap memory back to the OS."""
        conn.closed = True
        self.conns.discard(conn)
        conn.sessions.clear()
        if conn.scheduled:
            self._ready.remove(conn)
            conn.scheduled = False
        conn.queue.clear()
        while not conn.outbox.empty():
            conn.outbox.get_nowait()
        if self._trim_at is None:
            self._trim_at = asyncio.get_running_loop().call_later(TRIM_DELAY, self._trim_now)

    def _trim_now(self) -> None:
        self._trim_at = None
        self._trim()

    async def _fatal(self, conn: _Conn, exc: P.ProtocolError) -> None:
        """Send the ERROR of a fatal error and close. Messages still arriving are read and
        discarded meanwhile: the WebSocket layer stops reading once ``max_queue`` messages
        wait, and would then miss the client's close frame (a close_timeout wait)."""
        self.stats.error(exc.code)
        close = {P.ErrorCode.TOO_LARGE: P.CLOSE_TOO_BIG, P.ErrorCode.UNAUTHORIZED: P.CLOSE_POLICY}.get(exc.code, P.CLOSE_PROTOCOL)
        discard = asyncio.create_task(_discard_incoming(conn.ws))
        try:
            await asyncio.wait_for(conn.ws.send(P.encode_error(exc.session, exc.step, exc.code, exc.message, conn.version)), 1.0)
            await asyncio.wait_for(conn.ws.close(close, exc.code.name), 3.0)
        except (ConnectionClosed, asyncio.TimeoutError, OSError):
            pass
        finally:
            discard.cancel()

    async def _writer(self, conn: _Conn) -> None:
        try:
            while True:
                msg = await conn.outbox.get()
                await conn.ws.send(msg)
                conn.outbox_bytes -= len(msg)
        except (ConnectionClosed, OSError):
            pass

    def _send(self, conn: _Conn, message: bytes) -> None:
        """Queue a reply message. A client whose outbox is full (``outbox`` messages, or
        ``max_outbox_bytes`` with something already queued) does not read: drop it."""
        if conn.closed:
            return
        over = conn.outbox_bytes > 0 and conn.outbox_bytes + len(message) > self.options.max_outbox_bytes
        if over or conn.outbox.full():
            self._drop_stalled(conn, len(message))
            return
        conn.outbox.put_nowait(message)
        conn.outbox_bytes += len(message)

    def _drop_stalled(self, conn: _Conn, unsent: int) -> None:
        """Disconnect a client that does not read (protect everyone else); count it and the
        ``unsent`` + queued reply bytes thrown away."""
        self.stats.stalled += 1
        self.stats.stalled_bytes += conn.outbox_bytes + unsent
        abort = getattr(conn.ws, "abort", None)
        if abort is not None:
            abort()
        elif conn.ws.transport is not None:
            conn.ws.transport.abort()
        self._release(conn)

    def _rejection(self, conn: _Conn, exc: P.ProtocolError) -> bytes:
        """The ERROR frame of a rejected (non-fatal) frame, counted."""
        self.stats.error(exc.code)
        return P.encode_error(exc.session, exc.step, exc.code, exc.message, conn.version)

    def _hello(self, conn: _Conn, message) -> list[P.Frame]:
        """Check the first message's HELLO and answer WELCOME; returns the frames after it."""
        if isinstance(message, str):
            raise P.ProtocolError(P.ErrorCode.TEXT_MESSAGE, "text messages are not part of the protocol; send binary")
        if len(message) > self.options.max_message_bytes:
            raise P.ProtocolError(P.ErrorCode.TOO_LARGE, f"message of {len(message)} bytes, limit {self.options.max_message_bytes}")
        frames = P.split_frames(message)
        if frames[0].type != P.FrameType.HELLO:
            if frames[0].type in (P.FrameType.STATE, P.FrameType.RESET):
                raise P.ProtocolError(P.ErrorCode.NOT_READY, "send HELLO first")
            raise P.ProtocolError(P.ErrorCode.UNKNOWN_TYPE, f"frame type {frames[0].type} is not a client frame")
        conn.version = frames[0].version
        frame = self._check_hello(P.decode_json(frames[0].payload), conn.version)
        conn.converter = self.model.converter(frame)
        self._send(conn, P.encode_welcome(self.welcome(frame, conn.version), conn.version))
        return frames[1:]

    def _check_hello(self, hello: dict, version: int) -> str:
        """Check a HELLO's fields (a field of the wrong type: BAD_HELLO; a well-formed one that
        this server cannot honour: its own code), sent in protocol ``version`` (its header's);
        returns the session frame."""
        declared = _hello_field(hello, "protocol", int, "an integer")
        if declared is not None and declared != version:
            raise P.ProtocolError(P.ErrorCode.BAD_VERSION, f"HELLO says protocol {declared!r} in a version-{version} frame (this server speaks {', '.join(map(str, P.VERSIONS))})")
        got = _hello_field(hello, "token", str, "a string")
        token = self.options.token
        if token is not None and (got is None or not hmac.compare_digest(got.encode("utf-8", "surrogatepass"), token.encode("utf-8", "surrogatepass"))):
            raise P.ProtocolError(P.ErrorCode.UNAUTHORIZED, "token missing" if got is None else "token wrong")
        if version not in self.model.protocols:
            raise P.ProtocolError(P.ErrorCode.BAD_VERSION, f"this server runs a {self.model.body_kind}-body bundle, served in protocol {' or '.join(map(str, self.model.protocols))}, not {version}")
        frame = _hello_field(hello, "frame", str, f"one of {list(FRAMES)}")
        if frame is not None and frame not in FRAMES:
            raise P.ProtocolError(P.ErrorCode.BAD_HELLO, f"frame must be one of {list(FRAMES)}, got {frame!r:.80}")
        want = _hello_field(hello, "bundle", str, "a string: a sha256 (or its first 8+ hex digits) or a bundle name")
        if want == "":
            raise P.ProtocolError(P.ErrorCode.BAD_HELLO, "bundle must be a sha256 (or its first 8+ hex digits) or a bundle name, got ''")
        if want is not None and not (want == self.model.name or (len(want) >= 8 and self.sha256.startswith(want.lower()))):
            raise P.ProtocolError(P.ErrorCode.BUNDLE_MISMATCH, f"this server runs bundle {self.model.name} ({self.sha256[:12]}), not {want!r:.80}")
        feats = _hello_field(hello, "features", (str, dict), "a feature-set name (string) or a feature-spec object")
        if feats is not None and not self.model.features_match(feats):
            reads = self.model.welcome_fields()["features"] or f"a {self.model.body_kind}-body observation, no feature set"
            raise P.ProtocolError(P.ErrorCode.FEATURES_MISMATCH, f"this bundle reads {reads}, not {feats!r:.200}")
        if version >= 2:
            check_layouts(hello, self.layouts)
        if (frame or "world") not in self.model.frames:
            raise P.ProtocolError(P.ErrorCode.LAYOUT_MISMATCH, f"a {self.model.body_kind}-body bundle is served in frame {' or '.join(self.model.frames)}, not {frame!r}")
        return frame or "world"

    async def _on_message(self, conn: _Conn, message) -> None:
        now = time.perf_counter()
        if isinstance(message, str):
            raise P.ProtocolError(P.ErrorCode.TEXT_MESSAGE, "text messages are not part of the protocol; send binary")
        if len(message) > self.options.max_message_bytes:
            raise P.ProtocolError(P.ErrorCode.TOO_LARGE, f"message of {len(message)} bytes, limit {self.options.max_message_bytes}")
        await self._frames(conn, P.split_frames(message), now)

    async def _frames(self, conn: _Conn, frames: list[P.Frame], now: float) -> None:
        """Handle a message's frames in order, :data:`CHUNK_FRAMES` at a time, giving the event
        loop back between chunks (other connections and the batcher run meanwhile)."""
        for start in range(0, len(frames), CHUNK_FRAMES):
            if start:
                await asyncio.sleep(0)
            if conn.closed:  # dropped meanwhile
                return
            self._chunk(conn, frames[start : start + CHUNK_FRAMES], now)

    def _chunk(self, conn: _Conn, frames: list[P.Frame], now: float) -> None:
        """Handle frames; the ERRORs of rejected ones go out in one message."""
        errors: list[bytes] = []
        queued = False
        try:
            for f in frames:
                if f.version != conn.version:
                    raise P.ProtocolError(P.ErrorCode.BAD_VERSION, f"a version-{f.version} frame on a version-{conn.version} connection")
                if f.type == P.FrameType.STATE:
                    self.stats.frames += 1
                    try:
                        queued |= self._state(conn, f.payload, now)
                    except P.ProtocolError as exc:
                        errors.append(self._rejection(conn, exc))
                elif f.type == P.FrameType.RESET:
                    try:
                        self._reset(conn, f.payload)
                    except P.ProtocolError as exc:
                        errors.append(self._rejection(conn, exc))
                elif f.type == P.FrameType.HELLO:
                    raise P.ProtocolError(P.ErrorCode.BAD_HELLO, "HELLO sent twice")
                else:
                    raise P.ProtocolError(P.ErrorCode.UNKNOWN_TYPE, f"frame type {f.type} is not a client frame")
        finally:
            if errors:
                self._send(conn, b"".join(errors))
            if queued:
                self._wake.set()

    def _reset(self, conn: _Conn, payload: bytes) -> None:
        sid = P.decode_reset(payload)
        if sid == P.NO_SESSION:
            raise P.ProtocolError(P.ErrorCode.BAD_SESSION, f"session {P.NO_SESSION:#x} is reserved (connection-level errors)", sid)
        conn.sessions.pop(sid, None)

    def _state(self, conn: _Conn, payload: bytes, now: float) -> bool:
        """Take one STATE into its session's window and its connection's queue; False if it
        was stale (dropped). Raises the ProtocolError of a rejected frame."""
        o = self.options
        sid, step, row = P.decode_vector(payload, self.width)
        if sid == P.NO_SESSION:
            raise P.ProtocolError(P.ErrorCode.BAD_SESSION, f"session {P.NO_SESSION:#x} is reserved (connection-level errors)", sid, step)
        if not np.isfinite(row).all():
            raise P.ProtocolError(P.ErrorCode.NON_FINITE, "NaN or Inf in the features", sid, step)
        sess = conn.sessions.get(sid)
        if sess is None:
            if len(conn.sessions) >= o.max_sessions:
                raise P.ProtocolError(P.ErrorCode.SESSION_LIMIT, f"at most {o.max_sessions} sessions per connection", sid, step)
            sess = conn.sessions[sid] = _Session(sid, self.seq, self.width)
        if step <= sess.last_step:
            self.stats.dropped += 1
            return False
        if conn.pending >= o.max_pending or conn.pending_bytes + self.window_bytes > o.max_pending_bytes:
            raise P.ProtocolError(P.ErrorCode.OVERLOADED, f"more than {o.max_pending} unanswered STATEs or {o.max_pending_bytes} bytes of their windows on this connection", sid, step)
        sess.last_step = step
        window = sess.history.push(conn.converter.features_in(row)).copy()
        conn.queue.append((sid, step, window, now))
        conn.pending += 1
        conn.pending_bytes += self.window_bytes
        if not conn.scheduled:
            conn.scheduled = True
            self._ready.append(conn)
        return True

    # -- batching --------------------------------------------------------------------------------

    async def _batch_loop(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            await self._wake.wait()
            self._wake.clear()
            await asyncio.sleep(0)  # let frames that arrived in this loop turn join the batch
            while self._ready:
                cap = self.row_cap()
                batch = self._take_batch(cap)
                batch = self._shed_expired(batch)
                if batch:
                    await self._run_batch(loop, batch, full=len(batch) == cap)

    def _take_batch(self, cap: int) -> list:
        """Up to ``cap`` queued STATEs ``(conn, session, step, window, t_received)``,
        round-robin over the connections that have some: each gets an equal share of what is
        left, what one cannot use goes to the others; a connection still holding STATEs goes to
        the back, so the next batch starts with the next one."""
        batch: list = []
        while self._ready and len(batch) < cap:
            share = max(1, (cap - len(batch)) // len(self._ready))
            for _ in range(len(self._ready)):
                conn = self._ready.popleft()
                for _ in range(min(share, len(conn.queue), cap - len(batch))):
                    batch.append((conn, *conn.queue.popleft()))
                if conn.queue:
                    self._ready.append(conn)
                else:
                    conn.scheduled = False
                if len(batch) >= cap:
                    break
        return batch

    def _shed_expired(self, batch: list) -> list:
        """The STATEs of ``batch`` whose answer can still arrive before their deadline (the
        inference of this batch, at the measured cost, ends before it); the others get an
        EXPIRED ERROR now, one message per connection, so an overloaded server answers what it
        can in time instead of everything too late, and its queues drain at once when the load
        drops (/stats ``expired``)."""
        if self.deadline is None or not batch:
            return batch
        done = time.perf_counter() + self._per_call + self._per_row * len(batch)
        keep, out = [], {}
        for item in batch:
            conn, sid, step, _, t_recv = item
            if done - t_recv <= self.deadline:
                keep.append(item)
                continue
            conn.pending -= 1
            conn.pending_bytes -= self.window_bytes
            self.stats.error(P.ErrorCode.EXPIRED)
            if not conn.closed:
                out.setdefault(conn, []).append(P.encode_error(sid, step, P.ErrorCode.EXPIRED, f"not answerable within {self.deadline * 1e3:g} ms", conn.version))
        for conn, frames in out.items():
            self._send(conn, b"".join(frames))
        return keep

    async def _run_batch(self, loop, batch: list, full: bool) -> None:
        """Infer a batch and answer it. Only a ``full`` batch (as many rows as the cap allowed)
        updates the moving average of inference time per row, so the cap converges to the rows
        that fit the budget, the fixed cost per call included; a lone client's small batches
        carry more of that fixed cost per row and would shrink the cap for the next burst."""
        x = np.stack([b[3] for b in batch])
        t0 = time.perf_counter()
        try:
            if self._per_call + self._per_row * len(batch) <= INLINE_INFERENCE_S:
                y = self.model.predict(x)  # cheaper than the hand-off to the pool
            else:
                y = await loop.run_in_executor(self._pool, self.model.predict, x)
            failed = None
        except Exception as exc:  # noqa: BLE001 - reported to the clients
            y, failed = None, str(exc)[:200]
        elapsed = time.perf_counter() - t0
        if full and failed is None:
            self._per_row += PER_ROW_EMA * (max(elapsed - self._per_call, 1e-9) / len(batch) - self._per_row)
        self.stats.inference.append(elapsed)
        self.stats.batches += 1
        self.stats.batch_rows += len(batch)
        self.stats.largest_batch = max(self.stats.largest_batch, len(batch))
        out: dict[_Conn, list[bytes]] = {}
        done = time.perf_counter()
        for i, (conn, sid, step, _, t_recv) in enumerate(batch):
            conn.pending -= 1
            conn.pending_bytes -= self.window_bytes
            if conn.closed:
                continue
            if failed is not None:
                self.stats.error(P.ErrorCode.INTERNAL)
                frame = P.encode_error(sid, step, P.ErrorCode.INTERNAL, f"inference failed: {failed}", conn.version)
            else:
                frame = P.encode_action(sid, step, conn.converter.velocities_out(y[i]), conn.version)
                self.stats.actions += 1
                self.stats.latency.append(done - t_recv)
            out.setdefault(conn, []).append(frame)
        for conn, frames in out.items():
            self._send(conn, b"".join(frames))


async def _discard_incoming(ws: ServerConnection) -> None:
    """Read and drop messages until the connection closes."""
    try:
        async for _ in ws:
            pass
    except ConnectionClosed:
        pass


def _hello_field(hello: dict, name: str, types, what: str):
    """HELLO field ``name``, or None when absent or null; BAD_HELLO when of another type
    (a JSON ``true`` is not an integer)."""
    value = hello.get(name)
    if value is not None and (isinstance(value, bool) or not isinstance(value, types)):
        raise P.ProtocolError(P.ErrorCode.BAD_HELLO, f"{name} must be {what}, got {value!r:.80}")
    return value


def check_layouts(hello: dict, layouts: dict) -> None:
    """A protocol-2 HELLO's ``body`` (a kind, or an object whose every field must be the
    server's), ``observation`` and ``action`` (a list of column names, or an object whose
    every field must be the server's) against the served ``layouts``: a field of the wrong
    type is BAD_HELLO, one that differs LAYOUT_MISMATCH, naming where."""
    body = _hello_field(hello, "body", (str, dict), "a body kind (string) or an object of body fields")
    mine = layouts["body"]
    if isinstance(body, str) and body != mine["kind"]:
        raise P.ProtocolError(P.ErrorCode.LAYOUT_MISMATCH, f"this server drives the {mine['kind']} body, not {body!r:.80}")
    if isinstance(body, dict):
        _same_fields("body", body, mine)
    for key in ("observation", "action"):
        want = _hello_field(hello, key, (list, dict), "a list of column names or an object of layout fields")
        if isinstance(want, list):
            want = {"columns": want}
        if want is not None and key == "action":
            want = _check_action_kind(want, layouts["action"], mine["kind"])
        if want is not None and key == "observation":
            want = _check_column_sets(want, layouts["observation"])
        if want is not None:
            _same_fields(key, want, layouts[key])


def _check_action_kind(want: dict, mine: dict, body_kind: str) -> dict:
    """A HELLO's ``action`` object against the served action's ``kind``: its ``kinds`` (a list
    of the kinds the client applies) must hold it; a jointed client that declares neither
    ``kind`` nor ``kinds`` applies ``"pd"`` actions (protocol 2 before the ``servo`` kind), so
    another kind is LAYOUT_MISMATCH. Returns ``want`` without ``kinds``."""
    kinds = want.get("kinds")
    served = mine.get("kind")
    if kinds is not None:
        if not isinstance(kinds, list) or not all(isinstance(k, str) for k in kinds):
            raise P.ProtocolError(P.ErrorCode.BAD_HELLO, f"action.kinds must be a list of action kinds, got {kinds!r:.80}")
        if served not in kinds:
            raise P.ProtocolError(P.ErrorCode.LAYOUT_MISMATCH, f"action.kind: this server's is {served!r}, not one of {kinds!r:.200}")
        return {k: v for k, v in want.items() if k != "kinds"}
    if body_kind == "jointed" and "kind" not in want and served != "pd":
        raise P.ProtocolError(P.ErrorCode.LAYOUT_MISMATCH, f"action.kind: this server's actions are of kind {served!r}; a client that declares no action kind applies 'pd' actions (declare action.kind or action.kinds)")
    return want


def _check_column_sets(want: dict, mine: dict) -> dict:
    """A HELLO's ``observation`` object against the served observation's ``columns``: its
    ``column_sets`` (a list of the column lists the client can compute) must hold them.
    Returns ``want`` without ``column_sets``."""
    sets = want.get("column_sets")
    if sets is None:
        return want
    if not isinstance(sets, list) or not sets or not all(isinstance(c, list) and all(isinstance(n, str) for n in c) for c in sets):
        raise P.ProtocolError(P.ErrorCode.BAD_HELLO, f"observation.column_sets must be a non-empty list of lists of column names, got {sets!r:.80}")
    if mine.get("columns") not in sets:
        cols = mine.get("columns") or []
        raise P.ProtocolError(P.ErrorCode.LAYOUT_MISMATCH, f"observation.column_sets: this server's observation ({len(cols)} columns, the last {cols[-1] if cols else None!r:.80}) is none of the {len(sets)} the client computes ({', '.join(str(len(c)) for c in sets)} columns)")
    return {k: v for k, v in want.items() if k != "column_sets"}


def _same_fields(what: str, want: dict, mine: dict) -> None:
    """LAYOUT_MISMATCH naming the first field of ``want`` that is not ``mine`` (for columns,
    the first column that differs)."""
    for key, value in want.items():
        if mine.get(key) == value:
            continue
        if key == "columns" and isinstance(value, list) and isinstance(mine.get(key), list):
            cols = mine[key]
            at, theirs, ours = first_difference(value, cols)
            raise P.ProtocolError(P.ErrorCode.LAYOUT_MISMATCH, f"{what}.columns: {len(value)} columns, column {at} {theirs!r:.80}; this server's {what} has {len(cols)}, column {at} {ours!r:.80}")
        raise P.ProtocolError(P.ErrorCode.LAYOUT_MISMATCH, f"{what}.{key:.80}: this server's is {mine.get(key)!r:.200}, not {value!r:.200}")


def run_event_loop(main):
    """Run the coroutine ``main`` to completion and return its result, on uvloop when it is
    installed (its event loop costs a fraction of asyncio's per message: docs/RESULTS.md),
    else on asyncio's own."""
    try:
        import uvloop
    except ImportError:
        return asyncio.run(main)
    return uvloop.run(main)


async def serve_forever(bundle: str | Path, options: ServerOptions, ready=None) -> None:
    """Run until SIGINT or SIGTERM, then close every connection and return.

    The objects alive once the server has started (the bundle, ONNX Runtime, numpy, torch:
    ~200 000) are frozen out of the cyclic garbage collector (``gc.freeze``): a full
    collection would scan them all, ~170 ms with the event loop stopped, and the churn of a
    burst triggers such collections."""
    server = await InferenceServer(bundle, options).start()
    gc.collect()
    gc.freeze()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
        except (NotImplementedError, RuntimeError):  # pragma: no cover - not on the main thread
            pass
    if ready is not None:
        ready(server)
    await stop.wait()
    for sig in (signal.SIGINT, signal.SIGTERM):  # shutting down: a second signal changes nothing
        try:
            loop.remove_signal_handler(sig)
            signal.signal(sig, signal.SIG_IGN)
        except (NotImplementedError, RuntimeError, ValueError):  # pragma: no cover - not on the main thread
            pass
    await server.stop()


class ServerThread:
    """A server on its own event loop in a background thread (tests, benches, notebooks):
    ``with ServerThread(bundle, ServerOptions(port=0)) as s: url = s.url``."""

    def __init__(self, bundle: Bundle | str | Path, options: ServerOptions = ServerOptions(port=0), timeout: float = 30.0) -> None:
        import threading

        self.server = InferenceServer(bundle, options)
        self._loop = asyncio.new_event_loop()
        started = threading.Event()
        self._error: BaseException | None = None

        def run() -> None:
            asyncio.set_event_loop(self._loop)
            try:
                self._loop.run_until_complete(self.server.start())
            except BaseException as exc:  # noqa: BLE001 - re-raised in the caller
                self._error = exc
                started.set()
                return
            started.set()
            self._loop.run_forever()

        self._thread = threading.Thread(target=run, name="actnet-serve", daemon=True)
        self._thread.start()
        if not started.wait(timeout):
            raise TimeoutError("server did not start")
        if self._error is not None:
            raise self._error
        self.port = self.server.port
        self.url = f"ws://127.0.0.1:{self.port}"

    def call(self, fn, timeout: float = 10.0):
        """Run ``fn()`` on the server's loop thread and return its result."""
        import concurrent.futures

        fut: concurrent.futures.Future = concurrent.futures.Future()

        def go():
            try:
                fut.set_result(fn())
            except BaseException as exc:  # noqa: BLE001
                fut.set_exception(exc)

        self._loop.call_soon_threadsafe(go)
        return fut.result(timeout)

    def stats(self) -> dict:
        return self.call(self.server.stats_dict)

    def stop(self, timeout: float = 10.0) -> None:
        if not self._thread.is_alive():
            return
        asyncio.run_coroutine_threadsafe(self.server.stop(), self._loop).result(timeout)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout)

    def __enter__(self) -> "ServerThread":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
