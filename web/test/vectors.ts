/** The shared test vectors (tests/data, written by tests/test_view_vectors.py). */
import { readFileSync } from "node:fs";
import { fileURLToPath } from "node:url";

// Tests are bundled into web/build/test/*.mjs; the vectors live in <repo>/tests/data.
export const DATA = fileURLToPath(new URL("../../../tests/data/", import.meta.url));

export interface ExpectedFile {
  size: number;
  num_frames: number;
  dt: number;
  floats_per_frame: number;
  fields: string[];
  header: { clip: string; controller: string; latency_steps: number; break_threshold_m: number; bones: string[]; dome: { box_size: number } | null };
  segment_ends: number[][];
  frames: Record<string, Record<string, number[]>>;
  max_pos_err: number[];
  max_gap: number[];
}

export interface Corruption {
  name: string;
  recipe: { keep?: number; append?: number; set?: [number, number[]] };
  phrase: string;
}

export const expected = JSON.parse(readFileSync(DATA + "tiny.expected.json", "utf8")) as {
  files: Record<string, ExpectedFile>;
  corruptions: Corruption[];
};

export function bytesOf(name: string): Uint8Array {
  const b = readFileSync(DATA + name);
  return new Uint8Array(b.buffer, b.byteOffset, b.byteLength);
}

/** The same corruption recipes as the Python tests. */
export function corrupt(raw: Uint8Array, recipe: Corruption["recipe"]): Uint8Array {
  if (recipe.keep !== undefined) return raw.slice(0, recipe.keep < 0 ? raw.length + recipe.keep : recipe.keep);
  if (recipe.append !== undefined) {
    const out = new Uint8Array(raw.length + recipe.append);
    out.set(raw);
    return out;
  }
  const [at, values] = recipe.set as [number, number[]];
  const out = raw.slice();
  out.set(values, at);
  return out;
}
