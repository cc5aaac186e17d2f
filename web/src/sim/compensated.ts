/**
 * The latency-compensated analytic controller and its state predictor, the same as actnet's
 * Python ones (src/actnet/control/compensated.py): the late observation advanced by the
 * commands still in flight, the groundtruth extrapolated as a body at its last joint rates.
 */

import type { FreeBodyController, FreeBodyLoop, FreeObservation } from "./freebody";
import { conjMul, fromRotvec, mul, mulConj, PARENTS, parentOffsets, rotate, splitQpos, toRotvec, turnAll } from "./quat";

const N = 16;

export interface Prediction {
  /** (16 x 3) m, (16 x 4): the follower predicted at the observation's step. */
  pos: Float64Array;
  quat: Float64Array;
  /** The groundtruth predicted at that step. */
  targetPos: Float64Array;
  targetQuat: Float64Array;
  /** Commands in flight that were applied to the prediction. */
  inFlight: number;
}

export class StatePredictor {
  private sentV: Float64Array[] = [];
  private sentW: Float64Array[] = [];
  private lastTarget: [Float64Array, Float64Array] | null = null;
  private lastObsStep = -1;

  constructor(readonly extrapolate = true) {}

  reset(): void {
    this.sentV = [];
    this.sentW = [];
    this.lastTarget = null;
    this.lastObsStep = -1;
  }

  predict(obs: FreeObservation): Prediction {
    const pos = new Float64Array(3 * N), quat = new Float64Array(4 * N);
    splitQpos(obs.qpos, pos, quat);
    const inFlight = Math.min(obs.step - obs.observedStep, this.sentV.length);
    const next = new Float64Array(4 * N);
    for (let j = this.sentV.length - inFlight; j < this.sentV.length; j++) {
      const v = this.sentV[j];
      for (let i = 0; i < 3 * N; i++) pos[i] += v[i] * obs.dt;
      quat.set(turnAll(this.sentW[j], obs.dt, quat, next));
    }
    const [targetPos, targetQuat] = this.predictedTarget(obs, inFlight);
    return { pos, quat, targetPos, targetQuat, inFlight };
  }

  /** Start from another controller's run: the commands it applied (oldest first) and the
   * groundtruth it last observed (at `observedStep`). */
  prime(commands: Array<[Float64Array, Float64Array]>, target: { step: number; pos: Float64Array; quat: Float64Array }): void {
    this.sentV = commands.map(([v]) => v.slice());
    this.sentW = commands.map(([, w]) => w.slice());
    this.lastTarget = [target.pos, target.quat];
    this.lastObsStep = target.step;
  }

  /** The last command [v (16 x 3), w (16 x 3)], world frame, or null. */
  lastSent(): [Float64Array, Float64Array] | null {
    const n = this.sentV.length;
    return n ? [this.sentV[n - 1], this.sentW[n - 1]] : null;
  }

  /** Record the command just issued; keep the last `keep` (latency + 1). */
  sent(v: Float64Array, w: Float64Array, keep: number): void {
    this.sentV.push(v.slice());
    this.sentW.push(w.slice());
    if (this.sentV.length > keep) {
      this.sentV.splice(0, this.sentV.length - keep);
      this.sentW.splice(0, this.sentW.length - keep);
    }
  }

  replaceLast(v: Float64Array, w: Float64Array): void {
    const n = this.sentV.length;
    if (n) {
      this.sentV[n - 1] = v.slice();
      this.sentW[n - 1] = w.slice();
    }
  }

  private predictedTarget(obs: FreeObservation, ahead: number): [Float64Array, Float64Array] {
    const tp = Float64Array.from(obs.targetPos), tq = Float64Array.from(obs.targetQuat);
    const prev = obs.observedStep === this.lastObsStep + 1 ? this.lastTarget : null;
    if (obs.observedStep !== this.lastObsStep) {
      this.lastTarget = [tp, tq];
      this.lastObsStep = obs.observedStep;
    }
    if (!this.extrapolate || ahead === 0 || prev === null) return [tp, tq];
    return extrapolatePose(prev[0], prev[1], tp, tq, ahead);
  }
}

/** The pose `ahead` steps after (pos, quat), given the pose one step before, at constant
 * root velocity and joint angular rates (the bone offsets are those of pos, quat). */
export function extrapolatePose(prevPos: Float64Array, prevQuat: Float64Array, pos: Float64Array, quat: Float64Array, ahead: number): [Float64Array, Float64Array] {
  const prevLocal = localRotations(prevQuat), local = localRotations(quat);
  const step = new Float64Array(4), rate = new Float64Array(3), turn = new Float64Array(4);
  const outLocal = new Float64Array(4 * N);
  for (let b = 0; b < N; b++) {
    mulConj(local, b, prevLocal, b, step, 0);
    toRotvec(step, 0, rate, 0);
    fromRotvec(rate, 0, ahead, turn, 0);
    mul(turn, 0, local, b, outLocal, b);
  }
  const outQuat = new Float64Array(4 * N);
  outQuat.set(outLocal.subarray(0, 4));
  for (let b = 1; b < N; b++) mul(outQuat, PARENTS[b], outLocal, b, outQuat, b);
  const offsets = parentOffsets(pos, quat, new Float64Array(3 * N));
  const outPos = new Float64Array(3 * N), r = new Float64Array(3);
  for (let i = 0; i < 3; i++) outPos[i] = pos[i] + ahead * (pos[i] - prevPos[i]);
  for (let b = 1; b < N; b++) {
    const p = PARENTS[b];
    rotate(outQuat, p, offsets, b, r, 0);
    for (let i = 0; i < 3; i++) outPos[3 * b + i] = outPos[3 * p + i] + r[i];
  }
  return [outPos, outQuat];
}

/** Each bone's rotation relative to its parent (the root's: world). */
export function localRotations(world: Float64Array): Float64Array {
  const local = Float64Array.from(world);
  for (let b = 1; b < N; b++) conjMul(world, PARENTS[b], world, b, local, b);
  return local;
}

/** Deadbeat control on the predicted state (src/actnet/control/compensated.py). */
export class CompensatedController implements FreeBodyController {
  readonly name: string;
  readonly predictor: StatePredictor;
  private readonly d = new Float64Array(4);

  constructor(readonly latency: number, readonly gain = 1, extrapolate = true) {
    if (!(Number.isInteger(latency) && latency >= 0)) throw new Error(`latency must be a whole number >= 0, got ${latency}`);
    this.predictor = new StatePredictor(extrapolate);
    this.name = `compensated(latency=${latency})`;
  }

  reset(): void {
    this.predictor.reset();
  }

  takeOver(loop: FreeBodyLoop): void {
    this.predictor.prime(loop.recentCommands(this.latency + 1), loop.observedAt(loop.t - 1));
  }

  command(obs: FreeObservation, v: Float64Array, w: Float64Array): void {
    const p = this.predictor.predict(obs);
    const k = this.gain / obs.dt;
    for (let i = 0; i < 3 * N; i++) v[i] = k * (p.targetPos[i] - p.pos[i]);
    for (let b = 0; b < N; b++) {
      mulConj(p.targetQuat, b, p.quat, b, this.d, 0);
      toRotvec(this.d, 0, w, b);
      for (let i = 0; i < 3; i++) w[3 * b + i] *= k;
    }
    this.predictor.sent(v, w, this.latency + 1);
  }
}
