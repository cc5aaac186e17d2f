"""Live mode: stream a run of the control loop to the viewer page while it runs.

:class:`LiveHook` is a per-step hook for :func:`actnet.sim.loop.run` (``hooks=[...]``): before
the physics of step ``t`` it waits until ``t · dt`` seconds of wall time have passed since the
run started (real-time pacing), then publishes frame ``t`` (groundtruth ``g_t``, follower
``s_t`` and its errors against ``g_{t-1}``) in the rollout file's frame layout. After the run,
:meth:`LiveHook.finish` publishes the last frame ``s_T`` and the run's summary. Runs without
the hook are untouched (the default path of ``actnet simulate`` stays as fast as it is).

:class:`LiveView` ties it to a :class:`~actnet.view.server.ViewerServer` with a live channel:
``actnet simulate CLIP --view``.
"""

from __future__ import annotations

import base64
import json
import signal
import threading
import time
from collections.abc import Callable

import numpy as np

from .. import transforms as tf
from ..rig import BONES, PARENTS, Rig
from ..sim.rollout import FIELDS, VERSION, frame_dtype, trajectory_frames
from .server import DEFAULT_HOST, DEFAULT_PORT, LiveChannel, ViewerServer, open_in_browser, wait_for

_FIELDS = [{"name": k, "shape": list(v[0]), "unit": v[1]} for k, v in FIELDS.items()]


def live_header(rig: Rig, *, dt: float, num_frames: int, clip: str, controller: str, latency_steps: int, break_threshold: float) -> dict:
    """The header of a live run: a rollout file's header (docs/ROLLOUT.md) before the run's
    summary is known; ``num_frames`` is the number of frames the run will have."""
    return {
        "format": "actnet-rollout",
        "version": VERSION,
        "dt": dt,
        "num_frames": num_frames,
        "bones": list(BONES),
        "parents": list(PARENTS),
        "rig": rig.to_dict(),
        "clip": clip,
        "controller": controller,
        "latency_steps": latency_steps,
        "break_threshold_m": break_threshold,
        "summary": {},
        "fields": _FIELDS,
        "live": True,
    }


class LiveHook:
    """Per-step hook publishing each frame to ``channel`` as it is produced.

    Args:
        realtime: wait so that step ``t`` starts ``t · dt`` s after the run did (False: as fast
            as possible, for tests of the feed itself).
        stop, on_stop: once ``stop`` is set, ``on_stop()`` is called at the next step (it
            raises to end the run).
    """

    def __init__(
        self,
        channel: LiveChannel,
        rig: Rig,
        *,
        clip: str,
        controller: str,
        latency_steps: int = 0,
        break_threshold: float = 0.05,
        realtime: bool = True,
        stop: threading.Event | None = None,
        on_stop: Callable[[], None] | None = None,
    ) -> None:
        self.channel = channel
        self.stop, self.on_stop = stop, on_stop
        self.rig = rig
        self.info = dict(clip=clip, controller=controller, latency_steps=latency_steps, break_threshold=break_threshold)
        self.realtime = realtime
        self._frame = np.zeros(1, dtype=frame_dtype(_FIELDS))
        self.frames_sent = 0

    def reset(self, num_steps: int, scene) -> None:
        self.dt = float(scene.model.opt.timestep)
        self.header = live_header(self.rig, dt=self.dt, num_frames=num_steps + 1, **self.info)
        self.channel.publish("run", json.dumps(self.header, separators=(",", ":")), new_run=True)
        self._prev_pos: np.ndarray | None = None
        self._prev_quat: np.ndarray | None = None
        self.frames_sent = 0
        self._t0 = time.perf_counter()

    def __call__(self, step: int, scene) -> None:
        if self.realtime:
            wait = self._t0 + step * self.dt - time.perf_counter()
            if wait > 0:
                if self.stop is not None:
                    self.stop.wait(wait)
                else:
                    time.sleep(wait)
        if self.stop is not None and self.stop.is_set() and self.on_stop is not None:
            self.on_stop()
        ids = scene.groundtruth_mocap_ids
        d = scene.data
        g_pos, g_quat = d.mocap_pos[ids], d.mocap_quat[ids]
        q = scene.follower_qpos
        f = self._frame[0]
        f["time"] = step * self.dt
        f["groundtruth_pos"] = g_pos
        f["groundtruth_quat"] = g_quat
        f["follower_pos"] = q[:, :3]
        f["follower_quat"] = q[:, 3:]
        if self._prev_pos is not None:
            f["pos_err"] = np.linalg.norm(q[:, :3] - self._prev_pos, axis=-1)
            f["rot_err"] = np.degrees(tf.quat_between(self._prev_quat, q[:, 3:]))
            f["contact"] = float(d.ncon > 0)
        else:
            f["pos_err"] = 0.0
            f["rot_err"] = 0.0
            f["contact"] = 0.0
        f["gap"] = self.rig.joint_gaps(q[:, :3], q[:, 3:]) if step > 0 else 0.0
        self._prev_pos, self._prev_quat = g_pos.copy(), g_quat.copy()
        self._send(self._frame)

    def finish(self, traj, metrics, summary: dict) -> None:
        """Publish the run's last frame (the state after the last step) and its summary."""
        self._send(trajectory_frames(traj, metrics)[-1:])
        self.channel.publish("end", json.dumps(summary))

    def _send(self, frames: np.ndarray) -> None:
        self.channel.publish("frames", base64.b64encode(frames.tobytes()).decode("ascii"))
        self.frames_sent += len(frames)


class LiveView:
    """A viewer server with a live channel, and hooks that stream runs to it.

    ``LiveView.start()`` serves the page (and opens a browser) and takes over Ctrl-C and
    SIGTERM: :meth:`hook` makes the hook for one run (the first waits up to ``wait_s`` for a
    page to connect, so it sees the run from its start); :meth:`serve_until_stopped` keeps the
    page served after the runs until a signal. A signal during a run stops it at the next step:
    the server is closed and the process exits with 128 + the signal number (130 for Ctrl-C,
    143 for SIGTERM), without a traceback; after the runs it ends :meth:`serve_until_stopped`.
    """

    def __init__(self, server: ViewerServer, channel: LiveChannel, log: Callable[[str], None], wait_s: float = 10.0) -> None:
        self.server, self.channel, self.log, self.wait_s = server, channel, log, wait_s
        self.stop = threading.Event()
        self.signum: int | None = None
        self._waited = False
        self._closed = False
        self._previous: dict = {}

    @classmethod
    def start(
        cls,
        *,
        open_browser: bool = True,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        log: Callable[[str], None] = print,
        wait_s: float = 10.0,
    ) -> "LiveView":
        channel = LiveChannel()
        server = ViewerServer(host=host, port=port, live=channel, title="actnet viewer: live run")
        view = cls(server, channel, log, wait_s)
        view._take_signals()
        server.start()
        if not server.built:
            log("warning: the viewer page is not built; run `make web` in the checkout")
        log(f"actnet viewer: {server.url} (live)")
        if open_browser:
            open_in_browser(server.url, log)
        return view

    def _take_signals(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return

        def handler(signum, frame) -> None:
            self.signum = signum
            self.stop.set()

        for s in (signal.SIGINT, signal.SIGTERM):
            self._previous[s] = signal.getsignal(s)
            signal.signal(s, handler)

    def _stop_run(self) -> None:
        """Called at a step once a signal came: close everything and exit."""
        self.close()
        self.log("interrupted: the live run was stopped")
        raise SystemExit(128 + int(self.signum or signal.SIGINT))

    def hook(self, clip, controller: str, latency_steps: int, break_threshold: float) -> LiveHook:
        if not self._waited:
            self._waited = True
            if not self.channel.viewer_connected.is_set():
                self.log(f"waiting up to {self.wait_s:g} s for the page at {self.server.url} to connect…")
                deadline = time.monotonic() + self.wait_s
                while not self.channel.viewer_connected.wait(0.1) and not self.stop.is_set() and time.monotonic() < deadline:
                    pass
        if self.stop.is_set():
            self._stop_run()
        return LiveHook(
            self.channel, clip.rig, clip=clip.label, controller=controller,
            latency_steps=latency_steps, break_threshold=break_threshold, stop=self.stop, on_stop=self._stop_run,
        )  # fmt: skip

    def serve_until_stopped(self) -> None:
        """After the runs: keep serving until Ctrl-C or SIGTERM."""
        try:
            if not self.stop.is_set():
                self.log(f"runs finished; the viewer stays at {self.server.url}; Ctrl-C to stop")
            wait_for(self.stop)
        finally:
            self.close()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.server.stop()
        for s, h in self._previous.items():
            signal.signal(s, h)
        self.log("viewer stopped")
