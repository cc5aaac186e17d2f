/**
 * The network controller in the page: a model bundle (bundle.json + model.onnx) through
 * onnxruntime-web, with the same feature rows, windows, prediction under latency and joint-gap
 * correction as actnet's Python controller (src/actnet/control/network.py,
 * src/actnet/data/features.py, src/actnet/control/chain.py).
 */

import type * as Ort from "onnxruntime-web";
import { StatePredictor } from "./compensated";
import type { FreeBodyController, FreeBodyLoop, FreeObservation } from "./freebody";
import { analyticCommand } from "./kernels";
import { BONES, mulConj, PARENTS, parentOffsets, rotate, splitQpos, toRotvec, turnAll } from "./quat";

const N = 16;

/** A bundle's feature set (bundle.json "features"). */
export interface FeatureSpec {
  name: string;
  heading_frame: boolean;
  velocities: boolean;
  bones: string[];
  inflight_steps?: number;
}

export interface BundleInfo {
  features: FeatureSpec;
  seq_length: number;
  inputs: { shape: Array<number | string> };
  outputs: { shape: Array<number | string> };
}

/** Check that the page can compute this bundle's inputs; returns the bone indices. */
export function checkSpec(spec: FeatureSpec, source: string): number[] {
  if (spec.name !== "rotvec") throw new Error(`${source}: feature set ${JSON.stringify(spec.name)}: the page computes "rotvec" features only`);
  const idx = spec.bones.map((b) => BONES.indexOf(b));
  if (idx.some((i) => i < 0)) throw new Error(`${source}: unknown bones in ${JSON.stringify(spec.bones)}`);
  return idx;
}

/** The yaw-only rotation about z of the Hips' heading (src/actnet/data/features.py heading_quat). */
function headingQuat(qpos: ArrayLike<number>): Float64Array {
  const q = Float64Array.of(qpos[3], qpos[4], qpos[5], qpos[6]);
  const fwd = new Float64Array(3);
  rotate(q, 0, [1, 0, 0], 0, fwd, 0);
  const yaw = Math.atan2(fwd[1], fwd[0]);
  return Float64Array.of(Math.cos(yaw / 2), 0, 0, Math.sin(yaw / 2));
}

/**
 * The feature row (F,) of one observation: per bone [e_p, r (, v, w) (, in-flight commands)],
 * in the world or the heading frame, computed in float64 and stored as float32.
 * inflight: the last N commands (N x 16 x 6, world frame, oldest first).
 */
export function featureRow(spec: FeatureSpec, bones: number[], obs: FreeObservation, inflight: Float64Array | null, out: Float32Array): void {
  const frame = spec.heading_frame ? headingQuat(obs.qpos) : null;
  const per = 6 * (1 + (spec.velocities ? 1 : 0) + (spec.inflight_steps ?? 0));
  const vec = new Float64Array(3), tmp = new Float64Array(3), d = new Float64Array(4), quat = new Float64Array(4);
  const put = (b: number, slot: number, v: Float64Array) => {
    if (frame) {
      rotate(frame, 0, v, 0, tmp, 0, true);
      v = tmp;
    }
    for (let i = 0; i < 3; i++) out[b * per + 3 * slot + i] = v[i];
  };
  bones.forEach((bone, b) => {
    for (let i = 0; i < 3; i++) vec[i] = obs.targetPos[3 * bone + i] - obs.qpos[7 * bone + i];
    put(b, 0, vec);
    for (let i = 0; i < 4; i++) quat[i] = obs.qpos[7 * bone + 3 + i];
    mulConj(obs.targetQuat, bone, quat, 0, d, 0);
    toRotvec(d, 0, vec, 0);
    put(b, 1, vec);
    let slot = 2;
    if (spec.velocities) {
      for (let i = 0; i < 3; i++) vec[i] = obs.qvel[6 * bone + i];
      put(b, slot++, vec);
      rotate(quat, 0, obs.qvel.subarray(6 * bone + 3, 6 * bone + 6), 0, vec, 0);
      put(b, slot++, vec);
    }
    for (let k = 0; k < (spec.inflight_steps ?? 0); k++) {
      const base = (k * N + bone) * 6;
      for (let part = 0; part < 2; part++) {
        for (let i = 0; i < 3; i++) vec[i] = (inflight as Float64Array)[base + 3 * part + i];
        put(b, slot++, vec);
      }
    }
  });
}

/** The last seq feature rows, oldest first; the first row pushed fills the older slots. */
export class History {
  readonly window: Float32Array;
  count = 0;
  constructor(readonly seq: number, readonly width: number) {
    this.window = new Float32Array(seq * width);
  }
  push(row: Float32Array): Float32Array {
    if (this.count === 0) for (let s = 0; s < this.seq; s++) this.window.set(row, s * this.width);
    else {
      this.window.copyWithin(0, this.width);
      this.window.set(row, (this.seq - 1) * this.width);
    }
    this.count++;
    return this.window;
  }
  reset(): void {
    this.count = 0;
  }
}

/**
 * Linear velocities (16 x 3, m/s) with every non-root bone's replaced (by `amount`) by the one
 * that keeps its joint on its parent's segment (src/actnet/control/chain.py).
 */
export function chainVelocities(pos: ArrayLike<number>, quat: ArrayLike<number>, targetPos: ArrayLike<number>, targetQuat: ArrayLike<number>, v: Float64Array, w: Float64Array, dt: number, amount: number): Float64Array {
  const offsets = parentOffsets(targetPos, targetQuat, new Float64Array(3 * N));
  const turned = turnAll(w, dt, quat, new Float64Array(4 * N));
  const carried = new Float64Array(3 * N);
  for (let c = 1; c < N; c++) rotate(turned, PARENTS[c], offsets, c, carried, c);
  const out = Float64Array.from(v);
  const after = new Float64Array(3 * N);
  for (let i = 0; i < 3; i++) after[i] = pos[i] + v[i] * dt;
  for (let c = 1; c < N; c++) {
    const p = PARENTS[c];
    for (let i = 0; i < 3; i++) {
      const chain = (after[3 * p + i] + carried[3 * c + i] - pos[3 * c + i]) / dt;
      out[3 * c + i] = (1 - amount) * v[3 * c + i] + amount * chain;
      after[3 * c + i] = pos[3 * c + i] + out[3 * c + i] * dt;
    }
  }
  return out;
}

/** A bundle folder's bundle.json and an inference session of its model.onnx (URL ending in "/"). */
export async function loadBundle(ort: typeof Ort, url: string): Promise<{ info: BundleInfo; session: Ort.InferenceSession }> {
  const [infoRes, modelRes] = await Promise.all([fetch(new URL("bundle.json", url)), fetch(new URL("model.onnx", url))]);
  if (!infoRes.ok || !modelRes.ok) throw new Error(`${url}: the bundle's files are not there (HTTP ${infoRes.status}, ${modelRes.status})`);
  const info = (await infoRes.json()) as BundleInfo;
  const session = await ort.InferenceSession.create(new Uint8Array(await modelRes.arrayBuffer()), { executionProviders: ["wasm"], graphOptimizationLevel: "all" });
  return { info, session };
}

/** Commands from a bundle (see the module docstring); `command` is asynchronous (inference). */
export class NetworkController implements FreeBodyController {
  readonly name: string;
  private readonly bones: number[];
  private readonly history: History;
  private readonly row: Float32Array;
  private readonly predictor: StatePredictor | null;
  private readonly sent: Float64Array;
  private readonly inflightSteps: number;
  private readonly posBuf = new Float64Array(3 * N);
  private readonly quatBuf = new Float64Array(4 * N);

  constructor(private readonly ort: typeof Ort, private readonly session: Ort.InferenceSession, readonly info: BundleInfo, label: string, latency: number, readonly gapCorrection = 1, predict = true) {
    this.bones = checkSpec(info.features, label);
    this.inflightSteps = info.features.inflight_steps ?? 0;
    if (this.inflightSteps && latency !== this.inflightSteps) {
      throw new Error(`${label}: the bundle's in-flight command inputs were trained for ${this.inflightSteps} steps of latency, not ${latency}`);
    }
    const width = this.bones.length * 6 * (1 + (info.features.velocities ? 1 : 0) + this.inflightSteps);
    const shape = info.inputs?.shape ?? [];
    if (shape.length !== 3 || shape[1] !== info.seq_length || shape[2] !== width) {
      throw new Error(`${label}: the bundle's input shape ${JSON.stringify(shape)} is not [batch, ${info.seq_length}, ${width}] for its features`);
    }
    this.history = new History(info.seq_length, width);
    this.row = new Float32Array(width);
    this.predictor = predict && !this.inflightSteps ? new StatePredictor() : null;
    this.sent = new Float64Array(this.inflightSteps * N * 6);
    this.name = `network:${label}` + (predict ? "" : " (no prediction)") + (gapCorrection === 1 ? "" : ` (gap correction ${gapCorrection})`);
  }

  reset(): void {
    this.history.reset();
    this.sent.fill(0);
    this.predictor?.reset();
  }

  /** Takes over with the commands in flight and the last observed groundtruth; its window of
   * feature rows starts at this step (padded, as at the start of a run). */
  takeOver(loop: FreeBodyLoop): void {
    this.predictor?.prime(loop.recentCommands(Math.min(loop.t, loop.latency + 1)), loop.observedAt(loop.t - 1));
    const recent = loop.recentCommands(this.inflightSteps);
    recent.forEach(([v, w], i) => this.writeSent(this.inflightSteps - recent.length + i, v, w));
  }

  async command(obs: FreeObservation, v: Float64Array, w: Float64Array): Promise<void> {
    const inFlight = obs.step - obs.observedStep;
    const seen = this.predictor ? this.predicted(obs) : obs;
    await this.infer(seen, v, w);
    if (this.inflightSteps) {
      this.sent.copyWithin(0, N * 6);
      this.writeSent(this.inflightSteps - 1, v, w);
    }
    this.predictor?.sent(v, w, inFlight + 1);
  }

  /** In-flight command slot `slot` (0: oldest) := [v, w] (16 x 3 each). */
  private writeSent(slot: number, v: Float64Array, w: Float64Array): void {
    const base = slot * N * 6;
    for (let b = 0; b < N; b++) {
      for (let i = 0; i < 3; i++) {
        this.sent[base + 6 * b + i] = v[3 * b + i];
        this.sent[base + 6 * b + 3 + i] = w[3 * b + i];
      }
    }
  }

  /** The observation as predicted now (itself when nothing is in flight). */
  private predicted(obs: FreeObservation): FreeObservation {
    const p = (this.predictor as StatePredictor).predict(obs);
    if (p.inFlight === 0) return obs;
    const [lv, lw] = (this.predictor as StatePredictor).lastSent() as [Float64Array, Float64Array];
    const qpos = new Float64Array(7 * N), qvel = new Float64Array(6 * N), r = new Float64Array(3);
    for (let b = 0; b < N; b++) {
      for (let i = 0; i < 3; i++) qpos[7 * b + i] = p.pos[3 * b + i];
      for (let i = 0; i < 4; i++) qpos[7 * b + 3 + i] = p.quat[4 * b + i];
      for (let i = 0; i < 3; i++) qvel[6 * b + i] = lv[3 * b + i];
      rotate(p.quat, b, lw, b, r, 0, true);
      for (let i = 0; i < 3; i++) qvel[6 * b + 3 + i] = r[i];
    }
    return { step: obs.step, observedStep: obs.step, qpos, qvel, targetPos: p.targetPos, targetQuat: p.targetQuat, dt: obs.dt };
  }

  private async infer(obs: FreeObservation, v: Float64Array, w: Float64Array): Promise<void> {
    featureRow(this.info.features, this.bones, obs, this.inflightSteps ? this.sent : null, this.row);
    const window = this.history.push(this.row);
    const input = new this.ort.Tensor("float32", window, [1, this.history.seq, this.history.width]);
    const result = await this.session.run({ [this.session.inputNames[0]]: input });
    const y = result[this.session.outputNames[0]].data as Float32Array;
    if (!y.every(Number.isFinite)) throw new Error(`${this.name}: the network returned a non-finite velocity at step ${obs.step}`);
    if (this.bones.length < N) analyticCommand(obs.qpos, obs.targetPos, obs.targetQuat, 1, 1 / obs.dt, v, w);
    const h = this.info.features.heading_frame ? headingQuat(obs.qpos) : null;
    const vec = new Float64Array(3), out = new Float64Array(3);
    this.bones.forEach((bone, b) => {
      for (let part = 0; part < 2; part++) {
        for (let i = 0; i < 3; i++) vec[i] = y[6 * b + 3 * part + i];
        if (h) rotate(h, 0, vec, 0, out, 0);
        else out.set(vec);
        (part ? w : v).set(out, 3 * bone);
      }
    });
    if (this.gapCorrection) {
      splitQpos(obs.qpos, this.posBuf, this.quatBuf);
      v.set(chainVelocities(this.posBuf, this.quatBuf, obs.targetPos, obs.targetQuat, v, w, obs.dt, this.gapCorrection));
    }
  }
}
