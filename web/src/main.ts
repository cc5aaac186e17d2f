/** The actnet viewer page: one or two rollouts (or a live run) on one timeline. */

import * as THREE from "three";
import { OrbitControls } from "three/examples/jsm/controls/OrbitControls.js";
import { VRButton } from "three/examples/jsm/webxr/VRButton.js";
import { RolloutFigure } from "./avatar";
import { followLive, sessionInfo, streamRollout } from "./loader";
import { EffortPlot, ErrorPlot, type PlotLine } from "./plot";
import { ActnetClient } from "./protocol";
import type { Clip, SceneSettings } from "./sim/clip";
import type { LocalRun, LocalRunOptions } from "./sim/local";
import { decodeRollout } from "./rollout";
import type { Rollout } from "./rollout";

const SPEEDS = [0.1, 0.25, 0.5, 1, 2, 4, 8];

interface Panel {
  label: string;
  name: string;
  rollout: Rollout | null;
  figure: RolloutFigure | null;
  error: string | null;
  bytes: number;
  total?: number;
  live: boolean;
  tag: HTMLElement;
  /** What the tag says of the run the panel shows, for when a message about something else is done with. */
  runText?: string;
}

const $ = <T extends HTMLElement>(id: string) => document.getElementById(id) as T;

const el = {
  view: $("view"),
  canvas: $<HTMLCanvasElement>("view3d"),
  tags: $("tags"),
  message: $("message"),
  status: $("status"),
  play: $<HTMLButtonElement>("play"),
  step: $<HTMLButtonElement>("step"),
  back: $<HTMLButtonElement>("stepback"),
  start: $<HTMLButtonElement>("start"),
  live: $<HTMLButtonElement>("golive"),
  speed: $<HTMLSelectElement>("speed"),
  timeline: $<HTMLInputElement>("timeline"),
  readout: $("readout"),
  overlay: $<HTMLInputElement>("overlay"),
  follow: $<HTMLInputElement>("follow"),
  vr: $("vr"),
  plot: $<HTMLCanvasElement>("plot"),
  effort: $<HTMLCanvasElement>("effort"),
  info: $("info"),
  localctl: $("localctl"),
  localclip: $<HTMLSelectElement>("localclip"),
  localctrl: $<HTMLSelectElement>("localctrl"),
  localgain: $<HTMLInputElement>("localgain"),
  locallatency: $<HTMLInputElement>("locallatency"),
  localrestart: $<HTMLButtonElement>("localrestart"),
  localdome: $<HTMLInputElement>("localdome"),
  localfile: $<HTMLInputElement>("localfile"),
};

// ---------------------------------------------------------------- three.js
const renderer = new THREE.WebGLRenderer({ canvas: el.canvas, antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
renderer.setScissorTest(true);
renderer.xr.enabled = true;
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x1e2126);
scene.add(new THREE.HemisphereLight(0xffffff, 0x40444c, 1.6));
const sun = new THREE.DirectionalLight(0xffffff, 1.8);
sun.position.set(3, 6, 2);
scene.add(sun);
const world = new THREE.Group(); // everything in the rollouts' frame (y up after coords.ts)
scene.add(world);
const grid = new THREE.GridHelper(20, 40, 0x5a606b, 0x363a42);
world.add(grid);
const camera = new THREE.PerspectiveCamera(40, 1, 0.05, 200);
camera.position.set(4, 1.6, 1.5);
const controls = new OrbitControls(camera, el.canvas);
controls.target.set(0, 0.9, 0);
controls.enableDamping = false;
controls.addEventListener("change", () => (dirty = true));

// ---------------------------------------------------------------- state
const panels: Panel[] = [];
let time = 0;
let playing = false;
let speed = 1;
let liveFollow = false;
let dirty = true;
let framed = false;
let renders = 0;
let lastCentre: THREE.Vector3 | null = null;
let lastTick = performance.now();
let lastPlotLayer = 0;
let plotDirty = true;
let cursorDirty = true;
const messages: string[] = [];

const seekFromPlot = (t: number) => {
  pause();
  seek(t);
};
const plot = new ErrorPlot(el.plot, seekFromPlot);
/** The jointed body's torques and assist; shown while a jointed rollout is open. */
const effort = new EffortPlot(el.effort, seekFromPlot);

/** Give both plots the current lines (the effort plot: the jointed runs). */
function setPlotLines(): void {
  const lines = plotLines();
  plot.setLines(lines, duration());
  const jointed = lines.filter((l) => l.rollout.jointed);
  effort.setLines(jointed, duration());
  const hide = jointed.length === 0;
  if (el.effort.hidden !== hide) {
    el.effort.hidden = hide;
    resize();
  }
}

/** Scenery: a floor under the jointed body (it stands on one; the free body floats above the grid). */
const floor = new THREE.Mesh(new THREE.PlaneGeometry(200, 200), new THREE.MeshStandardMaterial({ color: 0x2b2f36, roughness: 0.95 }));
floor.name = "floor";
floor.rotation.x = -Math.PI / 2;
floor.position.y = -0.002; // just under the grid lines
floor.visible = false;
world.add(floor);

function withRollouts(): Panel[] {
  return panels.filter((p) => p.rollout && p.figure);
}

function dt(): number {
  return withRollouts()[0]?.rollout?.dt ?? 0.02;
}

/** Length of the timeline, s: the longest rollout. */
function duration(): number {
  let d = 0;
  for (const p of withRollouts()) {
    const r = p.rollout as Rollout;
    d = Math.max(d, (r.numFrames - 1) * r.dt);
  }
  return d;
}

function frameCount(): number {
  return Math.round(duration() / dt()) + 1;
}

function currentFrame(): number {
  return Math.max(0, Math.min(frameCount() - 1, Math.round(time / dt())));
}

/** The latest time every rollout has frames for (Infinity when all are complete). */
function loadedUntil(): number {
  let t = Infinity;
  for (const p of withRollouts()) {
    const r = p.rollout as Rollout;
    if (!r.complete) t = Math.min(t, Math.max(0, (r.count - 1) * r.dt));
  }
  return t;
}

function seek(t: number): void {
  time = Math.max(0, Math.min(duration(), t));
  dirty = true;
}

function play(): void {
  if (!withRollouts().length) return;
  if (currentFrame() >= frameCount() - 1 && !liveFollow) time = 0;
  playing = true;
  liveFollow = false;
  dirty = true;
}

function pause(): void {
  playing = false;
  liveFollow = false;
  dirty = true;
}

/** Advance exactly `n` frames of the timeline (the first rollout's dt), paused. */
function step(n: number): void {
  const f = Math.max(0, Math.min(frameCount() - 1, currentFrame() + n));
  pause();
  time = f * dt();
  dirty = true;
}

function setSpeed(s: number): void {
  speed = s;
  el.speed.value = String(s);
}

// ---------------------------------------------------------------- panels
function showMessages(): void {
  el.message.replaceChildren(
    ...messages.map((m) => {
      const p = document.createElement("p");
      p.textContent = m;
      return p;
    }),
  );
  el.message.hidden = messages.length === 0;
}

function fail(panel: Panel | null, message: string): void {
  if (panel) {
    panel.error = message;
    panel.tag.classList.add("failed");
    panel.tag.textContent = `${panel.label}: could not show ${panel.name}`;
  }
  const text = panel ? `${panel.label}: ${message}` : message;
  messages.push(text);
  showMessages();
  console.warn(`actnet viewer: ${text}`);
  dirty = true;
}

function attach(panel: Panel, rollout: Rollout): void {
  if (panel.figure) {
    world.remove(panel.figure.root);
    panel.figure.dispose();
  }
  panel.rollout = rollout;
  panel.figure = new RolloutFigure(rollout);
  panel.figure.setOverlay(el.overlay.checked);
  world.add(panel.figure.root);
  floor.visible = withRollouts().some((p) => (p.rollout as Rollout).jointed);
  const h = rollout.header;
  const latency = h.latency_steps ? `, latency ${h.latency_steps}` : "";
  panel.tag.textContent = `${panel.label}: ${h.clip ?? panel.name} · ${h.controller ?? "?"}${latency}`;
  panel.tag.title = panel.name;
  setPlotLines();
  updateInfo();
  dirty = true;
}

function updateInfo(): void {
  const parts = withRollouts().map((p) => {
    const r = p.rollout as Rollout;
    const s = r.header.summary as Record<string, unknown> | undefined;
    const gap = `gap > ${+(r.breakThreshold * 100).toFixed(2)} cm`;
    if (r.jointed) {
      const fell = s && typeof s.fell === "boolean" ? (s.fell ? ` · fell at ${Number(s.first_fall_s).toFixed(2)} s` : " · stayed up") : "";
      return `${p.label}: ${r.header.clip ?? p.name}, jointed, assist ${r.header.assist ?? "?"}${fell}`;
    }
    const broken = s && typeof s.broken === "boolean" ? (s.broken ? ` · broke at ${Number(s.first_break_s).toFixed(2)} s (${gap})` : ` · intact (no ${gap})`) : "";
    return `${p.label}: ${r.header.clip ?? p.name}, dt ${r.dt} s${broken}`;
  });
  el.info.textContent = parts.join("  |  ");
}

function makePanel(label: string, name: string, live = false): Panel {
  const tag = document.createElement("div");
  tag.className = "tag";
  tag.textContent = `${label}: loading ${name}…`;
  el.tags.append(tag);
  const panel: Panel = { label, name, rollout: null, figure: null, error: null, bytes: 0, live, tag };
  panels.push(panel);
  return panel;
}

async function loadFile(panel: Panel, url: string): Promise<void> {
  try {
    await streamRollout(url, panel.name, {
      onHeader(r) {
        attach(panel, r);
        if (panels.indexOf(panel) === 0 || !playing) play();
      },
      onFrames(r, bytes, total) {
        panel.bytes = bytes;
        panel.total = total;
        if (r.complete) setPlotLines();
        plotDirty = true;
        dirty = true;
      },
    });
  } catch (exc) {
    if (panel.figure) {
      world.remove(panel.figure.root);
      panel.figure.dispose();
      panel.figure = null;
      panel.rollout = null;
    }
    fail(panel, (exc as Error).message);
  }
}

function plotLines(): PlotLine[] {
  return withRollouts().map((p, i) => {
    const h = (p.rollout as Rollout).header;
    const latency = h.latency_steps ? `, latency ${h.latency_steps}` : "";
    return { rollout: p.rollout as Rollout, label: `${p.label}: ${h.clip ?? p.name}${latency}`, dash: i ? [5, 3] : [] };
  });
}

/** Write what the panel's tag says of its run. */
function setRunText(panel: Panel, text: string): void {
  panel.runText = panel.tag.textContent = text;
}

/** What a live run (streamed, or in the page) does to its panel as it goes. */
function liveCallbacks(panel: Panel, prefix: string) {
  const title = (r: Rollout) => `${prefix}: ${r.header.clip ?? "run"}`;
  return {
    onRun(r: Rollout) {
      attach(panel, r);
      setRunText(panel, `${title(r)} · ${r.header.controller ?? "?"}${r.header.latency_steps ? `, latency ${r.header.latency_steps}` : ""}`);
      framed = false;
      liveFollow = true;
      playing = false;
    },
    onFrames() {
      setPlotLines();
      dirty = true;
    },
    onEnd(r: Rollout, summary: Record<string, unknown>) {
      setRunText(panel, `${title(r)} · finished (${r.count} frames)`);
      r.header.summary = summary;
      updateInfo();
      setPlotLines();
      dirty = true;
    },
  };
}

function startLive(url: string): void {
  const panel = makePanel("live", "live run", true);
  panel.tag.textContent = "live: waiting for the run…";
  el.live.hidden = false;
  followLive(url, {
    onOpen() {
      panel.tag.textContent = panel.rollout ? panel.tag.textContent : "live: connected, waiting for the run…";
    },
    ...liveCallbacks(panel, "live"),
    onError(message) {
      el.status.textContent = message;
    },
  });
}

// ---------------------------------------------------------------- in-page run
let localRun: LocalRun | null = null;
let localPanel: Panel | null = null;
let siteScene: SceneSettings | undefined;
/** Clips from dropped or opened files, by their menu entry ("opened:NAME"). */
const openedClips = new Map<string, Clip>();
/** Counts the starts of in-page runs: only the latest one started goes on. */
let localGeneration = 0;

/** The site's shipped bundle (`actnet site` writes it beside the clips). */
const SITE_BUNDLE = "models/pretrained/";

function localOptions(): LocalRunOptions {
  const gain = Number(el.localgain.value);
  const latency = Number(el.locallatency.value);
  if (!(el.localgain.value.trim() && gain > 0 && gain <= 1)) throw new Error(`gain must be a number in (0, 1], got ${JSON.stringify(el.localgain.value)}`);
  if (!(el.locallatency.value.trim() && Number.isInteger(latency) && latency >= 0)) throw new Error(`latency must be a whole number of steps >= 0, got ${JSON.stringify(el.locallatency.value)}`);
  const speedText = new URLSearchParams(location.search).get("speed") ?? "1";
  const pace = Number(speedText);
  if (!(pace > 0 && pace <= 100)) throw new Error(`speed must be a number in (0, 100], got ${JSON.stringify(speedText)}`);
  return { controller: el.localctrl.value as LocalRunOptions["controller"], gain, latency, bundle: SITE_BUNDLE, speed: pace, dome: el.localdome.checked };
}

/** Suffixes of the motion files actnet reads that the page leaves to `actnet site --clip`. */
const SITE_ONLY_SUFFIXES = [".fbx", ".glb", ".gltf"];
/** The reading of the latest file opened; a later open, or another clip chosen, aborts it. */
let openAbort: AbortController | null = null;

/** Say what went wrong with a file: the run going on (if any) is left alone. */
function failOpen(panel: Panel, message: string): void {
  if (localRun && !panel.error) {
    messages.push(`${panel.label}: ${message}`);
    showMessages();
    panel.tag.textContent = panel.runText ?? `in-page: ${localRun.stats?.clip ?? "run"}`;
  } else fail(panel, message);
}

/** The clip of a file the user dropped or opened: a BVH file (retargeted in the page, in a worker), a rollout's groundtruth, or a clip file. */
async function clipOfFile(file: File, bytes: Uint8Array, signal: AbortSignal, panel?: Panel): Promise<Clip> {
  const suffix = file.name.slice(file.name.lastIndexOf(".")).toLowerCase();
  if (suffix === ".json") {
    const { parseClip } = await import("./sim/clip");
    let doc: unknown;
    try {
      doc = JSON.parse(new TextDecoder().decode(bytes));
    } catch (exc) {
      throw new Error(`${file.name}: not JSON (${(exc as Error).message})`);
    }
    return parseClip(doc, file.name);
  }
  if (suffix === ".rollout" || suffix === ".bvh") {
    if (!siteScene) throw new Error(`${file.name}: open the site's page (actnet site) to run this file: it needs the site's scene settings`);
    if (suffix === ".rollout") return (await import("./sim/dropped")).clipFromRollout(decodeRollout(bytes, file.name), siteScene);
    if (panel) panel.tag.textContent = `in-page: reading ${file.name}…`;
    return (await import("./motion/read")).readBvhFile(bytes, file.name, siteScene, signal);
  }
  if (SITE_ONLY_SUFFIXES.includes(suffix)) {
    throw new Error(`${file.name}: the page reads BVH files; put FBX and glTF files in the site with actnet site OUT/ --clip ${file.name} (and a --clip for every other clip the site should keep)`);
  }
  throw new Error(`${file.name}: the page runs BVH files (.bvh), rollouts (.rollout) and clip files (.json)`);
}

/** Run a file the user dropped or opened; only the latest one opened goes on. */
async function openLocalFile(file: File): Promise<void> {
  const panel = (localPanel ??= makePanel("live", "in-page run", true));
  openAbort?.abort();
  const abort = (openAbort = new AbortController());
  try {
    const clip = await clipOfFile(file, new Uint8Array(await file.arrayBuffer()), abort.signal, panel);
    if (abort.signal.aborted) return; // a later file, or another clip, was chosen meanwhile
    openAbort = null;
    const key = "opened:" + file.name;
    openedClips.set(key, clip);
    const existing = [...el.localclip.options].find((o) => o.value === key);
    if (existing) existing.textContent = clip.name;
    else el.localclip.add(new Option(clip.name, key));
    el.localclip.value = key;
    await startLocal(key, []);
  } catch (exc) {
    if (!abort.signal.aborted) failOpen(panel, (exc as Error)?.message ?? String(exc));
  }
}

el.localfile.addEventListener("change", () => {
  const file = el.localfile.files?.[0];
  if (file) void openLocalFile(file);
});
el.view.addEventListener("dragover", (e) => e.preventDefault());
el.view.addEventListener("drop", (e) => {
  e.preventDefault();
  const file = e.dataTransfer?.files?.[0];
  if (file && !el.localctl.hidden) void openLocalFile(file);
});

/** Run a clip file in the page (the static site, `?local=URL`); the viewer follows it live. */
async function startLocal(url: string, clips: Array<{ name: string; file: string }>): Promise<void> {
  el.localctl.hidden = false;
  el.live.hidden = false;
  if (!el.localclip.options.length) {
    const params = new URLSearchParams(location.search);
    if (params.get("gain")) el.localgain.value = params.get("gain") as string;
    if (params.get("latency")) el.locallatency.value = params.get("latency") as string;
    const controller = params.get("controller");
    if (controller !== null) {
      if ([...el.localctrl.options].some((o) => o.value === controller)) el.localctrl.value = controller;
      else messages.push(`controller ${JSON.stringify(controller)} is not one the page runs (${[...el.localctrl.options].map((o) => o.value).join(", ")}): running ${el.localctrl.value}`), showMessages();
    }
    el.localdome.checked = params.get("dome") === "1";
    const list = clips.some((c) => c.file === url) ? clips : [{ name: url.split("/").pop() || url, file: url }, ...clips];
    for (const c of list) el.localclip.add(new Option(c.name, c.file, false, c.file === url));
  }
  localPanel ??= makePanel("live", "in-page run", true);
  const panel = localPanel;
  let options: LocalRunOptions;
  try {
    options = localOptions(); // bad settings leave the run going
  } catch (exc) {
    fail(panel, (exc as Error).message);
    return;
  }
  const generation = ++localGeneration;
  openAbort?.abort(); // a file still being read would replace this run when it is done
  panel.error = null;
  panel.tag.classList.remove("failed");
  panel.runText = undefined;
  panel.tag.textContent = "in-page: loading MuJoCo and the clip…";
  localRun?.dispose();
  localRun = null;
  const { startLocalRun } = await import("./sim/local");
  if (generation !== localGeneration) return; // a later start came in while this one loaded
  try {
    const source = openedClips.get(url) ?? url;
    localRun = startLocalRun(source, options, {
      ...liveCallbacks(panel, "in-page"),
      onError(message) {
        fail(panel, message);
      },
    });
  } catch (exc) {
    fail(panel, (exc as Error).message);
  }
}

el.localrestart.addEventListener("click", () => void startLocal(el.localclip.value, []));
el.localdome.addEventListener("change", () => localRun?.setDome(el.localdome.checked));

/** Speed of a box the user throws, m/s. */
const THROW_SPEED = 5;
/** A thrown box starts this far before the point clicked on the follower, m. */
const THROW_DISTANCE = 1.2;
const raycaster = new THREE.Raycaster();

/** A click (not a drag) on the follower throws a box at the point clicked. */
function throwAt(clientX: number, clientY: number): boolean {
  const figure = localPanel?.figure;
  if (!localRun || !figure) return false;
  const rect = el.canvas.getBoundingClientRect();
  const ndc = new THREE.Vector2(((clientX - rect.left) / rect.width) * 2 - 1, -((clientY - rect.top) / rect.height) * 2 + 1);
  raycaster.setFromCamera(ndc, camera);
  const hit = figure.pickFollower(raycaster);
  if (!hit) {
    el.status.textContent = "click on the follower (orange) to throw a box at it";
    return false;
  }
  const start = hit.point.map((p, i) => p - THROW_DISTANCE * hit.direction[i]);
  localRun.throwBox(start, hit.direction.map((d) => THROW_SPEED * d));
  el.status.textContent = "box thrown";
  return true;
}

let pointerDown: [number, number] | null = null;
el.canvas.addEventListener("pointerdown", (e) => (pointerDown = [e.clientX, e.clientY]));
el.canvas.addEventListener("pointerup", (e) => {
  const down = pointerDown;
  pointerDown = null;
  if (down && Math.hypot(e.clientX - down[0], e.clientY - down[1]) < 5 && localRun) throwAt(e.clientX, e.clientY);
});

// A controller chosen while a run goes takes over that run, from the next step on.
el.localctrl.addEventListener("change", () => {
  if (!localRun || !localRun.stats || localRun.stats.done || localPanel?.error) return void startLocal(el.localclip.value, []);
  let options: LocalRunOptions;
  try {
    options = localOptions();
  } catch (exc) {
    el.status.textContent = (exc as Error).message;
    return;
  }
  localRun.switchTo(options).then(
    (name) => name && localPanel && setRunText(localPanel, `in-page: ${localRun?.stats?.clip ?? "run"} · ${name} (from step ${localRun?.stats?.steps ?? "?"})`),
    (exc) => (el.status.textContent = (exc as Error).message), // the run goes on with its controller
  );
});
el.localclip.addEventListener("change", () => void startLocal(el.localclip.value, []));

// ---------------------------------------------------------------- camera
function frameCamera(): void {
  const p = withRollouts()[0];
  if (!p || !p.figure || !p.rollout || p.rollout.count === 0) return;
  const fig = p.figure;
  const centre = fig.centre(currentFrame());
  const height = p.rollout.header.rig.height || 1.75;
  centre.y = Math.max(centre.y, 0.45 * height);
  // Fit the body's height and the pair's width (arms out) into the first viewport.
  const halfHeight = 0.58 * height;
  const halfWidth = (fig.isOverlay ? 0 : fig.spacing / 2) + 0.3 * height;
  const n = Math.max(1, withRollouts().length);
  const aspect = el.canvas.clientWidth / n / Math.max(1, el.canvas.clientHeight);
  const tanV = Math.tan(THREE.MathUtils.degToRad(camera.fov) / 2);
  const dist = 1.1 * Math.max(halfHeight / tanV, halfWidth / (tanV * aspect)) + 0.3 * height;
  const dir = new THREE.Vector3(1, 0.3, 0.14).normalize(); // in front, a little above and to the side
  controls.target.copy(centre);
  camera.position.copy(centre).addScaledVector(dir, dist);
  controls.update();
  lastCentre = centre.clone();
  framed = true;
  dirty = true;
}

function followCamera(frame: number): void {
  const p = withRollouts()[0];
  if (!el.follow.checked || !p?.figure || !lastCentre) return;
  const c = p.figure.centre(frame);
  const delta = new THREE.Vector3(c.x - lastCentre.x, 0, c.z - lastCentre.z);
  if (delta.lengthSq() > 0) {
    camera.position.add(delta);
    controls.target.add(delta);
    controls.update();
  }
  lastCentre.set(c.x, lastCentre.y, c.z);
}

// ---------------------------------------------------------------- rendering
function resize(): void {
  const w = el.view.clientWidth;
  const h = el.view.clientHeight;
  renderer.setSize(w, h, false);
  dirty = true;
  plotDirty = true;
}
new ResizeObserver(resize).observe(el.view);

function render(): void {
  const shown = withRollouts();
  const w = el.canvas.clientWidth;
  const h = el.canvas.clientHeight;
  const frame = currentFrame();
  for (const p of shown) (p.figure as RolloutFigure).show(Math.round((frame * dt()) / (p.rollout as Rollout).dt));
  if (renderer.xr.isPresenting) {
    // One scene for both eyes: the rollouts stand one behind the other.
    renderer.setScissorTest(false);
    shown.forEach((p, i) => {
      const fig = p.figure as RolloutFigure;
      fig.root.visible = true;
      fig.root.position.set(0, 0, -i * 2 * fig.spacing);
    });
    renderer.render(scene, camera);
  } else {
    const n = Math.max(1, shown.length);
    const vw = Math.floor(w / n);
    renderer.setScissorTest(true);
    if (!shown.length) {
      renderer.setViewport(0, 0, w, h);
      renderer.setScissor(0, 0, w, h);
      camera.aspect = w / Math.max(1, h);
      camera.updateProjectionMatrix();
      renderer.render(scene, camera);
    }
    shown.forEach((p, i) => {
      shown.forEach((q, j) => ((q.figure as RolloutFigure).root.visible = i === j && q.rollout!.count > 0));
      (p.figure as RolloutFigure).root.position.set(0, 0, 0);
      const x = i * vw;
      const width = i === n - 1 ? w - x : vw;
      renderer.setViewport(x, 0, width, h);
      renderer.setScissor(x, 0, width, h);
      camera.aspect = width / Math.max(1, h);
      camera.updateProjectionMatrix();
      renderer.render(scene, camera);
    });
    // Tags over their viewports; those of panels that failed are said by the message box.
    shown.forEach((p, i) => {
      p.tag.style.left = `${(i * 100) / n}%`;
      p.tag.style.width = `${100 / n}%`;
    });
    for (const p of panels) p.tag.hidden = shown.length > 0 && !shown.includes(p);
  }
  renders++;
}

function updateControls(): void {
  const n = frameCount();
  const f = currentFrame();
  el.timeline.max = String(Math.max(0, n - 1));
  el.timeline.value = String(f); // the slider's own input seeks to the same frame
  const d = duration();
  el.readout.textContent = `frame ${f} / ${Math.max(0, n - 1)} · ${(f * dt()).toFixed(2)} s / ${d.toFixed(2)} s`;
  el.play.textContent = playing ? "❚❚ Pause" : "▶ Play";
  el.play.setAttribute("aria-pressed", String(playing));
  el.live.classList.toggle("on", liveFollow);
  const loading = panels.filter((p) => p.rollout && !p.rollout.complete && !p.live);
  const live = panels.find((p) => p.live && p.rollout);
  if (loading.length) {
    el.status.textContent = loading
      .map((p) => {
        const pct = p.total ? ` ${Math.floor((100 * p.bytes) / p.total)}%` : "";
        return `loading ${p.label}${pct} (${(p.rollout as Rollout).count} frames)`;
      })
      .join(", ");
  } else if (live && live.rollout) {
    el.status.textContent = live.rollout.complete ? `live run finished: ${live.rollout.count} frames` : `● live: ${live.rollout.count} frames`;
  } else if (!el.status.dataset.sticky) {
    el.status.textContent = "";
  }
}

function tick(now: number): void {
  const elapsed = Math.min(0.25, Math.max(0, (now - lastTick) / 1000));
  lastTick = now;
  const shown = withRollouts();
  if (shown.length) {
    if (!framed && shown[0].rollout!.count > 0) frameCamera();
    if (liveFollow) {
      const r = shown[0].rollout as Rollout;
      const t = Math.max(0, (r.count - 1) * r.dt);
      if (t !== time) {
        time = t;
        dirty = true;
      }
    } else if (playing) {
      const d = duration();
      const until = Math.min(d, loadedUntil());
      time = Math.min(time + elapsed * speed, until);
      if (time >= d - 1e-9) {
        time = d;
        playing = false;
        if (panels.some((p) => p.live && p.rollout && !p.rollout.complete)) liveFollow = true;
      }
      dirty = true;
    }
  }
  if (dirty || renderer.xr.isPresenting) {
    followCamera(currentFrame());
    render();
    updateControls();
    dirty = false;
    cursorDirty = true;
  }
  if (plotDirty && now - lastPlotLayer > 250) {
    setPlotLines();
    lastPlotLayer = now;
    plotDirty = false;
    cursorDirty = true;
  }
  if (cursorDirty) {
    plot.draw(currentFrame() * dt());
    if (!el.effort.hidden) effort.draw(currentFrame() * dt());
    cursorDirty = false;
  }
}

// ---------------------------------------------------------------- UI wiring
el.play.addEventListener("click", () => (playing ? pause() : play()));
el.step.addEventListener("click", () => step(1));
el.back.addEventListener("click", () => step(-1));
el.start.addEventListener("click", () => {
  pause();
  seek(0);
});
el.live.addEventListener("click", () => {
  playing = false;
  liveFollow = true;
  dirty = true;
});
for (const s of SPEEDS) {
  const o = document.createElement("option");
  o.value = String(s);
  o.textContent = `${s}×`;
  el.speed.append(o);
}
setSpeed(1);
el.speed.addEventListener("change", () => setSpeed(Number(el.speed.value)));
el.timeline.addEventListener("input", () => {
  pause();
  seek(Number(el.timeline.value) * dt());
});
el.overlay.addEventListener("change", () => {
  for (const p of withRollouts()) p.figure?.setOverlay(el.overlay.checked);
  frameCamera();
});
el.follow.addEventListener("change", () => {
  lastCentre = withRollouts()[0]?.figure?.centre(currentFrame()) ?? null;
});
window.addEventListener("keydown", (e) => {
  // Keys act once wherever the focus is (preventDefault stops a focused button or the slider
  // from acting on the same key), except in a select, which keeps its own keys.
  if (e.target instanceof HTMLInputElement && e.target.type !== "range" && e.target.type !== "checkbox") return;
  if (e.target instanceof HTMLSelectElement || e.ctrlKey || e.metaKey || e.altKey) return;
  const k = e.key;
  if (k === " ") (playing ? pause() : play());
  else if (k === "ArrowRight" || k === ".") step(e.shiftKey ? 10 : 1);
  else if (k === "ArrowLeft" || k === ",") step(e.shiftKey ? -10 : -1);
  else if (k === "Home") (pause(), seek(0));
  else if (k === "End") (pause(), seek(duration()));
  else if (k === "]") setSpeed(SPEEDS[Math.min(SPEEDS.length - 1, SPEEDS.indexOf(speed) + 1)] ?? 1);
  else if (k === "[") setSpeed(SPEEDS[Math.max(0, SPEEDS.indexOf(speed) - 1)] ?? 1);
  else if (k === "o" || k === "O") (el.overlay.click());
  else if (k === "f" || k === "F") (el.follow.click());
  else if (k === "r" || k === "R") frameCamera();
  else if (k === "l" || k === "L") el.live.hidden || el.live.click();
  else return;
  e.preventDefault();
});

const vrButton = VRButton.createButton(renderer);
el.vr.append(vrButton);
renderer.xr.addEventListener("sessionstart", () => {
  world.position.set(0, 0, -2.5);
  world.rotation.y = -Math.PI / 2; // the avatars (facing +x) face the viewer (looking along -z)
  dirty = true;
});
renderer.xr.addEventListener("sessionend", () => {
  world.position.set(0, 0, 0);
  world.rotation.y = 0;
  dirty = true;
});

// For tests and the console: the viewer's state and controls.
declare global {
  interface Window {
    actnetViewer: unknown;
  }
}
window.actnetViewer = {
  get state() {
    return {
      frame: currentFrame(),
      frames: frameCount(),
      time,
      duration: duration(),
      playing,
      speed,
      liveFollow,
      renders,
      plotDraws: plot.drawCount,
      effortDraws: effort.drawCount,
      effortShown: !el.effort.hidden,
      floor: floor.visible,
      messages: messages.slice(),
      panels: panels.map((p) => ({
        label: p.label,
        name: p.name,
        error: p.error,
        count: p.rollout?.count ?? 0,
        numFrames: p.rollout?.numFrames ?? 0,
        complete: p.rollout?.complete ?? false,
        hasBox: p.figure?.hasBox ?? false,
        footBoxes: p.figure?.footBoxes ?? 0,
        jointed: p.rollout?.jointed ?? false,
        follower: p.figure ? p.figure.followerPositions(Math.round((currentFrame() * dt()) / (p.rollout as Rollout).dt)) : null,
      })),
    };
  },
  play,
  pause,
  seek,
  step,
  setSpeed,
  /** The browser client of `actnet serve` (docs/PROTOCOL.md), for scripts and the console. */
  ActnetClient,
  /** The in-page run (the static site): its stats, and the follower's float64 states so far. */
  local: {
    get stats() {
      return localRun?.stats ?? null;
    },
    states: (): Promise<number[]> => (localRun ? localRun.states() : Promise.resolve([])),
    restart: () => startLocal(el.localclip.value, []),
    /** Steps per second of the loop unpaced (a fresh run of the same clip and settings). */
    throughput: (steps: number): Promise<number | null> => (localRun ? localRun.throughput(steps) : Promise.resolve(null)),
    /** Where the middle of follower bone `bone`'s segment is drawn: CSS px from the 3D view's top left. */
    screenPoint(bone: number): { x: number; y: number } | null {
      const figure = localPanel?.figure;
      if (!figure) return null;
      const p = figure.followerSegmentMiddle(bone).project(camera);
      const rect = el.canvas.getBoundingClientRect();
      return { x: ((p.x + 1) / 2) * rect.width, y: ((1 - p.y) / 2) * rect.height };
    },
    throwAt,
    /** The clip the page makes of the BVH file at `url` (as a dropped file): name, frames, rig, groundtruth as plain arrays. */
    async readMotion(url: string) {
      const response = await fetch(url);
      if (!response.ok) throw new Error(`${url}: HTTP ${response.status}`);
      const bytes = new Uint8Array(await response.arrayBuffer());
      const name = url.split("/").pop() || url;
      const clip = await clipOfFile(new File([bytes], name), bytes, new AbortController().signal);
      return { name: clip.name, dt: clip.dt, numFrames: clip.numFrames, rig: clip.rig, mjcf: clip.scene.mjcf, positions: Array.from(clip.positions), rotations: Array.from(clip.rotations) };
    },
    /** How many BVH files the page is reading now (their workers alive). */
    readsInFlight: async (): Promise<number> => (await import("./motion/read")).readsInFlight(),
    /** Switch the running loop to another controller ("analytic", "compensated", "network"). */
    switchTo: (controller: string): Promise<string | null> => {
      el.localctrl.value = controller;
      return localRun ? localRun.switchTo(localOptions()) : Promise.resolve(null);
    },
  },
};

// ---------------------------------------------------------------- start
renderer.setAnimationLoop(tick);
resize();
sessionInfo(location.search)
  .then((session) => {
    if (session.title) document.title = session.title;
    if (session.live) startLive(session.live);
    siteScene = session.scene;
    if (session.local) void startLocal(session.local, session.clips ?? []);
    const labels = ["A", "B", "C", "D"];
    session.rollouts.forEach((r, i) => void loadFile(makePanel(labels[i] ?? String(i + 1), r.name), r.url));
    if (!session.live && !session.local && !session.rollouts.length) fail(null, "no rollout to show: pass a file to `actnet view FILE`");
  })
  .catch((exc) => fail(null, (exc as Error).message));
