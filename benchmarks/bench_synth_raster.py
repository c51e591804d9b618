"""Synthetic-frame benchmark: rasterising the built-in body plus a floor and a back wall at 640×480,
with Kinect-like noise and the generator's read-back, in frames per second.

    python benchmarks/bench_synth_raster.py --arch cuda [--json OUT.json]

The body (``SMPLModel.builtin()``, posed) stands about 2.5 m in front of the camera; the floor
and the back wall are analytic rectangles. Each row is the median over ``--repeats`` batches of
``--inner`` back-to-back frames followed by one ``ti.sync()``, divided by ``--inner``, after
warm-up; ``latency`` times single synced frames. Rows, each including the ones above it:

- raster: ``DepthRasterizer.render_fields()`` (one launch);
- + noise: ``DepthNoise.apply()`` (one launch);
- + read-back: noisy depth, colour and label images to numpy (what every generated frame needs),
  by ``DepthRasterizer.read_back`` (one launch into reused arrays);
- + ground truth: triangle ids and barycentrics to numpy as well (instead of the row above);
- numpy vertices in: "+ read-back" with posed vertices and normals uploaded from numpy each frame;
- the "+ read-back" row done by three ``to_numpy`` calls instead, for comparison.

The target is ≥ 200 frames/s (≤ 5 ms) for the "+ read-back" row on the CUDA device.
"""

import argparse
import json
import platform
import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))  # benchmarks/timing.py
from timing import time_calls as _time_calls  # noqa: E402

WIDTH, HEIGHT = 640, 480
FX = FY = 525.0
CX, CY = (WIDTH - 1) / 2, (HEIGHT - 1) / 2
TARGET_FPS = 200.0


def time_calls(fn, sync, inner, repeats, warmup=3):
    """(throughput ms, latency ms) medians; see ``benchmarks/timing.py``."""
    return _time_calls(fn, sync, inner, repeats, warmup, latency_repeats=repeats * 2)


def body_scene(model, rng):
    """Posed body in the camera frame (OpenCV: y down, z forward) 2.5 m away, its colours and labels, and the planes."""
    from tifusion.synth.raster import LABEL_CLOTHING, LABEL_PERSON, PlaneRect

    pose = rng.normal(0, 0.15, 3 * model.num_joints)
    pose[:3] = 0.0
    out = model.forward(rng.normal(0, 0.5, model.num_betas), pose, None)
    flip = np.array([1.0, -1.0, -1.0])            # the body's y-up, front-facing +z frame → camera frame
    verts = out.vertices * flip + np.array([0.0, 0.0, 2.5])
    normals = out.normals * flip
    faces = model.faces
    lower = verts[faces].mean(1)[:, 1] > verts[:, 1].mean()
    labels = np.where(lower, LABEL_CLOTHING, LABEL_PERSON).astype(np.int32)
    colors = np.where((verts[:, 1] > verts[:, 1].mean())[:, None], [0.2, 0.3, 0.6], [0.85, 0.65, 0.55])
    colors = colors * (0.9 + 0.1 * np.sin(verts[:, :1] * 40))
    foot = float(verts[:, 1].max())
    planes = [PlaneRect((0.0, foot, 3.0), (3.0, 0.0, 0.0), (0.0, 0.0, 3.0), (0.55, 0.5, 0.45)),
              PlaneRect((0.0, foot - 1.5, 4.0), (3.0, 0.0, 0.0), (0.0, 1.5, 0.0), (0.8, 0.8, 0.75))]
    return verts, normals, faces, colors, labels, planes


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", default="cuda", choices=["cuda", "cpu", "auto"])
    ap.add_argument("--inner", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=11)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    import taichi as ti

    import tifusion
    from tifusion.synth.noise import DepthNoise, NoiseOptions
    from tifusion.synth.raster import DepthRasterizer

    arch = tifusion.init(args.arch)
    device_name = platform.processor() or platform.machine()
    if arch == "cuda":
        try:
            import torch

            device_name = torch.cuda.get_device_name(0)
        except Exception:
            device_name = "CUDA device"
    rng = np.random.default_rng(3)
    model = tifusion.SMPLModel.builtin()
    verts, normals, faces, colors, labels, planes = body_scene(model, rng)

    rast = DepthRasterizer(WIDTH, HEIGHT, max_vertices=len(verts), max_faces=len(faces), max_planes=4)
    rast.set_intrinsics(FX, FY, CX, CY)
    img = rast.render(verts, faces, colors=colors, normals=normals, face_labels=labels, planes=planes)
    noise = DepthNoise(WIDTH, HEIGHT, NoiseOptions(seed=1))
    frame = [0]

    def raster():
        rast.render_fields()

    def raster_noise():
        rast.render_fields()
        noise.apply(rast, frame[0])
        frame[0] += 1

    buffers = {}

    def with_readback():
        raster_noise()
        return rast.read_back(depth=noise.depth, out=buffers)

    def with_gt():
        raster_noise()
        return rast.read_back(depth=noise.depth, ground_truth=True, out=buffers)

    def with_to_numpy():
        raster_noise()
        return noise.depth.to_numpy(), rast.color.to_numpy(), rast.label.to_numpy()

    def numpy_in():
        rast.set_mesh(vertices=verts, normals=normals)
        return with_readback()

    cases = [("raster", raster), ("+ noise", raster_noise), ("+ read-back depth/colour/label", with_readback),
             ("+ ground truth tri_id/bary", with_gt), ("numpy vertices in + read-back", numpy_in),
             ("(read-back by 3 to_numpy calls)", with_to_numpy)]
    rows = []
    for name, fn in cases:
        thr, lat = time_calls(fn, ti.sync, args.inner, args.repeats)
        rows.append(dict(case=name, ms=thr, latency_ms=lat, fps=1e3 / thr))

    covered = int((img["tri_id"] >= 0).sum())
    print(f"\nsynthetic frame benchmark — {device_name} ({arch}), {time.strftime('%Y-%m-%d')}")
    print(f"  {WIDTH}x{HEIGHT}, body {len(verts)} vertices / {len(faces)} triangles covering {covered} px, "
          f"{len(planes)} planes; target ≥ {TARGET_FPS:.0f} frames/s with read-back")
    print(f"{'case':36s} {'ms/frame':>9s} {'latency':>9s} {'frames/s':>9s}")
    for r in rows:
        print(f"{r['case']:36s} {r['ms']:9.3f} {r['latency_ms']:9.3f} {r['fps']:9.1f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(dict(arch=arch, device=device_name, width=WIDTH, height=HEIGHT,
                           triangles=int(len(faces)), rows=rows), fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
