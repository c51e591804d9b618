"""End-to-end benchmark: the full system (surfel fusion + the tracked body) on a synthetic sequence.

    python benchmarks/bench_pipeline.py --arch cuda [--frames 300] [--size 640x480] [--motion wave]
                                        [--body-mode track] [--seq EXISTING_SEQ] [--json OUT.json]

Runs ``tifusion.Reconstructor`` over a generated sequence (clothing, held object, floor and wall,
Kinect noise) read from disk with prefetching, exactly as ``tifusion reconstruct`` does, and
prints per-stage medians (the engine's stages synced per stage on every other frame, the body
stage), the median whole-frame time of the frames run without stage syncs (what a user sees),
frames per second, kernel launches and host reads per frame, the time the host spent blocked in
those reads and in syncs on the unsynced frames (the device's backlog: the rest of a frame is
the host's own work, so the split says which side bounds the frame), and the process's peak GPU memory
(``nvidia-smi``, the whole process: Taichi's memory pool included). The first ``--warmup``
frames (kernel compilation, the first-frame body fit) are left out of the medians; the first
frame's fit is reported on its own.
"""

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))


def gpu_memory_mb() -> float | None:
    """This process's GPU memory in MiB by nvidia-smi, or None where it cannot be asked."""
    try:
        out = subprocess.run(["nvidia-smi", "--query-compute-apps=pid,used_memory", "--format=csv,noheader,nounits"],
                             capture_output=True, text=True, timeout=20).stdout
    except Exception:
        return None
    for line in out.splitlines():
        parts = [p.strip() for p in line.split(",")]
        if len(parts) == 2 and parts[0] == str(os.getpid()):
            return float(parts[1])
    return None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", default="cuda", choices=["cuda", "cpu", "auto"])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--motion", default="wave")
    ap.add_argument("--body-mode", default="track", choices=["track", "refine", "track+refine", "joint", "none"])
    ap.add_argument("--seq", default=None, help="an existing sequence (else one is generated)")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--device-memory-gb", type=float, default=None,
                    help="Taichi's CUDA memory pool size (default: tifusion.runtime.CUDA_POOL_GB)")
    ap.add_argument("--progress", action="store_true", help="print each frame's time as it ends")
    ap.add_argument("--kernel-profile", action="store_true",
                    help="Taichi's kernel profiler on: after the run, print the kernels by total device time "
                         "over the frames after the warm-up (the profiler syncs each kernel: the frame times "
                         "of such a run are not the figure to report)")
    ap.add_argument("--body-nearest", default="auto", choices=["auto", "scan", "grid"],
                    help="the body fit's nearest vertices after the first frame: the exhaustive scan, the grid, "
                         "or the arch's default (the scan on CUDA) — to time one against the other in one run")
    ap.add_argument("--cprofile", action="store_true",
                    help="Python's cProfile over the frames after the warm-up: where the host's time goes "
                         "(kernel launches, uploads, reads, numpy); prints the top functions")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="a configuration override (e.g. body_fit.track_iterations=5)")
    ap.add_argument("--lock", default=None,
                    help="a lock file: the timed frames (after the warm-up) run while holding it, so "
                         "several runs started together compile side by side but time one at a time")
    ap.add_argument("--lock-peers", type=int, default=1,
                    help="with --lock: the runs started together; each waits (up to 15 min) until all "
                         "of them have finished their warm-up before it takes the lock, so no run is "
                         "timed while another still compiles")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.frames <= args.warmup:
        ap.error(f"--frames ({args.frames}) must exceed --warmup ({args.warmup}): no frame would be timed")

    import taichi as ti

    import tifusion
    from bench_fusion import LaunchCounter
    from tifusion.config import Config
    from tifusion.io import open_sequence
    from tifusion.reconstructor import Reconstructor

    kw = {} if args.device_memory_gb is None else {"device_memory_GB": args.device_memory_gb}
    if args.kernel_profile:
        kw["kernel_profiler"] = True
    arch = tifusion.init(args.arch, **kw)
    device = "cpu"
    if arch == "cuda":
        try:
            device = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
                                    capture_output=True, text=True, timeout=20).stdout.strip().splitlines()[0]
        except Exception:
            device = "cuda"
    seq_path = args.seq
    if seq_path is None:
        from tifusion.synth.scene import SynthOptions, generate

        w, h = (int(x) for x in args.size.split("x"))
        seq_path = pathlib.Path(tempfile.mkdtemp(prefix="tifusion_pipe_")) / "seq"
        t0 = time.perf_counter()
        generate(seq_path, SynthOptions(frames=args.frames, width=w, height=h, motion=args.motion),
                 progress=False)
        print(f"generated {args.frames} frames ({w}x{h}, {args.motion}, clothing, object, noise) "
              f"in {time.perf_counter() - t0:.1f} s")
    seq = open_sequence(seq_path)
    use_body = args.body_mode != "none"
    cfg = Config()
    for item in args.set:
        key, _, value = item.partition("=")
        cfg.set(key.strip(), value.strip())
    rec = Reconstructor(cfg, model="builtin", intrinsics=seq.intrinsics, body=use_body,
                        body_mode=args.body_mode if use_body else "track")
    counter = LaunchCounter()
    synced, plain, launches, reads, first = [], [], [], [], None
    waits = []          # unsynced frames: ms the host spent blocked in reads and syncs
    wait_sites = {}     # the same summed over those frames, by the read's or sync's caller
    in_launches = []    # unsynced frames: ms the host spent inside kernel launch calls
    peak = 0.0
    prof = None
    lock_file = None            # --lock: held from the end of the warm-up to the end of the run
    if args.cprofile:
        import cProfile

        prof = cProfile.Profile()
    t_all = time.perf_counter()
    for i, fr in enumerate(seq.frames(prefetch=4)):
        if i >= args.frames:
            break
        if args.lock and i == args.warmup:
            import fcntl

            lock_file = open(args.lock, "a")
            t_wait = time.perf_counter()
            with open(args.lock + ".ready", "a") as ready:
                ready.write(f"{os.getpid()}\n")
            while time.perf_counter() - t_wait < 900:
                with open(args.lock + ".ready") as ready:
                    if len(ready.read().split()) >= args.lock_peers:
                        break
                time.sleep(0.5)
            fcntl.flock(lock_file, fcntl.LOCK_EX)
            print(f"warm-up done; waited {time.perf_counter() - t_wait:.1f} s for {args.lock}", flush=True)
        if args.kernel_profile and i == args.warmup:
            ti.sync()
            ti.profiler.clear_kernel_profiler_info()
        if prof is not None and i == args.warmup:
            prof.enable()
        unsynced = i % 2 == 1
        rec.engine.profile = not unsynced
        counter.launches = counter.reads = 0
        counter.wait_s = counter.launch_s = 0.0
        counter.wait_by_site = {}
        counter.on = True
        t0 = time.perf_counter()
        info = rec.process(fr)
        if arch == "cuda":
            ti.sync()
        wall = 1e3 * (time.perf_counter() - t0)
        counter.on = False
        info["wall"] = wall
        if args.progress:
            print(f"frame {i}: {wall:.1f} ms (body {info.get('body', 0.0):.1f}), {info.get('body_status')}", flush=True)
        if i == 0:
            first = wall
            if args.body_nearest != "auto" and rec._fitter is not None:
                rec._fitter.exhaustive_nearest = args.body_nearest == "scan"
        if i >= args.warmup and "skipped" not in info:
            (plain if unsynced else synced).append(info)
            launches.append(counter.launches)
            reads.append(counter.reads)
            if unsynced:
                waits.append(1e3 * counter.wait_s)
                in_launches.append(1e3 * counter.launch_s)
                for site, sec in counter.wait_by_site.items():
                    wait_sites[site] = wait_sites.get(site, 0.0) + 1e3 * sec
        if i % 25 == 0 and arch == "cuda":
            m = gpu_memory_mb()
            if m is not None:
                peak = max(peak, m)
    elapsed = time.perf_counter() - t_all
    if lock_file is not None:
        lock_file.close()
    if prof is not None:
        prof.disable()
    if arch == "cuda":
        m = gpu_memory_mb()
        if m is not None:
            peak = max(peak, m)
    stages = ["upload", "preprocess", "rigid_icp", "warp_solve", "fusion", "graph", "body", "body_track",
              "body_check", "body_bind", "total"]
    med = {s: statistics.median([r[s] for r in synced if s in r]) for s in stages if any(s in r for r in synced)}
    frame_ms = statistics.median([r["wall"] for r in plain]) if plain else float("nan")
    status = {}
    for r in rec.body_records if use_body else []:
        status[r["status"]] = status.get(r["status"], 0) + 1
    last = (synced or plain)[-1]
    print(f"\ntifusion full system, {device}, arch {arch}, {args.size}, {args.frames} frames "
          f"({len(synced)} synced + {len(plain)} unsynced after {args.warmup} warm-up), body {args.body_mode}"
          f"{'' if args.body_nearest == 'auto' else ', body nearest vertices by ' + args.body_nearest}"
          f"{'' if not args.set else ', ' + ' '.join(args.set)}")
    print(f"| stage | median ms |\n|---|---:|")
    for s, v in med.items():
        print(f"| {s if s != 'total' else 'engine total (synced stages)'} | {v:.2f} |")
    print(f"| **frame, unsynced stages (what a user sees)** | **{frame_ms:.2f}** |")
    print(f"frames/s {1e3 / frame_ms:.1f}; kernel launches per frame {statistics.median(launches):.0f}; "
          f"host reads per frame {statistics.median(reads):.0f}; first frame (compile + body fit) {first / 1e3:.1f} s; "
          f"whole run {elapsed:.1f} s")
    if waits:
        w = statistics.median(waits)
        print(f"unsynced frames: the host blocked {w:.2f} ms a frame in its reads and syncs (the device's "
              f"backlog there), busy {frame_ms - w:.2f} ms (its own work, launches included)")
        ln = statistics.median(in_launches)
        print(f"  of which inside the {statistics.median(launches):.0f} kernel launch calls {ln:.2f} ms (arguments, "
              f"each task's enqueueing), the rest {frame_ms - w - ln:.2f} ms (the package's Python and numpy)")
        print("| host blocked, by the read's or sync's caller | mean ms a frame |\n|---|---:|")
        for site, ms in sorted(wait_sites.items(), key=lambda kv: -kv[1]):
            print(f"| `{site}` | {ms / len(waits):.3f} |")
    print(f"surfels {last.get('surfels')}, nodes {last.get('nodes')}; body status counts {status}")
    if peak:
        print(f"peak GPU memory of the process (nvidia-smi) {peak:.0f} MiB")
    if prof is not None:
        import io
        import pstats

        n_prof = max(len(synced) + len(plain), 1)
        for key in ("tottime", "cumulative"):
            buf = io.StringIO()
            pstats.Stats(prof, stream=buf).sort_stats(key).print_stats(45)
            print(f"\ncProfile over the {n_prof} frames after the warm-up, by {key} (seconds in all; "
                  f"divide by {n_prof} for a frame)")
            print("\n".join(buf.getvalue().splitlines()[6:]))
    if args.kernel_profile:
        ti.sync()
        print(f"\nkernel profile: totals over the {len(synced) + len(plain)} frames after the warm-up")
        ti.profiler.print_kernel_profiler_info("count")
    if args.json:
        out = {"device": device, "arch": arch, "size": args.size, "frames": args.frames, "motion": args.motion,
               "body_mode": args.body_mode, "body_nearest": args.body_nearest, "overrides": args.set, "median_ms": med, "frame_ms_unsynced": frame_ms,
               "launches_per_frame": statistics.median(launches), "reads_per_frame": statistics.median(reads),
               "first_frame_s": first / 1e3,
               "host_blocked_ms_unsynced": statistics.median(waits) if waits else None,
               "host_in_launches_ms_unsynced": statistics.median(in_launches) if in_launches else None,
               "host_blocked_ms_by_site_unsynced": {k: v / len(waits) for k, v in wait_sites.items()} if waits else None, "peak_gpu_mib": peak or None, "status_counts": status,
               "surfels": last.get("surfels"), "nodes": last.get("nodes"),
               "per_frame": [{k: v for k, v in r.items() if isinstance(v, (int, float))} for r in synced + plain]}
        pathlib.Path(args.json).write_text(json.dumps(out, indent=1))
    rec.release()


if __name__ == "__main__":
    main()
