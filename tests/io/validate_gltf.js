// Validate a glTF / GLB file with the Khronos glTF validator; prints its JSON report.
// Usage: node validate_gltf.js <path to the gltf-validator package> <asset>
const fs = require("fs");
const validator = require(process.argv[2]);
const asset = fs.readFileSync(process.argv[3]);
validator
  .validateBytes(new Uint8Array(asset), { maxIssues: 100 })
  .then((report) => console.log(JSON.stringify(report)))
  .catch((error) => {
    console.error(String(error));
    process.exit(2);
  });
