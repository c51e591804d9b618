"""``tifusion reconstruct``: a depth sequence in, a fused surfel model and its records out.

With a body model (``model``, default the built-in body) this drives ``tifusion.Reconstructor``
(the surfel engine with the body fitted and tracked in it); with ``model=None`` the body-free
engine (``tifusion.surfel_fusion.SurfelFusion``). Outputs in OUT, each written atomically
(temporary file, then rename):

- ``body.npz`` (with the body): ``betas`` (B,), ``poses`` (T, 3K) axis-angle radians, ``trans``
  (T, 3) metres, ``joints`` (T, K, 3) metres in the camera frame, ``joint_names`` (K,),
  ``frames`` (T,) frame indices, ``status`` (T,): "tracked", "reinitialised" (fitted from the
  starting poses) or "skipped" (the frame was skipped; the body kept);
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

Long runs (CLI flags in brackets):

- ``checkpoint_every=N`` [``--checkpoint-every N``]: every N processed frames (frames the engine
  skipped do not count) ``checkpoint.npz`` is written in OUT (``tifusion.checkpoint``: the
  engine's whole state plus the records so far: per-frame timings, skipped frames, the place
  in the sequence, wall time), atomically and flushed to disk. A run that completes removes it.
- ``resume=True`` [``--resume``]: go on from OUT/checkpoint.npz, with the same sequence,
  frame range, bad-frame rule, configuration and camera (anything else is a one-line error,
  as is a missing checkpoint): the frames it holds are not read again, the engine and the
  records are restored, and the run continues after its last frame. Killed at any moment and
  resumed, a run writes the same outputs as one never interrupted: bit for bit on a
  single-threaded CPU backend, within float tolerance otherwise, as two uninterrupted runs
  differ (float atomics). ``run.log`` is appended to; ``run.json`` counts the whole run
  (``frames_read`` and ``frames_processed`` include the frames done before the checkpoint,
  ``wall_s`` adds the wall time up to each checkpoint resumed from) and lists every resume
  under ``resumed_from``: ``{"frame_index", "frames_read", "frames_processed"}`` of the
  checkpoint (empty for an uninterrupted run). Pass ``--checkpoint-every`` again to keep
  checkpointing.
- ``save_every=N`` [``--save-every N``]: every N processed frames the live surfels are written to
  ``live/surfels_live_{index:05d}.ply`` (the frame's index in the sequence; same PLY layout).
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

#: File name of the checkpoint in OUT, and of the folder of periodic live PLYs.
CHECKPOINT_NAME = "checkpoint.npz"
LIVE_DIR = "live"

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


def write_body_npz(path, arrays: dict) -> Path:
    """Write ``Reconstructor.body_arrays()`` to ``path`` (``body.npz``) atomically: betas (B,),
    poses (T, 3K) radians, trans (T, 3) metres, joints (T, K, 3) metres in the camera frame,
    joint_names (K,), frames (T,) frame indices, status (T,) "tracked" / "reinitialised" /
    "skipped"."""
    data = {k: np.asarray(v) for k, v in arrays.items()}
    data["joint_names"] = data["joint_names"].astype(str)
    data["status"] = data["status"].astype(str)
    return atomic_write(path, lambda fh: np.savez(fh, **data), binary=True, fsync=False)


def write_obj(path, vertices, faces) -> Path:
    """A triangle mesh (vertices (N, 3) metres, faces (F, 3) 0-based) as Wavefront OBJ, atomically."""
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    f = np.asarray(faces, np.int64).reshape(-1, 3) + 1
    if not np.isfinite(v).all():
        raise ValueError("write_obj: vertices have non-finite values")
    text = "# tifusion body mesh (metres, camera frame)\n"
    text += "".join(f"v {a:.6f} {b:.6f} {c:.6f}\n" for a, b, c in v)
    text += "".join(f"f {a} {b} {c}\n" for a, b, c in f)
    return atomic_write_bytes(path, text.encode("ascii"), fsync=False)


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
                progress: bool = True, checkpoint_every: int = 0, resume: bool = False,
                save_every: int = 0, render: bool = False, render_options: dict | None = None,
                model="builtin") -> dict:
    """Run the engine over a sequence folder and write the outputs into ``out`` (module docstring).

    Args:
        sequence_path: any folder ``tifusion.io.open_sequence`` reads.
        out: output folder (created).
        config: a ``tifusion.config.Config`` (default: the defaults).
        arch: "auto", "cuda" or "cpu" (``tifusion.init``).
        frames: None or (start, stop) frame indices, stop exclusive.
        on_bad_frame: "skip" or "raise" (see the module docstring).
        progress: print a progress line per frame to stderr.
        checkpoint_every: write OUT/checkpoint.npz every this many processed frames (0: never).
        resume: continue from OUT/checkpoint.npz (``tifusion.checkpoint.CheckpointError`` when
            there is none or it does not fit this run).
        render: draw OUT/renders/ as the run goes (``tifusion.video.RunRenderer``: per processed
            frame the live surfels beside the input depth, PNG + live.mp4; a turntable of the
            final reference model). A resumed run re-encodes live.mp4 from all the frame PNGs.
            Needs offline rendering (Vulkan), checked before the run starts.
        render_options: keyword arguments of ``RunRenderer`` (shade, fps, turntable_views).
        save_every: write OUT/live/surfels_live_{index:05d}.ply (and, with the body,
            OUT/live/body_{index:05d}.obj) every this many processed frames (0: never).
        model: the body: "builtin", the path of an SMPL-format model file, an ``SMPLModel``, or
            None / "none" for the surfel engine alone (no body.npz).

    Returns the summary dict that ``run.json`` holds.
    """
    import taichi as ti

    from . import __version__, init
    from .checkpoint import CheckpointError, load_checkpoint, restore_checkpoint, save_checkpoint
    from .config import Config
    from .io import open_sequence
    from .io.errors import NoFramesError, SequenceWarning
    from .surfel_fusion import SurfelFusion

    if on_bad_frame not in ("skip", "raise"):
        raise ValueError(f"on_bad_frame must be 'skip' or 'raise', not {on_bad_frame!r}")
    for name, v in (("checkpoint_every", checkpoint_every), ("save_every", save_every)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"{name} must be a whole number of frames >= 0, not {v!r}")
    cfg = config or Config()
    use_body = not (model is None or (isinstance(model, str) and model.lower() == "none"))
    body_model = body_data = None
    if use_body:
        from .body.io import load_body_data, load_builtin
        from .body.model import SMPLModel

        # read (and checked) before anything is written or Taichi starts: a bad model file is a
        # one-line error; the model's fields are built once the runtime is up
        if isinstance(model, SMPLModel):
            body_model = model
        elif str(model) == "builtin":
            body_data, body_source = load_builtin(), "builtin"
        else:
            body_data, body_source = load_body_data(model), str(Path(model).resolve())
    if render:
        from .render import RenderUnavailable, vulkan_available

        if not vulkan_available():
            raise RenderUnavailable("--render needs offline rendering through Vulkan, which is not available here "
                                    "(on a CPU machine: apt-get install mesa-vulkan-drivers libvulkan1)")
    seq = open_sequence(sequence_path, on_bad_frame=on_bad_frame, frames=frames)
    out = Path(out)
    ckpt_path = out / CHECKPOINT_NAME
    # What a checkpoint must share with this run besides the configuration and the camera.
    run_key = {"sequence": str(Path(seq.path).resolve()), "layout": seq.layout, "on_bad_frame": on_bad_frame,
               "frames": [int(seq.indices[0]), int(seq.indices[-1]), len(seq)]}
    ck = None
    if resume:
        # Read and checked before anything is written or Taichi is started.
        if not ckpt_path.is_file():
            raise CheckpointError(ckpt_path, "no checkpoint to resume from (--checkpoint-every N writes one; "
                                             "a run that completes removes it)")
        ck = load_checkpoint(ckpt_path, config=cfg, intrinsics=seq.intrinsics)
        extra = ck["extra"]
        theirs = extra.get("run") if isinstance(extra, dict) else None
        if not isinstance(theirs, dict) or any(k not in extra for k in ("timings", "reader_skipped", "last_index")):
            raise CheckpointError(ckpt_path, "not a checkpoint of tifusion reconstruct (no run records)")
        for key, mine in run_key.items():
            if theirs.get(key) != mine:
                raise CheckpointError(ckpt_path, f"was written for another run: {key} {theirs.get(key)!r}, "
                                                 f"now {mine!r}")
    out.mkdir(parents=True, exist_ok=True)
    for tmp in out.glob(f".{CHECKPOINT_NAME}.*.tmp"):     # a checkpoint write that was killed
        tmp.unlink(missing_ok=True)
    handler = logging.FileHandler(out / "run.log", mode="a" if resume else "w", encoding="utf-8")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger("tifusion")
    root.addHandler(handler)
    old_level = root.level
    if root.level == logging.NOTSET or root.level > logging.INFO:
        root.setLevel(logging.INFO)
    t_start = time.perf_counter()
    renderer = None
    engine = None
    try:
        chosen = _ensure_runtime(arch)
        log.info("sequence %s (%s layout, %d frames), arch %s", seq.path, seq.layout, len(seq), chosen)
        if use_body:
            from .reconstructor import Reconstructor

            if body_model is None:
                body_model = SMPLModel(body_data)
                body_model.source = body_source
            engine = Reconstructor(cfg, body_model, seq.intrinsics)
        else:
            engine = SurfelFusion(cfg, seq.intrinsics)
        timings = []
        reader_skipped = []          # (index, reason) the reader skipped before the checkpoint resumed from
        resumed_from = []
        wall_before = 0.0
        start = None
        if ck is not None:
            restore_checkpoint(ck, engine)
            extra = ck["extra"]
            timings = list(extra["timings"])
            reader_skipped = [(int(i), str(r)) for i, r in extra["reader_skipped"]]
            wall_before = float(extra.get("wall_s", 0.0))
            start = int(extra["last_index"]) + 1
            resumed_from = list(extra.get("resumed_from", []))
            resumed_from.append({"frame_index": int(extra["last_index"]), "frames_read": len(timings),
                                 "frames_processed": sum(1 for t in timings if "skipped" not in t)})
            log.info("resumed from %s: %d frames read up to index %d; going on from index %d", ckpt_path,
                     len(timings), start - 1, start)
        n_processed = sum(1 for t in timings if "skipped" not in t)
        n_total = len(seq)
        if render:
            from .video import RunRenderer

            renderer = RunRenderer(seq.intrinsics, out, **(render_options or {}))
        tty = progress and sys.stderr.isatty()

        def all_reader_skips():
            # the checkpoint's, then what this session's reader met (gaps found at open come again)
            seen = dict(reader_skipped)
            for i, r in seq.skipped:
                seen.setdefault(i, r)
            return list(seen.items())

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SequenceWarning)       # the reader logs each skip too
            for fr in seq.frames(prefetch=4, start=start):
                info = engine.process(fr)
                info["index"] = int(fr.index)
                timings.append(info)
                k = len(timings) - 1
                if "skipped" not in info:
                    n_processed += 1
                    if renderer is not None:
                        renderer.add_frame(int(fr.index), engine.live_surfels(), fr.depth,
                                           body_mesh=engine.body_mesh() if use_body else None)
                    if save_every and n_processed % save_every == 0:
                        (out / LIVE_DIR).mkdir(exist_ok=True)
                        write_surfels_ply(out / LIVE_DIR / f"surfels_live_{int(fr.index):05d}.ply",
                                          engine.surfels.to_numpy(), "live")
                        mesh = engine.body_mesh() if use_body else None
                        if mesh is not None:
                            write_obj(out / LIVE_DIR / f"body_{int(fr.index):05d}.obj", *mesh)
                    if checkpoint_every and n_processed % checkpoint_every == 0:
                        save_checkpoint(ckpt_path, engine, {
                            "run": run_key, "timings": timings, "reader_skipped": all_reader_skips(),
                            "last_index": int(fr.index), "resumed_from": resumed_from,
                            "wall_s": wall_before + time.perf_counter() - t_start})
                        log.info("checkpoint after frame %d (%d processed): %s", fr.index, n_processed, ckpt_path)
                if progress and (tty or k % 10 == 0 or k + 1 == n_total):
                    status = "skipped" if info.get("skipped") else info.get("reinit_reason", "tracked")
                    body_ms = f", body {info['body']:6.1f} ms {info.get('body_status', ''):13s}" if "body" in info else ""
                    sys.stderr.write(f"{chr(13) if tty else ''}frame {k + 1}/{n_total} (index {fr.index}): "
                                     f"{info['total']:7.1f} ms, {info['surfels']} surfels, {info['nodes']} nodes, "
                                     f"unexplained {100 * engine.unexplained:4.1f} %, {status:10s}{body_ms}"
                                     f"{'' if tty else chr(10)}")
                    sys.stderr.flush()
        if tty:
            sys.stderr.write("\n")
        processed = [t for t in timings if "skipped" not in t]
        reader_skips = all_reader_skips()
        if not processed:
            raise NoFramesError(seq.path, f"none of the {len(timings)} frames read could be processed "
                                          f"({len(reader_skips) + len(engine.skipped)} skipped; see {out / 'run.log'})")
        state = engine.surfels.to_numpy()
        write_surfels_ply(out / "surfels_ref.ply", state, "ref")
        write_surfels_ply(out / "surfels_live_final.ply", state, "live")
        _write_json(out / "timings.json", timings)
        body_info = None
        if use_body:
            arrays = engine.body_arrays()
            write_body_npz(out / "body.npz", arrays)
            st = [str(v) for v in arrays["status"]]
            body_info = {"model": getattr(body_model, "source", None) or "unknown", "mode": engine.body_mode,
                         "frames": len(st), **{k: st.count(k) for k in ("tracked", "reinitialised", "skipped")}}
        renders = None
        if renderer is not None:
            ref = {"position": state["ref_pos_conf"][:, :3], "normal": state["ref_normal_radius"][:, :3],
                   "radius": state["ref_normal_radius"][:, 3], "color": state["color"]}
            renders = renderer.finish(ref)
            renderer.close()
            if resumed_from:
                renders["live_mp4"] = _encode_frames(renderer.frames_dir, renders["live_mp4"], renderer.fps)
        skipped = [{"index": i, "reason": r} for i, r in reader_skips]
        skipped += [{"index": i, "reason": r} for i, r in engine.skipped]
        intr = seq.intrinsics
        summary = {
            "tifusion": __version__, "taichi": ".".join(str(v) for v in ti.__version__),
            "numpy": np.__version__, "python": platform.python_version(), "arch": chosen,
            "device": _device_name(chosen), "sequence": str(Path(seq.path).resolve()), "layout": seq.layout,
            "intrinsics": {k: getattr(intr, k) for k in ("width", "height", "fx", "fy", "cx", "cy",
                                                         "depth_scale", "depth_min", "depth_max", "fps")},
            "frames_read": len(timings), "frames_processed": len(processed), "skipped": skipped,
            "reinitialisations": [{"frame": t, "reason": r} for t, r in engine.reinit_log],
            "surfels": int(state["count"]), "nodes": engine.graph.node_count(),
            "dropped_surfels": int(state["dropped"]), "body": body_info,
            "ms_per_frame_median": statistics.median([t["total"] for t in processed]) if processed else None,
            "wall_s": wall_before + time.perf_counter() - t_start, "resumed_from": resumed_from,
            "renders": None if renders is None else {"live_mp4": renders["live_mp4"],
                                                     "frames": len(renders["frames"]),
                                                     "turntable_mp4": renders["turntable_mp4"]},
            "config": cfg.to_dict(),
        }
        _write_json(out / "run.json", summary)
        if ckpt_path.exists():
            ckpt_path.unlink()          # the outputs are complete: nothing is left to resume
            log.info("removed %s (the run is complete)", ckpt_path)
        log.info("done: %d frames processed, %d skipped, %d surfels, %d nodes", len(processed), len(skipped),
                 summary["surfels"], summary["nodes"])
        return summary
    finally:
        if engine is not None:
            engine.release()            # its sparse grids serve the next run in this runtime
        if renderer is not None:
            renderer.close()            # an interrupted run drops its unfinished live.mp4
        root.removeHandler(handler)
        root.setLevel(old_level)
        handler.close()


def _ensure_runtime(arch: str) -> str:
    """The running Taichi arch when it satisfies ``arch`` ("auto" takes any), else ``init(arch)``.

    Re-initialising would invalidate every field built before (a body model the caller holds,
    say), so a running runtime is reused."""
    from taichi.lang import impl as ti_impl

    from . import init
    from .runtime import current_arch

    cur = current_arch()
    if cur is not None and ti_impl.get_runtime().prog is not None and arch in ("auto", cur):
        return cur
    return init(arch)


def _encode_frames(frames_dir: Path, mp4: Path, fps: float) -> Path:
    """Re-encode ``mp4`` from every ``frame_*.png`` in ``frames_dir`` in name order (a resumed
    run's renders: frames drawn before the interruption are only on disk as PNGs)."""
    import cv2

    from .video import Mp4Writer

    with Mp4Writer(mp4, fps) as writer:
        for png in sorted(Path(frames_dir).glob("frame_*.png")):
            img = cv2.imread(str(png), cv2.IMREAD_COLOR)
            if img is None:
                raise OSError(f"{png}: not a readable PNG")
            writer.write(img[:, :, ::-1])
    return writer.path


def _reinit_text(reinits: list) -> str:
    """The summary's reinitialisation line: the count, then each one's frame and reason."""
    if not reinits:
        return "none"
    return f"{len(reinits)}: " + ", ".join(f"frame {r['frame']} ({r['reason']})" for r in reinits)


def format_summary(summary: dict) -> str:
    """A short human-readable table of a ``run.json`` summary."""
    ms = summary["ms_per_frame_median"]
    rows = [("frames processed", f"{summary['frames_processed']} of {summary['frames_read']} read"),
            ("frames skipped", str(len(summary["skipped"]))),
            ("median ms / frame", "-" if ms is None else f"{ms:.1f} ({summary['arch']}, {summary['device']})"),
            ("surfels / nodes", f"{summary['surfels']} / {summary['nodes']}"),
            ("reinitialisations", _reinit_text(summary["reinitialisations"])),
            ("wall time", f"{summary['wall_s']:.1f} s")]
    b = summary.get("body")
    if b:
        rows.insert(4, ("body (body.npz)", f"{b['frames']} frames: {b['tracked']} tracked, {b['reinitialised']} fitted, "
                                           f"{b['skipped']} skipped ({b['model']})"))
    if summary.get("resumed_from"):
        rows.append(("resumed after", ", ".join(f"frame {r['frame_index']}" for r in summary["resumed_from"])))
    width = max(len(k) for k, _ in rows)
    lines = [f"{k:<{width}s}  {v}" for k, v in rows]
    for s in summary["skipped"][:10]:
        lines.append(f"  skipped {s['index']}: {s['reason']}")
    if len(summary["skipped"]) > 10:
        lines.append(f"  ... and {len(summary['skipped']) - 10} more (run.json)")
    return "\n".join(lines)
