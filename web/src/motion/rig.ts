/**
 * The 16-bone rig in the page: bone order, hierarchy, proportions and masses, as actnet's
 * Python `actnet.rig` (src/actnet/rig.py) defines them, and the rig's forward kinematics.
 *
 * Canonical frames: the rest pose is a T-pose (z up, metres, facing +x, left +y) in which every
 * bone's world rotation is the identity. Masses: de Leva (1996) male segment fractions.
 */

import type { RigInfo } from "../rollout";
import { BONES, PARENTS, rotate } from "../sim/quat";

export { BONES, PARENTS };
export type Vec3 = [number, number, number];

export const NUM_BONES = BONES.length;
export const BONE_INDEX: Record<string, number> = Object.fromEntries(BONES.map((b, i) => [b, i]));
/** The bone whose joint ends each bone's segment (-1: a fixed-length leaf segment). */
export const CHAIN_CHILD = [1, 2, 3, -1, 5, 6, -1, 8, 9, -1, 11, 12, -1, 14, 15, -1];
/** Each bone's left/right counterpart. */
const MIRROR = [0, 1, 2, 3, 7, 8, 9, 4, 5, 6, 13, 14, 15, 10, 11, 12];
const MASS_FRACTIONS = [0.1117, 0.1633, 0.1596, 0.0694, 0.0271, 0.0162, 0.0061, 0.0271, 0.0162, 0.0061, 0.1416, 0.0433, 0.0137, 0.1416, 0.0433, 0.0137];
const RADIUS_FRACTIONS = [0.048, 0.043, 0.05, 0.05, 0.024, 0.02, 0.017, 0.024, 0.02, 0.017, 0.034, 0.025, 0.019, 0.034, 0.025, 0.019];
/** Canonical rest direction of each segment (unit; rest pose = world frame). */
export const REST_DIRECTIONS: Vec3[] = [
  [0, 0, 1], [0, 0, 1], [0, 0, 1], [0, 0, 1],
  [0, 1, 0], [0, 1, 0], [0, 1, 0],
  [0, -1, 0], [0, -1, 0], [0, -1, 0],
  [0, 0, -1], [0, 0, -1], [1, 0, 0],
  [0, 0, -1], [0, 0, -1], [1, 0, 0],
];
const LEAF_LENGTH = { head: 0.13, hand: 0.1, foot: 0.12 };
const DEFAULT_FOOT_END: Vec3 = [0.11, 0, -0.03];

const mirrored = (v: number[]): Vec3 => [v[0], -v[1], v[2]];

/** Each bone's vector averaged with its mirror's reflection (central bones: y = 0). */
function symmetrize(vectors: number[][]): Vec3[] {
  return vectors.map((v, b) => {
    const m = mirrored(vectors[MIRROR[b]]);
    return [0.5 * (v[0] + m[0]), 0.5 * (v[1] + m[1]), 0.5 * (v[2] + m[2])];
  });
}

/**
 * A rig from rest-pose joint positions `joints (16, 3)` m in canonical rest frames (Python's
 * `Rig.from_rest_joints`): `footEnds` (left, right) are ankle-to-toe vectors (default forward);
 * `symmetric` averages left and right.
 */
export function rigFromRestJoints(joints: Vec3[], footEnds: Vec3[] | null, bodyMass: number, symmetric: boolean): RigInfo {
  const height = (joints[3][2] - Math.min(joints[12][2], joints[15][2])) / (0.87 - 0.039);
  if (!(height > 0.3)) throw new Error(`implausible body height ${height.toFixed(3)} m from the rest pose`);
  let offsets: Vec3[] = joints.map((j, b) => (b === 0 ? [...j] : [j[0] - joints[PARENTS[b]][0], j[1] - joints[PARENTS[b]][1], j[2] - joints[PARENTS[b]][2]]) as Vec3);
  if (symmetric) offsets = symmetrize(offsets);
  offsets[0] = [0, 0, offsets[0][2]];
  const feet = footEnds ?? [DEFAULT_FOOT_END.map((x) => x * height) as Vec3, DEFAULT_FOOT_END.map((x) => x * height) as Vec3];
  let ends = segmentEnds(offsets, height, feet);
  if (symmetric) ends = symmetrize(ends);
  return {
    bones: [...BONES], parents: [...PARENTS], height, offsets, segment_ends: ends,
    radii: RADIUS_FRACTIONS.map((r) => r * height), masses: MASS_FRACTIONS.map((m) => m * bodyMass),
  };
}

function segmentEnds(offsets: Vec3[], height: number, footEnds: Vec3[]): Vec3[] {
  const ends: Vec3[] = offsets.map((_, b) => (CHAIN_CHILD[b] >= 0 ? [...offsets[CHAIN_CHILD[b]]] : [0, 0, 0]) as Vec3);
  const scaled = (b: number, k: number): Vec3 => REST_DIRECTIONS[b].map((x) => x * k) as Vec3;
  ends[3] = scaled(3, LEAF_LENGTH.head * height);
  ends[6] = scaled(6, LEAF_LENGTH.hand * height);
  ends[9] = scaled(9, LEAF_LENGTH.hand * height);
  const foot = LEAF_LENGTH.foot * height;
  ([[12, footEnds[0]], [15, footEnds[1]]] as const).forEach(([b, v]) => {
    const n = Math.hypot(v[0], v[1], v[2]);
    ends[b] = n > 1e-6 ? (v.map((x) => (x / n) * foot) as Vec3) : scaled(b, foot);
  });
  return ends;
}

/**
 * Joint positions, flat `(F, 16, 3)` m, of the rig with joint `offsets (16, 3)` from Hips
 * positions `root (F, 3)` and world rotations `rotations (F, 16, 4)`.
 */
export function forwardKinematics(root: Float64Array, rotations: Float64Array, offsets: number[][] | Float64Array): Float64Array {
  const frames = root.length / 3;
  const out = new Float64Array(frames * 48);
  const flat = offsets instanceof Float64Array ? offsets : Float64Array.from(offsets.flat());
  const moved = new Float64Array(3);
  for (let f = 0; f < frames; f++) {
    for (let k = 0; k < 3; k++) out[48 * f + k] = root[3 * f + k];
    for (let b = 1; b < NUM_BONES; b++) {
      const p = PARENTS[b];
      rotate(rotations, 16 * f + p, flat, b, moved, 0);
      for (let k = 0; k < 3; k++) out[48 * f + 3 * b + k] = out[48 * f + 3 * p + k] + moved[k];
    }
  }
  return out;
}
