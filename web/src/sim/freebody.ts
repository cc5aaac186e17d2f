/**
 * The free body's closed loop in the page: the same scene, step and actuation as actnet's
 * Python loop (src/actnet/sim/loop.py, sim/actuation.py), on MuJoCo's WebAssembly build.
 *
 * Step t: the groundtruth shows frame t; the controller sees the follower's state of step
 * k = max(t - latency, 0) and the groundtruth of frame k and commands per-bone velocities;
 * actuation sets the generalised force that reaches them in one Euler step; MuJoCo steps.
 */

import type { DoubleBuffer, MainModule, MjData, MjModel } from "@mujoco/mujoco";
import type { Clip } from "./clip";
import { analyticCommand, generalizedForce, velocityDelta } from "./kernels";

const BONES = 16;
const NQ = BONES * 7;
const NV = BONES * 6;

/** What a controller sees at step `step` (views: do not keep them). */
export interface FreeObservation {
  step: number;
  /** The step the state and the groundtruth were taken at (step minus the latency). */
  observedStep: number;
  /** (16 x 7) follower joint positions m and quaternions, world frame. */
  qpos: Float64Array;
  /** (16 x 6) follower velocities: linear m/s world, angular rad/s body frame. */
  qvel: Float64Array;
  /** (16 x 3) m and (16 x 4): the groundtruth pose. */
  targetPos: Float64Array;
  targetQuat: Float64Array;
  /** Control step, s. */
  dt: number;
}

/** A controller of the free body: per-bone velocities from what it observes. */
export interface FreeBodyController {
  readonly name: string;
  /** Before a run, or when it takes over a run. */
  reset(): void;
  /** Write v (16 x 3) m/s and w (16 x 3) rad/s, world frame (a network's is asynchronous). */
  command(obs: FreeObservation, v: Float64Array, w: Float64Array): void | Promise<void>;
  /** Another controller's command was applied this step (a switch): predict with it. */
  applied?(v: Float64Array, w: Float64Array): void;
}

/** The thesis's deadbeat controller (see src/actnet/control/analytic.py). */
export class AnalyticController implements FreeBodyController {
  readonly name: string;
  constructor(readonly gain = 1) {
    if (!(Number.isFinite(gain) && gain > 0)) throw new Error(`gain must be positive, got ${gain}`);
    this.name = gain === 1 ? "analytic" : `analytic(gain=${gain})`;
  }
  reset(): void {}
  command(obs: FreeObservation, v: Float64Array, w: Float64Array): void {
    analyticCommand(obs.qpos, obs.targetPos, obs.targetQuat, this.gain, 1 / obs.dt, v, w);
  }
}

export class FreeBodyLoop {
  readonly model: MjModel;
  readonly data: MjData;
  readonly dt: number;
  /** Follower states s_0 .. s_t: (T + 1) x 16 x 7, filled as the run goes. */
  readonly qpos: Float64Array;
  readonly steps: number;
  /** The next step to take. */
  t = 0;
  private readonly v = new Float64Array(BONES * 3);
  private readonly w = new Float64Array(BONES * 3);
  private readonly qvelDes = new Float64Array(NV);
  private readonly delta: Float64Array;
  private readonly mDelta: Float64Array;
  private readonly qvelHistory: Float64Array;
  private readonly damping: Float64Array;
  private readonly mocapStart: number;
  private readonly mDeltaBuffer: DoubleBuffer;

  /** The last command applied: v (16 x 3) m/s, w (16 x 3) rad/s, world frame. */
  get command(): [Float64Array, Float64Array] {
    return [this.v, this.w];
  }

  constructor(private readonly mj: MainModule, readonly clip: Clip, public controller: FreeBodyController, public latency = 0) {
    this.model = mj.MjModel.from_xml_string(clip.scene.mjcf);
    this.data = new mj.MjData(this.model);
    this.dt = this.model.opt.timestep;
    if (Math.abs(this.dt - clip.dt) > 1e-12) throw new Error(`${clip.name}: the scene's step ${this.dt} s is not the clip's ${clip.dt} s`);
    const damping = this.model.dof_damping;
    for (let i = 0; i < NV; i++) damping[i] = clip.scene.dof_damping[i];
    this.damping = new Float64Array(clip.scene.dof_damping);
    this.delta = new Float64Array(this.model.nv);
    this.mDelta = new Float64Array(this.model.nv);
    this.mDeltaBuffer = new mj.DoubleBuffer(this.model.nv);
    this.steps = clip.numFrames;
    this.qpos = new Float64Array((this.steps + 1) * NQ);
    this.qvelHistory = new Float64Array((this.steps + 1) * NV);
    this.mocapStart = this.model.body_mocapid[this.model.body("groundtruth/Hips").id];
    this.reset();
  }

  /** The follower at rest on the clip's first frame, the groundtruth with it. */
  reset(): void {
    const { mj, model, data, clip } = this;
    mj.mj_resetData(model, data);
    const qpos = data.qpos;
    for (let b = 0; b < BONES; b++) {
      for (let i = 0; i < 3; i++) qpos[7 * b + i] = clip.positions[3 * b + i];
      for (let i = 0; i < 4; i++) qpos[7 * b + 3 + i] = clip.rotations[4 * b + i];
    }
    this.setGroundtruth(0);
    mj.mj_forward(model, data);
    this.qpos.set(qpos.subarray(0, NQ), 0);
    this.qvelHistory.set(data.qvel.subarray(0, NV), 0);
    this.t = 0;
    this.controller.reset();
  }

  private setGroundtruth(frame: number): void {
    const mp = this.data.mocap_pos, mq = this.data.mocap_quat;
    const s = this.mocapStart;
    mp.set(this.clip.positions.subarray(48 * frame, 48 * frame + 48), 3 * s);
    mq.set(this.clip.rotations.subarray(64 * frame, 64 * frame + 64), 4 * s);
  }

  get done(): boolean {
    return this.t >= this.steps;
  }

  /** One control step; resolves false when the clip is over. */
  async step(): Promise<boolean> {
    if (this.done) return false;
    const { mj, model, data, t } = this;
    this.setGroundtruth(t);
    mj.mj_step1(model, data);
    const k = t > this.latency ? t - this.latency : 0;
    const obs: FreeObservation = {
      step: t, observedStep: k, dt: this.dt,
      qpos: this.qpos.subarray(NQ * k, NQ * k + NQ), qvel: this.qvelHistory.subarray(NV * k, NV * k + NV),
      targetPos: this.clip.positions.subarray(48 * k, 48 * k + 48), targetQuat: this.clip.rotations.subarray(64 * k, 64 * k + 64),
    };  // prettier-ignore
    const pending = this.controller.command(obs, this.v, this.w);
    if (pending) await pending;
    this.actuate();
    mj.mj_step2(model, data);
    this.t = t + 1;
    this.qpos.set(data.qpos.subarray(0, NQ), NQ * this.t);
    this.qvelHistory.set(data.qvel.subarray(0, NV), NV * this.t);
    return true;
  }

  /** qfrc_applied = M (qvel_des - qvel) / dt + bias + D qvel_des on the follower's DOFs. */
  private actuate(): void {
    const { mj, model, data } = this;
    velocityDelta(data.qpos, data.qvel, this.v, this.w, this.qvelDes, this.delta);
    mj.mj_mulM(model, data, this.mDeltaBuffer, this.delta as unknown as number[]);
    this.mDelta.set(this.mDeltaBuffer.GetView());
    generalizedForce(this.mDelta, data.qfrc_bias, this.damping, this.qvelDes, 1 / this.dt, data.qfrc_applied);
  }

  /** Follower state s_i: (16 x 7) view. */
  state(i: number): Float64Array {
    return this.qpos.subarray(NQ * i, NQ * i + NQ);
  }

  dispose(): void {
    this.mDeltaBuffer.delete();
    this.data.delete();
    this.model.delete();
  }
}
