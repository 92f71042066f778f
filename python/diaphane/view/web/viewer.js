// The diaphane viewer: shows frames from the server's WebSocket and steers it.
// Frames are rendered at the view's CSS size × devicePixelRatio (the server
// caps the long side at its --max-size, and scales them down while moving).
import { parseFrame, decodePiece } from "./protocol.js";
import { orbit, zoom, pan } from "./camera.js";
import { Panel } from "./panel.js";
import { drawAxes, scaleBar, worldPerPixel } from "./orient.js";
import { downloadBlob } from "./files.js";

const $ = (id) => document.getElementById(id);
const canvas = $("view");
const stage = $("stage");
const ctx = canvas.getContext("2d");
const params = new URLSearchParams(location.search);
const token = params.get("token") || "";
let ws, seq = 0;
const sentAt = new Map();
const times = [];
let latency = null;
// what arrived, for tests and for a look from the console: the last frames' sizes, levels
// and steps, the snapshots, the state shown
const record = (window.diaphane = { frames: [], snapshots: [], state: () => app.state });

const app = {
  info: null, state: null,
  send, showMessage,
  setCamera(cam, interacting = true) { app.state.camera = cam; decorate(); if (interacting) scheduleCamera(); else sendCamera(false); },
  viewSize: () => viewSize(),
  reset() { if (app.home) app.setCamera(structuredClone(app.home), false); },
};
const panel = new Panel(app);

// The server (or a relay) may go away and come back: reconnect without a reload.
function connect() {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  ws = new WebSocket(`${proto}://${location.host}/ws?token=${encodeURIComponent(token)}`);
  ws.binaryType = "arraybuffer";
  ws.onopen = () => { $("connection").textContent = "connected"; };
  ws.onclose = () => { $("connection").textContent = "disconnected — reconnecting…"; setTimeout(connect, 2000); };
  ws.onmessage = (ev) => (typeof ev.data === "string" ? onText(JSON.parse(ev.data)) : onFrame(ev.data));
}

function send(msg) {
  if (!ws || ws.readyState !== 1) return;
  msg.seq = ++seq;
  sentAt.set(seq, performance.now());
  if (sentAt.size > 500) sentAt.delete(sentAt.keys().next().value);
  ws.send(JSON.stringify(msg));
}

function showMessage(text, kind) {
  const m = $("message");
  m.textContent = text; m.className = kind || ""; m.hidden = false;
  clearTimeout(showMessage.t); showMessage.t = setTimeout(() => { m.hidden = true; }, 4000);
}

// A relay sends "waiting" until a job attaches, "info" again when one (re)attaches,
// and statuses with `job` when the job leaves or comes back.
function onText(msg) {
  if (msg.type === "info") {
    app.info = msg; app.state = structuredClone(msg.state); app.home = structuredClone(msg.state.camera);
    panel.setup(); sentSize = null; sendSize(); decorate();
    $("stat-step-row").hidden = !(msg.n_steps > 1);
    $("connection").textContent = "connected";
  } else if (msg.type === "waiting") $("connection").textContent = msg.message;
  else if (msg.type === "state") { app.state = { ...app.state, ...msg.state }; panel.apply(app.state); decorate(); }
  else if (msg.type === "export") panel.exported(msg);
  else if (msg.type === "error") showMessage(msg.message);
  else if (msg.type === "status") {
    showMessage(msg.message, "info");
    if (msg.job === false) $("connection").textContent = msg.message;
    else if (msg.job === true) $("connection").textContent = "connected";
  }
}

// -- the view's size ----------------------------------------------------------------
function viewSize() {
  const b = stage.getBoundingClientRect(), dpr = window.devicePixelRatio || 1;
  let w = Math.round(b.width * dpr), h = Math.round(b.height * dpr);
  const m = (app.state && app.state.max_size) || 2048, long = Math.max(w, h);
  if (long > m) { w = Math.round((w * m) / long); h = Math.round((h * m) / long); }
  return [Math.max(16, w), Math.max(16, h)];
}
let sentSize = null, sizeQueued = false;
function sendSize() {
  if (!app.state) return;
  const [w, h] = viewSize();
  if (sentSize && sentSize[0] === w && sentSize[1] === h) return;
  sentSize = [w, h];
  send({ type: "settings", size: [w, h] });
}
function scheduleSize() { if (!sizeQueued) { sizeQueued = true; requestAnimationFrame(() => { sizeQueued = false; sendSize(); decorate(); }); } }
new ResizeObserver(scheduleSize).observe(stage);
window.addEventListener("resize", scheduleSize);

// -- frames --------------------------------------------------------------------
const pending = new Map();
const snaps = new Map();
async function onFrame(buffer) {
  const f = parseFrame(buffer);
  if (f.level === 2) { onSnapshot(f); return; }
  const got = pending.get(f.frame) || 0;
  pending.set(f.frame, got + 1);
  if (got === 0 && (canvas.width !== f.fullW || canvas.height !== f.fullH)) { canvas.width = f.fullW; canvas.height = f.fullH; }
  const img = await decodePiece(f);
  if (img instanceof ImageData) ctx.putImageData(img, f.x, f.y);
  else ctx.drawImage(img, f.x, f.y, f.w, f.h);
  if (got + 1 < f.pieces) return;
  pending.delete(f.frame);
  const now = performance.now();
  if (sentAt.has(f.seq)) { latency = now - sentAt.get(f.seq); sentAt.delete(f.seq); }
  times.push(now);
  while (times.length && now - times[0] > 1000) times.shift();
  $("stat-fps").textContent = times.length.toString();
  $("stat-latency").textContent = latency === null ? "–" : latency.toFixed(0);
  $("stat-render").textContent = f.renderMs.toFixed(1);
  $("stat-encode").textContent = f.encodeMs.toFixed(1);
  $("stat-bytes").textContent = `${(buffer.byteLength / 1024).toFixed(1)} KiB`;
  const lv = f.dataLevel ? `, level ${f.dataLevel}` : "";
  $("stat-res").textContent = `${f.fullW}×${f.fullH} ${f.level ? f.codec + " (still)" : f.codec + " (moving" + lv + ")"}`;
  if (app.info && app.info.n_steps > 1) {
    $("stat-step").textContent = `${f.timeStep} / ${app.info.n_steps - 1}`;
    if (panel.playing) {
      panel.showStep(f.timeStep);
      if (!app.state.loop && f.timeStep === app.info.n_steps - 1) panel.setPlaying(false);
    }
  }
  const n = (+canvas.dataset.frames || 0) + 1;
  canvas.dataset.frames = String(n);
  record.frames.push({ n, w: f.fullW, h: f.fullH, level: f.level, step: f.timeStep, seq: f.seq });
  if (record.frames.length > 50) record.frames.shift();
  canvas.dataset.step = String(f.timeStep);
}

// a frame rendered at a chosen size for "Save PNG": assembled off screen, then downloaded
async function onSnapshot(f) {
  let s = snaps.get(f.frame);
  if (!s) {
    s = { canvas: document.createElement("canvas"), got: 0 };
    s.canvas.width = f.fullW; s.canvas.height = f.fullH;
    snaps.set(f.frame, s);
  }
  const img = await decodePiece(f), c = s.canvas.getContext("2d");
  if (img instanceof ImageData) c.putImageData(img, f.x, f.y); else c.drawImage(img, f.x, f.y);
  if (++s.got < f.pieces) return;
  snaps.delete(f.frame);
  record.snapshots.push({ w: f.fullW, h: f.fullH });
  s.canvas.toBlob((b) => downloadBlob(b, `diaphane-${f.fullW}x${f.fullH}.png`), "image/png");
}

// -- orientation and scale ----------------------------------------------------------
function decorate() {
  if (!app.state) return;
  drawAxes($("axes"), app.state.camera, app.info.orientation);
  const units = (app.info.orientation && app.info.orientation.units) || "";
  scaleBar($("scalebar"), app.state.camera, stage.getBoundingClientRect().height, units);
}

// -- camera: mouse, wheel, touch, keys ----------------------------------------------
function sendCamera(interacting = true) {
  const c = app.state.camera;
  const msg = { type: "camera", position: c.position, focal_point: c.focal_point, view_up: c.view_up, interacting };
  if (c.projection === "orthographic") { msg.projection = "orthographic"; msg.view_height = c.view_height; } else msg.fov = c.fov;
  send(msg);
}
let camQueued = false;
function scheduleCamera() { if (!camQueued) { camQueued = true; requestAnimationFrame(() => { camQueued = false; sendCamera(); }); } }

const pointers = new Map();
let last = null;
canvas.addEventListener("pointerdown", (e) => {
  canvas.setPointerCapture(e.pointerId); canvas.classList.add("dragging");
  pointers.set(e.pointerId, [e.clientX, e.clientY]); last = null;
  stage.focus({ preventScroll: true });
});
canvas.addEventListener("pointermove", (e) => {
  if (!app.state || !pointers.has(e.pointerId)) return;
  const prev = pointers.get(e.pointerId);
  pointers.set(e.pointerId, [e.clientX, e.clientY]);
  const b = canvas.getBoundingClientRect();
  let cam = app.state.camera;
  if (pointers.size === 1) {
    if (e.altKey && panel.clip.drag(e.clientX - prev[0], e.clientY - prev[1], worldPerPixel(cam, b.height))) return;
    const dx = (e.clientX - prev[0]) / b.height, dy = (e.clientY - prev[1]) / b.height;
    if (e.shiftKey || e.buttons === 2 || e.buttons === 4) cam = pan(cam, -dx, dy);
    else cam = orbit(cam, -dx * Math.PI, -dy * Math.PI);
  } else if (pointers.size === 2) {
    const [a, c] = [...pointers.values()];
    const d = Math.hypot(a[0] - c[0], a[1] - c[1]), mid = [(a[0] + c[0]) / 2, (a[1] + c[1]) / 2];
    if (last) cam = pan(zoom(cam, d / last.d), -(mid[0] - last.mid[0]) / b.height, (mid[1] - last.mid[1]) / b.height);
    last = { d, mid };
  }
  app.setCamera(cam);
});
const release = (e) => { pointers.delete(e.pointerId); last = null; if (!pointers.size) canvas.classList.remove("dragging"); };
canvas.addEventListener("pointerup", release);
canvas.addEventListener("pointercancel", release);
canvas.addEventListener("contextmenu", (e) => e.preventDefault());
canvas.addEventListener("wheel", (e) => {
  e.preventDefault();
  if (app.state) app.setCamera(zoom(app.state.camera, Math.exp(-e.deltaY * 0.0015)));
}, { passive: false });
canvas.addEventListener("dblclick", () => app.reset());

const TURN = (5 * Math.PI) / 180;
const KEYS = {
  ArrowLeft: () => app.setCamera(orbit(app.state.camera, -TURN, 0)),
  ArrowRight: () => app.setCamera(orbit(app.state.camera, TURN, 0)),
  ArrowUp: () => app.setCamera(orbit(app.state.camera, 0, TURN)),
  ArrowDown: () => app.setCamera(orbit(app.state.camera, 0, -TURN)),
  "+": () => app.setCamera(zoom(app.state.camera, 1.1)),
  "=": () => app.setCamera(zoom(app.state.camera, 1.1)),
  "-": () => app.setCamera(zoom(app.state.camera, 1 / 1.1)),
  r: () => app.reset(),
  " ": () => panel.togglePlay(),
  s: () => panel.savePNG(),
};
window.addEventListener("keydown", (e) => {
  const t = e.target, action = KEYS[e.key.length === 1 ? e.key.toLowerCase() : e.key];
  if (!app.state || !action || e.ctrlKey || e.metaKey || e.altKey) return;
  if (t && ["INPUT", "SELECT", "TEXTAREA"].includes(t.tagName)) return; // the control's own keys
  if (t && t.tagName === "BUTTON") t.blur(); // space would also press the focused button
  e.preventDefault();
  action();
});

connect();
