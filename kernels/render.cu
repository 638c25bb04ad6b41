// render.cu — the paged ray caster (DESIGN.md §4): one thread per pixel, stackless kd-restart
// descent through the page table, samples from the brick cache's 3D texture with hardware
// trilinear filtering, transfer function from a 1D float4 texture.
//
// Mirrors crates/volt-render/src/backend/cpu.rs (Context::ray, March::leaf) step for step;
// the shared pieces are in volt_march.h. Differences that remain by design:
// - trilinear filtering and the LUT's linear filtering are the texture unit's, whose weights
//   have 8 fractional bits, where the CPU interpolates in f32;
// - no macro-cell skipping (RenderParams::cell_skipping): the CPU steps over cells that the
//   LUT makes transparent, which changes no pixel, only the sample counts;
// - powf (shading) and the final pixel's double exp/expm1 are CUDA's rather than the host
//   libm's (within an ulp or two); exp/expm1/log1p of the compositing are cpu.rs's own
//   float approximations, copied in volt_march.h.
#include "volt_march.h"

// The largest float below x (cpu.rs `below`).
__device__ __forceinline__ float volt_below(float x) {
    if (x > 0.0f) return __uint_as_float(__float_as_uint(x) - 1u);
    if (x == 0.0f) return -__uint_as_float(1u);
    return __uint_as_float(__float_as_uint(x) + 1u);
}

// Fraction of a texel within which the texture unit may give a corner a weight of 0: its
// weights have 8 fractional bits, rounded to nearest (measured on H100: zero below 1/512), on
// top of its fixed-point coordinates; 1/128 covers both with room.
#define VOLT_WEIGHT_ZONE (1.0f / 128.0f)

// The brick cache filtered at texel coordinate x, missing (NaN) when any corner of the sample's
// interpolation cell is missing: the CPU's rule (cpu.rs `corners_batch`: any NaN corner makes the
// result NaN, whatever its weight). The texture unit drops a corner whose 8-bit weight is 0
// (measured on H100: a valid voxel's centre beside a NaN filters to the valid value), so a
// sample within VOLT_WEIGHT_ZONE of a texel plane can miss a NaN corner that the CPU sees. For
// such samples, when the block may hold missing voxels (`check`: volt_block_check) and the
// value came out valid, the cell is fetched once more, moved to the cell's centre along those
// axes, where both corners weigh 1/2.
//
// Whether the second fetch is needed depends on the coordinates only, not on the first fetch's
// value (a NaN value stays NaN either way), so both can be in flight together.
__device__ __forceinline__ float volt_sample(bool check, cudaTextureObject_t bricks, float x,
                                             float y, float z) {
    const float v = tex3D<float>(bricks, x, y, z);
    if (!check) return v;
    float p[3] = {x, y, z};
    bool near = false;
#pragma unroll
    for (int a = 0; a < 3; ++a) {
        const float c = p[a] - 0.5f;  // texel centres at integers
        const float fl = floorf(c);
        const float fr = c - fl;
        if (fr < VOLT_WEIGHT_ZONE || fr > 1.0f - VOLT_WEIGHT_ZONE) {
            p[a] = fl + 1.0f;  // the cell's centre: c = fl + 0.5
            near = true;
        }
    }
    if (!near) return v;
    return isnan(tex3D<float>(bricks, p[0], p[1], p[2])) ? __int_as_float(0x7fc00000) : v;
}

// Whether samples of the data leaf `entry` need volt_sample's check: the volume has missing
// voxels and the leaf's cache block may hold one (VoltFrame::check_at; without the bits,
// every block may).
__device__ __forceinline__ bool volt_block_check(const VoltFrame& f,
                                                 const unsigned int* __restrict__ pt,
                                                 unsigned int entry) {
    if (!(f.flags & VOLT_FLAG_MISSING)) return false;
    if (f.check_at == 0) return true;
    const uint3 b = volt_block_of(entry);
    const unsigned int i = b.x + f.cache_grid[0] * (b.y + f.cache_grid[1] * b.z);
    return ((__ldg(&pt[f.check_at + (i >> 5)]) >> (i & 31u)) & 1u) != 0;
}

// One data leaf's samples k .. k_hi − 1 and the map from the ray parameter to the brick
// cache's texel coordinates (March::leaf's set-up). Kept from leaf to leaf: the next leaf of
// the same level reuses the grid and, when it starts where this one ended, its first sample
// (the same values the divisions would give again).
struct VoltLeafMarch {
    VoltGrid grid;
    VoltGridLast last;  // volt_grid_last(grid), set with the grid
    double k, k_hi;
    double t_exit;  // where the ray leaves the leaf
    // The brick cache's texel coordinate of the sample at ray parameter t is base + t·slope:
    // March::leaf's stored-voxel coordinate (voxel j's centre at j) plus the cache block's
    // offset and the texture unit's half texel (texel i's centre at i + 0.5), added once here
    // rather than per sample.
    double base[3], slope[3];
    unsigned int level;  // ~0u before the first leaf
    bool check;          // volt_block_check of the leaf
    bool final_seg;      // the ray's last segment (VOLT_V_LAST)
};

__device__ __forceinline__ void volt_march_init(VoltLeafMarch& m) {
    m.k = 0.0;
    m.k_hi = 0.0;
    m.t_exit = 0.0;
    m.level = ~0u;
    m.check = false;
    m.final_seg = false;
}

// VoltLeafMarch::base of `leaf`.
__device__ __forceinline__ void volt_leaf_base(const VoltFrame& f, const double o[3],
                                               const VoltLeaf& leaf, double base[3]) {
    const unsigned int level = leaf.level;
    const uint3 blk = volt_block_of(leaf.entry);
    const unsigned int bb[3] = {blk.x, blk.y, blk.z};
    const double g = (double)f.geo.ghost;
    const double core = (double)f.geo.core;
    const unsigned int cc[3] = {leaf.coord.x, leaf.coord.y, leaf.coord.z};
#pragma unroll
    for (int a = 0; a < 3; ++a) {
        const double local = o[a] * f.inv_scale[level][a] - (double)cc[a] * core + g - 0.5;
        base[a] = local + ((double)(bb[a] * f.geo.brick) + 0.5);
    }
}

__device__ __forceinline__ void volt_leaf_setup(const VoltFrame& f,
                                                const unsigned int* __restrict__ pt,
                                                const double o[3],
                                                const double d[3], double t0, double t1,
                                                const VoltLeaf& leaf, double t_enter,
                                                double t_exit, VoltLeafMarch& m) {
    const unsigned int level = leaf.level;
    if (level != m.level) {
        m.grid = volt_grid(t0, t1, f.level_delta[level]);
        m.last = volt_grid_last(m.grid);
        m.k = volt_grid_first_at_or_after(m.grid, t_enter);
    } else if (t_enter == m.t_exit) {
        m.k = m.k_hi;  // volt_grid_first_at_or_after(m.grid, t_enter), computed last leaf
    } else {
        m.k = volt_grid_first_at_or_after(m.grid, t_enter);
    }
    m.k_hi = volt_grid_first_at_or_after(m.grid, t_exit);
    m.t_exit = t_exit;
    m.level = level;
    m.check = volt_block_check(f, pt, leaf.entry);
    volt_leaf_base(f, o, leaf, m.base);
#pragma unroll
    for (int a = 0; a < 3; ++a) m.slope[a] = d[a] * f.inv_scale[level][a];
}

// Texel coordinates of sample kk of leaf m.
__device__ __forceinline__ void volt_leaf_pos(const VoltLeafMarch& m, double kk, float x[3]) {
    const double t = volt_grid_pos_at(m.grid, m.last, kk);
#pragma unroll
    for (int a = 0; a < 3; ++a) x[a] = (float)(m.base[a] + t * m.slope[a]);
}

// Sample kk of leaf m (one step of March::leaf). Returns true when the ray is finished.
__device__ __forceinline__ bool volt_leaf_sample(const VoltFrame& f, cudaTextureObject_t bricks,
                                                 cudaTextureObject_t lut, const float dir[3],
                                                 float dir_world, const VoltLeafMarch& m,
                                                 double kk, VoltAccum& acc, VoltCounters& st) {
    const double end = volt_grid_end_at(m.grid, m.last, kk);
    const double w = end - acc.covered;
    if (w <= 0.0) return false;
    acc.covered = end;
    float x[3];
    volt_leaf_pos(m, kk, x);
    volt_count(st, VOLT_STAT_SAMPLES);
    const float v = volt_sample(m.check, bricks, x[0], x[1], x[2]);
    float rgba[4];
    bool is_missing;
    if (isnan(v)) {
        volt_count(st, VOLT_STAT_MISSING);
        rgba[0] = f.missing[0];
        rgba[1] = f.missing[1];
        rgba[2] = f.missing[2];
        rgba[3] = f.missing[3];
        is_missing = true;
    } else {
        const float4 e = tex1D<float4>(lut, volt_lut_coord(f, v) + 0.5f);
        rgba[0] = e.x;
        rgba[1] = e.y;
        rgba[2] = e.z;
        rgba[3] = e.w;
        is_missing = false;
    }
    const float a0 = fminf(fmaxf(rgba[3], 0.0f), 1.0f);
    if (!(a0 > 0.0f)) return false;
    float rgb[3] = {rgba[0], rgba[1], rgba[2]};
    if ((f.flags & VOLT_FLAG_SHADING) && !is_missing) {
        // ±1 voxel of the leaf's level; per level-0 voxel that is 2·2^s apart.
        const unsigned int level = m.level;
        const float gx = (volt_sample(m.check, bricks, x[0] + 1.0f, x[1], x[2]) -
                          volt_sample(m.check, bricks, x[0] - 1.0f, x[1], x[2])) *
                         (float)(0.5 * f.inv_scale[level][0]);
        const float gy = (volt_sample(m.check, bricks, x[0], x[1] + 1.0f, x[2]) -
                          volt_sample(m.check, bricks, x[0], x[1] - 1.0f, x[2])) *
                         (float)(0.5 * f.inv_scale[level][1]);
        const float gz = (volt_sample(m.check, bricks, x[0], x[1], x[2] + 1.0f) -
                          volt_sample(m.check, bricks, x[0], x[1], x[2] - 1.0f)) *
                         (float)(0.5 * f.inv_scale[level][2]);
        const float grad[3] = {gx, gy, gz};
        volt_shade(f, grad, dir, dir_world, rgb);
    }
    return volt_composite(f, acc, w, rgb, a0, st);
}

// Where the traversal stands between leaves (Context::ray's loop state).
// The next lookup is always at the exit of the leaf before (or at t0), so its point is
// computed when that leaf is found: three floats live between lookups instead of the faces
// crossed (cpu.rs `crossed`) and whether each was.
struct VoltWalk {
    double t_cur;
    float p[3];  // the lookup point at t_cur, pushed across the faces crossed to get there
    unsigned int visits;
    VoltInner resume;  // the previous leaf's parent (cpu.rs `resume`), level ~0u if none
};

__device__ __forceinline__ void volt_walk_init(VoltWalk& w, const double o[3], const double d[3],
                                               double t0) {
    w.t_cur = t0;
    for (int a = 0; a < 3; ++a) w.p[a] = (float)(o[a] + t0 * d[a]);
    w.visits = 0;
    w.resume.level = ~0u;
}

// The leaf at w.t_cur and the parameter where the ray leaves it (Context::ray's kd-restart
// step). False when the traversal must stop (visit cap, or no leaf found in 4 attempts).
__device__ __forceinline__ bool volt_locate(const VoltFrame& f, const unsigned int* __restrict__ pt,
                                            const double o[3], const double d[3],
                                            const double inv_d[3], double t1, VoltWalk& w,
                                            VoltLeaf& leaf, double& t_exit, VoltCounters& st) {
    w.visits += 1;
    if (w.visits > f.max_visits) {
        volt_count(st, VOLT_STAT_CAPPED);
        return false;
    }
    float p[3] = {w.p[0], w.p[1], w.p[2]};
    for (int attempt = 0; attempt < 4; ++attempt) {
        leaf = volt_find_leaf_from(pt, f.geo, make_float3(p[0], p[1], p[2]), &w.resume);
        if (!(f.flags & VOLT_FLAG_RESUME)) w.resume.level = ~0u;
        const unsigned int lc[3] = {leaf.coord.x, leaf.coord.y, leaf.coord.z};
        double lo[3], hi[3], ex[3];
        for (int a = 0; a < 3; ++a) {
            const double span = f.span[leaf.level][a];
            lo[a] = (double)lc[a] * span;
            hi[a] = fmin(lo[a] + span, f.dims[a]);
            ex[a] = VOLT_INF_D;
            if (d[a] > 0.0)
                ex[a] = (hi[a] - o[a]) * inv_d[a];
            else if (d[a] < 0.0)
                ex[a] = (lo[a] - o[a]) * inv_d[a];
        }
        const double te = fmin(fmin(fmin(ex[0], ex[1]), ex[2]), t1);
        if (te > w.t_cur) {
            for (int a = 0; a < 3; ++a) {
                // cpu.rs: the point at te, forced onto the far side of the faces left through
                w.p[a] = (float)(o[a] + te * d[a]);
                if (ex[a] == te) {
                    const float face = (float)(d[a] > 0.0 ? hi[a] : lo[a]);
                    w.p[a] = d[a] > 0.0 ? fmaxf(w.p[a], face) : fminf(w.p[a], volt_below(face));
                }
            }
            t_exit = te;
            return true;
        }
        volt_count(st, VOLT_STAT_RETRIES);
        for (int a = 0; a < 3; ++a) {
            if (ex[a] <= w.t_cur)
                p[a] = d[a] > 0.0 ? fmaxf(p[a], (float)hi[a]) : fminf(p[a], volt_below((float)lo[a]));
        }
    }
    volt_count(st, VOLT_STAT_CAPPED);
    return false;
}

// What both loop structures do before the first leaf: normalise and clip the ray; false when
// it misses the volume (or is invalid).
struct VoltRay {
    double t0, t1;
    double inv_d[3];
    float dir[3];
    float dir_world;
};

__device__ __forceinline__ bool volt_ray_setup(const VoltFrame& f, double o[3], double d[3],
                                               VoltRay& r, VoltAccum& acc, VoltCounters& st) {
    if (!volt_normalise(o, d)) {
        volt_count(st, VOLT_STAT_INVALID);
        return false;
    }
    if (!volt_clip_ray(o, d, f.dims, &r.t0, &r.t1)) return false;
    volt_count(st, VOLT_STAT_RAYS_HIT);
    volt_accum_init(acc, r.t0);
    for (int a = 0; a < 3; ++a) r.dir[a] = (float)d[a];
    {
        const float* sp = f.spacing;
        const bool sh = (f.flags & VOLT_FLAG_SHADING) != 0;
        const double dw[3] = {d[0] * (double)(sh ? sp[0] : 1.0f), d[1] * (double)(sh ? sp[1] : 1.0f),
                              d[2] * (double)(sh ? sp[2] : 1.0f)};
        r.dir_world = (float)sqrt(dw[0] * dw[0] + dw[1] * dw[1] + dw[2] * dw[2]);
    }
    for (int a = 0; a < 3; ++a) r.inv_d[a] = d[a] == 0.0 ? 0.0 : 1.0 / d[a];
    return true;
}

// One ray (Context::ray), loops nested as on the CPU: find a leaf, march all its samples,
// find the next. A warp's lanes wait at each leaf for the lane with the most samples left in
// its own leaf. Returns whether the ray met the volume.
__device__ bool volt_cast(const VoltFrame& f, const unsigned int* __restrict__ pt,
                          cudaTextureObject_t bricks, cudaTextureObject_t lut, double o[3],
                          double d[3], VoltAccum& acc, VoltCounters& st) {
    VoltRay r;
    if (!volt_ray_setup(f, o, d, r, acc, st)) return false;
    VoltWalk w;
    volt_walk_init(w, o, d, r.t0);
    VoltLeafMarch m;
    volt_march_init(m);
    while (w.t_cur < r.t1) {
        VoltLeaf leaf;
        double t_exit;
        if (!volt_locate(f, pt, o, d, r.inv_d, r.t1, w, leaf, t_exit, st)) break;
        const unsigned int status = volt_status(leaf.entry);
        if (status == VOLT_STATUS_DATA) {
            volt_count(st, VOLT_STAT_DATA_LEAVES);
            volt_leaf_setup(f, pt, o, d, r.t0, r.t1, leaf, w.t_cur, t_exit, m);
            bool done = false;
            while (m.k < m.k_hi) {
                const double kk = m.k;
                m.k += 1.0;
                if (volt_leaf_sample(f, bricks, lut, r.dir, r.dir_world, m, kk, acc, st)) {
                    done = true;
                    break;
                }
            }
            if (done) break;
        } else {
            if (status == VOLT_STATUS_EMPTY) volt_count(st, VOLT_STAT_EMPTY_LEAVES);
            acc.covered = fmax(acc.covered, t_exit);
        }
        w.t_cur = t_exit;
    }
    return true;
}

// The smallest v of the warp's lanes that run this together. 0 before sm_80, which has no
// warp reduction: callers then do what they do without it. The host emulation runs one thread
// at a time, so it stands in for both: columns 2 and 3 of every 4 take no run (as a lane whose
// neighbour's leaf ends next sample), the others their whole leaf, so that the per-iteration
// samples and the refills ahead of need (volt_cast_ahead) run there too.
__device__ __forceinline__ unsigned int volt_warp_min(unsigned int v) {
#ifdef VOLT_HOST_EMULATION
    return (threadIdx.x & 2u) ? 0u : v;
#elif __CUDA_ARCH__ >= 800
    return __reduce_min_sync(__activemask(), v);
#else
    (void)v;
    return 0u;
#endif
}

// Asks the L2 for the 32-byte sector at p (a hint: no register waits for it). Nothing in the
// host emulation.
__device__ __forceinline__ void volt_prefetch_l2(const void* p) {
#ifdef VOLT_HOST_EMULATION
    (void)p;
#else
    asm volatile("prefetch.global.L2 [%0];" ::"l"(p));
#endif
}

// The samples that every lane of the warp running this has left in its leaf, in a tight loop
// (their number is the warp's minimum, so no lane waits for another here; in the host
// emulation all of its own or none, volt_warp_min). True when the ray is finished.
__device__ __forceinline__ bool volt_warp_run(const VoltFrame& f, cudaTextureObject_t bricks,
                                              cudaTextureObject_t lut, const float dir[3],
                                              float dir_world, VoltLeafMarch& m, VoltAccum& acc,
                                              VoltCounters& st) {
    // k_hi − k is a whole number of samples; clamped, since a leaf may hold more than 2^32 of
    // a tiny step (the conversion would be undefined in C++, the host emulation).
    const unsigned int left = m.k < m.k_hi ? (unsigned int)fmin(m.k_hi - m.k, 4294967295.0) : 0u;
    const unsigned int n = volt_warp_min(left);
    for (unsigned int i = 0; i < n; ++i) {
        const double kk = m.k;
        m.k += 1.0;
        if (volt_leaf_sample(f, bricks, lut, dir, dir_world, m, kk, acc, st)) return true;
    }
    return false;
}

// A leaf found and set up ahead of its march (volt_cast_ahead): the march state that
// volt_leaf_setup gave it (k, k_hi, base, its level and that level's grid count; the grid's
// other fields and the slope follow from the level), what the walk did before it, and the
// ray's counts as they stand once it is taken.
struct VoltAhead {
    double k, k_hi;
    double count;    // the level's VoltGrid::count (one division, done once per level ahead)
    double base[3];
    // fmax'ed into acc.covered when the leaf is taken: the exit of the last non-data leaf
    // before it that no entry of its own carries (−∞ if none). Exits increase along the walk
    // and no sample lies between, so this one fmax is all of theirs (covered is never NaN).
    double cover;
    unsigned int level;
    // VOLT_STAT_RETRIES, _EMPTY_LEAVES and _DATA_LEAVES of every lookup up to and including
    // this leaf's: what the ray has counted of them once it takes the leaf. Only lookups count
    // these (the samples are other counters), so the take assigns them rather than adding.
    unsigned int retries, empty_leaves, data_leaves;
    bool check;  // volt_block_check of the leaf
};

// volt_leaf_setup's k, k_hi and base of the data leaves looked up ahead (volt_cast_ahead),
// holding less between leaves than a VoltLeafMarch: of the grid only its count (what the
// division gives; t0, t1 are the ray's, delta the frame's), and in place of the last leaf's
// exit whether the leaf before this one in the walk was that leaf, `follows`: exits increase
// strictly along the walk (volt_locate returns te > t_cur), so t_enter == m.t_exit exactly
// when it was. The same branches on the same values as volt_leaf_setup, so the same results.
struct VoltAheadMarch {
    double k, k_hi, count;
    double base[3];
    unsigned int level;  // ~0u before the first data leaf
};

__device__ __forceinline__ void volt_ahead_setup(const VoltFrame& f, const double o[3],
                                                 double t0, double t1, const VoltLeaf& leaf,
                                                 double t_enter, double t_exit, bool follows,
                                                 VoltAheadMarch& m) {
    const unsigned int level = leaf.level;
    VoltGrid grid;
    if (level != m.level) {
        grid = volt_grid(t0, t1, f.level_delta[level]);
        m.count = grid.count;
        m.k = volt_grid_first_at_or_after(grid, t_enter);
    } else {
        grid.t0 = t0;
        grid.t1 = t1;
        grid.delta = f.level_delta[level];
        grid.count = m.count;
        if (follows)
            m.k = m.k_hi;
        else
            m.k = volt_grid_first_at_or_after(grid, t_enter);
    }
    m.k_hi = volt_grid_first_at_or_after(grid, t_exit);
    m.level = level;
    volt_leaf_base(f, o, leaf, m.base);
}

// The walk's side of volt_cast_ahead: the ray, and everything the lookups and set-ups ahead
// carry from one refill to the next.
struct VoltAheadWalk {
    double o[3], d[3];
    VoltRay r;
    VoltWalk w;
    VoltAheadMarch la;  // the set-up of the last data leaf looked up
    VoltCounters ah;    // the lookups' counts so far, ahead of the march
    double cover;       // the next entry's VoltAhead::cover
    bool follows;       // the last leaf looked up is la's
    bool more;          // lookups left: the walk has not reached t1 or failed
    // VOLT_STAT_RETRIES, _EMPTY_LEAVES and _DATA_LEAVES as the march stands (those of the
    // last leaf taken, or of the whole walk at its end): kept here rather than in the march's
    // counters, which the ray's end sets from them.
    unsigned int retries, empty_leaves, data_leaves;
};

// The walk ahead's state before the first lookup of a ray that volt_ray_setup has set up.
__device__ __forceinline__ void volt_ahead_walk_init(VoltAheadWalk& s) {
    volt_walk_init(s.w, s.o, s.d, s.r.t0);
    s.la.k = s.la.k_hi = s.la.count = 0.0;
    s.la.level = ~0u;
    volt_counters_zero(s.ah);
    s.cover = -VOLT_INF_D;
    s.follows = false;
    s.more = s.r.t0 < s.r.t1;
}

// One refill of volt_cast_ahead: up to DEPTH lookups (and set-ups of their data leaves) while
// the queue q (`queued` entries from `head`) has room. Only data leaves with samples enter the
// queue: the leaves between two of them cost the march no iteration and leave only their
// counts and exit (VoltAhead::cover) to the next entry, or, after the last one, their counts
// in `ah` for the ray's end. At most DEPTH lookups, so that a lane in a run of empty leaves
// holds up the others for no longer than that (it may come out still starving, and the next
// iteration refills again).
template <int DEPTH>
__device__ __forceinline__ void volt_ahead_refill_body(const VoltFrame& f,
                                                       const unsigned int* __restrict__ pt,
                                                       VoltAheadWalk& s, VoltAhead* q,
                                                       unsigned int head, unsigned int& queued) {
    for (int n = 0; n < DEPTH && s.more && queued < DEPTH; ++n) {
        VoltLeaf leaf;
        double t_exit = 0.0;
        if (!volt_locate(f, pt, s.o, s.d, s.r.inv_d, s.r.t1, s.w, leaf, t_exit, s.ah)) {
            s.more = false;
            break;
        }
        const double t_enter = s.w.t_cur;
        s.w.t_cur = t_exit;
        s.more = s.w.t_cur < s.r.t1;
        const unsigned int status = volt_status(leaf.entry);
        const bool data = status == VOLT_STATUS_DATA;
        const bool after = s.follows;
        s.follows = data;
        if (!data) {
            if (status == VOLT_STATUS_EMPTY) volt_count(s.ah, VOLT_STAT_EMPTY_LEAVES);
            s.cover = t_exit;
            continue;
        }
        volt_count(s.ah, VOLT_STAT_DATA_LEAVES);
        volt_ahead_setup(f, s.o, s.r.t0, s.r.t1, leaf, t_enter, t_exit, after, s.la);
        if (!(s.la.k < s.la.k_hi)) continue;
        VoltAhead& e = q[(head + queued) % DEPTH];
        e.k = s.la.k;
        e.k_hi = s.la.k_hi;
        e.count = s.la.count;
#pragma unroll
        for (int a = 0; a < 3; ++a) e.base[a] = s.la.base[a];
        e.cover = s.cover;
        e.level = s.la.level;
        e.check = volt_block_check(f, pt, leaf.entry);
        e.retries = s.ah.retries;
        e.empty_leaves = s.ah.empty_leaves;
        e.data_leaves = s.ah.data_leaves;
        s.cover = -VOLT_INF_D;
        queued += 1;
    }
}

// The refill as a function of its own (volt_cast_ahead with OUT). The walk's state reaches it
// through a pointer, so it stays in local memory while the march runs, and the call's ABI
// saves the march's registers while the lookups run: neither side's state holds registers
// while the other side works, and the kernel's register count is the larger side's rather
// than their sum (ptxas, sm_90: 104 registers against `ahead4-run`'s 128; bounded to 96, 20
// bytes spilled, none in the sample loop). The march reads the ray's direction (shading only)
// from the walk's state too, and the lookups' counts wait there for the ray's end.
template <int DEPTH>
__device__ __noinline__ void volt_ahead_refill(const VoltFrame& f,
                                               const unsigned int* __restrict__ pt,
                                               VoltAheadWalk* __restrict__ s,
                                               VoltAhead* __restrict__ q, unsigned int head,
                                               unsigned int* __restrict__ queued) {
    volt_ahead_refill_body<DEPTH>(f, pt, *s, q, head, *queued);
}

// One ray, the same operations in the same order as volt_cast (so the same pixels and
// counts), with the loops flattened and the leaf lookups and set-ups done ahead, in batches:
//
// - Each iteration a lane either takes its leaf's next sample or, when its leaf is used up,
//   takes the next leaf from its queue of up to DEPTH leaves looked up and set up ahead, and
//   its first sample. Lanes no longer wait at leaf ends for the lane of the warp with the
//   most samples left in its leaf (the nested loops of volt_cast ran their compositing with
//   16 of a warp's 32 lanes, Nsight Compute, docs/BENCHMARKS.md run 10).
// - When some lane's queue runs dry, every lane of the warp refills its queue (the lookups,
//   a few hundred instructions each, and the set-up's divisions run with most of the warp's
//   lanes at once; done as each lane's leaf ended, they ran with 2–3 lanes while the others
//   waited: run 10). Taking a queued leaf is a few loads. The set-ups run on a march of their
//   own, `la`, which sees the data leaves in the march's order, so that its grid reuse and
//   its k = k_hi shortcut take the same branches on the same values as volt_leaf_setup.
// - No lane leaves an iteration before its sample: what would be `continue` or `break` in the
//   take is a flag. With those exits the compiler let the lanes that took no leaf run their
//   sample first and the others theirs afterwards, so that the sample and compositing path ran
//   twice in such iterations (runs 13 and 14: compositing at 23.1 lanes before, 27.5 after,
//   in-core 27.7).
// - After each iteration the warp takes the samples that every one of its lanes still has in
//   its leaf in a tight loop (volt_warp_run: their number is the warp's minimum, so no lane
//   waits for another there), without the per-iteration vote and flags (run 14: that loop
//   overhead was ~28 thread instructions a sample, the in-core loop's ~5).
//
// OUT: the refill out of line (volt_ahead_refill).
template <int DEPTH, bool OUT>
__device__ bool volt_cast_ahead(const VoltFrame& f, const unsigned int* __restrict__ pt,
                                cudaTextureObject_t bricks, cudaTextureObject_t lut, double o[3],
                                double d[3], VoltAccum& acc, VoltCounters& st) {
    VoltAheadWalk s;
#pragma unroll
    for (int a = 0; a < 3; ++a) {
        s.o[a] = o[a];
        s.d[a] = d[a];
    }
    if (!volt_ray_setup(f, s.o, s.d, s.r, acc, st)) return false;
    volt_ahead_walk_init(s);
    s.retries = s.empty_leaves = s.data_leaves = 0;
    VoltLeafMarch m;  // the leaf being marched (its t_exit is unused)
    volt_march_init(m);
    VoltAhead q[DEPTH];
    unsigned int head = 0, queued = 0;
    bool more = s.more;
    while (true) {
        const bool used_up = !(m.k < m.k_hi);
        const bool starving = used_up && queued == 0 && more;
#ifdef VOLT_HOST_EMULATION
        // One thread at a time: no warp to vote. Odd columns also top up whenever there is
        // room, as a lane does on the GPU when another lane of its warp runs dry, so that the
        // emulation covers lookups done ahead of need as well as on need.
        const bool refill =
            starving || ((threadIdx.x & 1u) && more && queued < DEPTH && !used_up);
#else
        const bool refill = __any_sync(__activemask(), starving);
#endif
        if (refill) {
            if (OUT)
                volt_ahead_refill<DEPTH>(f, pt, &s, q, head, &queued);
            else
                volt_ahead_refill_body<DEPTH>(f, pt, s, q, head, queued);
            more = s.more;
        }
        bool stop = false;
        bool sample = true;
        if (used_up) {
            sample = false;
            if (queued == 0) {
                // Unless the walk is over, this refill found no samples: the next one goes on.
                if (!more) {
                    // The walk is over (t1 reached, or a lookup failed: CAPPED is in ah.flags).
                    s.retries = s.ah.retries;
                    s.empty_leaves = s.ah.empty_leaves;
                    s.data_leaves = s.ah.data_leaves;
                    st.flags |= s.ah.flags;
                    stop = true;
                }
            } else {
                const VoltAhead& e = q[head];
                head = (head + 1) % DEPTH;
                queued -= 1;
                s.retries = e.retries;
                s.empty_leaves = e.empty_leaves;
                s.data_leaves = e.data_leaves;
                acc.covered = fmax(acc.covered, e.cover);
                const unsigned int level = e.level;
                m.k = e.k;
                m.k_hi = e.k_hi;
                m.level = level;
                m.check = e.check;
                // volt_grid(r.t0, r.t1, f.level_delta[level]) and volt_leaf_setup's slope: the
                // same operands, so the same values.
                m.grid.t0 = s.r.t0;
                m.grid.t1 = s.r.t1;
                m.grid.delta = f.level_delta[level];
                m.grid.count = e.count;
                m.last = volt_grid_last(m.grid);
#pragma unroll
                for (int a = 0; a < 3; ++a) {
                    m.base[a] = e.base[a];
                    m.slope[a] = s.d[a] * f.inv_scale[level][a];
                }
                sample = true;  // every queued leaf has samples
            }
        }
        if (stop) break;
        if (sample) {
            const double kk = m.k;
            m.k += 1.0;
            if (volt_leaf_sample(f, bricks, lut, s.r.dir, s.r.dir_world, m, kk, acc, st)) break;
        }
        if (volt_warp_run(f, bricks, lut, s.r.dir, s.r.dir_world, m, acc, st)) break;
    }
    st.retries = s.retries;
    st.empty_leaves = s.empty_leaves;
    st.data_leaves = s.data_leaves;
    return true;
}

// ---- The walk and the march in two kernels (`segments`) ----
//
// volt_cast_ahead keeps the walk's state (about 60 registers) live across the march, since a
// refill may come at any iteration; that is what holds `ahead-run` at 128 registers
// and 16 warps per SM against the in-core marcher's 24 (docs/BENCHMARKS.md, run 35), and its
// queue of set-up leaves (656 bytes a thread) lives in local memory, which shares the L1 with
// the texture cache. Here one kernel walks every ray to its end and writes the set-up data
// leaves with samples (what the queue would hold) to a buffer, and a second kernel marches
// them with nothing of the walk live. Rays with more than `cap` such leaves, or whose leaves
// do not fit a VoltSeg, are marched by the third kernel, volt_cast_ahead itself. The same
// operations on the same values in the same order as volt_cast_ahead, so the same pixels and
// counts (the emulation test checks both paths).

// A data leaf with samples, set up by the walk (VoltAhead, packed): 32 bytes, one sector.
struct VoltSeg {
    double cover;          // VoltAhead::cover
    unsigned int k, k_hi;  // the leaf's samples (exact: the walk checks k_hi < 2^32)
    unsigned int entry;    // its page-table entry (the cache block)
    unsigned int coord;    // leaf.coord: x | y << 11 | z << 22
    unsigned int counts;   // VOLT_STAT_RETRIES | VOLT_STAT_EMPTY_LEAVES << 16, as VoltAhead
    unsigned int meta;     // VOLT_STAT_DATA_LEAVES | level << 16 | check << 24 | last << 25
};
static_assert(sizeof(VoltSeg) == 32, "VoltSeg is one 32-byte sector");

// Per ray: its number of segments (VOLT_SEG_FALLBACK: marched by volt_seg_fallback), and the
// walk's counts at its end (what volt_cast_ahead takes from `ah` when the walk is over).
struct VoltSegTail {
    unsigned int n;
    unsigned int retries, empty_leaves, data_leaves;
    unsigned int flags;  // the walk's once-per-ray bits (VOLT_STAT_CAPPED)
    unsigned int pad[3];
};
static_assert(sizeof(VoltSegTail) == 32, "VoltSegTail is 32 bytes (render.rs sizes its buffer so)");
#define VOLT_SEG_FALLBACK 0xffffffffu

// The walk of volt_cast_ahead's refills for the ray of pixel (px, py), to the ray's end,
// writing segment i of ray `ray` at segs[i · rays + ray] (neighbouring lanes write
// neighbouring sectors), its tail, and the ray to the fallback list if its segments do not fit.
__device__ __forceinline__ void volt_seg_walk_ray(
    const VoltFrame& f, const unsigned int* __restrict__ pt, VoltSeg* __restrict__ segs,
    VoltSegTail* __restrict__ tails, unsigned int* __restrict__ fallback,
    unsigned int* __restrict__ fallback_n, unsigned int cap, unsigned int px, unsigned int py) {
    const size_t rays = (size_t)f.width * f.height;
    const unsigned int ray = py * f.width + px;
    VoltAheadWalk s;
    volt_make_ray(f.ray, px, py, s.o, s.d);
    VoltAccum acc;
    VoltCounters unused;  // the march counts the ray, its hit and its samples
    volt_counters_zero(unused);
    VoltSegTail tail;
    tail.n = 0;
    tail.retries = tail.empty_leaves = tail.data_leaves = tail.flags = 0;
    tail.pad[0] = tail.pad[1] = tail.pad[2] = 0;
    if (volt_ray_setup(f, s.o, s.d, s.r, acc, unused)) {
        volt_ahead_walk_init(s);
        unsigned int n = 0;
        bool fits = true;
        // volt_ahead_refill_body's step, without its depth bound, copied rather than shared:
        // the same loop body as a function of both (a step function, or the body templated
        // on what takes a leaf) changed ptxas's register allocation of `ahead-run`
        // (volt_cast_ahead: 4 bytes spilled against 76 or 0), which no GPU run has timed. Keep the
        // two in step; the emulation test compares their pixels and counts.
        while (s.more) {
            VoltLeaf leaf;
            double t_exit = 0.0;
            if (!volt_locate(f, pt, s.o, s.d, s.r.inv_d, s.r.t1, s.w, leaf, t_exit, s.ah)) {
                s.more = false;
                break;
            }
            const double t_enter = s.w.t_cur;
            s.w.t_cur = t_exit;
            s.more = s.w.t_cur < s.r.t1;
            const unsigned int status = volt_status(leaf.entry);
            const bool data = status == VOLT_STATUS_DATA;
            const bool after = s.follows;
            s.follows = data;
            if (!data) {
                if (status == VOLT_STATUS_EMPTY) volt_count(s.ah, VOLT_STAT_EMPTY_LEAVES);
                s.cover = t_exit;
                continue;
            }
            volt_count(s.ah, VOLT_STAT_DATA_LEAVES);
            volt_ahead_setup(f, s.o, s.r.t0, s.r.t1, leaf, t_enter, t_exit, after, s.la);
            if (!(s.la.k < s.la.k_hi)) continue;
            if (n == cap || s.la.k_hi >= 4294967295.0 || leaf.coord.x >= 2048u ||
                leaf.coord.y >= 2048u || leaf.coord.z >= 1024u || s.ah.retries > 0xffffu ||
                s.ah.empty_leaves > 0xffffu || s.ah.data_leaves > 0xffffu) {
                fits = false;
                break;
            }
            VoltSeg g;
            g.cover = s.cover;
            g.k = (unsigned int)s.la.k;
            g.k_hi = (unsigned int)s.la.k_hi;
            g.entry = leaf.entry;
            g.coord = leaf.coord.x | (leaf.coord.y << 11) | (leaf.coord.z << 22);
            g.counts = s.ah.retries | (s.ah.empty_leaves << 16);
            g.meta = s.ah.data_leaves | (leaf.level << 16) |
                     ((volt_block_check(f, pt, leaf.entry) ? 1u : 0u) << 24);
            segs[(size_t)n * rays + ray] = g;
            s.cover = -VOLT_INF_D;
            n += 1;
        }
        // The ray's last segment says so (VOLT_V_LAST: the march then needs no count).
        if (fits && n > 0) segs[(size_t)(n - 1) * rays + ray].meta |= 1u << 25;
        tail.n = fits ? n : VOLT_SEG_FALLBACK;
        tail.retries = s.ah.retries;
        tail.empty_leaves = s.ah.empty_leaves;
        tail.data_leaves = s.ah.data_leaves;
        tail.flags = s.ah.flags;
        if (!fits) fallback[atomicAdd(fallback_n, 1u)] = ray;
    }
    tails[ray] = tail;
}

// The walk kernel: with the compiler's register choice (90 on sm_90: 5 blocks of 128 threads an
// SM), and bounded to 72 and 64 registers (7 and 8 blocks: the walk waits on its page-table
// reads, which more resident warps hide better; VOLT_SEG_WALK picks, for benchmarks).
#define VOLT_SEG_WALK_ARGS                                                                    \
    const __grid_constant__ VoltFrame frame, const unsigned int *__restrict__ pt,              \
        VoltSeg *__restrict__ segs, VoltSegTail *__restrict__ tails,                           \
        unsigned int *__restrict__ fallback, unsigned int *__restrict__ fallback_n,            \
        unsigned int cap
__device__ __forceinline__ void volt_seg_walk_body(
    const VoltFrame& f, const unsigned int* __restrict__ pt, VoltSeg* __restrict__ segs,
    VoltSegTail* __restrict__ tails, unsigned int* __restrict__ fallback,
    unsigned int* __restrict__ fallback_n, unsigned int cap) {
    const unsigned int px = blockIdx.x * blockDim.x + threadIdx.x;
    const unsigned int py = blockIdx.y * blockDim.y + threadIdx.y;
    if (px >= f.width || py >= f.height) return;
    volt_seg_walk_ray(f, pt, segs, tails, fallback, fallback_n, cap, px, py);
}
extern "C" __global__ void __launch_bounds__(128) volt_seg_walk(VOLT_SEG_WALK_ARGS) {
    volt_seg_walk_body(frame, pt, segs, tails, fallback, fallback_n, cap);
}
extern "C" __global__ void __launch_bounds__(128, 7) volt_seg_walk_r72(VOLT_SEG_WALK_ARGS) {
    volt_seg_walk_body(frame, pt, segs, tails, fallback, fallback_n, cap);
}
extern "C" __global__ void __launch_bounds__(128, 8) volt_seg_walk_r64(VOLT_SEG_WALK_ARGS) {
    volt_seg_walk_body(frame, pt, segs, tails, fallback, fallback_n, cap);
}

// Takes segment g as the leaf to march (VoltAhead's take in volt_cast_ahead, with the slope
// and grid kept while the level stays). The slope of another level is the current one
// times a power of two, exactly `d · inv_scale[level]` (volt_leaf_setup's): so after the first
// take the march needs no `d`, and does not hold its registers. The grid, its count and its
// last sample's position (VoltLeafMarch::last) are computed only when the level changes.
// Before the first take m.level is ~0u and the slope is the first leaf's, from `d`.
__device__ __forceinline__ void volt_seg_take(const VoltFrame& f, const VoltRay& r,
                                              const double o[3], const VoltSeg& g,
                                              VoltAccum& acc, VoltLeafMarch& m) {
    acc.covered = fmax(acc.covered, g.cover);
    const unsigned int level = (g.meta >> 16) & 0xffu;
    if (level != m.level) {
        if (m.level != ~0u) {
#pragma unroll
            for (int a = 0; a < 3; ++a)
                m.slope[a] = m.slope[a] * (f.inv_scale[level][a] / f.inv_scale[m.level][a]);
        }
        // volt_ahead_setup's volt_grid(r.t0, r.t1, delta): the same operands.
        m.grid = volt_grid(r.t0, r.t1, f.level_delta[level]);
        m.last = volt_grid_last(m.grid);
    }
    m.k = (double)g.k;
    m.k_hi = (double)g.k_hi;
    m.level = level;
    m.check = ((g.meta >> 24) & 1u) != 0;
    m.final_seg = ((g.meta >> 25) & 1u) != 0;
    VoltLeaf leaf;
    leaf.entry = g.entry;
    leaf.index = 0;
    leaf.level = level;
    leaf.coord = make_uint3(g.coord & 0x7ffu, (g.coord >> 11) & 0x7ffu, g.coord >> 22);
    volt_leaf_base(f, o, leaf, m.base);
}

// Bits of the segments march's template parameter V: variants that the benchmark times
// against each other (RenderKernel); the same pixels and counts with any of them.
// VOLT_V_PREFETCH: a take asks the L2 for the ray's segment after the one it takes, so that the
// next take, which the whole warp waits for, does not wait on DRAM.
// VOLT_V_FLAT: one sample an iteration, each lane taking its next leaf where its own ends,
// instead of runs of the warp's minimum of samples left (where any lane's leaf end cuts every
// lane's run, and leaves that end at different samples make runs of one or two).
#define VOLT_V_PREFETCH 1u
#define VOLT_V_FLAT 2u
// VOLT_V_LATE (with VOLT_V_FLAT): the take after the sample that uses a leaf up rather than
// before each sample, so that the loop's back edge is the only branch of a sample that neither
// takes nor ends the ray (before: the compiler laid the take's address arithmetic and
// register copies on every sample's path).
#define VOLT_V_LATE 4u
// VOLT_V_LAST (with VOLT_V_LATE): the ray ends after the segment the walk marked its last,
// instead of when the count of segments (VoltSegTail::n, which ptxas reloads from memory at
// every take for want of a register) is reached: one dependent global load less a take.
#define VOLT_V_LAST 8u

// volt_cast_ahead's march over the segments the walk wrote (`seg` = segs + ray, `stride` =
// rays): a used-up leaf takes the next segment instead of the next queue entry, and there is
// no refill. So every lane that goes on past the take has samples left, and each iteration is
// one warp-wide run (volt_warp_run's), of at least one sample, or with VOLT_V_FLAT (the
// default kernel) exactly one: the sample path is compiled once, not also for a
// per-iteration sample as in volt_cast_ahead.
//
// Registers are what this kernel is for, so what is needed only at the ray's end is read
// again there rather than carried: the tail's counts, and the counts of the segment the ray
// ended in.
template <unsigned V>
__device__ bool volt_cast_segments(const VoltFrame& f, cudaTextureObject_t bricks,
                                   cudaTextureObject_t lut, double o[3], double d[3],
                                   const VoltSeg* __restrict__ seg,
                                   const VoltSegTail* __restrict__ tail, size_t stride,
                                   unsigned int n_segs, VoltAccum& acc, VoltCounters& st) {
    VoltRay r;
    if (!volt_ray_setup(f, o, d, r, acc, st)) return false;
    VoltLeafMarch m;
    volt_march_init(m);
    unsigned int next = 0;
    bool walked = n_segs == 0;  // ended at the walk's end rather than in a segment
    if (!walked) {
        // The first take, with the slope from `d` (volt_leaf_setup's product).
        const unsigned int level = (seg[0].meta >> 16) & 0xffu;
#pragma unroll
        for (int a = 0; a < 3; ++a) m.slope[a] = d[a] * f.inv_scale[level][a];
        volt_seg_take(f, r, o, seg[0], acc, m);
        next = 1;
        if ((V & VOLT_V_PREFETCH) && n_segs > 1) volt_prefetch_l2(seg + stride);
    }
    while (!walked && (V & VOLT_V_LATE)) {
        // Every leaf taken has samples left: sample, then take when the leaf is used up.
        const double kk = m.k;
        m.k += 1.0;
        if (volt_leaf_sample(f, bricks, lut, r.dir, r.dir_world, m, kk, acc, st)) break;
        if (!(m.k < m.k_hi)) {
            if ((V & VOLT_V_LAST) ? m.final_seg : next == n_segs) {
                walked = true;
                break;
            }
            volt_seg_take(f, r, o, seg[(size_t)next * stride], acc, m);
            next += 1;
            if ((V & VOLT_V_PREFETCH) && ((V & VOLT_V_LAST) ? !m.final_seg : next < n_segs))
                volt_prefetch_l2(seg + (size_t)next * stride);
        }
    }
    while (!walked && !(V & VOLT_V_LATE)) {
        if (!(m.k < m.k_hi)) {
            if (next == n_segs) {
                walked = true;
                break;
            }
            volt_seg_take(f, r, o, seg[(size_t)next * stride], acc, m);
            next += 1;
            if ((V & VOLT_V_PREFETCH) && next < n_segs) volt_prefetch_l2(seg + (size_t)next * stride);
        }
        // Samples left: at least one (k_hi − k < 2^32: both are u32 in the segment). The
        // warp's minimum is at least one too on the GPU; the host emulation's may be 0
        // (volt_warp_min), and then this lane takes one.
        const unsigned int left = (unsigned int)(m.k_hi - m.k);
        const unsigned int n = (V & VOLT_V_FLAT) ? 1u : max(volt_warp_min(left), 1u);
        bool done = false;
        for (unsigned int i = 0; i < n; ++i) {
            const double kk = m.k;
            m.k += 1.0;
            if (volt_leaf_sample(f, bricks, lut, r.dir, r.dir_world, m, kk, acc, st)) {
                done = true;
                break;
            }
        }
        if (done) break;
    }
    if (walked) {
        st.retries = tail->retries;
        st.empty_leaves = tail->empty_leaves;
        st.data_leaves = tail->data_leaves;
        st.flags |= tail->flags;
    } else {
        const VoltSeg& g = seg[(size_t)(next - 1) * stride];
        st.retries = g.counts & 0xffffu;
        st.empty_leaves = g.counts >> 16;
        st.data_leaves = g.meta & 0xffffu;
    }
    return true;
}

// The march of the rays the walk wrote segments for; the others are left to volt_seg_fallback.
template <unsigned V>
__device__ __forceinline__ void volt_seg_march_body(
    const VoltFrame& f, cudaTextureObject_t bricks, cudaTextureObject_t lut,
    const VoltSeg* __restrict__ segs, const VoltSegTail* __restrict__ tails,
    float4* __restrict__ out, unsigned long long* __restrict__ stats) {
    const unsigned int px = blockIdx.x * blockDim.x + threadIdx.x;
    const unsigned int py = blockIdx.y * blockDim.y + threadIdx.y;
    VoltCounters st;
    volt_counters_zero(st);
    if (px < f.width && py < f.height) {
        const size_t rays = (size_t)f.width * f.height;
        const unsigned int ray = py * f.width + px;
        const unsigned int n_segs = tails[ray].n;
        if (n_segs != VOLT_SEG_FALLBACK) {
            volt_count(st, VOLT_STAT_RAYS);
            double o[3], d[3];
            volt_make_ray(f.ray, px, py, o, d);
            VoltAccum acc;
            volt_accum_init(acc, 0.0);
            const bool hit =
                volt_cast_segments<V>(f, bricks, lut, o, d, segs + ray, tails + ray, rays, n_segs, acc, st);
            out[ray] = volt_finish(f, acc, hit, st);
        }
    }
    if (f.flags & VOLT_FLAG_STATS) volt_counters_flush(st, stats);
}

// The march with the compiler's register choice (96 on sm_90, no spill: 5 blocks of 128
// threads per SM), and bounded to 80 registers (6 blocks, as the in-core marcher's 77 give).
#define VOLT_SEG_MARCH_ARGS                                                                   \
    const __grid_constant__ VoltFrame frame, cudaTextureObject_t bricks,                       \
        cudaTextureObject_t lut,                                                               \
        const VoltSeg *__restrict__ segs, const VoltSegTail *__restrict__ tails,               \
        float4 *__restrict__ out, unsigned long long *__restrict__ stats
extern "C" __global__ void __launch_bounds__(128) volt_seg_march(VOLT_SEG_MARCH_ARGS) {
    volt_seg_march_body<0>(frame, bricks, lut, segs, tails, out, stats);
}
extern "C" __global__ void __launch_bounds__(128, 6) volt_seg_march_r80(VOLT_SEG_MARCH_ARGS) {
    volt_seg_march_body<0>(frame, bricks, lut, segs, tails, out, stats);
}
// volt_seg_march_r80 with the variants of VOLT_V_PREFETCH, VOLT_V_FLAT, VOLT_V_LATE and VOLT_V_LAST.
extern "C" __global__ void __launch_bounds__(128, 6) volt_seg_march_r80_pf(VOLT_SEG_MARCH_ARGS) {
    volt_seg_march_body<VOLT_V_PREFETCH>(frame, bricks, lut, segs, tails, out, stats);
}
extern "C" __global__ void __launch_bounds__(128, 6) volt_seg_march_r80_flat(VOLT_SEG_MARCH_ARGS) {
    volt_seg_march_body<VOLT_V_FLAT>(frame, bricks, lut, segs, tails, out, stats);
}
extern "C" __global__ void __launch_bounds__(128, 6) volt_seg_march_r80_flat_pf(VOLT_SEG_MARCH_ARGS) {
    volt_seg_march_body<VOLT_V_FLAT | VOLT_V_PREFETCH>(frame, bricks, lut, segs, tails, out, stats);
}
extern "C" __global__ void __launch_bounds__(128, 6) volt_seg_march_r80_late(VOLT_SEG_MARCH_ARGS) {
    volt_seg_march_body<VOLT_V_FLAT | VOLT_V_LATE>(frame, bricks, lut, segs, tails, out, stats);
}
extern "C" __global__ void __launch_bounds__(128, 6) volt_seg_march_r80_last(VOLT_SEG_MARCH_ARGS) {
    volt_seg_march_body<VOLT_V_FLAT | VOLT_V_LATE | VOLT_V_LAST>(frame, bricks, lut, segs, tails, out, stats);
}
extern "C" __global__ void __launch_bounds__(128, 6) volt_seg_march_r80_last_pf(VOLT_SEG_MARCH_ARGS) {
    volt_seg_march_body<VOLT_V_FLAT | VOLT_V_LATE | VOLT_V_LAST | VOLT_V_PREFETCH>(frame, bricks, lut, segs,
                                                                                 tails, out, stats);
}

// The rays listed in fallback[0 .. *fallback_n) by the walk, with volt_cast_ahead (8 leaves
// queued), in 1D blocks of 128 threads striding over the list.
extern "C" __global__ void __launch_bounds__(128, 4) volt_seg_fallback(
    const __grid_constant__ VoltFrame frame, const unsigned int* __restrict__ pt,
    cudaTextureObject_t bricks, cudaTextureObject_t lut, float4* __restrict__ out,
    unsigned long long* __restrict__ stats, const unsigned int* __restrict__ fallback,
    const unsigned int* __restrict__ fallback_n) {
    const VoltFrame& f = frame;
    const unsigned int n = *fallback_n;
    const unsigned int threads = gridDim.x * blockDim.x;
    // `first` is the same for every lane of a block, so whole warps run or leave together
    // (the counters' flush needs every lane of its warp).
    for (unsigned int first = blockIdx.x * blockDim.x; first < n; first += threads) {
        const unsigned int i = first + threadIdx.x;
        VoltCounters st;
        volt_counters_zero(st);
        if (i < n) {
            const unsigned int ray = fallback[i];
            const unsigned int px = ray % f.width, py = ray / f.width;
            volt_count(st, VOLT_STAT_RAYS);
            double o[3], d[3];
            volt_make_ray(f.ray, px, py, o, d);
            VoltAccum acc;
            volt_accum_init(acc, 0.0);
            const bool hit = volt_cast_ahead<8, false>(f, pt, bricks, lut, o, d, acc, st);
            out[ray] = volt_finish(f, acc, hit, st);
        }
        if (f.flags & VOLT_FLAG_STATS) volt_counters_flush(st, stats);
    }
}

// One thread per pixel, in 2D blocks of at most 128 threads whose size is a multiple of 32 (the
// counters are reduced per warp); LOOP picks volt_cast (0) or volt_cast_ahead with 8 leaves
// queued (1), 4 (2), or 4 and the refill out of line (3). `out` is width·height float4,
// row-major, top row first, premultiplied (crate::image::Image). `stats` may be null when
// VOLT_FLAG_STATS is off.
template <int LOOP>
__device__ __forceinline__ void volt_render_body(const VoltFrame& f,
                                                 const unsigned int* __restrict__ pt,
                                                 cudaTextureObject_t bricks,
                                                 cudaTextureObject_t lut,
                                                 float4* __restrict__ out,
                                                 unsigned long long* __restrict__ stats) {
    const unsigned int px = blockIdx.x * blockDim.x + threadIdx.x;
    const unsigned int py = blockIdx.y * blockDim.y + threadIdx.y;
    VoltCounters st;
    volt_counters_zero(st);
    if (px < f.width && py < f.height) {
        volt_count(st, VOLT_STAT_RAYS);
        double o[3], d[3];
        volt_make_ray(f.ray, px, py, o, d);
        VoltAccum acc;
        volt_accum_init(acc, 0.0);
        const bool hit = LOOP == 0   ? volt_cast(f, pt, bricks, lut, o, d, acc, st)
                         : LOOP == 1 ? volt_cast_ahead<8, false>(f, pt, bricks, lut, o, d, acc, st)
                         : LOOP == 2 ? volt_cast_ahead<4, false>(f, pt, bricks, lut, o, d, acc, st)
                                     : volt_cast_ahead<4, true>(f, pt, bricks, lut, o, d, acc, st);
        out[(size_t)py * f.width + px] = volt_finish(f, acc, hit, st);
    }
    if (f.flags & VOLT_FLAG_STATS) volt_counters_flush(st, stats);
}

// The render kernels (render.rs RenderKernel), one thread per pixel: the nested loops of the
// CPU (volt_cast) with the compiler's register choice; the queued lookups and set-ups
// (volt_cast_ahead) bounded to 128 registers (4 blocks of 128 threads per SM), what they take
// unbounded; and the same with the refill out of line with the compiler's choice or at most 96
// or 80 registers (5 or 6 blocks): fewer registers trade spills for the occupancy that hides
// texture latency; benchmarks pick. The variants measured before and dropped (flat loops, votes,
// fetches ahead, queued lookups without set-ups, queued set-ups without warp-wide runs or with
// every leaf queued, other register bounds) are in docs/BENCHMARKS.md, runs 5–19.
#define VOLT_RENDER_ARGS                                                                      \
    const __grid_constant__ VoltFrame frame, const unsigned int *__restrict__ pt,              \
        cudaTextureObject_t bricks, cudaTextureObject_t lut, float4 *__restrict__ out,         \
        unsigned long long *__restrict__ stats
extern "C" __global__ void volt_render(VOLT_RENDER_ARGS) {
    volt_render_body<0>(frame, pt, bricks, lut, out, stats);
}
extern "C" __global__ void __launch_bounds__(128, 4) volt_render_ahead_run(VOLT_RENDER_ARGS) {
    volt_render_body<1>(frame, pt, bricks, lut, out, stats);
}
extern "C" __global__ void __launch_bounds__(128, 4) volt_render_ahead4_run(VOLT_RENDER_ARGS) {
    volt_render_body<2>(frame, pt, bricks, lut, out, stats);
}
extern "C" __global__ void volt_render_split(VOLT_RENDER_ARGS) {
    volt_render_body<3>(frame, pt, bricks, lut, out, stats);
}
extern "C" __global__ void __launch_bounds__(128, 5) volt_render_split_r96(VOLT_RENDER_ARGS) {
    volt_render_body<3>(frame, pt, bricks, lut, out, stats);
}
extern "C" __global__ void __launch_bounds__(128, 6) volt_render_split_r80(VOLT_RENDER_ARGS) {
    volt_render_body<3>(frame, pt, bricks, lut, out, stats);
}

// Self-test probe of the traversal: find_leaf for n points (x, y, z), writing per point
// (entry, index, level, coord.x, coord.y, coord.z, 0, 0).
extern "C" __global__ void volt_find_leaves(const __grid_constant__ VoltFrame frame,
                                            const unsigned int* __restrict__ pt,
                                            const float* __restrict__ points, unsigned int n,
                                            uint4* __restrict__ out) {
    const unsigned int i = blockIdx.x * blockDim.x + threadIdx.x;
    if (i >= n) return;
    const float3 p = make_float3(points[3 * i], points[3 * i + 1], points[3 * i + 2]);
    const VoltLeaf l = volt_find_leaf(pt, frame.geo, p);
    out[2 * i] = make_uint4(l.entry, l.index, l.level, l.coord.x);
    out[2 * i + 1] = make_uint4(l.coord.y, l.coord.z, 0u, 0u);
}

// Self-test probe of the texture unit: the brick cache filtered at n texel coordinates, by
// the texture unit alone (out[2i]) and as the renderer samples it (out[2i + 1]: volt_sample
// with the missing-voxel check on).
extern "C" __global__ void volt_probe_texture(cudaTextureObject_t tex,
                                              const float* __restrict__ coords, unsigned int n,
                                              float* __restrict__ out) {
    const unsigned int i = blockIdx.x * blockDim.x + threadIdx.x;
    if (i >= n) return;
    const float x = coords[3 * i], y = coords[3 * i + 1], z = coords[3 * i + 2];
    out[2 * i] = tex3D<float>(tex, x, y, z);
    out[2 * i + 1] = volt_sample(true, tex, x, y, z);
}
