"""Benchmark: Taichi compilation on the first frames — per kernel, from an empty kernel cache.

    python benchmarks/compile_times.py --arch cpu [--seq SEQ] [--frames 3]

Runs the full system (``Reconstructor``, body on, "track") on the first frames of a sequence
(default: a generated 640×480 wave of ``--frames`` frames) with Taichi's offline cache in a new
empty folder (``--cache-dir`` to reuse one), and times every kernel call that compiled a new
instance: its first call's seconds (compilation, plus one run) summed per kernel. Prints each
frame's seconds and the kernels that took longest. A kernel change that makes the first frame
much slower to compile shows here on a CPU, before any GPU time is spent (LLVM compiles both
backends; the GPU's can be slower still).
"""

import argparse
import collections
import pathlib
import sys
import tempfile
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--seq", default=None, help="an existing sequence (else one is generated)")
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--size", default="640x480", help="of the generated sequence")
    ap.add_argument("--cache-dir", default=None, help="Taichi's offline cache (default: a new empty folder)")
    ap.add_argument("--top", type=int, default=20)
    args = ap.parse_args(argv)
    import os

    cache = args.cache_dir or tempfile.mkdtemp(prefix="tifusion_kcache_")
    os.environ["TI_OFFLINE_CACHE_FILE_PATH"] = cache
    from taichi.lang import kernel_impl

    first_calls = []
    original = kernel_impl.Kernel.__call__

    def timed(self, *a, **kw):
        before = len(self.compiled_kernels)
        t0 = time.perf_counter()
        out = original(self, *a, **kw)
        if len(self.compiled_kernels) != before:
            first_calls.append((self.func.__qualname__, time.perf_counter() - t0))
        return out

    kernel_impl.Kernel.__call__ = timed
    import taichi as ti

    import tifusion
    from tifusion import Reconstructor
    from tifusion.config import Config
    from tifusion.io import open_sequence

    tifusion.init(args.arch)
    seq_path = args.seq
    if seq_path is None:
        from tifusion.synth.scene import SynthOptions, generate

        w, h = (int(x) for x in args.size.split("x"))
        seq_path = pathlib.Path(tempfile.mkdtemp(prefix="tifusion_ct_")) / "seq"
        generate(seq_path, SynthOptions(frames=args.frames, width=w, height=h, motion="wave"), progress=False)
    seq = open_sequence(seq_path)
    rec = Reconstructor(Config(), model="builtin", intrinsics=seq.intrinsics, body=True, body_mode="track")
    frame_s = []
    for i, fr in enumerate(seq.frames()):
        if i >= args.frames:
            break
        t0 = time.perf_counter()
        rec.process(fr)
        ti.sync()
        frame_s.append(time.perf_counter() - t0)
    per = collections.Counter()
    for name, s in first_calls:
        per[name] += s
    print(f"\nfirst frames from an empty kernel cache ({cache}), arch {args.arch}")
    print("frames: " + ", ".join(f"{i}: {s:.1f} s" for i, s in enumerate(frame_s)))
    print(f"{len(first_calls)} kernel instances compiled; their first calls {sum(s for _, s in first_calls):.1f} s in all")
    print("| kernel | first calls, s (compilation + one run) |\n|---|---:|")
    for name, s in per.most_common(args.top):
        print(f"| {name} | {s:.2f} |")
    rec.release()


if __name__ == "__main__":
    main(sys.argv[1:])
