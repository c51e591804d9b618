"""The synthetic generator's z-buffer rasterizer and depth-noise model against independent references.

Depth: trimesh's own ray–triangle intersector (float64) for the meshes, numpy ray–plane
algebra for the rectangles. Noise: the float64 numpy twins of the hash RNG and σ(z, θ), and
sample statistics over large flat walls.
"""

from __future__ import annotations

import numpy as np
import pytest
import taichi as ti
import trimesh
from trimesh.ray.ray_triangle import RayMeshIntersector

from conftest import TOL_F32
from tifusion.synth import noise as tn
from tifusion.synth.raster import (LABEL_BACKGROUND, LABEL_CLOTHING, LABEL_OBJECT, LABEL_PERSON,
                                   DepthRasterizer, PlaneRect)

W, H = 160, 120
FX, FY, CX, CY = 150.0, 150.0, 79.5, 59.5
TOL_DEPTH_M = 5e-4          # rasterized depth against the float64 ray caster (the brief's bound)
TOL_DEPTH_SHARE = 0.99      # share of pixels hit by both that must meet TOL_DEPTH_M
TOL_SIGMA_REL = 0.10        # measured noise σ against the model's σ
TOL_COLOR_U8 = 1            # uint8 colour against the float64 shading (rounding of .5 cases)
AMBIENT = 0.3


# ---- scene ------------------------------------------------------------------------------------
def _pixel_rays():
    """Unit-z ray directions (H·W, 3) of the pixel centres, row-major (pixel index v·W + u)."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    return np.stack([(u - CX) / FX, (v - CY) / FY, np.ones_like(u)], -1).reshape(-1, 3)


def _scene():
    """An icosphere (upper half person, lower half clothing) and a rotated box (object), camera frame."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    sphere.apply_translation((-0.25, 0.05, 1.5))
    box = trimesh.creation.box(extents=(0.4, 0.35, 0.45))
    rot = trimesh.transformations.euler_matrix(0.4, 0.7, 0.2)
    box.apply_transform(rot)
    box.apply_translation((0.35, -0.05, 1.9))
    verts = np.vstack([sphere.vertices, box.vertices])
    faces = np.vstack([sphere.faces, box.faces + len(sphere.vertices)])
    nsf = len(sphere.faces)
    centroid_y = sphere.triangles_center[:, 1]
    labels = np.concatenate([np.where(centroid_y < 0.05, LABEL_PERSON, LABEL_CLOTHING),
                             np.full(len(box.faces), LABEL_OBJECT)]).astype(np.int32)
    colors = np.vstack([0.5 + 0.45 * (sphere.vertices - sphere.vertices.mean(0)) / 0.3,
                        np.tile([0.9, 0.2, 0.1], (len(box.vertices), 1))])
    vnormals = np.vstack([sphere.vertex_normals, box.vertex_normals])
    planes = [PlaneRect((0.0, 0.45, 2.5), (1.2, 0.0, 0.0), (0.0, 0.0, 2.5), (0.5, 0.6, 0.4)),
              PlaneRect((0.0, -0.5, 3.2), (1.2, 0.0, 0.0), (0.0, 0.95, 0.0), (0.8, 0.8, 0.9))]
    return dict(vertices=verts, faces=faces, labels=labels, colors=colors, vnormals=vnormals,
                planes=planes, n_sphere_faces=nsf)


class _BoundsTree:
    """The two calls of rtree's index that trimesh's ray caster makes, by brute force in numpy."""

    def __init__(self, triangles):
        self._lo = triangles.min(1)
        self._hi = triangles.max(1)
        self.bounds = np.concatenate([self._lo.min(0), self._hi.max(0)])

    def intersection(self, box):
        box = np.asarray(box)
        ok = np.all(self._lo <= box[3:], 1) & np.all(self._hi >= box[:3], 1)
        return np.nonzero(ok)[0]


class _Mesh(trimesh.Trimesh):
    """A trimesh whose triangle bounds tree needs no rtree package."""

    @property
    def triangles_tree(self):
        return _BoundsTree(self.triangles)


def _reference(scene):
    """Float64 reference images: depth (H, W), triangle id, plane id, label."""
    rays = _pixel_rays()
    mesh = _Mesh(vertices=scene["vertices"], faces=scene["faces"], process=False)
    tri, ray, loc = RayMeshIntersector(mesh).intersects_id(
        np.zeros_like(rays), rays, multiple_hits=False, return_locations=True)
    depth = np.full(H * W, np.inf)
    tri_id = np.full(H * W, -1)
    depth[ray] = loc[:, 2]
    tri_id[ray] = tri
    plane_id = np.full(H * W, -1)
    for k, p in enumerate(scene["planes"]):
        c, hu, hv = (np.asarray(x, float) for x in (p.center, p.half_u, p.half_v))
        n = np.cross(hu, hv)
        t = (n @ c) / (rays @ n)
        q = t[:, None] * rays - c
        inside = (np.abs(q @ hu / (hu @ hu)) <= 1) & (np.abs(q @ hv / (hv @ hv)) <= 1) & (t > 0.05)
        better = inside & (t < depth)
        depth[better] = t[better]
        plane_id[better] = k
        tri_id[better] = -1
    label = np.zeros(H * W, int)
    label[tri_id >= 0] = scene["labels"][tri_id[tri_id >= 0]]
    label[plane_id >= 0] = LABEL_BACKGROUND
    depth[~np.isfinite(depth)] = 0.0
    return dict(depth=depth.reshape(H, W), tri_id=tri_id.reshape(H, W), plane_id=plane_id.reshape(H, W),
                label=label.reshape(H, W))


def _mixed_3x3(mask):
    """Pixels whose 3×3 neighbourhood (clipped at the border) mixes True and False."""
    p = np.pad(mask, 1, mode="edge")
    stack = np.stack([p[1 + dv:1 + dv + H, 1 + du:1 + du + W] for dv in (-1, 0, 1) for du in (-1, 0, 1)])
    return stack.any(0) & ~stack.all(0)


@pytest.fixture(scope="module")
def raster(taichi_runtime):
    r = DepthRasterizer(W, H, max_vertices=4096, max_faces=8192, max_planes=4)
    r.set_intrinsics(FX, FY, CX, CY)
    r.set_ambient(AMBIENT)
    return r


@pytest.fixture(scope="module")
def scene():
    return _scene()


@pytest.fixture(scope="module")
def reference(scene):
    return _reference(scene)


@pytest.fixture(scope="module")
def noise(taichi_runtime):
    return tn.DepthNoise(W, H)


def _render_scene(raster, scene, normals=False):
    return raster.render(scene["vertices"], scene["faces"], colors=scene["colors"],
                         normals=scene["vnormals"] if normals else None,
                         face_labels=scene["labels"], planes=scene["planes"])


# ---- rasterizer -------------------------------------------------------------------------------
def test_depth_matches_ray_caster(raster, scene, reference):
    img = _render_scene(raster, scene)
    ref = reference
    hit, ref_hit = img["depth"] > 0, ref["depth"] > 0
    both = hit & ref_hit
    assert both.sum() > 0.6 * H * W and (~ref_hit).sum() > 200   # hits and misses both occur
    err = np.abs(img["depth"] - ref["depth"])[both]
    assert np.mean(err <= TOL_DEPTH_M) >= TOL_DEPTH_SHARE
    # the same hit mask away from silhouettes, for everything and for the meshes alone
    assert not np.any((hit != ref_hit) & ~_mixed_3x3(ref_hit))
    mesh_hit, ref_mesh_hit = img["tri_id"] >= 0, ref["tri_id"] >= 0
    assert mesh_hit.sum() > 2000
    assert not np.any((mesh_hit != ref_mesh_hit) & ~_mixed_3x3(ref_mesh_hit))
    # every box face is bigger than BIG_TRIANGLE_PIXELS here: the queued path drew them
    box_faces = img["tri_id"] >= scene["n_sphere_faces"]
    assert box_faces.sum() > 500
    assert np.mean(err[(img["tri_id"] >= scene["n_sphere_faces"])[both]] <= TOL_DEPTH_M) >= TOL_DEPTH_SHARE
    # rectangles: the planes the reference hits, at its depth
    same_plane = (img["plane_id"] == ref["plane_id"]) & (ref["plane_id"] >= 0)
    assert same_plane.sum() > 3000
    assert np.abs(img["depth"] - ref["depth"])[same_plane].max() <= TOL_DEPTH_M


def test_labels_normals_barycentrics(raster, scene, reference):
    img = _render_scene(raster, scene)
    v, f = scene["vertices"], scene["faces"]
    rays = _pixel_rays().reshape(H, W, 3)
    interior = ~_mixed_3x3(reference["label"] > 0) & ~_mixed_3x3(reference["tri_id"] >= 0)
    lab = img["label"].astype(int)
    assert set(np.unique(lab)) == {0, LABEL_PERSON, LABEL_CLOTHING, LABEL_OBJECT, LABEL_BACKGROUND}
    assert np.mean((lab == reference["label"])[interior]) >= 0.995
    tri = img["tri_id"]
    on = tri >= 0
    assert np.array_equal(lab[on], scene["labels"][tri[on]])
    assert np.all(lab[img["plane_id"] >= 0] == LABEL_BACKGROUND)
    # normals: unit, facing the camera, the face normal of the hit triangle / the plane normal
    n = img["normal"]
    hit = img["depth"] > 0
    assert np.abs(np.linalg.norm(n[hit], axis=-1) - 1).max() <= TOL_F32
    assert np.all(np.einsum("ij,ij->i", n[hit], rays[hit]) < 0)
    assert np.all(n[~hit] == 0)
    tri_v = v[f[tri[on]]]
    fn = np.cross(tri_v[:, 1] - tri_v[:, 0], tri_v[:, 2] - tri_v[:, 0])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    fn *= -np.sign(np.einsum("ij,ij->i", fn, rays[on]))[:, None]
    assert np.abs(n[on] - fn).max() <= 20 * TOL_F32
    for k, p in enumerate(scene["planes"]):
        pn = np.cross(p.half_u, p.half_v)
        pn = pn / np.linalg.norm(pn)
        sel = img["plane_id"] == k
        assert sel.sum() > 100
        pn = pn * -np.sign(rays[sel][0] @ pn)
        assert np.abs(n[sel] - pn).max() <= TOL_F32
    # barycentrics: convex weights whose point is the hit point depth · ray
    b = img["bary"][on]
    assert np.abs(b.sum(1) - 1).max() <= TOL_F32
    assert b.min() >= -TOL_F32
    point = np.einsum("ni,nij->nj", b, tri_v)
    assert np.abs(point - img["depth"][on][:, None] * rays[on]).max() <= TOL_F32
    assert np.all(img["bary"][~on] == 0) and np.all(tri[~on] == -1)


@pytest.mark.parametrize("vertex_normals", [False, True], ids=["face_normals", "vertex_normals"])
def test_color_is_lambert_shaded_albedo(raster, scene, vertex_normals):
    img = _render_scene(raster, scene, normals=vertex_normals)
    rays = _pixel_rays().reshape(H, W, 3)
    dn = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    tri, on = img["tri_id"], img["tri_id"] >= 0
    ids = scene["faces"][tri[on]]
    b = img["bary"][on].astype(np.float64)
    albedo = np.einsum("ni,nij->nj", b, scene["colors"][ids])
    if vertex_normals:
        sn = np.einsum("ni,nij->nj", b, scene["vnormals"][ids])
        sn /= np.linalg.norm(sn, axis=1, keepdims=True)
    else:
        sn = img["normal"][on].astype(np.float64)
    cos = np.abs(np.einsum("ij,ij->i", sn, dn[on]))
    want = np.clip(albedo * (AMBIENT + (1 - AMBIENT) * cos)[:, None] * 255 + 0.5, 0, 255)
    got = img["color"][on].astype(np.float64)
    assert np.abs(got - np.floor(want)).max() <= TOL_COLOR_U8
    sel = img["plane_id"] == 1
    pc = np.asarray(scene["planes"][1].color)
    cosp = np.abs(dn[sel][:, 2])
    wantp = np.floor(np.clip(pc * (AMBIENT + (1 - AMBIENT) * cosp)[:, None] * 255 + 0.5, 0, 255))
    assert np.abs(img["color"][sel] - wantp).max() <= TOL_COLOR_U8
    sphere = on & (tri < scene["n_sphere_faces"])
    assert img["color"][sphere].std(0).max() > 20          # the colour varies over the sphere
    assert np.all(img["color"][img["depth"] == 0] == 0)


def test_read_back_equals_to_numpy(raster, scene, noise):
    img = _render_scene(raster, scene)
    noise.set_options(tn.NoiseOptions(seed=2))
    noise.apply(raster, 0)
    out = raster.read_back(depth=noise.depth, ground_truth=True)
    assert np.array_equal(out["depth"], noise.depth.to_numpy())
    for k in ("color", "label", "tri_id", "bary"):
        assert out[k].dtype == img[k].dtype and np.array_equal(out[k], img[k]), k
    again = raster.read_back(out=out)                      # in place, clean depth this time
    assert again is out and np.array_equal(out["depth"], img["depth"])


def test_near_plane_culling_and_ties(raster):
    z = 1.0
    quad = np.array([[-0.3, -0.3, z], [0.3, -0.3, z], [0.3, 0.3, z], [-0.3, 0.3, z],
                     [-0.2, -0.2, 0.04], [0.2, -0.2, 0.04], [0.0, 0.2, 0.04]])
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [0, 1, 2], [0, 2, 3]])   # 3, 4: duplicates of 0, 1
    img = raster.render(quad, faces, colors=np.full((7, 3), 0.5), face_labels=1, planes=[])
    assert np.all(np.isin(img["tri_id"], [-1, 0, 1]))   # the triangle at z = 0.04 < near is culled,
    assert np.all(img["plane_id"] == -1)                 # and ties go to the lower triangle id
    assert np.abs(img["depth"][img["tri_id"] >= 0] - z).max() <= TOL_F32
    raster.set_near(0.03)
    try:
        img2 = raster.render()
    finally:
        raster.set_near(0.05)
    assert np.any(img2["tri_id"] == 2)                   # a runtime near plane: no recompile needed
    assert np.array_equal(raster.render()["tri_id"], img["tri_id"])


def test_watertight_grid(raster):
    """A grid whose vertices project onto pixel centres: no pixel inside it is missed."""
    z = 2.0
    us, vs = np.arange(20, 141, 6), np.arange(15, 106, 5)
    gu, gv = np.meshgrid(us, vs)
    zz = z + 0.05 * np.sin(gu * 0.3)                       # not flat: depths differ per triangle
    verts = np.stack([(gu - CX) * zz / FX, (gv - CY) * zz / FY, zz], -1).reshape(-1, 3)
    nu = len(us)
    cells = [(r * nu + c, r * nu + c + 1, (r + 1) * nu + c + 1, (r + 1) * nu + c)
             for r in range(len(vs) - 1) for c in range(nu - 1)]
    faces = np.array([t for a, b, c, d in cells for t in ((a, b, c), (a, c, d))])
    img = raster.render(verts, faces, face_labels=1, planes=[])
    inner = np.zeros((H, W), bool)                 # the outer boundary itself is subject to rounding
    inner[vs[0] + 1:vs[-1], us[0] + 1:us[-1]] = True
    outer = np.ones((H, W), bool)
    outer[vs[0] - 1:vs[-1] + 2, us[0] - 1:us[-1] + 2] = False
    assert np.all(img["tri_id"][inner] >= 0)          # interior vertex rows / columns included
    assert np.all(img["tri_id"][outer] == -1)
    assert np.mean(img["tri_id"][vs[0]:vs[-1] + 1, us[0]:us[-1] + 1] >= 0) > 0.98


def test_big_triangle_clipped_at_the_image(raster):
    """One triangle much larger than the image (the queued path, clipped box) against numpy ray casting."""
    tri = np.array([[-3.0, -2.5, 1.2], [1.5, -0.2, 2.0], [-1.0, 3.0, 1.8]])
    img = raster.render(tri, np.array([[0, 1, 2]]), face_labels=LABEL_OBJECT, planes=[])
    rays = _pixel_rays()
    e1, e2 = tri[1] - tri[0], tri[2] - tri[0]
    n = np.cross(e1, e2)
    t = (n @ tri[0]) / (rays @ n)
    p = t[:, None] * rays - tri[0]
    # barycentrics of the ray–plane point, float64
    m = np.array([[e1 @ e1, e1 @ e2], [e1 @ e2, e2 @ e2]])
    b12 = np.linalg.solve(m, np.stack([p @ e1, p @ e2]))
    b = np.stack([1 - b12.sum(0), b12[0], b12[1]], 1)
    inside = (b.min(1) >= 0).reshape(H, W)
    clear = (np.abs(b).min(1) > 1e-3).reshape(H, W)   # pixels not within rounding of an edge
    got = img["tri_id"] == 0
    assert inside.sum() > 0.5 * H * W and (~inside).sum() > 100
    assert np.array_equal(got[clear], inside[clear])
    assert np.abs(img["depth"][got] - t.reshape(H, W)[got]).max() <= TOL_DEPTH_M
    assert np.abs(img["bary"][got] - b.reshape(H, W, 3)[got]).max() <= 1e-4


# ---- noise ------------------------------------------------------------------------------------
def _wall(raster, z, tilt_deg=0.0, axis="y"):
    """A huge rectangle through (0, 0, z), its normal tilted by tilt_deg about the y (or x) axis."""
    t = np.radians(tilt_deg)
    if axis == "y":
        hu, hv = 50 * np.array([np.cos(t), 0, -np.sin(t)]), np.array([0.0, 50.0, 0.0])
    else:
        hu, hv = np.array([50.0, 0.0, 0.0]), 50 * np.array([0, np.cos(t), -np.sin(t)])
    raster.set_mesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3)))
    raster.set_planes([PlaneRect((0.0, 0.0, z), hu, hv)])
    raster.render_fields()
    normal = np.cross(hu, hv)
    return raster.depth.to_numpy(), normal / np.linalg.norm(normal)


def _incidence(normal):
    rays = _pixel_rays().reshape(H, W, 3)
    c = np.abs(rays @ normal) / np.linalg.norm(rays, axis=-1)
    return np.arccos(np.clip(c, 0, 1))


def _noisy(noise, raster, frame=0, **opts):
    noise.set_options(tn.NoiseOptions(**opts))
    noise.apply(raster, frame)
    return noise.depth.to_numpy()


INTERIOR = (slice(2, H - 2), slice(2, W - 2))


@pytest.mark.parametrize("z", [1.0, 2.0, 3.0])
@pytest.mark.parametrize("depth_scale", [1000.0, 0.0], ids=["mm", "float"])
def test_axial_sigma_on_walls(raster, noise, z, depth_scale):
    clean, normal = _wall(raster, z)
    theta = _incidence(normal)
    out = _noisy(noise, raster, frame=5, seed=11, depth_scale=depth_scale)
    valid = (out > 0)[INTERIOR]
    diff = (out - clean)[INTERIOR][valid].astype(np.float64)
    sig2 = tn.np_axial_sigma(z, theta)[INTERIOR][valid] ** 2
    q2 = (1.0 / depth_scale) ** 2 / 12 if depth_scale else 0.0
    want = np.sqrt(sig2.mean() + q2)
    assert valid.sum() > 0.95 * valid.size
    assert abs(diff.std() / want - 1) <= TOL_SIGMA_REL
    assert abs(diff.mean()) <= 4 * want / np.sqrt(valid.sum())     # unbiased
    if depth_scale:
        assert np.abs(out[out > 0] * depth_scale - np.round(out[out > 0] * depth_scale)).max() <= 1e-3


def test_noise_matches_numpy_twins_per_pixel(raster, noise):
    """Away from edges, the device noise is z + σ(z, θ)·g(seed, frame, pixel) with the twins' g."""
    seed, frame, rate = 1234567, 42, 0.02
    clean, normal = _wall(raster, 2.0, tilt_deg=20.0)
    out = _noisy(noise, raster, frame=frame, seed=seed, depth_scale=0.0, dropout_rate=rate)
    pix = np.arange(H * W).reshape(H, W)
    key = tn.np_pixel_key(seed, frame, pix)
    kept = tn.np_uniform(key, tn.STREAM_DROPOUT) >= np.float32(rate)
    in_range = (clean > 0.4) & (clean < 4.5)
    sel = in_range & kept
    want = clean + tn.np_axial_sigma(clean, _incidence(normal)) * tn.np_gaussian(key, tn.STREAM_AXIAL_U1)
    assert np.array_equal(out[in_range] == 0, ~kept[in_range])
    assert np.abs(out[sel] - want[sel]).max() <= 4 * TOL_F32 * clean.max()


@pytest.mark.parametrize("tilt", [80.0, 30.0])
def test_grazing_angle_dropouts(raster, noise, tilt):
    clean, normal = _wall(raster, 2.0, tilt_deg=tilt, axis="x")
    theta = np.degrees(_incidence(normal))
    out = _noisy(noise, raster, seed=3, dropout_rate=0.005, depth_max=100.0)   # no range cut here
    ok = clean > 0.5
    grazing, facing = ok & (theta > 75.5), ok & (theta < 74.5)
    assert np.all(out[grazing] == 0)
    assert np.mean(out[facing] > 0) >= 0.99
    axis_rows = ok[int(CY) - 5:int(CY) + 6]           # rays near the optical axis: incidence ≈ tilt
    if tilt == 80.0:
        assert axis_rows.all() and np.all(out[int(CY) - 5:int(CY) + 6] == 0)
        assert grazing.sum() >= 0.3 * ok.sum()
    else:
        assert axis_rows.all() and np.mean(out[int(CY) - 5:int(CY) + 6] > 0) >= 0.99
        assert facing.sum() >= 0.99 * ok.sum() and ok.sum() > 0.9 * H * W


@pytest.mark.parametrize("rate", [0.005, 0.05])
def test_random_dropout_rate(raster, noise, rate):
    _wall(raster, 2.0)
    out = _noisy(noise, raster, frame=7, seed=99, dropout_rate=rate)
    frac = np.mean(out == 0)
    assert abs(frac - rate) <= 5 * np.sqrt(rate * (1 - rate) / out.size)


def test_range_limits(raster, noise):
    for z, expect_valid in ((0.35, 0.0), (4.7, 0.0), (4.0, 0.99), (0.45, 0.99)):
        _wall(raster, z)
        out = _noisy(noise, raster, seed=1, dropout_rate=0.0)
        assert np.mean(out > 0) >= expect_valid if expect_valid else np.all(out == 0), z
        assert np.all((out == 0) | ((out >= 0.4) & (out <= 4.5)))
    _wall(raster, 2.0)
    out = _noisy(noise, raster, seed=1, dropout_rate=0.0, depth_min=2.1, depth_max=3.0)
    assert np.mean(out == 0) > 0.99


def test_noise_none_is_clean_and_seeds_are_deterministic(raster, noise, scene):
    img = _render_scene(raster, scene)
    assert np.array_equal(_noisy(noise, raster, model="none"), img["depth"])
    a = _noisy(noise, raster, frame=3, seed=5)
    b = _noisy(noise, raster, frame=3, seed=5)
    other = tn.DepthNoise(W, H, tn.NoiseOptions(seed=5))
    other.apply(raster, 3)
    c = other.depth.to_numpy()
    assert np.array_equal(a, b) and np.array_equal(a, c)
    both = (a > 0) & (img["depth"] > 0)
    for d in (_noisy(noise, raster, frame=3, seed=6), _noisy(noise, raster, frame=4, seed=5)):
        assert np.mean(d[both] != a[both]) > 0.9
    # the numpy convenience gives the same image as the field path
    npy = tn.apply_noise(img["depth"], tn.NoiseOptions(seed=5), frame=3, normal=img["normal"],
                         intrinsics=(FX, FY, CX, CY), noise=other)
    assert np.array_equal(npy, a)


def test_edge_jitter_only_at_edges(raster, noise, scene):
    """With edge_jitter_prob = 1 every edge pixel reads the neighbour its hash picks, elsewhere nothing moves."""
    img = _render_scene(raster, scene)
    seed, frame = 8, 2
    base = dict(seed=seed, dropout_rate=0.0, depth_scale=0.0, edge_threshold=0.05, depth_max=100.0,
                max_incidence_deg=85.0)
    still = _noisy(noise, raster, frame=frame, edge_jitter_prob=0.0, **base)
    moved = _noisy(noise, raster, frame=frame, edge_jitter_prob=1.0, **base)
    d = img["depth"]
    p = np.pad(d, 1, mode="edge")
    edge = np.zeros((H, W), bool)
    for du, dv in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        q = p[1 + dv:1 + dv + H, 1 + du:1 + du + W]
        edge |= ((q > 0) != (d > 0)) | (np.abs(q - d) > 0.05)
    assert edge.sum() > 300
    assert np.array_equal(moved[~edge], still[~edge])
    # the source pixel of each edge pixel, from the numpy twin of the hash
    v, u = np.mgrid[0:H, 0:W]
    pick = (tn.np_hash4_u32(seed, frame, v * W + u, tn.STREAM_EDGE_DIR) % 8).astype(int)
    cell = pick + (pick >= 4)
    su = np.clip(u + cell % 3 - 1, 0, W - 1)
    sv = np.clip(v + cell // 3 - 1, 0, H - 1)
    src = d[sv, su]
    rays = _pixel_rays().reshape(H, W, 3)[sv, su]
    cos = np.abs(np.einsum("hwi,hwi->hw", img["normal"][sv, su], rays)) / np.linalg.norm(rays, axis=-1)
    theta = np.degrees(np.arccos(np.clip(cos, 0, 1)))
    clear = np.abs(theta - 85.0) > 0.01                    # float32 and float64 agree on the side
    expect_zero = (src == 0) | (theta > 85.0)
    assert np.array_equal((moved == 0)[edge & clear], expect_zero[edge & clear])
    valid = edge & ~expect_zero
    sigma = tn.np_axial_sigma(np.maximum(src, 0.4), np.radians(np.minimum(theta, 85.0)))
    assert np.all(np.abs(moved - src)[valid] <= 6 * sigma[valid])
    assert np.mean((moved != still)[edge]) > 0.3
    assert np.mean(np.abs(moved - src)[valid] < np.abs(moved - d)[valid]) > 0.2   # it took the neighbour


# ---- twins ------------------------------------------------------------------------------------
def _twin_inputs(kinds, m, rng):
    out = []
    for k in kinds:
        if k == "u32":
            x = rng.integers(0, 2**32, m, dtype=np.uint64).astype(np.uint32)
            x[:4] = [0, 1, 0xFFFFFFFF, 0x80000000]
            out.append(x)
        else:
            _, lo, hi = k
            x = rng.uniform(lo, hi, m).astype(np.float32)
            x[0], x[1] = lo, hi
            out.append(x)
    return out


@pytest.mark.parametrize("twin", tn.TWINS, ids=[t[0] for t in tn.TWINS])
def test_noise_twin_pair(twin):
    name, ti_fn, np_fn, kinds, out_kind, tol = twin
    m = 4099
    rng = np.random.default_rng(abs(hash(name)) % 2**32)
    xs = _twin_inputs(kinds, m, rng)
    dt = {"u32": ti.u32, "f32": ti.f32}
    ins = [ti.field(ti.u32 if k == "u32" else ti.f32, shape=m) for k in kinds]
    ins += [ins[0]] * (4 - len(ins))
    a0, a1, a2, a3 = ins
    out = ti.field(dt[out_kind], shape=m)
    nargs = len(kinds)

    @ti.kernel
    def run():
        for i in range(m):
            if ti.static(nargs == 1):
                out[i] = ti_fn(a0[i])
            elif ti.static(nargs == 2):
                out[i] = ti_fn(a0[i], a1[i])
            elif ti.static(nargs == 3):
                out[i] = ti_fn(a0[i], a1[i], a2[i])
            else:
                out[i] = ti_fn(a0[i], a1[i], a2[i], a3[i])

    for f, x in zip(ins, xs):
        f.from_numpy(x)
    run()
    got = out.to_numpy()
    ref = np.asarray(np_fn(*xs))
    assert got.shape == ref.shape
    if tol == 0.0:
        assert np.array_equal(got, ref.astype(got.dtype))
    else:
        assert np.abs(got - ref).max() <= tol * max(1.0, np.abs(ref).max())
    assert len(np.unique(got)) > m // 2          # not a constant


def test_hash_rng_is_uniform_and_gaussian():
    pix = np.arange(200000)
    key = tn.np_pixel_key(7, 3, pix)
    u = tn.np_uniform(key, 0)
    assert abs(u.mean() - 0.5) <= 5 * np.sqrt(1 / 12 / u.size)
    assert np.histogram(u, 10, (0, 1))[0].min() >= 0.97 * u.size / 10
    g = tn.np_gaussian(key, 0)
    assert abs(g.std() - 1) <= 0.01 and abs(g.mean()) <= 0.01
    assert abs(np.corrcoef(g[:-1], g[1:])[0, 1]) <= 0.01        # neighbouring pixels independent
    assert abs(np.corrcoef(g, tn.np_gaussian(key, 2))[0, 1]) <= 0.01   # streams independent
    assert abs(np.corrcoef(g, tn.np_gaussian(tn.np_pixel_key(7, 4, pix), 0))[0, 1]) <= 0.01   # frames
