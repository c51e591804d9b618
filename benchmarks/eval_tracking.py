"""Body tracking accuracy of ``tifusion.Reconstructor`` on synthetic sequences (not a timing).

    python benchmarks/eval_tracking.py [--motions wave,turn,squat,walk] [--frames 150]
        [--size 320x240] [--modes track,refine] [--arch cpu|cuda|auto] [--json OUT.json]

Each motion's sequence is generated with the defaults of ``SynthOptions`` (garment, held object,
floor, wall, Kinect noise, BODY_25 keypoints); ``walk`` is the CMU clip 131_01 read from
``--mocap`` (skipped when absent); ``cut`` is the forced failure: 30 frames of the wave, 10
frames of empty depth, then the person in another pose (the ``arms`` motion from its arms-up
phase), reporting where the body was fitted again and the first frame back within 5 cm (run in
the first of ``--modes``). Each ``--modes`` entry is a ``Reconstructor.body_mode`` ("joint": θ
and t solved inside the warp field's Gauss–Newton solve; "track": the surfel core with the body
fitted to each frame warm-started from the last, the two independent; "refine": the body
refined on the fused live surfels; "track+refine": both). A "track" run also yields the
ablation without the warp field, row "body-only": its body is the body tracked alone (it never
reads the surfels), with the posed body mesh as the model for the surface error. Per sequence and mode it prints the metrics of
BodyFusionVicon (the mean over frames of the per-frame maximum joint error), the mean joint
error, the worst frame's maximum (cm), the refits (over all joints, and again over the "core"
joints: without the finger, thumb and toe ends, ``END_JOINTS``), and the fused model's surface error: the
median distance of the final live surfels to the GT body mesh (mm; the garment and the held
object sit off the body, so this includes their offsets), and "gt->model": the median distance
from the last frame's GT surface samples (person and garment, ``gt.npz`` ``surface_points``) to
the nearest live surfel (for "body-only": to the posed body mesh), which background surfels do
not affect. With ``--work DIR`` the sequences stay there for the next run, and each run leaves
``final_MOTION_MODE_WxH.npz`` in it: the final live surfels, the posed body vertices, the visible GT
samples, and per frame the joint errors (T, K) cm, the tracked joints (T, K, 3) m and the status.
"""

import argparse
import json
import pathlib
import sys
import tempfile
import time

import numpy as np

#: Joints at the ends of the hands and feet (finger, thumb and toe ends of the built-in skeleton):
#: the "core" metrics leave them out, as a marker set on the wrists and ankles would.
END_JOINTS = ("FingerBase", "HandFinger1", "Thumb", "ToeBase")
DEFAULT_MOCAP = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data" / "mocap" / "cmu_scaled_131_01.bvh"


def _visible(points, depth, intr, tol: float = 0.02):
    """The points (M, 3) camera frame, metres, that the depth map (H, W) metres shows: projected
    inside the image onto a measurement within ``tol`` of their depth."""
    z = points[:, 2]
    ok = z > 0.1
    u = np.round(intr.fx * points[:, 0] / np.where(ok, z, 1.0) + intr.cx).astype(np.int64)
    v = np.round(intr.fy * points[:, 1] / np.where(ok, z, 1.0) + intr.cy).astype(np.int64)
    h, w = depth.shape
    ok &= (u >= 0) & (u < w) & (v >= 0) & (v < h)
    d = np.zeros(len(points))
    d[ok] = depth[v[ok], u[ok]]
    ok &= (d > 0) & (np.abs(d - z) <= tol)
    return points[ok]


def make_cut_sequence(out, first, second, before: int, gap: int, after: int, second_start: int):
    """A sequence with a cut: ``before`` frames of the sequence folder ``first``, ``gap`` frames of
    empty depth (no person), then ``after`` frames of ``second`` from its frame ``second_start``
    (the person back in another pose). Same camera for both. gt.npz joints are NaN in the gap."""
    import shutil

    import cv2

    out = pathlib.Path(out)
    if (out / "gt.npz").is_file():
        return out
    for sub in ("depth", "color", "mask", "keypoints"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    shutil.copy(pathlib.Path(first) / "intrinsics.json", out / "intrinsics.json")
    g1, g2 = (dict(np.load(pathlib.Path(d) / "gt.npz")) for d in (first, second))
    plan = [(first, t) for t in range(before)] + [(None, None)] * gap + \
           [(second, second_start + t) for t in range(after)]
    joints, poses, trans = [], [], []
    for idx, (src, t) in enumerate(plan):
        name = f"{idx:06d}"
        if src is None:
            depth = cv2.imread(str(pathlib.Path(first) / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
            cv2.imwrite(str(out / "depth" / f"{name}.png"), np.zeros_like(depth))
            joints.append(np.full_like(g1["joints"][0], np.nan))
            poses.append(np.full_like(g1["poses"][0], np.nan))
            trans.append(np.full(3, np.nan))
            continue
        src = pathlib.Path(src)
        for sub, ext in (("depth", "png"), ("color", "png"), ("mask", "png"), ("keypoints", "json")):
            f = src / sub / f"{t:06d}.{ext}"
            if f.is_file():
                shutil.copy(f, out / sub / f"{name}.{ext}")
        g = g1 if src == pathlib.Path(first) else g2
        joints.append(g["joints"][t])
        poses.append(g["poses"][t])
        trans.append(g["trans"][t])
    gt = {k: v for k, v in g1.items() if k not in ("joints", "poses", "trans", "frame_index", "surface_points",
                                                   "object_pose")}
    gt.update(joints=np.array(joints), poses=np.array(poses), trans=np.array(trans),
              frame_index=np.arange(len(plan)))
    np.savez(out / "gt.npz", **gt)
    return out


def _config(overrides):
    """The default Config with ``SECTION.KEY=VALUE`` overrides (as ``tifusion reconstruct --set``)."""
    from tifusion.config import Config

    cfg = Config()
    for item in overrides:
        key, _, value = item.partition("=")
        cfg.set(key.strip(), value.strip())
    return cfg


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--motions", default="wave,turn,squat,walk")
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--modes", default="track")
    ap.add_argument("--arch", default="auto", choices=["auto", "cuda", "cpu"])
    ap.add_argument("--mocap", default=str(DEFAULT_MOCAP), help="BVH of the walk")
    ap.add_argument("--work", default=None, help="folder for the generated sequences (default: a temp dir)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="a configuration override for every run (e.g. body_fit.track_iterations=12)")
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
    from scipy.spatial import cKDTree

    tifusion.init(arch=args.arch, debug=False)
    w, h = (int(v) for v in args.size.split("x"))
    body = SMPLModel.builtin()
    work = pathlib.Path(args.work or tempfile.mkdtemp(prefix="tifusion_track_"))
    rows = []
    for motion in args.motions.split(","):
        opts = dict(frames=args.frames, width=w, height=h)   # SynthOptions scales its 525 px to the size
        if motion == "cut":
            # 30 frames of the wave, 10 empty frames, then the arms sequence from its arms-up phase
            parts = {}
            for name, m in (("wave", "wave"), ("arms", "arms")):
                pp = work / f"cut_part_{name}_{w}x{h}"
                if not (pp / "gt.npz").is_file():
                    generate(pp, SynthOptions(frames=90, width=w, height=h, motion=m), model=body, progress=False)
                parts[name] = pp
            path = make_cut_sequence(work / f"cut_{w}x{h}", parts["wave"], parts["arms"], before=30, gap=10,
                                     after=30, second_start=60)
            seq = open_sequence(path)
            gt = seq.gt()
            cut_mode = args.modes.split(",")[0]
            r = Reconstructor(_config(args.set), body, seq.intrinsics, body_mode=cut_mode)
            try:
                r.run(seq)
                arr = r.body_arrays()
            finally:
                r.release()
            where = {int(i): t for t, i in enumerate(gt["frame_index"])}
            back = 40                                          # the first frame with the person again
            rec = {int(f): (str(st), float(100 * np.linalg.norm(j - gt["joints"][where[int(f)]], axis=1).mean()))
                   for f, st, j in zip(arr["frames"], arr["status"], arr["joints"]) if np.isfinite(
                       gt["joints"][where[int(f)]]).all()}
            refit = [f for f in sorted(rec) if f >= back and rec[f][0] == "reinitialised"]
            ok = [f for f in sorted(rec) if f >= back and rec[f][1] <= 5.0]
            row = {"motion": "cut", "mode": cut_mode, "return_frame": back,
                   "refit_at": refit[0] if refit else None, "first_within_5cm": ok[0] if ok else None,
                   "errors_after_return_cm": [round(rec[f][1], 2) for f in sorted(rec) if back <= f < back + 10],
                   "status_after_return": [rec[f][0] for f in sorted(rec) if back <= f < back + 10]}
            rows.append(row)
            print(json.dumps(row), flush=True)
            continue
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
            r = Reconstructor(_config(args.set), body, seq.intrinsics, body_mode=mode)
            t0 = time.perf_counter()
            try:
                r.run(seq)
                arr = r.body_arrays()
                live = r.live_surfels()["position"].astype(np.float64)
                body_vertices = np.asarray(r.body_mesh()[0], np.float64)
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
            # The other direction, against what the camera saw: the GT surface samples of the last
            # frame (person and garment) that its depth map shows (projected within 2 cm of the
            # measured depth) to the nearest live surfel (background surfels do not count).
            gt_pts = _visible(gt["surface_points"][t_last].astype(np.float64), seq[len(seq) - 1].depth,
                              seq.intrinsics)
            gt_to_model = 1e3 * cKDTree(live).query(gt_pts)[0]
            np.savez_compressed(work / f"final_{motion}_{mode}_{w}x{h}.npz", live=live.astype(np.float32),
                                body=body_vertices.astype(np.float32), gt_visible=gt_pts.astype(np.float32),
                                joint_error_cm=err.astype(np.float32), frames=np.asarray(arr["frames"]),
                                status=np.asarray(arr["status"]), joints=arr["joints"].astype(np.float32),
                                joint_names=np.asarray(body.joint_names))
            core = np.array([not any(n.endswith(e) for e in END_JOINTS) for n in body.joint_names])
            ec = err[:, core]
            row = {"motion": motion, "mode": mode, "frames": int(len(idx)),
                   "mean_of_max_cm": float(err.max(1).mean()), "mean_cm": float(err.mean()),
                   "worst_max_cm": float(err.max()), "frames_over_10cm": int((err.max(1) > 10.0).sum()),
                   "core_mean_of_max_cm": float(ec.max(1).mean()), "core_mean_cm": float(ec.mean()),
                   "core_worst_max_cm": float(ec.max()), "core_frames_over_10cm": int((ec.max(1) > 10.0).sum()),
                   "worst_joint": str(body.joint_names[int(np.argmax(err.max(0)))]),
                   "refits": int(sum(1 for s in arr["status"][1:] if s == "reinitialised")),
                   "surface_median_mm": float(np.median(surf)),
                   "gt_to_model_median_mm": float(np.median(gt_to_model)), "s_per_frame": wall / max(len(idx), 1)}
            rows.append(row)
            print(json.dumps(row), flush=True)
            if mode == "track":
                # The ablation without the warp field: "track"'s body never reads the surfels, so the
                # body tracked alone is this run's body; its model is the posed body mesh.
                bs = 1e3 * point_mesh_distance(body_vertices[:: max(1, len(body_vertices) // 2000)],
                                               gt_body.vertices.astype(np.float64), body.faces)
                gb = 1e3 * point_mesh_distance(gt_pts, body_vertices, body.faces)
                row = dict(row, mode="body-only", surface_median_mm=float(np.median(bs)),
                           gt_to_model_median_mm=float(np.median(gb)))
                rows.append(row)
                print(json.dumps(row), flush=True)
    print(f"\nbody tracking — {ti.lang.impl.current_cfg().arch}, {time.strftime('%Y-%m-%d')}, "
          f"{args.frames} frames {w}x{h}")
    print(f"{'motion':8s} {'mode':13s} {'mean max cm':>11s} {'mean cm':>8s} {'worst cm':>9s} {'>10cm':>6s} "
          f"{'refits':>6s} {'surf mm':>8s} {'gt->model mm':>12s} {'s/frame':>8s}   core: {'mean max':>8s} {'mean':>6s} {'worst':>6s} "
          f"{'>10cm':>6s}")
    for r in rows:
        if r["motion"] == "cut":
            print(f"cut      person back at frame {r['return_frame']}: refitted at {r['refit_at']}, first frame "
                  f"within 5 cm mean {r['first_within_5cm']}; errors {r['errors_after_return_cm']}")
            continue
        print(f"{r['motion']:8s} {r['mode']:13s} {r['mean_of_max_cm']:11.2f} {r['mean_cm']:8.2f} "
              f"{r['worst_max_cm']:9.2f} {r['frames_over_10cm']:6d} {r['refits']:6d} "
              f"{r['surface_median_mm']:8.2f} {r['gt_to_model_median_mm']:12.2f} {r['s_per_frame']:8.2f}         {r['core_mean_of_max_cm']:8.2f} "
              f"{r['core_mean_cm']:6.2f} {r['core_worst_max_cm']:6.2f} {r['core_frames_over_10cm']:6d}")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
