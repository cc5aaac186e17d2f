/**
 * The Web Worker that reads a BVH file dropped on the page (src/motion/read.ts).
 *
 * Message in: {bytes: ArrayBuffer, name, settings: SceneSettings}. Message out: {clip} (a
 * src/sim/clip.ts Clip, its arrays transferred) or {error} (a message naming the file).
 */

import { clipFromBvh } from "./read";

const scope = self as unknown as { postMessage(message: unknown, transfer?: Transferable[]): void; onmessage: ((e: MessageEvent) => void) | null };

scope.onmessage = (e: MessageEvent) => {
  const { bytes, name, settings } = e.data;
  try {
    const clip = clipFromBvh(new Uint8Array(bytes), name, settings);
    scope.postMessage({ clip }, [clip.positions.buffer, clip.rotations.buffer]);
  } catch (exc) {
    scope.postMessage({ error: String((exc as Error)?.message ?? exc) });
  }
};
