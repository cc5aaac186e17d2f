"""Python clients of the inference server, and the remote controller of ``actnet simulate``.

- :class:`Client`: blocking (``websockets.sync``), every operation with a timeout.
- :class:`AsyncClient`: asyncio, for many avatars from one process (the bench).
- :class:`RemoteController`: a :class:`~actnet.sim.controllers.Controller` that gets its
  commands from a server in real time, paced at dt (see its docstring).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from websockets.exceptions import InvalidHandshake

from ..control.chain import chain_velocities
from ..sim.controllers import Controller
from . import protocol as P


class ServerError(ConnectionError):
    """No session with the server: it cannot be reached, or it answered HELLO with an ERROR
    (``code``: the protocol's ErrorCode), or with something else than WELCOME."""

    def __init__(self, error: P.Error | None, message: str) -> None:
        super().__init__(message)
        self.error = error

    @property
    def code(self) -> int | None:
        return None if self.error is None else self.error.code


def check_url(url: str) -> None:
    """Refuse an address that is not a WebSocket URL (``ws://HOST:PORT`` or ``wss://...``)."""
    if not url.startswith(("ws://", "wss://")) or len(url.split("://", 1)[1]) == 0:
        raise ValueError(f"server address {url!r} is not a WebSocket URL: use ws://HOST:PORT (or wss://), e.g. ws://127.0.0.1:8770")
    from urllib.parse import urlsplit

    try:
        urlsplit(url).port  # parses the host and port: a bracketed host must be an IPv6 address
    except ValueError as exc:
        raise ValueError(f"server address {url!r}: {exc}") from None


def hello_dict(frame: str = "world", bundle: str | None = None, features=None, token: str | None = None, protocol: int = P.VERSION, **layouts) -> dict:
    """A HELLO's fields. ``layouts`` (protocol 2): ``body`` (a kind or an object of body
    fields), ``observation``, ``action`` (column names, or objects of layout fields) the
    client expects; None fields are left out."""
    if protocol not in P.VERSIONS:
        raise ValueError(f"protocol {protocol!r} not supported (this actnet speaks {', '.join(map(str, P.VERSIONS))})")
    unknown = sorted(set(layouts) - {"body", "observation", "action"})
    if unknown or (protocol < 2 and any(v is not None for v in layouts.values())):
        raise ValueError(f"HELLO fields {unknown or sorted(layouts)} are not part of protocol {protocol}")
    d: dict = {"protocol": protocol, "frame": frame}
    given = {"bundle": bundle, "features": features, "token": token} | layouts
    return d | {k: v for k, v in given.items() if v is not None}


def _welcome(message) -> dict:
    items = P.decode_message(message)
    first = items[0]
    if isinstance(first, P.Error):
        raise ServerError(first, f"server refused: {first.name} ({first.message})")
    if not isinstance(first, P.Hello) or first.type != P.FrameType.WELCOME:
        raise ServerError(None, f"expected WELCOME, got {first!r}")
    return first.data


class Client:
    """Blocking client. ``with Client(url) as c: c.request(0, 0, row)``.

    ``protocol``: the version spoken; None (default): the newest, or version 1 when the server
    speaks only that (an older actnet) and the client asks nothing version 2 adds beyond
    ``body="free"`` (a version-1 server serves the free body only). ``layouts``: ``body``,
    ``observation`` and ``action`` the client expects (protocol 2, see :func:`hello_dict`).
    """

    def __init__(self, url: str, frame: str = "world", bundle: str | None = None, features=None, token: str | None = None, timeout: float = 5.0,
                 protocol: int | None = None, **layouts) -> None:  # fmt: skip
        self.timeout = timeout
        check_url(url)
        fields = (frame, bundle, features, token)
        try:
            self._handshake(url, protocol or P.VERSION, fields, layouts)
        except ServerError as exc:
            older = protocol is None and exc.code == P.ErrorCode.BAD_VERSION and layouts.get("body") in (None, "free")
            if not older or any(layouts.get(k) is not None for k in ("observation", "action")):
                raise
            self._handshake(url, 1, fields, {})  # an older server: protocol 1 alone
        self.num_features = int(self.welcome["num_features"])
        self.num_outputs = int(self.welcome["num_outputs"])
        self.dt = float(self.welcome["dt"])

    def _handshake(self, url: str, protocol: int, fields: tuple, layouts: dict) -> None:
        """Connect, send HELLO in ``protocol`` and read the WELCOME (ServerError otherwise)."""
        from websockets.sync.client import connect

        hello = hello_dict(*fields, protocol, **layouts)
        try:
            self.ws = connect(url, open_timeout=self.timeout, close_timeout=2, compression=None, max_size=4 * P.MAX_MESSAGE_BYTES, proxy=None, legacy=True)
        except (OSError, TimeoutError, InvalidHandshake) as exc:
            raise ServerError(None, f"cannot connect to {url}: {getattr(exc, 'strerror', None) or exc}") from None
        try:
            self.ws.send(P.encode_hello(hello, protocol))
            self.welcome = _welcome(self.ws.recv(timeout=self.timeout))
        except Exception:
            self.ws.close()
            raise
        self.version = protocol

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.ws.close()

    def send_states(self, states) -> None:
        """Send ``(session, step, features)`` triples in one message."""
        self.ws.send(P.encode_states(states, self.version))

    def send_raw(self, data: bytes) -> None:
        self.ws.send(data)

    def reset(self, session: int) -> None:
        self.ws.send(P.encode_reset(session, self.version))

    def recv(self, timeout: float | None = None) -> list:
        """The frames of the next message (ACTION / ERROR objects)."""
        return P.decode_message(self.ws.recv(timeout=self.timeout if timeout is None else timeout))

    def request(self, session: int, step: int, features, timeout: float | None = None):
        """Send one STATE and wait for its ACTION (or ERROR); returns the frame."""
        self.send_states([(session, step, features)])
        deadline = time.perf_counter() + (self.timeout if timeout is None else timeout)
        while True:
            for item in self.recv(max(deadline - time.perf_counter(), 0.0)):
                if isinstance(item, (P.Action, P.Error)) and item.session == session and item.step == step:
                    return item


class AsyncClient:
    """asyncio client: ``c = await AsyncClient.connect(url)``; ``await c.send_states(...)``;
    ``await c.recv()``."""

    def __init__(self, ws, welcome: dict, protocol: int = P.VERSION) -> None:
        self.ws = ws
        self.welcome = welcome
        self.version = protocol
        self.num_features = int(welcome["num_features"])
        self.num_outputs = int(welcome["num_outputs"])

    @classmethod
    async def connect(cls, url: str, frame: str = "world", bundle: str | None = None, features=None, token: str | None = None, timeout: float = 5.0,
                      protocol: int = P.VERSION, **layouts) -> "AsyncClient":  # fmt: skip
        import asyncio

        from websockets.asyncio.client import connect

        hello = hello_dict(frame, bundle, features, token, protocol, **layouts)
        ws = await connect(url, open_timeout=timeout, close_timeout=2, compression=None, max_size=4 * P.MAX_MESSAGE_BYTES, proxy=None)
        await ws.send(P.encode_hello(hello, protocol))
        welcome = _welcome(await asyncio.wait_for(ws.recv(), timeout))
        return cls(ws, welcome, protocol)

    async def send_states(self, states) -> None:
        await self.ws.send(P.encode_states(states, self.version))

    async def recv(self, timeout: float = 5.0) -> list:
        import asyncio

        return P.decode_message(await asyncio.wait_for(self.ws.recv(), timeout))

    async def close(self) -> None:
        await self.ws.close()


# ---------------------------------------------------------------------------------------------


@dataclass
class RemoteStats:
    """What the remote controller measured."""

    round_trips: list[float] = field(default_factory=list)  # s, per answered step
    missed: int = 0  # steps whose ACTION was not back within dt (the previous command was held)
    late: int = 0  # ACTIONs that came back after their deadline (discarded)
    expired: int = 0  # STATEs the server shed as not answerable in time (EXPIRED; the command was held)
    steps: int = 0

    def summary(self) -> dict:
        rt = np.asarray(self.round_trips) * 1e3
        pct = (lambda q: round(float(np.percentile(rt, q)), 4)) if len(rt) else (lambda q: None)
        return {"steps": self.steps, "rtt_p50_ms": pct(50), "rtt_p99_ms": pct(99), "rtt_max_ms": round(float(rt.max()), 4) if len(rt) else None,
                "missed_deadlines": self.missed, "late_replies": self.late, "expired": self.expired}  # fmt: skip


def request_in_time(client: Client, session: int, step: int, row: np.ndarray, deadline: float, stats: RemoteStats) -> P.Action | None:
    """Send the STATE ``(session, step, row)`` and wait at most ``deadline`` seconds for its
    ACTION; None when none came in time (or the server shed it: EXPIRED). Counts the step,
    its round trip or its miss, and late replies of earlier steps (discarded) in ``stats``;
    any other ERROR raises RuntimeError."""
    sent = time.perf_counter()
    client.send_states([(session, step, row)])
    until = sent + deadline
    got = None
    while got is None:
        left = until - time.perf_counter()
        try:
            items = client.recv(max(left, 0.0)) if left > 0 else []
        except TimeoutError:
            items = []
        if not items and time.perf_counter() >= until:
            break
        for item in items:
            if isinstance(item, P.Error) and item.code == P.ErrorCode.EXPIRED and item.session == session:
                stats.expired += 1  # the server shed it (overload): hold the command
                if item.step == step:
                    until = time.perf_counter()
                continue
            if isinstance(item, P.Error):
                raise RuntimeError(f"server error at step {item.step}: {item.name} {item.message}")
            if isinstance(item, P.Action) and item.session == session:
                if item.step == step:
                    got = item
                else:
                    stats.late += 1
    stats.steps += 1
    if got is None:
        stats.missed += 1
    else:
        stats.round_trips.append(time.perf_counter() - sent)
    return got


class RemoteController(Controller):
    """Commands from an inference server, in real time.

    Step t (paced: it starts no earlier than ``t0 + t·dt`` on the wall clock): compute the
    bundle's feature row of the observation, send the STATE for step t, wait for its ACTION
    until the step's deadline (``dt`` after sending). In time: apply it (the same command as
    the in-process network controller, so the same tracking at the same latency). Late: count
    a missed deadline and hold the previous command; the late ACTION is discarded when it
    arrives. Round trips are measured per step; :meth:`summary` reports them. The server's
    velocities get the same joint-gap correction as in-process (``gap_correction``, default
    :data:`~actnet.control.chain.DEFAULT_GAP_CORRECTION`; see :mod:`actnet.control.chain`).
    """

    def __init__(
        self, url: str, token: str | None = None, pace: bool = True, deadline: float | None = None, session: int = 0, timeout: float = 5.0,
        gap_correction: float | None = None,
    ) -> None:
        from ..data.features import FeatureSpec
        from ..control.analytic import AnalyticController
        from ..control.chain import DEFAULT_GAP_CORRECTION
        from ..control.network import SentCommands

        self.gap_correction = DEFAULT_GAP_CORRECTION if gap_correction is None else float(gap_correction)
        if not 0.0 <= self.gap_correction <= 1.0:
            raise ValueError(f"gap_correction must be in [0, 1], got {gap_correction}")

        self.url = url
        self.client = Client(url, token=token, timeout=timeout, body="free")  # a jointed policy's server refuses: LAYOUT_MISMATCH
        self.spec = FeatureSpec.from_dict(self.client.welcome["features"])
        self.bones = self.spec.bone_indices
        self.fallback = AnalyticController() if len(self.bones) < 16 else None
        self.pace = pace
        self.deadline = deadline
        self.session = session
        self.name = f"remote:{url}"
        self.stats = RemoteStats()
        self._last = np.zeros((len(self.bones), 6))
        self.sent = SentCommands(self.spec.inflight_steps)  # the bundle's in-flight inputs, if any
        self._t0 = 0.0
        self._episode = 0

    def max_steps(self):
        return None

    def check_latency(self, latency_steps: int) -> None:
        from ..control.network import check_latency

        check_latency(self.spec.inflight_steps, latency_steps)

    def reset(self, num_steps: int) -> None:
        self.client.reset(self.session)  # a new run: forget the server-side window
        self.stats = RemoteStats()
        self._last[:] = 0.0
        self.sent.reset()
        self._t0 = time.perf_counter()

    def summary(self) -> dict:
        return self.stats.summary()

    def close(self) -> None:
        self.client.close()

    def command(self, obs, v_out: np.ndarray, w_out: np.ndarray) -> None:
        from ..data.features import labels_to_world
        from ..control.network import feature_row

        dt = obs.dt
        if self.pace:
            wait = self._t0 + obs.step * dt - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
        row = feature_row(self.spec, obs, self.sent.inputs)
        got = request_in_time(self.client, self.session, obs.step, row, self.deadline if self.deadline is not None else dt, self.stats)
        if got is not None:
            self._last = labels_to_world(self.spec, got.velocities[None], obs.qpos[None, 0, 3:])[0]
        if self.fallback is not None:
            self.fallback.command(obs, v_out, w_out)
        v_out[self.bones] = self._last[:, :3]
        w_out[self.bones] = self._last[:, 3:]
        if self.gap_correction and got is not None:  # a held command is held as it was applied
            v_out[:] = chain_velocities(obs.pos, obs.quat, obs.target_pos, obs.target_quat, v_out, w_out, dt, self.gap_correction)
            self._last[:, :3] = v_out[self.bones]
        self.sent.push(v_out, w_out)
