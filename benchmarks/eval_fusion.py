"""Tracking accuracy of the body-free surfel pipeline on a synthetic sequence (not a timing).

    python benchmarks/eval_fusion.py [--motion squat] [--frames 60] [--size 320x240]
        [--noise none|kinect] [--speed 1] [--set section.key=value ...] [--arch cpu|cuda]

Generates a body-only sequence (no garment, no object, so the GT surface is the posed body
mesh), runs ``SurfelFusion`` and prints, every ``--every`` frames, the live surfels' distance to
the GT body surface (mean, median, 95th percentile, mm) with the surfel and node counts.
"""

import argparse
import pathlib
import sys
import tempfile

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--motion", default="squat")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--noise", default="none", choices=["none", "kinect"])
    ap.add_argument("--speed", type=float, default=1.0)
    ap.add_argument("--every", type=int, default=5)
    ap.add_argument("--samples", type=int, default=500, help="live surfels measured per report")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--arch", default="auto", choices=["auto", "cuda", "cpu"])
    args = ap.parse_args(argv)

    import tifusion
    from tifusion import SMPLModel
    from tifusion.config import Config
    from tifusion.io import open_sequence
    from tifusion.metrics import point_mesh_distance
    from tifusion.surfel_fusion import SurfelFusion
    from tifusion.synth.scene import SynthOptions, generate

    import taichi as ti

    tifusion.init(args.arch, log_level=ti.ERROR)
    w, h = (int(x) for x in args.size.split("x"))
    body = SMPLModel.builtin()
    out = pathlib.Path(tempfile.mkdtemp(prefix="tifusion_eval_")) / "seq"
    generate(out, SynthOptions(frames=args.frames, width=w, height=h, motion=args.motion, speed=args.speed,
                               noise=args.noise, clothes=False, object=False), model=body, progress=False)
    seq = open_sequence(out)
    gt = seq.gt()
    cfg = Config()
    for item in args.set:
        key, value = item.split("=", 1)
        cfg.set(key, value)
    fusion = SurfelFusion(cfg, seq.intrinsics)
    print(f"{'frame':>5s} {'surfels':>8s} {'nodes':>6s} {'mean mm':>8s} {'median':>7s} {'p95':>7s}")
    means = []
    for t, fr in enumerate(seq):
        info = fusion.process(fr)
        if t % args.every == args.every - 1 or t == args.frames - 1:
            live = fusion.live_surfels()["position"].astype(np.float64)
            verts = body.forward(gt["betas"], gt["poses"][t], gt["trans"][t]).vertices
            d = 1e3 * point_mesh_distance(live[:: max(1, len(live) // args.samples)], verts, body.faces)
            means.append(d.mean())
            print(f"{t:5d} {info['surfels']:8d} {info['nodes']:6d} {d.mean():8.2f} {np.median(d):7.2f} "
                  f"{np.percentile(d, 95):7.2f}", flush=True)
    print(f"mean over reports {np.mean(means):.2f} mm; last {means[-1]:.2f} mm; reinitialisations "
          f"{fusion.reinit_log}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
