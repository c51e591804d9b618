"""Block-sparse matrix assembly and block-Jacobi PCG against float64 numpy references.

Systems are seeded JᵀJ of a random node graph (each node 4–8 random neighbours, one 3-row term
per edge, a 6-row data term per node), so they have the block pattern of the warp field's
normal equations. "ill" systems spread the node scales over three decades (rotation vs
translation units, data-rich vs data-poor nodes) and weaken the data term of a third of the
nodes, leaving their smooth modes to the edge terms alone.

One float64 and one float32 matrix/solver pair (module fixtures) serve every test, so each kernel
compiles once per dtype; systems are written into their first rows.
"""

import numpy as np
import pytest
import taichi as ti
import taichi.lang.kernel_impl as ti_kernel_impl
from taichi.lang.field import ScalarField
from taichi.lang.matrix import MatrixField

from conftest import TOL_F32, TOL_F64
from tifusion.fields import oriented
from tifusion.solvers import pcg
from tifusion.solvers.pcg import BlockSparseMatrix, PCGOptions, PCGSolver

B = 6
CAP_ROWS = 320
CAP_PAIRS = 4096

# Residual bounds of a converged solve, as multiples of its tolerance (true residual recomputed
# in float64 from the returned x): float64 keeps the recursive residual honest, float32 drifts.
RES_FACTOR_F64 = 2.0
RES_FACTOR_F32 = 32.0
# The tolerances the converged solves ask for.
SOLVE_TOL_F64 = 1e-10
SOLVE_TOL_F32 = 1e-5
# Reported (recursive) residual against the float64 residual of the returned x, both relative
# to ‖b‖: float32 recursion drifts by ~1e-8 over 10 iterations on these systems.
TOL_RES_DRIFT_F64 = 1e-12
TOL_RES_DRIFT_F32 = 1e-6
# np.linalg.solve agreement of a tight float64 solve, relative to max |x|.
TOL_SOLVE_MATCH = 1e-6


# ---------------------------------------------------------------------------- systems


def random_system(rng, n, ill=False, min_nb=4, max_nb=8):
    """A seeded SPD block system: dense A (6n, 6n) float64 and its assembly terms.

    Returns dict(A, n, edges (E, 2), Ji, Jj (E, 3, 6) edge Jacobians, Jd (n, 6, 6) data
    Jacobians, rows/cols/blocks: the contributions as add_block would receive them, with every
    diagonal block added several times, some off-diagonal blocks given below the diagonal and
    some split into two additions).
    """
    pairs = set()
    for i in range(n):
        k = int(rng.integers(min_nb, max_nb + 1))
        for j in rng.choice(n - 1, size=min(k, n - 1), replace=False):
            j = int(j) + (int(j) >= i)
            pairs.add((min(i, j), max(i, j)))
    edges = np.array(sorted(pairs), dtype=np.int64)
    E = edges.shape[0]
    if ill:
        scale = 10.0 ** rng.uniform(-1.5, 1.5, (n, 1)) * np.array([1.0, 1.0, 1.0, 3.0, 3.0, 3.0])
        data_w = np.where(rng.random(n) < 0.33, 1e-2, 1.0)
    else:
        scale = np.ones((n, 6))
        data_w = np.ones(n)
    Ji = rng.normal(size=(E, 3, 6)) * scale[edges[:, 0], None, :] * 0.5
    Jj = rng.normal(size=(E, 3, 6)) * scale[edges[:, 1], None, :] * 0.5
    Jd = rng.normal(size=(n, 6, 6)) * scale[:, None, :] * np.sqrt(data_w)[:, None, None]

    tiles = np.zeros((n, n, B, B))
    rows, cols, blocks = [], [], []
    Hii = np.einsum("eki,ekj->eij", Ji, Ji)
    Hij = np.einsum("eki,ekj->eij", Ji, Jj)
    Hjj = np.einsum("eki,ekj->eij", Jj, Jj)
    np.add.at(tiles, (edges[:, 0], edges[:, 0]), Hii)
    np.add.at(tiles, (edges[:, 0], edges[:, 1]), Hij)
    np.add.at(tiles, (edges[:, 1], edges[:, 0]), np.swapaxes(Hij, 1, 2))
    np.add.at(tiles, (edges[:, 1], edges[:, 1]), Hjj)
    Hd = np.einsum("nki,nkj->nij", Jd, Jd)
    tiles[np.arange(n), np.arange(n)] += Hd
    lower = rng.random(E) < 0.5
    split = rng.random(E) < 0.3
    for e in range(E):
        i, j = int(edges[e, 0]), int(edges[e, 1])
        rows += [i, j]
        cols += [i, j]
        blocks += [Hii[e], Hjj[e]]
        parts = [0.25, 0.75] if split[e] else [1.0]
        for w in parts:
            if lower[e]:
                rows.append(j), cols.append(i), blocks.append(w * Hij[e].T)
            else:
                rows.append(i), cols.append(j), blocks.append(w * Hij[e])
    rows += list(range(n))
    cols += list(range(n))
    blocks += list(Hd)
    A = tiles.transpose(0, 2, 1, 3).reshape(n * B, n * B)
    return dict(A=A, n=n, edges=edges, Ji=Ji, Jj=Jj, Jd=Jd, rows=np.array(rows), cols=np.array(cols),
                blocks=np.array(blocks))


def rel_residual(A, x, b):
    """‖b − A x‖ / ‖b‖ in float64."""
    x = np.asarray(x, np.float64).reshape(-1)
    b = np.asarray(b, np.float64).reshape(-1)
    return float(np.linalg.norm(b - A @ x) / np.linalg.norm(b))


# ---------------------------------------------------------------------------- fixtures


def _rig(dtype):
    A = BlockSparseMatrix(CAP_ROWS, CAP_PAIRS, block_size=B, dtype=dtype)
    solver = PCGSolver(CAP_ROWS, PCGOptions(), block_size=B, dtype=dtype)
    b = ti.Vector.field(B, dtype, shape=CAP_ROWS)
    x = ti.Vector.field(B, dtype, shape=CAP_ROWS)
    return dict(A=A, solver=solver, b=b, x=x, dtype=dtype,
                np_dtype=np.float64 if dtype == ti.f64 else np.float32)


@pytest.fixture(scope="module")
def rig64():
    return _rig(ti.f64)


@pytest.fixture(scope="module")
def rig32():
    return _rig(ti.f32)


@pytest.fixture(params=["f64", "f32"])
def rig(request, rig64, rig32):
    return rig64 if request.param == "f64" else rig32


def load(rig, system):
    """Assemble the system's contributions into the rig's matrix (through add_block)."""
    rig["A"].from_numpy({"n_rows": system["n"], "rows": system["rows"], "cols": system["cols"],
                         "blocks": system["blocks"]})


def write_vec(field, v, np_dtype):
    v = np.asarray(v).reshape(-1, B)
    full = np.zeros((field.shape[0], B), np_dtype)
    full[: v.shape[0]] = v
    field.from_numpy(full)


def solve(rig, system, b, x0=None, **options):
    """Solve on the rig; returns (iterations, residual, x (6n,) float64)."""
    n = system["n"]
    write_vec(rig["b"], b, rig["np_dtype"])
    write_vec(rig["x"], np.zeros(n * B) if x0 is None else x0, rig["np_dtype"])
    it, res = rig["solver"].solve(rig["A"], rig["b"], rig["x"], warm_start=x0 is not None,
                                  options=PCGOptions(**options))
    return it, res, rig["x"].to_numpy()[:n].reshape(-1).astype(np.float64)


# ---------------------------------------------------------------------------- assembly


@ti.kernel
def assemble_edges(A: ti.template(), edges: ti.types.ndarray(dtype=ti.i32, ndim=2),
                   Ji: ti.template(), Jj: ti.template(), Jd: ti.template(), n: ti.i32):
    """A warp-solver-style assembly: JᵀJ of every edge term, each added twice at half weight
    (concurrent duplicates), the off-diagonal block through the lower triangle; data terms.
    One add_block call site per loop (each site inlines the hash insertion: compile time)."""
    for e, half, part in ti.ndrange(edges.shape[0], 2, 3):
        i = edges[e, 0]
        j = edges[e, 1]
        a = Ji[e]
        c = Jj[e]
        row = i
        col = i
        if part > 0:
            row = j
            col = i if part == 1 else j
        if part == 2:
            a = c
        if part == 0:
            c = a
        A.add_block(row, col, 0.5 * (c.transpose() @ a))
    for i in range(n):
        d = Jd[i]
        A.add_block(i, i, d.transpose() @ d)


def test_add_block_from_kernel_assembles_numpy_matrix(rig, rng_seed):
    rng = np.random.default_rng(rng_seed)
    system = random_system(rng, 120)
    E = system["edges"].shape[0]
    dt = rig["dtype"]
    Ji = ti.Matrix.field(3, B, ti.f64, shape=E)
    Jj = ti.Matrix.field(3, B, ti.f64, shape=E)
    Jd = ti.Matrix.field(B, B, ti.f64, shape=system["n"])
    Ji.from_numpy(system["Ji"])
    Jj.from_numpy(system["Jj"])
    Jd.from_numpy(system["Jd"])
    A = rig["A"]
    A.clear(system["n"])
    assemble_edges(A, system["edges"].astype(np.int32), Ji, Jj, Jd, system["n"])
    assert A.dropped_additions() == 0
    assert A.num_pairs() == E + system["n"]         # one pair per edge and per node: no duplicates
    d = A.to_numpy()
    assert np.all(d["rows"] <= d["cols"])
    ref = system["A"]
    tol = TOL_F64 if dt == ti.f64 else TOL_F32
    assert np.abs(A.to_dense() - ref).max() <= tol * np.abs(ref).max()
    # A second assembly on the kept pattern doubles nothing and adds no pair.
    A.zero_values()
    assemble_edges(A, system["edges"].astype(np.int32), Ji, Jj, Jd, system["n"])
    assert A.num_pairs() == E + system["n"]
    assert np.abs(A.to_dense() - ref).max() <= tol * np.abs(ref).max()


def test_from_numpy_sums_duplicates_and_transposes(rig, rng_seed):
    rng = np.random.default_rng(rng_seed + 1)
    system = random_system(rng, 60)
    load(rig, system)
    tol = TOL_F64 if rig["dtype"] == ti.f64 else TOL_F32
    ref = system["A"]
    assert np.abs(rig["A"].to_dense() - ref).max() <= tol * np.abs(ref).max()
    assert np.abs(rig["A"].to_dense() - rig["A"].to_dense().T).max() == 0.0
    # to_numpy → from_numpy and from_dense round-trip.
    d = rig["A"].to_numpy()
    dense = rig["A"].to_dense()
    rig["A"].from_numpy(d)
    assert np.array_equal(rig["A"].to_dense(), dense)
    rig["A"].from_dense(dense)
    assert np.array_equal(rig["A"].to_dense(), dense)


def test_concurrent_duplicate_additions(rig64):
    """200 000 additions in one parallel loop onto the 15 pairs of 5 rows (add_blocks_numpy's
    kernel): first touches race, yet every pair must be stored once and sum exactly."""
    A = rig64["A"]
    A.clear(5)
    m = 200000
    t = np.arange(m)
    M = np.zeros((m, B, B))
    M[t, t % B, (t // B) % B] = t % 97
    A.add_blocks_numpy(t % 5, (t // 5) % 5, M)
    ref = np.zeros((5, 5, B, B))
    i, j = t % 5, (t // 5) % 5
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    Mt = np.where((i > j)[:, None, None], np.swapaxes(M, 1, 2), M)
    Mt = np.where((i == j)[:, None, None], 0.5 * (M + np.swapaxes(M, 1, 2)), Mt)
    np.add.at(ref, (lo, hi), Mt)
    off = lo != hi
    ref_full = ref.copy()
    np.add.at(ref_full, (hi[off], lo[off]), np.swapaxes(Mt[off], 1, 2))
    d = A.to_numpy()
    assert A.dropped_additions() == 0
    assert A.num_pairs() == 15                     # every pair of 5 rows, each stored once
    assert sorted(zip(d["rows"].tolist(), d["cols"].tolist())) == [(a, c) for a in range(5) for c in range(a, 5)]
    got = A.to_dense().reshape(5, B, 5, B).transpose(0, 2, 1, 3)
    assert np.abs(got - ref_full).max() <= TOL_F64 * np.abs(ref_full).max()


def test_dropped_additions_are_counted(rig64):
    A = rig64["A"]
    # Indices outside [0, n_rows) store nothing.
    A.clear(10)
    A.add_blocks_numpy([0, 3, 10, -1], [0, 12, 2, 4], np.ones((4, B, B)))
    assert A.dropped_additions() == 3
    assert A.num_pairs() == 1
    # More distinct pairs than capacity_pairs: the first CAP_PAIRS are kept, the rest counted.
    A.clear(CAP_ROWS)
    iu, ju = np.triu_indices(CAP_ROWS)
    m = CAP_PAIRS + 500
    A.add_blocks_numpy(iu[:m], ju[:m], np.ones((m, B, B)))
    assert A.num_pairs() == CAP_PAIRS
    assert A.dropped_additions() == 500
    with pytest.raises(ValueError):
        A.from_numpy({"n_rows": 4, "rows": [0, 5], "cols": [0, 1], "blocks": np.ones((2, B, B))})
    with pytest.raises(ValueError):
        A.clear(CAP_ROWS + 1)


# ---------------------------------------------------------------------------- preconditioner


def _run_twin_kernel(fn, D, dtype):
    m = D.shape[0]
    inp = ti.Matrix.field(B, B, dtype, shape=m)
    out = ti.Matrix.field(B, B, dtype, shape=m)

    @ti.kernel
    def run():
        for i in range(m):
            out[i] = fn(inp[i])

    inp.from_numpy(D)
    run()
    return out.to_numpy().astype(np.float64)


@pytest.mark.parametrize("twin", pcg.TWINS, ids=[t[0] for t in pcg.TWINS])
def test_twin_pair(twin):
    name, ti_fn, np_fn, in_dims, out_shape, scale, domain = twin
    rng = np.random.default_rng(abs(hash(name)) % 2**32)
    D = domain(rng, 257, scale)[0].astype(np.float32)
    got = _run_twin_kernel(ti_fn, D, ti.f32)
    ref = np_fn(D.astype(np.float64))
    assert got.shape == ref.shape == (257,) + out_shape
    assert np.abs(got - ref).max() <= TOL_F32 * np.abs(ref).max()
    assert np.abs(ref[1:] - np.linalg.inv(D[1:].astype(np.float64))).max() <= TOL_F64 * np.abs(ref).max()
    assert np.abs(ref).max() > 0.01


def test_block_inverse_fallbacks_are_finite_and_match_twin():
    rng = np.random.default_rng(7)
    J3 = rng.normal(size=(40, 3, 6))
    rank3 = np.einsum("mki,mkj->mij", J3, J3)                 # PSD, singular: damped branch
    S = rng.normal(size=(40, 6, 6))
    indefinite = S + np.swapaxes(S, 1, 2)                       # diagonal fallback
    half = np.zeros((40, 6, 6))
    half[:, :3, :3] = rank3[:, :3, :3] + np.eye(3)              # 3 zero rows and columns
    zero = np.zeros((1, 6, 6))
    D = np.concatenate([rank3, indefinite, half, zero])
    got = _run_twin_kernel(pcg.ti_spd_block_inverse, D, ti.f64)
    ref = pcg.np_spd_block_inverse(D)
    assert np.all(np.isfinite(got))
    assert np.abs(got - ref).max() <= 1e3 * TOL_F64 * np.abs(ref).max()    # 1/μ ~ 1e5: condition
    assert np.abs(got - np.swapaxes(got, 1, 2)).max() <= TOL_F64 * np.abs(got).max()
    assert np.linalg.eigvalsh(got).min() >= -TOL_F64 * np.abs(got).max()
    assert np.all(got[-1] == 0.0)
    # The damped inverse is (D + μI)⁻¹ with μ = DAMPING_REL · max|D_kk|.
    mu = pcg.DAMPING_REL * np.abs(np.diagonal(rank3, axis1=1, axis2=2)).max(axis=1)
    damped = np.linalg.inv(rank3 + mu[:, None, None] * np.eye(6))
    assert np.abs(got[:40] - damped).max() <= 1e3 * TOL_F64 * np.abs(damped).max()


def test_preconditioner_is_inverse_of_diagonal_blocks(rig, rng_seed):
    rng = np.random.default_rng(rng_seed + 2)
    system = random_system(rng, 80)
    load(rig, system)
    lam = 1e-3
    solve(rig, system, rng.normal(size=80 * B), max_iterations=1, regularization=lam)
    got = rig["solver"].preconditioner_to_numpy()
    dense = rig["A"].to_dense()                 # the matrix as stored (float32 rounding included)
    n = system["n"]
    D = np.stack([dense[B * i:B * i + B, B * i:B * i + B] for i in range(n)]) + lam * np.eye(B)
    ref = np.linalg.inv(D)
    tol = TOL_F64 if rig["dtype"] == ti.f64 else TOL_F32
    assert got.shape == (n, B, B)
    assert np.abs(got - ref).max() <= tol * np.abs(ref).max()


def test_singular_diagonal_blocks_solve_without_nan(rig64, rng_seed):
    """A consistent PSD system with a node that has no terms at all and a node whose rotation
    dofs appear in no term: block-Jacobi falls back, nothing turns NaN, b is still matched."""
    rng = np.random.default_rng(rng_seed + 3)
    n = 40
    system = random_system(rng, n)
    keep = (system["rows"] != 5) & (system["cols"] != 5)          # node 5: no terms
    blocks = system["blocks"].copy()
    for k in np.nonzero((system["rows"] == 9) | (system["cols"] == 9))[0]:
        r, c = system["rows"][k], system["cols"][k]
        if r == 9:
            blocks[k][:3, :] = 0.0                                 # node 9: rotation dofs unused
        if c == 9:
            blocks[k][:, :3] = 0.0
    A = rig64["A"]
    A.from_numpy({"n_rows": n, "rows": system["rows"][keep], "cols": system["cols"][keep], "blocks": blocks[keep]})
    dense = A.to_dense()
    x_true = rng.normal(size=n * B)
    x_true[5 * B:6 * B] = 0.0
    x_true[9 * B:9 * B + 3] = 0.0
    b = dense @ x_true
    it, res, x = solve(rig64, dict(n=n), b, max_iterations=200, tolerance=SOLVE_TOL_F64, regularization=0.0)
    P = rig64["solver"].preconditioner_to_numpy()
    assert np.all(np.isfinite(P)) and np.all(np.isfinite(x))
    assert np.all(P[5] == 0.0)
    assert np.isfinite(P[9]).all() and np.abs(P[9]).max() > 0
    assert rig64["solver"].last_result.converged
    assert rel_residual(dense, x, b) <= RES_FACTOR_F64 * SOLVE_TOL_F64
    assert np.all(x[5 * B:6 * B] == 0.0) and np.all(x[9 * B:9 * B + 3] == 0.0)


# ---------------------------------------------------------------------------- solves


def test_matches_numpy_solve_small(rig64, rng_seed):
    rng = np.random.default_rng(rng_seed + 4)
    for n, lam in ((40, 0.0), (60, 1e-2)):
        system = random_system(rng, n)
        load(rig64, system)
        b = rng.normal(size=n * B)
        it, res, x = solve(rig64, system, b, max_iterations=200, tolerance=1e-13, regularization=lam)
        ref = np.linalg.solve(system["A"] + lam * np.eye(n * B), b)
        assert it > 5
        assert np.abs(x - ref).max() <= TOL_SOLVE_MATCH * np.abs(ref).max()


@pytest.mark.parametrize("ill", [False, True], ids=["well", "ill"])
@pytest.mark.parametrize("n", [40, 300])
def test_cold_and_warm_start(rig, rng_seed, n, ill):
    rng = np.random.default_rng(rng_seed + 5 + n + 1000 * ill)
    system = random_system(rng, n, ill=ill)
    load(rig, system)
    f64 = rig["dtype"] == ti.f64
    tol = SOLVE_TOL_F64 if f64 else SOLVE_TOL_F32
    bound = (RES_FACTOR_F64 if f64 else RES_FACTOR_F32) * tol
    lam = 1e-4
    A = rig["A"].to_dense() + lam * np.eye(n * B)       # the system as the solver holds it
    b = rng.normal(size=n * B)
    it_cold, res_cold, x = solve(rig, system, b, max_iterations=200, tolerance=tol, regularization=lam)
    assert rig["solver"].last_result.converged and not rig["solver"].last_result.breakdown
    assert res_cold <= tol
    assert rel_residual(A, x, b) <= bound
    # Warm start from a perturbed solution (initial residual 1e-4 ‖b‖): fewer iterations, same accuracy.
    d = rng.normal(size=x.shape)
    x0 = x + np.linalg.solve(A, 1e-4 * np.linalg.norm(b) * d / np.linalg.norm(d))
    it_warm, res_warm, xw = solve(rig, system, b, x0=x0, max_iterations=200, tolerance=tol, regularization=lam)
    assert rig["solver"].residual_history()[0] == pytest.approx(1e-4, rel=0.05)
    assert rig["solver"].last_result.converged
    assert it_warm < it_cold
    assert rel_residual(A, xw, b) <= bound


def test_default_iterations_and_reported_residual(rig, rng_seed):
    """10 default iterations: the residual falls about monotonically, and every recorded value is
    the float64 residual of its iterate (a solve stopped after k iterations gives iterate k)."""
    rng = np.random.default_rng(rng_seed + 6)
    n = 100
    system = random_system(rng, n)
    load(rig, system)
    defaults = PCGOptions()
    A = rig["A"].to_dense() + defaults.regularization * np.eye(n * B)
    b = rng.normal(size=n * B)
    it, res, x = solve(rig, system, b, tolerance=1e-9)           # all 10 iterations run
    hist = rig["solver"].residual_history()
    assert it == defaults.max_iterations == 10 and not rig["solver"].last_result.converged
    assert hist.shape == (11,) and hist[0] == pytest.approx(1.0, rel=1e-6)
    assert hist[-1] == pytest.approx(res, rel=1e-6)
    assert hist[-1] < 1e-3 * hist[0]
    assert np.all(hist[1:] <= 1.2 * hist[:-1])                 # CG residuals may rise a little
    assert np.count_nonzero(np.diff(hist) < 0) >= 8
    tol = TOL_RES_DRIFT_F64 if rig["dtype"] == ti.f64 else TOL_RES_DRIFT_F32
    assert abs(rel_residual(A, x, b) - res) <= tol
    for k in (1, 4, 7):
        _, res_k, x_k = solve(rig, system, b, max_iterations=k, tolerance=1e-9)
        assert abs(res_k - hist[k]) <= tol
        assert abs(rel_residual(A, x_k, b) - hist[k]) <= tol


def test_energy_error_decreases_on_ill_system(rig, rng_seed):
    """On badly scaled systems ‖r‖ may jump (CG minimises the A-norm error, not ‖r‖): the error
    ‖x_k − x*‖_A of iterates 0..10 falls strictly, as CG guarantees."""
    rng = np.random.default_rng(rng_seed + 12)
    n = 100
    system = random_system(rng, n, ill=True)
    load(rig, system)
    A = rig["A"].to_dense() + PCGOptions().regularization * np.eye(n * B)
    b = rng.normal(size=n * B)
    x_star = np.linalg.solve(A, b)
    energy = []
    for k in range(11):
        _, _, x_k = solve(rig, system, b, max_iterations=k)
        e = x_k - x_star
        energy.append(np.sqrt(e @ A @ e))
    energy = np.array(energy)
    assert np.all(np.diff(energy) < 0)
    assert energy[-1] < 0.1 * energy[0]


def test_check_every_and_converged_flag(rig64, rng_seed):
    rng = np.random.default_rng(rng_seed + 7)
    n = 60
    system = random_system(rng, n)
    load(rig64, system)
    b = rng.normal(size=n * B)
    it1, res1, _ = solve(rig64, system, b, max_iterations=200, tolerance=1e-8, check_every=1)
    it5, res5, _ = solve(rig64, system, b, max_iterations=200, tolerance=1e-8, check_every=5)
    assert res1 <= 1e-8 and res5 <= 1e-8
    assert it5 % 5 == 0 and it1 <= it5 < it1 + 5
    assert rig64["solver"].residual_history()[it1 - 1] > 1e-8        # it1 is the first to pass
    # tolerance 0 never stops early: every launched iteration counts.
    it0, _, _ = solve(rig64, system, b, max_iterations=7, tolerance=0.0)
    assert it0 == 7


def test_zero_rhs_gives_zero(rig64, rng_seed):
    rng = np.random.default_rng(rng_seed + 8)
    system = random_system(rng, 30)
    load(rig64, system)
    it, res, x = solve(rig64, system, np.zeros(30 * B), x0=rng.normal(size=30 * B))
    assert it == 0 and res == 0.0 and np.all(x == 0.0)


def test_options_validation():
    for bad in (dict(max_iterations=-1), dict(max_iterations=2.5), dict(tolerance=-1.0),
                dict(tolerance=float("nan")), dict(check_every=0), dict(regularization=-1e-3)):
        with pytest.raises(ValueError):
            PCGOptions(**bad).validate()
    assert PCGOptions().validate().max_iterations == 10


# ---------------------------------------------------------------------------- matrix-free


@ti.data_oriented
class DenseJacobianOperator:
    """Matrix-free JᵀJ of a Jacobian stored as (m, n) B-vectors: the protocol without fused funcs."""

    def __init__(self, m, n):
        self.block_size = B
        self.m = m
        self.J = ti.Vector.field(B, ti.f64, shape=(m, n))   # row k, node i: ∂f_k/∂x_i
        self.u = ti.field(ti.f64, shape=m)                  # scratch J x
        self.n_rows = ti.field(ti.i32, shape=())
        self.n_rows[None] = n

    @ti.kernel
    def _kernel_apply(self, x: ti.template(), y: ti.template(), active: ti.template()):
        for k in range(self.m * active[None]):
            s = ti.cast(0.0, ti.f64)
            for i in range(self.n_rows[None]):
                s += self.J[k, i].dot(ti.cast(x[i], ti.f64))
            self.u[k] = s
        for i in range(self.n_rows[None] * active[None]):
            v = ti.Vector.zero(ti.f64, B)
            for k in range(self.m):
                v += self.J[k, i] * self.u[k]
            y[i] = ti.cast(v, y.dtype)

    @ti.kernel
    def _kernel_diagonal(self, out: ti.template()):
        for i in range(self.n_rows[None]):
            D = ti.Matrix.zero(ti.f64, B, B)
            for k in range(self.m):
                D += self.J[k, i].outer_product(self.J[k, i])
            out[i] = ti.cast(D, out.dtype)

    def apply(self, x, y, active):
        self._kernel_apply(x, y, active)

    def diagonal_blocks(self, out):
        self._kernel_diagonal(out)


def _jacobian_of(system):
    """The stacked Jacobian (m, n, 6) of a random_system: edge rows, then data rows."""
    n, edges = system["n"], system["edges"]
    E = edges.shape[0]
    J = np.zeros((3 * E + 6 * n, n, B))
    k = np.arange(3 * E)
    J[k, np.repeat(edges[:, 0], 3)] = system["Ji"].reshape(-1, B)
    J[k, np.repeat(edges[:, 1], 3)] = system["Jj"].reshape(-1, B)
    J[3 * E + np.arange(6 * n), np.repeat(np.arange(n), 6)] = system["Jd"].reshape(-1, B)
    return J


@pytest.fixture(scope="module")
def matrix_free(rng_seed):
    rng = np.random.default_rng(rng_seed + 9)
    system = random_system(rng, 24, min_nb=3, max_nb=5)
    J = _jacobian_of(system)
    op = DenseJacobianOperator(J.shape[0], system["n"])
    op.J.from_numpy(J)
    return dict(op=op, system=system, J=J)


def test_matrix_free_operator_matches_numpy(rig64, matrix_free, rng_seed):
    rng = np.random.default_rng(rng_seed + 10)
    op, system = matrix_free["op"], matrix_free["system"]
    n = system["n"]
    Jm = matrix_free["J"].reshape(matrix_free["J"].shape[0], -1)
    assert np.abs(Jm.T @ Jm - system["A"]).max() <= TOL_F64 * np.abs(system["A"]).max()
    b = rng.normal(size=n * B)
    ref = np.linalg.solve(system["A"], b)
    solver = rig64["solver"]
    write_vec(rig64["b"], b, np.float64)
    write_vec(rig64["x"], np.zeros(n * B), np.float64)
    opts = PCGOptions(max_iterations=200, tolerance=1e-12, regularization=0.0)
    it, res = solver.solve(op, rig64["b"], rig64["x"], options=opts)
    x = rig64["x"].to_numpy()[:n].reshape(-1)
    assert res <= 1e-12 and np.abs(x - ref).max() <= TOL_SOLVE_MATCH * np.abs(ref).max()
    # The preconditioner of the matrix-free operator is the same block-Jacobi.
    D = np.stack([system["A"][B * i:B * i + B, B * i:B * i + B] for i in range(n)])
    assert np.abs(solver.preconditioner_to_numpy() - np.linalg.inv(D)).max() <= TOL_F64 * np.abs(np.linalg.inv(D)).max()
    # b and x fields shorter than the op's rows: reported, nothing written out of bounds.
    short = ti.Vector.field(B, ti.f64, shape=n - 4)
    with pytest.raises(RuntimeError):
        solver.solve(op, short, short, options=PCGOptions(max_iterations=2))
    # Warm start through the operator's apply.
    write_vec(rig64["x"], ref + 1e-4 * rng.normal(size=n * B), np.float64)
    it_w, res_w = solver.solve(op, rig64["b"], rig64["x"], warm_start=True, options=opts)
    x = rig64["x"].to_numpy()[:n].reshape(-1)
    assert it_w < it and rel_residual(system["A"], x, b) <= RES_FACTOR_F64 * 1e-12
    # The same system assembled gives the same solution.
    load(rig64, system)
    _, _, xa = solve(rig64, system, b, max_iterations=200, tolerance=1e-12, regularization=0.0)
    assert np.abs(xa - ref).max() <= TOL_SOLVE_MATCH * np.abs(ref).max()


# ---------------------------------------------------------------------------- no host reads


class _Counter:
    """Counts kernel launches and host reads of fields while active (monkeypatched methods)."""

    def __init__(self, monkeypatch):
        self.launches = 0
        self.reads = 0
        self.on = False
        kernel_call = ti_kernel_impl.Kernel.__call__

        def counted_call(kself, *args, **kwargs):
            if self.on:
                self.launches += 1
            return kernel_call(kself, *args, **kwargs)

        monkeypatch.setattr(ti_kernel_impl.Kernel, "__call__", counted_call)

        def observed(kernel):             # a fast launch (tifusion.fields.oriented)
            if self.on:
                self.launches += 1

        monkeypatch.setattr(oriented, "LAUNCH_OBSERVERS", oriented.LAUNCH_OBSERVERS + [observed])
        for cls in (ScalarField, MatrixField):
            for name in ("__getitem__", "to_numpy"):
                orig = getattr(cls, name)

                def counted(fself, *args, _orig=orig, **kwargs):
                    if self.on:
                        self.reads += 1
                    was, self.on = self.on, False            # count the outer read only
                    try:
                        return _orig(fself, *args, **kwargs)
                    finally:
                        self.on = was

                monkeypatch.setattr(cls, name, counted)

    def run(self, fn):
        self.launches = self.reads = 0
        self.on = True
        try:
            fn()
        finally:
            self.on = False
        return self.launches, self.reads


@pytest.mark.parametrize("kind", ["assembled", "matrix_free"])
def test_no_host_read_inside_the_iteration_loop(rig64, matrix_free, monkeypatch, rng_seed, kind):
    rng = np.random.default_rng(rng_seed + 11)
    system = matrix_free["system"]
    n = system["n"]
    if kind == "assembled":
        load(rig64, system)
        op, per_iteration, setup = rig64["A"], 1, 1
    else:
        op, per_iteration, setup = matrix_free["op"], 2, 3
    write_vec(rig64["b"], rng.normal(size=n * B), np.float64)
    solver = rig64["solver"]
    for k in (2, 9):                                     # compile outside the counted runs
        solver.solve(op, rig64["b"], rig64["x"], options=PCGOptions(max_iterations=k, tolerance=0.0))
    counter = _Counter(monkeypatch)
    counts = {}
    for k in (2, 9):
        opts = PCGOptions(max_iterations=k, tolerance=0.0)
        counts[k] = counter.run(lambda: solver.solve(op, rig64["b"], rig64["x"], options=opts))
    # One host read per solve whatever the iteration count: the final result.
    assert counts[2][1] == counts[9][1] == 1
    # Launches (the read's own copy kernel not counted): set-up + k · per-iteration + finish.
    assert counts[9][0] - counts[2][0] == 7 * per_iteration
    assert counts[2][0] == setup + 2 * per_iteration + 1


# ---------------------------------------------------------------------------- lean iteration


@ti.data_oriented
class _ApplyOnly:
    """The assembled matrix seen through ``apply_func`` / ``diagonal_blocks_func`` only: the
    solver then runs its seven-task iteration instead of the lean four-task one."""

    def __init__(self, matrix):
        self.m = matrix
        self.n_rows = matrix.n_rows
        self.block_size = matrix.block_size

    @ti.func
    def apply_func(self, x: ti.template(), y: ti.template(), active: ti.template()):
        self.m.apply_func(x, y, active)

    @ti.func
    def diagonal_blocks_func(self, out: ti.template()):
        self.m.diagonal_blocks_func(out)


def test_lean_iteration_matches_classic_iterates(rig64, rng_seed):
    """The lean iterations — on a warm start the four-task one (product and pᵀAp in one pass,
    parity-split scalars), on a cold start the two-task one (Chronopoulos–Gear, rows by
    iteration mod 3) — follow the same iterates as the classic one: after 1, 4 and 12
    iterations, cold and warm, the solutions and the residual histories agree within TOL_F64
    (relative), and convergence stops them at the same iteration."""
    rng = np.random.default_rng(rng_seed + 20)
    system = random_system(rng, 120)
    n = system["n"]
    load(rig64, system)
    solver, A = rig64["solver"], rig64["A"]
    assert PCGSolver.is_lean(A) and not PCGSolver.is_lean(_ApplyOnly(A))
    classic = _ApplyOnly(A)
    b = rng.normal(size=n * B)
    x0 = 0.1 * rng.normal(size=n * B)
    for k in (1, 4, 12):
        for warm in (False, True):
            out = {}
            for name, op in (("lean", A), ("classic", classic)):
                write_vec(rig64["b"], b, np.float64)
                write_vec(rig64["x"], x0, np.float64)
                solver.solve(op, rig64["b"], rig64["x"], warm_start=warm,
                             options=PCGOptions(max_iterations=k, tolerance=0.0, regularization=1e-3))
                out[name] = (rig64["x"].to_numpy()[:n].reshape(-1), solver.residual_history(),
                             solver.last_result.iterations)
            (xl, hl, il), (xc, hc, ic) = out["lean"], out["classic"]
            assert il == ic == k
            assert np.abs(xl - xc).max() <= TOL_F64 * np.abs(xc).max()
            assert np.abs(hl - hc).max() <= TOL_F64 * hc.max()
    # Convergence stops both at the same iteration.
    for name, op in (("lean", A), ("classic", classic)):
        write_vec(rig64["b"], b, np.float64)
        solver.solve(op, rig64["b"], rig64["x"], options=PCGOptions(max_iterations=300, tolerance=1e-10))
        out[name] = solver.last_result
    assert out["lean"].converged and out["lean"].iterations == out["classic"].iterations


def _block_threads():
    """Block sizes of the one-block solve to test: 1 thread everywhere (the same arithmetic,
    serially), and on CUDA a warp and the default block."""
    return [1] + ([32, pcg.BLOCK_THREADS] if pcg.block_solve_available() else [])


def test_one_block_solve_matches_classic_iterates(rig, rng_seed):
    """The whole solve in one task (``block_threads``): after 1, 4 and 12 iterations the solution
    and the residual history agree with the classic launch-per-task iteration (TOL_F64 relative in
    float64, 32·TOL_F32 in float32), convergence stops both at the same iteration (float64),
    a converged solve matches numpy's, and b = 0 gives x = 0 at once."""
    rng = np.random.default_rng(rng_seed + 21)
    system = random_system(rng, 120)
    n = system["n"]
    load(rig, system)
    solver, A, npd = rig["solver"], rig["A"], rig["np_dtype"]
    f64 = rig["dtype"] == ti.f64
    tol = TOL_F64 if f64 else 32 * TOL_F32
    classic = _ApplyOnly(A)
    b = rng.normal(size=n * B)

    def run(op, k, bt, tolerance=0.0, rhs=b):
        write_vec(rig["b"], rhs, npd)
        write_vec(rig["x"], np.full(n * B, 7.0), npd)        # ignored: a cold start
        solver.solve(op, rig["b"], rig["x"], options=PCGOptions(max_iterations=k, tolerance=tolerance,
                                                                regularization=1e-3),
                     block_threads=bt)
        return (rig["x"].to_numpy()[:n].reshape(-1).astype(np.float64), solver.residual_history(),
                solver.last_result)

    for bt in _block_threads():
        for k in (1, 4, 12):
            xb, hb, rb = run(A, k, bt)
            xc, hc, rc = run(classic, k, 0)
            assert rb.iterations == rc.iterations == k, bt
            assert np.abs(xb - xc).max() <= tol * np.abs(xc).max(), (bt, k)
            assert np.abs(hb - hc).max() <= tol * hc.max(), (bt, k)
        if f64:
            _, _, rb = run(A, 300, bt, tolerance=1e-10)
            _, _, rc = run(classic, 300, 0, tolerance=1e-10)
            assert rb.converged and not rb.breakdown and rb.iterations == rc.iterations, bt
            xb, _, _ = run(A, 400, bt, tolerance=1e-13)
            ref = np.linalg.solve(rig["A"].to_dense() + 1e-3 * np.eye(n * B), b)
            assert np.abs(xb - ref).max() <= TOL_SOLVE_MATCH * np.abs(ref).max()
        xz, hz, rz = run(A, 10, bt, rhs=np.zeros(n * B))
        assert rz.converged and rz.iterations == 0 and np.all(xz == 0.0) and hz[0] == 0.0


def test_one_block_solve_arguments(rig64):
    with pytest.raises(ValueError, match="power of two"):
        rig64["solver"].solve(rig64["A"], rig64["b"], rig64["x"], block_threads=3)
    with pytest.raises(ValueError, match="shared memory"):
        rig64["solver"].solve(rig64["A"], rig64["b"], rig64["x"], block_threads=1024)   # 72 KiB in f64
    import tifusion.runtime

    limit = tifusion.runtime.max_block_threads
    try:
        tifusion.runtime.max_block_threads = lambda: 256           # a runtime started with max_block_dim 256
        with pytest.raises(ValueError, match="largest thread block"):
            rig64["solver"].solve(rig64["A"], rig64["b"], rig64["x"], block_threads=512)
    finally:
        tifusion.runtime.max_block_threads = limit
    assert pcg.block_solve_shared_bytes(1024, ti.f32) <= pcg.BLOCK_SHARED_LIMIT     # the warp solver's f32
    with pytest.raises(ValueError, match="cold start"):
        rig64["solver"].solve(rig64["A"], rig64["b"], rig64["x"], warm_start=True, block_threads=1)
    if not pcg.block_solve_available():
        with pytest.raises(ValueError, match="CUDA"):
            rig64["solver"].solve(rig64["A"], rig64["b"], rig64["x"], block_threads=32)
