// Khronos glTF validator on one .glb/.gltf file: prints its JSON report to stdout.
// Usage: node validate_gltf.js FILE
const fs = require("fs");
const validator = require("gltf-validator");

const file = process.argv[2];
validator
  .validateBytes(new Uint8Array(fs.readFileSync(file)), { maxIssues: 200 })
  .then((report) => console.log(JSON.stringify(report)))
  .catch((err) => {
    console.error(`${file}: ${err}`);
    process.exit(3);
  });
