/** The error plot: per frame the largest position error and the largest joint gap of each
 * rollout, on a log scale, with the break threshold and red marks where the body is broken;
 * and, for the jointed body, the effort plot (torques and assist). Canvas 2D; the curves are
 * drawn into a cached layer, the cursor on top of it. */

import type { Rollout } from "./rollout";

export const POS_ERR_COLOR = "#ffb060";
export const GAP_COLOR = "#c38bff";
export const BREAK_COLOR = "#ff3b3b";
export const BACKGROUND = "#15171b";

/** Lowest value the log axis shows (1 nm); exact tracking sits on it. */
export const FLOOR_M = 1e-9;

export interface PlotLine {
  rollout: Rollout;
  /** Short label ("A", "B"). */
  label: string;
  dash: number[];
}

/** Per-column maxima of `values[0 .. count)` for a timeline of `frames` frames drawn into
 * `columns` columns (NaN for columns without data yet). Frame i falls in column
 * round(i * (columns - 1) / (frames - 1)), so the first and last frames sit on the edges. */
export function columnMax(values: ArrayLike<number>, count: number, frames: number, columns: number): Float64Array {
  const out = new Float64Array(columns).fill(NaN);
  const scale = (columns - 1) / Math.max(frames - 1, 1);
  for (let i = 0; i < count; i++) {
    const v = values[i];
    if (Number.isNaN(v)) continue;
    const c = Math.min(columns - 1, Math.round(i * scale));
    if (!(out[c] >= v)) out[c] = v;
  }
  return out;
}

/** Frame ranges [start, end) where the body is broken (largest gap above the threshold). */
export function breakSpans(maxGap: ArrayLike<number>, count: number, threshold: number): Array<[number, number]> {
  const spans: Array<[number, number]> = [];
  let start = -1;
  for (let i = 0; i < count; i++) {
    const broken = maxGap[i] > threshold;
    if (broken && start < 0) start = i;
    if (!broken && start >= 0) {
      spans.push([start, i]);
      start = -1;
    }
  }
  if (start >= 0) spans.push([start, count]);
  return spans;
}

/** A plot over the run's time with a cursor; a click or drag seeks. Subclasses draw their
 * curves into the cached layer. */
abstract class TimePlot {
  protected lines: PlotLine[] = [];
  protected duration = 1;
  private layer: HTMLCanvasElement;
  private dirty = true;
  private dragging = false;
  protected readonly margin = { left: 52, right: 12, top: 24, bottom: 18 };
  /** Number of times the curves were drawn (tests read it). */
  drawCount = 0;

  constructor(
    readonly canvas: HTMLCanvasElement,
    private readonly onSeek: (time: number) => void,
  ) {
    this.layer = document.createElement("canvas");
    const seek = (e: PointerEvent) => this.onSeek(this.timeAt(e.offsetX));
    canvas.addEventListener("pointerdown", (e) => {
      this.dragging = true;
      canvas.setPointerCapture(e.pointerId);
      seek(e);
    });
    canvas.addEventListener("pointermove", (e) => {
      if (this.dragging) seek(e);
    });
    const stop = () => (this.dragging = false);
    canvas.addEventListener("pointerup", stop);
    canvas.addEventListener("pointercancel", stop);
  }

  setLines(lines: PlotLine[], duration: number): void {
    this.lines = lines;
    this.duration = Math.max(duration, 1e-9);
    this.dirty = true;
  }

  /** The data changed (frames arrived). */
  invalidate(): void {
    this.dirty = true;
  }

  /** Time (s) under canvas x (CSS pixels). */
  timeAt(x: number): number {
    const w = this.canvas.clientWidth - this.margin.left - this.margin.right;
    return Math.max(0, Math.min(1, (x - this.margin.left) / Math.max(w, 1))) * this.duration;
  }

  /** Redraw: the cached curves (rebuilt when dirty or resized) and the cursor at `time`. */
  draw(time: number): void {
    const dpr = window.devicePixelRatio || 1;
    const cw = Math.max(1, Math.round(this.canvas.clientWidth * dpr));
    const ch = Math.max(1, Math.round(this.canvas.clientHeight * dpr));
    if (this.canvas.width !== cw || this.canvas.height !== ch) {
      this.canvas.width = cw;
      this.canvas.height = ch;
      this.dirty = true;
    }
    if (this.dirty) this.drawLayer(dpr);
    const ctx = this.canvas.getContext("2d") as CanvasRenderingContext2D;
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.drawImage(this.layer, 0, 0);
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    const { left, top, bottom } = this.margin;
    const w = this.canvas.clientWidth - left - this.margin.right;
    const x = left + (Math.min(time, this.duration) / this.duration) * w;
    ctx.strokeStyle = "#ffffff";
    ctx.lineWidth = 1.5;
    ctx.beginPath();
    ctx.moveTo(x, top);
    ctx.lineTo(x, this.canvas.clientHeight - bottom);
    ctx.stroke();
  }

  private drawLayer(dpr: number): void {
    this.dirty = false;
    this.drawCount++;
    const layer = this.layer;
    layer.width = this.canvas.width;
    layer.height = this.canvas.height;
    const ctx = layer.getContext("2d") as CanvasRenderingContext2D;
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    const W = this.canvas.clientWidth;
    const H = this.canvas.clientHeight;
    const { left, right, top, bottom } = this.margin;
    const area = { w: Math.max(1, W - left - right), h: Math.max(1, H - top - bottom) };
    ctx.fillStyle = BACKGROUND;
    ctx.fillRect(0, 0, W, H);
    this.timeAxis(ctx, area.w, area.h);
    this.drawCurves(ctx, area.w, area.h, dpr);
  }

  /** The plot's own y axis, curves and legend, in CSS pixels (the plot area is `w` x `h`
   * below the top margin). */
  protected abstract drawCurves(ctx: CanvasRenderingContext2D, w: number, h: number, dpr: number): void;

  private timeAxis(ctx: CanvasRenderingContext2D, w: number, h: number): void {
    const { left, top } = this.margin;
    ctx.font = "10px system-ui, sans-serif";
    ctx.textAlign = "center";
    ctx.textBaseline = "top";
    const step = niceStep(this.duration / Math.max(2, w / 70));
    for (let t = 0; t <= this.duration + 1e-9; t += step) {
      const x = left + (t / this.duration) * w;
      ctx.fillStyle = "#8a909a";
      ctx.fillText(`${+t.toFixed(2)} s`, x, top + h + 3);
      ctx.strokeStyle = "#23262c";
      ctx.beginPath();
      ctx.moveTo(x, top);
      ctx.lineTo(x, top + h);
      ctx.stroke();
    }
  }

  /** One series of a rollout as a polyline (per column its largest value). */
  protected curve(ctx: CanvasRenderingContext2D, r: Rollout, values: ArrayLike<number>, yOf: (v: number) => number, color: string, dash: number[], w: number, dpr: number): void {
    const frames = Math.max(2, Math.round(this.duration / r.dt) + 1);
    // One column per frame, or per device pixel when there are more frames than pixels.
    const columns = Math.max(2, Math.min(frames, Math.floor(w * dpr)));
    const cols = columnMax(values, r.count, frames, columns);
    ctx.strokeStyle = color;
    ctx.lineWidth = 1.5;
    ctx.setLineDash(dash);
    ctx.beginPath();
    let pen = false;
    for (let c = 0; c < columns; c++) {
      const v = cols[c];
      if (Number.isNaN(v)) {
        pen = false;
        continue;
      }
      const x = this.margin.left + (c / (columns - 1)) * (((frames - 1) * r.dt) / this.duration) * w;
      const y = yOf(v);
      if (pen) ctx.lineTo(x, y);
      else ctx.moveTo(x, y);
      pen = true;
    }
    ctx.stroke();
    ctx.setLineDash([]);
  }

  /** A legend of `(colour, text, dash)` items above the plot area, then the lines' labels. */
  protected legend(ctx: CanvasRenderingContext2D, items: Array<[string, string, number[]?]>): void {
    const top = this.margin.top;
    ctx.textAlign = "left";
    ctx.textBaseline = "middle";
    let lx = this.margin.left + 8;
    const all = this.lines.length > 1 ? [...items, ...this.lines.map((l) => ["#c8ccd4", l.label, l.dash] as [string, string, number[]])] : items;
    for (const [color, text, dash] of all) {
      ctx.strokeStyle = color;
      ctx.setLineDash(dash ?? []);
      ctx.lineWidth = 2;
      ctx.beginPath();
      ctx.moveTo(lx, top / 2);
      ctx.lineTo(lx + 16, top / 2);
      ctx.stroke();
      ctx.setLineDash([]);
      ctx.fillStyle = "#c8ccd4";
      ctx.fillText(text, lx + 20, top / 2);
      lx += 26 + ctx.measureText(text).width + 10;
    }
  }

  /** A horizontal grid line at `y` with an optional label left of the axis. */
  protected gridLine(ctx: CanvasRenderingContext2D, y: number, w: number, strong: boolean, label?: string): void {
    const left = this.margin.left;
    ctx.strokeStyle = strong ? "#343841" : "#23262c";
    ctx.lineWidth = 1;
    ctx.beginPath();
    ctx.moveTo(left, y);
    ctx.lineTo(left + w, y);
    ctx.stroke();
    if (label) {
      ctx.font = "10px system-ui, sans-serif";
      ctx.textBaseline = "middle";
      ctx.textAlign = "right";
      ctx.fillStyle = "#8a909a";
      ctx.fillText(label, left - 4, y);
    }
  }
}

/** The error plot (see the module docstring). A jointed run has no joint gap (a tree cannot
 * come apart): its lines show the position error alone. */
export class ErrorPlot extends TimePlot {
  protected drawCurves(ctx: CanvasRenderingContext2D, w: number, h: number, dpr: number): void {
    const { left, top } = this.margin;
    // y axis: log10 metres, from 1 nm to the decade above the largest value (at least 1 m).
    let hi = 1;
    for (const l of this.lines) {
      const s = l.rollout.series;
      for (let i = 0; i < l.rollout.count; i++) {
        if (s.maxGap[i] > hi) hi = s.maxGap[i];
        if (s.maxPosErr[i] > hi) hi = s.maxPosErr[i];
      }
    }
    const lo10 = Math.log10(FLOOR_M) - 0.35; // the floor sits just above the bottom
    const hi10 = Math.ceil(Math.log10(hi));
    const yOf = (v: number) => top + h * (1 - (Math.log10(Math.max(v, FLOOR_M)) - lo10) / (hi10 - lo10));
    const names: Record<number, string> = { [-9]: "1 nm", [-6]: "1 µm", [-3]: "1 mm", 0: "1 m", 3: "1 km" };
    for (let d = Math.ceil(lo10); d <= hi10; d++) this.gridLine(ctx, yOf(10 ** d), w, d % 3 === 0, d % 3 === 0 ? names[d] ?? `1e${d} m` : undefined);

    const anyFree = this.lines.some((l) => !l.rollout.jointed);
    this.lines.forEach((line, index) => {
      const r = line.rollout;
      if (!r.jointed) {
        // Break marks: red bands along the top, and the threshold.
        ctx.fillStyle = BREAK_COLOR;
        for (const [s, e] of breakSpans(r.series.maxGap, r.count, r.breakThreshold)) {
          const x0 = left + ((s * r.dt) / this.duration) * w;
          const x1 = left + ((Math.max(e - 1, s) * r.dt) / this.duration) * w;
          ctx.globalAlpha = 0.08;
          ctx.fillRect(x0, top, Math.max(1.5, x1 - x0), h);
          ctx.globalAlpha = 1;
          ctx.fillRect(x0, top + 5 * index, Math.max(1.5, x1 - x0), 4);
        }
        const ty = yOf(r.breakThreshold);
        ctx.strokeStyle = BREAK_COLOR;
        ctx.setLineDash([4, 4]);
        ctx.lineWidth = 1;
        ctx.beginPath();
        ctx.moveTo(left, ty);
        ctx.lineTo(left + w, ty);
        ctx.stroke();
        ctx.setLineDash([]);
      }
      this.curve(ctx, r, r.series.maxPosErr, yOf, POS_ERR_COLOR, line.dash, w, dpr);
      if (!r.jointed) this.curve(ctx, r, r.series.maxGap, yOf, GAP_COLOR, line.dash, w, dpr);
    });
    const items: Array<[string, string, number[]?]> = [[POS_ERR_COLOR, "max position error"]];
    if (anyFree) items.push([GAP_COLOR, "max joint gap"], [BREAK_COLOR, "break threshold / broken", [4, 4]]);
    this.legend(ctx, items);
  }
}

export const TORQUE_COLOR = "#7fd18b";
export const ASSIST_COLOR = "#ff6f91";

/** The jointed body's effort: per frame the largest joint torque as a fraction of its limit
 * and the root assist's force as a fraction of body weight (0 is physically plausible), on
 * a linear axis from 0 to at least 1. */
export class EffortPlot extends TimePlot {
  protected drawCurves(ctx: CanvasRenderingContext2D, w: number, h: number, dpr: number): void {
    const top = this.margin.top;
    let hi = 1;
    for (const l of this.lines) {
      const s = l.rollout.series;
      for (let i = 0; i < l.rollout.count; i++) if (s.assistRatio[i] > hi) hi = s.assistRatio[i];
    }
    hi = niceStep(hi) * Math.ceil(hi / niceStep(hi));
    const yOf = (v: number) => top + h * (1 - Math.min(v, hi) / hi);
    const step = niceStep(hi / 4);
    for (let v = 0; v <= hi + 1e-9; v += step) this.gridLine(ctx, yOf(v), w, v === 0 || v === 1, `${+v.toFixed(2)}`);
    for (const line of this.lines) {
      this.curve(ctx, line.rollout, line.rollout.series.torqueUse, yOf, TORQUE_COLOR, line.dash, w, dpr);
      this.curve(ctx, line.rollout, line.rollout.series.assistRatio, yOf, ASSIST_COLOR, line.dash, w, dpr);
    }
    this.legend(ctx, [
      [TORQUE_COLOR, "max |torque| / limit"],
      [ASSIST_COLOR, "assist force / body weight"],
    ]);
  }
}

function niceStep(raw: number): number {
  const p = 10 ** Math.floor(Math.log10(Math.max(raw, 1e-9)));
  for (const m of [1, 2, 5, 10]) if (m * p >= raw) return m * p;
  return 10 * p;
}
