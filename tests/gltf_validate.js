// Validate .glb files with the Khronos glTF-Validator (npm package gltf-validator).
// Usage: node gltf_validate.js VALIDATOR_MODULE_DIR FILE.glb...
// Prints one JSON line per file: {file, numErrors, numWarnings, numInfos, numHints, messages}.
"use strict";
const fs = require("fs");
const path = require("path");

async function main() {
  const [moduleDir, ...files] = process.argv.slice(2);
  if (!moduleDir || files.length === 0) {
    console.error("usage: node gltf_validate.js VALIDATOR_MODULE_DIR FILE.glb...");
    process.exit(2);
  }
  const validator = require(path.resolve(moduleDir));
  for (const file of files) {
    const report = await validator.validateBytes(new Uint8Array(fs.readFileSync(file)), {
      uri: path.basename(file),
      maxIssues: 0,
      writeTimestamp: false,
    });
    const issues = report.issues;
    console.log(JSON.stringify({
      file,
      validatorVersion: report.validatorVersion,
      numErrors: issues.numErrors,
      numWarnings: issues.numWarnings,
      numInfos: issues.numInfos,
      numHints: issues.numHints,
      messages: issues.messages.slice(0, 20),
    }));
  }
}

main().catch((err) => {
  console.error(String(err));
  process.exit(1);
});
