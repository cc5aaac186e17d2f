"""``actnet ubii``: a model bundle as a Ubi Interact service, the thesis's way.

The thesis's Unity client published each physics step's features on a Ubi topic and read the
network's velocities from another (its ``TensorflowEvaluateService``). The bridge does that
with a bundle:

- in: a ``TopicDataRecord`` on an input topic whose ``float_list`` (or ``double_list``) is
  ``[time step, F features]`` (F = the bundle's features per step, 96 for 16 bones);
- out: ``[time step, 6·bones velocities]`` on the matching output topic (m/s, rad/s), in the
  same list type;
- it answers only steps newer than the last one it answered on that topic (older or repeated
  steps are counted as stale and dropped), and keeps one input window per input topic; a
  topic silent for ``forget_after`` seconds is forgotten (a new session may count from 0).

Topics may hold ``*`` (one path segment): ``/avatar/*/state`` → ``/avatar/*/action`` serves
every avatar that publishes, each with its own window, and answers ``/avatar/7/state`` on
``/avatar/7/action``. With ``frame="unity"`` (the default, what the thesis's client sent)
features and velocities are in Unity's convention and converted at the boundary, as for a
``frame: "unity"`` session of ``actnet serve`` (see :mod:`actnet.serve.convert`).

A jointed-body policy bundle (``actnet train-jointed``) is served the same way: in,
``[time step, O observation]`` (the raw observation of ``actnet/JointedTrack-v0``, O = 151,
55 more per entry of the bundle's ``observation.lookahead``, 37 more for a bundle that
observes the previous action); out, ``[time step, A action]`` (A = 37, in [-1, 1]); actnet's frame only (``frame="world"``,
its default for such a bundle). Ubi has no handshake to declare layouts in: a record of the
wrong length is rejected and counted.
"""

from __future__ import annotations

import logging
import re
from collections import deque
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..nn.bundle import Bundle
from ..nn.policy_bundle import PolicyBundle
from ..nn.windows import History
from ..serve.model import served_model
from .client import Record, UbiiClient

log = logging.getLogger("actnet.ubii")


class TopicRoute:
    """Input topic pattern → output topic pattern; ``*`` matches one path segment.

    >>> TopicRoute("/avatar/*/state", "/avatar/*/action").output("/avatar/7/state")
    '/avatar/7/action'
    """

    def __init__(self, input_topic: str, output_topic: str) -> None:
        if not input_topic or not output_topic:
            raise ValueError("--input-topic and --output-topic must not be empty")
        if input_topic == output_topic:
            raise ValueError(f"the input and output topics are the same ({input_topic!r}): the bridge would answer itself")
        if input_topic.count("*") != output_topic.count("*"):
            raise ValueError(f"--input-topic {input_topic!r} and --output-topic {output_topic!r} must hold the same number of '*'")
        self.input_topic = input_topic
        self.output_topic = output_topic
        self.wildcard = "*" in input_topic
        parts = [re.escape(p) for p in input_topic.split("*")]
        self.regexp = "^" + "([^/]+)".join(parts) + "$"
        self._match = re.compile(self.regexp).match
        out_parts = [re.escape(p) for p in output_topic.split("*")]
        self._is_output = re.compile("^" + "([^/]+)".join(out_parts) + "$").match
        probe = output_topic.replace("*", "\0")  # a segment no literal part can equal
        if self._match(probe):
            raise ValueError(f"--output-topic {output_topic!r} is itself an input topic of {input_topic!r}: the bridge would answer its own answers")

    def is_output(self, topic: str) -> bool:
        """Whether ``topic`` is one the bridge publishes on."""
        return self._is_output(topic) is not None

    def output(self, topic: str) -> str | None:
        """The output topic answering ``topic``, or None if ``topic`` is not an input."""
        m = self._match(topic)
        if m is None or self.is_output(topic):
            return None
        out = self.output_topic
        for segment in m.groups():
            out = out.replace("*", segment, 1)
        return out


@dataclass
class BridgeStats:
    """What the bridge counted since it started."""

    records: int = 0  # input records received
    answered: int = 0  # velocity records published
    stale: int = 0  # steps not newer than the last answered on their topic
    rejected: dict = field(default_factory=dict)  # reason → count (wrong length, NaN/Inf, ...)
    inference_ms: deque = field(default_factory=lambda: deque(maxlen=10_000))  # the last batches

    def reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def summary(self, avatars: int) -> dict:
        """The counts and inference percentiles, with the number of ``avatars`` known now."""
        ms = np.asarray(self.inference_ms)
        p = (lambda q: round(float(np.percentile(ms, q)), 3)) if len(ms) else (lambda q: None)
        return {"records": self.records, "answered": self.answered, "stale": self.stale, "rejected": dict(self.rejected),
                "avatars": avatars, "inference_p50_ms": p(50), "inference_p99_ms": p(99)}  # fmt: skip


class _Avatar:
    __slots__ = ("history", "last_step", "output", "seen")

    def __init__(self, seq: int, width: int, output: str) -> None:
        self.history = History(seq, width)
        self.last_step = -np.inf
        self.output = output
        self.seen = time.monotonic()


class UbiiBridge:
    """Answers input records with the bundle's velocities (see the module docstring).

    Args:
        bundle: a :class:`~actnet.nn.bundle.Bundle`, a
            :class:`~actnet.nn.policy_bundle.PolicyBundle` or a bundle directory of either kind.
        route: which topics are inputs and where their answers go.
        frame: ``"unity"`` or ``"world"`` (actnet's frame) for features and velocities
            (default: ``"unity"`` for a free-body bundle, ``"world"`` for a policy bundle).
        threads: ONNX Runtime intra-op threads.
        forget_after: seconds; an avatar whose topic was silent this long is forgotten (its
            window and last step), so a client that starts counting from 0 again after a
            pause is answered, and topics that come and go hold no memory.
    """

    def __init__(self, bundle: Bundle | PolicyBundle | str | Path, route: TopicRoute, frame: str | None = None, threads: int = 1, forget_after: float = 5.0) -> None:
        self.model = served_model(bundle, threads)
        self.bundle = self.model.bundle
        self.converter = self.model.converter(frame or ("unity" if "unity" in self.model.frames else "world"))  # the thesis's client spoke Unity's
        self.route = route
        self.seq = self.model.seq_length
        self.width = self.model.num_inputs
        if not forget_after > 0:
            raise ValueError(f"forget_after must be > 0 seconds, got {forget_after}")
        self.forget_after = forget_after
        self.avatars: dict[str, _Avatar] = {}
        self.stats = BridgeStats()
        self._swept = time.monotonic()

    def handle(self, records: list[Record]) -> list[tuple[str, np.ndarray]]:
        """The ``(output topic, [step, velocities])`` answers to ``records``, in one ONNX call.

        Records of other topics are ignored; bad ones are counted in ``stats.rejected`` and
        logged, never raised: one client's bad input does not stop the others."""
        self._forget_silent()
        batch: list[tuple[_Avatar, float, np.ndarray, np.dtype]] = []
        for rec in records:
            avatar = self._avatar(rec.topic)
            if avatar is None:
                continue
            self.stats.records += 1
            row = self._check(rec)
            if row is None:
                continue
            step = float(rec.values[0])
            if step <= avatar.last_step:
                self.stats.stale += 1
                continue
            avatar.last_step = step
            batch.append((avatar, step, avatar.history.push(self.converter.features_in(row)).copy(), rec.values.dtype))
        if not batch:
            return []
        t0 = time.perf_counter()
        y = self.model.predict(np.stack([b[2] for b in batch]))
        self.stats.inference_ms.append((time.perf_counter() - t0) * 1e3)
        y = self.converter.velocities_out(y)
        self.stats.answered += len(batch)
        # Answered in the list type asked in (float_list → float32, double_list → float64).
        return [(avatar.output, np.concatenate([[step], y[i]]).astype(dtype)) for i, (avatar, step, _, dtype) in enumerate(batch)]

    def _forget_silent(self) -> None:
        now = time.monotonic()
        if now - self._swept < min(1.0, self.forget_after):
            return
        self._swept = now
        for topic in [t for t, a in self.avatars.items() if now - a.seen > self.forget_after]:
            log.info("%s silent for %.0f s: forgotten", topic, self.forget_after)
            del self.avatars[topic]

    def _avatar(self, topic: str) -> _Avatar | None:
        avatar = self.avatars.get(topic)
        if avatar is not None:
            avatar.seen = time.monotonic()
        if avatar is None:
            output = self.route.output(topic)
            if output is None:
                return None
            avatar = self.avatars[topic] = _Avatar(self.seq, self.width, output)
            log.info("new avatar on %s (answers on %s)", topic, output)
        return avatar

    def _check(self, rec: Record) -> np.ndarray | None:
        if len(rec.values) != 1 + self.width:
            what = "features" if self.model.body_kind == "free" else "observations"
            self._reject(rec.topic, "length", f"expected [time step, {self.width} {what}] = {1 + self.width} floats, got {len(rec.values)}")
            return None
        if not np.isfinite(rec.values).all():
            self._reject(rec.topic, "non-finite", "NaN or Inf in the record")
            return None
        return rec.values[1:]

    def _reject(self, topic: str, reason: str, message: str) -> None:
        self.stats.reject(reason)
        if self.stats.rejected[reason] <= 5 or self.stats.rejected[reason] % 1000 == 0:
            log.warning("%s: record rejected (%s); %d so far", topic, message, self.stats.rejected[reason])

    def summary(self) -> dict:
        return self.stats.summary(len(self.avatars))

    def subscribe(self, client: UbiiClient) -> None:
        """Subscribe ``client`` (registered) to the input topic(s)."""
        if self.route.wildcard:
            client.subscribe(regexps=[self.route.regexp])
        else:
            client.subscribe(topics=[self.route.input_topic])

    def serve(self, client: UbiiClient, should_stop=lambda: False, poll: float = 0.05) -> None:
        """Answer until ``should_stop()`` is true (``client`` registered and subscribed, see
        :meth:`subscribe`); survives master restarts (:meth:`UbiiClient.keepalive`)."""
        while not should_stop():
            if not client.keepalive():
                time.sleep(poll)
                continue
            answers = self.handle(client.receive(poll))
            client.publish_many(answers)
