/**
 * The free body's per-step arithmetic, the same as actnet's Python kernels
 * (src/actnet/sim/kernels.py): the analytic (deadbeat) command, the free-joint velocity
 * targets, the generalised force that reaches them in one Euler step, and the tracking errors.
 *
 * Arrays are flat Float64Arrays in rig order: qpos (16 x 7: position m, quaternion wxyz),
 * qvel (16 x 6: linear m/s world, angular rad/s body frame), commands v, w (16 x 3, world).
 * The browser's loop is checked against golden vectors the Python side writes.
 */

/** `v` rotated by the unit quaternion `q` (w, x, y, z) at `q[qi..qi+3]`, into `out[oi..oi+2]`. */
export function rotateInto(qw: number, qx: number, qy: number, qz: number, vx: number, vy: number, vz: number, out: Float64Array, oi: number): void {
  const tx = 2 * (qy * vz - qz * vy);
  const ty = 2 * (qz * vx - qx * vz);
  const tz = 2 * (qx * vy - qy * vx);
  out[oi] = vx + qw * tx + (qy * tz - qz * ty);
  out[oi + 1] = vy + qw * ty + (qz * tx - qx * tz);
  out[oi + 2] = vz + qw * tz + (qx * ty - qy * tx);
}

/**
 * The deadbeat command per bone: `v = gain (target_pos - pos) / dt`,
 * `w = gain rotvec(target_quat * quat^-1) / dt` (shortest arc), world frame.
 * qpos (n x 7), targetPos (n x 3) m, targetQuat (n x 4); writes v (n x 3) m/s, w (n x 3) rad/s.
 */
export function analyticCommand(qpos: ArrayLike<number>, targetPos: ArrayLike<number>, targetQuat: ArrayLike<number>, gain: number, invDt: number, v: Float64Array, w: Float64Array): void {
  const k = gain * invDt;
  const n = v.length / 3;
  for (let b = 0; b < n; b++) {
    for (let i = 0; i < 3; i++) v[3 * b + i] = k * (targetPos[3 * b + i] - qpos[7 * b + i]);
    // d = target * conj(q)
    const aw = targetQuat[4 * b], ax = targetQuat[4 * b + 1], ay = targetQuat[4 * b + 2], az = targetQuat[4 * b + 3];
    const bw = qpos[7 * b + 3], bx = -qpos[7 * b + 4], by = -qpos[7 * b + 5], bz = -qpos[7 * b + 6];
    let dw = aw * bw - ax * bx - ay * by - az * bz;
    let dx = aw * bx + ax * bw + ay * bz - az * by;
    let dy = aw * by - ax * bz + ay * bw + az * bx;
    let dz = aw * bz + ax * by - ay * bx + az * bw;
    if (dw < 0) {
      dw = -dw; dx = -dx; dy = -dy; dz = -dz;
    }
    const s = Math.sqrt(dx * dx + dy * dy + dz * dz);
    const scale = s < 1e-8 ? 2 / Math.max(dw, 1e-12) : (2 * Math.atan2(s, dw)) / s;
    w[3 * b] = k * scale * dx;
    w[3 * b + 1] = k * scale * dy;
    w[3 * b + 2] = k * scale * dz;
  }
}

/**
 * Free-joint velocity targets from world-frame commands: `qvelDes = [v, R^T w]` and
 * `delta = qvelDes - qvel` (n x 6 each).
 */
export function velocityDelta(qpos: ArrayLike<number>, qvel: ArrayLike<number>, v: Float64Array, w: Float64Array, qvelDes: Float64Array, delta: Float64Array): void {
  const n = v.length / 3;
  for (let b = 0; b < n; b++) {
    const o = 6 * b;
    qvelDes[o] = v[3 * b];
    qvelDes[o + 1] = v[3 * b + 1];
    qvelDes[o + 2] = v[3 * b + 2];
    rotateInto(qpos[7 * b + 3], -qpos[7 * b + 4], -qpos[7 * b + 5], -qpos[7 * b + 6], w[3 * b], w[3 * b + 1], w[3 * b + 2], qvelDes, o + 3);
    for (let i = 0; i < 6; i++) delta[o + i] = qvelDes[o + i] - qvel[o + i];
  }
}

/**
 * `out = M delta / dt + bias + D qvelDes` per follower DOF: with MuJoCo's Euler integrator
 * (damping implicit) this force makes the next velocity exactly `qvelDes`.
 */
export function generalizedForce(mDelta: ArrayLike<number>, bias: ArrayLike<number>, damping: ArrayLike<number>, qvelDes: Float64Array, invDt: number, out: { [i: number]: number; length: number }): void {
  for (let i = 0; i < qvelDes.length; i++) out[i] = mDelta[i] * invDt + bias[i] + damping[i] * qvelDes[i];
}

/**
 * One step's errors, as the Python metrics: per bone the joint position error (m) and the
 * rotation error (degrees) of the state after the step against the target it was commanded,
 * and per non-root bone the gap between its joint and where its parent puts it (m).
 * qpos (16 x 7) after the step; targetPos (16 x 3); targetQuat (16 x 4); offsets (16 x 3);
 * parents (16); writes posErr (16), rotErr (16), gap (15).
 */
export function stepErrors(qpos: ArrayLike<number>, targetPos: ArrayLike<number>, targetQuat: ArrayLike<number>, offsets: ArrayLike<number>, parents: ArrayLike<number>, posErr: Float32Array | Float64Array, rotErr: Float32Array | Float64Array, gap: Float32Array | Float64Array): void {
  const n = parents.length;
  const r = new Float64Array(3);
  for (let b = 0; b < n; b++) {
    let e = 0;
    for (let i = 0; i < 3; i++) {
      const d = qpos[7 * b + i] - targetPos[3 * b + i];
      e += d * d;
    }
    posErr[b] = Math.sqrt(e);
    const aw = qpos[7 * b + 3], ax = qpos[7 * b + 4], ay = qpos[7 * b + 5], az = qpos[7 * b + 6];
    const bw = targetQuat[4 * b], bx = -targetQuat[4 * b + 1], by = -targetQuat[4 * b + 2], bz = -targetQuat[4 * b + 3];
    const dw = aw * bw - ax * bx - ay * by - az * bz;
    const dx = aw * bx + ax * bw + ay * bz - az * by;
    const dy = aw * by - ax * bz + ay * bw + az * bx;
    const dz = aw * bz + ax * by - ay * bx + az * bw;
    rotErr[b] = ((2 * Math.atan2(Math.sqrt(dx * dx + dy * dy + dz * dz), Math.abs(dw))) * 180) / Math.PI;
    const p = parents[b];
    if (p >= 0) {
      rotateInto(qpos[7 * p + 3], qpos[7 * p + 4], qpos[7 * p + 5], qpos[7 * p + 6], offsets[3 * b], offsets[3 * b + 1], offsets[3 * b + 2], r, 0);
      const gx = qpos[7 * b] - qpos[7 * p] - r[0];
      const gy = qpos[7 * b + 1] - qpos[7 * p + 1] - r[1];
      const gz = qpos[7 * b + 2] - qpos[7 * p + 2] - r[2];
      gap[b - 1] = Math.sqrt(gx * gx + gy * gy + gz * gz);
    }
  }
}
