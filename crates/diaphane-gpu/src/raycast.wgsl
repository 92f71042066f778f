// diaphane's GPU ray caster: one invocation per pixel of the image rectangle,
// one pass per brick; the per-pixel accumulator persists across passes, so the
// bricks of a volume rendered in visibility order continue each ray exactly
// where the previous brick left it.  Conventions as in docs/conventions.md:
// the global lattice t_k = k * dt from the ray's start, voxel-space points
// u = u0 + (k dt) du, ownership by position (half-open faces inside the domain),
// hardware trilinear filtering through texel centres, the same 1024-entry table.

struct Params {
    eye: vec4<f32>,         // xyz; w = 1 for orthographic
    forward: vec4<f32>,     // xyz; w = half width of the image plane
    right: vec4<f32>,       // xyz; w = half height
    up: vec4<f32>,          // xyz; w = dt (world units)
    origin: vec4<f32>,      // xyz domain origin; w = early-termination threshold (> 1: off)
    inv_spacing: vec4<f32>, // xyz; w = value scale (texel -> data units)
    region_lo: vec4<f32>,   // xyz owned region (voxel coordinates); w = value offset
    region_hi: vec4<f32>,   // xyz; w = closed-face bits (x | y << 1 | z << 2), as f32
    stored_lo: vec4<f32>,   // xyz global voxel index of texel 0
    tex_size: vec4<f32>,    // xyz texels; w = table entries - 1
    dims: vec4<f32>,        // xyz domain dims; w = 1 for manual (unfiltered) sampling
    shading: vec4<f32>,     // ambient, diffuse, specular, shininess
    table: vec4<f32>,       // lo, scale, shading on (1/0), skipping on (1/0)
    grad_scale: vec4<f32>,  // 0.5 / spacing, xyz
    image: vec4<u32>,       // width, height, rect x0, rect y0
    rect: vec4<u32>,        // rect width, rect height, method (0 composite 1 max 2 min 3 mean), 0
    mcells: vec4<u32>,      // macrocells per axis xyz, shift
};

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var vol: texture_3d<f32>;
@group(0) @binding(2) var samp: sampler;
@group(0) @binding(3) var<storage, read> tf: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> clear_cells: array<u32>;
@group(0) @binding(5) var<storage, read> minmax: array<vec2<f32>>;
@group(0) @binding(6) var<storage, read_write> acc: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read_write> taken: array<u32>;  // samples interpolated, per pixel

const BIG: f32 = 3.0e38;

fn inside_axis(a: u32, v: f32) -> bool {
    let closed = (u32(P.region_hi.w) >> a) & 1u;
    let lo = P.region_lo[a];
    let hi = P.region_hi[a];
    return v >= lo && (v < hi || (closed == 1u && v <= hi));
}

fn inside(u: vec3<f32>) -> bool {
    return inside_axis(0u, u.x) && inside_axis(1u, u.y) && inside_axis(2u, u.z);
}

fn point(u0: vec3<f32>, du: vec3<f32>, k: u32) -> vec3<f32> {
    let t = f32(k) * P.up.w;
    return u0 + t * du;
}

fn texel(c: vec3<i32>) -> f32 {
    return textureLoad(vol, c, 0).r * P.inv_spacing.w + P.region_lo.w;
}

// value at a local voxel coordinate (texel i at local coordinate i)
fn value(local: vec3<f32>) -> f32 {
    if (P.dims.w > 0.5) {
        // manual trilinear (formats the adapter cannot filter)
        let n = vec3<i32>(P.tex_size.xyz);
        let c = clamp(vec3<i32>(floor(local)), vec3<i32>(0), n - vec3<i32>(2));
        let f = clamp(local - vec3<f32>(c), vec3<f32>(0.0), vec3<f32>(1.0));
        let x00 = mix(texel(c), texel(c + vec3<i32>(1, 0, 0)), f.x);
        let x10 = mix(texel(c + vec3<i32>(0, 1, 0)), texel(c + vec3<i32>(1, 1, 0)), f.x);
        let x01 = mix(texel(c + vec3<i32>(0, 0, 1)), texel(c + vec3<i32>(1, 0, 1)), f.x);
        let x11 = mix(texel(c + vec3<i32>(0, 1, 1)), texel(c + vec3<i32>(1, 1, 1)), f.x);
        return mix(mix(x00, x10, f.y), mix(x01, x11, f.y), f.z);
    }
    let uvw = (local + vec3<f32>(0.5)) / P.tex_size.xyz;
    return textureSampleLevel(vol, samp, uvw, 0.0).r * P.inv_spacing.w + P.region_lo.w;
}

// central differences at a stored voxel, one-sided only at the domain's faces
fn voxel_gradient(c: vec3<i32>) -> vec3<f32> {
    var g = vec3<f32>(0.0);
    let gl = c + vec3<i32>(P.stored_lo.xyz);
    let n = vec3<i32>(P.dims.xyz);
    for (var a = 0; a < 3; a = a + 1) {
        var e = vec3<i32>(0);
        e[a] = 1;
        var d: f32;
        if (gl[a] == 0) {
            d = (texel(c + e) - texel(c)) * 2.0;
        } else if (gl[a] == n[a] - 1) {
            d = (texel(c) - texel(c - e)) * 2.0;
        } else {
            d = texel(c + e) - texel(c - e);
        }
        g[a] = d * P.grad_scale[a];
    }
    return g;
}

fn gradient(local: vec3<f32>) -> vec3<f32> {
    let n = vec3<i32>(P.tex_size.xyz);
    let c = clamp(vec3<i32>(floor(local)), vec3<i32>(0), n - vec3<i32>(2));
    let f = clamp(local - vec3<f32>(c), vec3<f32>(0.0), vec3<f32>(1.0));
    let g000 = voxel_gradient(c);
    let g100 = voxel_gradient(c + vec3<i32>(1, 0, 0));
    let g010 = voxel_gradient(c + vec3<i32>(0, 1, 0));
    let g110 = voxel_gradient(c + vec3<i32>(1, 1, 0));
    let g001 = voxel_gradient(c + vec3<i32>(0, 0, 1));
    let g101 = voxel_gradient(c + vec3<i32>(1, 0, 1));
    let g011 = voxel_gradient(c + vec3<i32>(0, 1, 1));
    let g111 = voxel_gradient(c + vec3<i32>(1, 1, 1));
    return mix(mix(mix(g000, g100, f.x), mix(g010, g110, f.x), f.y),
               mix(mix(g001, g101, f.x), mix(g011, g111, f.x), f.y), f.z);
}

fn lookup(v: f32) -> vec4<f32> {
    let n1 = P.tex_size.w;
    let x = clamp((v - P.table.x) * P.table.y, 0.0, n1);
    let i = min(u32(x), u32(n1) - 1u);
    let f = x - f32(i);
    return mix(tf[i], tf[i + 1u], f);
}

fn shade(c: vec3<f32>, g: vec3<f32>, light: vec3<f32>) -> vec3<f32> {
    let n2 = dot(g, g);
    if (!(n2 > 0.0) || n2 > BIG) {
        return c;
    }
    let ndl = min(abs(dot(g, light)) / sqrt(n2), 1.0);
    var spec = 0.0;
    if (P.shading.z > 0.0) {
        spec = P.shading.z * pow(ndl, P.shading.w);
    }
    return min(c * (P.shading.x + P.shading.y * ndl) + vec3<f32>(spec), vec3<f32>(1.0));
}

@compute @workgroup_size(8, 8, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= P.rect.x || gid.y >= P.rect.y) {
        return;
    }
    let px = gid.x + P.image.z;
    let py = gid.y + P.image.w;
    let idx = gid.y * P.rect.x + gid.x;
    var s = acc[idx];
    let method = P.rect.z;
    if (method == 0u && s.w >= P.origin.w) {
        return; // this ray terminated in an earlier brick
    }
    // the ray of the pixel centre
    let sx = ((f32(px) + 0.5) / f32(P.image.x)) * 2.0 - 1.0;
    let sy = 1.0 - ((f32(py) + 0.5) / f32(P.image.y)) * 2.0;
    let offset = P.right.xyz * (sx * P.forward.w) + P.up.xyz * (sy * P.right.w);
    var start = P.eye.xyz;
    var dir = P.forward.xyz;
    if (P.eye.w > 0.5) {
        start = P.eye.xyz + offset;
    } else {
        dir = normalize(P.forward.xyz + offset);
    }
    let u0 = (start - P.origin.xyz) * P.inv_spacing.xyz;
    let du = dir * P.inv_spacing.xyz;
    let dt = P.up.w;
    // lattice range through the owned region: slab test, widened, ends trimmed
    var t0 = 0.0;
    var t1 = BIG;
    for (var a = 0u; a < 3u; a = a + 1u) {
        if (du[a] == 0.0) {
            if (!inside_axis(a, u0[a])) {
                return;
            }
        } else {
            let ta = (P.region_lo[a] - u0[a]) / du[a];
            let tb = (P.region_hi[a] - u0[a]) / du[a];
            t0 = max(t0, min(ta, tb));
            t1 = min(t1, max(ta, tb));
        }
    }
    if (!(t0 <= t1 + dt)) {
        return;
    }
    var k0 = u32(max(floor(t0 / dt) - 1.0, 0.0));
    var k1 = u32(ceil(t1 / dt) + 1.0);
    var guard = 0u;
    loop {
        if (k0 > k1 || inside(point(u0, du, k0)) || guard > 8u) { break; }
        k0 = k0 + 1u;
        guard = guard + 1u;
    }
    guard = 0u;
    loop {
        if (k1 <= k0 || inside(point(u0, du, k1)) || guard > 8u) { break; }
        k1 = k1 - 1u;
        guard = guard + 1u;
    }
    if (k0 > k1 || !inside(point(u0, du, k0)) || !inside(point(u0, du, k1))) {
        return;
    }
    let light = -dir;
    let threshold = P.origin.w;
    let shift = P.mcells.w;
    let cells = vec3<i32>(P.tex_size.xyz) - vec3<i32>(2);
    var k = k0;
    var n = 0u;
    loop {
        if (k > k1) { break; }
        let u = point(u0, du, k);
        let local = u - P.stored_lo.xyz;
        if (P.table.w > 0.5) {
            let c = clamp(vec3<i32>(floor(local)), vec3<i32>(0), cells);
            let m = vec3<u32>(c) >> vec3<u32>(shift);
            let mi = m.x + P.mcells.x * (m.y + P.mcells.y * m.z);
            var skip = false;
            if (method == 0u) {
                skip = clear_cells[mi] != 0u;
            } else if (method == 1u) {
                skip = minmax[mi].y <= s.x && s.y > 0.0;
            } else if (method == 2u) {
                skip = minmax[mi].x >= s.x && s.y > 0.0;
            }
            if (minmax[mi].x > minmax[mi].y) {
                skip = true; // no finite voxel in the cell
            }
            if (skip) {
                // jump to the first lattice point at or after the macrocell's exit
                var t_exit = BIG;
                for (var a = 0u; a < 3u; a = a + 1u) {
                    if (du[a] != 0.0) {
                        let lo = f32(m[a] << shift);
                        var plane = lo;
                        if (du[a] > 0.0) {
                            plane = min(lo + f32(1u << shift), P.tex_size[a] - 1.0);
                        }
                        t_exit = min(t_exit, (plane + P.stored_lo[a] - u0[a]) / du[a]);
                    }
                }
                let kn = u32(max(ceil(t_exit / dt - 1e-4), 0.0));
                k = max(k + 1u, kn);
                continue;
            }
        }
        let v = value(local);
        k = k + 1u;
        if (v != v) {
            continue; // NaN: transparent
        }
        n = n + 1u;
        if (method == 0u) {
            let e = lookup(v);
            if (e.w > 0.0) {
                var c = e.xyz;
                if (P.table.z > 0.5) {
                    c = shade(c, gradient(local), light);
                }
                let w = (1.0 - s.w) * e.w;
                s = vec4<f32>(s.xyz + w * c, s.w + w);
                if (s.w >= threshold) { break; }
            }
        } else if (method == 1u) {
            s = vec4<f32>(max(s.x, v), s.y + 1.0, 0.0, 0.0);
        } else if (method == 2u) {
            s = vec4<f32>(min(s.x, v), s.y + 1.0, 0.0, 0.0);
        } else {
            s = vec4<f32>(s.x + v, s.y + 1.0, 0.0, 0.0);
        }
    }
    acc[idx] = s;
    taken[idx] = taken[idx] + n;
}
