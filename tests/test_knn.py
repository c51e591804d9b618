"""Body KNN on the pointer → bitmasked hash grid, against scipy's cKDTree in float64.

All cases share one grid, one set of query/output fields and so one compile of each kernel;
point sets are written into the first rows of fixed-capacity fields.
"""

import logging

import numpy as np
import pytest
import taichi as ti
from scipy.spatial import cKDTree

from conftest import TOL_F32
from tifusion.fields.hashgrid import PointHashGrid, default_cell_size
from tifusion.solvers.knn import (K_NEIGHBOURS, NEAREST_CHUNK, WEIGHT_EPS_M2, BodyKNN, KNNOptions,
                                  KNNOutputs, NearestPoint, knn_numpy)

# Distances: float32 kernel against float64 on the same float32 inputs, metres. The relative
# part covers the float32 rounding of |p - q| for the far queries (a few metres).
TOL_DIST_M = 1e-6
TOL_DIST_REL = 4e-7
# Reference distances closer than this are treated as ties: their order and identity may differ.
TIE_M = 1e-5
# The on-body flag is only checked away from the threshold by this much, metres.
TOL_THRESHOLD_M = 1e-6

POINT_CAP = 8192
QUERY_CAP = 20000


# ---------------------------------------------------------------------------- data


def sphere_points(n, radius=0.5, centre=(0.0, 0.0, 0.0)):
    """Fibonacci lattice on a sphere: surface-like, about sqrt(4π/n)·radius spacing."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (1.0 + 5.0 ** 0.5) * i
    rxy = np.sqrt(1.0 - z * z)
    p = np.stack([rxy * np.cos(phi), rxy * np.sin(phi), z], axis=1) * radius + np.asarray(centre)
    return p.astype(np.float32)


def torus_points(n_major, n_minor, big_r=0.6, small_r=0.2, rng=None):
    """Jittered parameter grid on a torus around z."""
    u, v = np.meshgrid(np.arange(n_major), np.arange(n_minor), indexing="ij")
    u = (u.ravel() + rng.uniform(-0.3, 0.3, u.size)) * 2 * np.pi / n_major
    v = (v.ravel() + rng.uniform(-0.3, 0.3, v.size)) * 2 * np.pi / n_minor
    p = np.stack([(big_r + small_r * np.cos(v)) * np.cos(u), (big_r + small_r * np.cos(v)) * np.sin(u),
                  small_r * np.sin(v)], axis=1)
    return p.astype(np.float32)


def sphere_shell_queries(m, rng, radius, lo, hi):
    """Queries at signed distance in [lo, hi] metres from a sphere of the given radius."""
    d = rng.normal(size=(m, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return (d * (radius + rng.uniform(lo, hi, (m, 1)))).astype(np.float32)


# ---------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def rig():
    """One BodyKNN, point/query fields and outputs for the whole module (one compile each)."""
    knn = BodyKNN(POINT_CAP, cell_parallel_capacity=QUERY_CAP)
    points = ti.Vector.field(3, ti.f32, shape=POINT_CAP, layout=ti.Layout.SOA)
    queries = ti.Vector.field(3, ti.f32, shape=QUERY_CAP, layout=ti.Layout.SOA)
    out = KNNOutputs(QUERY_CAP)
    return dict(knn=knn, points=points, queries=queries, out=out)


KERNELS = ["query_parallel", "cell_parallel"]


@pytest.fixture(params=KERNELS)
def kernel(request):
    """Which query kernel runs: both must meet the same contract."""
    return request.param


def opts(kernel, **kw):
    """KNNOptions that force the given kernel for any query count up to QUERY_CAP."""
    return KNNOptions(cell_parallel_max=0 if kernel == "query_parallel" else QUERY_CAP, **kw)


def _write(field, arr):
    full = np.zeros((field.shape[0], 3), np.float32)
    full[:len(arr)] = arr
    field.from_numpy(full)


def run(rig, p, q, options=None, cell_size=None, build=True):
    """Build on p (unless build=False) and query all of q; numpy results sliced to len(q)."""
    knn = rig["knn"]
    knn.options = options or opts("query_parallel")
    if build:
        _write(rig["points"], p)
        knn.build(rig["points"], len(p), cell_size)
    _write(rig["queries"], q)
    knn.query(rig["queries"], len(q), *rig["out"].fields())
    return rig["out"].to_numpy(len(q))


def reference(p, q, max_distance=None):
    """cKDTree on float64 copies of the float32 inputs: 5 nearest (the 5th detects ties)."""
    tree = cKDTree(p.astype(np.float64))
    ub = np.inf if max_distance is None else max_distance
    d, i = tree.query(q.astype(np.float64), k=K_NEIGHBOURS + 1, distance_upper_bound=ub)
    return d, i


def assert_knn_matches(res, p, q, threshold=0.125, max_distance=None, min_distinct=0.9):
    """Distances, index sets (where distinct), weights and on_body against the float64 reference."""
    d_ref, i_ref = reference(p, q, max_distance)
    d4 = d_ref[:, :K_NEIGHBOURS]
    valid_ref = np.isfinite(d4)
    if max_distance is not None:
        border = np.abs(d4 - max_distance) < TOL_DIST_M + TOL_DIST_REL * max_distance
    else:
        border = np.zeros_like(valid_ref)
    check = ~border
    valid = res["idx"] >= 0

    # Padding exactly where the reference has no neighbour.
    np.testing.assert_array_equal(valid[check], valid_ref[check])
    assert np.all(np.isinf(res["dist"][~valid])) and np.all(res["weights"][~valid] == 0.0)
    both = valid & valid_ref & check
    tol = TOL_DIST_M + TOL_DIST_REL * np.where(both, d4, 0.0)
    err = np.zeros_like(d4)
    err[both] = np.abs(res["dist"][both] - d4[both])
    assert np.all(err <= tol), f"distance error {err.max():.3g} m > tolerance"

    # Every reported distance belongs to the reported index.
    pv = p.astype(np.float64)[np.where(valid, res["idx"], 0)]
    d_own = np.linalg.norm(pv - q.astype(np.float64)[:, None, :], axis=2)
    err_own = np.abs(np.where(valid, res["dist"] - d_own, 0.0))
    assert np.all(err_own <= TOL_DIST_M + TOL_DIST_REL * np.where(valid, d_own, 0.0))

    # Identity of each slot whose reference distance is apart from both neighbours' by TIE_M.
    d5 = np.where(np.isfinite(d_ref), d_ref, 1e30)
    gap_prev = np.concatenate([np.full((len(q), 1), np.inf), np.diff(d5[:, :K_NEIGHBOURS], axis=1)], axis=1)
    gap_next = np.diff(d5, axis=1)
    distinct = (np.minimum(gap_prev, gap_next) > TIE_M) & valid_ref & check
    assert distinct.mean() >= min_distinct * (valid_ref & check).mean(), "test data is tie-ridden"
    np.testing.assert_array_equal(res["idx"][distinct], i_ref[:, :K_NEIGHBOURS][distinct])

    # Weights: normalised inverse squared distance over the valid slots, in float64.
    inv = np.where(valid_ref, 1.0 / (np.where(valid_ref, d4, 1.0) ** 2 + WEIGHT_EPS_M2), 0.0)
    s = inv.sum(axis=1, keepdims=True)
    w_ref = np.divide(inv, s, out=np.zeros_like(inv), where=s > 0)
    rows = check.all(axis=1)
    np.testing.assert_allclose(res["weights"][rows], w_ref[rows], rtol=0, atol=TOL_F32)

    # on_body: nearest distance below the threshold, except right at it.
    d0 = np.where(valid_ref[:, 0], d4[:, 0], np.inf)
    flag_ref = (d0 < threshold).astype(np.int32)
    sure = (np.abs(d0 - threshold) >= TOL_THRESHOLD_M) & rows
    np.testing.assert_array_equal(res["on_body"][sure], flag_ref[sure])
    return d_ref


# ---------------------------------------------------------------------------- cases


def test_uniform_box(rig, kernel, rng_seed):
    rng = np.random.default_rng(rng_seed)
    p = rng.uniform(-1.0, 1.0, (5000, 3)).astype(np.float32)
    q = rng.uniform(-1.1, 1.1, (20000, 3)).astype(np.float32)
    res = run(rig, p, q, opts(kernel))
    assert_knn_matches(res, p, q)
    g = rig["knn"].grid.to_numpy()
    extent = p.max(0) - p.min(0)
    assert abs(g["cell_size"] - default_cell_size(extent, len(p))) <= TOL_F32 * g["cell_size"]
    assert not g["cell_size_enlarged"]


def test_sphere_surface_body_like(rig, kernel, rng_seed):
    rng = np.random.default_rng(rng_seed + 1)
    p = sphere_points(5000, radius=0.5)
    q = sphere_shell_queries(20000, rng, 0.5, -0.05, 0.05)
    res = run(rig, p, q, opts(kernel))
    assert_knn_matches(res, p, q)
    assert res["on_body"].all()   # every query within 5 cm of the surface


def test_torus_surface_on_body_mix(rig, kernel, rng_seed):
    rng = np.random.default_rng(rng_seed + 2)
    p = torus_points(120, 50, rng=rng)
    # Points of the surface pushed along random directions by up to 0.3 m: both flag values.
    base = p[rng.integers(0, len(p), 15000)]
    dirs = rng.normal(size=base.shape)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    q = (base + dirs * rng.uniform(0.0, 0.3, (len(base), 1))).astype(np.float32)
    res = run(rig, p, q, opts(kernel, on_body_threshold=0.06))
    assert_knn_matches(res, p, q, threshold=0.06)
    assert 0.1 < res["on_body"].mean() < 0.9


def test_far_queries_fallback_exact(rig, kernel, rng_seed):
    rng = np.random.default_rng(rng_seed + 3)
    p = sphere_points(6000, radius=0.5)
    q = sphere_shell_queries(2000, rng, 0.5, 1.5, 4.5)    # 2..5 m from the centre
    res = run(rig, p, q, opts(kernel))
    assert_knn_matches(res, p, q)
    assert not res["on_body"].any()


def test_rings_exhausted_fallback_exact(rig, kernel, rng_seed):
    """max_rings = 0: almost every query leaves its own cell unsettled and scans all points."""
    rng = np.random.default_rng(rng_seed + 4)
    p = rng.uniform(-0.5, 0.5, (3000, 3)).astype(np.float32)
    q = rng.uniform(-0.6, 0.6, (3000, 3)).astype(np.float32)
    assert_knn_matches(run(rig, p, q, opts(kernel, max_rings=0)), p, q)


def test_queries_outside_grid_domain(rig, kernel, rng_seed):
    rng = np.random.default_rng(rng_seed + 5)
    p = rng.uniform(-1.0, 1.0, (4000, 3)).astype(np.float32)
    # 1 cm cells: the 256-cell domain spans [origin, origin + 2.56 m) per axis.
    q = rng.uniform(-1.0, 1.0, (6000, 3)).astype(np.float32)
    axis = rng.integers(0, 3, len(q))
    side = rng.choice([-1.0, 1.0], len(q))
    q[np.arange(len(q)), axis] = side * (1.0 + rng.uniform(0.0, 0.8, len(q)))
    res = run(rig, p, q, opts(kernel), cell_size=0.01)
    g = rig["knn"].grid.to_numpy()
    assert g["cell_size"] == np.float32(0.01) and not g["cell_size_enlarged"]
    top = g["origin"] + 256 * g["cell_size"]
    outside = np.any((q < g["origin"]) | (q >= top), axis=1)
    assert outside.mean() > 0.6
    assert_knn_matches(res, p, q)


@pytest.mark.parametrize("n", [0, 1, 2, 3])
def test_tiny_point_sets(n, rng_seed):
    rng = np.random.default_rng(rng_seed + 6 + n)
    p = rng.uniform(-0.2, 0.2, (n, 3)).astype(np.float32)
    q = rng.uniform(-0.5, 0.5, (50, 3)).astype(np.float32)
    res = knn_numpy(p, q)
    assert np.all((res["idx"] >= 0).sum(axis=1) == n)
    assert np.all(res["idx"][:, n:] == -1) and np.all(np.isinf(res["dist"][:, n:]))
    if n == 0:
        assert np.all(res["weights"] == 0.0) and not res["on_body"].any()
    else:
        np.testing.assert_allclose(res["weights"].sum(axis=1), 1.0, rtol=0, atol=TOL_F32)
        d_ref = np.linalg.norm(q[:, None, :].astype(np.float64) - p[None].astype(np.float64), axis=2)
        np.testing.assert_allclose(res["dist"][:, :n], np.sort(d_ref, axis=1), rtol=0, atol=TOL_DIST_M)
        np.testing.assert_array_equal(res["idx"][:, :n], np.argsort(d_ref, axis=1))
        assert_knn_matches(res, p, q)


def _sentinel(n):
    """Output rows no query may write: a ``KNNOutputs.to_numpy`` dict of impossible values."""
    return {"idx": np.full((n, 4), -7, np.int32), "weights": np.full((n, 4), 7.0, np.float32),
            "dist": np.full((n, 4), -7.0, np.float32), "on_body": np.full(n, 7, np.int32)}


def test_query_range_matches_full_and_leaves_rest(rig, kernel, rng_seed):
    rng = np.random.default_rng(rng_seed + 10)
    p = sphere_points(6890, radius=0.4)
    q = sphere_shell_queries(5000, rng, 0.4, -0.05, 0.2)
    full = run(rig, p, q, opts(kernel))
    out = rig["out"]
    sentinel = _sentinel(5000)
    out.from_numpy(sentinel)
    start, count = 1234, 100
    rig["knn"].query_range(rig["queries"], start, count, *out.fields())
    got = out.to_numpy(5000)
    inside = np.zeros(5000, bool)
    inside[start:start + count] = True
    for key in ("idx", "weights", "dist", "on_body"):
        np.testing.assert_array_equal(got[key][inside], full[key][inside])
        np.testing.assert_array_equal(got[key][~inside], sentinel[key][~inside])
    # The appended surfels of a frame: the last rows.
    rig["knn"].query_range(rig["queries"], 4900, 100, *out.fields())
    got = out.to_numpy(5000)
    for key in ("idx", "weights", "dist", "on_body"):
        np.testing.assert_array_equal(got[key][4900:], full[key][4900:])
    with pytest.raises(ValueError):
        rig["knn"].query_range(rig["queries"], QUERY_CAP - 10, 11, *out.fields())


def test_vec4_queries_use_their_xyz(rig, kernel, rng_seed):
    """A vec4 query field (the surfels' position + confidence records, queried in place): the
    results of the vec3 query of the same xyz on a row range, for the grid kernels and the scan."""
    rng = np.random.default_rng(rng_seed + 11)
    p = sphere_points(6890, radius=0.4)
    q = sphere_shell_queries(3000, rng, 0.4, -0.05, 0.2)
    full = run(rig, p, q, opts(kernel))
    q4 = ti.Vector.field(4, ti.f32, shape=QUERY_CAP, layout=ti.Layout.SOA)
    arr = np.zeros((QUERY_CAP, 4), np.float32)
    arr[:len(q), :3] = q
    arr[:, 3] = rng.uniform(-5.0, 5.0, QUERY_CAP)          # the confidence: must be ignored
    q4.from_numpy(arr)
    knn, out = rig["knn"], rig["out"]
    start, count = 200, 2000
    for scan in (False, True):
        out.from_numpy(_sentinel(3000))
        if scan:
            knn.query_range_scan(rig["points"], len(p), q4, start, count, *out.fields())
        else:
            knn.query_range(q4, start, count, *out.fields())
        got = out.to_numpy(3000)
        for key in ("idx", "on_body"):
            np.testing.assert_array_equal(got[key][start:start + count], full[key][start:start + count])
        for key in ("weights", "dist"):
            np.testing.assert_allclose(got[key][start:start + count], full[key][start:start + count],
                                       rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("max_distance", [None, 0.05])
def test_scan_matches_grid_and_reference(rig, rng_seed, max_distance):
    """The exhaustive scan (the GPU binder's per-frame path): the grid query's results on a row
    range (the same neighbours in the same order; distances and weights to a float32 ulp — on
    CUDA the two kernels' multiply-adds may contract differently, seen 2026-12-24 on an H200),
    cKDTree's neighbours, other rows left."""
    rng = np.random.default_rng(rng_seed + 20)
    p = sphere_points(6890, radius=0.4)
    q = sphere_shell_queries(3000, rng, 0.4, -0.05, 0.3)
    o = KNNOptions(max_distance=max_distance, cell_parallel_max=0)
    full = run(rig, p, q, o)
    knn, out = rig["knn"], rig["out"]
    sentinel = _sentinel(3000)
    out.from_numpy(sentinel)
    start, count = 321, 2500
    knn.query_range_scan(rig["points"], len(p), rig["queries"], start, count, *out.fields())
    got = out.to_numpy(3000)
    inside = np.zeros(3000, bool)
    inside[start:start + count] = True
    for key in ("idx", "weights", "dist", "on_body"):
        if key in ("idx", "on_body"):
            np.testing.assert_array_equal(got[key][inside], full[key][inside])
        else:
            np.testing.assert_allclose(got[key][inside], full[key][inside], rtol=1e-6, atol=1e-7)
        np.testing.assert_array_equal(got[key][~inside], sentinel[key][~inside])
    assert_knn_matches({k: v[inside] for k, v in got.items()}, p, q[inside], max_distance=max_distance)


def test_scan_small_and_refused(rig):
    """Fewer points than 4: padding slots, as the grid reports them; too many queries or points:
    a clear error."""
    p = np.float32([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    q = np.float32([[0.02, 0.0, 0.0], [1.0, 1.0, 1.0]])
    _write(rig["points"], p)
    _write(rig["queries"], q)
    knn, out = rig["knn"], rig["out"]
    knn.options = KNNOptions()
    knn.query_range_scan(rig["points"], 2, rig["queries"], 0, 2, *out.fields())
    got = out.to_numpy(2)
    np.testing.assert_array_equal(got["idx"], [[0, 1, -1, -1], [1, 0, -1, -1]])
    assert np.all(np.isinf(got["dist"][:, 2:])) and np.all(got["weights"][:, 2:] == 0.0)
    np.testing.assert_array_equal(got["on_body"], [1, 0])
    with pytest.raises(ValueError, match="queries"):
        knn.query_range_scan(rig["points"], 2, rig["queries"], 0, knn.cell_parallel_capacity + 1, *out.fields())
    with pytest.raises(ValueError, match="points"):
        knn.query_range_scan(rig["points"], POINT_CAP + 1, rig["queries"], 0, 2, *out.fields())


def _check_grid_structure(g, p):
    """Ranges tile [0, count), sorted_index is a permutation, each point sits in its cell."""
    n = len(p)
    assert g["count"] == n
    np.testing.assert_array_equal(np.sort(g["sorted_index"]), np.arange(n))
    np.testing.assert_array_equal(g["cell_start"], np.concatenate([[0], np.cumsum(g["cell_count"])[:-1]]))
    assert g["cell_count"].sum() == n and np.all(g["cell_count"] > 0)
    np.testing.assert_array_equal(g["sorted_position"], p[g["sorted_index"]])
    cell_of_slot = np.repeat(g["cells"], g["cell_count"], axis=0)
    cell_np = np.floor((p.astype(np.float64) - g["origin"]) / np.float64(g["cell_size"])).astype(np.int64)
    cell_np = np.clip(cell_np, 0, g["cell_hi"])
    mismatch = np.any(cell_np[g["sorted_index"]] != cell_of_slot, axis=1)
    # float32 binning may put a point sitting on a face (within rounding) in the next cell.
    assert mismatch.mean() < 1e-3
    assert len(g["cells"]) == len(np.unique(cell_of_slot, axis=0))


def test_rebuild_after_moving_points(rig, kernel, rng_seed):
    rng = np.random.default_rng(rng_seed + 11)
    p1 = rng.uniform(-1.0, 1.0, (6000, 3)).astype(np.float32)
    run(rig, p1, p1[:10])
    n_cells_1 = len(rig["knn"].grid.to_numpy()["cells"])
    # Next frame: a compact body elsewhere; none of the old cells may survive.
    p2 = sphere_points(4000, radius=0.3, centre=(2.0, -1.0, 0.5))
    q2 = sphere_shell_queries(8000, rng, 0.3, -0.05, 0.1) + np.float32([2.0, -1.0, 0.5])
    res = run(rig, p2, q2, opts(kernel))
    g = rig["knn"].grid.to_numpy()
    _check_grid_structure(g, p2)
    assert len(g["cells"]) < n_cells_1
    assert_knn_matches(res, p2, q2)


def test_max_distance_contract(rig, kernel, rng_seed):
    rng = np.random.default_rng(rng_seed + 12)
    p = sphere_points(5000, radius=0.5)
    q = sphere_shell_queries(10000, rng, 0.5, 0.0, 0.3)
    q[:1000] = sphere_shell_queries(1000, rng, 0.5, 2.0, 4.0)   # nothing within reach at all
    r = 0.05
    res = run(rig, p, q, opts(kernel, max_distance=r))
    d_ref = assert_knn_matches(res, p, q, max_distance=r)
    n_valid = (res["idx"] >= 0).sum(axis=1)
    assert np.any(n_valid == 0) and np.any(n_valid == 4) and np.any((n_valid > 0) & (n_valid < 4))
    assert np.all(n_valid[:1000] == 0) and not res["on_body"][:1000].any()
    assert np.all(res["dist"][res["idx"] >= 0] < r)
    # Rows with at least one neighbour: weights sum to 1 over the valid slots.
    some = n_valid > 0
    np.testing.assert_allclose(res["weights"][some].sum(axis=1), 1.0, rtol=0, atol=TOL_F32)
    assert np.isfinite(d_ref[:, 0]).sum() == some.sum()


def test_kernels_agree(rig, rng_seed):
    """Both kernels return the same neighbours, and bit-identical distances where they agree."""
    rng = np.random.default_rng(rng_seed + 15)
    p = torus_points(120, 50, rng=rng)
    q = (p[rng.integers(0, len(p), 8000)] + rng.normal(0, 0.05, (8000, 3))).astype(np.float32)
    a = run(rig, p, q, opts("query_parallel"))
    b = run(rig, p, q, opts("cell_parallel"), build=False)
    same = np.all(a["idx"] == b["idx"], axis=1)
    assert same.mean() > 0.999
    np.testing.assert_allclose(a["dist"], b["dist"], rtol=0, atol=TOL_DIST_M)
    np.testing.assert_array_equal(a["on_body"], b["on_body"])


def test_cell_size_enlarged_to_fit_domain(rig, rng_seed, caplog):
    rng = np.random.default_rng(rng_seed + 13)
    p = rng.uniform(-1.0, 1.0, (3000, 3)).astype(np.float32)
    q = rng.uniform(-1.0, 1.0, (3000, 3)).astype(np.float32)
    with caplog.at_level(logging.DEBUG, logger="tifusion.hashgrid"):
        res = run(rig, p, q, cell_size=1e-3)     # 2 m / 1 mm = 2000 cells > 256
    g = rig["knn"].grid.to_numpy()
    extent = float((p.max(0) - p.min(0)).max())
    assert g["cell_size_enlarged"] and g["cell_size_requested"] == np.float32(1e-3)
    assert g["cell_size"] >= np.float32(extent / 255) and np.all(g["cell_hi"] <= 255)
    assert any("enlarged" in rec.getMessage() for rec in caplog.records)
    assert_knn_matches(res, p, q)


def test_inactive_cell_reads_zero_without_activating(rig):
    p = sphere_points(2000, radius=0.3)
    run(rig, p, p[:4])
    grid = rig["knn"].grid
    g = grid.to_numpy()
    occupied = {tuple(c) for c in g["cells"]}
    empty = (255, 255, 255)
    assert empty not in occupied

    @ti.kernel
    def probe(gr: ti.template(), c: ti.types.vector(3, ti.i32)) -> ti.types.vector(3, ti.i32):
        before = ti.is_active(gr.cell_snode, c)
        value = gr.cell_count[c] + gr.cell_start[c]
        after = ti.is_active(gr.cell_snode, c)
        return ti.Vector([before, value, after])

    assert tuple(probe(grid, ti.Vector(empty))) == (0, 0, 0)
    assert tuple(probe(grid, ti.Vector(tuple(g["cells"][0])))) == (1, int(g["cell_count"][0]), 1)
    assert len(grid.to_numpy()["cells"]) == len(g["cells"])


def test_grid_numpy_round_trip(rig, rng_seed):
    rng = np.random.default_rng(rng_seed + 14)
    p = torus_points(100, 40, rng=rng)
    q = (p[rng.integers(0, len(p), 3000)] + rng.normal(0, 0.02, (3000, 3))).astype(np.float32)
    res = run(rig, p, q)
    saved = rig["knn"].grid.to_numpy()
    _check_grid_structure(saved, p)
    run(rig, sphere_points(500, radius=2.0), q[:10])          # overwrite with something else
    rig["knn"].grid.from_numpy(saved)
    again = run(rig, None, q, build=False)
    for key in res:
        np.testing.assert_array_equal(again[key], res[key])
    restored = rig["knn"].grid.to_numpy()
    for key in saved:
        np.testing.assert_array_equal(restored[key], saved[key])


def test_options_and_arguments_validated(rig):
    with pytest.raises(ValueError):
        KNNOptions(max_rings=-1).validate()
    with pytest.raises(ValueError):
        KNNOptions(max_distance=0.0).validate()
    with pytest.raises(ValueError):
        KNNOptions(cell_parallel_max=-1).validate()
    with pytest.raises(ValueError):
        KNNOptions(max_rings=5).validate()      # beyond the offset table (MAX_RINGS = 4)
    with pytest.raises(ValueError):
        knn_numpy(np.zeros((5, 3)), np.zeros((2, 3)), k=5)
    with pytest.raises(ValueError):
        rig["knn"].build(rig["points"], POINT_CAP + 1)
    with pytest.raises(ValueError):
        PointHashGrid(10, cells_per_axis=100, block_size=8)


# ---------------------------------------------------------------------------- exhaustive nearest

NEAREST_Q = 3000


@pytest.fixture(scope="module")
def nearest(rig):
    """One NearestPoint over the module's point field (queries: the first NEAREST_Q rows)."""
    return NearestPoint(NEAREST_Q, POINT_CAP)


def run_nearest(rig, nearest, p, q):
    _write(rig["points"], p)
    _write(rig["queries"], q)
    nearest.query(rig["points"], len(p), rig["queries"], len(q), rig["out"].indices)
    return rig["out"].indices.to_numpy()[: len(q)]


@pytest.mark.parametrize("case", ["body_like", "chunk_edges", "few_points"])
def test_nearest_point_matches_kdtree(rig, nearest, case, rng_seed):
    """The exhaustive scan's nearest index against cKDTree (float64) wherever the nearest is
    apart from the second by TIE_M, and its distance within float32 rounding everywhere;
    slots 1..3 are -1."""
    rng = np.random.default_rng(rng_seed)
    if case == "body_like":       # a surface of several chunks, queries near and far from it
        p = torus_points(60, 40, rng=rng)
        q = np.concatenate([sphere_shell_queries(2000, rng, 0.6, -0.3, 0.3),
                            rng.uniform(-3.0, 3.0, (NEAREST_Q - 2000, 3)).astype(np.float32)])
    elif case == "chunk_edges":   # a point count one past a chunk boundary, fewer queries
        p = rng.uniform(-1.0, 1.0, (2 * NEAREST_CHUNK + 1, 3)).astype(np.float32)
        q = rng.uniform(-1.2, 1.2, (777, 3)).astype(np.float32)
    else:
        p = rng.uniform(-1.0, 1.0, (3, 3)).astype(np.float32)
        q = rng.uniform(-1.0, 1.0, (50, 3)).astype(np.float32)
    idx = run_nearest(rig, nearest, p, q)
    assert np.all(idx[:, 1:] == -1)
    assert np.all((idx[:, 0] >= 0) & (idx[:, 0] < len(p)))
    tree = cKDTree(p.astype(np.float64))
    d_ref, i_ref = tree.query(q.astype(np.float64), k=2)
    d_own = np.linalg.norm(p.astype(np.float64)[idx[:, 0]] - q.astype(np.float64), axis=1)
    assert np.all(d_own - d_ref[:, 0] <= TOL_DIST_M + TOL_DIST_REL * d_ref[:, 0])
    distinct = d_ref[:, 1] - d_ref[:, 0] > TIE_M
    assert distinct.mean() > 0.9
    np.testing.assert_array_equal(idx[distinct, 0], i_ref[distinct, 0])


def test_nearest_point_self_check(nearest):
    """The runtime check the body fit runs before it uses the scan passes here (and is cached)."""
    assert nearest.works() is True
    assert nearest.works() is True


def test_nearest_point_ties_and_repeated_calls(rig, nearest):
    """Duplicated points: the smaller index wins; a second call with fewer queries leaves the rows
    after them alone, and the call after that (more queries again) is exact — the keys are reset."""
    base = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], np.float32)
    p = np.concatenate([base, base, base])          # each point three times, ranks 0-2, 3-5, 6-8
    q = np.array([[0.1, 0.0, 0.0], [0.9, 0.1, 0.0], [0.0, 0.8, 0.1], [5.0, 5.0, 5.0]], np.float32)
    idx = run_nearest(rig, nearest, p, q)
    np.testing.assert_array_equal(idx[:, 0], [0, 1, 2, 1])
    rig["out"].indices.from_numpy(np.full((QUERY_CAP, 4), 7, np.int32))
    _write(rig["queries"], q[::-1].copy())
    nearest.query(rig["points"], len(p), rig["queries"], 2, rig["out"].indices)
    got = rig["out"].indices.to_numpy()
    np.testing.assert_array_equal(got[:2, 0], [1, 2])
    assert np.all(got[2:6] == 7)
    idx = run_nearest(rig, nearest, p, q)
    np.testing.assert_array_equal(idx[:, 0], [0, 1, 2, 1])
    with pytest.raises(ValueError):
        nearest.query(rig["points"], POINT_CAP + 1, rig["queries"], 1, rig["out"].indices)
    with pytest.raises(ValueError):
        nearest.query(rig["points"], 3, rig["queries"], NEAREST_Q + 1, rig["out"].indices)
    nearest.query(rig["points"], 0, rig["queries"], 3, rig["out"].indices)     # no points: -1
    assert np.all(rig["out"].indices.to_numpy()[:3] == -1)
