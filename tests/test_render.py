"""Offline GGUI rendering: silhouettes against ray casting, orientation, point sprites, PNG files.

The references are independent of GGUI: a float64 Moller-Trumbore ray caster over the same
triangles, the analytic silhouette of a sphere, and the pinhole projection u = fx x / z + cx
written out here. The camera's principal point is the image centre ((W - 1) / 2, (H - 1) / 2 in
OpenCV's pixel-centre convention) and fx = fy, the one case GGUI's camera draws exactly.
"""

import os
import subprocess
import sys
import textwrap
import warnings

import numpy as np
import pytest
import trimesh

from tifusion import render

W, H = 160, 120
FX = FY = 110.0
CX, CY = (W - 1) / 2.0, (H - 1) / 2.0
BACKGROUND = (0.0, 0.0, 0.0)

# Named tolerances.
IOU_MIN = 0.98           # silhouette against ray casting: 0.999 seen; half a pixel of shift gives ~0.95
CENTROID_TOL_PX = 1.5    # blob / silhouette centroid against the pinhole projection, pixels
RADIUS_TOL_PX = 1.0      # sqrt(area / pi) of a point's disc against fy * r / z, pixels
TOL_GEOM = 1e-9          # float64 camera geometry


@pytest.fixture(scope="module")
def renderer(taichi_runtime):
    if not render.vulkan_available():
        pytest.skip("no Vulkan device: GGUI cannot render (apt-get install mesa-vulkan-drivers libvulkan1)")
    r = render.OfflineRenderer(W, H, background=BACKGROUND)
    yield r
    r.close()


@pytest.fixture(scope="module")
def camera():
    return render.camera_from_intrinsics(FX, FY, CX, CY, W, H)


def _pixel_rays():
    """Unit-depth ray directions through every pixel centre, row-major (H * W, 3), OpenCV frame."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    return np.stack([(u - CX) / FX, (v - CY) / FY, np.ones_like(u)], axis=-1).reshape(-1, 3)


def _ray_cast_labels(triangles, labels, dirs, chunk=1024):
    """Label of the nearest triangle hit by each ray from the origin (0 = miss); float64 Moller-Trumbore."""
    v0, v1, v2 = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    e1, e2 = v1 - v0, v2 - v0
    s = -v0                                  # ray origin (0, 0, 0) minus v0
    q = np.cross(s, e1)                      # (T, 3)
    t_num = np.einsum("tk,tk->t", e2, q)
    out = np.zeros(dirs.shape[0], dtype=np.int64)
    for a in range(0, dirs.shape[0], chunk):
        d = dirs[a:a + chunk]
        p = np.cross(d[:, None, :], e2[None, :, :])          # (C, T, 3)
        det = np.einsum("tk,ctk->ct", e1, p)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        u = np.einsum("tk,ctk->ct", s, p) * inv
        v = (d @ q.T) * inv
        t = t_num[None, :] * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9)
        t = np.where(hit, t, np.inf)
        k = np.argmin(t, axis=1)
        found = np.isfinite(t[np.arange(len(d)), k])
        out[a:a + chunk] = np.where(found, labels[k], 0)
    return out.reshape(H, W)


def _pinhole(p):
    p = np.asarray(p, dtype=np.float64)
    return np.array([FX * p[0] / p[2] + CX, FY * p[1] / p[2] + CY])


def _iou(a, b):
    return np.logical_and(a, b).sum() / max(np.logical_or(a, b).sum(), 1)


def _erode(mask, r):
    """Binary erosion by a (2r + 1) square: True where the whole neighbourhood is True."""
    padded = np.pad(mask, r, constant_values=False)
    out = np.ones_like(mask)
    for dy in range(2 * r + 1):
        for dx in range(2 * r + 1):
            out &= padded[dy:dy + mask.shape[0], dx:dx + mask.shape[1]]
    return out


def _centroid(mask):
    ys, xs = np.nonzero(mask)
    return np.array([xs.mean(), ys.mean()])


SPHERE_CENTER = (-0.1, 0.05, 1.5)
SPHERE_RADIUS = 0.25
BOX_CENTER = (0.38, -0.22, 1.3)   # right of (+x) and above (-y) the sphere
BOX_SIZE = 0.16


@pytest.fixture(scope="module")
def two_objects():
    """An icosphere (red) and a box (green) up and to the right of it, as one mesh, with labels."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=SPHERE_RADIUS)
    sphere.apply_translation(SPHERE_CENTER)
    box = trimesh.creation.box(extents=(BOX_SIZE,) * 3)
    box.apply_translation(BOX_CENTER)
    vertices = np.vstack([sphere.vertices, box.vertices]).astype(np.float32)
    faces = np.vstack([sphere.faces, box.faces + len(sphere.vertices)])
    colors = np.vstack([np.tile([1.0, 0.0, 0.0], (len(sphere.vertices), 1)),
                        np.tile([0.0, 1.0, 0.0], (len(box.vertices), 1))]).astype(np.float32)
    face_labels = np.concatenate([np.full(len(sphere.faces), 1), np.full(len(box.faces), 2)])
    labels = _ray_cast_labels(vertices[faces].astype(np.float64), face_labels, _pixel_rays())
    return dict(vertices=vertices, faces=faces, colors=colors, labels=labels)


def test_camera_from_intrinsics_matches_opencv_frame(camera):
    assert camera.eye == (0.0, 0.0, 0.0) and camera.target == (0.0, 0.0, 1.0) and camera.up == (0.0, -1.0, 0.0)
    assert abs(np.radians(camera.fov_deg) - 2 * np.arctan(H / (2 * FY))) <= TOL_GEOM
    fx, fy, cx, cy = camera.intrinsics(W, H)
    np.testing.assert_allclose([fx, fy, cx, cy], [FX, FY, CX, CY], atol=TOL_GEOM)
    # A posed camera: project() must agree with the pinhole of the world point moved into the camera.
    angle = np.radians(30.0)
    rot = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rot, (0.2, -0.1, 0.3)
    posed = render.camera_from_intrinsics(FX, FY, CX, CY, W, H, cam_to_world=pose)
    world = np.array([[0.1, 0.2, 1.7], [-0.3, -0.1, 2.2]])
    in_cam = (world - pose[:3, 3]) @ rot
    uv, z = posed.project(world, W, H)
    np.testing.assert_allclose(uv, [_pinhole(p) for p in in_cam], atol=1e-6)
    np.testing.assert_allclose(z, in_cam[:, 2], atol=TOL_GEOM)


def test_off_centre_principal_point_warns():
    with pytest.warns(UserWarning, match="principal point"):
        render.camera_from_intrinsics(FX, FY, CX + 5.0, CY, W, H)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        render.camera_from_intrinsics(FX, FY, W / 2.0, H / 2.0, W, H)   # half a pixel off is tolerated


def test_mesh_silhouette_matches_ray_casting(renderer, camera, two_objects):
    img = renderer.render_mesh(two_objects["vertices"], two_objects["faces"], colors=two_objects["colors"],
                               camera=camera, lighting=render.Lighting.flat())
    assert img.shape == (H, W, 3) and img.dtype == np.uint8
    labels = two_objects["labels"]
    drawn = img.max(axis=2) > 0
    assert drawn.any() and not drawn.all()
    assert _iou(drawn, labels > 0) >= IOU_MIN
    # Each object where the ray caster sees it: red sphere, green box (per-vertex colours).
    red = (img[..., 0] > 127) & (img[..., 1] < 128)
    green = (img[..., 1] > 127) & (img[..., 0] < 128)
    assert _iou(red, labels == 1) >= IOU_MIN
    assert _iou(green, labels == 2) >= IOU_MIN
    # Orientation: the box (+x, -y of the sphere) is drawn right of and above the sphere.
    box_c, sphere_c = _centroid(green), _centroid(red)
    assert box_c[0] > W / 2 + 20 and box_c[1] < H / 2 - 10
    assert box_c[0] > sphere_c[0] + 30 and box_c[1] < sphere_c[1] - 15
    np.testing.assert_allclose(box_c, _centroid(labels == 2), atol=CENTROID_TOL_PX)


def test_shaded_mesh_differs_from_background_and_is_lit(renderer, camera, two_objects):
    img = renderer.render_mesh(two_objects["vertices"], two_objects["faces"], camera=camera,
                               colors=(0.9, 0.9, 0.9), background=(0.1, 0.2, 0.3))
    bg = np.array([0.1, 0.2, 0.3]) * 255
    labels = two_objects["labels"]
    outside = labels == 0
    inside = labels == 1
    # Background pixels away from any silhouette are exactly the background colour.
    far = _erode(outside, 2)
    np.testing.assert_allclose(img[far].astype(float), np.broadcast_to(bg, img[far].shape), atol=1.0)
    assert np.abs(img[inside].astype(float) - bg).max(axis=1).min() > 10
    # Headlight: the sphere's centre faces the light and is brighter than its rim.
    u, v = np.rint(_pinhole(SPHERE_CENTER)).astype(int)
    rim = _erode(inside, 1) & ~_erode(inside, 3)
    assert img[v, u].astype(int).sum() > img[rim].astype(int).sum(axis=1).mean() + 30


def test_points_land_where_they_project(renderer, camera):
    pts = np.array([[0.4, 0.0, 1.6],      # right of centre
                    [-0.3, -0.3, 1.8],    # left, and up (smaller y)
                    [0.0, 0.25, 1.2]],    # below
                   dtype=np.float32)
    colors = np.eye(3, dtype=np.float32)
    for radius in (0.04, np.array([0.05, 0.03, 0.04], np.float32)):
        img = renderer.render_points(pts, colors=colors, radius=radius, camera=camera,
                                     lighting=render.Lighting.flat())
        r = np.broadcast_to(radius, (3,))
        centres = []
        for k in range(3):
            mask = (img[..., k] > 127) & (np.delete(img, k, axis=2).max(axis=2) < 128)
            assert mask.any(), f"point {k} not drawn"
            c = _centroid(mask)
            centres.append(c)
            np.testing.assert_allclose(c, _pinhole(pts[k]), atol=CENTROID_TOL_PX)
            expected_r = FY * r[k] / pts[k, 2]
            assert abs(np.sqrt(mask.sum() / np.pi) - expected_r) <= RADIUS_TOL_PX
        assert (img.max(axis=2) > 0).sum() < 0.2 * W * H
        assert centres[0][0] > W / 2 + 15 and centres[1][0] < W / 2 - 15   # +x to the right
        assert centres[1][1] < H / 2 - 10 and centres[2][1] > H / 2 + 10  # smaller y higher up


def test_mesh_and_points_share_the_depth_test(renderer, camera):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=SPHERE_RADIUS)
    sphere.apply_translation((0.0, 0.0, 1.5))
    pts = np.array([[0.0, 0.0, 2.2],      # behind the sphere: hidden
                    [0.05, 0.0, 1.1],     # in front of it: drawn over it
                    [0.45, 0.3, 2.2]],    # behind, but beside it: drawn
                   dtype=np.float32)
    img = renderer.render(camera, mesh=render.MeshLayer(sphere.vertices, sphere.faces, colors=(0.5, 0.5, 0.5)),
                          points=render.PointLayer(pts, colors=np.eye(3, dtype=np.float32), radius=0.06),
                          lighting=render.Lighting.flat())
    pure = [(img[..., k] > 200) & (np.delete(img, k, axis=2).max(axis=2) < 60) for k in range(3)]
    assert not pure[0].any()
    assert pure[1].sum() > 10 and pure[2].sum() > 10
    np.testing.assert_allclose(_centroid(pure[1]), _pinhole(pts[1]), atol=CENTROID_TOL_PX)
    grey = (np.abs(img.astype(int) - 128).max(axis=2) <= 2)
    assert grey.sum() > 500


def test_fields_grow_only_when_needed_and_reuse_is_exact(renderer, camera):
    small = trimesh.creation.box(extents=(0.3, 0.2, 0.25))
    small.apply_translation((0.1, 0.05, 1.4))
    first = renderer.render_mesh(small.vertices, small.faces, camera=camera)
    cap_small = (renderer.cap_v, renderer.cap_f)
    fields_small = renderer.mesh_vertices

    big = trimesh.creation.icosphere(subdivisions=4, radius=0.3)
    big.apply_translation((-0.05, 0.0, 1.5))
    assert len(big.vertices) > cap_small[0] and len(big.faces) > cap_small[1]
    img_big = renderer.render_mesh(big.vertices, big.faces, camera=camera, lighting=render.Lighting.flat())
    assert renderer.cap_v >= len(big.vertices) and renderer.cap_f >= len(big.faces)
    assert renderer.mesh_vertices is not fields_small
    # The big sphere against its analytic silhouette: a pixel ray passes within r of the centre.
    c = np.array([-0.05, 0.0, 1.5])
    d = _pixel_rays()
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    dist = np.linalg.norm(np.cross(d, -c[None, :]), axis=1)
    assert _iou(img_big.max(axis=2) > 0, (dist < 0.3).reshape(H, W)) >= IOU_MIN

    fields_big = renderer.mesh_vertices
    again = renderer.render_mesh(small.vertices, small.faces, camera=camera)
    assert renderer.mesh_vertices is fields_big   # no re-allocation below capacity
    np.testing.assert_array_equal(again, first)   # nothing of the bigger mesh is left over

    few = np.array([[0.0, 0.0, 1.5]], np.float32)
    one = renderer.render_points(few, camera=camera, radius=0.05)
    many = np.random.default_rng(7).uniform([-0.5, -0.4, 1.5], [0.5, 0.4, 2.5], (5000, 3)).astype(np.float32)
    renderer.render_points(many, camera=camera, radius=0.01)
    assert renderer.cap_p >= 5000
    np.testing.assert_array_equal(renderer.render_points(few, camera=camera, radius=0.05), one)


def test_orbit_cameras_circle_the_centre(renderer):
    centre = np.array([0.05, -0.1, 1.6])
    cams = render.orbit_cameras(centre, 1.2, 4, elevation_deg=20.0, fov_deg=40.0, size=(W, H))
    up = np.array([0.0, -1.0, 0.0])
    for k, cam in enumerate(cams):
        off = np.asarray(cam.eye) - centre
        assert abs(np.linalg.norm(off) - 1.2) <= 1e-9
        assert abs(np.degrees(np.arcsin(off @ up / 1.2)) - 20.0) <= 1e-9
        np.testing.assert_allclose(cam.target, centre, atol=TOL_GEOM)
    first = np.asarray(cams[0].eye) - centre
    assert first[2] < 0 and abs(first[0]) < 1e-9          # view 0 from the capturing camera's side
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.2)
    sphere.apply_translation(centre)
    for cam in cams:
        img = renderer.render_mesh(sphere.vertices, sphere.faces, camera=cam)
        np.testing.assert_allclose(_centroid(img.max(axis=2) > 0), [CX, CY], atol=CENTROID_TOL_PX)
    with pytest.raises(ValueError, match="160x120"):
        renderer.render_mesh(sphere.vertices, sphere.faces, camera=render.orbit_cameras(centre, 1.0, 1, size=(64, 48))[0])


def test_save_png_roundtrip_and_atomic(tmp_path, monkeypatch):
    import cv2

    rng = np.random.default_rng(3)
    image = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    path = tmp_path / "frame.png"
    render.save_png(path, image)
    back = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(back[..., ::-1], image)       # RGB in, RGB out
    before = path.read_bytes()

    def failing_fsync(fd):
        raise OSError("disk full")

    monkeypatch.setattr(os, "fsync", failing_fsync)
    with pytest.raises(OSError, match="disk full"):
        render.save_png(path, 255 - image)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frame.png"]   # no temporary file left
    with pytest.raises(ValueError):
        render.save_png(path, image.astype(np.float64))
    assert path.read_bytes() == before

    depth = rng.integers(0, 65535, (H, W), dtype=np.uint16)
    render.save_png(tmp_path / "depth.png", depth)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "depth.png"), cv2.IMREAD_UNCHANGED), depth)


def test_one_open_renderer_survives_reset_and_leaves_no_files(tmp_path, taichi_runtime):
    """In a child process: a second renderer is refused while one is open; the open one refuses
    to draw after ti.reset and closes cleanly then; a new one draws and is destroyed at exit;
    the process exits 0 and GGUI's imgui.ini never lands in the working directory."""
    if not render.vulkan_available():
        pytest.skip("no Vulkan device: GGUI cannot render (apt-get install mesa-vulkan-drivers libvulkan1)")
    script = textwrap.dedent(f"""
        import numpy as np, taichi as ti, tifusion
        from tifusion import render
        tifusion.init({taichi_runtime!r})
        cam = render.LookAtCamera()
        p = np.array([[0.0, 0.0, 2.0]])
        first = render.OfflineRenderer(64, 48)
        try:
            render.OfflineRenderer(80, 60)
            raise SystemExit("a second open renderer was allowed")
        except RuntimeError as exc:
            assert "still open" in str(exc)
        first.render_points(p, camera=cam, radius=0.2)
        ti.reset()
        tifusion.init({taichi_runtime!r})
        try:
            first.render_points(p, camera=cam)
            raise SystemExit("drew after reset")
        except RuntimeError as exc:
            assert "reset" in str(exc)
        first.close()
        first.close()
        fresh = render.OfflineRenderer(80, 60)   # left open: destroyed at exit
        img = fresh.render_points(p, camera=cam, radius=0.2)
        assert (img.max(axis=2) > 0).sum() > 50
        print("child ok")
    """)
    res = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    assert "child ok" in res.stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == []
