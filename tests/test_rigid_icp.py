"""Rigid projective ICP (solvers.rigid_icp) against float64 numpy references and known motions.

Scene: a tilted wall with three spheres in front of it (ray cast analytically, so the depth
frame's vertex and normal maps can be exact): three non-collinear spheres pin all 6 DoF on their
own, the wall adds a large flat background. Surfels are samples of the scene at random sub-pixel
positions in the previous camera frame; the current frame shows the scene moved by a known rigid
motion: a rotation about the scene centre (0, 0, 1) m and a shift of that centre, i.e. the object
turns by ≤ 5° and its centre moves by ≤ 3 cm. Errors are the rotation angle of R_est R_trueᵀ and
the distance between where the two transforms put the scene centre.

One 160×120 Frame, one pair of surfel fields and one solver are shared by the module's tests, so
each kernel compiles once (plus once per robust kind, and once for the 3-float fields).
"""

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest
import taichi as ti
from scipy.spatial.transform import Rotation

from projective_reference import np_projective_match
from conftest import TOL_F32, TOL_F64, launched_kernels
from tifusion.fields.frame import PIXEL_SURFEL, PIXEL_VERTEX, Frame
from tifusion.solvers import rigid_icp as ri
from tifusion.solvers.preprocess import PreprocessOptions, preprocess
from tifusion.solvers.rigid_icp import RigidICP, RigidICPOptions

# Exact (analytic) maps, 3 iterations, motions up to 5° / 3 cm: measured ≤ 0.05 mm and 0.006°
# (the pixel grid of the frame samples the surface away from the surfels: each pair's tangent
# plane misses the surfel by ~curvature · (pixel pitch)² — tens of µm — which biases the fixed
# point a little). The brief's bound is 1 mm / 0.1°; these hold 4× over the measurement.
TOL_ANALYTIC_MM = 0.2
TOL_ANALYTIC_DEG = 0.02
# Identity motion with sub-pixel surfels: the same bias, measured 0.023 mm / 0.003°.
TOL_IDENTITY_MM = 0.1
TOL_IDENTITY_DEG = 0.01
# End to end through preprocess (11×11 bilateral, PCA normals, 1 mm depth noise), 5° / 3 cm:
# measured 1.4 mm / 0.11°. The filter flattens the spheres' steep rims (19 px radius against an
# 11 px window), and surfels and frame see the rims at different pixels; without the filter the
# same run is at 0.12 mm / 0.04°.
TOL_E2E_MM = 3.0
TOL_E2E_DEG = 0.25
# At least this much smaller than the starting error after 3 iterations (the brief's 10×).
MIN_ERROR_DROP = 10.0
# A second solve after apply() starts at the first one's fixed point (measured ≤ 0.01 mm).
TOL_FIXED_POINT_MM = 0.05
TOL_FIXED_POINT_DEG = 0.005
# Central finite differences in float64, step 1e-6: truncation ~1e-12, rounding ~1e-10.
TOL_FD = 1e-8
FD_STEP = 1e-6
# Matching decisions within projective_reference.MARGIN_* of a threshold are left out of the
# exact comparisons (float32 device against float64 numpy may round them either way).

CAM = SimpleNamespace(width=160, height=120, fx=150.0, fy=146.0, cx=79.3, cy=60.2)
K = np.array([CAM.fx, CAM.fy, CAM.cx, CAM.cy])
SPHERES = [((-0.17, -0.07, 0.95), 0.12), ((0.16, -0.05, 1.05), 0.14), ((0.0, 0.16, 0.9), 0.10)]
WALL_N = np.array([0.1, -0.15, -1.0]) / np.linalg.norm([0.1, -0.15, -1.0])
WALL_D = float(WALL_N @ np.array([0.0, 0.0, 1.4]))       # the wall n·x = d through (0, 0, 1.4)
CENTRE = np.array([0.0, 0.0, 1.0])
CAPACITY = 30000
N_SURFELS = 20000       # sub-pixel samples (those that hit the scene become surfels)
LANES = 1024            # < N_SURFELS: every lane strides over many surfels

# (rotation vector, centre shift): a moderate and a large per-frame motion.
MOTIONS = {"3deg_2cm": (np.radians(3.0) * np.array([0.6, 0.8, 0.0]), np.array([0.01, -0.015, 0.01])),
           "5deg_3cm": (np.radians(5.0) * np.array([0.3, -0.5, 0.81]) / np.linalg.norm([0.3, -0.5, 0.81]),
                        np.array([0.02, 0.015, -0.015]) * 0.03 / np.linalg.norm([0.02, 0.015, -0.015]))}


# ---------------------------------------------------------------------------- the scene (numpy)


def rigid(rotvec, centre_shift):
    """4×4 of a rotation about CENTRE by ``rotvec`` followed by a shift of the centre."""
    R = Rotation.from_rotvec(rotvec).as_matrix()
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = CENTRE - R @ CENTRE + centre_shift
    return T


def pose_error(T, T_true):
    """(degrees, millimetres): rotation angle of R Rᵀ_true, distance of the two images of CENTRE."""
    ang = np.degrees(np.linalg.norm(Rotation.from_matrix(T[:3, :3] @ T_true[:3, :3].T).as_rotvec()))
    d = (T[:3, :3] @ CENTRE + T[:3, 3]) - (T_true[:3, :3] @ CENTRE + T_true[:3, 3])
    return ang, 1000.0 * np.linalg.norm(d)


def raycast(T, u, v):
    """Ray cast the scene moved by T through pixel coordinates (u, v): points, camera-facing
    normals (float64) and the object hit (−1 none, 0 wall, 1… spheres)."""
    R, t = T[:3, :3], T[:3, 3]
    d = np.stack([(u - CAM.cx) / CAM.fx, (v - CAM.cy) / CAM.fy, np.ones_like(u)], -1)
    wn = R @ WALL_N
    wd = WALL_D + wn @ t
    den = d @ wn
    best = np.where(den < -1e-9, wd / np.where(den < -1e-9, den, 1.0), np.inf)
    obj = np.where(np.isfinite(best), 0, -1)
    centres = []
    for k, (c, r) in enumerate(SPHERES):
        c = R @ np.asarray(c) + t
        centres.append((c, r))
        a = np.sum(d * d, -1)
        b = -2.0 * d @ c
        disc = b * b - 4.0 * a * (c @ c - r * r)
        ts = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a), np.inf)
        hit = (ts > 0) & (ts < best)
        best = np.where(hit, ts, best)
        obj = np.where(hit, k + 1, obj)
    P = d * np.where(np.isfinite(best), best, 0.0)[..., None]
    N = np.zeros_like(P)
    N[obj == 0] = wn                       # wn · (0, 0, 1) < 0: faces the camera
    for k, (c, r) in enumerate(centres):
        m = obj == k + 1
        N[m] = (P[m] - c) / r
    return P, N, obj


def pixel_grid():
    j, i = np.meshgrid(np.arange(CAM.width, dtype=np.float64), np.arange(CAM.height, dtype=np.float64))
    return j, i


def analytic_maps(T, foreground="all"):
    """Exact frame maps of the scene moved by T: vertex, normal, valid, foreground (spheres only
    with foreground="spheres")."""
    j, i = pixel_grid()
    V, M, obj = raycast(T, j, i)
    fg = obj >= (1 if foreground == "spheres" else 0)
    return {"vertex": V.astype(np.float32), "normal": M.astype(np.float32),
            "valid": np.where(obj >= 0, PIXEL_SURFEL, 0).astype(np.uint8), "foreground": fg.astype(np.uint8),
            "intrinsics": K.astype(np.float32)}


def sample_surfels(rng, n=N_SURFELS):
    """Surfels (positions, normals float32 as float64, confidences) at random sub-pixel rays of
    the scene at rest."""
    u = rng.uniform(-0.5, CAM.width - 0.5, n)
    v = rng.uniform(-0.5, CAM.height - 0.5, n)
    P, N, obj = raycast(np.eye(4), u, v)
    keep = obj >= 0
    conf = rng.integers(1, 20, keep.sum()).astype(np.float64)
    return P[keep].astype(np.float32).astype(np.float64), N[keep].astype(np.float32).astype(np.float64), conf


# ---------------------------------------------------------------------------- numpy references


def np_match(P, N, conf, T, maps, o):
    """Float64 projective association: (partner flat pixel or −1 per surfel, ambiguous mask)."""
    T = np.asarray(T, np.float64)
    R, t = T[:3, :3], T[:3, 3]
    p = P @ R.T + t
    n = N @ R.T
    return np_projective_match(p, n, conf, maps, K, o, ri.MIN_DEPTH)


def np_weights(r, o):
    """IRLS weights of the robust kinds, written from the losses: Huber ρ' / r, GM ψ'(r)/(2r) · s²."""
    s = o.robust_scale
    if o.robust == "huber":
        return np.where(np.abs(r) <= s, 1.0, s / np.maximum(np.abs(r), 1e-300))
    if o.robust == "geman_mcclure":
        return (s * s / (r * r + s * s)) ** 2
    return np.ones_like(r)


def np_normal_equations(P, N, T, pix, maps, o):
    """Σ w JᵀJ, Σ w Jᵀr, Σ r², count over the pairs, and the sums of |terms| (comparison scales)."""
    sel = pix >= 0
    R, t = T[:3, :3], T[:3, 3]
    p = P[sel] @ R.T + t
    W = maps["valid"].shape[1]
    ii, jj = pix[sel] // W, pix[sel] % W
    q = maps["vertex"][ii, jj].astype(np.float64)
    m = maps["normal"][ii, jj].astype(np.float64)
    r = np.sum(m * (p - q), axis=1)
    J = np.concatenate([np.cross(p, m), m], axis=1)
    w = np_weights(r, o)
    H = (w[:, None] * J).T @ J
    g = (w[:, None] * J).T @ r
    Habs = (w[:, None] * np.abs(J)).T @ np.abs(J)
    gabs = (w[:, None] * np.abs(J)).T @ np.abs(r)
    return H, g, float(r @ r), int(sel.sum()), Habs, gabs


def np_residual(xi, p, q, m):
    """Point-to-plane residuals mᵀ(exp(ξ^) p − q) (float64): the function the Jacobian differentiates."""
    R1, t1 = ri.np_se3_left_update(np.eye(3), np.zeros(3), xi)
    return np.sum(m * (p @ R1.T + t1 - q), axis=-1)


# ---------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def frame():
    return Frame(CAM.height, CAM.width, CAM, has_color=False)


@pytest.fixture(scope="module")
def fields():
    """4-float surfel records (position + confidence, normal + radius), like Surfels' live fields."""
    return (ti.Vector.field(4, ti.f32, shape=CAPACITY, layout=ti.Layout.SOA),
            ti.Vector.field(4, ti.f32, shape=CAPACITY, layout=ti.Layout.SOA))


@pytest.fixture(scope="module")
def icp():
    return RigidICP(lanes=LANES)


@pytest.fixture(scope="module")
def pixels():
    return ti.field(ti.i32, shape=CAPACITY)


@pytest.fixture(scope="module")
def surfels(rng_seed):
    return sample_surfels(np.random.default_rng(rng_seed))


def load(fields, P, N, conf, garbage=True):
    """Write surfels into rows 0..n−1; rows beyond get NaN (never to be read)."""
    pos, nrm = fields
    n = len(P)
    a = np.full((CAPACITY, 4), np.nan if garbage else 0.0, np.float32)
    b = np.full((CAPACITY, 4), np.nan if garbage else 0.0, np.float32)
    a[:n, :3], a[:n, 3] = P, conf
    b[:n, :3], b[:n, 3] = N, 0.004
    pos.from_numpy(a)
    nrm.from_numpy(b)
    return n


def solve(icp, fields, n, frame, **kw):
    initial = kw.pop("initial", None)
    icp.solve(fields[0], fields[1], n, frame, initial=initial, options=RigidICPOptions(**kw))
    return icp.result()


# ---------------------------------------------------------------------------- twins, Jacobian


def _field(shape, m, dtype):
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    if len(shape) == 0:
        return ti.field(dtype, shape=m)
    if len(shape) == 1:
        return ti.Vector.field(shape[0], dtype, shape=m)
    return ti.Matrix.field(shape[0], shape[1], dtype, shape=m)


def run_device(fn, inputs, out_shapes, dtype):
    """Evaluate ``fn`` row by row on ``dtype`` copies of ``inputs``; a list of output arrays."""
    m = inputs[0].shape[0]
    multi = isinstance(out_shapes, list)
    shapes = out_shapes if multi else [out_shapes]
    fin = [_field(x.shape[1:], m, dtype) for x in inputs]
    fout = [_field(s, m, dtype if s != () else ti.i32) for s in shapes]
    for f, x in zip(fin, inputs):
        f.from_numpy(np.ascontiguousarray(x, dtype=np.float32 if dtype == ti.f32 else np.float64))

    @ti.kernel
    def run():
        for i in range(m):
            r = fn(*[f[i] for f in ti.static(fin)])
            if ti.static(multi):
                for k in ti.static(range(len(fout))):
                    fout[k][i] = r[k]
            else:
                fout[0][i] = r

    run()
    return [f.to_numpy().astype(np.float64) for f in fout]


@pytest.mark.parametrize("twin", ri.TWINS, ids=[t[0] for t in ri.TWINS])
def test_twin_pair(twin, rng_seed):
    name, ti_fn, np_fn, _in, out_shapes, scale, domain = twin
    rng = np.random.default_rng(rng_seed + sum(map(ord, name)))
    xs = [x.astype(np.float32).astype(np.float64) for x in domain(rng, 257, scale)]
    got = run_device(ti_fn, xs, out_shapes, ti.f32)
    ref = np_fn(*xs)
    ref = list(ref) if isinstance(out_shapes, list) else [ref]
    for g, r in zip(got, ref):
        assert g.shape == r.shape
        assert np.abs(g - r).max() <= TOL_F32 * max(1.0, np.abs(r).max()), name
        assert np.abs(r).max() > 0.1  # not a vacuous comparison


def test_solve_spd6_twin(rng_seed):
    """Float64 Cholesky solve on SPD systems (condition up to ~1e6) and on singular ones."""
    rng = np.random.default_rng(rng_seed)
    m = 64
    J = rng.normal(size=(m, 12, 6)) * np.logspace(0, -3, 6)       # columns of very different scale
    A = np.swapaxes(J, 1, 2) @ J
    A[1] = 0.0                                                     # no data
    J3 = rng.normal(size=(12, 3)) @ rng.normal(size=(3, 6))        # rank 3 (a plane-like system)
    A[2] = J3.T @ J3
    A[3] = -np.eye(6)                                              # not positive definite
    Q = np.linalg.qr(rng.normal(size=(6, 6)))[0]
    A[4] = Q @ np.diag([1.0, 2.0, 0.5, 1.0, 3.0, 1e-13]) @ Q.T      # last pivot ~1e-13: singular
    A[5] = Q @ np.diag([1.0, 2.0, 0.5, 1.0, 3.0, 1e-7]) @ Q.T       # ~1e-7: solvable
    b = rng.normal(size=(m, 6))
    x, ok = run_device(ri.ti_solve_spd6, [A, b], [(6,), ()], ti.f64)
    x_ref, ok_ref = ri.np_solve_spd6(A, b)
    assert np.array_equal(ok.astype(bool), ok_ref)
    assert not ok_ref[1:5].any() and ok_ref[5:].all() and ok_ref[0]
    assert np.abs(x[1:5]).max() == 0.0                             # no step where it failed
    scale = np.abs(x_ref).max(axis=1, keepdims=True)
    cond = np.linalg.cond(A[ok_ref])[:, None]
    assert np.all(np.abs(x - x_ref)[ok_ref] <= TOL_F64 * cond * scale[ok_ref])
    assert np.allclose(np.einsum("nij,nj->ni", A[ok_ref], x[ok_ref]), b[ok_ref], rtol=0, atol=TOL_F64 * 1e3)


def test_point_to_plane_jacobian_finite_differences(rng_seed):
    rng = np.random.default_rng(rng_seed)
    p = rng.normal(0.0, 0.3, (50, 3)) + (0.0, 0.0, 1.0)
    q = p + rng.normal(0.0, 0.01, (50, 3))
    m = rng.normal(size=(50, 3))
    m /= np.linalg.norm(m, axis=1, keepdims=True)
    J = ri.np_point_to_plane_jacobian(p, m)
    fd = np.empty_like(J)
    for k in range(6):
        e = np.zeros(6)
        e[k] = FD_STEP
        fd[:, k] = (np_residual(e, p, q, m) - np_residual(-e, p, q, m)) / (2.0 * FD_STEP)
    assert np.abs(J - fd).max() <= TOL_FD
    assert np.abs(J).max() > 0.1


# ---------------------------------------------------------------------------- accumulation


@pytest.mark.parametrize("robust,only_fg", [("none", True), ("huber", False), ("geman_mcclure", True)])
def test_normal_equations_match_numpy(icp, fields, frame, surfels, robust, only_fg):
    """The device's Σ w JᵀJ, Σ w Jᵀr, Σ r² and count equal a float64 numpy accumulation of the same
    pairs, and its step equals the numpy Gauss–Newton step."""
    P, N, conf = surfels
    T_true = rigid(*MOTIONS["3deg_2cm"])
    maps = analytic_maps(T_true, foreground="spheres")
    frame.from_numpy(maps)
    o = RigidICPOptions(iterations=1, robust=robust, robust_scale=0.005, only_foreground=only_fg,
                        min_confidence=4.0)
    T0 = rigid(np.radians(1.0) * np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.005]))  # not identity
    _, amb = np_match(P, N, conf, T0, maps, o)
    conf = np.where(amb, -1.0, conf)           # near-threshold decisions: left out on both sides
    pix, _ = np_match(P, N, conf, T0, maps, o)
    n = load(fields, P, N, conf)
    icp.solve(fields[0], fields[1], n, frame, initial=T0, options=o)
    H_ref, g_ref, r2_ref, cnt_ref, Habs, gabs = np_normal_equations(P, N, T0, pix, maps, o)
    assert cnt_ref > 2000 and (conf < o.min_confidence).any()
    assert int(icp.correspondences[None]) == cnt_ref
    H = icp.normal_matrix.to_numpy()
    g = icp.rhs.to_numpy()
    assert np.all(np.abs(H - H_ref) <= TOL_F32 * Habs)
    assert np.all(np.abs(g - g_ref) <= TOL_F32 * gabs)
    assert abs(float(icp.residual_sq[None]) - r2_ref) <= TOL_F32 * r2_ref
    if robust != "none":      # the weights bite: the robust sums differ from the plain ones
        H_plain = np_normal_equations(P, N, T0, pix, maps, dataclasses.replace(o, robust="none"))[0]
        assert np.abs(H_plain - H_ref).max() > 100 * TOL_F32 * np.abs(H_ref).max()
    # the step: T1 = exp(ξ) T0 with (Σ w JᵀJ) ξ = −Σ w Jᵀr
    xi = np.linalg.solve(H_ref, -g_ref)
    R1, t1 = ri.np_se3_left_update(T0[:3, :3], T0[:3, 3], xi)
    res = icp.result()
    assert res.ok and res.steps == 1 and res.correspondences == cnt_ref
    assert np.abs(res.transform[:3, :3] - R1).max() <= TOL_F32 * 0.1
    assert np.abs(res.transform[:3, 3] - t1).max() <= TOL_F32 * 0.1
    assert np.linalg.norm(xi) > 0.01           # a real step, not a vacuous comparison


def test_lane_count_does_not_change_the_sums(icp, fields, frame, surfels):
    """The default lane count (one surfel per lane here) gives the same sums as 1024 lanes."""
    P, N, conf = surfels
    frame.from_numpy(analytic_maps(rigid(*MOTIONS["3deg_2cm"])))
    n = load(fields, P, N, conf)
    wide = RigidICP()
    assert wide.lanes > n > icp.lanes
    sums = []
    for solver in (icp, wide):
        solver.solve(fields[0], fields[1], n, frame, options=RigidICPOptions(iterations=1))
        sums.append((solver.normal_matrix.to_numpy(), solver.rhs.to_numpy(), int(solver.correspondences[None])))
    assert sums[0][2] == sums[1][2] > 2000
    for a, b in zip(sums[0][:2], sums[1][:2]):
        assert np.abs(a - b).max() <= TOL_F64 * np.abs(b).max()


# ---------------------------------------------------------------------------- convergence


@pytest.mark.parametrize("motion", list(MOTIONS))
def test_recovers_known_motion_with_exact_maps(icp, fields, frame, surfels, motion):
    P, N, conf = surfels
    T_true = rigid(*MOTIONS[motion])
    frame.from_numpy(analytic_maps(T_true))
    n = load(fields, P, N, conf)
    res = solve(icp, fields, n, frame)
    deg0, mm0 = pose_error(np.eye(4), T_true)
    deg, mm = pose_error(res.transform, T_true)
    assert res.ok and res.iterations == 3 and res.steps == 3
    assert deg <= TOL_ANALYTIC_DEG and mm <= TOL_ANALYTIC_MM
    assert deg * MIN_ERROR_DROP <= deg0 and mm * MIN_ERROR_DROP <= mm0
    assert deg0 >= 2.9 and mm0 >= 20.0        # the motion is not a trivial one
    resid, counts = icp.history()
    assert len(resid) == 3 and resid[2] * MIN_ERROR_DROP <= resid[0]
    assert counts[2] > counts[0]              # the pairs come back as the model lines up
    # one iteration is not enough: the test above needs the later ones
    one = solve(icp, fields, n, frame, iterations=1)
    assert pose_error(one.transform, T_true)[1] > 2 * TOL_ANALYTIC_MM


@pytest.mark.parametrize("iterations", [3, 5])
def test_one_launch_solve_matches_a_launch_per_iteration(icp, fields, frame, surfels, iterations):
    """With ``unroll`` (the CUDA default) up to MAX_UNROLLED_ITERATIONS iterations run as one
    launch (``_kernel_iterations``), more one launch each; with it off, a launch each: the same transform, history and
    flags either way (here also a solve that stops early: too few pairs after the first step)."""
    from tifusion.solvers.rigid_icp import MAX_UNROLLED_ITERATIONS

    P, N, conf = surfels
    frame.from_numpy(analytic_maps(rigid(*MOTIONS["3deg_2cm"])))
    was = icp.unroll                                            # (the CUDA default; off on the CPU)
    for rows in (len(P), 60):
        n = load(fields, P[:rows], N[:rows], conf[:rows])
        out = []
        for unroll in (True, False):
            icp.unroll = unroll
            try:
                with launched_kernels() as names:
                    res = solve(icp, fields, n, frame, iterations=iterations)
            finally:
                icp.unroll = was
            out.append((res, icp.history(), names))
        (a, ha, na), (b, hb, nb) = out
        np.testing.assert_allclose(a.transform, b.transform, rtol=0, atol=1e-7)
        assert (a.iterations, a.steps, a.correspondences, a.too_few) == (b.iterations, b.steps, b.correspondences,
                                                                          b.too_few)
        np.testing.assert_allclose(ha[0], hb[0], rtol=1e-6, atol=0)
        np.testing.assert_array_equal(ha[1], hb[1])
        assert nb.count("_kernel_iterate") == iterations and "_kernel_iterations" not in nb
        if iterations <= MAX_UNROLLED_ITERATIONS:
            assert na.count("_kernel_iterations") == 1 and "_kernel_iterate" not in na
        else:
            assert na == nb
    assert b.too_few and a.iterations == 1                       # the 60-row solve stopped early


def test_identity_motion_gives_identity(frame, surfels):
    """Identity motion: exact identity when the surfels are the frame's own pixels (every residual
    0), near identity for sub-pixel surfels. Runs the 3-float fields and a 0-D count field."""
    maps = analytic_maps(np.eye(4))
    frame.from_numpy(maps)
    pos = ti.Vector.field(3, ti.f32, shape=CAPACITY)
    nrm = ti.Vector.field(3, ti.f32, shape=CAPACITY)
    count = ti.field(ti.i32, shape=())
    solver = RigidICP(lanes=LANES)
    sel = maps["valid"] == PIXEL_SURFEL
    for P, N, tol_deg, tol_mm in ((maps["vertex"][sel], maps["normal"][sel], 0.0, 0.0),
                                  (surfels[0], surfels[1], TOL_IDENTITY_DEG, TOL_IDENTITY_MM)):
        n = len(P)
        a = np.full((CAPACITY, 3), np.nan, np.float32)
        b = np.full((CAPACITY, 3), np.nan, np.float32)
        a[:n], b[:n] = P, N
        pos.from_numpy(a)
        nrm.from_numpy(b)
        count[None] = n
        solver.solve(pos, nrm, count, frame)
        res = solver.result()
        assert res.ok and res.correspondences > 10000
        deg, mm = pose_error(res.transform, np.eye(4))
        if tol_mm == 0.0:
            assert res.residual == 0.0 and np.abs(solver.rhs.to_numpy()).max() == 0.0
            assert np.abs(res.transform - np.eye(4)).max() <= 1e-7
        else:
            assert deg <= tol_deg and mm <= tol_mm


def test_end_to_end_through_preprocess(icp, fields, frame):
    """Surfels from one preprocessed frame, aligned to the next (moved 5° / 3 cm), then applied."""
    rng = np.random.default_rng(7)
    popt = PreprocessOptions(border_px=2)
    j, i = pixel_grid()
    T_true = rigid(*MOTIONS["5deg_3cm"])

    def depth_and_mask(T):
        V, _, obj = raycast(T, j, i)
        z = V[..., 2] + rng.normal(0.0, 0.001, V.shape[:2])
        return np.where(obj >= 0, z, 0.0).astype(np.float32), obj >= 1      # the spheres: the person

    z0, m0 = depth_and_mask(np.eye(4))
    frame.upload(z0, mask_np=m0)
    preprocess(frame, popt)
    d = frame.to_numpy()
    sel = (d["valid"] == PIXEL_SURFEL) & (d["foreground"] == 1)
    P, N = d["vertex"][sel].astype(np.float64), d["normal"][sel].astype(np.float64)
    n = load(fields, P, N, np.ones(len(P)))
    z1, m1 = depth_and_mask(T_true)
    frame.upload(z1, mask_np=m1)
    preprocess(frame, popt)
    res = solve(icp, fields, n, frame)
    deg0, mm0 = pose_error(np.eye(4), T_true)
    deg, mm = pose_error(res.transform, T_true)
    assert res.ok and n > 2500 and res.correspondences > 0.9 * n
    assert deg <= TOL_E2E_DEG and mm <= TOL_E2E_MM
    assert deg * MIN_ERROR_DROP <= deg0 and mm * MIN_ERROR_DROP <= mm0

    # apply: the live model moves by the found transform; rows beyond the count stay untouched
    before = [f.to_numpy() for f in fields]
    icp.apply(fields[0], fields[1], n)
    after = [f.to_numpy() for f in fields]
    T = res.transform
    assert np.abs(after[0][:n, :3] - (P @ T[:3, :3].T + T[:3, 3])).max() <= TOL_F32 * 0.1
    assert np.abs(after[1][:n, :3] - N @ T[:3, :3].T).max() <= TOL_F32 * 0.1
    assert np.array_equal(after[0][:n, 3], before[0][:n, 3]) and np.array_equal(after[1][:n, 3], before[1][:n, 3])
    assert np.isnan(after[0][n:]).all() and np.isnan(after[1][n:]).all()
    # the moved model sits at the ICP's fixed point: a second solve barely moves it
    again = solve(icp, fields, n, frame)
    deg2, mm2 = pose_error(again.transform, np.eye(4))
    assert again.ok and deg2 <= TOL_FIXED_POINT_DEG and mm2 <= TOL_FIXED_POINT_MM
    assert again.residual <= 1.01 * icp.history()[0][0]


# ---------------------------------------------------------------------------- rejection rules


def plane_maps():
    """A fronto-parallel wall at z = 1 m facing the camera; the left third background, the
    bottom rows vertex-only (no normal)."""
    j, i = pixel_grid()
    V = np.stack([(j - CAM.cx) / CAM.fx, (i - CAM.cy) / CAM.fy, np.ones_like(j)], -1)
    valid = np.full(j.shape, PIXEL_SURFEL, np.uint8)
    valid[100:] = PIXEL_VERTEX
    fg = np.ones(j.shape, np.uint8)
    fg[:, :50] = 0
    return {"vertex": V.astype(np.float32), "normal": np.tile(np.float32([0, 0, -1]), j.shape + (1,)),
            "valid": valid, "foreground": fg, "intrinsics": K.astype(np.float32)}


def tilt(n, dot):
    """A unit vector at dot ``dot`` with the unit vector n (rotated about an axis ⟂ n)."""
    axis = np.cross(n, [1.0, 0.0, 0.0])
    axis /= np.linalg.norm(axis)
    return Rotation.from_rotvec(np.arccos(dot) * axis).apply(n)


def test_rejection_rules(icp, fields, frame, pixels):
    """Each rule on its own: distance 3 cm, normal dot 0.7, foreground, normal present, in the
    image and in front of the camera, confidence, live rows; match() and solve() agree."""
    maps = plane_maps()
    frame.from_numpy(maps)
    W = CAM.width
    m = np.array([0.0, 0.0, -1.0])
    cases = []   # (position, normal, confidence, expected pixel with only_foreground, without)

    def at(i, j, offset=0.0, normal=m, conf=5.0, fg_only=None, any_fg=None):
        q = maps["vertex"][i, j].astype(np.float64)
        p = q + offset * q / np.linalg.norm(q)          # along the pixel's ray: same pixel
        cases.append((p, normal, conf, i * W + j if fg_only is None else fg_only,
                      i * W + j if any_fg is None else any_fg))

    at(60, 80)                                           # on the wall
    at(30, 120, offset=0.029)                            # 2.9 cm: in
    at(31, 120, offset=-0.029)
    at(32, 120, offset=0.031, fg_only=-1, any_fg=-1)     # 3.1 cm: out
    at(33, 120, offset=-0.031, fg_only=-1, any_fg=-1)
    at(40, 90, normal=tilt(m, 0.71))                     # dot 0.71: in
    at(41, 90, normal=tilt(m, 0.69), fg_only=-1, any_fg=-1)   # dot 0.69: out
    at(42, 90, normal=-m, fg_only=-1, any_fg=-1)         # facing away
    at(50, 20, fg_only=-1)                               # background pixel
    at(110, 80, fg_only=-1, any_fg=-1)                   # vertex without a normal
    at(70, 70, conf=0.5, fg_only=-1, any_fg=-1)          # below min_confidence
    cases.append((np.array([3.0, 0.0, 1.0]), m, 5.0, -1, -1))      # projects right of the image
    cases.append((np.array([0.0, -2.0, 1.0]), m, 5.0, -1, -1))     # above the image
    cases.append((np.array([0.01, 0.01, -1.0]), m, 5.0, -1, -1))   # behind the camera
    cases.append((np.array([0.0, 0.0, 0.0]), m, 5.0, -1, -1))      # at the camera centre
    P = np.array([c[0] for c in cases])
    N = np.array([c[1] for c in cases])
    conf = np.array([c[2] for c in cases])
    live = len(cases)
    P = np.concatenate([P, P[:1]])                        # one more row beyond the count
    N = np.concatenate([N, N[:1]])
    conf = np.concatenate([conf, [5.0]])
    load(fields, P, N, conf)
    icp.set_transform(np.eye(4))
    for only_fg, col in ((True, 3), (False, 4)):
        o = RigidICPOptions(only_foreground=only_fg, min_confidence=1.0, min_correspondences=6)
        icp.match(fields[0], fields[1], live, frame, pixels, options=o)
        got = pixels.to_numpy()[:live + 1]
        expected = np.array([c[col] for c in cases] + [-1])
        assert np.array_equal(got, expected), (only_fg, got, expected)
        ref, _ = np_match(P[:live], N[:live], conf[:live], np.eye(4), maps, o)
        assert np.array_equal(ref, expected[:live])
        solve(icp, fields, live, frame, iterations=1, only_foreground=only_fg, min_confidence=1.0,
              min_correspondences=6)
        assert int(icp.correspondences[None]) == int((expected >= 0).sum())


# ---------------------------------------------------------------------------- failure modes


def test_too_few_correspondences_skip_the_step(icp, fields, frame, surfels):
    P, N, conf = surfels
    frame.from_numpy(analytic_maps(rigid(*MOTIONS["3deg_2cm"])))
    T0 = rigid(np.radians(2.0) * np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.01, 0.0]))
    n = load(fields, P[:60], N[:60], conf[:60])
    res = solve(icp, fields, n, frame, initial=T0)             # < 100 pairs
    assert res.too_few and not res.singular and res.steps == 0 and res.iterations == 1
    assert 0 < res.correspondences < 100
    assert np.abs(res.transform - T0).max() <= 1e-7            # the start, untouched
    assert np.isfinite(res.residual) and np.all(np.isfinite(icp.normal_matrix.to_numpy()))
    # no pairs at all: the model 0.5 m behind the frame
    n = load(fields, P + (0.0, 0.0, 0.5), N, conf)
    res = solve(icp, fields, n, frame)
    assert res.too_few and res.correspondences == 0 and res.residual == 0.0
    assert np.array_equal(res.transform, np.eye(4))
    assert np.abs(icp.normal_matrix.to_numpy()).max() == 0.0
    # enough pairs again: the flag clears at the next solve
    n = load(fields, P, N, conf)
    assert solve(icp, fields, n, frame).ok


def test_planar_scene_is_singular(icp, fields, frame):
    """A plane leaves three motions free: the system is singular, the step skipped, no NaN.

    The scene's tilted wall alone: its free directions are not zero columns of the system but
    rounding-level pivots, so only the relative pivot test catches them."""
    j, i = pixel_grid()
    d = np.stack([(j - CAM.cx) / CAM.fx, (i - CAM.cy) / CAM.fy, np.ones_like(j)], -1)
    V = d * (WALL_D / (d @ WALL_N))[..., None]
    maps = {"vertex": V.astype(np.float32), "normal": np.tile(WALL_N.astype(np.float32), j.shape + (1,)),
            "valid": np.full(j.shape, PIXEL_SURFEL, np.uint8), "foreground": np.ones(j.shape, np.uint8),
            "intrinsics": K.astype(np.float32)}
    frame.from_numpy(maps)
    P = V.reshape(-1, 3) - 0.01 * WALL_N
    n = load(fields, P, np.tile(WALL_N, (len(P), 1)), np.ones(len(P)))
    res = solve(icp, fields, n, frame)
    assert res.singular and not res.too_few and res.steps == 0 and res.correspondences > 10000
    assert np.array_equal(res.transform, np.eye(4)) and np.isfinite(res.residual)
    assert abs(res.residual - 0.01) <= TOL_F32                  # the 1 cm offset, measured


def test_options_and_arguments_are_validated(icp, fields, frame):
    for bad in (dict(iterations=0), dict(max_distance=0.0), dict(min_normal_dot=1.5), dict(robust="cauchy"),
                dict(robust_scale=-1.0), dict(min_correspondences=3), dict(min_confidence=float("nan"))):
        with pytest.raises(ValueError):
            RigidICPOptions(**bad).validate()
    with pytest.raises(ValueError):
        icp.solve(fields[0], fields[1], 10, frame, initial=np.diag([1.0, 1.0, -1.0, 1.0]))   # a reflection
    with pytest.raises(ValueError):
        icp.set_transform(np.ones((4, 4)))
    with pytest.raises(ValueError):
        RigidICP(lanes=1000)
    with pytest.raises(TypeError):
        icp.solve(ti.field(ti.f32, shape=10), fields[1], 10, frame)
