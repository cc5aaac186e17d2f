import assert from "node:assert/strict";
import { describe, it } from "node:test";
import * as THREE from "three";
import { RolloutFigure } from "../src/avatar";
import { quatToThree, setPosition, setQuaternion, toThree } from "../src/coords";
import { decodeRollout } from "../src/rollout";
import { bytesOf } from "./vectors";

/** Rotate v by the unit quaternion q = (w, x, y, z), actnet's convention (MuJoCo). */
function rotate(q: number[], v: number[]): number[] {
  const [w, x, y, z] = q;
  const [vx, vy, vz] = v;
  const tx = 2 * (y * vz - z * vy), ty = 2 * (z * vx - x * vz), tz = 2 * (x * vy - y * vx);
  return [vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz), vz + w * tz + (x * ty - y * tx)];
}

const close = (a: ArrayLike<number>, b: ArrayLike<number>, tol: number, what: string) => {
  for (let i = 0; i < b.length; i++) assert.ok(Math.abs(a[i] - b[i]) <= tol, `${what}[${i}]: ${a[i]} vs ${b[i]}`);
};

describe("z-up (actnet) to y-up (three.js)", () => {
  it("maps up to up, forward to forward, left to -z", () => {
    close(toThree([0, 0, 1]), [0, 1, 0], 0, "up");
    close(toThree([1, 0, 0]), [1, 0, 0], 0, "forward");
    close(toThree([0, 1, 0]), [0, 0, -1], 0, "left");
    const v = new THREE.Vector3();
    setPosition(v, [9, 1, 2, 3], 1);
    close(v.toArray(), [1, 3, -2], 0, "offset");
  });

  it("is a proper rotation: right-handedness and lengths are kept", () => {
    const x = new THREE.Vector3(...toThree([1, 0, 0]));
    const y = new THREE.Vector3(...toThree([0, 1, 0]));
    const z = new THREE.Vector3(...toThree([0, 0, 1]));
    close(x.clone().cross(y).toArray(), z.toArray(), 0, "x × y = z");
  });

  it("rotating then converting equals converting then rotating", () => {
    let seed = 1;
    const rand = () => ((seed = (seed * 16807) % 2147483647) / 2147483647) * 2 - 1;
    for (let k = 0; k < 200; k++) {
      const q = [rand(), rand(), rand(), rand()];
      const n = Math.hypot(...q);
      const qa = q.map((c) => c / n);
      const v = [rand(), rand(), rand()];
      const want = toThree(rotate(qa, v));
      const qt = new THREE.Quaternion();
      setQuaternion(qt, qa);
      const got = new THREE.Vector3(...toThree(v)).applyQuaternion(qt);
      close(got.toArray(), want, 1e-12, "rotated");
      assert.deepEqual(quatToThree(qa), [qt.x, qt.y, qt.z, qt.w]);
    }
  });
});

describe("avatars drawn from the test vector", () => {
  const r = decodeRollout(bytesOf("tiny_dome.rollout"), "tiny_dome");
  const fig = new RolloutFigure(r);
  fig.setOverlay(true); // no side-by-side offset: world positions are the rollout's

  it("put each capsule from pos[b] to pos[b] + rotate(quat[b], segment_ends[b])", () => {
    for (const frame of [0, 3, r.count - 1]) {
      fig.show(frame);
      fig.root.updateMatrixWorld(true);
      for (const [avatar, prefix] of [[fig.follower, "follower"], [fig.groundtruth, "groundtruth"]] as const) {
        const pos = r.field(`${prefix}_pos`, frame);
        const quat = r.field(`${prefix}_quat`, frame);
        avatar.group.children.forEach((node, b) => {
          const mesh = node.children[0] as THREE.Mesh;
          const geo = mesh.geometry as THREE.CapsuleGeometry;
          const half = geo.parameters.height / 2;
          // The capsule's axis runs along its local y: its two end centres in the world.
          const start = new THREE.Vector3(0, -half, 0).applyMatrix4(mesh.matrixWorld);
          const end = new THREE.Vector3(0, half, 0).applyMatrix4(mesh.matrixWorld);
          const p = Array.from(pos.subarray(3 * b, 3 * b + 3));
          const q = Array.from(quat.subarray(4 * b, 4 * b + 4));
          const qn = Math.hypot(...q);
          const se = r.header.rig.segment_ends[b];
          const want = rotate(q.map((c) => c / qn), se).map((c, i) => c + p[i]);
          close(start.toArray(), toThree(p), 1e-5, `${prefix} ${b} start, frame ${frame}`);
          close(end.toArray(), toThree(want), 1e-5, `${prefix} ${b} end, frame ${frame}`);
          assert.ok(Math.abs(geo.parameters.radius - r.header.rig.radii[b]) < 1e-12, "radius from the header");
        });
      }
    }
  });

  it("show the dome box from box_qpos, hidden while parked", () => {
    assert.equal(fig.hasBox, true);
    const box = fig.root.getObjectByName("dome box") as THREE.Mesh;
    fig.show(0);
    assert.equal(box.visible, false);
    fig.show(3);
    assert.equal(box.visible, true);
    close(box.position.toArray(), toThree(Array.from(r.field("box_qpos", 3).subarray(0, 3))), 1e-6, "box position");
    const size = (box.geometry as THREE.BoxGeometry).parameters.width;
    assert.equal(size, 0.15);
  });

  it("ignore boxes when the rollout has none", () => {
    const plain = new RolloutFigure(decodeRollout(bytesOf("tiny.rollout"), "tiny"));
    assert.equal(plain.hasBox, false);
    assert.equal(plain.show(99), 6);
  });
});
