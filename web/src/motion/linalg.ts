/**
 * Small vector, matrix and quaternion helpers for the page's retargeting, the same formulas as
 * actnet's Python transforms (src/actnet/transforms.py): quaternions (w, x, y, z), 3 x 3
 * matrices row-major as nested arrays acting on column vectors.
 */

import { mul, rotate } from "../sim/quat";
import type { Vec3 } from "./rig";

export type Quat = [number, number, number, number];
export type Mat3 = [Vec3, Vec3, Vec3];

export const sub = (a: ArrayLike<number>, b: ArrayLike<number>): Vec3 => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
export const add = (a: ArrayLike<number>, b: ArrayLike<number>): Vec3 => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
const scale = (a: ArrayLike<number>, k: number): Vec3 => [a[0] * k, a[1] * k, a[2] * k];
export const dot = (a: ArrayLike<number>, b: ArrayLike<number>): number => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
export const norm = (a: ArrayLike<number>): number => Math.sqrt(dot(a, a));
const cross = (a: ArrayLike<number>, b: ArrayLike<number>): Vec3 => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];

/** `v / |v|`; throws on a zero-length vector. */
export function normalize(v: ArrayLike<number>): Vec3 {
  const n = norm(v);
  if (n < 1e-12) throw new Error("cannot normalise a zero-length vector");
  return [v[0] / n, v[1] / n, v[2] / n];
}

export const qconj = (q: ArrayLike<number>): Quat => [q[0], -q[1], -q[2], -q[3]];

/** Hamilton product `a * b` (rotation `b`, then `a`): src/sim/quat.ts `mul` on one pair. */
export function qmul(a: ArrayLike<number>, b: ArrayLike<number>): Quat {
  const out = new Float64Array(4);
  mul(a, 0, b, 0, out, 0);
  return Array.from(out) as Quat;
}

/** `v` rotated by the unit quaternion `q`: src/sim/quat.ts `rotate` on one pair. */
export function qrotate(q: ArrayLike<number>, v: ArrayLike<number>): Vec3 {
  const out = new Float64Array(3);
  rotate(q, 0, v, 0, out, 0);
  return Array.from(out) as Vec3;
}

/** The same rotation with `w >= 0`, normalised. */
function qunit(q: ArrayLike<number>): Quat {
  const n = Math.hypot(q[0], q[1], q[2], q[3]);
  if (n < 1e-12) throw new Error("cannot normalise a zero-length quaternion");
  const s = q[0] / n < 0 ? -1 / n : 1 / n;
  return [q[0] * s, q[1] * s, q[2] * s, q[3] * s];
}

export const transpose = (m: Mat3): Mat3 => [0, 1, 2].map((i) => [m[0][i], m[1][i], m[2][i]]) as Mat3;
export const matVec = (m: Mat3, v: ArrayLike<number>): Vec3 => [dot(m[0], v), dot(m[1], v), dot(m[2], v)];
export const matMul = (a: Mat3, b: Mat3): Mat3 => a.map((row) => [0, 1, 2].map((j) => row[0] * b[0][j] + row[1] * b[1][j] + row[2] * b[2][j])) as Mat3;
export const IDENTITY: Mat3 = [[1, 0, 0], [0, 1, 0], [0, 0, 1]];

export function quatToMatrix(q: ArrayLike<number>): Mat3 {
  const [w, x, y, z] = [q[0], q[1], q[2], q[3]];
  return [
    [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
    [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
    [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
  ];
}

/** Unit quaternion (`w >= 0`) of a rotation matrix (Shepperd's method). */
export function matrixToQuat(m: Mat3): Quat {
  const trace = m[0][0] + m[1][1] + m[2][2];
  const cands: Quat[] = [
    [1 + trace, m[2][1] - m[1][2], m[0][2] - m[2][0], m[1][0] - m[0][1]],
    [m[2][1] - m[1][2], 1 + m[0][0] - m[1][1] - m[2][2], m[0][1] + m[1][0], m[0][2] + m[2][0]],
    [m[0][2] - m[2][0], m[0][1] + m[1][0], 1 - m[0][0] + m[1][1] - m[2][2], m[1][2] + m[2][1]],
    [m[1][0] - m[0][1], m[0][2] + m[2][0], m[1][2] + m[2][1], 1 - m[0][0] - m[1][1] + m[2][2]],
  ];
  const keys = [trace, m[0][0], m[1][1], m[2][2]];
  let pick = 0;
  for (let i = 1; i < 4; i++) if (keys[i] > keys[pick]) pick = i;
  return qunit(cands[pick]);
}

/** Shortest-arc rotation taking direction `a` onto direction `b` (half a turn for opposite ones). */
export function quatFromTwoVectors(a: ArrayLike<number>, b: ArrayLike<number>): Quat {
  const u = normalize(a), v = normalize(b);
  let half = add(u, v);
  let n = norm(half);
  const opposite = n < 1e-12;
  if (opposite) {
    const abs = u.map(Math.abs);
    const k = abs[0] <= abs[1] && abs[0] <= abs[2] ? 0 : abs[1] <= abs[2] ? 1 : 2;
    const helper: Vec3 = [0, 0, 0];
    helper[k] = 1;
    half = normalize(cross(u, helper));
    n = 1;
  }
  const h = scale(half, 1 / n);
  const w = opposite ? 0 : dot(u, h);
  const axis = opposite ? h : cross(u, h);
  return qunit([w, axis[0], axis[1], axis[2]]);
}

/** Rotation matrix whose column `pa` is `primary` and whose column `sa` is `secondary` made orthogonal to it. */
export function frameFromAxes(primary: ArrayLike<number>, secondary: ArrayLike<number>, pa: number, sa: number): Mat3 {
  const p = normalize(primary);
  const s = normalize(sub(secondary, scale(p, dot(secondary, p))));
  const third = 3 - pa - sa;
  const t = (((sa - pa) % 3) + 3) % 3 === 1 ? cross(p, s) : cross(s, p);
  const cols: Vec3[] = [];
  cols[pa] = p;
  cols[sa] = s;
  cols[third] = t;
  return [0, 1, 2].map((i) => [cols[0][i], cols[1][i], cols[2][i]]) as Mat3;
}

/** Spherical linear interpolation along the shorter arc. */
export function slerp(q0: ArrayLike<number>, q1: ArrayLike<number>, t: number): Quat {
  let d = q0[0] * q1[0] + q0[1] * q1[1] + q0[2] * q1[2] + q0[3] * q1[3];
  const sign = d < 0 ? -1 : 1;
  d = Math.abs(d);
  const theta = Math.acos(Math.min(Math.max(d, -1), 1));
  const s = Math.sin(theta);
  const near = s < 1e-6;
  const w0 = near ? 1 - t : Math.sin((1 - t) * theta) / s;
  const w1 = (near ? t : Math.sin(t * theta) / s) * sign;
  const q = [0, 1, 2, 3].map((k) => w0 * q0[k] + w1 * q1[k]);
  const n = Math.hypot(q[0], q[1], q[2], q[3]);
  return [q[0] / n, q[1] / n, q[2] / n, q[3] / n];
}

/** Median of `values` (the mean of the middle two for an even count). */
export function median(values: ArrayLike<number>): number {
  return percentile(values, 50);
}

/** The `p`-th percentile of `values`, interpolated linearly between closest ranks (numpy's default). */
export function percentile(values: ArrayLike<number>, p: number): number {
  const sorted = Float64Array.from(values).sort();
  const x = (p / 100) * (sorted.length - 1);
  const i = Math.floor(x);
  const f = x - i;
  return i + 1 < sorted.length ? sorted[i] + f * (sorted[i + 1] - sorted[i]) : sorted[i];
}
