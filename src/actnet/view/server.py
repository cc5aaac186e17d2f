"""The viewer's local HTTP server: the built page, the rollout files (with HTTP Range support)
and, for ``actnet simulate --view``, a live feed of frames as Server-Sent Events.

Routes::

    /                         the page (``static/index.html``, built from ``web/`` by ``make web``)
    /assets/...               its script and style sheet
    /api/session              JSON: what the page should show {rollouts: [{url, name}], live, title}
    /rollouts/<i>/<name>      the i-th rollout file given on the command line (Range requests: 206)
    /live/events              text/event-stream: events ``run`` (JSON header), ``frames`` (base64
                              float32 frames, the rollout file's frame layout), ``end`` (JSON
                              summary), ``bye`` (server stopping)

Only the files named when the server was started are served, and it binds 127.0.0.1 unless
told otherwise. Standard library only (``http.server``), one thread per connection.
"""

from __future__ import annotations

import contextlib
import errno
import json
import mimetypes
import os
import queue
import re
import signal
import sys
import threading
import urllib.parse
import webbrowser
from collections.abc import Callable, Iterator, Sequence
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

DEFAULT_PORT = 8765
DEFAULT_HOST = "127.0.0.1"
STATIC_DIR = Path(__file__).resolve().with_name("static")
_BLOCK = 1 << 20
_KEEPALIVE_S = 15.0

_NOT_BUILT = """<!doctype html><meta charset="utf-8"><title>actnet viewer</title>
<body style="font:15px system-ui;background:#16181c;color:#ddd;padding:2em">
<h1>The viewer page is not built</h1>
<p>Build it from the checkout with <code>make web</code> (it runs <code>npm ci</code> and the build in
<code>web/</code>), then reload this page.</p></body>"""


class LiveChannel:
    """Events for the page's live feed. Thread-safe; a page that connects late first gets every
    event of the current run (so it can scrub back), then the new ones as they are published."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._backlog: list[bytes] = []
        self._subscribers: list[queue.SimpleQueue] = []
        self.viewer_connected = threading.Event()
        self.closed = False

    def publish(self, event: str, data: str, *, new_run: bool = False) -> None:
        """Send ``event`` with ``data`` (one line) to every page; ``new_run`` starts a new backlog."""
        message = f"event: {event}\ndata: {data}\n\n".encode()
        with self._lock:
            if new_run:
                self._backlog = []
            self._backlog.append(message)
            for q in self._subscribers:
                q.put(message)

    def subscribe(self) -> tuple[list[bytes], queue.SimpleQueue]:
        q: queue.SimpleQueue = queue.SimpleQueue()
        with self._lock:
            backlog = list(self._backlog)
            self._subscribers.append(q)
            if self.closed:
                q.put(None)
        self.viewer_connected.set()
        return backlog, q

    def unsubscribe(self, q: queue.SimpleQueue) -> None:
        with self._lock:
            if q in self._subscribers:
                self._subscribers.remove(q)

    @property
    def subscribers(self) -> int:
        with self._lock:
            return len(self._subscribers)

    def close(self) -> None:
        """Tell the pages the server is stopping and end their streams."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
            for q in self._subscribers:
                q.put(b"event: bye\ndata: {}\n\n")
                q.put(None)


def parse_range(header: str, size: int) -> tuple[int, int] | None | bool:
    """The byte range ``(first, last)`` (inclusive) of a ``Range`` header for a file of ``size``
    bytes: ``None`` when it cannot be satisfied (416), ``False`` when it is not a single byte
    range this server understands (the whole file is sent, as RFC 9110 allows)."""
    m = re.fullmatch(r"\s*bytes\s*=\s*(\d*)\s*-\s*(\d*)\s*", header)
    if not m or (not m.group(1) and not m.group(2)):
        return False
    first, last = m.group(1), m.group(2)
    if not first:  # suffix: the last N bytes
        n = int(last)
        if n == 0:
            return None
        return max(0, size - n), size - 1
    start = int(first)
    end = min(int(last), size - 1) if last else size - 1
    if start >= size or (last and int(last) < start):
        return None
    return start, end


class _Handler(BaseHTTPRequestHandler):
    server: "_HTTPServer"
    protocol_version = "HTTP/1.1"
    server_version = "actnet-view"

    def do_GET(self) -> None:  # noqa: N802
        self._dispatch(head=False)

    def do_HEAD(self) -> None:  # noqa: N802
        self._dispatch(head=True)

    def log_message(self, format: str, *args) -> None:  # noqa: A002
        if self.server.viewer.verbose:
            sys.stderr.write(f"actnet view: {self.address_string()} {format % args}\n")

    def _dispatch(self, head: bool) -> None:
        viewer = self.server.viewer
        path = urllib.parse.unquote(urllib.parse.urlsplit(self.path).path)
        try:
            if path in ("/", "/index.html"):
                self._static("index.html", head)
            elif path.startswith("/assets/"):
                self._static(path.lstrip("/"), head)
            elif path == "/api/session":
                self._send_bytes(json.dumps(viewer.session()).encode(), "application/json", head)
            elif m := re.fullmatch(r"/rollouts/(\d+)(?:/[^/]*)?", path):
                i = int(m.group(1))
                if i >= len(viewer.rollouts):
                    self._error(HTTPStatus.NOT_FOUND, f"no rollout {i}")
                else:
                    self._file(viewer.rollouts[i], head)
            elif path == "/live/events" and viewer.live is not None:
                self._events(viewer.live)
            else:
                self._error(HTTPStatus.NOT_FOUND, f"not found: {path}")
        except (BrokenPipeError, ConnectionResetError):
            self.close_connection = True

    # ------------------------------------------------------------------ responses
    def _error(self, status: HTTPStatus, text: str) -> None:
        body = (text + "\n").encode()
        self.send_response(status)
        self.send_header("Content-Type", "text/plain; charset=utf-8")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _send_bytes(self, body: bytes, content_type: str, head: bool, cache: str = "no-store") -> None:
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", cache)
        self.end_headers()
        if not head:
            self.wfile.write(body)

    def _static(self, rel: str, head: bool) -> None:
        root = self.server.viewer.static_dir
        if rel == "index.html" and not (root / "index.html").is_file():
            self._send_bytes(_NOT_BUILT.encode(), "text/html; charset=utf-8", head)
            return
        path = (root / rel).resolve()
        if root.resolve() not in path.parents or not path.is_file():
            self._error(HTTPStatus.NOT_FOUND, f"not found: /{rel}")
            return
        ctype = mimetypes.guess_type(path.name)[0] or "application/octet-stream"
        if ctype.startswith("text/") or ctype.endswith(("javascript", "json")):
            ctype += "; charset=utf-8"
        self._send_bytes(path.read_bytes(), ctype, head, cache="no-cache")

    def _file(self, path: Path, head: bool) -> None:
        try:
            f = path.open("rb")
        except OSError as exc:
            self._error(HTTPStatus.NOT_FOUND, f"rollout file not found: {path.name} ({exc.strerror})")
            return
        with f:
            size = os.fstat(f.fileno()).st_size
            first, last = 0, size - 1
            status = HTTPStatus.OK
            header = self.headers.get("Range")
            if header:
                r = parse_range(header, size)
                if r is None:
                    self.send_response(HTTPStatus.REQUESTED_RANGE_NOT_SATISFIABLE)
                    self.send_header("Content-Range", f"bytes */{size}")
                    self.send_header("Content-Length", "0")
                    self.end_headers()
                    return
                if r is not False:
                    first, last = r
                    status = HTTPStatus.PARTIAL_CONTENT
            length = max(0, last - first + 1)
            self.send_response(status)
            self.send_header("Content-Type", "application/octet-stream")
            self.send_header("Content-Length", str(length))
            self.send_header("Accept-Ranges", "bytes")
            self.send_header("Cache-Control", "no-cache")
            if status == HTTPStatus.PARTIAL_CONTENT:
                self.send_header("Content-Range", f"bytes {first}-{last}/{size}")
            self.end_headers()
            if head:
                return
            f.seek(first)
            left = length
            while left > 0:
                block = f.read(min(_BLOCK, left))
                if not block:
                    break
                self.wfile.write(block)
                left -= len(block)

    def _events(self, live: LiveChannel) -> None:
        backlog, q = live.subscribe()
        self.close_connection = True
        try:
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-store")
            self.send_header("Connection", "close")
            self.end_headers()
            self.wfile.write(b"retry: 2000\n\n" + b"".join(backlog))
            self.wfile.flush()
            while True:
                try:
                    message = q.get(timeout=_KEEPALIVE_S)
                except queue.Empty:
                    message = b": keep-alive\n\n"
                chunks, done = [], False
                while True:  # send whatever is queued in one write
                    if message is None:
                        done = True
                        break
                    chunks.append(message)
                    try:
                        message = q.get_nowait()
                    except queue.Empty:
                        break
                if chunks:
                    self.wfile.write(b"".join(chunks))
                    self.wfile.flush()
                if done:
                    break
        finally:
            live.unsubscribe(q)


class _HTTPServer(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    viewer: "ViewerServer"

    def handle_error(self, request, client_address) -> None:
        exc = sys.exc_info()[1]
        if isinstance(exc, (BrokenPipeError, ConnectionResetError, ConnectionAbortedError)):
            return
        super().handle_error(request, client_address)


class ViewerServer:
    """The viewer's HTTP server for ``rollouts`` (paths) and/or a ``live`` channel.

    ``port=0`` picks a free port; the default port falls back to a free one when it is taken.
    ``start()`` serves from a background thread; ``stop()`` ends it (and the live streams).
    """

    def __init__(
        self,
        rollouts: Sequence[str | Path] = (),
        *,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        live: LiveChannel | None = None,
        title: str | None = None,
        static_dir: Path = STATIC_DIR,
        verbose: bool = False,
    ) -> None:
        self.rollouts = [Path(p) for p in rollouts]
        self.live = live
        self.static_dir = Path(static_dir)
        self.verbose = verbose
        self.title = title or "actnet viewer: " + (" vs ".join(p.name for p in self.rollouts) or "live run")
        try:
            self.httpd = _HTTPServer((host, port), _Handler)
        except OSError as exc:
            if exc.errno != errno.EADDRINUSE or port != DEFAULT_PORT:
                raise
            self.httpd = _HTTPServer((host, 0), _Handler)
        self.httpd.viewer = self
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        return int(self.httpd.server_address[1])

    @property
    def url(self) -> str:
        host = str(self.httpd.server_address[0])
        if host in ("0.0.0.0", "::"):
            host = "127.0.0.1"
        if ":" in host:
            host = f"[{host}]"
        return f"http://{host}:{self.port}/"

    @property
    def built(self) -> bool:
        """Whether the page has been built (``make web``)."""
        return (self.static_dir / "index.html").is_file()

    def session(self) -> dict:
        return {
            "rollouts": [
                {"url": f"rollouts/{i}/{urllib.parse.quote(p.name)}", "name": p.name} for i, p in enumerate(self.rollouts)
            ],
            "live": "live/events" if self.live is not None else None,
            "title": self.title,
        }

    def start(self) -> "ViewerServer":
        self._thread = threading.Thread(target=self.httpd.serve_forever, name="actnet-view", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        if self.live is not None:
            self.live.close()
        if self._thread is not None:
            self.httpd.shutdown()
            self._thread.join(timeout=5)
            self._thread = None
        self.httpd.server_close()

    def __enter__(self) -> "ViewerServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def open_in_browser(url: str, log: Callable[[str], None] = print) -> bool:
    """Open ``url`` in the desktop's browser (never a terminal browser); False when there is
    no display to open it on."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        log(f"no display to open a browser on: open {url} yourself")
        return False
    threading.Thread(target=webbrowser.open, args=(url,), daemon=True).start()
    return True


@contextlib.contextmanager
def stop_signals() -> Iterator[threading.Event]:
    """Within the block, Ctrl-C (SIGINT) and SIGTERM set the yielded event instead of
    interrupting (install it before telling anyone where the server is, so that a signal sent
    right away still stops it cleanly). Outside the main thread signals cannot be caught:
    the event is then only set by the caller."""
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def handler(signum, frame) -> None:
        stop.set()

    for s in previous:
        signal.signal(s, handler)
    try:
        yield stop
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def wait_for(stop: threading.Event) -> None:
    """Block until ``stop`` is set (waking up now and then, so signal handlers run)."""
    while not stop.wait(0.5):
        pass


def view(
    rollouts: Sequence[str | Path],
    *,
    host: str = DEFAULT_HOST,
    port: int = DEFAULT_PORT,
    open_browser: bool = True,
    log: Callable[[str], None] | None = None,
) -> int:
    """``actnet view``: serve the page for the rollout files until Ctrl-C or SIGTERM.
    Returns the exit status (2 when a file is missing, or when no file can be read). A corrupt
    file beside readable ones is served anyway (with a warning): the page shows what is wrong
    with it next to the others."""
    log = log or (lambda text: print(text, file=sys.stderr, flush=True))
    paths = [Path(p) for p in rollouts]
    for p in paths:
        if not p.is_file():
            log(f"error: rollout file not found: {p}")
            return 2
    from ..sim.rollout import read_rollout

    problems = []
    for p in paths:
        try:
            read_rollout(p)
        except (ValueError, KeyError, TypeError) as exc:
            problems.append(str(exc))
    if len(problems) == len(paths):
        log(f"error: {'; '.join(problems)}")
        return 2
    for problem in problems:
        log(f"warning: {problem} (the page will say so)")
    try:
        server = ViewerServer(paths, host=host, port=port)
    except OSError as exc:
        log(f"error: cannot listen on {host}:{port}: {exc.strerror or exc}")
        return 2
    if not server.built:
        log("warning: the viewer page is not built; run `make web` in the checkout")
    with stop_signals() as stop:
        server.start()
        try:
            print(f"actnet viewer: {server.url}", flush=True)
            log(f"serving {', '.join(str(p) for p in paths)}; Ctrl-C to stop")
            if open_browser:
                open_in_browser(server.url, log)
            wait_for(stop)
        finally:
            server.stop()
            log("viewer stopped")
    return 0
