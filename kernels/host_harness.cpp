// host_harness.cpp — runs the kernels on the host through host_emu.h, for the emulation test
// (crates/volt-render/src/backend/cuda/emulation.rs). Not part of any GPU build.
//
//   host_harness DIR
//
// DIR/params.txt: `render|incore ax ay az lut_n eight_bit` or `pager|typedK ax ay az brick n`
// (typedK: volt_pager_typed with kind K, staging.bin raw integer bricks).
// render/incore read frame.bin (one VoltFrame), volume.bin (ax·ay·az floats: the brick cache
// array or the in-core volume), lut.bin (lut_n float4) and, for render, pt.bin; they write
// image.bin (width·height float4) and stats.bin (VOLT_NUM_STATS u64). pager reads
// staging.bin and queue.bin and writes array.bin (the ax·ay·az array after paging into zeros).
// `probe ax ay az n eight_bit` reads volume.bin and coords.bin (n texel coordinates) and
// writes probe.bin (volt_probe_texture's 2n floats). `leaves 0 0 0 n 0` reads frame.bin, pt.bin
// and points.bin (n level-0 points) and writes leaves.bin (volt_find_leaves' 2n uint4).
#include "host_emu.h"

#include "incore.cu"
#include "pager.cu"
#include "render.cu"

#include <cstdio>
#include <fstream>
#include <iterator>
#include <string>

static std::vector<char> slurp(const std::string& p) {
    std::ifstream f(p, std::ios::binary);
    if (!f) {
        std::fprintf(stderr, "host_harness: cannot read %s\n", p.c_str());
        std::exit(3);
    }
    return std::vector<char>(std::istreambuf_iterator<char>(f), {});
}

template <class T> static std::vector<T> load(const std::string& p) {
    std::vector<char> b = slurp(p);
    std::vector<T> v(b.size() / sizeof(T));
    std::memcpy(v.data(), b.data(), v.size() * sizeof(T));
    return v;
}

static void dump(const std::string& p, const void* d, size_t n) {
    std::ofstream f(p, std::ios::binary);
    f.write((const char*)d, (std::streamsize)n);
    if (!f) {
        std::fprintf(stderr, "host_harness: cannot write %s\n", p.c_str());
        std::exit(3);
    }
}

int main(int argc, char** argv) {
    if (argc != 2) {
        std::fprintf(stderr, "usage: host_harness DIR\n");
        return 2;
    }
    const std::string dir = argv[1];
    FILE* pf = std::fopen((dir + "/params.txt").c_str(), "r");
    if (!pf) return 3;
    char kind[32] = {0};
    unsigned ax = 0, ay = 0, az = 0, a4 = 0, a5 = 0;
    if (std::fscanf(pf, "%31s %u %u %u %u %u", kind, &ax, &ay, &az, &a4, &a5) != 6) return 4;
    std::fclose(pf);
    const std::string k = kind;
    // pager (f32 staging) or typed1 … typed4 (raw integer staging, volt_pager_typed's kind).
    if (k == "pager" || (k.size() == 6 && k.compare(0, 5, "typed") == 0)) {
        const unsigned brick = a4, n = a5;
        const bool typed = k != "pager";
        const unsigned code = typed ? (unsigned)(k[5] - '0') : 0;
        std::vector<float> staging;
        std::vector<unsigned char> raw;
        if (typed)
            raw = load<unsigned char>(dir + "/staging.bin");
        else
            staging = load<float>(dir + "/staging.bin");
        std::vector<VoltUpload> queue = load<VoltUpload>(dir + "/queue.bin");
        std::vector<float> array((size_t)ax * ay * az, 0.0f);
        const cudaSurfaceObject_t surf = emu_register(array.data(), ax, ay, az, 1);
        const unsigned tx = (brick + 31) / 32 > 4 ? 128 : ((brick + 31) / 32) * 32;
        blockDim = {tx, 256 / tx, 1};
        // Several blocks per brick, as cache.rs `pager_split` launches (3 also checks a split
        // that does not divide the rows).
        gridDim = {n, 3, 1};
        for (unsigned b = 0; b < n; ++b)
            for (unsigned g = 0; g < gridDim.y; ++g) {
                blockIdx = {b, g, 0};
                for (unsigned y = 0; y < blockDim.y; ++y)
                    for (unsigned x = 0; x < blockDim.x; ++x) {
                        threadIdx = {x, y, 0};
                        if (typed)
                            volt_pager_typed(surf, raw.data(), queue.data(), brick, code);
                        else
                            volt_pager(surf, staging.data(), queue.data(), brick);
                    }
            }
        dump(dir + "/array.bin", array.data(), array.size() * 4);
        return 0;
    }
    emu_eight_bit() = a5 != 0;
    if (k == "leaves") {
        const unsigned n = a4;
        std::vector<VoltFrame> frame = load<VoltFrame>(dir + "/frame.bin");
        std::vector<unsigned> pt = load<unsigned>(dir + "/pt.bin");
        std::vector<float> points = load<float>(dir + "/points.bin");
        if (frame.size() != 1 || points.size() != 3 * (size_t)n) return 8;
        std::vector<uint4> out(2 * (size_t)n);
        blockDim = {1, 1, 1};
        threadIdx = {0, 0, 0};
        for (unsigned i = 0; i < n; ++i) {
            blockIdx = {i, 0, 0};
            volt_find_leaves(frame[0], pt.data(), points.data(), n, out.data());
        }
        dump(dir + "/leaves.bin", out.data(), out.size() * sizeof(uint4));
        return 0;
    }
    if (k == "probe") {
        const unsigned n = a4;
        std::vector<float> volume = load<float>(dir + "/volume.bin");
        if (volume.size() != (size_t)ax * ay * az) return 6;
        std::vector<float> coords = load<float>(dir + "/coords.bin");
        if (coords.size() != 3 * (size_t)n) return 8;
        const cudaTextureObject_t vtex = emu_register(volume.data(), ax, ay, az, 1);
        std::vector<float> out(2 * (size_t)n);
        blockDim = {1, 1, 1};
        threadIdx = {0, 0, 0};
        for (unsigned i = 0; i < n; ++i) {
            blockIdx = {i, 0, 0};
            volt_probe_texture(vtex, coords.data(), n, out.data());
        }
        dump(dir + "/probe.bin", out.data(), out.size() * 4);
        return 0;
    }
    std::vector<char> fb = slurp(dir + "/frame.bin");
    if (fb.size() != sizeof(VoltFrame)) {
        std::fprintf(stderr, "host_harness: frame.bin has %zu bytes, VoltFrame %zu\n", fb.size(),
                     sizeof(VoltFrame));
        return 5;
    }
    VoltFrame frame;
    std::memcpy(&frame, fb.data(), sizeof frame);
    std::vector<float> volume = load<float>(dir + "/volume.bin");
    if (volume.size() != (size_t)ax * ay * az) return 6;
    std::vector<float> lut = load<float>(dir + "/lut.bin");
    if (lut.size() != 4 * (size_t)a4) return 7;
    const cudaTextureObject_t vtex = emu_register(volume.data(), ax, ay, az, 1);
    const cudaTextureObject_t ltex = emu_register(lut.data(), a4, 1, 1, 4);
    std::vector<unsigned> pt;
    const bool segments =
        k == "render_segments" || k == "render_segments3" || k == "render_segments_flat" ||
        k == "render_segments_flat_pf" || k == "render_segments_late" ||
        k == "render_segments_last" || k == "render_segments_last_pf";
    if (k == "render" || k == "render_ahead_run" || k == "render_ahead4_run" ||
        k == "render_split" || segments)
        pt = load<unsigned>(dir + "/pt.bin");
    std::vector<float4> out((size_t)frame.width * frame.height);
    unsigned long long stats[VOLT_NUM_STATS] = {0};
    blockDim = {16, 8, 1};
    // Runs `kernel` once per thread of the image's grid of 16×8 blocks, one thread at a time.
    const auto each_thread = [&](auto kernel) {
        for (unsigned by = 0; by < (frame.height + 7) / 8; ++by)
            for (unsigned bx = 0; bx < (frame.width + 15) / 16; ++bx) {
                blockIdx = {bx, by, 0};
                for (unsigned y = 0; y < 8; ++y)
                    for (unsigned x = 0; x < 16; ++x) {
                        threadIdx = {x, y, 0};
                        kernel();
                    }
            }
    };
    if (segments) {
        // The walk over every pixel, then the march, then the fallback for the rays with more
        // than `cap` segments (3: many rays here, so that both paths run; fallback.bin says
        // how many took it).
        const unsigned cap = k == "render_segments3" ? 3 : 64;
        const size_t rays = (size_t)frame.width * frame.height;
        std::vector<VoltSeg> segs(rays * cap);
        std::vector<VoltSegTail> tails(rays);
        std::vector<unsigned> fallback(rays);
        unsigned fallback_n = 0;
        each_thread([&] {
            volt_seg_walk(frame, pt.data(), segs.data(), tails.data(), fallback.data(),
                          &fallback_n, cap);
        });
        each_thread([&] {
            if (k == "render_segments_flat")
                volt_seg_march_r80_flat(frame, vtex, ltex, segs.data(), tails.data(), out.data(),
                                        stats);
            else if (k == "render_segments_flat_pf")
                volt_seg_march_r80_flat_pf(frame, vtex, ltex, segs.data(), tails.data(),
                                           out.data(), stats);
            else if (k == "render_segments_late")
                volt_seg_march_r80_late(frame, vtex, ltex, segs.data(), tails.data(), out.data(),
                                        stats);
            else if (k == "render_segments_last")
                volt_seg_march_r80_last(frame, vtex, ltex, segs.data(), tails.data(), out.data(),
                                        stats);
            else if (k == "render_segments_last_pf")
                volt_seg_march_r80_last_pf(frame, vtex, ltex, segs.data(), tails.data(),
                                           out.data(), stats);
            else
                volt_seg_march(frame, vtex, ltex, segs.data(), tails.data(), out.data(), stats);
        });
        dump(dir + "/fallback.bin", &fallback_n, sizeof fallback_n);
        blockDim = {128, 1, 1};
        gridDim = {2, 1, 1};
        for (unsigned b = 0; b < gridDim.x; ++b) {
            blockIdx = {b, 0, 0};
            for (unsigned x = 0; x < 128; ++x) {
                threadIdx = {x, 0, 0};
                volt_seg_fallback(frame, pt.data(), vtex, ltex, out.data(), stats,
                                  fallback.data(), &fallback_n);
            }
        }
        dump(dir + "/image.bin", out.data(), out.size() * sizeof(float4));
        dump(dir + "/stats.bin", stats, sizeof stats);
        return 0;
    }
    each_thread([&] {
        if (k == "render")
            volt_render(frame, pt.data(), vtex, ltex, out.data(), stats);
        else if (k == "render_ahead_run")
            volt_render_ahead_run(frame, pt.data(), vtex, ltex, out.data(), stats);
        else if (k == "render_ahead4_run")
            volt_render_ahead4_run(frame, pt.data(), vtex, ltex, out.data(), stats);
        else if (k == "render_split")
            volt_render_split(frame, pt.data(), vtex, ltex, out.data(), stats);
        else
            volt_incore(frame, vtex, ltex, out.data(), stats);
    });
    dump(dir + "/image.bin", out.data(), out.size() * sizeof(float4));
    dump(dir + "/stats.bin", stats, sizeof stats);
    return 0;
}
