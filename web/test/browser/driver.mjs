// A small line-oriented driver of headless Chromium (playwright-core + Debian's chromium),
// used by the Python browser tests (tests/test_view_browser.py): each stdin line is a JSON
// command {id, cmd, ...}; each reply is one stdout line {id, ok, result | error}.
// Stdin closing closes the browser.
import { chromium } from "playwright-core";
import { createInterface } from "node:readline";
import { mkdtempSync, rmSync } from "node:fs";
import { tmpdir } from "node:os";
import { join } from "node:path";

const executablePath = process.env.ACTNET_CHROMIUM || "/usr/bin/chromium";
const ARGS = [
  "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
  "--disable-background-networking", "--disable-component-update", "--disable-sync",
  "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--disable-dev-shm-usage",
];
// A fresh profile per run (persistent context so the folder is ours to remove).
const profile = mkdtempSync(join(tmpdir(), "actnet-chromium-"));
const context = await chromium.launchPersistentContext(profile, { executablePath, headless: true, args: ARGS, viewport: { width: 1280, height: 720 } });
for (const p of context.pages()) await p.close();
const pages = new Map();
let nextPage = 1;

// Collected before any page script runs: long main-thread tasks (ms).
const INIT = `window.__longtasks = [];
try { new PerformanceObserver((l) => { for (const e of l.getEntries()) window.__longtasks.push(e.duration); })
  .observe({ type: "longtask", buffered: true }); } catch (e) {}`;

const commands = {
  async open({ url, width = 1280, height = 720, throttle }) {
    const page = await context.newPage();
    await page.setViewportSize({ width, height });
    const id = nextPage++;
    const entry = { page, console: [] };
    pages.set(id, entry);
    page.on("console", (m) => entry.console.push({ type: m.type(), text: m.text() }));
    page.on("pageerror", (e) => entry.console.push({ type: "pageerror", text: String(e && e.stack || e) }));
    await page.addInitScript(INIT);
    if (throttle) {
      const cdp = await context.newCDPSession(page);
      await cdp.send("Network.enable");
      await cdp.send("Network.emulateNetworkConditions", {
        offline: false, latency: throttle.latencyMs ?? 0, downloadThroughput: throttle.downloadBps, uploadThroughput: -1,
      });
    }
    await page.goto(url, { waitUntil: "load" });
    return { page: id };
  },
  async eval({ page, expr }) {
    return await get(page).evaluate(expr);
  },
  async wait({ page, expr, timeout_ms = 20000 }) {
    const handle = await get(page).waitForFunction(expr, null, { timeout: timeout_ms, polling: 50 });
    return await handle.jsonValue();
  },
  async click({ page, selector, position }) {
    await get(page).click(selector, position ? { position } : {});
    return true;
  },
  async upload({ page, selector, path }) {
    await get(page).setInputFiles(selector, path);
    return true;
  },
  async press({ page, key }) {
    await get(page).keyboard.press(key);
    return true;
  },
  async screenshot({ page, path, selector }) {
    const p = get(page);
    if (selector) await p.locator(selector).screenshot({ path });
    else await p.screenshot({ path });
    return path;
  },
  async console({ page }) {
    return pages.get(page).console;
  },
  async close({ page }) {
    await get(page).close();
    pages.delete(page);
    return true;
  },
};

function get(id) {
  const entry = pages.get(id);
  if (!entry) throw new Error(`no page ${id}`);
  return entry.page;
}

const send = (obj) => process.stdout.write(JSON.stringify(obj) + "\n");
send({ ready: true, browser: context.browser()?.version() ?? "chromium" });

const rl = createInterface({ input: process.stdin });
let queue = Promise.resolve();
rl.on("line", (line) => {
  queue = queue.then(async () => {
    let msg;
    try {
      msg = JSON.parse(line);
      const fn = commands[msg.cmd];
      if (!fn) throw new Error(`unknown command ${msg.cmd}`);
      send({ id: msg.id, ok: true, result: (await fn(msg)) ?? null });
    } catch (e) {
      send({ id: msg?.id, ok: false, error: String(e && e.message || e) });
    }
  });
});
rl.on("close", async () => {
  await queue;
  await context.close();
  rmSync(profile, { recursive: true, force: true });
  process.exit(0);
});
