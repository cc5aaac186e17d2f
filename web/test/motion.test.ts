/** The page's BVH reading (src/motion/): parsing, forward kinematics and what retargeting
 * detects. Its numbers against Python's, clip by clip, are checked in headless Chromium
 * (tests/test_site_browser.py). */
import assert from "node:assert/strict";
import { readFileSync } from "node:fs";
import { describe, it } from "node:test";
import { fileURLToPath } from "node:url";
import { BvhParseError, decodeBvh, parseBvh } from "../src/motion/bvh";
import { retargetBvh } from "../src/motion/retarget";
import { prepareClip } from "../src/motion/prepare";

const CLIPS = fileURLToPath(new URL("../../../src/actnet/data/clips/", import.meta.url));

const TWO_JOINTS = `HIERARCHY
ROOT Hips { OFFSET 1 2 3 CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Spine { OFFSET 0 10 0 CHANNELS 3 Zrotation Xrotation Yrotation End Site { OFFSET 0 5 0 } } }
MOTION
Frames: 2
Frame Time: 0.04
0 0 0 0 0 0 0 0 0
1 2 3 90 0 0 0 0 0`;

describe("BVH parsing", () => {
  it("reads joints, channels and frames whatever the line breaks", () => {
    for (const text of [TWO_JOINTS, TWO_JOINTS.replaceAll("\n", "\r\n"), TWO_JOINTS.replaceAll("\n", "\r")]) {
      const bvh = parseBvh(text, "two.bvh");
      assert.deepEqual(bvh.names, ["Hips", "Spine"]);
      assert.deepEqual(bvh.parents, [-1, 0]);
      assert.equal(bvh.numFrames, 2);
      assert.equal(bvh.frameTime, 0.04);
      assert.deepEqual(Array.from(bvh.frames.subarray(9, 13)), [1, 2, 3, 90]);
    }
  });

  it("chains intrinsic rotations and adds the position channels to the OFFSET", () => {
    const w = parseBvh(TWO_JOINTS, "two.bvh").worldTransforms();
    // Frame 1: the root at OFFSET + (1, 2, 3), turned 90 degrees about z: the child's (0, 10, 0) points along -x.
    const spine = Array.from(w.positions.subarray(9, 12));
    [2 - 10, 4, 6].forEach((v, i) => assert.ok(Math.abs(spine[i] - v) < 1e-12, `${spine}`));
  });

  it("composes the rotation channels in the order listed (Zrotation Xrotation: Rz Rx)", () => {
    const text = TWO_JOINTS.replace("Frames: 2", "Frames: 1").replace(/0 0 0 0 0 0 0 0 0\n1 2 3 90 0 0 0 0 0$/, "0 0 0 90 90 0 0 0 0");
    const spine = Array.from(parseBvh(text, "turned.bvh").worldTransforms().positions.subarray(3, 6));
    // Rx(90) takes the child's (0, 10, 0) to (0, 0, 10), then Rz(90) leaves it there (Rx Rz would give (-10, 0, 0)).
    [1, 2, 13].forEach((v, i) => assert.ok(Math.abs(spine[i] - v) < 1e-12, `${spine}`));
  });

  for (const [label, text, message] of [
    ["a word for a number", TWO_JOINTS.replace("OFFSET 0 10 0", "OFFSET 0 ten 0"), "two.bvh:3: expected OFFSET value of 'Spine', found 'ten'"],
    ["a short frame row", TWO_JOINTS.replace("1 2 3 90 0 0 0 0 0", "1 2 3 90 0 0 0 0"), "two.bvh:8: frame row has 8 values, expected 9 (one per channel)"],
    ["a missing MOTION", TWO_JOINTS.slice(0, TWO_JOINTS.indexOf("MOTION")), "missing MOTION section"],
    ["an unknown channel", TWO_JOINTS.replace("Zrotation Xrotation Yrotation End", "Zrotation Xrotation Wrotation End"), "unknown channel 'Wrotation'"],
    ["a non-finite value", TWO_JOINTS.replace("1 2 3 90", "1 2 3 nan"), "two.bvh:8: non-finite value 'nan' in frame data"],
    ["a value beyond a double", TWO_JOINTS.replace("1 2 3 90", "1 2 3 1e400"), "two.bvh:8: non-finite value '1e400' in frame data"],
    ["a frame time beyond a double", TWO_JOINTS.replace("0.04", "1e400"), "two.bvh:6: non-finite value '1e400' for frame time (seconds)"],
  ] as const) {
    it(`names ${label} and where it is`, () => {
      assert.throws(() => parseBvh(text, "two.bvh"), (e: Error) => e instanceof BvhParseError && e.message.includes(message));
    });
  }
});

describe("BVH bytes", () => {
  it("are read as Latin-1 byte for byte when they are not UTF-8 (0x85 breaks a line, as in Python)", () => {
    const text = TWO_JOINTS.replace("JOINT Spine", "JOINT Spin\u00e9").replace("MOTION\n", "MOTION\u0085");
    const bytes = Uint8Array.from(text, (c) => c.charCodeAt(0));
    const bvh = decodeBvh(bytes, "latin.bvh");
    assert.deepEqual(bvh.names, ["Hips", "Spin\u00e9"]);
    assert.equal(bvh.numFrames, 2);
  });
});

describe("retargeting the shipped clips", () => {
  for (const [file, preset, skipped] of [["02_01.bvh", "cmu", true], ["131_01.bvh", "cmu131", false]] as const) {
    it(`${file}: detects ${preset}, CMU units, y up, and whether frame 0 is a T-pose`, () => {
      const text = readFileSync(CLIPS + file, "utf8");
      const clip = retargetBvh(parseBvh(text, file), file.replace(".bvh", ""));
      assert.deepEqual(clip.meta, { preset, units: "cmu", metresPerUnit: 0.056444, up: "y", rootTranslation: "offset", skippedFirstFrame: skipped });
      const bvh = parseBvh(text, file);
      const run = prepareClip(clip, 0.02);
      // 50 Hz samples over the file's frames (the first dropped where it is a T-pose).
      assert.equal(run.numFrames, Math.floor(((bvh.numFrames - 1 - (skipped ? 1 : 0)) * bvh.frameTime) / 0.02 + 1e-9) + 1);
      assert.ok(run.positions.every(Number.isFinite) && run.rotations.every(Number.isFinite));
      assert.ok(clip.rig.height > 1.4 && clip.rig.height < 2.1, `height ${clip.rig.height}`);
    });
  }

  it("refuses a file without frames, naming it", () => {
    assert.throws(() => retargetBvh(parseBvh(readFileSync(CLIPS + "02_01.bvh", "utf8").replace(/Frames:\s*\d+[\s\S]*$/, "Frames: 0\nFrame Time: 0.01\n"), "empty.bvh"), "empty"), /^Error: empty.bvh: the file has no frames/);
  });

  it("names the bones a skeleton lacks", () => {
    assert.throws(() => retargetBvh(parseBvh(TWO_JOINTS, "two.bvh"), "two"), /cannot map the skeleton onto the rig.*missing rig bone\(s\) .*Head/s);
  });
});
