"""Sparse grids in trees of their own, and the SNode-id limit of Taichi's sparse runtime."""

import numpy as np
import pytest
import taichi as ti

from tifusion.fields import sparse
from tifusion.fields.hashgrid import CELL_MEMBERS, PointHashGrid

LAYOUT = (("a", ti.i32, 1), ("b", ti.f32, 3))
RELEASE_LAYOUT = (("z", ti.i32, 1),)
TOPUP_LAYOUT = (("t", ti.f32, 1),)


@pytest.fixture(scope="module", autouse=True)
def early_grids(taichi_runtime):
    """Grids the release test takes, created before any test of the module pushes the SNode ids
    past the limit."""
    sparse.reserve(RELEASE_LAYOUT, 2, 2)
    PointHashGrid.reserve(1, cells_per_axis=16, block_size=4)
    sparse.reserve(TOPUP_LAYOUT, 2, 2, copies=2)
    PointHashGrid.reserve(1, cells_per_axis=32, block_size=4)      # the shared-grid test's


def _many_snodes():
    """Push the program's SNode ids past the limit: five dense trees of a 15×15 matrix field
    (226 SNodes each; one tree may hold at most 1024)."""
    out = []
    for _ in range(5):
        fb = ti.FieldsBuilder()
        m = ti.Matrix.field(15, 15, ti.f32)
        fb.dense(ti.i, 1).place(m)
        fb.finalize()
        out.append(m)
    return out


@ti.kernel
def _touch(block: ti.template(), cell: ti.template(), a: ti.template(), n: ti.i32):
    for i in range(n):
        a[i, 2 * i % 16, 3] = i + 1


@ti.kernel
def _count(cell: ti.template(), a: ti.template()) -> ti.i32:
    c = 0
    for I in ti.grouped(cell):
        c += a[I]
    return c


def test_grid_has_its_own_low_ids():
    g = sparse.cells(LAYOUT, 4, 4)
    assert max(g.ids) < sparse.MAX_SNODE_ID and len(g.ids) == 2 + 1 + 3   # pointer, bitmasked, members
    _touch(g.block_snode, g.cell_snode, g["a"], 5)
    assert _count(g.cell_snode, g["a"]) == sum(range(1, 6))


def test_grid_past_the_limit_is_refused_and_a_reserved_one_is_used():
    sparse.reserve(LAYOUT, 4, 4, copies=1)
    PointHashGrid.reserve(1, cells_per_axis=64, block_size=8)
    assert sparse.reserved(LAYOUT, 4, 4) == 1
    _many_snodes()                                            # every later id is >= 1024
    with pytest.raises(RuntimeError, match="1024"):
        sparse.cells((("c", ti.i32, 1),), 4, 4)             # a layout nobody reserved
    g = sparse.cells(LAYOUT, 4, 4)                           # the reservation, ids still low
    assert sparse.reserved(LAYOUT, 4, 4) == 0 and max(g.ids) < sparse.MAX_SNODE_ID
    _touch(g.block_snode, g.cell_snode, g["a"], 4)
    assert _count(g.cell_snode, g["a"]) == 1 + 2 + 3 + 4
    # a point grid built now takes its reserved cells and works
    grid = PointHashGrid(16, cells_per_axis=64, block_size=8)
    assert sparse.reserved(CELL_MEMBERS, 8, 8) == 0
    pts = ti.Vector.field(3, ti.f32, shape=16)
    pts.from_numpy(np.random.default_rng(0).uniform(0, 1, (16, 3)).astype(np.float32))
    grid.build(pts, 16, 0.25)
    assert int(grid.count[None]) == 16
    with pytest.raises(RuntimeError, match="reserve"):
        PointHashGrid(16, cells_per_axis=64, block_size=8)    # none left: refused, not corrupted


def test_released_grid_serves_the_next_request():
    """``release`` hands a grid back: the next request of its layout gets that very grid, and a
    point grid built on it bins its points as a fresh one does."""
    layout = RELEASE_LAYOUT
    g = sparse.cells(layout, 2, 2)
    sparse.release(g)
    sparse.release(g)                                        # twice: still one entry
    assert sparse.reserved(layout, 2, 2) == 1 and sparse.cells(layout, 2, 2) is g
    pts = ti.Vector.field(3, ti.f32, shape=32)
    pts.from_numpy(np.random.default_rng(1).uniform(0, 1, (32, 3)).astype(np.float32))
    first = PointHashGrid(32, cells_per_axis=16, block_size=4)
    first.build(pts, 32, 0.2)
    first.release()
    second = PointHashGrid(32, cells_per_axis=16, block_size=4)
    assert second.cell_count is first.cell_count
    second.build(pts, 20, 0.2)
    assert int(second.count[None]) == 20 and int(second.n_cells[None]) > 0


def test_reserve_tops_up_to_the_count_asked():
    """reserve creates only the grids missing from the free ones: a released grid counts, so a
    second owner that reserves again (a new engine, after the ids passed the limit) builds
    nothing, where building would be refused."""
    _many_snodes()
    assert sparse.reserved(TOPUP_LAYOUT, 2, 2) == 2
    sparse.reserve(TOPUP_LAYOUT, 2, 2, copies=2)         # both free already: nothing is built
    sparse.reserve(TOPUP_LAYOUT, 2, 2, copies=1)
    assert sparse.reserved(TOPUP_LAYOUT, 2, 2) == 2
    g = sparse.cells(TOPUP_LAYOUT, 2, 2)
    assert sparse.reserved(TOPUP_LAYOUT, 2, 2) == 1
    with pytest.raises(RuntimeError, match="1024"):
        sparse.reserve(TOPUP_LAYOUT, 2, 2, copies=2)     # one missing, and past the limit
    sparse.release(g)
    sparse.reserve(TOPUP_LAYOUT, 2, 2, copies=2)         # the released one counts
    assert sparse.reserved(TOPUP_LAYOUT, 2, 2) == 2


@ti.kernel
def _claim_all(claims: ti.template(), blocks: ti.types.ndarray(dtype=ti.i32, ndim=2),
               won: ti.types.ndarray(dtype=ti.i32, ndim=1), nb: ti.i32):
    for t in range(blocks.shape[0]):
        b = ti.Vector([blocks[t, 0], blocks[t, 1], blocks[t, 2]])
        won[t] = sparse.ti_claim_block(claims, b, nb)


@ti.kernel
def _clear_listed(claims: ti.template(), blocks: ti.types.ndarray(dtype=ti.i32, ndim=2), nb: ti.i32):
    for t in range(blocks.shape[0]):
        sparse.ti_clear_claim(claims, ti.Vector([blocks[t, 0], blocks[t, 1], blocks[t, 2]]), nb)


def test_block_claims_one_winner_per_block_and_clear(rng_seed):
    """Many threads claiming repeated blocks: exactly one winner per distinct block (numpy's
    unique), bits = the blocks' linear indices; clearing the claimed blocks' words zeroes all."""
    nb = 12
    claims = sparse.claim_field(nb)
    assert claims.shape == (-(-nb ** 3 // 32),)
    rng = np.random.default_rng(rng_seed)
    distinct = rng.choice(nb ** 3, size=300, replace=False)
    lin = rng.choice(distinct, size=5000)
    blocks = np.stack([lin // (nb * nb), lin // nb % nb, lin % nb], 1).astype(np.int32)
    won = np.zeros(len(lin), np.int32)
    _claim_all(claims, blocks, won, nb)
    winners = lin[won == 1]
    assert len(winners) == len(np.unique(lin)) and set(winners) == set(lin)
    bits = np.unpackbits(claims.to_numpy().view(np.uint8), bitorder="little")
    assert set(np.nonzero(bits)[0]) == set(lin)
    again = np.zeros(len(lin), np.int32)
    _claim_all(claims, blocks, again, nb)
    assert again.sum() == 0
    _clear_listed(claims, blocks[won == 1], nb)
    assert not claims.to_numpy().any()


def _np_cell_counts(p, origin, h):
    """{cell (3,) tuple: points} of points p (n, 3) for a grid at origin with cell edge h, float64."""
    c = np.floor((p.astype(np.float64) - origin.astype(np.float64)) / float(h)).astype(np.int64)
    keys, counts = np.unique(c, axis=0, return_counts=True)
    return {tuple(k): int(n) for k, n in zip(keys, counts)}


def _grid_cell_counts(d):
    return {tuple(int(v) for v in c): int(n) for c, n in zip(d["cells"], d["cell_count"])}


def test_shared_point_grids_take_turns(rng_seed):
    """Grids built with one ``shared`` name use one sparse tree: each build takes it over (its
    cells then hold exactly its points, against numpy's binning), a grid rebuilt over by another
    refuses to be read until built again, and releasing a shared grid keeps it its name's."""
    rng = np.random.default_rng(rng_seed + 30)
    a = PointHashGrid(400, cells_per_axis=32, block_size=4, shared="turns")
    b = PointHashGrid(250, cells_per_axis=32, block_size=4, shared="turns")
    assert a.shared == "turns" and a.cell_count is b.cell_count and a._block_claim is b._block_claim
    pa = rng.uniform(-0.3, 0.3, (400, 3)).astype(np.float32)
    pb = rng.uniform(0.5, 1.4, (250, 3)).astype(np.float32) * np.float32([1.0, 0.5, 2.0])
    fa = ti.Vector.field(3, ti.f32, shape=400)
    fb = ti.Vector.field(3, ti.f32, shape=250)
    fa.from_numpy(pa)
    fb.from_numpy(pb)
    for turn in range(2):
        a.build(fa, 400, 0.05)
        da = a.to_numpy()
        assert _grid_cell_counts(da) == _np_cell_counts(pa, da["origin"], da["cell_size"])
        b.build(fb, 250, 0.07)
        with pytest.raises(RuntimeError, match="shared"):
            a.to_numpy()
        db = b.to_numpy()
        assert _grid_cell_counts(db) == _np_cell_counts(pb, db["origin"], db["cell_size"])
    b.release()
    c = PointHashGrid(100, cells_per_axis=32, block_size=4, shared="turns")
    assert c.cell_count is a.cell_count
