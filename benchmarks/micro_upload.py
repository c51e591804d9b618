"""Micro-benchmark: ways to move one 640x480 RGB-D frame from numpy into Taichi fields.

    python benchmarks/micro_upload.py --arch cuda

(a) one kernel with three ndarray arguments (depth f32, colour u8 ×3, mask u8);
(b) one kernel with one packed (H, W, 2) u32 argument (depth bits; colour and mask bytes);
(c) ``field.from_numpy`` per field; (d) the packing itself on the host (numpy).
Median milliseconds over the repeats, each with a device sync.
"""

import argparse
import statistics
import sys
import time

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", default="cuda", choices=["cuda", "cpu"])
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--repeats", type=int, default=50)
    args = ap.parse_args(argv)
    import taichi as ti

    ti.init(arch=getattr(ti, args.arch), log_level=ti.ERROR)
    w, h = (int(x) for x in args.size.split("x"))
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 3, (h, w)).astype(np.float32)
    color = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    mask = (rng.random((h, w)) > 0.5).astype(np.uint8)
    d_f = ti.field(ti.f32, shape=(h, w))
    c_f = ti.Vector.field(3, ti.u8, shape=(h, w))
    m_f = ti.field(ti.u8, shape=(h, w))

    @ti.kernel
    def up3(d: ti.types.ndarray(dtype=ti.f32, ndim=2), c: ti.types.ndarray(dtype=ti.u8, ndim=3),
            m: ti.types.ndarray(dtype=ti.u8, ndim=2)):
        for i, j in d_f:
            d_f[i, j] = d[i, j]
            c_f[i, j] = ti.Vector([c[i, j, 0], c[i, j, 1], c[i, j, 2]])
            m_f[i, j] = m[i, j]

    @ti.kernel
    def up1(a: ti.types.ndarray(dtype=ti.u32, ndim=3)):
        for i, j in d_f:
            d_f[i, j] = ti.bit_cast(a[i, j, 0], ti.f32)
            x = a[i, j, 1]
            c_f[i, j] = ti.Vector([ti.cast(x & 255, ti.u8), ti.cast((x >> 8) & 255, ti.u8),
                                   ti.cast((x >> 16) & 255, ti.u8)])
            m_f[i, j] = ti.cast(x >> 24, ti.u8)

    def pack():
        a = np.empty((h, w, 2), np.uint32)
        a[..., 0] = depth.view(np.uint32)
        a[..., 1] = (color[..., 0].astype(np.uint32) | (color[..., 1].astype(np.uint32) << 8)
                     | (color[..., 2].astype(np.uint32) << 16) | (mask.astype(np.uint32) << 24))
        return a

    packed = pack()

    def timeit(fn):
        fn()
        ti.sync()
        ts = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            fn()
            ti.sync()
            ts.append(1e3 * (time.perf_counter() - t0))
        return statistics.median(ts)

    res = {
        "(a) 3 ndarray args": timeit(lambda: up3(depth, color, mask)),
        "(b) 1 packed arg": timeit(lambda: up1(packed)),
        "(c) 3 from_numpy": timeit(lambda: (d_f.from_numpy(depth), c_f.from_numpy(color), m_f.from_numpy(mask))),
        "(c') depth from_numpy": timeit(lambda: d_f.from_numpy(depth)),
        "(d) host packing": timeit(pack),
    }
    print(f"upload micro-benchmark ({args.arch}, {w}x{h}), median ms over {args.repeats}")
    for k, v in res.items():
        print(f"{k:24s} {v:8.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
