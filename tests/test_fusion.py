"""Surfel fusion (solvers.fusion): index map, association, fusion, candidate appends through the
inverse warp, removal with compaction and the capacity limit, against float64 numpy references.

One 160×120 frame, one surfel container, one graph and one fuser serve every case (each kernel
compiles once); a second, tiny container shares the frame and graph for the capacity limit.
Scenes are written straight into the frame's maps (``Frame.from_numpy``) except the plane
sequence, which goes through ``preprocess``.
"""

import zlib
from types import SimpleNamespace

import numpy as np
import pytest
import taichi as ti
from scipy.spatial import cKDTree

from conftest import TOL_F32
from tifusion.fields.frame import PIXEL_EMPTY, PIXEL_SURFEL, Frame
from tifusion.fields.graph import DeformationGraph
from tifusion.fields.surfels import PER_SURFEL, Surfels
from tifusion.solvers import fusion as fu
from tifusion.solvers.dualquat import (np_dq_blend, np_dq_conj, np_dq_from_qt, np_dq_rotation,
                                       np_dq_transform_point, np_quat_from_rotvec)
from tifusion.solvers.fusion import FusionOptions, SurfelFuser
from tifusion.solvers.preprocess import PreprocessOptions, preprocess
from tifusion.solvers.warp import np_inverse_warp, np_surfel_node_weights, np_warp_surfels

H, W = 120, 160
S = 4
CAM = SimpleNamespace(width=W, height=H, fx=150.0, fy=146.0, cx=79.3, cy=60.2)
K = np.array([CAM.fx, CAM.fy, CAM.cx, CAM.cy])
R_NODE = 0.025
SURFEL_CAP = 40000
NODE_CAP = 1024
TINY_CAP = 50
DQ_ID = np.array([1.0, 0, 0, 0, 0, 0, 0, 0])

# Reference position of an appended surfel against T⁻¹ x in float64, metres (the bound).
TOL_REF_M = 1e-5
# Distances to a decision threshold below which a candidate's outcome is a float32 coin toss:
# metres for distances, unitless for the weight sum and the strain (a 5 mm finite difference of
# ~1 m float32 coordinates carries ~1e-4 relative error).
AMBIGUOUS_M = 1e-5
AMBIGUOUS_STRAIN = 2e-3
# Plane sequence: fused spread against the noise (the 0.4×).
NOISE_RATIO = 0.4


# ---------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def rig():
    frame = Frame(H, W, CAM)
    surfels = Surfels(SURFEL_CAP)
    graph = DeformationGraph(NODE_CAP, node_radius=R_NODE)
    return SimpleNamespace(frame=frame, surfels=surfels, graph=graph, fuser=SurfelFuser(surfels, graph, frame))


@pytest.fixture
def fuser(rig):
    """The shared fuser with default options (tests change them on it)."""
    rig.fuser.options = FusionOptions()
    return rig.fuser


# ---------------------------------------------------------------------------- scene helpers


def rays(u, v):
    """Camera rays (..., 3) with z = 1 through pixel coordinates (u, v)."""
    u, v = np.broadcast_arrays(np.asarray(u, np.float64), np.asarray(v, np.float64))
    return np.stack([(u - CAM.cx) / CAM.fx, (v - CAM.cy) / CAM.fy, np.ones_like(u)], -1)


def pixel_grid():
    return np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))


def load_maps(frame, vertex, normal, valid, radius=0.003, color=None, foreground=None):
    """Write a scene into the frame's preprocessed maps: vertex/normal (H, W, 3), valid (H, W) bool."""
    valid = np.asarray(valid, bool)
    fg = valid if foreground is None else np.asarray(foreground, bool) & valid
    vertex = np.where(valid[..., None], vertex, 0.0)
    d = {"depth": vertex[..., 2].astype(np.float32), "vertex": vertex.astype(np.float32),
         "normal": np.where(valid[..., None], normal, 0.0).astype(np.float32),
         "radius": np.where(valid, radius, 0.0).astype(np.float32),
         "valid": np.where(valid, PIXEL_SURFEL, PIXEL_EMPTY).astype(np.uint8),
         "foreground": fg.astype(np.uint8),
         "color": np.zeros((H, W, 3), np.uint8) if color is None else color}
    frame.from_numpy(d)


def plane_maps(valid, z0=1.0, slope=(0.0, 0.0)):
    """Vertex and normal maps of the plane z = z0 + sx x + sy y seen through every pixel."""
    u, v = pixel_grid()
    r = rays(u, v)
    z = z0 / (1.0 - slope[0] * r[..., 0] - slope[1] * r[..., 1])
    n = np.array([slope[0], slope[1], -1.0])
    n /= np.linalg.norm(n)
    return r * z[..., None], np.broadcast_to(n, (H, W, 3)).copy()


def surfel_dict(pos, normal, conf=1.0, radius=0.003, t_init=0, t_obs=0, node_ids=-1, node_weights=0.0,
                color=0, ref_pos=None, ref_normal=None):
    n = len(pos)
    live_pc = np.c_[pos, np.broadcast_to(conf, n)].astype(np.float32)
    live_nr = np.c_[normal, np.broadcast_to(radius, n)].astype(np.float32)
    ref_pc = live_pc if ref_pos is None else np.c_[ref_pos, live_pc[:, 3]].astype(np.float32)
    ref_nr = live_nr if ref_normal is None else np.c_[ref_normal, live_nr[:, 3]].astype(np.float32)
    return {"ref_pos_conf": ref_pc, "ref_normal_radius": ref_nr, "live_pos_conf": live_pc,
            "live_normal_radius": live_nr, "t_init": np.broadcast_to(t_init, n).astype(np.int32),
            "t_obs": np.broadcast_to(t_obs, n).astype(np.int32),
            "node_ids": np.broadcast_to(node_ids, (n, 4)).astype(np.int32),
            "node_weights": np.broadcast_to(node_weights, (n, 4)).astype(np.float32),
            "color": np.broadcast_to(color, (n, 3)).astype(np.uint8)}


def load_graph(graph, live_pos, dq):
    """Nodes whose transforms dq (n, 8) carry them to ``live_pos``: ref = dq⁻¹ live."""
    live_pos = np.asarray(live_pos, np.float64).reshape(-1, 3)
    dq = np.broadcast_to(np.asarray(dq, np.float64), (len(live_pos), 8))
    ref = np_dq_transform_point(np_dq_conj(dq), live_pos)
    graph.from_numpy({"ref_pos": ref.astype(np.float32), "dq": dq.astype(np.float32)})
    return ref


def rigid_dq(rotvec, t):
    return np_dq_from_qt(np_quat_from_rotvec(np.asarray(rotvec, np.float64)), np.asarray(t, np.float64))


# ---------------------------------------------------------------------------- numpy references


def np_index_map(pos):
    """Float64 z-buffer of positions (n, 3): per supersampled cell the nearest surfel (ties: the
    smaller id; depths compared in float32 as stored), −1 empty."""
    p = np.asarray(pos, np.float64)
    out = -np.ones((S * H, S * W), np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = fu.np_project(p, K)
    fu_, fv_ = S * (uv[:, 0] + 0.5), S * (uv[:, 1] + 0.5)
    ok = (p[:, 2] > 0) & (fu_ >= 0) & (fu_ < S * W) & (fv_ >= 0) & (fv_ < S * H)
    idx = np.nonzero(ok)[0]
    cell = np.floor(fv_[idx]).astype(np.int64) * (S * W) + np.floor(fu_[idx]).astype(np.int64)
    order = np.lexsort((idx, np.asarray(pos, np.float32)[idx, 2], cell))
    first = np.unique(cell[order], return_index=True)[1]
    out.reshape(-1)[cell[order][first]] = idx[order][first]
    return out


def np_cell(pos):
    """(row, col) index-map cells of positions (n, 3) in front of the camera, float64."""
    uv = fu.np_project(pos, K)
    return np.floor(S * (uv[:, 1] + 0.5)).astype(int), np.floor(S * (uv[:, 0] + 0.5)).astype(int)


def np_candidates(x, live_nodes, dq, o):
    """The outcome of each candidate at x (m, 3) through the float64 rules of the module docstring.

    Returns status (m,) (``PIX_APPENDED`` for accepted), ids (m, 4) kept nodes (−1 padding),
    v_ref (m, 3), and ambiguous (m,) bool: some decision lay within float32 reach of its threshold.
    """
    x = np.asarray(x, np.float64)
    live_nodes = np.asarray(live_nodes, np.float64)
    dq = np.asarray(dq, np.float64)
    m = len(x)
    status = np.full(m, fu.PIX_UNCOVERED)
    ids = -np.ones((m, 4), int)
    v_ref = np.zeros((m, 3))
    amb = np.zeros(m, bool)
    inv = 1.0 / (2.0 * R_NODE ** 2)
    for c in range(m):
        d = np.linalg.norm(live_nodes - x[c], axis=1)
        order = np.argsort(d, kind="stable")
        amb[c] |= np.any(np.abs(d[order[:5]] - o.node_search_radius) < AMBIGUOUS_M)
        if len(order) > 4:
            amb[c] |= d[order[4]] - d[order[3]] < AMBIGUOUS_M
        near = [k for k in order[:4] if d[k] < o.node_search_radius]
        if not near:
            continue
        amb[c] |= abs(d[near[0]] - o.nearest_node_max) < AMBIGUOUS_M
        if d[near[0]] > o.nearest_node_max:
            continue
        y0 = np_dq_transform_point(np_dq_conj(dq[near[0]]), x[c])
        kept = [near[0]]
        for k in near[1:]:
            dist = np.linalg.norm(np_dq_transform_point(np_dq_conj(dq[k]), x[c]) - y0)
            amb[c] |= abs(dist - o.topology_threshold) < AMBIGUOUS_M
            if dist <= o.topology_threshold:
                kept.append(k)
        w_sum = np.exp(-d[kept] ** 2 * inv).sum()
        amb[c] |= abs(w_sum - o.delta_nn) < 1e-5
        if w_sum <= o.delta_nn:
            continue

        def back(y):
            d2 = ((live_nodes[kept] - y) ** 2).sum(1)
            w = np.exp(-(d2 - d2.min()) * inv)
            return np_dq_transform_point(np_dq_conj(np_dq_blend(dq[kept], w / w.sum())), y)

        v = back(x[c])
        strain = 0.0
        for a in range(3):
            e = np.zeros(3)
            e[a] = o.strain_step
            strain += max(0.0, (back(x[c] + e) - v)[a] - o.strain_step) / o.strain_step
        amb[c] |= abs(strain - o.strain_max) < AMBIGUOUS_STRAIN
        status[c] = fu.PIX_STRAINED if strain > o.strain_max else fu.PIX_APPENDED
        ids[c, :len(kept)] = kept
        v_ref[c] = v
    return status, ids, v_ref, amb


# ---------------------------------------------------------------------------- math twins


def _run_twin(fn, inputs, out_dim):
    m = inputs[0].shape[0]
    fin = [ti.Vector.field(x.shape[1], ti.f32, shape=m) for x in inputs]
    out = ti.Vector.field(out_dim, ti.f32, shape=m)
    for f, x in zip(fin, inputs):
        f.from_numpy(x.astype(np.float32))

    @ti.kernel
    def run():
        for i in range(m):
            out[i] = fn(*[f[i] for f in ti.static(fin)])

    run()
    return out.to_numpy().astype(np.float64)


@pytest.mark.parametrize("twin", fu.TWINS, ids=[t[0] for t in fu.TWINS])
def test_twin_pair(twin):
    name, ti_fn, np_fn, in_dims, out_shape, scale, domain = twin
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    xs = [x.astype(np.float32).astype(np.float64) for x in domain(rng, 257, scale)]
    assert [x.shape[1] for x in xs] == list(in_dims)
    got = _run_twin(ti_fn, xs, out_shape[0])
    ref = np_fn(*xs)
    assert np.abs(got - ref).max() <= TOL_F32 * max(1.0, np.abs(ref).max())
    assert np.abs(ref).max() > 0.1


# ---------------------------------------------------------------------------- index map


def test_index_map_is_the_nearest_surfel_per_cell(rig, fuser):
    rng = np.random.default_rng(1)
    n = 3000
    cells = rng.choice(S * H * S * W, 700, replace=False)
    drawn = cells[rng.integers(0, len(cells), n)]
    cv, cu = np.divmod(drawn, S * W)
    # cell centres, jittered well inside the cell (float32 rounding never crosses a border)
    u = (cu + 0.5 + rng.uniform(-0.35, 0.35, n)) / S - 0.5
    v = (cv + 0.5 + rng.uniform(-0.35, 0.35, n)) / S - 0.5
    pos = rays(u, v) * rng.uniform(0.6, 3.0, n)[:, None]
    # an exact depth tie in a cell of its own: the smaller id wins
    tie_cell = next(c for c in range(S * H * S * W) if c not in set(cells))
    tv, tu = divmod(tie_cell, S * W)
    tie = rays((tu + 0.5 + np.array([0.2, -0.2])) / S - 0.5, (tv + 0.5) / S - 0.5) * 1.25
    # outside the image and behind the camera
    out = np.r_[rays(np.array([-3.0, W + 2.0]), np.array([10.0, 10.0])),
                rays(np.array([30.0]), np.array([-2.0]))] * 1.5
    behind = rays(np.array([40.0, 80.0]), np.array([30.0, 50.0])) * -1.0
    pos = np.r_[pos, tie, out, behind]
    normal = np.tile([0.0, 0.0, -1.0], (len(pos), 1))
    rig.surfels.from_numpy(surfel_dict(pos, normal))
    fuser.render_index_map()
    got = rig.frame.index_map.to_numpy()
    want = np_index_map(pos.astype(np.float32))
    np.testing.assert_array_equal(got, want)
    assert got[tv, tu] == n                                    # the first of the tied pair
    assert (got >= 0).sum() == len(np.unique(drawn)) + 1 < n   # one winner per occupied cell
    assert not np.isin(np.arange(n + 2, len(pos)), got).any()  # nothing off-image or behind


# ---------------------------------------------------------------------------- association and fusion


def test_association_rules_and_fusion(rig, fuser):
    """Constructed pixels: depth gate, normal gate, confidence, nearest on ties; fused values and
    the reference records through the surfels' own (non-rigid) warps."""
    rng = np.random.default_rng(2)
    t = 5
    z_m = 1.0
    n_m = np.array([0.0, 0.0, -1.0])
    rot60 = np.array([0.0, np.sin(np.pi / 3), -np.cos(np.pi / 3)])   # 60° from n_m
    # pixel → surfels as (du, dv, dz metres, normal, confidence, radius)
    cases = {
        "A": ((30, 40), [(0.1, -0.1, 0.002, n_m, 3.0, 0.004)]),
        "B": ((30, 60), [(0.1, -0.1, 0.005, n_m, 3.0, 0.004)]),
        "C": ((30, 80), [(0.1, -0.1, 0.001, rot60, 3.0, 0.004)]),
        "D": ((60, 40), [(-0.3, -0.3, 0.0025, n_m, 5.0, 0.002), (0.3, 0.3, 0.0005, n_m, 3.0, 0.004)]),
        "E": ((60, 60), [(-0.3, -0.3, -0.0025, n_m, 4.0, 0.004), (0.3, 0.3, 0.001, n_m, 4.0, 0.004)]),
        "F": ((60, 80), [(0.1, -0.1, 0.0029, n_m, 1.0, 0.004)]),
        "G": ((60, 100), [(0.1, -0.1, 0.0031, n_m, 1.0, 0.004)]),
        "cap": ((30, 120), [(0.1, -0.1, 0.001, n_m, 2400.0, 0.004)]),
        "cand": ((90, 120), []),
        "grazing": ((90, 80), []),
    }
    want_match = {"A": 0, "B": None, "C": None, "D": 0, "E": 1, "F": 0, "G": None, "cap": 0}
    valid = np.zeros((H, W), bool)
    for (i, j), _ in cases.values():
        valid[i, j] = True
    vertex, normal = plane_maps(valid, z0=z_m)
    gi, gj = cases["grazing"][0]
    normal[gi, gj] = [np.sin(np.radians(80.0)), 0.0, -np.cos(np.radians(80.0))]
    color = rng.integers(0, 256, (H, W, 3)).astype(np.uint8)
    load_maps(rig.frame, vertex, normal, valid, radius=0.003, color=color)

    # two nodes with different transforms; surfel A blends them 0.7 / 0.3
    dq = np.stack([rigid_dq([0.0, 0.2, 0.05], [0.03, -0.01, 0.02]), rigid_dq([0.1, -0.1, 0.0], [-0.02, 0.0, 0.04])])
    load_graph(rig.graph, [[0.0, 0.0, 1.0], [0.05, 0.0, 1.0]], dq)
    pos, nrm, conf, rad, owner = [], [], [], [], []
    for name, ((i, j), surf) in cases.items():
        for du, dv, dz, nn, c, r in surf:
            pos.append(rays(j + du, i + dv) * (z_m + dz))
            nrm.append(nn)
            conf.append(c)
            rad.append(r)
            owner.append(name)
    pos, nrm, conf, rad = np.array(pos), np.array(nrm), np.array(conf), np.array(rad)
    rows = surfel_dict(pos, nrm, conf=conf, radius=rad, t_init=0, t_obs=1,
                       color=rng.integers(0, 256, (len(pos), 3)),
                       ref_pos=rng.normal(size=(len(pos), 3)), ref_normal=np.tile([1.0, 0, 0], (len(pos), 1)))
    a = owner.index("A")
    rows["node_ids"][a] = [0, 1, -1, -1]
    rows["node_weights"][a] = [0.7, 0.3, 0.0, 0.0]
    rig.surfels.from_numpy(rows)
    before = rig.surfels.to_numpy()

    fuser.render_index_map()
    fuser.fuse_and_collect_candidates(t)
    match = fuser.match.to_numpy()
    status = fuser.pixel_status.to_numpy()
    after = rig.surfels.to_numpy()

    first = {name: owner.index(name) for name in want_match}
    fused = []
    for name, k in want_match.items():
        (i, j), _ = cases[name]
        if k is None:
            assert match[i, j] == -1, name
            assert status[i, j] == fu.PIX_OCCUPIED, name
        else:
            assert match[i, j] == first[name] + k, name
            assert status[i, j] == fu.PIX_MATCHED, name
            fused.append((first[name] + k, i, j))
    assert status[cases["cand"][0]] == fu.PIX_CANDIDATE
    assert status[cases["grazing"][0]] == fu.PIX_GRAZING
    assert status[~valid].max() == fu.PIX_NONE
    st = fuser.stats()
    assert (st["matched"], st["occupied"], st["candidates"], st["grazing"]) == (5, 3, 1, 1)

    # fused values against float64, untouched rows bit for bit
    ids = np.array([f[0] for f in fused])
    x = vertex[[f[1] for f in fused], [f[2] for f in fused]]
    nx = normal[[f[1] for f in fused], [f[2] for f in fused]]
    c = before["live_pos_conf"][ids, 3].astype(np.float64)
    want_pos = fu.np_fuse_point(before["live_pos_conf"][ids, :3], c, x, np.ones_like(c))
    want_n = fu.np_fuse_normal(before["live_normal_radius"][ids, :3], c, nx, np.ones_like(c))
    np.testing.assert_allclose(after["live_pos_conf"][ids, :3], want_pos, atol=TOL_F32)
    np.testing.assert_allclose(after["live_normal_radius"][ids, :3], want_n, atol=TOL_F32)
    np.testing.assert_array_equal(after["live_pos_conf"][ids, 3], np.minimum(c + 1, 2400))
    assert c.max() == 2400                                       # the cap is exercised
    np.testing.assert_array_equal(after["live_normal_radius"][ids, 3],
                                  np.minimum(before["live_normal_radius"][ids, 3], np.float32(0.003)))
    np.testing.assert_array_equal(after["t_obs"][ids], t)
    obs = color[[f[1] for f in fused], [f[2] for f in fused]].astype(np.float64)
    want_rgb = np.floor((c[:, None] * before["color"][ids] + obs) / (c[:, None] + 1) + 0.5)
    np.testing.assert_array_equal(after["color"][ids], want_rgb)
    # reference = the inverse of each surfel's own blend (A: two nodes; others: identity)
    ref_p, ref_n = np_inverse_warp(after["live_pos_conf"][ids, :3], after["live_normal_radius"][ids, :3],
                                   after["node_ids"][ids], after["node_weights"][ids], dq)
    np.testing.assert_allclose(after["ref_pos_conf"][ids, :3], ref_p, atol=TOL_F32)
    np.testing.assert_allclose(after["ref_normal_radius"][ids, :3], ref_n, atol=TOL_F32)
    np.testing.assert_array_equal(after["ref_pos_conf"][ids, 3], after["live_pos_conf"][ids, 3])
    back_p, _ = np_warp_surfels(after["ref_pos_conf"][ids, :3], after["ref_normal_radius"][ids, :3],
                                after["node_ids"][ids], after["node_weights"][ids], dq)
    np.testing.assert_allclose(back_p, after["live_pos_conf"][ids, :3], atol=TOL_F32)
    assert np.linalg.norm(ref_p[list(ids).index(a)] - after["live_pos_conf"][a, :3]) > 0.01  # A is warped
    others = np.setdiff1d(np.arange(len(pos)), ids)
    for name, _, _ in PER_SURFEL:
        np.testing.assert_array_equal(after[name][others], before[name][others], err_msg=name)


# ---------------------------------------------------------------------------- a static plane


def test_static_plane_sequence(rig, fuser):
    """30 noisy frames of a static plane through preprocess: first frame, fusion, a region
    revealed at frame 10, no duplicates, bounded count, noise averaged down."""
    rng = np.random.default_rng(3)
    sigma = 0.002
    plane_n = np.array([-0.15, -0.1, 1.0])
    plane_d = 1.2
    u, v = pixel_grid()
    r = rays(u, v)
    z = plane_d / (r @ plane_n)                                  # depth of the plane n·X = d
    hole = (slice(50, 71), slice(60, 91))
    gx, gy = np.meshgrid(np.arange(-0.7, 0.71, 0.05), np.arange(-0.55, 0.56, 0.05))
    nodes = np.c_[gx.ravel(), gy.ravel(), plane_d + 0.15 * gx.ravel() + 0.1 * gy.ravel()]
    load_graph(rig.graph, nodes, DQ_ID)
    pre = PreprocessOptions(border_px=8)

    def dist(p):
        return (np.asarray(p, np.float64) @ plane_n - plane_d) / np.linalg.norm(plane_n)

    def interior(p, margin=15):
        uv = fu.np_project(p, K)
        return (uv[:, 0] > margin) & (uv[:, 0] < W - 1 - margin) & (uv[:, 1] > margin) & (uv[:, 1] < H - 1 - margin)

    def upload(t):
        depth = z + rng.normal(0.0, sigma, z.shape)
        if t < 10:
            depth[hole] = 0.0
        rig.frame.upload(depth.astype(np.float32), frame_index=t)
        preprocess(rig.frame, pre)

    upload(0)
    fuser.first_frame(0)
    maps = rig.frame.to_numpy()
    first = rig.surfels.to_numpy()
    sel = (maps["valid"] == PIXEL_SURFEL) & (maps["foreground"] != 0)
    assert first["count"] == sel.sum() > 10000
    np.testing.assert_array_equal(first["live_pos_conf"][:, :3], maps["vertex"][sel])
    np.testing.assert_array_equal(first["live_normal_radius"][:, :3], maps["normal"][sel])
    np.testing.assert_array_equal(first["live_normal_radius"][:, 3], maps["radius"][sel])
    np.testing.assert_array_equal(first["ref_pos_conf"], first["live_pos_conf"])
    assert (first["live_pos_conf"][:, 3] == 1).all() and (first["node_ids"] == -1).all()
    np.testing.assert_array_equal(fuser.pixel_status.to_numpy() == fu.PIX_APPENDED, sel)
    p0 = first["live_pos_conf"][:, :3]
    noise0 = dist(p0[interior(p0)]).std()          # the single-frame noise left by preprocess

    counts = []
    for t in range(1, 30):
        upload(t)
        fuser.step(t)
        counts.append(rig.surfels.live_count())
        st = fuser.stats()
        if t == 10:
            appended_at_reveal = st["appended"]
            start, n = rig.surfels.last_append_range()
            assert (start, n) == (counts[-2], st["appended"])
        else:
            assert st["appended"] == 0, t
        assert st["removed_unstable"] == st["removed_redundant"] == st["dropped"] == 0
    # the revealed hole: all but the 1 px ring next to the old surfels is appended at frame 10
    hole_px = (hole[0].stop - hole[0].start) * (hole[1].stop - hole[1].start)
    inner_px = (hole[0].stop - hole[0].start - 2) * (hole[1].stop - hole[1].start - 2)
    assert inner_px <= appended_at_reveal <= hole_px
    assert counts[9:] == [counts[9]] * len(counts[9:])         # settled after the reveal
    assert counts[0] == first["count"] and counts[9] == first["count"] + appended_at_reveal

    d = rig.surfels.to_numpy()
    p, conf = d["live_pos_conf"][:, :3], d["live_pos_conf"][:, 3]
    old = d["t_init"] == 0
    assert np.median(conf[old]) == 30 and np.mean(conf[old] >= 28) > 0.95
    assert np.median(conf[~old]) == 20                           # seen from frame 10 on
    # noise: against the raw depth noise (whole model) and the preprocessed single frame (interior)
    assert dist(p).std() <= NOISE_RATIO * sigma
    assert dist(p[interior(p)]).std() <= NOISE_RATIO * noise0
    # identity warp: the reference records follow the live ones
    np.testing.assert_allclose(d["ref_pos_conf"], d["live_pos_conf"], atol=TOL_F32)
    # no duplicates: no two surfels within 1 mm with agreeing normals
    pairs = cKDTree(p).query_pairs(0.001, output_type="ndarray")
    nrm = d["live_normal_radius"][:, :3]
    assert len(pairs) == 0 or (np.sum(nrm[pairs[:, 0]] * nrm[pairs[:, 1]], axis=1) < 0.8).all()


# ---------------------------------------------------------------------------- appends


def _candidate_frame(rig, fuser, t, valid, vertex, normal, surfels=None, color=None):
    """Load a frame and surfels, run render → fuse → append; return (status before the append,
    status after, the surfels)."""
    load_maps(rig.frame, vertex, normal, valid, radius=0.003, color=color)
    rig.surfels.from_numpy(surfels if surfels is not None else surfel_dict(np.zeros((0, 3)), np.zeros((0, 3))))
    fuser.render_index_map()
    fuser.fuse_and_collect_candidates(t)
    before = fuser.pixel_status.to_numpy()
    fuser.append_candidates(t)
    return before, fuser.pixel_status.to_numpy(), rig.surfels.to_numpy()


def _check_against_numpy(fuser, vertex, before, after, live_nodes, dq):
    """Every candidate's outcome against np_candidates; returns (pixel mask, ids, v_ref) of the
    accepted ones in image order."""
    cand = before == fu.PIX_CANDIDATE
    status, ids, v_ref, amb = np_candidates(vertex[cand], live_nodes, dq, fuser.options)
    got = after[cand]
    assert amb.mean() < 0.05
    np.testing.assert_array_equal(got[~amb], status[~amb])
    acc = got == fu.PIX_APPENDED
    assert (acc == (status == fu.PIX_APPENDED))[~amb].all()
    mask = np.zeros_like(cand)
    mask[cand] = acc
    return mask, ids[acc], v_ref[acc], amb[acc]


def test_append_revealed_region_through_rigid_inverse_warp(rig, fuser):
    t = 7
    rng = np.random.default_rng(4)
    valid = np.zeros((H, W), bool)
    valid[20:101, 10:151] = True
    vertex, normal = plane_maps(valid, z0=1.0, slope=(0.1, 0.0))
    color = rng.integers(0, 256, (H, W, 3)).astype(np.uint8)
    seen = np.zeros((H, W), bool)
    seen[20:101, 10:50] = True                                   # already in the model
    old = surfel_dict(vertex[seen], normal[seen], conf=12.0, t_init=0, t_obs=t - 1)
    # nodes on the left part of the plane (x ≤ 0.14 m), all moved by one rigid transform
    T = rigid_dq([0.1, -0.25, 0.05], [0.03, -0.02, 0.05])
    gx, gy = np.meshgrid(np.arange(-0.46, 0.141, 0.04), np.arange(-0.28, 0.281, 0.04))
    live_nodes = np.c_[gx.ravel(), gy.ravel(), 1.0 + 0.1 * gx.ravel()]
    ref_nodes = load_graph(rig.graph, live_nodes, T)
    dq = np.tile(T, (len(live_nodes), 1))

    before, after, d = _candidate_frame(rig, fuser, t, valid, vertex, normal, surfels=old, color=color)
    # the seen part matched; its 1 px border occupied; every other pixel a candidate
    assert (before[seen] == fu.PIX_MATCHED).all()
    assert (before[20:101, 50] == fu.PIX_OCCUPIED).all()
    np.testing.assert_array_equal(before == fu.PIX_CANDIDATE, valid & ~seen & (np.arange(W) > 50)[None, :])

    mask, ids, v_ref, amb = _check_against_numpy(fuser, vertex, before, after, live_nodes, dq)
    n_old = len(old["t_init"])
    start, n = rig.surfels.last_append_range()
    assert (start, n) == (n_old, mask.sum()) and n > 1500 and d["count"] == n_old + n
    new = slice(n_old, n_old + n)
    x = vertex[mask]                                             # image order = row order
    np.testing.assert_array_equal(d["live_pos_conf"][new, :3], x.astype(np.float32))
    np.testing.assert_array_equal(d["live_pos_conf"][new, 3], 1.0)
    np.testing.assert_array_equal(d["t_init"][new], t)
    np.testing.assert_array_equal(d["t_obs"][new], t)
    np.testing.assert_array_equal(d["color"][new], color[mask])
    # ref = T⁻¹ x, n_ref = R(T)ᵀ n
    want_ref = np_dq_transform_point(np_dq_conj(T), x)
    assert np.abs(d["ref_pos_conf"][new, :3] - want_ref).max() <= TOL_REF_M
    np.testing.assert_allclose(d["ref_normal_radius"][new, :3], normal[mask] @ np_dq_rotation(T), atol=TOL_F32)
    np.testing.assert_allclose(d["ref_pos_conf"][new, :3], v_ref, atol=TOL_REF_M)
    # nodes: the 4 nearest live nodes (rigid: all agree), weights in the reference frame
    _, knn = cKDTree(live_nodes).query(x, 4)
    near_tie = amb | (np.abs(np.diff(np.linalg.norm(live_nodes[knn] - x[:, None], axis=2), axis=1)) < 1e-6).any(1)
    np.testing.assert_array_equal(d["node_ids"][new][~near_tie], knn[~near_tie])
    np.testing.assert_array_equal(d["node_ids"][new][~near_tie], ids[~near_tie])
    want_w = np_surfel_node_weights(d["ref_pos_conf"][new, :3], d["node_ids"][new], ref_nodes, R_NODE)
    np.testing.assert_allclose(d["node_weights"][new], want_w, atol=TOL_F32)
    back, _ = np_warp_surfels(d["ref_pos_conf"][new, :3], d["ref_normal_radius"][new, :3], d["node_ids"][new],
                              d["node_weights"][new], dq)
    assert np.abs(back - x).max() <= TOL_REF_M
    # the live graph was refreshed from ref and dq
    np.testing.assert_allclose(rig.graph.live_pos.to_numpy()[:len(live_nodes)], live_nodes, atol=TOL_F32)
    # far from every node: flagged uncovered, never appended
    far = (before == fu.PIX_CANDIDATE) & (cKDTree(live_nodes).query(vertex)[0] > 0.05 + AMBIGUOUS_M)
    assert far.sum() > 500 and (after[far] == fu.PIX_UNCOVERED).all()
    assert fuser.stats()["uncovered"] == (after == fu.PIX_UNCOVERED).sum() >= far.sum()
    assert fuser.stats()["appended"] == n

    # δ_nn above any reachable weight sum: every candidate is uncovered, nothing appended
    fuser.options = FusionOptions(delta_nn=5.0)
    before, after, d = _candidate_frame(rig, fuser, t, valid, vertex, normal, surfels=old, color=color)
    assert ((after == fu.PIX_UNCOVERED) == (before == fu.PIX_CANDIDATE)).all()
    assert d["count"] == n_old and rig.surfels.last_append_range() == (n_old, 0)


def test_topology_check_drops_a_disagreeing_node(rig, fuser):
    t = 3
    valid = np.zeros((H, W), bool)
    valid[45:56, 75:86] = True                                   # within 5 cm of the centre
    vertex, normal = plane_maps(valid, z0=1.0)
    centre = vertex[50, 80]
    # A (identity) at the patch centre, C (identity) 3 cm to the side, B 2 cm in front of A with a
    # 20 cm motion: near in the live frame, far in the reference (a hand against the face)
    live_nodes = np.array([centre, centre + [0.0, 0.0, -0.02], centre + [0.03, 0.0, 0.0]])
    dq = np.stack([DQ_ID, rigid_dq([0.0, 0.0, 0.0], [0.0, 0.0, -0.2]), DQ_ID])
    load_graph(rig.graph, live_nodes, dq)

    before, after, d = _candidate_frame(rig, fuser, t, valid, vertex, normal)
    mask, ids, v_ref, _ = _check_against_numpy(fuser, vertex, before, after, live_nodes, dq)
    assert mask.sum() == valid.sum()
    assert not (d["node_ids"] == 1).any() and (d["node_ids"][:, 0] >= 0).all()
    assert fuser.stats()["topology_nodes_dropped"] == valid.sum()
    np.testing.assert_array_equal(d["node_ids"], ids)
    np.testing.assert_allclose(d["ref_pos_conf"][:, :3], vertex[mask], atol=TOL_REF_M)   # A and C: identity

    # without the check, B joins every neighbourhood and drags the reference positions away
    fuser.options = FusionOptions(topology_threshold=1.0)
    before, after, d = _candidate_frame(rig, fuser, t, valid, vertex, normal)
    mask, ids, v_ref, _ = _check_against_numpy(fuser, vertex, before, after, live_nodes, dq)
    assert (d["node_ids"] == 1).any(axis=1).all()
    assert np.linalg.norm(d["ref_pos_conf"][:, :3] - vertex[mask], axis=1).min() > 0.01


def test_strain_check_rejects_a_stretching_inverse_warp(rig, fuser):
    t = 4
    valid = np.zeros((H, W), bool)
    valid[45:56, 60:101] = True
    vertex, normal = plane_maps(valid, z0=1.0)
    centre = vertex[50, 80]
    # two nodes 3 cm apart whose reference positions differ by 2.9 cm more than their live ones:
    # within the topology threshold, but the inverse warp stretches x between them
    live_nodes = np.array([centre - [0.015, 0.0, 0.0], centre + [0.015, 0.0, 0.0]])
    dq = np.stack([DQ_ID, rigid_dq([0.0, 0.0, 0.0], [-0.029, 0.0, 0.0])])
    load_graph(rig.graph, live_nodes, dq)
    before, after, d = _candidate_frame(rig, fuser, t, valid, vertex, normal)
    mask, ids, v_ref, _ = _check_against_numpy(fuser, vertex, before, after, live_nodes, dq)
    strained = after == fu.PIX_STRAINED
    assert strained.sum() >= 20 and mask.sum() >= 100
    assert fuser.stats()["strained"] == strained.sum()
    assert d["count"] == mask.sum()
    np.testing.assert_allclose(d["ref_pos_conf"][:, :3], v_ref, atol=TOL_REF_M)


# ---------------------------------------------------------------------------- removal


def test_removal_of_unstable_surfels_and_compaction(rig, fuser):
    rng = np.random.default_rng(5)
    t = 100
    n = 600
    pos = rng.uniform(-1, 1, (n, 3))
    pos[:, 2] = -np.abs(pos[:, 2]) - 0.1                        # behind the camera: no redundancy
    normal = rng.normal(size=(n, 3))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    rows = surfel_dict(pos, normal, conf=rng.integers(1, 20, n).astype(np.float32),
                       radius=rng.uniform(1e-3, 5e-3, n), t_init=rng.integers(40, 101, n),
                       t_obs=rng.integers(92, 101, n), node_ids=rng.integers(-1, 50, (n, 4)),
                       node_weights=rng.uniform(0, 1, (n, 4)), color=rng.integers(0, 256, (n, 3)),
                       ref_pos=rng.normal(size=(n, 3)), ref_normal=rng.normal(size=(n, 3)))
    rows["on_body"] = rng.integers(0, 2, n).astype(np.int32)
    rows["body_ids"] = rng.integers(-1, 6890, (n, 4)).astype(np.int32)
    rows["body_weights"] = rng.uniform(0, 1, (n, 4)).astype(np.float32)
    rows["t_init"][:2] = t - 30                                  # exactly 30 frames: not "older"
    rows["live_pos_conf"][:2, 3] = 1.0
    rows["t_init"][2:4] = t - 31
    rows["live_pos_conf"][2:4, 3] = 10.0                         # exactly 10: stable
    age = t - rows["t_init"]
    conf = rows["live_pos_conf"][:, 3]
    observed = rows["t_obs"] == t
    for keep_observed in (True, False):
        fuser.options = FusionOptions(keep_observed=keep_observed)
        rig.surfels.from_numpy(rows)
        fuser.render_index_map()
        fuser.remove_unstable_and_redundant(t)
        unstable = (age > 30) & (conf < 10)
        keep = ~unstable | (observed if keep_observed else False)
        assert 100 < (~keep).sum() < n - 100 and (unstable & observed).sum() > 5
        got = rig.surfels.to_numpy()
        assert got["count"] == keep.sum()
        for name, _, _ in PER_SURFEL:
            np.testing.assert_array_equal(got[name], rows[name][keep], err_msg=name)
        assert fuser.stats()["removed_unstable"] == (~keep).sum()
        assert rig.surfels.last_removed[None] == (~keep).sum()


def test_removal_of_redundant_surfels(rig, fuser):
    """A surfel behind 49 agreeing surfels (within 3 mm) goes; one behind 48 stays (SurfelWarp:
    more than 48); the front layers, whose members disagree with half of their neighbours (±30°
    normals), stay."""
    t = 50
    z0 = 1.0
    pos, normal = [], []
    tilt = np.radians(30.0)
    for (pi, pj), n_front in (((60, 60), 49), ((60, 110), 48)):
        pos.append(rays(pj, pi) * z0)                            # the target, straight normal
        normal.append([0.0, 0.0, -1.0])
        cv0, cu0 = S * pi + 2, S * pj + 2                        # its cell
        for k in range(n_front):                                 # a 7 × 7 block of cells around it
            a, b = divmod(k, 7)
            cv, cu = cv0 - 3 + a, cu0 - 3 + b
            pos.append(rays((cu + 0.5) / S - 0.5, (cv + 0.5) / S - 0.5) * (z0 - 0.0015))
            sgn = 1.0 if (a + b) % 2 else -1.0
            normal.append([0.0, sgn * np.sin(tilt), -np.cos(tilt)])
    pos, normal = np.array(pos), np.array(normal)
    n = len(pos)
    rows = surfel_dict(pos, normal, conf=20.0, t_init=t - 5, t_obs=t - 1)
    empty = np.zeros((H, W), bool)
    load_maps(rig.frame, np.zeros((H, W, 3)), np.zeros((H, W, 3)), empty)   # no depth: no free-space rule
    rig.surfels.from_numpy(rows)
    full = rig.surfels.to_numpy()
    fuser.render_index_map()
    fuser.remove_unstable_and_redundant(t)

    # numpy: the index map, then per surfel the agreeing surfels 0–3 mm in front within ±8 cells
    imap = np_index_map(pos.astype(np.float32))
    p32 = pos.astype(np.float32).astype(np.float64)
    cv, cu = np_cell(p32)
    keep = np.ones(n, bool)
    for i in range(n):
        win = imap[max(cv[i] - 8, 0):cv[i] + 9, max(cu[i] - 8, 0):cu[i] + 9].ravel()
        win = win[(win >= 0) & (win != i)]
        dz = p32[i, 2] - p32[win, 2]
        front = (dz >= 0) & (dz <= 0.003) & (normal[win] @ normal[i] >= 0.8)
        keep[i] = front.sum() <= 48
    assert not keep[0] and keep[1:].all()                        # only the first target goes
    got = rig.surfels.to_numpy()
    for name, _, _ in PER_SURFEL:
        np.testing.assert_array_equal(got[name], full[name][keep], err_msg=name)
    assert fuser.stats()["removed_redundant"] == 1

    # observed this frame: kept whatever is in front of it
    rows["t_obs"][0] = t
    rig.surfels.from_numpy(rows)
    fuser.render_index_map()
    fuser.remove_unstable_and_redundant(t)
    assert rig.surfels.live_count() == n


def test_removal_of_seen_through_surfels(rig, fuser):
    """Free-space rule against numpy: a surfel not fused this frame goes when the depth at its
    pixel and at its 4 neighbours with depth lies more than 5 cm behind it; pixels without depth
    say nothing (a surfel over a hole stays), a neighbour at or in front of it keeps it (silhouette)."""
    rng = np.random.default_rng(11)
    t = 40
    depth = np.zeros((H, W))
    depth[:, W // 2:] = 2.0                                      # a wall on the right half
    depth[50:70, 100:112] = 1.02                                 # a box in front of it
    depth[20:30, 90:100] = 0.0                                   # a hole in the wall
    valid = depth > 0
    u, v = pixel_grid()
    load_maps(rig.frame, rays(u, v) * depth[..., None], np.broadcast_to([0.0, 0.0, -1.0], (H, W, 3)), valid)
    n = 3000
    pi = rng.integers(0, H, n)
    pj = rng.integers(0, W, n)
    z = rng.uniform(0.6, 2.3, n)
    z[:300] = 1.0                                                # many in front of the box's rim
    pi[:300], pj[:300] = rng.integers(46, 74, 300), rng.integers(96, 116, 300)
    pos = rays(pj + rng.uniform(-0.3, 0.3, n), pi + rng.uniform(-0.3, 0.3, n)) * z[:, None]
    t_obs = np.where(rng.uniform(size=n) < 0.1, t, t - 1)
    rows = surfel_dict(pos, np.broadcast_to([0.0, 0.0, -1.0], (n, 3)), conf=20.0, t_init=t - 5, t_obs=t_obs)
    fuser.options = FusionOptions(redundant_window_px=-1)
    rig.surfels.from_numpy(rows)
    fuser.render_index_map()
    fuser.remove_unstable_and_redundant(t)

    p32 = pos.astype(np.float32).astype(np.float64)
    zz = p32[:, 2]
    seen = (pi >= 1) & (pi < H - 1) & (pj >= 1) & (pj < W - 1)
    seen &= depth[pi, pj] > zz + 0.05
    for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        zn = depth[np.clip(pi + di, 0, H - 1), np.clip(pj + dj, 0, W - 1)]
        seen &= ~((zn > 0) & (zn <= zz + 0.05))
    ambiguous = np.abs(depth[pi, pj] - (zz + 0.05)) < AMBIGUOUS_M
    assert not ambiguous.any()
    keep = ~seen | (t_obs == t)
    assert 300 < (~keep).sum() < n - 300 and (seen & (t_obs == t)).any()
    assert (keep & (depth[pi, pj] == 0) & (zz < 1.5)).any()         # over a hole: kept
    got = rig.surfels.to_numpy()
    np.testing.assert_array_equal(got["live_pos_conf"], rows["live_pos_conf"][keep])
    assert fuser.stats()["removed_free_space"] == (~keep).sum()
    fuser.options = FusionOptions(free_space_margin=0.0)           # disabled: all stay
    rig.surfels.from_numpy(rows)
    fuser.render_index_map()
    fuser.remove_unstable_and_redundant(t)
    assert rig.surfels.live_count() == n


# ---------------------------------------------------------------------------- capacity


def test_capacity_limit(rig):
    """A container of 50 rows: appends stop at capacity, the rest is counted, nothing is corrupted."""
    rng = np.random.default_rng(6)
    tiny = Surfels(TINY_CAP)
    fuser = SurfelFuser(tiny, rig.graph, rig.frame)
    valid = np.zeros((H, W), bool)
    valid[40:50, 60:80] = True
    vertex, normal = plane_maps(valid, z0=1.2)
    color = rng.integers(0, 256, (H, W, 3)).astype(np.uint8)
    load_maps(rig.frame, vertex, normal, valid, radius=0.003, color=color)
    fuser.first_frame(0)
    d = tiny.to_numpy()
    assert d["count"] == TINY_CAP and d["dropped"] == valid.sum() - TINY_CAP
    assert tiny.last_append_range() == (0, TINY_CAP)
    order = np.flatnonzero(valid.ravel())
    np.testing.assert_array_equal(d["live_pos_conf"][:, :3], vertex.reshape(-1, 3)[order[:TINY_CAP]].astype(np.float32))
    np.testing.assert_array_equal(d["color"], color.reshape(-1, 3)[order[:TINY_CAP]])
    status = fuser.pixel_status.to_numpy().ravel()
    np.testing.assert_array_equal(status[order[:TINY_CAP]], fu.PIX_APPENDED)
    np.testing.assert_array_equal(status[order[TINY_CAP:]], fu.PIX_DROPPED)
    assert fuser.stats()["dropped"] == valid.sum() - TINY_CAP

    # a full container: candidates near nodes are accepted, refused, counted; rows untouched
    valid2 = np.zeros((H, W), bool)
    valid2[80:90, 100:120] = True
    vertex2, normal2 = plane_maps(valid2, z0=1.2)
    load_graph(rig.graph, vertex2[82:90:5, 100:120:5].reshape(-1, 3), DQ_ID)   # every pixel within 3 cm
    load_maps(rig.frame, vertex2, normal2, valid2)
    fuser.render_index_map()
    fuser.fuse_and_collect_candidates(1)
    fuser.append_candidates(1)
    st = fuser.stats()
    assert st["appended"] == 0 and st["dropped"] == valid2.sum()
    assert (fuser.pixel_status.to_numpy()[valid2] == fu.PIX_DROPPED).all()
    d2 = tiny.to_numpy()
    assert d2["count"] == TINY_CAP and d2["dropped"] == d["dropped"] + valid2.sum()
    for name, _, _ in PER_SURFEL:
        np.testing.assert_array_equal(d2[name], d[name], err_msg=name)
