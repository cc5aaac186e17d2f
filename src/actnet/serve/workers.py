"""Several server processes on one port: ``actnet serve --workers N``.

Each worker is a whole :class:`~actnet.serve.server.InferenceServer` in its own process (its
own ONNX Runtime, event loop and batches: one core each), bound to the same address with
``SO_REUSEPORT``, so the kernel spreads new connections across the workers. A connection,
and so every session on it, stays with the worker that accepted it; ``/health`` and
``/stats`` answer for the worker the request reached (``worker``: its process id, also in
WELCOME). With port 0 the port is chosen once, before the workers start, by a socket that
holds it (bound with ``SO_REUSEPORT``, never listening) until they all listen.

The parent process starts the workers, waits for each to be ready, then for SIGINT or
SIGTERM, which it passes on; if a worker dies, the parent stops the others and exits
non-zero.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import socket
from dataclasses import replace
from pathlib import Path

from ..signals import StopFlag
from .server import ServerOptions


def reserve_port(host: str, port: int) -> tuple[socket.socket, int]:
    """A socket bound to ``(host, port)`` with SO_REUSEPORT (port 0: a free one) and the port."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    sock.bind((host, port))
    return sock, sock.getsockname()[1]


def _worker(bundle: str, options: ServerOptions, ready) -> None:  # pragma: no cover - runs in a child process
    from .server import run_event_loop, serve_forever

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent passes SIGTERM on; Ctrl-C goes to it
    run_event_loop(serve_forever(bundle, options, lambda server: ready.put(os.getpid())))


def serve_workers(bundle: str | Path, options: ServerOptions, workers: int, ready=None, start_timeout: float = 120.0) -> int:
    """Run ``workers`` server processes on one port until SIGINT or SIGTERM; returns the exit
    status (0, or 1 when a worker died). ``ready(port, pids)`` is called once all listen."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if not hasattr(socket, "SO_REUSEPORT"):  # pragma: no cover - not on Linux or macOS
        raise OSError("--workers needs SO_REUSEPORT, which this system does not have")
    holder, port = reserve_port(options.host, options.port)
    opts = replace(options, port=port, reuse_port=True)
    ctx = mp.get_context("spawn")  # a fresh interpreter per worker: no threads or state forked
    started = ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(str(bundle), opts, started), name=f"actnet-serve-{i}", daemon=False) for i in range(workers)]
    for proc in procs:
        proc.start()
    try:
        pids = [started.get(timeout=start_timeout) for _ in procs]
    except Exception:  # noqa: BLE001 - a worker failed to start: stop the others
        _stop(procs)
        raise RuntimeError(f"the workers did not all start within {start_timeout:g} s (exit codes {[p.exitcode for p in procs]})") from None
    finally:
        holder.close()
    stop = StopFlag().install()
    if ready is not None:
        ready(port, pids)
    status = 0
    while not stop.is_set():
        if any(not p.is_alive() for p in procs):
            status = 1
            break
        stop.wait(0.2)
    _stop(procs)
    return status


def _stop(procs: list) -> None:
    for proc in procs:
        if proc.is_alive():
            proc.terminate()  # SIGTERM: each worker closes its connections and returns
    for proc in procs:
        proc.join(15)
        if proc.is_alive():
            proc.kill()
            proc.join(5)
