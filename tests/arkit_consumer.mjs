// A real consumer of our ARKit GLB: three.js's GLTFLoader in headless Chromium (tests/test_arkit.py).
// node tests/arkit_consumer.mjs URL GLB_PATH CHROMIUM TIMES_JSON -> one JSON line:
// {names: [...morphTargetDictionary keys], values: {time: {name: weight, quaternion: [x, y, z, w]}}, error}
import { chromium } from 'playwright-core';
import { readFileSync } from 'node:fs';

const [url, glbPath, chromePath, timesJson] = process.argv.slice(2);
const times = JSON.parse(timesJson);
const browser = await chromium.launch({ executablePath: chromePath, headless: true, args: ['--no-sandbox'] });
const out = { error: null };
try {
  const page = await browser.newPage();
  await page.goto(url + '/');                          // the service's page: its importmap serves three.js locally
  const b64 = readFileSync(glbPath).toString('base64');
  Object.assign(out, await page.evaluate(async ([b64, times]) => {
    const THREE = await import('three');
    const { GLTFLoader } = await import('three/addons/loaders/GLTFLoader.js');
    const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
    const gltf = await new GLTFLoader().parseAsync(bytes.buffer, '');
    let mesh = null;
    gltf.scene.traverse((o) => { if (o.isMesh && o.morphTargetDictionary) mesh = o; });
    const names = Object.keys(mesh.morphTargetDictionary);
    const mixer = new THREE.AnimationMixer(gltf.scene);
    const action = mixer.clipAction(gltf.animations[0]);
    action.play();
    const values = {};
    for (const t of times) {
      mixer.setTime(t);
      values[t] = {};
      for (const n of ['jawOpen', 'mouthClose', 'mouthPressLeft', 'mouthPressRight', 'eyeBlinkLeft', 'eyeBlinkRight'])
        values[t][n] = mesh.morphTargetInfluences[mesh.morphTargetDictionary[n]];
      values[t].quaternion = mesh.quaternion.toArray();  // the head track turns the mesh's node
    }
    return { names, values, hasNormals: !!mesh.geometry.attributes.normal,
             morphNormals: !!(mesh.geometry.morphAttributes.normal && mesh.geometry.morphAttributes.normal.length),
             clip: gltf.animations[0].name, fps: gltf.asset && gltf.asset.extras ? gltf.asset.extras.fps : null };
  }, [b64, times]));
} catch (e) {
  out.error = String(e && e.stack || e);
} finally {
  await browser.close();
}
console.log(JSON.stringify(out));
