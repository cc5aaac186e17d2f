"""A Ubi Interact client over ZeroMQ: services by REQ/REP, topic data by a DEALER socket.

How a Ubi master node (``@tum-far/ubii-nodejs-backend`` 0.4.0) talks to its clients:

- *Services* (``tcp://HOST:8101``, REQ → REP): a ``ServiceRequest`` (``topic`` names the
  service) is answered by a ``ServiceReply``. Registration (``/services/client/registration``
  with a ``Client``) returns the client with its id; subscription
  (``/services/topic_subscription`` with a ``TopicSubscription``) and deregistration
  (``/services/client/deregistration``) return ``success`` or ``error``. The server
  configuration (``/services/server_configuration``) gives the topic-data port.
- *Topic data* (``tcp://HOST:8103``, DEALER → ROUTER): the DEALER's identity is the client id.
  The client sends one frame, a ``TopicData`` with a ``topic_data_record``; the master sends two,
  an empty frame and either ``TopicData`` (a record of a subscribed topic) or ``PING``, which
  must be answered by ``PONG``. A master that hears nothing from a client for 5 s marks it
  inactive.

The 0.4.0 master does not actually send PINGs (its connection manager's ``ping`` is empty),
and a master that restarts forgets its clients and drops their data without telling them.
:meth:`UbiiClient.keepalive` notices (the topic-data connection drops, or ``liveness``
seconds pass without a message and the master no longer knows the client id), registers
again under the same id and renews the subscriptions.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import zmq

from . import messages as M

log = logging.getLogger("actnet.ubii")

PING = b"PING"
PONG = b"PONG"


class UbiiError(RuntimeError):
    """The master refused a request, answered nonsense, or did not answer in time."""


@dataclass(frozen=True)
class Record:
    """One topic-data record of a number-list topic: ``topic`` and ``values`` ``(N,)``,
    float32 for a ``float_list``, float64 for a ``double_list``."""

    topic: str
    values: np.ndarray


def parse_master(address: str) -> tuple[str, int]:
    """``HOST[:PORT]`` (service port, default 8101) → ``(host, port)``."""
    host, _, port = address.rpartition(":") if ":" in address else (address, "", "8101")
    if not host:
        raise ValueError(f"--master: expected HOST[:PORT], got {address!r}")
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"--master: the port of {address!r} is not a number") from None
    if not 0 < number < 65536:
        raise ValueError(f"--master: port {number} is out of range")
    return host, number


class UbiiClient:
    """A registered Ubi client (see the module docstring for the protocol).

    Args:
        master: ``HOST[:PORT]`` of the master's service endpoint.
        name: the client name shown by the master.
        timeout: seconds to wait for a service reply.
        liveness: seconds of silence from the master after which :meth:`keepalive` asks it
            whether it still knows this client.
    """

    def __init__(self, master: str, name: str = "actnet", timeout: float = 3.0, liveness: float = 2.0) -> None:
        self.host, self.service_port = parse_master(master)
        self.name = name
        self.timeout = timeout
        self.liveness = liveness
        self.ctx = zmq.Context.instance()
        self.id: str | None = None
        self.topics: list[str] = []
        self.regexps: list[str] = []
        self.reconnects = 0
        self._dealer: zmq.Socket | None = None
        self._monitor: zmq.Socket | None = None
        self._heard = time.monotonic()
        self._dropped = False
        self._resubscribe = False  # registered, but the subscriptions are not (yet) renewed
        self._next_probe = 0.0

    # -- services ----------------------------------------------------------------------------

    def call(self, request) -> object:
        """Send a ``ServiceRequest``; the ``ServiceReply``. Raises :class:`UbiiError` on an
        ``error`` reply or no reply within ``timeout`` (a fresh REQ socket per call, so a lost
        reply never wedges the next one)."""
        sock = self.ctx.socket(zmq.REQ)
        sock.setsockopt(zmq.LINGER, 0)
        try:
            sock.connect(f"tcp://{self.host}:{self.service_port}")
            sock.send(request.SerializeToString())
            if not sock.poll(int(self.timeout * 1000)):
                raise UbiiError(f"no reply to {request.topic} from {self.host}:{self.service_port} within {self.timeout} s")
            reply = M.ServiceReply()
            try:
                reply.ParseFromString(sock.recv())
            except Exception as exc:  # noqa: BLE001 - protobuf's DecodeError
                raise UbiiError(f"{request.topic}: the reply is not a ServiceReply ({exc})") from None
        finally:
            sock.close()
        if reply.WhichOneof("type") == "error":
            raise UbiiError(f"{request.topic}: {reply.error.title}: {reply.error.message}")
        return reply

    def register(self) -> str:
        """Register (under the current id when there is one), connect the topic-data socket,
        renew subscriptions; returns the client id."""
        config = self.call(M.ServiceRequest(topic=M.SERVER_CONFIG))
        if config.WhichOneof("type") != "server":
            raise UbiiError(f"{M.SERVER_CONFIG}: expected a server, got {config.WhichOneof('type')}")
        try:
            topic_port = int(config.server.port_topic_data_zmq)
        except ValueError:
            raise UbiiError(f"{M.SERVER_CONFIG}: topic-data port {config.server.port_topic_data_zmq!r} is not a number") from None
        request = M.ServiceRequest(topic=M.CLIENT_REGISTRATION)
        request.client.name = self.name
        if self.id is not None:
            request.client.id = self.id
        reply = self.call(request)
        if reply.WhichOneof("type") != "client" or not reply.client.id:
            raise UbiiError(f"{M.CLIENT_REGISTRATION}: expected a client with an id, got {reply.WhichOneof('type')}")
        if reply.client.id != self.id or self._dealer is None:
            self._connect_dealer(reply.client.id, topic_port)
        self.id = reply.client.id
        self._heard = time.monotonic()
        self._resubscribe = bool(self.topics or self.regexps)
        if self._resubscribe:
            self._subscribe(self.topics, self.regexps)
            self._resubscribe = False
        return self.id

    def subscribe(self, topics: list[str] = (), regexps: list[str] = ()) -> None:
        """Subscribe to topics and topic regular expressions (kept across re-registrations)."""
        self.topics += [t for t in topics if t not in self.topics]
        self.regexps += [r for r in regexps if r not in self.regexps]
        self._subscribe(list(topics), list(regexps))

    def _subscribe(self, topics: list[str], regexps: list[str]) -> None:
        request = M.ServiceRequest(topic=M.TOPIC_SUBSCRIPTION)
        request.topic_subscription.client_id = self._require_id()
        request.topic_subscription.subscribe_topics.extend(topics)
        request.topic_subscription.subscribe_topic_regexp.extend(regexps)
        self.call(request)

    def deregister(self) -> None:
        """Tell the master this client leaves (best effort: errors are logged, not raised)."""
        if self.id is None:
            return
        request = M.ServiceRequest(topic=M.CLIENT_DEREGISTRATION)
        request.client.id = self.id
        request.client.name = self.name
        try:
            self.call(request)
        except UbiiError as exc:
            log.warning("deregistration failed: %s", exc)

    # -- topic data --------------------------------------------------------------------------

    def _connect_dealer(self, client_id: str, port: int) -> None:
        self._close_dealer()
        dealer = self.ctx.socket(zmq.DEALER)
        dealer.setsockopt(zmq.LINGER, 0)
        dealer.setsockopt(zmq.IDENTITY, client_id.encode())
        self._monitor = dealer.get_monitor_socket(zmq.EVENT_DISCONNECTED)
        dealer.connect(f"tcp://{self.host}:{port}")
        self._dealer = dealer
        self._poller = zmq.Poller()  # built once per connection: receive() polls it every call
        self._poller.register(dealer, zmq.POLLIN)
        self._poller.register(self._monitor, zmq.POLLIN)

    def _close_dealer(self) -> None:
        if self._dealer is not None:
            self._dealer.disable_monitor()
            self._dealer.close()
        if self._monitor is not None:
            self._monitor.close()
        self._dealer = self._monitor = None

    def _require_id(self) -> str:
        if self.id is None or self._dealer is None:
            raise UbiiError("not registered: call register() first")
        return self.id

    def publish(self, topic: str, values) -> None:
        """Publish ``values`` on ``topic``: a ``double_list`` for a float64 array, else a
        ``float_list``."""
        self._require_id()
        data = M.TopicData()
        data.topic_data_record.topic = topic
        values = np.asarray(values)
        if values.dtype == np.float64:
            data.topic_data_record.double_list.elements.extend(values.tolist())
        else:
            data.topic_data_record.float_list.elements.extend(values.astype(np.float32).tolist())
        self._dealer.send(data.SerializeToString(), copy=False)

    def publish_many(self, records: list[tuple[str, np.ndarray]]) -> None:
        for topic, values in records:
            self.publish(topic, values)

    def receive(self, timeout: float) -> list[Record]:
        """Records that arrive within ``timeout`` seconds (returns as soon as any are there).

        Answers PINGs, skips records that are not float or double lists (logged), and notes a dropped
        connection for :meth:`keepalive`."""
        self._require_id()
        events = dict(self._poller.poll(int(timeout * 1000)))
        if self._monitor in events:
            self._monitor.recv_multipart()
            log.warning("the master's topic-data connection dropped")
            self._dropped = True
        out: list[Record] = []
        while self._dealer.poll(0):
            frames = self._dealer.recv_multipart()
            self._heard = time.monotonic()
            payload = frames[-1]
            if payload == PING:
                self._dealer.send(PONG)
                continue
            record = self._decode(payload)
            if record is not None:
                out.append(record)
        return out

    def _decode(self, payload: bytes) -> Record | None:
        data = M.TopicData()
        try:
            data.ParseFromString(payload)
        except Exception:  # noqa: BLE001 - protobuf's DecodeError; a bad message is skipped
            log.warning("a topic-data message that is not a TopicData (%d bytes) was skipped", len(payload))
            return None
        kind = data.WhichOneof("type")
        if kind == "error":
            log.warning("the master reports: %s: %s", data.error.title, data.error.message)
            return None
        if kind != "topic_data_record":
            return None
        rec = data.topic_data_record
        kind = rec.WhichOneof("type")
        if kind == "float_list":
            return Record(rec.topic, np.asarray(rec.float_list.elements, dtype=np.float32))
        if kind == "double_list":
            return Record(rec.topic, np.asarray(rec.double_list.elements, dtype=np.float64))
        log.warning("%s: a %s record was skipped (expected float_list or double_list)", rec.topic, kind)
        return None

    def keepalive(self) -> bool:
        """Make sure the master still knows this client and its subscriptions; call it often
        (it is cheap).

        After ``liveness`` seconds without a message from the master, or at once when the
        topic-data connection dropped, it asks the master (an empty subscription request,
        which fails for a client the master does not know). A master that restarted gets a
        new registration under the same id and the subscriptions again. Returns False while
        that does not succeed; it tries again ``liveness`` seconds later."""
        now = time.monotonic()
        due = self._dropped or self._resubscribe or now - self._heard > self.liveness
        if not due:
            return True
        if now < self._next_probe:
            return False
        self._next_probe = now + self.liveness  # back off while the master does not answer
        try:
            if self._resubscribe:
                self._subscribe(self.topics, self.regexps)
            else:
                self._subscribe([], [])
            self._dropped = self._resubscribe = False
            self._heard = time.monotonic()
            return True
        except UbiiError as exc:
            if "no client registered" not in str(exc):
                log.info("the master does not answer: %s", exc)
                return False
        try:
            self.register()
        except UbiiError as exc:
            log.info("registering again failed: %s", exc)
            return False
        self._dropped = False
        self.reconnects += 1
        log.warning("the master had forgotten this client (restarted?): registered again as %s", self.id)
        return True

    def close(self, deregister: bool = True) -> None:
        if deregister:
            self.deregister()
        self._close_dealer()

    def __enter__(self) -> "UbiiClient":
        self.register()
        return self

    def __exit__(self, *exc) -> None:
        self.close()
