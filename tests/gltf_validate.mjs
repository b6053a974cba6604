// Validate a glTF/GLB file with the Khronos glTF-Validator (npm `gltf-validator`, root package.json).
// Usage: node tests/gltf_validate.mjs FILE.glb   -> prints the JSON report; exit 0 if it has no errors, 1 if it does.
import { readFileSync } from "node:fs";
import { createRequire } from "node:module";
import { basename } from "node:path";

const require = createRequire(import.meta.url);
const validator = require("gltf-validator");
const file = process.argv[2];
if (!file) {
  console.error("usage: node tests/gltf_validate.mjs FILE.glb");
  process.exit(2);
}
const report = await validator.validateBytes(new Uint8Array(readFileSync(file)), { uri: basename(file), maxIssues: 100 });
console.log(JSON.stringify(report));
process.exit(report.issues.numErrors > 0 ? 1 : 0);
