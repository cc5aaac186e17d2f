/**
 * Retargeting a BVH skeleton onto the 16-bone rig in the page: the steps of actnet's Python
 * `actnet.motion.retarget` (src/actnet/motion/retarget.py), read there for the reasons:
 *
 * 1. mapping: each rig bone gets one BVH joint (naming conventions detected: Mixamo, HumanIK,
 *    CC3, CMU, CMU-131), hands and feet a tip joint where there is one;
 * 2. units (m, cm, mm, CMU units: the ankle-to-head path closest to an adult's), up axis (y or
 *    z) and root translation (offset or absolute) detected; a synthetic first frame dropped;
 * 3. canonical frames from the rest pose, every bone but the Hips swung to point its segment at
 *    its child joint: the prior of
 * 4. a position fit (src/motion/fit.ts) of the rig's joints to the source joints, the rig's
 *    offsets refined in turn; the rig takes the clip's own proportions.
 *
 * All arrays are flat: positions `(F, 16, 3)` m in actnet's world axes (x forward, y left,
 * z up), rotations `(F, 16, 4)` quaternions (w, x, y, z).
 */

import type { RigInfo } from "../rollout";
import { mul, mulConj, rotate } from "../sim/quat";
import type { BvhFile, TranslationMode, Transforms } from "./bvh";
import { fitPose, refitOffsets } from "./fit";
import {
  add, dot, frameFromAxes, IDENTITY, type Mat3, matMul, matrixToQuat, matVec, median, norm, normalize, percentile, qconj, qmul,
  qrotate, quatFromTwoVectors, quatToMatrix, sub, transpose, type Quat,
} from "./linalg";
import { BONE_INDEX, BONES, CHAIN_CHILD, NUM_BONES, PARENTS, REST_DIRECTIONS, rigFromRestJoints, type Vec3 } from "./rig";

export class MappingError extends Error {
  constructor(message: string) {
    super(message);
    this.name = "MappingError";
  }
}

/** A retargeted clip at the file's frame rate (Python's `MotionClip` from `retarget`). */
export interface RetargetedClip {
  name: string;
  /** Frames per second of the samples (the file's rate). */
  fps: number;
  /** `(F, 3)` m: the Hips joint, the file's floor at z = 0, world heading kept. */
  root: Float64Array;
  /** `(F, 16, 4)` world rotations of the canonical bone frames. */
  rotations: Float64Array;
  rig: RigInfo;
  /** The decisions taken (preset, units, up axis, root translation, first frame skipped). */
  meta: { preset: string; units: string; metresPerUnit: number; up: string; rootTranslation: TranslationMode; skippedFirstFrame: boolean };
}

const CMU_UNIT_M = 0.056444;
const UNIT_SCALES: Record<string, number> = { m: 1, cm: 0.01, mm: 0.001, cmu: CMU_UNIT_M };
const TYPICAL_STATURE_PATH = 1.45;
const Y_UP_TO_Z_UP: Quat = [0.5, 0.5, 0.5, 0.5];
const FEET = [BONE_INDEX.LeftFoot, BONE_INDEX.RightFoot];
const HEAD = BONE_INDEX.Head;
const LIMBS = new Set(["Left", "Right"].flatMap((s) => ["Arm", "ForeArm", "Hand", "UpLeg", "Leg"].map((b) => BONE_INDEX[s + b])));
const NEUTRAL_FOOT_PITCH_DEG = 15;
const FIT_WEIGHTS = BONES.map((b) => (b === "Spine" || b === "Chest" ? 0.1 : 1));
const FIT_PRIOR_WEIGHT = 1e-3;
const FIT_ITERATIONS = [4, 2];
/** Rounds of the swing prior: the rig its directions come from is rebuilt from the swung rotations. */
const SWING_PASSES = 2;
const deg = (x: number) => x * (Math.PI / 180);

// ---------------------------------------------------------------------- presets
interface Preset {
  name: string;
  bones: Record<string, string[]>;
  tips: Record<string, string[]>;
  signature: string[];
}

/** Left-side joint name -> right-side one (Left->Right, _L_->_R_, LFingers->RFingers). */
function mirrorName(name: string): string {
  return name.replaceAll("Left", "Right").replaceAll("_L_", "_R_").replace(/^L(?=[A-Z])/, "R").replace(/^l(?=hand)/, "r");
}

function preset(name: string, central: Record<string, string[]>, left: string[][], tips: string[][], signature: string[]): Preset {
  const bones: Record<string, string[]> = { ...central };
  ["Arm", "ForeArm", "Hand", "UpLeg", "Leg", "Foot"].forEach((b, i) => {
    bones["Left" + b] = left[i];
    bones["Right" + b] = left[i].map(mirrorName);
  });
  const full: Record<string, string[]> = {};
  ["Hand", "Foot"].forEach((b, i) => {
    full["Left" + b] = tips[i];
    full["Right" + b] = tips[i].map(mirrorName);
  });
  return { name, bones, tips: full, signature };
}

const PRESETS: Preset[] = [
  preset("cc3", { Hips: ["CC_Base_Hip"], Spine: ["CC_Base_Spine01", "CC_Base_Waist"], Chest: ["CC_Base_Spine02"], Head: ["CC_Base_Head"] },
    [["CC_Base_L_Upperarm"], ["CC_Base_L_Forearm"], ["CC_Base_L_Hand"], ["CC_Base_L_Thigh"], ["CC_Base_L_Calf"], ["CC_Base_L_Foot"]],
    [["CC_Base_L_Mid1"], ["CC_Base_L_ToeBase"]], ["CC_Base_Hip", "CC_Base_Waist", "CC_Base_NeckTwist01", "RL_BoneRoot"]),
  preset("cmu131", { Hips: ["Hips"], Spine: ["Chest"], Chest: ["Chest2"], Head: ["Head"] },
    [["LeftShoulder"], ["LeftElbow"], ["LeftWrist"], ["LeftHip"], ["LeftKnee"], ["LeftAnkle"]],
    [["LFingers", "lhand"], ["LeftToe"]], ["lowerback", "lowerneck", "LeftCollar", "LeftElbow", "LeftWrist", "LeftHip", "LeftKnee"]),
  preset("cmu", { Hips: ["Hips"], Spine: ["Spine"], Chest: ["Spine1"], Head: ["Head"] },
    [["LeftArm"], ["LeftForeArm"], ["LeftHand"], ["LeftUpLeg"], ["LeftLeg"], ["LeftFoot"]],
    [["LeftHandIndex1", "LFingers"], ["LeftToeBase"]], ["LowerBack", "LHipJoint", "Neck1", "LeftFingerBase", "LFingers", "LThumb"]),
  preset("humanik", { Hips: ["Hips"], Spine: ["Spine"], Chest: ["Spine3", "Spine2", "Spine1"], Head: ["Head"] },
    [["LeftArm"], ["LeftForeArm"], ["LeftHand"], ["LeftUpLeg"], ["LeftLeg"], ["LeftFoot"]],
    [["LeftHandMiddle1", "LeftHandIndex1"], ["LeftToeBase"]], ["Character1_Hips", "Character1_Spine", "Character1_Head"]),
  preset("mixamo", { Hips: ["Hips"], Spine: ["Spine"], Chest: ["Spine2", "Spine1"], Head: ["Head"] },
    [["LeftArm"], ["LeftForeArm"], ["LeftHand"], ["LeftUpLeg"], ["LeftLeg"], ["LeftFoot"]],
    [["LeftHandMiddle1", "LeftHandIndex1"], ["LeftToeBase"]], ["mixamorig:Hips", "Spine2", "HeadTop_End", "LeftHandMiddle1", "LeftToe_End"]),
];

/** The joint named `base`, else one named `<prefix>base` with the prefix ending in `:`, `|` or `_`. */
function findJoint(names: string[], base: string): string | null {
  if (names.includes(base)) return base;
  return names.find((n) => n.endsWith(base) && n.length > base.length && ":|_".includes(n[n.length - base.length - 1])) ?? null;
}

const firstFound = (names: string[], cands: string[]) => cands.map((c) => findJoint(names, c)).find((j) => j !== null) ?? null;

function tryPreset(bvh: BvhFile, p: Preset): [Record<string, string>, string[]] {
  const found: Record<string, string> = {}, missing: string[] = [];
  for (const bone of BONES) {
    const joint = firstFound(bvh.names, p.bones[bone]);
    if (joint === null) missing.push(`${bone} (${p.bones[bone].join(" or ")})`);
    else found[bone] = joint;
  }
  return [found, missing];
}

/** The preset that maps all 16 bones (most signature joints on ties) and its bone -> joint map; throws naming what is missing. */
function detectPreset(bvh: BvhFile): { p: Preset; bones: Record<string, string> } {
  const rows = PRESETS.map((p, order) => {
    const [bones, missing] = tryPreset(bvh, p);
    return { p, bones, order, missing, found: Object.keys(bones).length, score: p.signature.filter((s) => findJoint(bvh.names, s) !== null).length };
  });
  const complete = rows.filter((r) => !r.missing.length).sort((a, b) => b.score - a.score || a.order - b.order);
  if (complete.length) return complete[0];
  const best = rows.reduce((a, b) => (b.found > a.found || (b.found === a.found && (b.score > a.score || (b.score === a.score && b.order < a.order))) ? b : a));
  throw new MappingError(
    `${bvh.source}: cannot map the skeleton onto the rig: no preset (${PRESETS.map((p) => p.name).join(", ")}) finds all 16 bones; ` +
      `the closest, '${best.p.name}', is missing rig bone(s) ${best.missing.join(", ")}. The file's joints are ${JSON.stringify(bvh.names)}. ` +
      `Write a JSON mapping {"Hips": "<joint>", ...} naming a joint for each of ${BONES.join(", ")} and put the file in the site with ` +
      `actnet site OUT/ --clip ${bvh.source} --mapping MAPPING.json (and a --clip for every other clip the site should keep).`,
  );
}

function descendants(parents: number[], j: number): number[] {
  const out: number[] = [], inside = new Set([j]);
  for (let k = j + 1; k < parents.length; k++) {
    if (!inside.has(parents[k])) break;
    inside.add(k);
    out.push(k);
  }
  return out;
}

/** First descendant of a hand or foot joint at least 10 % of the parent segment away (hands: within 40 degrees of the forearm). */
function autoTip(bvh: BvhFile, rest: Float64Array, bones: Record<string, string>, leaf: string): string | null {
  const at = (i: number) => rest.subarray(3 * i, 3 * i + 3);
  const j = bvh.index(bones[leaf]);
  const parent = bvh.index(bones[BONES[PARENTS[BONE_INDEX[leaf]]]]);
  const seg = sub(at(j), at(parent));
  for (const k of descendants(bvh.parents, j)) {
    const v = sub(at(k), at(j));
    const n = norm(v);
    if (n < 0.1 * norm(seg)) continue;
    if (leaf.endsWith("Hand") && dot(v, seg) < Math.cos(deg(40)) * n * norm(seg)) continue;
    return bvh.names[k];
  }
  return null;
}

/** (preset name, bone -> joint for the 16 bones, leaf bone -> tip joint), from the file and its rest pose's positions `rest (J, 3)`. */
function resolveMapping(bvh: BvhFile, rest: Float64Array): { preset: string; bones: Record<string, string>; tips: Record<string, string> } {
  const { p, bones } = detectPreset(bvh);
  const tips: Record<string, string> = {};
  for (const leaf of ["LeftHand", "LeftFoot", "RightHand", "RightFoot"]) {
    const tip = firstFound(bvh.names, p.tips[leaf]) ?? autoTip(bvh, rest, bones, leaf);
    if (tip !== null) tips[leaf] = tip;
  }
  return { preset: p.name, bones, tips };
}

// ---------------------------------------------------------------------- units, axes, root
type Joints = Record<string, number>;

function restDistance(rest: Float64Array, a: number, b: number): number {
  return norm(sub(rest.subarray(3 * a, 3 * a + 3), rest.subarray(3 * b, 3 * b + 3)));
}

/** Rest-pose path ankle -> knee -> hip -> pelvis -> head joint (file units), both sides averaged. */
function staturePath(rest: Float64Array, j: Joints): number {
  const legs = ["Left", "Right"].map((s) => restDistance(rest, j[s + "Foot"], j[s + "Leg"]) + restDistance(rest, j[s + "Leg"], j[s + "UpLeg"]) + restDistance(rest, j[s + "UpLeg"], j.Hips));
  return 0.5 * (legs[0] + legs[1]) + restDistance(rest, j.Hips, j.Head);
}

/** (label, metres per file unit, the ankle-to-head path in file units). */
function detectUnits(bvh: BvhFile, rest: Float64Array, j: Joints): [string, number, number] {
  const path = staturePath(rest, j);
  const misfit = (unit: string) => Math.abs(Math.log((Math.max(path, 1e-12) * UNIT_SCALES[unit]) / TYPICAL_STATURE_PATH));
  const label = Object.keys(UNIT_SCALES).reduce((a, b) => (misfit(b) < misfit(a) ? b : a));
  const metres = path * UNIT_SCALES[label];
  if (!(metres > 0.7 && metres < 3)) {
    throw new Error(`${bvh.source}: cannot detect units: ankle-to-head path is ${path.toPrecision(6)} file units; put the file in the site with actnet site OUT/ --clip ${bvh.source} --units U (m, cm, mm, inch, cmu or metres per unit; and a --clip for every other clip the site should keep)`);
  }
  return [label, UNIT_SCALES[label], path];
}

/** "y" or "z": the file axis the feet-to-head direction points along, over the world positions `pos (F, J, 3)`. */
function detectUp(pos: Float64Array, frames: number, J: number, j: Joints, source: string): "y" | "z" {
  const v = [0, 0, 0];
  for (let f = 0; f < frames; f++) {
    for (let k = 0; k < 3; k++) {
      const at = (i: number) => pos[3 * (f * J + i) + k];
      v[k] += at(j.Head) - 0.5 * (at(j.LeftFoot) + at(j.RightFoot));
    }
  }
  const mean = v.map((x) => x / frames);
  const n = Math.max(norm(mean), 1e-12);
  const u = mean.map((x) => x / n);
  let axis = 0;
  for (let k = 1; k < 3; k++) if (Math.abs(u[k]) > Math.abs(u[axis])) axis = k;
  if (axis === 0 || u[axis] < 0.5) {
    const direction = `[${u.map((x) => x.toFixed(3)).join(", ")}]`;
    // --up names y or z: it helps where the body stands along one of them, not where it lies along x or upside down.
    const advice = Math.max(u[1], u[2]) > 0.3 ? `; put the file in the site with actnet site OUT/ --clip ${source} --up ${u[1] > u[2] ? "y" : "z"} (and a --clip for every other clip the site should keep)` : ": actnet reads files whose up axis is y or z";
    throw new Error(`${source}: cannot detect the up axis: feet-to-head direction is ${direction}${advice}`);
  }
  return axis === 1 ? "y" : "z";
}

/** "offset" or "absolute": the root position mode whose median hip height is closer to the leg length. */
function detectRootTranslation(bvh: BvhFile, rest: Float64Array, j: Joints, up: "y" | "z"): TranslationMode {
  const root = bvh.parents.indexOf(-1);
  const offset = bvh.offsets[root];
  const leg = 0.5 * ["Left", "Right"].reduce((s, side) => s + restDistance(rest, j[side + "Leg"], j[side + "UpLeg"]) + restDistance(rest, j[side + "Foot"], j[side + "Leg"]), 0);
  const cols = ["X", "Y", "Z"].map((a) => bvh.channelValues(root, `${a}position`));
  if (norm(offset) < 1e-3 * leg || cols.every((c) => c === null)) return "offset";
  const axis = up === "y" ? 1 : 2;
  const sample = bvh.everyNth(Math.max(1, Math.floor(bvh.numFrames / 50)));
  const score = (mode: TranslationMode) => {
    const w = bvh.worldTransforms(sample, mode);
    const heights = Array.from({ length: w.frames }, (_, f) => w.positions[3 * (f * bvh.numJoints + j.Hips) + axis]);
    return Math.abs(Math.log(Math.max(median(heights), 1e-3 * leg) / (1.05 * leg)));
  };
  const [off, abs] = [score("offset"), score("absolute")];
  if (Math.abs(off - abs) > 0.3) return abs < off ? "absolute" : "offset";
  const first = cols.map((c) => (c === null ? 0 : c[0]));
  return norm(sub(first, offset)) < 0.1 * leg ? "absolute" : "offset";
}

/** Whether frame 0 is a synthetic pose: its body-relative change to frame 1 dwarfs every typical frame-to-frame change. */
function detectSkipFirst(positions: Float64Array, frames: number, height: number): boolean {
  if (frames < 4) return false;
  const d = new Float64Array(frames - 1);
  for (let f = 0; f + 1 < frames; f++) {
    let s = 0;
    for (let b = 0; b < NUM_BONES; b++) {
      const e = [0, 1, 2].map((k) => positions[48 * (f + 1) + 3 * b + k] - positions[48 * (f + 1) + k] - (positions[48 * f + 3 * b + k] - positions[48 * f + k]));
      s += norm(e);
    }
    d[f] = s / NUM_BONES;
  }
  const rest = d.subarray(1);
  return d[0] > 0.02 * height && d[0] > 8 * median(rest) && d[0] > 2 * percentile(rest, 99);
}

// ---------------------------------------------------------------------- canonical frames
/** The mapped joints' world data in actnet axes and metres (`tips`: leaf bone -> `(F, 3)`). */
interface Mapped {
  frames: number;
  positions: Float64Array;
  rotations: Float64Array;
  tips: Map<number, Float64Array>;
  restPositions: Vec3[];
  restRotations: Quat[];
  restTips: Map<number, Vec3>;
}

function mappedWorld(bvh: BvhFile, rest: Transforms, j: Joints, tips: Record<string, string>, metres: number, up: "y" | "z", mode: TranslationMode): Mapped {
  const c = Float64Array.from(up === "y" ? Y_UP_TO_Z_UP : [1, 0, 0, 0]);
  const idx = BONES.map((b) => j[b]);
  const tipIdx = new Map(Object.entries(tips).map(([b, name]) => [BONE_INDEX[b], bvh.index(name)] as const));
  const J = bvh.numJoints;
  const convert = (w: { frames: number; positions: Float64Array; rotations: Float64Array }) => {
    const pos = new Float64Array(48 * w.frames), rot = new Float64Array(64 * w.frames);
    const t = new Map([...tipIdx.keys()].map((b) => [b, new Float64Array(3 * w.frames)] as const));
    /** out[o] = the file joint i of frame f, turned to actnet's axes and metres. */
    const point = (f: number, i: number, out: Float64Array, o: number) => {
      rotate(c, 0, w.positions, f * J + i, out, o);
      for (let k = 0; k < 3; k++) out[3 * o + k] *= metres;
    };
    for (let f = 0; f < w.frames; f++) {
      idx.forEach((i, b) => {
        point(f, i, pos, 16 * f + b);
        mul(c, 0, w.rotations, f * J + i, rot, 16 * f + b);
      });
      for (const [b, i] of tipIdx) point(f, i, t.get(b)!, f);
    }
    return { frames: w.frames, pos, rot, t };
  };
  const all = convert(bvh.worldTransforms(bvh.frames, mode));
  const still = convert(rest);
  return {
    frames: all.frames, positions: all.pos, rotations: all.rot, tips: all.t,
    restPositions: BONES.map((_, b) => Array.from(still.pos.subarray(3 * b, 3 * b + 3)) as Vec3),
    restRotations: BONES.map((_, b) => Array.from(still.rot.subarray(4 * b, 4 * b + 4)) as Quat),
    restTips: new Map([...still.t].map(([b, v]) => [b, Array.from(v) as Vec3])),
  };
}

function dropFirst(m: Mapped): Mapped {
  return {
    ...m, frames: m.frames - 1, positions: m.positions.slice(48), rotations: m.rotations.slice(64),
    tips: new Map([...m.tips].map(([b, v]) => [b, v.slice(3)])),
  };
}

/** Body frame (columns forward, left, up): up = Hips -> Head, left = right hip -> left hip. */
function bodyFrame(pos: Vec3[]): Mat3 {
  return frameFromAxes(sub(pos[HEAD], pos[0]), sub(pos[BONE_INDEX.LeftUpLeg], pos[BONE_INDEX.RightUpLeg]), 2, 1);
}

/** Rotation taking unit `e` onto `u` keeping `secondary` as fixed as possible (shortest arc when it is near either). */
function align(e: Vec3, u: Vec3, secondary: Vec3): Mat3 {
  if (Math.abs(dot(e, secondary)) > 0.95 || Math.abs(dot(u, secondary)) > 0.95) return quatToMatrix(quatFromTwoVectors(e, u));
  return matMul(frameFromAxes(u, secondary, 0, 1), transpose(frameFromAxes(e, secondary, 0, 1)));
}

/** The point each bone's segment points at in the rest pose: its chain child's joint or its tip. */
function restTarget(m: Mapped, b: number): Vec3 | undefined {
  return CHAIN_CHILD[b] >= 0 ? m.restPositions[CHAIN_CHILD[b]] : m.restTips.get(b);
}

/** `(16,)` alignments: each bone's canonical frame in the BVH rest pose (then the feet from their shanks). */
function alignments(m: Mapped): Quat[] {
  const body = bodyFrame(m.restPositions);
  const out = BONES.map((_, b) => {
    let s = IDENTITY;
    if (LIMBS.has(b)) {
      const p = m.restPositions[b];
      const end = restTarget(m, b) ?? add(p, sub(p, m.restPositions[PARENTS[b]]));
      s = align(REST_DIRECTIONS[b], matVec(transpose(body), normalize(sub(end, p))), [1, 0, 0]);
    }
    return matrixToQuat(matMul(body, s));
  });
  for (const f of FEET) {
    const leg = PARENTS[f];
    let s = IDENTITY;
    const tip = m.restTips.get(f);
    if (tip) {
      const u = qrotate(qconj(out[leg]), normalize(sub(tip, m.restPositions[f])));
      if (u[2] < -Math.cos(deg(40))) {
        const a = deg(NEUTRAL_FOOT_PITCH_DEG);
        s = align([Math.cos(a), 0, -Math.sin(a)], u, [0, 1, 0]);
      }
    }
    out[f] = qmul(out[leg], matrixToQuat(s));
  }
  return out;
}

/** `(16, 3)` mean offset of each joint from its parent's in the parent's canonical frame (row 0 zero). */
function canonicalOffsets(m: Mapped, rot: Float64Array): Vec3[] {
  const out: Vec3[] = BONES.map(() => [0, 0, 0]);
  const rel = new Float64Array(3), local = new Float64Array(3);
  for (let b = 1; b < NUM_BONES; b++) {
    const p = PARENTS[b];
    for (let f = 0; f < m.frames; f++) {
      for (let k = 0; k < 3; k++) rel[k] = m.positions[48 * f + 3 * b + k] - m.positions[48 * f + 3 * p + k];
      rotate(rot, 16 * f + p, rel, 0, local, 0, true);
      for (let k = 0; k < 3; k++) out[b][k] += local[k];
    }
    out[b] = out[b].map((x) => x / m.frames) as Vec3;
  }
  return out;
}

/** The rig with joint `offsets`, feet on z = 0, feet pointing where the tips lie on average in the feet's frames `rot`. */
function buildRig(offsets: Vec3[], rot: Float64Array, m: Mapped, bodyMass: number, symmetric: boolean): RigInfo {
  const joints: Vec3[] = BONES.map(() => [0, 0, 0]);
  for (let b = 1; b < NUM_BONES; b++) joints[b] = add(joints[PARENTS[b]], offsets[b]);
  const ankle = Math.min(joints[FEET[0]][2], joints[FEET[1]][2]);
  const height = (joints[HEAD][2] - ankle) / (0.87 - 0.039);
  for (const j of joints) j[2] += 0.039 * height - ankle;
  let footEnds: Vec3[] | null = null;
  if (FEET.every((f) => m.tips.has(f))) {
    footEnds = FEET.map((f) => {
      const sum: Vec3 = [0, 0, 0], v = new Float64Array(3), local = new Float64Array(3);
      const tip = m.tips.get(f)!;
      for (let t = 0; t < m.frames; t++) {
        for (let k = 0; k < 3; k++) v[k] = tip[3 * t + k] - m.positions[48 * t + 3 * f + k];
        rotate(rot, 16 * t + f, v, 0, local, 0, true);
        for (let k = 0; k < 3; k++) sum[k] += local[k];
      }
      return sum.map((x) => x / m.frames) as Vec3;
    });
  }
  return rigFromRestJoints(joints, footEnds, bodyMass, symmetric);
}

/** `(F, 16, 4)` canonical source rotations, each bone but the Hips swung to point its segment at its child joint or tip. */
function swungRotations(m: Mapped, bodyMass: number): Float64Array {
  const al = alignments(m);
  const raw = new Float64Array(m.rotations.length), delta = new Float64Array(4), alq = Float64Array.from(al.flat());
  for (let f = 0; f < m.frames; f++) {
    for (let b = 0; b < NUM_BONES; b++) {
      mulConj(m.rotations, 16 * f + b, m.restRotations[b], 0, delta, 0);
      mul(delta, 0, alq, b, raw, 16 * f + b);
    }
  }
  let rot = raw;
  for (let pass = 0; pass < SWING_PASSES; pass++) {
    const rig = buildRig(canonicalOffsets(m, rot), rot, m, bodyMass, true);
    rot = Float64Array.from(raw);
    for (let b = 1; b < NUM_BONES; b++) {
      // The segment points at its chain child's joint, or at its tip (a leaf without one is not swung).
      const child = CHAIN_CHILD[b], tip = m.tips.get(b);
      if (child < 0 && !tip) continue;
      const goal = (f: number) => (child >= 0 ? m.positions.subarray(48 * f + 3 * child, 48 * f + 3 * child + 3) : tip!.subarray(3 * f, 3 * f + 3));
      const direction = normalize(rig.segment_ends[b]);
      for (let f = 0; f < m.frames; f++) swingTo(raw, rot, 16 * f + b, direction, sub(goal(f), m.positions.subarray(48 * f + 3 * b, 48 * f + 3 * b + 3)));
    }
  }
  for (let i = 0; i < rot.length; i += 4) if (rot[i] < 0) for (let k = 0; k < 4; k++) rot[i + k] = -rot[i + k];
  return rot;
}

/** out[i] = raw[i] turned by the shortest arc taking `raw[i] * direction` onto `target` (left alone if the target is degenerate). */
function swingTo(raw: Float64Array, out: Float64Array, i: number, direction: Vec3, target: Vec3): void {
  const q = raw.subarray(4 * i, 4 * i + 4);
  const current = qrotate(q, direction);
  const goal = norm(target) > 1e-9 ? target : current;
  out.set(qmul(quatFromTwoVectors(current, goal), q), 4 * i);
}

// ---------------------------------------------------------------------- entry point
/** A parsed BVH file retargeted onto a rig of its proportions (Python's `retarget` with every option "auto"); `bodyMass` kg. */
export function retargetBvh(bvh: BvhFile, name: string, bodyMass = 75): RetargetedClip {
  if (bvh.numFrames < 1) throw new Error(`${bvh.source}: the file has no frames`);
  const restPose = bvh.restPose();
  const rest = restPose.positions;
  const mapping = resolveMapping(bvh, rest);
  const j: Joints = Object.fromEntries(Object.entries(mapping.bones).map(([b, n]) => [b, bvh.index(n)]));
  const [units, metres, path] = detectUnits(bvh, rest, j);
  const sample = bvh.worldTransforms(bvh.everyNth(Math.max(1, Math.floor(bvh.numFrames / 100))));
  const up = detectUp(sample.positions, sample.frames, bvh.numJoints, j, bvh.source);
  const mode = detectRootTranslation(bvh, rest, j, up);
  let m = mappedWorld(bvh, restPose, j, mapping.tips, metres, up, mode);
  const skip = detectSkipFirst(m.positions, m.frames, (path * metres) / 0.8);
  if (skip) m = dropFirst(m);
  const prior = swungRotations(m, bodyMass);
  let offsets: number[][] = canonicalOffsets(m, prior);
  const [first, later] = FIT_ITERATIONS;
  let pose = fitPose(m.positions, offsets, prior, FIT_WEIGHTS, FIT_PRIOR_WEIGHT, first);
  for (let pass = 0; pass < 2; pass++) {
    offsets = refitOffsets(m.positions, pose.root, pose.rotations, offsets, FIT_WEIGHTS);
    pose = fitPose(m.positions, offsets, prior, FIT_WEIGHTS, FIT_PRIOR_WEIGHT, later, pose);
  }
  const rig = buildRig(offsets as Vec3[], pose.rotations, m, bodyMass, false);
  return {
    name, fps: 1 / bvh.frameTime, root: pose.root, rotations: pose.rotations, rig,
    meta: { preset: mapping.preset, units, metresPerUnit: metres, up, rootTranslation: mode, skippedFirstFrame: skip },
  };
}
