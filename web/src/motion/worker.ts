/**
 * The Web Worker that reads a motion file dropped on the page (retargeting a long clip takes
 * seconds; the page stays smooth meanwhile).
 *
 * Message in: {bytes: ArrayBuffer, name, settings: SceneSettings}. Message out: {clip} (a
 * src/sim/clip.ts Clip, its arrays transferred) or {error}.
 */

import { clipFromMotionFile } from "../sim/dropped";

const scope = self as unknown as { postMessage(message: unknown, transfer?: Transferable[]): void; onmessage: ((e: MessageEvent) => void) | null };

scope.onmessage = async (e: MessageEvent) => {
  const { bytes, name, settings } = e.data;
  try {
    const clip = await clipFromMotionFile(new Uint8Array(bytes), name, settings);
    scope.postMessage({ clip }, [clip.positions.buffer, clip.rotations.buffer]);
  } catch (exc) {
    scope.postMessage({ error: (exc as Error).message });
  }
};
