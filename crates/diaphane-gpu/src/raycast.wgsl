// diaphane's GPU ray caster: one invocation per pixel of the image rectangle,
// one pass per brick; the per-pixel accumulator persists across passes, so the
// bricks of a volume rendered in visibility order continue each ray exactly
// where the previous brick left it.  Conventions as in DESIGN §2: the global
// lattice t_k = k * dt from the ray's start, voxel-space points
// u = u0 + (k dt) du, ownership by position (half-open faces inside the domain),
// hardware trilinear filtering through texel centres, the same baked table.
//
// Why the pipeline constants: software devices (Mesa's lavapipe) and GPUs
// alike run a group of invocations in lock step, and lavapipe turns every
// branch into masked straight-line code, so a branch that no invocation takes
// still costs its full price.  The method, shading, skipping and filtering of
// a render are therefore constants of its pipeline: one pipeline per
// combination, each holding only its own code.
//
// Empty-space skipping: every BATCH samples the ray looks up its macrocell;
// composite jumps from the highest pyramid level whose cell is transparent
// (the core's Classification::climb), projections from macrocells whose range
// cannot change the ray.  A jump lands on the first lattice point at or (a hair)
// before the cell's exit, and samples taken in a transparent cell add nothing,
// so skipping never changes a pixel.

override METHOD: u32 = 0u;   // 0 composite, 1 maximum, 2 minimum, 3 average
override SHADE: bool = false; // Blinn-Phong headlight (composite only)
override SKIP: bool = true;   // empty-space skipping
override JITTER: bool = false; // jittered ray starts (DESIGN §6)
override PREINT: bool = false; // pre-integrated segments (composite only; DESIGN §6)
override BATCH: u32 = 4u;     // samples between two macrocell look-ups
override WG_X: u32 = 8u;      // workgroup shape, chosen per view
override WG_Y: u32 = 8u;

@group(0) @binding(4) var<storage, read> climb: array<u32>;
@group(0) @binding(5) var<storage, read> minmax: array<vec2<f32>>;
@group(0) @binding(6) var<storage, read_write> acc: array<vec4<f32>>;
// counters[0..4]: the bounding rectangle of the non-empty pixels (rectangle
// coordinates) as max(!x0), max(!y0), max(x1), max(y1), all 0 when none;
// counters[4 + r]: samples interpolated by row r of workgroups
@group(0) @binding(7) var<storage, read_write> counters: array<atomic<u32>>;

var<workgroup> wg_bounds: array<atomic<u32>, 4>;
var<workgroup> wg_samples: atomic<u32>;

// The pyramid level to jump from at local point `local` (0: take samples here),
// given the ray's state `s`.
fn skip_level(local: vec3<f32>, s: vec4<f32>) -> u32 {
    let c = clamp(vec3<i32>(floor(local)), vec3<i32>(0), vec3<i32>(P.tex_size) - vec3<i32>(2));
    let m = vec3<u32>(c) >> vec3<u32>(P.cell_shift);
    let mi = m.x + P.cells.x * (m.y + P.cells.y * m.z);
    if (METHOD == 0u) {
        return climb[mi];
    }
    let mm = minmax[mi];
    var skip = mm.x > mm.y; // no finite voxel in the cell
    if (METHOD == 1u) {
        skip = skip || (mm.y <= s.x && s.y > 0.0);
    } else if (METHOD == 2u) {
        skip = skip || (mm.x >= s.x && s.y > 0.0);
    }
    return select(0u, 1u, skip);
}

// ray parameter where the ray leaves the level-`l` pyramid cell holding `local`
fn cell_exit(local: vec3<f32>, l: u32, u0: vec3<f32>, inv_du: vec3<f32>, du: vec3<f32>) -> f32 {
    let c = clamp(vec3<i32>(floor(local)), vec3<i32>(0), vec3<i32>(P.tex_size) - vec3<i32>(2));
    let sh = P.cell_shift + l;
    let lo = vec3<f32>((vec3<u32>(c) >> vec3<u32>(sh)) << vec3<u32>(sh));
    let hi = min(lo + vec3<f32>(f32(1u << sh)), P.tex_size - vec3<f32>(1.0));
    let plane = select(lo, hi, du > vec3<f32>(0.0)) + P.stored_lo;
    let t = select(vec3<f32>(BIG), (plane - u0) * inv_du, du != vec3<f32>(0.0));
    return min(t.x, min(t.y, t.z));
}

const NO_JUMP: u32 = 0xffffffffu;

// Where a ray at lattice point k jumps to: the first lattice point at or (a
// hair) before the exit of the highest transparent pyramid cell holding it,
// or NO_JUMP when it takes samples there.
fn jump_target(k: u32, s: vec4<f32>, u0: vec3<f32>, du: vec3<f32>, inv_du: vec3<f32>) -> u32 {
    let local = point(u0, du, k) - P.stored_lo;
    let level = skip_level(local, s);
    if (level == 0u) {
        return NO_JUMP;
    }
    let t_exit = cell_exit(local, level - 1u, u0, inv_du, du);
    return u32(clamp(ceil(t_exit / P.dt - 1e-3), 0.0, 4.0e9));
}

// The lowbias32 hash and the jitter offset of full-image pixel (px, py), in
// steps: the CPU's scene::jitter::offset, lowbias32(py * 65536 + px) / 2^32,
// here to 24 bits (f32), so always below 1.
fn lowbias32(x0: u32) -> u32 {
    var x = x0;
    x = x ^ (x >> 16u);
    x = x * 0x7feb352du;
    x = x ^ (x >> 15u);
    x = x * 0x846ca68bu;
    x = x ^ (x >> 16u);
    return x;
}

fn jitter_offset(px: u32, py: u32) -> f32 {
    return f32(lowbias32(py * 65536u + px) >> 8u) * (1.0 / 16777216.0);
}

// One ray: the accumulated state after this brick, and the samples it took.
struct Ray {
    s: vec4<f32>,
    samples: u32,
};

fn trace(px: u32, py: u32, s_in: vec4<f32>) -> Ray {
    var s = s_in;
    var out = Ray(s, 0u);
    if (METHOD == 0u && s.w >= P.threshold) {
        return out; // this ray terminated in an earlier brick
    }
    let ray = pixel_ray(px, py);
    let dir = ray.dir;
    var start = ray.start;
    if (JITTER) {
        // the lattice starts offset(px, py) steps along the ray, as on the CPU
        start = start + dir * (jitter_offset(px, py) * P.dt);
    }
    let u0 = (start - P.origin) * P.inv_spacing;
    let du = dir * P.inv_spacing;
    let inv_du = vec3<f32>(1.0) / select(vec3<f32>(1.0), du, du != vec3<f32>(0.0));
    let dt = P.dt;
    // lattice range through the owned region: slab test, widened, ends trimmed
    var t0 = 0.0;
    var t1 = BIG;
    for (var a = 0u; a < 3u; a = a + 1u) {
        if (du[a] == 0.0) {
            if (!inside_axis(a, u0[a])) {
                return out;
            }
        } else {
            let ta = (P.region_lo[a] - u0[a]) / du[a];
            let tb = (P.region_hi[a] - u0[a]) / du[a];
            t0 = max(t0, min(ta, tb));
            t1 = min(t1, max(ta, tb));
        }
    }
    if (!(t0 <= t1 + dt)) {
        return out;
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
        return out;
    }
    // clip planes trim the range at both ends (the CPU's cpu::clip::clip_range):
    // along the ray a plane's function is linear in k, so its kept indices are
    // a half-line, estimated from the slope and corrected on the points themselves
    for (var i = 0u; i < P.clip_count; i = i + 1u) {
        let c = P.clip[i];
        let slope = dt * dot(c.xyz, du);
        let est = -(dot(c.xyz, u0) + c.w) / slope;
        if (slope > 0.0) {
            // kept from the crossing on: the first kept index
            var k = k0;
            if (est > f32(k0)) {
                k = u32(min(ceil(est), 4.0e9));
            }
            guard = 0u;
            loop {
                if (k <= k0 || guard >= 4u || !plane_keeps(c, point(u0, du, k - 1u))) { break; }
                k = k - 1u;
                guard = guard + 1u;
            }
            guard = 0u;
            loop {
                if (guard >= 4u || plane_keeps(c, point(u0, du, k))) { break; }
                k = k + 1u;
                guard = guard + 1u;
            }
            k0 = max(k0, k);
        } else if (slope < 0.0) {
            // kept up to the crossing: the last kept index
            var k = k1;
            if (est < f32(k1)) {
                k = u32(max(floor(est), 0.0));
            }
            guard = 0u;
            loop {
                if (k >= k1 || guard >= 4u || !plane_keeps(c, point(u0, du, k + 1u))) { break; }
                k = k + 1u;
                guard = guard + 1u;
            }
            guard = 0u;
            loop {
                if (guard >= 4u || plane_keeps(c, point(u0, du, k))) { break; }
                if (k == 0u) {
                    return out; // even the ray's start is cut away
                }
                k = k - 1u;
                guard = guard + 1u;
            }
            k1 = min(k1, k);
        } else if (!plane_keeps(c, u0)) {
            return out; // parallel to the plane: the start decides for the whole ray
        }
        if (k0 > k1) {
            return out;
        }
    }
    let light = -dir;
    if (PREINT) {
        return march_preint(s, u0, du, inv_du, k0, k1, light);
    }
    var k = k0;
    var n = 0u;
    var done = false;
    loop {
        if (k > k1 || done) { break; }
        if (SKIP) {
            let land = jump_target(k, s, u0, du, inv_du);
            if (land != NO_JUMP) {
                k = max(k + 1u, land);
                continue;
            }
        }
        for (var b = 0u; b < BATCH; b = b + 1u) {
            if (k > k1) { break; }
            let local = point(u0, du, k) - P.stored_lo;
            let v = value(local);
            k = k + 1u;
            if (is_nan(v)) {
                continue; // NaN: transparent
            }
            n = n + 1u;
            if (METHOD == 0u) {
                let e = lookup(v);
                if (e.w > 0.0) {
                    var c = e.xyz;
                    if (SHADE) {
                        c = shade(c, gradient(local), light);
                    }
                    let w = (1.0 - s.w) * e.w;
                    s = vec4<f32>(s.xyz + w * c, s.w + w);
                    if (s.w >= P.threshold) {
                        done = true;
                        break;
                    }
                }
            } else if (METHOD == 1u) {
                s = vec4<f32>(select(v, max(s.x, v), s.y > 0.0), s.y + 1.0, 0.0, 0.0);
            } else if (METHOD == 2u) {
                s = vec4<f32>(select(v, min(s.x, v), s.y > 0.0), s.y + 1.0, 0.0, 0.0);
            } else {
                s = vec4<f32>(s.x + v, s.y + 1.0, 0.0, 0.0);
            }
        }
    }
    out.s = s;
    out.samples = n;
    return out;
}

// Pre-integration (DESIGN §6), as the CPU's cpu::preint: the lattice segment
// [p_k, p_k+1] belongs to the brick owning its front sample p_k, and its colour
// and opacity come from the pre-integrated table at (value at p_k, value at
// p_k+1); the back sample is read from the ghost planes, clamped only at the
// domain's faces, where the first and last segments are cut (their opacity
// corrected to their length).  A jump lands one point early, so the segment
// into a cell that is not transparent is kept; a segment is taken only where
// the 1D table is not transparent over its values (the CPU's transparent_over).

// value at global voxel point u, clamped into the stored box
fn value_clamped(u: vec3<f32>) -> f32 {
    return value(clamp(u - P.stored_lo, vec3<f32>(0.0), P.tex_size - vec3<f32>(1.0)));
}

fn in_domain(u: vec3<f32>) -> bool {
    return all(u >= vec3<f32>(0.0)) && all(u <= P.dims - vec3<f32>(1.0));
}

fn transparent_over(vmin: f32, vmax: f32) -> bool {
    let n = u32(P.table_last) + 1u;
    let x0 = clamp((vmin - P.table_lo) * P.table_scale, 0.0, P.table_last);
    let x1 = clamp((vmax - P.table_lo) * P.table_scale, 0.0, P.table_last);
    let i0 = max(u32(x0), 1u) - 1u;
    let i1 = min(u32(x1) + 2u, n - 1u);
    return tf[P.nz_base + i1 + 1u].x - tf[P.nz_base + i0].x == 0.0;
}

fn pre_coord(v: f32) -> vec2<f32> {
    let last = f32(P.pre_n - 1u);
    let x = min(max((v - P.pre_lo) * P.pre_scale, 0.0), last);
    let i = min(u32(x), P.pre_n - 2u);
    return vec2<f32>(f32(i), x - f32(i));
}

fn pre_lookup(vf: f32, vb: f32) -> vec4<f32> {
    let a = pre_coord(vf);
    let b = pre_coord(vb);
    let base = u32(P.table_last) + 1u;
    let r0 = base + u32(a.x) * P.pre_n + u32(b.x);
    let r1 = r0 + P.pre_n;
    let lo = tf[r0] * (1.0 - b.y) + tf[r0 + 1u] * b.y;
    let hi = tf[r1] * (1.0 - b.y) + tf[r1 + 1u] * b.y;
    return lo * (1.0 - a.y) + hi * a.y;
}

// One segment from value vf to vb covering `len` of a full step, lit at the
// local point `lit`, behind the state s.
fn add_segment(s: vec4<f32>, vf: f32, vb: f32, len: f32, lit: vec3<f32>, light: vec3<f32>) -> vec4<f32> {
    if (is_nan(vf) || is_nan(vb) || transparent_over(min(vf, vb), max(vf, vb))) {
        return s;
    }
    var e = pre_lookup(vf, vb);
    if (len < 1.0) {
        let a = 1.0 - pow(max(1.0 - e.w, 0.0), max(len, 0.0));
        let scale = select(0.0, a / e.w, e.w > 0.0);
        e = vec4<f32>(e.xyz * scale, a);
    }
    if (!(e.w > 0.0)) {
        return s;
    }
    var c = e.xyz;
    if (SHADE) {
        // light the straight colour e / α, then premultiply again
        c = shade(e.xyz / e.w, gradient(lit), light) * e.w;
    }
    let w = 1.0 - s.w;
    return vec4<f32>(s.xyz + w * c, s.w + w * e.w);
}

// A segment is cut into pieces where the field bends away from the chord by
// more than BEND_ENTRIES table entries, into at most MAX_PIECES (the CPU's
// scene::preint::pieces).
const BEND_ENTRIES: f32 = 2.0;
const MAX_PIECES: u32 = 8u;

fn pieces(bend: f32) -> u32 {
    let d = bend / BEND_ENTRIES;
    if (!(d > 1.0)) {
        return 1u; // NaN too
    }
    return min(u32(ceil(d)), MAX_PIECES);
}

fn local_of(u: vec3<f32>) -> vec3<f32> {
    return clamp(u - P.stored_lo, vec3<f32>(0.0), P.tex_size - vec3<f32>(1.0));
}

// The derivative of the trilinear field along du at a local point, from the
// cell's eight texels (the CPU's slope_at).
fn slope(local: vec3<f32>, du: vec3<f32>) -> f32 {
    let n = vec3<i32>(P.tex_size);
    let c = clamp(vec3<i32>(floor(local)), vec3<i32>(0), n - vec3<i32>(2));
    let f = clamp(local - vec3<f32>(c), vec3<f32>(0.0), vec3<f32>(1.0));
    let c000 = texel(c);
    let c100 = texel(c + vec3<i32>(1, 0, 0));
    let c010 = texel(c + vec3<i32>(0, 1, 0));
    let c110 = texel(c + vec3<i32>(1, 1, 0));
    let c001 = texel(c + vec3<i32>(0, 0, 1));
    let c101 = texel(c + vec3<i32>(1, 0, 1));
    let c011 = texel(c + vec3<i32>(0, 1, 1));
    let c111 = texel(c + vec3<i32>(1, 1, 1));
    let gx = mix(mix(c100 - c000, c110 - c010, f.y), mix(c101 - c001, c111 - c011, f.y), f.z);
    let gy = mix(mix(c010 - c000, c110 - c100, f.x), mix(c011 - c001, c111 - c101, f.x), f.z);
    let gz = mix(mix(c001, c101, f.x), mix(c011, c111, f.x), f.y) - mix(mix(c000, c100, f.x), mix(c010, c110, f.x), f.y);
    return gx * du.x + gy * du.y + gz * du.z;
}

// The segment from (vf at local lf, ray parameter t0) to (vb at local lb),
// `len` of a full step, lit at `lit` (the CPU's take): one look-up where the
// field runs close to the chord, else equal pieces with the field sampled
// between them.
fn take_segment(s: vec4<f32>, vf: f32, lf: vec3<f32>, vb: f32, lb: vec3<f32>, lit: vec3<f32>, t0: f32, len: f32,
                u0: vec3<f32>, du: vec3<f32>, light: vec3<f32>) -> vec4<f32> {
    if (is_nan(vf) || is_nan(vb) || transparent_over(min(vf, vb), max(vf, vb))) {
        return s;
    }
    let h = len * P.dt;
    let rise = vb - vf;
    let bend = max(abs(slope(lf, du) * h - rise), abs(slope(lb, du) * h - rise));
    let n = pieces(bend * P.pre_scale);
    if (n == 1u) {
        return add_segment(s, vf, vb, len, lit, light);
    }
    let piece = len / f32(n);
    let dtp = h / f32(n);
    var st = s;
    var va = vf;
    var la = lit;
    for (var j = 1u; j <= n; j = j + 1u) {
        var vc = vb;
        var lc = lb;
        if (j < n) {
            let u = u0 + (t0 + f32(j) * dtp) * du;
            vc = value_clamped(u);
            lc = local_of(u);
        }
        st = add_segment(st, va, vc, piece, la, light);
        if (st.w >= P.threshold) {
            return st;
        }
        va = vc;
        la = lc;
    }
    return st;
}

fn march_preint(s_in: vec4<f32>, u0: vec3<f32>, du: vec3<f32>, inv_du: vec3<f32>, k0: u32, k1: u32,
                light: vec3<f32>) -> Ray {
    var s = s_in;
    let dt = P.dt;
    // where the ray enters and leaves the whole domain
    var t_in = 0.0;
    var t_out = BIG;
    for (var a = 0u; a < 3u; a = a + 1u) {
        if (du[a] != 0.0) {
            let ta = (0.0 - u0[a]) * inv_du[a];
            let tb = (P.dims[a] - 1.0 - u0[a]) * inv_du[a];
            t_in = max(t_in, min(ta, tb));
            t_out = min(t_out, max(ta, tb));
        }
    }
    var n = 0u;
    var k = k0;
    var have_front = false;
    var vf = 0.0;
    var lf = vec3<f32>(0.0);
    if (k0 > 0u && !in_domain(point(u0, du, k0 - 1u))) {
        // the piece from the domain's face to the first lattice point
        let len = (f32(k0) * dt - t_in) / dt;
        if (len > 0.0) {
            let pb = point(u0, du, k0);
            let vb = value_clamped(pb);
            let lb = local_of(pb);
            let pe = u0 + t_in * du;
            s = take_segment(s, value_clamped(pe), local_of(pe), vb, lb, lb, t_in, min(len, 1.0), u0, du, light);
            if (s.w >= P.threshold) {
                return Ray(s, n);
            }
            vf = vb;
            lf = lb;
            have_front = true;
        }
    }
    var done = false;
    loop {
        if (k > k1 || done) { break; }
        if (SKIP) {
            let land = jump_target(k, s, u0, du, inv_du);
            // one point early: the segment into the next cell is kept
            if (land != NO_JUMP && land > 0u && land - 1u > k) {
                k = land - 1u;
                have_front = false;
                continue;
            }
        }
        for (var b = 0u; b < BATCH; b = b + 1u) {
            if (k > k1) { break; }
            if (!have_front) {
                let pf = point(u0, du, k);
                vf = value_clamped(pf);
                lf = local_of(pf);
            }
            let pb = point(u0, du, k + 1u);
            let vb = value_clamped(pb);
            var vb_cut = vb;
            var lb_cut = local_of(pb);
            var len = 1.0;
            if (!in_domain(pb)) {
                // the ray leaves the domain inside this segment
                let pe = u0 + t_out * du;
                vb_cut = value_clamped(pe);
                lb_cut = local_of(pe);
                len = clamp((t_out - f32(k) * dt) / dt, 0.0, 1.0);
            }
            n = n + 1u;
            s = take_segment(s, vf, lf, vb_cut, lb_cut, lf, f32(k) * dt, len, u0, du, light);
            if (s.w >= P.threshold) {
                done = true;
                break;
            }
            vf = vb;
            lf = local_of(pb);
            have_front = true;
            k = k + 1u;
        }
    }
    return Ray(s, n);
}

// The accumulator starts at zero for every method (count 0 marks a projection's
// pixel that no sample reached yet), so a frame clears it with clear_buffer.
@compute @workgroup_size(WG_X, WG_Y, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let g = select(gid.xy, gid.yx, P.transpose != 0u);
    if (g.x < P.rect_size.x && g.y < P.rect_size.y) {
        let idx = g.y * P.rect_size.x + g.x;
        let r = trace(g.x + P.rect_origin.x, g.y + P.rect_origin.y, acc[idx]);
        acc[idx] = r.s;
        var hit = r.s.y > 0.0;
        if (METHOD == 0u) {
            hit = r.s.w > 0.0;
        }
        if (hit) {
            atomicMax(&wg_bounds[0], ~g.x);
            atomicMax(&wg_bounds[1], ~g.y);
            atomicMax(&wg_bounds[2], g.x + 1u);
            atomicMax(&wg_bounds[3], g.y + 1u);
        }
        if (r.samples > 0u) {
            atomicAdd(&wg_samples, r.samples);
        }
    }
    workgroupBarrier();
    if (li == 0u) {
        let x1 = atomicLoad(&wg_bounds[2]);
        if (x1 != 0u) {
            atomicMax(&counters[0], atomicLoad(&wg_bounds[0]));
            atomicMax(&counters[1], atomicLoad(&wg_bounds[1]));
            atomicMax(&counters[2], x1);
            atomicMax(&counters[3], atomicLoad(&wg_bounds[3]));
        }
        let n = atomicLoad(&wg_samples);
        if (n > 0u) {
            atomicAdd(&counters[4u + wid.y], n);
        }
    }
}
