/**
 * The collider dome in the page: boxes thrown at the follower from Hammersley points on a
 * hemisphere around it, one at a time, each removed after its lifetime (the same geometry and
 * settings as src/actnet/sim/dome.py; its random choices are the page's own, from `seed`), and
 * boxes the user throws.
 */

import type { DomeSettings } from "./clip";
import type { FreeBodyLoop } from "./freebody";

/** `n` unit vectors (n x 3) on the upper hemisphere, area-uniform (Hammersley set). */
export function hammersleyHemisphere(n: number): Float64Array {
  const out = new Float64Array(3 * n);
  for (let i = 0; i < n; i++) {
    let v = 0, f = 0.5;
    for (let k = i; k; k >>= 1, f *= 0.5) v += f * (k & 1);
    const z = (i + 0.5) / n, r = Math.sqrt(1 - z * z), phi = 2 * Math.PI * v;
    out.set([r * Math.cos(phi), r * Math.sin(phi), z], 3 * i);
  }
  return out;
}

/** A small seeded random generator (mulberry32): numbers in [0, 1). */
export function randomGenerator(seed: number): () => number {
  let a = seed >>> 0;
  return () => {
    a = (a + 0x6d2b79f5) >>> 0;
    let t = a;
    t = Math.imul(t ^ (t >>> 15), t | 1);
    t ^= t + Math.imul(t ^ (t >>> 7), t | 61);
    return ((t ^ (t >>> 14)) >>> 0) / 4294967296;
  };
}

export class Dome {
  private readonly directions: Float64Array;
  private readonly random: () => number;
  private readonly life: number;
  private removeAt = -1;
  private nextLaunch = 0;
  private pendingThrow: { start: number[]; velocity: number[] } | null = null;
  /** Boxes launched: the step and what threw it ("dome" or "user"). */
  readonly launches: Array<{ step: number; by: string }> = [];

  constructor(readonly settings: DomeSettings, public enabled: boolean, seed = 0, dt = 0.02) {
    this.directions = hammersleyHemisphere(settings.points);
    this.random = randomGenerator(seed);
    this.life = Math.max(1, Math.round(settings.lifetime / dt));
  }

  /** A box the user throws: from `start` (3) m at `velocity` (3) m/s, world frame, at the next step. */
  throwBox(start: number[], velocity: number[]): void {
    this.pendingThrow = { start, velocity };
  }

  /** Before step `t`: park the box whose time is up, launch the next one. */
  beforeStep(t: number, loop: FreeBodyLoop): void {
    if (t === this.removeAt) {
      loop.parkBox();
      this.nextLaunch = t;
    }
    if (this.pendingThrow) {
      const { start, velocity } = this.pendingThrow;
      this.pendingThrow = null;
      loop.placeBox(start, this.randomQuat(), velocity);
      this.removeAt = t + this.life;
      this.launches.push({ step: t, by: "user" });
    } else if (this.enabled && t >= this.nextLaunch && this.removeAt <= t) {
      this.launch(t, loop);
    }
  }

  private launch(t: number, loop: FreeBodyLoop): void {
    const bone = Math.floor(this.random() * 16);
    const d = Math.floor(this.random() * this.settings.points);
    const hips = loop.state(t);
    const start = [hips[0], hips[1], 0].map((x, i) => x + this.settings.radius * this.directions[3 * d + i]);
    const aim = new Float64Array(3);
    loop.boneCentre(bone, aim);
    const dir = [0, 1, 2].map((i) => aim[i] - start[i]);
    const norm = Math.hypot(dir[0], dir[1], dir[2]) || 1;
    loop.placeBox(start, this.randomQuat(), dir.map((x) => (this.settings.speed * x) / norm));
    this.removeAt = t + this.life;
    this.launches.push({ step: t, by: "dome" });
  }

  private randomQuat(): number[] {
    // Uniform random rotation (Shoemake).
    const u1 = this.random(), u2 = 2 * Math.PI * this.random(), u3 = 2 * Math.PI * this.random();
    const a = Math.sqrt(1 - u1), b = Math.sqrt(u1);
    return [a * Math.sin(u2), a * Math.cos(u2), b * Math.sin(u3), b * Math.cos(u3)];
  }
}
