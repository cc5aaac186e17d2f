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
import { analyticCommand, generalizedForce, rotateInto, velocityDelta } from "./kernels";

/** Where the dome's box waits when it is not thrown (src/actnet/sim/dome.py). */
export const PARKED = [0, 0, -100];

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
  /** It takes over a run at step `loop.t` from another controller: it learns what it would
   * have seen (the commands in flight, the last observed groundtruth). */
  takeOver?(loop: FreeBodyLoop): void;
  /** Resources it holds (an inference session) are no longer needed. */
  dispose?(): void;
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
  /** The command applied at each step: (T x 16 x 6) [v, w], world frame. */
  private readonly applied: Float64Array;
  private readonly damping: Float64Array;
  private readonly mocapStart: number;
  private readonly mDeltaBuffer: DoubleBuffer;
  /** The dome box's free joint: qpos and qvel addresses. */
  private readonly boxQpos: number;
  private readonly boxQvel: number;
  /** Whether the follower touched anything during each step (T). */
  readonly contact: Uint8Array;
  private readonly followerIds: number[];

  /** The last command applied: v (16 x 3) m/s, w (16 x 3) rad/s, world frame. */
  get command(): [Float64Array, Float64Array] {
    return [this.v, this.w];
  }

  constructor(private readonly mj: MainModule, readonly clip: Clip, public controller: FreeBodyController, public latency = 0) {
    this.model = mj.MjModel.from_xml_string(clip.scene.mjcf);
    this.data = new mj.MjData(this.model);
    try {
      this.check(clip);
    } catch (exc) {
      this.data.delete();
      this.model.delete();
      throw exc;
    }
    this.dt = this.model.opt.timestep;
    const damping = this.model.dof_damping;
    const m0 = this.model.dof_M0;
    const given = clip.scene.dof_damping;
    for (let i = 0; i < NV; i++) damping[i] = given ? given[i] : ((clip.scene.servo_stiffness as number) * m0[i]) / this.dt;
    this.damping = Float64Array.from(damping.subarray(0, NV));
    this.delta = new Float64Array(this.model.nv);
    this.mDelta = new Float64Array(this.model.nv);
    this.mDeltaBuffer = new mj.DoubleBuffer(this.model.nv);
    this.steps = clip.numFrames;
    this.qpos = new Float64Array((this.steps + 1) * NQ);
    this.qvelHistory = new Float64Array((this.steps + 1) * NV);
    this.applied = new Float64Array(this.steps * NV);
    this.mocapStart = this.model.body_mocapid[this.model.body("groundtruth/Hips").id];
    const box = this.model.body("dome/box").id;
    const joint = this.model.body_jntadr[box];
    this.boxQpos = this.model.jnt_qposadr[joint];
    this.boxQvel = this.model.jnt_dofadr[joint];
    this.contact = new Uint8Array(this.steps);
    this.followerIds = (clip.rig.bones ?? []).map((name) => this.model.body(`follower/${name}`).id);
    this.reset();
  }

  /** What the scene must be for this loop: the clip's step, 16 named bones, the dome's box. */
  private check(clip: Clip): void {
    const m = this.model;
    if (Math.abs(m.opt.timestep - clip.dt) > 1e-12) throw new Error(`${clip.name}: the scene's step ${m.opt.timestep} s is not the clip's ${clip.dt} s`);
    if ((clip.rig.bones ?? []).length !== BONES) throw new Error(`${clip.name}: the clip's rig names ${(clip.rig.bones ?? []).length} bones, not ${BONES}`);
    if (this.latency >= clip.numFrames) throw new Error(`a latency of ${this.latency} steps does not fit ${clip.name} (${clip.numFrames} steps): the controller would never see the run`);
    if (!clip.scene.dof_damping && !(typeof clip.scene.servo_stiffness === "number" && clip.scene.servo_stiffness >= 0)) {
      throw new Error(`${clip.name}: the scene gives neither the follower's dampings nor its servo stiffness`);
    }
    for (const name of ["groundtruth/Hips", "dome/box", ...(clip.rig.bones ?? []).map((b) => `follower/${b}`)]) {
      try {
        m.body(name);
      } catch {
        throw new Error(`${clip.name}: the scene has no body ${name}`);
      }
    }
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
    this.applied.set(this.v, NV * t);
    this.applied.set(this.w, NV * t + 48);
    this.actuate();
    mj.mj_step2(model, data);
    this.contact[t] = data.ncon > 0 ? 1 : 0;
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

  /** Put the box at `pos` (3) m with rotation `quat` (4), moving at `velocity` (3) m/s, world
   * frame (takes effect at the next step); `parkBox` puts it back far below the floor. */
  placeBox(pos: ArrayLike<number>, quat: ArrayLike<number>, velocity: ArrayLike<number>): void {
    const qpos = this.data.qpos, qvel = this.data.qvel;
    for (let i = 0; i < 3; i++) qpos[this.boxQpos + i] = pos[i];
    for (let i = 0; i < 4; i++) qpos[this.boxQpos + 3 + i] = quat[i];
    for (let i = 0; i < 3; i++) qvel[this.boxQvel + i] = velocity[i];
    for (let i = 3; i < 6; i++) qvel[this.boxQvel + i] = 0;
  }

  parkBox(): void {
    this.placeBox(PARKED, [1, 0, 0, 0], [0, 0, 0]);
  }

  /** The box's pose now: (7) position m, quaternion. */
  boxPose(out: Float32Array | Float64Array, offset = 0): void {
    const qpos = this.data.qpos;
    for (let i = 0; i < 7; i++) out[offset + i] = qpos[this.boxQpos + i];
  }

  /** Bone `b`'s centre of mass now, world frame (3) m: where the dome aims. */
  boneCentre(b: number, out: Float64Array): void {
    const q = this.state(this.t);
    const ipos = this.model.body_ipos;
    const id = this.followerIds[b];
    rotateInto(q[7 * b + 3], q[7 * b + 4], q[7 * b + 5], q[7 * b + 6], ipos[3 * id], ipos[3 * id + 1], ipos[3 * id + 2], out, 0);
    for (let i = 0; i < 3; i++) out[i] += q[7 * b + i];
  }

  /** The commands applied at the last `count` steps before the next one, oldest first
   * (fewer at the start of a run): [v (16 x 3), w (16 x 3)] each, world frame. */
  recentCommands(count: number): Array<[Float64Array, Float64Array]> {
    const out: Array<[Float64Array, Float64Array]> = [];
    for (let k = Math.max(0, this.t - count); k < this.t; k++) out.push([this.applied.slice(NV * k, NV * k + 48), this.applied.slice(NV * k + 48, NV * k + NV)]);
    return out;
  }

  /** The step observed at step `step` (late by the latency) and the groundtruth it showed. */
  observedAt(step: number): { step: number; pos: Float64Array; quat: Float64Array } {
    const k = step > this.latency ? step - this.latency : 0;
    return { step: k, pos: this.clip.positions.slice(48 * k, 48 * k + 48), quat: this.clip.rotations.slice(64 * k, 64 * k + 64) };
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
