"""The body solvers' damped dense Cholesky step against its float64 numpy twin.

The serial solve runs on every backend; the one-block version (``block=True``) only compiles
on CUDA and is tested there (``pytest --arch cuda``), at sizes below, at, and above the block's
thread count."""

import numpy as np
import pytest
import taichi as ti

from tifusion.solvers.dense_cholesky import (SOLVE_BLOCK, _block_solve_global, block_solve_available, block_solve_works,
                                             compact_solve_shared_bytes, compact_solve_sizes, np_masked_cholesky_solve,
                                             ti_block_masked_cholesky_solve, ti_compact_ldl_solve,
                                             ti_masked_cholesky_solve)

TOL_F64 = 1e-9
U = 24


@ti.data_oriented
class _Rig:
    def __init__(self, n=U, block=False):
        self.n = n
        self.block = block
        self.A = ti.field(ti.f64, shape=(n, n))
        self.g = ti.field(ti.f64, shape=n)
        self.L = ti.field(ti.f64, shape=(n, n))
        self.delta = ti.field(ti.f64, shape=n)
        self.active = ti.field(ti.i32, shape=n)
        self.ok = ti.field(ti.i32, shape=())
        self.flag = ti.field(ti.i32, shape=())

    @ti.kernel
    def solve(self, lam: ti.f64, floor: ti.f64, eps: ti.f64):
        n = ti.static(self.n)
        if ti.static(self.block):
            ti.loop_config(block_dim=SOLVE_BLOCK)
            for t in range(SOLVE_BLOCK):
                ok = ti_block_masked_cholesky_solve(t, SOLVE_BLOCK, self.A, self.g, self.active, self.L,
                                                    self.delta, n, lam, floor, eps, self.flag)
                if t == 0:
                    self.ok[None] = ok
        else:
            for _ in range(1):
                self.ok[None] = ti_masked_cholesky_solve(self.A, self.g, self.active, self.L, self.delta, n,
                                                         lam, floor, eps)


@pytest.fixture(scope="module")
def rig():
    return _Rig()


@pytest.fixture(scope="module")
def block_rigs():
    if not block_solve_available():
        pytest.skip("the one-block solve compiles on CUDA only (run with --arch cuda)")
    return {n: _Rig(n, block=True) for n in (7, SOLVE_BLOCK, 106, 150)}


@pytest.mark.parametrize("n", [7, SOLVE_BLOCK, 106, 150])
def test_block_solve_matches_numpy(block_rigs, n):
    _check_against_numpy(block_rigs[n], n, seed=n)


def _check_against_numpy(rig, n, seed, factor=False):
    """Step (and with ``factor`` the lower-triangular factor) against numpy with held unknowns
    and damping, then an indefinite system refused with a zero step."""
    rng = np.random.default_rng(seed)
    J = rng.normal(size=(3 * n, n))
    A = J.T @ J
    g = rng.normal(size=n)
    active = (rng.random(n) > 0.2).astype(np.int32)
    if n == 1:
        active[:] = 1
    for lam, floor, eps in ((0.0, 0.0, 0.0), (0.3, 1e-4, 1e-12)):
        rig.A.from_numpy(A)
        rig.g.from_numpy(g)
        rig.active.from_numpy(active)
        rig.L.from_numpy(np.zeros((n, n)))
        rig.solve(lam, floor, eps)
        ref, ok = np_masked_cholesky_solve(A, g, active, lam, floor, eps)
        d = rig.delta.to_numpy()
        assert ok == 1 and rig.ok[None] == 1
        assert np.abs(d - ref).max() <= TOL_F64 * np.abs(ref).max()
        assert np.all(d[active == 0] == 0.0)
        if factor:
            M = np.where(np.outer(active, active) != 0, A, 0.0)
            M[np.diag_indices(n)] = np.where(active != 0, np.diag(A) + lam * (np.diag(A) + floor) + eps, 1.0)
            Lref = np.linalg.cholesky(M)
            np.testing.assert_allclose(np.tril(rig.L.to_numpy()), Lref, rtol=0, atol=TOL_F64 * np.abs(Lref).max())
    bad = np.eye(n)
    bad[n // 2, n // 2] = -1.0
    rig.A.from_numpy(bad)
    rig.active.from_numpy(np.ones(n, np.int32))
    rig.solve(0.0, 0.0, 0.0)
    assert rig.ok[None] == 0 and np.all(rig.delta.to_numpy() == 0.0)


def test_block_solve_self_check():
    """The body solvers' runtime check: True on CUDA (where the tests above pass), False (no
    check run, the one-thread solve used) elsewhere."""
    assert block_solve_works(106) is block_solve_available()


@pytest.mark.parametrize("lam, floor, eps", [(0.0, 0.0, 0.0), (1e-3, 0.0, 1e-12), (0.3, 1e-4, 0.0)])
def test_matches_numpy_with_held_unknowns(rig, lam, floor, eps):
    rng = np.random.default_rng(5)
    J = rng.normal(size=(3 * U, U))
    A = J.T @ J
    g = rng.normal(size=U)
    active = (rng.random(U) > 0.25).astype(np.int32)
    rig.A.from_numpy(A)
    rig.g.from_numpy(g)
    rig.active.from_numpy(active)
    rig.solve(lam, floor, eps)
    ref, ok = np_masked_cholesky_solve(A, g, active, lam, floor, eps)
    d = rig.delta.to_numpy()
    assert ok == 1 and rig.ok[None] == 1
    assert np.abs(d - ref).max() <= TOL_F64 * np.abs(ref).max()
    assert np.all(d[active == 0] == 0.0)


def test_indefinite_system_is_refused(rig):
    A = np.eye(U)
    A[3, 3] = -1.0
    rig.A.from_numpy(A)
    rig.g.from_numpy(np.ones(U))
    rig.active.from_numpy(np.ones(U, np.int32))
    rig.solve(0.0, 0.0, 0.0)
    assert rig.ok[None] == 0 and np.all(rig.delta.to_numpy() == 0.0)
    assert np_masked_cholesky_solve(A, np.ones(U), np.ones(U), 0.0, 0.0, 0.0)[1] == 0


@ti.data_oriented
class _CompactRig(_Rig):
    """The compact one-barrier-per-column solve (the shared-memory path's code) run by ONE thread
    on scratch fields: every phase in order, so its index arithmetic is checked on any backend."""

    def __init__(self, n):
        super().__init__(n)
        ns, nv, ni = compact_solve_sizes(n)
        self.S = ti.field(ti.f64, shape=ns)
        self.B = ti.field(ti.f64, shape=nv)
        self.X = ti.field(ti.f64, shape=nv)
        self.P = ti.field(ti.i32, shape=ni)
        self.Q = ti.field(ti.i32, shape=ni)

    @ti.kernel
    def solve(self, lam: ti.f64, floor: ti.f64, eps: ti.f64):
        n = ti.static(self.n)
        for t in range(1):
            self.ok[None] = ti_compact_ldl_solve(t, 1, self.S, self.B, self.X, self.P, self.Q, self.A, self.g,
                                                 self.active, self.L, self.delta, n, lam, floor, eps)


@pytest.fixture(scope="module")
def compact_rigs():
    return {n: _CompactRig(n) for n in (1, 7, 106)}


@ti.data_oriented
class _GlobalRig(_Rig):
    """The one-block solve's global-memory path run by ONE thread (its barriers are no-ops), so
    its column steps, the skipped held columns and both triangular solves are checked on any
    backend."""

    @ti.kernel
    def solve(self, lam: ti.f64, floor: ti.f64, eps: ti.f64):
        n = ti.static(self.n)
        for t in range(1):
            self.ok[None] = _block_solve_global(t, 1, self.A, self.g, self.active, self.L, self.delta, n, lam,
                                                floor, eps, self.flag)


@pytest.mark.parametrize("n", [1, 7, 40])
def test_global_path_matches_numpy(n):
    _check_against_numpy(_GlobalRig(n), n, seed=200 + n, factor=True)


@pytest.mark.parametrize("n", [1, 7, 106])
def test_compact_solve_matches_numpy(compact_rigs, n):
    """Step, factor (lower triangle, held unknowns' rows the identity's) and verdict of the
    compact solve against numpy, with held unknowns and damping; an indefinite system is
    refused with a zero step."""
    _check_against_numpy(compact_rigs[n], n, seed=100 + n, factor=True)


def test_compact_solve_everything_held(compact_rigs):
    """Every unknown held: a zero step, the identity factor, status 1."""
    rig = compact_rigs[7]
    rig.A.from_numpy(np.full((7, 7), 3.0))
    rig.g.from_numpy(np.ones(7))
    rig.active.from_numpy(np.zeros(7, np.int32))
    rig.solve(0.1, 0.0, 0.0)
    assert rig.ok[None] == 1
    assert np.all(rig.delta.to_numpy() == 0.0)
    np.testing.assert_array_equal(np.tril(rig.L.to_numpy()), np.eye(7))


def test_compact_solve_fits_the_shared_memory_at_the_body_size():
    """The built-in body's 106 unknowns take the shared path (48 KiB of static shared memory)."""
    assert compact_solve_shared_bytes(106) <= 48 * 1024 < compact_solve_shared_bytes(108)


def test_tiled_normal_equations_self_check():
    """The body fit's runtime check of the tiled normal equations passes: on CUDA by the blocks
    it uses (256 threads, 32-row tiles) against numpy; off CUDA it is not run (True), and its
    comparison itself is run here with the tiles in one thread (held unknowns, a gap in the rows,
    a partial last tile)."""
    from tifusion.solvers.dense_cholesky import _check_tiled, tiled_normal_equations_works

    assert tiled_normal_equations_works(106, 256, 32)
    assert _check_tiled(106, 1, 32) == (True, "agrees with numpy")
    assert _check_tiled(7, 1, 16)[0]


def test_block_solve_check_falls_back_to_the_global_path(monkeypatch):
    """A shared-memory path that fails its check makes the check take the global path (and
    pass when that agrees); when both fail the solvers are told to use the one-thread solve."""
    import tifusion.solvers.dense_cholesky as dc

    calls = []

    def fake_check(n):
        calls.append(dc.SHARED_MAX_UNKNOWNS)
        return (dc.SHARED_MAX_UNKNOWNS == 0), "fake"

    monkeypatch.setattr(dc, "block_solve_available", lambda: True)
    monkeypatch.setattr(dc, "_check_block_solve", fake_check)
    monkeypatch.setattr(dc, "_BLOCK_VERIFIED", {})
    monkeypatch.setattr(dc, "SHARED_MAX_UNKNOWNS", dc.SHARED_LIMIT)
    assert dc.block_solve_works(50) is True
    assert calls == [dc.SHARED_LIMIT, 0] and dc.SHARED_MAX_UNKNOWNS == 0
    monkeypatch.setattr(dc, "_check_block_solve", lambda n: (False, "fake"))
    monkeypatch.setattr(dc, "_BLOCK_VERIFIED", {})
    assert dc.block_solve_works(50) is False
