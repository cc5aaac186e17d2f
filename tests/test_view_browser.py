"""The viewer page in headless Chromium, served by the real ``actnet view`` / ``actnet simulate
--view`` commands, showing real rollouts. Needs Debian's chromium (/usr/bin/chromium, or
$ACTNET_CHROMIUM), node and the built web part (``make web``); without them the tests fail
and say what to install.

Screenshots are kept in out/test-artifacts/. With ACTNET_VIEWER_SCREENSHOT=PATH the
side-by-side test also writes the README's screenshot there (docs/viewer.png).
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import re
import shutil
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from actnet.sim.rollout import MAGIC, read_rollout

REPO = Path(__file__).resolve().parents[1]
WEB = REPO / "web"
DRIVER = WEB / "test" / "browser" / "driver.mjs"
STATIC = REPO / "src" / "actnet" / "view" / "static" / "index.html"
ARTIFACTS = REPO / "out" / "test-artifacts"
ACTNET = str(Path(sys.executable).with_name("actnet"))
CHROMIUM = os.environ.get("ACTNET_CHROMIUM", "/usr/bin/chromium")
URL_LINE = re.compile(r"actnet viewer: (http://\S+/)")


def _require_tools() -> None:
    missing = []
    if not Path(CHROMIUM).exists():
        missing.append(f"chromium at {CHROMIUM} (apt-get install chromium, or set ACTNET_CHROMIUM)")
    if not shutil.which("node"):
        missing.append("node (Node.js 20)")
    if not (WEB / "node_modules" / "playwright-core").is_dir() or not STATIC.is_file():
        missing.append("the built web part (run `make web`: npm ci + the build in web/)")
    if missing:
        pytest.fail("the browser tests need " + "; ".join(missing), pytrace=False)


# ---------------------------------------------------------------------------------- browser
class Browser:
    """Drives headless Chromium through web/test/browser/driver.mjs (JSON lines)."""

    def __init__(self, log: str = "driver.log") -> None:
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        self.log_name = log  # the driver's stderr, in out/test-artifacts/ (one file per test module)
        self._log = (ARTIFACTS / log).open("w")
        self.proc = subprocess.Popen(
            ["node", str(DRIVER)], cwd=WEB, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log, text=True, bufsize=1
        )
        self._replies: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        self._id = 0
        ready = self._replies.get(timeout=60)
        if not ready.get("ready"):
            raise RuntimeError(f"the browser driver did not start: {ready}")

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                self._replies.put(json.loads(line))
            except json.JSONDecodeError:
                self._replies.put({"ok": False, "error": f"driver said: {line.strip()}"})
        self._replies.put({"ok": False, "error": f"the browser driver exited (see out/test-artifacts/{self.log_name})"})

    def call(self, cmd: str, timeout: float = 60, **args):
        self._id += 1
        self.proc.stdin.write(json.dumps({"id": self._id, "cmd": cmd, **args}) + "\n")
        self.proc.stdin.flush()
        try:
            reply = self._replies.get(timeout=timeout)
        except queue.Empty:
            raise TimeoutError(f"browser command {cmd} took more than {timeout} s") from None
        if not reply.get("ok"):
            raise AssertionError(f"browser {cmd} {args}: {reply.get('error')}")
        return reply["result"]

    def open(self, url: str, **kw) -> "Page":
        return Page(self, self.call("open", url=url, **kw)["page"])

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.proc.stdin.close()
            self.proc.wait(timeout=20)
        if self.proc.poll() is None:
            self.proc.kill()
        self._log.close()


class Page:
    def __init__(self, browser: Browser, pid: int) -> None:
        self.b, self.id = browser, pid

    def eval(self, expr: str, timeout: float = 60):
        return self.b.call("eval", timeout=timeout, page=self.id, expr=expr)

    def wait(self, expr: str, timeout: float = 20):
        return self.b.call("wait", timeout=timeout + 10, page=self.id, expr=expr, timeout_ms=int(timeout * 1000))

    def state(self) -> dict:
        return self.eval("window.actnetViewer.state")

    def click(self, selector: str, **position) -> None:
        self.b.call("click", page=self.id, selector=selector, position=position or None)

    def upload(self, selector: str, path: Path) -> None:
        self.b.call("upload", page=self.id, selector=selector, path=str(path))

    def press(self, key: str) -> None:
        self.b.call("press", page=self.id, key=key)

    def screenshot(self, name: str, selector: str | None = None) -> Path:
        path = ARTIFACTS / f"{name}.png"
        self.b.call("screenshot", page=self.id, path=str(path), selector=selector)
        return path

    def errors(self) -> list[dict]:
        """Console errors and uncaught exceptions on the page so far."""
        return [m for m in self.b.call("console", page=self.id) if m["type"] in ("error", "pageerror")]

    def close(self) -> None:
        self.b.call("close", page=self.id)


# ---------------------------------------------------------------------------------- pixels
def load_rgb(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB")).astype(np.int32)


def colour_masks(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Boolean masks of the groundtruth blue and the follower orange (any shading)."""
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    blue = (b > 100) & (b > r + 50) & (b > g + 20)
    orange = (r > 120) & (r > g + 25) & (g > b + 15) & (r > b + 80)
    return blue, orange


def centroid_x(mask: np.ndarray) -> float:
    return float(np.nonzero(mask)[1].mean())


# ---------------------------------------------------------------------------------- servers
class Served:
    """An ``actnet`` command serving the viewer; its address from its output."""

    def __init__(self, *args: str, timeout: float = 60) -> None:
        self.proc = subprocess.Popen([ACTNET, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []
        self._url: queue.Queue = queue.Queue()
        for stream in (self.proc.stdout, self.proc.stderr):
            threading.Thread(target=self._read, args=(stream,), daemon=True).start()
        try:
            self.url = self._url.get(timeout=timeout)
        except queue.Empty:
            self.stop()
            raise AssertionError(f"actnet {' '.join(args)} printed no address:\n" + "\n".join(self.lines)) from None

    def _read(self, stream) -> None:
        for line in stream:
            self.lines.append(line.rstrip())
            m = URL_LINE.search(line)
            if m:
                self._url.put(m.group(1))

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 15) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                raise AssertionError(f"the server did not stop within {timeout} s of signal {sig}") from None
        return self.proc.returncode


@contextlib.contextmanager
def served(*args: str):
    s = Served(*args)
    try:
        yield s
    finally:
        s.stop()


def _simulate(out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([ACTNET, "simulate", "walk", "--seconds", "4", "--out", str(out), "--json", *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def long_rollout(src: Path, dst: Path, frames: int) -> Path:
    """A rollout of ``frames`` frames (minutes) made by repeating the frames of ``src``."""
    r = read_rollout(src)
    header = dict(r.header)
    header["num_frames"] = frames
    header["clip"] = f"{header['clip']} (repeated to {frames} frames)"
    reps = -(-frames // len(r.frames))
    data = np.tile(np.asarray(r.frames), reps)[:frames].copy()
    data["time"] = np.arange(frames) * r.dt
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-(16 + len(text)) % 8)
    dst.write_bytes(struct.pack("<8sII", MAGIC, 1, len(text)) + text + data.tobytes())
    return dst


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    _require_tools()
    d = tmp_path_factory.mktemp("viewer")
    a, b = d / "walk.rollout", d / "walk_latency1.rollout"
    procs = [_simulate(a), _simulate(b, "--latency-steps", "1", "--break-threshold", "0.01")]
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    corrupt = d / "corrupt.rollout"
    corrupt.write_bytes(a.read_bytes()[:-500])
    return {"a": a, "b": b, "corrupt": corrupt, "dir": d}


@pytest.fixture(scope="module")
def browser(files):
    b = Browser()
    yield b
    b.close()


@pytest.fixture(scope="module")
def pair(files):
    """`actnet view A B` for the whole module."""
    with served("view", str(files["a"]), str(files["b"]), "--no-browser", "--port", "0") as s:
        yield s


def _ready(page: Page, panels: int = 1, timeout: float = 30) -> dict:
    page.wait(
        f"(() => {{ const s = window.actnetViewer && window.actnetViewer.state; return s && s.panels.length >= {panels} "
        f"&& s.panels.every(p => p.complete || p.error) && s.renders > 0 && s.plotDraws > 0; }})()",
        timeout,
    )
    return page.state()


def _no_errors(page: Page) -> None:
    errors = page.errors()
    assert not errors, f"console errors on the page: {errors}"


# ---------------------------------------------------------------------------------- tests
def test_page_shows_both_avatars_in_their_colours_and_plays(browser, pair, files):
    page = browser.open(pair.url + "?rollout=rollouts/0/walk.rollout")
    s = _ready(page)
    assert [p["name"] for p in s["panels"]] == ["walk.rollout"]
    assert s["playing"], "the page starts playing when the data is in"
    page.eval("window.actnetViewer.pause(), window.actnetViewer.seek(0)")
    page.wait("window.actnetViewer.state.frame === 0")
    first = page.state()["panels"][0]["follower"]
    shot0 = load_rgb(page.screenshot("single_frame0", "#view3d"))
    blue, orange = colour_masks(shot0)
    assert blue.sum() > 3000 and orange.sum() > 3000, f"blue {blue.sum()}, orange {orange.sum()} pixels"
    assert centroid_x(blue) < centroid_x(orange), "side by side: groundtruth (blue) left of the follower (orange)"
    # Neither avatar is tiny: each spans a good part of the view's height.
    for mask in (blue, orange):
        rows = np.nonzero(mask.any(axis=1))[0]
        assert rows.max() - rows.min() > 0.4 * mask.shape[0]

    page.click("#play")
    page.wait("window.actnetViewer.state.frame >= 40", timeout=20)
    page.click("#play")  # pause
    s = page.state()
    assert not s["playing"] and s["frame"] >= 40
    # The page shows the frame it says it is on. (The walk is cyclic: how far the follower is
    # from its first pose depends on where in the step the pause lands, so compare with the file.)
    recorded = np.asarray(read_rollout(files["a"]).frames["follower_pos"])
    shown = np.asarray(s["panels"][0]["follower"]).reshape(-1, 3)
    np.testing.assert_allclose(shown, recorded[s["frame"]], atol=1e-5)
    np.testing.assert_allclose(np.asarray(first).reshape(-1, 3), recorded[0], atol=1e-5)
    # Mid-step, half a step from the first pose, the orange pixels are elsewhere.
    renders = s["renders"]
    page.eval("window.actnetViewer.seek(0.24)")
    page.wait(f"window.actnetViewer.state.frame === 12 && window.actnetViewer.state.renders > {renders}")
    shot1 = load_rgb(page.screenshot("single_played", "#view3d"))
    _, orange1 = colour_masks(shot1)
    assert (orange1 != orange).sum() > 200, "the orange pixels moved"
    assert page.eval("document.getElementById('VRButton') !== null"), "the Enter VR button is there"
    assert re.search(r"VR", page.eval("document.getElementById('VRButton').textContent"))
    _no_errors(page)
    page.close()


def test_step_button_advances_exactly_one_frame(browser, pair):
    page = browser.open(pair.url + "?rollout=rollouts/0/walk.rollout")
    _ready(page)
    page.click("#play")  # pause (it autoplays)
    page.eval("window.actnetViewer.pause(), window.actnetViewer.seek(0.2)")  # frame 10 at 50 Hz

    def readout() -> int:
        text = page.eval("document.getElementById('readout').textContent")
        m = re.match(r"frame (\d+) / (\d+) · ([\d.]+) s / ([\d.]+) s", text)
        assert m, text
        return int(m.group(1))

    page.wait("window.actnetViewer.state.frame === 10")
    page.wait("document.getElementById('readout').textContent.startsWith('frame 10 /')")
    pos10 = page.state()["panels"][0]["follower"]
    page.click("#step")
    page.wait("document.getElementById('readout').textContent.startsWith('frame 11 /')")
    assert readout() == 11 and page.state()["frame"] == 11
    for _ in range(5):
        page.click("#step")
    page.wait("document.getElementById('readout').textContent.startsWith('frame 16 /')")
    assert page.state()["frame"] == 16 and not page.state()["playing"]
    page.click("#stepback")
    page.wait("window.actnetViewer.state.frame === 15")
    page.press("ArrowRight")
    page.wait("document.getElementById('readout').textContent.startsWith('frame 16 /')")
    assert readout() == 16
    assert page.state()["panels"][0]["follower"] != pos10
    # Keys act once even when a control has the focus: Space on the focused step button
    # plays/pauses (no extra step), an arrow on the focused slider steps exactly one frame.
    page.press("Space")
    page.wait("window.actnetViewer.state.playing === true")
    page.press("Space")
    page.wait("window.actnetViewer.state.playing === false")
    page.eval("window.actnetViewer.seek(0.32)")  # frame 16
    page.eval("document.getElementById('timeline').focus()")
    page.press("ArrowRight")
    page.wait("document.getElementById('readout').textContent.startsWith('frame 17 /')")
    time.sleep(0.2)
    assert page.state()["frame"] == 17
    page.press("ArrowLeft")
    page.wait("document.getElementById('readout').textContent.startsWith('frame 16 /')")
    # The timeline slider follows, and scrubbing it moves the playhead.
    assert page.eval("document.getElementById('timeline').value") == "16"
    page.eval("(() => { const t = document.getElementById('timeline'); t.value = '150'; t.dispatchEvent(new Event('input')); })()")
    page.wait("document.getElementById('readout').textContent.startsWith('frame 150 /')")
    assert page.state()["frame"] == 150
    _no_errors(page)
    page.close()


def test_error_plot_is_drawn_marks_breaks_and_seeks(browser, pair):
    page = browser.open(pair.url)
    s = _ready(page, panels=2)
    page.eval("window.actnetViewer.pause()")
    plot = load_rgb(page.screenshot("plot", "#plot"))
    background = np.array([0x15, 0x17, 0x1B])
    drawn = (np.abs(plot - background).sum(axis=-1) > 40).mean()
    assert drawn > 0.02, f"only {drawn:.1%} of the plot is drawn"
    red = (plot[..., 0] > 200) & (plot[..., 1] < 90) & (plot[..., 2] < 90)
    assert red.sum() > 50, "break markers (B's gap exceeds its 1 cm threshold)"
    # Click at 3/4 of the plot's width: the playhead jumps there.
    box = page.eval("(() => { const r = document.getElementById('plot').getBoundingClientRect(); return [r.width, r.height]; })()")
    left, right = 52, 12  # the plot's margins (web/src/plot.ts)
    x = left + 0.75 * (box[0] - left - right)
    page.click("#plot", x=x, y=box[1] / 2)
    page.wait("window.actnetViewer.state.frame > 0")
    s = page.state()
    assert abs(s["time"] - 0.75 * s["duration"]) < 0.05, s["time"]
    assert not s["playing"]
    # The cursor (white) is drawn at the current time.
    plot = load_rgb(page.screenshot("plot_seek", "#plot"))
    white = (plot[40:].min(axis=-1) > 190).sum(axis=0)  # below the legend
    scale = plot.shape[1] / box[0]
    assert white[int((x - 4) * scale) : int((x + 4) * scale)].max() > 0.5 * (plot.shape[0] - 40), "cursor at the clicked time"
    _no_errors(page)
    page.close()


def test_two_rollouts_side_by_side_on_one_timeline(browser, pair):
    page = browser.open(pair.url)
    s = _ready(page, panels=2)
    assert [p["name"] for p in s["panels"]] == ["walk.rollout", "walk_latency1.rollout"]
    page.eval("window.actnetViewer.pause(), window.actnetViewer.seek(1.0)")
    page.wait("window.actnetViewer.state.frame === 50")
    s = page.state()
    a, b = (np.asarray(p["follower"]) for p in s["panels"])
    assert np.abs(a - b).max() > 1e-4, "the followers differ (B has latency)"
    assert np.abs(a - b).max() < 0.5, "but both show the same time"
    shot = load_rgb(page.screenshot("side_by_side", "#view3d"))
    half = shot.shape[1] // 2
    for name, part in (("left (A)", shot[:, :half]), ("right (B)", shot[:, half:])):
        blue, orange = colour_masks(part)
        assert blue.sum() > 1500 and orange.sum() > 1500, f"{name}: blue {blue.sum()}, orange {orange.sum()}"
    tags = page.eval("[...document.querySelectorAll('#tags .tag')].map(t => t.textContent)")
    assert tags[0].startswith("A: walk") and "latency 1" in tags[1]
    target = os.environ.get("ACTNET_VIEWER_SCREENSHOT")
    if target:
        page.eval("window.actnetViewer.seek(1.3)")
        page.wait("window.actnetViewer.state.frame === 65")
        time.sleep(0.3)
        page.screenshot("viewer_full")
        shutil.copyfile(ARTIFACTS / "viewer_full.png", REPO / target)
    _no_errors(page)
    page.close()


def test_missing_and_corrupt_files_show_a_readable_message(browser, files, pair):
    # A rollout that is not there (404).
    page = browser.open(pair.url + "?rollout=rollouts/7/nothing.rollout")
    text = page.wait("(() => { const m = document.getElementById('message'); return !m.hidden && m.innerText; })()")
    assert "could not load" in text and "404" in text, text
    page.screenshot("missing")
    assert all("404" in e["text"] or "Failed to load resource" in e["text"] for e in page.errors())
    page.close()
    # A truncated file next to a good one (the test vector with a dome box): the good one
    # still plays, the message says why.
    dome = REPO / "tests" / "data" / "tiny_dome.rollout"
    with served("view", str(dome), str(files["corrupt"]), "--no-browser", "--port", "0") as s:
        page = browser.open(s.url)
        state = _ready(page, panels=2)
        text = page.eval("document.getElementById('message').innerText")
        assert "B: corrupt.rollout" in text and "truncated or corrupt" in text, text
        assert state["panels"][0]["error"] is None and state["panels"][1]["error"]
        assert state["panels"][0]["hasBox"], "the dome box of box_qpos is drawn"
        assert page.eval("getComputedStyle(document.getElementById('message')).display") != "none"
        page.eval("window.actnetViewer.pause(), window.actnetViewer.seek(0.06)")
        page.wait("document.getElementById('readout').textContent.startsWith('frame 3 /')")
        blue, orange = colour_masks(load_rgb(page.screenshot("corrupt", "#view3d")))
        assert blue.sum() > 1000 and orange.sum() > 1000, "A is still drawn"
        _no_errors(page)
        page.close()
        assert any("corrupt" in line for line in s.lines), "the command warns about the corrupt file"
        assert s.stop() == 0, "SIGTERM stops `actnet view` cleanly"


def test_a_long_rollout_streams_in_and_plays_before_it_is_loaded(browser, files):
    """30 000 frames (10 minutes, 33 MB) over a throttled link: the page plays from the first
    chunk and the main thread never stalls."""
    path = long_rollout(files["a"], files["dir"] / "long.rollout", 30_000)
    size = path.stat().st_size
    assert size > 30e6
    with served("view", str(path), "--no-browser", "--port", "0") as s:
        t0 = time.perf_counter()
        page = browser.open(s.url, throttle={"downloadBps": 10e6, "latencyMs": 20})
        early = page.wait(
            "(() => { const s = window.actnetViewer.state; const p = s.panels[0];"
            " return p && p.count > 0 && s.renders > 0 && s.playing ? s : false; })()",
            timeout=20,
        )
        assert not early["panels"][0]["complete"], "playing started before the whole file was in"
        assert early["panels"][0]["count"] < 30_000
        page.wait("window.actnetViewer.state.frame > 10", timeout=20)  # it really plays meanwhile
        done = _ready(page, timeout=60)
        elapsed = time.perf_counter() - t0
        assert done["panels"][0]["count"] == 30_000 and done["duration"] == pytest.approx(599.98, abs=0.01)
        longest = max(page.eval("window.__longtasks"), default=0)
        # A stall, not a speed target: the page must keep drawing while 33 MB stream in (a
        # machine busy with other work gave 580 ms once; the bound leaves room for that).
        assert longest < 1000, f"the main thread stalled for {longest:.0f} ms"
        page.screenshot("long")
        _no_errors(page)
        page.close()
    print(f"long rollout: {size / 1e6:.1f} MB in {elapsed:.1f} s; longest main-thread task {longest:.0f} ms")


def test_live_run_streams_frames_to_the_page_in_real_time(browser):
    _require_tools()
    with served("simulate", "walk", "--seconds", "3", "--view", "--no-browser", "--json") as s:
        page = browser.open(s.url)
        first = page.wait(
            "(() => { const s = window.actnetViewer.state; const p = s.panels[0];"
            " return p && p.count > 0 ? {count: p.count, t: performance.now()} : false; })()",
            timeout=30,
        )
        assert first["count"] < 100, "frames arrive while the run goes on"
        mid = page.wait(
            f"(() => {{ const p = window.actnetViewer.state.panels[0]; return p.count >= {first['count'] + 25} ? {{count: p.count, t: performance.now()}} : false; }})()",
            timeout=20,
        )
        last = page.wait(
            "(() => { const p = window.actnetViewer.state.panels[0]; return p.complete ? {count: p.count, t: performance.now()} : false; })()",
            timeout=20,
        )
        assert last["count"] == 151, "3 s at 50 Hz: 150 steps, 151 frames"
        rate = (last["count"] - first["count"]) / ((last["t"] - first["t"]) / 1000)
        assert 25 < rate < 80, f"paced at real time (50 frames/s), got {rate:.0f}"
        assert mid["count"] < last["count"]
        state = page.state()
        assert state["liveFollow"] and state["frame"] == 150
        blue, orange = colour_masks(load_rgb(page.screenshot("live", "#view3d")))
        assert blue.sum() > 3000 and orange.sum() > 3000
        status = page.eval("document.getElementById('status').textContent")
        assert "finished" in status, status
        _no_errors(page)
        page.wait("window.actnetViewer.state.panels[0].complete")
        summary = [json.loads(line) for line in s.lines if line.startswith("{")]
        assert summary and summary[0]["steps"] == 150 and not summary[0]["broken"]
        rc = s.stop()
        page.close()
    assert rc == 0, "SIGTERM stops the live viewer cleanly"


def test_browser_client_against_a_live_server(browser, pair, tmp_path):
    """web/src/protocol.ts's ActnetClient in Chromium, talking to a real `actnet serve`
    (in a thread): per-session windows, the unity frame, stale drops and an ERROR frame; the
    actions equal the server's bundle run in-process."""
    from actnet.data.features import FeatureSpec
    from actnet.nn.bundle import OnnxRunner, load_bundle
    from actnet.serve.convert import FrameConverter
    from actnet.serve.server import ServerOptions, ServerThread
    from actnet.nn.windows import History

    from conftest import linear_bundle

    bundle = load_bundle(linear_bundle(tmp_path / "b", FeatureSpec("rotvec")))
    rng = np.random.default_rng(0)
    rows = (rng.normal(size=(3, 96)) * 0.01).astype(np.float32)
    page = browser.open(pair.url + "?rollout=rollouts/0/walk.rollout")
    _ready(page)
    with ServerThread(bundle, ServerOptions(port=0)) as server:
        script = """(async () => {
          const rows = %s;
          const c = await window.actnetViewer.ActnetClient.connect("%s", { frame: "unity" });
          const got = [], errs = [];
          c.onAction = (s, k, v) => got.push({ s, k, v: Array.from(v) });
          c.onError = (s, k, code, m) => errs.push({ s, k, code, m });
          c.send([{ session: 0, step: 0, features: rows[0] }, { session: 1, step: 0, features: rows[2] }]);
          c.send([{ session: 0, step: 1, features: rows[1] }]);
          c.send([{ session: 0, step: 1, features: rows[2] }]);  // not newer: dropped
          c.send([{ session: 3, step: 0, features: [1, 2, 3] }]);  // wrong length: ERROR
          const t0 = performance.now();
          while ((got.length < 3 || errs.length < 1) && performance.now() - t0 < 10000) await new Promise((r) => setTimeout(r, 10));
          await new Promise((r) => setTimeout(r, 200));  // nothing more comes
          c.close();
          return { welcome: c.welcome, got, errs };
        })()""" % (json.dumps(rows.tolist()), server.url)
        res = page.eval(script)
        dropped = server.stats()["dropped"]
    assert res["welcome"]["num_features"] == 96 and res["welcome"]["frame"] == "unity"
    assert sorted((g["s"], g["k"]) for g in res["got"]) == [(0, 0), (0, 1), (1, 0)], res["got"]
    assert [(e["s"], e["code"]) for e in res["errs"]] == [(3, 5)] and "96" in res["errs"][0]["m"]
    assert dropped == 1
    conv, runner = FrameConverter(bundle.spec, "unity"), OnnxRunner(bundle)
    hist = History(bundle.seq_length, 96)
    want0 = conv.velocities_out(runner.predict(np.stack([hist.push(conv.features_in(r)).copy() for r in rows[:2]])))
    want1 = conv.velocities_out(runner.predict(History(bundle.seq_length, 96).push(conv.features_in(rows[2]))[None].copy()))
    by = {(g["s"], g["k"]): np.asarray(g["v"]) for g in res["got"]}
    np.testing.assert_allclose(np.stack([by[(0, 0)], by[(0, 1)], by[(1, 0)]]), np.concatenate([want0, want1]), rtol=1e-5, atol=1e-6)
    _no_errors(page)
    page.close()


def test_a_jointed_run_stands_on_a_floor_with_its_effort_plotted(browser, tmp_path):
    """`actnet simulate --body jointed --out` then `actnet view`: the floor, the foot boxes,
    the torque/assist plot. With ACTNET_JOINTED_SCREENSHOT=PATH it writes the README's
    screenshot of the jointed body there (docs/viewer_jointed.png)."""
    out = tmp_path / "j"
    proc = subprocess.run([ACTNET, "simulate", "walk", "--body", "jointed", "--controller", "pd", "--assist", "0.3", "--seconds", "3", "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    (path,) = out.iterdir()
    with served("view", str(path), "--no-browser", "--port", "0") as s:
        page = browser.open(s.url)
        state = _ready(page)
        page.wait("window.actnetViewer.state.effortDraws > 0")
        state = page.state()
        (panel,) = state["panels"]
        assert panel["jointed"] and panel["footBoxes"] == 2 and state["floor"] and state["effortShown"]
        page.eval("window.actnetViewer.pause(), window.actnetViewer.seek(1.0)")
        page.wait("window.actnetViewer.state.frame === 50")
        time.sleep(0.3)
        effort = load_rgb(page.screenshot("jointed_effort", "#effort"))
        r, g, b = effort[..., 0], effort[..., 1], effort[..., 2]
        torque = (g > 150) & (g > r + 40) & (g > b + 40)  # the torque curve's green
        assist = (r > 200) & (r > g + 80) & (b > g + 10)  # the assist curve's pink
        assert torque.sum() > 200 and assist.sum() > 100, f"torque {torque.sum()}, assist {assist.sum()} pixels"
        # The floor is lighter than the background under the body.
        shot = load_rgb(page.screenshot("jointed_view", "#view3d"))
        blue, orange = colour_masks(shot)
        assert blue.sum() > 1500 and orange.sum() > 1500
        target = os.environ.get("ACTNET_JOINTED_SCREENSHOT")
        if target:
            page.screenshot("viewer_jointed")
            shutil.copyfile(ARTIFACTS / "viewer_jointed.png", REPO / target)
        # The free body's viewer has neither.
        _no_errors(page)
        page.close()


def test_a_free_run_has_no_floor_or_effort_plot(browser, pair):
    page = browser.open(pair.url + "?rollout=rollouts/0/walk.rollout")
    state = _ready(page)
    assert not state["floor"] and not state["effortShown"] and state["panels"][0]["footBoxes"] == 0
    page.close()
