// The handprior viewer: drop a BVH clip, its hands are completed by this server
// (POST /v1/complete, or streamed live over /v1/stream) and drawn in 3D.
// three.js (BVHLoader, SkeletonHelper, OrbitControls) is vendored next to this file.
import * as THREE from 'three';
import { BVHLoader } from './vendor/three/BVHLoader.js';
import { OrbitControls } from './vendor/three/OrbitControls.js';

const $ = (id) => document.getElementById(id);
const FINGER = /(thumb|index|middle|ring|pinky|little)/i;
const BODY_COLOR = new THREE.Color(0xb8c0cc);
const HAND_COLORS = { captured: new THREE.Color(0x5ab0ff), generated: new THREE.Color(0xf0a030) };

// --- scene -------------------------------------------------------------------------

const stage = $('stage');
// preserveDrawingBuffer: screenshots (and the tests') read the canvas after a frame.
const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio);
stage.appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x1c1f24);
const camera = new THREE.PerspectiveCamera(40, 1, 0.01, 1e5);
const controls = new OrbitControls(camera, renderer.domElement);
let grid = null;

function resize() {
	const { clientWidth: w, clientHeight: h } = stage;
	renderer.setSize(w, h, false);
	camera.aspect = w / Math.max(h, 1);
	camera.updateProjectionMatrix();
}
window.addEventListener('resize', resize);
resize();

// --- a figure: one skeleton with its animation ---------------------------------------------

function parseBvh(text) {
	const { skeleton, clip } = new BVHLoader().parse(text);
	// Names such as "mixamorig:LeftHand" hold characters animation bindings reserve:
	// rename the bones and their tracks the same way, keep the real name in userData.
	for (const bone of skeleton.bones) {
		bone.userData.name = bone.name;
		bone.name = THREE.PropertyBinding.sanitizeNodeName(bone.name);
	}
	for (const track of clip.tracks) {
		const dot = track.name.lastIndexOf('.');
		track.name = THREE.PropertyBinding.sanitizeNodeName(track.name.slice(0, dot)) + track.name.slice(dot);
	}
	const frameTime = parseFloat((text.match(/Frame Time:\s*([\d.eE+-]+)/) || [])[1]) || 1 / 30;
	const frames = parseInt((text.match(/Frames:\s*(\d+)/) || [])[1] || '0', 10);
	return { skeleton, clip, frameTime, frames };
}

function isHandBone(bone) {
	const name = bone.userData.name || bone.name;
	if (name === 'ENDSITE') return bone.parent && isHandBone(bone.parent);
	return FINGER.test(name);
}

class Figure {
	constructor(parsed, kind, label) {
		this.kind = kind;
		this.label = label;
		this.frameTime = parsed.frameTime;
		this.frames = parsed.frames;
		this.group = new THREE.Group();
		this.root = parsed.skeleton.bones[0];
		this.group.add(this.root);
		this.mixer = new THREE.AnimationMixer(this.root);
		this.mixer.clipAction(parsed.clip).play();
		this.afterPose = null; // live mode: hand rotations applied over the body's pose
		scene.add(this.group);
		this.rebuild();
	}

	rebuild() {
		// Bones can be added (live mode adds the hand joints a rig lacks): redraw them all.
		if (this.helper) scene.remove(this.helper, this.points);
		this.bones = [];
		this.root.traverse((o) => { if (o.isBone) this.bones.push(o); });
		this.hand = this.bones.filter(isHandBone);
		this.helper = new THREE.SkeletonHelper(this.root);
		this.helper.setColors(BODY_COLOR, BODY_COLOR);
		const colors = new Float32Array(this.bones.length * 3);
		this.bones.forEach((b, i) => (isHandBone(b) ? HAND_COLORS[this.kind] : BODY_COLOR).toArray(colors, 3 * i));
		const geometry = new THREE.BufferGeometry();
		geometry.setAttribute('position', new THREE.BufferAttribute(new Float32Array(this.bones.length * 3), 3));
		geometry.setAttribute('color', new THREE.BufferAttribute(colors, 3));
		this.points = new THREE.Points(geometry, new THREE.PointsMaterial({ size: 6, sizeAttenuation: false, vertexColors: true }));
		this.points.frustumCulled = false;
		// Both draw world positions, so they hang off the scene, not the (moved) group.
		scene.add(this.helper, this.points);
	}

	setFrame(frame) {
		this.mixer.setTime(frame * this.frameTime);
		if (this.afterPose) this.afterPose(frame);
		this.group.updateMatrixWorld(true);
		const pos = this.points.geometry.attributes.position;
		const v = new THREE.Vector3();
		this.bones.forEach((b, i) => { b.getWorldPosition(v); pos.setXYZ(i, v.x, v.y, v.z); });
		pos.needsUpdate = true;
	}

	worldPositions(bones) {
		const v = new THREE.Vector3();
		return bones.map((b) => b.getWorldPosition(v).toArray());
	}

	dispose() {
		scene.remove(this.group, this.helper, this.points);
	}
}

// --- the view: figures side by side, playback ------------------------------------------------

const view = { figures: [], frames: 0, frame: 0, playing: false, fps: 30, request: 0, live: null };

function show(figures) {
	for (const f of view.figures) f.dispose();
	view.figures = figures;
	view.frames = Math.max(...figures.map((f) => f.frames));
	view.fps = 1 / figures[0].frameTime;
	// Place the figures side by side, apart by their extent over the clip (the
	// root joint is left out: on many rigs it is a floor marker away from the body).
	const boxes = figures.map((f) => {
		const box = new THREE.Box3();
		for (let k = 0; k < view.frames; k += Math.max(1, Math.floor(view.frames / 12))) {
			f.setFrame(k);
			for (const p of f.worldPositions(f.bones.slice(1))) box.expandByPoint(new THREE.Vector3(...p));
		}
		return box;
	});
	const size = boxes[0].getSize(new THREE.Vector3());
	const height = Math.max(size.y, 1e-3);
	const gap = Math.max(size.x, height * 0.45) + height * 0.2;
	figures.forEach((f, i) => {
		const c = boxes[i].getCenter(new THREE.Vector3());
		f.group.position.set((i - (figures.length - 1) / 2) * gap - c.x, 0, -c.z);
	});
	const centre = new THREE.Vector3(0, boxes[0].getCenter(new THREE.Vector3()).y, 0);
	controls.target.copy(centre);
	camera.position.set(centre.x, centre.y + height * 0.1, centre.z + height * (0.9 + 0.55 * figures.length));
	camera.near = height / 1000;
	camera.far = height * 100;
	camera.updateProjectionMatrix();
	controls.update();
	if (grid) scene.remove(grid);
	grid = new THREE.GridHelper(height * 4, 16, 0x3a404a, 0x2c3139);
	grid.position.y = boxes[0].min.y;
	scene.add(grid);
	$('labels').replaceChildren(...figures.map((f) => Object.assign(document.createElement('span'), { textContent: f.label })));
	$('scrub').max = String(Math.max(view.frames - 1, 0));
	for (const id of ['play', 'scrub']) $(id).disabled = false;
	document.body.classList.add('loaded');
	setFrame(0);
}

function placeLabels() {
	// Each label over its figure's head (the highest joint), wherever the camera is.
	const spans = $('labels').children;
	const v = new THREE.Vector3();
	view.figures.forEach((f, i) => {
		if (!spans[i]) return;
		let top = null;
		for (const b of f.bones) {
			b.getWorldPosition(v);
			if (top === null || v.y > top.y) top = v.clone();
		}
		top.project(camera);
		spans[i].style.left = `${((top.x + 1) / 2) * stage.clientWidth}px`;
		spans[i].style.top = `${Math.max(0, ((1 - top.y) / 2) * stage.clientHeight - 36)}px`;
	});
}

function setFrame(frame) {
	view.frame = Math.min(Math.max(0, frame), Math.max(view.frames - 1, 0));
	for (const f of view.figures) f.setFrame(view.frame);
	$('scrub').value = String(Math.floor(view.frame));
	$('frame').textContent = `frame ${Math.floor(view.frame)} / ${view.frames}`;
}

$('play').addEventListener('click', () => {
	view.playing = !view.playing;
	$('play').textContent = view.playing ? 'Pause' : 'Play';
});
$('scrub').addEventListener('input', (e) => {
	view.playing = false;
	$('play').textContent = 'Play';
	setFrame(Number(e.target.value));
});

let last = performance.now();
renderer.setAnimationLoop((now) => {
	const dt = (now - last) / 1000;
	last = now;
	if (view.playing && view.frames > 0) setFrame((view.frame + dt * view.fps) % view.frames);
	if (view.live) setFrame(view.live.sent - 1);
	controls.update();
	placeLabels();
	renderer.render(scene, camera);
});

// --- input: a file, completion through the server ---------------------------------------------

const input = { text: null, name: null };

function status(text, error = false) {
	$('status').textContent = text;
	$('status').classList.toggle('error', error);
	if (error) window.viewer.lastError = text;
}

function authHeaders() {
	const key = $('key').value.trim();
	return key ? { 'X-API-Key': key } : {};
}

async function useFile(file) {
	window.viewer.state = 'loading';
	input.text = await file.text();
	input.name = file.name;
	try {
		parseBvh(input.text);
	} catch (err) {
		input.text = null;
		status(`${file.name}: not a BVH file this viewer can read (${err.message})`, true);
		return;
	}
	for (const id of ['complete', 'live']) $(id).disabled = false;
	await complete();
}

async function complete() {
	stopLive();
	const request = ++view.request; // a later file, completion or live stream supersedes this one
	const params = new URLSearchParams({ steps: $('steps').value, guidance: $('guidance').value, seed: $('seed').value });
	status(`Completing ${input.name} ...`);
	window.viewer.state = 'completing';
	let res;
	try {
		res = await fetch(`../v1/complete?${params}`, {
			method: 'POST', headers: { 'Content-Type': 'text/plain', ...authHeaders() }, body: input.text,
		});
	} catch (err) {
		return fail(`cannot reach the server: ${err.message}`);
	}
	if (request !== view.request) return;
	if (!res.ok) {
		let detail = `${res.status} ${res.statusText}`;
		try {
			const body = await res.json();
			detail = `${body.error}: ${body.message}`;
		} catch (_) { /* not JSON */ }
		return fail(`the server refused ${input.name}: ${detail}`);
	}
	const body = await res.text();
	if (request !== view.request) return;
	const completed = parseBvh(body);
	const original = parseBvh(input.text);
	const hadFingers = completed.skeleton.bones.length === original.skeleton.bones.length;
	const figures = hadFingers
		? [new Figure(original, 'captured', 'captured hands'), new Figure(completed, 'generated', 'generated hands')]
		: [new Figure(completed, 'generated', 'generated hands')];
	show(figures);
	view.playing = true;
	$('play').textContent = 'Pause';
	status(`${input.name}: ${completed.frames} frames completed${hadFingers ? ' (captured hands on the left)' : ''}.`);
	window.viewer.state = 'ready';
}

function fail(text) {
	status(text, true);
	window.viewer.state = 'error';
}

$('file').addEventListener('change', (e) => e.target.files[0] && useFile(e.target.files[0]));
$('complete').addEventListener('click', () => input.text && complete());
document.addEventListener('dragover', (e) => { e.preventDefault(); document.body.classList.add('dragging'); });
document.addEventListener('dragleave', () => document.body.classList.remove('dragging'));
document.addEventListener('drop', (e) => {
	e.preventDefault();
	document.body.classList.remove('dragging');
	const file = e.dataTransfer.files[0];
	if (file) useFile(file);
});

// --- live: the body streamed at its own rate, hands drawn as they come back ----------------------

function motionRows(text) {
	const lines = text.slice(text.search(/Frame Time:/)).split('\n').slice(1);
	return lines.map((l) => l.trim()).filter(Boolean).map((l) => l.split(/\s+/).map(Number));
}

function stopLive() {
	if (!view.live) return;
	clearInterval(view.live.timer);
	if (view.live.ws.readyState <= 1) view.live.ws.close();
	view.live = null;
}

function live() {
	stopLive();
	view.request += 1;
	const text = input.text;
	const header = text.slice(0, text.search(/^\s*MOTION/m));
	const rows = motionRows(text);
	const parsed = parseBvh(text);
	const proto = location.protocol === 'https:' ? 'wss' : 'ws';
	const key = $('key').value.trim();
	const url = new URL(`../v1/stream${key ? `?api_key=${encodeURIComponent(key)}` : ''}`, location.href);
	url.protocol = `${proto}:`;
	const ws = new WebSocket(url);
	const state = { ws, sent: 0, hands: [], received: 0, timer: null, joints: null };
	view.live = state;
	view.playing = false;
	window.viewer.state = 'live';
	status(`Streaming ${input.name} live ...`);
	ws.onopen = () => ws.send(JSON.stringify({
		type: 'open', session: 'viewer', rig: { hierarchy: header }, fps: 1 / parsed.frameTime,
		commit: Number($('commit').value), steps: Number($('steps').value), guidance: Number($('guidance').value),
		seed: Number($('seed').value),
	}));
	ws.onerror = () => fail('the live stream failed (is the server running, and the API key right?)');
	ws.onmessage = (event) => {
		const msg = JSON.parse(event.data);
		if (msg.type === 'opened') {
			const figure = new Figure(parsed, 'generated', 'live: generated hands');
			state.joints = addHandJoints(figure, msg.hand_joints);
			figure.afterPose = (frame) => poseHands(state, Math.floor(frame));
			show([figure]);
			state.timer = setInterval(() => {
				if (state.sent >= rows.length) {
					clearInterval(state.timer);
					ws.send(JSON.stringify({ type: 'close', session: 'viewer', flush: true }));
					return;
				}
				ws.send(JSON.stringify({ type: 'frames', session: 'viewer', first_frame: state.sent, channels: [rows[state.sent]] }));
				state.sent += 1;
			}, parsed.frameTime * 1000);
		} else if (msg.type === 'hands') {
			msg.rotations.forEach((r, k) => { state.hands[msg.first_frame + k] = r; });
			state.received = msg.first_frame + msg.count;
			status(`Live: ${state.sent} frames sent, hands back for ${state.received} (${state.sent - state.received} behind).`);
		} else if (msg.type === 'closed') {
			clearInterval(state.timer);
			// The figure stays, with the hands that came back, for play and scrub.
			view.live = null;
			window.viewer.lastLive = { sent: state.sent, received: state.received };
			status(`Live stream done: ${msg.frames_sent} frames with hands; play or scrub to look again.`);
			window.viewer.state = 'live-done';
		} else if (msg.type === 'error') {
			fail(`${msg.code}: ${msg.message}`);
		}
	};
}

function addHandJoints(figure, handJoints) {
	// The joints the rig lacks hang under their parents with the offsets the server gives.
	const byName = new Map(figure.bones.map((b) => [b.userData.name, b]));
	const out = [];
	for (const hj of handJoints) {
		let bone = byName.get(hj.name);
		if (!bone) {
			bone = new THREE.Bone();
			bone.userData.name = hj.name;
			bone.name = THREE.PropertyBinding.sanitizeNodeName(hj.name);
			bone.position.fromArray(hj.offset);
			byName.get(hj.parent).add(bone);
			byName.set(hj.name, bone);
			if (hj.end_site) {
				const tip = new THREE.Bone();
				tip.userData.name = 'ENDSITE';
				tip.name = 'ENDSITE';
				tip.position.fromArray(hj.end_site);
				bone.add(tip);
			}
		}
		out.push(bone);
	}
	figure.rebuild();
	return out;
}

function poseHands(state, frame) {
	// The newest hands at or before this frame: the body never waits for them.
	let k = Math.min(frame, state.received - 1);
	while (k >= 0 && !state.hands[k]) k -= 1;
	if (k < 0) return;
	state.hands[k].forEach(([w, x, y, z], i) => state.joints[i].quaternion.set(x, y, z, w));
}

$('live').addEventListener('click', () => input.text && live());

async function loadOptions() {
	// The server's defaults and ranges (engine/options.py), so the form never disagrees with them.
	try {
		const res = await fetch('../v1/options');
		if (!res.ok) throw new Error(`HTTP ${res.status}`);
		const { options } = await res.json();
		for (const id of ['steps', 'guidance', 'seed', 'commit']) {
			const o = options[id];
			const el = $(id);
			el.value = o.default;
			if (o.lo !== null) el.min = o.lo;
			if (o.hi !== null) el.max = o.hi;
			el.title = o.doc;
		}
		window.viewer.options = options;
	} catch (err) {
		status(`could not read the server's options (${err.message})`, true);
	}
}
loadOptions();

// --- what tests (and the console) can ask ---------------------------------------------------

window.viewer = {
	state: 'empty',
	lastError: null,
	options: null, // set by loadOptions once GET /v1/options answers (always after this object exists)
	get frames() { return view.frames; },
	get figures() { return view.figures.map((f) => ({ kind: f.kind, label: f.label, bones: f.bones.length, hand: f.hand.length })); },
	get live() { return view.live ? { sent: view.live.sent, received: view.live.received } : null; },
	lastLive: null,
	pause() { view.playing = false; $('play').textContent = 'Play'; },
	setFrame,
	handPositions(i = view.figures.length - 1) {
		const f = view.figures[i];
		f.group.updateMatrixWorld(true);
		return f.worldPositions(f.hand);
	},
};
