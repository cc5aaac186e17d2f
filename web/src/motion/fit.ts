/**
 * Fitting the rig's pose to source joint positions, frame by frame (Python's
 * `actnet.motion.fit`, src/actnet/motion/fit.py): Gauss-Newton on the weighted joint errors
 * (metres) with a weak pull towards prior rotations (radians times sqrt(prior weight)); the
 * unknowns are the Hips position and a world rotation increment `exp(delta) q` of each bone that
 * carries another bone's joint. Leaf bones (Head, Hands, Feet) keep their prior rotations.
 */

import { fromRotvec, mul, mulConj, rotate, toRotvec } from "../sim/quat";
import { forwardKinematics, NUM_BONES, PARENTS } from "./rig";

/** Bones that carry another bone's joint: their rotation moves joints, so it is fitted. */
const CARRIERS = [...new Set(PARENTS.filter((p) => p >= 0))].sort((a, b) => a - b);
const CHILDREN = Array.from({ length: NUM_BONES }, (_, b) => PARENTS.flatMap((p, c) => (p === b ? [c] : [])));
const subtree = (b: number): number[] => [b, ...CHILDREN[b].flatMap(subtree)];
const SUBTREES = Array.from({ length: NUM_BONES }, (_, b) => subtree(b));
const UNKNOWNS = 3 + 3 * CARRIERS.length;
const ancestors = (k: number): number[] => (PARENTS[k] < 0 ? [] : [PARENTS[k], ...ancestors(PARENTS[k])]);
/** Per Jacobian row (joint k, axis i) its non-zero columns, ascending: the root's axis i and every ancestor's rotation. */
const ROW_COLUMNS = Array.from({ length: 3 * NUM_BONES }, (_, r) =>
  [r % 3, ...ancestors(Math.floor(r / 3)).flatMap((b) => [0, 1, 2].map((j) => 3 + 3 * CARRIERS.indexOf(b) + j))].sort((a, b) => a - b),
);

/** Solve the symmetric positive definite `a x = b` in place (Cholesky; `a` is `n x n`, row-major); returns `b`. */
function solveSpd(a: Float64Array, b: Float64Array, n: number): Float64Array {
  for (let j = 0; j < n; j++) {
    let d = a[j * n + j];
    for (let k = 0; k < j; k++) d -= a[j * n + k] * a[j * n + k];
    if (!(d > 0)) throw new Error("the pose fit's normal equations are not positive definite");
    const l = Math.sqrt(d);
    a[j * n + j] = l;
    for (let i = j + 1; i < n; i++) {
      let s = a[i * n + j];
      for (let k = 0; k < j; k++) s -= a[i * n + k] * a[j * n + k];
      a[i * n + j] = s / l;
    }
  }
  for (let i = 0; i < n; i++) {
    let s = b[i];
    for (let k = 0; k < i; k++) s -= a[i * n + k] * b[k];
    b[i] = s / a[i * n + i];
  }
  for (let i = n - 1; i >= 0; i--) {
    let s = b[i];
    for (let k = i + 1; k < n; k++) s -= a[k * n + i] * b[k];
    b[i] = s / a[i * n + i];
  }
  return b;
}

const v = new Float64Array(3), block = new Float64Array(9);

/** The `48 x UNKNOWNS` Jacobian (row-major) of one frame's joint positions, rows scaled by `sw`. */
function jacobian(rot: Float64Array, frame: number, offsets: Float64Array, sw: Float64Array, out: Float64Array): void {
  out.fill(0);
  for (let k = 0; k < NUM_BONES; k++) for (let i = 0; i < 3; i++) out[(3 * k + i) * UNKNOWNS + i] = sw[3 * k + i];
  CARRIERS.forEach((b, col) => {
    for (const c of CHILDREN[b]) {
      rotate(rot, 16 * frame + b, offsets, c, v, 0);
      // d(R_b o_c) = delta x v = -skew(v) delta (row-major 3 x 3): every joint below c moves with it.
      block.set([0, v[2], -v[1], -v[2], 0, v[0], v[1], -v[0], 0]);
      for (const k of SUBTREES[c]) {
        for (let i = 0; i < 3; i++) for (let j = 0; j < 3; j++) out[(3 * k + i) * UNKNOWNS + 3 + 3 * col + j] = block[3 * i + j] * sw[3 * k + i];
      }
    }
  });
}

/**
 * The Hips positions `(F, 3)` and world rotations `(F, 16, 4)` that best place the rig's joints
 * on `targets (F, 16, 3)` m, for joint `offsets (16, 3)`, near `prior (F, 16, 4)`; `weights (16,)`
 * per joint's squared error, `priorWeight` m^2 per rad^2; from `start` (default: the targets'
 * Hips and the prior).
 */
export function fitPose(
  targets: Float64Array, offsets: number[][], prior: Float64Array, weights: number[], priorWeight: number,
  iterations: number, start?: { root: Float64Array; rotations: Float64Array },
): { root: Float64Array; rotations: Float64Array } {
  const frames = targets.length / 48;
  const root = start ? Float64Array.from(start.root) : Float64Array.from({ length: 3 * frames }, (_, i) => targets[48 * Math.floor(i / 3) + (i % 3)]);
  const rot = Float64Array.from(start ? start.rotations : prior);
  const flat = Float64Array.from(offsets.flat());
  const sw = Float64Array.from({ length: 48 }, (_, i) => Math.sqrt(weights[Math.floor(i / 3)]));
  const jac = new Float64Array(48 * UNKNOWNS), lhs = new Float64Array(UNKNOWNS * UNKNOWNS), rhs = new Float64Array(UNKNOWNS);
  const err = new Float64Array(48), away = new Float64Array(3 * CARRIERS.length), q = new Float64Array(4), turn = new Float64Array(4);
  for (let it = 0; it < iterations; it++) {
    const pos = forwardKinematics(root, rot, flat);
    for (let f = 0; f < frames; f++) {
      for (let i = 0; i < 48; i++) err[i] = (pos[48 * f + i] - targets[48 * f + i]) * sw[i];
      jacobian(rot, f, flat, sw, jac);
      CARRIERS.forEach((b, c) => {
        mulConj(rot, 16 * f + b, prior, 16 * f + b, q, 0);
        toRotvec(q, 0, away, c);
      });
      lhs.fill(0);
      rhs.fill(0);
      ROW_COLUMNS.forEach((cols, r) => {
        for (const a of cols) {
          const ja = jac[r * UNKNOWNS + a];
          rhs[a] += ja * err[r];
          for (const b of cols) if (b >= a) lhs[a * UNKNOWNS + b] += ja * jac[r * UNKNOWNS + b];
        }
      });
      for (let i = 0; i < UNKNOWNS; i++) {
        if (i >= 3) {
          lhs[i * UNKNOWNS + i] += priorWeight;
          rhs[i] += priorWeight * away[i - 3];
        }
        for (let j = 0; j < i; j++) lhs[i * UNKNOWNS + j] = lhs[j * UNKNOWNS + i];
      }
      const step = solveSpd(lhs, rhs, UNKNOWNS);
      for (let k = 0; k < 3; k++) root[3 * f + k] -= step[k];
      CARRIERS.forEach((b, c) => {
        fromRotvec(step, 1 + c, -1, turn, 0);
        q.set(rot.subarray(4 * (16 * f + b), 4 * (16 * f + b) + 4));
        mul(turn, 0, q, 0, rot, 16 * f + b);
      });
    }
  }
  for (let i = 0; i < rot.length; i += 4) {
    const n = Math.hypot(rot[i], rot[i + 1], rot[i + 2], rot[i + 3]);
    const s = rot[i] / n < 0 ? -1 / n : 1 / n;
    for (let k = 0; k < 4; k++) rot[i + k] *= s;
  }
  return { root, rotations: rot };
}

/**
 * Offsets `(16, 3)` that, for the pose `root`, `rotations`, bring the joints closer to `targets`
 * (weighted least squares): one sweep of exact coordinate descent from the Hips down, each
 * offset taking the weighted mean error of its subtree seen in its parent's frame.
 */
export function refitOffsets(targets: Float64Array, root: Float64Array, rotations: Float64Array, offsets: number[][], weights: number[]): number[][] {
  const frames = root.length / 3;
  const out = offsets.map((o) => [...o]);
  const pos = forwardKinematics(root, rotations, out);
  const e = new Float64Array(3), local = new Float64Array(3), moved = new Float64Array(3);
  for (let c = 1; c < NUM_BONES; c++) {
    const sub = SUBTREES[c], p = PARENTS[c];
    const total = sub.reduce((s, k) => s + weights[k], 0);
    if (total <= 0) continue;
    const delta = [0, 0, 0];
    for (let f = 0; f < frames; f++) {
      for (const k of sub) {
        for (let i = 0; i < 3; i++) e[i] = targets[48 * f + 3 * k + i] - pos[48 * f + 3 * k + i];
        rotate(rotations, 16 * f + p, e, 0, local, 0, true);
        for (let i = 0; i < 3; i++) delta[i] += weights[k] * local[i];
      }
    }
    for (let i = 0; i < 3; i++) {
      delta[i] /= frames * total;
      out[c][i] += delta[i];
    }
    for (let f = 0; f < frames; f++) {
      rotate(rotations, 16 * f + p, delta, 0, moved, 0);
      for (const k of sub) for (let i = 0; i < 3; i++) pos[48 * f + 3 * k + i] += moved[i];
    }
  }
  return out;
}
