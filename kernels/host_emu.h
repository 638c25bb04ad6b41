// host_emu.h — just enough of CUDA to compile render.cu, incore.cu and pager.cu as C++ on the
// host, one thread at a time, for the emulation test (backend/cuda/emulation.rs): it checks
// the kernels' logic against the CPU backend on machines without a GPU. Not used by NVRTC.
//
// Textures are emulated with CUDA's documented linear filtering (texel centres at i + 0.5,
// weights (1−α)·T[i] + α·T[i+1], clamp addressing), with α either exact or rounded to the
// hardware's 8 fractional bits (VOLT_EMU_EIGHT_BIT_WEIGHTS = 1).
#pragma once
#define VOLT_HOST_EMULATION 1

#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#define __device__
#define __global__
#define __grid_constant__
#define __host__
#define __forceinline__ inline
#define __noinline__ __attribute__((noinline))
#define __launch_bounds__(...)
#define __restrict__ __restrict

using std::isfinite;
using std::isnan;

struct uint3 { unsigned int x, y, z; };
struct uint4 { unsigned int x, y, z, w; };
struct float3 { float x, y, z; };
struct float4 { float x, y, z, w; };
struct dim3 { unsigned int x = 1, y = 1, z = 1; };
inline uint3 make_uint3(unsigned a, unsigned b, unsigned c) { return {a, b, c}; }
inline uint4 make_uint4(unsigned a, unsigned b, unsigned c, unsigned d) { return {a, b, c, d}; }
inline float3 make_float3(float a, float b, float c) { return {a, b, c}; }
inline float4 make_float4(float a, float b, float c, float d) { return {a, b, c, d}; }

inline thread_local dim3 threadIdx, blockIdx, blockDim, gridDim;

template <class T> inline T __ldg(const T* p) { return *p; }
// One thread at a time: no other thread to race with.
inline unsigned int atomicAdd(unsigned int* p, unsigned int v) {
    const unsigned int old = *p;
    *p = old + v;
    return old;
}
inline unsigned int max(unsigned int a, unsigned int b) { return a > b ? a : b; }
inline float __fmul_rn(float a, float b) { return a * b; }
inline float __uint_as_float(unsigned int u) { float f; std::memcpy(&f, &u, 4); return f; }
inline unsigned int __float_as_uint(float f) { unsigned int u; std::memcpy(&u, &f, 4); return u; }
inline float __int_as_float(int i) { float f; std::memcpy(&f, &i, 4); return f; }
inline double __longlong_as_double(long long i) { double d; std::memcpy(&d, &i, 8); return d; }

typedef unsigned long long cudaTextureObject_t;
typedef unsigned long long cudaSurfaceObject_t;
enum cudaSurfaceBoundaryMode { cudaBoundaryModeTrap = 0 };

// Texture and surface registry: object = index + 1.
struct EmuTexture {
    float* data;
    int w, h, d, channels;
};
inline std::vector<EmuTexture>& emu_textures() {
    static std::vector<EmuTexture> t;
    return t;
}
inline bool& emu_eight_bit() {
    static bool b = false;
    return b;
}
inline unsigned long long emu_register(float* data, int w, int h, int d, int channels) {
    emu_textures().push_back({data, w, h, d, channels});
    return emu_textures().size();
}

inline void emu_coord(const EmuTexture& t, float x, int n, int* i0, int* i1, float* a) {
    const float xb = x - 0.5f;
    const float fl = std::floor(xb);
    float frac = xb - fl;
    if (emu_eight_bit()) frac = std::round(frac * 256.0f) / 256.0f;
    long i = (long)fl;
    auto clampi = [n](long v) { return (int)(v < 0 ? 0 : (v >= n ? n - 1 : v)); };
    *i0 = clampi(i);
    *i1 = clampi(i + 1);
    *a = frac;
    (void)t;
}

template <class T> T tex3D(cudaTextureObject_t obj, float x, float y, float z);
template <> inline float tex3D<float>(cudaTextureObject_t obj, float x, float y, float z) {
    const EmuTexture& t = emu_textures()[obj - 1];
    int x0, x1, y0, y1, z0, z1;
    float a, b, c;
    emu_coord(t, x, t.w, &x0, &x1, &a);
    emu_coord(t, y, t.h, &y0, &y1, &b);
    emu_coord(t, z, t.d, &z0, &z1, &c);
    auto T = [&](int i, int j, int k) { return t.data[((size_t)k * t.h + j) * t.w + i]; };
    // A corner whose weight is 0 does not contribute, NaN or not, as on the hardware (H100: a
    // valid texel's centre beside a NaN filters to the valid value; selftest `texture/nan`).
    const int xs[2] = {x0, x1}, ys[2] = {y0, y1}, zs[2] = {z0, z1};
    const float wx[2] = {1 - a, a}, wy[2] = {1 - b, b}, wz[2] = {1 - c, c};
    float sum = 0.0f;
    for (int k = 0; k < 2; ++k)
        for (int j = 0; j < 2; ++j)
            for (int i = 0; i < 2; ++i) {
                const float w = wx[i] * wy[j] * wz[k];
                if (w != 0.0f) sum += w * T(xs[i], ys[j], zs[k]);
            }
    return sum;
}

template <class T> T tex1D(cudaTextureObject_t obj, float x);
template <> inline float4 tex1D<float4>(cudaTextureObject_t obj, float x) {
    const EmuTexture& t = emu_textures()[obj - 1];
    int x0, x1;
    float a;
    emu_coord(t, x, t.w, &x0, &x1, &a);
    float r[4];
    for (int c = 0; c < 4; ++c) r[c] = (1 - a) * t.data[4 * x0 + c] + a * t.data[4 * x1 + c];
    return {r[0], r[1], r[2], r[3]};
}

inline void surf3Dwrite(float v, cudaSurfaceObject_t obj, int xbytes, int y, int z,
                        cudaSurfaceBoundaryMode) {
    const EmuTexture& t = emu_textures()[obj - 1];
    t.data[((size_t)z * t.h + y) * t.w + xbytes / 4] = v;
}
