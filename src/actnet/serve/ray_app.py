"""The inference server on Ray Serve: one port for a cluster of machines, each replica a whole
:class:`~actnet.serve.server.InferenceServer` (its own ONNX Runtime, batches and sessions).

Clients speak the same protocol (docs/PROTOCOL.md) to Ray Serve's HTTP proxy, ``ws://HOST:PORT/``,
and ``GET /health`` and ``GET /stats`` answer for the replica the request reached. A WebSocket
connection is one request to Ray Serve: the proxy routes it to one replica and keeps it there
until it closes, so a connection's sessions (their windows and last steps) stay on that
replica, as with ``actnet serve --workers``. WELCOME's ``worker`` names the replica's process.

The bundle travels with the application: the driver reads its files and each replica writes
them to a temporary folder, so only the machine that deploys needs the bundle on disk.

Run it with ``actnet serve-ray`` (:func:`run`), or with Ray's own command line through the
application builder :func:`build_app`::

    serve run actnet.serve.ray_app:build_app bundle=PATH replicas=4

Ray Serve adds one hop through its proxy and the replica's actor: a few milliseconds per
message at the median (docs/RESULTS.md), so a single machine is best served by
``actnet serve``; this is for more avatars than one machine holds.

What Ray holds is bounded by Ray, not by the server's options: Ray's queues between the proxy
and a replica are unbounded, so a client that stops reading its replies is not detected (its
replies pile up in Ray) and ``max_queue`` does not apply; uvicorn, in Ray's proxy, accepts
messages of up to 16 MiB (the server still answers one over ``max_message_bytes`` with
TOO_LARGE). Put clients you do not trust behind ``actnet serve``.
"""

# No `from __future__ import annotations`: FastAPI reads the routes' parameter types at run time.
import asyncio
import gc
import os
import tempfile
from dataclasses import asdict
from pathlib import Path

from fastapi import FastAPI, WebSocket
from ray import serve
from starlette.websockets import WebSocketDisconnect
from websockets.exceptions import ConnectionClosed

from .server import InferenceServer, ServerOptions

#: Ray Serve's route for the application: the WebSocket at ``/``, the JSON pages beside it.
ROUTE_PREFIX = "/"
#: The application's name in Ray Serve (``serve status``).
APP_NAME = "actnet"

app = FastAPI(title="actnet", docs_url=None, redoc_url=None, openapi_url=None)


class StarletteConnection:
    """A Starlette WebSocket with the face :meth:`InferenceServer.handle` expects of a
    ``websockets`` connection: ``recv``, ``send``, ``close``, async iteration over messages,
    ``ConnectionClosed`` once the peer is gone, and ``abort`` to drop the peer at once."""

    def __init__(self, ws: WebSocket) -> None:
        self._ws = ws
        self._closed = False
        self._closing: asyncio.Task | None = None  # the close that abort() started (kept: a task nobody holds may be collected)
        self.transport = None

    async def recv(self) -> bytes | str:
        """The next message: ``bytes`` (binary) or ``str`` (text)."""
        if self._closed:
            raise ConnectionClosed(None, None)
        try:
            message = await self._ws.receive()
        except Exception:  # noqa: BLE001 - Ray's proxy gone, or the ASGI stream broken: the peer is
            self._closed = True
            raise ConnectionClosed(None, None) from None
        if message["type"] == "websocket.disconnect":
            self._closed = True
            raise ConnectionClosed(None, None)
        data = message.get("bytes")
        return data if data is not None else message.get("text", "")

    async def send(self, data: bytes) -> None:
        if self._closed:
            raise ConnectionClosed(None, None)
        try:
            await self._ws.send_bytes(data)
        except (WebSocketDisconnect, RuntimeError, OSError):
            self._closed = True
            raise ConnectionClosed(None, None) from None

    async def close(self, code: int = 1000, reason: str = "") -> None:
        if self._closed:
            return
        self._closed = True
        try:
            await self._ws.close(code, reason)
        except (WebSocketDisconnect, RuntimeError, OSError):
            pass

    def abort(self) -> None:
        """Drop the connection (a client that does not read): a close with code 1008 through
        Ray's proxy, sent without waiting (Ray holds the TCP connection, not this process)."""
        if not self._closed:
            self._closing = asyncio.get_running_loop().create_task(self.close(1008, "not reading its replies"))

    def __aiter__(self):
        return self

    async def __anext__(self) -> bytes | str:
        try:
            return await self.recv()
        except ConnectionClosed:
            raise StopAsyncIteration from None


@serve.deployment(name="actnet", ray_actor_options={"num_cpus": 1})
@serve.ingress(app)
class ActnetReplica:
    """One replica: a bundle's inference server behind Ray Serve's proxy.

    Args:
        bundle_name: the bundle's folder name (WELCOME and ``/health`` report it).
        files: the bundle's files by name, as bytes.
        options: :class:`ServerOptions` fields but ``host``, ``port`` and ``reuse_port``
            (Ray Serve's proxy owns the address).
    """

    def __init__(self, bundle_name: str, files: dict[str, bytes], options: dict) -> None:
        self._folder = tempfile.TemporaryDirectory(prefix="actnet-replica-")  # removed with the replica
        path = Path(self._folder.name) / bundle_name
        path.mkdir()
        for name, data in files.items():
            (path / name).write_bytes(data)
        self.server = InferenceServer(path, ServerOptions(**options))
        gc.collect()
        gc.freeze()  # as serve_forever: no full collection scans the bundle and ONNX Runtime

    @app.websocket("/")
    async def connect(self, ws: WebSocket) -> None:
        await ws.accept()
        self.server.start_batching()
        await self.server.handle(StarletteConnection(ws))

    # async: on the event loop that owns the connections (a plain def would run in a thread
    # pool while the loop changes the sets stats_dict reads)
    @app.get("/health")
    async def health(self) -> dict:
        return self.server.health_dict()

    @app.get("/stats")
    async def stats(self) -> dict:
        return self.server.stats_dict()

    def check_health(self) -> None:
        """Ray Serve's replica health check: a replica whose batcher died is restarted."""
        if self.server.batcher_failed:
            raise RuntimeError(f"the batcher stopped: {self.server.batcher_error()!r}")


def bundle_files(path: str | Path) -> tuple[str, dict[str, bytes]]:
    """``(folder name, {file name: bytes})`` of a valid bundle of either kind (checked by
    loading it)."""
    from .model import load_served_bundle

    bundle = load_served_bundle(path)
    files = {p.name: p.read_bytes() for p in sorted(bundle.path.iterdir()) if p.is_file()}
    return bundle.path.name, files


def application(bundle: str | Path, options: ServerOptions = ServerOptions(), replicas: int = 1, replica_cpus: float = 1.0):
    """The Ray Serve application serving ``bundle`` on ``replicas`` replicas of
    ``replica_cpus`` CPUs each (``serve.run(application(...))``)."""
    if replicas < 1:
        raise ValueError(f"replicas must be >= 1, got {replicas}")
    if not replica_cpus > 0:
        raise ValueError(f"replica CPUs must be > 0, got {replica_cpus}")
    name, files = bundle_files(bundle)
    fields = {k: v for k, v in asdict(options).items() if k not in ("host", "port", "reuse_port")}
    deployment = ActnetReplica.options(num_replicas=replicas, ray_actor_options={"num_cpus": replica_cpus})
    return deployment.bind(name, files, fields)


def build_app(args: dict[str, str]):
    """Ray Serve's application builder (``serve run actnet.serve.ray_app:build_app KEY=VALUE``):
    ``bundle`` (default: the pretrained bundle), ``replicas`` [1], ``replica_cpus`` [1],
    ``token`` [``$ACTNET_TOKEN``], ``threads``, ``deadline_ms`` and ``batch_budget_ms`` (as
    ``actnet serve``)."""
    from ..nn.bundle import resolve_bundle

    known = {"bundle", "replicas", "replica_cpus", "token", "deadline_ms", "batch_budget_ms", "threads"}
    unknown = sorted(set(args) - known)
    if unknown:
        raise ValueError(f"unknown argument(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    options = ServerOptions(
        token=args.get("token") or os.environ.get("ACTNET_TOKEN"),
        threads=int(args.get("threads", 1)),
        batch_budget_ms=float(args.get("batch_budget_ms", 10.0)),
        deadline_ms=float(args["deadline_ms"]) if "deadline_ms" in args else None,
    )
    bundle = resolve_bundle(Path(args["bundle"]) if "bundle" in args else None)
    return application(bundle, options, int(args.get("replicas", 1)), float(args.get("replica_cpus", 1.0)))


def run(bundle: str | Path, options: ServerOptions, replicas: int, replica_cpus: float, address: str | None, ready=None, should_stop=None) -> None:
    """Deploy on Ray (``address``: a running cluster, ``auto`` for the one this machine
    joined; None starts a new local instance, whatever ``$RAY_ADDRESS`` says) with Serve's
    proxy on ``options.host:port``; block until ``should_stop()`` (polled; default: never,
    until KeyboardInterrupt), then delete the application and, for a local instance, stop
    Serve and Ray. ``ready(port)`` once it answers."""
    import time

    import ray

    app_ = application(bundle, options, replicas, replica_cpus)
    ray.init(address=address or "local", include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        serve.start(http_options={"host": options.host, "port": options.port})
        serve.run(app_, name=APP_NAME, route_prefix=ROUTE_PREFIX)
        if ready is not None:
            ready(options.port)
        try:
            while should_stop is None or not should_stop():
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass
        serve.delete(APP_NAME)
        if address is None:
            serve.shutdown()
    finally:
        ray.shutdown()
