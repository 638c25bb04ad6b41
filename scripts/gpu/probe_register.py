#!/usr/bin/env python3
"""Can the pager DMA bricks straight from a registered mmap of a .volt file, and how fast?

    python3 scripts/gpu/probe_register.py FILE [CHUNK_MIB ...]

On the GPU machine (libcuda, no toolkit needed): maps FILE read-only (after reading it once, so
that it is in the page cache), registers the mapping with cuMemHostRegister (READ_ONLY, the
flag a file opened read-only needs; also tries flags 0 to show whether that is refused), times
the registration, then copies the whole file to the device with cuMemcpyHtoDAsync in copies of
CHUNK_MIB (default 1 = one 64³ f32 brick, and 64) and compares with the same copies out of
cuMemAllocHost memory, in the same run. Prints one line per measurement; numbers are measured,
never written in here. A probe for a design decision (docs/BENCHMARKS.md, GPU run 24), not part
of the product.
"""
import ctypes
import os
import sys
import time

cu = ctypes.CDLL("libcuda.so.1")
libc = ctypes.CDLL("libc.so.6", use_errno=True)
libc.mmap.restype = ctypes.c_void_p
libc.mmap.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_long]
CU_MEMHOSTREGISTER_READ_ONLY = 0x08
CU_DEVICE_ATTRIBUTE_READ_ONLY_HOST_REGISTER_SUPPORTED = 113
CU_DEVICE_ATTRIBUTE_PAGEABLE_MEMORY_ACCESS_USES_HOST_PAGE_TABLES = 100


def err(r):
    s = ctypes.c_char_p()
    cu.cuGetErrorString(r, ctypes.byref(s))
    return f"CUDA error {r} ({s.value.decode() if s.value else '?'})"


def ck(r, what):
    if r != 0:
        sys.exit(f"probe_register: {what}: {err(r)}")


def copy_rate(host, size, chunk, dev, stream, passes=3):
    """GB/s of the best of `passes` passes copying [host, host+size) in `chunk`-byte copies."""
    best = 0.0
    for _ in range(passes):
        t = time.perf_counter()
        off = 0
        while off < size:
            n = min(chunk, size - off)
            ck(cu.cuMemcpyHtoDAsync_v2(dev, ctypes.c_void_p(host + off), ctypes.c_size_t(n), stream), "cuMemcpyHtoDAsync")
            off += n
        ck(cu.cuStreamSynchronize(stream), "cuStreamSynchronize")
        best = max(best, size / (time.perf_counter() - t) / 1e9)
    return best


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    path = sys.argv[1]
    chunks = [int(c) << 20 for c in sys.argv[2:]] or [1 << 20, 64 << 20]
    size = os.path.getsize(path) & ~((64 << 20) - 1)  # whole 64 MiB copies
    with open(path, "rb") as f:
        while f.read(64 << 20):
            pass
    ck(cu.cuInit(0), "cuInit")
    dev_id = ctypes.c_int()
    ck(cu.cuDeviceGet(ctypes.byref(dev_id), 0), "cuDeviceGet")
    for attr, name in ((CU_DEVICE_ATTRIBUTE_READ_ONLY_HOST_REGISTER_SUPPORTED, "read-only host register supported"),
                       (CU_DEVICE_ATTRIBUTE_PAGEABLE_MEMORY_ACCESS_USES_HOST_PAGE_TABLES, "pageable access uses host page tables")):
        v = ctypes.c_int()
        cu.cuDeviceGetAttribute(ctypes.byref(v), attr, dev_id)
        print(f"{name}: {v.value}")
    ctx = ctypes.c_void_p()
    ck(cu.cuDevicePrimaryCtxRetain(ctypes.byref(ctx), dev_id), "cuDevicePrimaryCtxRetain")
    ck(cu.cuCtxSetCurrent(ctx), "cuCtxSetCurrent")
    stream = ctypes.c_void_p()
    ck(cu.cuStreamCreate(ctypes.byref(stream), 1), "cuStreamCreate")
    dev = ctypes.c_uint64()
    big = max(chunks)
    ck(cu.cuMemAlloc_v2(ctypes.byref(dev), ctypes.c_size_t(big)), "cuMemAlloc")

    fd = os.open(path, os.O_RDONLY)
    addr = libc.mmap(None, size, 1, 1, fd, 0)  # PROT_READ, MAP_SHARED
    if addr in (None, ctypes.c_void_p(-1).value):
        sys.exit(f"probe_register: mmap failed: errno {ctypes.get_errno()}")
    print(f"file {path}: {size / 2**30:.2f} GiB mapped read-only")
    for flags in (0, CU_MEMHOSTREGISTER_READ_ONLY):
        t = time.perf_counter()
        r = cu.cuMemHostRegister_v2(ctypes.c_void_p(addr), ctypes.c_size_t(size), ctypes.c_uint(flags))
        dt = time.perf_counter() - t
        if r != 0:
            print(f"cuMemHostRegister flags {flags:#x}: refused, {err(r)}, after {dt * 1e3:.1f} ms")
            continue
        print(f"cuMemHostRegister flags {flags:#x}: {dt * 1e3:.1f} ms ({size / dt / 1e9:.1f} GB/s of file)")
        for c in chunks:
            print(f"  registered mmap -> device, {c >> 20} MiB copies: {copy_rate(addr, size, c, dev, stream):.2f} GB/s")
        t = time.perf_counter()
        ck(cu.cuMemHostUnregister(ctypes.c_void_p(addr)), "cuMemHostUnregister")
        print(f"  cuMemHostUnregister: {(time.perf_counter() - t) * 1e3:.1f} ms")
        break
    for c in chunks:
        print(f"pageable mmap -> device, {c >> 20} MiB copies: {copy_rate(addr, size, c, dev, stream, passes=2):.2f} GB/s")

    pinned = ctypes.c_void_p()
    psize = min(size, 1 << 30)
    ck(cu.cuMemAllocHost_v2(ctypes.byref(pinned), ctypes.c_size_t(psize)), "cuMemAllocHost")
    ctypes.memset(pinned, 1, psize)
    for c in chunks:
        print(f"cuMemAllocHost -> device, {c >> 20} MiB copies: {copy_rate(pinned.value, psize, c, dev, stream):.2f} GB/s")


if __name__ == "__main__":
    main()
