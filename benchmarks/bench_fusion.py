"""Fusion benchmark: per-stage times of the body-free surfel pipeline on a synthetic person sequence.

    python benchmarks/bench_fusion.py --arch cuda [--frames 60] [--size 640x480] [--motion wave]
                                      [--noise kinect] [--seq EXISTING_SEQ] [--json OUT.json]

Prints per-stage medians (preprocess, rigid ICP, GN + PCG, fusion, graph update, total),
frames per second, surfel and node counts, Taichi kernel launches per frame (counted by
wrapping ``Kernel.__call__``), host reads of fields per frame, and a memory table: the surfel
model (surfels + graph at their capacities) against a TSDF volume covering the same bounding box
at 5 mm voxels (4-byte TSDF + 4-byte weight per voxel, the volumetric baseline).

Prints per-stage medians (upload, preprocess, ...). Stage times sync the device after each stage
(``SurfelFusion(profile=True)``), so each stage also pays its Python launch overhead and a
drained pipeline; every other frame therefore runs without those syncs, and its median total
(``total_unsynced``) is the frame time a user sees (launches overlap device work).
``--synced-only`` syncs every frame; ``--no-profile`` times whole frames only. The first
``--warmup`` frames (kernel compilation) are left out of the medians.
"""

import argparse
import json
import os
import pathlib
import statistics
import sys
import tempfile
import time

import numpy as np


class LaunchCounter:
    """Counts Taichi kernel launches and field host reads while ``on``, the seconds the host
    spent blocked in those reads and in ``ti.sync`` (``wait_s``: the device's backlog at each
    wait; the rest of a frame's wall time is the host's own work, launches included), and the
    seconds it spent inside the launch calls (``launch_s``: argument handling and the enqueueing
    of each task; the rest of its own work is the package's Python and numpy). ``wait_by_site``:
    the blocked seconds by the read's or sync's caller ("file.py:function"), to tell which read
    waits for the device."""

    def __init__(self):
        import taichi
        from taichi.lang import kernel_impl
        from taichi.lang.matrix import MatrixField
        from taichi.lang.field import ScalarField

        self.launches = self.reads = 0
        self.wait_s = self.launch_s = 0.0
        self.wait_by_site = {}
        self.on = False
        call = kernel_impl.Kernel.__call__
        counter = self
        clock = time.perf_counter
        taichi_dir = os.path.dirname(taichi.__file__)

        def counted_call(kself, *a, **k):
            if not counter.on:
                return call(kself, *a, **k)
            counter.launches += 1
            t0 = clock()
            try:
                return call(kself, *a, **k)
            finally:
                counter.launch_s += clock() - t0

        kernel_impl.Kernel.__call__ = counted_call
        try:
            from tifusion.fields.oriented import FastKernel
        except ImportError:               # an older build of the package (a baseline)
            FastKernel = None
        if FastKernel is not None:        # fast launches do not pass through Kernel.__call__
            fast_launch = FastKernel._launch

            def timed_launch(fself, launch, args):
                if not counter.on:
                    return fast_launch(fself, launch, args)
                counter.launches += 1
                t0 = clock()
                try:
                    return fast_launch(fself, launch, args)
                finally:
                    counter.launch_s += clock() - t0

            FastKernel._launch = timed_launch

        def timed(orig, is_read):
            def wrapper(*a, **k):
                if not counter.on:
                    return orig(*a, **k)
                if is_read:
                    counter.reads += 1
                counter.on = False
                t0 = time.perf_counter()
                try:
                    return orig(*a, **k)
                finally:
                    dt = time.perf_counter() - t0
                    counter.wait_s += dt
                    f = sys._getframe(1)
                    while f.f_back is not None and f.f_code.co_filename.startswith(taichi_dir):
                        f = f.f_back          # Taichi's own callers (a field write reads too)
                    code = f.f_code
                    site = f"{os.path.basename(code.co_filename)}:{code.co_name}"
                    counter.wait_by_site[site] = counter.wait_by_site.get(site, 0.0) + dt
                    counter.on = True
            return wrapper

        for cls in (ScalarField, MatrixField):
            for name in ("__getitem__", "to_numpy"):
                setattr(cls, name, timed(getattr(cls, name), True))
        taichi.sync = timed(taichi.sync, False)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", default="cuda", choices=["cuda", "cpu", "auto"])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--motion", default="wave")
    ap.add_argument("--noise", default="kinect", choices=["kinect", "none"])
    ap.add_argument("--seq", default=None, help="an existing sequence (else one is generated)")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--no-profile", action="store_true", help="no per-stage syncs on any frame")
    ap.add_argument("--synced-only", action="store_true",
                    help="sync every frame's stages (default: every other frame runs unsynced)")
    ap.add_argument("--progress", action="store_true", help="print each frame's time as it ends")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    import taichi as ti

    import tifusion
    from tifusion.config import Config
    from tifusion.io import open_sequence
    from tifusion.surfel_fusion import SurfelFusion

    arch = tifusion.init(args.arch)
    device = "cpu"
    try:
        import torch

        if torch.cuda.is_available():
            device = torch.cuda.get_device_name(0)
    except Exception:
        pass
    seq_path = args.seq
    if seq_path is None:
        from tifusion.synth.scene import SynthOptions, generate

        w, h = (int(x) for x in args.size.split("x"))
        seq_path = pathlib.Path(tempfile.mkdtemp(prefix="tifusion_bench_")) / "seq"
        t0 = time.perf_counter()
        generate(seq_path, SynthOptions(frames=args.frames, width=w, height=h, motion=args.motion,
                                        noise=args.noise), progress=False)
        print(f"generated {args.frames} frames ({w}x{h}) in {time.perf_counter() - t0:.1f} s")
    seq = open_sequence(seq_path)
    cfg = Config()
    fusion = SurfelFusion(cfg, seq.intrinsics, profile=not args.no_profile)
    counter = LaunchCounter()
    rows, launches, reads, unsynced, waits = [], [], [], [], []
    for i, fr in enumerate(seq.frames(prefetch=4)):
        if i >= args.frames:
            break
        # Alternate frames skip the per-stage syncs: their totals are the pipelined frame time.
        plain = args.no_profile or (not args.synced_only and i % 2 == 1)
        fusion.profile = not plain
        counter.launches = counter.reads = 0
        counter.wait_s = 0.0
        counter.on = True
        t_frame = time.perf_counter()
        info = fusion.process(fr)
        counter.on = False
        if args.progress:
            print(f"frame {i}: {1e3 * (time.perf_counter() - t_frame):.1f} ms, surfels {info.get('surfels')}",
                  flush=True)
        if i >= args.warmup:
            (unsynced if plain else rows).append(info)
            launches.append(counter.launches)
            reads.append(counter.reads)
            if plain:
                waits.append(1e3 * counter.wait_s)
    stages = ["upload", "preprocess", "rigid_icp", "warp_solve", "fusion", "graph", "total"]
    if not rows:
        rows = unsynced
    med = {s: statistics.median([r[s] for r in rows if s in r]) for s in stages if any(s in r for r in rows)}
    if unsynced and not args.no_profile:
        med["total_unsynced"] = statistics.median([r["total"] for r in unsynced])
    last = rows[-1]
    # memory: the surfel model at capacity vs a TSDF over the live model's bounding box at 5 mm
    live = fusion.live_surfels()["position"]
    lo, hi = live.min(0), live.max(0)
    vox = np.ceil((hi - lo) / 0.005).astype(int) + 1
    tsdf_mb = float(np.prod(vox)) * 8 / 2**20
    per_surfel = 4 * (4 * 4) + 4 + 4 * 2 + 16 + 16 + 4 + 16 + 16     # records, colour, times, nodes, body
    surfel_mb = cfg.capacity.surfels * per_surfel / 2**20
    node_mb = cfg.capacity.nodes * (12 * 2 + 32 + 32 + 4) / 2**20
    print(f"\nfusion benchmark — {device} ({arch}), {time.strftime('%Y-%m-%d')}, {len(rows)} frames "
          f"after {args.warmup} warm-up, {seq.intrinsics.width}x{seq.intrinsics.height}")
    print(f"{'stage':14s} {'median ms':>10s}")
    for s, v in med.items():
        print(f"{s:14s} {v:10.3f}")
    head = med.get("total_unsynced", med["total"])
    print(f"frames/s {1e3 / head:.1f} (from {'the unsynced' if 'total_unsynced' in med else 'the'} total); surfels {last['surfels']}, nodes {last['nodes']}; "
          f"kernel launches per frame {statistics.median(launches):.0f}, host reads per frame "
          f"{statistics.median(reads):.0f}")
    if waits:
        w = statistics.median(waits)
        print(f"unsynced frames: the host blocked {w:.3f} ms a frame in its reads and syncs (the device's "
              f"backlog there), busy {head - w:.3f} ms (its own work, launches included)")
    print(f"memory: surfel model at capacity {surfel_mb + node_mb:.1f} MB "
          f"({cfg.capacity.surfels} surfels, {cfg.capacity.nodes} nodes); TSDF over the live bounding box "
          f"{vox[0]}x{vox[1]}x{vox[2]} at 5 mm: {tsdf_mb:.1f} MB")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(dict(device=device, arch=arch, medians=med, launches=launches, reads=reads,
                           surfels=last["surfels"], nodes=last["nodes"], tsdf_mb=tsdf_mb,
                           host_blocked_ms_unsynced=statistics.median(waits) if waits else None,
                           surfel_model_mb=surfel_mb + node_mb), fh, indent=1)
    ti.sync()
    return 0


if __name__ == "__main__":
    sys.exit(main())
