"""Device cost of loop shapes that reduce into scalars (CUDA): runtime vs static bounds, f32 vs f64,
per-element atomics vs per-thread partial sums. Prints wall ms per launch and the kernel profile.

    python benchmarks/micro_reductions.py [SATURATING_GRID_DIM]
"""
import time, sys
import numpy as np
import taichi as ti
ti.init(arch=ti.cuda, kernel_profiler=True, log_level=ti.ERROR, **({"saturating_grid_dim": int(sys.argv[1])} if len(sys.argv) > 1 else {}))
CAP = 4096
n_rows = ti.field(ti.i32, shape=())
x64 = ti.Vector.field(6, ti.f64, shape=CAP)
x32 = ti.Vector.field(6, ti.f32, shape=CAP)
s64 = ti.field(ti.f64, shape=())
s32 = ti.field(ti.f32, shape=())
NPIX = 640 * 480
px = ti.Vector.field(3, ti.f32, shape=NPIX)
acc = ti.field(ti.f32, shape=27)

@ti.kernel
def dyn64():
    for i in range(n_rows[None]):
        s64[None] += x64[i].dot(x64[i])
@ti.kernel
def static64():
    for i in range(CAP):
        if i < n_rows[None]:
            s64[None] += x64[i].dot(x64[i])
@ti.kernel
def dyn32():
    for i in range(n_rows[None]):
        s32[None] += x32[i].dot(x32[i])
@ti.kernel
def static32():
    for i in range(CAP):
        if i < n_rows[None]:
            s32[None] += x32[i].dot(x32[i])
@ti.kernel
def plain_update64():
    for i in range(n_rows[None]):
        x64[i] = x64[i] * 0.999
@ti.kernel
def serial():
    s64[None] = s64[None] * 0.5
@ti.kernel
def multi_task():
    for _ in ti.static(range(10)):
        s64[None] = s64[None] * 0.5
        for i in range(CAP):
            if i < n_rows[None]:
                x64[i] = x64[i] * 0.999
@ti.kernel
def pix27():
    for p in range(NPIX):
        v = px[p]
        for k in ti.static(range(27)):
            acc[k] += v[k % 3] * 1e-6
CH = 64
@ti.kernel
def pix27_chunk():
    nt = (NPIX + CH - 1) // CH
    for c in range(nt):
        a = ti.Vector([0.0] * 27)
        for k in range(CH):
            p = c + k * nt
            if p < NPIX:
                v = px[p]
                for q in ti.static(range(27)):
                    a[q] += v[q % 3] * 1e-6
        for q in ti.static(range(27)):
            acc[q] += a[q]
@ti.kernel
def pix_count():
    for p in range(NPIX):
        if px[p][0] > 0.5:
            n_rows[None] += 0  # keep n_rows; count into s32 instead
            s32[None] += 1.0

n_rows[None] = 900
x64.from_numpy(np.random.rand(CAP, 6)); x32.from_numpy(np.random.rand(CAP, 6).astype(np.float32))
px.from_numpy(np.random.rand(NPIX, 3).astype(np.float32))
ks = [dyn64, static64, dyn32, static32, plain_update64, serial, multi_task, pix27, pix27_chunk, pix_count]
for k in ks:
    k()
ti.sync()
ti.profiler.clear_kernel_profiler_info()
for k in ks:
    ti.sync(); t0 = time.perf_counter()
    for _ in range(200):
        k()
    ti.sync(); print(f"{k.__name__:16s} wall {1e3*(time.perf_counter()-t0)/200:.4f} ms/launch")
ti.profiler.print_kernel_profiler_info()
