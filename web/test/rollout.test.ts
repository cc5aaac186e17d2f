import assert from "node:assert/strict";
import { describe, it } from "node:test";
import {
  FrameLayout, RolloutDecoder, RolloutError, base64ToBytes, decodeRollout, liveRollout, parseHeader, requirePoseFields,
} from "../src/rollout";
import { bytesOf, corrupt, expected } from "./vectors";

function assertFloat32Equal(actual: ArrayLike<number>, want: number[], what: string) {
  assert.equal(actual.length, want.length, `${what}: length`);
  for (let i = 0; i < want.length; i++) {
    // The JSON holds the float32 values exactly (as doubles).
    assert.equal(actual[i], Math.fround(want[i]), `${what}[${i}]`);
    assert.equal(actual[i], want[i], `${what}[${i}] (exact)`);
  }
}

for (const [name, exp] of Object.entries(expected.files)) {
  describe(`decoding ${name} (bytes written by the Python writer)`, () => {
    const raw = bytesOf(name);

    it("reads the header and the layout", () => {
      const r = decodeRollout(raw, name);
      assert.equal(raw.length, exp.size);
      assert.equal(r.count, exp.num_frames);
      assert.equal(r.header.num_frames, exp.num_frames);
      assert.equal(r.dt, exp.dt);
      assert.equal(r.layout.floatsPerFrame, exp.floats_per_frame);
      assert.deepEqual(r.header.fields.map((f) => f.name), exp.fields);
      assert.equal(r.header.clip, exp.header.clip);
      assert.equal(r.header.controller, exp.header.controller);
      assert.equal(r.header.latency_steps, exp.header.latency_steps);
      assert.equal(r.breakThreshold, exp.header.break_threshold_m);
      assert.deepEqual(r.header.bones, exp.header.bones);
      assert.deepEqual(r.header.rig.segment_ends, exp.segment_ends);
      assert.equal(r.complete, true);
      requirePoseFields(r);
    });

    it("decodes every sampled frame exactly, fields looked up by name", () => {
      const r = decodeRollout(raw, name);
      for (const [frame, fields] of Object.entries(exp.frames)) {
        for (const [field, values] of Object.entries(fields)) assertFloat32Equal(r.field(field, Number(frame)), values, `${name} frame ${frame} ${field}`);
      }
      assert.equal(r.time(exp.num_frames - 1), Math.fround(exp.frames[String(exp.num_frames - 1)].time[0]));
    });

    it("derives the per-frame error series and the broken frames", () => {
      const r = decodeRollout(raw, name);
      assertFloat32Equal(r.series.maxPosErr.subarray(0, r.count), exp.max_pos_err, "maxPosErr");
      assertFloat32Equal(r.series.maxGap.subarray(0, r.count), exp.max_gap, "maxGap");
      for (let i = 0; i < r.count; i++) assert.equal(r.broken(i), exp.max_gap[i] > exp.header.break_threshold_m, `broken(${i})`);
      assert.ok([...Array(r.count).keys()].some((i) => r.broken(i)), "the vector has a broken frame");
    });

    for (const chunk of [1, 7, 16, 333, 1092, 4096]) {
      it(`decodes the same frames from chunks of ${chunk} bytes`, () => {
        const whole = decodeRollout(raw, name);
        const d = new RolloutDecoder(name);
        let frames = 0;
        let seenHeaderAt = -1;
        for (let at = 0; at < raw.length; at += chunk) {
          frames += d.push(raw.subarray(at, Math.min(raw.length, at + chunk)));
          if (d.rollout && seenHeaderAt < 0) seenHeaderAt = at;
          if (d.rollout) assert.ok(d.rollout.count <= whole.count);
        }
        const r = d.finish();
        assert.equal(frames, whole.count);
        assert.ok(seenHeaderAt >= 0 && seenHeaderAt < raw.length - (chunk >= raw.length ? 0 : whole.layout.bytesPerFrame), "frames become available before the end");
        assert.deepEqual(Array.from(r.data.subarray(0, r.count * r.layout.floatsPerFrame)), Array.from(whole.data.subarray(0, whole.count * whole.layout.floatsPerFrame)));
      });
    }

    it("reports frames as soon as they are complete (streaming)", () => {
      const d = new RolloutDecoder(name, raw.length);
      const headerEnd = raw.length - exp.num_frames * exp.floats_per_frame * 4;
      d.push(raw.subarray(0, headerEnd + 4 * exp.floats_per_frame + 10)); // header + 1 frame + a bit
      assert.equal(d.rollout?.count, 1);
      assert.equal(d.rollout?.complete, false);
      d.push(raw.subarray(headerEnd + 4 * exp.floats_per_frame + 10));
      assert.equal(d.finish().count, exp.num_frames);
    });
  });
}

describe("corrupt and truncated files give readable errors", () => {
  const raw = bytesOf("tiny.rollout");
  for (const c of expected.corruptions) {
    it(`${c.name}: "${c.phrase}" (whole buffer)`, () => {
      assert.throws(() => decodeRollout(corrupt(raw, c.recipe), "bad.rollout"), (e: unknown) => {
        assert.ok(e instanceof RolloutError, String(e));
        assert.match(e.message, /^bad\.rollout: /);
        assert.ok(e.message.includes(c.phrase), `${e.message} should contain "${c.phrase}"`);
        return true;
      });
    });
    it(`${c.name}: "${c.phrase}" (streamed, size unknown)`, () => {
      const bytes = corrupt(raw, c.recipe);
      const d = new RolloutDecoder("bad.rollout");
      assert.throws(
        () => {
          for (let at = 0; at < bytes.length; at += 1000) d.push(bytes.subarray(at, at + 1000));
          d.finish();
        },
        (e: unknown) => e instanceof RolloutError && /^bad\.rollout: /.test(e.message),
      );
    });
  }

  it("an empty body", () => {
    assert.throws(() => new RolloutDecoder("empty").finish(), /empty: too short to be a rollout file \(0 bytes\)/);
  });

  it("a header without the pose fields cannot be drawn", () => {
    const r = decodeRollout(raw, "x");
    const header = { ...r.header, num_frames: 0, fields: r.header.fields.filter((f) => f.name !== "follower_quat") };
    const text = new TextEncoder().encode(JSON.stringify(header));
    assert.throws(() => requirePoseFields(liveRollout(JSON.parse(new TextDecoder().decode(text)), "y")), /no follower_quat field/);
  });

  it("a header whose fields are not a list", () => {
    assert.throws(() => parseHeader(new TextEncoder().encode('{"dt":0.02,"num_frames":1,"fields":3}'), "h"), /h: corrupt header: "fields"/);
  });
});

describe("live rollouts", () => {
  it("grow past the announced length, frame by frame", () => {
    const r0 = decodeRollout(bytesOf("tiny.rollout"), "tiny");
    const live = liveRollout({ ...r0.header, num_frames: 2 }, "live");
    const bpf = r0.layout.bytesPerFrame;
    const bytes = new Uint8Array(r0.data.buffer, 0, r0.count * bpf);
    for (let i = 0; i < r0.count; i++) assert.equal(live.appendBytes(bytes.subarray(i * bpf, (i + 1) * bpf)), 1);
    assert.equal(live.count, r0.count);
    assert.equal(live.complete, false);
    assert.deepEqual(Array.from(live.field("follower_pos", r0.count - 1)), Array.from(r0.field("follower_pos", r0.count - 1)));
    assert.deepEqual(Array.from(live.series.maxGap.subarray(0, live.count)), Array.from(r0.series.maxGap.subarray(0, r0.count)));
  });

  it("decode base64 frames", () => {
    assert.deepEqual(Array.from(base64ToBytes("AAECAwQ=")), [0, 1, 2, 3, 4]);
  });
});

describe("FrameLayout", () => {
  it("computes offsets from shapes", () => {
    const l = new FrameLayout([
      { name: "time", shape: [] },
      { name: "p", shape: [16, 3] },
      { name: "g", shape: [15] },
    ]);
    assert.equal(l.floatsPerFrame, 1 + 48 + 15);
    assert.equal(l.get("g").offset, 49);
    assert.throws(() => l.get("nope"), /no field "nope"/);
  });
});
