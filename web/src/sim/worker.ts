/**
 * The in-page run's Web Worker: loads MuJoCo's WebAssembly build and the clip, runs the paced
 * loop (src/sim/local.ts), and posts the run's header, frames and end to the page.
 *
 * Messages in: {type: "start", url, options}, {type: "states" | "throughput", id, arg}.
 * Messages out: {type: "run", header}, {type: "frames", bytes, stats}, {type: "end", summary,
 * stats}, {type: "error", message}, {type: "reply", id, value}.
 */

import { fetchClip } from "./clip";
import { loadMujoco, PacedRun, type LocalRunOptions } from "./local";

const scope = self as unknown as { postMessage(message: unknown, transfer?: Transferable[]): void; onmessage: ((e: MessageEvent) => void) | null };
let run: PacedRun | null = null;

async function start(url: string, options: LocalRunOptions): Promise<void> {
  try {
    const [mj, clip] = await Promise.all([loadMujoco(), fetchClip(url)]);
    run = new PacedRun(mj, clip, options, {
      header: (header) => scope.postMessage({ type: "run", header }),
      frames: (bytes, stats) => scope.postMessage({ type: "frames", bytes: bytes.buffer, stats }, [bytes.buffer]),
      end: (summary, stats) => scope.postMessage({ type: "end", summary, stats }),
      error: (message) => scope.postMessage({ type: "error", message }),
    });
    run.start();
  } catch (exc) {
    scope.postMessage({ type: "error", message: `in-page run: ${(exc as Error).message}` });
  }
}

scope.onmessage = (e: MessageEvent) => {
  const m = e.data;
  if (m.type === "start") void start(m.url, m.options);
  else if (m.type === "states") {
    const value = run ? Array.from(run.loop.qpos.subarray(0, (run.loop.t + 1) * 112)) : [];
    scope.postMessage({ type: "reply", id: m.id, value });
  } else if (m.type === "throughput") {
    scope.postMessage({ type: "reply", id: m.id, value: run ? run.throughput(m.arg) : null });
  }
};
