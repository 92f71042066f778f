// The transfer-function editor: an opacity curve with draggable points drawn
// over the data's histogram (log scale) and a strip of the colour map.
export class TFEditor {
  constructor(canvas, onChange) {
    this.c = canvas;
    this.ctx = canvas.getContext("2d");
    this.onChange = onChange;
    this.points = [];   // [[x in 0..1, alpha 0..1], ...] sorted by x
    this.hist = [];
    this.colors = [];
    this.drag = -1;
    const pos = (e) => {
      const b = this.c.getBoundingClientRect();
      return [(e.clientX - b.left) / b.width, 1 - (e.clientY - b.top) / (b.height - this.strip * b.height / this.c.height)];
    };
    this.strip = 14;
    this.c.addEventListener("pointerdown", (e) => {
      const [x, y] = pos(e);
      this.drag = this.nearest(x, y);
      if (e.button === 2 && this.drag >= 0 && this.points.length > 2) {
        this.points.splice(this.drag, 1); this.drag = -1; this.changed(); return;
      }
      if (this.drag >= 0) this.c.setPointerCapture(e.pointerId);
    });
    this.c.addEventListener("pointermove", (e) => {
      if (this.drag < 0) return;
      let [x, y] = pos(e);
      const i = this.drag, n = this.points.length;
      const lo = i === 0 ? 0 : this.points[i - 1][0] + 1e-4;
      const hi = i === n - 1 ? 1 : this.points[i + 1][0] - 1e-4;
      if (i === 0) x = 0; else if (i === n - 1) x = 1;
      this.points[i] = [Math.min(hi, Math.max(lo, x)), Math.min(1, Math.max(0, y))];
      this.changed();
    });
    const end = () => { this.drag = -1; };
    this.c.addEventListener("pointerup", end);
    this.c.addEventListener("pointercancel", end);
    this.c.addEventListener("dblclick", (e) => {
      const [x, y] = pos(e);
      this.points.push([Math.min(0.999, Math.max(0.001, x)), Math.min(1, Math.max(0, y))]);
      this.points.sort((a, b) => a[0] - b[0]);
      this.changed();
    });
    this.c.addEventListener("contextmenu", (e) => e.preventDefault());
  }
  nearest(x, y) {
    let best = -1, bd = 0.06;
    this.points.forEach((p, i) => { const d = Math.hypot(p[0] - x, (p[1] - y) * 0.6); if (d < bd) { bd = d; best = i; } });
    return best;
  }
  set(points, hist, colors) {
    this.points = points.map((p) => [p[0], p[1]]);
    if (hist) this.hist = hist;
    if (colors) this.colors = colors;
    this.draw();
  }
  changed() { this.draw(); this.onChange(this.points); }
  draw() {
    const { ctx } = this, W = this.c.width, H = this.c.height, S = this.strip, h = H - S;
    ctx.clearRect(0, 0, W, H);
    if (this.hist.length) {
      const m = Math.log1p(Math.max(...this.hist));
      ctx.fillStyle = "#39414f";
      const bw = W / this.hist.length;
      this.hist.forEach((c, i) => { const bh = (Math.log1p(c) / m) * h; ctx.fillRect(i * bw, h - bh, Math.ceil(bw), bh); });
    }
    const grad = ctx.createLinearGradient(0, 0, W, 0);
    for (const [x, r, g, b] of this.colors) grad.addColorStop(x, `rgb(${r * 255},${g * 255},${b * 255})`);
    ctx.fillStyle = this.colors.length ? grad : "#888";
    ctx.fillRect(0, h, W, S);
    ctx.strokeStyle = "#5bc0be"; ctx.lineWidth = 2; ctx.beginPath();
    this.points.forEach(([x, a], i) => { const px = x * W, py = h - a * h; i ? ctx.lineTo(px, py) : ctx.moveTo(px, py); });
    ctx.stroke();
    ctx.fillStyle = "#e8f6f6";
    for (const [x, a] of this.points) { ctx.beginPath(); ctx.arc(x * W, h - a * h, 4, 0, 2 * Math.PI); ctx.fill(); }
  }
}
