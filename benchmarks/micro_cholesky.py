"""Device time of the body solvers' damped dense Cholesky solve at the built-in body's size
(U = 106): the one-block solve's global-memory path and its compact shared-memory path, each at
several block sizes, against numpy. Prints µs per solve (kernel profiler) and the relative error.

    python benchmarks/micro_cholesky.py [U]
"""
import sys

import numpy as np
import taichi as ti

ti.init(arch=ti.cuda, kernel_profiler=True, log_level=ti.ERROR, offline_cache=False)

from tifusion.solvers.dense_cholesky import (_block_solve_global, _block_solve_shared,  # noqa: E402
                                             np_masked_cholesky_solve)

U = int(sys.argv[1]) if len(sys.argv) > 1 else 106
REPEAT = 50


@ti.data_oriented
class Rig:
    def __init__(self, path, bd):
        self.path, self.bd = path, bd
        self.A = ti.field(ti.f64, shape=(U, U))
        self.g = ti.field(ti.f64, shape=U)
        self.L = ti.field(ti.f64, shape=(U, U))
        self.delta = ti.field(ti.f64, shape=U)
        self.active = ti.field(ti.i32, shape=U)
        self.ok = ti.field(ti.i32, shape=())
        self.flag = ti.field(ti.i32, shape=())

    @ti.kernel
    def solve(self, lam: ti.f64):
        BD = ti.static(self.bd)
        ti.loop_config(block_dim=BD)
        for t in range(BD):
            ok = 0
            if ti.static(self.path == "shared"):
                ok = _block_solve_shared(t, BD, self.A, self.g, self.active, self.L, self.delta, U, lam,
                                         0.0, 1e-12)
            else:
                ok = _block_solve_global(t, BD, self.A, self.g, self.active, self.L, self.delta, U, lam,
                                         0.0, 1e-12, self.flag)
            if t == 0:
                self.ok[None] = ok


rng = np.random.default_rng(0)
J = rng.normal(size=(3 * U, U))
A = J.T @ J
g = rng.normal(size=U)
# held unknowns: none (a fit stage with β free and nothing locked), and the frame-to-frame
# tracking's 37 of 106 (the locked finger / hip-link / neck joints, β held), spread over the vector
held_track = np.zeros(U, np.int32)
held_track[rng.permutation(U)[: round(U * 37 / 106)]] = 1
patterns = {"all free": np.ones(U, np.int32), "tracking (35 % held)": 1 - held_track}
print(f"dense damped Cholesky solve, U = {U}, {REPEAT} solves per variant (held columns are skipped)")
print("| path | block | unknowns | µs per solve | status | relative error |\n|---|---:|---|---:|---:|---:|")
for path, bd, pname in [(p, b, q) for p in ("global", "shared") for b in (128, 256, 512) for q in patterns]:
    act = patterns[pname]
    ref, _ = np_masked_cholesky_solve(A, g, act, 0.1, 0.0, 1e-12)
    if True:
        try:
            rig = Rig(path, bd)
            rig.A.from_numpy(A)
            rig.g.from_numpy(g)
            rig.active.from_numpy(act)
            rig.solve(0.1)
            ti.sync()
            ti.profiler.clear_kernel_profiler_info()
            for _ in range(REPEAT):
                rig.solve(0.1)
            ti.sync()
            recs = ti.profiler.get_kernel_profiler_total_time()
            d = rig.delta.to_numpy()
            err = float(np.abs(d - ref).max() / np.abs(ref).max())
            print(f"| {path} | {bd} | {pname} | {1e6 * recs / REPEAT:.1f} | {rig.ok[None]} | {err:.2e} |", flush=True)
        except Exception as exc:
            print(f"| {path} | {bd} | {pname} | failed: {type(exc).__name__}: {str(exc)[:200]} | | |", flush=True)
