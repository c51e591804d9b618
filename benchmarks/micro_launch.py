"""Micro-benchmark: what a kernel launch costs the host, per launch and per task.

    python benchmarks/micro_launch.py --arch cuda

Kernels of N trivial tasks (N top-level loops of 256 threads over a dense field; N = 1, 4, 16,
64), a kernel with a serial task between loops, a kernel with scalar arguments, and a struct-for
over a pointer → bitmasked field with deactivation (its list-generation and garbage-collection
tasks); then the one-task kernels as methods of a data-oriented class, under Taichi's
``ti.data_oriented`` and under the package's ``data_oriented`` with its fast launches
(``tifusion.fields.oriented``). Each is launched ``--repeats`` times back to back: the host's time a launch (no sync:
enqueueing only; the queue drains as fast as the device runs these tiny tasks) and the wall time
a launch with the sync at the end. A table of medians over ``--rounds`` rounds, microseconds.
"""

import argparse
import statistics
import sys
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", default="cuda", choices=["cuda", "cpu"])
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args(argv)
    import taichi as ti

    ti.init(arch=getattr(ti, args.arch), log_level=ti.ERROR)
    n_threads = 256
    a = ti.field(ti.f32, shape=n_threads)
    s = ti.field(ti.f32, shape=())
    blk = ti.root.pointer(ti.i, 16)
    bm = blk.bitmasked(ti.i, 64)
    sp = ti.field(ti.f32)
    bm.place(sp)

    def make(n_tasks, serial=False):
        @ti.kernel
        def k():
            for t in ti.static(range(n_tasks)):
                for i in range(n_threads):
                    a[i] += 1.0
                if ti.static(serial):
                    s[None] += a[0]
        return k

    @ti.kernel
    def with_args(x: ti.f32, y: ti.f32, z: ti.i32, w: ti.i32):
        for i in range(n_threads):
            a[i] += x * y + ti.cast(z + w, ti.f32)

    @ti.kernel
    def sparse_clear_fill():
        for I in ti.grouped(bm):
            ti.deactivate(bm, I)
        for B in ti.grouped(blk):
            ti.deactivate(blk, B)
        for i in range(n_threads):
            sp[i * 3] = 1.0

    kernels = [(f"{n} task{'s' if n > 1 else ''}", make(n), n) for n in (1, 4, 16, 64)]
    kernels.append(("8 loops + 8 serial tasks", make(8, serial=True), 16))
    kernels.append(("1 task, 4 scalar arguments", lambda: with_args(1.0, 2.0, 3, 4), 1))
    kernels.append(("sparse deactivate + fill (listgen, gc)", sparse_clear_fill, None))

    from tifusion.fields.oriented import data_oriented

    def methods(decorator):
        class Owner:
            def __init__(self):
                self.a = ti.field(ti.f32, shape=n_threads)

            @ti.kernel
            def one(self):
                for i in range(n_threads):
                    self.a[i] += 1.0

            @ti.kernel
            def four(self, x: ti.f32, y: ti.f32, z: ti.i32, w: ti.i32):
                for i in range(n_threads):
                    self.a[i] += x * y + ti.cast(z + w, ti.f32)
        return decorator(Owner)()

    for label, deco in (("ti.data_oriented", ti.data_oriented), ("package data_oriented, fast launch", data_oriented)):
        o = methods(deco)
        kernels.append((f"method, 1 task ({label})", o.one, 1))
        kernels.append((f"method, 1 task, 4 scalar arguments ({label})", lambda o=o: o.four(1.0, 2.0, 3, 4), 1))
    for _, k, _ in kernels:           # compile
        k()
    ti.sync()
    rows = []
    for name, k, n in kernels:
        host, wall = [], []
        for _ in range(args.rounds):
            ti.sync()
            t0 = time.perf_counter()
            for _ in range(args.repeats):
                k()
            t1 = time.perf_counter()
            ti.sync()
            t2 = time.perf_counter()
            host.append(1e6 * (t1 - t0) / args.repeats)
            wall.append(1e6 * (t2 - t0) / args.repeats)
        rows.append((name, n, statistics.median(host), statistics.median(wall)))
    print(f"\nkernel launch cost, arch {args.arch}, {args.repeats} launches × {args.rounds} rounds (medians)")
    print("| kernel | tasks | host µs a launch (enqueue) | wall µs a launch (with the device) | host µs a task |")
    print("|---|---:|---:|---:|---:|")
    for name, n, h, w in rows:
        print(f"| {name} | {n if n is not None else '?'} | {h:.1f} | {w:.1f} | "
              f"{(h / n if n else float('nan')):.2f} |")


if __name__ == "__main__":
    main(sys.argv[1:])
