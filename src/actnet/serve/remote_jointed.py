"""A jointed policy served by ``actnet serve POLICY_BUNDLE``, driving the jointed body's servos
in real time: ``actnet simulate --body jointed --controller remote:ws://HOST:PORT``.

The client speaks protocol 2 and declares the body and the layouts it computes (this actnet's
jointed body, :func:`actnet.nn.policy_bundle.expected_layouts`: the observation with or
without the previous action, looking ahead by each of :data:`REMOTE_LOOKAHEADS`, as
``observation.column_sets``): a server running another body
or another observation refuses at HELLO (LAYOUT_MISMATCH) instead of returning actions for
the wrong joints. The servo gains, the action's scale, the steps, the lookahead and whether
the observation ends with the previous action come from the WELCOME.

Once per control step it observes as the in-process :class:`~actnet.control.jointed_network.
JointedPolicyController` does, sends the observation as the STATE of that control step, and
waits for its ACTION until the step's deadline (one control step unless given); in time, the
servos' targets take it, as in-process (so the same steps); late, the previous action is held
and the step counted as missed. Paced: control step k starts no earlier than ``k·dt`` after
:meth:`reset` on the wall clock.
"""

from __future__ import annotations

import time

from ..control.jointed_network import ServoReferenceController, check_steps
from ..nn.policy_bundle import expected_layouts
from ..sim.joint_space import JointReference
from ..sim.jointed_body import JointedBody
from ..sim.jointed_loop import JointObservation
from ..sim.servo import ACTION_TARGETS, ServoGains
from . import protocol as P
from .client import Client, RemoteStats, ServerError, request_in_time

#: The lookaheads (control steps, :class:`~actnet.data.proprio.JointedFeatureSpec`) whose
#: observations the client offers to compute: none, and ``distill-jointed --lookahead 3,10``'s.
REMOTE_LOOKAHEADS: tuple[tuple[int, ...], ...] = ((), (3, 10))


class RemoteJointedController(ServoReferenceController):
    """The servos driven by a policy on an inference server (see the module docstring).

    Args:
        url: ``ws://HOST:PORT`` of ``actnet serve POLICY_BUNDLE``.
        token: the server's token, if it has one.
        pace: wait for each control step's time on the wall clock (False: as fast as answers come).
        deadline: s a control step waits for its ACTION (default: one control step).
        session: this avatar's session id.
        timeout: s to connect and for the WELCOME.
    """

    def __init__(self, url: str, token: str | None = None, pace: bool = True, deadline: float | None = None, session: int = 0, timeout: float = 5.0) -> None:
        body, observation, action = expected_layouts()  # this actnet's body: kind, root, joints, observation set
        layouts = {(previous, ahead): expected_layouts(previous, ahead)[1] for ahead in REMOTE_LOOKAHEADS for previous in (False, True)}
        action_layout = {"columns": action, "kinds": list(ACTION_TARGETS)}  # the server's kind must be one this controller applies
        self.client = _connect(url, token, timeout, body, {"column_sets": list(layouts.values())}, observation, action_layout)
        try:
            welcome = self.client.welcome
            body = welcome["body"]
            super().__init__(ServoGains(**body["servo"]), float(welcome["action"]["scale_rad"]))
            self.control_dt, self.physics_dt = float(body["control_dt"]), float(body["physics_dt"])
            self.latency_steps = int(welcome["observation"].get("latency_steps", 0))
            self.action_kind = welcome["action"].get("kind", "pd")
            columns = welcome["observation"].get("columns")
            self.previous_action, self.lookahead = next((k for k, v in layouts.items() if v == columns), (False, ()))
            if self.action_kind not in ACTION_TARGETS:
                raise ValueError(f"{url}: the served policy's action kind {self.action_kind!r} is not one this actnet drives ({', '.join(ACTION_TARGETS)})")
        except Exception:
            self.client.close()
            raise
        self.name = f"remote:{url}"
        self.pace, self.deadline, self.session = pace, deadline, session
        self.stats = RemoteStats()
        self._t0 = 0.0

    def reset(self, body: JointedBody, reference: JointReference) -> None:
        check_steps(self.name, self.control_dt, self.physics_dt, body)
        super().reset(body, reference)
        self.client.reset(self.session)  # a new run: the server forgets the session's last step
        self.stats = RemoteStats()
        self._t0 = time.perf_counter()

    def decide(self, obs: JointObservation) -> None:
        k = obs.step // self.substeps  # the control step: the STATE's step
        if self.pace:
            wait = self._t0 + k * self.control_dt - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
        deadline = self.deadline if self.deadline is not None else self.control_dt
        got = request_in_time(self.client, self.session, k, self.policy_observation(obs)[0], deadline, self.stats)
        if got is not None:
            self.action[:] = got.values  # the action row

    def summary(self) -> dict:
        """Round trips (ms) and missed deadlines of the last run."""
        return self.stats.summary()

    def close(self) -> None:
        self.client.close()


def _connect(url: str, token: str | None, timeout: float, body: dict, observation_sets: dict, plain: list[str], action: dict) -> Client:
    """A protocol-2 client declaring the observation layouts it computes
    (``observation_sets``); a server of an actnet from before ``column_sets`` refuses that
    field (LAYOUT_MISMATCH naming it, "this server's is None"): then it connects again with
    the ``plain`` layout alone, which such a server serves."""
    try:
        return Client(url, token=token, timeout=timeout, protocol=2, body=body, observation=observation_sets, action=action)
    except ServerError as exc:
        if exc.code != P.ErrorCode.LAYOUT_MISMATCH or "observation.column_sets: this server's is None" not in str(exc):
            raise
    return Client(url, token=token, timeout=timeout, protocol=2, body=body, observation=plain, action=action)
