/**
 * Clip files of the static site (`actnet site`, src/actnet/view/site.py): JSON with the clip's
 * groundtruth as base64 float64 arrays and the scene's MJCF.
 */

import { base64ToBytes, isNumberArray, type RigInfo } from "../rollout";

/** The collider dome's settings (src/actnet/sim/dome.py DomeOptions): m, kg, m/s, s. */
export interface DomeSettings {
  radius: number;
  points: number;
  box_size: number;
  box_mass: number;
  speed: number;
  lifetime: number;
}

export interface ClipScene {
  /** MJCF text of the scene actnet builds for this clip (follower, groundtruth, the dome's box). */
  mjcf: string;
  /** The follower's 96 DOF dampings, set after compiling (as the Python scene does); without
   * them, `servo_stiffness` gives them (k M0_ii / dt, src/actnet/sim/scene.py). */
  dof_damping?: number[];
  servo_stiffness?: number;
  dome: DomeSettings;
}

/** What the page needs to build a scene for a bare rig (clips/index.json "scene"). */
export interface SceneSettings {
  servo_stiffness: number;
  dome: DomeSettings;
}

export interface Clip {
  name: string;
  /** Control (and physics) step, s. */
  dt: number;
  numFrames: number;
  rig: RigInfo;
  /** (T, 16, 3) m, world frame, flat. */
  positions: Float64Array;
  /** (T, 16, 4) quaternions w, x, y, z, flat. */
  rotations: Float64Array;
  scene: ClipScene;
}

export class ClipError extends Error {
  constructor(message: string) {
    super(message);
    this.name = "ClipError";
  }
}

function base64ToFloat64(text: string, what: string): Float64Array {
  let bytes: Uint8Array;
  try {
    bytes = base64ToBytes(typeof text === "string" ? text : "");
  } catch {
    throw new ClipError(`${what}: not base64`);
  }
  if (bytes.length % 8) throw new ClipError(`${what}: ${bytes.length} bytes is not a whole number of float64 values`);
  return new Float64Array(bytes.buffer);
}

const isNumbers = (v: unknown, n: number, width = 0): boolean =>
  width ? Array.isArray(v) && v.length === n && v.every((x) => isNumberArray(x, width)) : isNumberArray(v, n);

/** Throw, naming `source`, if the groundtruth `positions (T, 16, 3)` or `rotations (T, 16, 4)` holds a non-finite value. */
export function checkFinite(positions: Float64Array, rotations: Float64Array, source: string): void {
  for (const [name, a] of [["positions", positions], ["rotations", rotations]] as const) {
    const bad = a.findIndex((x) => !Number.isFinite(x));
    if (bad >= 0) throw new ClipError(`${source}: ${name} has a non-finite value at frame ${Math.floor(bad / (name === "positions" ? 48 : 64))}`);
  }
}

/** Check a rig (as rollout and clip files carry it): 16 named bones, their geometry and masses. */
export function checkRig(rig: any, source: string): void {
  if (typeof rig !== "object" || rig === null) throw new ClipError(`${source}: "rig" is missing`);
  if (!(Array.isArray(rig.bones) && rig.bones.length === 16 && rig.bones.every((b: unknown) => typeof b === "string"))) throw new ClipError(`${source}: rig.bones must name 16 bones`);
  for (const [key, width] of [["offsets", 3], ["segment_ends", 3], ["radii", 0], ["masses", 0]] as const) {
    if (!isNumbers(rig[key], 16, width)) throw new ClipError(`${source}: rig.${key} must be 16${width ? " x 3" : ""} finite numbers`);
  }
}

/** Check and decode a clip document; errors name the source and what is wrong. */
export function parseClip(doc: unknown, source: string): Clip {
  const d = doc as Record<string, any>;
  if (!d || d.format !== "actnet-clip") throw new ClipError(`${source}: not an actnet clip file (format ${JSON.stringify(d?.format)})`);
  if (d.version !== 1) throw new ClipError(`${source}: clip file version ${d.version} is not supported (this page reads version 1)`);
  const n = d.num_frames;
  if (!Number.isInteger(n) || n < 2) throw new ClipError(`${source}: num_frames must be an integer >= 2, got ${n}`);
  if (!(typeof d.dt === "number" && d.dt > 0)) throw new ClipError(`${source}: dt must be a positive number, got ${d.dt}`);
  if (typeof d.scene?.mjcf !== "string" || !Array.isArray(d.scene?.dof_damping) || d.scene.dof_damping.length !== 96) {
    throw new ClipError(`${source}: scene must hold the MJCF text and 96 DOF dampings`);
  }
  const dome = d.scene.dome;
  for (const k of ["radius", "points", "box_size", "box_mass", "speed", "lifetime"]) {
    if (!(typeof dome?.[k] === "number" && dome[k] > 0)) throw new ClipError(`${source}: scene.dome.${k} must be a positive number, got ${JSON.stringify(dome?.[k])}`);
  }
  checkRig(d.rig, source);
  const positions = base64ToFloat64(d.positions ?? "", `${source}: positions`);
  const rotations = base64ToFloat64(d.rotations ?? "", `${source}: rotations`);
  if (positions.length !== n * 48) throw new ClipError(`${source}: positions hold ${positions.length / 48} frames, num_frames says ${n}`);
  if (rotations.length !== n * 64) throw new ClipError(`${source}: rotations hold ${rotations.length / 64} frames, num_frames says ${n}`);
  checkFinite(positions, rotations, source);
  return { name: String(d.name ?? source), dt: d.dt, numFrames: n, rig: d.rig, positions, rotations, scene: d.scene };
}

export async function fetchClip(url: string): Promise<Clip> {
  const response = await fetch(url);
  if (!response.ok) throw new ClipError(`${url}: HTTP ${response.status}`);
  return parseClip(await response.json(), url);
}
