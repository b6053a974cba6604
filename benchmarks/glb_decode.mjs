// Decode a GLB as three.js does (GLTFLoader + MeshoptDecoder, in node: no textures in our files) and print the
// mesh's positions and morph displacements in metres, the node transforms applied (benchmarks/formats.py).
// node benchmarks/glb_decode.mjs FILE.glb -> {names, base: [[x,y,z]...], targets: [[[dx,dy,dz]...]...]}
import { readFileSync } from 'node:fs';
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { MeshoptDecoder } from 'three/addons/libs/meshopt_decoder.module.js';

const data = readFileSync(process.argv[2]);
const loader = new GLTFLoader().setMeshoptDecoder(MeshoptDecoder);
const gltf = await loader.parseAsync(data.buffer.slice(data.byteOffset, data.byteOffset + data.byteLength), '');
let mesh = null;
gltf.scene.traverse((o) => { if (o.isMesh) mesh = o; });
gltf.scene.updateMatrixWorld(true);
const m = mesh.matrixWorld;
const lin = new THREE.Matrix3().setFromMatrix4(m);
const read = (attr, point) => {
  const out = [];
  const v = new THREE.Vector3();
  for (let i = 0; i < attr.count; i++) {
    v.fromBufferAttribute(attr, i);
    if (point) v.applyMatrix4(m); else v.applyMatrix3(lin);
    out.push([v.x, v.y, v.z]);
  }
  return out;
};
const g = mesh.geometry;
console.log(JSON.stringify({
  names: Object.keys(mesh.morphTargetDictionary || {}),
  index: g.index ? Array.from(g.index.array) : null,
  base: read(g.attributes.position, true),
  targets: (g.morphAttributes.position || []).map((a) => read(a, false)),
  clips: gltf.animations.map((c) => c.name),
}));
