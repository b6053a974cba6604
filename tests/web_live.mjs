// Headless Chromium, live mode: a WAV file plays as the microphone (Chromium's fake capture device),
// the page streams it to /v1/stream and drives the face's morph targets with the frames that come back.
// node tests/web_live.mjs URL KEY WAV CHROMIUM [LATENCY] -> prints one JSON line. LATENCY: a value of the
// page's #live-latency select ("lookahead_ms,block_ms"); the page's default when left out.
import { chromium } from 'playwright-core';

const [url, key, wavPath, chromePath, latency] = process.argv.slice(2);
const logs = [];
const result = { ok: false, logs };
const browser = await chromium.launch({
  executablePath: chromePath, headless: true,
  args: ['--no-sandbox', '--use-angle=swiftshader', '--enable-unsafe-swiftshader', '--ignore-gpu-blocklist',
         '--autoplay-policy=no-user-gesture-required', '--use-fake-ui-for-media-stream',
         '--use-fake-device-for-media-stream', `--use-file-for-fake-audio-capture=${wavPath}`],
});
try {
  const context = await browser.newContext({ viewport: { width: 1000, height: 1500 } });
  await context.grantPermissions(['microphone'], { origin: url });
  const page = await context.newPage();
  page.on('console', (m) => logs.push(`${m.type()}: ${m.text()}`));
  page.on('pageerror', (e) => logs.push(`pageerror: ${e.message}`));
  await page.goto(url + '/');
  await page.fill('#api-key', key);
  await page.click('#save-key');
  await page.waitForFunction(() => document.getElementById('key-status').textContent.includes('accepted'), null, { timeout: 20000 });
  if (latency) await page.selectOption('#live-latency', latency);
  await page.click('#live');
  await page.waitForFunction(() => (window.__imitator.live && window.__imitator.live.frames >= 60) || window.__imitator.error,
    null, { timeout: 60000, polling: 100 });
  result.error = await page.evaluate(() => window.__imitator.error);
  const sample = () => page.evaluate(() => Array.from(window.__imitator.mesh.morphTargetInfluences));
  const seen = [];
  for (let i = 0; i < 10; i++) { seen.push(await sample()); await page.waitForTimeout(100); }
  result.frames = await page.evaluate(() => window.__imitator.live.frames);
  result.shown = await page.evaluate(() => window.__imitator.live.shown);
  result.names = await page.evaluate(() => window.__imitator.live.names.length);
  result.header = await page.evaluate(() => window.__imitator.live.header);
  result.morph_targets = seen[0].length;
  result.weights_change = seen.slice(1).reduce((s, w, j) => s + w.reduce((a, v, i) => a + Math.abs(v - seen[j][i]), 0), 0);
  result.status = await page.textContent('#live-status');
  await page.click('#live');                                  // stop
  result.stopped = await page.evaluate(() => window.__imitator.live === null);
  result.ok = true;
} catch (e) {
  result.exception = String(e && e.stack || e);
} finally {
  await browser.close();
}
console.log(JSON.stringify(result));
