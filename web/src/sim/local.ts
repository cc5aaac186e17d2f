/**
 * A run in the page: the free body's closed loop stepped in real time (50 Hz for dt = 0.02 s)
 * on MuJoCo's WebAssembly build, in a Web Worker (src/sim/worker.ts) so that rendering never
 * holds the physics back; its frames go to a live rollout the viewer shows as it shows a live
 * run from `actnet simulate --view`.
 */

import type { MainModule } from "@mujoco/mujoco";
import { liveRollout, type Rollout, type RolloutHeader } from "../rollout";
import type { Clip } from "./clip";
import { FreeBodyLoop, type FreeBodyController } from "./freebody";
import { Dome } from "./dome";
import { stepErrors } from "./kernels";

/** The controllers the page runs. */
export const CONTROLLERS = ["analytic", "compensated", "network"] as const;
export type ControllerKind = (typeof CONTROLLERS)[number];

/** What the page runs: the controller and its observation latency. */
export interface LocalRunOptions {
  controller: ControllerKind;
  /** Analytic and compensated: the fraction of the error closed per step. */
  gain: number;
  /** Observation latency, control steps. */
  latency: number;
  /** Network: the bundle folder's URL (bundle.json and model.onnx in it), relative to the page. */
  bundle?: string;
  /** Pace: 1 is real time (the default), 2 twice as fast, ... */
  speed?: number;
  /** The collider dome throws boxes at the follower (the user can throw them either way). */
  dome?: boolean;
  /** Seeds the dome's random choices. */
  seed?: number;
}

export interface LocalRunCallbacks {
  onRun(rollout: Rollout): void;
  onFrames(rollout: Rollout): void;
  onEnd(rollout: Rollout, summary: Record<string, unknown>): void;
  onError(message: string): void;
}

/** Where a paced run's output goes (the worker posts it to the page). */
export interface RunSink {
  header(header: RolloutHeader): void;
  frames(bytes: Uint8Array, stats: LocalRunStats): void;
  end(summary: Record<string, unknown>, stats: LocalRunStats): void;
  error(message: string): void;
}

/** Measured while the run goes: how closely the page kept real time. */
export interface LocalRunStats {
  steps: number;
  clip: string;
  controller: string;
  latency: number;
  /** Physics steps per wall-clock second since the run started. */
  stepsPerSecond: number;
  /** Longest time one tick spent stepping, ms. */
  longestTickMs: number;
  /** Steps the run fell behind real time by (it then slows down: no clip frame is skipped;
   * it never runs more than a few steps per tick). */
  droppedSteps: number;
  /** Controller switches during the run: the step the new one took over at, and its name. */
  switches: Array<{ step: number; controller: string }>;
  /** Boxes thrown (by the dome or the user) and the steps the follower was touched during
   * (like `switches`: complete in the stats of the run's end; empty while it goes). */
  launches: Array<{ step: number; by: string }>;
  contactSteps: number[];
  done: boolean;
}

const FIELDS = [
  { name: "time", shape: [], unit: "s" },
  { name: "groundtruth_pos", shape: [16, 3], unit: "m" },
  { name: "groundtruth_quat", shape: [16, 4], unit: "wxyz" },
  { name: "follower_pos", shape: [16, 3], unit: "m" },
  { name: "follower_quat", shape: [16, 4], unit: "wxyz" },
  { name: "box_qpos", shape: [7], unit: "m, wxyz" },
  { name: "pos_err", shape: [16], unit: "m" },
  { name: "rot_err", shape: [16], unit: "deg" },
  { name: "gap", shape: [15], unit: "m" },
  { name: "contact", shape: [], unit: "bool" },
];
/** Where each field starts in a frame (float32 values) and the frame's length. */
const AT: Record<string, number> = {};
const FLOATS_PER_FRAME = FIELDS.reduce((at, f) => ((AT[f.name] = at), at + f.shape.reduce((a, b) => a * b, 1)), 0);
/** At most this many steps per tick: after a stall the run slows down rather than freezing. */
const MAX_STEPS_PER_TICK = 5;

let mujocoModule: Promise<MainModule> | null = null;

/** MuJoCo's WebAssembly build, loaded once (its .wasm sits beside the page's script). */
export function loadMujoco(): Promise<MainModule> {
  mujocoModule ??= import("@mujoco/mujoco").then((m) => m.default());
  return mujocoModule;
}

/** The paced loop and the frames it makes (runs in the worker). */
export class PacedRun {
  readonly loop: FreeBodyLoop;
  private readonly frame = new Float32Array(FLOATS_PER_FRAME);
  private pending: Float32Array[] = [];
  private readonly posErr = new Float64Array(16);
  private readonly rotErr = new Float64Array(16);
  private readonly gap = new Float64Array(15);
  private readonly offsets: Float64Array;
  private readonly parents: Int32Array;
  private started = 0;
  private timer: ReturnType<typeof setInterval> | null = null;
  private busy = false;
  readonly dome: Dome;
  stats: LocalRunStats;

  constructor(private readonly mj: MainModule, readonly clip: Clip, readonly options: LocalRunOptions, controller: FreeBodyController, private readonly sink: RunSink) {
    this.loop = new FreeBodyLoop(mj, clip, controller, options.latency);
    this.offsets = new Float64Array(clip.rig.offsets.flat());
    this.parents = new Int32Array(clip.rig.parents ?? [-1, 0, 1, 2, 2, 4, 5, 2, 7, 8, 0, 10, 11, 0, 13, 14]);
    this.dome = new Dome(clip.scene.dome, options.dome ?? false, options.seed ?? 0, clip.dt);
    this.stats = {
      steps: 0, clip: clip.name, controller: controller.name, latency: options.latency, stepsPerSecond: 0, longestTickMs: 0,
      droppedSteps: 0, switches: [], launches: this.dome.launches, contactSteps: [], done: false,
    };  // prettier-ignore
  }

  /** Announce the run and start stepping in real time. */
  start(): void {
    const clip = this.clip;
    this.sink.header({
      format: "actnet-rollout", version: 1, dt: clip.dt, num_frames: clip.numFrames + 1, bones: clip.rig.bones ?? [],
      parents: Array.from(this.parents), rig: clip.rig, clip: clip.name, controller: this.stats.controller,
      latency_steps: this.options.latency, summary: {}, fields: FIELDS, local: true, dome: { ...clip.scene.dome },
    });
    this.appendFrame(0);
    this.flush();
    this.started = performance.now();
    const period = this.loop.dt * 1000;
    this.timer = setInterval(() => this.tick(), Math.max(1, period / 2));
  }

  stop(): void {
    if (this.timer !== null) clearInterval(this.timer);
    this.timer = null;
  }

  private nextController: FreeBodyController | null = null;

  /** Another controller takes over from the next step on: it learns the commands in flight
   * and the last observed groundtruth (see `FreeBodyController.takeOver`). */
  switchTo(controller: FreeBodyController): void {
    this.nextController?.dispose?.();
    this.nextController = controller;
  }

  private takeOver(): void {
    const controller = this.nextController as FreeBodyController;
    this.nextController = null;
    controller.reset();
    controller.takeOver?.(this.loop);
    this.loop.controller = controller;
    this.stats.controller = controller.name;
    this.stats.switches.push({ step: this.loop.t, controller: controller.name });
  }

  private async tick(): Promise<void> {
    if (this.busy || this.timer === null) return;
    this.busy = true;
    try {
      await this.steps();
    } catch (exc) {
      this.stop();
      this.sink.error(`in-page run: ${(exc as Error).message}`);
    } finally {
      this.busy = false;
    }
  }

  private async steps(): Promise<void> {
    const speed = this.options.speed ?? 1;
    const due = Math.floor(((performance.now() - this.started) * speed) / (this.loop.dt * 1000)) - this.stats.droppedSteps;
    let todo = Math.min(due - this.loop.t, this.loop.steps - this.loop.t);
    const most = MAX_STEPS_PER_TICK * Math.ceil(speed);
    if (todo > most) {
      this.stats.droppedSteps += todo - most;
      todo = most;
    }
    if (todo <= 0) return;
    const t0 = performance.now();
    for (let i = 0; i < todo; i++) {
      if (this.nextController) this.takeOver();
      this.dome.beforeStep(this.loop.t, this.loop);
      await this.loop.step();
      if (this.loop.contact[this.loop.t - 1]) this.stats.contactSteps.push(this.loop.t - 1);
      this.appendFrame(this.loop.t);
    }
    const took = performance.now() - t0;
    const s = this.stats;
    s.steps = this.loop.t;
    s.longestTickMs = Math.max(s.longestTickMs, took);
    s.stepsPerSecond = s.steps / ((performance.now() - this.started) / 1000);  // at speed 1: 1 / dt
    this.flush();
    if (this.loop.done) {
      this.stop();
      s.done = true;
      this.sink.end({ steps: s.steps, steps_per_second: s.stepsPerSecond, longest_tick_ms: s.longestTickMs, dropped_steps: s.droppedSteps }, s);
    }
  }

  private flush(): void {
    const n = this.pending.length;
    if (!n) return;
    const out = new Float32Array(n * FLOATS_PER_FRAME);
    this.pending.forEach((f, i) => out.set(f, i * FLOATS_PER_FRAME));
    this.pending = [];
    this.sink.frames(new Uint8Array(out.buffer), this.stats);
  }

  /** Frame i of the rollout: state s_i, the groundtruth frame shown with it, s_i's errors. */
  private appendFrame(i: number): void {
    const { clip, frame } = this;
    const g = Math.min(i, clip.numFrames - 1);
    const q = this.loop.state(i);
    frame[AT.time] = i * clip.dt;
    frame.set(clip.positions.subarray(48 * g, 48 * g + 48), AT.groundtruth_pos);
    frame.set(clip.rotations.subarray(64 * g, 64 * g + 64), AT.groundtruth_quat);
    for (let b = 0; b < 16; b++) {
      for (let k = 0; k < 3; k++) frame[AT.follower_pos + 3 * b + k] = q[7 * b + k];
      for (let k = 0; k < 4; k++) frame[AT.follower_quat + 4 * b + k] = q[7 * b + 3 + k];
    }
    this.loop.boxPose(frame, AT.box_qpos);
    if (i > 0) {
      const t = i - 1; // s_i was commanded toward g_{i-1}
      stepErrors(q, clip.positions.subarray(48 * t, 48 * t + 48), clip.rotations.subarray(64 * t, 64 * t + 64), this.offsets, this.parents, this.posErr, this.rotErr, this.gap);
      frame.set(this.posErr, AT.pos_err);
      frame.set(this.rotErr, AT.rot_err);
      frame.set(this.gap, AT.gap);
      frame[AT.contact] = this.loop.contact[t];
    } else {
      frame.fill(0, AT.pos_err, FLOATS_PER_FRAME);
    }
    this.pending.push(frame.slice());
  }

  /** Unpaced: a fresh loop on the same clip and settings, `steps` steps as fast as the page
   * can; returns steps per second (for the bench). */
  async throughput(steps: number, controller: FreeBodyController): Promise<number> {
    const loop = new FreeBodyLoop(this.mj, this.clip, controller, this.loop.latency);
    try {
      const t0 = performance.now();
      let done = 0;
      while (done < steps) {
        if (loop.done) loop.reset();
        await loop.step();
        done++;
      }
      return done / ((performance.now() - t0) / 1000);
    } finally {
      loop.dispose();
    }
  }

  dispose(): void {
    this.stop();
    this.loop.dispose();
  }
}

/** The page's side of a run in the worker. */
export class LocalRun {
  stats: LocalRunStats | null = null;
  rollout: Rollout | null = null;
  private nextId = 1;
  private readonly replies = new Map<number, { resolve: (value: any) => void; reject: (error: Error) => void }>();

  constructor(private readonly worker: Worker, cb: LocalRunCallbacks) {
    worker.onmessage = (e: MessageEvent) => {
      const m = e.data;
      try {
        if (m.type === "run") {
          this.rollout = liveRollout(m.header, `in-page run of ${m.header.clip}`);
          cb.onRun(this.rollout);
        } else if (m.type === "frames" && this.rollout) {
          this.stats = m.stats;
          this.rollout.appendBytes(new Uint8Array(m.bytes));
          cb.onFrames(this.rollout);
        } else if (m.type === "end" && this.rollout) {
          this.stats = m.stats;
          this.rollout.complete = true;
          cb.onEnd(this.rollout, m.summary);
        } else if (m.type === "error") {
          cb.onError(m.message);
        } else if (m.type === "reply") {
          const pending = this.replies.get(m.id);
          this.replies.delete(m.id);
          if (m.error) pending?.reject(new Error(m.error));
          else pending?.resolve(m.value);
        }
      } catch (exc) {
        cb.onError(`in-page run: ${(exc as Error).message}`);
      }
    };
    worker.onerror = (e) => {
      cb.onError(`in-page run: the worker failed: ${e.message}`);
      this.rejectAll("the worker failed");
    };
  }

  private rejectAll(why: string): void {
    for (const { reject } of this.replies.values()) reject(new Error(`in-page run: ${why}`));
    this.replies.clear();
  }

  private ask(what: string, arg?: number, options?: LocalRunOptions): Promise<any> {
    const id = this.nextId++;
    return new Promise((resolve, reject) => {
      this.replies.set(id, { resolve, reject });
      this.worker.postMessage({ type: what, id, arg, options: options && withAbsoluteBundle(options) });
    });
  }

  /** The follower's float64 states so far, (t + 1) x 16 x 7 flat. */
  states(): Promise<number[]> {
    return this.ask("states");
  }

  /** Steps per second of the loop unpaced (a fresh run of the same clip and settings). */
  throughput(steps: number): Promise<number> {
    return this.ask("throughput", steps);
  }

  /** Turn the dome on or off. */
  setDome(enabled: boolean): void {
    this.worker.postMessage({ type: "dome", enabled });
  }

  /** Throw a box from `start` (3) m at `velocity` (3) m/s, world frame, at the next step. */
  throwBox(start: number[], velocity: number[]): void {
    this.worker.postMessage({ type: "throw", start, velocity });
  }

  /** Switch the running loop to another controller (its settings: `options`). */
  switchTo(options: LocalRunOptions): Promise<string> {
    return this.ask("switch", undefined, options);
  }

  dispose(): void {
    this.worker.onmessage = null;
    this.worker.onerror = null;
    this.worker.terminate();
    this.rejectAll("the run was replaced");
  }
}

/** Start a run in a worker: of the clip file at a URL (relative to the page), or of a clip. */
export function startLocalRun(source: string | Clip, options: LocalRunOptions, cb: LocalRunCallbacks): LocalRun {
  const worker = new Worker(new URL("sim-worker.js", import.meta.url), { type: "module" });
  const run = new LocalRun(worker, cb);
  const what = typeof source === "string" ? { url: new URL(source, location.href).href } : { clip: source };
  worker.postMessage({ type: "start", ...what, options: withAbsoluteBundle(options) });
  return run;
}

function withAbsoluteBundle(options: LocalRunOptions): LocalRunOptions {
  return options.bundle ? { ...options, bundle: new URL(options.bundle, location.href).href } : options;
}
