import assert from "node:assert/strict";
import { readFileSync } from "node:fs";
import { describe, it } from "node:test";
import { ActnetClient, concat, decodeMessage, encodeAction, encodeError, encodeHello, encodeJson, encodeReset, encodeState, ErrorCode, FrameType, ProtocolError, VERSION, VERSIONS } from "../src/protocol";
import { DATA } from "./vectors";

const DIR = DATA + "protocol/";
const manifest = JSON.parse(readFileSync(DIR + "vectors.json", "utf8"));
const bytesOf = (file: string) => new Uint8Array(readFileSync(DIR + file));

type Expected = { type: string; session?: number; step?: number; values?: number[]; code?: number; message?: string; json?: object };

function encode(f: Expected, v: number): Uint8Array {
  switch (f.type) {
    case "HELLO": return encodeHello(f.json!, v);
    case "WELCOME": return encodeJson(FrameType.WELCOME, f.json!, v);
    case "STATE": return encodeState(f.session!, f.step!, f.values!, v);
    case "ACTION": return encodeAction(f.session!, f.step!, f.values!, v);
    case "ERROR": return encodeError(f.session!, f.step!, f.code!, f.message, v);
    case "RESET": return encodeReset(f.session!, v);
  }
  throw new Error(f.type);
}

describe("protocol golden vectors (tests/data/protocol)", () => {
  it("has the same types and codes as the Python implementation", () => {
    assert.equal(manifest.version, VERSION);
    assert.deepEqual(manifest.versions, VERSIONS);
    for (const [name, value] of Object.entries(manifest.types)) assert.equal((FrameType as any)[name], value, name);
    for (const [name, value] of Object.entries(manifest.error_codes)) assert.equal((ErrorCode as any)[name], value, name);
  });

  for (const [name, entry] of Object.entries<any>(manifest.good)) {
    it(`encodes ${name} to the same bytes`, () => {
      const got = concat((entry.frames as Expected[]).map((f) => encode(f, entry.version)));
      assert.deepEqual(Array.from(got), Array.from(bytesOf(entry.file)));
    });
    it(`decodes ${name}`, () => {
      const frames = decodeMessage(bytesOf(entry.file));
      assert.equal(frames.length, entry.frames.length);
      frames.forEach((f, i) => {
        const want = entry.frames[i];
        const got: any = { ...f };
        if ("values" in f) got.values = Array.from(f.values);
        assert.deepEqual(got, want);
      });
    });
  }

  for (const [name, entry] of Object.entries<any>(manifest.bad)) {
    it(`rejects ${name} with ${entry.name}`, () => {
      assert.throws(() => decodeMessage(bytesOf(entry.file)), (e: unknown) => e instanceof ProtocolError && e.code === entry.code);
    });
  }

  it("decodes from an ArrayBuffer slice (WebSocket messages)", () => {
    const data = bytesOf(manifest.good.action.file);
    const buf = data.buffer.slice(data.byteOffset, data.byteOffset + data.byteLength);
    const [f] = decodeMessage(buf as ArrayBuffer);
    assert.equal(f.type, "ACTION");
  });
});

describe("ActnetClient.connect refuses what it cannot ask for, before opening a socket", () => {
  const opened: string[] = [];
  class Recorder {
    binaryType = ""; readyState = 0; onopen = null; onmessage = null; onclose = null; onerror = null;
    constructor(url: string) { opened.push(url); }
    send() {}
    close() {}
  }
  it("an unknown protocol version", async () => {
    await assert.rejects(ActnetClient.connect("ws://127.0.0.1:1", { protocol: 3 }, Recorder as any), /protocol 3 not supported/);
    assert.deepEqual(opened, []);
  });
  it("layouts under protocol 1", async () => {
    await assert.rejects(ActnetClient.connect("ws://127.0.0.1:1", { protocol: 1, body: "jointed" }, Recorder as any), /body: not part of protocol 1/);
    assert.deepEqual(opened, []);
  });
});
