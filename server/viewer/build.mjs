// Vendors the three.js files the viewer uses into static/vendor/three/, from the
// version package-lock.json pins (`npm ci && npm run build`). The copies are
// committed, so `pip install` works offline and the page never fetches a script
// from the internet.
import { copyFileSync, mkdirSync, readFileSync } from 'node:fs';
import { dirname, join } from 'node:path';
import { fileURLToPath } from 'node:url';

const here = dirname(fileURLToPath(import.meta.url));
const three = join(here, 'node_modules', 'three');
const out = join(here, 'static', 'vendor', 'three');
const files = {
	'build/three.module.js': 'three.module.js',
	'build/three.core.js': 'three.core.js', // imported by three.module.js
	'examples/jsm/loaders/BVHLoader.js': 'BVHLoader.js',
	'examples/jsm/controls/OrbitControls.js': 'OrbitControls.js',
	'LICENSE': 'LICENSE',
};

mkdirSync(out, { recursive: true });
for (const [from, to] of Object.entries(files)) copyFileSync(join(three, from), join(out, to));
const { version } = JSON.parse(readFileSync(join(three, 'package.json'), 'utf8'));
console.log(`vendored three ${version} into ${out}`);
