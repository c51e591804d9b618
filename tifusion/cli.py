"""The ``tifusion`` command line: ``tifusion <command> ...`` (also ``python -m tifusion``).

Each top-level command is one function in :data:`COMMANDS` that adds its sub-parser and sets
``func`` (the handler, called with the parsed namespace, returning an exit status). Adding a
command (``synth``, ``reconstruct``, ``demo``, ...) means writing one more ``add_*_parser``
function and listing it. Parser builders stay cheap: a handler that needs Taichi imports the
pipeline inside the handler, so ``tifusion body ...`` and ``--help`` never start Taichi.

Errors the user can fix (a missing file, a malformed model, bad arguments) print one line,
``tifusion: error: <message>``, to stderr and exit with status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import scipy.sparse as sp

PROG = "tifusion"
EXIT_USAGE = 2
#: Exit status when the GPU stopped the run (a device-side assert: the CUDA context is gone).
EXIT_DEVICE = 1


class UsageError(Exception):
    """A mistake the user can fix; ``main`` prints it on one line and returns 2."""


class _Parser(argparse.ArgumentParser):
    """argparse that raises UsageError instead of printing usage and exiting."""

    def error(self, message):
        raise UsageError(message)


# ----------------------------------------------------------------------------------------------
# tifusion body


def body_summary(data) -> dict:
    """A plain-dict description of a BodyModelData: sizes, sparsity, extent, joint tree."""
    jr = sp.csr_matrix(data.J_regressor)
    w = sp.csr_matrix(data.weights)
    jr_row_nnz = np.diff(jr.indptr)
    w_row_nnz = np.diff(w.indptr)
    lo = data.v_template.min(axis=0)
    hi = data.v_template.max(axis=0)
    names = list(data.joint_names)
    joints = [{"index": j, "name": names[j], "parent": int(p),
               "parent_name": names[p] if p >= 0 else None}
              for j, p in enumerate(data.parents.tolist())]
    meta = data.meta or {}
    licence = meta.get("licence", meta.get("license"))
    return {
        "source": str(data.source),
        "num_vertices": data.num_vertices,
        "num_faces": int(data.faces.shape[0]),
        "num_joints": data.num_joints,
        "num_betas": data.num_betas,
        "pose_blendshapes": data.posedirs is not None,
        "num_pose_features": 0 if data.posedirs is None else int(data.posedirs.shape[2]),
        "joint_regressor": {"nnz": int(jr.nnz), "min_per_joint": int(jr_row_nnz.min()),
                            "max_per_joint": int(jr_row_nnz.max())},
        "skinning_weights": {"nnz": int(w.nnz), "max_influences": int(w_row_nnz.max()),
                             "mean_influences": float(w_row_nnz.mean())},
        "bbox_min_m": lo.tolist(),
        "bbox_max_m": hi.tolist(),
        "height_m": float(hi[1] - lo[1]),  # SMPL-format templates are y-up
        "joints": joints,
        "licence": None if licence is None else str(licence),
        "meta": meta,
    }


def _format_summary(s: dict) -> str:
    def vec(v):
        return "(" + ", ".join(f"{x:+.3f}" for x in v) + ")"

    jr, w = s["joint_regressor"], s["skinning_weights"]
    pose = (f"yes (P = {s['num_pose_features']})" if s["pose_blendshapes"] else "no")
    lines = [
        f"source:             {s['source']}",
        f"vertices N:         {s['num_vertices']}",
        f"faces F:            {s['num_faces']}",
        f"joints K:           {s['num_joints']}",
        f"shape components B: {s['num_betas']}",
        f"pose blendshapes:   {pose}",
        f"joint regressor:    {jr['nnz']} nonzeros, {jr['min_per_joint']}-{jr['max_per_joint']} per joint",
        f"skinning weights:   {w['nnz']} nonzeros, at most {w['max_influences']} joints per vertex "
        f"(mean {w['mean_influences']:.2f})",
        f"template bbox (m):  {vec(s['bbox_min_m'])} .. {vec(s['bbox_max_m'])}",
        f"template height:    {s['height_m']:.3f} m",
    ]
    if s["licence"]:
        lines.append(f"licence:            {s['licence']}")
    lines.append("joint tree (index name <- parent):")
    width = max(len(j["name"]) for j in s["joints"])
    for j in s["joints"]:
        parent = "(root)" if j["parent"] < 0 else f"<- {j['parent']} {j['parent_name']}"
        lines.append(f"  {j['index']:3d} {j['name']:<{width}}  {parent}")
    return "\n".join(lines)


def _cmd_body_info(args) -> int:
    from .body.io import load_body

    summary = body_summary(load_body(args.model))
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
    else:
        print(_format_summary(summary))
    return 0


def _cmd_body_export(args) -> int:
    from .body.io import load_body, save_json, save_npz

    out = Path(args.out)
    fmt = args.format or ("json" if out.suffix.lower() == ".json" else "npz")
    if args.compact and fmt != "npz":
        raise UsageError("--compact applies to --format npz only")
    data = load_body(args.model)
    if fmt == "json":
        save_json(data, out)
    else:
        save_npz(data, out, compact=args.compact)
    layout = "json" if fmt == "json" else ("compact npz" if args.compact else "smplx npz")
    print(f"wrote {out} ({layout}: N={data.num_vertices}, K={data.num_joints}, B={data.num_betas})")
    return 0


def add_body_parser(subparsers) -> None:
    """``tifusion body info|export``: inspect and convert SMPL-format body model files."""
    body = subparsers.add_parser("body", help="inspect and convert SMPL-format body models",
                                 description="Inspect and convert SMPL-format body model files "
                                             "(.pkl, .npz, .json).")
    sub = body.add_subparsers(dest="body_command", metavar="{info,export}", required=True)

    info = sub.add_parser("info", help="print a summary of a body model",
                          description="Print sizes, sparsity, extent and the joint tree of a model.")
    info.add_argument("model", nargs="?", default="builtin",
                      help="model file (.pkl, .npz, .json) or 'builtin' (default)")
    info.add_argument("--json", action="store_true", help="print the summary as JSON")
    info.set_defaults(func=_cmd_body_info)

    export = sub.add_parser("export", help="write a body model as smplx-layout .npz or JSON",
                            description="Write a body model in the smplx .npz layout (or JSON).")
    export.add_argument("--out", required=True, help="output file")
    export.add_argument("--model", default="builtin",
                        help="model file (.pkl, .npz, .json) or 'builtin' (default)")
    export.add_argument("--format", choices=("npz", "json"), default=None,
                        help="output format (default: from the --out suffix, npz unless .json)")
    export.add_argument("--compact", action="store_true",
                        help="npz only: store the sparse matrices as CSR arrays (tifusion's layout)")
    export.set_defaults(func=_cmd_body_export)



# ----------------------------------------------------------------------------------------------
# tifusion synth


def _parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise UsageError(f"--size must look like 640x480, got {text!r}") from None
    return w, h


def _cmd_synth(args) -> int:
    from .synth.scene import SynthOptions

    w, h = _parse_size(args.size)
    betas = None
    if args.betas:
        try:
            betas = [float(x) for x in args.betas.split(",")]
        except ValueError:
            raise UsageError(f"--betas must be comma-separated numbers, got {args.betas!r}") from None
    if args.bvh and not Path(args.bvh).is_file():
        raise FileNotFoundError(2, "No such file", args.bvh)
    opts = SynthOptions(frames=args.frames, fps=args.fps, width=w, height=h, motion=args.motion,
                        bvh=args.bvh, speed=args.speed, model=args.model, betas=betas,
                        clothes=not args.no_clothes, object=not args.no_object,
                        object_shape=args.object_shape, background=not args.no_background,
                        noise=args.noise, seed=args.seed, keypoints=not args.no_keypoints,
                        start_index=args.start_index, fx=args.fx, fy=args.fy,
                        distance=args.camera_distance, camera_height=args.camera_height,
                        pitch_deg=args.camera_pitch)
    try:
        opts.validate()
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    from . import init
    from .synth.motions import MOTION_NAMES
    from .synth.scene import generate

    if not args.bvh and args.motion not in MOTION_NAMES:
        raise UsageError(f"unknown motion {args.motion!r}; known: {', '.join(MOTION_NAMES)}")
    init(args.arch)
    out = generate(args.out, opts, overwrite=args.overwrite, progress=not args.quiet)
    print(f"wrote {opts.frames} frames ({w}x{h}) to {out}")
    return 0


def add_synth_parser(subparsers) -> None:
    p = subparsers.add_parser("synth", help="generate a synthetic RGB-D sequence with ground truth",
                              description="Render an animated body (with a garment, a held object, a floor "
                                          "and a wall) into a depth/colour sequence with ground truth.")
    p.add_argument("out", help="output folder (tifusion layout)")
    p.add_argument("--frames", type=int, default=120)
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--size", default="640x480", help="WxH in pixels (focal length scales with it)")
    p.add_argument("--motion", default="wave", help="procedural motion (wave, turn, squat, arms, walk-in-place, rest)")
    p.add_argument("--bvh", default=None, help="a BVH clip (CMU skeleton) retargeted onto the built-in body")
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--model", default="builtin", help="builtin or an SMPL-format model file")
    p.add_argument("--betas", default=None, help="comma-separated shape coefficients (default: drawn from the seed)")
    p.add_argument("--seed", type=int, default=0, help="same seed => byte-identical output")
    p.add_argument("--noise", default="kinect", choices=["kinect", "none"])
    p.add_argument("--no-clothes", action="store_true")
    p.add_argument("--no-object", action="store_true")
    p.add_argument("--object-shape", default="box", choices=["box", "cylinder"])
    p.add_argument("--no-background", action="store_true")
    p.add_argument("--no-keypoints", action="store_true")
    p.add_argument("--start-index", type=int, default=0, help="index of the first frame's files")
    p.add_argument("--fx", type=float, default=525.0, help="focal length in pixels at 640x480 (scales with --size)")
    p.add_argument("--fy", type=float, default=525.0)
    p.add_argument("--camera-distance", type=float, default=2.6, help="camera to pelvis distance, metres")
    p.add_argument("--camera-height", type=float, default=0.35, help="camera centre above the pelvis, metres")
    p.add_argument("--camera-pitch", type=float, default=8.0, help="camera tilted down, degrees")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier sequence in OUT")
    p.add_argument("--arch", default="auto", choices=["auto", "cuda", "cpu"])
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_synth)

# ----------------------------------------------------------------------------------------------
# tifusion config


def _load_config(path, overrides):
    """Defaults, then the TOML file ``path`` (or None), then ``section.key=value`` overrides;
    a malformed file or key becomes a UsageError naming it."""
    from .config import Config, ConfigError

    try:
        cfg = Config.load(path) if path else Config()
        for item in overrides or []:
            if "=" not in item:
                raise UsageError(f"--set expects section.key=value, got {item!r}")
            key, value = item.split("=", 1)
            cfg.set(key.strip(), value.strip())
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    return cfg


def _cmd_config(args) -> int:
    cfg = _load_config(args.file, args.set)
    print(cfg.dump_toml(with_docs=not args.no_docs), end="")
    return 0


def add_config_parser(subparsers) -> None:
    p = subparsers.add_parser("config", help="print the configuration (defaults, a file, overrides) as TOML",
                              description="Print the pipeline configuration with units. --dump prints the "
                                          "defaults; --file FILE.toml applies a file (unknown keys are errors).")
    p.add_argument("--dump", action="store_true", help="print the configuration (the default action)")
    p.add_argument("--file", default=None, help="a TOML file to apply over the defaults")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="an override (repeatable)")
    p.add_argument("--no-docs", action="store_true", help="omit the unit comments")
    p.set_defaults(func=_cmd_config)


# ----------------------------------------------------------------------------------------------
# tifusion reconstruct


def _parse_frames(text):
    if text is None:
        return None
    try:
        a, b = text.split(":")
        start = int(a) if a else 0
        stop = int(b) if b else None
    except ValueError:
        raise UsageError(f"--frames must look like A:B (frame indices, B exclusive), got {text!r}") from None
    return (start, stop) if stop is not None else slice(start, None)


def _frame_count(flag):
    def parse(text):
        try:
            n = int(text)
        except ValueError:
            n = -1
        if n < 0:
            raise UsageError(f"{flag} expects a whole number of frames >= 0, got {text!r}")
        return n
    return parse


def _cmd_reconstruct(args) -> int:
    from .checkpoint import CheckpointError
    from .reconstruct import format_summary, reconstruct
    from .render import RenderUnavailable

    if args.turntable_views < 0:
        raise UsageError(f"--turntable-views must be >= 0, got {args.turntable_views}")

    cfg = _load_config(args.config, args.set)
    try:
        summary = reconstruct(args.sequence, args.out, cfg, arch=args.arch, frames=_parse_frames(args.frames),
                              on_bad_frame=args.on_bad_frame, progress=not args.quiet,
                              checkpoint_every=args.checkpoint_every, resume=args.resume,
                              save_every=args.save_every, render=args.render,
                              render_options={"shade": args.shade, "turntable_views": args.turntable_views},
                              model=args.model)
    except (CheckpointError, RenderUnavailable) as exc:
        raise UsageError(str(exc)) from None
    print(format_summary(summary))
    print(f"outputs in {args.out}")
    return 0


def add_reconstruct_parser(subparsers) -> None:
    p = subparsers.add_parser("reconstruct", help="fuse a depth sequence into a surfel model",
                              description="Track and fuse a depth (RGB-D or depth-only) sequence into a "
                                          "warped surfel model and track the body in it; writes body.npz "
                                          "(with a body model), surfels_ref.ply, "
                                          "surfels_live_final.ply, timings.json, run.json and run.log. "
                                          "With --checkpoint-every N a run killed at any point can be "
                                          "continued with --resume; the outputs then equal an "
                                          "uninterrupted run's.")
    p.add_argument("sequence", help="a sequence folder (tifusion, TUM or VolumeDeform layout)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--arch", default="auto", choices=["auto", "cuda", "cpu"])
    p.add_argument("--model", default="builtin", metavar="builtin|PATH|none",
                   help="the body model tracked in the surfels: the built-in body (default), an SMPL-format "
                        "model file, or none for the surfel engine alone (no body.npz)")
    p.add_argument("--config", default=None, help="a TOML configuration file (tifusion config --dump)")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="a configuration override")
    p.add_argument("--frames", default=None, metavar="A:B", help="frame indices A (inclusive) to B (exclusive)")
    p.add_argument("--on-bad-frame", default="skip", choices=["skip", "raise"],
                   help="skip and list bad frames (default), or stop at the first")
    p.add_argument("--checkpoint-every", type=_frame_count("--checkpoint-every"), default=0, metavar="N",
                   help="write OUT/checkpoint.npz (the whole tracker state and the records so far) every N "
                        "processed frames; removed when the run completes (default 0: never)")
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT/checkpoint.npz: the same sequence, --frames, --on-bad-frame and "
                        "configuration are required; frames done are not read again, run.log is appended to")
    p.add_argument("--save-every", type=_frame_count("--save-every"), default=0, metavar="N",
                   help="write the live surfels to OUT/live/surfels_live_INDEX.ply (INDEX: the frame's "
                        "index, 5 digits) every N processed frames (default 0: never)")
    p.add_argument("--render", action="store_true",
                   help="draw OUT/renders/ as the run goes: per frame the live surfels beside the input depth "
                        "(PNGs, live.mp4) and a turntable of the final reference model (needs Vulkan)")
    p.add_argument("--shade", default="normal", choices=["normal", "color"], help="surfel shading of --render")
    p.add_argument("--turntable-views", type=int, default=36, metavar="N", help="turntable views of --render")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=_cmd_reconstruct)


def _cmd_demo(args) -> int:
    from .demo import main_demo
    from .render import RenderUnavailable

    if args.frames < 2:
        raise UsageError(f"--frames must be >= 2, got {args.frames}")
    if args.size is not None:
        args.size = _parse_size(args.size)
        if args.size[0] < 64 or args.size[1] < 48:
            raise UsageError(f"--size must be at least 64x48, got {args.size[0]}x{args.size[1]}")
    try:
        return main_demo(args)
    except RenderUnavailable as exc:
        raise UsageError(str(exc)) from None


def add_demo_parser(subparsers) -> None:
    p = subparsers.add_parser("demo", help="the embedded default: synthesise, reconstruct, render, evaluate",
                              description="Generate a short synthetic RGB-D sequence of the built-in body "
                                          "(OUT/sequence), reconstruct it (OUT/run), render it (OUT/run/renders) "
                                          "and evaluate it against its ground truth (OUT/run/metrics.json), "
                                          "then print a summary table.")
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo; replaced)")
    p.add_argument("--arch", default="auto", choices=["auto", "cuda", "cpu"])
    p.add_argument("--frames", type=int, default=40, help="frames of the sequence (default 40)")
    p.add_argument("--size", default=None, metavar="WxH", help="image size (default 320x240)")
    p.add_argument("--motion", default="wave", help="built-in motion of the sequence (default wave)")
    p.add_argument("--no-render", action="store_true", help="skip the renders")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=_cmd_demo)


# ----------------------------------------------------------------------------------------------
# tifusion render


def _cmd_render(args) -> int:
    if args.turntable_views < 0:
        raise UsageError(f"--turntable-views must be >= 0, got {args.turntable_views}")
    if args.fps is not None and not args.fps > 0:
        raise UsageError(f"--fps must be positive, got {args.fps}")
    from .video import check_run

    check_run(args.out, gt_body=args.gt_body, sequence=args.sequence)   # input faults before Taichi starts
    from . import init
    from .render import RenderUnavailable
    from .video import render_run

    init(args.arch)
    try:
        done = render_run(args.out, shade=args.shade, turntable_views=args.turntable_views, fps=args.fps,
                          gt_body=args.gt_body, sequence=args.sequence, progress=not args.quiet)
    except RenderUnavailable as exc:
        raise UsageError(str(exc)) from None
    print(f"wrote {len(done['frames'])} frames, {done['live_mp4']}"
          + (f", {len(done['turntable'])} turntable views, {done['turntable_mp4']}" if done["turntable"] else ""))
    return 0


def add_render_parser(subparsers) -> None:
    p = subparsers.add_parser("render", help="draw a run's live model beside the input depth, and a turntable",
                              description="Render a finished run: per saved live model (OUT/live/, else "
                                          "surfels_live_final.ply) the surfels from the input camera beside "
                                          "the colour-mapped input depth, into OUT/renders/frames/*.png and "
                                          "OUT/renders/live.mp4; a turntable of surfels_ref.ply into "
                                          "OUT/renders/turntable/*.png and OUT/renders/turntable.mp4.")
    p.add_argument("out", help="the output folder of tifusion reconstruct")
    p.add_argument("--shade", default="normal", choices=["normal", "color"],
                   help="colour surfels by their normals (default) or their observed colours")
    p.add_argument("--turntable-views", type=int, default=36, metavar="N", help="turntable views (0: none)")
    p.add_argument("--fps", type=float, default=None, help="video frame rate (default: the sequence's, else 30)")
    p.add_argument("--gt-body", action="store_true",
                   help="overlay the ground-truth body of the sequence's gt.npz (synthetic sequences)")
    p.add_argument("--sequence", default=None, metavar="SEQ",
                   help="the input sequence folder, in place of the one run.json names")
    p.add_argument("--arch", default="auto", choices=["auto", "cuda", "cpu"])
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=_cmd_render)


# ----------------------------------------------------------------------------------------------
# tifusion eval


def _cmd_eval(args) -> int:
    from .evaluate import check_inputs, format_metrics

    if not args.completeness_radius > 0:
        raise UsageError(f"--completeness-radius must be positive, got {args.completeness_radius}")
    if args.max_points < 0:
        raise UsageError(f"--max-points must be >= 0, got {args.max_points}")
    check_inputs(args.out, args.gt)                 # input faults are reported before Taichi starts
    from . import init
    from .evaluate import evaluate

    init(args.arch)
    metrics = evaluate(args.out, args.gt, completeness_radius=args.completeness_radius,
                       max_points=args.max_points or None)
    if args.json:
        print(json.dumps(metrics, indent=1))
    else:
        print(format_metrics(metrics))
        print(f"wrote {Path(args.out) / 'metrics.json'}")
    return 0


def add_eval_parser(subparsers) -> None:
    p = subparsers.add_parser("eval", help="score a run against a synthetic sequence's ground truth",
                              description="Surface error and completeness of the saved live models against "
                                          "the ground-truth body, and joint errors of OUT/body.npz when it "
                                          "exists (millimetres); writes OUT/metrics.json and OUT/metrics.png.")
    p.add_argument("out", help="the output folder of tifusion reconstruct")
    p.add_argument("--gt", required=True, metavar="SEQ", help="the sequence folder holding gt.npz")
    p.add_argument("--completeness-radius", type=float, default=0.01, metavar="M",
                   help="a GT vertex counts as covered by a surfel this close, metres (default 0.01)")
    p.add_argument("--max-points", type=int, default=20000,
                   help="surfels per frame for the surface error (even stride; 0: all)")
    p.add_argument("--arch", default="auto", choices=["auto", "cuda", "cpu"])
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.set_defaults(func=_cmd_eval)


# ----------------------------------------------------------------------------------------------
# Entry point

#: One ``add_parser(subparsers)`` function per top-level command, in help order.
COMMANDS = [add_demo_parser, add_body_parser, add_synth_parser, add_reconstruct_parser, add_config_parser,
            add_render_parser, add_eval_parser]


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = _Parser(prog=PROG, description="Reconstruct a moving human from RGB-D video with "
                                            "surfels, a deformation graph and an SMPL-format body.")
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add_parser in COMMANDS:
        add_parser(subparsers)
    return parser


def _error_message(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.filename is not None:
        return f"{exc.filename}: {exc.strerror or exc}"
    return str(exc)


def main(argv=None) -> int:
    """Run the command line; returns the exit status (0 ok, 2 for an error the user can fix)."""
    from .body.data import ModelFormatError
    from .io.errors import SequenceError
    from .synth.bvh import BvhError

    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        return int(args.func(args) or 0)
    except SystemExit as exc:  # --help / --version
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else EXIT_USAGE)
    except (UsageError, ModelFormatError, SequenceError, BvhError, OSError) as exc:
        message = " ".join(_error_message(exc).split())  # one line, whatever the message holds
        print(f"{PROG}: error: {message}", file=sys.stderr)
        return EXIT_USAGE
    except RuntimeError as exc:
        if "CUDA_ERROR_ASSERT" not in str(exc):
            raise
        print(f"{PROG}: error: {_device_assert_message()}", file=sys.stderr)
        return EXIT_DEVICE


def _device_assert_message() -> str:
    """One line for a CUDA device-side assert: most often Taichi's memory pool ran out (the
    sparse grids of a large scene), which ``TIFUSION_CUDA_POOL_GB`` raises."""
    import os

    from .runtime import CUDA_POOL_GB

    pool = os.environ.get("TIFUSION_CUDA_POOL_GB") or f"{CUDA_POOL_GB}"
    return (f"the GPU stopped the run with a device-side assert (CUDA_ERROR_ASSERT), most often Taichi's "
            f"memory pool running out ({pool} GB): run again with a larger TIFUSION_CUDA_POOL_GB, e.g. 1; "
            f"outputs written before stay as they were")
