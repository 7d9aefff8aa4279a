// The live viewer of a ParCo-SDF session (served at /viewer?session=ID, with index.html).
//
// It renders the session's current surface (GET v1/sessions/{id}/mesh?format=glb, parsed by three.js'
// GLTFLoader) with the newest frame's observed points over it (GET v1/sessions/{id}/points, an .npy of
// float32 (N, 3) world meters), orbit controls, and the mesh's facts from its response headers
// (Parco-Frame-Index, Parco-Genus, ...). It follows GET v1/sessions/{id}/events, a server-sent event
// stream read with fetch() so that an Authorization header can go with it, and fetches mesh and points
// again when a frame is announced: at most one fetch is in flight, and one more follows if frames came
// meanwhile. Every URL is relative to the page, so the viewer works behind a path prefix too.
//
// window.parcoViewer tells a test (or a curious person) where it is:
//   state: 'idle' (no session chosen) | 'loading' (no mesh yet) | 'ready' (a mesh is shown)
//          | 'ended' (the session ended after it was shown) | 'error' (unknown session, bad key, ...)
//   meshes: meshes shown so far; lastFrame: the frame index of the mesh shown; points: points shown;
//   facts: the facts of the mesh shown; events: frame events received; error / ended: what went wrong.

import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';

const KEY_STORAGE = 'parco-api-key';
const RETRY_MS = 2000;
const params = new URLSearchParams(window.location.search);
const sessionId = (params.get('session') || '').trim();
const resolution = params.get('resolution');
// The page's test-time quality, passed on to every mesh request (1 up to the server's; default the server's).
const quality = ['views', 'blend'].filter((k) => params.get(k)).map((k) => [k, params.get(k)]);

const viewer = {
  state: sessionId ? 'loading' : 'idle',
  session: sessionId || null,
  meshes: 0,
  lastFrame: null,
  points: 0,
  events: 0,
  facts: {},
  error: null,
  ended: null,
};
window.parcoViewer = viewer;

const $ = (id) => document.getElementById(id);

function setStatus(text, kind = 'info') {
  const el = $('status');
  el.textContent = text;
  el.dataset.kind = kind;
}

function setMessage(text) {
  $('message').textContent = text || '';
}

function fail(text, message = text) {
  viewer.state = 'error';
  viewer.error = text;
  setStatus(text, 'error');
  setMessage(message);
}

function apiKey() {
  return window.sessionStorage.getItem(KEY_STORAGE) || '';
}

function headers(extra = {}) {
  const key = apiKey();
  return key ? { ...extra, Authorization: `Bearer ${key}` } : extra;
}

function sessionPath(suffix = '') {
  return `v1/sessions/${encodeURIComponent(sessionId)}${suffix}`;
}

// ---- problems (RFC 9457 bodies) -----------------------------------------------------------------

class ProblemError extends Error {
  constructor(status, problem) {
    super(problem.detail || `HTTP ${status}`);
    this.status = status;
    this.problem = problem;
  }
}

async function check(response) {
  if (response.ok) return response;
  let problem = {};
  try {
    problem = await response.json();
  } catch (e) {
    problem = { detail: `HTTP ${response.status}` };
  }
  throw new ProblemError(response.status, problem);
}

function explain(error) {
  if (!(error instanceof ProblemError)) {
    return [`Cannot reach the server: ${error.message}`, 'Cannot reach the server'];
  }
  const p = error.problem;
  if (error.status === 404) {
    return [`Session not found: ${p.detail || sessionId}`, `Session not found: no session ${sessionId}`];
  }
  if (error.status === 410) {
    const why = p.reason || 'ended';
    return [`Session ended (${why}): ${p.detail}`, `Session ended (${why})`];
  }
  if (error.status === 401) {
    return ['This server needs an API key: enter it above and press Open', 'API key needed'];
  }
  return [`${p.title || 'Error'} (${error.status}): ${p.detail}`, `${p.title || 'Error'} (${error.status})`];
}

// ---- the scene ----------------------------------------------------------------------------------

const canvas = $('canvas');
let renderer = null;
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x15181d);
const camera = new THREE.PerspectiveCamera(40, 1, 0.001, 100);
camera.up.set(0, 0, 1); // world frames are z up (a table frame) unless a sensor says otherwise
camera.position.set(0.4, -0.4, 0.35);
scene.add(new THREE.HemisphereLight(0xffffff, 0x404050, 1.6));
const sun = new THREE.DirectionalLight(0xffffff, 2.0);
sun.position.set(1, -1, 2);
scene.add(sun);
const fill = new THREE.DirectionalLight(0xffffff, 0.6);
fill.position.set(-1, 1, -0.5);
scene.add(fill);
let controls = null;
let meshObject = null;
let pointsObject = null;
let framed = false;
const meshMaterial = new THREE.MeshStandardMaterial({
  color: 0xe8a33d, roughness: 0.55, metalness: 0.05, side: THREE.DoubleSide,
});
const pointsMaterial = new THREE.PointsMaterial({ color: 0x38d6f5, size: 3, sizeAttenuation: false });

function render() {
  if (renderer) renderer.render(scene, camera);
}

function resize() {
  if (!renderer) return;
  const { clientWidth: w, clientHeight: h } = canvas.parentElement;
  renderer.setSize(w, h, false);
  camera.aspect = w / Math.max(h, 1);
  camera.updateProjectionMatrix();
  render();
}

function startRenderer() {
  try {
    renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
  } catch (e) {
    fail(`WebGL is not available in this browser: ${e.message}`, 'WebGL is not available');
    return false;
  }
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  controls = new OrbitControls(camera, canvas);
  controls.addEventListener('change', render);
  new ResizeObserver(resize).observe(canvas.parentElement);
  resize();
  return true;
}

function frameObject(object) {
  // Look at the first mesh whole; later meshes keep the user's view.
  const box = new THREE.Box3().setFromObject(object);
  if (box.isEmpty()) return;
  const sphere = box.getBoundingSphere(new THREE.Sphere());
  const distance = sphere.radius / Math.sin(THREE.MathUtils.degToRad(camera.fov / 2)) * 1.15;
  const direction = new THREE.Vector3(1, -1, 0.8).normalize();
  camera.position.copy(sphere.center).addScaledVector(direction, distance);
  camera.near = distance / 100;
  camera.far = distance * 100;
  camera.updateProjectionMatrix();
  controls.target.copy(sphere.center);
  controls.update();
  framed = true;
}

function dispose(object) {
  if (!object) return;
  scene.remove(object);
  object.traverse((o) => {
    if (o.geometry) o.geometry.dispose();
  });
}

// ---- mesh, points and facts ---------------------------------------------------------------------

function parseNpy(buffer) {
  // A little-endian float32 .npy of shape (N, 3), as the points route sends.
  const bytes = new Uint8Array(buffer);
  if (bytes[0] !== 0x93 || String.fromCharCode(...bytes.slice(1, 6)) !== 'NUMPY') {
    throw new Error('not an .npy file');
  }
  const major = bytes[6];
  const view = new DataView(buffer);
  const headerLength = major === 1 ? view.getUint16(8, true) : view.getUint32(8, true);
  const start = (major === 1 ? 10 : 12) + headerLength;
  const header = new TextDecoder().decode(bytes.slice(major === 1 ? 10 : 12, start));
  if (!header.includes("'<f4'")) throw new Error(`points are not little-endian float32: ${header}`);
  return new Float32Array(buffer.slice(start));
}

function serverTiming(header, name) {
  for (const part of (header || '').split(',')) {
    const [metric, ...fields] = part.trim().split(';');
    if (metric === name) {
      const dur = fields.map((f) => f.trim()).find((f) => f.startsWith('dur='));
      if (dur) return Number(dur.slice(4));
    }
  }
  return null;
}

// What test-time refinement did and on how many frames' points: "applied (1 frame)", "applied (3
// frames)" when a sparse newest frame borrowed the window's points, "off" or "reverted" alone.
function refinementFact(refinement, frames) {
  if (refinement === null) return '–';
  const n = Number(frames);
  return n > 0 ? `${refinement} (${n} frame${n === 1 ? '' : 's'})` : refinement;
}

// The scale the window was served at (Parco-Scale): "1 (as sent)"; above 1 the network saw the band
// that many times smaller (larger than the trained bands), below 1 larger.
function scaleFact(scale) {
  if (scale === null) return '–';
  const s = Number(scale);
  return s === 1 ? '1 (as sent)' : `${scale} (${s > 1 ? 'shown smaller' : 'shown larger'})`;
}

function showFacts(h) {
  const mm = (v) => (v === null ? '–' : `${Number(v).toFixed(2)} mm`);
  const meshMs = serverTiming(h.get('Server-Timing'), 'mesh');
  const facts = {
    frame: h.get('Parco-Frame-Index'),
    genus: h.get('Parco-Genus'),
    components: h.get('Parco-Components'),
    watertight: h.get('Parco-Watertight'),
    residual_mm: h.get('Parco-Observation-Residual-Mm'),
    residual_p90_mm: h.get('Parco-Observation-Residual-P90-Mm'),
    fits: h.get('Parco-Observation-Fit'),
    surface_variation: h.get('Parco-Observation-Surface-Variation'),
    vertices: h.get('Parco-Vertices'),
    views: h.get('Parco-Views'),
    blend: h.get('Parco-Blend'),
    refinement: h.get('Parco-Refinement'),
    refine_frames: h.get('Parco-Refine-Frames'),
    scale: h.get('Parco-Scale'),
    empty: h.get('Parco-Empty') === 'true',
    mesh_ms: meshMs,
  };
  viewer.facts = facts;
  $('fact-frame').textContent = facts.frame ?? '–';
  $('fact-genus').textContent = facts.empty ? 'no surface' : (facts.genus ?? '–');
  $('fact-components').textContent = facts.components ?? '–';
  $('fact-watertight').textContent = facts.watertight === null ? '–' : (facts.watertight === 'true' ? 'yes' : 'no');
  $('fact-residual').textContent = mm(facts.residual_mm);
  $('fact-residual-p90').textContent = mm(facts.residual_p90_mm);
  $('fact-variation').textContent = facts.surface_variation ?? '–';
  $('fact-fit').textContent = facts.fits === null ? '–' : (facts.fits === 'true' ? 'yes' : 'no');
  $('fact-views').textContent = facts.views === null ? '–' : `${facts.views} (${facts.blend ?? 1})`;
  $('fact-refinement').textContent = refinementFact(facts.refinement, facts.refine_frames);
  $('fact-scale').textContent = scaleFact(facts.scale);
  $('fact-vertices').textContent = facts.vertices ?? '–';
  $('fact-mesh-ms').textContent = meshMs === null ? '–' : `${meshMs.toFixed(0)} ms`;
}

async function loadOnce() {
  const query = new URLSearchParams({ format: 'glb' });
  if (resolution) query.set('resolution', resolution);
  for (const [k, v] of quality) query.set(k, v);
  const [meshResponse, pointsResponse] = await Promise.all([
    fetch(sessionPath(`/mesh?${query}`), { headers: headers(), cache: 'no-store' }).then(check),
    fetch(sessionPath('/points?format=npy'), { headers: headers(), cache: 'no-store' }).then(check),
  ]);
  const [glb, npy] = await Promise.all([meshResponse.arrayBuffer(), pointsResponse.arrayBuffer()]);
  const gltf = await new GLTFLoader().parseAsync(glb, '');
  gltf.scene.traverse((o) => {
    if (o.isMesh) o.material = meshMaterial;
  });
  const xyz = parseNpy(npy);
  const geometry = new THREE.BufferGeometry();
  geometry.setAttribute('position', new THREE.BufferAttribute(xyz, 3));
  dispose(meshObject);
  dispose(pointsObject);
  meshObject = gltf.scene;
  pointsObject = new THREE.Points(geometry, pointsMaterial);
  scene.add(meshObject, pointsObject);
  if (!framed) frameObject(meshObject.children.length ? meshObject : pointsObject);
  showFacts(meshResponse.headers);
  viewer.points = xyz.length / 3;
  $('fact-points').textContent = String(viewer.points);
  viewer.meshes += 1;
  $('fact-meshes').textContent = String(viewer.meshes);
  const frame = meshResponse.headers.get('Parco-Frame-Index');
  viewer.lastFrame = frame === null ? null : Number(frame);
  render();
}

let inFlight = false;
let again = false;

async function refresh() {
  // Coalesce: one fetch at a time; frames announced meanwhile cause exactly one more.
  if (inFlight) {
    again = true;
    return;
  }
  inFlight = true;
  try {
    do {
      again = false;
      try {
        await loadOnce();
        if (viewer.state !== 'ended') {
          viewer.state = 'ready';
          viewer.error = null;
          setStatus(`Showing frame ${viewer.lastFrame} of session ${sessionId}`, 'ok');
          setMessage('');
        }
      } catch (error) {
        const status = error instanceof ProblemError ? error.status : null;
        if (status === 409) {
          setStatus('Waiting for the session\'s first frame…');
          setMessage('Waiting for the first frame');
        } else if (status === 429 || status === 503) {
          // the session or the server is busy (or the model still loading): try again shortly
          setStatus(`${error.problem.title || 'Busy'}: ${error.message}; retrying…`);
          again = true;
          await new Promise((r) => setTimeout(r, 1000));
        } else if (status === 410) {
          handleEvent('ended', error.problem);
        } else if (status === null && viewer.meshes > 0) {
          setStatus(`Cannot reach the server: ${error.message}`, 'error'); // follow() reconnects
        } else if (viewer.state !== 'ended') {
          const [text, message] = explain(error);
          fail(text, viewer.meshes ? '' : message);
        }
      }
    } while (again);
  } finally {
    inFlight = false;
  }
}

// ---- events (server-sent, read with fetch so the key can go along) ------------------------------

function handleEvent(type, data) {
  if (type === 'frame') {
    viewer.events += 1;
    if (data.frame_idx !== viewer.lastFrame) refresh(); // a reconnect re-announces the frame shown
  } else if (type === 'ended') {
    const why = (data && data.reason) || 'ended';
    viewer.ended = why;
    if (viewer.meshes > 0) {
      viewer.state = 'ended';
      setStatus(`Session ended (${why}): ${data && data.detail}. The last mesh stays on screen.`, 'error');
    } else {
      fail(`Session ended (${why}): ${data && data.detail}`, `Session ended (${why})`);
    }
  }
}

function parseBlock(block) {
  let type = 'message';
  const data = [];
  for (const line of block.split('\n')) {
    if (!line || line.startsWith(':')) continue;
    const colon = line.indexOf(':');
    const field = colon < 0 ? line : line.slice(0, colon);
    const value = colon < 0 ? '' : line.slice(colon + 1).replace(/^ /, '');
    if (field === 'event') type = value;
    else if (field === 'data') data.push(value);
  }
  if (!data.length) return;
  let parsed = null;
  try {
    parsed = JSON.parse(data.join('\n'));
  } catch (e) {
    return;
  }
  handleEvent(type, parsed);
}

async function listen() {
  const response = await fetch(sessionPath('/events'), {
    headers: headers({ Accept: 'text/event-stream' }),
    cache: 'no-store',
  }).then(check);
  const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
  let buffer = '';
  for (;;) {
    const { value, done } = await reader.read();
    if (done) return;
    buffer += value.replace(/\r\n?/g, '\n');
    let end;
    while ((end = buffer.indexOf('\n\n')) >= 0) {
      parseBlock(buffer.slice(0, end));
      buffer = buffer.slice(end + 2);
    }
  }
}

async function follow() {
  // The stream ends with the session, or drops with the server: reconnect until the session ended.
  while (viewer.state !== 'ended' && viewer.state !== 'error') {
    try {
      await listen();
    } catch (error) {
      if (error instanceof ProblemError && error.status !== 503) {
        const [text, message] = explain(error);
        fail(text, viewer.meshes ? '' : message);
        return;
      }
      if (error instanceof ProblemError) refresh(); // no stream for now (503): show what there is
    }
    if (viewer.state === 'ended' || viewer.state === 'error') return;
    setStatus('Connection to the server lost; reconnecting…', 'error');
    await new Promise((r) => setTimeout(r, RETRY_MS)); // the new stream announces the newest frame
  }
}

// ---- without a session: the form and, where the key may list them, the live sessions -----------

async function listSessions() {
  try {
    const r = await fetch('v1/sessions', { headers: headers(), cache: 'no-store' }).then(check);
    const { sessions } = await r.json();
    const box = $('sessions');
    box.replaceChildren();
    if (!sessions.length) {
      box.textContent = 'No live sessions yet.';
      return;
    }
    const title = document.createElement('h2');
    title.textContent = 'Live sessions';
    box.append(title);
    for (const s of sessions) {
      const a = document.createElement('a');
      a.href = `?session=${encodeURIComponent(s.id)}`;
      a.textContent = `${s.id} (${s.frames_seen} frames)`;
      box.append(a);
    }
  } catch (e) {
    // a client key may not list sessions (403), a keyed server needs a key (401): the form is enough
  }
}

function setUpForm() {
  $('session-input').value = sessionId;
  $('key-input').value = apiKey();
  $('session-form').addEventListener('submit', (event) => {
    event.preventDefault();
    const key = $('key-input').value.trim();
    if (key) window.sessionStorage.setItem(KEY_STORAGE, key);
    else window.sessionStorage.removeItem(KEY_STORAGE);
    const id = $('session-input').value.trim();
    const next = new URLSearchParams(window.location.search);
    if (id) next.set('session', id);
    else next.delete('session');
    window.location.search = next.toString();
  });
}

async function main() {
  setUpForm();
  if (!sessionId) {
    setStatus('Enter a session id (POST /v1/sessions creates one; `make demo` streams one).');
    setMessage('No session chosen');
    listSessions();
    return;
  }
  if (!startRenderer()) return;
  setStatus(`Loading session ${sessionId}…`);
  let info;
  try {
    info = await (await fetch(sessionPath(), { headers: headers(), cache: 'no-store' }).then(check)).json();
  } catch (error) {
    const [text, message] = explain(error);
    fail(text, message);
    return;
  }
  if (!info.frames_seen) {
    setStatus('Waiting for the session\'s first frame…');
    setMessage('Waiting for the first frame');
  }
  follow(); // the stream announces the newest frame first: that fetches the first mesh
}

main();
