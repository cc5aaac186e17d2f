/**
 * The one place where actnet's world frame meets three.js's.
 *
 * actnet (MuJoCo): right-handed, z up, x forward, y left; quaternions (w, x, y, z).
 * three.js: right-handed, y up; quaternions stored (x, y, z, w).
 *
 * The change of frame is the proper rotation R = rotation by -90 degrees about x:
 * (x, y, z)_actnet -> (x, z, -y)_three. A vector transforms by R; a rotation q by R q R^-1,
 * whose vector part is R applied to q's vector part, so (w, x, y, z) -> three (x, z, -y, w).
 * Everything the viewer draws (joints, segment ends, boxes) goes through these functions.
 */

export interface Vec3Like {
  set(x: number, y: number, z: number): unknown;
}

export interface QuatLike {
  set(x: number, y: number, z: number, w: number): unknown;
}

/** Set `out` to the three.js position of actnet vector `v[i..i+2]`. */
export function setPosition(out: Vec3Like, v: ArrayLike<number>, i = 0): void {
  out.set(v[i], v[i + 2], -v[i + 1]);
}

/** Set `out` to the three.js quaternion of actnet quaternion `q[i..i+3]` = (w, x, y, z). */
export function setQuaternion(out: QuatLike, q: ArrayLike<number>, i = 0): void {
  out.set(q[i + 1], q[i + 3], -q[i + 2], q[i]);
}

/** The three.js (x, y, z) of an actnet vector, as a tuple. */
export function toThree(v: ArrayLike<number>, i = 0): [number, number, number] {
  return [v[i], v[i + 2], -v[i + 1]];
}

/** The three.js (x, y, z, w) of an actnet (w, x, y, z) quaternion, as a tuple. */
export function quatToThree(q: ArrayLike<number>, i = 0): [number, number, number, number] {
  return [q[i + 1], q[i + 3], -q[i + 2], q[i]];
}

/** The actnet (x, y, z) of a three.js vector: the inverse of {@link toThree}. */
export function fromThree(v: { x: number; y: number; z: number }): [number, number, number] {
  return [v.x, -v.z, v.y];
}
