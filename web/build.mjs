// Builds the viewer into ../src/actnet/view/static (served by `actnet view`), or with --tests
// the unit tests into build/test (run by `node --test build/test/`).
import { build } from "esbuild";
import { cpSync, mkdirSync, readdirSync, rmSync } from "node:fs";
import { dirname, join } from "node:path";
import { fileURLToPath } from "node:url";

const here = dirname(fileURLToPath(import.meta.url));
const tests = process.argv.includes("--tests");

if (tests) {
  const out = join(here, "build", "test");
  rmSync(out, { recursive: true, force: true });
  const entries = readdirSync(join(here, "test")).filter((f) => f.endsWith(".test.ts")).map((f) => join(here, "test", f));
  // MuJoCo's module stays outside the bundle: node loads it (and its .wasm) from node_modules.
  await build({ entryPoints: entries, outdir: out, bundle: true, platform: "node", format: "esm", target: "node20", external: ["@mujoco/mujoco"],
    outExtension: { ".js": ".mjs" }, sourcemap: "inline", logLevel: "warning" });
} else {
  const out = join(here, "..", "src", "actnet", "view", "static");
  rmSync(out, { recursive: true, force: true });
  mkdirSync(join(out, "assets"), { recursive: true });
  // The in-page run (src/sim/) and the reader of dropped motion files (src/motion/) run in workers; the run loads MuJoCo's WebAssembly build on demand: a separate chunk,
  // its .wasm beside it (the module finds it next to its own URL).
  await build({ entryPoints: { viewer: join(here, "src", "main.ts"), "sim-worker": join(here, "src", "sim", "worker.ts"), "motion-worker": join(here, "src", "motion", "worker.ts") }, outdir: join(out, "assets"), bundle: true,
    splitting: true, chunkNames: "[name]-[hash]", external: ["module"],
    format: "esm", target: "es2022", minify: true, sourcemap: true, sourcesContent: false, legalComments: "linked", logLevel: "warning" });
  cpSync(join(here, "node_modules", "@mujoco", "mujoco", "mujoco.wasm"), join(out, "assets", "mujoco.wasm"));
  // onnxruntime-web's WebAssembly backend (the network controller), fetched beside the worker.
  cpSync(join(here, "node_modules", "onnxruntime-web", "dist", "ort-wasm-simd-threaded.wasm"), join(out, "assets", "ort-wasm-simd-threaded.wasm"));
  cpSync(join(here, "src", "viewer.css"), join(out, "assets", "viewer.css"));
  cpSync(join(here, "index.html"), join(out, "index.html"));
  console.log(`built the viewer into ${out}`);
}
