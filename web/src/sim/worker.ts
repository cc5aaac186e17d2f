/**
 * The in-page run's Web Worker: loads MuJoCo's WebAssembly build and the clip, runs the paced
 * loop (src/sim/local.ts), and posts the run's header, frames and end to the page.
 *
 * Messages in: {type: "start", url, options}, {type: "states" | "throughput", id, arg}.
 * Messages out: {type: "run", header}, {type: "frames", bytes, stats}, {type: "end", summary,
 * stats}, {type: "error", message}, {type: "reply", id, value}.
 */

import type * as Ort from "onnxruntime-web";
import { fetchClip, type Clip } from "./clip";
import { CompensatedController } from "./compensated";
import { AnalyticController, type FreeBodyController } from "./freebody";
import { CONTROLLERS, loadMujoco, PacedRun, type LocalRunOptions } from "./local";
import { NetworkController } from "./network";

const scope = self as unknown as { postMessage(message: unknown, transfer?: Transferable[]): void; onmessage: ((e: MessageEvent) => void) | null };
let run: PacedRun | null = null;
let ortModule: Promise<typeof Ort> | null = null;

/** onnxruntime-web's WebAssembly backend, one thread (no cross-origin isolation needed),
 * its .wasm beside this script. */
function loadOrt(): Promise<typeof Ort> {
  ortModule ??= import("onnxruntime-web/wasm").then((ort) => {
    ort.env.wasm.numThreads = 1;
    ort.env.wasm.wasmPaths = { wasm: new URL("ort-wasm-simd-threaded.wasm", import.meta.url).href };
    return ort as unknown as typeof Ort;
  });
  return ortModule;
}

async function makeController(options: LocalRunOptions): Promise<FreeBodyController> {
  if (!CONTROLLERS.includes(options.controller)) throw new Error(`unknown controller ${JSON.stringify(options.controller)} (choose ${CONTROLLERS.join(", ")})`);
  if (options.controller === "analytic") return new AnalyticController(options.gain);
  if (options.controller === "compensated") return new CompensatedController(options.latency, options.gain);
  if (!options.bundle) throw new Error("the network controller needs a bundle (the site's models/pretrained/)");
  const label = options.bundle.replace(/\/+$/, "").split("/").pop() || "bundle";
  return NetworkController.load(await loadOrt(), options.bundle.endsWith("/") ? options.bundle : options.bundle + "/", label);
}

async function start(source: string | Clip, options: LocalRunOptions): Promise<void> {
  try {
    const [mj, clip, controller] = await Promise.all([loadMujoco(), typeof source === "string" ? fetchClip(source) : source, makeController(options)]);
    run = new PacedRun(mj, clip, options, controller, {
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
  if (m.type === "start") void start(m.url ?? m.clip, m.options);
  else if (m.type === "states") {
    const value = run ? Array.from(run.loop.qpos.subarray(0, (run.loop.t + 1) * 112)) : [];
    scope.postMessage({ type: "reply", id: m.id, value });
  } else if (m.type === "throughput") {
    const current = run;
    if (!current) scope.postMessage({ type: "reply", id: m.id, value: null });
    else void makeController(current.options).then((c) => current.throughput(m.arg, c)).then((value) => scope.postMessage({ type: "reply", id: m.id, value }));
  } else if (m.type === "throw") {
    run?.dome.throwBox(m.start, m.velocity);
  } else if (m.type === "dome") {
    if (run) run.dome.enabled = Boolean(m.enabled);
  } else if (m.type === "switch") {
    const current = run;
    makeController(m.options)
      .then((c) => {
        current?.switchTo(c);
        scope.postMessage({ type: "reply", id: m.id, value: c.name });
      })
      .catch((exc) => {
        scope.postMessage({ type: "error", message: `in-page run: ${(exc as Error).message}` });
        scope.postMessage({ type: "reply", id: m.id, value: null });
      });
  }
};
