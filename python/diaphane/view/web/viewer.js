// The diaphane viewer: shows frames from the server's WebSocket and steers it.
import { parseFrame, decodePiece } from "./protocol.js";
import { orbit, zoom, pan } from "./camera.js";
import { TFEditor } from "./tfeditor.js";

const $ = (id) => document.getElementById(id);
const canvas = $("view");
const ctx = canvas.getContext("2d");
const params = new URLSearchParams(location.search);
const token = params.get("token") || "";
let ws, info = null, state = null, seq = 0;
const sentAt = new Map();
const times = [];
let latency = null;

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
  if (msg.type === "info") { info = msg; state = msg.state; setup(); $("connection").textContent = "connected"; }
  else if (msg.type === "waiting") $("connection").textContent = msg.message;
  else if (msg.type === "error") showMessage(msg.message);
  else if (msg.type === "status") {
    showMessage(msg.message, "info");
    if (msg.job === false) $("connection").textContent = msg.message;
    else if (msg.job === true) $("connection").textContent = "connected";
  }
}

// -- frames --------------------------------------------------------------------
const pending = new Map();
async function onFrame(buffer) {
  const f = parseFrame(buffer);
  const img = await decodePiece(f);
  const sx = canvas.width / f.fullW, sy = canvas.height / f.fullH;
  if (img instanceof ImageData) {
    if (sx === 1 && sy === 1) ctx.putImageData(img, f.x, f.y);
    else { const b = await createImageBitmap(img); ctx.drawImage(b, f.x * sx, f.y * sy, f.w * sx, f.h * sy); }
  } else {
    ctx.imageSmoothingEnabled = true;
    ctx.drawImage(img, f.x * sx, f.y * sy, f.w * sx, f.h * sy);
  }
  const got = (pending.get(f.frame) || 0) + 1;
  if (got < f.pieces) { pending.set(f.frame, got); return; }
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
  if (info && info.n_steps > 1) { $("time").value = f.timeStep; $("time-v").textContent = f.timeStep; }
  canvas.dataset.frames = String((+canvas.dataset.frames || 0) + 1);
}

// -- controls ------------------------------------------------------------------
let tfEditor;
function lohi() { return [parseFloat($("dom-lo").value), parseFloat($("dom-hi").value)]; }

function sendTF() {
  const [lo, hi] = lohi();
  if (!(hi > lo)) { showMessage("the value range needs min < max"); return; }
  const op = tfEditor.points.map(([x, a]) => [lo + x * (hi - lo), a]);
  send({ type: "tf", colormap: $("colormap").value, opacities: op, domain: [lo, hi] });
}

function setup() {
  $("volume-name").textContent = `${info.name} · ${info.dims.join("×")}`;
  canvas.width = state.size[0]; canvas.height = state.size[1];
  const cm = $("colormap"); cm.innerHTML = "";
  for (const name of Object.keys(info.colormaps)) cm.add(new Option(name, name, false, name === state.colormap));
  const me = $("method"); me.innerHTML = "";
  for (const m of info.methods) me.add(new Option(m, m, false, m === state.method));
  $("shading").checked = state.shading;
  $("dom-lo").value = state.domain[0]; $("dom-hi").value = state.domain[1];
  const [lo, hi] = state.domain;
  if (!tfEditor) tfEditor = new TFEditor($("tf"), () => scheduleTF());
  tfEditor.set(state.opacities.map(([v, a]) => [(v - lo) / (hi - lo), a]), info.histogram || [], info.colormaps[state.colormap]);
  if (info.n_steps > 1) { $("time-section").hidden = false; $("time").max = info.n_steps - 1; }
}

let tfQueued = false;
function scheduleTF() { if (!tfQueued) { tfQueued = true; requestAnimationFrame(() => { tfQueued = false; sendTF(); }); } }

$("colormap").addEventListener("change", () => { tfEditor.colors = info.colormaps[$("colormap").value]; tfEditor.draw(); sendTF(); });
for (const id of ["dom-lo", "dom-hi"]) $(id).addEventListener("change", sendTF);
$("method").addEventListener("change", () => send({ type: "settings", method: $("method").value }));
$("shading").addEventListener("change", () => send({ type: "settings", shading: $("shading").checked }));
for (const [id, key, num] of [["step", "step", parseFloat], ["jpeg", "jpeg_quality", (x) => parseInt(x, 10)],
                              ["scale", "interaction_scale", parseFloat]]) {
  $(id).addEventListener("input", () => { $(`${id}-v`).textContent = $(id).value; send({ type: "settings", [key]: num($(id).value) }); });
}
let playing = false;
$("play").addEventListener("click", () => {
  playing = !playing; $("play").textContent = playing ? "❚❚ pause" : "▶ play";
  send({ type: "play", playing, fps: 10 });
});
$("time").addEventListener("input", () => { $("time-v").textContent = $("time").value; send({ type: "time", step: parseInt($("time").value, 10) }); });
$("save").addEventListener("click", () => {
  canvas.toBlob((b) => { const a = document.createElement("a"); a.href = URL.createObjectURL(b); a.download = "diaphane.png"; a.click(); });
});
$("reset").addEventListener("click", () => { if (info) { state.camera = info.state.camera; sendCamera(false); } });

// -- camera: mouse, wheel, touch -------------------------------------------------
function sendCamera(interacting = true) {
  const c = state.camera;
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
});
canvas.addEventListener("pointermove", (e) => {
  if (!state || !pointers.has(e.pointerId)) return;
  const prev = pointers.get(e.pointerId);
  pointers.set(e.pointerId, [e.clientX, e.clientY]);
  const b = canvas.getBoundingClientRect();
  if (pointers.size === 1) {
    const dx = (e.clientX - prev[0]) / b.height, dy = (e.clientY - prev[1]) / b.height;
    if (e.shiftKey || e.buttons === 2 || e.buttons === 4) state.camera = pan(state.camera, -dx, dy);
    else state.camera = orbit(state.camera, -dx * Math.PI, -dy * Math.PI);
  } else if (pointers.size === 2) {
    const [a, c] = [...pointers.values()];
    const d = Math.hypot(a[0] - c[0], a[1] - c[1]), mid = [(a[0] + c[0]) / 2, (a[1] + c[1]) / 2];
    if (last) {
      state.camera = zoom(state.camera, d / last.d);
      state.camera = pan(state.camera, -(mid[0] - last.mid[0]) / b.height, (mid[1] - last.mid[1]) / b.height);
    }
    last = { d, mid };
  }
  scheduleCamera();
});
const release = (e) => { pointers.delete(e.pointerId); last = null; if (!pointers.size) canvas.classList.remove("dragging"); };
canvas.addEventListener("pointerup", release);
canvas.addEventListener("pointercancel", release);
canvas.addEventListener("contextmenu", (e) => e.preventDefault());
canvas.addEventListener("wheel", (e) => {
  e.preventDefault();
  if (!state) return;
  state.camera = zoom(state.camera, Math.exp(-e.deltaY * 0.0015));
  scheduleCamera();
}, { passive: false });
canvas.addEventListener("dblclick", () => $("reset").click());

connect();
