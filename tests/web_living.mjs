// Headless Chromium drives the web page's living-face controls (tests/test_web.py starts the server):
// node tests/web_living.mjs URL KEY AUDIO_PATH CHROMIUM -> one JSON line: the living-face fields the page sent
// (state.living), and per frame the eyeBlinkLeft morph influence and the face node's quaternion as three.js
// plays the GLB.
import { chromium } from 'playwright-core';

const [url, key, audioPath, chromePath] = process.argv.slice(2);
const result = { ok: false, logs: [] };
const browser = await chromium.launch({
  executablePath: chromePath, headless: true,
  args: ['--no-sandbox', '--use-angle=swiftshader', '--enable-unsafe-swiftshader', '--ignore-gpu-blocklist'],
});
try {
  const page = await browser.newPage({ viewport: { width: 1000, height: 1500 } });
  page.on('pageerror', (e) => result.logs.push(`pageerror: ${e.message}`));
  await page.goto(url + '/');
  await page.fill('#api-key', key);
  await page.click('#save-key');
  await page.waitForFunction(() => document.getElementById('key-status').textContent.includes('accepted'), null, { timeout: 20000 });
  await page.setInputFiles('#speech-file', audioPath);
  await page.check('#gestures-on');
  await page.fill('#gesture-seed', '0');
  await page.selectOption('#emotion', 'joy');
  await page.fill('#emotion-intensity', '1');
  await page.click('#animate');
  await page.waitForFunction(() => (window.__imitator.mixer && window.__imitator.duration > 0) || window.__imitator.error,
    null, { timeout: 90000 });
  Object.assign(result, await page.evaluate(() => {
    const s = window.__imitator, mesh = s.mesh, dict = mesh.morphTargetDictionary;
    const blink = [], quaternion = [];
    for (let t = 0; t < s.duration; t += 1 / 30) {
      s.mixer.setTime(t);
      blink.push(dict.eyeBlinkLeft === undefined ? null : mesh.morphTargetInfluences[dict.eyeBlinkLeft]);
      quaternion.push(mesh.quaternion.toArray());
    }
    return { error: s.error || null, names: Object.keys(dict), blink, quaternion, sent: s.living,
             intensityLabel: document.getElementById('emotion-intensity-value').textContent };
  }));
  result.ok = true;
} catch (e) {
  result.exception = String(e && e.stack || e);
} finally {
  await browser.close();
}
console.log(JSON.stringify(result));
