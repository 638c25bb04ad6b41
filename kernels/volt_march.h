// volt_march.h — ray set-up, sample grid and compositing shared by render.cu and incore.cu.
//
// This is crates/volt-render/src/backend/cpu.rs (f32 path) and backend/mod.rs, operation for
// operation: ray parameters, leaf boxes, the sample grid and the final pixel in double (as the
// CPU does, in f64), interpolation, LUT and compositing in float. Kernels are compiled with
// --fmad=false so that no multiply-add is fused where Rust would round twice; keep every
// expression in the CPU's evaluation order. `VoltFrame` is `FrameConst` in
// backend/cuda/render.rs (#[repr(C)]; sizes checked on both sides).
#pragma once
#include "volt_shared.h"

// Pixel → ray: `RayGen` of crates/volt-render/src/session.rs (#[repr(C)], 176 bytes), the
// camera in world units plus the world → level-0 voxel map `voxel = (world − offset) / scale`.
struct VoltRayGen {
    double origin[3];   // eye (perspective) or centre of the view plane (orthographic)
    double right[3];
    double up[3];
    double forward[3];
    double offset[3];
    double scale[3];
    double tan_half;    // tan(fov/2), perspective
    double ortho_half;  // half the view height in world units; 0 for perspective
    double width;       // image size the rays are made for
    double height;
};
static_assert(sizeof(VoltRayGen) == 176, "session::RayGen is 176 bytes");

// Everything constant over a frame (FrameConst in render.rs).
struct VoltFrame {
    VoltDeviceGeometry geo;
    VoltRayGen ray;
    double dims[3];                         // geo.dims as double
    double level_delta[VOLT_DEVICE_MAX_LEVELS];  // level_step(dg, l, step)
    double inv_scale[VOLT_DEVICE_MAX_LEVELS][3]; // 2^-scale_log2
    double span[VOLT_DEVICE_MAX_LEVELS][3];      // core · 2^scale_log2 (leaf_box's span)
    double inv_unit;                        // 1 / unit_length
    unsigned int width, height;
    unsigned int max_visits;                // 4·(bx + by + bz) + 64 of level 0
    unsigned int flags;                     // VOLT_FLAG_*
    float early_termination;                // transmittance threshold (if VOLT_FLAG_ET)
    float lut_lo, lut_scale, lut_max_coord; // LutMapping
    float missing[4];                       // straight RGBA of a missing sample
    float background[4];                    // premultiplied background
    float ambient, diffuse, specular, shininess;
    float spacing[3];                       // world size of a level-0 voxel (shading)
    float grad_threshold;                   // (min_gradient · |hi − lo|) as f32
    // Where the page-table buffer holds one bit per cache block (block_index order over
    // cache_grid), set when the block's brick, ghosts included, may hold a missing voxel: only
    // those blocks' samples need volt_sample's check. 0: no bits, every block may.
    unsigned int check_at;
    unsigned int cache_grid[3];
};
#define VOLT_FLAG_ET 1u
#define VOLT_FLAG_SHADING 2u
#define VOLT_FLAG_STATS 4u
#define VOLT_FLAG_MISSING 8u  // the volume has missing voxels: volt_sample's cell check
#define VOLT_FLAG_RESUME 16u  // lookups may resume at the last leaf's parent (resume_exact)
static_assert(sizeof(VoltFrame) == 800 + 176 + 24 + 192 + 576 + 576 + 8 + 16 + 16 + 16 + 16 + 16 + 16 + 16,
              "FrameConst size in render.rs");

// Counters, in the order of RenderStats in backend/mod.rs (GpuStats in render.rs).
#define VOLT_STAT_RAYS 0
#define VOLT_STAT_RAYS_HIT 1
#define VOLT_STAT_SAMPLES 2
#define VOLT_STAT_MISSING 3
#define VOLT_STAT_DATA_LEAVES 4
#define VOLT_STAT_EMPTY_LEAVES 5
#define VOLT_STAT_EARLY 6
#define VOLT_STAT_OPAQUE 7
#define VOLT_STAT_RETRIES 8
#define VOLT_STAT_CAPPED 9
#define VOLT_STAT_INVALID 10
#define VOLT_STAT_NAN_PIXELS 11
#define VOLT_NUM_STATS 12

// Per thread, in six registers rather than twelve (registers limit the warps per SM that hide
// texture latency): the counts that can exceed one per ray, and one bit per ray for the rest
// (a ray is counted at most once as a ray, a hit, early-terminated, opaque, capped, invalid or
// a NaN pixel).
struct VoltCounters {
    unsigned int samples, missing, data_leaves, empty_leaves, retries;
    unsigned int flags;  // bit i: counter i of the once-per-ray ones below
};

__device__ __forceinline__ int volt_flag_bit(int stat) {
    switch (stat) {
        case VOLT_STAT_RAYS: return 0;
        case VOLT_STAT_RAYS_HIT: return 1;
        case VOLT_STAT_EARLY: return 2;
        case VOLT_STAT_OPAQUE: return 3;
        case VOLT_STAT_CAPPED: return 4;
        case VOLT_STAT_INVALID: return 5;
        case VOLT_STAT_NAN_PIXELS: return 6;
        default: return -1;
    }
}

__device__ __forceinline__ void volt_counters_zero(VoltCounters& s) {
    s.samples = s.missing = s.data_leaves = s.empty_leaves = s.retries = s.flags = 0;
}

// Counts one event `stat` (a VOLT_STAT_* constant, so that this folds to one instruction).
__device__ __forceinline__ void volt_count(VoltCounters& s, int stat) {
    switch (stat) {
        case VOLT_STAT_SAMPLES: s.samples += 1; break;
        case VOLT_STAT_MISSING: s.missing += 1; break;
        case VOLT_STAT_DATA_LEAVES: s.data_leaves += 1; break;
        case VOLT_STAT_EMPTY_LEAVES: s.empty_leaves += 1; break;
        case VOLT_STAT_RETRIES: s.retries += 1; break;
        default: s.flags |= 1u << volt_flag_bit(stat); break;
    }
}

// Counter `stat` of this thread.
__device__ __forceinline__ unsigned int volt_counter(const VoltCounters& s, int stat) {
    switch (stat) {
        case VOLT_STAT_SAMPLES: return s.samples;
        case VOLT_STAT_MISSING: return s.missing;
        case VOLT_STAT_DATA_LEAVES: return s.data_leaves;
        case VOLT_STAT_EMPTY_LEAVES: return s.empty_leaves;
        case VOLT_STAT_RETRIES: return s.retries;
        default: return (s.flags >> volt_flag_bit(stat)) & 1u;
    }
}

// One atomic per counter per warp; every lane of the warp must call this.
__device__ __forceinline__ void volt_counters_flush(const VoltCounters& s,
                                                    unsigned long long* __restrict__ out) {
#ifdef VOLT_HOST_EMULATION
    // host_emu.h runs one thread at a time: no warp to reduce over.
    for (int i = 0; i < VOLT_NUM_STATS; ++i) out[i] += volt_counter(s, i);
#else
    const unsigned int lane = threadIdx.x + blockDim.x * threadIdx.y;
#pragma unroll
    for (int i = 0; i < VOLT_NUM_STATS; ++i) {
        unsigned int v = volt_counter(s, i);
#pragma unroll
        for (int off = 16; off > 0; off >>= 1) v += __shfl_down_sync(0xffffffffu, v, off);
        if ((lane & 31u) == 0 && v != 0) atomicAdd(&out[i], (unsigned long long)v);
    }
#endif
}

// RayGen::voxel_ray (session.rs), operation for operation.
__device__ __forceinline__ void volt_make_ray(const VoltRayGen& g, unsigned int px, unsigned int py,
                                              double o[3], double d[3]) {
    const double aspect = g.width / g.height;
    const double sx = ((double)px + 0.5) / g.width * 2.0 - 1.0;
    const double sy = 1.0 - ((double)py + 0.5) / g.height * 2.0;
    double ow[3], dw[3];
    if (g.ortho_half > 0.0) {
        const double h = g.ortho_half;
#pragma unroll
        for (int a = 0; a < 3; ++a) {
            ow[a] = g.origin[a] + g.right[a] * sx * h * aspect + g.up[a] * sy * h;
            dw[a] = g.forward[a];
        }
    } else {
        const double t = g.tan_half;
#pragma unroll
        for (int a = 0; a < 3; ++a) {
            dw[a] = g.forward[a] + g.right[a] * sx * t * aspect + g.up[a] * sy * t;
            ow[a] = g.origin[a];
        }
    }
#pragma unroll
    for (int a = 0; a < 3; ++a) {
        o[a] = (ow[a] - g.offset[a]) / g.scale[a];
        d[a] = dw[a] / g.scale[a];
    }
}

__device__ __forceinline__ bool volt_finite(double v) { return isfinite(v); }

// The ray's direction normalised as cpu.rs does it (scale by the largest component, then by
// the length); false for a non-finite or zero ray (rendered as background).
__device__ __forceinline__ bool volt_normalise(const double o[3], double d[3]) {
    for (int a = 0; a < 3; ++a)
        if (!volt_finite(o[a]) || !volt_finite(d[a])) return false;
    double m = 0.0;
    for (int a = 0; a < 3; ++a) m = fmax(m, fabs(d[a]));
    if (m == 0.0) return false;
    for (int a = 0; a < 3; ++a) d[a] = d[a] / m;
    const double n = sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
    for (int a = 0; a < 3; ++a) d[a] = d[a] / n;
    return true;
}

// clip_ray of backend/mod.rs.
__device__ __forceinline__ bool volt_clip_ray(const double o[3], const double d[3],
                                              const double dims[3], double* t0_out,
                                              double* t1_out) {
    double t0 = 0.0, t1 = VOLT_INF_D;
    for (int a = 0; a < 3; ++a) {
        if (d[a] == 0.0) {
            if (!(o[a] >= 0.0 && o[a] <= dims[a])) return false;
        } else {
            const double inv = 1.0 / d[a];
            double ta = (0.0 - o[a]) * inv, tb = (dims[a] - o[a]) * inv;
            if (!(ta <= tb)) {
                const double s = ta;
                ta = tb;
                tb = s;
            }
            t0 = fmax(t0, ta);
            t1 = fmin(t1, tb);
        }
    }
    *t0_out = t0;
    *t1_out = t1;
    return t0 < t1;
}

// SampleGrid of backend/mod.rs.
struct VoltGrid {
    double t0, t1, delta, count;
};

__device__ __forceinline__ VoltGrid volt_grid(double t0, double t1, double delta) {
    VoltGrid g;
    g.t0 = t0;
    g.t1 = t1;
    g.delta = delta;
    g.count = fmax(ceil((t1 - t0) / delta), 1.0);
    return g;
}

// The grid's last sample, count − 1, and its position (midway between its start and t1):
// computed once by a marcher whose grid changes from leaf to leaf and kept with the grid,
// rather than every sample (the in-core loop's grid never changes, and the compiler hoists
// them there).
struct VoltGridLast {
    double k, pos;
};

__device__ __forceinline__ VoltGridLast volt_grid_last(const VoltGrid& g) {
    VoltGridLast l;
    l.k = g.count - 1.0;
    l.pos = 0.5 * (g.t0 + l.k * g.delta + g.t1);
    return l;
}

__device__ __forceinline__ double volt_grid_pos_at(const VoltGrid& g, const VoltGridLast& l,
                                                   double k) {
    if (k < l.k) return g.t0 + (k + 0.5) * g.delta;
    return l.pos;
}

__device__ __forceinline__ double volt_grid_end_at(const VoltGrid& g, const VoltGridLast& l,
                                                   double k) {
    if (k < l.k) return g.t0 + (k + 1.0) * g.delta;
    return g.t1;
}

__device__ __forceinline__ double volt_grid_pos(const VoltGrid& g, double k) {
    return volt_grid_pos_at(g, volt_grid_last(g), k);
}

__device__ __forceinline__ double volt_grid_end(const VoltGrid& g, double k) {
    return volt_grid_end_at(g, volt_grid_last(g), k);
}

__device__ __forceinline__ double volt_grid_first_at_or_after(const VoltGrid& g, double t) {
    const double k = fmax(ceil((t - g.t0) / g.delta - 0.5), 0.0);
    if (k < g.count - 1.0) return k;
    if (volt_grid_pos(g, g.count - 1.0) >= t) return g.count - 1.0;
    return g.count;
}

// The state of one ray's compositing (March in cpu.rs).
struct VoltAccum {
    float color[3];
    float tau, tau_c;       // Kahan sum of the optical depth and its compensation
    float tau_part;         // depth of the samples since the last flush into the Kahan sum
    unsigned int pending;   // and their number
    float transmittance;    // exp(−tau) at a flush, carried as T·exp(−τ_k) in between
    double covered;         // end of the ray stretch already accounted for
};

// Visible samples between flushes of the depth into the Kahan sum (cpu.rs `FLUSH` of f32).
#define VOLT_FLUSH 16u

__device__ __forceinline__ void volt_accum_init(VoltAccum& acc, double t0) {
    acc.color[0] = acc.color[1] = acc.color[2] = 0.0f;
    acc.tau = 0.0f;
    acc.tau_c = 0.0f;
    acc.tau_part = 0.0f;
    acc.pending = 0;
    acc.transmittance = 1.0f;
    acc.covered = t0;
}

// LutMapping::coord for a value that is not NaN.
__device__ __forceinline__ float volt_lut_coord(const VoltFrame& f, float v) {
    return fminf(fmaxf((v - f.lut_lo) * f.lut_scale, 0.0f), f.lut_max_coord);
}

// Blinn-Phong with a headlight (March::light_batch): `grad` in level-0 units, `dir` the ray
// direction in float, `dir_world` |d·spacing|.
__device__ __forceinline__ void volt_shade(const VoltFrame& f, const float grad[3],
                                           const float dir[3], float dir_world, float rgb[3]) {
    const float gv = sqrtf(grad[0] * grad[0] + grad[1] * grad[1] + grad[2] * grad[2]);
    if (!(gv > f.grad_threshold)) return;
    const float gw[3] = {grad[0] / f.spacing[0], grad[1] / f.spacing[1], grad[2] / f.spacing[2]};
    const float gwn = sqrtf(gw[0] * gw[0] + gw[1] * gw[1] + gw[2] * gw[2]);
    const float dot = grad[0] * dir[0] + grad[1] * dir[1] + grad[2] * dir[2];
    const float cosv = fminf(fabsf(dot) / (gwn * dir_world), 1.0f);
    const float lit = f.ambient + f.diffuse * cosv;
    const float spec = f.specular * powf(cosv, f.shininess);
#pragma unroll
    for (int c = 0; c < 3; ++c) rgb[c] = rgb[c] * lit + spec;
}

// exp_expm1_f32 of cpu.rs: (exp(x), expm1(x)) for x ≤ 0 from one Cody–Waite range reduction
// and a degree-7 series, operation for operation (so both backends round alike; CUDA's
// expf/expm1f differ from it by an ulp or two and cost more).
__device__ __forceinline__ void volt_exp_expm1(float x, float* e, float* em1) {
    if (x < -87.0f) {
        *e = 0.0f;
        *em1 = -1.0f;
        return;
    }
    const float LOG2E = 1.44269504088896340736f;
    const float LN2_HI = 355.0f / 512.0f;
    const float LN2_LO = -2.1219444e-4f;
    const int n = (int)(x * LOG2E - 0.5f);
    const float nf = (float)n;
    const float r = (x - nf * LN2_HI) - nf * LN2_LO;
    const float p =
        r + r * r *
                (0.5f +
                 r * (1.0f / 6.0f +
                      r * (1.0f / 24.0f +
                           r * (1.0f / 120.0f + r * (1.0f / 720.0f + r * (1.0f / 5040.0f))))));
    const float scale = __uint_as_float((unsigned int)(n + 127) << 23);
    *e = scale * p + scale;
    *em1 = scale * p + (scale - 1.0f);
}

// log_f32 of cpu.rs: natural log of a positive normal float via 2·atanh((m − 1)/(m + 1)).
__device__ __forceinline__ float volt_log_f32(float u) {
    const float LN2_HI = 355.0f / 512.0f;
    const float LN2_LO = -2.1219444e-4f;
    const unsigned int bits = __float_as_uint(u);
    int e = (int)(bits >> 23) - 127;
    float m = __uint_as_float((bits & 0x007fffffu) | 0x3f800000u);
    if (m > 1.41421356237309504880f) {
        m *= 0.5f;
        e += 1;
    }
    const float s = (m - 1.0f) / (m + 1.0f);
    const float s2 = s * s;
    const float lm =
        2.0f * s *
        (1.0f + s2 * (1.0f / 3.0f + s2 * (0.2f + s2 * (1.0f / 7.0f + s2 * (1.0f / 9.0f)))));
    const float ef = (float)e;
    return ef * LN2_HI + (lm + ef * LN2_LO);
}

// log1p_neg_f32 of cpu.rs: log1p(−a) for 0 < a < 1, cancelling the rounding of 1 − a.
__device__ __forceinline__ float volt_log1p_neg(float a) {
    const float u = 1.0f - a;
    if (u == 1.0f) return -a;
    return volt_log_f32(u) * (-a / (u - 1.0f));
}

// March::flush: adds the pending depth to the Kahan sum and re-derives the transmittance.
__device__ __forceinline__ void volt_flush(VoltAccum& acc) {
    if (acc.pending == 0) return;
    const float y = acc.tau_part - acc.tau_c;
    const float s = acc.tau + y;
    acc.tau_c = (s - acc.tau) - y;
    acc.tau = s;
    acc.tau_part = 0.0f;
    acc.pending = 0;
    float e, em1;
    volt_exp_expm1(-acc.tau, &e, &em1);
    acc.transmittance = e;
}

// Composites one sample of weight w with straight colour rgb and opacity a0 in (0, 1]
// (the part of March::leaf after shading). Returns true when the ray is finished.
__device__ __forceinline__ bool volt_composite(const VoltFrame& f, VoltAccum& acc, double w,
                                               const float rgb[3], float a0, VoltCounters& st) {
    const float tr = acc.transmittance;
    if (a0 >= 1.0f) {
        for (int c = 0; c < 3; ++c) acc.color[c] = acc.color[c] + tr * rgb[c];
        acc.transmittance = 0.0f;
        acc.tau = VOLT_INF_F;
        acc.tau_c = 0.0f;
        acc.tau_part = 0.0f;
        acc.pending = 0;
        volt_count(st, VOLT_STAT_OPAQUE);
        return true;
    }
    const float tau_k = -((float)(w * f.inv_unit)) * volt_log1p_neg(a0);
    float keep, em;
    volt_exp_expm1(-tau_k, &keep, &em);
    const float contrib = tr * -em;
    for (int c = 0; c < 3; ++c) acc.color[c] = acc.color[c] + contrib * rgb[c];
    // Between flushes T is carried as T·exp(−τ_k): one multiply instead of an exp.
    acc.tau_part = acc.tau_part + tau_k;
    acc.pending += 1;
    if (acc.pending >= VOLT_FLUSH) {
        volt_flush(acc);
    } else {
        acc.transmittance = tr * keep;
    }
    if ((f.flags & VOLT_FLAG_ET) && acc.transmittance < f.early_termination) {
        volt_count(st, VOLT_STAT_EARLY);
        return true;
    }
    return false;
}

// Context::finish_pixel: C + T·background in double; a non-finite pixel becomes the background.
__device__ __forceinline__ float4 volt_finish(const VoltFrame& f, VoltAccum& acc, bool hit,
                                              VoltCounters& st) {
    double tau = 0.0;
    double col[3] = {0.0, 0.0, 0.0};
    if (hit) {
        volt_flush(acc);
        tau = (double)acc.tau - (double)acc.tau_c;
        for (int c = 0; c < 3; ++c) col[c] = (double)acc.color[c];
    }
    const double t = exp(-tau);
    const double opacity = -expm1(-tau);
    float4 px = make_float4((float)(col[0] + t * (double)f.background[0]),
                            (float)(col[1] + t * (double)f.background[1]),
                            (float)(col[2] + t * (double)f.background[2]),
                            (float)(opacity + t * (double)f.background[3]));
    if (!(isfinite(px.x) && isfinite(px.y) && isfinite(px.z) && isfinite(px.w))) {
        volt_count(st, VOLT_STAT_NAN_PIXELS);
        px = make_float4(f.background[0], f.background[1], f.background[2], f.background[3]);
    }
    return px;
}
