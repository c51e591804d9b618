"""Kernel-level profile of the body-free engine: the Taichi kernels that take the device time.

    python benchmarks/profile_fusion.py --arch cuda [--frames 20] [--size 640x480]

Runs ``SurfelFusion`` on a generated synthetic sequence with Taichi's kernel profiler on and
prints, for the frames after the warm-up, Taichi's table of kernels (offloaded tasks: each
top-level loop of a kernel is one) sorted by total device time, with call counts.
"""

import argparse
import pathlib
import sys
import tempfile


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", default="cuda", choices=["cuda", "cpu"])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=4)
    ap.add_argument("--size", default="640x480")
    args = ap.parse_args(argv)

    import taichi as ti

    import tifusion
    from tifusion.config import Config
    from tifusion.io import open_sequence
    from tifusion.surfel_fusion import SurfelFusion
    from tifusion.synth.scene import SynthOptions, generate

    tifusion.init(args.arch, kernel_profiler=True, log_level=ti.ERROR)
    w, h = (int(x) for x in args.size.split("x"))
    path = pathlib.Path(tempfile.mkdtemp(prefix="tifusion_prof_")) / "seq"
    generate(path, SynthOptions(frames=args.frames, width=w, height=h), progress=False)
    seq = open_sequence(path)
    fusion = SurfelFusion(Config(), seq.intrinsics)
    for i, fr in enumerate(seq):
        if i == args.warmup:
            ti.sync()
            ti.profiler.clear_kernel_profiler_info()
        fusion.process(fr)
    ti.sync()
    n = args.frames - args.warmup
    print(f"kernel profile over {n} frames ({w}x{h}, {args.arch}): totals over those frames")
    ti.profiler.print_kernel_profiler_info("count")
    return 0


if __name__ == "__main__":
    sys.exit(main())
