"""What a compiled kernel costs in GPU memory: the process's memory as kernels are compiled.

    python benchmarks/probe_module_memory.py [--kernels 60] [--tasks 1,8] [--device-memory-gb 0.1]

Compiles ``--kernels`` distinct kernels of each task count in ``--tasks`` (a kernel of T tasks:
T top-level loops over a small field), launching each once, and prints the process's GPU memory
(``nvidia-smi``) and the context's (``cuMemGetInfo``) every few kernels. Each Taichi kernel is a
CUDA module of its own, so the slope is what one more kernel costs. Then the same for kernels that
use a sparse struct-for (the runtime's list generation compiled in). A table in MiB.
"""

import argparse
import ctypes
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from bench_pipeline import gpu_memory_mb  # noqa: E402


def _cuda_used_mb():
    """The device's used memory (total - free) in MiB by cuMemGetInfo, or None."""
    try:
        cuda = ctypes.CDLL("libcuda.so.1")
        free, total = ctypes.c_size_t(), ctypes.c_size_t()
        if cuda.cuMemGetInfo_v2(ctypes.byref(free), ctypes.byref(total)) != 0:
            return None
        return (total.value - free.value) / 2**20
    except OSError:
        return None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kernels", type=int, default=60)
    ap.add_argument("--tasks", default="1,8")
    ap.add_argument("--every", type=int, default=20)
    ap.add_argument("--arch", default="cuda")
    ap.add_argument("--device-memory-gb", type=float, default=0.1)
    args = ap.parse_args(argv)

    import taichi as ti

    import tifusion

    tifusion.init(args.arch, device_memory_GB=args.device_memory_gb)
    f = ti.field(ti.f32, shape=4096)
    grid = ti.root.pointer(ti.i, 64).bitmasked(ti.i, 64)
    s = ti.field(ti.f32)
    grid.place(s)
    rows = []

    def mark(name):
        ti.sync()
        rows.append((name, gpu_memory_mb(), _cuda_used_mb()))
        print(f"[probe] {name}: {rows[-1][1]} / {rows[-1][2]} MiB", flush=True)

    def make(tasks, c, sparse):
        if sparse:
            @ti.kernel
            def k():
                for t in ti.static(range(tasks)):
                    for i in s:
                        s[i] += c + t
        else:
            @ti.kernel
            def k():
                for t in ti.static(range(tasks)):
                    for i in f:
                        f[i] += c + t
        return k

    @ti.kernel
    def activate():
        for i in range(4096 // 7):
            s[i * 7] = 1.0

    activate()
    mark("ti.init, two fields, one kernel")
    for sparse in (False, True):
        for tasks in [int(t) for t in args.tasks.split(",")]:
            for j in range(args.kernels):
                make(tasks, float(j) + 1000.0 * tasks + (0.5 if sparse else 0.0), sparse)()
                if (j + 1) % args.every == 0:
                    mark(f"{j + 1} kernels of {tasks} task(s){' (sparse struct-for)' if sparse else ''}")
    print("| after | process (nvidia-smi, MiB) | added | context used (cuMemGetInfo, MiB) | added |")
    print("|---|---:|---:|---:|---:|")
    last = (0.0, 0.0)
    for name, a, b in rows:
        a = float("nan") if a is None else a
        b = float("nan") if b is None else b
        print(f"| {name} | {a:.0f} | {a - last[0]:+.0f} | {b:.0f} | {b - last[1]:+.0f} |")
        last = (a, b)


if __name__ == "__main__":
    main()
