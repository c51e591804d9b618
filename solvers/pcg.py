"""Preconditioned conjugate gradients for block-sparse SPD systems, as Taichi kernels.

The Gauss–Newton steps of the warp field solve ``(JᵀJ + λI) Δ = −Jᵀf`` where Δ stacks one
B-vector per block row (B = 6: a twist per deformation-graph node; a padded dense block for the
body pose). This module holds the two pieces:

``BlockSparseMatrix``
    a symmetric matrix of B×B blocks, its upper triangle and diagonal stored as a list of
    (row, col, block) pairs, assembled from any kernel through ``add_block(i, j, M)``.
``PCGSolver``
    conjugate gradients with a block-Jacobi preconditioner on any *linear operator*: the
    assembled matrix, or a matrix-free ``JᵀJ`` that implements the protocol below.

Linear-operator protocol (duck-typed, what ``PCGSolver.solve`` calls)::

    block_size: int           B, a Python int
    n_rows: ti.field          0-D i32, the live block rows n (read on the device only)
    apply(x, y, active)       launch kernels computing y[i] = Σ_j A_ij x[j] for i < n whenever
                              active[None] != 0 (0-D i32 field; when 0 the operator may skip all
                              work and leave y as it is). x, y: (capacity,) B-vector fields.
    diagonal_blocks(out)      launch kernels writing A_ii into out[i] (B×B matrix field), i < n.

Rows at or beyond ``y.shape[0]`` / ``out.shape[0]`` must be skipped (the solver's capacity may be
smaller than a wrong ``n``; the solver then reports the overflow instead of corrupting memory).
An operator may also provide the two as device functions, ``apply_func(x, y, active)`` and
``diagonal_blocks_func(out)``, made of top-level loops only; the solver then inlines them into its
own kernels and a PCG iteration is one kernel launch instead of two. ``BlockSparseMatrix`` does.

Launches of one ``solve`` (each Python-side kernel call costs ~27 µs on a GPU; the loops inside a
kernel run back to back on the device, without Python in between):

- fused operator (``BlockSparseMatrix``): 1 set-up + 1 per iteration + 1 finish;
  ``BlockSparseMatrix`` also offers ``accumulate_apply_dot_func`` (the product and pᵀAp in one
  pass over its blocks), with which an iteration is four device tasks inside its launch
  instead of seven (``PCGSolver._func_iteration_lean``, used on warm starts), and on a cold
  start two (``PCGSolver._func_iteration_cg2``: CG in the Chronopoulos–Gear arrangement, one
  reduction phase per iteration, the same iterates in exact arithmetic): on a GPU each task of
  a kernel is a device-side launch of its own, and at a few hundred rows their fixed cost is
  the iteration's;
- operator with ``apply`` / ``diagonal_blocks`` only: 3 set-up (4 on a warm start: ``apply`` of
  x0) + 2 per iteration (``apply``, then the update kernel) + 1 finish;
- ``block_threads`` > 0 (``BlockSparseMatrix``, cold start): the whole solve in one launch of
  one device task, by the threads of one thread block (``_func_block_solve``: barriers and
  shared-memory reductions instead of a task per phase; CUDA for more than one thread). It
  compiles much faster than unrolled iterations, but one multiprocessor is latency-bound on the
  product's gathers and atomics: on an H200 at ~900 block rows it took ~70 µs an iteration at
  256 threads, slower than the two-task iterations unrolled into one launch
  (``benchmarks/micro_pcg.py``, BENCHMARKS.md);
- then one host read of a 4-entry result field (itself a copy launch).

No host read happens between the set-up and the finish: the iteration loop in ``solve`` only
launches kernels, convergence lives in a device flag (once it drops, every later iteration's
loops run over zero rows), and ``iterations`` / ``residual`` come back in one read at the end.
"""


import dataclasses
import math

import numpy as np
import taichi as ti
from tifusion.fields.oriented import data_oriented
from taichi.lang import impl as _ti_impl

# Cholesky pivots of a diagonal block at or below PIVOT_REL · max_k |D_kk| count as singular: the
# block is then factored again with DAMPING_REL · max_k |D_kk| added to its diagonal. For a
# positive semi-definite block every pivot of D + μI is ≥ μ, so the damped factorisation passes;
# 10× the threshold leaves room for float32 rounding (≈ 6 · 6e-8 relative on a 6×6). Any SPD
# preconditioner keeps PCG exact, so damping costs iterations at most, never accuracy.
PIVOT_REL = 1e-6
DAMPING_REL = 1e-5

# Spin bound (loop trips) of add_block while another thread publishes a block pair it has just
# claimed: the owner runs straight-line code, so this never triggers on a working device; it
# turns a scheduler that never runs the owner into counted dropped additions instead of a hang.
MAX_SPINS = 1 << 22

# Largest block-row capacity: pair keys i · capacity_rows + j must fit in i32.
MAX_CAPACITY_ROWS = 46340

_EMPTY = -1
_STATUS_ROWS_EXCEEDED = 1     # the operator's n exceeds the solver's (or b's / x's) capacity
_STATUS_BREAKDOWN = 2         # pᵀ(A + λI)p ≤ 0 with a non-zero residual: A is not SPD on p

# Block pairs per thread in the product-and-dot pass (accumulate_apply_dot_func).
_DOT_CHUNK = 16

# Slots of PCGSolver.scalars, a (2, _N_SLOTS) table indexed by the parity of the iteration (the
# lean iteration keeps this iteration's and the next one's reduction targets apart, so no loop
# ever reads a scalar that another loop of the same iteration is still summing).
_S_PAP = 0      # pᵀ A p (without λ)
_S_PP = 1       # pᵀ p of the iteration's direction
_S_RZ = 2       # rᵀ z at the start of the iteration
_S_RZN = 3      # rᵀ z after the update
_S_RR = 4       # rᵀ r after the update
_N_SLOTS = 5

# Slots of PCGSolver.cg2, a (3, _C_SLOTS) table indexed by iteration number mod 3 (the two-task
# iteration, ``_func_iteration_cg2``): row j holds what iteration j produced.
_C_G = 0        # γ_j = r_jᵀ u_j  (u = M⁻¹r)
_C_RR = 1       # r_jᵀ r_j
_C_UU = 2       # u_jᵀ u_j
_C_DA = 3       # u_jᵀ A u_j (summed by the next iteration's product pass)
_C_ALPHA = 4    # α_j (written by iteration j + 1)
_C_ALIVE = 5    # 1 when iteration j was allowed to run (not stopped before it)
_C_BROKE = 6    # 1 when iteration j met a non-positive curvature and did not update
_C_SLOTS = 7


def _require_taichi() -> None:
    if _ti_impl.get_runtime().prog is None:
        raise RuntimeError("tifusion.init(arch=...) must be called before building fields")


def _check_dtype(dtype):
    if dtype not in (ti.f32, ti.f64):
        raise ValueError(f"dtype must be ti.f32 or ti.f64, not {dtype}")


def _next_pow2(n: int) -> int:
    return 1 << max(int(n) - 1, 1).bit_length()


# ---------------------------------------------------------------------------- one-block helpers

#: Threads of the one-block solve on CUDA (``PCGSolver.solve(block_threads=...)``, the warp
#: solver's ``pcg_block``): 512 leaves each thread the registers for a 6×6 block and its vectors.
BLOCK_THREADS = 512


#: Static shared memory a CUDA thread block may take (bytes).
BLOCK_SHARED_LIMIT = 48 * 1024


def block_solve_shared_bytes(threads: int, dtype) -> int:
    """Shared memory of ``_func_block_solve`` at ``threads`` threads: its three reductions take
    three (threads,) arrays each, of the solver's dtype (0 for one thread: no shared memory)."""
    if threads <= 1:
        return 0
    return 9 * int(threads) * (8 if dtype == ti.f64 else 4)


def block_solve_available() -> bool:
    """True where ``PCGSolver._func_block_solve`` runs with more than one thread (CUDA)."""
    return _ti_impl.current_cfg().arch == ti.cuda


@ti.func
def _block_barrier(BD: ti.template()):
    if ti.static(BD > 1):
        ti.simt.block.sync()


@ti.func
def _block_sum3(t, BD: ti.template(), dtype: ti.template(), a, b, c):
    """The block's sums of three per-thread values, as ``dtype`` (a tree in shared memory of its
    own, 3·BD values; BD a power of two), the same in every thread. Its barriers also order every
    global write before the call (the product's atomics) before every read after it; the first
    one keeps a call from overwriting the scratch while the previous call at the same site is
    still being read."""
    ra = ti.cast(a, dtype)
    rb = ti.cast(b, dtype)
    rc = ti.cast(c, dtype)
    if ti.static(BD > 1):
        s0 = ti.simt.block.SharedArray((BD,), dtype)
        s1 = ti.simt.block.SharedArray((BD,), dtype)
        s2 = ti.simt.block.SharedArray((BD,), dtype)
        _block_barrier(BD)
        s0[t] = ra
        s1[t] = rb
        s2[t] = rc
        _block_barrier(BD)
        for lvl in ti.static(range(BD.bit_length() - 2, -1, -1)):
            h = ti.static(1 << lvl)
            if t < h:
                s0[t] = s0[t] + s0[t + h]
                s1[t] = s1[t] + s1[t + h]
                s2[t] = s2[t] + s2[t + h]
            _block_barrier(BD)
        ra = s0[0]
        rb = s1[0]
        rc = s2[0]
    return ra, rb, rc


# ---------------------------------------------------------------------------- block inverse


@ti.func
def _func_cholesky(D, mu, threshold):
    """Lower Cholesky factor L of D + μI (B×B symmetric, lower triangle read) and 1 when every
    pivot exceeds ``threshold``, else 0 (pivots are clamped to the threshold to stay finite).

    Static (unrolled) loops: with runtime loops the blocks are indexed at run time, so CUDA
    keeps them in local memory (576 B a thread for the inverse's four 6×6 blocks), and the
    driver reserves the largest kernel's local memory for every thread the card can hold
    (~100 MB more at 624 B than at 256 B). Unrolled they stay in registers; the inverse compiles
    slower (0.9 s against 0.2 s for a 6×6 float64 inverse on a CPU)."""
    B = ti.static(D.n)
    L = D * 0
    ok = 1
    for c in ti.static(range(B)):
        s = D[c, c] + mu
        for k in ti.static(range(c)):
            s -= L[c, k] * L[c, k]
        if not s > threshold:
            ok = 0
        d = ti.sqrt(ti.max(s, threshold))
        L[c, c] = d
        for r in ti.static(range(c + 1, B)):
            t = D[r, c]
            for k in ti.static(range(c)):
                t -= L[r, k] * L[c, k]
            L[r, c] = t / d
    return L, ok


@ti.func
def _func_cholesky_inverse(L):
    """(L Lᵀ)⁻¹ = L⁻ᵀ L⁻¹ from a lower Cholesky factor L (static loops, see _func_cholesky)."""
    B = ti.static(L.n)
    Li = L * 0
    for c in ti.static(range(B)):
        Li[c, c] = 1.0 / L[c, c]
        for r in ti.static(range(c + 1, B)):
            t = L[r, c] * 0
            for k in ti.static(range(c, r)):
                t -= L[r, k] * Li[k, c]
            Li[r, c] = t / L[r, r]
    inv = L * 0
    for r in ti.static(range(B)):
        for c in ti.static(range(r, B)):
            t = L[0, 0] * 0
            for k in ti.static(range(c, B)):
                t += Li[k, r] * Li[k, c]
            inv[r, c] = t
            inv[c, r] = t
    return inv


@ti.func
def _func_spd_block_inverse(D):
    """(inverse, mode) of a symmetric B×B block; mode 0 plain Cholesky, 1 damped, 2 diagonal, 3 zero."""
    B = ti.static(D.n)
    scale = ti.abs(D[0, 0])
    for k in ti.static(range(1, B)):
        scale = ti.max(scale, ti.abs(D[k, k]))
    inv = D * 0
    mode = 3
    if scale > 0:
        threshold = PIVOT_REL * scale
        mu = scale * 0
        for attempt in ti.static(range(2)):
            if mode == 3:
                L, ok = _func_cholesky(D, mu, threshold)
                if ok == 1:
                    inv = _func_cholesky_inverse(L)
                    mode = attempt
            mu = DAMPING_REL * scale
        if mode == 3:
            # Indefinite block (not a JᵀJ): scalar Jacobi on |D_kk|, zero where D_kk vanishes.
            mode = 2
            for k in ti.static(range(B)):
                d = ti.abs(D[k, k])
                if d > threshold:
                    inv[k, k] = 1.0 / d
    return inv, mode


@ti.func
def ti_spd_block_inverse(D):
    """Inverse of a symmetric positive (semi-)definite B×B block, with a safe fallback.

    Cholesky of D; when a pivot is ≤ PIVOT_REL · max|D_kk| (singular or nearly so), Cholesky of
    D + DAMPING_REL · max|D_kk| · I; when that fails too (D indefinite), the inverse of its
    absolute diagonal (0 where an entry vanishes); an all-zero block gives the zero matrix. The
    result is always finite and symmetric positive semi-definite. Same dtype as D.
    """
    inv, _mode = _func_spd_block_inverse(D)
    return inv


def _np_cholesky(D, mu, threshold):
    B = D.shape[-1]
    L = np.zeros_like(D)
    ok = np.ones(D.shape[:-2], dtype=bool)
    for c in range(B):
        s = D[..., c, c] + mu - np.sum(L[..., c, :c] ** 2, axis=-1)
        ok &= s > threshold
        d = np.sqrt(np.maximum(s, threshold))
        L[..., c, c] = d
        for r in range(c + 1, B):
            L[..., r, c] = (D[..., r, c] - np.sum(L[..., r, :c] * L[..., c, :c], axis=-1)) / d
    return L, ok


def np_spd_block_inverse(D: np.ndarray) -> np.ndarray:
    """Float64 twin of ``ti_spd_block_inverse`` for blocks D (..., B, B)."""
    D = np.asarray(D, dtype=np.float64)
    shape = D.shape
    B = shape[-1]
    D = D.reshape(-1, B, B)
    scale = np.max(np.abs(np.diagonal(D, axis1=-2, axis2=-1)), axis=-1)
    threshold = PIVOT_REL * scale
    inv = np.zeros_like(D)
    done = ~(scale > 0)
    for mu in (np.zeros_like(scale), DAMPING_REL * scale):
        L, ok = _np_cholesky(D, mu, np.where(scale > 0, threshold, 1.0))
        take = ok & ~done
        if np.any(take):
            Li = np.linalg.inv(L[take])
            inv[take] = np.swapaxes(Li, -1, -2) @ Li
        done |= take
    if np.any(~done):
        d = np.abs(np.diagonal(D[~done], axis1=-2, axis2=-1))
        safe = d > threshold[~done][:, None]
        inv[~done] = np.eye(B) * np.where(safe, 1.0 / np.where(safe, d, 1.0), 0.0)[:, None, :]
    return inv.reshape(shape)


def _domain_spd_block(rng, m, scale):
    """Blocks JᵀJ of random 12×6 J: SPD, condition ~30; row 0 the zero block."""
    J = rng.normal(0.0, scale, (m, 12, 6))
    D = np.swapaxes(J, -1, -2) @ J
    D[0] = 0.0
    return [D]


# (name, device function, numpy twin, input sizes, output shape, input scale, input domain), as
# in solvers.dualquat.TWINS (matrix input sizes, optional domain).
TWINS = [
    ("spd_block_inverse", ti_spd_block_inverse, np_spd_block_inverse, ((6, 6),), (6, 6), 1.0,
     _domain_spd_block),
]


# ---------------------------------------------------------------------------- hashing


@ti.func
def _func_hash(key, mask):
    """Slot of a non-negative i32 key in a power-of-two table (``mask`` = size − 1): a 32-bit mix
    so that the keys of consecutive rows, which differ by capacity_rows, spread over the table.
    In i64 with an explicit 32-bit wrap: no product overflows (debug mode checks that)."""
    low32 = (ti.cast(1, ti.i64) << 32) - 1
    h = ti.cast(key, ti.i64)
    h ^= h >> 16
    h = (h * 0x45D9F3B) & low32
    h ^= h >> 16
    h = (h * 0x45D9F3B) & low32
    h ^= h >> 16
    return ti.cast(h & mask, ti.i32)


# ---------------------------------------------------------------------------- the matrix


@data_oriented
class BlockSparseMatrix:
    """A symmetric matrix of B×B blocks: the upper triangle and diagonal as (row, col, block) pairs.

    Storage. Block pair p (0 ≤ p < n_pairs) holds A_ij for i = pair_row[p] ≤ j = pair_col[p];
    A_ji = A_ijᵀ is implied. Pairs are dense arrays filled from 0 by an atomic counter, blocks are
    SoA (each of the B² entries its own array), so the product's one-thread-per-pair loop reads
    coalesced. The upper triangle halves the block reads of the product against storing both
    triangles; the price is a scatter with atomics (y_i += A_ij x_j and y_j += A_ijᵀ x_i),
    which the GPU resolves in L2 (about 30 adds per output row on a node graph).

    Assembly. ``add_block(i, j, M)`` (a ``@ti.func`` for any kernel, called inside a loop) finds
    the pair (min(i,j), max(i,j)) in an open-addressing hash table keyed by i·capacity_rows + j,
    or inserts it, then adds M (or Mᵀ when i > j) atomically: many threads may add to the same
    pair, in any order. A new pair is claimed with an atomic counter on its hash slot; the thread
    that wins allocates the pair and publishes it, and threads that arrive meanwhile with the same
    key wait for the publication (a few instructions: needs independent thread scheduling, i.e.
    any CUDA GPU of compute capability ≥ 7.0; bounded by MAX_SPINS). The hash table has at least
    2 · capacity_pairs slots. Pairs beyond ``capacity_pairs`` and indices outside [0, n_rows)
    are not stored: each such call counts one in ``dropped`` (check it after assembly with
    ``dropped_additions()``, a host read outside any solver loop). Float atomics make the sums
    order-dependent in the last bits, as any parallel assembly; in particular entries (r, c) and
    (c, r) of a diagonal block may differ by an ulp, so every reader (the product, the diagonal,
    ``to_numpy``) uses the symmetric part (D + Dᵀ)/2 of a stored diagonal block.

    Lifetime within a Gauss–Newton solve: ``clear(n)`` at the first assembly of a frame
    (pattern and values), ``zero_values()`` before each later assembly with the same pattern
    (keeps the hash table, so ``add_block`` only looks pairs up).

    Implements the linear-operator protocol of ``PCGSolver`` (fused form).
    """

    def __init__(self, capacity_rows: int, capacity_pairs: int, block_size: int = 6, dtype=ti.f32):
        _require_taichi()
        _check_dtype(dtype)
        if not 1 <= capacity_rows <= MAX_CAPACITY_ROWS:
            raise ValueError(f"BlockSparseMatrix: capacity_rows must be in [1, {MAX_CAPACITY_ROWS}], "
                             f"not {capacity_rows}")
        if capacity_pairs < 1:
            raise ValueError(f"BlockSparseMatrix: capacity_pairs must be >= 1, not {capacity_pairs}")
        if block_size < 1:
            raise ValueError(f"BlockSparseMatrix: block_size must be >= 1, not {block_size}")
        self.capacity_rows = int(capacity_rows)
        self.capacity_pairs = int(capacity_pairs)
        #: threads of the product-and-dot pass (each takes _DOT_CHUNK interleaved pairs).
        self.apply_dot_threads = (self.capacity_pairs + _DOT_CHUNK - 1) // _DOT_CHUNK
        self.block_size = int(block_size)
        self.dtype = dtype
        self.hash_capacity = _next_pow2(2 * self.capacity_pairs)
        B = self.block_size

        # ---- block pairs: dense (capacity_pairs,), the first n_pairs live ------------------
        #: (P,) i32, block row i and block column j ≥ i of pair p.
        self.pair_row = ti.field(ti.i32, shape=self.capacity_pairs)
        self.pair_col = ti.field(ti.i32, shape=self.capacity_pairs)
        #: (P,) B×B dtype, SoA: the block A_ij of pair p, in the units of the system (for JᵀJ:
        #: residual units² per unknown unit², e.g. per radian² or per metre²).
        self.blocks = ti.Matrix.field(B, B, dtype, shape=self.capacity_pairs, layout=ti.Layout.SOA)

        # ---- hash table (H,) i32: pair key → pair index ------------------------------------
        #: key i·capacity_rows + j of the slot's pair, −1 while empty.
        self.hash_key = ti.field(ti.i32, shape=self.hash_capacity)
        #: claims made on the slot (the thread that takes it from 0 inserts the pair).
        self.hash_claim = ti.field(ti.i32, shape=self.hash_capacity)
        #: pair index of the slot, −1 until published, capacity_pairs when no pair was left.
        self.hash_slot = ti.field(ti.i32, shape=self.hash_capacity)

        # ---- runtime counts (0-D i32) -------------------------------------------------------
        self.n_rows = ti.field(ti.i32, shape=())      # live block rows n (≤ capacity_rows)
        self.n_pairs = ti.field(ti.i32, shape=())     # pairs allocated (may exceed P on overflow)
        self.dropped = ti.field(ti.i32, shape=())     # add_block calls that stored nothing
        self._one = ti.field(ti.i32, shape=())        # constant 1: "active" for a plain apply
        self._one[None] = 1
        self.clear(0)

    # ------------------------------------------------------------------------ assembly
    def clear(self, n_rows: int | None = None) -> None:
        """Remove every pair (pattern and values); set the live block rows to ``n_rows``.

        ``n_rows=None`` keeps the current ``n_rows`` field, which a kernel may have written.
        One launch.
        """
        if n_rows is None:
            n = -1
        else:
            n = int(n_rows)
            if not 0 <= n <= self.capacity_rows:
                raise ValueError(f"BlockSparseMatrix.clear: n_rows must be in [0, {self.capacity_rows}], not {n}")
        self._kernel_clear(n, 1)

    def zero_values(self) -> None:
        """Zero every stored block and keep the pattern (the pairs and the hash table). One launch."""
        self._kernel_clear(-1, 0)

    @ti.kernel
    def _kernel_clear(self, n_rows: ti.i32, pattern: ti.i32):
        """Zero the live blocks; with ``pattern`` also empty the hash table and the pair list."""
        for p in range(ti.min(self.n_pairs[None], self.capacity_pairs)):
            self.blocks[p] = ti.Matrix.zero(self.dtype, self.block_size, self.block_size)
        for h in range(self.hash_capacity * pattern):
            self.hash_key[h] = _EMPTY
            self.hash_claim[h] = 0
            self.hash_slot[h] = _EMPTY
        if pattern != 0:
            self.n_pairs[None] = 0
        self.dropped[None] = 0
        if n_rows >= 0:
            self.n_rows[None] = n_rows

    @ti.func
    def _func_find_or_insert(self, a, c):
        """Pair index of block (a, c), a ≤ c, inserting it when new; −1 when it cannot be stored."""
        key = a * self.capacity_rows + c
        mask = self.hash_capacity - 1
        h = _func_hash(key, mask)
        result = -1
        for _probe in range(self.hash_capacity):
            k = self.hash_key[h]
            done = 0
            if k == _EMPTY:
                if ti.atomic_add(self.hash_claim[h], 1) == 0:
                    # This thread owns the slot: allocate the pair, publish it, then the key.
                    s = ti.atomic_add(self.n_pairs[None], 1)
                    if s < self.capacity_pairs:
                        self.pair_row[s] = a
                        self.pair_col[s] = c
                    else:
                        s = self.capacity_pairs
                    ti.atomic_max(self.hash_slot[h], s)
                    ti.atomic_max(self.hash_key[h], key)
                    result = s
                    done = 1
                else:
                    spins = 0
                    while k == _EMPTY and spins < MAX_SPINS:
                        k = ti.atomic_max(self.hash_key[h], _EMPTY)   # an atomic read
                        spins += 1
                    if k == _EMPTY:
                        done = 1                                        # gave up: dropped
            if done == 0 and k == key:
                s = self.hash_slot[h]
                spins = 0
                while s < 0 and spins < MAX_SPINS:
                    s = ti.atomic_max(self.hash_slot[h], _EMPTY)
                    spins += 1
                result = s
                done = 1
            if done == 1:
                break
            h = (h + 1) & mask
        if result >= self.capacity_pairs:
            result = -1
        return result

    @ti.func
    def add_block(self, i, j, M):
        """A_ij += M and, for i ≠ j, A_ji += Mᵀ (the matrix stays symmetric), from any kernel.

        i, j: i32 block rows in [0, n_rows); M: B×B matrix of any float dtype. For i == j the
        symmetric part (M + Mᵀ)/2 is added. Call it inside a loop (it loops over hash probes).
        Safe for any number of concurrent calls, duplicates included.
        """
        a = ti.min(i, j)
        c = ti.max(i, j)
        Mc = ti.cast(M, self.dtype)
        blk = Mc
        if i > j:
            blk = Mc.transpose()
        elif i == j:
            blk = 0.5 * (Mc + Mc.transpose())
        stored = 0
        if a >= 0 and c < self.n_rows[None]:
            p = self._func_find_or_insert(a, c)
            if p >= 0:
                self.blocks[p] += blk
                stored = 1
        if stored == 0:
            ti.atomic_add(self.dropped[None], 1)

    # ------------------------------------------------------------------------ operator protocol
    @ti.func
    def apply_func(self, x: ti.template(), y: ti.template(), active: ti.template()):
        """y[i] = Σ_j A_ij x[j] for i < n when active[None] != 0 (two top-level loops).

        x, y: B-vector fields; y's dtype is used for the arithmetic. Rows ≥ y.shape[0] are skipped.
        """
        ny = ti.static(min(y.shape[0], x.shape[0]))
        for i in range(ti.min(self.n_rows[None], ny) * active[None]):
            y[i] = ti.Vector.zero(y.dtype, self.block_size)
        for p in range(ti.min(self.n_pairs[None], self.capacity_pairs) * active[None]):
            i = self.pair_row[p]
            j = self.pair_col[p]
            if j < ny:
                A = ti.cast(self.blocks[p], y.dtype)
                if i != j:
                    y[i] += A @ ti.cast(x[j], y.dtype)
                    y[j] += A.transpose() @ ti.cast(x[i], y.dtype)
                else:
                    y[i] += (0.5 * (A + A.transpose())) @ ti.cast(x[i], y.dtype)

    @ti.func
    def accumulate_apply_dot_func(self, x: ti.template(), y: ti.template(), active: ti.template(),
                                  dot: ti.template(), dot_row: ti.template(), dot_col: ti.template()):
        """y[i] += Σ_j A_ij x[j] for i < n, and dot[dot_row[None], dot_col] += xᵀ A x, when
        active[None] != 0: one top-level loop (y must be zero beforehand for y = A x).

        xᵀAx is summed over the stored pairs (2 x_iᵀ A_ij x_j off the diagonal, x_iᵀ A_ii x_i on
        it), so the product and the dot product share the pass over the blocks. Each thread
        takes ``_DOT_CHUNK`` pairs (interleaved, so a warp still reads consecutive pairs) and adds
        its partial dot product with one atomic: a reduction costs capacity_pairs / _DOT_CHUNK
        atomics into the scalar whatever the grid size.
        """
        for c in range(self.apply_dot_threads):
            if active[None] != 0:
                acc = self.apply_dot_chunk_func(x, y, c)
                if acc != 0:
                    dot[dot_row[None], dot_col] += acc

    @ti.func
    def apply_dot_chunk_func(self, x: ti.template(), y: ti.template(), c):
        """Thread ``c``'s share of ``accumulate_apply_dot_func`` (c < ``apply_dot_threads``):
        y += its pairs' products; returns its partial xᵀAx (y's dtype). No top-level loop, so a
        caller may run it inside a loop of its own over ``apply_dot_threads`` threads."""
        ny = ti.static(min(y.shape[0], x.shape[0]))
        nt = ti.static(self.apply_dot_threads)
        n_pairs = ti.min(self.n_pairs[None], self.capacity_pairs)
        acc = ti.cast(0.0, y.dtype)
        for k in range(_DOT_CHUNK):
            p = c + k * nt
            if p < n_pairs:
                i = self.pair_row[p]
                j = self.pair_col[p]
                if j < ny:
                    A = ti.cast(self.blocks[p], y.dtype)
                    xi = ti.cast(x[i], y.dtype)
                    if i != j:
                        xj = ti.cast(x[j], y.dtype)
                        Axj = A @ xj
                        y[i] += Axj
                        y[j] += A.transpose() @ xi
                        acc += 2.0 * xi.dot(Axj)
                    else:
                        Axi = (0.5 * (A + A.transpose())) @ xi
                        y[i] += Axi
                        acc += xi.dot(Axi)
        return acc

    @ti.func
    def diagonal_blocks_func(self, out: ti.template()):
        """out[i] = A_ii for i < n (zero for a row without a diagonal pair); two top-level loops."""
        no = ti.static(out.shape[0])
        for i in range(ti.min(self.n_rows[None], no)):
            out[i] = ti.Matrix.zero(out.dtype, self.block_size, self.block_size)
        self.diagonal_pairs_func(out)

    @ti.func
    def diagonal_pairs_func(self, out: ti.template()):
        """out[i] = A_ii for every row with a diagonal pair (others untouched); one top-level loop."""
        no = ti.static(out.shape[0])
        for p in range(ti.min(self.n_pairs[None], self.capacity_pairs)):
            i = self.pair_row[p]
            if i == self.pair_col[p] and i < no:
                D = ti.cast(self.blocks[p], out.dtype)
                out[i] = 0.5 * (D + D.transpose())

    @ti.kernel
    def _kernel_apply(self, x: ti.template(), y: ti.template(), active: ti.template()):
        self.apply_func(x, y, active)

    @ti.kernel
    def _kernel_diagonal_blocks(self, out: ti.template()):
        self.diagonal_blocks_func(out)

    def apply(self, x, y, active=None) -> None:
        """y = A x over the live rows (one launch); ``active``: optional 0-D i32 gate field."""
        self._kernel_apply(x, y, self._one if active is None else active)

    def diagonal_blocks(self, out) -> None:
        """out[i] = A_ii over the live rows (one launch)."""
        self._kernel_diagonal_blocks(out)

    # ------------------------------------------------------------------------ numpy side
    @ti.kernel
    def _kernel_add_blocks(self, rows: ti.types.ndarray(dtype=ti.i32, ndim=1),
                           cols: ti.types.ndarray(dtype=ti.i32, ndim=1),
                           blocks: ti.types.ndarray(dtype=ti.f64, ndim=3)):
        for e in range(rows.shape[0]):
            M = ti.Matrix.zero(ti.f64, self.block_size, self.block_size)
            for r in ti.static(range(self.block_size)):
                for c in ti.static(range(self.block_size)):
                    M[r, c] = blocks[e, r, c]
            self.add_block(rows[e], cols[e], M)

    def add_blocks_numpy(self, rows, cols, blocks) -> None:
        """``add_block`` for every entry: rows, cols (m,) block indices, blocks (m, B, B). One launch."""
        rows = np.ascontiguousarray(rows, dtype=np.int32).reshape(-1)
        cols = np.ascontiguousarray(cols, dtype=np.int32).reshape(-1)
        B = self.block_size
        blocks = np.ascontiguousarray(blocks, dtype=np.float64).reshape(-1, B, B)
        if not rows.shape[0] == cols.shape[0] == blocks.shape[0]:
            raise ValueError("BlockSparseMatrix.add_blocks_numpy: rows, cols and blocks differ in length")
        if rows.shape[0]:
            self._kernel_add_blocks(rows, cols, blocks)

    def from_numpy(self, d: dict) -> None:
        """Rebuild from ``{"n_rows", "rows", "cols", "blocks"}``: clear, then add every entry.

        Entries below the diagonal are transposed into the upper triangle and duplicates sum,
        as with ``add_block``; a ``to_numpy`` dict round-trips.
        """
        self.clear(int(d["n_rows"]))
        self.add_blocks_numpy(d["rows"], d["cols"], d["blocks"])
        self._raise_on_dropped("from_numpy")

    def from_dense(self, dense: np.ndarray) -> None:
        """Rebuild from a dense symmetric (nB, nB) array: every non-zero block of its upper triangle."""
        dense = np.asarray(dense, dtype=np.float64)
        B = self.block_size
        if dense.ndim != 2 or dense.shape[0] != dense.shape[1] or dense.shape[0] % B:
            raise ValueError(f"BlockSparseMatrix.from_dense: need a square array with a multiple of {B} rows")
        n = dense.shape[0] // B
        tiles = dense.reshape(n, B, n, B).transpose(0, 2, 1, 3)
        rows, cols = np.nonzero(np.triu(np.any(tiles != 0.0, axis=(2, 3))))
        self.from_numpy({"n_rows": n, "rows": rows, "cols": cols, "blocks": tiles[rows, cols]})

    def to_numpy(self) -> dict:
        """``{"n_rows": int, "rows" (m,) i32, "cols" (m,) i32, "blocks" (m, B, B)}``: the stored
        pairs (row ≤ col) in storage order, m = the live pair count. Diagonal blocks come out
        as the symmetric part of what is stored, as every reader of the matrix sees them."""
        m = min(int(self.n_pairs[None]), self.capacity_pairs)
        rows = self.pair_row.to_numpy()[:m]
        cols = self.pair_col.to_numpy()[:m]
        blocks = self.blocks.to_numpy()[:m]
        diag = rows == cols
        blocks[diag] = 0.5 * (blocks[diag] + np.swapaxes(blocks[diag], 1, 2))
        return {"n_rows": int(self.n_rows[None]), "rows": rows, "cols": cols, "blocks": blocks}

    def to_dense(self) -> np.ndarray:
        """The full symmetric matrix, (n·B, n·B) float64."""
        d = self.to_numpy()
        n, B = d["n_rows"], self.block_size
        tiles = np.zeros((n, n, B, B))
        blocks = d["blocks"].astype(np.float64)
        np.add.at(tiles, (d["rows"], d["cols"]), blocks)
        off = d["rows"] != d["cols"]
        np.add.at(tiles, (d["cols"][off], d["rows"][off]), np.swapaxes(blocks[off], -1, -2))
        return tiles.transpose(0, 2, 1, 3).reshape(n * B, n * B)

    def num_pairs(self) -> int:
        """Live block pairs (host read)."""
        return min(int(self.n_pairs[None]), self.capacity_pairs)

    def dropped_additions(self) -> int:
        """``add_block`` calls since the last clear that stored nothing (host read)."""
        return int(self.dropped[None])

    def _raise_on_dropped(self, where):
        dropped = self.dropped_additions()
        if dropped:
            raise ValueError(f"BlockSparseMatrix.{where}: {dropped} blocks not stored (indices outside "
                             f"[0, n_rows) or more than {self.capacity_pairs} pairs)")


# ---------------------------------------------------------------------------- the solver


@dataclasses.dataclass
class PCGOptions:
    """Options of the PCG solver (kernel arguments at every solve: changing them never recompiles)."""

    max_iterations: int = 10
    """Iterations launched per solve (SurfelWarp: 10 per Gauss–Newton step). The device stops
    updating once converged; the launches still happen (they run over zero rows)."""

    tolerance: float = 1e-5
    """Relative residual ‖b − (A + λI)x‖ / ‖b‖ (unitless) below which the solve stops; 0 never
    stops early. 1e-5 rather than tighter: in float32 the recursive residual drifts from the
    true one by ~1e-8 on well-scaled systems and up to ~1e-5 on badly scaled ones (a 60-node
    system with node scales over three decades: 9.1e-6 reported, 1.7e-5 true), so a float32
    solve cannot honestly report much less."""

    check_every: int = 1
    """Iterations between the device-side convergence tests (the test happens after iterations
    k with k % check_every == 0, and before the first). It never causes a host read; a larger
    value only lets the solve run past convergence."""

    regularization: float = 1e-6
    """λ, added to every diagonal entry: the solve is (A + λI)x = b. In the units of A's
    diagonal (for JᵀJ: residual units² per unknown unit², i.e. per radian² on rotation
    components and per metre² on translations). Tiny by default: it only keeps blocks of nodes
    without data regular; use a Levenberg–Marquardt scheme for real damping."""

    def validate(self) -> "PCGOptions":
        """Raise ValueError on an out-of-range option; return self."""
        if int(self.max_iterations) != self.max_iterations or self.max_iterations < 0:
            raise ValueError(f"PCGOptions.max_iterations must be an integer >= 0, not {self.max_iterations}")
        if not (self.tolerance >= 0.0 and math.isfinite(self.tolerance)):
            raise ValueError(f"PCGOptions.tolerance must be finite and >= 0, not {self.tolerance}")
        if int(self.check_every) != self.check_every or self.check_every < 1:
            raise ValueError(f"PCGOptions.check_every must be an integer >= 1, not {self.check_every}")
        if not (self.regularization >= 0.0 and math.isfinite(self.regularization)):
            raise ValueError(f"PCGOptions.regularization must be finite and >= 0, not {self.regularization}")
        return self


@dataclasses.dataclass
class PCGResult:
    """What the last ``solve`` reported (read from the device once, at its end)."""

    iterations: int          # iterations that updated x
    residual: float          # ‖r‖ / ‖b‖ of the recursively updated residual r, unitless
    converged: bool          # residual ≤ tolerance at a convergence test
    breakdown: bool          # stopped on pᵀ(A + λI)p ≤ 0: the operator is not SPD on p


@data_oriented
class PCGSolver:
    """Block-Jacobi preconditioned conjugate gradients on the device, for any linear operator.

    ``solve(op, b, x, warm_start)`` solves (A + λI) x = b for the op's live block rows n: b and x
    are (≥ n,) B-vector fields of any float dtype (x is the start when ``warm_start``, and
    receives the solution); the solver copies them into its own fields, so its kernels compile
    once per (operator, b, x) triple. The preconditioner is M⁻¹ = blockdiag((A_ii + λI)⁻¹),
    each 6×6 inverted on the device by ``ti_spd_block_inverse`` (Cholesky; damped or diagonal
    when singular or indefinite), rebuilt at every solve.

    Per iteration (standard PCG; r residual, z = M⁻¹ r, p direction)::

        Ap = (A + λI) p;  α = rᵀz / pᵀAp;  x += α p;  r −= α Ap;  z = M⁻¹ r
        β = r'ᵀz' / rᵀz;  p = z + β p;     every check_every: stop when ‖r‖ ≤ tol ‖b‖

    Dot products are atomic reductions into 0-D fields within the same kernel (Taichi reduces
    per warp first on a GPU). All vectors and scalars are ``dtype``: f32 (default) or f64.
    """

    def __init__(self, capacity_rows: int, options: PCGOptions | None = None, block_size: int = 6,
                 dtype=ti.f32, history_capacity: int = 256):
        _require_taichi()
        _check_dtype(dtype)
        if capacity_rows < 1:
            raise ValueError(f"PCGSolver: capacity_rows must be >= 1, not {capacity_rows}")
        if history_capacity < 1:
            raise ValueError(f"PCGSolver: history_capacity must be >= 1, not {history_capacity}")
        self.capacity_rows = int(capacity_rows)
        self.block_size = int(block_size)
        self.dtype = dtype
        self.options = (options or PCGOptions()).validate()
        self.history_capacity = int(history_capacity)
        self.last_result: PCGResult | None = None
        cap, B = self.capacity_rows, self.block_size

        # ---- vectors: (capacity_rows,) B-vectors of dtype, SoA; the first n rows live --------
        # x iterate, r residual b − (A + λI)x, z = M⁻¹ r, p search direction, Ap = (A + λI)p.
        # Units: x those of the unknowns, r / Ap / b those of the right-hand side.
        self.x = ti.Vector.field(B, dtype, shape=cap, layout=ti.Layout.SOA)
        self.r = ti.Vector.field(B, dtype, shape=cap, layout=ti.Layout.SOA)
        self.z = ti.Vector.field(B, dtype, shape=cap, layout=ti.Layout.SOA)
        self.p = ti.Vector.field(B, dtype, shape=cap, layout=ti.Layout.SOA)
        self.Ap = ti.Vector.field(B, dtype, shape=cap, layout=ti.Layout.SOA)
        # ---- block-Jacobi preconditioner: (capacity_rows,) B×B of dtype, SoA ----------------
        #: A_ii as the operator reports it (λ not included).
        self.diag = ti.Matrix.field(B, B, dtype, shape=cap, layout=ti.Layout.SOA)
        #: (A_ii + λI)⁻¹, see ti_spd_block_inverse.
        self.Minv = ti.Matrix.field(B, B, dtype, shape=cap, layout=ti.Layout.SOA)
        # ---- scalars (0-D, dtype) -----------------------------------------------------------
        self.rz = ti.field(dtype, shape=())          # rᵀz of the current iterate
        self.rz_new = ti.field(dtype, shape=())      # rᵀz after the update (reduction target)
        self.pAp = ti.field(dtype, shape=())         # pᵀ(A + λI)p
        self.rr = ti.field(dtype, shape=())          # rᵀr
        self.bb = ti.field(dtype, shape=())          # bᵀb
        self.alpha = ti.field(dtype, shape=())       # step length
        self.beta = ti.field(dtype, shape=())        # direction update weight
        self.residual = ti.field(dtype, shape=())    # ‖r‖ / ‖b‖, unitless
        # ---- control (0-D i32) ---------------------------------------------------------------
        self.n = ti.field(ti.i32, shape=())          # live rows of this solve (clamped to capacity)
        self.active = ti.field(ti.i32, shape=())     # 1 while iterating, 0 once stopped
        self.n_loop = ti.field(ti.i32, shape=())     # n · active: the row count every loop runs
        self.warm = ti.field(ti.i32, shape=())       # 1 on a warm start (gates the initial A x)
        self.iterations = ti.field(ti.i32, shape=())
        self.converged = ti.field(ti.i32, shape=())
        self.status = ti.field(ti.i32, shape=())     # _STATUS_* bits
        #: (history_capacity,) dtype: ‖r‖/‖b‖ after iteration k (k = 0: the start).
        self.history = ti.field(dtype, shape=self.history_capacity)
        #: (4,) f64: iterations, residual, converged, status: the one read at the end of a solve.
        self.result = ti.field(ti.f64, shape=4)
        #: (2, 5) dtype: the lean iteration's scalars by iteration parity (_S_* slots).
        self.scalars = ti.field(dtype, shape=(2, _N_SLOTS))
        #: () i32: parity of the lean iteration about to run (row of ``scalars``).
        self.parity = ti.field(ti.i32, shape=())
        #: (3, 7) dtype: the two-task iteration's scalars by iteration number mod 3 (_C_* slots).
        self.cg2 = ti.field(dtype, shape=(3, _C_SLOTS))
        #: (capacity,) B-vector dtype: s = (A + λI) p, kept by recurrence in the two-task iteration.
        self.s = ti.Vector.field(block_size, dtype, shape=self.capacity_rows, layout=ti.Layout.SOA)

    # ------------------------------------------------------------------------ device pieces
    @ti.func
    def _func_load(self, n_rows: ti.template(), b: ti.template(), x: ti.template(), warm):
        """n = the operator's rows (clamped to every capacity); x = x0 or 0; r = b; bᵀb."""
        cap = ti.static(min(self.capacity_rows, b.shape[0], x.shape[0]))
        n = n_rows[None]
        self.status[None] = 0
        if n > cap:
            n = cap
            self.status[None] = _STATUS_ROWS_EXCEEDED
        self.n[None] = ti.max(n, 0)
        self.warm[None] = warm
        self.bb[None] = 0
        for i in range(cap):                     # static bounds on reductions: see _func_update
            if i < self.n[None]:
                if warm != 0:
                    self.x[i] = ti.cast(x[i], self.dtype)
                else:
                    self.x[i] = ti.Vector.zero(self.dtype, self.block_size)
                bi = ti.cast(b[i], self.dtype)
                self.r[i] = bi
                self.bb[None] += bi.dot(bi)

    @ti.func
    def _func_start(self, lam, tol2):
        """Preconditioner, r = b − (A + λI)x, z = p = M⁻¹r, and the first convergence test.

        Needs ``_func_load`` (r = b) and, on a warm start, Ap = A x0 before it."""
        lam_ = ti.cast(lam, self.dtype)
        self.rz[None] = 0
        self.rr[None] = 0
        for i in range(self.capacity_rows):
            if i >= self.n[None]:
                continue
            if self.warm[None] != 0:
                self.r[i] -= self.Ap[i] + lam_ * self.x[i]
            rz, rr, _ = self._func_start_row(i, lam_)
            self.rz[None] += rz
            self.rr[None] += rr
        self.iterations[None] = 0
        self.converged[None] = 0
        self.active[None] = 1
        bb = self.bb[None]
        zero_x = 0
        if bb > 0:
            self.residual[None] = ti.sqrt(self.rr[None] / bb)
            if self.rr[None] <= ti.cast(tol2, self.dtype) * bb:
                self.active[None] = 0
                self.converged[None] = 1
        else:
            # b = 0: the solution of an SPD system is x = 0, whatever the start.
            self.residual[None] = 0
            self.active[None] = 0
            self.converged[None] = 1
            zero_x = 1
        self.history[0] = self.residual[None]
        self.n_loop[None] = self.n[None] * self.active[None]
        for i in range(self.n[None] * zero_x):
            self.x[i] = ti.Vector.zero(self.dtype, self.block_size)

    @ti.func
    def _func_update(self, lam, tol2, check_every):
        """One PCG update after Ap = A p: four loops over n_loop rows, three serial steps."""
        lam_ = ti.cast(lam, self.dtype)
        self.pAp[None] = 0
        self.rz_new[None] = 0
        self.rr[None] = 0
        # The reduction loops run over the static row capacity with a guard: a runtime bound
        # makes the CUDA backend launch a device-filling grid whose every warp then adds its
        # (mostly empty) partial sum atomically into the one scalar.
        for i in range(self.capacity_rows):
            if i < self.n_loop[None]:
                ap = self.Ap[i] + lam_ * self.p[i]
                self.Ap[i] = ap
                self.pAp[None] += self.p[i].dot(ap)
        if self.active[None] != 0:
            if self.pAp[None] > 0:
                self.alpha[None] = self.rz[None] / self.pAp[None]
            else:
                self.active[None] = 0
                self.n_loop[None] = 0
                self.status[None] |= _STATUS_BREAKDOWN
        for i in range(self.capacity_rows):
            if i < self.n_loop[None]:
                a = self.alpha[None]
                self.x[i] += a * self.p[i]
                r = self.r[i] - a * self.Ap[i]
                z = self.Minv[i] @ r
                self.r[i] = r
                self.z[i] = z
                self.rz_new[None] += r.dot(z)
                self.rr[None] += r.dot(r)
        if self.active[None] != 0:
            it = self.iterations[None] + 1
            self.iterations[None] = it
            rr = self.rr[None]
            self.residual[None] = ti.sqrt(rr / self.bb[None])
            if it < self.history_capacity:
                self.history[it] = self.residual[None]
            self.beta[None] = 0
            if self.rz[None] > 0:
                self.beta[None] = self.rz_new[None] / self.rz[None]
            self.rz[None] = self.rz_new[None]
            if it % check_every == 0 and rr <= ti.cast(tol2, self.dtype) * self.bb[None]:
                self.active[None] = 0
                self.converged[None] = 1
                self.n_loop[None] = 0
        for i in range(self.n_loop[None]):
            self.p[i] = self.z[i] + self.beta[None] * self.p[i]

    @ti.func
    def _func_start_lean(self, lam, tol2):
        """``_func_start``, then the lean iteration's state: parity 0, rᵀz and pᵀp of the first
        direction, every other scalar slot zero, and Ap = 0 (the lean product accumulates)."""
        self._func_start(lam, tol2)
        for k in ti.static(range(_N_SLOTS)):
            self.scalars[0, k] = 0
            self.scalars[1, k] = 0
        self.parity[None] = 0
        self.scalars[0, _S_RZ] = self.rz[None]
        for i in range(self.capacity_rows):
            if i < self.n[None]:
                self.Ap[i] = ti.Vector.zero(self.dtype, self.block_size)
                self.scalars[0, _S_PP] += self.p[i].dot(self.p[i])

    @ti.func
    def _func_start_row(self, i, lam_):
        """Row i of a start (the row's residual already in ``r``: b, or b − (A + λI)x0 on a warm
        start; A_ii in ``diag``): M⁻¹ = (A_ii + λI)⁻¹, z = p = M⁻¹r, Ap = 0; returns rᵀz, rᵀr and
        zᵀz of the row (``dtype``)."""
        D = self.diag[i]
        for k in ti.static(range(self.block_size)):
            D[k, k] += lam_
        Minv = ti_spd_block_inverse(D)
        self.Minv[i] = Minv
        r = self.r[i]
        z = Minv @ r
        self.z[i] = z
        self.p[i] = z
        self.Ap[i] = ti.Vector.zero(self.dtype, self.block_size)
        return r.dot(z), r.dot(r), z.dot(z)

    @ti.func
    def _func_begin_cold_lean(self, op: ti.template(), b: ti.template(), lam, tol2):
        """The cold-start set-up of the lean iteration (``_func_load`` with x0 = 0, the diagonal
        blocks, ``_func_start`` and ``_func_start_lean``) in five device tasks instead of
        eleven: serial counters; per row x = 0, r = b, bᵀb, A_ii = 0; per diagonal pair A_ii;
        per row M⁻¹, z = p = M⁻¹r, Ap = 0 and the sums rᵀz, rᵀr, pᵀp; serial flags. ``op`` offers
        ``diagonal_pairs_func`` and ``accumulate_apply_dot_func``."""
        cap = ti.static(min(self.capacity_rows, b.shape[0]))
        n = op.n_rows[None]
        self.status[None] = 0
        if n > cap:
            n = cap
            self.status[None] = _STATUS_ROWS_EXCEEDED
        self.n[None] = ti.max(n, 0)
        self.warm[None] = 0
        self.bb[None] = 0
        self.rz[None] = 0
        self.rr[None] = 0
        for k in ti.static(range(_N_SLOTS)):
            self.scalars[0, k] = 0
            self.scalars[1, k] = 0
        self.parity[None] = 0
        for i in range(cap):
            if i < self.n[None]:
                self.x[i] = ti.Vector.zero(self.dtype, self.block_size)
                bi = ti.cast(b[i], self.dtype)
                self.r[i] = bi
                self.bb[None] += bi.dot(bi)
                self.diag[i] = ti.Matrix.zero(self.dtype, self.block_size, self.block_size)
        op.diagonal_pairs_func(self.diag)
        for i in range(self.capacity_rows):
            if i < self.n[None]:
                rz, rr, zz = self._func_start_row(i, ti.cast(lam, self.dtype))
                self.rz[None] += rz
                self.rr[None] += rr
                self.scalars[0, _S_PP] += zz
        self.iterations[None] = 0
        self.converged[None] = 0
        self.active[None] = 1
        bb = self.bb[None]
        if bb > 0:
            self.residual[None] = ti.sqrt(self.rr[None] / bb)
            if self.rr[None] <= ti.cast(tol2, self.dtype) * bb:
                self.active[None] = 0
                self.converged[None] = 1
        else:
            self.residual[None] = 0          # b = 0: x = 0 is the solution (and x is 0)
            self.active[None] = 0
            self.converged[None] = 1
        self.history[0] = self.residual[None]
        self.n_loop[None] = self.n[None] * self.active[None]
        self.scalars[0, _S_RZ] = self.rz[None]

    @ti.func
    def _func_iteration_lean(self, op: ti.template(), lam, tol2, check_every):
        """One PCG iteration in four device tasks (``op`` offers ``accumulate_apply_dot_func``):

        1. Ap += A p and pᵀAp in one pass over the blocks;
        2. per row: α = rᵀz / (pᵀAp + λ pᵀp), x += αp, r −= α(Ap + λp), z = M⁻¹r, Ap = 0, and
           the sums r'ᵀz', r'ᵀr';
        3. per row: β = r'ᵀz' / rᵀz, p = z + βp, and the sum p'ᵀp';
        4. serial: counters, residual history, convergence test, next iteration's slots.

        The same arithmetic as ``_func_update`` (which needs Ap = A p and seven tasks): every
        row thread reads the finished scalars of the previous task, and reductions go to the
        slots of this iteration's parity while the next one's are zero.
        """
        op.accumulate_apply_dot_func(self.p, self.Ap, self.active, self.scalars, self.parity, _S_PAP)
        # (λ is cast inside each loop: a local defined between two loops would be a serial task)
        for i in range(self.capacity_rows):
            if i < self.n[None] and self.active[None] != 0:
                lam_ = ti.cast(lam, self.dtype)
                s = self.parity[None]
                den = self.scalars[s, _S_PAP] + lam_ * self.scalars[s, _S_PP]
                if den > 0:
                    a = self.scalars[s, _S_RZ] / den
                    p = self.p[i]
                    self.x[i] += a * p
                    r = self.r[i] - a * (self.Ap[i] + lam_ * p)
                    z = self.Minv[i] @ r
                    self.r[i] = r
                    self.z[i] = z
                    self.scalars[s, _S_RZN] += r.dot(z)
                    self.scalars[s, _S_RR] += r.dot(r)
                self.Ap[i] = ti.Vector.zero(self.dtype, self.block_size)
        for i in range(self.capacity_rows):
            if i < self.n[None] and self.active[None] != 0:
                lam_ = ti.cast(lam, self.dtype)
                s = self.parity[None]
                den = self.scalars[s, _S_PAP] + lam_ * self.scalars[s, _S_PP]
                if den > 0:
                    rz = self.scalars[s, _S_RZ]
                    beta = ti.cast(0.0, self.dtype)
                    if rz > 0:
                        beta = self.scalars[s, _S_RZN] / rz
                    p = self.z[i] + beta * self.p[i]
                    self.p[i] = p
                    self.scalars[1 - s, _S_PP] += p.dot(p)
        if self.active[None] != 0:
            lam_ = ti.cast(lam, self.dtype)
            s = self.parity[None]
            t = 1 - s
            den = self.scalars[s, _S_PAP] + lam_ * self.scalars[s, _S_PP]
            if den > 0:
                self.pAp[None] = den
                it = self.iterations[None] + 1
                self.iterations[None] = it
                rr = self.scalars[s, _S_RR]
                self.rr[None] = rr
                self.residual[None] = ti.sqrt(rr / self.bb[None])
                if it < self.history_capacity:
                    self.history[it] = self.residual[None]
                self.rz[None] = self.scalars[s, _S_RZN]
                self.scalars[t, _S_RZ] = self.scalars[s, _S_RZN]
                self.scalars[t, _S_PAP] = 0
                self.scalars[t, _S_RZN] = 0
                self.scalars[t, _S_RR] = 0
                self.scalars[s, _S_PP] = 0
                self.parity[None] = t
                if it % check_every == 0 and rr <= ti.cast(tol2, self.dtype) * self.bb[None]:
                    self.active[None] = 0
                    self.converged[None] = 1
                    self.n_loop[None] = 0
            else:
                self.active[None] = 0
                self.n_loop[None] = 0
                self.status[None] |= _STATUS_BREAKDOWN

    # -------------------------------------------------- two-task iteration (Chronopoulos–Gear)
    @ti.func
    def _func_begin_cold_cg2(self, op: ti.template(), b: ti.template(), lam, tol2):
        """Cold-start set-up of the two-task iteration: ``_func_begin_cold_lean``'s five tasks
        (x = 0, r = b, the preconditioner, u = z = M⁻¹r and Ap (= w) = 0, with γ₀ = r₀ᵀu₀,
        r₀ᵀr₀ and u₀ᵀu₀ — the lean set-up's pᵀp, p = z — copied into ``cg2`` row 0 by its
        closing serial stretch, which costs no task of its own)."""
        self._func_begin_cold_lean(op, b, lam, tol2)
        for k in ti.static(range(_C_SLOTS)):
            for j in ti.static(range(3)):
                self.cg2[j, k] = 0
        self.cg2[0, _C_G] = self.rz[None]
        self.cg2[0, _C_RR] = self.rr[None]
        self.cg2[0, _C_UU] = self.scalars[0, _S_PP]
        self.cg2[0, _C_ALIVE] = ti.cast(self.active[None], self.dtype)

    @ti.func
    def _func_cg2_bookkeeping(self, m, tol2, check_every):
        """Serial: the counters of iteration m − 1 (now complete) and whether iteration m runs
        (returned, 0/1). Reads row (m − 1) mod 3 only."""
        a = (m - 1) % 3
        go = self._func_cg2_go(m, tol2, check_every)
        alive = self.cg2[a, _C_ALIVE] != 0
        if alive and self.cg2[a, _C_BROKE] != 0:
            self.status[None] |= _STATUS_BREAKDOWN
        elif alive:
            if m >= 2:
                rr = self.cg2[a, _C_RR]
                self.iterations[None] = m - 1
                self.rr[None] = rr
                self.rz[None] = self.cg2[a, _C_G]
                self.residual[None] = ti.sqrt(rr / self.bb[None])
                if m - 1 < self.history_capacity:
                    self.history[m - 1] = self.residual[None]
            if go == 0:                  # alive, not broken, stopped: the convergence test passed
                self.converged[None] = 1
        return go

    @ti.func
    def _func_cg2_go(self, m, tol2, check_every):
        """Whether iteration m runs, from row (m − 1) mod 3 (what every thread computes alike)."""
        a = (m - 1) % 3
        go = 0
        if self.cg2[a, _C_ALIVE] != 0 and self.cg2[a, _C_BROKE] == 0:
            go = 1
            if m >= 2 and (m - 1) % check_every == 0 and \
                    self.cg2[a, _C_RR] <= ti.cast(tol2, self.dtype) * self.bb[None]:
                go = 0
        return go

    @ti.func
    def _func_iteration_cg2(self, op: ti.template(), lam, tol2, m, check_every):
        """Iteration m ≥ 1 of CG in the Chronopoulos–Gear arrangement: two device tasks.

        1. w = A u_{m−1} and u_{m−1}ᵀ A u_{m−1} in one pass over the blocks (thread 0 also keeps
           the counters of iteration m − 1, clears row m mod 3 and records whether m runs);
        2. per row: β = γ_j/γ_{j−1}, α_j = γ_j / (δ_j − β γ_j/α_{j−1}) with δ_j = u_jᵀ(A + λI)u_j
           (j = m − 1), p = u + βp, s = (w + λu) + βs, x += α_j p, r −= α_j s, u = M⁻¹r, w = 0,
           and the sums γ_m, r_mᵀr_m, u_mᵀu_m.

        The same iterates as ``_func_update`` in exact arithmetic (s = (A + λI)p by recurrence),
        with one global reduction phase per iteration instead of two: the classic iteration needs
        pᵀAp before it can update and rᵀz after, four tasks with the serial step between them.
        ``m`` is the iteration's number (a runtime value: slots are rows m mod 3, so no task ever
        reads a row another task of the same iteration is summing, and no serial task is needed).
        Needs ``_func_begin_cold_cg2`` before iteration 1.
        """
        for c in range(op.apply_dot_threads):
            go = self._func_cg2_go(m, tol2, check_every)
            if c == 0:
                b_ = m % 3
                go0 = self._func_cg2_bookkeeping(m, tol2, check_every)
                for k in ti.static((_C_G, _C_RR, _C_UU, _C_DA, _C_BROKE)):
                    self.cg2[b_, k] = 0
                self.cg2[b_, _C_ALIVE] = ti.cast(go0, self.dtype)
            if go != 0:
                acc = op.apply_dot_chunk_func(self.z, self.Ap, c)
                if acc != 0:
                    self.cg2[(m - 1) % 3, _C_DA] += acc
        for i in range(self.capacity_rows):
            b_ = m % 3
            if i < self.n[None] and self.cg2[b_, _C_ALIVE] != 0:
                lam_ = ti.cast(lam, self.dtype)
                a = (m - 1) % 3
                cp = (m + 1) % 3                 # row of iteration m − 2
                g = self.cg2[a, _C_G]
                delta = self.cg2[a, _C_DA] + lam_ * self.cg2[a, _C_UU]
                beta = ti.cast(0.0, self.dtype)
                den = delta
                if m >= 2 and self.cg2[cp, _C_G] > 0 and self.cg2[cp, _C_ALPHA] != 0:
                    beta = g / self.cg2[cp, _C_G]
                    den = delta - beta * g / self.cg2[cp, _C_ALPHA]
                if den > 0:
                    alpha = g / den
                    u = self.z[i]
                    p = u
                    sv = self.Ap[i] + lam_ * u
                    if m >= 2:                   # (p and s of a previous solve never enter)
                        p += beta * self.p[i]
                        sv += beta * self.s[i]
                    self.p[i] = p
                    self.s[i] = sv
                    self.x[i] += alpha * p
                    r = self.r[i] - alpha * sv
                    un = self.Minv[i] @ r
                    self.r[i] = r
                    self.z[i] = un
                    self.Ap[i] = ti.Vector.zero(self.dtype, self.block_size)
                    self.cg2[b_, _C_G] += r.dot(un)
                    self.cg2[b_, _C_RR] += r.dot(r)
                    self.cg2[b_, _C_UU] += un.dot(un)
                    if i == 0:
                        self.cg2[a, _C_ALPHA] = alpha
                elif i == 0:
                    self.cg2[b_, _C_BROKE] = 1

    @ti.func
    def _func_close_cg2(self, n, tol2, check_every):
        """Serial, after iteration n: its counters, and ``active`` (1 when more iterations would
        run)."""
        self.active[None] = self._func_cg2_bookkeeping(n + 1, tol2, check_every)

    # -------------------------------------------------- the whole solve in one thread block
    @ti.func
    def _func_block_solve(self, t, BD: ti.template(), op: ti.template(), b: ti.template(), lam, tol2,
                          n_iter, check_every):
        """A whole cold-start solve (x0 = 0) by the ``BD`` threads of one thread block: set-up,
        ``n_iter`` iterations of the classic PCG and the results, in **one device task**.

        Call it from every thread ``t`` = 0..BD−1 of a ``for t in range(BD)`` loop placed under
        ``ti.loop_config(block_dim=BD)``: every thread reaches the same barriers (each branch
        around a barrier is taken alike by the whole block, being decided on block-reduced
        values). BD > 1 needs the CUDA backend (block barriers and shared memory); BD = 1 runs
        the same arithmetic in one thread on any backend (the CPU tests check it so). ``op``
        is a ``BlockSparseMatrix`` (its pair list is what the threads split).

        Each thread takes the rows t, t + BD, … and the block pairs t, t + BD, …; a product
        pass adds A p into ``Ap`` with atomics and sums pᵀAp over the pairs (2 p_iᵀ A_ij p_j off
        the diagonal) in the same pass; dot products are block reductions in shared memory.
        Afterwards the solver's fields hold what ``_kernel_finish`` reads (x, iterations,
        residual, converged, status, history) — the same quantities as the launch-per-task
        paths, whose iterates these equal in exact arithmetic (float rounding differs).
        On a GPU the launch-per-task iteration pays a device-side launch per task (two a
        iteration, five for the set-up) and a grid that mostly idles at a few hundred rows; the
        block runs on one multiprocessor without those gaps."""
        cap = ti.static(min(self.capacity_rows, b.shape[0]))
        B = ti.static(self.block_size)
        lam_ = ti.cast(lam, self.dtype)
        tol2_ = ti.cast(tol2, self.dtype)
        n = op.n_rows[None]
        status = 0
        if n > cap:
            n = cap
            status = _STATUS_ROWS_EXCEEDED
        n = ti.max(n, 0)
        n_pairs = ti.min(op.n_pairs[None], op.capacity_pairs)
        # set-up: x = 0, r = b, bᵀb; the diagonal blocks; M⁻¹, z = p = M⁻¹r, Ap = 0, rᵀz, rᵀr
        bb_part = ti.cast(0.0, self.dtype)
        i = t
        while i < n:
            self.x[i] = ti.Vector.zero(self.dtype, B)
            bi = ti.cast(b[i], self.dtype)
            self.r[i] = bi
            bb_part += bi.dot(bi)
            self.diag[i] = ti.Matrix.zero(self.dtype, B, B)
            i += BD
        _block_barrier(BD)
        q = t
        while q < n_pairs:
            ri = op.pair_row[q]
            if ri == op.pair_col[q] and ri < n:
                D = ti.cast(op.blocks[q], self.dtype)
                self.diag[ri] = 0.5 * (D + D.transpose())
            q += BD
        _block_barrier(BD)
        rz_part = ti.cast(0.0, self.dtype)
        rr_part = ti.cast(0.0, self.dtype)
        i = t
        while i < n:
            rz, rr, _zz = self._func_start_row(i, lam_)
            rz_part += rz
            rr_part += rr
            i += BD
        bb, rz, rr = _block_sum3(t, BD, self.dtype, bb_part, rz_part, rr_part)
        active = 1
        converged = 0
        residual = ti.cast(0.0, self.dtype)
        if bb > 0:
            residual = ti.sqrt(rr / bb)
            if rr <= tol2_ * bb:
                active = 0
                converged = 1
        else:
            active = 0                       # b = 0: x = 0 is the solution (and x is 0)
            converged = 1
        if t == 0:
            self.history[0] = residual
        it = 0
        for _k in range(n_iter):
            if active != 0:
                # product pass: Ap += A p over the pairs, with pᵀAp; pᵀp over the rows
                pap_part = ti.cast(0.0, self.dtype)
                q = t
                while q < n_pairs:
                    ri = op.pair_row[q]
                    cj = op.pair_col[q]
                    if cj < n:
                        A = ti.cast(op.blocks[q], self.dtype)
                        pi = self.p[ri]
                        if ri != cj:
                            pj = self.p[cj]
                            Apj = A @ pj
                            self.Ap[ri] += Apj
                            self.Ap[cj] += A.transpose() @ pi
                            pap_part += 2.0 * pi.dot(Apj)
                        else:
                            Api = (0.5 * (A + A.transpose())) @ pi
                            self.Ap[ri] += Api
                            pap_part += pi.dot(Api)
                    q += BD
                pp_part = ti.cast(0.0, self.dtype)
                i = t
                while i < n:
                    pp_part += self.p[i].dot(self.p[i])
                    i += BD
                pap, pp, _unused = _block_sum3(t, BD, self.dtype, pap_part, pp_part, 0.0)
                den = pap + lam_ * pp
                if den > 0:
                    alpha = rz / den
                    rzn_part = ti.cast(0.0, self.dtype)
                    rr_part2 = ti.cast(0.0, self.dtype)
                    i = t
                    while i < n:
                        pv = self.p[i]
                        ap = self.Ap[i] + lam_ * pv
                        self.x[i] += alpha * pv
                        r = self.r[i] - alpha * ap
                        z = self.Minv[i] @ r
                        self.r[i] = r
                        self.z[i] = z
                        self.Ap[i] = ti.Vector.zero(self.dtype, B)
                        rzn_part += r.dot(z)
                        rr_part2 += r.dot(r)
                        i += BD
                    rzn, rr2, _unused2 = _block_sum3(t, BD, self.dtype, rzn_part, rr_part2, 0.0)
                    it += 1
                    rr = rr2
                    residual = ti.sqrt(rr / bb)
                    if t == 0 and it < self.history_capacity:
                        self.history[it] = residual
                    beta = ti.cast(0.0, self.dtype)
                    if rz > 0:
                        beta = rzn / rz
                    rz = rzn
                    i = t
                    while i < n:
                        self.p[i] = self.z[i] + beta * self.p[i]
                        i += BD
                    _block_barrier(BD)
                    if it % check_every == 0 and rr <= tol2_ * bb:
                        active = 0
                        converged = 1
                else:
                    active = 0
                    status |= _STATUS_BREAKDOWN
        if t == 0:
            self.n[None] = n
            self.warm[None] = 0
            self.bb[None] = bb
            self.rz[None] = rz
            self.rr[None] = rr
            self.residual[None] = residual
            self.iterations[None] = it
            self.converged[None] = converged
            self.status[None] = status
            self.active[None] = active
            self.n_loop[None] = n * active

    @ti.kernel
    def _kernel_block_solve(self, op: ti.template(), b: ti.template(), lam: ti.f64, tol2: ti.f64,
                            n_iter: ti.i32, check_every: ti.i32, BD: ti.template()):
        ti.loop_config(block_dim=BD)
        for t in range(BD):
            self._func_block_solve(t, BD, op, b, lam, tol2, n_iter, check_every)

    # ------------------------------------------------------------------------ kernels
    @ti.kernel
    def _kernel_begin_cold_cg2(self, op: ti.template(), b: ti.template(), lam: ti.f64, tol2: ti.f64):
        self._func_begin_cold_cg2(op, b, lam, tol2)

    @ti.kernel
    def _kernel_iterate_cg2(self, op: ti.template(), lam: ti.f64, tol2: ti.f64, m: ti.i32,
                            check_every: ti.i32):
        self._func_iteration_cg2(op, lam, tol2, m, check_every)

    @ti.kernel
    def _kernel_begin_fused(self, op: ti.template(), b: ti.template(), x: ti.template(), warm: ti.i32,
                            lam: ti.f64, tol2: ti.f64, lean: ti.template()):
        """Set-up with a fused operator: load, diagonal blocks, A x0 (warm start only), start
        (with ``lean``, also the lean iteration's state: ``_func_start_lean``)."""
        self._func_load(op.n_rows, b, x, warm)
        op.diagonal_blocks_func(self.diag)
        op.apply_func(self.x, self.Ap, self.warm)
        if ti.static(lean):
            self._func_start_lean(lam, tol2)
        else:
            self._func_start(lam, tol2)

    @ti.kernel
    def _kernel_iterate_fused(self, op: ti.template(), lam: ti.f64, tol2: ti.f64, check_every: ti.i32):
        """One iteration with a fused operator: Ap = A p, then the update."""
        op.apply_func(self.p, self.Ap, self.active)
        self._func_update(lam, tol2, check_every)

    @ti.kernel
    def _kernel_begin_cold_lean(self, op: ti.template(), b: ti.template(), lam: ti.f64, tol2: ti.f64):
        self._func_begin_cold_lean(op, b, lam, tol2)

    @ti.kernel
    def _kernel_iterate_lean(self, op: ti.template(), lam: ti.f64, tol2: ti.f64, check_every: ti.i32):
        self._func_iteration_lean(op, lam, tol2, check_every)

    @ti.kernel
    def _kernel_load(self, n_rows: ti.template(), b: ti.template(), x: ti.template(), warm: ti.i32):
        self._func_load(n_rows, b, x, warm)

    @ti.kernel
    def _kernel_start(self, lam: ti.f64, tol2: ti.f64):
        self._func_start(lam, tol2)

    @ti.kernel
    def _kernel_update(self, lam: ti.f64, tol2: ti.f64, check_every: ti.i32):
        self._func_update(lam, tol2, check_every)

    @ti.kernel
    def _kernel_finish(self, x: ti.template(), cg2: ti.template(), n: ti.i32, tol2: ti.f64, check_every: ti.i32):
        """Copy the iterate out and gather the results into one small field; with ``cg2``, first
        close the two-task iteration after its iteration n (``_func_close_cg2``)."""
        if ti.static(cg2):
            self._func_close_cg2(n, tol2, check_every)
        for i in range(self.n[None]):
            x[i] = ti.cast(self.x[i], x.dtype)
        self.result[0] = ti.cast(self.iterations[None], ti.f64)
        self.result[1] = ti.cast(self.residual[None], ti.f64)
        self.result[2] = ti.cast(self.converged[None], ti.f64)
        self.result[3] = ti.cast(self.status[None], ti.f64)

    # ------------------------------------------------------------------------ host API
    @staticmethod
    def is_lean(op) -> bool:
        """True when the operator is fused and also offers ``accumulate_apply_dot_func`` and
        ``diagonal_pairs_func``."""
        return (PCGSolver.is_fused(op) and hasattr(op, "accumulate_apply_dot_func")
                and hasattr(op, "diagonal_pairs_func"))

    @staticmethod
    def is_fused(op) -> bool:
        """True when the operator offers ``apply_func`` and ``diagonal_blocks_func``."""
        return hasattr(op, "apply_func") and hasattr(op, "diagonal_blocks_func")

    def solve(self, op, b, x, warm_start: bool = False, options: PCGOptions | None = None,
              block_threads: int = 0):
        """Solve (A + λI) x = b; return ``(iterations, residual)`` (also in ``last_result``).

        op: a linear operator (see the module doc), e.g. a ``BlockSparseMatrix``; b, x: B-vector
        fields covering the op's live rows; ``warm_start``: start from x instead of 0;
        ``options``: this call's options (default: the solver's). ``residual`` is ‖r‖/‖b‖ of the
        recursive residual at the last iteration. Launch counts are in the module doc; the only
        host read is the final one. Raises RuntimeError when the op's rows exceed a capacity.
        ``block_threads`` > 0: the whole solve in one launch of one task, by that many threads
        of one block (``_func_block_solve``; a power of two ≤ 1024, > 1 on CUDA only; a cold
        start and a ``BlockSparseMatrix``).
        """
        o = (options or self.options).validate()
        if int(op.block_size) != self.block_size:
            raise ValueError(f"PCGSolver.solve: operator block size {op.block_size} != {self.block_size}")
        lam = float(o.regularization)
        tol2 = float(o.tolerance) ** 2
        every = int(o.check_every)
        warm = 1 if warm_start else 0
        two_task = False
        bt = int(block_threads)
        if bt:
            if bt & (bt - 1) or not 1 <= bt <= 1024:
                raise ValueError(f"PCGSolver.solve: block_threads must be a power of two in [1, 1024], not {bt}")
            from tifusion.runtime import max_block_threads

            if bt > max_block_threads():
                raise ValueError(f"PCGSolver.solve: block_threads = {bt} exceeds the runtime's largest thread "
                                 f"block ({max_block_threads()}: ti.init's max_block_dim)")
            shared = block_solve_shared_bytes(bt, self.dtype)
            if shared > BLOCK_SHARED_LIMIT:
                raise ValueError(f"PCGSolver.solve: block_threads = {bt} needs {shared} B of shared memory in "
                                 f"{'f64' if self.dtype == ti.f64 else 'f32'} (limit {BLOCK_SHARED_LIMIT} B)")
            if bt > 1 and not block_solve_available():
                raise ValueError("PCGSolver.solve: block_threads > 1 needs the CUDA backend")
            if warm_start or not hasattr(op, "pair_row"):
                raise ValueError("PCGSolver.solve: the one-block solve takes a cold start on a BlockSparseMatrix")
            self._kernel_block_solve(op, b, lam, tol2, int(o.max_iterations), every, bt)
        elif self.is_lean(op):
            if warm_start:
                self._kernel_begin_fused(op, b, x, warm, lam, tol2, True)
                for _ in range(int(o.max_iterations)):       # launches only, no host read
                    self._kernel_iterate_lean(op, lam, tol2, every)
            else:                                            # the two-task iteration
                self._kernel_begin_cold_cg2(op, b, lam, tol2)
                n = int(o.max_iterations)
                for m in range(1, n + 1):                    # launches only, no host read
                    self._kernel_iterate_cg2(op, lam, tol2, m, every)
                two_task = True
        elif self.is_fused(op):
            self._kernel_begin_fused(op, b, x, warm, lam, tol2, False)
            for _ in range(int(o.max_iterations)):           # launches only, no host read
                self._kernel_iterate_fused(op, lam, tol2, every)
        else:
            op.diagonal_blocks(self.diag)
            self._kernel_load(op.n_rows, b, x, warm)
            if warm_start:
                op.apply(self.x, self.Ap, self.warm)
            self._kernel_start(lam, tol2)
            for _ in range(int(o.max_iterations)):           # launches only, no host read
                op.apply(self.p, self.Ap, self.active)
                self._kernel_update(lam, tol2, every)
        self._kernel_finish(x, two_task, int(o.max_iterations), tol2, every)
        res = self.result.to_numpy()                        # the one host read of the solve
        status = int(res[3])
        self.last_result = PCGResult(iterations=int(res[0]), residual=float(res[1]),
                                     converged=bool(res[2]), breakdown=bool(status & _STATUS_BREAKDOWN))
        if status & _STATUS_ROWS_EXCEEDED:
            raise RuntimeError(f"PCGSolver.solve: the operator's live rows exceed the capacity "
                               f"{min(self.capacity_rows, b.shape[0], x.shape[0])} of the solver or of b / x")
        return self.last_result.iterations, self.last_result.residual

    def residual_history(self) -> np.ndarray:
        """‖r‖/‖b‖ at the start and after each iteration of the last solve, (iterations + 1,) float64."""
        if self.last_result is None:
            return np.zeros(0)
        k = min(self.last_result.iterations + 1, self.history_capacity)
        return self.history.to_numpy()[:k].astype(np.float64)

    def preconditioner_to_numpy(self) -> np.ndarray:
        """(n, B, B) float64: the inverse diagonal blocks of the last solve."""
        n = int(self.n[None])
        return self.Minv.to_numpy()[:n].astype(np.float64)
