// View-aligned texture slicing: the technique of the first hardware volume
// renderers (Cabral et al. 1994; Wilson et al. 1994), here as the comparison for
// ray casting.  Planes perpendicular to the view direction, at depths
// d_j = j * dt from the eye (orthographic: from the plane through it), are drawn
// through the 3D texture front to back and blended under what is already there:
// C += (1 - A) a c, A += (1 - A) a.  The planes come from one global set, the same
// for every brick; each brick draws the planes' polygons through its box and a
// fragment is kept only where its point lies in the brick's owned region (by
// position, half-open faces, as the ray caster decides), so bricks meet without
// seams.  The point of a fragment is not interpolated from the polygon's
// vertices but computed from its pixel's ray and its plane, the same in every
// brick; clip planes are decided on the same point.  Opacity is corrected for
// the distance between planes along each pixel's ray (dt / cos of its angle to
// the view direction); there is no early ray termination and no empty-space
// skipping.  The projections blend with max / min / add: value in red, sample
// count in alpha.

override METHOD: u32 = 0u;    // 0 composite, 1 maximum, 2 minimum, 3 average
override SHADE: bool = false; // Blinn-Phong headlight (composite only)

struct VertexOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) @interpolate(flat) plane: u32,
};

// A vertex: a world point of plane `p.w`.  Clip coordinates of the image
// rectangle (the render target is the rectangle, not the whole image).
@vertex
fn vs(@location(0) p: vec4<f32>) -> VertexOut {
    let v = p.xyz - P.eye;
    var w = dot(v, P.forward);
    if (P.orthographic != 0u) {
        w = 1.0;
    }
    let xc = dot(v, P.right) / P.half_w;
    let yc = dot(v, P.up) / P.half_h;
    let full = vec2<f32>(P.image);
    let o = vec2<f32>(P.rect_origin);
    let n = vec2<f32>(P.rect_size);
    let x = xc * (full.x / n.x) + w * ((full.x - 2.0 * o.x) / n.x - 1.0);
    let y = yc * (full.y / n.y) + w * (1.0 - (full.y - 2.0 * o.y) / n.y);
    var out: VertexOut;
    out.clip = vec4<f32>(x, y, 0.5 * w, w);
    out.plane = u32(p.w);
    return out;
}

@fragment
fn fs(in: VertexOut) -> @location(0) vec4<f32> {
    let px = u32(floor(in.clip.x)) + P.rect_origin.x;
    let py = u32(floor(in.clip.y)) + P.rect_origin.y;
    let ray = pixel_ray(px, py);
    let d = f32(in.plane) * P.dt;
    var cos_t = 1.0;
    if (P.orthographic == 0u) {
        cos_t = dot(ray.dir, P.forward);
    }
    let u0 = (ray.start - P.origin) * P.inv_spacing;
    let du = ray.dir * P.inv_spacing;
    let u = u0 + (d / cos_t) * du;
    if (!inside(u) || !clip_keeps(u)) {
        discard;
    }
    let local = u - P.stored_lo;
    let v = value(local);
    if (is_nan(v)) {
        discard; // NaN: transparent
    }
    if (METHOD != 0u) {
        return vec4<f32>(v, 0.0, 0.0, 1.0);
    }
    let e = lookup(v);
    if (!(e.w > 0.0)) {
        discard;
    }
    // the table's opacity is per lattice step dt; this ray crosses dt / cos_t
    let a = 1.0 - pow(max(1.0 - e.w, 1e-30), 1.0 / cos_t);
    var c = e.xyz;
    if (SHADE) {
        c = shade(c, gradient(local), -ray.dir);
    }
    return vec4<f32>(c * a, a);
}
