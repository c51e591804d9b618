"""Evaluation of the first-frame body fit (issue 5, "Initialisation"): 20 synthetic first frames.

Each frame is the last of a short synthetic sequence (``tifusion.synth``: a procedural motion
sampled at the time that shows the pose, Kinect noise, floor and wall, a loose garment and a held
object unless the case turns them off). The fit (``tifusion.solvers.body_fit``) runs on the
preprocessed frame with its mask, without and with the BODY_25 keypoints written with it; the
metric is the mean joint error over the model's joints against ``gt.npz``, metres (the issue's
target); beside it the mean over the main joints only (those a BODY_25 point names: no fingers,
thumbs, zero-length hip links or spine segments between), where the depth decides the hands'
and fingers' orientation least.

    python benchmarks/eval_body_init.py [--size 320x240] [--out benchmarks/results/body_init_eval.md]

Targets (issue 5): ≤ 5 cm in at least 18 of 20 without keypoints, ≤ 3 cm with keypoints.
"""

import argparse
import dataclasses
import datetime
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

#: (name, motion, time in seconds, extra SynthOptions)
CASES = [
    ("rest", "rest", 0.0, {}),
    ("bind A-pose", "bind", 0.0, {"seed": 1}),
    ("wave, arm up", "wave", 2.0, {"seed": 2}),
    ("wave, raising", "wave", 0.7, {"seed": 3, "clothes": False}),
    ("arms up", "arms", 1.75, {"seed": 4}),
    ("arms rising", "arms", 0.9, {"seed": 5}),
    ("arms crossed", "arms", 4.25, {"seed": 6}),
    ("arms crossed 2", "arms", 4.25, {"seed": 7, "object_shape": "cylinder"}),
    ("arms lowering", "arms", 5.5, {"seed": 8}),
    ("squat bottom", "squat", 1.5, {"seed": 9}),
    ("squat half", "squat", 0.75, {"seed": 10}),
    ("squat bottom 2", "squat", 1.5, {"seed": 11, "object_shape": "cylinder"}),
    ("turned 63°", "turn", 1.0, {"seed": 12}),
    ("turned 90°", "turn", 1.25, {"seed": 13}),
    ("turned 117°", "turn", 1.5, {"seed": 14}),
    ("turned 180°", "turn", 2.5, {"seed": 15}),
    ("turned 180° 2", "turn", 2.5, {"seed": 16, "clothes": False}),
    ("walk, left knee up", "walk-in-place", 0.35, {"seed": 17}),
    ("walk, right knee up", "walk-in-place", 1.05, {"seed": 18}),
    ("rest, no object", "rest", 0.0, {"seed": 19, "object": False}),
]

TARGET_NO_KP = 0.05
TARGET_KP = 0.03


def make_frame(root: Path, model, case, width, height):
    from tifusion.io import open_sequence
    from tifusion.synth.scene import SynthOptions, generate

    name, motion, t, extra = case
    if t <= 0:
        opt = SynthOptions(frames=1, motion=motion)
    else:
        opt = SynthOptions(frames=2, fps=1.0 / t, motion=motion)
    opt = dataclasses.replace(opt, width=width, height=height, **extra)
    path = root / name.replace(" ", "_").replace(",", "").replace("°", "deg")
    generate(path, opt, model=model, progress=False, overwrite=True)
    seq = open_sequence(path)
    idx = len(seq) - 1
    return seq, seq[idx], seq.gt()["joints"][idx]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="320x240", help="frame size WxH (default 320x240)")
    ap.add_argument("--out", default=None, help="write the markdown table here")
    ap.add_argument("--cases", type=int, default=len(CASES), help="run the first N cases only")
    ap.add_argument("--only", default=None,
                    help="semicolon-separated case names to run (a quick look; the table then covers those)")
    ap.add_argument("--keypoints-only", action="store_true",
                    help="fit with keypoints only (the no-keypoint columns repeat them)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="a BodyFitOptions field (e.g. keypoint_sigma_px=12), repeatable")
    args = ap.parse_args(argv)
    w, h = (int(v) for v in args.size.lower().split("x"))

    import tifusion
    from tifusion import SMPLModel
    from tifusion.fields.frame import Frame
    from tifusion.solvers.body_fit import BodyFitOptions, BodyFitter
    from tifusion.solvers.preprocess import PreprocessOptions, preprocess

    arch = tifusion.init(arch="cpu")
    model = SMPLModel.builtin()
    pre = PreprocessOptions(border_px=max(2, w // 64), bilateral_radius=2 if w <= 320 else 5,
                            foreground_far=4.5)
    over = {}
    for item in args.set:
        key, _, val = item.partition("=")
        if not hasattr(BodyFitOptions(), key) or not val:
            ap.error(f"--set {item!r}: expected FIELD=VALUE with a BodyFitOptions field")
        kind = type(getattr(BodyFitOptions(), key))
        over[key] = (val.lower() in ("1", "true", "yes")) if kind is bool else kind(val)
    opts = BodyFitOptions(**over)
    fitter = BodyFitter(model, h, w, opts)
    main_joints = np.unique(fitter.kp_joint_np[fitter.kp_joint_np >= 0])
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cases = CASES[: args.cases]
        if args.only:
            names = [n.strip() for n in args.only.split(";")]
            cases = [c for c in CASES if c[0] in names]
        for case in cases:
            seq, fr, joints = make_frame(Path(tmp), model, case, w, h)
            f = Frame(h, w, seq.intrinsics)
            f.upload(fr.depth, mask_np=fr.mask)
            preprocess(f, pre)
            row = [case[0]]
            for n_fit, kp in enumerate((fr.keypoints, fr.keypoints) if args.keypoints_only else (None, fr.keypoints)):
                if args.keypoints_only and n_fit:
                    row += row[1:]
                    break
                t0 = time.perf_counter()
                res = fitter.fit(f, keypoints=kp)
                dt = time.perf_counter() - t0
                out = model.forward(res.betas, res.pose, res.trans)
                err = np.linalg.norm(out.joints - joints, axis=1)
                row += [float(err.mean()), float(err.max()), res.hypothesis, dt]
                row.append(float(err[main_joints].mean()))
            rows.append(row)
            print(f"{row[0]:22s} no kp {100 * row[1]:5.1f} cm (max {100 * row[2]:5.1f}) {row[3]}  "
                  f"kp {100 * row[6]:5.1f} cm (max {100 * row[7]:5.1f}) {row[8]}  "
                  f"{row[4]:.1f}+{row[9]:.1f} s", flush=True)
    # row: name, mean, max, hyp, time, main-joint mean (no keypoints), then the same with keypoints
    n_ok = sum(r[1] <= TARGET_NO_KP for r in rows)
    n_kp = sum(r[6] <= TARGET_KP for r in rows)
    n_kp5 = sum(r[6] <= TARGET_NO_KP for r in rows)
    times = [r[4] for r in rows] + [r[9] for r in rows]
    lines = ["| frame | no keypoints: mean (cm) | max | main joints | hypothesis | "
             "with keypoints: mean (cm) | max | main joints | hypothesis | fit time s (no kp / kp) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r[0]} | {100 * r[1]:.1f} | {100 * r[2]:.1f} | {100 * r[5]:.1f} | {r[3][0]}, {r[3][1]:+.0f}° | "
                     f"{100 * r[6]:.1f} | {100 * r[7]:.1f} | {100 * r[10]:.1f} | {r[8][0]}, {r[8][1]:+.0f}° | "
                     f"{r[4]:.1f} / {r[9]:.1f} |")
    summary = (f"Without keypoints: {n_ok} of {len(rows)} at ≤ {100 * TARGET_NO_KP:.0f} cm "
               f"(mean {100 * np.mean([r[1] for r in rows]):.1f} cm; main joints "
               f"{100 * np.mean([r[5] for r in rows]):.1f} cm). With keypoints: {n_kp} of {len(rows)} at "
               f"≤ {100 * TARGET_KP:.0f} cm, {n_kp5} at ≤ {100 * TARGET_NO_KP:.0f} cm (mean "
               f"{100 * np.mean([r[6] for r in rows]):.1f} cm; main joints "
               f"{100 * np.mean([r[10] for r in rows]):.1f} cm). Fit time: mean {np.mean(times):.1f} s, "
               f"median {np.median(times):.1f} s.")
    text = "\n".join(lines) + "\n\n" + summary + "\n"
    print(text)
    if args.out:
        cmd = "python benchmarks/eval_body_init.py " + " ".join(argv if argv is not None else sys.argv[1:])
        doc = (f"# First-frame body fit: evaluation (issue 5, Initialisation)\n\n"
               f"Date: {datetime.date.today().isoformat()}. Command: `{cmd}`. Backend: Taichi {arch} "
               f"(2-core CPU). Frames {w}x{h}, Kinect noise, floor and wall, garment and held object "
               f"unless the case says otherwise; the frame's mask is used; default BodyFitOptions "
               f"({len(opts.hypotheses())} hypotheses). Error: mean (and max) over the built-in body's "
               f"{model.num_joints} joints against gt.npz; \"main joints\": the mean over the "
               f"{main_joints.size} joints a BODY_25 point names.\n\n" + text)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
