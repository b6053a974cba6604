// Imitator web page: profiles, enrolment (upload or camera), speech (upload or microphone), 3D playback
// of the returned GLB (three.js, morph targets driven by the GLB's `weights` animation) in sync with the
// audio. Everything is served by the service itself (three.js from node_modules); the API key stays in
// this tab's sessionStorage.
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

const $ = (id) => document.getElementById(id);
const KEY_STORE = 'imitatorApiKey';
const state = {
  key: sessionStorage.getItem(KEY_STORE) || '', enrol: null, speech: null, glb: null, animation: null,
  mixer: null, duration: 0, playing: false, playhead: 0, renders: 0, clockStart: 0, usingAudioClock: false,
  job: null, error: null,
};
window.__imitator = state;   // for tests and debugging

function say(el, text, error = false) { const e = $(el); e.textContent = text; e.classList.toggle('error', !!error); if (error) state.error = text; }

async function api(path, opts = {}) {
  if (!state.key) throw new Error('enter your API key first');
  const headers = Object.assign({}, opts.headers || {}, { Authorization: 'Bearer ' + state.key });
  const r = await fetch(path, Object.assign({}, opts, { headers }));
  if (!r.ok) {
    let detail = r.statusText;
    try { const b = await r.json(); detail = b.detail || b.title || detail; } catch (_) { /* not JSON */ }
    throw new Error(`${r.status}: ${detail}`);
  }
  return r;
}

// ------------------------------------------------------------------ key
$('api-key').value = state.key;
$('save-key').onclick = async () => {
  state.key = $('api-key').value.trim();
  sessionStorage.setItem(KEY_STORE, state.key);
  try { await refreshProfiles(); say('key-status', 'key accepted'); } catch (e) { say('key-status', e.message, true); }
};

// ------------------------------------------------------------------ profiles
async function refreshProfiles(select) {
  const r = await api('/v1/profiles');
  const { profiles } = await r.json();
  const sel = $('profile-select');
  const keep = select ?? sel.value;
  sel.innerHTML = '<option value="">generic style (no profile)</option>';
  for (const p of profiles) {
    const o = document.createElement('option');
    o.value = p.id; o.textContent = `${p.name} - ${p.status}${p.version ? ' v' + p.version : ''}`;
    sel.appendChild(o);
  }
  sel.value = profiles.some((p) => p.id === keep) ? keep : '';
  return profiles;
}
$('refresh-profiles').onclick = () => refreshProfiles().catch((e) => say('profile-status', e.message, true));
$('create-profile').onclick = async () => {
  const name = $('profile-name').value.trim() || 'me';
  try {
    const p = await (await api('/v1/profiles', { method: 'POST', headers: { 'Content-Type': 'application/json' },
      body: JSON.stringify({ name }) })).json();
    await refreshProfiles(p.id);
    say('profile-status', `created ${p.name}`);
  } catch (e) { say('profile-status', e.message, true); }
};

// ------------------------------------------------------------------ recording
function recorder(button, constraints, mime, filename, onDone, preview, onStart) {
  let rec = null, stream = null;
  $(button).onclick = async () => {
    if (rec) { rec.stop(); return; }
    try { stream = await navigator.mediaDevices.getUserMedia(constraints); } catch (e) { onDone(null, e.message); return; }
    if (preview) { const v = $(preview); v.hidden = false; v.srcObject = stream; v.play(); }
    const type = MediaRecorder.isTypeSupported(mime) ? mime : '';
    rec = new MediaRecorder(stream, type ? { mimeType: type } : {});
    const chunks = [];
    rec.ondataavailable = (ev) => ev.data.size && chunks.push(ev.data);
    rec.onstop = () => {
      stream.getTracks().forEach((t) => t.stop());
      if (preview) { $(preview).srcObject = null; $(preview).hidden = true; }
      const blob = new Blob(chunks, { type: rec.mimeType || mime });
      rec = null; $(button).textContent = $(button).dataset.label;
      onDone({ blob, name: filename });
    };
    $(button).dataset.label = $(button).dataset.label || $(button).textContent;
    $(button).textContent = 'Stop recording';
    rec.start(250);
    if (onStart) onStart();
  };
}
recorder('record-video', { video: { width: 640, height: 480 }, audio: true }, 'video/webm', 'enrolment.webm',
  (r, err) => { if (r) { state.enrol = r; say('job-status', `recorded ${(r.blob.size / 1e6).toFixed(1)} MB`); } else say('job-status', err, true); },
  'camera-preview',
  () => {
    if (!$('enrol-hold').checked) { say('job-status', 'recording: speak naturally'); return; }
    say('job-status', 'recording: keep a relaxed face, lips closed, in silence ...');
    setTimeout(() => say('job-status', 'recording: now speak naturally'), 1500);
  });
recorder('record-audio', { audio: true }, 'audio/webm', 'speech.webm',
  (r, err) => { if (r) { state.speech = r; say('anim-status', 'recorded speech'); } else say('anim-status', err, true); });
// a chosen file is most likely a video without a neutral hold (the camera recording guides one): untick it
$('enrol-file').onchange = (ev) => {
  const f = ev.target.files[0];
  if (f) { state.enrol = { blob: f, name: f.name }; $('enrol-hold').checked = false; }
};
$('speech-file').onchange = (ev) => { const f = ev.target.files[0]; if (f) state.speech = { blob: f, name: f.name }; };

// ------------------------------------------------------------------ enrolment
$('upload-enrol').onclick = async () => {
  const pid = $('profile-select').value;
  if (!pid) { say('job-status', 'pick or create a profile first', true); return; }
  if (!state.enrol) { say('job-status', 'choose a video file or record one', true); return; }
  const fd = new FormData();
  fd.append('clip', state.enrol.blob, state.enrol.name);
  // the first second: a neutral hold (docs/video.md); without it the neutral face is estimated from the speech
  if ($('enrol-hold').checked) fd.append('neutral_seconds', '1');
  try {
    say('job-status', 'uploading...');
    const acc = await (await api(`/v1/profiles/${pid}/enrolment`, { method: 'POST', body: fd })).json();
    pollJob(acc.job_id);
  } catch (e) { say('job-status', e.message, true); }
};

async function pollJob(jobId) {
  try {
    const j = await (await api(`/v1/jobs/${jobId}`)).json();
    state.job = j;
    $('job-bar').style.width = `${Math.round(100 * j.progress)}%`;
    if (j.status === 'succeeded') { say('job-status', 'enrolment done: your profile is ready'); refreshProfiles(); return; }
    if (j.status === 'failed') { say('job-status', 'enrolment failed: ' + (j.problem ? j.problem.detail : j.error), true); refreshProfiles(); return; }
    say('job-status', `${j.status}: ${j.stage} (${Math.round(100 * j.progress)}%)`);
  } catch (e) { say('job-status', e.message, true); }
  setTimeout(() => pollJob(jobId), 700);
}

// ------------------------------------------------------------------ 3D viewer
const viewer = $('viewer');
const renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(window.devicePixelRatio || 1);
viewer.appendChild(renderer.domElement);
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x1c2230);
scene.add(new THREE.HemisphereLight(0xffffff, 0x404050, 1.6));
const sun = new THREE.DirectionalLight(0xffffff, 2.2);
sun.position.set(0.3, 0.5, 1.0);
scene.add(sun);
const camera = new THREE.PerspectiveCamera(30, 1, 0.001, 10);
camera.position.set(0, 0, 0.5);
const controls = new OrbitControls(camera, renderer.domElement);
let faceRoot = null;

function resize() {
  const w = viewer.clientWidth, h = viewer.clientHeight;
  renderer.setSize(w, h, false);
  renderer.domElement.style.width = w + 'px'; renderer.domElement.style.height = h + 'px';
  camera.aspect = w / h; camera.updateProjectionMatrix();
}
window.addEventListener('resize', resize);
resize();

function showGlb(arrayBuffer) {
  return new Promise((resolve, reject) => new GLTFLoader().parse(arrayBuffer, '', (gltf) => {
    if (faceRoot) scene.remove(faceRoot);
    faceRoot = gltf.scene;
    faceRoot.traverse((o) => {
      if (o.isMesh) {
        state.mesh = o;
        o.geometry.computeVertexNormals();
        o.material = new THREE.MeshStandardMaterial({ color: 0xe2b59a, roughness: 0.55, metalness: 0.0, side: THREE.DoubleSide });
      }
    });
    scene.add(faceRoot);
    const box = new THREE.Box3().setFromObject(faceRoot);
    const c = box.getCenter(new THREE.Vector3()), size = box.getSize(new THREE.Vector3()).length();
    controls.target.copy(c);
    camera.near = size / 100; camera.far = size * 100;
    camera.position.set(c.x, c.y, c.z + 1.1 * size);   // the face fills most of the view
    camera.updateProjectionMatrix();
    state.mixer = new THREE.AnimationMixer(faceRoot);
    const clip = gltf.animations[0];
    state.duration = clip ? clip.duration : 0;
    if (clip) state.mixer.clipAction(clip).play();
    state.mixer.setTime(0);
    resolve(gltf);
  }, reject));
}

function currentTime() {
  const a = $('speech-audio');
  if (state.usingAudioClock && !a.paused) return a.currentTime;
  return state.playing ? (performance.now() - state.clockStart) / 1000 : state.playhead;
}

function frame() {
  requestAnimationFrame(frame);
  if (state.live) {
    applyLiveFrames();
  } else if (state.mixer) {
    let t = currentTime();
    if (state.playing && t >= state.duration) { t = state.duration; stop(); }
    state.playhead = t;
    state.mixer.setTime(Math.min(t, Math.max(0, state.duration - 1e-4)));
    $('clock').textContent = `${t.toFixed(2)} / ${state.duration.toFixed(2)} s`;
  }
  controls.update();
  renderer.render(scene, camera);
  state.renders++;
}
requestAnimationFrame(frame);

function stop() { state.playing = false; $('play').textContent = 'Play'; $('speech-audio').pause(); }
$('play').onclick = async () => {
  if (state.playing) { stop(); return; }
  const a = $('speech-audio');
  a.currentTime = 0;
  state.playing = true; state.clockStart = performance.now();
  $('play').textContent = 'Stop';
  try { await a.play(); state.usingAudioClock = true; } catch (_) { state.usingAudioClock = false; }  // no audio output: wall clock
};

// ------------------------------------------------------------------ animation
// the living face: gestures on/off with a seed, and an emotion with an intensity (POST /v1/animations fields)
function livingFields(fd) {
  const seed = Math.max(0, Math.floor(Number($('gesture-seed').value) || 0));
  state.living = {
    gestures: $('gestures-on').checked ? JSON.stringify({ enabled: true, seed }) : 'off',
    emotion: `${$('emotion').value}:${Number($('emotion-intensity').value).toFixed(2)}`,
  };
  fd.append('gestures', state.living.gestures);
  fd.append('emotion', state.living.emotion);
}
$('emotion-intensity').oninput = () => {
  $('emotion-intensity-value').textContent = Number($('emotion-intensity').value).toFixed(2);
};

function speechForm(format) {
  const fd = new FormData();
  fd.append('audio', state.speech.blob, state.speech.name);
  fd.append('format', format);
  const pid = $('profile-select').value;
  if (pid) fd.append('profile_id', pid);
  livingFields(fd);
  return fd;
}

$('animate').onclick = async () => {
  if (!state.speech) { say('anim-status', 'choose a speech file or record one', true); return; }
  try {
    say('anim-status', 'animating...');
    const a = await (await api('/v1/animations', { method: 'POST', body: speechForm('glb') })).json();
    state.animation = a;
    state.glb = await (await api(a.urls.glb)).arrayBuffer();
    await showGlb(state.glb);
    $('speech-audio').src = URL.createObjectURL(state.speech.blob);
    $('play').disabled = $('download-glb').disabled = $('download-npz').disabled = false;
    say('anim-status', `${a.frames} frames at ${a.fps} fps (${a.duration_s.toFixed(2)} s)` +
      (a.profile_id ? `, profile v${a.profile_version}` : ', generic style'));
  } catch (e) { say('anim-status', e.message, true); }
};

function download(blob, name) {
  const url = URL.createObjectURL(blob);
  const a = document.createElement('a');
  a.href = url; a.download = name; document.body.appendChild(a); a.click(); a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 5000);
}
$('download-glb').onclick = () => state.glb && download(new Blob([state.glb], { type: 'model/gltf-binary' }), `${state.animation.id}.glb`);
$('download-npz').onclick = async () => {
  try {
    const a = await (await api('/v1/animations', { method: 'POST', body: speechForm('npz') })).json();
    download(await (await api(a.urls.npz)).blob(), `${a.id}.npz`);
  } catch (e) { say('anim-status', e.message, true); }
};

// ------------------------------------------------------------------ live (microphone -> /v1/stream)
// The mesh and its basis morph targets come from a GLB of this profile (a one-second animation of quiet
// noise made here when none is loaded yet); the stream's "basis" weights drive those targets by name.
function quietNoiseWav(seconds = 1, rate = 16000) {
  const n = seconds * rate, buf = new ArrayBuffer(44 + 2 * n), v = new DataView(buf);
  const str = (o, s) => { for (let i = 0; i < s.length; i++) v.setUint8(o + i, s.charCodeAt(i)); };
  str(0, 'RIFF'); v.setUint32(4, 36 + 2 * n, true); str(8, 'WAVE'); str(12, 'fmt ');
  v.setUint32(16, 16, true); v.setUint16(20, 1, true); v.setUint16(22, 1, true); v.setUint32(24, rate, true);
  v.setUint32(28, 2 * rate, true); v.setUint16(32, 2, true); v.setUint16(34, 16, true); str(36, 'data');
  v.setUint32(40, 2 * n, true);
  for (let i = 0; i < n; i++) v.setInt16(44 + 2 * i, Math.round((Math.random() - 0.5) * 400), true);
  return new Blob([buf], { type: 'audio/wav' });
}

async function ensureFaceFor(pid) {
  if (state.glb && state.animation && (state.animation.profile_id || '') === pid) return;
  const fd = new FormData();
  fd.append('audio', quietNoiseWav(), 'quiet.wav');
  fd.append('format', 'glb');
  if (pid) fd.append('profile_id', pid);
  const a = await (await api('/v1/animations', { method: 'POST', body: fd })).json();
  state.animation = a;
  state.glb = await (await api(a.urls.glb)).arrayBuffer();
  await showGlb(state.glb);
}

function applyLiveFrames() {
  const L = state.live, mesh = state.mesh;
  if (!mesh || !L.queue.length) return;
  const now = performance.now() / 1000;
  let f = null;
  while (L.queue.length && L.queue[0].due <= now) f = L.queue.shift();
  if (!f) return;
  const dict = mesh.morphTargetDictionary, infl = mesh.morphTargetInfluences;
  L.names.forEach((name, k) => { const i = dict[name]; if (i !== undefined) infl[i] = f.w[k]; });
  L.shown++;
  $('clock').textContent = `live ${f.t.toFixed(2)} s`;
}

async function startLive() {
  const pid = $('profile-select').value;
  say('live-status', 'preparing the face...');
  await ensureFaceFor(pid);
  stop();
  state.mixer = null;                       // the stream drives the morph targets, not the GLB's clip
  const media = await navigator.mediaDevices.getUserMedia({ audio: { channelCount: 1, echoCancellation: true } });
  const ctx = new AudioContext({ sampleRate: 16000 });
  await ctx.audioWorklet.addModule('/web/pcm-worklet.js');
  const src = ctx.createMediaStreamSource(media), tap = new AudioWorkletNode(ctx, 'pcm-tap');
  src.connect(tap);
  const ws = new WebSocket(`${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}/v1/stream`);
  ws.binaryType = 'arraybuffer';
  const L = state.live = { ws, ctx, media, queue: [], names: [], shown: 0, frames: 0, offset: null, pending: [], pendingN: 0 };
  const [lookahead, block] = $('live-latency').value.split(',').map(Number);
  ws.onopen = () => ws.send(JSON.stringify({ type: 'start', token: state.key, profile_id: pid || null,
    sample_rate: 16000, encoding: 'pcm_s16le', outputs: ['basis'], lookahead_ms: lookahead, block_ms: block }));
  ws.onmessage = (ev) => {
    const m = JSON.parse(ev.data);
    if (m.type === 'header') {
      L.names = m.names.basis;
      L.header = { lookahead_ms: m.lookahead_ms, block_frames: m.block_frames };
      say('live-status', 'live: speak now');
      return;
    }
    if (m.type === 'frames') {
      const now = performance.now() / 1000;
      // frame times on the wall clock: the first frame shows on arrival, the rest at the stream's pace
      if (L.offset === null) L.offset = now - m.t[0];
      m.t.forEach((t, i) => L.queue.push({ t, due: Math.max(now, L.offset + t), w: m.basis[i] }));
      L.frames += m.t.length;
      return;
    }
    if (m.type === 'end') { say('live-status', `stream ended: ${m.frames} frames`); return; }
    if (m.type === 'error') say('live-status', `${m.code}: ${m.detail}`, true);
  };
  ws.onclose = (ev) => { if (state.live === L) stopLive(false); if (ev.code !== 1000 && !state.error) say('live-status', `stream closed (${ev.code})`, true); };
  tap.port.onmessage = (ev) => {
    if (ws.readyState !== WebSocket.OPEN || !L.names.length) return;
    L.pending.push(ev.data); L.pendingN += ev.data.length;
    if (L.pendingN < 1600) return;           // 100 ms frames
    const pcm = new Int16Array(L.pendingN);
    let o = 0;
    for (const part of L.pending) for (let i = 0; i < part.length; i++) pcm[o++] = Math.max(-32768, Math.min(32767, Math.round(part[i] * 32767)));
    L.pending = []; L.pendingN = 0;
    ws.send(pcm.buffer);
  };
  $('live').textContent = 'Stop live';
}

function stopLive(sendEnd = true) {
  const L = state.live;
  if (!L) return;
  if (sendEnd && L.ws.readyState === WebSocket.OPEN) L.ws.send(JSON.stringify({ type: 'end' }));
  L.media.getTracks().forEach((t) => t.stop());
  L.ctx.close();
  state.live = null;
  state.lastLive = { frames: L.frames, shown: L.shown };
  $('live').textContent = 'Start live';
}

$('live').onclick = async () => {
  if (state.live) { stopLive(); return; }
  try { await startLive(); } catch (e) { say('live-status', e.message, true); stopLive(false); }
};

if (state.key) refreshProfiles().catch(() => {});
