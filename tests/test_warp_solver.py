"""Non-rigid warp-field solve (solvers.warp_solver) against float64 numpy references and known motions.

Scenes (ray cast analytically, so the frame's vertex and normal maps are exact):

- "hinge": a sphere (radius 15 cm, 75 cm in front of the camera) whose top half turns by 4° about
  a horizontal hinge through the front point of its equator. Surfels sample the sphere at rest
  (random sub-pixel rays), the depth shows the hinged shape: the top half moves by up to 2.2 cm.
- "terrain": a bumpy height-field sheet 80 cm away (the bumps pin all six rigid DoF), moved by a
  rigid motion of 3° about the sheet's centre and a 1.9 cm shift of that centre.

Graphs are built in numpy with the method's rules (greedy sampling at 0.85 r_node, the 8 nearest
nodes within 20 cm as edges, the 4 nearest nodes with Gaussian weights), with r_node = 4 cm
(43 and 64 nodes). One Frame, Surfels, DeformationGraph and WarpSolver serve every test (the
scenes are loaded into them), so each kernel compiles once.
"""

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

import taichi as ti

from conftest import TOL_F32, launched_kernels
from projective_reference import np_projective_match
from tifusion.fields.frame import PIXEL_SURFEL, Frame
from tifusion.fields.graph import NODE_NEIGHBOURS, DeformationGraph
from tifusion.fields.surfels import Surfels
from tifusion.solvers import dualquat as dqm
from tifusion.solvers import warp_solver as ws
from tifusion.solvers.warp import np_surfel_node_weights, np_warp_nodes, np_warp_surfels
from tifusion.solvers.warp_solver import WarpSolver, WarpSolverOptions

# Central finite differences of the float64 residuals, step 1e-6 (radians, metres): truncation
# ~1e-12, rounding ~1e-10; the float32 kernels' Jacobians (entries up to ~0.8) agree to TOL_F32.
FD_STEP = 1e-6
# SurfelWarp's Jacobian w_k (ṽ × n, n) misses the blend's exact derivative by more than this on
# the perturbed state (node rotations differing by several degrees): the FD test can tell them apart.
MIN_APPROX_GAP = 20 * TOL_F32
# Matching decisions closer than these to a threshold are left out of exact comparisons (float32
# device against float64 numpy may round them either way): pixels, metres, unitless.
# Rigid recovery (the brief's bound): every node within 1 mm / 0.1° of the true motion after
# N_RIGID Gauss–Newton iterations of 10 PCG iterations on exact maps. Measured: 0.86 mm / 0.30°
# after 5 iterations, 0.032 mm / 0.021° after 10, and a floor of 0.019 mm / 0.019° from 15 on
# (each pair's tangent plane is sampled at the pixel, not at the surfel).
N_RIGID = 10
TOL_RIGID_MM = 1.0
TOL_RIGID_DEG = 0.1
# Non-rigid recovery: mean distance of the warped surfels to the hinged surface after the
# default 6 iterations (measured 0.21 mm from a 2.8 mm start; most of it in the first step),
# millimetres; the start must be farther than this for the test to mean something.
TOL_HINGE_MEAN_MM = 2.0
MIN_HINGE_START_MM = 2.5
# Energy. The first steps must lower it strictly; once converged (measured: from the 4th step)
# it moves within the noise of the association (pairs at the silhouette come and go), which
# stays below this fraction. The default 6 iterations end below FINAL_ENERGY_FRACTION of the start.
STRICT_STEPS = 3
ENERGY_NOISE_REL = 1e-2
FINAL_ENERGY_FRACTION = 0.05

CAM = SimpleNamespace(width=160, height=120, fx=170.0, fy=168.0, cx=79.6, cy=59.7)
K = np.array([CAM.fx, CAM.fy, CAM.cx, CAM.cy])
NODE_RADIUS = 0.04
SPACING = 0.85 * NODE_RADIUS
MAX_EDGE = 0.20
SURFEL_CAP = 4096
NODE_CAP = 256
SURFEL_RADIUS = 0.003

SPHERE_C = np.array([0.0, 0.01, 0.75])
SPHERE_R = 0.15
HINGE_DEG = 6.0

TERRAIN_Z0 = 0.8
TERRAIN_HALF = (0.18, 0.14)
BUMPS = [(-0.08, -0.05, 0.035, 0.05), (0.09, 0.02, -0.03, 0.06), (0.0, 0.08, 0.025, 0.045),
         (0.1, -0.09, 0.02, 0.04), (-0.11, 0.07, -0.02, 0.05)]      # (x, y, amplitude, width) m


# ---------------------------------------------------------------------------- scenes (numpy)


def rigid(rotvec, centre, shift):
    """4×4 of a rotation by ``rotvec`` about ``centre`` followed by a shift of that centre."""
    R = Rotation.from_rotvec(rotvec).as_matrix()
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = centre - R @ centre + shift
    return T


HINGE_T = rigid(np.radians(HINGE_DEG) * np.array([1.0, 0.0, 0.0]), SPHERE_C + (0.0, 0.0, -SPHERE_R),
                np.zeros(3))
RIGID_T = rigid(np.radians(3.0) * np.array([0.3, 0.8, 0.5]) / np.linalg.norm([0.3, 0.8, 0.5]),
                np.array([0.0, 0.0, TERRAIN_Z0]), np.array([0.012, -0.01, 0.011]))


def rays(u, v):
    return np.stack([(u - CAM.cx) / CAM.fx, (v - CAM.cy) / CAM.fy, np.ones_like(u)], -1)


def sphere_near(o, d):
    """Near ray parameter of rays o + s d against the sphere (SPHERE_C, SPHERE_R); inf on a miss."""
    oc = o - SPHERE_C
    a = np.sum(d * d, -1)
    b = 2.0 * np.sum(d * oc, -1)
    c = np.sum(oc * oc, -1) - SPHERE_R ** 2
    disc = b * b - 4.0 * a * c
    s = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
    return np.where((disc > 0) & (s > 0), s, np.inf)


def raycast_hinge(u, v, hinged):
    """Points, camera-facing normals and hit mask of the sphere at rest, or hinged (top half
    y < c_y turned by HINGE_T)."""
    d = rays(u, v)
    s_b = sphere_near(np.zeros(3), d)
    P = d * np.where(np.isfinite(s_b), s_b, 0.0)[..., None]
    N = (P - SPHERE_C) / SPHERE_R
    if not hinged:
        return P, N, np.isfinite(s_b)
    s_b = np.where(P[..., 1] - SPHERE_C[1] >= 0.0, s_b, np.inf)
    R, t = HINGE_T[:3, :3], HINGE_T[:3, 3]
    d_loc = d @ R                                   # Rᵀ d
    o_loc = -R.T @ t
    s_t = sphere_near(o_loc, d_loc)
    p_loc = o_loc + d_loc * np.where(np.isfinite(s_t), s_t, 0.0)[..., None]
    s_t = np.where(p_loc[..., 1] - SPHERE_C[1] < 0.0, s_t, np.inf)
    top = s_t < s_b
    s = np.minimum(s_b, s_t)
    P = d * np.where(np.isfinite(s), s, 0.0)[..., None]
    N = np.where(top[..., None], ((p_loc - SPHERE_C) / SPHERE_R) @ R.T, (P - SPHERE_C) / SPHERE_R)
    return P, N, np.isfinite(s)


def hemisphere_distance(p, upper):
    """Distance (m) from points p to the half of the sphere with (x − c)_y < 0 (upper) or ≥ 0."""
    v = p - SPHERE_C
    inside = (v[:, 1] < 0.0) if upper else (v[:, 1] >= 0.0)
    d_sphere = np.abs(np.linalg.norm(v, axis=1) - SPHERE_R)
    flat = v.copy()
    flat[:, 1] = 0.0
    rim = SPHERE_C + SPHERE_R * flat / np.maximum(np.linalg.norm(flat, axis=1, keepdims=True), 1e-12)
    return np.where(inside, d_sphere, np.linalg.norm(p - rim, axis=1))


def hinge_distance(p):
    """Distance (m) from points p to the hinged surface (the lower half at rest, the turned top)."""
    R, t = HINGE_T[:3, :3], HINGE_T[:3, 3]
    return np.minimum(hemisphere_distance(p, upper=False), hemisphere_distance((p - t) @ R, upper=True))


def height(x, y):
    """Terrain height above TERRAIN_Z0 and its gradient (h, h_x, h_y), metres."""
    h, hx, hy = np.zeros_like(x), np.zeros_like(x), np.zeros_like(x)
    for x0, y0, a, s in BUMPS:
        e = a * np.exp(-((x - x0) ** 2 + (y - y0) ** 2) / (2.0 * s * s))
        h += e
        hx -= e * (x - x0) / (s * s)
        hy -= e * (y - y0) / (s * s)
    return h, hx, hy


def terrain_normal(x, y):
    _, hx, hy = height(x, y)
    n = np.stack([hx, hy, -np.ones_like(x)], -1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def raycast_terrain(T, u, v):
    """Points, normals and hit mask of the terrain moved by T (Newton on the ray parameter)."""
    R, t = T[:3, :3], T[:3, 3]
    d = rays(u, v)
    d_loc = d @ R
    o_loc = -R.T @ t
    s = (TERRAIN_Z0 - o_loc[2]) / d_loc[..., 2]
    for _ in range(30):
        p = o_loc + s[..., None] * d_loc
        h, hx, hy = height(p[..., 0], p[..., 1])
        F = p[..., 2] - TERRAIN_Z0 - h
        s = s - F / (d_loc[..., 2] - hx * d_loc[..., 0] - hy * d_loc[..., 1])
    p = o_loc + s[..., None] * d_loc
    h, _, _ = height(p[..., 0], p[..., 1])
    hit = (np.abs(p[..., 2] - TERRAIN_Z0 - h) < 1e-10) & (np.abs(p[..., 0]) <= TERRAIN_HALF[0]) & (
        np.abs(p[..., 1]) <= TERRAIN_HALF[1])
    return d * s[..., None], terrain_normal(p[..., 0], p[..., 1]) @ R.T, hit


def frame_maps(P, N, hit):
    return {"vertex": np.where(hit[..., None], P, 0.0).astype(np.float32),
            "normal": np.where(hit[..., None], N, 0.0).astype(np.float32),
            "valid": np.where(hit, PIXEL_SURFEL, 0).astype(np.uint8), "foreground": hit.astype(np.uint8),
            "intrinsics": K.astype(np.float32)}


def pixel_grid():
    j, i = np.meshgrid(np.arange(CAM.width, dtype=np.float64), np.arange(CAM.height, dtype=np.float64))
    return j, i


def build_graph(P, rng):
    """Nodes (greedy, SPACING apart, random order), their edges and the surfels' 4 nodes + weights."""
    nodes = []
    for i in rng.permutation(len(P)):
        if not nodes or np.min(np.linalg.norm(np.asarray(nodes) - P[i], axis=1)) > SPACING:
            nodes.append(P[i])
    nodes = np.asarray(nodes)
    tree = cKDTree(nodes)
    dist, nb = tree.query(nodes, k=NODE_NEIGHBOURS + 1, distance_upper_bound=MAX_EDGE)
    nb = np.where(np.isfinite(dist), nb, -1)[:, 1:].astype(np.int32)
    _, ids = tree.query(P, k=4)
    ids = ids.astype(np.int32)
    return nodes, nb, ids, np_surfel_node_weights(P, ids, nodes, NODE_RADIUS)


def make_scene(name, rng):
    """dict: surfels (P, N, conf float64 of float32 values), graph, frame maps, scene info."""
    if name == "hinge":
        n = 14000
        u = rng.uniform(-0.5, CAM.width - 0.5, n)
        v = rng.uniform(-0.5, CAM.height - 0.5, n)
        P, N, hit = raycast_hinge(u, v, hinged=False)
        keep = hit & (np.sum(N * -rays(u, v), -1) / np.linalg.norm(rays(u, v), axis=-1) > 0.3)
        P, N = P[keep], N[keep]
        maps = frame_maps(*raycast_hinge(*pixel_grid(), hinged=True))
    else:
        n = 2500
        x = rng.uniform(-TERRAIN_HALF[0], TERRAIN_HALF[0], n)
        y = rng.uniform(-TERRAIN_HALF[1], TERRAIN_HALF[1], n)
        P = np.stack([x, y, TERRAIN_Z0 + height(x, y)[0]], -1)
        N = terrain_normal(x, y)
        maps = frame_maps(*raycast_terrain(RIGID_T, *pixel_grid()))
    P = P.astype(np.float32).astype(np.float64)
    N = N.astype(np.float32).astype(np.float64)
    conf = rng.integers(1, 20, len(P)).astype(np.float64)
    nodes, nb, ids, w = build_graph(P, rng)
    return {"P": P, "N": N, "conf": conf, "nodes": nodes.astype(np.float32).astype(np.float64), "neighbours": nb,
            "node_ids": ids, "node_weights": w.astype(np.float32).astype(np.float64), "maps": maps}


def perturbed_dq(scene, rng, max_deg=4.0, max_shift=0.004):
    """Unit DQs (n, 8) float64 of float32 values: each node turned by up to max_deg about itself
    and shifted by up to max_shift metres (a non-rigid state with differing node rotations)."""
    g = scene["nodes"]
    axis = rng.normal(size=g.shape)
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    R = Rotation.from_rotvec(axis * np.radians(rng.uniform(0.0, max_deg, (len(g), 1)))).as_matrix()
    t = g - np.einsum("nij,nj->ni", R, g) + rng.uniform(-max_shift, max_shift, g.shape)
    return dqm.np_dq_from_rt(R, t).astype(np.float32).astype(np.float64)


def identity_dq(n):
    dq = np.zeros((n, 8))
    dq[:, 0] = 1.0
    return dq


def load(surfels, graph, frame, scene, dq):
    n = len(scene["P"])
    pc = np.concatenate([scene["P"], scene["conf"][:, None]], 1)
    nr = np.concatenate([scene["N"], np.full((n, 1), SURFEL_RADIUS)], 1)
    surfels.from_numpy({"ref_pos_conf": pc, "ref_normal_radius": nr, "node_ids": scene["node_ids"],
                        "node_weights": scene["node_weights"]})
    graph.from_numpy({"ref_pos": scene["nodes"], "dq": dq, "neighbours": scene["neighbours"]})
    frame.from_numpy(scene["maps"])


# ---------------------------------------------------------------------------- numpy references


def np_live(scene, dq):
    """Live positions and normals (n, 3) float64 of every surfel under the node DQs."""
    return np_warp_surfels(scene["P"], scene["N"], scene["node_ids"], scene["node_weights"], dq)


def np_match(scene, dq, o):
    """Float64 projective association: (partner flat pixel or −1 per surfel, ambiguous mask)."""
    p, n = np_live(scene, dq)
    return np_projective_match(p, n, scene["conf"], scene["maps"], K, o, ws.MIN_DEPTH)


def np_data_residual(scene, dq, surfel, pixel):
    """Point-to-plane residuals n_uᵀ(ṽ − u) of the given surfels against the given pixels."""
    p, _ = np_warp_surfels(scene["P"][surfel], scene["N"][surfel], scene["node_ids"][surfel],
                           scene["node_weights"][surfel], dq)
    W = CAM.width
    u = scene["maps"]["vertex"][pixel // W, pixel % W].astype(np.float64)
    m = scene["maps"]["normal"][pixel // W, pixel % W].astype(np.float64)
    return np.sum(m * (p - u), axis=1)


def np_edges(scene):
    nb = scene["neighbours"]
    j, e = np.nonzero(nb >= 0)
    return j, nb[j, e]


def np_reg_residual(scene, dq, j, i):
    """T_i g_j − T_j g_j (m, 3) float64 for edges (j, i)."""
    g = scene["nodes"][j]
    return dqm.np_dq_transform_point(dq[i], g) - dqm.np_dq_transform_point(dq[j], g)


def np_psi(r, sigma):
    return sigma * sigma * r * r / (r * r + sigma * sigma)


def np_energy(scene, dq, o):
    """(λ_data E_data + λ_reg E_reg, number of ambiguous pairs) at the DQs, float64."""
    pix, amb = np_match(scene, dq, o)
    sel = np.nonzero(pix >= 0)[0]
    e_data = np.sum(np_psi(np_data_residual(scene, dq, sel, pix[sel]), o.robust_sigma))
    j, i = np_edges(scene)
    e_reg = np.sum(np_reg_residual(scene, dq, j, i) ** 2)
    return o.lambda_data * e_data + o.lambda_reg * e_reg, int(np.sum(amb & (pix >= 0)))


def twist_perturbed(dq, k, c, h):
    """The DQs with node k moved by the twist h·e_c on the left (the solver's update)."""
    xi = np.zeros(6)
    xi[c] = h
    out = dq.copy()
    out[k] = dqm.np_dq_mul(dqm.np_dq_from_twist(xi), dq[k])
    return out


# ---------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def containers():
    frame = Frame(CAM.height, CAM.width, CAM, has_color=False)
    surfels = Surfels(SURFEL_CAP)
    graph = DeformationGraph(NODE_CAP, node_radius=NODE_RADIUS)
    solver = WarpSolver(surfels, graph, frame)
    return SimpleNamespace(frame=frame, surfels=surfels, graph=graph, solver=solver)


@pytest.fixture(scope="module")
def hinge(rng_seed):
    return make_scene("hinge", np.random.default_rng(rng_seed))


@pytest.fixture(scope="module")
def terrain(rng_seed):
    return make_scene("terrain", np.random.default_rng(rng_seed + 1))


@pytest.fixture(scope="module")
def linearized(containers, hinge, rng_seed):
    """The hinge scene at a perturbed node state, linearised once with c_min = 5."""
    dq = perturbed_dq(hinge, np.random.default_rng(rng_seed + 2))
    opts = WarpSolverOptions(min_confidence=5.0)
    c = containers
    load(c.surfels, c.graph, c.frame, hinge, dq)
    c.solver.linearize(opts)
    return SimpleNamespace(dq=dq, opts=opts, data=c.solver.data_rows(), reg=c.solver.reg_rows(),
                           system=c.solver.normal_equations())


# ---------------------------------------------------------------------------- tests


def test_options_validate():
    WarpSolverOptions().validate()
    for bad in ({"gn_iterations": -1}, {"pcg_iterations": 2.5}, {"robust_sigma": 0.0}, {"max_distance": np.inf},
                {"lambda_reg": -1.0}, {"min_normal_dot": 1.5}, {"damping": np.nan}):
        with pytest.raises(ValueError):
            WarpSolverOptions(**bad).validate()


@pytest.mark.parametrize("twin", ws.TWINS, ids=[t[0] for t in ws.TWINS])
def test_twin_pair(twin):
    name, ti_fn, np_fn, in_dims, out_shape, scale, domain = twin
    m = 257
    rng = np.random.default_rng(abs(hash(name)) % 2**32)
    inputs = [x.astype(np.float32) for x in domain(rng, m, scale)]
    fields = [ti.Vector.field(d, ti.f32, shape=m) for d in in_dims]
    out = ti.Vector.field(out_shape[0], ti.f32, shape=m)

    @ti.kernel
    def run():
        for i in range(m):
            out[i] = ti_fn(fields[0][i], fields[1][i], fields[2][i])

    for f, x in zip(fields, inputs):
        f.from_numpy(x)
    run()
    ref = np_fn(*[x.astype(np.float64) for x in inputs])
    got = out.to_numpy()
    assert np.abs(got - ref).max() <= TOL_F32 * max(1.0, np.abs(ref).max())
    # The identity blend is the identity map (A = I): the pullback returns g itself.
    assert np.abs(ref[0] - inputs[2][0]).max() <= TOL_F32
    assert np.abs(ref).max() > 0.1


def test_data_rows_match_numpy(linearized, hinge):
    """Partners, residuals and IRLS weights against the float64 association (c_min = 5 excludes
    the low-confidence surfels)."""
    L = linearized
    pix_np, amb = np_match(hinge, L.dq, L.opts)
    pix_dev = np.full(len(hinge["P"]), -1)
    pix_dev[L.data["surfel"]] = L.data["pixel"]
    clear = ~amb
    assert np.array_equal(pix_dev[clear], pix_np[clear])
    assert np.sum(pix_np >= 0) > 1000 and np.sum((pix_np < 0) & (hinge["conf"] >= 5.0)) > 10
    assert np.all(hinge["conf"][L.data["surfel"]] >= 5.0) and np.any(hinge["conf"] < 5.0)
    r_np = np_data_residual(hinge, L.dq, L.data["surfel"], L.data["pixel"])
    assert np.abs(L.data["residual"] - r_np).max() <= TOL_F32 * 0.01
    s2 = L.opts.robust_sigma ** 2
    assert np.abs(L.data["weight"] - (s2 / (r_np ** 2 + s2)) ** 2).max() <= TOL_F32
    assert np.array_equal(L.data["node_ids"], hinge["node_ids"][L.data["surfel"]])


def test_data_jacobian_finite_differences(linearized, hinge):
    """Every slot's ∂r/∂ξ_k against central differences of the re-blended float64 residual."""
    L = linearized
    D = L.data
    n_nodes = len(hinge["nodes"])
    worst = 0.0
    gap = 0.0
    for k in range(n_nodes):
        rows, slots = np.nonzero(D["node_ids"] == k)
        if len(rows) == 0:
            continue
        fd = np.zeros((len(rows), 6))
        for c in range(6):
            rp = np_data_residual(hinge, twist_perturbed(L.dq, k, c, FD_STEP), D["surfel"][rows], D["pixel"][rows])
            rm = np_data_residual(hinge, twist_perturbed(L.dq, k, c, -FD_STEP), D["surfel"][rows], D["pixel"][rows])
            fd[:, c] = (rp - rm) / (2.0 * FD_STEP)
        worst = max(worst, np.abs(D["jacobian"][rows, slots] - fd).max())
        # SurfelWarp's approximation w_k (ṽ × n_u, n_u), for the sensitivity check below.
        p, _ = np_live(hinge, L.dq)
        W = CAM.width
        m = hinge["maps"]["normal"][D["pixel"][rows] // W, D["pixel"][rows] % W].astype(np.float64)
        g = np.concatenate([np.cross(p[D["surfel"][rows]], m), m], 1)
        w = hinge["node_weights"][D["surfel"][rows], slots][:, None]
        gap = max(gap, np.abs(w * g - fd).max())
    assert worst <= TOL_F32
    assert gap >= MIN_APPROX_GAP


def test_reg_jacobian_finite_differences(linearized, hinge):
    """Every edge's ∂r/∂ξ_i, ∂r/∂ξ_j against central differences; residuals against numpy."""
    L = linearized
    R = L.reg
    j, i = np_edges(hinge)
    assert len(R["node"]) == len(j) and len(j) > 4 * len(hinge["nodes"])
    order = np.lexsort((R["neighbour"], R["node"]))
    ref_order = np.lexsort((i, j))
    assert np.array_equal(R["node"][order], j[ref_order]) and np.array_equal(R["neighbour"][order], i[ref_order])
    jj, ii = R["node"], R["neighbour"]
    assert np.abs(R["residual"] - np_reg_residual(hinge, L.dq, jj, ii)).max() <= TOL_F32 * 0.01
    assert np.abs(R["residual"]).max() > 1e-3          # the perturbed state stretches the edges
    fd_i = np.zeros((len(jj), 3, 6))
    fd_j = np.zeros((len(jj), 3, 6))
    for k in range(len(hinge["nodes"])):
        touch = (ii == k) | (jj == k)
        for c in range(6):
            rp = np_reg_residual(hinge, twist_perturbed(L.dq, k, c, FD_STEP), jj[touch], ii[touch])
            rm = np_reg_residual(hinge, twist_perturbed(L.dq, k, c, -FD_STEP), jj[touch], ii[touch])
            col = (rp - rm) / (2.0 * FD_STEP)
            fd_i[np.nonzero(touch)[0][ii[touch] == k], :, c] = col[ii[touch] == k]
            fd_j[np.nonzero(touch)[0][jj[touch] == k], :, c] = col[jj[touch] == k]
    assert np.abs(R["jac_i"] - fd_i).max() <= TOL_F32
    assert np.abs(R["jac_j"] - fd_j).max() <= TOL_F32


def test_normal_equations_match_dense_assembly(linearized, hinge):
    """The device's JᵀWJ and −JᵀWr against a dense float64 assembly of the same rows."""
    L = linearized
    o = L.opts
    n = len(hinge["nodes"])
    D, R = L.data, L.reg
    m = len(D["surfel"])
    Jd = np.zeros((m, 6 * n))
    for s in range(4):
        ok = D["node_ids"][:, s] >= 0
        for c in range(6):
            np.add.at(Jd, (np.nonzero(ok)[0], 6 * D["node_ids"][ok, s] + c), D["jacobian"][ok, s, c])
    e = len(R["node"])
    Jr = np.zeros((3 * e, 6 * n))
    rows = np.arange(3 * e).reshape(e, 3)
    for c in range(6):
        Jr[rows, (6 * R["neighbour"] + c)[:, None]] += R["jac_i"][:, :, c]
        Jr[rows, (6 * R["node"] + c)[:, None]] += R["jac_j"][:, :, c]
    wd = o.lambda_data * D["weight"]
    A = (Jd * wd[:, None]).T @ Jd + o.lambda_reg * Jr.T @ Jr
    b = -(Jd.T @ (wd * D["residual"]) + o.lambda_reg * Jr.T @ R["residual"].reshape(-1))
    A_abs = (np.abs(Jd) * wd[:, None]).T @ np.abs(Jd) + o.lambda_reg * np.abs(Jr).T @ np.abs(Jr)
    b_abs = np.abs(Jd).T @ np.abs(wd * D["residual"]) + o.lambda_reg * np.abs(Jr).T @ np.abs(R["residual"].reshape(-1))
    A_dev, b_dev = L.system
    assert A_dev.shape == A.shape
    assert np.all(np.abs(A_dev - A) <= TOL_F32 * A_abs + 1e-12)
    assert np.all(np.abs(b_dev - b) <= TOL_F32 * b_abs + 1e-12)
    assert np.abs(A).max() > 1.0 and np.abs(b).max() > 1e-3
    # The pattern has off-diagonal blocks from both terms (shared surfels and edges).
    tiles = np.abs(A_dev).reshape(n, 6, n, 6).max(axis=(1, 3)) > 0
    assert tiles.sum() > 6 * n


def test_rotation_damping_adds_to_rotation_diagonal_only(containers, linearized, hinge):
    """``rotation_damping`` μ adds μ to the three ω rows of every live node's diagonal block and
    nothing else (same state re-linearised; the right-hand side is unchanged)."""
    import dataclasses

    c = containers
    mu = 0.0375
    load(c.surfels, c.graph, c.frame, hinge, linearized.dq)
    c.solver.linearize(dataclasses.replace(linearized.opts, rotation_damping=mu))
    A_mu, b_mu = c.solver.normal_equations()
    A0, b0 = linearized.system
    n = len(hinge["nodes"])
    expect = np.diag(np.tile([mu, mu, mu, 0.0, 0.0, 0.0], n))
    scale = np.abs(A0).max()
    assert np.abs((A_mu - A0) - expect).max() <= TOL_F32 * scale
    assert np.abs(b_mu - b0).max() <= TOL_F32 * np.abs(b0).max()


def test_folded_updates_match_separate_launches(containers, hinge):
    """Without a coupling (and by default on CUDA) each step's update runs in the next
    linearisation's launch (``_kernel_update_linearize``): the same transforms, energies and report as the update in a
    launch of its own (``fold_updates`` off), one launch a step fewer."""
    c = containers
    o = WarpSolverOptions(gn_iterations=3, pcg_iterations=4, lambda_reg=2.3)
    n = len(hinge["nodes"])
    out = []
    was = c.solver.fold_updates                                  # (the CUDA default; off on the CPU)
    for fold in (True, False):
        c.solver.fold_updates = fold
        load(c.surfels, c.graph, c.frame, hinge, identity_dq(n))
        try:
            with launched_kernels() as names:
                iters, energy = c.solver.solve(o)
        finally:
            c.solver.fold_updates = was
        out.append((c.graph.to_numpy()["dq"].astype(np.float64), c.solver.energy_history(), iters, energy, names))
    (dq_f, e_f, it_f, en_f, names_f), (dq_s, e_s, it_s, en_s, names_s) = out
    assert it_f == it_s == 3
    assert np.abs(dq_f - dq_s).max() <= TOL_F32
    assert np.allclose(e_f, e_s, rtol=1e-3) and abs(en_f - en_s) <= 1e-3 * en_s
    assert names_f.count("_kernel_update_linearize") == 3 and "_kernel_step_end" not in names_f
    assert names_s.count("_kernel_step_end") == 3 and "_kernel_update_linearize" not in names_s
    # the options' parameter field is written only when the options change: at most once, by
    # the first of the two solves (same options)
    assert "ext_arr_to_tensor" not in names_s
    assert len(names_s) - len([k for k in names_f if k != "ext_arr_to_tensor"]) == 3


@pytest.fixture(scope="module")
def hinge_solve(containers, hinge):
    """Solve the hinge scene from identity with the default iteration counts (6 × 10) and
    SurfelWarp's λ_reg = 2.3 (the scene was sized for it; the default is lower), then continue
    for 2 more iterations from where it stopped."""
    c = containers
    o = WarpSolverOptions(lambda_reg=2.3)
    n = len(hinge["nodes"])
    load(c.surfels, c.graph, c.frame, hinge, identity_dq(n))
    it1, e1 = c.solver.solve(o)
    first = SimpleNamespace(iterations=it1, energy=e1, history=c.solver.history(), result=c.solver.last_result,
                            dq=c.graph.to_numpy()["dq"].astype(np.float64), live=c.surfels.to_numpy(),
                            live_nodes=c.graph.to_numpy()["live_pos"])
    c.solver.solve(WarpSolverOptions(gn_iterations=2, lambda_reg=2.3))
    return SimpleNamespace(first=first, again=c.solver.history(), opts=o)


def test_energy_falls_every_iteration(hinge_solve):
    h = hinge_solve.first.history
    E = h["energy"]
    assert hinge_solve.first.iterations == 6 and len(E) == 7
    assert np.all(np.diff(E[:STRICT_STEPS + 1]) < 0.0), E
    assert np.all(E[1:] <= E[:-1] * (1.0 + ENERGY_NOISE_REL)), E
    assert E[-1] <= FINAL_ENERGY_FRACTION * E[0], E
    assert np.all(h["pairs"] > 0.9 * len(hinge_solve.first.live["t_init"]))
    assert np.allclose(E, hinge_solve.opts.lambda_data * h["data"] + hinge_solve.opts.lambda_reg * h["reg"],
                       rtol=1e-12)
    # A solve continues from the transforms it finds: its start is the previous solve's end.
    assert abs(hinge_solve.again["energy"][0] - E[-1]) <= TOL_F32 * E[-1]


def test_solve_reports_final_state(hinge_solve, hinge):
    """Returned energy = the history's last entry = the numpy energy of the final DQs; live
    surfels and nodes are the final DQs' warp."""
    f = hinge_solve.first
    o = hinge_solve.opts
    assert abs(f.energy - f.history["energy"][-1]) <= TOL_F32 * f.energy
    assert f.result.dropped_blocks == 0 and f.result.correspondences == f.history["pairs"][-1]
    e_np, n_amb = np_energy(hinge, f.dq, o)
    assert abs(f.energy - e_np) <= TOL_F32 * e_np + n_amb * o.lambda_data * o.robust_sigma ** 2
    p, nrm = np_live(hinge, f.dq)
    assert np.abs(f.live["live_pos_conf"][:, :3] - p).max() <= TOL_F32
    assert np.abs(f.live["live_normal_radius"][:, :3] - nrm).max() <= TOL_F32
    assert np.array_equal(f.live["live_pos_conf"][:, 3], hinge["conf"].astype(np.float32))
    assert np.all(f.live["live_normal_radius"][:, 3] == np.float32(SURFEL_RADIUS))
    assert np.abs(f.live_nodes - np_warp_nodes(hinge["nodes"], f.dq)).max() <= TOL_F32
    assert np.abs(dqm.np_dq_transform_point(f.dq, hinge["nodes"]) - hinge["nodes"]).max() > 1e-3


def test_nonrigid_recovery(hinge_solve, hinge):
    start = hinge_distance(hinge["P"]).mean() * 1000.0
    live = hinge_solve.first.live["live_pos_conf"][:, :3].astype(np.float64)
    end = hinge_distance(live).mean() * 1000.0
    assert start >= MIN_HINGE_START_MM
    assert end <= TOL_HINGE_MEAN_MM, (start, end)


def test_rigid_motion_recovered(containers, terrain):
    c = containers
    n = len(terrain["nodes"])
    load(c.surfels, c.graph, c.frame, terrain, identity_dq(n))
    iters, energy = c.solver.solve(WarpSolverOptions(gn_iterations=N_RIGID))
    assert iters == N_RIGID
    dq = c.graph.to_numpy()["dq"].astype(np.float64)
    R, t = dqm.np_dq_to_rt(dq)
    g = terrain["nodes"]
    ang = np.degrees(np.linalg.norm(Rotation.from_matrix(R @ RIGID_T[:3, :3].T).as_rotvec(), axis=1))
    dist = 1000.0 * np.linalg.norm(np.einsum("nij,nj->ni", R, g) + t - (g @ RIGID_T[:3, :3].T + RIGID_T[:3, 3]),
                                   axis=1)
    start = 1000.0 * np.linalg.norm(g - (g @ RIGID_T[:3, :3].T + RIGID_T[:3, 3]), axis=1)
    assert start.max() >= 15.0
    assert ang.max() <= TOL_RIGID_DEG, ang.max()
    assert dist.max() <= TOL_RIGID_MM, dist.max()


def test_unrolled_pcg_launches_match_single_iterations(containers, hinge):
    """``pcg_unroll`` only groups PCG iterations into launches: 4 iterations as 1 + 1 + 1 + 1
    launches (the CPU default; all in one on CUDA) and as 2 + 2 give the same transforms, to float32
    rounding (the order of the atomic sums differs between runs)."""
    c = containers
    o = WarpSolverOptions(gn_iterations=2, pcg_iterations=4, lambda_reg=2.3)
    n = len(hinge["nodes"])
    out = []
    assert c.solver.pcg_unroll in (0, 1)                         # CUDA: all in one; CPU: one each
    for solver in (c.solver, WarpSolver(c.surfels, c.graph, c.frame, pcg_unroll=2)):
        load(c.surfels, c.graph, c.frame, hinge, identity_dq(n))
        solver.solve(o)
        out.append((c.graph.to_numpy()["dq"].astype(np.float64), solver.energy_history()))
    assert np.abs(out[0][0] - out[1][0]).max() <= TOL_F32
    # energies to 0.1 %: the atomic sums' order moved the last (smallest) one by 1.2e-4 relative in
    # one fresh-clone run of 2026-12-19 (it had passed at 1e-4 before)
    assert np.allclose(out[0][1], out[1][1], rtol=1e-3) and out[0][1][-1] < out[0][1][0]
    with pytest.raises(ValueError, match="pcg_unroll"):
        WarpSolver(c.surfels, c.graph, c.frame, pcg_unroll=0)


def test_one_block_pcg_matches_the_launch_per_task_iterations(containers, hinge):
    """``pcg_block``: a step's whole PCG in one task of one thread block (one thread on the CPU,
    the default block on CUDA) gives the launch-per-task path's transforms and energies, to
    float32 rounding; the solver takes the switch between solves."""
    from tifusion.solvers.pcg import BLOCK_THREADS, block_solve_available

    c = containers
    o = WarpSolverOptions(gn_iterations=2, pcg_iterations=6, lambda_reg=2.3)
    n = len(hinge["nodes"])
    out = []
    before = c.solver.pcg_block
    try:
        for bt in (0, BLOCK_THREADS if block_solve_available() else 1):
            c.solver.pcg_block = bt
            load(c.surfels, c.graph, c.frame, hinge, identity_dq(n))
            c.solver.solve(o)
            out.append((c.graph.to_numpy()["dq"].astype(np.float64), c.solver.energy_history()))
    finally:
        c.solver.pcg_block = before
    assert np.abs(out[0][0] - out[1][0]).max() <= TOL_F32
    assert np.allclose(out[0][1], out[1][1], rtol=1e-3) and out[1][1][-1] < out[1][1][0]
    with pytest.raises(ValueError, match="pcg_block"):
        WarpSolver(c.surfels, c.graph, c.frame, pcg_block=3)
