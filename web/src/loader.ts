/** Getting rollouts into the page: a streamed HTTP download decoded chunk by chunk, and a live
 * feed (Server-Sent Events from `actnet simulate --view`). */

import type { SceneSettings } from "./sim/clip";
import { Rollout, RolloutDecoder, RolloutError, base64ToBytes, liveRollout, requirePoseFields } from "./rollout";

export interface SessionInfo {
  rollouts: Array<{ url: string; name: string }>;
  live: string | null;
  title?: string;
  /** A clip file to run in the page (`?local=URL`, or the static site's first clip). */
  local?: string;
  /** The static site's clips (clips/index.json). */
  clips?: Array<{ name: string; file: string }>;
  /** The static site's scene settings, for rigs that come without a scene (dropped rollouts). */
  scene?: SceneSettings;
}

/** What to show: `?rollout=URL` (repeatable) and `?live=URL` override the server's session. */
export async function sessionInfo(search: string): Promise<SessionInfo> {
  const params = new URLSearchParams(search);
  const urls = params.getAll("rollout");
  const local = params.get("local");
  if (local) return { rollouts: [], live: null, local, ...(await siteIndex()) };
  if (urls.length || params.get("live")) {
    return { rollouts: urls.map((url) => ({ url, name: url.split("/").pop() || url })), live: params.get("live") };
  }
  let res: Response;
  try {
    res = await fetch("api/session", { cache: "no-store" });
  } catch (exc) {
    throw new RolloutError(`could not reach the actnet viewer server: ${(exc as Error).message}`);
  }
  if (!res.ok) {
    const site = await siteIndex();
    if (site.clips.length) return { rollouts: [], live: null, local: site.clips[0].file, ...site };
    throw new RolloutError(`no rollout to show: this page needs the actnet viewer server (actnet view FILE) or ?rollout=URL (api/session: HTTP ${res.status})`);
  }
  return (await res.json()) as SessionInfo;
}

/** The static site's clips and scene settings (`actnet site`): clips/index.json beside the
 * page, or none. */
async function siteIndex(): Promise<{ clips: Array<{ name: string; file: string }>; scene?: SceneSettings }> {
  try {
    const res = await fetch("clips/index.json", { cache: "no-store" });
    if (!res.ok) return { clips: [] };
    const index = await res.json();
    const clips = Array.isArray(index?.clips) ? index.clips.filter((c: any) => typeof c?.file === "string") : [];
    return { clips, scene: index?.scene };
  } catch {
    return { clips: [] };
  }
}

export interface LoadCallbacks {
  /** The header is in: the rollout exists (with no or few frames yet). */
  onHeader(rollout: Rollout): void;
  /** More frames were decoded. */
  onFrames(rollout: Rollout, bytes: number, total: number | undefined): void;
}

/**
 * Download and decode `url` as it streams in. Calls back as soon as the header has arrived and
 * after each chunk, yielding to the event loop every few milliseconds, so the page plays while
 * the rest arrives and never freezes. Resolves with the complete rollout; rejects with a
 * RolloutError whose message names the file and what is wrong.
 */
export async function streamRollout(url: string, name: string, cb: LoadCallbacks): Promise<Rollout> {
  let res: Response;
  try {
    res = await fetch(url, { cache: "no-store" });
  } catch (exc) {
    throw new RolloutError(`${name}: could not load ${url}: ${(exc as Error).message}`);
  }
  if (!res.ok) {
    const hint = res.status === 404 ? " (no such file)" : "";
    throw new RolloutError(`${name}: could not load ${url}: HTTP ${res.status} ${res.statusText}${hint}`);
  }
  const length = res.headers.get("Content-Length");
  const encoded = res.headers.get("Content-Encoding");
  const total = length && !encoded ? Number(length) : undefined;
  const decoder = new RolloutDecoder(name, total);
  if (!res.body) {
    decoder.push(new Uint8Array(await res.arrayBuffer()));
    announce(decoder, cb, total);
    return decoder.finish();
  }
  const reader = res.body.getReader();
  let announced = false;
  let lastYield = performance.now();
  for (;;) {
    const { done, value } = await reader.read();
    if (done) break;
    const frames = decoder.push(value);
    if (!announced && decoder.rollout) {
      requirePoseFields(decoder.rollout);
      cb.onHeader(decoder.rollout);
      announced = true;
    }
    if (decoder.rollout && (frames || decoder.rollout.complete)) cb.onFrames(decoder.rollout, decoder.bytesReceived, total);
    if (performance.now() - lastYield > 8) {
      await new Promise((resolve) => setTimeout(resolve, 0));
      lastYield = performance.now();
    }
  }
  const rollout = decoder.finish();
  if (!announced) {
    requirePoseFields(rollout);
    cb.onHeader(rollout);
  }
  cb.onFrames(rollout, decoder.bytesReceived, total);
  return rollout;
}

function announce(decoder: RolloutDecoder, cb: LoadCallbacks, total: number | undefined): void {
  if (!decoder.rollout) return;
  requirePoseFields(decoder.rollout);
  cb.onHeader(decoder.rollout);
  cb.onFrames(decoder.rollout, decoder.bytesReceived, total);
}

export interface LiveCallbacks {
  /** A run started (a new rollout, frames to follow). */
  onRun(rollout: Rollout): void;
  onFrames(rollout: Rollout): void;
  /** The run ended (summary: its metrics). */
  onEnd(rollout: Rollout, summary: Record<string, unknown>): void;
  onError(message: string): void;
  onOpen?(): void;
}

/**
 * Follow a live run: Server-Sent Events `run` (JSON header), `frames` (base64 of whole
 * float32 frames, the file's frame layout) and `end` (JSON summary). Returns a function that
 * closes the connection.
 */
export function followLive(url: string, cb: LiveCallbacks): () => void {
  const source = new EventSource(url);
  let current: Rollout | null = null;
  let runs = 0;
  let ended = false;
  source.addEventListener("open", () => cb.onOpen?.());
  source.addEventListener("run", (e) => {
    try {
      current = liveRollout(JSON.parse((e as MessageEvent).data), `live run ${++runs}`);
      requirePoseFields(current);
      ended = false;
      cb.onRun(current);
    } catch (exc) {
      current = null;
      cb.onError(`live run: ${(exc as Error).message}`);
    }
  });
  source.addEventListener("frames", (e) => {
    if (!current) return;
    try {
      current.appendBytes(base64ToBytes((e as MessageEvent).data));
      cb.onFrames(current);
    } catch (exc) {
      cb.onError(`live run: ${(exc as Error).message}`);
    }
  });
  source.addEventListener("end", (e) => {
    if (!current) return;
    current.complete = true;
    ended = true;
    cb.onEnd(current, JSON.parse((e as MessageEvent).data || "{}"));
  });
  source.addEventListener("bye", () => {
    // The server is stopping: do not reconnect.
    source.close();
    cb.onError(ended ? "the live server stopped (the run above is complete)" : "the live server stopped");
  });
  source.addEventListener("error", () => {
    if (source.readyState === EventSource.CLOSED) cb.onError("lost the connection to the live server");
  });
  return () => source.close();
}
