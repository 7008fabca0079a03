// Validates a GLB with the Khronos glTF-Validator (npm `gltf-validator`) and prints its
// report's issue counts and messages as JSON: node validate_gltf.js NODE_MODULES_DIR FILE.glb
const validator = require(require("path").join(process.argv[2], "gltf-validator"));
const data = new Uint8Array(require("fs").readFileSync(process.argv[3]));
validator
  .validateBytes(data, { maxIssues: 500 })
  .then((report) => console.log(JSON.stringify(report.issues)))
  .catch((e) => {
    console.error(String(e));
    process.exit(1);
  });
