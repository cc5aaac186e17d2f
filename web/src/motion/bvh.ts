/**
 * BVH reading in the page: the same parser and forward kinematics as actnet's Python
 * `actnet.motion.bvh` (src/actnet/motion/bvh.py), so a file dropped on the page reads as
 * `actnet simulate FILE.bvh` reads it, with the same error messages.
 *
 * The text is a stream of whitespace-separated tokens (line breaks and indentation do not
 * matter; line numbers only point error messages at the problem). Each joint's local rotation
 * is the product of its rotation channels in the order listed (intrinsic: `Zrotation Xrotation
 * Yrotation` is `Rz Rx Ry`), degrees. Position channels add to the OFFSET ("offset") or replace
 * it on the axes they name ("absolute"). Everything is in the file's own units and axes.
 */

import { mul, rotate } from "../sim/quat";

export class BvhParseError extends Error {
  constructor(message: string) {
    super(message);
    this.name = "BvhParseError";
  }
}

export type TranslationMode = "offset" | "absolute";

/** World (or local) transforms of every joint over frames: flat `(F, J, 3)` and `(F, J, 4)`. */
export interface Transforms {
  frames: number;
  positions: Float64Array;
  rotations: Float64Array;
}

const POSITION: Record<string, number> = { xposition: 0, yposition: 1, zposition: 2 };
const ROTATION: Record<string, number> = { xrotation: 0, yrotation: 1, zrotation: 2 };
const FLOAT = /^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$/;
const NON_FINITE = /^[+-]?(inf|infinity|nan)$/i;
const INTEGER = /^[+-]?\d+$/;
const LINE_BREAK = /\r\n|[\n\r\v\f\x1c-\x1e\x85\u2028\u2029]/;

/** The contents of a BVH file, in file units and file axes. */
export class BvhFile {
  /** `(J,)` column in `frames` of each joint's first channel. */
  readonly channelStarts: number[];
  readonly numChannels: number;

  constructor(
    /** Joint names in hierarchy (depth-first) order. */
    readonly names: string[],
    /** Parent of each joint, -1 for roots; parents precede children. */
    readonly parents: number[],
    /** `(J, 3)` OFFSET of each joint relative to its parent, file units. */
    readonly offsets: number[][],
    /** Per joint, its channel names as written. */
    readonly channels: string[][],
    /** Seconds per frame, as written. */
    readonly frameTime: number,
    readonly numFrames: number,
    /** `(F, C)` channel values, flat (degrees, file units). */
    readonly frames: Float64Array,
    readonly source: string,
  ) {
    this.channelStarts = [];
    let start = 0;
    for (const c of channels) {
      this.channelStarts.push(start);
      start += c.length;
    }
    this.numChannels = start;
  }

  get numJoints(): number {
    return this.names.length;
  }

  /** Index of joint `name`; throws listing the joints. */
  index(name: string): number {
    const i = this.names.indexOf(name);
    if (i < 0) throw new Error(`${this.source}: no joint ${JSON.stringify(name)}; joints are ${JSON.stringify(this.names)}`);
    return i;
  }

  /** Values `(F,)` of one named channel of `joint` over `frames` (null if the joint lacks it). */
  channelValues(joint: number, channel: string, frames: Float64Array = this.frames): Float64Array | null {
    const k = this.channels[joint].findIndex((c) => c.toLowerCase() === channel.toLowerCase());
    if (k < 0) return null;
    const n = frames.length / Math.max(this.numChannels, 1);
    const out = new Float64Array(n);
    for (let f = 0; f < n; f++) out[f] = frames[f * this.numChannels + this.channelStarts[joint] + k];
    return out;
  }

  /** Every `step`-th frame's channel values, flat `(F', C)`. */
  everyNth(step: number): Float64Array {
    const c = this.numChannels;
    const rows = Math.ceil(this.numFrames / step);
    const out = new Float64Array(rows * c);
    for (let r = 0; r < rows; r++) out.set(this.frames.subarray(r * step * c, r * step * c + c), r * c);
    return out;
  }

  /** Local translations and rotations of every joint relative to its parent, from channel values `frames (F, C)`. */
  localTransforms(frames: Float64Array = this.frames, mode: TranslationMode = "offset"): Transforms {
    const J = this.numJoints, C = this.numChannels;
    const n = C ? frames.length / C : frames === this.frames ? this.numFrames : 1;
    const pos = new Float64Array(n * J * 3), rot = new Float64Array(n * J * 4);
    const step = new Float64Array(4), acc = new Float64Array(4), prev = new Float64Array(4);
    for (let f = 0; f < n; f++) {
      for (let j = 0; j < J; j++) {
        const p = 3 * (f * J + j);
        pos.set(this.offsets[j], p);
        acc.set([1, 0, 0, 0]);
        this.channels[j].forEach((name, k) => {
          const value = frames[f * C + this.channelStarts[j] + k];
          const key = name.toLowerCase();
          if (key in ROTATION) {
            const half = 0.5 * (value * (Math.PI / 180));
            step.set([Math.cos(half), 0, 0, 0]);
            step[1 + ROTATION[key]] = Math.sin(half);
            prev.set(acc);
            mul(prev, 0, step, 0, acc, 0);
          } else if (mode === "offset") pos[p + POSITION[key]] += value;
          else pos[p + POSITION[key]] = value;
        });
        rot.set(acc, 4 * (f * J + j));
      }
    }
    return { frames: n, positions: pos, rotations: rot };
  }

  /** Forward kinematics: world positions `(F, J, 3)` and rotations `(F, J, 4)` (file units and axes). */
  worldTransforms(frames: Float64Array = this.frames, mode: TranslationMode = "offset"): Transforms {
    const local = this.localTransforms(frames, mode);
    const J = this.numJoints;
    const pos = new Float64Array(local.positions.length), rot = new Float64Array(local.rotations.length);
    const moved = new Float64Array(3);
    for (let f = 0; f < local.frames; f++) {
      for (let j = 0; j < J; j++) {
        const i = f * J + j, p = this.parents[j];
        if (p < 0) {
          pos.set(local.positions.subarray(3 * i, 3 * i + 3), 3 * i);
          rot.set(local.rotations.subarray(4 * i, 4 * i + 4), 4 * i);
          continue;
        }
        const pi = f * J + p;
        rotate(rot, pi, local.positions, i, moved, 0);
        for (let k = 0; k < 3; k++) pos[3 * i + k] = pos[3 * pi + k] + moved[k];
        mul(rot, pi, local.rotations, i, rot, i);
      }
    }
    return { frames: local.frames, positions: pos, rotations: rot };
  }

  /** World transforms with every channel zero (OFFSETs kept): one frame. */
  restPose(): Transforms {
    return this.worldTransforms(new Float64Array(this.numChannels), "offset");
  }
}

class Tokens {
  private lineNo = 0;
  private buf: Array<[string, number]> = [];
  private pos = 0;

  constructor(
    readonly lines: string[],
    readonly source: string,
  ) {}

  private fill(): boolean {
    while (this.pos >= this.buf.length) {
      if (this.lineNo >= this.lines.length) return false;
      const line = this.lines[this.lineNo++];
      this.buf = (line.match(/[{}]|[^\s{}]+/g) ?? []).map((t) => [t, this.lineNo]);
      this.pos = 0;
    }
    return true;
  }

  peek(): string | null {
    return this.fill() ? this.buf[this.pos][0] : null;
  }

  get line(): number {
    return this.fill() ? this.buf[this.pos][1] : this.lines.length;
  }

  next(what: string): string {
    if (!this.fill()) this.fail(`unexpected end of file, expected ${what}`);
    return this.buf[this.pos++][0];
  }

  expect(word: string): void {
    const line = this.line;
    const tok = this.next(`'${word}'`);
    if (tok.toUpperCase() !== word.toUpperCase()) this.fail(`expected '${word}', found '${tok}'`, line);
  }

  number(what: string, integer = false): number {
    const line = this.line;
    const tok = this.next(what);
    if (NON_FINITE.test(tok) && !integer) this.fail(`non-finite value '${tok}' for ${what}`, line);
    if (!(integer ? INTEGER : FLOAT).test(tok)) this.fail(`expected ${what}, found '${tok}'`, line);
    const value = Number(tok);
    if (!Number.isFinite(value)) this.fail(`non-finite value '${tok}' for ${what}`, line); // overflows a double, as Python's float() does
    return value;
  }

  /** The unread tokens of the current line and the index of the line after it. */
  rest(): [string[], number] {
    const left = this.pos < this.buf.length ? this.buf.slice(this.pos).map(([t]) => t) : [];
    return [left, this.lineNo];
  }

  fail(message: string, line?: number): never {
    throw new BvhParseError(`${this.source}:${line ?? this.line}: ${message}`);
  }
}

interface Skeleton {
  names: string[];
  parents: number[];
  offsets: number[][];
  channels: string[][];
  /** End Site OFFSETs: parsed (and checked) but not kept: retargeting takes tips from joints. */
  ends: Array<number[] | null>;
}

/** Parse BVH `text`; `source` names it in error messages. Throws {@link BvhParseError}. */
export function parseBvh(text: string, source = "<string>"): BvhFile {
  if (text.charCodeAt(0) === 0xfeff) text = text.slice(1);
  const lines = text.split(LINE_BREAK);
  if (lines.length && lines[lines.length - 1] === "") lines.pop();
  const toks: Tokens = new Tokens(lines, source);
  toks.expect("HIERARCHY");
  const skel: Skeleton = { names: [], parents: [], offsets: [], channels: [], ends: [] };
  while (toks.peek()?.toUpperCase() === "ROOT") {
    toks.next("ROOT");
    parseJoint(toks, skel, -1);
  }
  if (!skel.names.length) toks.fail("expected ROOT");
  const after = toks.peek();
  if (after === null) toks.fail("missing MOTION section");
  if (after === "}") toks.fail("unbalanced braces: extra '}' after the hierarchy");
  if (after.toUpperCase() !== "MOTION") toks.fail(`expected MOTION (or another ROOT), found '${after}'`);
  toks.next("MOTION");
  const [numFrames, frameTime] = parseMotionHeader(toks);
  const numChannels = skel.channels.reduce((s, c) => s + c.length, 0);
  const frames = parseFrames(toks, numFrames, numChannels, source);
  return new BvhFile(skel.names, skel.parents, skel.offsets, skel.channels, frameTime, numFrames, frames, source);
}

function parseJoint(toks: Tokens, skel: Skeleton, parent: number): void {
  const line = toks.line;
  const parts: string[] = [];
  while (toks.peek() !== null && toks.peek() !== "{") parts.push(toks.next("joint name"));
  if (!parts.length) toks.fail("joint without a name", line);
  const name = parts.join(" ");
  if (skel.names.includes(name)) toks.fail(`duplicate joint name '${name}'`, line);
  toks.expect("{");
  const index = skel.names.length;
  skel.names.push(name);
  skel.parents.push(parent);
  skel.ends.push(null);
  toks.expect("OFFSET");
  skel.offsets.push([0, 1, 2].map(() => toks.number(`OFFSET value of '${name}'`)));
  skel.channels.push(toks.peek()?.toUpperCase() === "CHANNELS" ? parseChannels(toks, name) : []);
  for (;;) {
    const at = toks.line;
    const tok = toks.next(`'}' closing joint '${name}'`);
    const key = tok.toUpperCase();
    if (tok === "}") return;
    if (key === "JOINT") parseJoint(toks, skel, index);
    else if (key === "END") parseEndSite(toks, skel, index, at);
    else if (key === "ROOT" || key === "MOTION" || key === "HIERARCHY") toks.fail(`unbalanced braces: '${tok}' inside joint '${name}' (missing '}')`, at);
    else toks.fail(`unexpected '${tok}' in joint '${name}'`, at);
  }
}

function parseChannels(toks: Tokens, name: string): string[] {
  toks.next("CHANNELS");
  const count = toks.number(`channel count of '${name}'`, true);
  if (count < 0) toks.fail(`negative channel count ${count} for joint '${name}'`);
  const out: string[] = [];
  for (let i = 0; i < count; i++) {
    const line = toks.line;
    const ch = toks.next(`channel name of '${name}'`);
    if (!(ch.toLowerCase() in POSITION || ch.toLowerCase() in ROTATION)) toks.fail(`joint '${name}': unknown channel '${ch}' (CHANNELS ${count} lists fewer names?)`, line);
    out.push(ch);
  }
  return out;
}

function parseEndSite(toks: Tokens, skel: Skeleton, joint: number, line: number): void {
  toks.expect("Site");
  if (skel.ends[joint] !== null) toks.fail(`joint '${skel.names[joint]}' has a second End Site`, line);
  toks.expect("{");
  toks.expect("OFFSET");
  skel.ends[joint] = [0, 1, 2].map(() => toks.number("End Site OFFSET value"));
  toks.expect("}");
}

/** The label `word` (any case) followed by a colon, attached or separate. */
function label(toks: Tokens, word: string, shown: string, before: string): void {
  const line = toks.line;
  const tok = toks.next(shown);
  if (tok.replace(/:+$/, "").toUpperCase() !== word) toks.fail(`expected ${shown}, found '${before}${tok}'`, line);
  if (!tok.endsWith(":")) toks.expect(":");
}

function parseMotionHeader(toks: Tokens): [number, number] {
  label(toks, "FRAMES", "'Frames:'", "");
  const numFrames = toks.number("frame count", true);
  if (numFrames < 0) toks.fail(`negative frame count ${numFrames}`);
  toks.expect("Frame");
  label(toks, "TIME", "'Frame Time:'", "Frame ");
  const line = toks.line;
  const frameTime = toks.number("frame time (seconds)");
  if (!(frameTime > 0)) toks.fail(`frame time must be positive, got ${frameTime}`, line);
  return [numFrames, frameTime];
}

function parseFrames(toks: Tokens, numFrames: number, numChannels: number, source: string): Float64Array {
  const [first, nextLine] = toks.rest();
  const rows = [first, ...toks.lines.slice(nextLine).map((l) => l.split(/\s+/).filter(Boolean))];
  const count = rows.reduce((s, r) => s + r.length, 0);
  const data = new Float64Array(count);
  let i = 0;
  rows.forEach((row, k) => {
    for (const t of row) {
      if (NON_FINITE.test(t)) throw new BvhParseError(`${source}:${nextLine + k}: non-finite value '${t}' in frame data`);
      if (!FLOAT.test(t)) throw new BvhParseError(`${source}:${nextLine + k}: non-numeric value '${t}' in frame data`);
      data[i] = Number(t);
      if (!Number.isFinite(data[i++])) throw new BvhParseError(`${source}:${nextLine + k}: non-finite value '${t}' in frame data`);
    }
  });
  if (numChannels === 0) {
    if (count) throw new BvhParseError(`${source}: the skeleton has no channels but the MOTION section has values`);
    return new Float64Array(0);
  }
  if (count === numFrames * numChannels) return data;
  const filled = rows.map((r, k) => [nextLine + k, r.length] as const).filter(([, c]) => c > 0);
  const bad = filled.filter(([, c]) => c !== numChannels);
  if (bad.length && bad.length <= Math.floor(filled.length / 2)) {
    const [ln, c] = bad[0];
    throw new BvhParseError(`${source}:${ln}: frame row has ${c} values, expected ${numChannels} (one per channel)`);
  }
  if (count % numChannels === 0) {
    throw new BvhParseError(`${source}: frame count mismatch: 'Frames: ${numFrames}' declared but ${count / numChannels} frames of ${numChannels} channels found`);
  }
  throw new BvhParseError(`${source}: ${count} frame values is not a whole number of ${numChannels}-channel frames (expected ${numFrames} x ${numChannels} = ${numFrames * numChannels})`);
}

/** Read a BVH file's bytes (UTF-8, Latin-1 tolerated). */
export function decodeBvh(bytes: Uint8Array, source: string): BvhFile {
  let text: string;
  try {
    text = new TextDecoder("utf-8", { fatal: true }).decode(bytes);
  } catch {
    // Latin-1 byte for byte (TextDecoder's "latin1" is windows-1252, which maps 0x80-0x9f elsewhere).
    const parts: string[] = [];
    for (let i = 0; i < bytes.length; i += 8192) parts.push(String.fromCharCode(...bytes.subarray(i, i + 8192)));
    text = parts.join("");
  }
  return parseBvh(text, source);
}
