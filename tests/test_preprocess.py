"""Per-frame preprocessing (crop, clip, bilateral, vertex/normal/radius maps, foreground) and the
Frame container, against independent float64 numpy references; OpenCV as a second bilateral
reference.

Two frames (64×48 and 160×120) are built once for the module, so each kernel compiles once per
frame; every scene is uploaded into one of them.
"""

import math
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import taichi as ti
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from conftest import TOL_F32
from tifusion.fields.frame import PIXEL_EMPTY, PIXEL_SURFEL, PIXEL_VERTEX, Frame
from tifusion.solvers import preprocess as pp
from tifusion.solvers.preprocess import PreprocessOptions, preprocess

# Normals: float32 kernel against the float64 PCA of the same vertex map, radians (the f32
# rounding of 1.5 m coordinates over a 2–5 cm window is ~1e-6 rad; the eigen solver adds less).
TOL_NORMAL_RAD = 2e-5
# Normals of an exact plane (no filter), radians: the same float32 budget.
TOL_PLANE_RAD = 2e-5
# PCA over a 7×7 window of a sphere of radius 0.35 m at 0.85–1.2 m against its analytic normal:
# the perspective window is not symmetric on the sphere, so the fit's normal is that of a point
# a little off the centre pixel (measured: median 0.3°, worst 1.6° where the window lies wholly
# on the sphere).
TOL_SPHERE_MEDIAN_DEG = 0.6
TOL_SPHERE_MAX_DEG = 2.5
# cv2.bilateralFilter against the numpy reference with OpenCV's circular window, relative to depth:
# OpenCV interpolates its range weight from a 4096-bin table over the image's value range.
TOL_CV_LUT_REL = 2e-5

SIZES = {"small": (48, 64), "large": (120, 160)}
# Intrinsics per size: fx ≠ fy and an off-centre principal point, so a swapped axis shows.
CAMERAS = {"small": SimpleNamespace(width=64, height=48, fx=60.0, fy=57.0, cx=31.3, cy=24.2),
           "large": SimpleNamespace(width=160, height=120, fx=150.0, fy=146.0, cx=79.3, cy=60.2)}


# ---------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def frames():
    """One Frame per size, built once (each compiles its kernels once)."""
    return {name: Frame(h, w, CAMERAS[name]) for name, (h, w) in SIZES.items()}


@pytest.fixture(params=list(SIZES))
def size(request):
    return request.param


def run(frame, depth, options=None, color=None, mask=None):
    """Upload, preprocess, read back."""
    frame.upload(depth, color, mask)
    preprocess(frame, options)
    return frame.to_numpy()


# ---------------------------------------------------------------------------- scenes


def rays(cam):
    """(H, W) ray slopes ((u − cx)/fx, (v − cy)/fy) of every pixel centre."""
    u, v = np.meshgrid(np.arange(cam.width, dtype=np.float64), np.arange(cam.height, dtype=np.float64))
    return (u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy


def plane_depth(cam, normal, offset):
    """Depth of the plane n·x = offset (metres), n normalised; returns (depth f32, n)."""
    n = np.asarray(normal, np.float64)
    n = n / np.linalg.norm(n)
    rx, ry = rays(cam)
    return (offset / (n[0] * rx + n[1] * ry + n[2])).astype(np.float32), n


def sphere_depth(cam, centre, radius):
    """Depth of the near side of a sphere, 0 off it."""
    rx, ry = rays(cam)
    d = np.stack([rx, ry, np.ones_like(rx)], -1)
    c = np.asarray(centre, np.float64)
    a = (d * d).sum(-1)
    b = -2.0 * d @ c
    disc = b * b - 4.0 * a * (c @ c - radius * radius)
    t = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a), 0.0)
    return t.astype(np.float32)


def noisy_scene(cam, rng):
    """A tilted wall, a sphere in front of it, noise, holes, out-of-range patches."""
    z, _ = plane_depth(cam, [0.15, -0.1, -1.0], -2.2)
    s = sphere_depth(cam, [0.05, 0.0, 1.3], 0.35)
    z = np.where(s > 0, s, z)
    z = z + rng.normal(0.0, 0.004, z.shape).astype(np.float32)
    h, w = z.shape
    z[rng.random(z.shape) < 0.05] = 0.0                     # dropouts
    z[h // 3: h // 3 + 4, w // 2: w // 2 + 5] = 0.0         # a hole
    z[: h // 6, : w // 5] = 5.0                             # beyond depth_far
    z[-h // 6:, -w // 5:] = 0.3                             # nearer than depth_near
    return z.astype(np.float32)


# ---------------------------------------------------------------------------- numpy references


def ref_input(raw, border, near, far):
    """Cropped and clipped input depth, float64 (thresholds compared in float32 like the kernel)."""
    z = raw.astype(np.float64)
    ok = np.isfinite(z) & (z > 0) & (z >= np.float32(near)) & (z <= np.float32(far))
    h, w = z.shape
    band = np.zeros_like(ok)
    band[border: h - border, border: w - border] = True
    return np.where(ok & band, z, 0.0)


def ref_bilateral(z, radius, sigma_s, sigma_r, circular=False):
    """Bilateral filter of z (float64, 0 = invalid) over a square (or OpenCV's circular) window:
    invalid neighbours and those off the image are excluded, an invalid centre stays 0."""
    h, w = z.shape
    pad = np.zeros((h + 2 * radius, w + 2 * radius))
    pad[radius: radius + h, radius: radius + w] = z
    sw = np.zeros_like(z)
    sz = np.zeros_like(z)
    for di in range(-radius, radius + 1):
        for dj in range(-radius, radius + 1):
            if circular and di * di + dj * dj > radius * radius:
                continue
            q = pad[radius + di: radius + di + h, radius + dj: radius + dj + w]
            arg = -(di * di + dj * dj) / (2 * sigma_s ** 2) - (q - z) ** 2 / (2 * sigma_r ** 2)
            wt = np.where(q > 0, np.exp(arg), 0.0)
            sw += wt
            sz += wt * q
    return np.where(z > 0, sz / np.where(sw > 0, sw, 1.0), 0.0)


def ref_vertex(depth, cam):
    rx, ry = rays(cam)
    z = depth.astype(np.float64)
    return np.stack([rx * z, ry * z, z], -1)


def ref_normals(depth32, vertex32, radius, min_count, jump):
    """PCA normals over the window, float64 on the kernel's own float32 depth and vertex maps.
    The same-surface test is done in float32, as in the kernel, so both select the same pixels."""
    h, w = depth32.shape
    r = radius
    zp = np.zeros((h + 2 * r, w + 2 * r), np.float32)
    zp[r: r + h, r: r + w] = depth32
    vp = np.zeros((h + 2 * r, w + 2 * r, 3))
    vp[r: r + h, r: r + w] = vertex32
    vc = vertex32.astype(np.float64)
    cnt = np.zeros((h, w), np.int64)
    s1 = np.zeros((h, w, 3))
    s2 = np.zeros((h, w, 3, 3))
    for di in range(-r, r + 1):
        for dj in range(-r, r + 1):
            zq = zp[r + di: r + di + h, r + dj: r + dj + w]
            ok = (zq > 0) & (np.abs(zq - depth32) <= np.float32(jump))
            d = np.where(ok[..., None], vp[r + di: r + di + h, r + dj: r + dj + w] - vc, 0.0)
            cnt += ok
            s1 += d
            s2 += d[..., :, None] * d[..., None, :]
    has = (depth32 > 0) & (cnt >= min_count)
    n_safe = np.maximum(cnt, 1)[..., None]
    m = s1 / n_safe
    cov = s2 / n_safe[..., None] - m[..., :, None] * m[..., None, :]
    _, vecs = np.linalg.eigh(np.where(has[..., None, None], cov, np.eye(3)))
    n = vecs[..., :, 0]
    n = np.where(((n * vc).sum(-1) > 0)[..., None], -n, n)
    return np.where(has[..., None], n, 0.0), has


def ref_components(depth, cand, jump):
    """Labels of the 4-connected components of ``cand`` (links where |Δz| ≤ jump, in float32)."""
    h, w = cand.shape
    idx = np.arange(h * w).reshape(h, w)
    rows, cols = [], []
    for a, b, za, zb, ca, cb in ((idx[:, :-1], idx[:, 1:], depth[:, :-1], depth[:, 1:], cand[:, :-1], cand[:, 1:]),
                                 (idx[:-1], idx[1:], depth[:-1], depth[1:], cand[:-1], cand[1:])):
        ok = ca & cb & (np.abs(zb - za) <= np.float32(jump))
        rows.append(a[ok])
        cols.append(b[ok])
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    g = coo_matrix((np.ones(rows.size), (rows, cols)), shape=(h * w, h * w))
    _, lab = connected_components(g, directed=False)
    return np.where(cand.ravel(), lab, -1).reshape(h, w)


def ref_largest(depth, cand, jump):
    """The largest component (ties: the one with the smallest pixel index)."""
    lab = ref_components(depth, cand, jump)
    if not cand.any():
        return np.zeros_like(cand)
    ids, first, counts = np.unique(lab[cand], return_index=True, return_counts=True)
    flat_first = np.flatnonzero(cand.ravel())[first]
    best = max(zip(counts, -flat_first, ids))[2]
    return lab == best


def angles(a, b):
    """Angle between unit vectors, radians, stable near 0 (atan2 of |a×b| and a·b)."""
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), (a * b).sum(-1))


# ---------------------------------------------------------------------------- twins


def _twin_inputs(name, rng, m):
    if name == "clip_depth":
        z = rng.uniform(-1.0, 6.0, m)
        z[:8] = [np.nan, np.inf, -np.inf, 0.0, -0.0, 1e-30, 0.4, 4.0]
        return [z, np.full(m, 0.4), np.full(m, 4.0)]
    if name == "backproject":
        k = np.stack([rng.uniform(300, 700, m), rng.uniform(300, 700, m),
                      rng.uniform(250, 390, m), rng.uniform(180, 300, m)], 1)
        return [rng.uniform(0, 640, m), rng.uniform(0, 480, m), rng.uniform(0.3, 5.0, m), k]
    if name == "surfel_radius":
        return [rng.uniform(0.3, 5.0, m), rng.uniform(-1, 1, m), 1.0 / rng.uniform(300, 700, m),
                rng.uniform(0.5, 2.0, m), rng.uniform(0.1, 0.9, m)]
    if name == "smallest_eigenvector_sym3":
        # covariances of noisy 7×7 grids on random planes, spacings 0.5–20 mm with an aspect
        # ratio up to 3 (eigenvalue gap ≥ 0.1: the float32 error grows like 1/gap², see
        # EIG_MIN_GAP)
        c = np.zeros((m, 6))
        g = np.stack(np.meshgrid(np.arange(-3, 4), np.arange(-3, 4)), -1).reshape(-1, 2).astype(np.float64)
        for t in range(m):
            n = rng.normal(size=3)
            n /= np.linalg.norm(n)
            t1 = np.cross(n, rng.normal(size=3))
            t1 /= np.linalg.norm(t1)
            t2 = np.cross(n, t1)
            step = rng.uniform(5e-4, 2e-2) * np.array([1.0, rng.uniform(1.0, 3.0)])
            p = g[:, :1] * step[0] * t1 + g[:, 1:] * step[1] * t2 + rng.normal(0, 0.02 * step.min(), (49, 3))
            cv = np.cov(p.T, bias=True)
            c[t] = cv[0, 0], cv[0, 1], cv[0, 2], cv[1, 1], cv[1, 2], cv[2, 2]
        c[0] = 0.0                                   # no spread: no normal
        c[1] = [1, 0, 0, 1, 0, 1]                    # isotropic: no normal
        c[2] = [1, 1, 1, 1, 1, 1]                    # a line (rank 1): no normal
        return [c]
    raise KeyError(name)


@pytest.mark.parametrize("twin", pp.TWINS, ids=[t[0] for t in pp.TWINS])
def test_twin_pair(twin):
    name, ti_fn, np_fn, arg_sizes, out_size = twin
    m = 300
    rng = np.random.default_rng(sum(map(ord, name)))
    args = [np.asarray(a, np.float32) for a in _twin_inputs(name, rng, m)]
    fields = [ti.field(ti.f32, m) if s == 1 else ti.Vector.field(s, ti.f32, m) for s in arg_sizes]
    out = ti.field(ti.f32, m) if out_size == 1 else ti.Vector.field(out_size, ti.f32, m)
    for f, a in zip(fields, args):
        f.from_numpy(a)
    f0, f1, f2, f3, f4 = (fields + [None] * 5)[:5]
    nargs = len(fields)

    @ti.kernel
    def call():
        for i in range(m):
            if ti.static(nargs == 1):
                out[i] = ti_fn(f0[i])
            elif ti.static(nargs == 3):
                out[i] = ti_fn(f0[i], f1[i], f2[i])
            elif ti.static(nargs == 4):
                out[i] = ti_fn(f0[i], f1[i], f2[i], f3[i])
            else:
                out[i] = ti_fn(f0[i], f1[i], f2[i], f3[i], f4[i])

    call()
    got = out.to_numpy().astype(np.float64)
    ref = np.asarray(np_fn(*[a.astype(np.float64) for a in args]), np.float64)
    assert got.shape == ref.shape
    if name == "smallest_eigenvector_sym3":
        zero = np.linalg.norm(ref, axis=-1) == 0
        assert zero[:3].all() and not zero[3:].any()
        assert np.all(got[zero] == 0)
        assert angles(np.abs(got[~zero] * np.sign((got[~zero] * ref[~zero]).sum(-1, keepdims=True))),
                      np.abs(ref[~zero])).max() <= TOL_NORMAL_RAD
        assert np.abs(np.linalg.norm(got[~zero], axis=-1) - 1).max() <= TOL_F32
    else:
        assert np.abs(got - ref).max() <= TOL_F32 * max(1.0, np.abs(ref).max())
    assert np.abs(ref).max() > 0.1     # not a vacuous comparison


# ---------------------------------------------------------------------------- the container


def test_upload_roundtrip_and_frame_index(frames, size):
    f = frames[size]
    h, w = SIZES[size]
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.5, 3.0, (h, w)).astype(np.float32)
    color = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    mask = rng.random((h, w)) < 0.3
    f.upload(depth, color, mask, frame_index=7)
    d = f.to_numpy()
    assert np.array_equal(d["depth_raw"], depth)
    assert np.array_equal(d["color"], color)
    assert np.array_equal(d["mask_in"], mask.astype(np.uint8))
    assert d["frame_index"] == 7 and d["has_mask"] == 1
    f.upload(depth)                              # no index: counts on; no colour, no mask
    d = f.to_numpy()
    assert d["frame_index"] == 8 and d["has_mask"] == 0
    assert not d["color"].any() and not d["mask_in"].any()
    assert np.allclose(d["intrinsics"], [CAMERAS[size].fx, CAMERAS[size].fy, CAMERAS[size].cx,
                                         CAMERAS[size].cy], rtol=TOL_F32, atol=0)
    assert d["index_map"].shape == (4 * h, 4 * w) and np.all(d["index_map"] == -1)
    # from_numpy restores a to_numpy state
    f.upload(depth, color, mask, frame_index=3)
    preprocess(f)
    saved = f.to_numpy()
    f.upload(np.zeros((h, w), np.float32), frame_index=0)
    preprocess(f)
    f.from_numpy(saved)
    back = f.to_numpy()
    for key, value in saved.items():
        assert np.array_equal(np.asarray(back[key]), np.asarray(value)), key


def test_frame_without_colour():
    h, w = SIZES["small"]
    f = Frame(h, w, CAMERAS["small"], has_color=False)
    depth = np.full((h, w), 1.5, np.float32)
    f.upload(depth, color_np=np.zeros((h, w, 3), np.uint8))      # colour ignored
    d = f.to_numpy()
    assert f.color is None and "color" not in d
    assert np.array_equal(d["depth_raw"], depth) and d["frame_index"] == 0


def test_upload_rejects_wrong_shapes(frames):
    f = frames["small"]
    with pytest.raises(ValueError):
        f.upload(np.zeros((10, 10), np.float32))
    with pytest.raises(ValueError):
        f.upload(np.zeros((48, 64), np.float32), color_np=np.zeros((48, 64, 3), np.float32))
    with pytest.raises(ValueError):
        f.upload(np.zeros((48, 64), np.float32), mask_np=np.zeros((64, 48), bool))
    with pytest.raises(ValueError):
        PreprocessOptions(bilateral_radius=-1).validate()
    with pytest.raises(ValueError):
        PreprocessOptions(depth_near=5.0, depth_far=4.0).validate()
    with pytest.raises(ValueError):
        Frame(48, 64, CAMERAS["large"])


# ---------------------------------------------------------------------------- filter and maps


def test_bilateral_matches_numpy(frames, size):
    cam = CAMERAS[size]
    rng = np.random.default_rng(11)
    raw = noisy_scene(cam, rng)
    opts = PreprocessOptions(border_px=20 if size == "large" else 6)
    d = run(frames[size], raw, opts)
    inp = ref_input(raw, opts.border_px, opts.depth_near, opts.depth_far)
    ref = ref_bilateral(inp, opts.bilateral_radius, opts.sigma_space_px, opts.sigma_range_m)
    valid = ref > 0
    assert np.array_equal(d["depth"] > 0, valid)                       # invalid stays 0
    assert np.all(d["depth"][~valid] == 0)
    assert np.all(np.abs(d["depth"][valid] - ref[valid]) <= TOL_F32 * ref[valid])   # relative
    assert np.abs(ref[valid] - inp[valid]).max() > 2e-3                # the filter did something
    assert d["n_valid"] == int(valid.sum())
    assert np.all(d["valid"][~valid] == PIXEL_EMPTY) and np.all(d["valid"][valid] >= PIXEL_VERTEX)


def test_border_crop_and_clipping(frames, size):
    f = frames[size]
    cam = CAMERAS[size]
    h, w = SIZES[size]
    # a ramp from 0.1 m to 5 m across the image: every clip threshold is crossed inside it
    raw = np.tile(np.linspace(0.1, 5.0, w, dtype=np.float32), (h, 1))
    raw[::7, ::5] += 0.013                                   # values off any exact threshold
    border = 3 if size == "small" else 20
    opts = PreprocessOptions(border_px=border, bilateral_radius=0, depth_near=0.45, depth_far=3.9)
    d = run(f, raw, opts)
    ref = ref_input(raw, border, 0.45, 3.9)
    assert np.array_equal(d["depth"], ref.astype(np.float32))       # exact: no filter
    assert not d["depth"][:border].any() and not d["depth"][-border:].any()
    assert not d["depth"][:, :border].any() and not d["depth"][:, -border:].any()
    assert d["depth"][border:-border, border:-border].any()
    # the sequence's own range narrows the options' range
    f.set_intrinsics(SimpleNamespace(fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, depth_min=1.0, depth_max=2.5))
    try:
        preprocess(f, opts)
        got = f.to_numpy()["depth"]
    finally:
        f.set_intrinsics(cam)
    assert np.array_equal(got, ref_input(raw, border, 1.0, 2.5).astype(np.float32))
    kept = got[got > 0]
    assert kept.min() >= 1.0 and kept.max() <= 2.5


def test_vertex_map_is_backprojection(frames, size):
    cam = CAMERAS[size]
    d = run(frames[size], noisy_scene(cam, np.random.default_rng(5)), PreprocessOptions(border_px=4))
    ref = ref_vertex(d["depth"], cam)
    assert np.abs(d["vertex"] - ref).max() <= TOL_F32 * np.abs(ref).max()
    assert np.all(d["vertex"][d["depth"] == 0] == 0)
    assert np.abs(ref[..., :2]).max() > 0.3


def test_normals_match_numpy_pca(frames, size):
    cam = CAMERAS[size]
    opts = PreprocessOptions(border_px=4)
    d = run(frames[size], noisy_scene(cam, np.random.default_rng(9)), opts)
    ref, has = ref_normals(d["depth"], d["vertex"], opts.normal_radius, opts.normal_min_count(),
                           opts.normal_depth_jump)
    surfel = d["valid"] == PIXEL_SURFEL
    assert np.array_equal(surfel, has)
    assert has.sum() > 0.3 * has.size and (d["valid"] == PIXEL_VERTEX).any()
    assert angles(d["normal"][has], ref[has]).max() <= TOL_NORMAL_RAD
    assert np.all(d["normal"][~has] == 0)
    assert np.abs(np.linalg.norm(d["normal"][has], axis=-1) - 1).max() <= TOL_F32
    assert np.all((d["normal"][has] * d["vertex"][has]).sum(-1) < 0)     # facing the camera
    assert d["n_surfel"] == int(has.sum())


@pytest.mark.parametrize("tilt", [(0.0, 0.0, -1.0), (0.3, -0.2, -1.0), (-0.9, 0.4, -1.0)])
def test_plane_normals_exact(frames, tilt):
    cam = CAMERAS["large"]
    z, n = plane_depth(cam, tilt, -1.5)
    d = run(frames["large"], z, PreprocessOptions(bilateral_radius=0, border_px=2))
    ok = d["valid"] == PIXEL_SURFEL
    assert ok.sum() > 0.9 * (d["depth"] > 0).sum() > 0.5 * ok.size
    facing = n if n[2] < 0 else -n
    assert angles(d["normal"][ok], facing[None]).max() <= TOL_PLANE_RAD


def test_sphere_normals(frames):
    cam = CAMERAS["large"]
    centre, radius = np.array([0.05, -0.03, 1.2]), 0.35
    d = run(frames["large"], sphere_depth(cam, centre, radius), PreprocessOptions(bilateral_radius=0, border_px=0))
    on = d["depth"] > 0
    # pixels whose whole 7×7 window lies on the sphere
    inner = np.zeros_like(on)
    inner[3:-3, 3:-3] = np.all([on[3 + a: on.shape[0] - 3 + a, 3 + b: on.shape[1] - 3 + b]
                                for a in range(-3, 4) for b in range(-3, 4)], axis=0)
    ok = inner & (d["valid"] == PIXEL_SURFEL)
    assert ok.sum() == inner.sum() > 2000
    analytic = (d["vertex"][ok].astype(np.float64) - centre) / radius
    err = np.degrees(angles(d["normal"][ok], analytic))
    assert np.median(err) <= TOL_SPHERE_MEDIAN_DEG
    assert err.max() <= TOL_SPHERE_MAX_DEG


def test_no_normals_across_a_depth_edge(frames, size):
    f = frames[size]
    h, w = SIZES[size]
    z = np.full((h, w), 1.0, np.float32)
    z[:, w // 2:] = 1.4                        # a 40 cm step between two fronto-parallel planes
    z[h // 2:, : w // 4] = 1.02                # and a 2 cm one: the same surface for the normals
    edge = slice(w // 2 - 3, w // 2 + 3)       # the columns whose windows straddle the step
    d = run(f, z, PreprocessOptions(border_px=4))
    ok = d["valid"] == PIXEL_SURFEL
    # pixels at the step keep a normal from their own side (4 × 7 of the 7 × 7 window) where
    # the crop leaves the window its full height
    assert ok[7:-7, edge].all()
    assert ok[h // 2 - 2: h // 2 + 2, 7: w // 4 - 3].all()      # the 2 cm step is one surface
    # away from the 2 cm step, which the filter (σ_r = 3 cm) smooths over 5 px
    rows_top = slice(4, h // 2 - 9)
    facing = np.array([0.0, 0.0, -1.0])
    assert angles(d["normal"][rows_top][ok[rows_top]], facing[None]).max() <= TOL_PLANE_RAD
    # without the same-surface test the step tilts them: the test above can fail
    d = run(f, z, PreprocessOptions(border_px=4, normal_depth_jump=1.0))
    tilted = angles(d["normal"][rows_top, edge].reshape(-1, 3), facing[None])
    assert np.degrees(tilted.max()) > 10.0


def test_radius_formula(frames, size):
    cam = CAMERAS[size]
    w = cam.width
    opts = PreprocessOptions(border_px=4, radius_scale=1.3)
    steep, _ = plane_depth(cam, [1.0, 0.2, -0.45], -0.9)    # |n_z| ≈ 0.41: the capped branch
    z = noisy_scene(cam, np.random.default_rng(2))
    z[:, : w // 2] = steep[:, : w // 2]
    d = run(frames[size], z, opts)
    ok = d["valid"] == PIXEL_SURFEL
    z = d["depth"][ok].astype(np.float64)
    nz = np.abs(d["normal"][ok][:, 2].astype(np.float64))
    # SurfelWarp's compute_radius, written out: √2 z / f, divided by |n_z| above 0.5, else doubled
    base = math.sqrt(2.0) * z * 0.5 * (1.0 / cam.fx + 1.0 / cam.fy)
    ref = 1.3 * np.where(nz > 0.5, base / np.maximum(nz, 1e-30), 2.0 * base)
    assert np.abs(d["radius"][ok] - ref).max() <= TOL_F32 * ref.max()
    assert (nz < 0.5).any() and (nz > 0.9).any()        # both branches ran
    assert np.all(d["radius"][~ok] == 0)


# ---------------------------------------------------------------------------- foreground


def test_foreground_from_mask(frames, size):
    cam = CAMERAS[size]
    h, w = SIZES[size]
    raw = noisy_scene(cam, np.random.default_rng(4))
    mask = np.zeros((h, w), bool)
    mask[h // 4: 3 * h // 4, w // 3: 2 * w // 3] = True
    d = run(frames[size], raw, PreprocessOptions(border_px=4), mask=mask)
    expect = mask & (d["depth"] > 0)
    assert np.array_equal(d["foreground"].astype(bool), expect)
    assert d["n_foreground"] == int(expect.sum()) > 0
    assert (mask & (d["depth"] == 0)).any()            # the mask alone would differ
    # mask pixels that read the background's depth (beyond foreground_far) are not foreground
    near = run(frames[size], raw, PreprocessOptions(border_px=4, foreground_far=2.0), mask=mask)
    expect = mask & (near["depth"] > 0) & (near["depth"] <= np.float32(2.0))
    assert np.array_equal(near["foreground"].astype(bool), expect)
    assert expect.sum() < (mask & (near["depth"] > 0)).sum() and expect.any()


def blobs_scene(cam):
    """A person-sized blob at 2 m, a box touching it at 2.3 m, a small near blob at 1.2 m,
    a wall at 3.5 m behind everything."""
    h, w = cam.height, cam.width
    z = np.full((h, w), 3.5, np.float32)
    yy, xx = np.mgrid[0:h, 0:w]
    body = ((xx - 0.45 * w) / (0.18 * w)) ** 2 + ((yy - 0.55 * h) / (0.35 * h)) ** 2 < 1
    z[body] = 2.0 + 0.002 * (yy[body] - h / 2)                 # gently sloped: connected
    box = (xx > 0.6 * w) & (xx < 0.8 * w) & (yy > 0.3 * h) & (yy < 0.7 * h) & ~body
    z[box] = 2.3
    near = (xx - 0.15 * w) ** 2 + (yy - 0.25 * h) ** 2 < (0.06 * w) ** 2
    z[near] = 1.2
    return z, body, box, near


def test_foreground_depth_range(frames, size):
    cam = CAMERAS[size]
    z, body, box, near = blobs_scene(cam)
    opts = PreprocessOptions(border_px=2, foreground_largest_component=False)
    d = run(frames[size], z, opts)
    expect = (d["depth"] > 0) & (d["depth"] <= np.float32(opts.foreground_far))
    assert np.array_equal(d["foreground"].astype(bool), expect)
    assert expect[box].any() and expect[near].any() and not expect[d["depth"] > 3.4].any()


def test_foreground_largest_component(frames, size):
    cam = CAMERAS[size]
    z, body, box, near = blobs_scene(cam)
    opts = PreprocessOptions(border_px=2)
    d = run(frames[size], z, opts)
    cand = (d["depth"] > 0) & (d["depth"] <= np.float32(opts.foreground_far))
    ref = ref_largest(d["depth"], cand, opts.foreground_depth_jump)
    fg = d["foreground"].astype(bool)
    assert d["foreground_converged"] == 1
    assert np.array_equal(fg, ref)
    assert fg[body].mean() > 0.95 and not fg[box].any() and not fg[near].any()
    assert d["n_foreground"] == int(ref.sum())
    f = frames[size]
    assert f.fg_best_count[None] == int(ref.sum())
    assert f.fg_best_label[None] == int(np.flatnonzero(ref.ravel())[0])
    # two equally large squares: the tie goes to the one holding the smallest pixel index
    h, w = SIZES[size]
    zt = np.zeros((h, w), np.float32)
    zt[h // 2 + 2: h // 2 + 12, 4: 14] = 1.5
    zt[h // 2 - 8: h // 2 + 2, w - 14: w - 4] = 2.5
    d = run(f, zt, opts)
    expect = np.zeros((h, w), bool)
    expect[h // 2 - 8: h // 2 + 2, w - 14: w - 4] = True
    assert np.array_equal(d["foreground"].astype(bool), expect)
    # linked through a gentle depth change the box joins the body
    z2 = z.copy()
    z2[box] = 2.0 + 0.002 * (np.mgrid[0:z.shape[0], 0:z.shape[1]][0][box] - z.shape[0] / 2)
    d = run(frames[size], z2, opts)
    assert d["foreground"].astype(bool)[box].all()


def spiral_mask(h, w):
    """A 4-connected spiral band of 3 px: labels must travel along it in both directions."""
    m = np.zeros((h, w), bool)
    t = np.linspace(0.0, 6.0 * np.pi, 20000)
    r = 4.0 + 7.0 * t * (w / 160.0)
    x = np.round(w / 2 + 0.9 * r * np.cos(t)).astype(int)
    y = np.round(h / 2 + 0.6 * r * np.sin(t)).astype(int)
    ok = (x >= 1) & (x < w - 1) & (y >= 1) & (y < h - 1)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            m[y[ok] + dy, x[ok] + dx] = True
    return m


def test_foreground_labelling_convergence_flag(frames):
    """One round of hooking cannot label a spiral: the flag must say so exactly when some link
    still joins two labels; enough rounds give the reference components."""
    f = frames["large"]
    h, w = SIZES["large"]
    z = np.where(spiral_mask(h, w), 2.0, 0.0).astype(np.float32)
    opts = PreprocessOptions(border_px=0, foreground_iterations=1)
    d = run(f, z, opts)
    lab = f.fg_label.to_numpy().reshape(h, w)
    cand = d["depth"] > 0
    open_links = (np.any(cand[:, :-1] & cand[:, 1:] & (lab[:, :-1] != lab[:, 1:]))
                  or np.any(cand[:-1] & cand[1:] & (lab[:-1] != lab[1:])))
    assert d["foreground_converged"] == int(not open_links)
    assert d["foreground_converged"] == 0
    d = run(f, z, PreprocessOptions(border_px=0))
    assert d["foreground_converged"] == 1
    assert np.array_equal(d["foreground"].astype(bool), ref_largest(d["depth"], cand, opts.foreground_depth_jump))


# ---------------------------------------------------------------------------- garbage in


def test_all_zero_frame(frames, size):
    h, w = SIZES[size]
    d = run(frames[size], np.zeros((h, w), np.float32))
    for key in ("depth", "vertex", "normal", "radius", "valid", "foreground"):
        assert not np.any(d[key]), key
    assert d["n_valid"] == d["n_surfel"] == d["n_foreground"] == 0
    assert d["foreground_converged"] == 1


def test_nan_inf_and_negative_depth_stay_invalid(frames, size):
    cam = CAMERAS[size]
    h, w = SIZES[size]
    rng = np.random.default_rng(8)
    raw = noisy_scene(cam, rng)
    bad = rng.random((h, w)) < 0.1
    garbage = rng.choice(np.array([np.nan, np.inf, -np.inf, -1.0], np.float32), bad.sum())
    raw_bad = raw.copy()
    raw_bad[bad] = garbage
    opts = PreprocessOptions(border_px=4)
    d = run(frames[size], raw_bad, opts)
    for key in ("depth_raw", "depth", "vertex", "normal", "radius"):
        assert np.all(np.isfinite(d[key])), key
    assert np.all(d["depth_raw"][bad] == 0)
    assert np.all(d["depth"][bad] == 0) and np.all(d["valid"][bad] == PIXEL_EMPTY)
    assert not d["foreground"][bad].any()
    clean = raw.copy()
    clean[bad] = 0.0
    ref = ref_bilateral(ref_input(clean, 4, opts.depth_near, opts.depth_far), opts.bilateral_radius,
                        opts.sigma_space_px, opts.sigma_range_m)
    assert np.abs(d["depth"] - ref).max() <= TOL_F32 * ref.max()
    # an all-NaN frame
    d = run(frames[size], np.full((h, w), np.nan, np.float32))
    assert d["n_valid"] == 0 and not np.any(d["depth"]) and np.all(np.isfinite(d["vertex"]))


# ---------------------------------------------------------------------------- OpenCV


def test_bilateral_against_opencv(frames):
    """cv2.bilateralFilter as a second reference, on a hole-free depth image.

    OpenCV's window is a disk (offsets with |d| ≤ radius: 81 of the 121 taps of 11×11), its
    range weight is interpolated from a table, and it pads the image by reflection. With the
    disk window the numpy reference matches OpenCV to the table's precision; against the square
    window used here (SurfelWarp's) the corner taps add weight, which matters where the depth
    curves or jumps: on this scene (4 mm noise on a plane and a sphere in front of it) the
    interior differs by 0.2 mm at the median and 2.3 mm at worst (on the sphere's rim), against
    the 4.3 mm rms the filter removes.
    """
    cam = CAMERAS["large"]
    rng = np.random.default_rng(21)
    z, _ = plane_depth(cam, [0.1, 0.2, -1.0], -1.8)
    s = sphere_depth(cam, [0.0, 0.0, 1.5], 0.6)
    z = np.where((s > 0) & (s < z), s, z)
    z = (z + rng.normal(0.0, 0.004, z.shape)).astype(np.float32)
    opts = PreprocessOptions(border_px=0)
    d = run(frames["large"], z, opts)
    cvf = cv2.bilateralFilter(z, 2 * opts.bilateral_radius + 1, opts.sigma_range_m, opts.sigma_space_px)
    r = opts.bilateral_radius
    inner = (slice(r, -r), slice(r, -r))                     # OpenCV reflects at the border
    disk = ref_bilateral(z.astype(np.float64), r, opts.sigma_space_px, opts.sigma_range_m, circular=True)
    assert np.abs(cvf[inner] - disk[inner]).max() <= TOL_CV_LUT_REL * z.max()
    removed = np.sqrt(np.mean((z[inner] - cvf[inner]) ** 2))
    diff = np.abs(d["depth"][inner] - cvf[inner])
    assert removed > 3e-3
    assert np.median(diff) <= 0.1 * removed and diff.max() <= removed
