"""The real-time inference server: many avatars (sessions) over many WebSocket connections,
batched into one ONNX Runtime call per tick.

- Each connection starts with HELLO → WELCOME; then messages of STATE frames (one or more
  per message). Every STATE goes into its session's window (the server keeps the last
  ``seq_length`` rows per session, edge-padded like training and the in-process controller)
  and the window joins the pending batch.
- A batcher task takes everything pending (all sessions, all connections: what arrived while
  the previous inference ran, plus this loop turn), runs one ``predict`` in a thread pool
  (the event loop never blocks on inference; AllForOne bundles fold the bones into the batch
  inside the graph) and answers each STATE with an ACTION of the same session and step, one
  message per connection per batch.
- A STATE whose step is not newer than the last one accepted for its session is dropped
  (counted: ``dropped`` in /stats), as in the thesis.
- Broken input gets an ERROR frame; fatal ones close the connection (see protocol.ErrorCode).
  A client that does not read its replies (its outbox fills) is disconnected. Nothing a client
  sends affects other sessions; sessions die with their connection.
- ``GET /health`` and ``GET /stats`` are served on the same port (JSON).
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import signal
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Response

from .. import __version__
from ..nn.bundle import Bundle, OnnxRunner, load_bundle
from ..sim.network import History
from . import protocol as P
from .convert import FRAMES, FrameConverter

log = logging.getLogger("actnet.serve")


@dataclass
class ServerOptions:
    host: str = "127.0.0.1"
    port: int = 8770
    token: str | None = None
    threads: int = 1  # ONNX Runtime intra-op threads
    max_sessions: int = 1024  # per connection
    max_pending: int = 4096  # unanswered STATEs per connection (more: OVERLOADED)
    max_message_bytes: int = P.MAX_MESSAGE_BYTES
    outbox: int = 1024  # reply messages queued per connection before it counts as stalled
    hello_timeout: float = 10.0
    ping_interval: float | None = 20.0
    ping_timeout: float | None = 20.0
    max_batch: int = 8192  # rows per ONNX call


class _Session:
    __slots__ = ("id", "history", "last_step")

    def __init__(self, sid: int, seq: int, width: int) -> None:
        self.id = sid
        self.history = History(seq, width)
        self.last_step = -1


class _Conn:
    def __init__(self, ws: ServerConnection, outbox: int) -> None:
        self.ws = ws
        self.sessions: dict[int, _Session] = {}
        self.converter: FrameConverter | None = None
        self.pending = 0
        self.outbox: asyncio.Queue = asyncio.Queue(maxsize=outbox)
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

    def __init__(self, bundle: Bundle | str | Path, options: ServerOptions = ServerOptions()) -> None:
        self.bundle = bundle if isinstance(bundle, Bundle) else load_bundle(bundle)
        self.options = options
        self.runner = OnnxRunner(self.bundle, threads=options.threads)
        self.spec = self.bundle.spec
        self.width = self.spec.num_features
        self.seq = self.bundle.seq_length
        self.sha256 = self.bundle.meta["sha256"]["onnx"]
        self.stats = Stats()
        self.conns: set[_Conn] = set()
        self._pending: list = []
        self._wake: asyncio.Event | None = None
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="actnet-infer")
        self._server = None
        self._batcher: asyncio.Task | None = None
        self.port: int | None = None
        self.runner.predict(np.zeros((1, self.seq, self.width), np.float32))  # warm up

    # -- lifecycle ------------------------------------------------------------------------------

    async def start(self) -> "InferenceServer":
        o = self.options
        self._wake = asyncio.Event()
        self._batcher = asyncio.create_task(self._batch_loop())
        self._server = await serve(
            self._handle, o.host, o.port, process_request=self._http, compression=None,
            max_size=4 * o.max_message_bytes, max_queue=64, ping_interval=o.ping_interval,
            ping_timeout=o.ping_timeout, close_timeout=2, logger=log,
        )  # fmt: skip
        self.port = self._server.sockets[0].getsockname()[1]
        return self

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
        self._pool.shutdown(wait=True)

    def welcome(self, frame: str) -> dict:
        m = self.bundle.meta
        return {
            "protocol": P.VERSION,
            "server": f"actnet {__version__}",
            "bundle": {"name": self.bundle.path.name, "sha256": self.sha256, "kind": self.bundle.config.kind, "params": m.get("params")},
            "features": self.spec.to_dict(),
            "frame": frame,
            "bones": list(self.spec.bones),
            "dt": self.bundle.dt,
            "seq_length": self.seq,
            "num_features": self.width,
            "num_outputs": self.bundle.num_outputs,
            "max_sessions": self.options.max_sessions,
            "max_pending": self.options.max_pending,
            "max_message_bytes": self.options.max_message_bytes,
        }

    # -- HTTP ------------------------------------------------------------------------------------

    def _http(self, connection, request):
        path = request.path.split("?", 1)[0]
        if path == "/health":
            body = {"status": "ok", "bundle": self.bundle.path.name, "sha256": self.sha256, "uptime_s": round(time.time() - self.stats.started, 3)}
        elif path == "/stats":
            body = self.stats_dict()
        else:
            return None
        data = json.dumps(body).encode()
        headers = Headers([("Content-Type", "application/json"), ("Content-Length", str(len(data))), ("Connection", "close")])
        return Response(200, "OK", headers, data)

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
            "batches": s.batches,
            "mean_batch": round(s.batch_rows / s.batches, 3) if s.batches else None,
            "latency_ms": _pct(list(s.latency)),
            "inference_ms": _pct(list(s.inference)),
        }

    # -- connections -----------------------------------------------------------------------------

    async def _handle(self, ws: ServerConnection) -> None:
        conn = _Conn(ws, self.options.outbox)
        self.conns.add(conn)
        self.stats.connections_total += 1
        writer = asyncio.create_task(self._writer(conn))
        try:
            try:
                first = await asyncio.wait_for(ws.recv(), self.options.hello_timeout)
            except asyncio.TimeoutError:
                raise P.ProtocolError(P.ErrorCode.HELLO_TIMEOUT, f"no HELLO within {self.options.hello_timeout:g} s") from None
            self._hello(conn, first)
            async for message in ws:
                self._on_message(conn, message)
        except P.ProtocolError as exc:
            await self._fatal(conn, exc)
        except ConnectionClosed:
            pass
        except Exception:  # never let one connection take the server down
            log.exception("connection handler failed")
            await self._fatal(conn, P.ProtocolError(P.ErrorCode.INTERNAL, "internal error"))
        finally:
            conn.closed = True
            self.conns.discard(conn)
            conn.sessions.clear()
            writer.cancel()

    async def _fatal(self, conn: _Conn, exc: P.ProtocolError) -> None:
        self.stats.error(exc.code)
        close = {P.ErrorCode.TOO_LARGE: P.CLOSE_TOO_BIG, P.ErrorCode.UNAUTHORIZED: P.CLOSE_POLICY}.get(exc.code, P.CLOSE_PROTOCOL)
        try:
            await asyncio.wait_for(conn.ws.send(P.encode_error(exc.session, exc.step, exc.code, exc.message)), 1.0)
            await asyncio.wait_for(conn.ws.close(close, exc.code.name), 3.0)
        except (ConnectionClosed, asyncio.TimeoutError, OSError):
            pass

    async def _writer(self, conn: _Conn) -> None:
        try:
            while True:
                msg = await conn.outbox.get()
                await conn.ws.send(msg)
        except (ConnectionClosed, OSError):
            pass

    def _send(self, conn: _Conn, message: bytes) -> None:
        if conn.closed:
            return
        try:
            conn.outbox.put_nowait(message)
        except asyncio.QueueFull:  # the client does not read: drop it, protect everyone else
            conn.closed = True
            self.stats.stalled += 1
            conn.ws.transport.abort() if conn.ws.transport else None

    def _reject(self, conn: _Conn, exc: P.ProtocolError) -> None:
        self.stats.error(exc.code)
        self._send(conn, P.encode_error(exc.session, exc.step, exc.code, exc.message))

    def _hello(self, conn: _Conn, message) -> None:
        if isinstance(message, str):
            raise P.ProtocolError(P.ErrorCode.TEXT_MESSAGE, "text messages are not part of the protocol; send binary")
        if len(message) > self.options.max_message_bytes:
            raise P.ProtocolError(P.ErrorCode.TOO_LARGE, f"message of {len(message)} bytes, limit {self.options.max_message_bytes}")
        frames = P.split_frames(message)
        if frames[0].type != P.FrameType.HELLO:
            if frames[0].type in (P.FrameType.STATE, P.FrameType.RESET):
                raise P.ProtocolError(P.ErrorCode.NOT_READY, "send HELLO first")
            raise P.ProtocolError(P.ErrorCode.UNKNOWN_TYPE, f"frame type {frames[0].type} is not a client frame")
        hello = P.decode_json(frames[0].payload)
        version = hello.get("protocol", P.VERSION)
        if version != P.VERSION or isinstance(version, bool):
            raise P.ProtocolError(P.ErrorCode.BAD_VERSION, f"protocol {version!r} not supported (this server speaks {P.VERSION})")
        token = self.options.token
        if token is not None:
            got = hello.get("token")
            if not isinstance(got, str) or not hmac.compare_digest(got.encode(), token.encode()):
                raise P.ProtocolError(P.ErrorCode.UNAUTHORIZED, "token missing" if got is None else "token wrong")
        frame = hello.get("frame", "world")
        if frame not in FRAMES:
            raise P.ProtocolError(P.ErrorCode.BAD_HELLO, f"frame must be one of {list(FRAMES)}, got {frame!r}")
        want = hello.get("bundle")
        if want is not None:
            if not isinstance(want, str) or not want:
                raise P.ProtocolError(P.ErrorCode.BAD_HELLO, "bundle must be a string: a sha256 (or its first 8+ hex digits) or a bundle name")
            ok = want == self.bundle.path.name or (len(want) >= 8 and self.sha256.startswith(want.lower()))
            if not ok:
                raise P.ProtocolError(P.ErrorCode.BUNDLE_MISMATCH, f"this server runs bundle {self.bundle.path.name} ({self.sha256[:12]}), not {want}")
        feats = hello.get("features")
        if feats is not None:
            mine = self.spec.to_dict()
            if isinstance(feats, str):
                match = feats == self.spec.name
            elif isinstance(feats, dict):
                match = all(mine.get(k) == v for k, v in feats.items())
            else:
                match = False
            if not match:
                raise P.ProtocolError(P.ErrorCode.FEATURES_MISMATCH, f"this bundle reads {mine}, not {feats}")
        conn.converter = FrameConverter(self.spec, frame)
        self._send(conn, P.encode_welcome(self.welcome(frame)))
        if len(frames) > 1:
            self._frames(conn, frames[1:], time.perf_counter())

    def _on_message(self, conn: _Conn, message) -> None:
        now = time.perf_counter()
        if isinstance(message, str):
            raise P.ProtocolError(P.ErrorCode.TEXT_MESSAGE, "text messages are not part of the protocol; send binary")
        if len(message) > self.options.max_message_bytes:
            raise P.ProtocolError(P.ErrorCode.TOO_LARGE, f"message of {len(message)} bytes, limit {self.options.max_message_bytes}")
        self._frames(conn, P.split_frames(message), now)

    def _frames(self, conn: _Conn, frames: list[P.Frame], now: float) -> None:
        queued = False
        for f in frames:
            if f.type == P.FrameType.STATE:
                self.stats.frames += 1
                try:
                    queued |= self._state(conn, f.payload, now)
                except P.ProtocolError as exc:
                    self._reject(conn, exc)
            elif f.type == P.FrameType.RESET:
                try:
                    conn.sessions.pop(P.decode_reset(f.payload), None)
                except P.ProtocolError as exc:
                    self._reject(conn, exc)
            elif f.type == P.FrameType.HELLO:
                raise P.ProtocolError(P.ErrorCode.BAD_HELLO, "HELLO sent twice")
            else:
                raise P.ProtocolError(P.ErrorCode.UNKNOWN_TYPE, f"frame type {f.type} is not a client frame")
        if queued:
            self._wake.set()

    def _state(self, conn: _Conn, payload: bytes, now: float) -> bool:
        sid, step, row = P.decode_vector(payload, self.width)
        if not np.isfinite(row).all():
            raise P.ProtocolError(P.ErrorCode.NON_FINITE, "NaN or Inf in the features", sid, step)
        sess = conn.sessions.get(sid)
        if sess is None:
            if len(conn.sessions) >= self.options.max_sessions:
                raise P.ProtocolError(P.ErrorCode.SESSION_LIMIT, f"at most {self.options.max_sessions} sessions per connection", sid, step)
            sess = conn.sessions[sid] = _Session(sid, self.seq, self.width)
        if step <= sess.last_step:
            self.stats.dropped += 1
            return False
        if conn.pending >= self.options.max_pending:
            raise P.ProtocolError(P.ErrorCode.OVERLOADED, f"more than {self.options.max_pending} unanswered STATEs on this connection", sid, step)
        sess.last_step = step
        window = sess.history.push(conn.converter.features_in(row))
        conn.pending += 1
        self._pending.append((conn, sid, step, window.copy(), now))
        return True

    # -- batching --------------------------------------------------------------------------------

    async def _batch_loop(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            await self._wake.wait()
            self._wake.clear()
            await asyncio.sleep(0)  # let frames that arrived in this loop turn join the batch
            while self._pending:
                batch = self._pending[: self.options.max_batch]
                del self._pending[: len(batch)]
                live = [b for b in batch if not b[0].closed]  # a client that left costs no inference
                for b in batch:
                    if b[0].closed:
                        b[0].pending -= 1
                if live:
                    await self._run_batch(loop, live)

    async def _run_batch(self, loop, batch: list) -> None:
        x = np.stack([b[3] for b in batch])
        t0 = time.perf_counter()
        try:
            y = await loop.run_in_executor(self._pool, self.runner.predict, x, False)
            failed = None
        except Exception as exc:  # noqa: BLE001 - reported to the clients
            y, failed = None, str(exc)[:200]
        self.stats.inference.append(time.perf_counter() - t0)
        self.stats.batches += 1
        self.stats.batch_rows += len(batch)
        out: dict[_Conn, list[bytes]] = {}
        done = time.perf_counter()
        for i, (conn, sid, step, _, t_recv) in enumerate(batch):
            conn.pending -= 1
            if conn.closed:
                continue
            if failed is not None:
                self.stats.error(P.ErrorCode.INTERNAL)
                frame = P.encode_error(sid, step, P.ErrorCode.INTERNAL, f"inference failed: {failed}")
            else:
                frame = P.encode_action(sid, step, conn.converter.velocities_out(y[i]))
                self.stats.actions += 1
                self.stats.latency.append(done - t_recv)
            out.setdefault(conn, []).append(frame)
        for conn, frames in out.items():
            self._send(conn, b"".join(frames))


async def serve_forever(bundle: str | Path, options: ServerOptions, ready=None) -> None:
    """Run until SIGINT or SIGTERM, then close every connection and return."""
    server = await InferenceServer(bundle, options).start()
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
