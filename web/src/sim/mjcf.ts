/**
 * The free body's scene as MJCF text, for a rig that arrives without one (a rollout dropped on
 * the page): the same text as actnet's Python `scene_xml` (src/actnet/sim/scene.py) with the
 * collider dome's box (src/actnet/sim/dome.py), checked against it by golden vectors.
 */

import type { RigInfo } from "../rollout";
import type { ClipScene, DomeSettings, SceneSettings } from "./clip";

const FOLLOWER_RGBA = "1.0 0.55 0.1 1";
const GROUNDTRUTH_RGBA = "0.2 0.45 1.0 0.5";
const FOLLOWER_CONTYPE = 2, FOLLOWER_CONAFFINITY = 1;
const EXTERNAL_CONTYPE = 1, EXTERNAL_CONAFFINITY = 2;

/** A number as Python's `f"{x:.9g}"` writes it (after `+ 0.0`: no negative zero). */
export function g9(x: number): string {
  x = x + 0;
  if (x === 0) return "0";
  if (!Number.isFinite(x)) return x > 0 ? "inf" : x < 0 ? "-inf" : "nan";
  const [mantissa, expText] = x.toExponential(8).split("e");
  const exp = Number(expText);
  const strip = (s: string) => (s.includes(".") ? s.replace(/0+$/, "").replace(/\.$/, "") : s);
  if (exp < -4 || exp >= 9) return `${strip(mantissa)}e${exp < 0 ? "-" : "+"}${String(Math.abs(exp)).padStart(2, "0")}`;
  return strip(x.toFixed(8 - exp));
}

const vec = (values: number[]) => values.map(g9).join(" ");

/** The scene of a clip that arrives without one (a dropped rollout or BVH file): its MJCF from
 * the rig, its dampings from the site's servo stiffness. */
export function bareRigScene(rig: RigInfo, dt: number, settings: SceneSettings): ClipScene {
  return { mjcf: freeSceneXml(rig, dt, settings.dome), servo_stiffness: settings.servo_stiffness, dome: settings.dome };
}

/** MJCF of the free-body scene for `rig` at step `dt` s, the dome's box parked. */
export function freeSceneXml(rig: RigInfo, dt: number, dome: Pick<DomeSettings, "box_size" | "box_mass">): string {
  const bones = rig.bones ?? [];
  const bodies: string[] = [], ghosts: string[] = [];
  bones.forEach((name, b) => {
    const capsule = `type="capsule" fromto="0 0 0 ${vec(rig.segment_ends[b])}" size="${g9(rig.radii[b])}"`;
    bodies.push(
      `<body name="follower/${name}"><freejoint name="follower/${name}"/>` +
        `<geom name="follower/${name}" ${capsule} mass="${g9(rig.masses[b])}" ` +
        `contype="${FOLLOWER_CONTYPE}" conaffinity="${FOLLOWER_CONAFFINITY}" rgba="${FOLLOWER_RGBA}"/></body>`,
    );
    ghosts.push(
      `<body name="groundtruth/${name}" mocap="true"><geom name="groundtruth/${name}" ${capsule} ` +
        `contype="0" conaffinity="0" group="1" mass="0" rgba="${GROUNDTRUTH_RGBA}"/></body>`,
    );
  });
  const floor = '<geom name="floor" type="plane" size="5 5 0.1" contype="0" conaffinity="0" rgba="0.8 0.8 0.8 1"/>';
  const h = g9(dome.box_size / 2);
  const box =
    `<body name="dome/box" pos="0.0 0.0 -100.0"><freejoint name="dome/box"/>` +
    `<geom name="dome/box" type="box" size="${h} ${h} ${h}" mass="${g9(dome.box_mass)}" ` +
    `contype="${EXTERNAL_CONTYPE}" conaffinity="${EXTERNAL_CONAFFINITY}" rgba="0.5 0.5 0.5 1"/></body>`;
  return (
    '<mujoco model="actnet">' +
    `<option timestep="${g9(dt)}" gravity="0 0 0" integrator="Euler"/>` +
    '<default><joint damping="0"/></default>' +
    `<worldbody>${floor}${bodies.join("")}${ghosts.join("")}${box}</worldbody>` +
    "</mujoco>"
  );
}
