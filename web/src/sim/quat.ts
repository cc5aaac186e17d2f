/**
 * Quaternion arithmetic on flat arrays, the same formulas as actnet's Python transforms
 * (src/actnet/transforms.py): quaternions (w, x, y, z) at `q[4 i .. 4 i + 3]`, vectors at
 * `v[3 i .. 3 i + 2]`.
 */

/** The rig's bones in order (src/actnet/rig.py BONES). */
export const BONES = [
  "Hips", "Spine", "Chest", "Head",
  "LeftArm", "LeftForeArm", "LeftHand",
  "RightArm", "RightForeArm", "RightHand",
  "LeftUpLeg", "LeftLeg", "LeftFoot",
  "RightUpLeg", "RightLeg", "RightFoot",
];
/** The rig's parents (src/actnet/rig.py PARENTS); parents come before their children. */
export const PARENTS = [-1, 0, 1, 2, 2, 4, 5, 2, 7, 8, 0, 10, 11, 0, 13, 14];
const EPS = 1e-12;

/** out[oi] = a[ai] * b[bi] (Hamilton product; `out` may alias neither input). */
export function mul(a: ArrayLike<number>, ai: number, b: ArrayLike<number>, bi: number, out: Float64Array, oi: number): void {
  const aw = a[4 * ai], ax = a[4 * ai + 1], ay = a[4 * ai + 2], az = a[4 * ai + 3];
  const bw = b[4 * bi], bx = b[4 * bi + 1], by = b[4 * bi + 2], bz = b[4 * bi + 3];
  out[4 * oi] = aw * bw - ax * bx - ay * by - az * bz;
  out[4 * oi + 1] = aw * bx + ax * bw + ay * bz - az * by;
  out[4 * oi + 2] = aw * by - ax * bz + ay * bw + az * bx;
  out[4 * oi + 3] = aw * bz + ax * by - ay * bx + az * bw;
}

/** out[oi] = a[ai] * conj(b[bi]). */
export function mulConj(a: ArrayLike<number>, ai: number, b: ArrayLike<number>, bi: number, out: Float64Array, oi: number): void {
  const aw = a[4 * ai], ax = a[4 * ai + 1], ay = a[4 * ai + 2], az = a[4 * ai + 3];
  const bw = b[4 * bi], bx = -b[4 * bi + 1], by = -b[4 * bi + 2], bz = -b[4 * bi + 3];
  out[4 * oi] = aw * bw - ax * bx - ay * by - az * bz;
  out[4 * oi + 1] = aw * bx + ax * bw + ay * bz - az * by;
  out[4 * oi + 2] = aw * by - ax * bz + ay * bw + az * bx;
  out[4 * oi + 3] = aw * bz + ax * by - ay * bx + az * bw;
}

/** out[oi] = conj(a[ai]) * b[bi]. */
export function conjMul(a: ArrayLike<number>, ai: number, b: ArrayLike<number>, bi: number, out: Float64Array, oi: number): void {
  const aw = a[4 * ai], ax = -a[4 * ai + 1], ay = -a[4 * ai + 2], az = -a[4 * ai + 3];
  const bw = b[4 * bi], bx = b[4 * bi + 1], by = b[4 * bi + 2], bz = b[4 * bi + 3];
  out[4 * oi] = aw * bw - ax * bx - ay * by - az * bz;
  out[4 * oi + 1] = aw * bx + ax * bw + ay * bz - az * by;
  out[4 * oi + 2] = aw * by - ax * bz + ay * bw + az * bx;
  out[4 * oi + 3] = aw * bz + ax * by - ay * bx + az * bw;
}

/** out[oi] = q[qi] rotating v[vi] (`v + w t + u x t`, `t = 2 u x v`); with `conj`, by q's inverse. */
export function rotate(q: ArrayLike<number>, qi: number, v: ArrayLike<number>, vi: number, out: Float64Array, oi: number, conj = false): void {
  const s = conj ? -1 : 1;
  const w = q[4 * qi], ux = s * q[4 * qi + 1], uy = s * q[4 * qi + 2], uz = s * q[4 * qi + 3];
  const vx = v[3 * vi], vy = v[3 * vi + 1], vz = v[3 * vi + 2];
  const tx = 2 * (uy * vz - uz * vy), ty = 2 * (uz * vx - ux * vz), tz = 2 * (ux * vy - uy * vx);
  out[3 * oi] = vx + w * tx + (uy * tz - uz * ty);
  out[3 * oi + 1] = vy + w * ty + (uz * tx - ux * tz);
  out[3 * oi + 2] = vz + w * tz + (ux * ty - uy * tx);
}

/** out[oi] = the shortest-arc rotation vector (rad) of q[qi]. */
export function toRotvec(q: ArrayLike<number>, qi: number, out: Float64Array, oi: number): void {
  let w = q[4 * qi], x = q[4 * qi + 1], y = q[4 * qi + 2], z = q[4 * qi + 3];
  if (w < 0) {
    w = -w; x = -x; y = -y; z = -z;
  }
  w = Math.min(Math.max(w, -1), 1);
  const s = Math.sqrt(x * x + y * y + z * z);
  const scale = s < 1e-8 ? 2 / Math.max(w, EPS) : (2 * Math.atan2(s, w)) / s;
  out[3 * oi] = x * scale;
  out[3 * oi + 1] = y * scale;
  out[3 * oi + 2] = z * scale;
}

/** out[oi] = the unit quaternion of the rotation vector r[ri] scaled by `k` (rad). */
export function fromRotvec(r: ArrayLike<number>, ri: number, k: number, out: Float64Array, oi: number): void {
  const x = k * r[3 * ri], y = k * r[3 * ri + 1], z = k * r[3 * ri + 2];
  const angle = Math.sqrt(x * x + y * y + z * z);
  const half = 0.5 * angle;
  const f = angle < 1e-8 ? 0.5 - (angle * angle) / 48 : Math.sin(half) / angle;
  out[4 * oi] = Math.cos(half);
  out[4 * oi + 1] = x * f;
  out[4 * oi + 2] = y * f;
  out[4 * oi + 3] = z * f;
}

/** Split 16 free-joint states `qpos` (16 x 7) into positions `pos` (16 x 3) and rotations `quat` (16 x 4). */
export function splitQpos(qpos: ArrayLike<number>, pos: Float64Array, quat: Float64Array): void {
  for (let b = 0; b < PARENTS.length; b++) {
    for (let i = 0; i < 3; i++) pos[3 * b + i] = qpos[7 * b + i];
    for (let i = 0; i < 4; i++) quat[4 * b + i] = qpos[7 * b + 3 + i];
  }
}

/** Each joint in its parent's frame (16 x 3, the root's row zero), as the pose `pos`, `quat` shows it. */
export function parentOffsets(pos: ArrayLike<number>, quat: ArrayLike<number>, out: Float64Array): Float64Array {
  const rel = new Float64Array(3);
  for (let b = 1; b < PARENTS.length; b++) {
    const p = PARENTS[b];
    for (let i = 0; i < 3; i++) rel[i] = pos[3 * b + i] - pos[3 * p + i];
    rotate(quat, p, rel, 0, out, b, true);
  }
  return out;
}

/** out = exp(w dt) * quat per bone: the rotations after turning at `w` (16 x 3, rad/s) for `dt` s. */
export function turnAll(w: ArrayLike<number>, dt: number, quat: ArrayLike<number>, out: Float64Array): Float64Array {
  const turn = new Float64Array(4);
  for (let b = 0; b < PARENTS.length; b++) {
    fromRotvec(w, b, dt, turn, 0);
    mul(turn, 0, quat, b, out, b);
  }
  return out;
}
