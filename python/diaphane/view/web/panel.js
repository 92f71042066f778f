// The side panel: transfer function (editor, presets, colour map, domain, files),
// clip planes, standard views, rendering settings, time, and saving.  It shows
// the server's state (`apply`) and sends what the user changes (`app.send`).
import { TFEditor } from "./tfeditor.js";
import { ClipPlanes } from "./clip.js";
import { standardViews, viewFrom } from "./orient.js";
import { downloadJSON, kindOf, pickJSON } from "./files.js";

const $ = (id) => document.getElementById(id);

export class Panel {
  constructor(app) {
    this.app = app;
    this.custom = false;     // the colours are a file's or a preset's, not a named colour map
    this.playing = false;
    this.editor = new TFEditor($("tf"), () => this.scheduleTF());
    this.clip = new ClipPlanes($("clip-list"), $("clip-add"), () => app.state.camera,
                               (planes, interacting) => app.send({ type: "clip", planes, interacting }));
    this.wire();
  }

  // -- from the server -----------------------------------------------------------
  setup() {
    const { info } = this.app;
    const axes = info.orientation && info.orientation.axes;  // "RAS", "LPS (x, y flipped)", ...
    $("volume-name").textContent = `${info.name} · ${info.dims.join("×")}` + (axes ? ` · ${axes}` : "");
    const cm = $("colormap"); cm.innerHTML = "";
    for (const name of Object.keys(info.colormaps)) cm.add(new Option(name, name));
    const me = $("method"); me.innerHTML = "";
    for (const m of info.methods) me.add(new Option(m, m));
    const pr = $("preset"); pr.length = 1;
    for (const p of info.presets || []) pr.add(new Option(p, p));
    this.clip.setBounds(info.bounds);
    const views = $("views"); views.innerHTML = "";
    for (const v of standardViews(info.orientation)) {
      const b = document.createElement("button");
      b.type = "button"; b.textContent = v.label; b.title = `view ${v.title}`; b.dataset.view = v.label;
      b.addEventListener("click", () => this.app.setCamera(viewFrom(this.app.state.camera, this.centre(), v), false));
      views.appendChild(b);
    }
    if (info.n_steps > 1) { $("time-section").hidden = false; $("time").max = info.n_steps - 1; }
    this.apply(this.app.state);
  }

  centre() { const [lo, hi] = this.app.info.bounds; return lo.map((v, i) => (v + hi[i]) / 2); }

  apply(st) {
    const { info } = this.app;
    const [lo, hi] = st.domain;
    $("dom-lo").value = lo; $("dom-hi").value = hi;
    const named = st.colormap in info.colormaps && (!st.colors || st.colors.length === info.colormaps[st.colormap].length);
    this.custom = !named;
    const cm = $("colormap");
    for (const o of [...cm.options]) if (o.dataset.custom) o.remove();
    if (named) cm.value = st.colormap;
    else { const o = new Option(st.colormap || "custom", "", true, true); o.dataset.custom = "1"; cm.add(o); }
    const colors = named ? info.colormaps[st.colormap] : st.colors.map(([v, r, g, b]) => [(v - lo) / (hi - lo), r, g, b]);
    this.editor.set(st.opacities.map(([v, a]) => [(v - lo) / (hi - lo), a]), info.histogram || [], colors);
    $("method").value = st.method;
    $("shading").checked = st.shading;
    $("jitter").checked = !!st.jitter;
    $("preintegrated").checked = !!st.preintegrated;
    for (const [id, v] of [["step", st.step], ["jpeg", st.jpeg_quality], ["scale", st.interaction_scale]]) {
      $(id).value = v; $(`${id}-v`).textContent = String(v);
    }
    this.clip.set(st.clip_planes || []);
    $("fps").value = st.fps; $("loop").checked = st.loop;
    this.setPlaying(st.playing);
    this.showStep(st.time);
  }

  showStep(t) { $("time").value = t; $("time-v").textContent = String(t); }

  setPlaying(p) { this.playing = p; $("play").textContent = p ? "❚❚ pause" : "▶ play"; }

  // -- to the server ---------------------------------------------------------------
  lohi() { return [parseFloat($("dom-lo").value), parseFloat($("dom-hi").value)]; }

  sendTF() {
    const [lo, hi] = this.lohi();
    if (!(hi > lo)) { this.app.showMessage("the value range needs min < max"); return; }
    const toData = (x) => lo + x * (hi - lo);
    const msg = { type: "tf", opacities: this.editor.points.map(([x, a]) => [toData(x), a]), domain: [lo, hi] };
    if (this.custom) {
      msg.colors = this.editor.colors.map(([x, r, g, b]) => [toData(x), r, g, b]);
      msg.name = $("colormap").selectedOptions[0]?.textContent || "custom";
    } else msg.colormap = $("colormap").value;
    this.app.send(msg);
  }

  scheduleTF() {
    if (this.tfQueued) return;
    this.tfQueued = true;
    requestAnimationFrame(() => { this.tfQueued = false; this.sendTF(); });
  }

  togglePlay() {
    if (this.app.info.n_steps <= 1) return;
    this.setPlaying(!this.playing);
    this.sendPlay();
  }

  sendPlay() {
    const fps = Math.min(120, Math.max(0.1, parseFloat($("fps").value) || 10));
    this.app.send({ type: "play", playing: this.playing, fps, loop: $("loop").checked });
  }

  // the PNG size chosen in the menu: a multiple of the view's (still) frame size, or W×H
  pngSize() {
    const v = $("png-size").value, [w, h] = this.app.viewSize();
    if (v.includes("x")) return v.split("x").map((n) => parseInt(n, 10));
    const f = Math.min(parseInt(v, 10), 8192 / Math.max(w, h));
    return [Math.max(16, Math.round(w * f)), Math.max(16, Math.round(h * f))];
  }

  savePNG() { const [w, h] = this.pngSize(); this.app.send({ type: "snapshot", width: w, height: h }); }

  async load(expect) {
    let obj;
    try { obj = await pickJSON($("file")); } catch (e) { this.app.showMessage(e.message); return; }
    const kind = kindOf(obj);
    if (kind === "scene" && expect === "scene") this.app.send({ type: "scene", scene: obj });
    else if (kind === "preset" && expect === "transfer_function") this.app.send({ type: "preset", file: obj });
    else if (kind === "transfer_function" && expect === "transfer_function") {
      const lo = obj.domain ? obj.domain[0] : Math.min(...obj.colors.map((p) => p[0]), ...obj.opacities.map((p) => p[0]));
      const hi = obj.domain ? obj.domain[1] : Math.max(...obj.colors.map((p) => p[0]), ...obj.opacities.map((p) => p[0]));
      const msg = { type: "tf", colors: obj.colors, opacities: obj.opacities, domain: [lo, hi], name: obj.name || "custom" };
      this.app.send(msg);
      this.apply({ ...this.app.state, domain: [lo, hi], colormap: msg.name, colors: obj.colors, opacities: obj.opacities });
    } else this.app.showMessage(`not a ${expect === "scene" ? "scene" : "transfer function"} file`);
  }

  wire() {
    const { app } = this;
    $("colormap").addEventListener("change", () => {
      const name = $("colormap").value;
      if (!name) return;
      this.custom = false;
      for (const o of [...$("colormap").options]) if (o.dataset.custom) o.remove();
      this.editor.colors = app.info.colormaps[name]; this.editor.draw(); this.sendTF();
    });
    $("preset").addEventListener("change", () => {
      const name = $("preset").value;
      if (!name) return;
      const msg = { type: "preset", name };
      if ($("colormap").value) msg.colormap = $("colormap").value;
      app.send(msg);
      $("preset").value = "";
    });
    for (const id of ["dom-lo", "dom-hi"]) $(id).addEventListener("change", () => this.sendTF());
    $("method").addEventListener("change", () => app.send({ type: "settings", method: $("method").value }));
    for (const key of ["shading", "jitter", "preintegrated"]) {
      $(key).addEventListener("change", () => app.send({ type: "settings", [key]: $(key).checked }));
    }
    for (const [id, key, num] of [["step", "step", parseFloat], ["jpeg", "jpeg_quality", (x) => parseInt(x, 10)],
                                  ["scale", "interaction_scale", parseFloat]]) {
      $(id).addEventListener("input", () => { $(`${id}-v`).textContent = $(id).value; app.send({ type: "settings", [key]: num($(id).value) }); });
    }
    $("play").addEventListener("click", () => this.togglePlay());
    $("fps").addEventListener("change", () => this.sendPlay());
    $("loop").addEventListener("change", () => this.sendPlay());
    $("time").addEventListener("input", () => {
      $("time-v").textContent = $("time").value;
      app.send({ type: "time", step: parseInt($("time").value, 10) });
    });
    $("save").addEventListener("click", () => this.savePNG());
    $("tf-save").addEventListener("click", () => app.send({ type: "export", what: "transfer_function" }));
    $("scene-save").addEventListener("click", () => app.send({ type: "export", what: "scene" }));
    $("tf-load").addEventListener("click", () => this.load("transfer_function"));
    $("scene-load").addEventListener("click", () => this.load("scene"));
    $("reset").addEventListener("click", () => app.reset());
  }

  exported(msg) { downloadJSON(msg.data, msg.what === "scene" ? "diaphane-scene.json" : "diaphane-transfer-function.json"); }
}
