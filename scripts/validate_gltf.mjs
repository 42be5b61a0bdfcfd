// Validate a glTF 2.0 file (.glb or .gltf) with the Khronos glTF validator and print its JSON
// report (report.issues.numErrors, numWarnings, messages, ...) on stdout.
//
//   node scripts/validate_gltf.mjs FILE.glb
//
// The validator is the npm package `gltf-validator`, installed by scripts/setup_node_tools.sh
// into .tools/node (override the folder with GLTF_VALIDATOR_DIR=/path/to/node_modules/gltf-validator).
// Exit status: 0 no errors, 1 the asset has errors, 2 usage / setup problem.
import { readFile } from 'node:fs/promises';
import { createRequire } from 'node:module';
import path from 'node:path';
import { fileURLToPath } from 'node:url';

const here = path.dirname(fileURLToPath(import.meta.url));
const pkg = process.env.GLTF_VALIDATOR_DIR
  || path.join(here, '..', '.tools', 'node', 'node_modules', 'gltf-validator');

const file = process.argv[2];
if (!file) {
  console.error('usage: node scripts/validate_gltf.mjs FILE.glb');
  process.exit(2);
}

let validator;
try {
  validator = createRequire(import.meta.url)(pkg);
} catch (err) {
  console.error(`validate_gltf: gltf-validator not found at ${pkg}; run bash scripts/setup_node_tools.sh`);
  process.exit(2);
}

let bytes;
try {
  bytes = new Uint8Array(await readFile(file));
} catch (err) {
  console.error(`validate_gltf: ${file}: ${err.message}`);
  process.exit(2);
}

const dir = path.dirname(path.resolve(file));
const report = await validator.validateBytes(bytes, {
  uri: path.basename(file),
  maxIssues: 0,
  writeTimestamp: false,
  externalResourceFunction: (uri) =>
    readFile(path.resolve(dir, decodeURIComponent(uri))).then((b) => new Uint8Array(b)),
});
report.validatorVersion = validator.version();
process.stdout.write(JSON.stringify(report, null, 2) + '\n');
process.exit(report.issues.numErrors > 0 ? 1 : 0);
