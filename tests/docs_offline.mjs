// /docs with the network closed: every request that does not go to the service is aborted and recorded.
// node tests/docs_offline.mjs URL CHROMIUM -> one JSON line {title, operations, external, error}
import { chromium } from 'playwright-core';

const [url, chromePath] = process.argv.slice(2);
const browser = await chromium.launch({ executablePath: chromePath, headless: true, args: ['--no-sandbox'] });
const out = { external: [], error: null };
try {
  const page = await browser.newPage();
  await page.route('**/*', (route) => {
    const u = route.request().url();
    if (u.startsWith(url) || u.startsWith('data:') || u.startsWith('blob:')) return route.continue();
    out.external.push(u);
    return route.abort();
  });
  await page.goto(url + '/docs');
  await page.waitForSelector('.swagger-ui .info .title', { timeout: 30000 });
  out.title = await page.textContent('.swagger-ui .info .title');
  await page.waitForSelector('.opblock', { timeout: 30000 });
  out.operations = await page.locator('.opblock').count();
} catch (e) {
  out.error = String(e && e.message || e);
} finally {
  await browser.close();
}
console.log(JSON.stringify(out));
