// A real consumer of our VRM Animation: three.js + @pixiv/three-vrm + @pixiv/three-vrm-animation in headless
// Chromium (tests/test_vrma.py). The page's modules are served from node_modules through Playwright's routing.
// node tests/vrma_consumer.mjs VRM_PATH VRMA_PATH CHROMIUM TIMES_JSON -> one JSON line:
// {presets: [...the VRMA's expression names], values: {time: {expression: weight, morph_aa, headQuat}}, error}
import { chromium } from 'playwright-core';
import { readFileSync } from 'node:fs';
import { dirname, join } from 'node:path';
import { fileURLToPath } from 'node:url';

const [vrmPath, vrmaPath, chromePath, timesJson] = process.argv.slice(2);
const times = JSON.parse(timesJson);
const modules = join(dirname(fileURLToPath(import.meta.url)), '..', 'node_modules');
const ORIGIN = 'http://imitator.test';
const page_html = `<!doctype html><html><head><script type="importmap">${JSON.stringify({ imports: {
  three: '/node_modules/three/build/three.module.js',
  'three/addons/': '/node_modules/three/examples/jsm/',
  '@pixiv/three-vrm': '/node_modules/@pixiv/three-vrm/lib/three-vrm.module.js',
  '@pixiv/three-vrm-animation': '/node_modules/@pixiv/three-vrm-animation/lib/three-vrm-animation.module.js',
} })}</script></head><body></body></html>`;

const browser = await chromium.launch({ executablePath: chromePath, headless: true, args: ['--no-sandbox'] });
const out = { error: null, warnings: [] };
try {
  const page = await browser.newPage();
  page.on('console', (m) => { if (m.type() === 'warning' || m.type() === 'error') out.warnings.push(m.text()); });
  await page.route(ORIGIN + '/**', (route) => {
    const path = new URL(route.request().url()).pathname;
    if (path === '/') return route.fulfill({ contentType: 'text/html', body: page_html });
    if (path.startsWith('/node_modules/') && !path.includes('..'))
      return route.fulfill({ contentType: 'text/javascript', body: readFileSync(join(modules, path.slice(14))) });
    return route.fulfill({ status: 404, body: 'not found' });
  });
  await page.goto(ORIGIN + '/');
  const vrmB64 = readFileSync(vrmPath).toString('base64');
  const vrmaB64 = readFileSync(vrmaPath).toString('base64');
  Object.assign(out, await page.evaluate(async ([vrmB64, vrmaB64, times]) => {
    const THREE = await import('three');
    const { GLTFLoader } = await import('three/addons/loaders/GLTFLoader.js');
    const { VRMLoaderPlugin } = await import('@pixiv/three-vrm');
    const { VRMAnimationLoaderPlugin, createVRMAnimationClip } = await import('@pixiv/three-vrm-animation');
    const buf = (b64) => Uint8Array.from(atob(b64), (c) => c.charCodeAt(0)).buffer;
    const loader = new GLTFLoader();
    loader.register((p) => new VRMLoaderPlugin(p));
    loader.register((p) => new VRMAnimationLoaderPlugin(p));
    const vrm = (await loader.parseAsync(buf(vrmB64), '')).userData.vrm;
    const anims = (await loader.parseAsync(buf(vrmaB64), '')).userData.vrmAnimations;
    if (!vrm) throw new Error('three-vrm did not load the VRM');
    if (!anims || !anims.length) throw new Error('three-vrm-animation found no VRM animation');
    const clip = createVRMAnimationClip(anims[0], vrm);
    const presets = [...anims[0].expressionTracks.preset.keys()];
    const custom = [...anims[0].expressionTracks.custom.keys()];
    const mixer = new THREE.AnimationMixer(vrm.scene);
    const action = mixer.clipAction(clip);
    action.setLoop(THREE.LoopOnce, 1);  // a repeating clip would wrap its last frame's time to 0
    action.clampWhenFinished = true;
    action.play();
    let mesh = null;
    vrm.scene.traverse((o) => { if (o.isMesh && o.morphTargetInfluences) mesh = o; });
    const values = {};
    for (const t of times) {
      mixer.setTime(t);
      vrm.update(0);  // expressions -> morph weights, normalized bones -> raw bones
      const v = {};
      for (const e of presets) v[e] = vrm.expressionManager.getValue(e);
      v.morph_aa = mesh.morphTargetInfluences[mesh.morphTargetDictionary
        ? mesh.morphTargetDictionary.aa ?? 0 : 0];
      v.headQuat = vrm.humanoid.getNormalizedBoneNode('head').quaternion.toArray();
      const fwd = new THREE.Vector3(0, 0, 1).applyQuaternion(vrm.humanoid.getRawBoneNode('head').getWorldQuaternion(new THREE.Quaternion()));
      v.headForward = fwd.toArray();
      values[t] = v;
    }
    return { presets, custom, values, duration: clip.duration, tracks: clip.tracks.map((k) => k.name) };
  }, [vrmB64, vrmaB64, times]));
} catch (e) {
  out.error = String(e && e.stack || e);
} finally {
  await browser.close();
}
console.log(JSON.stringify(out));
