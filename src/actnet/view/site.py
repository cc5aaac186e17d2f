"""The static site: the viewer page with the closed loop running in the browser tab.

``actnet site OUT/`` writes a folder any plain file server can publish: the viewer
(``index.html``, ``assets/``: the page, its worker, MuJoCo's and ONNX Runtime's WebAssembly
builds), the clips it offers (``clips/index.json`` and one ``clips/NAME.json`` per clip) and
the shipped network bundle (``models/pretrained/``: ``bundle.json``, ``model.onnx``). Opening
``index.html?local=clips/walk.json`` runs the clip in the page: MuJoCo steps the same scene
actnet builds (its MJCF is in the clip file), the controller runs in the page, and the
viewer shows the run live.

A clip file is JSON (:func:`clip_document`):

- ``format``: ``"actnet-clip"``, ``version``: 1;
- ``name``, ``dt`` (s), ``num_frames`` ``T``, ``rig`` (as in rollout files);
- ``positions``: base64 of ``(T, 16, 3)`` float64 little-endian, m, world frame;
- ``rotations``: base64 of ``(T, 16, 4)`` float64, quaternions w, x, y, z;
- ``scene``: ``mjcf`` (the scene's MJCF text: follower, groundtruth and the collider dome's
  box, parked), ``dof_damping`` (the follower's 96 DOF dampings, N s/m and N m s/rad, as the
  scene sets them after compiling: with the box the follower can be touched, so its servo
  stiffness applies), ``dome`` (the dome's settings: ``radius``, ``points``, ``box_size``,
  ``box_mass``, ``speed``, ``lifetime``, m, kg, m/s, s).

The clip is the one ``actnet simulate --dome`` runs (resampled to the control step, played in
place); until a box is thrown its box stays parked, and the run is ``actnet simulate``'s.
"""

from __future__ import annotations

import base64
import errno
import json
import shutil
from pathlib import Path

import numpy as np

from ..io import atomic_path
from ..motion.clip import MotionClip
from ..sim.dome import DomeOptions

CLIP_FORMAT = "actnet-clip"
CLIP_VERSION = 1

#: The collider dome of the page (``simulate --dome``'s settings).
DOME = DomeOptions()

#: The built viewer (``make`` builds it from ``web/`` with esbuild).
STATIC = Path(__file__).parent / "static"


def _f64(values: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(values, dtype="<f8").tobytes()).decode("ascii")


def clip_document(clip: MotionClip, dt: float = 0.02, in_place: bool = True, seconds: float | None = None) -> dict:
    """The clip file's content for ``clip`` as ``actnet simulate [--seconds S]`` would run it."""
    from ..motion.library import prepare

    run = prepare(clip, dt, in_place=in_place, seconds=seconds)
    return {
        "format": CLIP_FORMAT,
        "version": CLIP_VERSION,
        "name": run.label,
        "dt": dt,
        "num_frames": int(run.num_frames),
        "rig": run.rig.to_dict(),
        "positions": _f64(run.positions),
        "rotations": _f64(run.rotations),
        "scene": scene_document(run.rig, dt),
    }


def scene_document(rig, dt: float = 0.02) -> dict:
    """The ``scene`` of a clip file for ``rig`` (a :class:`actnet.rig.Rig`) at step ``dt`` s: the
    MJCF text, the follower's 96 DOF dampings as the compiled scene sets them, the dome's settings."""
    from ..sim.scene import build_scene, scene_xml

    options = site_scene_options(dt)
    return {"mjcf": scene_xml(rig, options), "dof_damping": build_scene(rig, options).model.dof_damping[: 16 * 6].tolist(), "dome": scene_settings()["dome"]}


def scene_settings() -> dict:
    """What the page needs to build the scene for a rig that comes without one (a dropped
    rollout): the follower's servo stiffness and the dome's settings."""
    from ..sim.scene import SceneOptions

    d = DOME
    return {
        "servo_stiffness": SceneOptions().servo_stiffness,
        "dome": {"radius": d.radius, "points": d.points, "box_size": d.box_size, "box_mass": d.box_mass, "speed": d.speed, "lifetime": d.lifetime},
    }


def site_scene_options(dt: float = 0.02):
    """The scene the page steps: ``actnet simulate --dome``'s (the box parked until thrown)."""
    from ..sim.scene import SceneOptions

    return SceneOptions(dt=dt, extra_worldbody=DOME.xml())


def write_site(out: str | Path, clips: list[MotionClip], dt: float = 0.02, seconds: float | None = None) -> Path:
    """Write the static site into ``out`` (created; the viewer's files, ``clips/`` and
    ``models/`` are replaced, anything else in it is left alone), each clip cut to its first
    ``seconds`` if given. Returns ``out``."""
    out = Path(out)
    if not (STATIC / "index.html").is_file():
        raise FileNotFoundError(f"the viewer is not built ({STATIC} has no index.html): run `make` (or `cd web && npm run build`) first")
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"{out} exists and is not a folder")
    if not clips:
        raise ValueError("a site needs at least one clip")
    if out.is_dir() and any(out.iterdir()) and not _is_site(out):
        raise FileExistsError(f"{out} is a folder with other files in it and no site (clips/index.json): write the site into an empty or new folder")
    names = _file_names([c.label for c in clips])
    out.mkdir(parents=True, exist_ok=True)
    for part in ("assets", "clips", "models"):
        shutil.rmtree(out / part, ignore_errors=True)
    shutil.copytree(STATIC / "assets", out / "assets")
    _copy_bundle(out / "models" / "pretrained")
    index = []
    for clip, name in zip(clips, names):
        doc = clip_document(clip, dt, seconds=seconds)
        _write_json(out / "clips" / f"{name}.json", doc)
        index.append({"name": doc["name"], "file": f"clips/{name}.json", "num_frames": doc["num_frames"], "dt": dt})
    _write_json(out / "clips" / "index.json", {"format": "actnet-clip-index", "version": 1, "clips": index, "scene": scene_settings()})
    with atomic_path(out / "index.html") as tmp:
        shutil.copyfile(STATIC / "index.html", tmp)
    return out


def _is_site(folder: Path) -> bool:
    """Whether ``folder`` holds a site this writes (so its parts may be replaced)."""
    try:
        return json.loads((folder / "clips" / "index.json").read_text()).get("format") == "actnet-clip-index"
    except (OSError, ValueError, AttributeError):
        return False


def _copy_bundle(dest: Path) -> None:
    """The shipped bundle's files the page reads (checked first: hashes, shapes)."""
    from ..nn.bundle import PRETRAINED_BUNDLE, load_bundle

    bundle = load_bundle(PRETRAINED_BUNDLE)
    dest.mkdir(parents=True)
    for name in ("bundle.json", "README.md"):
        if (PRETRAINED_BUNDLE / name).is_file():
            shutil.copyfile(PRETRAINED_BUNDLE / name, dest / name)
    shutil.copyfile(bundle.onnx_path, dest / "model.onnx")


def _write_json(path: Path, doc: dict) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(doc, separators=(",", ":")))


def _file_names(labels: list[str]) -> list[str]:
    """File stems for clip labels: safe characters only, unique."""
    out, seen = [], set()
    for label in labels:
        stem = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in Path(label).stem) or "clip"
        name, i = stem, 2
        while name in seen:
            name, i = f"{stem}_{i}", i + 1
        seen.add(name)
        out.append(name)
    return out


class SiteServer:
    """A plain static file server for a site folder (what any web host does: files, no
    Python logic behind them), on a background thread. ``url`` is the page's address."""

    def __init__(self, folder: str | Path, host: str = "127.0.0.1", port: int = 0, fallback: bool = False) -> None:
        """``fallback``: if ``port`` is taken, take any free one."""
        import functools
        import http.server

        class Handler(http.server.SimpleHTTPRequestHandler):
            extensions_map = {**http.server.SimpleHTTPRequestHandler.extensions_map, ".wasm": "application/wasm", ".js": "text/javascript", ".json": "application/json"}

            def log_message(self, format: str, *args) -> None:  # noqa: A002
                pass

        self.folder = Path(folder)
        handler = functools.partial(Handler, directory=str(self.folder))
        try:
            self._server = http.server.ThreadingHTTPServer((host, port), handler)
        except OSError as exc:
            if not (fallback and exc.errno == errno.EADDRINUSE):
                raise
            self._server = http.server.ThreadingHTTPServer((host, 0), handler)
        self._server.daemon_threads = True
        self._thread = None

    @property
    def url(self) -> str:
        host, port = self._server.server_address[:2]
        return f"http://{host}:{port}/"

    def start(self) -> "SiteServer":
        import threading

        self._thread = threading.Thread(target=self._server.serve_forever, name="actnet-site", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._server.shutdown()
        self._server.server_close()

    def __enter__(self) -> "SiteServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
