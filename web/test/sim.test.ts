/** The page's closed-loop arithmetic against the Python side's golden vectors
 * (tests/data/sim_vectors.json, written by tests/test_site_vectors.py). */
import assert from "node:assert/strict";
import { readFileSync } from "node:fs";
import { describe, it } from "node:test";
import { extrapolatePose } from "../src/sim/compensated";
import { analyticCommand, stepErrors, velocityDelta } from "../src/sim/kernels";
import { chainVelocities, checkSpec, featureRow, History, type FeatureSpec } from "../src/sim/network";
import { DATA } from "./vectors";

interface Case {
  step: number;
  [key: string]: any;
}
const vectors = JSON.parse(readFileSync(DATA + "sim_vectors.json", "utf8")) as { dt: number; parents: number[]; offsets: number[][]; specs: Record<string, FeatureSpec>; cases: Case[] };
const flat = (a: number[] | number[][] | number[][][]): Float64Array => Float64Array.from((a as any).flat(2));

function close(actual: ArrayLike<number>, want: ArrayLike<number>, tol: number, what: string): void {
  assert.equal(actual.length, want.length, `${what}: length`);
  let worst = 0;
  for (let i = 0; i < want.length; i++) worst = Math.max(worst, Math.abs(actual[i] - want[i]));
  assert.ok(worst <= tol, `${what}: largest difference ${worst} > ${tol}`);
}

for (const c of vectors.cases) {
  describe(`step ${c.step} of a walk run (Python's numbers)`, () => {
    const qpos = flat(c.qpos), qvel = flat(c.qvel), tp = flat(c.target_pos), tq = flat(c.target_quat);
    const obs = { step: c.step, observedStep: c.step, qpos, qvel, targetPos: tp, targetQuat: tq, dt: vectors.dt };

    it("the analytic command and the free-joint velocity targets", () => {
      const v = new Float64Array(48), w = new Float64Array(48);
      analyticCommand(qpos, tp, tq, c.analytic_gain, 1 / vectors.dt, v, w);
      close(v, flat(c.v), 1e-12, "v");
      close(w, flat(c.w), 1e-12, "w");
      const des = new Float64Array(96), delta = new Float64Array(96);
      velocityDelta(qpos, qvel, v, w, des, delta);
      close(des, flat(c.qvel_des), 1e-12, "qvel_des");
      close(delta, flat(c.delta), 1e-12, "delta");
    });

    for (const [name, spec] of Object.entries(vectors.specs)) {
      it(`the feature row of ${name}`, () => {
        const want = c.feature_rows[name] as number[];
        const row = new Float32Array(want.length);
        featureRow(spec, checkSpec(spec, name), obs, spec.inflight_steps ? flat(c.inflight) : null, row);
        close(row, want, 1e-6, name); // float32 (one rounding of nearly equal float64s)
      });
    }

    it("the joint-gap correction", () => {
      const pos = new Float64Array(48), quat = new Float64Array(64);
      for (let b = 0; b < 16; b++) {
        pos.set(qpos.subarray(7 * b, 7 * b + 3), 3 * b);
        quat.set(qpos.subarray(7 * b + 3, 7 * b + 7), 4 * b);
      }
      close(chainVelocities(pos, quat, tp, tq, flat(c.v), flat(c.w), vectors.dt, 1), flat(c.chain_1), 1e-11, "amount 1");
      close(chainVelocities(pos, quat, tp, tq, flat(c.v), flat(c.w), vectors.dt, 0.5), flat(c.chain_half), 1e-11, "amount 0.5");
    });

    it("the groundtruth extrapolated two steps as a body", () => {
      const [p, q] = extrapolatePose(flat(c.prev_target_pos), flat(c.prev_target_quat), tp, tq, 2);
      close(p, flat(c.extrapolated_pos), 1e-12, "positions");
      close(q, flat(c.extrapolated_quat), 1e-12, "rotations");
    });

    it("the step's errors", () => {
      const posErr = new Float64Array(16), rotErr = new Float64Array(16), gap = new Float64Array(15);
      stepErrors(flat(c.next_qpos), tp, tq, flat(vectors.offsets), vectors.parents, posErr, rotErr, gap);
      close(posErr, c.pos_err, 1e-12, "pos_err");
      close(rotErr, c.rot_err, 1e-9, "rot_err");
      close(gap, c.gap, 1e-12, "gap");
    });
  });
}

describe("the window of feature rows", () => {
  it("pads with the first row, then slides", () => {
    const h = new History(3, 2);
    assert.deepEqual(Array.from(h.push(Float32Array.of(1, 2))), [1, 2, 1, 2, 1, 2]);
    assert.deepEqual(Array.from(h.push(Float32Array.of(3, 4))), [1, 2, 1, 2, 3, 4]);
    assert.deepEqual(Array.from(h.push(Float32Array.of(5, 6))), [1, 2, 3, 4, 5, 6]);
    assert.deepEqual(Array.from(h.push(Float32Array.of(7, 8))), [3, 4, 5, 6, 7, 8]);
  });
  it("refuses feature sets the page cannot compute", () => {
    assert.throws(() => checkSpec({ name: "thesis", heading_frame: false, velocities: false, bones: ["Hips"] }, "b"), /"rotvec" features only/);
  });
});

describe("the scene of a bare rig (a dropped rollout)", () => {
  const scene = (vectors as any).scene;
  it("is the MJCF text Python writes", async () => {
    const { freeSceneXml } = await import("../src/sim/mjcf");
    assert.equal(freeSceneXml(scene.rig, scene.dt, scene.dome), scene.mjcf);
  });
  it("formats numbers as Python's .9g does", async () => {
    const { g9 } = await import("../src/sim/mjcf");
    const cases: Array<[number, string]> = [[0.15, "0.15"], [1e-5, "1e-05"], [-0.0, "0"], [0.075, "0.075"], [123456789012, "1.23456789e+11"], [1.0000000001, "1"], [-2.5e-7, "-2.5e-07"], [10.8, "10.8"], [0.02, "0.02"]];
    for (const [x, want] of cases) assert.equal(g9(x), want, String(x));
  });
  it("gets Python's dampings from the servo stiffness", async () => {
    const loadMujoco = (await import("@mujoco/mujoco")).default;
    const mj = await loadMujoco();
    const model = mj.MjModel.from_xml_string(scene.mjcf);
    try {
      const got = Array.from({ length: 96 }, (_, i) => (scene.servo_stiffness * model.dof_M0[i]) / model.opt.timestep);
      close(got, scene.dof_damping, 1e-9, "dof_damping");
    } finally {
      model.delete();
    }
  });
});
