/**
 * Readying a retargeted clip for the loop, as actnet's Python `MotionClip` and `prepare` do
 * (src/actnet/motion/clip.py, library.py): unit quaternions with signs continuous over time,
 * resampled to the control step (linear root, slerp rotations), played in place (the root's
 * horizontal travel, a centred 1 s moving average, removed).
 */

import { slerp } from "./linalg";
import { forwardKinematics } from "./rig";
import type { RetargetedClip } from "./retarget";

/** A clip's samples: Hips `root (F, 3)` m and world `rotations (F, 16, 4)` at `fps`. */
interface Samples {
  fps: number;
  root: Float64Array;
  rotations: Float64Array;
}

/** Unit quaternions (all divided by their norms if any is off by more than 1e-12), each bone's sign continuous over frames. */
function tidyRotations(rot: Float64Array): Float64Array {
  const out = Float64Array.from(rot);
  let off = false;
  for (let i = 0; i < out.length && !off; i += 4) off = Math.abs(Math.hypot(out[i], out[i + 1], out[i + 2], out[i + 3]) - 1) > 1e-12;
  if (off) {
    for (let i = 0; i < out.length; i += 4) {
      const n = Math.hypot(out[i], out[i + 1], out[i + 2], out[i + 3]);
      for (let k = 0; k < 4; k++) out[i + k] /= n;
    }
  }
  const frames = out.length / 64;
  const sign = new Float64Array(16).fill(1);
  for (let f = 1; f < frames; f++) {
    for (let b = 0; b < 16; b++) {
      const i = 64 * f + 4 * b, p = i - 64;
      let d = 0;
      for (let k = 0; k < 4; k++) d += rot[i + k] * rot[p + k];
      if (d < 0) sign[b] = -sign[b];
      for (let k = 0; k < 4; k++) out[i + k] *= sign[b];
    }
  }
  return out;
}

/** The samples every `dt` s from the first frame, over `[0, (F - 1) / fps]`. */
function resample(s: Samples, dt: number): Samples {
  const frames = s.root.length / 3;
  const n = Math.floor(((frames - 1) / s.fps) / dt + 1e-9) + 1;
  const root = new Float64Array(3 * n), rot = new Float64Array(64 * n);
  for (let t = 0; t < n; t++) {
    const x = t * dt * s.fps;
    const i0 = Math.min(Math.floor(x), frames - 1), i1 = Math.min(i0 + 1, frames - 1);
    const w = x - i0;
    for (let k = 0; k < 3; k++) root[3 * t + k] = (1 - w) * s.root[3 * i0 + k] + w * s.root[3 * i1 + k];
    for (let b = 0; b < 16; b++) {
      const q = slerp(s.rotations.subarray(64 * i0 + 4 * b, 64 * i0 + 4 * b + 4), s.rotations.subarray(64 * i1 + 4 * b, 64 * i1 + 4 * b + 4), w);
      rot.set(q, 64 * t + 4 * b);
    }
  }
  return { fps: 1 / dt, root, rotations: tidyRotations(rot) };
}

/** Centred moving average `(F, 2)` of the root's x, y over `window` frames, ends padded by odd reflection. */
function travel(root: Float64Array, window: number): Float64Array {
  const n = root.length / 3;
  window = Math.min(window, n % 2 ? n : n - 1);
  const out = new Float64Array(2 * n);
  for (let t = 0; t < n; t++) for (let k = 0; k < 2; k++) out[2 * t + k] = root[3 * t + k];
  if (window <= 1) return out;
  const half = Math.floor(window / 2);
  const at = (i: number, k: number) => (i < 0 ? 2 * root[k] - root[3 * -i + k] : i >= n ? 2 * root[3 * (n - 1) + k] - root[3 * (2 * (n - 1) - i) + k] : root[3 * i + k]);
  const c = 1 / (2 * half + 1);
  for (let t = 0; t < n; t++) {
    for (let k = 0; k < 2; k++) {
      let sum = 0;
      for (let i = t - half; i <= t + half; i++) sum += at(i, k) * c;
      out[2 * t + k] = sum;
    }
  }
  return out;
}

/** The samples played in place: the root's horizontal travel (`windowSeconds` moving average) removed. */
function inPlace(s: Samples, windowSeconds = 1): Samples {
  const root = Float64Array.from(s.root);
  const avg = travel(s.root, Math.round(windowSeconds * s.fps));
  for (let t = 0; t < root.length / 3; t++) for (let k = 0; k < 2; k++) root[3 * t + k] -= avg[2 * t + k];
  return { ...s, root };
}

/** A retargeted clip as the loop plays it at step `dt` s: positions `(T, 16, 3)` m and rotations `(T, 16, 4)`, in place. */
export function prepareClip(clip: RetargetedClip, dt: number): { numFrames: number; positions: Float64Array; rotations: Float64Array } {
  const run = inPlace(resample({ fps: clip.fps, root: clip.root, rotations: tidyRotations(clip.rotations) }, dt));
  return { numFrames: run.root.length / 3, positions: forwardKinematics(run.root, run.rotations, clip.rig.offsets), rotations: run.rotations };
}
