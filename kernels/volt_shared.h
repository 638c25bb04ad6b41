// volt_shared.h — what the CUDA kernels share with Rust (crates/volt-format/src/page_table.rs).
//
// Compiled by NVRTC at run time (crates/volt-render/src/backend/cuda/nvrtc.rs), which has no
// system headers: only built-in types, the texture/surface intrinsics and this file.
// Every constant and layout here mirrors page_table.rs; the static_asserts below and the
// Rust `const _: () = assert!(size_of…)` check the same sizes on both sides.
#pragma once

// ---- page-table encoding (DESIGN.md §4) -------------------------------------------------
#define VOLT_STATUS_SHIFT 30u
#define VOLT_STATUS_INNER 0u
#define VOLT_STATUS_DATA 1u
#define VOLT_STATUS_EMPTY 2u
#define VOLT_PAYLOAD_MASK ((1u << 30) - 1u)
#define VOLT_BLOCK_X_BITS 12u
#define VOLT_BLOCK_Y_BITS 11u
#define VOLT_BLOCK_Z_BITS 7u
#define VOLT_BLOCK_X_SHIFT 18u
#define VOLT_BLOCK_Y_SHIFT 7u
#define VOLT_DEVICE_MAX_LEVELS 24

// NVRTC has no <math.h> macros.
#define VOLT_INF_F __int_as_float(0x7f800000)
#define VOLT_INF_D __longlong_as_double(0x7ff0000000000000LL)

static_assert(VOLT_BLOCK_X_SHIFT == VOLT_BLOCK_Y_SHIFT + VOLT_BLOCK_Y_BITS, "x above y");
static_assert(VOLT_BLOCK_Y_SHIFT == VOLT_BLOCK_Z_BITS, "y above z");
static_assert(VOLT_BLOCK_X_SHIFT + VOLT_BLOCK_X_BITS == VOLT_STATUS_SHIFT, "x below status");

// Per-level constants (Rust `DeviceLevel`, #[repr(C)], 32 bytes).
struct VoltDeviceLevel {
    unsigned int bricks[4];      // bricks along x, y, z; w unused
    unsigned int scale_log2[4];  // log2 voxel scale along x, y, z; w unused
};

// Volume-wide constants (Rust `DeviceGeometry`, #[repr(C)], 32 + 32·24 bytes).
struct VoltDeviceGeometry {
    unsigned int dims[4];  // level-0 voxels; w unused
    unsigned int brick;    // stored brick edge B
    unsigned int ghost;    // ghost width G
    unsigned int core;     // B − 2G
    unsigned int num_levels;
    VoltDeviceLevel levels[VOLT_DEVICE_MAX_LEVELS];  // finest first
};

static_assert(sizeof(VoltDeviceLevel) == 32, "DeviceLevel is 32 bytes in page_table.rs");
static_assert(sizeof(VoltDeviceGeometry) == 32 + 32 * VOLT_DEVICE_MAX_LEVELS,
              "DeviceGeometry is 32 + 32·DEVICE_MAX_LEVELS bytes in page_table.rs");

__device__ __forceinline__ unsigned int volt_status(unsigned int e) { return e >> VOLT_STATUS_SHIFT; }

__device__ __forceinline__ uint3 volt_block_of(unsigned int e) {
    unsigned int p = e & VOLT_PAYLOAD_MASK;
    return make_uint3((p >> VOLT_BLOCK_X_SHIFT) & ((1u << VOLT_BLOCK_X_BITS) - 1u),
                      (p >> VOLT_BLOCK_Y_SHIFT) & ((1u << VOLT_BLOCK_Y_BITS) - 1u),
                      p & ((1u << VOLT_BLOCK_Z_BITS) - 1u));
}

// `child_containing` of page_table.rs, operation for operation: per axis that halves its scale
// between `level` and `level − 1`, the child is the high one when p lies at or past the split
// plane and the high child exists. Returns the rank among the contiguous children; the child's
// coordinate goes to *cc. The split plane is a product of integers and a power of two, so the
// explicit round-to-nearest multiplies only pin down what Rust's f32 `*` does anyway.
__device__ __forceinline__ unsigned int volt_child_containing(const VoltDeviceGeometry& g,
                                                              unsigned int level, uint3 coord,
                                                              float3 p, uint3* cc) {
    const VoltDeviceLevel& parent = g.levels[level];
    const VoltDeviceLevel& child = g.levels[level - 1];
    unsigned int rank = 0, stride = 1;
    unsigned int c[3] = {coord.x, coord.y, coord.z};
    const float pa[3] = {p.x, p.y, p.z};
#pragma unroll
    for (int a = 0; a < 3; ++a) {
        if (child.scale_log2[a] < parent.scale_log2[a]) {
            unsigned int lo = 2u * c[a];
            bool has_high = lo + 1u < child.bricks[a];
            float split = __fmul_rn(__fmul_rn((float)(lo + 1u), (float)g.core),
                                    (float)(1u << child.scale_log2[a]));
            unsigned int bit = (has_high && pa[a] >= split) ? 1u : 0u;
            c[a] = lo + bit;
            rank += bit * stride;
            stride *= 1u + (has_high ? 1u : 0u);
        }
    }
    *cc = make_uint3(c[0], c[1], c[2]);
    return rank;
}

// What `find_leaf` (crates/volt-render/src/pagetable.rs) returns.
struct VoltLeaf {
    unsigned int entry;
    unsigned int index;
    unsigned int level;
    uint3 coord;
};

// `Inner` of pagetable.rs: an inner entry where a descent can resume (the previous leaf's
// parent); level ~0u when there is none.
struct VoltInner {
    unsigned int entry;
    unsigned int level;
    uint3 coord;
};

// `Inner::holds` of pagetable.rs: whether the descent from the root for p passes through n
// (exact where every extent is at most 2^24 voxels; the caller checks that).
__device__ __forceinline__ bool volt_holds(const VoltDeviceGeometry& g, const VoltInner& n,
                                           float3 p) {
    const VoltDeviceLevel& lv = g.levels[n.level];
    const unsigned int c[3] = {n.coord.x, n.coord.y, n.coord.z};
    const float pa[3] = {p.x, p.y, p.z};
    bool in = true;
#pragma unroll
    for (int a = 0; a < 3; ++a) {
        const float span = __fmul_rn((float)g.core, (float)(1u << lv.scale_log2[a]));
        in = in && (c[a] == 0u || pa[a] >= __fmul_rn((float)c[a], span)) &&
             (c[a] + 1u >= lv.bricks[a] || pa[a] < __fmul_rn((float)(c[a] + 1u), span));
    }
    return in;
}

// `find_leaf_from` of pagetable.rs: the descent of volt_find_leaf, resumed at *start when it
// is on the way (start->level != ~0u), which then becomes the found leaf's parent (level ~0u
// for a root leaf).
__device__ __forceinline__ VoltLeaf volt_find_leaf_from(const unsigned int* __restrict__ pt,
                                                        const VoltDeviceGeometry& g, float3 p,
                                                        VoltInner* start) {
    unsigned int index = 0;
    unsigned int entry;
    unsigned int level;
    uint3 coord;
    if (start->level != ~0u && volt_holds(g, *start, p)) {
        entry = start->entry;
        level = start->level;
        coord = start->coord;
    } else {
        entry = __ldg(&pt[0]);
        level = g.num_levels - 1u;
        coord = make_uint3(0, 0, 0);
    }
    start->level = ~0u;
    while (volt_status(entry) == VOLT_STATUS_INNER && level > 0) {
        start->entry = entry;
        start->level = level;
        start->coord = coord;
        uint3 child;
        unsigned int rank = volt_child_containing(g, level, coord, p, &child);
        index = (entry & VOLT_PAYLOAD_MASK) + rank;
        entry = __ldg(&pt[index]);
        coord = child;
        level -= 1u;
    }
    VoltLeaf l;
    l.entry = entry;
    l.index = index;
    l.level = level;
    l.coord = coord;
    return l;
}

// `find_leaf` of pagetable.rs: stackless descent from the root to the cut leaf holding p.
__device__ __forceinline__ VoltLeaf volt_find_leaf(const unsigned int* __restrict__ pt,
                                                   const VoltDeviceGeometry& g, float3 p) {
    VoltInner none;
    none.level = ~0u;
    return volt_find_leaf_from(pt, g, p, &none);
}
