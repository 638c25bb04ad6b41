// incore.cu — the in-core baseline: one 3D texture holding the whole level-0 volume, no page
// table, no bricks. The same rays, sample grid (level 0), transfer function, opacity
// correction, compositing and shading as render.cu, so that the out-of-core renderer's cost can
// be measured against a marcher that never leaves one texture.
//
// Texel i of the volume texture is level-0 voxel i, whose centre is at i + 0.5: a level-0
// position p is also the texel coordinate. The texture's clamp addressing repeats the edge
// voxel, which is what the bricks' ghosts do at the volume boundary.
#include "volt_march.h"

extern "C" __global__ void volt_incore(const __grid_constant__ VoltFrame frame,
                                       cudaTextureObject_t volume, cudaTextureObject_t lut,
                                       float4* __restrict__ out,
                                       unsigned long long* __restrict__ stats) {
    const VoltFrame& f = frame;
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
        bool hit = false;
        double t0, t1;
        if (!volt_normalise(o, d)) {
            volt_count(st, VOLT_STAT_INVALID);
        } else if (volt_clip_ray(o, d, f.dims, &t0, &t1)) {
            hit = true;
            volt_count(st, VOLT_STAT_RAYS_HIT);
            volt_accum_init(acc, t0);
            const bool shading = (f.flags & VOLT_FLAG_SHADING) != 0;
            const float dir[3] = {(float)d[0], (float)d[1], (float)d[2]};
            const double dw[3] = {d[0] * (double)(shading ? f.spacing[0] : 1.0f),
                                  d[1] * (double)(shading ? f.spacing[1] : 1.0f),
                                  d[2] * (double)(shading ? f.spacing[2] : 1.0f)};
            const float dir_world = (float)sqrt(dw[0] * dw[0] + dw[1] * dw[1] + dw[2] * dw[2]);
            const VoltGrid grid = volt_grid(t0, t1, f.level_delta[0]);
            for (double k = 0.0; k < grid.count; k += 1.0) {
                const double end = volt_grid_end(grid, k);
                const double w = end - acc.covered;
                if (w <= 0.0) continue;
                acc.covered = end;
                const double t = volt_grid_pos(grid, k);
                const float x = (float)(o[0] + t * d[0]);
                const float y = (float)(o[1] + t * d[1]);
                const float z = (float)(o[2] + t * d[2]);
                volt_count(st, VOLT_STAT_SAMPLES);
                const float v = tex3D<float>(volume, x, y, z);
                float rgb[3];
                float a;
                const bool missing = isnan(v);
                if (missing) {
                    volt_count(st, VOLT_STAT_MISSING);
                    rgb[0] = f.missing[0];
                    rgb[1] = f.missing[1];
                    rgb[2] = f.missing[2];
                    a = f.missing[3];
                } else {
                    const float4 e = tex1D<float4>(lut, volt_lut_coord(f, v) + 0.5f);
                    rgb[0] = e.x;
                    rgb[1] = e.y;
                    rgb[2] = e.z;
                    a = e.w;
                }
                const float a0 = fminf(fmaxf(a, 0.0f), 1.0f);
                if (!(a0 > 0.0f)) continue;
                if (shading && !missing) {
                    const float grad[3] = {
                        (tex3D<float>(volume, x + 1.0f, y, z) - tex3D<float>(volume, x - 1.0f, y, z)) * 0.5f,
                        (tex3D<float>(volume, x, y + 1.0f, z) - tex3D<float>(volume, x, y - 1.0f, z)) * 0.5f,
                        (tex3D<float>(volume, x, y, z + 1.0f) - tex3D<float>(volume, x, y, z - 1.0f)) * 0.5f};
                    volt_shade(f, grad, dir, dir_world, rgb);
                }
                if (volt_composite(f, acc, w, rgb, a0, st)) break;
            }
        }
        out[(size_t)py * f.width + px] = volt_finish(f, acc, hit, st);
    }
    if (f.flags & VOLT_FLAG_STATS) volt_counters_flush(st, stats);
}
