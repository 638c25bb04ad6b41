// pager.cu — copies decoded bricks from a staging buffer into cache blocks of the brick
// texture's 3D array, through a surface (DESIGN.md §4).
//
// gridDim.y thread blocks per brick of the upload queue (blockIdx.x: the brick). The staging buffer is the device copy of a
// pinned host buffer (one DMA copy per launch: cache.rs `launch_chunk`; mapped host memory
// works too, at about 80 % of the copy engine's rate on H100), holding `slots` bricks of B³
// f32 voxels each, x fastest. Threads of a block walk the brick row by row with x innermost,
// so each warp reads consecutive floats of one row (coalesced) and writes consecutive texels
// of the array (surface writes along x are what the array's block-linear layout packs
// together).
#include "volt_shared.h"

// One upload: brick in staging slot `slot` goes to cache block (bx, by, bz).
struct VoltUpload {
    unsigned int slot;
    unsigned int bx, by, bz;
};
static_assert(sizeof(VoltUpload) == 16, "VoltUpload is 16 bytes in cache.rs");

extern "C" __global__ void volt_pager(cudaSurfaceObject_t surf, const float* __restrict__ staging,
                                      const VoltUpload* __restrict__ queue, unsigned int brick) {
    const VoltUpload job = queue[blockIdx.x];
    const size_t n = (size_t)brick * brick * brick;
    const float* __restrict__ src = staging + (size_t)job.slot * n;
    const unsigned int rows = brick * brick;
    const unsigned int ox = job.bx * brick, oy = job.by * brick, oz = job.bz * brick;
    // gridDim.y blocks share a brick (cache.rs `pager_split`), so that a launch of a few dozen
    // bricks still fills every SM.
    for (unsigned int row = blockIdx.y * blockDim.y + threadIdx.y; row < rows;
         row += gridDim.y * blockDim.y) {
        const unsigned int y = row % brick, z = row / brick;
        const float* __restrict__ r = src + (size_t)row * brick;
        for (unsigned int x = threadIdx.x; x < brick; x += blockDim.x) {
            // Surface x coordinates are in bytes.
            surf3Dwrite(r[x], surf, (int)((ox + x) * sizeof(float)), (int)(oy + y), (int)(oz + z),
                        cudaBoundaryModeTrap);
        }
    }
}

// Raw integer bricks copied by DMA straight from the registered file mapping (cache.rs
// `raw_payload`: no codec, no quantisation, no missing code), converted here as the CPU's
// decoder converts them (store.rs `decode_voxels_into`: the value as f32, rounded to nearest).
// `staging` holds the queue's bricks packed at B³·width bytes each; `kind` is the stored type:
// 1 u8, 2 u16, 3 i16, 4 u32 (cache.rs `DirectKind`). Little-endian, like the file. The casts
// round to nearest (u32 above 2^24), as Rust's `as f32` does.
extern "C" __global__ void volt_pager_typed(cudaSurfaceObject_t surf,
                                            const unsigned char* __restrict__ staging,
                                            const VoltUpload* __restrict__ queue,
                                            unsigned int brick, unsigned int kind) {
    const VoltUpload job = queue[blockIdx.x];
    const size_t n = (size_t)brick * brick * brick;
    const size_t width = kind == 1 ? 1 : (kind == 4 ? 4 : 2);
    const unsigned char* __restrict__ src = staging + (size_t)job.slot * n * width;
    const unsigned int rows = brick * brick;
    const unsigned int ox = job.bx * brick, oy = job.by * brick, oz = job.bz * brick;
    for (unsigned int row = blockIdx.y * blockDim.y + threadIdx.y; row < rows;
         row += gridDim.y * blockDim.y) {
        const unsigned int y = row % brick, z = row / brick;
        const size_t r = (size_t)row * brick;
        for (unsigned int x = threadIdx.x; x < brick; x += blockDim.x) {
            float v;
            switch (kind) {
                case 1: v = (float)src[r + x]; break;
                case 2: v = (float)reinterpret_cast<const unsigned short*>(src)[r + x]; break;
                case 3: v = (float)reinterpret_cast<const short*>(src)[r + x]; break;
                default: v = (float)reinterpret_cast<const unsigned int*>(src)[r + x]; break;
            }
            surf3Dwrite(v, surf, (int)((ox + x) * sizeof(float)), (int)(oy + y), (int)(oz + z),
                        cudaBoundaryModeTrap);
        }
    }
}
