// Fails the browser tests with one line, not a stack, when this Node.js is older than the
// installed playwright-core accepts (its package.json "engines"), or when playwright-core is
// not installed. Loaded first: by `node --require` in the ctest command and by harness.mjs.
// Plain CommonJS with nothing newer than Node.js 10 knows, so that an old one can read it.
'use strict';
const fs = require('fs');
const path = require('path');

const webDir = process.env.SELFTUNE_WEB_DIR || path.resolve(__dirname, '../../web');
const manifest = path.join(webDir, 'node_modules', 'playwright-core', 'package.json');

function fail(message) {
  console.error(`browser tests: ${message}`);
  process.exit(1);
}

// Whether version (x.y.z) satisfies an npm range made of >=, >, <=, <, = comparators
// (space-separated: all must hold; `||`: any set). null for a range it does not understand.
function satisfies(version, range) {
  const parse = (s) => s.split('.').map(Number).concat([0, 0, 0]).slice(0, 3);
  const cmp = (a, b) => a[0] - b[0] || a[1] - b[1] || a[2] - b[2];
  const v = parse(version);
  let understood = true;
  const ok = range.split('||').some((set) => set.trim().split(/\s+/).every((c) => {
    const m = /^(>=|<=|>|<|=)?v?(\d+(?:\.\d+){0,2})$/.exec(c);
    if (!m) { understood = false; return false; }
    const d = cmp(v, parse(m[2]));
    switch (m[1]) {
      case '>=': return d >= 0;
      case '<=': return d <= 0;
      case '>': return d > 0;
      case '<': return d < 0;
      default: return d === 0;
    }
  }));
  return understood ? ok : null;
}

if (!fs.existsSync(manifest)) fail(`playwright-core is not installed in ${path.dirname(path.dirname(manifest))} (scripts/install-deps installs it)`);
const pkg = JSON.parse(fs.readFileSync(manifest, 'utf8'));
const range = pkg.engines && pkg.engines.node;
if (range && satisfies(process.versions.node, range) === false) {
  fail(`Node.js ${process.versions.node} is too old for playwright-core ${pkg.version}, which needs node ${range}`
    + " (the README's set-up section says which Node.js to use)");
}
