/**
 * A rollout file dropped on the page (or opened) becomes a clip to run: its groundtruth, on the
 * scene rebuilt from its rig (src/sim/mjcf.ts).
 */

import { checkRig, ClipError, type Clip, type SceneSettings } from "./clip";
import { bareRigScene } from "./mjcf";
import type { Rollout } from "../rollout";

/** The clip of a rollout's groundtruth (frames 0 .. T-1; the last frame repeats T-1). */
export function clipFromRollout(r: Rollout, settings: SceneSettings): Clip {
  const h = r.header;
  if (h.body === "jointed") throw new ClipError(`${r.source}: a jointed body's rollout: the page runs the free body`);
  const n = r.count - 1;
  if (!r.complete || n < 2) throw new ClipError(`${r.source}: ${r.count} frames: too short to run`);
  const bones = h.rig.bones ?? h.bones;
  const rig = { ...h.rig, bones };
  checkRig(rig, r.source);
  const positions = new Float64Array(48 * n), rotations = new Float64Array(64 * n);
  for (let i = 0; i < n; i++) {
    positions.set(r.field("groundtruth_pos", i), 48 * i);
    const q = r.field("groundtruth_quat", i);
    for (let b = 0; b < 16; b++) {
      const norm = Math.hypot(q[4 * b], q[4 * b + 1], q[4 * b + 2], q[4 * b + 3]);
      if (!(norm > 0.5)) throw new ClipError(`${r.source}: frame ${i}: bone ${bones[b]} has no rotation`);
      for (let k = 0; k < 4; k++) rotations[64 * i + 4 * b + k] = q[4 * b + k] / norm;
    }
  }
  return {
    name: `${h.clip ?? r.source} (from ${r.source})`, dt: h.dt, numFrames: n, rig, positions, rotations,
    scene: bareRigScene(rig, h.dt, settings),
  };
}

