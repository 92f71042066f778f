// What diaphane's two GPU techniques share (raycast.wgsl: ray casting in a
// compute shader; slices.wgsl: view-aligned slicing in a render pipeline): the
// uniform block, the volume texture and table, ownership by position,
// sampling, gradients, the table look-up and shading.  Each pipeline's source
// is this file followed by its own.

override MANUAL: bool = false; // trilinear by hand (formats the adapter cannot filter)
// gradients from filtered samples (formats the adapter filters to float
// precision); else from texel loads (llvmpipe filters r8unorm to 8 bits)
override FILTERED_GRADIENT: bool = true;

// Mirrors params.rs `Params` field for field (vec3 + scalar fill 16 bytes).
struct Params {
    eye: vec3<f32>, half_w: f32,
    forward: vec3<f32>, half_h: f32,
    right: vec3<f32>, dt: f32,
    up: vec3<f32>, threshold: f32,          // early termination (> 1: off)
    origin: vec3<f32>, value_scale: f32,    // data value = texel * scale + offset
    inv_spacing: vec3<f32>, value_offset: f32,
    region_lo: vec3<f32>, table_lo: f32,    // owned region, voxel coordinates
    region_hi: vec3<f32>, table_scale: f32,
    stored_lo: vec3<f32>, table_last: f32,  // global voxel index of texel 0
    tex_size: vec3<f32>, closed: u32,       // closed high faces: x | y << 1 | z << 2
    dims: vec3<f32>, cell_shift: u32,       // domain voxels; macrocell edge as a shift
    grad_scale: vec3<f32>, orthographic: u32,
    shading: vec4<f32>,                     // ambient, diffuse, specular, shininess
    cells: vec3<u32>, transpose: u32,       // macrocells per axis; 1: invocation x runs along image y
    image: vec2<u32>, rect_origin: vec2<u32>,
    rect_size: vec2<u32>, clip_count: u32, pad1: u32,
    clip: array<vec4<f32>, 6>,              // voxel-space planes: u kept when dot(xyz, u) + w >= 0
    pre_lo: f32, pre_scale: f32,            // pre-integrated table: value of entry 0, entries per unit
    pre_n: u32, nz_base: u32,               // its entries per axis; where the 1D table's nonzero counts start
};

@group(0) @binding(0) var<uniform> P: Params;
@group(0) @binding(1) var vol: texture_3d<f32>;
@group(0) @binding(2) var samp: sampler;
@group(0) @binding(3) var<storage, read> tf: array<vec4<f32>>;

const BIG: f32 = 3.0e38;

// The ray through the centre of pixel (px, py) of the full image (as the CPU's
// RayFrame::ray): perspective rays start at the eye, orthographic ones on the
// plane through it.
struct PixelRay {
    start: vec3<f32>,
    dir: vec3<f32>,
};

fn pixel_ray(px: u32, py: u32) -> PixelRay {
    let sx = ((f32(px) + 0.5) / f32(P.image.x)) * 2.0 - 1.0;
    let sy = 1.0 - ((f32(py) + 0.5) / f32(P.image.y)) * 2.0;
    let offset = P.right * (sx * P.half_w) + P.up * (sy * P.half_h);
    if (P.orthographic != 0u) {
        return PixelRay(P.eye + offset, P.forward);
    }
    return PixelRay(P.eye, normalize(P.forward + offset));
}

fn inside_axis(a: u32, v: f32) -> bool {
    let closed = (P.closed >> a) & 1u;
    return v >= P.region_lo[a] && (v < P.region_hi[a] || (closed == 1u && v <= P.region_hi[a]));
}

fn inside(u: vec3<f32>) -> bool {
    return inside_axis(0u, u.x) && inside_axis(1u, u.y) && inside_axis(2u, u.z);
}

// Whether `v` is NaN, from its bits: shader compilers may assume no NaN and
// fold `v != v` to false (lavapipe did: NaN voxels were composited as values).
fn is_nan(v: f32) -> bool {
    return (bitcast<u32>(v) & 0x7fffffffu) > 0x7f800000u;
}

// Whether clip plane `c` (a row of P.clip) keeps voxel-space point `u`.
fn plane_keeps(c: vec4<f32>, u: vec3<f32>) -> bool {
    return dot(c.xyz, u) + c.w >= 0.0;
}

// Whether every clip plane keeps `u` (DESIGN §6).
fn clip_keeps(u: vec3<f32>) -> bool {
    for (var i = 0u; i < P.clip_count; i = i + 1u) {
        if (!plane_keeps(P.clip[i], u)) {
            return false;
        }
    }
    return true;
}

fn point(u0: vec3<f32>, du: vec3<f32>, k: u32) -> vec3<f32> {
    return u0 + (f32(k) * P.dt) * du;
}

fn texel(c: vec3<i32>) -> f32 {
    return textureLoad(vol, c, 0).r * P.value_scale + P.value_offset;
}

// value at a local voxel coordinate (texel i at local coordinate i)
fn value(local: vec3<f32>) -> f32 {
    if (MANUAL) {
        let n = vec3<i32>(P.tex_size);
        let c = clamp(vec3<i32>(floor(local)), vec3<i32>(0), n - vec3<i32>(2));
        let f = clamp(local - vec3<f32>(c), vec3<f32>(0.0), vec3<f32>(1.0));
        let x00 = mix(texel(c), texel(c + vec3<i32>(1, 0, 0)), f.x);
        let x10 = mix(texel(c + vec3<i32>(0, 1, 0)), texel(c + vec3<i32>(1, 1, 0)), f.x);
        let x01 = mix(texel(c + vec3<i32>(0, 0, 1)), texel(c + vec3<i32>(1, 0, 1)), f.x);
        let x11 = mix(texel(c + vec3<i32>(0, 1, 1)), texel(c + vec3<i32>(1, 1, 1)), f.x);
        return mix(mix(x00, x10, f.y), mix(x01, x11, f.y), f.z);
    }
    let uvw = (local + vec3<f32>(0.5)) / P.tex_size;
    return textureSampleLevel(vol, samp, uvw, 0.0).r * P.value_scale + P.value_offset;
}

// The CPU's gradient (the trilinear interpolation of the voxels' central
// differences, one-sided at the domain's faces) from filtered samples: moving a
// trilinear sample one texel along an axis moves every corner of its cell, so
// F(x + e) - F(x - e) interpolates the corners' central differences (texture
// clamping included) with 2 samples instead of 16 loads.  Where a corner lies
// on the domain's face the CPU's one-sided difference is twice the clamped one;
// the missing half is the difference of two samples on the cell's planes,
// weighted by that corner plane's weight (zero everywhere else).
fn axis_gradient(local: vec3<f32>, e: vec3<f32>, c: f32, w: f32) -> f32 {
    let on = local - e * dot(local, e);
    let lo = on + e * c;
    return value(local + e) - value(local - e) + w * (value(lo + e) - value(lo));
}

// central differences at a stored voxel, one-sided only at the domain's faces
fn voxel_gradient(c: vec3<i32>) -> vec3<f32> {
    var g = vec3<f32>(0.0);
    let gl = c + vec3<i32>(P.stored_lo);
    let n = vec3<i32>(P.dims);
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

// the same gradient from the texels of the cell's corners and their neighbours
fn gradient_from_texels(local: vec3<f32>) -> vec3<f32> {
    let n = vec3<i32>(P.tex_size);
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

fn gradient(local: vec3<f32>) -> vec3<f32> {
    if (!FILTERED_GRADIENT) {
        return gradient_from_texels(local);
    }
    let c = clamp(floor(local), vec3<f32>(0.0), P.tex_size - vec3<f32>(2.0));
    let f = clamp(local - c, vec3<f32>(0.0), vec3<f32>(1.0));
    let g = c + P.stored_lo; // global index of the cell's low corner
    let w = select(vec3<f32>(0.0), vec3<f32>(1.0) - f, g == vec3<f32>(0.0))
        + select(vec3<f32>(0.0), f, g + vec3<f32>(2.0) == P.dims);
    return vec3<f32>(
        axis_gradient(local, vec3<f32>(1.0, 0.0, 0.0), c.x, w.x),
        axis_gradient(local, vec3<f32>(0.0, 1.0, 0.0), c.y, w.y),
        axis_gradient(local, vec3<f32>(0.0, 0.0, 1.0), c.z, w.z)) * P.grad_scale;
}

fn lookup(v: f32) -> vec4<f32> {
    let x = clamp((v - P.table_lo) * P.table_scale, 0.0, P.table_last);
    let i = min(u32(x), u32(P.table_last) - 1u);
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

