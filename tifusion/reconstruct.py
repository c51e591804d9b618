"""``tifusion reconstruct``: a depth sequence in, a fused surfel model and its records out.

For now this drives the body-free engine (``tifusion.surfel_fusion.SurfelFusion``); the body
tracking joins it later. Outputs in OUT, each written atomically (temporary file, then rename):

- ``surfels_ref.ply`` and ``surfels_live_final.ply``: the reference and the final live surfels,
  binary little-endian PLY vertices with ``x y z`` (metres, camera frame of the reference /
  the last frame), ``nx ny nz`` (unit), ``red green blue`` (uint8), ``confidence``
  (observations) and ``radius`` (metres); trimesh and common point-cloud tools read them;
- ``timings.json``: one dict per processed frame (per-stage milliseconds, surfel and node counts,
  a reinitialisation's reason, a skipped frame's reason);
- ``run.json``: versions, arch, the sequence and its intrinsics, the configuration, counts, the
  skipped frames with their reasons, the reinitialisations, wall time;
- ``run.log``: the log of the run.

Bad frames (unreadable, truncated, wrong size, 8-bit depth, NaN: the reader's checks; too little
foreground: the engine's) are skipped and listed under ``on_bad_frame="skip"`` (the default), or
stop the run with the reader's error under ``"raise"``; outputs already written stay intact.
"""

import json
import logging
import platform
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from .io.atomic import atomic_write, atomic_write_bytes

log = logging.getLogger("tifusion.reconstruct")

#: PLY vertex properties of a surfel file, in order (name, numpy dtype).
PLY_PROPERTIES = (("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
                  ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("confidence", "<f4"), ("radius", "<f4"))
_PLY_TYPES = {"<f4": "float", "u1": "uchar"}


def surfels_ply_bytes(position, normal, color, confidence, radius) -> bytes:
    """A binary little-endian PLY of surfels: position, normal (n, 3), color (n, 3) uint8,
    confidence, radius (n,). Raises ValueError on mismatched lengths or non-finite values."""
    position = np.asarray(position, np.float32).reshape(-1, 3)
    n = len(position)
    normal = np.asarray(normal, np.float32).reshape(-1, 3)
    color = np.asarray(color, np.uint8).reshape(-1, 3)
    confidence = np.asarray(confidence, np.float32).reshape(-1)
    radius = np.asarray(radius, np.float32).reshape(-1)
    if not (len(normal) == len(color) == len(confidence) == len(radius) == n):
        raise ValueError("surfels_ply_bytes: position, normal, color, confidence and radius differ in length")
    for name, a in (("position", position), ("normal", normal), ("confidence", confidence), ("radius", radius)):
        if not np.isfinite(a).all():
            raise ValueError(f"surfels_ply_bytes: {name} has non-finite values")
    rec = np.empty(n, dtype=[(name, dt) for name, dt in PLY_PROPERTIES])
    for k, name in enumerate(("x", "y", "z")):
        rec[name] = position[:, k]
    for k, name in enumerate(("nx", "ny", "nz")):
        rec[name] = normal[:, k]
    for k, name in enumerate(("red", "green", "blue")):
        rec[name] = color[:, k]
    rec["confidence"] = confidence
    rec["radius"] = radius
    header = ["ply", "format binary_little_endian 1.0", "comment tifusion surfels (metres, camera frame)",
              f"element vertex {n}"]
    header += [f"property {_PLY_TYPES[dt]} {name}" for name, dt in PLY_PROPERTIES]
    header.append("end_header")
    return ("\n".join(header) + "\n").encode("ascii") + rec.tobytes()


def write_surfels_ply(path, surfels: dict, which: str = "live") -> Path:
    """Write ``Surfels.to_numpy()``'s ``which`` ("live" or "ref") records to ``path`` atomically."""
    pc = surfels[f"{which}_pos_conf"]
    nr = surfels[f"{which}_normal_radius"]
    data = surfels_ply_bytes(pc[:, :3], nr[:, :3], surfels["color"], pc[:, 3], nr[:, 3])
    return atomic_write_bytes(path, data, fsync=False)


def _write_json(path, obj) -> None:
    atomic_write(path, lambda fh: json.dump(obj, fh, indent=1, default=_json_default), binary=False, fsync=False)


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _device_name(arch: str) -> str:
    if arch != "cuda":
        return platform.processor() or platform.machine()
    try:
        import subprocess

        out = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True,
                             text=True, timeout=10)
        return out.stdout.strip().splitlines()[0] if out.returncode == 0 and out.stdout.strip() else "cuda"
    except Exception:
        return "cuda"


def reconstruct(sequence_path, out, config=None, *, arch: str = "auto", frames=None, on_bad_frame: str = "skip",
                progress: bool = True) -> dict:
    """Run the engine over a sequence folder and write the outputs into ``out`` (module docstring).

    Args:
        sequence_path: any folder ``tifusion.io.open_sequence`` reads.
        out: output folder (created).
        config: a ``tifusion.config.Config`` (default: the defaults).
        arch: "auto", "cuda" or "cpu" (``tifusion.init``).
        frames: None or (start, stop) frame indices, stop exclusive.
        on_bad_frame: "skip" or "raise" (see the module docstring).
        progress: print a progress line per frame to stderr.

    Returns the summary dict that ``run.json`` holds.
    """
    import taichi as ti

    from . import __version__, init
    from .config import Config
    from .io import open_sequence
    from .io.errors import NoFramesError, SequenceWarning
    from .surfel_fusion import SurfelFusion

    if on_bad_frame not in ("skip", "raise"):
        raise ValueError(f"on_bad_frame must be 'skip' or 'raise', not {on_bad_frame!r}")
    cfg = config or Config()
    seq = open_sequence(sequence_path, on_bad_frame=on_bad_frame, frames=frames)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(out / "run.log", mode="w", encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger("tifusion")
    root.addHandler(handler)
    old_level = root.level
    if root.level == logging.NOTSET or root.level > logging.INFO:
        root.setLevel(logging.INFO)
    t_start = time.perf_counter()
    try:
        chosen = init(arch)
        log.info("sequence %s (%s layout, %d frames), arch %s", seq.path, seq.layout, len(seq), chosen)
        engine = SurfelFusion(cfg, seq.intrinsics)
        timings = []
        n_total = len(seq)
        tty = progress and sys.stderr.isatty()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SequenceWarning)       # the reader logs each skip too
            for k, fr in enumerate(seq.frames(prefetch=4)):
                info = engine.process(fr)
                info["index"] = int(fr.index)
                timings.append(info)
                if progress and (tty or k % 10 == 0 or k + 1 == n_total):
                    status = "skipped" if info.get("skipped") else info.get("reinit_reason", "tracked")
                    sys.stderr.write(f"{chr(13) if tty else ''}frame {k + 1}/{n_total} (index {fr.index}): "
                                     f"{info['total']:7.1f} ms, {info['surfels']} surfels, {info['nodes']} nodes, "
                                     f"unexplained {100 * engine.unexplained:4.1f} %, {status:10s}"
                                     f"{'' if tty else chr(10)}")
                    sys.stderr.flush()
        if tty:
            sys.stderr.write("\n")
        processed = [t for t in timings if "skipped" not in t]
        if not processed:
            raise NoFramesError(seq.path, f"none of the {len(timings)} frames read could be processed "
                                          f"({len(seq.skipped) + len(engine.skipped)} skipped; see {out / 'run.log'})")
        state = engine.surfels.to_numpy()
        write_surfels_ply(out / "surfels_ref.ply", state, "ref")
        write_surfels_ply(out / "surfels_live_final.ply", state, "live")
        _write_json(out / "timings.json", timings)
        skipped = [{"index": i, "reason": r} for i, r in seq.skipped]
        skipped += [{"index": i, "reason": r} for i, r in engine.skipped]
        intr = seq.intrinsics
        summary = {
            "tifusion": __version__, "taichi": ".".join(str(v) for v in ti.__version__),
            "numpy": np.__version__, "python": platform.python_version(), "arch": chosen,
            "device": _device_name(chosen), "sequence": str(seq.path), "layout": seq.layout,
            "intrinsics": {k: getattr(intr, k) for k in ("width", "height", "fx", "fy", "cx", "cy",
                                                         "depth_scale", "depth_min", "depth_max", "fps")},
            "frames_read": len(timings), "frames_processed": len(processed), "skipped": skipped,
            "reinitialisations": [{"frame": t, "reason": r} for t, r in engine.reinit_log],
            "surfels": int(state["count"]), "nodes": engine.graph.node_count(),
            "dropped_surfels": int(state["dropped"]),
            "ms_per_frame_median": statistics.median([t["total"] for t in processed]) if processed else None,
            "wall_s": time.perf_counter() - t_start, "config": cfg.to_dict(),
        }
        _write_json(out / "run.json", summary)
        log.info("done: %d frames processed, %d skipped, %d surfels, %d nodes", len(processed), len(skipped),
                 summary["surfels"], summary["nodes"])
        return summary
    finally:
        root.removeHandler(handler)
        root.setLevel(old_level)
        handler.close()


def format_summary(summary: dict) -> str:
    """A short human-readable table of a ``run.json`` summary."""
    ms = summary["ms_per_frame_median"]
    rows = [("frames processed", f"{summary['frames_processed']} of {summary['frames_read']} read"),
            ("frames skipped", str(len(summary["skipped"]))),
            ("median ms / frame", "-" if ms is None else f"{ms:.1f} ({summary['arch']}, {summary['device']})"),
            ("surfels / nodes", f"{summary['surfels']} / {summary['nodes']}"),
            ("reinitialisations", ", ".join(f"{r['frame']} ({r['reason']})" for r in summary["reinitialisations"])
             or "none"),
            ("wall time", f"{summary['wall_s']:.1f} s")]
    width = max(len(k) for k, _ in rows)
    lines = [f"{k:<{width}s}  {v}" for k, v in rows]
    for s in summary["skipped"][:10]:
        lines.append(f"  skipped {s['index']}: {s['reason']}")
    if len(summary["skipped"]) > 10:
        lines.append(f"  ... and {len(summary['skipped']) - 10} more (run.json)")
    return "\n".join(lines)
