// Headless Chromium drives the web page (tests/test_web.py starts the server):
// node tests/web_smoke.mjs URL KEY AUDIO_PATH CHROMIUM OUT_DIR  -> prints one JSON line.
import { chromium } from 'playwright-core';

const [url, key, audioPath, chromePath, outDir, videoPath] = process.argv.slice(2);
const logs = [];
const result = { ok: false, logs };
const browser = await chromium.launch({
  executablePath: chromePath, headless: true,
  args: ['--no-sandbox', '--use-angle=swiftshader', '--enable-unsafe-swiftshader', '--ignore-gpu-blocklist',
         '--autoplay-policy=no-user-gesture-required'],
});
try {
  const page = await browser.newPage({ viewport: { width: 1000, height: 1500 } });
  page.on('console', (m) => logs.push(`${m.type()}: ${m.text()}`));
  page.on('pageerror', (e) => logs.push(`pageerror: ${e.message}`));
  page.on('response', (r) => { if (r.status() >= 400) logs.push(`http ${r.status()} ${r.url()}`); });
  const external = [];
  page.on('request', (r) => { if (!r.url().startsWith(url) && !r.url().startsWith('blob:') && !r.url().startsWith('data:')) external.push(r.url()); });
  await page.goto(url + '/');
  await page.fill('#api-key', key);
  await page.click('#save-key');
  await page.waitForFunction(() => document.getElementById('key-status').textContent.includes('accepted'), null, { timeout: 20000 });
  result.session_key = await page.evaluate(() => sessionStorage.getItem('imitatorApiKey'));
  await page.fill('#profile-name', 'Browser');
  await page.click('#create-profile');
  await page.waitForFunction(() => document.getElementById('profile-select').value !== '', null, { timeout: 20000 });
  result.profile = await page.evaluate(() => document.getElementById('profile-select').value);
  await page.setInputFiles('#speech-file', audioPath);
  await page.click('#animate');
  await page.waitForFunction(() => (window.__imitator.mixer && window.__imitator.duration > 0) || window.__imitator.error,
    null, { timeout: 90000 });
  result.error = await page.evaluate(() => window.__imitator.error);
  result.duration = await page.evaluate(() => window.__imitator.duration);
  result.anim_status = await page.textContent('#anim-status');
  result.morph_targets = await page.evaluate(() => (window.__imitator.mesh?.morphTargetInfluences || []).length);
  await page.waitForTimeout(500);
  await page.locator('#viewer canvas').screenshot({ path: `${outDir}/still.png` });
  const w0 = await page.evaluate(() => Array.from(window.__imitator.mesh.morphTargetInfluences));
  const r0 = await page.evaluate(() => window.__imitator.renders);
  await page.click('#play');
  const t0 = await page.evaluate(() => window.__imitator.playhead);
  // Wait on the playback itself, not on wall-clock time: on a loaded machine the audio clock can take a
  // while to start. Time out (and report what was reached) after 30 s.
  await page.waitForFunction(([p0, n0]) => window.__imitator.playhead - p0 > 0.35 && window.__imitator.renders - n0 > 6,
                             [t0, r0], { timeout: 30000, polling: 50 }).catch(() => {});
  const t1 = await page.evaluate(() => window.__imitator.playhead);
  await page.locator('#viewer canvas').screenshot({ path: `${outDir}/playing.png` });
  const w1 = await page.evaluate(() => Array.from(window.__imitator.mesh.morphTargetInfluences));
  const r1 = await page.evaluate(() => window.__imitator.renders);
  Object.assign(result, {
    playhead: [t0, t1], renders: r1 - r0, audio_clock: await page.evaluate(() => window.__imitator.usingAudioClock),
    weights_change: w0.reduce((s, v, i) => s + Math.abs(v - w1[i]), 0),
  });
  if (videoPath) {   // enrolment upload from the page: the answer (here a problem) is shown to the user
    await page.setInputFiles('#enrol-file', videoPath);
    await page.click('#upload-enrol');
    await page.waitForFunction(() => document.getElementById('job-status').classList.contains('error') ||
      /done|failed/.test(document.getElementById('job-status').textContent), null, { timeout: 30000 });
    result.enrol_status = await page.textContent('#job-status');
  }
  await page.screenshot({ path: `${outDir}/page.png`, fullPage: true });
  Object.assign(result, { external, ok: true });
} catch (e) {
  result.exception = String(e && e.stack || e);
} finally {
  await browser.close();
}
console.log(JSON.stringify(result));
