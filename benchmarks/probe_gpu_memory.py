"""Where the process's GPU memory goes: nvidia-smi's figure for this process at each stage.

    python benchmarks/probe_gpu_memory.py --seq SEQ [--device-memory-gb GB] [--stack-limit B] [--frames 6]

Stages: after ``ti.init`` and one trivial kernel (the CUDA context, Taichi's runtime and its
memory pool), after the ``Reconstructor`` is built (its fields), after the first frame (the
first-frame body fit: most kernels compiled and loaded), and after ``--frames`` frames. Run it
with ``CUDA_MODULE_LOADING=LAZY`` and without to see what loading every kernel's module costs.
Prints a table (MiB); the differences between rows are what each stage added.
"""

import argparse
import os
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from bench_pipeline import gpu_memory_mb  # noqa: E402


def _stack_limit(set_to=None):
    """The CUDA stack limit in bytes (``tifusion.fields.staging.cuda_stack_limit``), after
    setting it to ``set_to`` when given; None where the driver refused."""
    from tifusion.fields.staging import cuda_stack_limit

    try:
        return cuda_stack_limit(set_to)
    except RuntimeError:
        return None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seq", required=True)
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--device-memory-gb", type=float, default=None,
                    help="Taichi's CUDA pool, GB (default tifusion.runtime.CUDA_POOL_GB; 0.1: too small, a device assert)")
    ap.add_argument("--body-mode", default="track")
    ap.add_argument("--stack-limit", type=int, default=None,
                    help="set the CUDA per-thread stack limit (bytes) right after ti.init (the driver "
                         "reserves it for every resident thread of the card; kernels that need more grow it)")
    args = ap.parse_args(argv)

    import taichi as ti

    import tifusion
    from tifusion.config import Config
    from tifusion.io import open_sequence
    from tifusion.reconstructor import Reconstructor

    rows = []

    def mark(name):
        ti.sync()
        rows.append((name, gpu_memory_mb()))
        print(f"[probe] {name}: {rows[-1][1]} MiB", flush=True)     # as it goes: a run cut short keeps its rows

    from tifusion.runtime import CUDA_POOL_GB

    if args.device_memory_gb is None:
        args.device_memory_gb = CUDA_POOL_GB
    tifusion.init("cuda", device_memory_GB=args.device_memory_gb, cuda_stack_bytes=None)   # the driver default first
    probe = ti.field(ti.f32, shape=4)

    @ti.kernel
    def touch():
        for i in probe:
            probe[i] = i

    touch()
    mark(f"ti.init (pool {args.device_memory_gb} GB) + one kernel")
    print(f"CUDA per-thread stack limit after ti.init: {_stack_limit()} bytes")
    if args.stack_limit is not None:
        got = _stack_limit(args.stack_limit)
        mark(f"stack limit set to {args.stack_limit} B (reads {got})")
    seq = open_sequence(args.seq)
    rec = Reconstructor(Config(), model="builtin", intrinsics=seq.intrinsics, body=True, body_mode=args.body_mode)
    mark("Reconstructor built")
    for i, fr in enumerate(seq.frames(prefetch=2)):
        if i >= args.frames:
            break
        rec.process(fr)
        if i == 0:
            mark("first frame (body fit)")
            stack = _stack_limit()
            print(f"CUDA per-thread stack limit after the first frame: {stack} bytes")
            if stack and stack > 1024 and _stack_limit(1024) is not None:
                # the local-memory reservation is stack x resident threads of the whole card;
                # shrinking the limit shows how much of the first frame's growth it was (a
                # kernel that needs more grows it again at its next launch)
                mark("stack limit set back to 1 KiB")
    mark(f"after {args.frames} frames")
    print(f"CUDA per-thread stack limit at the end: {_stack_limit()} bytes")
    print(f"CUDA_MODULE_LOADING={os.environ.get('CUDA_MODULE_LOADING', '(unset)')}")
    print("| stage | process GPU memory (MiB) | added |\n|---|---:|---:|")
    last = 0.0
    for name, m in rows:
        m = float("nan") if m is None else m
        print(f"| {name} | {m:.0f} | {m - last:+.0f} |")
        last = m
    try:
        ti.profiler.print_memory_profiler_info()
    except Exception as e:  # the memory profiler is not on every arch / version
        print(f"(no Taichi memory profile: {e})")
    rec.release()


if __name__ == "__main__":
    main()
