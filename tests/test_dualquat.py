"""Dual-quaternion math (solvers.dualquat) and the surfel warp (solvers.warp) against float64 numpy.

The twin pairs run through one generic test; the warp kernels share one set of fixed-capacity
fields (one compile each), data written into their first rows.
"""

import numpy as np
import pytest
import scipy.linalg
import taichi as ti
from scipy.spatial import cKDTree

from conftest import TOL_F32, TOL_F64
from tifusion.solvers import dualquat as dq
from tifusion.solvers import geometry
from tifusion.solvers import warp as wp

# Warp then inverse warp, metres: the round-trip bound.
TOL_ROUND_TRIP_M = 1e-5
# Rows whose node set, re-found in the live frame, differs from the reference one (4th/5th
# nearest nodes nearly tied): the swapped node carries a weight like the one it replaces, so the
# error is first order in the bend; measured 1.2e-4 m at a 0.5 m bend radius, metres.
TOL_ROUND_TRIP_SWAPPED_M = 5e-4
# Central finite differences in float64 with step 1e-6: truncation ~1e-12, rounding ~1e-10.
TOL_FD = 1e-8
FD_STEP = 1e-6

N_CAP = 6000   # surfel rows of the shared fields
M_CAP = 512    # node rows
R_NODE = 0.025


# ---------------------------------------------------------------------------- generic twin runner


def _shape(s):
    return (s,) if isinstance(s, int) else tuple(s)


def _field(shape, m):
    shape = _shape(shape)
    if len(shape) == 1:
        return ti.Vector.field(shape[0], ti.f32, shape=m)
    return ti.Matrix.field(shape[0], shape[1], ti.f32, shape=m)


def run_device(fn, inputs, out_shapes):
    """Evaluate the device function ``fn`` row by row on float32 copies of ``inputs``.

    ``inputs``: arrays (m, *shape); ``out_shapes``: one shape, or a list of shapes for a function
    returning a tuple. Returns one array, or a list of arrays.
    """
    m = inputs[0].shape[0]
    multi = isinstance(out_shapes, list)
    shapes = out_shapes if multi else [out_shapes]
    fin = [_field(x.shape[1:], m) for x in inputs]
    fout = [_field(s, m) for s in shapes]
    for f, x in zip(fin, inputs):
        f.from_numpy(np.ascontiguousarray(x, dtype=np.float32))

    @ti.kernel
    def run():
        for i in range(m):
            r = fn(*[f[i] for f in ti.static(fin)])
            if ti.static(multi):
                for j in ti.static(range(len(fout))):
                    fout[j][i] = r[j]
            else:
                fout[0][i] = r

    run()
    got = [f.to_numpy().astype(np.float64) for f in fout]
    return got if multi else got[0]


def twin_inputs(twin, rng, m):
    """Float32-rounded inputs (as float64) of a TWINS entry: its domain, or N(0, scale²), row 0 zero."""
    name, _ti_fn, _np_fn, in_shapes, _out, scale, *rest = twin
    domain = rest[0] if rest else None
    if domain is None:
        xs = [rng.normal(0.0, scale, (m,) + _shape(s)) for s in in_shapes]
        for x in xs:
            x[0] = 0.0
    else:
        xs = domain(rng, m, scale)
    assert [x.shape[1:] for x in xs] == [_shape(s) for s in in_shapes], name
    return [x.astype(np.float32).astype(np.float64) for x in xs]


@pytest.mark.parametrize("twin", dq.TWINS, ids=[t[0] for t in dq.TWINS])
def test_twin_pair(twin, rng_seed):
    name, ti_fn, np_fn, _in, out_shapes, _scale, *_ = twin
    rng = np.random.default_rng(rng_seed + sum(map(ord, name)))
    xs = twin_inputs(twin, rng, 257)
    got = run_device(ti_fn, xs, out_shapes)
    ref = np_fn(*xs)
    got, ref = (got, list(ref)) if isinstance(out_shapes, list) else ([got], [ref])
    for g, r in zip(got, ref):
        assert g.shape == r.shape
        assert np.abs(g - r).max() <= TOL_F32 * max(1.0, np.abs(r).max()), name
        assert np.abs(r).max() > 0.1  # not a vacuous comparison


# ---------------------------------------------------------------------------- rotations, DQs


def special_rotations():
    """Identity, 180° about the axes and a random axis, just short of 180°, and tiny angles (n, 3, 3)."""
    axis = np.array([0.48, -0.6, 0.64])
    vecs = [np.zeros(3), [np.pi, 0, 0], [0, np.pi, 0], [0, 0, np.pi], np.pi * axis,
            (np.pi - 1e-6) * axis, (np.pi - 1e-3) * axis[::-1], 1e-7 * axis, 1e-4 * axis, [1e-3, 0, 0]]
    return geometry.np_rodrigues(np.array(vecs, dtype=np.float64))


def test_rt_round_trip_numpy(rng_seed):
    rng = np.random.default_rng(rng_seed)
    R = np.concatenate([special_rotations(), geometry.np_rodrigues(dq.np_random_rotvec(rng, 500, np.pi))])
    t = rng.normal(0.0, 2.0, (len(R), 3))
    d = dq.np_dq_from_rt(R, t)
    R2, t2 = dq.np_dq_to_rt(d)
    assert np.abs(R2 - R).max() <= TOL_F64
    assert np.abs(t2 - t).max() <= TOL_F64 * 10   # |t| up to ~8 m
    assert np.abs(np.linalg.norm(d[:, :4], axis=1) - 1.0).max() <= TOL_F64
    assert np.abs(np.sum(d[:, :4] * d[:, 4:], axis=1)).max() <= TOL_F64
    assert (d[:, 0] >= 0.0).all()
    # The matrix → quaternion → matrix round trip alone, at 180° too.
    assert np.abs(dq.np_quat_to_matrix(dq.np_quat_from_matrix(R)) - R).max() <= TOL_F64


@ti.func
def _ti_rt_round_trip(R, t):
    return dq.ti_dq_to_rt(dq.ti_dq_from_rt(R, t))


def test_rt_round_trip_device_near_identity_and_180(rng_seed):
    rng = np.random.default_rng(rng_seed + 1)
    R = special_rotations()
    t = rng.normal(0.0, 1.0, (len(R), 3))
    R32 = R.astype(np.float32).astype(np.float64)
    R2, t2 = run_device(_ti_rt_round_trip, [R32, t], [(3, 3), (3,)])
    assert np.abs(R2 - R32).max() <= TOL_F32
    assert np.abs(t2 - t.astype(np.float32)).max() <= TOL_F32
    # The quaternion itself, up to the sign that 180° leaves open.
    q = run_device(dq.ti_quat_from_matrix, [R32], (4,))
    q_ref = dq.np_quat_from_matrix(R32)
    err = np.minimum(np.abs(q - q_ref).max(1), np.abs(q + q_ref).max(1))
    assert err.max() <= TOL_F32
    assert np.abs(np.linalg.norm(q, axis=1) - 1.0).max() <= TOL_F32


def test_quat_from_rotvec_matches_rodrigues(rng_seed):
    rng = np.random.default_rng(rng_seed + 2)
    w = np.concatenate([dq.np_random_rotvec(rng, 300, 3.1), dq.np_random_rotvec(rng, 50, 1e-3), np.zeros((1, 3))])
    R = dq.np_quat_to_matrix(dq.np_quat_from_rotvec(w))
    assert np.abs(R - geometry.np_rodrigues(w)).max() <= TOL_F64


def test_product_is_composition_of_rigid_transforms(rng_seed):
    rng = np.random.default_rng(rng_seed + 3)
    a = dq.np_random_unit_dq(rng, 400, np.pi, 1.0)
    b = dq.np_random_unit_dq(rng, 400, np.pi, 1.0)
    Ma, Mb = dq.np_dq_to_matrix(a), dq.np_dq_to_matrix(b)
    assert np.abs(dq.np_dq_to_matrix(dq.np_dq_mul(a, b)) - Ma @ Mb).max() <= TOL_F64
    assert np.abs(dq.np_dq_to_matrix(dq.np_dq_conj(a)) - np.linalg.inv(Ma)).max() <= TOL_F64
    assert np.abs(dq.np_dq_inverse(a) - dq.np_dq_conj(a)).max() <= TOL_F64
    # Points: (a b) x = a (b x).
    x = rng.normal(0.0, 1.0, (400, 3))
    ab_x = dq.np_dq_transform_point(dq.np_dq_mul(a, b), x)
    assert np.abs(ab_x - dq.np_dq_transform_point(a, dq.np_dq_transform_point(b, x))).max() <= TOL_F64
    # A non-unit DQ times its inverse is the identity; normalising it keeps its transform.
    s = a * rng.uniform(0.3, 3.0, (400, 1))
    ident = np.zeros(8)
    ident[0] = 1.0
    assert np.abs(dq.np_dq_mul(s, dq.np_dq_inverse(s)) - ident).max() <= TOL_F64
    assert np.abs(dq.np_dq_normalize(s) - a).max() <= TOL_F64


def _twist_matrix(xi):
    M = np.zeros((4, 4))
    M[:3, :3] = geometry.np_skew(xi[:3])
    M[:3, 3] = xi[3:]
    return M


def test_twist_is_the_se3_exponential(rng_seed):
    rng = np.random.default_rng(rng_seed + 4)
    xi = np.concatenate([rng.normal(0.0, 1.0, (60, 6)), rng.normal(0.0, 1e-3, (10, 6)), np.zeros((1, 6))])
    got = dq.np_dq_to_matrix(dq.np_dq_from_twist(xi))
    ref = np.stack([scipy.linalg.expm(_twist_matrix(x)) for x in xi])
    assert np.abs(got - ref).max() <= TOL_F64 * 100   # expm's own accuracy ~1e-13 on |ξ| ~ 4
    # A one-parameter subgroup: exp(ξ) = exp(ξ/2)².
    half = dq.np_dq_from_twist(xi / 2)
    assert np.abs(dq.np_dq_to_matrix(dq.np_dq_mul(half, half)) - got).max() <= TOL_F64


def test_twist_first_order_jacobian(rng_seed):
    rng = np.random.default_rng(rng_seed + 5)
    y = rng.normal(0.0, 1.0, (50, 3)) + np.array([0.0, 0.0, 1.5])
    J = dq.np_twist_point_jacobian(y)
    fd = np.zeros((50, 3, 6))
    for c in range(6):
        e = np.zeros(6)
        e[c] = FD_STEP
        plus = dq.np_dq_transform_point(dq.np_dq_from_twist(np.broadcast_to(e, (50, 6))), y)
        minus = dq.np_dq_transform_point(dq.np_dq_from_twist(np.broadcast_to(-e, (50, 6))), y)
        fd[:, :, c] = (plus - minus) / (2 * FD_STEP)
    assert np.abs(fd - J).max() <= TOL_FD
    # The left update of a transformed point: d/dξ (exp(ξ) T x) = [−[T x]× | I].
    T = dq.np_random_unit_dq(rng, 50, 2.0, 0.5)
    x = rng.normal(0.0, 1.0, (50, 3))
    for c in range(6):
        e = np.zeros(6)
        e[c] = FD_STEP
        up = dq.np_dq_mul(dq.np_dq_from_twist(np.broadcast_to(e, (50, 6))), T)
        down = dq.np_dq_mul(dq.np_dq_from_twist(np.broadcast_to(-e, (50, 6))), T)
        col = (dq.np_dq_transform_point(up, x) - dq.np_dq_transform_point(down, x)) / (2 * FD_STEP)
        jac = dq.np_twist_point_jacobian(dq.np_dq_transform_point(T, x))[:, :, c]
        assert np.abs(col - jac).max() <= TOL_FD


@ti.func
def _ti_twist_apply(xi, y):
    return dq.ti_dq_transform_point(dq.ti_dq_from_twist(xi), y)


def test_small_twist_on_device_is_first_order(rng_seed):
    rng = np.random.default_rng(rng_seed + 6)
    xi = rng.normal(0.0, 1e-3, (200, 6))
    xi[0] = 0.0
    y = rng.normal(0.0, 0.5, (200, 3)) + np.array([0.0, 0.0, 1.5])
    got = run_device(_ti_twist_apply, [xi, y], (3,))
    lin = y + np.einsum("nij,nj->ni", dq.np_twist_point_jacobian(y), xi)
    # exp(ξ) y − (y + J ξ) = ½ ([ω]×² y + [ω]× v) + O(|ξ|³) ≤ ½ |ξ|² (|y| + 1), plus float32 rounding.
    bound = 0.5 * np.sum(xi * xi, 1) * (np.linalg.norm(y, axis=1) + 1.0) * 1.01 + TOL_F32 * 0.1
    err = np.linalg.norm(got - lin, axis=1)
    assert (err <= bound).all()
    assert np.abs(got[0] - y[0]).max() <= TOL_F32 * 0.1   # the zero twist is the identity
    assert np.linalg.norm(got - y, axis=1).max() > 1e-3   # the motion is not below the bound


# ---------------------------------------------------------------------------- warp fixtures and data


@pytest.fixture(scope="module")
def rig():
    """Shared surfel/node fields (SoA vec3 / ivec4 / vec4 / 8-vectors), one compile per kernel."""
    def v(n, c, dt=ti.f32):
        return ti.Vector.field(c, dt, shape=n, layout=ti.Layout.SOA)

    return dict(ref_pos=v(N_CAP, 3), ref_nrm=v(N_CAP, 3), idx=v(N_CAP, 4, ti.i32), w=v(N_CAP, 4),
                live_pos=v(N_CAP, 3), live_nrm=v(N_CAP, 3), back_pos=v(N_CAP, 3), back_nrm=v(N_CAP, 3),
                node_pos=v(M_CAP, 3), node_dq=ti.Vector.field(8, ti.f32, shape=M_CAP),
                node_live=v(M_CAP, 3))


def put(field, arr, fill=0):
    """Write arr into the first rows of field; the other rows get ``fill``."""
    full = np.full(field.to_numpy().shape, fill, dtype=field.to_numpy().dtype)
    full[: len(arr)] = arr
    field.from_numpy(full)


def get(field, n):
    return field.to_numpy()[:n].astype(np.float64)


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@pytest.fixture(scope="module")
def random_graph(rng_seed):
    """~200 nodes in a 0.5 m box at 1.5 m depth with random rigid motions (≤ 0.5 rad, ≤ 5 cm
    about a common motion), random antipodal signs; 5000 surfels with their 4 nearest nodes
    (8 % of slots padded) and random weights."""
    rng = np.random.default_rng(rng_seed + 10)
    m, n = 200, 5000
    g = rng.uniform(-0.25, 0.25, (m, 3)) + np.array([0.0, 0.0, 1.5])
    base = dq.np_random_unit_dq(rng, 1, 0.4, 0.1)
    local = dq.np_random_unit_dq(rng, m, 0.5, 0.03)
    # Each node moves about itself: rotate about g_k, then the common motion.
    about = dq.np_dq_mul(dq.np_dq_from_qt(np.array([1.0, 0, 0, 0]), g),
                         dq.np_dq_mul(local, dq.np_dq_from_qt(np.array([1.0, 0, 0, 0]), -g)))
    node_dq = dq.np_dq_mul(base, about)
    node_dq *= np.where(rng.uniform(size=(m, 1)) < 0.5, -1.0, 1.0)
    v = rng.uniform(-0.25, 0.25, (n, 3)) + np.array([0.0, 0.0, 1.5])
    nrm = unit(rng.normal(size=(n, 3)))
    idx = cKDTree(g).query(v, 4)[1].astype(np.int32)
    pad = rng.uniform(size=(n, 4)) < 0.08
    pad[:, 0] = False
    idx[pad] = -1
    w = rng.uniform(0.05, 1.0, (n, 4))
    w[pad] = 0.0
    w /= w.sum(1, keepdims=True)
    f32 = np.float32
    return dict(g=g.astype(f32), node_dq=node_dq.astype(f32), v=v.astype(f32), n=nrm.astype(f32),
                idx=idx, w=w.astype(f32))


def load(rig, data):
    put(rig["ref_pos"], data["v"])
    put(rig["ref_nrm"], data["n"])
    put(rig["idx"], data["idx"], fill=-1)
    put(rig["w"], data["w"])
    put(rig["node_pos"], data["g"])
    ident = np.zeros((M_CAP, 8), np.float32)
    ident[:, 0] = 1.0
    ident[: len(data["node_dq"])] = data["node_dq"]
    rig["node_dq"].from_numpy(ident)


def warp_rig(rig, n, start=0):
    wp.warp_surfels(rig["ref_pos"], rig["ref_nrm"], rig["idx"], rig["w"], rig["node_dq"],
                    rig["live_pos"], rig["live_nrm"], start=start, count=n - start)


def f64(data, *keys):
    """The named arrays, float ones as float64 (indices stay integers)."""
    return [data[k] if data[k].dtype.kind == "i" else data[k].astype(np.float64) for k in keys]


# ---------------------------------------------------------------------------- warp tests


def test_warp_matches_numpy(rig, random_graph):
    d = random_graph
    n = len(d["v"])
    load(rig, d)
    warp_rig(rig, n)
    ref_p, ref_n = wp.np_warp_surfels(*f64(d, "v", "n", "idx", "w", "node_dq"))
    got_p, got_n = get(rig["live_pos"], n), get(rig["live_nrm"], n)
    assert np.abs(got_p - ref_p).max() <= TOL_F32 * max(1.0, np.abs(ref_p).max())
    assert np.abs(got_n - ref_n).max() <= TOL_F32
    assert np.abs(np.linalg.norm(got_n, axis=1) - 1.0).max() <= TOL_F32   # normals stay unit
    assert np.linalg.norm(ref_p - d["v"], axis=1).min() > 1e-3            # every surfel moved


def test_blend_of_one_node_is_that_node(rig, random_graph):
    d = dict(random_graph)
    n = len(d["v"])
    w = np.zeros_like(d["w"])
    w[:, 0] = 1.0
    d["w"] = w
    load(rig, d)
    warp_rig(rig, n)
    ref = dq.np_dq_transform_point(d["node_dq"][d["idx"][:, 0]].astype(np.float64), d["v"].astype(np.float64))
    assert np.abs(get(rig["live_pos"], n) - ref).max() <= TOL_F32 * max(1.0, np.abs(ref).max())


def test_identity_nodes_leave_surfels_unchanged(rig, random_graph):
    d = dict(random_graph)
    n = len(d["v"])
    ident = np.zeros_like(d["node_dq"])
    ident[:, 0] = 1.0
    d["node_dq"] = ident
    load(rig, d)
    warp_rig(rig, n)
    # Σ w_k = 1 in float32 up to an ulp or two, so the blend is the identity to ~1e-7 relative.
    assert np.abs(get(rig["live_pos"], n) - d["v"]).max() <= TOL_F32 * 0.1
    assert np.abs(get(rig["live_nrm"], n) - d["n"]).max() <= TOL_F32 * 0.1


def test_antipodal_nodes_blend_alike(rig, random_graph):
    d = dict(random_graph)
    n = len(d["v"])
    load(rig, d)
    warp_rig(rig, n)
    before_p, before_n = get(rig["live_pos"], n), get(rig["live_nrm"], n)
    rng = np.random.default_rng(7)
    flipped = d["node_dq"] * np.where(rng.uniform(size=(len(d["g"]), 1)) < 0.5, -1.0, 1.0).astype(np.float32)
    d["node_dq"] = flipped
    load(rig, d)
    warp_rig(rig, n)
    assert np.abs(get(rig["live_pos"], n) - before_p).max() <= TOL_F32 * max(1.0, np.abs(before_p).max())
    assert np.abs(get(rig["live_nrm"], n) - before_n).max() <= TOL_F32
    # Without the sign fix the same data would blend wrongly: the fix is what this test checks.
    dqs, w = wp._np_gather(flipped.astype(np.float64), d["idx"], d["w"].astype(np.float64))
    naive = dq.np_dq_normalize(np.sum(w[..., None] * dqs, axis=1))
    naive_p = dq.np_dq_transform_point(naive, d["v"].astype(np.float64))
    assert np.linalg.norm(naive_p - before_p, axis=1).max() > 0.01


def test_node_weights_match_numpy(rig, random_graph):
    d = dict(random_graph)
    n = len(d["v"])
    rng = np.random.default_rng(8)
    # A tenth of the surfels pushed 0.5–0.8 m away: exp(−d²/2r²) underflows float32 there.
    far = rng.uniform(size=n) < 0.1
    d["v"] = d["v"] + (far[:, None] * unit(rng.normal(size=(n, 3))) * rng.uniform(0.5, 0.8, (n, 1))).astype(np.float32)
    load(rig, d)
    valid = d["idx"] >= 0
    for r in (R_NODE, 0.04):   # a runtime value: both radii run the one compiled kernel
        wp.surfel_node_weights(rig["ref_pos"], rig["idx"], rig["node_pos"], rig["w"], count=n,
                               options=wp.WarpOptions(node_radius=r))
        got = get(rig["w"], n)
        # Independent float64 reference: the direct formula, normalised.
        gk = d["g"].astype(np.float64)[np.where(valid, d["idx"], 0)]
        d2 = np.sum((d["v"].astype(np.float64)[:, None] - gk) ** 2, axis=-1)
        raw = np.where(valid, np.exp(-d2 / (2 * r * r)), 0.0)
        ref = raw / raw.sum(1, keepdims=True)
        assert np.abs(got - ref).max() <= TOL_F32
        assert (got[~valid] == 0.0).all()
        assert np.abs(got.sum(1) - 1.0).max() <= TOL_F32
        assert np.abs(got - wp.np_surfel_node_weights(d["v"], d["idx"], d["g"], r)).max() <= TOL_F32
    raw_f32 = np.exp(-d2[far].min(1) / (2 * R_NODE ** 2)).astype(np.float32)
    assert (raw_f32 == 0.0).mean() > 0.5   # the direct formula would have divided 0 by 0
    with pytest.raises(ValueError):
        wp.surfel_node_weights(rig["ref_pos"], rig["idx"], rig["node_pos"], rig["w"],
                               options=wp.WarpOptions(node_radius=0.0))


def test_warp_nodes_matches_numpy(rig, random_graph):
    d = random_graph
    m = len(d["g"])
    load(rig, d)
    wp.warp_nodes(rig["node_pos"], rig["node_dq"], rig["node_live"], count=m)
    ref = wp.np_warp_nodes(*f64(d, "g", "node_dq"))
    assert np.abs(get(rig["node_live"], m) - ref).max() <= TOL_F32 * max(1.0, np.abs(ref).max())
    assert np.linalg.norm(ref - d["g"], axis=1).min() > 1e-3


def test_counted_warps_match_numpy_and_stop_at_the_counts(rig, random_graph):
    """``warp_counted`` / ``warp_nodes_counted`` (counts in 0-D fields, read on the device):
    the rows below the counts match the numpy warp, the rows at or above them are untouched."""
    d = random_graph
    n, m = len(d["v"]), len(d["g"])
    ns, nm = n - 7, m - 3
    load(rig, d)
    sentinel = np.full((rig["live_pos"].shape[0], rig["live_pos"].n), 7.0, np.float32)
    rig["live_pos"].from_numpy(sentinel)
    node_sentinel = np.full((rig["node_live"].shape[0], rig["node_live"].n), 7.0, np.float32)
    rig["node_live"].from_numpy(node_sentinel)
    sc, nc = ti.field(ti.i32, shape=()), ti.field(ti.i32, shape=())
    sc[None], nc[None] = ns, nm
    wp.warp_counted(rig["ref_pos"], rig["ref_nrm"], rig["idx"], rig["w"], rig["node_dq"], rig["live_pos"],
                    rig["live_nrm"], sc, rig["node_pos"], rig["node_live"], nc)
    ref_p, ref_n = wp.np_warp_surfels(*f64(d, "v", "n", "idx", "w", "node_dq"))
    ref_g = wp.np_warp_nodes(*f64(d, "g", "node_dq"))
    got = get(rig["live_pos"], n)
    assert np.abs(got[:ns] - ref_p[:ns]).max() <= TOL_F32 * max(1.0, np.abs(ref_p).max())
    assert np.abs(get(rig["live_nrm"], ns) - ref_n[:ns]).max() <= TOL_F32
    assert np.all(got[ns:] == 7.0)
    live_g = get(rig["node_live"], m)
    assert np.abs(live_g[:nm] - ref_g[:nm]).max() <= TOL_F32 * max(1.0, np.abs(ref_g).max())
    assert np.all(live_g[nm:] == 7.0)
    rig["node_live"].from_numpy(node_sentinel)
    wp.warp_nodes_counted(rig["node_pos"], rig["node_dq"], rig["node_live"], nc)
    live_g2 = get(rig["node_live"], m)
    # the same formula in another kernel: bitwise equal on the CPU; on CUDA the two kernels may
    # contract multiply-adds differently (1 ulp, seen on an H100)
    np.testing.assert_allclose(live_g2[:nm], live_g[:nm], rtol=4e-7, atol=1e-7)
    assert np.all(live_g2[nm:] == 7.0)


def test_warp_then_inverse_same_weights(rig, random_graph):
    """With the forward warp's own slots and weights the inverse is exact up to float32 rounding:
    every surfel returns within TOL_ROUND_TRIP_M, every normal within TOL_F32."""
    d = random_graph
    n = len(d["v"])
    load(rig, d)
    warp_rig(rig, n)
    wp.inverse_warp(rig["live_pos"], rig["live_nrm"], rig["idx"], rig["w"], rig["node_dq"],
                    rig["back_pos"], rig["back_nrm"], count=n)
    back_p, back_n = get(rig["back_pos"], n), get(rig["back_nrm"], n)
    assert np.linalg.norm(back_p - d["v"], axis=1).max() <= TOL_ROUND_TRIP_M
    assert np.abs(back_n - d["n"]).max() <= TOL_F32
    ref_p, ref_n = wp.np_inverse_warp(get(rig["live_pos"], n), get(rig["live_nrm"], n), *f64(d, "idx", "w", "node_dq"))
    assert np.abs(back_p - ref_p).max() <= TOL_F32 * max(1.0, np.abs(ref_p).max())


@pytest.fixture(scope="module")
def bent_sheet(rng_seed):
    """A smooth deformation: a 0.4 m sheet at 1.5 m depth, nodes on a jittered 2 cm grid, bent
    isometrically onto a cylinder of radius 0.5 m (node k: rotation of its tangent plane, and the
    translation that puts g_k on the arc), then moved by a common rigid motion. 5000 surfels
    within ~3 mm of the sheet, normals near −z."""
    rng = np.random.default_rng(rng_seed + 20)
    rho = 0.5
    grid = np.stack(np.meshgrid(np.arange(-0.2, 0.2001, 0.02), np.arange(-0.2, 0.2001, 0.02), indexing="ij"), -1)
    g2 = grid.reshape(-1, 2) + rng.uniform(-0.003, 0.003, (grid.size // 2, 2))
    g = np.concatenate([g2, np.full((len(g2), 1), 1.5)], 1)
    theta = g[:, 0] / rho
    R = geometry.np_rodrigues(np.stack([0 * theta, theta, 0 * theta], 1))
    arc = np.stack([rho * np.sin(theta), g[:, 1], 1.5 - rho + rho * np.cos(theta)], 1)
    bend = dq.np_dq_from_rt(R, arc - np.einsum("nij,nj->ni", R, g))
    common = dq.np_dq_from_rt(geometry.np_rodrigues(np.array([0.2, -0.3, 0.1])), np.array([0.05, -0.02, 0.1]))
    node_dq = dq.np_dq_mul(common[None], bend)
    v = np.concatenate([rng.uniform(-0.18, 0.18, (5000, 2)), 1.5 + rng.normal(0.0, 0.003, (5000, 1))], 1)
    nrm = unit(np.array([0.0, 0.0, -1.0]) + rng.normal(0.0, 0.1, (5000, 3)))
    idx = cKDTree(g).query(v, 4)[1].astype(np.int32)
    f32 = np.float32
    return dict(g=g.astype(f32), node_dq=node_dq.astype(f32), v=v.astype(f32), n=nrm.astype(f32), idx=idx,
                w=np.zeros((5000, 4), f32))


def test_warp_then_inverse_live_frame_weights(rig, bent_sheet):
    """Inverse warp as for appended surfels: live nodes, live-frame weights, inverse of the blend.

    Bounds, on the isometric 0.5 m bend: (a) with the reference slots and live-frame weights every
    surfel returns within TOL_ROUND_TRIP_M (the weight change is second order in the bend:
    measured 7e-7 m in float64); (b) with the nodes re-found among the live nodes, rows whose node
    set is unchanged obey the same bound, the few others (4th/5th node nearly tied, ≤ 2 %) stay
    within TOL_ROUND_TRIP_SWAPPED_M.
    """
    d = dict(bent_sheet)
    n, m = len(d["v"]), len(d["g"])
    load(rig, d)
    wp.surfel_node_weights(rig["ref_pos"], rig["idx"], rig["node_pos"], rig["w"], count=n)
    warp_rig(rig, n)
    wp.warp_nodes(rig["node_pos"], rig["node_dq"], rig["node_live"], count=m)
    live_p, live_n, g_live = get(rig["live_pos"], n), get(rig["live_nrm"], n), get(rig["node_live"], m)

    def inverse(idx):
        put(rig["idx"], idx, fill=-1)
        wp.inverse_warp_live_weights(rig["live_pos"], rig["live_nrm"], rig["idx"], rig["node_live"],
                                     rig["node_dq"], rig["back_pos"], rig["back_nrm"], count=n)
        got_p, got_n = get(rig["back_pos"], n), get(rig["back_nrm"], n)
        w_live = wp.np_surfel_node_weights(live_p, idx, g_live)
        ref_p, ref_n = wp.np_inverse_warp(live_p, live_n, idx, w_live, d["node_dq"].astype(np.float64))
        assert np.abs(got_p - ref_p).max() <= TOL_F32 * max(1.0, np.abs(ref_p).max())
        assert np.abs(got_n - ref_n).max() <= TOL_F32
        return np.linalg.norm(got_p - d["v"], axis=1), np.abs(got_n - d["n"]).max()

    # (a) the reference slots
    err, err_n = inverse(d["idx"])
    assert err.max() <= TOL_ROUND_TRIP_M
    assert err_n <= TOL_F32
    # (b) the 4 nearest live nodes
    idx_live = cKDTree(g_live).query(live_p, 4)[1].astype(np.int32)
    same = np.sort(idx_live, 1) == np.sort(d["idx"], 1)
    same = same.all(1)
    err, _ = inverse(idx_live)
    assert err[same].max() <= TOL_ROUND_TRIP_M
    assert err.max() <= TOL_ROUND_TRIP_SWAPPED_M
    assert 0.0 < (~same).mean() <= 0.02
    assert np.linalg.norm(live_p - d["v"], axis=1).min() > 0.05   # a real deformation


def test_rows_outside_the_range_are_untouched(rig, random_graph):
    d = random_graph
    n = len(d["v"])
    load(rig, d)
    sentinel = np.full((N_CAP, 3), 7.0, np.float32)
    rig["live_pos"].from_numpy(sentinel)
    rig["live_nrm"].from_numpy(sentinel)
    start, count = 1000, 300
    wp.warp_surfels(rig["ref_pos"], rig["ref_nrm"], rig["idx"], rig["w"], rig["node_dq"],
                    rig["live_pos"], rig["live_nrm"], start=start, count=count)
    got = rig["live_pos"].to_numpy()
    rows = slice(start, start + count)
    ref_p, _ = wp.np_warp_surfels(*f64(d, "v", "n", "idx", "w", "node_dq"))
    assert np.abs(got[rows] - ref_p[rows]).max() <= TOL_F32 * max(1.0, np.abs(ref_p).max())
    outside = np.ones(N_CAP, bool)
    outside[rows] = False
    assert (got[outside] == 7.0).all() and (rig["live_nrm"].to_numpy()[outside] == 7.0).all()
    with pytest.raises(ValueError):
        wp.warp_surfels(rig["ref_pos"], rig["ref_nrm"], rig["idx"], rig["w"], rig["node_dq"],
                        rig["live_pos"], rig["live_nrm"], start=N_CAP - 10, count=11)


def test_four_float_records(random_graph):
    """Position + confidence and normal + radius records: xyz warp, the 4th float travels along."""
    d = random_graph
    n = 1000
    rng = np.random.default_rng(9)
    conf = rng.uniform(1, 50, n).astype(np.float32)
    rad = rng.uniform(0.001, 0.004, n).astype(np.float32)
    ref_pos = ti.Vector.field(4, ti.f32, shape=n, layout=ti.Layout.SOA)
    ref_nrm = ti.Vector.field(4, ti.f32, shape=n, layout=ti.Layout.SOA)
    live_pos = ti.Vector.field(4, ti.f32, shape=n, layout=ti.Layout.SOA)
    live_nrm = ti.Vector.field(3, ti.f32, shape=n, layout=ti.Layout.SOA)
    idx = ti.Vector.field(4, ti.i32, shape=n)
    w = ti.Vector.field(4, ti.f32, shape=n)
    node_dq = ti.Vector.field(8, ti.f32, shape=len(d["g"]))
    ref_pos.from_numpy(np.concatenate([d["v"][:n], conf[:, None]], 1))
    ref_nrm.from_numpy(np.concatenate([d["n"][:n], rad[:, None]], 1))
    idx.from_numpy(d["idx"][:n])
    w.from_numpy(d["w"][:n])
    node_dq.from_numpy(d["node_dq"])
    wp.warp_surfels(ref_pos, ref_nrm, idx, w, node_dq, live_pos, live_nrm)
    ref_p, ref_n = wp.np_warp_surfels(d["v"][:n], d["n"][:n], d["idx"][:n], d["w"][:n], d["node_dq"])
    got = live_pos.to_numpy()
    assert np.abs(got[:, :3] - ref_p).max() <= TOL_F32 * max(1.0, np.abs(ref_p).max())
    assert (got[:, 3] == conf).all()
    assert np.abs(live_nrm.to_numpy() - ref_n).max() <= TOL_F32
