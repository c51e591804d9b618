"""Surfel and deformation-graph containers, node sampling, graph growth, node edges and the
surfel → node neighbours, against numpy and scipy's cKDTree in float64.

One surfel container, one graph and one builder serve every graph case (one compile of each
kernel); each test loads its own state into them.
"""

import logging

import numpy as np
import pytest
import taichi as ti
from scipy.spatial import cKDTree

from conftest import TOL_F32
from tifusion.fields.graph import DQ_IDENTITY, NODE_NEIGHBOURS, DeformationGraph
from tifusion.fields.surfels import (PER_SURFEL, CapacityError, Surfels, np_pack_rgb8, np_unpack_rgb8,
                                     ti_pack_rgb8, ti_unpack_rgb8)
from tifusion.solvers.graph_build import GraphBuilder, GraphBuildOptions

R_NODE = 0.025
SMALL_CAP = 1000
STAGE_CAP = 512
BIG_CAP = 40000
NODE_CAP = 4096
# Reference distances closer than this are ties: the order of such neighbours may differ.
TIE_M = 1e-5
# Relative slack of f32 distance comparisons against float64 (spacing, coverage, edge limit).
TOL_REL = 1e-5


# ---------------------------------------------------------------------------- data


def random_rows(rng, n, t0=0):
    """Surfel rows with distinct random content in every field (so a mixed-up move shows)."""
    normal = rng.normal(size=(n, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    return {
        "ref_pos_conf": np.c_[rng.uniform(-1, 1, (n, 3)), rng.integers(1, 50, n)].astype(np.float32),
        "ref_normal_radius": np.c_[normal, rng.uniform(1e-3, 5e-3, n)].astype(np.float32),
        "live_pos_conf": rng.uniform(-1, 1, (n, 4)).astype(np.float32),
        "live_normal_radius": rng.uniform(-1, 1, (n, 4)).astype(np.float32),
        "color": rng.integers(0, 256, (n, 3)).astype(np.uint8),
        "t_init": (t0 + np.arange(n)).astype(np.int32),
        "t_obs": rng.integers(0, 10_000, n).astype(np.int32),
        "node_ids": rng.integers(-1, 4096, (n, 4)).astype(np.int32),
        "node_weights": rng.uniform(0, 1, (n, 4)).astype(np.float32),
        "on_body": rng.integers(0, 2, n).astype(np.int32),
        "body_ids": rng.integers(-1, 6890, (n, 4)).astype(np.int32),
        "body_weights": rng.uniform(0, 1, (n, 4)).astype(np.float32),
    }


def select(rows, mask):
    return {name: rows[name][mask] for name, _, _ in PER_SURFEL}


def assert_rows_equal(got, want):
    for name, _, _ in PER_SURFEL:
        np.testing.assert_array_equal(got[name], want[name], err_msg=name)


def surfel_rows(points, normals=None):
    """Minimal rows (position, unit confidence, normal, 3 mm radius) for graph tests."""
    n = len(points)
    if normals is None:
        normals = np.tile([0.0, 0.0, 1.0], (n, 1))
    return {"ref_pos_conf": np.c_[points, np.ones(n)].astype(np.float32),
            "ref_normal_radius": np.c_[normals, np.full(n, 3e-3)].astype(np.float32)}


def sphere(rng, n, radius=0.25, centre=(0.0, 0.0, 1.5)):
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return (d * radius + np.asarray(centre)).astype(np.float32), radius


def plane(rng, n, origin, u, v, size=0.5):
    a = rng.uniform(0.0, size, (n, 2))
    return (np.asarray(origin) + a[:, :1] * np.asarray(u) + a[:, 1:] * np.asarray(v)).astype(np.float32), size * size


def scene(rng):
    """~20k surfels: a sphere (r 25 cm) and two 50 cm squares (a floor and a wall); area m²."""
    s, rad = sphere(rng, 10000)
    f, a1 = plane(rng, 5000, (-0.25, 0.30, 1.25), (1, 0, 0), (0, 0, 1))
    w, a2 = plane(rng, 5000, (-0.25, -0.25, 2.0), (1, 0, 0), (0, 1, 0))
    return np.concatenate([s, f, w]), 4 * np.pi * rad ** 2 + a1 + a2


# ---------------------------------------------------------------------------- references


def np_sample_nodes(points, r_node, opt, existing=None):
    """Sequential float64 reference of the sampler: sources, one candidate per voxel (nearest the
    centre, ties to the smaller row), then the greedy spacing pass in (colour, cell, sub-voxel)
    order, one candidate at a time. Returns the accepted rows (indices into points)."""
    p = points.astype(np.float64)
    vs = float(np.float32(opt.voxel_factor) * np.float32(r_node))
    sp = float(np.float32(opt.spacing_factor) * np.float32(r_node))
    rows = np.arange(len(p))
    if existing is not None and len(existing):
        d, _ = cKDTree(existing.astype(np.float64)).query(p)
        rows = rows[d >= opt.coverage_factor * r_node]
    wv = np.floor(p[rows] / vs).astype(np.int64)
    base = wv.min(axis=0)
    base -= base & 1
    local = wv - base
    d2 = ((p[rows] - (wv + 0.5) * vs) ** 2).sum(axis=1)
    lin = (local[:, 0] * 4096 + local[:, 1]) * 4096 + local[:, 2]
    order = np.lexsort((rows, d2, lin))
    first = np.r_[True, lin[order][1:] != lin[order][:-1]]
    cand = order[first]                                  # positions within `rows`
    cell = local[cand] // 2
    colour = (cell & 1) @ np.array([1, 2, 4])
    sub = (local[cand] & 1) @ np.array([1, 2, 4])
    cell_lin = (cell[:, 0] * 4096 + cell[:, 1]) * 4096 + cell[:, 2]
    seq = cand[np.lexsort((sub, cell_lin, colour))]
    near_existing = np.zeros(len(p), bool)
    if existing is not None and len(existing):
        d, _ = cKDTree(existing.astype(np.float64)).query(p[rows[seq]])
        near_existing[rows[seq]] = d < sp
    accepted, buckets = [], {}
    for c in rows[seq]:
        if near_existing[c]:
            continue
        key = tuple(np.floor(p[c] / sp).astype(np.int64))
        clash = False
        for off in np.ndindex(3, 3, 3):
            for a in buckets.get((key[0] + off[0] - 1, key[1] + off[1] - 1, key[2] + off[2] - 1), ()):
                if ((p[a] - p[c]) ** 2).sum() < sp * sp:
                    clash = True
        if not clash:
            accepted.append(c)
            buckets.setdefault(key, []).append(c)
    return np.array(accepted, np.int64)


def sorted_rows(a):
    return a[np.lexsort(a.T[::-1])]


def distinct_slots(d):
    """(n, k) reference distances (inf padding) → mask of slots apart from both neighbours."""
    d = np.where(np.isfinite(d), d, 1e30)
    gap_prev = np.c_[np.full(len(d), np.inf), np.diff(d, axis=1)]
    gap_next = np.c_[np.diff(d, axis=1), np.full(len(d), np.inf)]
    return np.minimum(gap_prev, gap_next) > TIE_M


# ---------------------------------------------------------------------------- fixtures and kernels


@pytest.fixture(scope="module")
def small():
    return Surfels(SMALL_CAP)


@pytest.fixture(scope="module")
def staging():
    return Surfels(STAGE_CAP)


@pytest.fixture(scope="module")
def keep():
    return ti.field(ti.i32, shape=SMALL_CAP)


@pytest.fixture(scope="module")
def rig():
    surfels = Surfels(BIG_CAP)
    graph = DeformationGraph(NODE_CAP, node_radius=R_NODE)
    return dict(surfels=surfels, graph=graph, builder=GraphBuilder(surfels, graph))


@ti.kernel
def _kernel_device_append(s: ti.template(), pos: ti.types.ndarray(dtype=ti.f32, ndim=2), frame0: ti.i32):
    """Append every row of pos through _func_append / _func_init, t = frame0 + row."""
    for j in range(pos.shape[0]):
        k = s._func_append()
        if k >= 0:
            p = ti.Vector([pos[j, 0], pos[j, 1], pos[j, 2]])
            s._func_init(k, p, 1.0, ti.Vector([0.0, 0.0, 1.0]), 0.002,
                         ti_pack_rgb8(ti.Vector([j % 256, 7, 9])), frame0 + j)


@ti.kernel
def _kernel_colour_twins(rgb: ti.types.ndarray(dtype=ti.i32, ndim=2), packed: ti.types.ndarray(dtype=ti.u32, ndim=1),
                         back: ti.types.ndarray(dtype=ti.i32, ndim=2)):
    for i in range(rgb.shape[0]):
        c = ti_pack_rgb8(ti.Vector([rgb[i, 0], rgb[i, 1], rgb[i, 2]]))
        packed[i] = c
        u = ti_unpack_rgb8(c)
        for a in ti.static(range(3)):
            back[i, a] = u[a]


# ---------------------------------------------------------------------------- surfel container


def test_colour_twins(rng_seed):
    rgb = np.random.default_rng(rng_seed).integers(0, 256, (500, 3)).astype(np.int32)
    rgb[0] = (255, 255, 255)
    packed = np.zeros(500, np.uint32)
    back = np.zeros((500, 3), np.int32)
    _kernel_colour_twins(rgb, packed, back)
    np.testing.assert_array_equal(packed, np_pack_rgb8(rgb))
    np.testing.assert_array_equal(back, rgb)
    np.testing.assert_array_equal(np_unpack_rgb8(packed), rgb.astype(np.uint8))


def test_roundtrip_and_host_append(small, rng_seed):
    rng = np.random.default_rng(rng_seed + 1)
    rows = random_rows(rng, 600)
    small.from_numpy(rows)
    got = small.to_numpy()
    assert got["count"] == 600 and got["dropped"] == 0
    assert_rows_equal(got, rows)
    small.from_numpy(got)                      # a to_numpy dict loads back as it was
    assert_rows_equal(small.to_numpy(), rows)
    # Host append with defaults: live = ref, no neighbours, far-body, colour 0, time 0.
    extra = surfel_rows(rng.uniform(-1, 1, (50, 3)))
    assert small.append_numpy(extra) == (600, 50)
    assert small.last_append_range() == (600, 50)
    got = small.to_numpy()
    assert got["count"] == 650
    assert_rows_equal(select(got, slice(0, 600)), rows)
    np.testing.assert_array_equal(got["live_pos_conf"][600:], extra["ref_pos_conf"])
    np.testing.assert_array_equal(got["live_normal_radius"][600:], extra["ref_normal_radius"])
    assert np.all(got["node_ids"][600:] == -1) and np.all(got["body_ids"][600:] == -1)
    assert not got["node_weights"][600:].any() and not got["on_body"][600:].any()
    assert not got["color"][600:].any() and not got["t_init"][600:].any()
    with pytest.raises(KeyError):
        small.append_numpy({**extra, "velocity": np.zeros((50, 3))})


def test_host_append_past_capacity_raises(small, rng_seed):
    rng = np.random.default_rng(rng_seed + 2)
    rows = random_rows(rng, 900)
    small.from_numpy(rows)
    with pytest.raises(CapacityError) as info:
        small.append_numpy(random_rows(rng, 101))
    e = info.value
    assert (e.count, e.requested, e.capacity) == (900, 101, SMALL_CAP)
    assert "900" in str(e) and "101" in str(e) and str(SMALL_CAP) in str(e)
    assert small.live_count() == 900
    assert_rows_equal(small.to_numpy(), rows)
    small.append_numpy(random_rows(rng, 100))  # exactly full is fine
    assert small.live_count() == SMALL_CAP
    with pytest.raises(CapacityError):
        small.from_numpy(random_rows(rng, SMALL_CAP + 1))


def test_device_append_past_capacity_drops(small, rng_seed):
    rng = np.random.default_rng(rng_seed + 3)
    rows = random_rows(rng, 900)
    small.from_numpy(rows)
    pos = rng.uniform(-1, 1, (300, 3)).astype(np.float32)
    _kernel_device_append(small, pos, 100_000)
    got = small.to_numpy()
    assert got["count"] == SMALL_CAP and got["dropped"] == 200
    assert_rows_equal(select(got, slice(0, 900)), rows)
    # The 100 rows that made it are 100 distinct batch rows, each written whole.
    j = got["t_init"][900:] - 100_000
    assert len(np.unique(j)) == 100 and j.min() >= 0 and j.max() < 300
    np.testing.assert_array_equal(got["ref_pos_conf"][900:, :3], pos[j])
    np.testing.assert_array_equal(got["live_pos_conf"][900:], got["ref_pos_conf"][900:])
    np.testing.assert_array_equal(got["color"][900:, 0], (j % 256).astype(np.uint8))
    np.testing.assert_array_equal(got["t_obs"][900:], got["t_init"][900:])
    assert np.all(got["node_ids"][900:] == -1)
    # Full: every further append is refused and counted.
    _kernel_device_append(small, pos[:5], 0)
    assert small.live_count() == SMALL_CAP and int(small.dropped[None]) == 205


def test_append_from_staging(small, staging, rng_seed):
    rng = np.random.default_rng(rng_seed + 4)
    rows = random_rows(rng, 700)
    small.from_numpy(rows)
    batch = random_rows(rng, 400, t0=5000)
    staging.from_numpy(batch)
    small.append_from(staging)
    assert small.last_append_range() == (700, 300)
    assert staging.live_count() == 0
    got = small.to_numpy()
    assert got["count"] == SMALL_CAP and got["dropped"] == 100
    assert_rows_equal(select(got, slice(0, 700)), rows)
    assert_rows_equal(select(got, slice(700, None)), select(batch, slice(0, 300)))  # in order
    # A batch that fits whole, and keeping the source.
    small.from_numpy(select(rows, slice(0, 100)))
    staging.from_numpy(select(batch, slice(0, 50)))
    small.append_from(staging, clear_source=False)
    assert staging.live_count() == 50 and small.last_append_range() == (100, 50)
    got = small.to_numpy()
    assert got["count"] == 150 and got["dropped"] == 0
    assert_rows_equal(select(got, slice(100, None)), select(batch, slice(0, 50)))
    with pytest.raises(ValueError):
        small.append_from(small)


@pytest.mark.parametrize("pattern", ["random", "all", "none", "tail", "head", "full_capacity"])
def test_compact_stable(small, keep, pattern, rng_seed):
    rng = np.random.default_rng(rng_seed + 5)
    n = SMALL_CAP if pattern == "full_capacity" else 937
    rows = random_rows(rng, n)
    small.from_numpy(rows)
    flags = {"random": rng.random(n) < 0.6, "all": np.ones(n, bool), "none": np.zeros(n, bool),
             "tail": np.arange(n) < 800, "head": np.arange(n) >= 137,
             "full_capacity": rng.random(n) < 0.3}[pattern]
    full = np.zeros(SMALL_CAP, np.int32)
    full[:n] = flags
    full[n:] = 1                     # rows past the count are not surfels, whatever their flag
    keep.from_numpy(full)
    small.compact(keep)
    got = small.to_numpy()
    assert got["count"] == int(flags.sum())
    assert int(small.last_removed[None]) == n - int(flags.sum())
    assert_rows_equal(got, select(rows, flags))


# ---------------------------------------------------------------------------- graph container


def test_graph_roundtrip(rig, rng_seed):
    g = rig["graph"]
    rng = np.random.default_rng(rng_seed + 7)
    n = 300
    d = {"ref_pos": rng.uniform(-1, 1, (n, 3)).astype(np.float32),
         "live_pos": rng.uniform(-1, 1, (n, 3)).astype(np.float32),
         "dq": rng.normal(size=(n, 8)).astype(np.float32),
         "neighbours": rng.integers(-1, n, (n, NODE_NEIGHBOURS)).astype(np.int32),
         "on_body": rng.integers(0, 2, n).astype(np.int32), "dropped": 3, "node_radius": 0.03}
    g.from_numpy(d)
    got = g.to_numpy()
    assert got["count"] == n and got["dropped"] == 3 and got["node_radius"] == pytest.approx(0.03, rel=1e-7)
    for k in ("ref_pos", "live_pos", "dq", "neighbours", "on_body"):
        np.testing.assert_array_equal(got[k], d[k], err_msg=k)
    g.from_numpy(got)
    for k in ("ref_pos", "live_pos", "dq", "neighbours", "on_body"):
        np.testing.assert_array_equal(g.to_numpy()[k], d[k], err_msg=k)
    # Defaults: live = ref, identity transforms, no edges, far-body.
    g.from_numpy({"ref_pos": d["ref_pos"][:10], "node_radius": R_NODE})
    got = g.to_numpy()
    np.testing.assert_array_equal(got["live_pos"], d["ref_pos"][:10])
    np.testing.assert_array_equal(got["dq"], np.tile(DQ_IDENTITY, (10, 1)))
    assert np.all(got["neighbours"] == -1) and not got["on_body"].any()
    with pytest.raises(CapacityError):
        g.from_numpy({"ref_pos": np.zeros((NODE_CAP + 1, 3), np.float32)})
    with pytest.raises(KeyError):
        g.from_numpy({"ref_pos": d["ref_pos"], "weights": 1})


# ---------------------------------------------------------------------------- node sampling


def load_and_initialise(rig, points):
    s, b = rig["surfels"], rig["builder"]
    s.from_numpy(surfel_rows(points))
    n = b.initialise()
    return rig["graph"].to_numpy(), n


def test_initial_sampling_guarantees(rig, rng_seed):
    rng = np.random.default_rng(rng_seed + 8)
    points, area = scene(rng)
    opt = rig["builder"].options
    g, n = load_and_initialise(rig, points)
    nodes = g["ref_pos"]
    assert n == g["count"] == len(nodes) and g["dropped"] == 0
    stats = rig["builder"].stats()
    assert stats["sources"] == len(points) and stats["out_of_domain"] == 0 and stats["cells_dropped"] == 0
    assert stats["appended"] == stats["accepted"] == n and stats["rejected_by_existing"] == 0
    # Nodes are surfels, at most one per voxel.
    d_src, src = cKDTree(points.astype(np.float64)).query(nodes.astype(np.float64))
    assert np.all(d_src == 0.0)
    vs = np.float32(opt.voxel_factor) * np.float32(R_NODE)
    voxels = np.floor(nodes.astype(np.float64) / vs).astype(np.int64)
    assert len(np.unique(voxels, axis=0)) == n
    # Candidates: one per occupied voxel (voxel boundaries in f32 aside).
    occupied = len(np.unique(np.floor(points.astype(np.float64) / vs), axis=0))
    assert abs(stats["candidates"] - occupied) <= 0.002 * occupied
    # (i) minimum spacing.
    spacing = opt.spacing_factor * R_NODE
    d_nn, _ = cKDTree(nodes.astype(np.float64)).query(nodes.astype(np.float64), k=2)
    assert d_nn[:, 1].min() >= spacing * (1 - TOL_REL)
    # (ii) coverage: every surfel within the guaranteed bound of a node.
    d_cov, _ = cKDTree(nodes.astype(np.float64)).query(points.astype(np.float64))
    assert d_cov.max() <= opt.coverage_bound() * R_NODE * (1 + TOL_REL)
    assert np.mean(d_cov < R_NODE) > 0.95          # and nearly all within r_node in practice
    # Node count: below the hexagonal packing of the spacing (10% for borders and curvature),
    # and a reasonable fraction of it.
    density = n * spacing ** 2 / area
    assert 0.3 < density < 2 / np.sqrt(3) * 1.1, density
    # New nodes: identity, live = ref, far-body (every source was far-body), no dangling edges.
    np.testing.assert_array_equal(g["dq"], np.tile(DQ_IDENTITY, (n, 1)))
    np.testing.assert_array_equal(g["live_pos"], nodes)
    assert not g["on_body"].any()
    assert np.all((g["neighbours"] >= -1) & (g["neighbours"] < n))
    # Determinism: the same node set again (row order may differ).
    g2, n2 = load_and_initialise(rig, points)
    assert n2 == n
    np.testing.assert_array_equal(sorted_rows(g2["ref_pos"]), sorted_rows(nodes))


def test_sampling_equals_sequential_greedy(rig, rng_seed):
    """On points kept 0.1 voxel away from every voxel face (so f32 and f64 bin them alike), the
    nodes are exactly those of the sequential greedy pass in (colour, cell, sub-voxel) order."""
    rng = np.random.default_rng(rng_seed + 9)
    opt = rig["builder"].options
    vs = float(np.float32(opt.voxel_factor) * np.float32(R_NODE))
    i, j = np.meshgrid(np.arange(70), np.arange(60), indexing="ij")
    k = np.round(3 * np.sin(i / 7.0) * np.cos(j / 9.0))
    vox = np.stack([i.ravel() - 35, j.ravel() - 20, k.ravel() + 80], axis=1)
    vox = np.repeat(vox, rng.integers(1, 5, len(vox)), axis=0)
    points = ((vox + 0.5 + rng.uniform(-0.4, 0.4, vox.shape)) * vs).astype(np.float32)
    g, n = load_and_initialise(rig, points)
    ref = np_sample_nodes(points, R_NODE, opt)
    assert n == len(ref)
    np.testing.assert_array_equal(sorted_rows(g["ref_pos"]), sorted_rows(points[ref]))
    # Also with on-body sources: the same rule among them, and the flag carried over.
    s, b = rig["surfels"], rig["builder"]
    rows = surfel_rows(points)
    rows["on_body"] = (np.arange(len(points)) % 3 == 0).astype(np.int32)
    s.from_numpy(rows)
    b.options.source_on_body = 1
    try:
        n1 = b.initialise()
    finally:
        b.options.source_on_body = -1
    g1 = rig["graph"].to_numpy()
    on = np.nonzero(rows["on_body"])[0]
    ref1 = on[np_sample_nodes(points[on], R_NODE, opt)]
    assert n1 == len(ref1)
    np.testing.assert_array_equal(sorted_rows(g1["ref_pos"]), sorted_rows(points[ref1]))
    assert g1["on_body"].all()


def test_graph_growth_only_where_uncovered(rig, rng_seed):
    rng = np.random.default_rng(rng_seed + 10)
    s, b, graph = rig["surfels"], rig["builder"], rig["graph"]
    opt = b.options
    ball, _ = sphere(rng, 10000)
    g0, n0 = load_and_initialise(rig, ball)
    old = g0["ref_pos"].astype(np.float64)
    tree_old = cKDTree(old)
    # Covered patch: sphere surfels well inside a node's r_node, moved by at most 1 mm.
    d_ball, _ = tree_old.query(ball.astype(np.float64))
    covered = ball[d_ball < 0.9 * R_NODE][:2000] + rng.uniform(-5e-4, 5e-4, (2000, 3)).astype(np.float32)
    start, cnt = s.append_numpy(surfel_rows(covered))
    first, n_new = b.grow(start, cnt)
    assert (first, n_new) == (n0, 0) and graph.node_count() == n0
    assert b.stats()["sources"] == 0
    # Two planes, one of them cutting through the sphere: nodes only where uncovered.
    f, _ = plane(rng, 5000, (-0.25, -0.05, 1.25), (1, 0, 0), (0, 0, 1))
    w, _ = plane(rng, 5000, (-0.25, -0.25, 2.0), (1, 0, 0), (0, 1, 0))
    new_pts = np.concatenate([f, w])
    start, cnt = s.append_numpy(surfel_rows(new_pts))
    first, n_new = b.grow(start, cnt)
    g = graph.to_numpy()
    assert first == n0 and n_new > 0 and g["count"] == n0 + n_new
    np.testing.assert_array_equal(g["ref_pos"][:n0], g0["ref_pos"])      # old nodes untouched
    np.testing.assert_array_equal(g["dq"][:n0], g0["dq"])
    grown = g["ref_pos"][n0:].astype(np.float64)
    uncovered = new_pts[tree_old.query(new_pts.astype(np.float64))[0] >= opt.coverage_factor * R_NODE]
    assert b.stats()["sources"] == len(uncovered)
    # Every new node is an uncovered appended surfel (so at least r_node from every old node).
    assert np.all(cKDTree(uncovered.astype(np.float64)).query(grown)[0] == 0.0)
    assert tree_old.query(grown)[0].min() >= opt.coverage_factor * R_NODE * (1 - TOL_REL)
    # Guarantees over the whole graph: spacing, and coverage of the appended surfels.
    all_nodes = g["ref_pos"].astype(np.float64)
    d_nn, _ = cKDTree(all_nodes).query(all_nodes, k=2)
    assert d_nn[:, 1].min() >= opt.spacing_factor * R_NODE * (1 - TOL_REL)
    d_cov, _ = cKDTree(all_nodes).query(new_pts.astype(np.float64))
    assert d_cov.max() <= opt.coverage_bound() * R_NODE * (1 + TOL_REL)
    # The same rule as the float64 reference with the old nodes as existing ones (set sizes:
    # exact voxel binning of these random points in f32 is not guaranteed, so allow 1%).
    ref = np_sample_nodes(new_pts, R_NODE, opt, existing=old)
    assert abs(len(ref) - n_new) <= 0.01 * len(ref)
    # Edges refreshed for old and new nodes, skinning of the appended rows computed.
    check_edges(g, opt.max_edge_length)
    check_surfel_nodes(s.to_numpy(), g, slice(start, start + cnt))


def test_node_capacity_refuses_and_counts(rig, rng_seed, caplog):
    rng = np.random.default_rng(rng_seed + 11)
    s, b, graph = rig["surfels"], rig["builder"], rig["graph"]
    # Fill all but 12 rows with nodes 50 m away (they cover nothing of the sphere).
    filler = (np.array([50.0, 0.0, 0.0]) + rng.uniform(0, 1, (NODE_CAP - 12, 3))).astype(np.float32)
    graph.from_numpy({"ref_pos": filler, "dropped": 0})
    b.build_index()
    ball, _ = sphere(rng, 6000)
    s.from_numpy(surfel_rows(ball))
    with caplog.at_level(logging.WARNING, logger="tifusion.graph_build"):
        first, n_new = b.sample_nodes()
    stats = b.stats()
    assert (first, n_new) == (NODE_CAP - 12, 12) and graph.node_count() == NODE_CAP
    assert stats["accepted"] > 12 and stats["appended"] == 12
    assert int(graph.dropped[None]) == stats["accepted"] - 12
    assert "refused" in caplog.text
    g = graph.to_numpy()
    np.testing.assert_array_equal(g["ref_pos"][:NODE_CAP - 12], filler)
    new = g["ref_pos"][NODE_CAP - 12:].astype(np.float64)
    assert np.all(cKDTree(ball.astype(np.float64)).query(new)[0] == 0.0)
    d_nn, _ = cKDTree(new).query(new, k=2)
    assert d_nn[:, 1].min() >= b.options.spacing_factor * R_NODE * (1 - TOL_REL)


def test_stale_index_raises(rig, rng_seed):
    rng = np.random.default_rng(rng_seed + 12)
    s, b, graph = rig["surfels"], rig["builder"], rig["graph"]
    ball, _ = sphere(rng, 2000)
    s.from_numpy(surfel_rows(ball))
    graph.from_numpy({"ref_pos": ball[:5]})
    b.build_index()
    graph.from_numpy({"ref_pos": ball[:7]})
    with pytest.raises(RuntimeError, match="build_index"):
        b.sample_nodes()
    assert graph.node_count() == 7
    b.build_index()
    _, n_new = b.sample_nodes()
    assert n_new > 0


def test_options_validate():
    with pytest.raises(ValueError):
        GraphBuildOptions(spacing_factor=1.5, voxel_factor=0.7).validate()
    with pytest.raises(ValueError):
        GraphBuildOptions(max_edge_length=0.0).validate()
    with pytest.raises(ValueError):
        GraphBuildOptions(source_on_body=2).validate()
    assert GraphBuildOptions().coverage_bound() == pytest.approx(np.sqrt(3) * 0.7 + 0.85)


# ---------------------------------------------------------------------------- neighbours


def check_edges(g, max_edge):
    """Node edges against cKDTree: the 8 nearest other nodes closer than max_edge, ties aside."""
    pos = g["ref_pos"].astype(np.float64)
    n = len(pos)
    d, i = cKDTree(pos).query(pos, k=NODE_NEIGHBOURS + 2, distance_upper_bound=max_edge)
    assert np.all(i[:, 0] == np.arange(n))                     # self first (positions distinct)
    d, i = d[:, 1:], i[:, 1:]
    d8, i8 = d[:, :NODE_NEIGHBOURS], np.where(i[:, :NODE_NEIGHBOURS] < n, i[:, :NODE_NEIGHBOURS], -1)
    got = g["neighbours"]
    border = np.abs(np.where(np.isfinite(d8), d8, 0.0) - max_edge) < TOL_REL * max_edge
    sure = ~border
    np.testing.assert_array_equal((got >= 0)[sure], (i8 >= 0)[sure])
    distinct = distinct_slots(d)[:, :NODE_NEIGHBOURS] & sure & (i8 >= 0)
    assert distinct.sum() >= 0.9 * (sure & (i8 >= 0)).sum()
    np.testing.assert_array_equal(got[distinct], i8[distinct])
    # Every reported neighbour is another node within the limit, listed nearest first.
    valid = got >= 0
    rows = np.nonzero(valid)[0]
    dd = np.zeros(got.shape)
    dd[valid] = np.linalg.norm(pos[got[valid]] - pos[rows], axis=1)
    assert np.all(got[valid] != rows) and dd.max() < max_edge * (1 + TOL_REL)
    both = valid[:, 1:] & valid[:, :-1]
    assert np.all(np.diff(dd, axis=1)[both] >= -TIE_M)


def check_surfel_nodes(sn, g, rows):
    """Surfel → node neighbours against cKDTree, weights against the float64 Gaussian."""
    p = sn["ref_pos_conf"][rows, :3].astype(np.float64)
    nodes = g["ref_pos"].astype(np.float64)
    r = g["node_radius"]
    d, i = cKDTree(nodes).query(p, k=5)
    ids, w = sn["node_ids"][rows], sn["node_weights"][rows]
    distinct = distinct_slots(d)[:, :4]
    assert distinct.mean() > 0.9
    np.testing.assert_array_equal(ids[distinct], i[:, :4][distinct])
    assert np.all(ids >= 0)
    # Weights of the reported nodes: exp(-d²/(2 r²)) normalised, written relative to the
    # nearest so that far surfels do not underflow in the reference either.
    d_own = np.linalg.norm(nodes[ids] - p[:, None, :], axis=2)
    e = np.exp(-(d_own ** 2 - d_own[:, :1] ** 2) / (2 * r * r))
    np.testing.assert_allclose(w, e / e.sum(axis=1, keepdims=True), rtol=0, atol=TOL_F32)


def test_edges_and_surfel_nodes_on_sampled_graph(rig, rng_seed):
    rng = np.random.default_rng(rng_seed + 13)
    points, _ = scene(rng)
    g, _ = load_and_initialise(rig, points)
    check_edges(g, rig["builder"].options.max_edge_length)
    sn = rig["surfels"].to_numpy()
    check_surfel_nodes(sn, g, slice(None))
    # Surfels appended later, 45-55 cm from every node, where exp(-d²/(2 r²)) itself underflows
    # in f32: neighbours still exact, weights still right. Farther still (2-6 m) they stay
    # normalised (their values are ill-conditioned in f32: relative error ~1e-7 · d²/(2 r²)).
    s, b = rig["surfels"], rig["builder"]
    far = (np.array([0.7, 0.0, 1.5]) + rng.uniform(0.0, 0.1, (50, 3)) - [0.0, 0.05, 0.05]).astype(np.float32)
    very_far = (np.array([0.0, 0.0, 1.5]) + rng.normal(size=(50, 3)) * 3.0).astype(np.float32)
    very_far = very_far[np.linalg.norm(very_far - [0.0, 0.0, 1.5], axis=1) > 2.0]
    start, cnt = s.append_numpy(surfel_rows(np.concatenate([far, very_far])))
    b.update_surfel_nodes(start, cnt)
    sn2 = s.to_numpy()
    assert cKDTree(g["ref_pos"].astype(np.float64)).query(far.astype(np.float64))[0].min() > 0.4
    check_surfel_nodes(sn2, g, slice(start, start + len(far)))
    w_far = sn2["node_weights"][start:]
    assert np.all(np.isfinite(w_far)) and np.all(sn2["node_ids"][start:] >= 0)
    np.testing.assert_allclose(w_far.sum(axis=1), 1.0, rtol=0, atol=TOL_F32)
    assert_rows_equal(select(sn2, slice(0, start)), sn)          # other rows not written


def test_edges_on_clustered_and_isolated_nodes(rig, rng_seed):
    rng = np.random.default_rng(rng_seed + 14)
    b, graph = rig["builder"], rig["graph"]
    cluster = rng.normal(size=(1500, 3)) * 0.08 + [0.0, 0.0, 1.5]
    line = np.c_[np.arange(20) * 0.15, np.zeros(20), np.full(20, 3.0)]    # 2 edges each at most
    lonely = rng.uniform(-3, 3, (40, 3)) + [0.0, 0.0, 8.0]               # mostly no edge at all
    pos = np.concatenate([cluster, line, lonely]).astype(np.float32)
    graph.from_numpy({"ref_pos": pos})
    b.build_index()
    b.update_edges()
    g = graph.to_numpy()
    check_edges(g, b.options.max_edge_length)
    line_rows = g["neighbours"][1500:1520]
    assert np.all((line_rows >= 0).sum(axis=1) == np.r_[1, np.full(18, 2), 1])
    assert (g["neighbours"][1520:] == -1).all(axis=1).mean() > 0.5


@ti.kernel
def _kernel_node_init(init: ti.template(), q: ti.types.ndarray(dtype=ti.f32, ndim=2),
                      out: ti.types.ndarray(dtype=ti.f32, ndim=2)):
    for i in range(q.shape[0]):
        dq = init.node_dq(ti.Vector([q[i, 0], q[i, 1], q[i, 2]]))
        for c in ti.static(range(8)):
            out[i, c] = dq[c]


def test_new_node_blends_its_four_nearest_nodes(rig, rng_seed):
    """Graph growth's node initialisation (``BlendedNodeInit``: a scan of the nodes its index
    holds): the float64 blend of the 4 nearest nodes (cKDTree) with Gaussian weights
    exp(-(d² - d₀²)/(2 r²)), for queries inside the nodes' cloud and far outside it."""
    from tifusion.solvers.dualquat import np_dq_blend, np_random_unit_dq
    from tifusion.surfel_fusion import BlendedNodeInit

    rng = np.random.default_rng(rng_seed + 15)
    b, graph = rig["builder"], rig["graph"]
    n = 400
    pos = (rng.uniform(-0.3, 0.3, (n, 3)) + [0.0, 0.0, 1.5]).astype(np.float32)
    dq = np_random_unit_dq(rng, n, max_angle=0.6, trans_scale=0.1).astype(np.float32)
    graph.from_numpy({"ref_pos": pos, "dq": dq, "node_radius": R_NODE})
    b.build_index()
    q = np.concatenate([rng.uniform(-0.3, 0.3, (60, 3)) + [0.0, 0.0, 1.5],      # among the nodes
                        rng.normal(size=(20, 3)) * 2.0 + [0.0, 0.0, 1.5]])       # mostly far outside
    q = q.astype(np.float32)
    d, idx = cKDTree(pos.astype(np.float64)).query(q.astype(np.float64), k=4)
    w = np.exp(-(d ** 2 - d[:, :1] ** 2) / (2.0 * R_NODE ** 2))
    want = np_dq_blend(dq[idx].astype(np.float64), w)
    out = np.zeros((len(q), 8), np.float32)
    _kernel_node_init(BlendedNodeInit(graph, b.knn.grid), q, out)
    # a DQ and its negative are the same transform: compare up to sign
    sign = np.where(np.sum(out[:, :4] * want[:, :4], axis=1) < 0, -1.0, 1.0)[:, None]
    np.testing.assert_allclose(sign * out, want, atol=2e-5)


@pytest.mark.parametrize("max_new", [256, 7], ids=["parallel", "past_max_new"])
def test_growth_blends_new_nodes_from_the_old_ones(rig, rng_seed, max_new):
    """Growth with ``BlendedNodeInit``: every new node's transform is the float64 blend of the
    4 nearest old nodes (cKDTree, ties aside) with the Gaussian weights, bitwise the same as the
    hook's one-thread ``node_dq`` at that position — by the parallel chunked scan (the old nodes
    span several chunks), and with ``max_new`` below the call's new nodes, by it for the first
    ``max_new`` and the one-thread scan for the rest; old nodes keep theirs."""
    from tifusion.solvers.dualquat import np_dq_blend, np_random_unit_dq
    from tifusion.surfel_fusion import BlendedNodeInit

    rng = np.random.default_rng(rng_seed + 16)
    s, b, graph = rig["surfels"], rig["builder"], rig["graph"]
    ball, _ = sphere(rng, 6000)
    g0, n0 = load_and_initialise(rig, ball)
    dq = np_random_unit_dq(rng, n0, max_angle=0.5, trans_scale=0.05).astype(np.float32)
    g0["dq"] = dq
    graph.from_numpy({k: g0[k] for k in ("ref_pos", "live_pos", "dq", "neighbours", "on_body")}
                     | {"node_radius": R_NODE})
    b.build_index()
    f, _ = plane(rng, 4000, (-0.25, -0.05, 1.25), (1, 0, 0), (0, 0, 1))
    start, cnt = s.append_numpy(surfel_rows(f))
    from tifusion.surfel_fusion import BLEND_SCAN_CHUNK

    init = BlendedNodeInit(graph, b.knn.grid, max_new=max_new)
    first, n_new = b.grow(start, cnt, node_init=init)
    assert first == n0 and n_new > 16 and n0 > 3 * BLEND_SCAN_CHUNK
    g = graph.to_numpy()
    np.testing.assert_array_equal(g["dq"][:n0], dq)
    new = g["ref_pos"][n0:].astype(np.float64)
    d, idx = cKDTree(g0["ref_pos"].astype(np.float64)).query(new, k=4)
    w = np.exp(-(d ** 2 - d[:, :1] ** 2) / (2.0 * R_NODE ** 2))
    want = np_dq_blend(dq[idx].astype(np.float64), w)
    got = g["dq"][n0:]
    sign = np.where(np.sum(got[:, :4] * want[:, :4], axis=1) < 0, -1.0, 1.0)[:, None]
    np.testing.assert_allclose(sign * got, want, atol=2e-5)
    # The same transforms as the one-thread scan (node_dq) at the new nodes' positions.
    out = np.zeros((n_new, 8), np.float32)
    graph.from_numpy({k: g0[k] for k in ("ref_pos", "live_pos", "dq", "neighbours", "on_body")}
                     | {"node_radius": R_NODE})
    b.build_index()
    _kernel_node_init(init, g["ref_pos"][n0:].copy(), out)
    np.testing.assert_array_equal(out, got)


def test_edge_scan_matches_the_ring_search(rng_seed):
    """Node edges by the parallel scan (every chunk count it allows) and by the grid's ring
    search are the same lists, ties included (a lattice: many equal distances), and match
    cKDTree; a scan's lists of a chunk it no longer uses do not leak into the next one."""
    rng = np.random.default_rng(rng_seed + 16)
    surfels = Surfels(4 * 512 * NODE_NEIGHBOURS)
    graph = DeformationGraph(512, node_radius=R_NODE)
    b = GraphBuilder(surfels, graph, edge_scan=True)
    assert b.edge_scan and b.edge_chunks == 4
    lattice = np.stack(np.meshgrid(*[np.arange(6) * 0.03] * 3, indexing="ij"), -1).reshape(-1, 3) + [0, 0, 2.0]
    cluster = rng.normal(size=(200, 3)) * 0.06 + [0.5, 0.0, 2.0]
    line = np.c_[np.arange(20) * 0.15, np.zeros(20), np.full(20, 3.0)]
    lonely = rng.uniform(-3, 3, (40, 3)) + [0.0, 0.0, 8.0]
    rest = np.concatenate([cluster, line, lonely])
    for pos, check in ((np.concatenate([lattice, rest]), False), (rest, True), (cluster[:7], True),
                       (lattice[:1], False)):
        pos = pos.astype(np.float32)
        graph.from_numpy({"ref_pos": pos})
        b.build_index()
        b.edge_scan = False
        b.update_edges()
        ring = graph.to_numpy()["neighbours"]
        b.edge_scan = True
        for chunks in (4, 3, 1, 2):
            graph.from_numpy({"ref_pos": pos, "neighbours": np.full((len(pos), NODE_NEIGHBOURS), 7, np.int32)})
            b.update_edges(chunks=chunks)
            g = graph.to_numpy()
            np.testing.assert_array_equal(g["neighbours"], ring, err_msg=f"{len(pos)} nodes, {chunks} chunks")
        if check:
            check_edges(g, b.options.max_edge_length)
    assert (ring == -1).all()                                # one node: no edge
    with pytest.raises(ValueError, match="chunks must be 1..4"):
        b.update_edges(chunks=5)
    # a surfel scratch smaller than one chunk's lists: the ring search
    assert not GraphBuilder(Surfels(SMALL_CAP), graph, edge_scan=True).edge_scan


def _graph_by_position(g, s):
    """A graph and its surfels' node links in row-order-free terms: nodes sorted by position,
    each node's edges and each surfel's 4 nodes as positions (NaN for none)."""
    pos = g["ref_pos"].astype(np.float64)
    order = np.lexsort(pos.T[::-1])
    at = lambda ids: np.where((ids >= 0)[..., None], pos[np.maximum(ids, 0)], np.nan)   # noqa: E731
    return pos[order], at(g["neighbours"])[order], at(s["node_ids"]), s["node_weights"]


def test_node_scan_matches_the_index(rig, rng_seed):
    """The builder's ``node_scan`` (coverage and spacing tests and the surfel → node KNN by a
    scan of the nodes, no index rebuild per growth call) gives the same graph, edges, surfel
    nodes and weights as the index, over a first sampling and two growth calls; it leaves the
    index behind until ``ensure_index``, and still refuses a graph changed behind its back."""
    rng = np.random.default_rng(rng_seed + 17)
    s, b, graph = rig["surfels"], rig["builder"], rig["graph"]
    ball, _ = sphere(rng, 6000)
    d_ball = None
    patch, _ = plane(rng, 3000, (-0.25, -0.05, 1.25), (1, 0, 0), (0, 0, 1))
    results, returned = [], []
    orig = (b.node_scan, b.edge_scan)
    for scan in (False, True, "deferred"):
        b.node_scan = b.edge_scan = bool(scan)        # (the ring-search edges would need the index)
        try:
            s.from_numpy(surfel_rows(ball))
            n0 = b.initialise()
            if d_ball is None:
                d_ball = cKDTree(graph.to_numpy()["ref_pos"].astype(np.float64)).query(ball.astype(np.float64))[0]
            covered = ball[d_ball < 0.9 * R_NODE][:1500]
            grown = []
            for rows in (covered, patch):
                start, cnt = s.append_numpy(surfel_rows(rows))
                if scan == "deferred":
                    # the growth call reads nothing: its edges and the rows' node KNN follow on
                    # the device; the result comes when asked for
                    taken = []
                    b._take_result = lambda edges_done, f=type(b)._take_result: taken.append(1) or f(b, edges_done)
                    try:
                        assert b.can_defer(cnt) and b.grow(start, cnt, defer=True) is None
                        assert b.pending and taken == []
                        out = b.finish_pending()
                        assert taken == [1] and not b.pending and b.finish_pending() is None
                        assert b.deferred_counts == b.last_counts == (graph.node_count(), 0)
                    finally:
                        del b._take_result
                else:
                    out = b.grow(start, cnt)
                returned.append(out)
                grown.append(out[1])
            assert grown[0] == 0 and grown[1] > 0
            if scan:
                n = graph.node_count()
                assert int(b.knn.grid.count[None]) == n0 < n        # the index fell behind
                assert b.ensure_index() == n and int(b.knn.grid.count[None]) == n
            results.append(_graph_by_position(graph.to_numpy(), s.to_numpy()))
        finally:
            b.node_scan, b.edge_scan = orig
    for other in results[1:]:
        for want, got in zip(results[0], other):
            np.testing.assert_array_equal(got, want)
    assert returned[2:4] == returned[4:6] == returned[0:2]
    check_edges(graph.to_numpy(), b.options.max_edge_length)
    # a graph changed outside the builder is refused in scan mode too
    b.node_scan = True
    try:
        graph.from_numpy({"ref_pos": ball[:5]})
        b.build_index()
        graph.from_numpy({"ref_pos": ball[:7]})
        with pytest.raises(RuntimeError, match="build_index"):
            b.sample_nodes()
        b.build_index()
        assert b.sample_nodes()[1] > 0
        # ... and by a deferred call, when its result is read (nothing appended)
        b.edge_scan = True
        graph.from_numpy({"ref_pos": ball[:5]})
        b.build_index()
        graph.from_numpy({"ref_pos": ball[:7]})
        assert b.sample_nodes(0, 1000, defer=True) is None
        with pytest.raises(RuntimeError, match="build_index"):
            b.finish_pending()
        assert not b.pending and graph.node_count() == 7
    finally:
        b.node_scan, b.edge_scan = orig
