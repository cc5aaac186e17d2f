/** three.js objects for one rollout: the groundtruth and follower avatars as the rollout's own
 * capsule segments, and the dome box when the rollout has one. */

import * as THREE from "three";
import { fromThree, setPosition, setQuaternion, toThree } from "./coords";
import type { RigInfo, Rollout } from "./rollout";

/** MuJoCo scene colours (actnet.sim.scene): groundtruth rgba 0.2 0.45 1.0, follower 1.0 0.55 0.1. */
export const GROUNDTRUTH_COLOR = 0x3373ff;
export const FOLLOWER_COLOR = 0xff8c1a;
export const BOX_COLOR = 0x9aa0a8;

const Y_AXIS = new THREE.Vector3(0, 1, 0);

/** A foot box in its bone's frame (actnet frame, m): the jointed body stands on these. */
export type FootBoxes = Record<string, { centre: number[]; half: number[] }>;

/** One avatar: a node per bone at its joint, holding a capsule from the joint to the segment
 * end (or, for a bone named in `feet`, its box). */
export class Avatar {
  readonly group = new THREE.Group();
  readonly material: THREE.MeshStandardMaterial;
  private readonly nodes: THREE.Object3D[] = [];

  constructor(rig: RigInfo, color: number, name: string, feet: FootBoxes = {}) {
    this.group.name = name;
    this.material = new THREE.MeshStandardMaterial({ color, roughness: 0.55, metalness: 0.0 });
    rig.segment_ends.forEach((end, b) => {
      const node = new THREE.Object3D();
      const bone = rig.bones?.[b] ?? String(b);
      node.name = `${name}/${bone}`;
      const v = new THREE.Vector3(...toThree(end));
      const length = v.length();
      const radius = rig.radii[b];
      const box = feet[bone];
      let mesh: THREE.Mesh;
      if (box && box.half.length === 3 && box.centre.length === 3) {
        const [x, y, z] = toThree(box.half);
        mesh = new THREE.Mesh(new THREE.BoxGeometry(2 * Math.abs(x), 2 * Math.abs(y), 2 * Math.abs(z)), this.material);
        mesh.position.set(...toThree(box.centre));
      } else {
        const geometry = length > 1e-6 ? new THREE.CapsuleGeometry(radius, length, 6, 14) : new THREE.SphereGeometry(radius, 14, 10);
        mesh = new THREE.Mesh(geometry, this.material);
        if (length > 1e-6) {
          mesh.position.copy(v).multiplyScalar(0.5);
          mesh.quaternion.setFromUnitVectors(Y_AXIS, v.clone().normalize());
        }
      }
      mesh.name = box ? "foot box" : "segment";
      mesh.castShadow = false;
      node.add(mesh);
      this.nodes.push(node);
      this.group.add(node);
    });
  }

  /** Place every bone from a rollout's flat arrays: positions at `data[pos + 3b]`, quaternions
   * (w, x, y, z) at `data[quat + 4b]` (actnet frame). */
  setPose(data: Float32Array, pos: number, quat: number): void {
    this.nodes.forEach((node, b) => {
      setPosition(node.position, data, pos + 3 * b);
      setQuaternion(node.quaternion, data, quat + 4 * b);
      node.quaternion.normalize();
    });
  }

  setGhost(ghost: boolean): void {
    this.material.transparent = ghost;
    this.material.opacity = ghost ? 0.45 : 1.0;
    this.material.depthWrite = !ghost;
    this.material.needsUpdate = true;
  }
}

/** A rollout's avatars. The follower (and the box) and the groundtruth are shown side by side
 * (the groundtruth moved along the body's right by `spacing`) or overlaid. */
export class RolloutFigure {
  readonly root = new THREE.Group();
  readonly groundtruth: Avatar;
  readonly follower: Avatar;
  readonly spacing: number;
  private readonly followerRoot = new THREE.Group();
  private readonly groundtruthRoot = new THREE.Group();
  private readonly box?: THREE.Mesh;
  private readonly boxField?: number;
  private readonly fields: { gp: number; gq: number; fp: number; fq: number };
  private overlay = false;

  constructor(readonly rollout: Rollout) {
    const rig = rollout.header.rig;
    this.spacing = Math.max(1.0, rig.height);
    const feet = rollout.header.feet ?? {};
    this.groundtruth = new Avatar(rig, GROUNDTRUTH_COLOR, "groundtruth", feet);
    this.follower = new Avatar(rig, FOLLOWER_COLOR, "follower", feet);
    this.groundtruthRoot.add(this.groundtruth.group);
    this.followerRoot.add(this.follower.group);
    const L = rollout.layout;
    this.fields = {
      gp: L.get("groundtruth_pos").offset,
      gq: L.get("groundtruth_quat").offset,
      fp: L.get("follower_pos").offset,
      fq: L.get("follower_quat").offset,
    };
    // Future field: the dome box pose (7,) per frame + header dome.box_size.
    const boxField = L.fields.get("box_qpos");
    const size = rollout.header.dome?.box_size;
    if (boxField && boxField.size === 7 && typeof size === "number" && size > 0) {
      this.boxField = boxField.offset;
      this.box = new THREE.Mesh(new THREE.BoxGeometry(size, size, size), new THREE.MeshStandardMaterial({ color: BOX_COLOR, roughness: 0.7 }));
      this.box.name = "dome box";
      this.followerRoot.add(this.box);
    }
    this.root.add(this.groundtruthRoot, this.followerRoot);
    this.setOverlay(false);
  }

  get hasBox(): boolean {
    return this.box !== undefined;
  }

  /** How many foot boxes the follower has (2 for the jointed body). */
  get footBoxes(): number {
    let n = 0;
    this.follower.group.traverse((o) => (n += o.name === "foot box" ? 1 : 0));
    return n;
  }

  setOverlay(overlay: boolean): void {
    this.overlay = overlay;
    // actnet -y (the body's right) is three +z; half the spacing each way keeps the pair centred.
    const half = overlay ? 0 : this.spacing / 2;
    this.groundtruthRoot.position.set(0, 0, half);
    this.followerRoot.position.set(0, 0, -half);
    this.groundtruth.setGhost(overlay);
  }

  get isOverlay(): boolean {
    return this.overlay;
  }

  /** Show frame `frame` (clamped to the frames decoded so far). Returns the frame shown. */
  show(frame: number): number {
    const r = this.rollout;
    if (r.count === 0) {
      this.root.visible = false;
      return -1;
    }
    this.root.visible = true;
    const f = Math.max(0, Math.min(frame, r.count - 1));
    const base = f * r.layout.floatsPerFrame;
    const { gp, gq, fp, fq } = this.fields;
    this.groundtruth.setPose(r.data, base + gp, base + gq);
    this.follower.setPose(r.data, base + fp, base + fq);
    if (this.box && this.boxField !== undefined) {
      const o = base + this.boxField;
      const parked = r.data[o + 2] < -10; // actnet parks the box far below the floor
      this.box.visible = !parked;
      if (!parked) {
        setPosition(this.box.position, r.data, o);
        setQuaternion(this.box.quaternion, r.data, o + 3);
        this.box.quaternion.normalize();
      }
    }
    return f;
  }

  /** three.js position of the centre between the two avatars' Hips at `frame` (for the camera). */
  centre(frame: number, out = new THREE.Vector3()): THREE.Vector3 {
    const r = this.rollout;
    const f = Math.max(0, Math.min(frame, r.count - 1));
    const base = f * r.layout.floatsPerFrame;
    const a = new THREE.Vector3();
    setPosition(a, r.data, base + this.fields.gp);
    a.add(this.groundtruthRoot.position);
    setPosition(out, r.data, base + this.fields.fp);
    out.add(this.followerRoot.position);
    return out.add(a).multiplyScalar(0.5);
  }

  /** Where a ray (three.js world frame) first hits the follower: the point and the ray's
   * direction in the actnet frame, or null when it misses. */
  pickFollower(ray: THREE.Raycaster): { point: number[]; direction: number[] } | null {
    const hits = ray.intersectObject(this.follower.group, true);
    if (!hits.length) return null;
    this.root.updateMatrixWorld();
    const inverse = this.followerRoot.matrixWorld.clone().invert();
    const point = hits[0].point.clone().applyMatrix4(inverse);
    const direction = ray.ray.direction.clone().transformDirection(inverse);
    return { point: fromThree(point), direction: fromThree(direction) };
  }

  /** three.js world position of the middle of follower bone `bone`'s segment, as shown. */
  followerSegmentMiddle(bone: number, out = new THREE.Vector3()): THREE.Vector3 {
    this.root.updateMatrixWorld();
    return new THREE.Box3().setFromObject(this.follower.group.children[bone]).getCenter(out);
  }

  /** Follower joint positions of `frame` in the actnet frame (for tests and readouts). */
  followerPositions(frame: number): number[] {
    const r = this.rollout;
    const f = Math.max(0, Math.min(frame, r.count - 1));
    return Array.from(r.field("follower_pos", f));
  }

  dispose(): void {
    this.root.traverse((o) => {
      if (o instanceof THREE.Mesh) o.geometry.dispose();
    });
    this.groundtruth.material.dispose();
    this.follower.material.dispose();
  }
}
