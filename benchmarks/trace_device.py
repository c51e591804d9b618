"""The device's timeline of full-system frames, without the kernel profiler's per-task syncs.

    python benchmarks/trace_device.py --seq SEQ [--frames 12] [--warmup 3] [--body-mode track]
                                      [--trace OUT.json] [--top 30]

Runs ``tifusion.Reconstructor`` on CUDA like ``bench_pipeline.py`` (no stage syncs: the frames a
user gets) and records every kernel the device runs with CUPTI's activity tracing, through
PyTorch's profiler (an optional tool of this script only: ``pip install torch``; tifusion does not
use it). Taichi launches on the device's primary context, which the profiler traces as well.

Prints, per frame after the warm-up (medians): the host's wall time, the device's busy time (the
union of the kernels' and copies' intervals), its idle time inside the frame, the number of
device tasks, and the idle gaps split by length; then the tasks by total device time per frame.
The kernel profiler (``bench_pipeline.py --kernel-profile``) syncs after each task, which adds
its own cost to every task; this does not, so the two differ for short tasks.
"""

import argparse
import collections
import json
import pathlib
import re
import statistics
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))


def _union(intervals):
    """Total length of the union of (start, end) intervals, and the sorted merged list."""
    merged = []
    for s, e in sorted(intervals):
        if merged and s <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], e)
        else:
            merged.append([s, e])
    return sum(e - s for s, e in merged), merged


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seq", required=True)
    ap.add_argument("--frames", type=int, default=12, help="frames traced after the warm-up")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--body-mode", default="track", choices=["track", "refine", "track+refine", "joint", "none"])
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--trace", default=None, help="write the Chrome trace (JSON) here")
    ap.add_argument("--top", type=int, default=30)
    args = ap.parse_args(argv)

    try:
        import torch
        from torch.profiler import ProfilerActivity, profile, record_function
    except ImportError:
        sys.exit("trace_device.py needs PyTorch with CUDA (its profiler records the device's timeline)")
    import taichi as ti

    import tifusion
    from tifusion.config import Config
    from tifusion.io import open_sequence
    from tifusion.reconstructor import Reconstructor

    if tifusion.init("cuda") != "cuda":
        sys.exit("trace_device.py: no CUDA device")
    seq = open_sequence(args.seq)
    cfg = Config()
    for item in args.set:
        key, _, value = item.partition("=")
        cfg.set(key.strip(), value.strip())
    use_body = args.body_mode != "none"
    rec = Reconstructor(cfg, model="builtin", intrinsics=seq.intrinsics, body=use_body,
                        body_mode=args.body_mode if use_body else "track")
    frames = seq.frames(prefetch=4)
    for i in range(args.warmup):
        rec.process(next(frames))
        ti.sync()
    torch.cuda.init()
    walls = []
    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        for i in range(args.frames):
            fr = next(frames)
            t0 = time.perf_counter()
            with record_function(f"tifusion_frame_{i}"):
                rec.process(fr)
                ti.sync()
            walls.append(1e3 * (time.perf_counter() - t0))
    if args.trace:
        prof.export_chrome_trace(args.trace)
        path = args.trace
    else:
        import tempfile

        with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
            path = f.name
        prof.export_chrome_trace(path)
    with open(path) as f:
        events = json.load(f)["traceEvents"]
    # the host's frame marks only: the profiler also writes each mark's device-side copy
    # ("gpu_user_annotation"), which would count every frame twice
    marks = sorted((e["ts"], e["ts"] + e["dur"], e["name"]) for e in events
                   if e.get("ph") == "X" and str(e.get("name", "")).startswith("tifusion_frame_")
                   and e.get("cat") != "gpu_user_annotation")
    dev = [(e["ts"], e["ts"] + e["dur"], e["name"], e.get("cat", "")) for e in events
           if e.get("ph") == "X" and e.get("cat") in ("kernel", "gpu_memcpy", "gpu_memset")]
    if not dev:
        sys.exit("the trace has no device activity: CUPTI did not see Taichi's launches")
    rows, per_name = [], collections.defaultdict(lambda: [0.0, 0])
    for s, e, name in marks:
        inside = [(a, b, n, c) for a, b, n, c in dev if a >= s and a < e]
        busy, merged = _union([(a, b) for a, b, _, _ in inside])
        gaps = [merged[k + 1][0] - merged[k][1] for k in range(len(merged) - 1)]
        span = (merged[-1][1] - merged[0][0]) if merged else 0.0
        rows.append({"frame": name, "wall_ms": (e - s) / 1e3, "busy_ms": busy / 1e3,
                     "idle_in_span_ms": (span - busy) / 1e3, "tasks": len(inside),
                     "gaps_lt_5us_ms": sum(g for g in gaps if g < 5) / 1e3,
                     "gaps_5_50us_ms": sum(g for g in gaps if 5 <= g < 50) / 1e3,
                     "gaps_ge_50us_ms": sum(g for g in gaps if g >= 50) / 1e3,
                     "n_gaps_ge_50us": sum(1 for g in gaps if g >= 50),
                     "lead_ms": (merged[0][0] - s) / 1e3 if merged else 0.0,
                     "tail_ms": (e - merged[-1][1]) / 1e3 if merged else 0.0})
        for a, b, n, c in inside:
            per_name[n][0] += (b - a)
            per_name[n][1] += 1
    n = max(len(rows), 1)
    print(f"device: {torch.cuda.get_device_name(0)}; {len(rows)} frames traced after {args.warmup} warm-up; "
          f"body {args.body_mode}")
    print("\n| per frame (median) | value |\n|---|---:|")
    for key in ("wall_ms", "busy_ms", "idle_in_span_ms", "tasks", "gaps_lt_5us_ms", "gaps_5_50us_ms",
                "gaps_ge_50us_ms", "n_gaps_ge_50us", "lead_ms", "tail_ms"):
        print(f"| {key} | {statistics.median(r[key] for r in rows):.3f} |")
    print(f"\n| task (top {args.top} by device time) | µs a frame | count a frame | µs each |\n|---|---:|---:|---:|")
    ranked = sorted(per_name.items(), key=lambda kv: -kv[1][0])
    for name, (tot, cnt) in ranked[:args.top]:
        print(f"| `{name[:90]}` | {tot / n:.1f} | {cnt / n:.1f} | {tot / max(cnt, 1):.2f} |")
    # by Taichi kernel: a task's name is the kernel's, then ``_kernel_<k>_<type>``
    per_kernel = collections.defaultdict(lambda: [0.0, 0, set()])
    for name, (tot, cnt) in per_name.items():
        base = re.sub(r"_kernel_\d+_[a-z_]+$", "", name) if "_kernel_" in name else name
        pk = per_kernel[base]
        pk[0] += tot
        pk[1] += cnt
        pk[2].add(name)
    print("\n| kernel (by tasks a frame) | tasks a frame | distinct tasks | µs a frame |\n|---|---:|---:|---:|")
    for base, (tot, cnt, names) in sorted(per_kernel.items(), key=lambda kv: -kv[1][1])[:args.top]:
        print(f"| `{base[:70]}` | {cnt / n:.1f} | {len(names)} | {tot / n:.1f} |")
    dur = [b - a for a, b, _, _ in dev if any(s <= a < e for s, e, _ in marks)]
    if dur:
        for lim in (3, 5, 10, 20, 50):
            k = sum(1 for d in dur if d < lim)
            print(f"tasks under {lim} µs: {k / n:.1f} a frame, {sum(d for d in dur if d < lim) / n / 1e3:.3f} ms a frame")
    summary = {"rows": rows, "tasks": [{"name": nm, "us_per_frame": t / n, "count_per_frame": c / n}
                                       for nm, (t, c) in ranked]}
    out = pathlib.Path(path).with_suffix(".summary.json")
    out.write_text(json.dumps(summary, indent=1))
    print(f"summary: {out}")


if __name__ == "__main__":
    main()
