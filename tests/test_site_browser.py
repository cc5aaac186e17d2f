"""The static site (``actnet site``) in headless Chromium, served by a plain file server: the
closed loop runs in the page on MuJoCo's WebAssembly build and matches ``actnet simulate``'s
loop step by step. Needs what the viewer's browser tests need (see test_view_browser.py)."""

from __future__ import annotations

import base64
import contextlib
import functools
import json
import re
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
import typer

from actnet.cli import app
from actnet.control.analytic import AnalyticController
from actnet.control.compensated import CompensatedController
from actnet.control.network import NetworkController
from actnet.motion.library import load_clip, prepare
from actnet.nn.bundle import PRETRAINED_BUNDLE
from actnet.sim.controllers import Controller
from actnet.sim.loop import run
from actnet.sim.metrics import compute_metrics
from actnet.sim.rollout import write_rollout
from actnet.sim.scene import SceneOptions
from actnet.view.site import SiteServer, clip_document, site_scene_options, write_site
from test_view_browser import Browser, _require_tools, served

REPO = Path(__file__).resolve().parents[1]
MOCAP_DIR = Path(__file__).resolve().parents[2] / "shared" / "mocap"
MOCAP = MOCAP_DIR / "005_02.bvh"
SECONDS = 5.0
CLIPS = {"walk": "walk", "005_02": str(MOCAP)}


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    _require_tools()
    folder = tmp_path_factory.mktemp("site")
    write_site(folder, [load_clip(spec) for spec in CLIPS.values()], seconds=SECONDS)  # the command line: test_view_local_...
    (folder / "clips" / "broken.json").write_text(json.dumps({"format": "something else"}))
    with SiteServer(folder) as server:
        yield server


@pytest.fixture(scope="module")
def browser(site):
    b = Browser("site-driver.log")
    yield b
    b.close()


def _run_in_page(browser, site, query: str, timeout: float = 60, paced: bool = False) -> tuple[dict, np.ndarray]:
    """Run a clip in the page to its end (unless ``paced``, at 5 times real time)."""
    page = browser.open(site.url + "index.html" + query + ("" if paced else "&speed=5"))
    try:
        page.wait("(() => { const v = window.actnetViewer; return v && ((v.local.stats && v.local.stats.done) || v.state.messages.length); })()", timeout)
        assert page.eval("window.actnetViewer.state.messages") == []
        stats = page.eval("window.actnetViewer.local.stats")
        states = np.asarray(page.eval("window.actnetViewer.local.states()")).reshape(-1, 16, 7)
        assert not [e for e in page.errors() if e["type"] in ("error", "pageerror")]
    finally:
        page.close()
    return stats, states


#: The page waits for its run to go (the walk the site offers first, by default).
RUNNING = "(() => { const l = window.actnetViewer.local; return l.stats && l.stats.steps > 0; })()"


@contextlib.contextmanager
def _running(browser, site, query: str = "?local=clips/walk.json&speed=5"):
    """A page of the site whose in-page run has started."""
    page = browser.open(site.url + "index.html" + query)
    try:
        page.wait(RUNNING, 30)
        yield page
    finally:
        page.close()


@functools.cache
def _clip(spec: str):
    """The clip as the site offers it (resampled, in place, cut to SECONDS)."""
    return prepare(load_clip(spec), 0.02, seconds=SECONDS)


def _python_run(spec: str, controller: Controller, latency: int = 0) -> np.ndarray:
    """The Python loop's states on the page's scene (``simulate --dome``'s, the box parked: no throw)."""
    return run(_clip(spec), controller, latency_steps=latency, options=site_scene_options()).qpos


@functools.cache
def _python_states(spec: str, gain: float = 1.0, latency: int = 0, controller: str = "analytic") -> np.ndarray:
    """:func:`_python_run` of one of the page's controllers, computed once per test module."""
    make = {"analytic": lambda: AnalyticController(gain), "compensated": lambda: CompensatedController(latency), "network": lambda: NetworkController(PRETRAINED_BUNDLE)}
    states = _python_run(spec, make[controller](), latency)
    states.setflags(write=False)
    return states


@pytest.mark.parametrize("name", list(CLIPS))
def test_the_page_runs_the_analytic_loop_as_python_does(browser, site, name):
    paced = name == "walk"
    stats, states = _run_in_page(browser, site, f"?local=clips/{name}.json", paced=paced)
    expected = _python_states(CLIPS[name])
    assert states.shape == expected.shape
    # The page's scene holds the dome's box; parked, it changes nothing: `actnet simulate` too.
    assert np.abs(states[..., :3] - run(_clip(CLIPS[name]), AnalyticController(), options=SceneOptions()).qpos[..., :3]).max() <= 1e-6
    # Every step's joint positions within 1e-6 m of the Python loop's (same MuJoCo, same scene).
    assert np.abs(states[..., :3] - expected[..., :3]).max() <= 1e-6
    assert np.abs(np.abs(np.sum(states[..., 3:] * expected[..., 3:], axis=-1)) - 1).max() <= 1e-9
    assert stats["steps"] == len(expected) - 1 and stats["controller"] == "analytic"
    if paced:  # at the clip's 50 Hz (a loose bound: the bench measures it on a quiet machine)
        assert 20 <= stats["stepsPerSecond"] <= 55


def test_latency_and_gain_from_the_page_match_python(browser, site):
    stats, states = _run_in_page(browser, site, "?local=clips/walk.json&latency=2&gain=0.5")
    expected = _python_states("walk", gain=0.5, latency=2)
    assert stats["latency"] == 2 and stats["controller"] == "analytic(gain=0.5)"
    assert np.abs(states[..., :3] - expected[..., :3]).max() <= 1e-6


def test_the_compensated_controller_in_the_page_predicts_as_python_does(browser, site):
    stats, states = _run_in_page(browser, site, "?local=clips/walk.json&controller=compensated&latency=2")
    expected = _python_states("walk", latency=2, controller="compensated")
    assert stats["controller"] == "compensated(latency=2)"
    assert np.abs(states[..., :3] - expected[..., :3]).max() <= 1e-6


@pytest.mark.parametrize(("name", "latency"), [("walk", 0), ("005_02", 0), ("walk", 2)])
def test_the_shipped_network_in_the_page_drives_as_it_does_in_process(browser, site, name, latency):
    """onnxruntime-web in the page's worker, the same feature rows, windows, prediction and
    gap correction as the Python controller: within 1e-4 m over 5 s (measured: about 2e-8 m)."""
    stats, states = _run_in_page(browser, site, f"?local=clips/{name}.json&controller=network&latency={latency}", timeout=90)
    expected = _python_states(CLIPS[name], latency=latency, controller="network")
    assert stats["controller"] == "network:pretrained" and stats["latency"] == latency
    assert states.shape == expected.shape
    assert np.abs(states[..., :3] - expected[..., :3]).max() <= 1e-4


class _SwitchAt(Controller):
    """``first`` until step ``at``, then ``then``, which ran alongside and was told each command
    applied (as Python's SwitchingController keeps its network current): the page's switch."""

    name = "switch"

    def __init__(self, at: int, first: Controller, then: Controller) -> None:
        self.at, self.first, self.then = at, first, then
        self._v, self._w = np.zeros((16, 3)), np.zeros((16, 3))

    def reset(self, num_steps: int) -> None:
        self.first.reset(num_steps)
        self.then.reset(num_steps)

    def command(self, obs, v_out, w_out) -> None:
        if obs.step >= self.at:
            return self.then.command(obs, v_out, w_out)
        self.first.command(obs, v_out, w_out)
        self.then.command(obs, self._v, self._w)
        self.then.applied(v_out, w_out)


def test_a_switch_under_latency_hands_the_commands_in_flight_over(browser, site):
    """Analytic at 2 steps of latency, then the compensated controller: it predicts with the
    commands the analytic one left in flight, as if it had run alongside."""
    page = browser.open(site.url + "index.html?local=clips/walk.json&latency=2&speed=1")
    try:
        page.wait("(() => { const l = window.actnetViewer.local; return l.stats && l.stats.steps >= 40; })()", 30)
        assert page.eval("window.actnetViewer.local.switchTo('compensated')") == "compensated(latency=2)"
        page.wait("window.actnetViewer.local.stats.done", 60)
        (switch,) = page.eval("window.actnetViewer.local.stats.switches")
        states = np.asarray(page.eval("window.actnetViewer.local.states()")).reshape(-1, 16, 7)
    finally:
        page.close()
    expected = _python_run("walk", _SwitchAt(switch["step"], AnalyticController(), CompensatedController(2)), latency=2)
    assert np.abs(states[..., :3] - expected[..., :3]).max() <= 1e-6


def test_a_controller_chosen_mid_run_takes_over_the_run(browser, site):
    page = browser.open(site.url + "index.html?local=clips/walk.json&speed=1")
    try:
        page.wait("(() => { const l = window.actnetViewer.local; return l.stats && l.stats.steps >= 50; })()", 30)
        assert page.eval("window.actnetViewer.local.switchTo('network')") == "network:pretrained"
        page.wait("window.actnetViewer.local.stats.done", 60)
        stats = page.eval("window.actnetViewer.local.stats")
        states = np.asarray(page.eval("window.actnetViewer.local.states()")).reshape(-1, 16, 7)
    finally:
        page.close()
    (switch,) = stats["switches"]
    assert switch["controller"] == "network:pretrained" and 50 <= switch["step"] < stats["steps"]
    assert stats["controller"] == "network:pretrained" and len(states) == stats["steps"] + 1
    # The network tracks from where the analytic controller left: still on the groundtruth.
    clip = _clip("walk")
    error = np.linalg.norm(states[1:, :, :3] - clip.positions[: len(states) - 1], axis=-1)
    assert error[: switch["step"]].max() < 1e-9 and 0 < error[switch["step"] :].max() < 0.05


def _tracking_error(states: np.ndarray) -> np.ndarray:
    """``(T,)`` m: the largest joint position error of each state s_1..s_T against the frame it was commanded toward."""
    clip = _clip("walk")
    return np.linalg.norm(states[1:, :, :3] - clip.positions[: len(states) - 1], axis=-1).max(axis=1)


@pytest.mark.parametrize("controller", ["analytic", "network"])
def test_a_box_thrown_with_the_mouse_hits_the_follower_and_it_recovers(browser, site, controller):
    # At half real time: the click, and half a second after the box's last contact, must land
    # within the run's 5 s however loaded the machine (at speed 1 a 3 s stall of the browser was enough to miss).
    page = browser.open(site.url + f"index.html?local=clips/walk.json&controller={controller}&speed=0.5")
    try:
        page.wait("(() => { const l = window.actnetViewer.local; return l.stats && l.stats.steps > 40 && window.actnetViewer.state.panels[0].count > 40; })()", 60)
        chest = page.eval("window.actnetViewer.local.screenPoint(2)")
        page.click("#view3d", x=chest["x"], y=chest["y"])  # a click on the drawn chest: a real mouse event
        page.wait("window.actnetViewer.local.stats.done", 60)
        stats = page.eval("window.actnetViewer.local.stats")
        states = np.asarray(page.eval("window.actnetViewer.local.states()")).reshape(-1, 16, 7)
        assert page.eval("document.getElementById('status').textContent") != "click on the follower (orange) to throw a box at it"
    finally:
        page.close()
    (launch,) = stats["launches"]
    assert launch["by"] == "user"
    contacts = [t for t in stats["contactSteps"] if t >= launch["step"]]
    assert contacts and contacts[0] - launch["step"] < 25  # it flew 1.2 m at 5 m/s and hit
    # Until the throw the page's run is the Python loop's; the box pushes it off that run.
    unhit = _python_states("walk", controller=controller)
    pushed = np.abs(states[1:, :, :3] - unhit[1:, :, :3]).max(axis=(1, 2))
    assert pushed[: launch["step"]].max() <= 1e-6 and pushed[contacts[0] : contacts[-1] + 5].max() > 5e-4
    error = _tracking_error(states)
    before = error[: launch["step"]].max()
    after = error[contacts[-1] + 25 :]  # half a second after the last contact: back on its track
    assert len(after), f"the run ended {len(error) - contacts[-1]} steps after the last contact (launch at step {launch['step']}, contacts {contacts[0]}..{contacts[-1]})"
    assert after.max() < max(2 * before, 1e-3), (before, after.max())


def test_the_dome_throws_boxes_the_follower_recovers_from_each(browser, site):
    stats, states = _run_in_page(browser, site, "?local=clips/walk.json&controller=network&dome=1")
    launches = [entry["step"] for entry in stats["launches"]]
    assert [entry["by"] for entry in stats["launches"]] == ["dome"] * len(launches) and launches == list(range(0, stats["steps"], 50))
    assert stats["contactSteps"], "no box hit the follower"
    error = _tracking_error(states)
    quiet = np.ones(len(error), bool)
    for t in stats["contactSteps"]:
        quiet[t : t + 25] = False
    assert error[quiet].max() < 5e-3 and error[~quiet].max() > error[quiet].max()


def test_the_site_alone_runs_its_first_clip_and_lists_the_others(browser, site):
    page = browser.open(site.url)
    try:
        page.wait("(() => { const l = window.actnetViewer && window.actnetViewer.local; return l && l.stats && l.stats.steps > 5; })()", 60)
        assert page.eval("window.actnetViewer.local.stats.clip") == "walk"
        assert page.eval("Array.from(document.querySelectorAll('#localclip option')).map(o => o.textContent)") == ["walk", "005_02"]
        page.wait("window.actnetViewer.state.renders > 0 && window.actnetViewer.state.panels[0].count > 5", 20)
    finally:
        page.close()


def test_an_opened_rollout_runs_its_groundtruth_in_the_page(browser, site, tmp_path):
    clip = _clip("walk")
    traj = run(clip, AnalyticController())
    rollout = write_rollout(tmp_path / "walk.rollout", traj, compute_metrics(traj, clip.rig), clip.rig)  # as simulate --out writes it
    with _running(browser, site, "?local=clips/005_02.json&speed=5") as page:
        page.upload("#localfile", rollout)
        page.wait("(() => { const s = window.actnetViewer.local.stats; return s && s.done && s.clip.startsWith('walk'); })()", 60)
        states = np.asarray(page.eval("window.actnetViewer.local.states()")).reshape(-1, 16, 7)
        assert page.eval("document.getElementById('localclip').selectedOptions[0].textContent") == "walk (from walk.rollout)"
    # The rollout's float32 groundtruth on the scene rebuilt from its rig: the Python run of the clip.
    expected = _python_states("walk")
    assert states.shape == expected.shape and np.abs(states[..., :3] - expected[..., :3]).max() <= 1e-6


REFERENCE_MOCAP = sorted(MOCAP_DIR.glob("*.bvh"))


def _decoded(doc: dict) -> tuple[np.ndarray, np.ndarray]:
    positions = np.frombuffer(base64.b64decode(doc["positions"]), "<f8").reshape(-1, 16, 3)
    return positions, np.frombuffer(base64.b64decode(doc["rotations"]), "<f8").reshape(-1, 16, 4)


def _assert_same_mjcf(got: str, expected: str, label: str) -> None:
    """The same MJCF text but for the last digits of its numbers (9 significant digits of values
    that agree to about 1e-15: rounding on either side of a digit, float noise around zero)."""
    number = re.compile(r"-?\d+(?:\.\d*)?(?:e[+-]\d+)?")
    assert number.sub("#", got) == number.sub("#", expected), label
    a, b = (np.array([float(x) for x in number.findall(t)]) for t in (got, expected))
    assert np.all(np.abs(a - b) <= 1e-9 + 1e-8 * np.abs(b)), label


def test_the_page_reads_every_reference_bvh_clip_as_python_does(browser, site):
    """The page's own BVH reading and retargeting (in its motion worker) against Python's: the
    same groundtruth at every step (to 1e-9 m), the same rig and the same scene."""
    assert REFERENCE_MOCAP, "no reference mocap clips beside the repository (../shared/mocap)"
    folder = site.folder / "test-mocap"
    folder.mkdir(exist_ok=True)
    for path in REFERENCE_MOCAP:
        shutil.copyfile(path, folder / path.name)
    with _running(browser, site) as page:
        names = json.dumps([p.name for p in REFERENCE_MOCAP])
        # The page reads while Python does (the page's work is in its workers).
        page.eval(f"window.__reads = Promise.all({names}.map((n) => window.actnetViewer.local.readMotion('test-mocap/' + n))); true")
        docs = [clip_document(load_clip(str(path))) for path in REFERENCE_MOCAP]
        read = page.eval("window.__reads", timeout=600)
    for path, got, doc in zip(REFERENCE_MOCAP, read, docs):
        positions, rotations = _decoded(doc)
        assert (got["name"], got["numFrames"], got["dt"]) == (doc["name"], doc["num_frames"], doc["dt"]), path.name
        assert np.abs(np.reshape(got["positions"], positions.shape) - positions).max() <= 1e-9, path.name
        assert np.abs(np.reshape(got["rotations"], rotations.shape) - rotations).max() <= 1e-9, path.name
        for key in ("offsets", "segment_ends", "radii", "masses"):
            assert np.abs(np.asarray(got["rig"][key]) - np.asarray(doc["rig"][key])).max() <= 1e-8, (path.name, key)
        _assert_same_mjcf(got["mjcf"], doc["scene"]["mjcf"], path.name)


def test_a_bvh_file_opened_on_the_page_runs_as_actnet_simulate_runs_it(browser, site):
    mocap = next(p for p in REFERENCE_MOCAP if p.name == "131_03.bvh")
    with _running(browser, site) as page:
        page.upload("#localfile", mocap)
        page.wait("(() => { const v = window.actnetViewer; const s = v.local.stats; return v.state.messages.length || (s && s.done && s.clip === '131_03'); })()", 120)
        assert page.eval("window.actnetViewer.state.messages") == []
        states = np.asarray(page.eval("window.actnetViewer.local.states()")).reshape(-1, 16, 7)
        assert page.eval("document.getElementById('localclip').selectedOptions[0].textContent") == "131_03"
    expected = run(prepare(load_clip(str(mocap)), 0.02), AnalyticController(), options=site_scene_options()).qpos
    assert states.shape == expected.shape and np.abs(states[..., :3] - expected[..., :3]).max() <= 1e-6


def test_the_file_opened_last_runs_even_when_an_earlier_one_is_still_being_read(browser, site):
    slow, fast = (next(p for p in REFERENCE_MOCAP if p.name == n) for n in ("01_01.bvh", "131_03.bvh"))
    with _running(browser, site) as page:
        page.upload("#localfile", slow)  # about 4 s to read
        page.upload("#localfile", fast)
        page.wait("(() => { const s = window.actnetViewer.local.stats; return s && s.clip === '131_03' && s.done; })()", 120)
        deadline = time.monotonic() + 30
        while page.eval("window.actnetViewer.local.readsInFlight()") and time.monotonic() < deadline:  # the slow file's worker: terminated
            time.sleep(0.1)
        assert page.eval("window.actnetViewer.local.readsInFlight()") == 0
        assert page.eval("window.actnetViewer.local.stats.clip") == "131_03"
        assert page.eval("[...document.getElementById('localclip').options].map((o) => o.textContent)").count("01_01") == 0
        assert page.eval("window.actnetViewer.state.messages") == []


@pytest.mark.parametrize(
    ("name", "text", "message"),
    [
        ("take.bvh", "HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 zero\n", "take.bvh:4: expected OFFSET value of 'Hips', found 'zero'"),
        ("take.fbx", "not read here", "put FBX and glTF files in the site with actnet site OUT/ --clip take.fbx"),
        ("take.C3D", "not read here", "the page runs BVH files (.bvh), rollouts (.rollout) and clip files (.json)"),
    ],
)
def test_a_file_the_page_cannot_run_is_named_with_what_to_do(browser, site, tmp_path, name, text, message):
    path = tmp_path / name
    path.write_text(text)
    with _running(browser, site) as page:
        tag = "document.querySelector('#tags .tag').textContent"
        page.wait(f"{tag}.includes(' · ')", 30)  # the run's clip and controller
        page.upload("#localfile", path)
        page.wait("window.actnetViewer.state.messages.length > 0", 30)
        assert page.eval(tag).startswith("in-page: walk · "), page.eval(tag)  # still says what the run is
        assert any(message in m for m in page.eval("window.actnetViewer.state.messages")), page.eval("window.actnetViewer.state.messages")
        # The run that went on before the file was opened goes on: not failed, not replaced.
        assert page.eval("window.actnetViewer.state.panels.map((p) => p.error)") == [None]
        assert page.eval("window.actnetViewer.local.stats.clip") == "walk"


def test_the_options_the_page_advises_are_options_of_actnet_site():
    sources = [*(REPO / "web" / "src" / "motion").glob("*.ts"), REPO / "web" / "src" / "main.ts"]
    advised = {opt for path in sources for cmd in re.findall(r"actnet site OUT/[^`]*", path.read_text()) for opt in re.findall(r"--[a-z][a-z-]+", cmd)}
    assert {"--clip", "--mapping", "--units", "--up"} <= advised
    options = {opt for param in typer.main.get_command(app).commands["site"].params for opt in param.opts}
    assert advised <= options, advised - options


def test_a_broken_clip_file_is_named_on_the_page(browser, site):
    page = browser.open(site.url + "index.html?local=clips/broken.json")
    try:
        page.wait("window.actnetViewer && window.actnetViewer.state.messages.length > 0", 30)
        messages = page.eval("window.actnetViewer.state.messages")
        assert any("clips/broken.json" in m and "not an actnet clip file" in m for m in messages), messages
    finally:
        page.close()


def test_view_local_serves_a_site_from_a_temporary_folder_until_stopped(browser):
    with served("view", "--local", "--clip", "walk", "--clip", "02_01", "--no-browser", "--port", "0") as s:
        page = browser.open(s.url)
        try:
            page.wait("(() => { const l = window.actnetViewer && window.actnetViewer.local; return l && l.stats && l.stats.steps > 5; })()", 60)
            assert page.eval("window.actnetViewer.local.stats.clip") == "walk"
        finally:
            page.close()
        folder = Path(next(line for line in s.lines if line.startswith("serving ")).split(" from ")[1].split(";")[0])
        assert (folder / "clips" / "02_01.json").is_file() and (folder / "models" / "pretrained" / "model.onnx").is_file()
        assert s.stop() == 0
    assert not folder.exists()
