/**
 * The actnet wire protocol, versions 1 and 2 (docs/PROTOCOL.md; golden vectors in
 * tests/data/protocol). A connection speaks the version of its HELLO's header; version 2's
 * HELLO and WELCOME also declare the body and the observation and action layouts.
 *
 * A WebSocket message is binary and holds one or more frames back to back; a frame is a
 * 12-byte little-endian header — magic "ACTN", version u8, type u8, flags u16 (0), payload
 * length u32 — then the payload:
 *   HELLO / WELCOME  UTF-8 JSON object
 *   STATE / ACTION   session u32, step u32, float32[n]
 *   ERROR            session u32, step u32, code u16, reserved u16, UTF-8 message
 *   RESET            session u32
 */

export const MAGIC = [0x41, 0x43, 0x54, 0x4e]; // "ACTN"
/** The newest version (what this client speaks); every version in VERSIONS is decoded. */
export const VERSION = 2;
export const VERSIONS = [1, 2];
export const HEADER_SIZE = 12;
export const NO_SESSION = 0xffffffff;

export enum FrameType { HELLO = 1, WELCOME = 2, STATE = 3, ACTION = 4, ERROR = 5, RESET = 6 }

export enum ErrorCode {
  BAD_MAGIC = 1, BAD_VERSION = 2, UNKNOWN_TYPE = 3, TRUNCATED = 4, BAD_LENGTH = 5, NON_FINITE = 6,
  TOO_LARGE = 7, NOT_READY = 8, BAD_HELLO = 9, UNAUTHORIZED = 10, BUNDLE_MISMATCH = 11,
  FEATURES_MISMATCH = 12, SESSION_LIMIT = 13, OVERLOADED = 14, TEXT_MESSAGE = 15, INTERNAL = 16,
  HELLO_TIMEOUT = 17, BAD_SESSION = 18, EXPIRED = 19, LAYOUT_MISMATCH = 20,
}

export type Frame =
  | { type: "HELLO" | "WELCOME"; json: Record<string, unknown> }
  | { type: "STATE" | "ACTION"; session: number; step: number; values: Float32Array }
  | { type: "ERROR"; session: number; step: number; code: number; message: string }
  | { type: "RESET"; session: number };

export class ProtocolError extends Error {
  constructor(public code: ErrorCode, message: string) {
    super(`${ErrorCode[code]}: ${message}`);
  }
}

const utf8 = new TextEncoder();
const fromUtf8 = new TextDecoder("utf-8", { fatal: true });

function frame(type: FrameType, payloadLength: number, version: number): { bytes: Uint8Array; view: DataView } {
  const bytes = new Uint8Array(HEADER_SIZE + payloadLength);
  const view = new DataView(bytes.buffer);
  bytes.set(MAGIC, 0);
  view.setUint8(4, version);
  view.setUint8(5, type);
  view.setUint16(6, 0, true);
  view.setUint32(8, payloadLength, true);
  return { bytes, view };
}

/** HELLO / WELCOME: compact JSON (JSON.stringify, key order kept). */
export function encodeJson(type: FrameType.HELLO | FrameType.WELCOME, data: object, version = VERSION): Uint8Array {
  const body = utf8.encode(JSON.stringify(data));
  const { bytes } = frame(type, body.length, version);
  bytes.set(body, HEADER_SIZE);
  return bytes;
}

export const encodeHello = (data: object, version = VERSION) => encodeJson(FrameType.HELLO, data, version);

function vectorFrame(type: FrameType, session: number, step: number, values: ArrayLike<number>, version: number): Uint8Array {
  const { bytes, view } = frame(type, 8 + 4 * values.length, version);
  view.setUint32(12, session, true);
  view.setUint32(16, step, true);
  for (let i = 0; i < values.length; i++) view.setFloat32(20 + 4 * i, values[i], true);
  return bytes;
}

export const encodeState = (session: number, step: number, features: ArrayLike<number>, version = VERSION) => vectorFrame(FrameType.STATE, session, step, features, version);
export const encodeAction = (session: number, step: number, velocities: ArrayLike<number>, version = VERSION) => vectorFrame(FrameType.ACTION, session, step, velocities, version);

export function encodeError(session: number, step: number, code: number, message = "", version = VERSION): Uint8Array {
  const text = utf8.encode(message);
  const { bytes, view } = frame(FrameType.ERROR, 12 + text.length, version);
  view.setUint32(12, session, true);
  view.setUint32(16, step, true);
  view.setUint16(20, code, true);
  view.setUint16(22, 0, true);
  bytes.set(text, 24);
  return bytes;
}

export function encodeReset(session: number, version = VERSION): Uint8Array {
  const { bytes, view } = frame(FrameType.RESET, 4, version);
  view.setUint32(12, session, true);
  return bytes;
}

/** Frames back to back in one message. */
export function concat(frames: Uint8Array[]): Uint8Array {
  const out = new Uint8Array(frames.reduce((n, f) => n + f.length, 0));
  let off = 0;
  for (const f of frames) { out.set(f, off); off += f.length; }
  return out;
}

/** Every frame of one message; throws ProtocolError with the server's codes on bad bytes. */
export function decodeMessage(message: ArrayBuffer | Uint8Array): Frame[] {
  const bytes = message instanceof Uint8Array ? message : new Uint8Array(message);
  const view = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  const out: Frame[] = [];
  if (bytes.length === 0) throw new ProtocolError(ErrorCode.TRUNCATED, "empty message");
  let off = 0;
  while (off < bytes.length) {
    if (bytes.length - off < HEADER_SIZE) throw new ProtocolError(ErrorCode.TRUNCATED, `${bytes.length - off} bytes left, a header has ${HEADER_SIZE}`);
    for (let i = 0; i < 4; i++) if (bytes[off + i] !== MAGIC[i]) throw new ProtocolError(ErrorCode.BAD_MAGIC, `bad magic at offset ${off}`);
    const version = view.getUint8(off + 4), type = view.getUint8(off + 5), flags = view.getUint16(off + 6, true);
    const length = view.getUint32(off + 8, true);
    if (!VERSIONS.includes(version)) throw new ProtocolError(ErrorCode.BAD_VERSION, `protocol version ${version} not supported`);
    if (flags !== 0) throw new ProtocolError(ErrorCode.TRUNCATED, `flags must be 0, got ${flags}`);
    off += HEADER_SIZE;
    if (length > bytes.length - off) throw new ProtocolError(ErrorCode.TRUNCATED, `frame length ${length} runs past the message end`);
    const p = off;
    off += length;
    switch (type) {
      case FrameType.HELLO:
      case FrameType.WELCOME: {
        let json: unknown;
        try { json = JSON.parse(fromUtf8.decode(bytes.subarray(p, p + length))); } catch (e) { throw new ProtocolError(ErrorCode.BAD_HELLO, `not UTF-8 JSON (${e})`); }
        if (typeof json !== "object" || json === null || Array.isArray(json)) throw new ProtocolError(ErrorCode.BAD_HELLO, "must be a JSON object");
        out.push({ type: type === FrameType.HELLO ? "HELLO" : "WELCOME", json: json as Record<string, unknown> });
        break;
      }
      case FrameType.STATE:
      case FrameType.ACTION: {
        if (length < 8 || (length - 8) % 4) throw new ProtocolError(ErrorCode.BAD_LENGTH, `payload of ${length} bytes is not 8 + 4·n`);
        const values = new Float32Array((length - 8) / 4);
        for (let i = 0; i < values.length; i++) values[i] = view.getFloat32(p + 8 + 4 * i, true);
        out.push({ type: type === FrameType.STATE ? "STATE" : "ACTION", session: view.getUint32(p, true), step: view.getUint32(p + 4, true), values });
        break;
      }
      case FrameType.ERROR: {
        if (length < 12) throw new ProtocolError(ErrorCode.BAD_LENGTH, `ERROR payload of ${length} bytes`);
        out.push({ type: "ERROR", session: view.getUint32(p, true), step: view.getUint32(p + 4, true), code: view.getUint16(p + 8, true),
          message: new TextDecoder().decode(bytes.subarray(p + 12, p + length)) });
        break;
      }
      case FrameType.RESET:
        if (length !== 4) throw new ProtocolError(ErrorCode.BAD_LENGTH, `RESET payload must be 4 bytes`);
        out.push({ type: "RESET", session: view.getUint32(p, true) });
        break;
      default:
        throw new ProtocolError(ErrorCode.UNKNOWN_TYPE, `unknown frame type ${type}`);
    }
  }
  return out;
}

/** A row's layout (protocol 2): what each value of a STATE or an ACTION is. */
export interface Layout { name: string; dtype: "float32"; shape: number[]; columns: string[]; [field: string]: unknown }

export interface Welcome {
  protocol: number; bundle: { name: string; sha256: string; kind: string }; features: Record<string, unknown> | null; frame: "world" | "unity";
  bones: string[]; dt: number; seq_length: number; num_features: number; num_outputs: number;
  /** Protocol 2: the body the bundle drives (kind "free" or "jointed") and its layouts. */
  body?: { kind: string; [field: string]: unknown }; observation?: Layout; action?: Layout;
}

/** `body`, `observation` and `action` (protocol 2): what the client expects; another is LAYOUT_MISMATCH. */
export interface ClientOptions {
  frame?: "world" | "unity"; bundle?: string; features?: string | object; token?: string; timeoutMs?: number;
  protocol?: number; body?: string | object; observation?: string[] | object; action?: string[] | object;
}

type WebSocketLike = {
  binaryType: string; readyState: number; send(data: Uint8Array): void; close(code?: number, reason?: string): void;
  onopen: ((ev: unknown) => void) | null; onmessage: ((ev: { data: unknown }) => void) | null;
  onclose: ((ev: { code: number; reason: string }) => void) | null; onerror: ((ev: unknown) => void) | null;
};

/**
 * Browser client: `const c = await ActnetClient.connect("ws://127.0.0.1:8770")`, then
 * `c.send([{ session, step, features }])`; ACTION and ERROR frames go to `onAction` / `onError`.
 * `WebSocketImpl` defaults to the global WebSocket (the browser's).
 */
export class ActnetClient {
  onAction: (session: number, step: number, velocities: Float32Array) => void = () => {};
  onError: (session: number, step: number, code: number, message: string) => void = () => {};
  onClose: (code: number, reason: string) => void = () => {};

  private constructor(private ws: WebSocketLike, readonly welcome: Welcome, readonly version: number) {
    ws.onmessage = (ev) => {
      for (const f of decodeMessage(new Uint8Array(ev.data as ArrayBuffer))) {
        if (f.type === "ACTION") this.onAction(f.session, f.step, f.values);
        else if (f.type === "ERROR") this.onError(f.session, f.step, f.code, f.message);
      }
    };
    ws.onclose = (ev) => this.onClose(ev.code, ev.reason);
  }

  static connect(url: string, options: ClientOptions = {}, WebSocketImpl?: new (url: string) => WebSocketLike): Promise<ActnetClient> {
    const version = options.protocol ?? VERSION;
    if (!VERSIONS.includes(version)) return Promise.reject(new Error(`protocol ${version} not supported (${VERSIONS.join(", ")})`));
    const layouts = (["body", "observation", "action"] as const).filter((key) => options[key] !== undefined);
    if (version < 2 && layouts.length) return Promise.reject(new Error(`${layouts.join(", ")}: not part of protocol ${version}`));
    const hello: Record<string, unknown> = { protocol: version, frame: options.frame ?? "world" };
    for (const key of ["bundle", "features", "token", ...layouts] as const) if (options[key] !== undefined) hello[key] = options[key];
    const Impl = WebSocketImpl ?? (globalThis as unknown as { WebSocket: new (url: string) => WebSocketLike }).WebSocket;
    const ws = new Impl(url);
    ws.binaryType = "arraybuffer";
    return new Promise((resolve, reject) => {
      const timer = setTimeout(() => { ws.close(); reject(new Error("no WELCOME in time")); }, options.timeoutMs ?? 5000);
      ws.onopen = () => ws.send(encodeHello(hello, version));
      ws.onerror = () => { clearTimeout(timer); reject(new Error(`cannot connect to ${url}`)); };
      ws.onclose = (ev) => { clearTimeout(timer); reject(new Error(`closed before WELCOME (${ev.code} ${ev.reason})`)); };
      ws.onmessage = (ev) => {
        clearTimeout(timer);
        try {
          const [first] = decodeMessage(new Uint8Array(ev.data as ArrayBuffer));
          if (first.type === "WELCOME") resolve(new ActnetClient(ws, first.json as unknown as Welcome, version));
          else if (first.type === "ERROR") reject(new ProtocolError(first.code, first.message));
          else reject(new Error(`expected WELCOME, got ${first.type}`));
        } catch (e) { reject(e); }
      };
    });
  }

  /** One message with a STATE per avatar. */
  send(states: { session: number; step: number; features: ArrayLike<number> }[]): void {
    this.ws.send(concat(states.map((s) => encodeState(s.session, s.step, s.features, this.version))));
  }

  reset(session: number): void { this.ws.send(encodeReset(session, this.version)); }
  close(): void { this.ws.close(1000, "bye"); }
}
