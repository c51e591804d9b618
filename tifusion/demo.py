"""``tifusion demo``: the embedded default, end to end, on the built-in body.

One process, four steps, every output under ``OUT`` (default ``out/demo``):

1. ``OUT/sequence/``: a short synthetic RGB-D sequence of the built-in body (``tifusion synth``
   with the demo's options: garment, held object, floor and wall, the Kinect noise model, the
   person's mask, ground truth in ``gt.npz``);
2. ``OUT/run/``: ``tifusion reconstruct`` of it, saving the live surfels every few frames;
3. ``OUT/run/renders/``: ``tifusion render`` of the run (live surfels beside the input depth,
   PNGs and an MP4, and a turntable of the reference model) when offline rendering is
   available (Vulkan; on a CPU machine Mesa's lavapipe), else a logged note;
4. ``OUT/run/metrics.json`` and ``metrics.png``: ``tifusion eval`` against the ground truth;

then a summary table. Sizes are small by default (``DemoOptions``) so that the whole demo,
Taichi's compilation included, takes a few minutes on a 2-core CPU.
"""

import dataclasses
import logging
import shutil
import sys
import time
from pathlib import Path

log = logging.getLogger("tifusion.demo")


@dataclasses.dataclass
class DemoOptions:
    """What the demo generates and runs."""

    frames: int = 40
    """Frames of the synthetic sequence."""

    width: int = 320
    """Pixels."""

    height: int = 240
    """Pixels."""

    motion: str = "wave"
    """A built-in motion of ``tifusion synth`` (wave, squat, turn, ...)."""

    save_every: int = 4
    """Live surfels saved (and rendered) every this many frames."""

    render: bool = True
    """Draw the renders (skipped, with a note, where offline rendering is unavailable)."""

    turntable_views: int = 24
    """Views of the reference model's turntable."""

    seed: int = 0
    """Seed of the sequence's noise and scene."""


def run_demo(out="out/demo", options: DemoOptions | None = None, *, arch: str = "auto",
             progress: bool = True) -> dict:
    """Generate, reconstruct, render and evaluate (module docstring); returns a summary dict
    with the paths, ``run`` (the reconstruction's summary), ``metrics`` and ``renders``."""
    from . import SMPLModel, init
    from .config import Config
    from .evaluate import evaluate
    from .reconstruct import reconstruct
    from .synth.scene import SynthOptions, generate

    o = options or DemoOptions()
    if o.frames < 2 or o.width < 64 or o.height < 48 or o.save_every < 1:
        raise ValueError("DemoOptions: frames >= 2, width >= 64, height >= 48 and save_every >= 1 are needed")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    chosen = init(arch)
    seq_dir, run_dir = out / "sequence", out / "run"
    body = SMPLModel.builtin()          # one body for the sequence and the evaluation (one runtime)
    # SynthOptions scales its 640x480 focal length (525 px) to the frame size itself
    generate(seq_dir, SynthOptions(frames=o.frames, width=o.width, height=o.height, motion=o.motion,
                                   seed=o.seed),
             model=body, overwrite=True, progress=progress)
    t_seq = time.perf_counter()
    if run_dir.exists():
        shutil.rmtree(run_dir)
    summary = reconstruct(seq_dir, run_dir, Config(), arch=chosen, save_every=o.save_every, progress=progress,
                          model=body)
    t_run = time.perf_counter()
    renders = None
    if o.render:
        from .render import RenderUnavailable, vulkan_available
        from .video import render_run

        if vulkan_available():
            try:
                renders = render_run(run_dir, turntable_views=o.turntable_views, progress=False)
            except RenderUnavailable as exc:
                log.warning("renders skipped: %s", exc)
        else:
            log.warning("renders skipped: offline rendering needs Vulkan (on a CPU machine: "
                        "apt-get install mesa-vulkan-drivers libvulkan1)")
    t_render = time.perf_counter()
    metrics = evaluate(run_dir, seq_dir, model=body)
    t_eval = time.perf_counter()
    return {"out": out, "sequence": seq_dir, "run_dir": run_dir, "arch": chosen, "run": summary,
            "metrics": metrics, "renders": renders,
            "seconds": {"sequence": t_seq - t0, "reconstruct": t_run - t_seq, "render": t_render - t_run,
                        "eval": t_eval - t_render, "total": t_eval - t0}}


def format_demo(result: dict) -> str:
    """The demo's summary table (reconstruction, renders, errors against the ground truth)."""
    from .evaluate import format_metrics
    from .reconstruct import format_summary

    s = result["seconds"]
    lines = ["== tifusion demo ==", f"sequence   {result['sequence']}", f"outputs    {result['run_dir']}", "",
             format_summary(result["run"]), ""]
    r = result["renders"]
    if r:
        lines.append(f"renders    {len(r['frames'])} frames, {r['live_mp4']}"
                     + (f"; turntable {r['turntable_mp4']}" if r.get("turntable_mp4") else ""))
    else:
        lines.append("renders    skipped (see the log)")
    lines += ["", format_metrics(result["metrics"]), "",
              f"time       {s['total']:.0f} s (sequence {s['sequence']:.0f}, reconstruct {s['reconstruct']:.0f}, "
              f"render {s['render']:.0f}, eval {s['eval']:.0f}) on {result['arch']}"]
    return "\n".join(lines)


def main_demo(args) -> int:
    """The CLI entry (``tifusion demo``)."""
    o = DemoOptions(frames=args.frames, motion=args.motion, render=not args.no_render)
    if args.size:
        o.width, o.height = args.size
    result = run_demo(args.out, o, arch=args.arch, progress=not args.quiet)
    sys.stdout.write(format_demo(result) + "\n")
    return 0
