"""Micro-benchmark: one PCG solve on a node-graph-shaped block system, launch per task against
the whole solve in one thread block.

A seeded SPD system of ``--rows`` 6×6 block rows shaped like the warp solver's JᵀJ (each node
coupled to ``--neighbours`` nearby nodes by ARAP-like edge terms, plus a data block on its
diagonal) is solved cold with ``--iterations`` PCG iterations and tolerance 0 (all iterations
run), by

- ``cg2``: ``PCGSolver``'s two-task iteration, one launch per iteration plus set-up and finish
  (what ``PCGSolver.solve`` does; the warp solver compiles the iterations into its set-up
  launch on CUDA instead);
- ``block B``: ``PCGSolver._func_block_solve`` with B threads (one launch, one task).

Each row: ms per solve, as the median over rounds of ``--repeats`` back-to-back solves (launches
only, one sync at the end of a round: host and device time together, as inside a frame), and
the largest difference of the solution from the cg2 one relative to its largest entry.

Usage: ``python benchmarks/micro_pcg.py --arch cuda [--rows 900] [--threads 128,256,512,1024]``
"""

import argparse
import statistics
import sys
import time

import numpy as np


def graph_system(rows: int, neighbours: int, seed: int) -> dict:
    """rows, cols, blocks (upper triangle and diagonal, duplicates to be summed) of an SPD
    block system: for each node k, edges to k+1 … k+neighbours//2 (a banded node graph, about
    ``neighbours`` couplings a node) with random 3×6 Jacobians, and a 6×6 data Jacobian."""
    rng = np.random.default_rng(seed)
    R, C, Bl = [], [], []
    for i in range(rows):
        Jd = rng.normal(size=(6, 6)) * 0.3
        R.append(i), C.append(i), Bl.append(Jd.T @ Jd + 1e-3 * np.eye(6))
        for d in range(1, neighbours // 2 + 1):
            j = i + d
            if j >= rows:
                break
            Ji = rng.normal(size=(3, 6))
            Jj = rng.normal(size=(3, 6))
            R.append(i), C.append(i), Bl.append(Ji.T @ Ji)
            R.append(j), C.append(j), Bl.append(Jj.T @ Jj)
            R.append(i), C.append(j), Bl.append(Ji.T @ Jj)
    return {"n_rows": rows, "rows": np.array(R, np.int32), "cols": np.array(C, np.int32),
            "blocks": np.array(Bl, np.float32)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", choices=["cuda", "cpu"], default="cuda")
    ap.add_argument("--rows", type=int, default=900)
    ap.add_argument("--neighbours", type=int, default=16)
    ap.add_argument("--iterations", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--threads", default="128,256,512,1024")
    args = ap.parse_args(argv)

    import taichi as ti

    import tifusion
    from tifusion.solvers.pcg import BlockSparseMatrix, PCGOptions, PCGSolver

    tifusion.init(arch=args.arch)
    sysd = graph_system(args.rows, args.neighbours, 7)
    A = BlockSparseMatrix(args.rows, len(sysd["rows"]), block_size=6, dtype=ti.f32)
    A.from_numpy(sysd)
    solver = PCGSolver(args.rows, PCGOptions(), block_size=6, dtype=ti.f32)
    b = ti.Vector.field(6, ti.f32, shape=args.rows)
    x = ti.Vector.field(6, ti.f32, shape=args.rows)
    b.from_numpy(np.random.default_rng(3).normal(size=(args.rows, 6)).astype(np.float32))
    opts = PCGOptions(max_iterations=args.iterations, tolerance=0.0, regularization=1e-6)
    lam, tol2, n_it = 1e-6, 0.0, args.iterations

    def cg2_launches():
        solver._kernel_begin_cold_cg2(A, b, lam, tol2)
        for m in range(1, n_it + 1):
            solver._kernel_iterate_cg2(A, lam, tol2, m, 1)
        solver._kernel_finish(x, True, n_it, tol2, 1)

    def block_launch(bt):
        def go():
            solver._kernel_block_solve(A, b, lam, tol2, n_it, 1, bt)
            solver._kernel_finish(x, False, n_it, tol2, 1)
        return go

    def timed(fn):
        fn()
        ti.sync()
        per = []
        for _ in range(args.rounds):
            t0 = time.perf_counter()
            for _ in range(args.repeats):
                fn()
            ti.sync()
            per.append(1e3 * (time.perf_counter() - t0) / args.repeats)
        return statistics.median(per)

    solver.solve(A, b, x, options=opts)
    ref = x.to_numpy().astype(np.float64)
    scale = np.abs(ref).max()
    print(f"PCG micro-benchmark, arch {args.arch}, {args.rows} block rows, {A.num_pairs()} block pairs, "
          f"{n_it} iterations, {args.repeats} solves a round × {args.rounds} rounds")
    print("| path | launches a solve | ms a solve | max |Δx| / max |x| |")
    print("|---|---:|---:|---:|")
    t = timed(cg2_launches)
    print(f"| cg2 (launch per iteration) | {n_it + 2} | {t:.3f} | 0 |", flush=True)
    for bt in [int(v) for v in args.threads.split(",") if v]:
        if bt > 1 and args.arch != "cuda":
            continue
        try:
            solver.solve(A, b, x, options=opts, block_threads=bt)
            d = np.abs(x.to_numpy().astype(np.float64) - ref).max() / scale
            t = timed(block_launch(bt))
            print(f"| block {bt} | 2 | {t:.3f} | {d:.1e} |", flush=True)
        except Exception as exc:       # a block size the device cannot run
            print(f"| block {bt} | – | failed: {type(exc).__name__}: {str(exc)[:80]} | – |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
