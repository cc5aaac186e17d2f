/**
 * The in-page run's Web Worker: loads MuJoCo's WebAssembly build and the clip, runs the paced
 * loop (src/sim/local.ts), and posts the run's header, frames and end to the page.
 *
 * Messages in: {type: "start", url | clip, options}; {type: "states" | "throughput" | "switch",
 * id, arg?, options?} (each answered by one {type: "reply", id, value} or {type: "reply", id,
 * error}); {type: "throw", start, velocity}; {type: "dome", enabled}.
 * Messages out: {type: "run", header}, {type: "frames", bytes, stats}, {type: "end", summary,
 * stats}, {type: "error", message}, and the replies.
 */

import type * as Ort from "onnxruntime-web";
import { fetchClip, type Clip } from "./clip";
import { CompensatedController } from "./compensated";
import { AnalyticController, type FreeBodyController } from "./freebody";
import { CONTROLLERS, loadMujoco, PacedRun, type LocalRunOptions } from "./local";
import { loadBundle, NetworkController, type BundleInfo } from "./network";

const scope = self as unknown as { postMessage(message: unknown, transfer?: Transferable[]): void; onmessage: ((e: MessageEvent) => void) | null };
let run: PacedRun | null = null;
/** Settles when the run has started (or failed to). */
let started: Promise<PacedRun | null> = Promise.resolve(null);
let ortModule: Promise<typeof Ort> | null = null;
const bundles = new Map<string, Promise<{ info: BundleInfo; session: Ort.InferenceSession }>>();
/** Only the latest switch asked for is applied (a network loads slower than the others). */
let latestSwitch = 0;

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
  const url = options.bundle.endsWith("/") ? options.bundle : options.bundle + "/";
  const ort = await loadOrt();
  if (!bundles.has(url)) {
    const loading = loadBundle(ort, url);
    loading.catch(() => bundles.delete(url)); // a failed load is tried again next time
    bundles.set(url, loading);
  }
  const { info, session } = await (bundles.get(url) as Promise<{ info: BundleInfo; session: Ort.InferenceSession }>);
  return new NetworkController(ort, session, info, url.replace(/\/+$/, "").split("/").pop() || "bundle", options.latency);
}

async function start(source: string | Clip, options: LocalRunOptions): Promise<PacedRun | null> {
  try {
    const [mj, clip, controller] = await Promise.all([loadMujoco(), typeof source === "string" ? fetchClip(source) : source, makeController(options)]);
    run = new PacedRun(mj, clip, options, controller, {
      header: (header) => scope.postMessage({ type: "run", header }),
      // The lists of launches, contacts and switches grow with the run: they go with the end only.
      frames: (bytes, stats) => scope.postMessage({ type: "frames", bytes: bytes.buffer, stats: { ...stats, launches: [], contactSteps: [], switches: [] } }, [bytes.buffer]),
      end: (summary, stats) => scope.postMessage({ type: "end", summary, stats }),
      error: (message) => scope.postMessage({ type: "error", message }),
    });
    run.start();
    return run;
  } catch (exc) {
    scope.postMessage({ type: "error", message: `in-page run: ${(exc as Error).message}` });
    return null;
  }
}

/** Answer request `id` with what `work` gives, or with its error. */
function reply(id: number, work: () => Promise<unknown>): void {
  work().then(
    (value) => scope.postMessage({ type: "reply", id, value }),
    (exc) => scope.postMessage({ type: "reply", id, error: `in-page run: ${(exc as Error).message}` }),
  );
}

async function switchTo(options: LocalRunOptions, seq: number): Promise<string | null> {
  const current = await started;
  if (!current) throw new Error("no run to switch (it did not start)");
  // The run's latency is fixed when it starts: the new controller gets that one.
  const controller = await makeController({ ...options, latency: current.options.latency });
  if (seq !== latestSwitch) return null; // a later choice came in while this one loaded
  current.switchTo(controller);
  return controller.name;
}

scope.onmessage = (e: MessageEvent) => {
  const m = e.data;
  if (m.type === "start") started = start(m.url ?? m.clip, m.options);
  else if (m.type === "states") reply(m.id, async () => (run ? Array.from(run.loop.qpos.subarray(0, (run.loop.t + 1) * 112)) : []));
  else if (m.type === "throughput") {
    reply(m.id, async () => {
      const current = await started;
      return current ? current.throughput(m.arg, await makeController(current.options)) : null;
    });
  } else if (m.type === "throw") run?.dome.throwBox(m.start, m.velocity);
  else if (m.type === "dome") {
    if (run) run.dome.enabled = Boolean(m.enabled);
  } else if (m.type === "switch") {
    const seq = ++latestSwitch;
    reply(m.id, () => switchTo(m.options, seq));
  }
};
