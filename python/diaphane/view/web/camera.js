// Camera motions, the same as diaphane.Camera.orbit / zoom / pan.
const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
const mul = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const norm = (a) => mul(a, 1 / Math.hypot(...a));

function rotate(v, axis, angle) {
  const c = Math.cos(angle), s = Math.sin(angle);
  return add(add(mul(v, c), mul(cross(axis, v), s)), mul(axis, dot(axis, v) * (1 - c)));
}

export function basis(cam) {
  const f = norm(sub(cam.focal_point, cam.position));
  const r = norm(cross(f, cam.view_up));
  return { f, r, u: cross(r, f) };
}

export function orbit(cam, dAz, dEl) {
  const up = norm(cam.view_up);
  const { r, u } = basis(cam);
  let back = sub(cam.position, cam.focal_point);
  back = rotate(back, up, dAz);
  const r2 = rotate(r, up, dAz);
  const limit = 0.02;
  const f2 = norm(mul(rotate(back, r2, -dEl), -1));
  if (Math.abs(dot(f2, up)) > 1 - limit) dEl = 0; // never look straight along the up axis
  back = rotate(back, r2, -dEl);
  const newUp = dEl ? rotate(u, r2, -dEl) : cam.view_up;
  return { ...cam, position: add(cam.focal_point, back), view_up: dEl ? newUp : cam.view_up };
}

export function zoom(cam, factor) {
  if (cam.projection === "orthographic") return { ...cam, view_height: cam.view_height / factor };
  const back = sub(cam.position, cam.focal_point);
  return { ...cam, position: add(cam.focal_point, mul(back, 1 / factor)) };
}

export function pan(cam, dx, dy) {
  const { r, u } = basis(cam);
  const dist = Math.hypot(...sub(cam.focal_point, cam.position));
  const h = cam.projection === "orthographic" ? cam.view_height : 2 * dist * Math.tan((cam.fov * Math.PI) / 360);
  const shift = add(mul(r, dx * h), mul(u, dy * h));
  return { ...cam, position: add(cam.position, shift), focal_point: add(cam.focal_point, shift) };
}
