/**
 * Decoder of actnet rollout files (docs/ROLLOUT.md), for the browser and for node.
 *
 * Layout (little-endian): bytes 0..7 magic "ACTROLL\0", 8..11 uint32 version (1),
 * 12..15 uint32 header length H, then H bytes of UTF-8 JSON (space padded so that 16 + H is
 * a multiple of 8), then `num_frames` fixed-size float32 frames, each the header's `fields`
 * in order. Fields are looked up by name, so files with extra (future) fields decode too.
 *
 * {@link RolloutDecoder} decodes incrementally from chunks of any size (a streamed HTTP
 * body, a live feed); {@link decodeRollout} decodes a whole buffer. Errors are
 * {@link RolloutError}s whose messages say what is wrong, in the words of the Python reader.
 */

export const MAGIC = new Uint8Array([0x41, 0x43, 0x54, 0x52, 0x4f, 0x4c, 0x4c, 0x00]);
export const VERSION = 1;
export const PREFIX_BYTES = 16;

/** Fields the viewer needs to draw both avatars. */
export const POSE_FIELDS = ["groundtruth_pos", "groundtruth_quat", "follower_pos", "follower_quat"] as const;

export interface FieldSpec {
  name: string;
  shape: number[];
  unit?: string;
}

export interface RigInfo {
  offsets: number[][];
  segment_ends: number[][];
  radii: number[];
  masses: number[];
  height: number;
  bones?: string[];
  parents?: number[];
}

export interface RolloutHeader {
  format?: string;
  version: number;
  dt: number;
  num_frames: number;
  bones: string[];
  parents: number[];
  rig: RigInfo;
  clip?: string;
  controller?: string;
  latency_steps?: number;
  break_threshold_m?: number;
  summary?: Record<string, unknown>;
  fields: FieldSpec[];
  dome?: { box_size?: number; [key: string]: unknown };
  /** "jointed" for the articulated body on a floor (default: the free body). */
  body?: string;
  /** Jointed body: each joint DOF's torque limit, N m (as the `torque` field). */
  torque_limit?: number[];
  /** Jointed body: its weight, N. */
  weight_n?: number;
  /** Jointed body: the foot boxes in their bone frames, m. */
  feet?: Record<string, { centre: number[]; half: number[] }>;
  [key: string]: unknown;
}

/** A rollout that cannot be read; the message names the source and what is wrong. */
export class RolloutError extends Error {
  constructor(message: string) {
    super(message);
    this.name = "RolloutError";
  }
}

export interface FieldLayout {
  name: string;
  shape: number[];
  /** Number of float32 values of the field in one frame. */
  size: number;
  /** Offset of the field in a frame, in float32 values. */
  offset: number;
}

/** Where each field sits in a frame. */
export class FrameLayout {
  readonly fields: ReadonlyMap<string, FieldLayout>;
  readonly floatsPerFrame: number;
  readonly bytesPerFrame: number;

  constructor(fields: FieldSpec[]) {
    const map = new Map<string, FieldLayout>();
    let offset = 0;
    for (const f of fields) {
      const size = f.shape.reduce((a, b) => a * b, 1);
      map.set(f.name, { name: f.name, shape: f.shape.slice(), size, offset });
      offset += size;
    }
    this.fields = map;
    this.floatsPerFrame = offset;
    this.bytesPerFrame = 4 * offset;
  }

  has(name: string): boolean {
    return this.fields.has(name);
  }

  get(name: string): FieldLayout {
    const f = this.fields.get(name);
    if (!f) throw new RolloutError(`the rollout has no field "${name}" (fields: ${[...this.fields.keys()].join(", ")})`);
    return f;
  }
}

const LITTLE_ENDIAN = new Uint8Array(new Uint32Array([1]).buffer)[0] === 1;

export function isNumberArray(v: unknown, length?: number): v is number[] {
  return Array.isArray(v) && (length === undefined || v.length === length) && v.every((x) => typeof x === "number" && Number.isFinite(x));
}

/** Parse the 16-byte prefix; returns the header length H. */
export function parsePrefix(bytes: Uint8Array, source: string, totalSize?: number): number {
  if (bytes.length < PREFIX_BYTES) {
    throw new RolloutError(`${source}: too short to be a rollout file (${totalSize ?? bytes.length} bytes)`);
  }
  for (let i = 0; i < MAGIC.length; i++) {
    if (bytes[i] !== MAGIC[i]) {
      const shown = Array.from(bytes.subarray(0, 8), (b) => (b >= 32 && b < 127 ? String.fromCharCode(b) : `\\x${b.toString(16).padStart(2, "0")}`)).join("");
      throw new RolloutError(`${source}: not a rollout file (magic "${shown}", expected "ACTROLL\\x00")`);
    }
  }
  const view = new DataView(bytes.buffer, bytes.byteOffset, PREFIX_BYTES);
  const version = view.getUint32(8, true);
  if (version !== VERSION) {
    throw new RolloutError(`${source}: rollout format version ${version} is not supported (this viewer reads ${VERSION})`);
  }
  const headerLength = view.getUint32(12, true);
  if (totalSize !== undefined && PREFIX_BYTES + headerLength > totalSize) {
    throw new RolloutError(`${source}: header length ${headerLength} runs past the end of the file (${totalSize} bytes)`);
  }
  return headerLength;
}

/** Parse and check the JSON header (the bytes after the prefix). */
export function parseHeader(bytes: Uint8Array, source: string): RolloutHeader {
  let header: unknown;
  try {
    header = JSON.parse(new TextDecoder("utf-8", { fatal: true }).decode(bytes));
  } catch (exc) {
    throw new RolloutError(`${source}: corrupt header: ${(exc as Error).message}`);
  }
  return checkHeader(header, source);
}

/** Check that a parsed header has what a reader needs; returns it typed. */
export function checkHeader(header: unknown, source: string): RolloutHeader {
  const bad = (what: string): never => {
    throw new RolloutError(`${source}: corrupt header: ${what}`);
  };
  if (typeof header !== "object" || header === null || Array.isArray(header)) bad("not a JSON object");
  const h = header as Record<string, unknown>;
  if (typeof h.dt !== "number" || !(h.dt > 0)) bad(`"dt" must be a positive number, got ${JSON.stringify(h.dt)}`);
  if (typeof h.num_frames !== "number" || !Number.isInteger(h.num_frames) || h.num_frames < 0) {
    bad(`"num_frames" must be a non-negative integer, got ${JSON.stringify(h.num_frames)}`);
  }
  if (!Array.isArray(h.fields) || h.fields.length === 0) bad(`"fields" must be a non-empty list`);
  const names = new Set<string>();
  for (const f of h.fields as unknown[]) {
    const field = f as Record<string, unknown>;
    if (typeof field !== "object" || field === null || typeof field.name !== "string" || !Array.isArray(field.shape)) {
      bad(`each field needs a "name" and a "shape", got ${JSON.stringify(f)}`);
    }
    if (!(field.shape as unknown[]).every((n) => typeof n === "number" && Number.isInteger(n) && n >= 0)) {
      bad(`field "${field.name}" has an invalid shape ${JSON.stringify(field.shape)}`);
    }
    if (names.has(field.name as string)) bad(`field "${field.name}" appears twice`);
    names.add(field.name as string);
  }
  const rig = h.rig as Record<string, unknown> | undefined;
  if (typeof rig !== "object" || rig === null) bad(`"rig" is missing`);
  const nb = Array.isArray(h.bones) ? h.bones.length : 16;
  const ends = (rig as Record<string, unknown>).segment_ends;
  if (!Array.isArray(ends) || ends.length !== nb || !ends.every((e) => isNumberArray(e, 3))) bad(`"rig.segment_ends" must be ${nb}x3 numbers`);
  if (!isNumberArray((rig as Record<string, unknown>).radii, nb)) bad(`"rig.radii" must be ${nb} numbers`);
  return h as unknown as RolloutHeader;
}

/** Per-frame error series derived from the frames (for plots). */
export interface Series {
  /** Largest per-bone position error of the frame (m), or NaN without a `pos_err` field. */
  maxPosErr: Float32Array;
  /** Largest joint gap of the frame (m), or NaN without a `gap` field. */
  maxGap: Float32Array;
  /** Jointed body: the largest |torque| / limit over the joint DOFs (0..1), else NaN. */
  torqueUse: Float32Array;
  /** Jointed body: |assist force| / body weight, else NaN. */
  assistRatio: Float32Array;
}

const SERIES = ["maxPosErr", "maxGap", "torqueUse", "assistRatio"] as const;

function newSeries(capacity: number, old?: Series): Series {
  const out = {} as Series;
  for (const k of SERIES) {
    out[k] = new Float32Array(capacity);
    if (old) out[k].set(old[k]);
  }
  return out;
}

/**
 * Decoded frames, growing as chunks arrive. `data` holds `count` complete frames of
 * `layout.floatsPerFrame` float32 values each (capacity may be larger).
 */
export class Rollout {
  readonly header: RolloutHeader;
  readonly layout: FrameLayout;
  readonly source: string;
  /** Complete frames decoded so far. */
  count = 0;
  data: Float32Array;
  series: Series;
  /** Set when every frame the header announces has arrived (or a live run ended). */
  complete = false;
  private bytes: Uint8Array;
  private bytesFilled = 0;
  private readonly growable: boolean;
  private readonly posErr?: FieldLayout;
  private readonly gap?: FieldLayout;
  private readonly torque?: { field: FieldLayout; limits: number[] };
  private readonly assist?: { field: FieldLayout; weight: number };

  constructor(header: RolloutHeader, source: string, options: { growable?: boolean; capacity?: number } = {}) {
    this.header = header;
    this.source = source;
    this.layout = new FrameLayout(header.fields);
    this.growable = options.growable ?? false;
    const capacity = Math.max(options.capacity ?? header.num_frames, this.growable ? 64 : 0);
    this.data = new Float32Array(capacity * this.layout.floatsPerFrame);
    this.bytes = new Uint8Array(this.data.buffer);
    this.series = newSeries(capacity);
    this.posErr = this.layout.fields.get("pos_err");
    this.gap = this.layout.fields.get("gap");
    const limits = header.torque_limit;
    const torque = this.layout.fields.get("torque");
    if (torque && Array.isArray(limits) && limits.length === torque.size) this.torque = { field: torque, limits };
    const assist = this.layout.fields.get("assist");
    if (assist && assist.size === 6 && typeof header.weight_n === "number" && header.weight_n > 0) this.assist = { field: assist, weight: header.weight_n };
    if (!this.growable && header.num_frames === 0) this.complete = true;
  }

  get dt(): number {
    return this.header.dt;
  }

  /** Frames announced by the header (for a live run: expected so far). */
  get numFrames(): number {
    return Math.max(this.header.num_frames, this.count);
  }

  /** Bytes of frame data received so far (complete frames and a partial one). */
  get frameBytes(): number {
    return this.bytesFilled;
  }

  get capacity(): number {
    return this.series.maxGap.length;
  }

  get breakThreshold(): number {
    return typeof this.header.break_threshold_m === "number" ? this.header.break_threshold_m : 0.05;
  }

  /** Append raw frame bytes (any length; a partial frame completes with the next call).
   * Returns the number of frames that became complete. */
  appendBytes(chunk: Uint8Array): number {
    const need = this.bytesFilled + chunk.length;
    if (need > this.bytes.length) {
      if (!this.growable) {
        const expected = this.header.num_frames * this.layout.bytesPerFrame;
        throw new RolloutError(
          `${this.source}: more frame data than the header announces (${need} bytes or more, expected ${expected} for ` +
            `${this.header.num_frames} frames of ${this.layout.bytesPerFrame} bytes; truncated or corrupt)`,
        );
      }
      this.grow(Math.ceil(need / this.layout.bytesPerFrame));
    }
    this.bytes.set(chunk, this.bytesFilled);
    this.bytesFilled = need;
    const before = this.count;
    const after = Math.floor(this.bytesFilled / this.layout.bytesPerFrame);
    if (!LITTLE_ENDIAN) this.swapFrames(before, after);
    this.count = after;
    this.updateSeries(before, after);
    if (!this.growable && this.count === this.header.num_frames) this.complete = true;
    return after - before;
  }

  /** The values of field `name` in frame `frame` (a view, no copy). */
  field(name: string, frame: number): Float32Array {
    const f = this.layout.get(name);
    const start = frame * this.layout.floatsPerFrame + f.offset;
    return this.data.subarray(start, start + f.size);
  }

  /** Offset of field `name` of frame `frame` in {@link data}. */
  offset(name: string, frame: number): number {
    return frame * this.layout.floatsPerFrame + this.layout.get(name).offset;
  }

  /** Time of frame `frame`, s (the `time` field when present). */
  time(frame: number): number {
    return this.layout.has("time") && frame < this.count ? this.field("time", frame)[0] : frame * this.dt;
  }

  /** Whether the body counts as broken at `frame` (a joint gap above the threshold). */
  broken(frame: number): boolean {
    return this.series.maxGap[frame] > this.breakThreshold;
  }

  private grow(frames: number): void {
    const capacity = Math.max(frames, 2 * this.capacity);
    const data = new Float32Array(capacity * this.layout.floatsPerFrame);
    data.set(this.data);
    this.data = data;
    this.bytes = new Uint8Array(data.buffer);
    this.series = newSeries(capacity, this.series);
  }

  private swapFrames(from: number, to: number): void {
    const view = new DataView(this.data.buffer);
    for (let i = from * this.layout.floatsPerFrame; i < to * this.layout.floatsPerFrame; i++) {
      this.data[i] = view.getFloat32(4 * i, true);
    }
  }

  private updateSeries(from: number, to: number): void {
    const fpf = this.layout.floatsPerFrame;
    const d = this.data;
    const maxOf = (f: FieldLayout | undefined, out: Float32Array) => {
      for (let i = from; i < to; i++) {
        if (!f) {
          out[i] = NaN;
          continue;
        }
        let m = -Infinity;
        const s = i * fpf + f.offset;
        for (let k = s; k < s + f.size; k++) if (d[k] > m) m = d[k];
        out[i] = f.size ? m : NaN;
      }
    };
    maxOf(this.posErr, this.series.maxPosErr);
    maxOf(this.gap, this.series.maxGap);
    const { torqueUse, assistRatio } = this.series;
    for (let i = from; i < to; i++) {
      torqueUse[i] = NaN;
      assistRatio[i] = NaN;
      if (this.torque) {
        const s = i * fpf + this.torque.field.offset;
        let m = 0;
        this.torque.limits.forEach((limit, k) => (m = Math.max(m, Math.abs(d[s + k]) / limit)));
        torqueUse[i] = m;
      }
      if (this.assist) {
        const s = i * fpf + this.assist.field.offset;
        assistRatio[i] = Math.hypot(d[s], d[s + 1], d[s + 2]) / this.assist.weight;
      }
    }
  }

  /** Whether this is a run of the jointed body (a floor, torques and an assist). */
  get jointed(): boolean {
    return this.header.body === "jointed";
  }
}

/**
 * Incremental decoder: `push` chunks as they arrive, `finish` at the end of the data.
 * `rollout` is available (with the frames so far) as soon as the header is in.
 */
export class RolloutDecoder {
  readonly source: string;
  /** Total file size when known (HTTP Content-Length); checked as early as possible. */
  readonly totalSize?: number;
  rollout: Rollout | null = null;
  private pending = new Uint8Array(0);
  private received = 0;

  constructor(source: string, totalSize?: number) {
    this.source = source;
    this.totalSize = totalSize;
  }

  /** Bytes received so far. */
  get bytesReceived(): number {
    return this.received;
  }

  /** Feed the next chunk. Returns the number of frames that became complete. */
  push(chunk: Uint8Array): number {
    this.received += chunk.length;
    if (this.rollout) return this.rollout.appendBytes(chunk);
    const merged = new Uint8Array(this.pending.length + chunk.length);
    merged.set(this.pending);
    merged.set(chunk, this.pending.length);
    this.pending = merged;
    if (merged.length < PREFIX_BYTES) return 0;
    const headerLength = parsePrefix(merged, this.source, this.totalSize);
    if (merged.length < PREFIX_BYTES + headerLength) return 0;
    const header = parseHeader(merged.subarray(PREFIX_BYTES, PREFIX_BYTES + headerLength), this.source);
    const rollout = new Rollout(header, this.source);
    if (this.totalSize !== undefined) checkSize(rollout, PREFIX_BYTES + headerLength, this.totalSize);
    this.rollout = rollout;
    this.pending = new Uint8Array(0);
    return rollout.appendBytes(merged.subarray(PREFIX_BYTES + headerLength));
  }

  /** The data ended: returns the rollout, or throws if it is truncated. */
  finish(): Rollout {
    if (!this.rollout) {
      if (this.pending.length >= PREFIX_BYTES) {
        const headerLength = parsePrefix(this.pending, this.source, this.received);
        throw new RolloutError(`${this.source}: header length ${headerLength} runs past the end of the file (${this.received} bytes)`);
      }
      throw new RolloutError(`${this.source}: too short to be a rollout file (${this.received} bytes)`);
    }
    const r = this.rollout;
    checkSize(r, this.received - r.frameBytes, this.received);
    return r;
  }
}

function checkSize(r: Rollout, dataOffset: number, size: number): void {
  const expected = dataOffset + r.layout.bytesPerFrame * r.header.num_frames;
  if (size !== expected) {
    throw new RolloutError(
      `${r.source}: ${size} bytes, expected ${expected} for ${r.header.num_frames} frames of ${r.layout.bytesPerFrame} bytes (truncated or corrupt)`,
    );
  }
}

/** Decode a whole rollout file held in memory. */
export function decodeRollout(buffer: ArrayBuffer | Uint8Array, source = "rollout"): Rollout {
  const bytes = buffer instanceof Uint8Array ? buffer : new Uint8Array(buffer);
  const decoder = new RolloutDecoder(source, bytes.length);
  decoder.push(bytes);
  return decoder.finish();
}

/** Check that the rollout has the fields the viewer draws. */
export function requirePoseFields(r: Rollout): void {
  const missing = POSE_FIELDS.filter((n) => !r.layout.has(n));
  if (missing.length) {
    throw new RolloutError(`${r.source}: the rollout has no ${missing.join(", ")} field${missing.length > 1 ? "s" : ""}, so there is nothing to draw`);
  }
  const nb = r.header.rig.segment_ends.length;
  for (const [name, width] of [["groundtruth_pos", 3], ["groundtruth_quat", 4], ["follower_pos", 3], ["follower_quat", 4]] as const) {
    const f = r.layout.get(name);
    if (f.size !== nb * width) throw new RolloutError(`${r.source}: field "${name}" has shape [${f.shape}], expected [${nb}, ${width}]`);
  }
}

/** A live rollout: a header announced by the producer, frames appended as they are made. */
export function liveRollout(header: unknown, source: string): Rollout {
  return new Rollout(checkHeader(header, source), source, { growable: true, capacity: Math.max(1, (header as RolloutHeader).num_frames) });
}

/** Decode standard base64 to bytes (browser and node). */
export function base64ToBytes(text: string): Uint8Array {
  const bin = atob(text);
  const out = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
  return out;
}
