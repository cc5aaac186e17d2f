/**
 * A BVH file dropped on the page (or opened) becomes a clip to run: read, retargeted onto a rig
 * of its proportions, resampled to the control step and played in place, on the scene built
 * from that rig: what `actnet site OUT/ --clip FILE.bvh` writes for it. Every reading option is
 * on auto and the body weighs 75 kg (`actnet simulate`'s defaults).
 */

import { checkFinite, checkRig, ClipError, type Clip, type SceneSettings } from "../sim/clip";
import { bareRigScene } from "../sim/mjcf";
import { BvhParseError, decodeBvh } from "./bvh";
import { prepareClip } from "./prepare";
import { MappingError, retargetBvh } from "./retarget";

/** The control step a dropped motion file is resampled to, s (`actnet simulate`'s). */
const MOTION_DT = 0.02;

/** The file name without its folder and suffix (Python's `Path.stem`). */
function stem(fileName: string): string {
  const base = fileName.replace(/^.*[\\/]/, "");
  const dot = base.lastIndexOf(".");
  return dot > 0 ? base.slice(0, dot) : base;
}

/** The clip of the BVH file `bytes` named `fileName`, on a scene with the site's `settings`. */
export function clipFromBvh(bytes: Uint8Array, fileName: string, settings: SceneSettings): Clip {
  const bvh = decodeBvh(bytes, fileName);
  let clip: Clip;
  try {
    const motion = retargetBvh(bvh, stem(fileName));
    const run = prepareClip(motion, MOTION_DT);
    if (run.numFrames < 2) throw new ClipError(`${fileName}: ${run.numFrames} frame at ${MOTION_DT} s: too short to run`);
    clip = {
      name: motion.name, dt: MOTION_DT, numFrames: run.numFrames, rig: motion.rig, positions: run.positions, rotations: run.rotations,
      scene: bareRigScene(motion.rig, MOTION_DT, settings),
    };
  } catch (exc) {
    const message = (exc as Error)?.message ?? String(exc);
    if (exc instanceof BvhParseError || exc instanceof MappingError || message.startsWith(fileName)) throw exc;
    throw new ClipError(`${fileName}: cannot retarget it in the page (${message}); put it in the site with actnet site OUT/ --clip ${fileName} and the options it needs of --mapping, --units, --up, --root-translation and --skip-first-frame (and a --clip for every other clip the site should keep)`);
  }
  checkRig(clip.rig, fileName);
  checkFinite(clip.positions, clip.rotations, `${fileName} (retargeted)`);
  return clip;
}

/** Motion workers started and not yet terminated. */
let workers = 0;

/** How many BVH files are being read now (their workers alive). */
export function readsInFlight(): number {
  return workers;
}

/**
 * {@link clipFromBvh} in a Web Worker of its own (`motion-worker.js` beside the page's script):
 * a long clip takes seconds to retarget and the page stays smooth meanwhile. `signal` aborts
 * the reading (its worker is terminated, the promise rejected with an `AbortError`).
 */
export function readBvhFile(bytes: Uint8Array, fileName: string, settings: SceneSettings, signal?: AbortSignal): Promise<Clip> {
  const worker = new Worker(new URL("motion-worker.js", import.meta.url), { type: "module" });
  workers++;
  return new Promise<Clip>((resolve, reject) => {
    const aborted = () => reject(new DOMException(`reading ${fileName} was replaced`, "AbortError"));
    if (signal?.aborted) return aborted();
    signal?.addEventListener("abort", aborted, { once: true });
    worker.onmessage = (e: MessageEvent) => {
      const m = e.data ?? {};
      if ("clip" in m && m.clip) resolve(m.clip);
      else reject(new ClipError(typeof m.error === "string" && m.error ? m.error : `${fileName}: the motion reader gave no clip`));
    };
    worker.onmessageerror = () => reject(new ClipError(`${fileName}: the motion reader's reply could not be read`));
    worker.onerror = (e) => reject(new ClipError(`${fileName}: the motion reader failed: ${e.message || "could not load assets/motion-worker.js"}`));
    const copy = bytes.slice();
    worker.postMessage({ bytes: copy.buffer, name: fileName, settings }, [copy.buffer]);
  }).finally(() => {
    worker.terminate();
    workers--;
  });
}
