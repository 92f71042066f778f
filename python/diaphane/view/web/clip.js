// Clip planes: up to six (point, normal) planes in world space; the side the
// normal points to is kept.  Each plane has an offset along its normal from
// the volume's centre (a slider, or alt-drag on the view), a normal along x,
// y, z or the view direction, flip and remove.
import { basis } from "./camera.js";

const MAX_PLANES = 6;
const norm = (v) => { const l = Math.hypot(...v); return v.map((x) => x / l); };
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];

export class ClipPlanes {
  // list: the element that holds one row per plane; getCamera(): the current camera;
  // onChange(planes, interacting): the planes changed
  constructor(list, addButton, getCamera, onChange) {
    this.list = list;
    this.add = addButton;
    this.getCamera = getCamera;
    this.onChange = onChange;
    this.planes = [];       // [{ point: [3], normal: [3] }]
    this.selected = -1;
    this.centre = [0, 0, 0];
    this.reach = 1;         // half the diagonal of the volume's box
    addButton.addEventListener("click", () => this.addPlane());
  }

  setBounds(bounds) {
    const [lo, hi] = bounds;
    this.centre = lo.map((v, i) => (v + hi[i]) / 2);
    this.reach = Math.max(1e-9, Math.hypot(...lo.map((v, i) => hi[i] - v)) / 2);
  }

  // planes as the server sends them: [[point], [normal]] pairs
  set(pairs) {
    this.planes = pairs.map(([p, n]) => ({ point: p.slice(), normal: n.slice() }));
    if (this.selected >= this.planes.length) this.selected = this.planes.length - 1;
    this.render();
  }

  message() { return this.planes.map((p) => [...p.point, ...p.normal]); }

  changed(interacting = false) { this.render(); this.onChange(this.message(), interacting); }

  offset(p) { const n = norm(p.normal); return dot(p.point.map((v, i) => v - this.centre[i]), n); }

  place(p, offset) { const n = norm(p.normal); p.point = this.centre.map((c, i) => c + offset * n[i]); }

  // the view direction: what lies between the eye and the plane is cut away
  viewNormal() { return basis(this.getCamera()).f; }

  addPlane() {
    if (this.planes.length >= MAX_PLANES) return;
    this.planes.push({ point: this.centre.slice(), normal: this.viewNormal() });
    this.selected = this.planes.length - 1;
    this.changed();
  }

  setNormal(i, normal) {
    const p = this.planes[i], off = this.offset(p);
    p.normal = norm(normal);
    this.place(p, off);
    this.selected = i;
    this.changed();
  }

  flip(i) { const p = this.planes[i]; p.normal = p.normal.map((v) => -v); this.selected = i; this.changed(); }

  remove(i) {
    this.planes.splice(i, 1);
    this.selected = Math.min(this.selected, this.planes.length - 1);
    this.changed();
  }

  // move the selected plane along its normal by a drag of (dx, dy) CSS pixels
  // on a view where one CSS pixel is `wpp` world units
  drag(dx, dy, wpp) {
    const p = this.planes[this.selected];
    if (!p) return false;
    const { r, u } = basis(this.getCamera());
    const n = norm(p.normal);
    const sx = dot(n, r), sy = dot(n, u), s2 = sx * sx + sy * sy;
    // along the normal's image on the screen; a normal along the view moves with vertical drags
    const move = s2 > 0.05 ? (dx * sx - dy * sy) * wpp / s2 : -dy * wpp;
    this.place(p, Math.max(-this.reach, Math.min(this.reach, this.offset(p) + move)));
    this.changed(true);
    return true;
  }

  render() {
    this.list.innerHTML = "";
    this.add.disabled = this.planes.length >= MAX_PLANES;
    this.planes.forEach((p, i) => {
      const row = document.createElement("div");
      row.className = "plane" + (i === this.selected ? " selected" : "");
      row.dataset.index = String(i);
      const n = norm(p.normal).map((v) => v.toFixed(2)).join(", ");
      row.innerHTML = `<div class="row"><span class="name">plane ${i + 1}</span><span class="muted">n = (${n})</span></div>
        <label>offset <input class="offset" type="range" min="${-this.reach}" max="${this.reach}" step="${this.reach / 200}"></label>
        <div class="row buttons"><button data-n="x">x</button><button data-n="y">y</button><button data-n="z">z</button>
        <button data-n="view" title="perpendicular to the view direction">view</button>
        <button class="flip">flip</button><button class="remove">remove</button></div>`;
      const slider = row.querySelector(".offset");
      slider.value = String(this.offset(p));
      slider.addEventListener("input", () => { this.selected = i; this.place(p, parseFloat(slider.value)); this.onChange(this.message(), true); });
      slider.addEventListener("change", () => this.changed());
      row.addEventListener("pointerdown", () => {
        if (this.selected !== i) { this.selected = i; for (const el of this.list.children) el.classList.toggle("selected", el === row); }
      });
      for (const b of row.querySelectorAll("button[data-n]")) {
        b.addEventListener("click", () => {
          const k = b.dataset.n;
          this.setNormal(i, k === "view" ? this.viewNormal() : [k === "x" ? 1 : 0, k === "y" ? 1 : 0, k === "z" ? 1 : 0]);
        });
      }
      row.querySelector(".flip").addEventListener("click", () => this.flip(i));
      row.querySelector(".remove").addEventListener("click", () => this.remove(i));
      this.list.appendChild(row);
    });
  }
}
