"""Body tracking accuracy of ``tifusion.Reconstructor`` on synthetic sequences (not a timing).

    python benchmarks/eval_tracking.py [--motions wave,turn,squat,walk] [--frames 150]
        [--size 320x240] [--modes track,refine] [--arch cpu|cuda|auto] [--json OUT.json]

Each motion's sequence is generated with the defaults of ``SynthOptions`` (garment, held object,
floor, wall, Kinect noise, BODY_25 keypoints); ``walk`` is the CMU clip 131_01 read from
``--mocap`` (skipped when absent). Each ``--modes`` entry is a ``Reconstructor.body_mode``
("track": the body fitted to each frame warm-started from the last; "refine": the body refined
on the fused live surfels; "track+refine": both). Per sequence and mode it prints the metrics of
BodyFusionVicon (the mean over frames of the per-frame maximum joint error), the mean joint
error, the worst frame's maximum (cm), the refits, and the fused model's surface error: the
median distance of the final live surfels to the GT body mesh (mm; the garment and the held
object sit off the body, so this includes their offsets).
"""

import argparse
import json
import pathlib
import sys
import tempfile
import time

import numpy as np

DEFAULT_MOCAP = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data" / "mocap" / "cmu_scaled_131_01.bvh"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--motions", default="wave,turn,squat,walk")
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--modes", default="track")
    ap.add_argument("--arch", default="auto", choices=["auto", "cuda", "cpu"])
    ap.add_argument("--mocap", default=str(DEFAULT_MOCAP), help="BVH of the walk")
    ap.add_argument("--work", default=None, help="folder for the generated sequences (default: a temp dir)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    import tifusion
    from tifusion import SMPLModel
    from tifusion.config import Config
    from tifusion.io import open_sequence
    from tifusion.metrics import point_mesh_distance
    from tifusion.reconstructor import Reconstructor
    from tifusion.synth.scene import SynthOptions, generate

    import taichi as ti

    tifusion.init(arch=args.arch, debug=False)
    w, h = (int(v) for v in args.size.split("x"))
    body = SMPLModel.builtin()
    work = pathlib.Path(args.work or tempfile.mkdtemp(prefix="tifusion_track_"))
    rows = []
    for motion in args.motions.split(","):
        opts = dict(frames=args.frames, width=w, height=h, fx=525.0 * w / 640, fy=525.0 * h / 480)
        if motion == "walk":
            if not pathlib.Path(args.mocap).is_file():
                print(f"walk: no clip at {args.mocap}: skipped", file=sys.stderr)
                continue
            opts["bvh"] = str(args.mocap)
        else:
            opts["motion"] = motion
        path = work / f"{motion}_{args.frames}_{w}x{h}"
        if not (path / "gt.npz").is_file():
            generate(path, SynthOptions(**opts), model=body, progress=False)
        seq = open_sequence(path)
        gt = seq.gt()
        for mode in args.modes.split(","):
            r = Reconstructor(Config(), body, seq.intrinsics, body_mode=mode)
            t0 = time.perf_counter()
            try:
                r.run(seq)
                arr = r.body_arrays()
                live = r.live_surfels()["position"].astype(np.float64)
            finally:
                r.release()
            wall = time.perf_counter() - t0
            where = {int(i): t for t, i in enumerate(gt["frame_index"])}
            idx = [where[int(f)] for f in arr["frames"]]
            err = 100.0 * np.linalg.norm(arr["joints"] - gt["joints"][idx], axis=2)     # (T, K) cm
            t_last = idx[-1]
            gt_body = body.forward(gt["betas"], gt["poses"][t_last], gt["trans"][t_last])
            sample = live[:: max(1, len(live) // 2000)]
            surf = 1e3 * point_mesh_distance(sample, gt_body.vertices.astype(np.float64), body.faces)
            row = {"motion": motion, "mode": mode, "frames": int(len(idx)),
                   "mean_of_max_cm": float(err.max(1).mean()), "mean_cm": float(err.mean()),
                   "worst_max_cm": float(err.max()), "frames_over_10cm": int((err.max(1) > 10.0).sum()),
                   "refits": int(sum(1 for s in arr["status"][1:] if s == "reinitialised")),
                   "surface_median_mm": float(np.median(surf)), "s_per_frame": wall / max(len(idx), 1)}
            rows.append(row)
            print(json.dumps(row), flush=True)
    print(f"\nbody tracking — {ti.lang.impl.current_cfg().arch}, {time.strftime('%Y-%m-%d')}, "
          f"{args.frames} frames {w}x{h}")
    print(f"{'motion':8s} {'mode':13s} {'mean max cm':>11s} {'mean cm':>8s} {'worst cm':>9s} {'>10cm':>6s} "
          f"{'refits':>6s} {'surf mm':>8s} {'s/frame':>8s}")
    for r in rows:
        print(f"{r['motion']:8s} {r['mode']:13s} {r['mean_of_max_cm']:11.2f} {r['mean_cm']:8.2f} "
              f"{r['worst_max_cm']:9.2f} {r['frames_over_10cm']:6d} {r['refits']:6d} "
              f"{r['surface_median_mm']:8.2f} {r['s_per_frame']:8.2f}")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
