"""Body binding: surfel → body-vertex KNN, on-body classification, interpolated skinning, the
geodesic sampling of the body mesh, on-body / far-body nodes and their edges, against float64
numpy, scipy's cKDTree and scipy's Dijkstra.

One synthetic first frame serves every test (one compile of each kernel, one geodesic sampling):
the built-in body posed with its arms down against the torso (so that Euclidean and geodesic
neighbours differ), surfels sampled on its front half with ±3 mm of noise, a loose layer 3 cm off
the torso, a held box in front of the right hand and a wall behind.
"""

import numpy as np
import pytest
import taichi as ti
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from conftest import TOL_F32
from tifusion.body.model import SMPLModel
from tifusion.fields.graph import NODE_NEIGHBOURS, DeformationGraph
from tifusion.fields.surfels import Surfels
from tifusion.solvers.body_binding import (BodyBinder, BodyBindingOptions, np_interpolated_skinning_weights,
                                           np_point_triangle_dist2, ti_point_triangle_dist2)
from tifusion.solvers.body_geodesic import GEODESIC_TABLE, mesh_edge_graph
from tifusion.solvers.graph_build import GraphBuilder, GraphBuildOptions
from tifusion.solvers.knn import WEIGHT_EPS_M2

SURFEL_CAP = 8192
NODE_CAP = 4096
# Reference distances closer than this are ties: the order of such neighbours may differ.
TIE_M = 1e-5
# Relative slack of f32 distance comparisons against float64 (spacings, coverage).
TOL_REL = 1e-5
# The on-body flag is compared with the reference only this far from the threshold, metres.
TOL_THRESHOLD_M = 1e-5
# Mesh distances: scipy's Dijkstra run twice on the same float64 graph, metres.
TOL_GEO_M = 1e-9

# Pose: the built-in body's upper arms turned down about z (its rest pose has them out to the
# sides), which brings the arms within 2 mm of the torso.
LEFT_ARM, RIGHT_ARM = 18, 25
ARM_DOWN_RAD = 1.1


# ---------------------------------------------------------------------------- the scene


def sample_faces(rng, v, f, face_mask, n):
    """n area-weighted points on the masked faces: (points, unit face normals)."""
    idx = np.flatnonzero(face_mask)
    a, b, c = v[f[idx, 0]], v[f[idx, 1]], v[f[idx, 2]]
    cr = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cr, axis=1)
    pick = rng.choice(len(idx), size=n, p=area / area.sum())
    r1, r2 = rng.uniform(size=(2, n, 1))
    s = np.sqrt(r1)
    p = (1 - s) * a[pick] + s * (1 - r2) * b[pick] + s * r2 * c[pick]
    nrm = cr[pick] / np.linalg.norm(cr[pick], axis=1, keepdims=True)
    return p, nrm


def box_points(rng, n, centre, size):
    """n points on the faces of an axis-aligned box (size (3,) metres)."""
    axis = rng.integers(0, 3, n)
    side = rng.choice([-0.5, 0.5], n)
    p = rng.uniform(-0.5, 0.5, (n, 3))
    p[np.arange(n), axis] = side
    return p * np.asarray(size) + np.asarray(centre)


def make_scene(rng, v, f, weights):
    """Surfel positions (M, 3) f32 and a label per surfel: 0 body, 1 garment, 2 box, 3 wall."""
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    front = fn[:, 2] > 0.0                          # the half facing +z (the camera side)
    body, bn = sample_faces(rng, v, f, front, 3500)
    body += bn * rng.uniform(-0.003, 0.003, (len(body), 1))
    dom = np.asarray(weights.argmax(axis=1)).ravel()
    torso_face = front & np.isin(dom[f[:, 0]], [0, 11, 12])
    cloth, cn = sample_faces(rng, v, f, torso_face, 700)
    cloth += 0.03 * cn
    hand = v[dom == 27].mean(axis=0)
    box = box_points(rng, 600, hand + np.array([0.0, 0.0, 0.12]), (0.08, 0.22, 0.08))
    wall = np.c_[rng.uniform(-0.9, 0.9, 2000), rng.uniform(-0.9, 0.8, 2000), np.full(2000, v[:, 2].min() - 0.4)]
    pts = np.concatenate([body, cloth, box, wall]).astype(np.float32)
    label = np.repeat([0, 1, 2, 3], [len(body), len(cloth), len(box), len(wall)])
    return pts, label


@pytest.fixture(scope="module")
def rig():
    rng = np.random.default_rng(7)
    model = SMPLModel.builtin()
    pose = np.zeros((model.num_joints, 3))
    pose[LEFT_ARM, 2] = -ARM_DOWN_RAD
    pose[RIGHT_ARM, 2] = ARM_DOWN_RAD
    out = model.forward(pose=pose.ravel())
    v = out.vertices.astype(np.float64)
    faces = model.faces
    pts, label = make_scene(rng, out.vertices, faces, model.data.weights)
    surfels = Surfels(SURFEL_CAP)
    n = len(pts)
    surfels.append_numpy({"ref_pos_conf": np.c_[pts, np.ones(n)].astype(np.float32),
                          "ref_normal_radius": np.c_[np.tile([0.0, 0.0, 1.0], (n, 1)),
                                                     np.full(n, 3e-3)].astype(np.float32)})
    graph = DeformationGraph(NODE_CAP)
    builder = GraphBuilder(surfels, graph, GraphBuildOptions())
    binder = BodyBinder(surfels, model.fields, builder, BodyBindingOptions())
    sampling = binder.prepare()
    n_on, n_far = binder.initialise()
    s = surfels.to_numpy()
    return dict(model=model, binder=binder, builder=builder, graph=graph, surfels=surfels, sampling=sampling,
                v=v, rest=out.v_shaped.astype(np.float64), faces=faces, transforms=out.transforms.astype(np.float64),
                pts=pts, label=label, s=s, g=graph.to_numpy(), nodes=binder.node_binding_numpy(),
                surface_distance=binder.surface_distance.to_numpy()[:n], n_on=n_on, n_far=n_far)


# ---------------------------------------------------------------------------- references


def np_one_ring_distance(p, ids, v, faces):
    """Float64 reference of the on-body distance: the smallest point-to-triangle distance over
    the faces around the given vertices (ids (M, 4)), and the nearest-vertex distance."""
    n = len(v)
    vf = [[] for _ in range(n)]
    for fi, tri in enumerate(faces):
        for a in tri:
            vf[a].append(fi)
    out = np.empty(len(p))
    for i in range(len(p)):
        fs = np.unique(np.concatenate([vf[j] for j in ids[i] if j >= 0]).astype(np.int64))
        t = faces[fs]
        d2 = np_point_triangle_dist2(p[i], v[t[:, 0]], v[t[:, 1]], v[t[:, 2]])
        out[i] = np.sqrt(min(d2.min(), ((v[ids[i, 0]] - p[i]) ** 2).sum()))
    return out


def segment_dist2(p, a, b):
    ab = b - a
    t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-300), 0.0, 1.0)
    d = p - (a + t[..., None] * ab)
    return (d * d).sum(-1)


def brute_triangle_dist2(p, a, b, c):
    """Independent point-to-triangle distance: the plane projection when it falls inside the
    triangle (barycentric test), else the nearest of the three edges."""
    n = np.cross(b - a, c - a)
    nn = (n * n).sum(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = ((p - a) * n).sum(-1) / nn
        q = p - h[..., None] * n
        inside = np.ones(h.shape, bool)
        for u, w in ((a, b), (b, c), (c, a)):
            inside &= (np.cross(w - u, q - u) * n).sum(-1) >= 0
        inside &= nn > 1e-30
        plane = h * h * nn
    edges = np.minimum(np.minimum(segment_dist2(p, a, b), segment_dist2(p, b, c)), segment_dist2(p, c, a))
    return np.where(inside, plane, edges)


# ---------------------------------------------------------------------------- tests


@ti.kernel
def _kernel_tri_dist2(p: ti.types.ndarray(dtype=ti.f32, ndim=2), a: ti.types.ndarray(dtype=ti.f32, ndim=2),
                      b: ti.types.ndarray(dtype=ti.f32, ndim=2), c: ti.types.ndarray(dtype=ti.f32, ndim=2),
                      out: ti.types.ndarray(dtype=ti.f32, ndim=1)):
    for i in range(out.shape[0]):
        pv = ti.Vector([p[i, 0], p[i, 1], p[i, 2]])
        av = ti.Vector([a[i, 0], a[i, 1], a[i, 2]])
        bv = ti.Vector([b[i, 0], b[i, 1], b[i, 2]])
        cv = ti.Vector([c[i, 0], c[i, 1], c[i, 2]])
        out[i] = ti_point_triangle_dist2(pv, av, bv, cv)


def test_point_triangle_distance_twins(rig):
    """ti_point_triangle_dist2 against its numpy twin and both against an independent formula, on
    random triangles and points around them, and a few degenerate triangles."""
    rng = np.random.default_rng(1)
    m = 4000
    a, b, c = (rng.normal(size=(m, 3)) * 0.05 for _ in range(3))
    c[:20] = a[:20] + 0.5 * (b[:20] - a[:20])             # collinear
    b[20:30] = a[20:30]                                    # two vertices coincide
    p = rng.normal(size=(m, 3)) * 0.08
    p32, a32, b32, c32 = (x.astype(np.float32) for x in (p, a, b, c))
    got = np.zeros(m, np.float32)
    _kernel_tri_dist2(p32, a32, b32, c32, got)
    x = [q.astype(np.float64) for q in (p32, a32, b32, c32)]
    twin = np_point_triangle_dist2(*x)
    ref = brute_triangle_dist2(*x)
    ok = np.arange(m) >= 30                                # the brute plane test needs a real normal
    np.testing.assert_allclose(twin[ok], ref[ok], rtol=0, atol=1e-15)
    np.testing.assert_allclose(twin[:30], np.minimum(segment_dist2(*x[:2], x[2])[:30], np.minimum(
        segment_dist2(x[0], x[2], x[3])[:30], segment_dist2(x[0], x[1], x[3])[:30])), rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.sqrt(got), np.sqrt(twin), rtol=0, atol=TOL_F32 * 0.1)


def test_body_neighbours_against_ckdtree(rig):
    """The 4 nearest posed body vertices (cKDTree, float64) and their normalised
    inverse-squared-distance weights (numpy) of every surfel."""
    v, pts, s = rig["v"], rig["pts"].astype(np.float64), rig["s"]
    d, idx = cKDTree(v).query(pts, k=4)
    got = s["body_ids"]
    assert (got >= 0).all()
    gd = np.linalg.norm(v[got] - pts[:, None, :], axis=2)
    # Same distances slot by slot; the same ids where the reference has no tie.
    np.testing.assert_allclose(gd, d, rtol=0, atol=TOL_F32 * 0.1)
    gap = np.diff(np.c_[d, cKDTree(v).query(pts, k=5)[0][:, 4:]], axis=1)
    clear = np.c_[gap[:, :1] > TIE_M, (gap[:, :-1] > TIE_M) & (gap[:, 1:] > TIE_M)]
    assert clear.mean() > 0.9
    assert (got[clear] == idx[clear]).all()
    w = 1.0 / (gd ** 2 + WEIGHT_EPS_M2)
    w /= w.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(s["body_weights"], w, rtol=0, atol=TOL_F32)


def test_on_body_classification(rig):
    """Surface distance (the faces around the 4 nearest vertices) and the on-body flag against the
    float64 reference; the reference definition against the exact distance to the whole mesh."""
    v, faces, pts, s = rig["v"], rig["faces"], rig["pts"].astype(np.float64), rig["s"]
    thr = rig["binder"].options.on_body_threshold
    ref = np_one_ring_distance(pts, s["body_ids"], v, faces)
    np.testing.assert_allclose(rig["surface_distance"], ref, rtol=0, atol=TOL_F32)
    away = np.abs(ref - thr) > TOL_THRESHOLD_M
    assert away.mean() > 0.99
    np.testing.assert_array_equal(s["on_body"][away], (ref < thr)[away].astype(np.int32))
    # The definition against the exact point-to-mesh distance (all faces) on a subset of surfels.
    rng = np.random.default_rng(3)
    sub = rng.choice(len(pts), 150, replace=False)
    t = faces
    exact = np.array([np.sqrt(np_point_triangle_dist2(pts[i], v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]).min())
                      for i in sub])
    assert (ref[sub] >= exact - 1e-12).all()
    near = exact < 0.10
    np.testing.assert_allclose(ref[sub][near], exact[near], rtol=0, atol=1e-9)
    # What the scene means: the body and its 3 cm layer are on-body, the wall is not, and the
    # box is split (its near side is within 6 cm of the hand).
    label = rig["label"]
    assert s["on_body"][label == 0].all() and s["on_body"][label == 1].all()
    assert not s["on_body"][label == 3].any()
    assert 0 < s["on_body"][label == 2].sum() < (label == 2).sum()


def test_interpolated_skinning(rig):
    """Σ_i w̄_i 𝒲_i (the device function per joint) and the blended transform and skinned points
    against numpy."""
    binder, s, model = rig["binder"], rig["s"], rig["model"]
    n = len(rig["pts"])
    W = model.data.weights
    ref = np_interpolated_skinning_weights(W, s["body_ids"], s["body_weights"].astype(np.float64))
    got = binder.skinning_weights_numpy(0, n)
    np.testing.assert_allclose(got, ref, rtol=0, atol=TOL_F32)
    np.testing.assert_allclose(got.sum(axis=1), 1.0, rtol=0, atol=TOL_F32)
    G = np.einsum("mk,kab->mab", ref, rig["transforms"])
    Gd = binder.skin_transforms_numpy(0, n)
    np.testing.assert_allclose(Gd, G, rtol=0, atol=TOL_F32)
    x, nrm = binder.skin_surfels_numpy(0, n)
    p = np.c_[rig["pts"].astype(np.float64), np.ones(n)]
    np.testing.assert_allclose(x, np.einsum("mab,mb->ma", G, p)[:, :3], rtol=0, atol=TOL_F32)
    rn = np.einsum("mab,b->ma", G[:, :3, :3], np.array([0.0, 0.0, 1.0]))
    rn /= np.linalg.norm(rn, axis=1, keepdims=True)
    np.testing.assert_allclose(nrm, rn, rtol=0, atol=TOL_F32)


def test_geodesic_sampling(rig):
    """The samples form a spacing-net of the mesh metric: every vertex closer than the spacing to a
    sample and no two samples closer than it (full scipy Dijkstra); each vertex assigned to its
    nearest sample; the neighbour table against a per-sample Dijkstra."""
    gs = rig["sampling"]
    graph = mesh_edge_graph(rig["rest"], rig["faces"])
    spacing = gs.spacing
    assert spacing == pytest.approx(0.85 * 0.025)
    sv = gs.sample_vertex
    dist = dijkstra(graph, directed=False, indices=sv, min_only=True)
    assert dist.max() < spacing
    np.testing.assert_allclose(gs.vertex_distance, dist, rtol=0, atol=TOL_GEO_M)
    # Separation and ownership, batch by batch.
    m = len(sv)
    owner_d = np.full(graph.shape[0], np.inf)
    for b0 in range(0, m, 512):
        rows = np.arange(b0, min(b0 + 512, m))
        d = dijkstra(graph, directed=False, indices=sv[rows], limit=2.0 * spacing)
        dss = d[:, sv]
        dss[np.arange(len(rows)), rows] = np.inf
        assert dss.min() >= spacing
        owner_d = np.minimum(owner_d, d.min(axis=0))
    np.testing.assert_allclose(owner_d, dist, rtol=0, atol=TOL_GEO_M)
    # Each vertex's owner is a nearest sample.
    own = gs.vertex_sample
    assert (own >= 0).all()
    rng = np.random.default_rng(5)
    check = rng.choice(graph.shape[0], 400, replace=False)
    d_own = dijkstra(graph, directed=False, indices=sv[own[check]], limit=spacing * 1.01)
    np.testing.assert_allclose(d_own[np.arange(len(check)), check], owner_d[check], rtol=0, atol=TOL_GEO_M)
    # Neighbour table of a subset of samples.
    sub = rng.choice(m, 60, replace=False)
    d = dijkstra(graph, directed=False, indices=sv[sub], limit=gs.max_edge_length)[:, sv]
    for r, j in enumerate(sub):
        dj = d[r].copy()
        dj[j] = np.inf
        order = np.argsort(dj, kind="stable")[:GEODESIC_TABLE]
        order = order[dj[order] < gs.max_edge_length]
        k = len(order)
        np.testing.assert_allclose(gs.neighbour_distance[j, :k], dj[order], rtol=0, atol=TOL_GEO_M)
        assert (gs.neighbours[j, k:] == -1).all()
        ties = np.r_[np.diff(dj[order]) < TOL_GEO_M, False] | np.r_[False, np.diff(dj[order]) < TOL_GEO_M]
        assert (gs.neighbours[j, :k][~ties] == order[~ties]).all()


def test_on_body_nodes(rig):
    """On-body nodes: exactly the samples whose Voronoi cell holds an on-body surfel's nearest
    vertex, at their posed vertices (on the body surface); every on-body surfel within its
    nearest-vertex distance + the spacing of an on-body node."""
    g, nodes, s, v, gs = rig["g"], rig["nodes"], rig["s"], rig["v"], rig["sampling"]
    pts = rig["pts"].astype(np.float64)
    on = g["on_body"] == 1
    assert rig["n_on"] == on.sum() > 100
    assert (nodes["node_sample"][on] >= 0).all() and (nodes["node_sample"][~on] == -1).all()
    d0, nearest = cKDTree(v).query(pts)
    ob = s["on_body"] == 1
    want = np.unique(gs.vertex_sample[nearest[ob]])
    np.testing.assert_array_equal(np.sort(nodes["node_sample"][on]), want)
    vert = nodes["node_body_vertex"][on]
    np.testing.assert_array_equal(vert, gs.sample_vertex[nodes["node_sample"][on]])
    np.testing.assert_allclose(g["ref_pos"][on], v[vert], rtol=0, atol=TOL_F32)
    np.testing.assert_allclose(g["live_pos"][on], v[vert], rtol=0, atol=TOL_F32)
    dn, _ = cKDTree(g["ref_pos"][on].astype(np.float64)).query(pts[ob])
    assert (dn <= (d0[ob] + gs.spacing) * (1 + TOL_REL)).all()


def test_far_body_nodes_and_surfel_nodes(rig):
    """Far-body nodes sit on far-body surfels, keep the minimum spacing from every other node, and
    with the on-body nodes cover the far-body surfels; every surfel gets its exact 4 nearest
    nodes with Gaussian weights."""
    g, s, builder = rig["g"], rig["s"], rig["builder"]
    pts = rig["pts"].astype(np.float64)
    far = g["on_body"] == 0
    assert rig["n_far"] == far.sum() > 20
    fb = s["on_body"] == 0
    dist, _ = cKDTree(pts[fb]).query(g["ref_pos"][far].astype(np.float64))
    assert (dist == 0.0).all()
    r = g["node_radius"]
    opt = builder.options
    nodes = g["ref_pos"].astype(np.float64)
    d2, _ = cKDTree(nodes).query(nodes[far], k=2)
    assert (d2[:, 1] >= opt.spacing_factor * r * (1 - TOL_REL)).all()
    dc, _ = cKDTree(nodes).query(pts[fb])
    assert (dc <= opt.coverage_bound() * r * (1 + TOL_REL)).all()
    # Surfel → node neighbours.
    ids = s["node_ids"]
    assert (ids >= 0).all()
    dref, iref = cKDTree(nodes).query(pts, k=4)
    gd = np.linalg.norm(nodes[ids] - pts[:, None, :], axis=2)
    np.testing.assert_allclose(gd, dref, rtol=0, atol=TOL_F32 * 0.1)
    w = np.exp(-(gd ** 2 - gd[:, :1] ** 2) / (2 * r * r))
    np.testing.assert_allclose(s["node_weights"], w / w.sum(axis=1, keepdims=True), rtol=0, atol=TOL_F32)


def test_node_edges(rig):
    """On-body nodes' edges: the 8 nearest on-body nodes along the mesh among the sample's table
    (reference: per-node Dijkstra); far-body nodes keep the Euclidean 8-NN within the edge limit.
    The Euclidean rule would join the arms to the torso here; the geodesic edges do not."""
    g, nodes, gs, builder = rig["g"], rig["nodes"], rig["sampling"], rig["builder"]
    graph = mesh_edge_graph(rig["rest"], rig["faces"])
    on = np.flatnonzero(g["on_body"] == 1)
    sample_node = np.full(gs.num_samples, -1)
    sample_node[nodes["node_sample"][on]] = on
    sv = gs.sample_vertex
    limit = builder.options.max_edge_length
    d = dijkstra(graph, directed=False, indices=nodes["node_body_vertex"][on], limit=limit)[:, sv]
    crossing = 0
    nodes_pos = g["ref_pos"].astype(np.float64)
    tree = cKDTree(nodes_pos)
    for r, k in enumerate(on):
        dj = d[r].copy()
        dj[nodes["node_sample"][k]] = np.inf
        table = np.argsort(dj, kind="stable")[:GEODESIC_TABLE]
        table = table[dj[table] < limit]
        present = sample_node[table]
        want = present[present >= 0][:NODE_NEIGHBOURS]
        got = g["neighbours"][k]
        assert (got[len(want):] == -1).all()
        np.testing.assert_array_equal(np.sort(got[:len(want)]), np.sort(want))
        # Euclidean 8-NN of this node among the on-body nodes: how many are far along the mesh.
        de, ie = tree.query(nodes_pos[k], k=NODE_NEIGHBOURS + 1)
        for dd, j in zip(de[1:], ie[1:]):
            if dd < limit and g["on_body"][j] == 1 and not dj[nodes["node_sample"][j]] < limit:
                crossing += 1
    assert crossing > 0
    far = np.flatnonzero(g["on_body"] == 0)
    de, ie = tree.query(nodes_pos[far], k=NODE_NEIGHBOURS + 1)
    for row, k in enumerate(far):
        want = ie[row, 1:][de[row, 1:] < limit]
        got = g["neighbours"][k]
        assert set(got[got >= 0]) == set(want)
    # Skinning-weight distances of the on-body edges against the dense weights.
    W = rig["model"].data.weights.toarray().astype(np.float64)
    got = rig["binder"].edge_skin_distance2_numpy()
    vb = nodes["node_body_vertex"]
    for k in on:
        for e, m in enumerate(g["neighbours"][k]):
            if m >= 0 and vb[m] >= 0:
                assert got[k, e] == pytest.approx(((W[vb[k]] - W[vb[m]]) ** 2).sum(), abs=TOL_F32)
            else:
                assert got[k, e] == -1.0


@pytest.mark.parametrize("exhaustive", [False, True])
def test_classify_row_range(rig, exhaustive):
    """classify_and_bind writes only rows start..start+count-1 (runs last: it changes the
    surfels, not the module's snapshots), by the KNN grid and by the exhaustive vertex scan (a
    GPU's per-frame path), with the same results as the grid bind of ``initialise``."""
    surfels, binder, s0 = rig["surfels"], rig["binder"], rig["s"]
    binder.exhaustive = exhaustive
    d = surfels.to_numpy()
    d.pop("count")
    d["body_ids"] = np.full_like(d["body_ids"], -7)
    d["body_weights"] = np.full_like(d["body_weights"], 9.0)
    d["on_body"] = np.full_like(d["on_body"], 5)
    surfels.from_numpy(d)
    start, count = 1000, 3000                               # body, garment, box and wall rows
    binder.classify_and_bind(start, count)
    got = surfels.to_numpy()
    inside = np.zeros(len(d["on_body"]), bool)
    inside[start:start + count] = True
    for key in ("body_ids", "body_weights", "on_body"):
        np.testing.assert_array_equal(got[key][inside], s0[key][inside], err_msg=key)
        np.testing.assert_array_equal(got[key][~inside], d[key][~inside], err_msg=key)
