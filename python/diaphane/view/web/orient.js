// Orientation: the world axes as the camera sees them (anatomical letters when
// the data's world space is RAS+, x/y/z otherwise), the six standard views and
// a scale bar in world units.
import { basis } from "./camera.js";

const SVG = "http://www.w3.org/2000/svg";
const COLORS = ["#e66a5c", "#6cc86a", "#5b9be6"];

// [label of +axis, label of -axis] per world axis
export function axisLabels(orientation) {
  if (orientation && orientation.anatomical) return [["R", "L"], ["A", "P"], ["S", "I"]];
  return [["x", "−x"], ["y", "−y"], ["z", "−z"]];
}

// Draw the three world axes into `svg` (viewBox -60..60) as `cam` shows them.
export function drawAxes(svg, cam, orientation) {
  const { f, r, u } = basis(cam);
  const labels = axisLabels(orientation);
  while (svg.firstChild) svg.removeChild(svg.firstChild);
  // screen: +x right, +y down; the axis pointing most toward the viewer is drawn last
  const items = [0, 1, 2].map((a) => ({ a, sx: r[a], sy: -u[a], depth: -f[a] }));
  items.sort((p, q) => p.depth - q.depth);
  const el = (name, attrs, text) => {
    const n = document.createElementNS(SVG, name);
    for (const [k, v] of Object.entries(attrs)) n.setAttribute(k, v);
    if (text !== undefined) n.textContent = text;
    svg.appendChild(n);
    return n;
  };
  for (const { a, sx, sy } of items) {
    const L = 36;
    el("line", { x1: -sx * L * 0.6, y1: -sy * L * 0.6, x2: sx * L, y2: sy * L, stroke: COLORS[a], class: "axis" });
    el("text", { x: sx * (L + 12), y: sy * (L + 12), fill: COLORS[a], class: "pos" }, labels[a][0]);
    el("text", { x: -sx * (L * 0.6 + 11), y: -sy * (L * 0.6 + 11), fill: COLORS[a], class: "neg" }, labels[a][1]);
  }
}

// The six standard views: the camera on the side of +x, -x, +y, -y, +z, -z,
// looking at the centre (up: superior / +z, or anterior / +y from above and below).
export function standardViews(orientation) {
  const L = orientation && orientation.anatomical ? axisLabels(orientation) : [["+x", "−x"], ["+y", "−y"], ["+z", "−z"]];
  const up = { z: [0, 0, 1], y: [0, 1, 0] };
  return [
    { label: L[0][0], title: "from the " + (orientation?.anatomical ? "right" : "+x side"), dir: [1, 0, 0], up: up.z },
    { label: L[0][1], title: "from the " + (orientation?.anatomical ? "left" : "−x side"), dir: [-1, 0, 0], up: up.z },
    { label: L[1][0], title: "from the " + (orientation?.anatomical ? "front" : "+y side"), dir: [0, 1, 0], up: up.z },
    { label: L[1][1], title: "from the " + (orientation?.anatomical ? "back" : "−y side"), dir: [0, -1, 0], up: up.z },
    { label: L[2][0], title: "from " + (orientation?.anatomical ? "above" : "the +z side"), dir: [0, 0, 1], up: up.y },
    { label: L[2][1], title: "from " + (orientation?.anatomical ? "below" : "the −z side"), dir: [0, 0, -1], up: up.y },
  ];
}

// The camera of a standard view: same distance to the centre, same projection.
export function viewFrom(cam, centre, view) {
  const d = Math.hypot(...[0, 1, 2].map((i) => cam.position[i] - cam.focal_point[i]));
  return { ...cam, focal_point: centre.slice(), position: centre.map((c, i) => c + view.dir[i] * d), view_up: view.up.slice() };
}

// World length shown by one CSS pixel at the focal point.
export function worldPerPixel(cam, cssHeight) {
  const d = Math.hypot(...[0, 1, 2].map((i) => cam.position[i] - cam.focal_point[i]));
  const h = cam.projection === "orthographic" ? cam.view_height : 2 * d * Math.tan((cam.fov * Math.PI) / 360);
  return h / Math.max(1, cssHeight);
}

// A bar of a round length (1, 2 or 5 × 10^k world units) near `target` CSS pixels.
export function scaleBar(el, cam, cssHeight, units, target = 100) {
  const wpp = worldPerPixel(cam, cssHeight);
  const want = wpp * target;
  const p = Math.pow(10, Math.floor(Math.log10(want)));
  const len = [1, 2, 5, 10].map((m) => m * p).reduce((best, v) => (Math.abs(v - want) < Math.abs(best - want) ? v : best));
  el.querySelector(".bar").style.width = `${len / wpp}px`;
  const text = len >= 1 ? String(+len.toPrecision(3)) : len.toPrecision(1);
  el.querySelector(".label").textContent = units ? `${text} ${units}` : text;
  el.dataset.length = String(len);
}
