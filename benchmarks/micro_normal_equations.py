"""Device time of the body fit's normal equations (JᵀWJ, JᵀWr over the rows, float64 sums) at
the built-in body's size: several lane counts of ``ti_lane_partial_sums`` (threads per entry)
and tile heights of ``ti_tiled_normal_equations`` (rows per block in shared memory), with the
tracking's held unknowns; against numpy. Prints µs per evaluation.

    python benchmarks/micro_normal_equations.py [ROWS]
"""
import sys

import numpy as np
import taichi as ti

ti.init(arch=ti.cuda, kernel_profiler=True, log_level=ti.ERROR, offline_cache=False)

from tifusion.solvers.dense_cholesky import (ti_lane_partial_sums, ti_tiled_normal_equations,  # noqa: E402
                                             tiled_partials)

U = 106
R = int(sys.argv[1]) if len(sys.argv) > 1 else 5600
REPEAT = 50
rng = np.random.default_rng(0)
jac = rng.normal(size=(U, R)).astype(np.float32)
wgt = rng.uniform(0.0, 1.0, R).astype(np.float32)
wgt[rng.random(R) < 0.1] = 0.0
res = rng.normal(size=R).astype(np.float32)
held = np.zeros(U, np.int32)
held[rng.permutation(U)[:37]] = 1
act = 1 - held
pa, pb = np.triu_indices(U)
n_pairs = pa.size
J64 = jac.astype(np.float64) * act[:, None]
A_ref = (J64 * wgt.astype(np.float64)) @ J64.T
g_ref = (J64 * wgt.astype(np.float64)) @ res.astype(np.float64)


@ti.data_oriented
class Rig:
    def __init__(self, lanes, tile=0):
        self.L = lanes
        self.tile = tile
        self.NCH = tiled_partials(R, tile) if tile else 1
        lanes = max(lanes, self.NCH)
        self.jac = ti.field(ti.f32, shape=(U, R))
        self.wgt = ti.field(ti.f32, shape=R)
        self.res = ti.field(ti.f32, shape=R)
        self.active = ti.field(ti.i32, shape=U)
        self.pair_a = ti.field(ti.i32, shape=n_pairs)
        self.pair_b = ti.field(ti.i32, shape=n_pairs)
        self.A_part = ti.field(ti.f64, shape=n_pairs * lanes)
        self.g_part = ti.field(ti.f64, shape=U * lanes)
        self.A = ti.field(ti.f64, shape=(U, U))
        self.g = ti.field(ti.f64, shape=U)
        self.s = ti.field(ti.f32, shape=max(tile, 1) * (U | 1))
        for f, v in ((self.jac, jac), (self.wgt, wgt), (self.res, res), (self.active, act),
                     (self.pair_a, pa.astype(np.int32)), (self.pair_b, pb.astype(np.int32))):
            f.from_numpy(v)

    @ti.kernel
    def run(self):
        if ti.static(self.tile):
            ti_tiled_normal_equations(256, self.tile, self.NCH, n_pairs, U, self.pair_a, self.pair_b, self.active,
                                      self.wgt, self.jac, self.res, self.A_part, self.g_part, self.A, self.g,
                                      R, 0, R, None, R, self.s, self.s, self.s)
        else:
            self._lanes()

    @ti.func
    def _lanes(self):
        L = ti.static(self.L)
        ti_lane_partial_sums(n_pairs, U, L, self.pair_a, self.pair_b, self.active, self.wgt, self.jac, self.res,
                             self.A_part, self.g_part, R, 0, R, None, R)
        for p in range(n_pairs):
            acc = ti.cast(0.0, ti.f64)
            for lane in range(L):
                acc += self.A_part[p * L + lane]
            self.A[self.pair_a[p], self.pair_b[p]] = acc
            self.A[self.pair_b[p], self.pair_a[p]] = acc
        for a in range(U):
            acc = ti.cast(0.0, ti.f64)
            for lane in range(L):
                acc += self.g_part[a * L + lane]
            self.g[a] = acc


print(f"normal equations, U = {U} ({int(act.sum())} free), {R} rows, {REPEAT} evaluations per variant")
print("| variant | µs per evaluation | relative error A | relative error g |\n|---|---:|---:|---:|")
for lanes, tile in ((64, 0), (128, 0), (1, 16), (1, 32), (1, 64)):
    name = f"tiles of {tile} rows, 256 threads" if tile else f"{lanes} lanes per entry"
    try:
        rig = Rig(lanes, tile)
        rig.run()
        ti.sync()
        ti.profiler.clear_kernel_profiler_info()
        for _ in range(REPEAT):
            rig.run()
        ti.sync()
        t = ti.profiler.get_kernel_profiler_total_time()
        eA = float(np.abs(rig.A.to_numpy() - A_ref).max() / np.abs(A_ref).max())
        eg = float(np.abs(rig.g.to_numpy() - g_ref).max() / np.abs(g_ref).max())
        print(f"| {name} | {1e6 * t / REPEAT:.1f} | {eA:.1e} | {eg:.1e} |", flush=True)
    except Exception as exc:
        print(f"| {name} | failed: {type(exc).__name__}: {str(exc)[:200]} | | |", flush=True)
