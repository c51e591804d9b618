"""Frame composites, MP4 files, turntables and ``tifusion render`` (tifusion.video).

The scene is analytic, so every expectation has an independent reference: a sphere of surfels
(Fibonacci samples with their exact normals) in front of the camera, its depth image ray-cast in
numpy, the pinhole projection u = fx x / z + cx written out here. Rendering needs Vulkan (lavapipe
on a CPU machine); those tests skip without it, as tests/test_render.py does. The MP4 writer's
own tests need only OpenCV.
"""

import json
import subprocess
import sys
import textwrap

import cv2
import numpy as np
import pytest

from tifusion import render, video
from tifusion.io import Intrinsics, SequenceWriter
from tifusion.reconstruct import surfels_ply_bytes
from conftest import assert_one_line_error

W, H = 96, 72
F = 80.0
INTR = Intrinsics(width=W, height=H, fx=F, fy=F, cx=(W - 1) / 2.0, cy=(H - 1) / 2.0, depth_scale=1000.0, fps=10.0)
SPHERE_C = np.array([0.05, -0.02, 1.5])
SPHERE_R = 0.3
SURFEL_R = 0.012          # metres: discs of 6 px at 1.5 m, so the sampled sphere has no holes

# Named tolerances.
IOU_MIN = 0.9             # drawn surfels against the ray-cast silhouette (discs overhang the rim by ~r)
CENTROID_TOL_PX = 1.5     # silhouette centroids against the pinhole projection, pixels
NORMAL_RGB_TOL = 12       # normal-shaded colour against 0.5 + 0.5 (nx, -ny, -nz), 8-bit levels
MP4_LEVEL_TOL = 8         # mean 8-bit level of a decoded mp4v frame against the frame written
VIEW_DIFF_MIN = 10.0      # mean absolute difference of two turntable views over their drawn pixels


def _fibonacci(n):
    i = np.arange(n) + 0.5
    phi = np.arccos(1.0 - 2.0 * i / n)
    theta = np.pi * (1.0 + 5.0 ** 0.5) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)


def _sphere_surfels(centre=SPHERE_C, n=6000, bump=False, color=(200, 40, 30)):
    normal = _fibonacci(n)
    pos = centre + SPHERE_R * normal
    if bump:   # a knob on the +x side (not symmetric about the turntable axis)
        knob = _fibonacci(800)
        pos = np.vstack([pos, centre + np.array([SPHERE_R, 0.0, 0.0]) + 0.1 * knob])
        normal = np.vstack([normal, knob])
    return {"position": pos.astype(np.float32), "normal": normal.astype(np.float32),
            "color": np.tile(np.array(color, np.uint8), (len(pos), 1)),
            "confidence": np.ones(len(pos), np.float32), "radius": np.full(len(pos), SURFEL_R, np.float32)}


def _sphere_depth(centre=SPHERE_C, intr=INTR):
    """Ray-cast depth (H, W) metres of the sphere, 0 where a ray misses it."""
    u, v = np.meshgrid(np.arange(intr.width, dtype=np.float64), np.arange(intr.height, dtype=np.float64))
    d = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], axis=-1)
    dn = d / np.linalg.norm(d, axis=-1, keepdims=True)
    b = dn @ centre
    disc = b * b - (centre @ centre - SPHERE_R ** 2)
    t = b - np.sqrt(np.maximum(disc, 0.0))
    return np.where(disc > 0, t * dn[..., 2], 0.0).astype(np.float32)


def _pinhole(p, intr=INTR):
    return np.array([intr.fx * p[0] / p[2] + intr.cx, intr.fy * p[1] / p[2] + intr.cy])


def _centroid(mask):
    ys, xs = np.nonzero(mask)
    return np.array([xs.mean(), ys.mean()])


def _iou(a, b):
    return np.logical_and(a, b).sum() / max(np.logical_or(a, b).sum(), 1)


def _video_fps(path):
    cap = cv2.VideoCapture(str(path))
    fps = cap.get(cv2.CAP_PROP_FPS)
    cap.release()
    return fps


def _video_frames(path):
    cap = cv2.VideoCapture(str(path))
    assert cap.isOpened(), path
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f[..., ::-1])
    cap.release()
    return count, frames


@pytest.fixture(scope="module")
def compositor(taichi_runtime):
    if not render.vulkan_available():
        pytest.skip("no Vulkan device: GGUI cannot render (apt-get install mesa-vulkan-drivers libvulkan1)")
    comp = video.FrameCompositor(INTR)
    yield comp
    comp.close()


def test_composite_shows_the_surfels_beside_the_depth(compositor):
    surfels = _sphere_surfels()
    depth = _sphere_depth()
    depth[30:34, :] = 0.0                  # a band without measurements across the sphere
    depth[20, 40] = np.nan                 # and one non-finite pixel
    renderer = compositor.renderer
    img = compositor.composite(surfels, depth)
    again = compositor.composite(surfels, depth)
    assert compositor.renderer is renderer                       # one window for every frame
    np.testing.assert_array_equal(again, img)
    assert img.shape == (H, 2 * W, 3) and img.dtype == np.uint8
    left, right = img[:, :W], img[:, W:]
    # depth half: coloured exactly where the depth is valid, black elsewhere
    valid = np.isfinite(depth) & (depth > 0)
    np.testing.assert_array_equal(right.max(axis=2) > 0, valid)
    near = np.unravel_index(np.argmin(np.where(valid, depth, np.inf)), depth.shape)
    far = np.unravel_index(np.argmax(np.where(valid, depth, -np.inf)), depth.shape)
    assert right[near][0] > right[near][2] and right[far][2] > right[far][0]      # near red, far blue
    # surfel half: the person region is drawn, the background stays background
    silhouette = _sphere_depth() > 0
    drawn = left.max(axis=2) > 0
    assert _iou(drawn, silhouette) >= IOU_MIN
    assert not drawn[:, :10].any() and not drawn[:5].any()
    np.testing.assert_allclose(_centroid(drawn), _pinhole(SPHERE_C), atol=CENTROID_TOL_PX)
    # normal shading: the centre faces the camera, n = (0, 0, -1) -> (0.5, 0.5, 1.0); the right
    # rim faces +x -> (1.0, 0.5, 0.5)
    u, v = np.rint(_pinhole(SPHERE_C)).astype(int)
    np.testing.assert_allclose(left[v, u], [127.5, 127.5, 255], atol=NORMAL_RGB_TOL)
    rim = SPHERE_C + np.array([0.96 * SPHERE_R, 0.0, -0.28 * SPHERE_R])
    ur, vr = np.rint(_pinhole(rim)).astype(int)
    n_rim = (rim - SPHERE_C) / SPHERE_R
    np.testing.assert_allclose(left[vr, ur], 255 * (0.5 + 0.5 * n_rim * [1, -1, -1]), atol=2 * NORMAL_RGB_TOL)


def test_colour_shading_and_body_overlay(compositor):
    import trimesh

    surfels = _sphere_surfels(color=(200, 40, 30))
    depth = _sphere_depth()
    compositor.shade = "color"
    try:
        plain = compositor.composite(surfels, depth)
        drawn = plain[:, :W].max(axis=2) > 0
        np.testing.assert_allclose(plain[:, :W][drawn], np.broadcast_to([200, 40, 30], (drawn.sum(), 3)), atol=1)
        box = trimesh.creation.box(extents=(0.16, 0.16, 0.16))
        centre = SPHERE_C + np.array([0.0, 0.1, -0.45])
        box.apply_translation(centre)
        over = compositor.composite(surfels, depth, (box.vertices, box.faces))
        _, mask = compositor.render_body((box.vertices, box.faces))
    finally:
        compositor.shade = "normal"
    np.testing.assert_allclose(_centroid(mask), _pinhole(centre), atol=CENTROID_TOL_PX)
    np.testing.assert_array_equal(over[:, :W][~mask], plain[:, :W][~mask])   # untouched off the body
    np.testing.assert_array_equal(over[:, W:], plain[:, W:])                 # depth half unchanged
    both = mask & drawn
    assert both.sum() > 50
    # blended, not replaced: the red of the surfels shows through the yellow body at alpha 0.4
    blended = over[:, :W][both].astype(int)
    assert (np.abs(blended - plain[:, :W][both]).max(axis=1) > 20).all()
    assert (blended[:, 0] >= 0.6 * 200 - 1).all()
    with pytest.raises(ValueError, match="color"):
        compositor.shade = "color"
        try:
            compositor.composite({k: v for k, v in surfels.items() if k != "color"}, depth)
        finally:
            compositor.shade = "normal"


def test_principal_point_offset_moves_the_picture(compositor):
    surfels = _sphere_surfels()
    shifted = Intrinsics(width=W, height=H, fx=F, fy=F, cx=INTR.cx + 6.0, cy=INTR.cy - 4.0)
    other = video.FrameCompositor(shifted, renderer=compositor.renderer)     # shares the window
    img = other.composite(surfels, _sphere_depth(intr=shifted))
    drawn = img[:, :W].max(axis=2) > 0
    np.testing.assert_allclose(_centroid(drawn), _pinhole(SPHERE_C, shifted), atol=CENTROID_TOL_PX)
    np.testing.assert_array_equal(img[:, W:].max(axis=2) > 0, _sphere_depth(intr=shifted) > 0)
    other.close()
    assert compositor.renderer is not None                                  # not closed by the borrower


def test_turntable_views_differ_and_frame_the_model(compositor):
    surfels = _sphere_surfels(bump=True)
    views = video.render_turntable(compositor, surfels, 4)
    assert len(views) == 4
    masks = [v.max(axis=2) > 0 for v in views]
    for m in masks:
        assert m.sum() > 0.05 * W * H
        assert not (m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any())   # the model fits
    # the knob sits on +x: right of the sphere from view 0 (the input camera's side), left of it
    # from view 2, half a turn on; so view 2's silhouette is view 0's mirrored, not view 0's own
    cam0 = video.turntable_cameras(surfels["position"], 4, (W, H))[0]
    (u_knob, _), (u_sphere, _) = cam0.project([SPHERE_C + [SPHERE_R + 0.05, 0, 0], SPHERE_C], W, H)[0]
    assert u_knob > u_sphere + 10
    assert _iou(masks[0], masks[2][:, ::-1]) >= IOU_MIN > _iou(masks[0], masks[2]) + 0.05
    assert _centroid(masks[0])[0] < (W - 1) / 2.0 < _centroid(masks[2])[0]
    for a in range(4):
        for b in range(a + 1, 4):
            both = masks[a] | masks[b]
            diff = np.abs(views[a].astype(int) - views[b].astype(int))[both].mean()
            assert diff > VIEW_DIFF_MIN, (a, b, diff)


def test_mp4_writer_round_trip_and_atomic(tmp_path, monkeypatch):
    path = tmp_path / "clip.mp4"
    levels = [20, 80, 140, 200, 250]
    with video.Mp4Writer(path, fps=12) as writer:
        for lv in levels:
            writer.write(np.full((21, 33, 3), lv, np.uint8))                # odd sizes: padded to 34x22
        with pytest.raises(ValueError, match="33x21"):
            writer.write(np.zeros((20, 33, 3), np.uint8))
        assert not path.exists()                                            # only the temporary file so far
    count, frames = _video_frames(path)
    assert count == len(levels) == len(frames)
    assert frames[0].shape == (22, 34, 3)
    for lv, f in zip(levels, frames):
        assert abs(f[:21, :33].mean() - lv) <= MP4_LEVEL_TOL
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.mp4"]
    before = path.read_bytes()
    with pytest.raises(RuntimeError, match="boom"):
        with video.Mp4Writer(path, fps=12) as writer:
            writer.write(np.zeros((22, 34, 3), np.uint8))
            raise RuntimeError("boom")
    assert path.read_bytes() == before                                     # an aborted video leaves the old file
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.mp4"]

    class Closed:
        def __init__(self, *a, **k):
            pass

        def isOpened(self):
            return False

        def release(self):
            pass

    monkeypatch.setattr(cv2, "VideoWriter", Closed)
    with pytest.raises(video.VideoWriterError, match="could not open") as info:
        video.Mp4Writer(tmp_path / "other.mp4").write(np.zeros((22, 34, 3), np.uint8))
    assert info.value.filename == str(tmp_path / "other.mp4")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.mp4"]


def test_depth_colour_map_range():
    d = np.array([[0.0, 1.0, 2.0, 3.0]], np.float32)
    rgb = video.colorize_depth(d, (1.0, 3.0))
    assert (rgb[0, 0] == 0).all() and (rgb[0, 1:].max(axis=1) > 0).all()
    assert rgb[0, 1, 0] > rgb[0, 1, 2] and rgb[0, 3, 2] > rgb[0, 3, 0]
    with pytest.raises(ValueError, match="far > near"):
        video.colorize_depth(d, (2.0, 2.0))
    np.testing.assert_allclose(video.normal_colors([[0.0, 0.0, -2.0]]), [[0.5, 0.5, 1.0]], atol=1e-6)


# ----------------------------------------------------------------------------------- tifusion render


FRAMES = (4, 5, 6)
CENTRES = {idx: SPHERE_C + np.array([0.04 * k, 0.0, 0.0]) for k, idx in enumerate(FRAMES)}


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    """A sequence of the moving sphere (frames 4-6) and the output folders of a run over it:
    ``saved`` with live/ PLYs per frame, ``final`` with surfels_live_final.ply only."""
    root = tmp_path_factory.mktemp("video_run")
    seq = root / "seq"
    with SequenceWriter(seq, INTR, fsync=False) as writer:
        for idx in FRAMES:
            writer.write_frame(idx, _sphere_depth(CENTRES[idx]))
    outs = {"direct": root / "direct"}
    for name in ("saved", "final"):
        out = root / name
        out.mkdir()
        # the "final" run names a sequence that has moved since: `--sequence` gives its place
        run = {"sequence": str(seq) if name == "saved" else "seq", "intrinsics": INTR.to_dict()}
        (out / "run.json").write_text(json.dumps(run))
        ref = _sphere_surfels(CENTRES[FRAMES[0]], bump=True)
        keys = ("position", "normal", "color", "confidence", "radius")
        (out / "surfels_ref.ply").write_bytes(surfels_ply_bytes(*(ref[k] for k in keys)))
        if name == "saved":
            (out / "live").mkdir()
            for idx in FRAMES:
                s = _sphere_surfels(CENTRES[idx])
                (out / "live" / f"surfels_live_{idx:05d}.ply").write_bytes(surfels_ply_bytes(*(s[k] for k in keys)))
        else:
            s = _sphere_surfels(CENTRES[FRAMES[-1]])
            (out / "surfels_live_final.ply").write_bytes(surfels_ply_bytes(*(s[k] for k in keys)))
            (out / "timings.json").write_text(json.dumps([{"index": i} for i in FRAMES] + [{"index": 7, "skipped": "x"}]))
        outs[name] = out
    return seq, outs


def test_render_command_writes_frames_videos_and_turntable(run_folder, taichi_runtime):
    """In a child process (the command starts Taichi itself and opens its own window)."""
    if not render.vulkan_available():
        pytest.skip("no Vulkan device")
    seq, outs = run_folder
    script = textwrap.dedent(f"""
        import sys
        from tifusion import cli
        a = cli.main(["render", {str(outs['saved'])!r}, "--turntable-views", "5", "--arch", {taichi_runtime!r},
                      "--quiet"])
        b = cli.main(["render", {str(outs['final'])!r}, "--turntable-views", "0", "--shade", "color",
                      "--fps", "5", "--sequence", {str(seq)!r}, "--arch", {taichi_runtime!r}, "--quiet"])
        # as a reconstruction loop calls it: live surfels without colours, the reference at the end
        import numpy as np, tifusion
        from tifusion.io import open_sequence
        from tifusion.run_files import read_surfels_ply
        from tifusion.video import RunRenderer
        seq = open_sequence({str(seq)!r})
        with RunRenderer(seq.intrinsics, {str(outs['direct'])!r}, turntable_views=3, fps=8) as rr:
            for frame in seq:
                s = read_surfels_ply({str(outs['saved'])!r} + f"/live/surfels_live_{{frame.index:05d}}.ply")
                rr.add_frame(frame.index, {{k: s[k] for k in ("position", "normal", "radius")}}, frame.depth)
            done = rr.finish(read_surfels_ply({str(outs['saved'])!r} + "/surfels_ref.ply"))
        assert done["frame_indices"] == {list(FRAMES)!r} and len(done["turntable"]) == 3, done
        sys.exit(10 * a + b)
    """)
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-4000:]
    r = outs["saved"] / "renders"
    names = sorted(p.name for p in (r / "frames").iterdir())
    assert names == [f"frame_{i:05d}.png" for i in FRAMES]
    for idx in FRAMES:
        img = cv2.imread(str(r / "frames" / f"frame_{idx:05d}.png"))[..., ::-1]
        assert img.shape == (H, 2 * W, 3)
        depth = _sphere_depth(CENTRES[idx])
        np.testing.assert_array_equal(img[:, W:].max(axis=2) > 0, depth > 0)
        np.testing.assert_allclose(_centroid(img[:, :W].max(axis=2) > 0), _pinhole(CENTRES[idx]),
                                   atol=CENTROID_TOL_PX)
    count, frames = _video_frames(r / "live.mp4")
    assert count == len(FRAMES) == len(frames) and frames[0].shape == (H, 2 * W, 3)
    assert abs(_video_fps(r / "live.mp4") - INTR.fps) <= 1e-6              # the sequence's rate by default
    views = sorted((r / "turntable").iterdir())
    assert [p.name for p in views] == [f"view_{k:03d}.png" for k in range(5)]
    imgs = [cv2.imread(str(p)) for p in views]
    assert all(i.shape == (H, W, 3) for i in imgs)
    assert np.abs(imgs[0].astype(int) - imgs[2].astype(int)).mean() > 1.0
    count, frames = _video_frames(r / "turntable.mp4")
    assert count == 5 == len(frames) and frames[0].shape == (H, W, 3)
    # without live/: the final model, at the last processed frame of timings.json, colour-shaded
    r = outs["final"] / "renders"
    assert sorted(p.name for p in (r / "frames").iterdir()) == [f"frame_{FRAMES[-1]:05d}.png"]
    img = cv2.imread(str(r / "frames" / f"frame_{FRAMES[-1]:05d}.png"))[..., ::-1]
    drawn = img[:, :W].max(axis=2) > 0
    np.testing.assert_allclose(img[:, :W][drawn], np.broadcast_to([200, 40, 30], (drawn.sum(), 3)), atol=1)
    assert _video_frames(r / "live.mp4")[0] == 1 and abs(_video_fps(r / "live.mp4") - 5.0) <= 1e-6
    assert not (r / "turntable").exists() and not (r / "turntable.mp4").exists()
    r = outs["direct"] / "renders"
    # the same pictures as `tifusion render` of the same files (turntable view 0 is the same for any N)
    for p in [*(r / "frames").iterdir(), r / "turntable" / "view_000.png"]:
        theirs = outs["saved"] / "renders" / p.relative_to(r)
        np.testing.assert_array_equal(cv2.imread(str(p)), cv2.imread(str(theirs)))
    assert _video_frames(r / "live.mp4")[0] == len(FRAMES) and _video_frames(r / "turntable.mp4")[0] == 3
    leftovers = [p for name in outs for p in outs[name].rglob(".*")]
    assert not leftovers, leftovers                                        # no temporary files left


def test_render_command_bad_inputs(run_folder, tmp_path, capsys):
    from tifusion import cli

    seq, outs = run_folder
    empty = tmp_path / "empty"
    empty.mkdir()
    moved = tmp_path / "moved"
    moved.mkdir()
    (moved / "run.json").write_text(json.dumps({"sequence": str(tmp_path / "gone"), "intrinsics": INTR.to_dict()}))
    stray = tmp_path / "stray"
    (stray / "live").mkdir(parents=True)
    (stray / "run.json").write_text(json.dumps({"sequence": str(seq), "intrinsics": INTR.to_dict()}))
    (stray / "live" / "surfels_live_00099.ply").write_bytes((outs["saved"] / "live" / "surfels_live_00004.ply").read_bytes())
    for argv, needles in (([str(empty)], ("run.json", "not the output folder")),
                          ([str(tmp_path / "nowhere")], ("run.json",)),
                          ([str(moved)], ("run.json", "gone")),
                          ([str(stray)], ("surfels_live_00099.ply", "frame 99")),
                          ([str(outs["saved"]), "--turntable-views", "-1"], ("--turntable-views",))):
        status = cli.main(["render", *argv, "--arch", "cpu"])
        assert_one_line_error(status, capsys.readouterr().err, needles, argv)
    assert not (empty / "renders").exists() and not (stray / "renders").exists()


def test_surfel_ply_reader(tmp_path):
    from tifusion.run_files import RunFilesError, read_surfels_ply

    s = _sphere_surfels(n=50)
    keys = ("position", "normal", "color", "confidence", "radius")
    path = tmp_path / "s.ply"
    path.write_bytes(surfels_ply_bytes(*(s[k] for k in keys)))
    back = read_surfels_ply(path)
    for k in keys:
        np.testing.assert_array_equal(back[k], s[k])
    for data, needle in ((b"ply\nformat ascii 1.0\nelement vertex 1\nend_header\n", "binary_little_endian"),
                         (b"PNG", "not a PLY"),
                         (path.read_bytes()[:-10], "truncated"),
                         (path.read_bytes().replace(b"property float radius", b"property float radiu_"), "radius")):
        (tmp_path / "bad.ply").write_bytes(data)
        with pytest.raises(RunFilesError, match=needle) as info:
            read_surfels_ply(tmp_path / "bad.ply")
        assert str(tmp_path / "bad.ply") in str(info.value)
