"""A small dense damped Cholesky solve on the device, for the body solvers' normal equations.

The body fit and the body refinement both solve (A + λ(diag A + floor) + ε) δ = −g over a few
dozen to ~110 unknowns (pose, shape, translation), with some unknowns held (``active`` = 0:
their rows and columns are replaced by the identity, their step is 0). Two versions, both with
no launch per column and no host round trip:

- ``ti_masked_cholesky_solve``: one thread (the CPU backend's; there a serial Cholesky of
  U³/6 ≈ 2·10⁵ multiply-adds takes well under a millisecond);
- ``ti_block_masked_cholesky_solve``: the threads of one CUDA thread block, a right-looking
  Cholesky with a block barrier between the column steps (on a GPU a single thread's chain of
  dependent memory accesses took milliseconds per solve: measured on an H200, 2026-12-19).
"""

import os

import numpy as np
import taichi as ti
from taichi.lang import impl as _ti_impl

#: threads of the block that runs ``ti_block_masked_cholesky_solve``: 512 took 216 µs a solve
#: at the tracking's size (U = 106, 37 held) against 276 µs at 256 and 408 µs at 128 (H200,
#: 2026-12-23, ``benchmarks/micro_cholesky.py``).
SOLVE_BLOCK = 512

#: the most unknowns ``ti_block_masked_cholesky_solve`` solves in shared memory: the compact
#: solve's scratch (``compact_solve_shared_bytes``: the packed lower triangle, two f64 and two
#: i32 vectors) must fit the 48 KiB of static shared memory a CUDA block may have, so U ≤ 107
#: (U = 106, the built-in body's fit, takes 46.8 KiB); larger systems take the global path. A
#: benchmark may lower it (0: always the global path) by the environment variable
#: ``TIFUSION_SHARED_CHOLESKY`` (read at import).
SHARED_LIMIT = 107
SHARED_MAX_UNKNOWNS = min(int(os.environ.get("TIFUSION_SHARED_CHOLESKY", str(SHARED_LIMIT)) or 0), SHARED_LIMIT)


def block_solve_available() -> bool:
    """True where ``ti_block_masked_cholesky_solve`` compiles (the CUDA backend)."""
    return _ti_impl.current_cfg().arch == ti.cuda


_BLOCK_VERIFIED: dict = {}


def block_solve_works(n: int) -> bool:
    """On CUDA, solve two seeded systems of ``n`` unknowns (SPD with held unknowns, and an
    indefinite one) with ``ti_block_masked_cholesky_solve`` and compare with the float64 numpy
    twin; True when both agree (1e-8 relative). The body solvers call it once per size before
    they use the block solve (so before their kernels compile). When the shared-memory path fails
    (a device whose static shared memory is smaller, say) the global path is checked and taken
    (``SHARED_MAX_UNKNOWNS`` set to 0); when that fails too the solvers fall back to the
    one-thread solve — each with a logged warning — so a device or compiler that handles block
    barriers differently costs speed, not correctness. False off CUDA. Cached per size and
    runtime."""
    import logging

    global SHARED_MAX_UNKNOWNS
    key = (int(n), id(_ti_impl.get_runtime().prog))
    if key in _BLOCK_VERIFIED:
        return _BLOCK_VERIFIED[key]
    ok = False
    why = "not on CUDA"
    log = logging.getLogger("tifusion")
    if block_solve_available():
        ok, why = _try_check(int(n))
        if not ok and int(n) <= SHARED_MAX_UNKNOWNS:
            log.warning("the one-block Cholesky solve's shared-memory path failed its check at %d unknowns (%s): "
                        "the global-memory path is used", n, why)
            SHARED_MAX_UNKNOWNS = 0
            ok, why = _try_check(int(n))
    if not ok and block_solve_available():
        log.warning("the one-block Cholesky solve failed its check at %d unknowns (%s): the body solvers use the "
                    "one-thread solve", n, why)
    _BLOCK_VERIFIED[key] = ok
    return ok


def _try_check(n: int) -> tuple:
    try:
        return _check_block_solve(n)
    except Exception as exc:              # a compile or launch failure: fall back
        return False, f"{type(exc).__name__}: {exc}"


def _check_block_solve(n: int) -> tuple:
    A = ti.field(ti.f64, shape=(n, n))
    g = ti.field(ti.f64, shape=n)
    L = ti.field(ti.f64, shape=(n, n))
    delta = ti.field(ti.f64, shape=n)
    active = ti.field(ti.i32, shape=n)
    out = ti.field(ti.i32, shape=())
    flag = ti.field(ti.i32, shape=())

    @ti.kernel
    def run(lam: ti.f64):
        ti.loop_config(block_dim=SOLVE_BLOCK)
        for t in range(SOLVE_BLOCK):
            r = ti_block_masked_cholesky_solve(t, SOLVE_BLOCK, A, g, active, L, delta, n, lam, 1e-4, 1e-12, flag)
            if t == 0:
                out[None] = r

    rng = np.random.default_rng(n)
    J = rng.normal(size=(2 * n, n))
    Am = J.T @ J
    gv = rng.normal(size=n)
    act = (rng.random(n) > 0.2).astype(np.int32)
    A.from_numpy(Am)
    g.from_numpy(gv)
    active.from_numpy(act)
    run(0.1)
    ref, ok_ref = np_masked_cholesky_solve(Am, gv, act, 0.1, 1e-4, 1e-12)
    d = delta.to_numpy()
    err = float(np.abs(d - ref).max() / max(np.abs(ref).max(), 1e-30))
    if out[None] != 1 or ok_ref != 1 or not err <= 1e-8:
        return False, f"SPD system: status {out[None]}, relative error {err:.3g}"
    bad = np.eye(n)
    bad[n // 2, n // 2] = -1.0
    A.from_numpy(bad)
    active.from_numpy(np.ones(n, np.int32))
    run(0.0)
    if out[None] != 0 or np.any(delta.to_numpy() != 0.0):
        return False, "an indefinite system was not refused"
    return True, "agrees with numpy"


@ti.func
def _func_damped_entry(A: ti.template(), active: ti.template(), a, b, lam, floor, eps):
    """Entry (a, b) of the damped, masked system: A + λ(diag A + floor) + ε on the diagonal, a
    held unknown's row and column the identity's."""
    m = A[a, b]
    if active[a] == 0 or active[b] == 0:
        m = 0.0
        if a == b:
            m = 1.0
    elif a == b:
        m = m + lam * (m + floor) + eps
    return m


@ti.func
def ti_masked_cholesky_solve(A: ti.template(), g: ti.template(), active: ti.template(), L: ti.template(),
                             delta: ti.template(), U: ti.template(), lam, floor, eps):
    """δ from (A + λ(diag A + floor) + ε on the diagonal) δ = −g, serially (call it from one thread).

    ``A`` (U, U), ``g`` (U,), ``L`` (U, U) scratch and ``delta`` (U,) are f64 fields; ``active``
    (U,) i32: 0 holds that unknown (identity row and column, δ = 0). Returns 1, or 0 when a pivot
    is not positive (or NaN): δ is then 0.
    """
    for a in range(U):
        for b in range(U):
            L[a, b] = _func_damped_entry(A, active, a, b, lam, floor, eps)
    ok = 1
    for j in range(U):
        if ok == 1:
            s = L[j, j]
            for k in range(j):
                s -= L[j, k] * L[j, k]
            if s <= 1e-30 or s != s:
                ok = 0
            else:
                d = ti.sqrt(s)
                L[j, j] = d
                for i in range(j + 1, U):
                    t = L[i, j]
                    for k in range(j):
                        t -= L[i, k] * L[j, k]
                    L[i, j] = t / d
    if ok == 1:
        for i in range(U):       # forward: L y = −g
            t = -g[i]
            if active[i] == 0:
                t = 0.0
            for k in range(i):
                t -= L[i, k] * delta[k]
            delta[i] = t / L[i, i]
        for ii in range(U):      # backward: Lᵀ δ = y
            i = U - 1 - ii
            t = delta[i]
            for k in range(i + 1, U):
                t -= L[k, i] * delta[k]
            delta[i] = t / L[i, i]
    else:
        for i in range(U):
            delta[i] = 0.0
    return ok


@ti.func
def _block_sync():
    ti.simt.block.sync()


@ti.func
def ti_block_masked_cholesky_solve(t, BD: ti.template(), A: ti.template(), g: ti.template(),
                                   active: ti.template(), L: ti.template(), delta: ti.template(),
                                   U: ti.template(), lam, floor, eps, flag: ti.template()):
    """``ti_masked_cholesky_solve`` by the ``BD`` threads of one CUDA thread block (CUDA only).

    Call it from every thread ``t`` = 0..BD−1 of a ``for t in range(BD)`` loop placed under
    ``ti.loop_config(block_dim=BD)`` (one block): all threads reach the same barriers. ``flag`` is
    a 0-D i32 field (the pivots' verdict, shared by the block). Same fields, same system, same
    result and return value as the serial version (to float64 rounding: the order of the
    subtractions differs); ``L``'s lower triangle holds the factor when the return value is 1.

    Up to ``SHARED_MAX_UNKNOWNS`` unknowns the system is gathered to its active unknowns in the
    block's shared memory and solved there (``ti_compact_ldl_solve``, one barrier a column) and
    only the result goes to ``L`` and ``delta``; larger systems work in ``L`` itself (global
    memory, ~4U barrier steps).
    """
    ok = 0
    if ti.static(U <= SHARED_MAX_UNKNOWNS):
        ok = _block_solve_shared(t, BD, A, g, active, L, delta, U, lam, floor, eps)
        if t == 0:
            flag[None] = ok
    else:
        ok = _block_solve_global(t, BD, A, g, active, L, delta, U, lam, floor, eps, flag)
    return ok


@ti.func
def _tri(i, c):
    """Index of (i, c), c ≤ i, in a row-major packed lower triangle."""
    return i * (i + 1) // 2 + c


@ti.func
def _tri_row(q):
    """The row r of packed index q (r(r+1)/2 ≤ q < (r+1)(r+2)/2): a float32 root, corrected."""
    r = ti.cast((ti.sqrt(8.0 * ti.cast(q, ti.f32) + 1.0) - 1.0) * 0.5, ti.i32)
    if (r + 1) * (r + 2) // 2 <= q:
        r += 1
    if r * (r + 1) // 2 > q:
        r -= 1
    return r


@ti.func
def _sync(BD: ti.template()):
    if ti.static(BD > 1):
        _block_sync()


def compact_solve_sizes(U: int) -> tuple:
    """(f64 entries of the packed triangle S, of each f64 vector, of each i32 vector) that
    ``ti_compact_ldl_solve`` needs as scratch at U unknowns."""
    return U * (U + 1) // 2, U, U


def compact_solve_shared_bytes(U: int) -> int:
    """Bytes of block shared memory the compact solve takes at U unknowns (S, B, X f64; P, Q i32)."""
    ns, nv, ni = compact_solve_sizes(U)
    return 8 * (ns + 2 * nv) + 4 * 2 * ni


@ti.func
def ti_compact_ldl_solve(t, BD: ti.template(), S: ti.template(), B: ti.template(), X: ti.template(),
                         P: ti.template(), Q: ti.template(), A: ti.template(), g: ti.template(),
                         active: ti.template(), L: ti.template(), delta: ti.template(), U: ti.template(),
                         lam, floor, eps):
    """``ti_masked_cholesky_solve`` by the BD threads of one block on the active unknowns only,
    with one barrier a column step, in the scratch ``S`` (U(U+1)/2 f64: the packed lower
    triangle of the compacted damped system), ``B``, ``X`` (U f64: right-hand side, step) and
    ``P``, ``Q`` (U i32: each unknown's compact position, −1 held; the unknown at each position).
    ``ti_block_masked_cholesky_solve`` runs it in the block's shared memory; with BD = 1 it runs
    in one thread on any backend (on scratch fields), which is how the CPU tests check it.

    The n active unknowns are gathered first (the held ones' identity rows cost nothing), then a
    right-looking LDLᵀ elimination: step j subtracts S_ij S_cj / s_j from every trailing entry
    (j < c ≤ i < n) and S_ij B_j / s_j from B_i, the threads laid out as TY rows × TX columns of
    the trailing triangle (a warp writes consecutive entries of one row; no index division). The
    column below each pivot is left unscaled (D Lᵀ's row), so B ends as L⁻¹(−g) scaled by D and
    the backward solve is δ_k = (B_k − Σ_{i>k} S_ik δ_i) / s_k, n more barrier steps. Returns 1,
    or 0 when a pivot is not positive (or NaN): δ is then 0 and ``L`` is not written; else ``L``
    (U, U) holds the Cholesky factor in its lower triangle (held unknowns: identity rows), as the
    other paths leave it.
    """
    TX = ti.static(min(32, BD))
    TY = ti.static(max(BD // TX, 1))
    tx = t % TX
    ty = t // TX
    # 1. the active unknowns' compact positions (each thread sums the flags before its unknowns)
    a0 = t
    while a0 < U:
        X[a0] = ti.cast(active[a0] != 0, ti.f64)
        a0 += BD
    _sync(BD)
    n = 0
    for k in range(U):
        n += ti.cast(X[k], ti.i32)
    a1 = t
    while a1 < U:
        pos = -1
        if X[a1] != 0.0:
            pos = 0
            for k in range(a1):
                pos += ti.cast(X[k], ti.i32)
            Q[pos] = a1
        P[a1] = pos
        a1 += BD
    _sync(BD)
    # 2. the damped compact system (lower triangle) and the right-hand side
    i0 = ty
    while i0 < n:
        base = i0 * (i0 + 1) // 2
        ai = Q[i0]
        c0 = tx
        while c0 <= i0:
            m = A[ai, Q[c0]]
            if c0 == i0:
                m = m + lam * (m + floor) + eps
            S[base + c0] = m
            c0 += TX
        i0 += TY
    b0 = t
    while b0 < n:
        B[b0] = -g[Q[b0]]
        b0 += BD
    _sync(BD)
    # 3. elimination, one barrier a column
    ok = 1
    for j in range(n):
        s = S[j * (j + 1) // 2 + j]
        if s <= 1e-30 or s != s:
            ok = 0
        if ok == 1:
            inv_s = 1.0 / s
            bj = B[j]
            i = j + 1 + ty
            while i < n:
                base = i * (i + 1) // 2
                lij = S[base + j] * inv_s
                c = j + 1 + tx
                while c <= i:
                    S[base + c] = S[base + c] - lij * S[c * (c + 1) // 2 + j]
                    c += TX
                if tx == 0:
                    B[i] = B[i] - lij * bj
                i += TY
        _sync(BD)
    # 4. backward: δ_k = (B_k − Σ_{i>k} S_ik δ_i) / s_k, column-oriented
    for kk in range(n):
        k = n - 1 - kk
        if ok == 1:
            xk = B[k] / S[k * (k + 1) // 2 + k]
            if t == 0:
                X[k] = xk
            base = k * (k + 1) // 2
            i = t
            while i < k:
                B[i] = B[i] - S[base + i] * xk
                i += BD
        _sync(BD)
    # 5. the step and the factor back at the unknowns' own indices
    a2 = t
    while a2 < U:
        v = ti.cast(0.0, ti.f64)
        p = P[a2]
        if ok == 1 and p >= 0:
            v = X[p]
        delta[a2] = v
        a2 += BD
    if ok == 1:
        e = t
        while e < U * U:
            a = e // U
            b = e - a * U
            if b <= a:
                pa = P[a]
                pb = P[b]
                v = ti.cast(0.0, ti.f64)
                if pa >= 0 and pb >= 0:
                    v = S[pa * (pa + 1) // 2 + pb] / ti.sqrt(S[pb * (pb + 1) // 2 + pb])
                elif a == b:
                    v = 1.0
                L[a, b] = v
            e += BD
    return ok


@ti.func
def _block_solve_shared(t, BD: ti.template(), A: ti.template(), g: ti.template(), active: ti.template(),
                        L: ti.template(), delta: ti.template(), U: ti.template(), lam, floor, eps):
    """``ti_compact_ldl_solve`` in the block's shared memory."""
    S = ti.simt.block.SharedArray((U * (U + 1) // 2,), ti.f64)
    B = ti.simt.block.SharedArray((U,), ti.f64)
    X = ti.simt.block.SharedArray((U,), ti.f64)
    P = ti.simt.block.SharedArray((U,), ti.i32)
    Q = ti.simt.block.SharedArray((U,), ti.i32)
    return ti_compact_ldl_solve(t, BD, S, B, X, P, Q, A, g, active, L, delta, U, lam, floor, eps)


@ti.func
def _block_solve_global(t, BD: ti.template(), A: ti.template(), g: ti.template(), active: ti.template(),
                        L: ti.template(), delta: ti.template(), U: ti.template(), lam, floor, eps,
                        flag: ti.template()):
    """The global-memory path of ``ti_block_masked_cholesky_solve`` (any U); with BD = 1 it runs
    in one thread on any backend (the CPU tests check it so)."""
    i0 = t
    while i0 < U * U:
        a = i0 // U
        b = i0 % U
        L[a, b] = _func_damped_entry(A, active, a, b, lam, floor, eps)
        i0 += BD
    i1 = t
    while i1 < U:
        r = -g[i1]
        if active[i1] == 0:
            r = 0.0
        delta[i1] = r
        i1 += BD
    if t == 0:
        flag[None] = 1
    _sync(BD)
    for j in range(U):
        # a held unknown's column is the identity's (pivot 1, zeros below, right-hand side 0):
        # its steps change nothing and are skipped (every thread alike)
        if active[j] != 0:
            if t == 0 and flag[None] == 1:
                s = L[j, j]
                if s <= 1e-30 or s != s:
                    flag[None] = 0
                else:
                    L[j, j] = ti.sqrt(s)
            _sync(BD)
            if flag[None] == 1:
                d = L[j, j]
                i = j + 1 + t
                while i < U:
                    L[i, j] = L[i, j] / d
                    i += BD
            _sync(BD)
            if flag[None] == 1:
                n = U - j - 1
                q = t
                while q < n * n:
                    i = j + 1 + q // n
                    c = j + 1 + q % n
                    if c <= i:
                        L[i, c] = L[i, c] - L[i, j] * L[c, j]
                    q += BD
            _sync(BD)
    ok = flag[None]
    if ok == 1:
        for k in range(U):          # forward: L y = −g (column by column)
            if active[k] != 0:
                if t == 0:
                    delta[k] = delta[k] / L[k, k]
                _sync(BD)
                yk = delta[k]
                i = k + 1 + t
                while i < U:
                    delta[i] = delta[i] - L[i, k] * yk
                    i += BD
                _sync(BD)
        for kk in range(U):         # backward: Lᵀ δ = y
            k = U - 1 - kk
            if active[k] != 0:
                if t == 0:
                    delta[k] = delta[k] / L[k, k]
                _sync(BD)
                xk = delta[k]
                i = t
                while i < k:
                    delta[i] = delta[i] - L[k, i] * xk
                    i += BD
                _sync(BD)
    else:
        i2 = t
        while i2 < U:
            delta[i2] = 0.0
            i2 += BD
    return ok


def _given(x) -> bool:
    return x is not None


@ti.func
def ti_lane_partial_sums(n_pairs: ti.template(), U: ti.template(), L: ti.template(), pair_a: ti.template(),
                         pair_b: ti.template(), active: ti.template(), wgt: ti.template(), jac: ti.template(),
                         res: ti.template(), A_part: ti.template(), g_part: ti.template(), n_first, gap, n_live,
                         buf: ti.template(), R: ti.template()):
    """Per-lane partial sums of the normal equations, float64: ``A_part[p·L + lane]`` = Σ ω J_a J_b
    over the rows of that lane for the upper-triangle pair p = (pair_a[p], pair_b[p]), and
    ``g_part[a·L + lane]`` = Σ ω J_a r; the live rows are k = 0..n_live−1, row k itself below
    ``n_first`` and row k + ``gap`` from there on (the fit's point rows, then its other rows).
    ``jac`` (nU, R) unknown-major, ``wgt`` and ``res`` (nR,): buffer b = ``buf[None]`` (a 0-D i32
    field, or None for one buffer) at rows b·U.. of ``jac`` and entries b·R.. of ``wgt``, ``res``;
    held unknowns (``active`` 0) sum 0. A lane takes every L-th live row, so the threads of a
    warp read consecutive rows. Two top-level loops: call it from a kernel's top level."""
    steps = (n_live + L - 1) // L
    for t in range(n_pairs * L):
        ro = 0
        if ti.static(_given(buf)):
            ro = buf[None]
        jo = ro * U
        ro = ro * R
        p = t // L
        lane = t % L
        a = pair_a[p]
        b = pair_b[p]
        acc = ti.cast(0.0, ti.f64)
        if active[a] != 0 and active[b] != 0:
            for s in range(steps):
                k = lane + s * L
                if k < n_live:
                    r = k
                    if k >= n_first:
                        r = k + gap
                    w = wgt[ro + r]
                    if w != 0.0:
                        acc += ti.cast(w * jac[jo + a, r] * jac[jo + b, r], ti.f64)
        A_part[t] = acc
    for t in range(U * L):
        ro = 0
        if ti.static(_given(buf)):
            ro = buf[None]
        jo = ro * U
        ro = ro * R
        a = t // L
        lane = t % L
        acc = ti.cast(0.0, ti.f64)
        if active[a] != 0:
            for s in range(steps):
                k = lane + s * L
                if k < n_live:
                    r = k
                    if k >= n_first:
                        r = k + gap
                    w = wgt[ro + r]
                    if w != 0.0:
                        acc += ti.cast(w * jac[jo + a, r] * res[ro + r], ti.f64)
        g_part[t] = acc


def tiled_partials(R: int, chunk: int) -> int:
    """Row chunks (thread blocks) of ``ti_tiled_normal_equations`` over at most R live rows."""
    return (int(R) + int(chunk) - 1) // int(chunk)


@ti.func
def _func_tile(t, BD: ti.template(), CH: ti.template(), U: ti.template(), n_pairs: ti.template(),
               pair_a: ti.template(), pair_b: ti.template(), active: ti.template(), wgt: ti.template(),
               jac: ti.template(), res: ti.template(), A_part: ti.template(), g_part: ti.template(),
               n_first, gap, n_live, ro, jo, Js: ti.template(), ws: ti.template(), rs: ti.template()):
    """One row chunk's partial sums by the BD threads of a block (see ``ti_tiled_normal_equations``)."""
    U1 = ti.static(U | 1)                      # odd row stride: a warp's stores hit distinct banks
    c = t // BD
    tt = t % BD
    first = c * CH
    if first < n_live:                         # the same for every thread of the block
        e = tt
        while e < CH * U:                      # consecutive threads read consecutive rows
            q = e // CH
            k = e - q * CH
            kk = first + k
            v = 0.0
            if kk < n_live:
                r = kk
                if kk >= n_first:
                    r = kk + gap
                v = jac[jo + q, r]
            Js[k * U1 + q] = v
            e += BD
        k2 = tt
        while k2 < CH:
            kk = first + k2
            w = 0.0
            rv = 0.0
            if kk < n_live:
                r = kk
                if kk >= n_first:
                    r = kk + gap
                w = wgt[ro + r]
                rv = res[ro + r]
            ws[k2] = w
            rs[k2] = rv
            k2 += BD
        _sync(BD)
        p = tt
        while p < n_pairs:
            a = pair_a[p]
            b = pair_b[p]
            acc = ti.cast(0.0, ti.f64)
            if active[a] != 0 and active[b] != 0:
                for k in range(CH):
                    acc += ti.cast(ws[k] * Js[k * U1 + a] * Js[k * U1 + b], ti.f64)
            A_part[c * n_pairs + p] = acc
            p += BD
        a2 = tt
        while a2 < U:
            acc = ti.cast(0.0, ti.f64)
            if active[a2] != 0:
                for k in range(CH):
                    acc += ti.cast(ws[k] * Js[k * U1 + a2] * rs[k], ti.f64)
            g_part[c * U + a2] = acc
            a2 += BD
        _sync(BD)


@ti.func
def ti_tiled_normal_equations(BD: ti.template(), CH: ti.template(), NCH: ti.template(), n_pairs: ti.template(),
                              U: ti.template(), pair_a: ti.template(), pair_b: ti.template(),
                              active: ti.template(), wgt: ti.template(), jac: ti.template(), res: ti.template(),
                              A_part: ti.template(), g_part: ti.template(), A: ti.template(), g: ti.template(),
                              n_first, gap, n_live, buf: ti.template(), R: ti.template(),
                              Js_f: ti.template(), ws_f: ti.template(), rs_f: ti.template()):
    """The normal equations A = JᵀWJ (U, U), g = JᵀWr (U,) in float64 by row tiles: a block of BD
    threads copies CH live rows of the Jacobian (all U unknowns), their weights and residuals
    into shared memory once, then each thread sums its entries over the tile, so each Jacobian
    value is read from global memory once instead of once per entry it is in (``A_part``
    (NCH · n_pairs,), ``g_part`` (NCH · U,) f64 hold a tile's sums); a second pass adds the
    tiles. Rows, buffers and held unknowns as in ``ti_lane_partial_sums``; NCH ≥
    ``tiled_partials(n_live, CH)``. With BD = 1 the tiles run one after another in the scratch
    fields ``Js_f`` (CH · (U | 1),), ``ws_f``, ``rs_f`` (CH,) f32 on any backend (the CPU tests
    check it so); with BD > 1 (CUDA) in each block's shared memory. Two top-level loops."""
    U1 = ti.static(U | 1)
    if ti.static(BD > 1):
        ti.loop_config(block_dim=BD)
    else:
        ti.loop_config(serialize=True)
    for t in range(NCH * BD):
        ro = 0
        if ti.static(_given(buf)):
            ro = buf[None]
        jo = ro * U
        ro = ro * R
        if ti.static(BD > 1):
            Js = ti.simt.block.SharedArray((CH * U1,), ti.f32)
            ws = ti.simt.block.SharedArray((CH,), ti.f32)
            rs = ti.simt.block.SharedArray((CH,), ti.f32)
            _func_tile(t, BD, CH, U, n_pairs, pair_a, pair_b, active, wgt, jac, res, A_part, g_part,
                       n_first, gap, n_live, ro, jo, Js, ws, rs)
        else:
            _func_tile(t, BD, CH, U, n_pairs, pair_a, pair_b, active, wgt, jac, res, A_part, g_part,
                       n_first, gap, n_live, ro, jo, Js_f, ws_f, rs_f)
    n_tiles = (n_live + CH - 1) // CH
    for p in range(n_pairs + U):
        if p < n_pairs:
            acc = ti.cast(0.0, ti.f64)
            for c in range(n_tiles):
                acc += A_part[c * n_pairs + p]
            A[pair_a[p], pair_b[p]] = acc
            A[pair_b[p], pair_a[p]] = acc
        else:
            a = p - n_pairs
            acc = ti.cast(0.0, ti.f64)
            for c in range(n_tiles):
                acc += g_part[c * U + a]
            g[a] = acc


_TILED_VERIFIED: dict = {}


def tiled_normal_equations_works(U: int, BD: int, CH: int) -> bool:
    """On CUDA, form the normal equations of a seeded system (U unknowns, some held, 3.5 tiles of
    CH rows, a gap in the rows) with ``ti_tiled_normal_equations`` by BD-thread blocks and compare
    them with float64 numpy (1e-5 relative): the body fit calls it once before it uses the tiled
    sums and falls back to the lane sums (with a logged warning) when it fails. True off CUDA
    (there the tiles run in one thread, as the tests check). Cached per size and runtime."""
    import logging

    key = (int(U), int(BD), int(CH), id(_ti_impl.get_runtime().prog))
    if key in _TILED_VERIFIED:
        return _TILED_VERIFIED[key]
    ok, why = True, "not on CUDA"
    if block_solve_available():
        try:
            ok, why = _check_tiled(int(U), int(BD), int(CH))
        except Exception as exc:          # a compile or launch failure: fall back
            ok, why = False, f"{type(exc).__name__}: {exc}"
        if not ok:
            logging.getLogger("tifusion").warning("the tiled normal equations failed their check at %d unknowns "
                                                  "(%s): the body fit uses the lane sums", U, why)
    _TILED_VERIFIED[key] = ok
    return ok


def _check_tiled(U: int, BD: int, CH: int) -> tuple:
    n_first, gap = 2 * CH - 3, 5
    n_live = 3 * CH + CH // 2
    R = n_live + gap
    NCH = tiled_partials(n_live, CH)
    pa, pb = np.triu_indices(U)
    n_pairs = int(pa.size)
    f = {name: ti.field(dt, shape=n) for name, dt, n in (
        ("wgt", ti.f32, R), ("res", ti.f32, R), ("active", ti.i32, U), ("pair_a", ti.i32, n_pairs),
        ("pair_b", ti.i32, n_pairs), ("A_part", ti.f64, NCH * n_pairs), ("g_part", ti.f64, NCH * U),
        ("g", ti.f64, U), ("s", ti.f32, CH * (U | 1)), ("sw", ti.f32, CH), ("sr", ti.f32, CH))}
    jac = ti.field(ti.f32, shape=(U, R))
    A = ti.field(ti.f64, shape=(U, U))

    @ti.kernel
    def run():
        ti_tiled_normal_equations(BD, CH, NCH, n_pairs, U, f["pair_a"], f["pair_b"], f["active"], f["wgt"], jac,
                                  f["res"], f["A_part"], f["g_part"], A, f["g"], n_first, gap, n_live, None, R,
                                  f["s"], f["sw"], f["sr"])

    rng = np.random.default_rng(U)
    J = rng.normal(size=(U, R)).astype(np.float32)
    w = rng.uniform(0.0, 1.0, R).astype(np.float32)
    r = rng.normal(size=R).astype(np.float32)
    act = (rng.random(U) > 0.3).astype(np.int32)
    for name, v in (("wgt", w), ("res", r), ("active", act), ("pair_a", pa.astype(np.int32)),
                    ("pair_b", pb.astype(np.int32))):
        f[name].from_numpy(v)
    jac.from_numpy(J)
    run()
    live = np.r_[np.arange(n_first), np.arange(n_first + gap, n_live + gap)]
    J64 = J[:, live].astype(np.float64) * act[:, None]
    w64 = w[live].astype(np.float64)
    A_ref = (J64 * w64) @ J64.T
    g_ref = (J64 * w64) @ r[live].astype(np.float64)
    eA = float(np.abs(A.to_numpy() - A_ref).max() / np.abs(A_ref).max())
    eg = float(np.abs(f["g"].to_numpy() - g_ref).max() / np.abs(g_ref).max())
    if not (eA <= 1e-5 and eg <= 1e-5):
        return False, f"relative error A {eA:.3g}, g {eg:.3g}"
    return True, "agrees with numpy"


def np_masked_cholesky_solve(A, g, active, lam, floor, eps):
    """Twin of ``ti_masked_cholesky_solve`` (float64 numpy): (δ (U,), ok)."""
    A = np.asarray(A, np.float64)
    g = np.asarray(g, np.float64)
    act = np.asarray(active) != 0
    M = A + np.diag(lam * (np.diag(A) + floor) + eps)
    M[~act, :] = 0.0
    M[:, ~act] = 0.0
    M[~act, ~act] = 1.0
    rhs = np.where(act, -g, 0.0)
    try:
        np.linalg.cholesky(M)
    except np.linalg.LinAlgError:
        return np.zeros_like(g), 0
    return np.linalg.solve(M, rhs), 1
