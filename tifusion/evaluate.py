"""``tifusion eval OUT --gt SEQ``: a reconstruction's errors against a synthetic sequence's ground truth.

Inputs: the run folder OUT (``run.json``, the saved live models of ``run_files.saved_live_frames``,
optionally ``body.npz``) and the sequence folder SEQ with its ``gt.npz`` (``tifusion synth``:
betas, poses, trans, joints (T, K, 3), frame_index, model), whose body model is posed per frame
(``SMPLModel.forward``) to give the GT body surface in the camera frame.

Metrics, all lengths in millimetres:

- surface error, per saved live model: the mean and the median distance of its surfels to the
  GT posed body mesh (``tifusion.metrics.point_mesh_distance``). Surfels on what is not the body
  (a garment, a held object, background left in the model) count as error too: on a sequence
  with clothes the figure includes the garment's offset. At most ``max_points`` surfels are used
  per frame (an even stride through them; ``points_used`` records how many).
- completeness, per saved live model: the fraction of the GT mesh vertices that face the camera
  (vertex normal n and position v in the camera frame with n . v < 0: the camera sits at the
  origin) that have a live surfel within ``completeness_radius`` (default 1 cm; scipy cKDTree
  over all the frame's surfels, whatever ``max_points`` says).
  Facing is not visibility: a vertex facing the camera behind another body part (a hand in front
  of the chest) still counts, so a perfect model of what the camera saw may score below 1.
- joint errors, per frame of ``OUT/body.npz`` (when it exists): the distance of each tracked joint
  to the GT joint of the same name (or index, when body.npz has no names); per frame the maximum
  over the joints (the BodyFusionVicon metric, which reports the largest marker error per frame)
  and the mean. Joints whose names the GT lacks are left out and listed.

Written into OUT, atomically: ``metrics.json`` (the dict ``evaluate`` returns; NaN stored as
null) and ``metrics.png`` (per-frame max and mean joint error and mean surface error against the
frame index; drawn with matplotlib when it can be imported, else with OpenCV, so a PNG is
always written; ``plot_backend`` says which).
"""

import io
import json
import logging
import math
import zipfile
from pathlib import Path

import numpy as np

from .io.atomic import atomic_write, atomic_write_bytes
from .run_files import RunFilesError, read_body_npz, read_run, read_surfels_ply, saved_live_frames

log = logging.getLogger("tifusion.evaluate")

__all__ = ["evaluate", "check_inputs", "read_gt", "format_metrics", "plot_metrics", "COMPLETENESS_RADIUS_M", "MAX_POINTS"]

COMPLETENESS_RADIUS_M = 0.01      # a GT vertex is covered by a live surfel this close, metres
MAX_POINTS = 20_000               # surfels per frame in the surface error (even stride above this)
UNITS = "mm"


def read_gt(gt_sequence) -> tuple[Path, dict]:
    """(path, arrays) of the ground truth: ``SEQ/gt.npz`` (or the .npz path itself).

    Raises RunFilesError naming the file when it is missing, unreadable or lacks the body keys.
    """
    p = Path(gt_sequence)
    path = p if p.suffix == ".npz" else p / "gt.npz"
    if not path.is_file():
        if not p.exists():
            raise RunFilesError(p, "no such folder (the --gt sequence)")
        raise RunFilesError(path, "no such file: the ground truth of a synthetic sequence (tifusion synth)")
    try:
        with np.load(path, allow_pickle=False) as npz:
            gt = {k: npz[k] for k in npz.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as exc:
        raise RunFilesError(path, f"not a readable .npz of plain arrays ({type(exc).__name__}: {exc})") from None
    missing = [k for k in ("betas", "poses", "trans", "joints") if k not in gt]
    if missing:
        raise RunFilesError(path, f"lacks {', '.join(missing)}")
    if "frame_index" not in gt:
        gt["frame_index"] = np.arange(len(gt["poses"]))
    gt["frame_index"] = np.asarray(gt["frame_index"]).reshape(-1).astype(np.int64)
    if not (len(gt["frame_index"]) == len(gt["poses"]) == len(gt["trans"]) == len(gt["joints"])):
        raise RunFilesError(path, "frame_index, poses, trans and joints differ in length")
    return path, gt


def _gt_model(gt: dict, model):
    from .body.model import SMPLModel

    if model is not None:
        return model
    name = str(np.asarray(gt.get("model", "builtin")).reshape(-1)[0])
    return SMPLModel.from_name(name)


def _stride(n: int, max_points: int | None) -> slice:
    return slice(None, None, max(1, math.ceil(n / max_points)) if max_points and n > max_points else 1)


def _surface_metrics(saved, gt, gt_path, model, radius_m, max_points):
    """Per saved frame: mean and median distance (mm), completeness, surfels used."""
    from scipy.spatial import cKDTree

    from .metrics import point_mesh_distance

    where = {int(i): t for t, i in enumerate(gt["frame_index"])}
    faces = model.faces
    rows = []
    for idx, ply in saved:
        t = where[idx]                      # check_inputs: every saved frame has ground truth
        body = model.forward(gt["betas"], gt["poses"][t], gt["trans"][t])
        verts = body.vertices.astype(np.float64)
        pos = read_surfels_ply(ply)["position"].astype(np.float64)
        used = pos[_stride(len(pos), max_points)]
        if len(used):
            d = 1e3 * point_mesh_distance(used, verts, faces)
            mean, median = float(d.mean()), float(np.median(d))
        else:
            mean = median = math.nan
        facing = np.einsum("ij,ij->i", body.normals.astype(np.float64), verts) < 0.0
        if len(pos) and facing.any():
            dist, _ = cKDTree(pos).query(verts[facing], distance_upper_bound=radius_m)
            completeness = float(np.isfinite(dist).mean())
        else:
            completeness = 0.0
        rows.append((idx, mean, median, completeness, len(used), len(pos)))
    return rows


def _joint_metrics(body, body_path, gt, gt_path, model_names):
    """Per body.npz frame: max and mean joint error (mm), with the joints used."""
    gt_names = [str(x) for x in np.asarray(gt.get("joint_names", model_names)).reshape(-1)]
    k_body = body["joints"].shape[1]
    if body["joint_names"] is not None:
        pairs = [(j, gt_names.index(n)) for j, n in enumerate(body["joint_names"]) if n in gt_names]
        left_out = [n for n in body["joint_names"] if n not in gt_names]
        if not pairs:
            raise RunFilesError(body_path, f"none of its joint_names is a joint of {gt_path}")
    else:
        if k_body != gt["joints"].shape[1]:
            raise RunFilesError(body_path, f"{k_body} joints and no joint_names; {gt_path} has "
                                           f"{gt['joints'].shape[1]} joints")
        pairs, left_out = [(j, j) for j in range(k_body)], []
    jb, jg = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
    where = {int(i): t for t, i in enumerate(gt["frame_index"])}      # all present: check_inputs
    t = np.array([where[int(i)] for i in body["frame_index"]], dtype=np.int64)
    err = 1e3 * np.linalg.norm(body["joints"][:, jb] - gt["joints"][t][:, jg], axis=2)    # (T, K') mm
    return err.max(axis=1), err.mean(axis=1), [gt_names[j] for j in jg], left_out


def _mean(values) -> float | None:
    a = np.asarray(values, dtype=np.float64)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else None


def _finite_or_none(values) -> list:
    return [float(v) if v is not None and math.isfinite(v) else None for v in values]


def _range(frames) -> str:
    f = np.asarray(frames)
    return f"frames {int(f.min())}..{int(f.max())}" if f.size else "no frames"


def check_inputs(out, gt_sequence):
    """Read and cross-check ``evaluate``'s inputs without Taichi: (run, gt path, gt, saved, body).

    Raises RunFilesError naming the file: run.json or gt.npz missing, a saved live model or a
    body.npz frame whose index the ground truth lacks.
    """
    out = Path(out)
    run = read_run(out)
    gt_path, gt = read_gt(gt_sequence)
    saved = saved_live_frames(out, list(gt["frame_index"]))
    known = set(int(i) for i in gt["frame_index"])
    for idx, ply in saved:
        if idx not in known:
            raise RunFilesError(ply, f"frame {idx} has no ground truth in {gt_path} ({_range(gt['frame_index'])})")
    body_path = out / "body.npz"
    body = read_body_npz(body_path)
    if body is not None:
        missing = [int(i) for i in body["frame_index"] if int(i) not in known]
        if missing:
            raise RunFilesError(body_path, f"frame(s) {', '.join(map(str, missing[:5]))}"
                                           f"{' ...' if len(missing) > 5 else ''} have no ground truth in "
                                           f"{gt_path} ({_range(gt['frame_index'])})")
    return run, gt_path, gt, saved, body


def evaluate(out, gt_sequence, *, model=None, completeness_radius: float = COMPLETENESS_RADIUS_M,
             max_points: int | None = MAX_POINTS, plot: bool = True) -> dict:
    """Score a run against ground truth (module docstring) and write OUT/metrics.json and metrics.png.

    Args:
        out: the run folder (``tifusion reconstruct --out``).
        gt_sequence: the sequence folder holding ``gt.npz`` (or the ``gt.npz`` path).
        model: an ``SMPLModel`` to pose (default: the one gt.npz names, "builtin" or a path).
        completeness_radius: metres (default 1 cm).
        max_points: surfels per frame used for the surface error (None: all).
        plot: write metrics.png.

    Needs ``tifusion.init`` (the body model runs on Taichi). Returns the metrics dict; lengths
    in millimetres. Raises RunFilesError (naming the file) for a missing run.json, gt.npz or
    live model and for frame indices the ground truth lacks.
    """
    out = Path(out)
    run, gt_path, gt, saved, body = check_inputs(out, gt_sequence)
    body_path = out / "body.npz"
    smpl = _gt_model(gt, model)
    surface = _surface_metrics(saved, gt, gt_path, smpl, float(completeness_radius), max_points)
    result = {
        "units": UNITS,
        "run": str(out), "gt": str(gt_path), "sequence": run.get("sequence"),
        "completeness_radius_m": float(completeness_radius), "max_points": max_points,
        "surface": {
            "frames": [r[0] for r in surface],
            "mean_mm": _finite_or_none(r[1] for r in surface),
            "median_mm": _finite_or_none(r[2] for r in surface),
            "completeness": [r[3] for r in surface],
            "points_used": [r[4] for r in surface], "surfels": [r[5] for r in surface],
            "mean_of_mean_mm": _mean([r[1] for r in surface]),
            "mean_of_median_mm": _mean([r[2] for r in surface]),
            "mean_completeness": _mean([r[3] for r in surface]),
        },
        "joints": None,
    }
    if body is not None:
        jmax, jmean, names, left_out = _joint_metrics(body, body_path, gt, gt_path, smpl.joint_names)
        result["joints"] = {
            "frames": [int(i) for i in body["frame_index"]],
            "max_mm": _finite_or_none(jmax), "mean_mm": _finite_or_none(jmean),
            "mean_of_max_mm": _mean(jmax), "mean_of_mean_mm": _mean(jmean),
            "joint_names": names, "left_out": left_out, "body": str(body_path),
        }
    result["plot"] = None
    result["plot_backend"] = None
    if plot:
        result["plot_backend"] = plot_metrics(result, out / "metrics.png")
        result["plot"] = "metrics.png"
    text = json.dumps(result, indent=1, allow_nan=False)
    atomic_write(out / "metrics.json", lambda fh: fh.write(text + "\n"), binary=False, fsync=False)
    return result


# ---------------------------------------------------------------------------------------------
# The plot
# ---------------------------------------------------------------------------------------------


def _series(metrics: dict) -> list[tuple[str, list, list, tuple]]:
    """(label, frames, values mm, RGB in [0, 1]) of each curve of the plot."""
    s = metrics["surface"]
    out = [("surface error, mean (mm)", s["frames"], s["mean_mm"], (0.12, 0.47, 0.71))]
    j = metrics.get("joints")
    if j:
        out += [("joint error, max (mm)", j["frames"], j["max_mm"], (0.84, 0.15, 0.16)),
                ("joint error, mean (mm)", j["frames"], j["mean_mm"], (1.0, 0.5, 0.05))]
    return [(lab, list(x), [math.nan if v is None else v for v in y], c) for lab, x, y, c in out]


def plot_metrics(metrics: dict, path) -> str:
    """Write the per-frame error plot of ``metrics`` to ``path`` (PNG, atomically); returns the
    backend used: "matplotlib" when importable, else "opencv"."""
    from .render import save_png

    try:
        png = _plot_matplotlib(_series(metrics))
    except ImportError:
        png = None
    except Exception as exc:          # a broken matplotlib install must not cost the PNG
        log.warning("matplotlib failed to draw %s (%s: %s); drawing it with OpenCV", path, type(exc).__name__, exc)
        png = None
    if png is None:
        save_png(path, _plot_opencv(_series(metrics)))
        return "opencv"
    atomic_write_bytes(path, png, fsync=False)
    return "matplotlib"


def _plot_matplotlib(series) -> bytes:
    """The plot as PNG bytes, drawn with matplotlib (ImportError when it is not installed)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    # Figure + Agg canvas directly: no pyplot, so no global backend or figure state is touched.
    fig = Figure(figsize=(8, 4.5), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for label, x, y, color in series:
        ax.plot(x, y, marker="o" if len(x) < 30 else None, markersize=3, label=label, color=color)
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("frame index")
    ax.set_ylabel("error (mm)")
    ax.set_ylim(bottom=0)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title("tifusion eval: per-frame errors")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def _nice_step(span: float, ticks: int = 5) -> float:
    raw = max(span, 1e-12) / ticks
    mag = 10.0 ** math.floor(math.log10(raw))
    return next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)


def _plot_opencv(series, size=(800, 450)) -> np.ndarray:
    """A line plot (H, W, 3) uint8 RGB of ``_series`` curves drawn with OpenCV (no matplotlib)."""
    import cv2

    w, h = size
    left, right, top, bottom = 70, 20, 30, 50
    img = np.full((h, w, 3), 255, np.uint8)
    xs = np.concatenate([np.asarray(x, float) for _, x, _, _ in series] + [np.zeros(0)])
    ys = np.concatenate([np.asarray(y, float) for _, _, y, _ in series] + [np.zeros(0)])
    ys = ys[np.isfinite(ys)]
    x0, x1 = (float(xs.min()), float(xs.max())) if xs.size else (0.0, 1.0)
    if x1 <= x0:
        x0, x1 = x0 - 1.0, x1 + 1.0
    y1 = float(ys.max()) * 1.1 if ys.size and ys.max() > 0 else 1.0
    ystep = _nice_step(y1)
    y1 = math.ceil(y1 / ystep) * ystep

    def px(x, y):
        u = left + (np.asarray(x, float) - x0) / (x1 - x0) * (w - left - right)
        v = h - bottom - np.asarray(y, float) / y1 * (h - top - bottom)
        return u, v

    font, grey, black = cv2.FONT_HERSHEY_SIMPLEX, (200, 200, 200), (0, 0, 0)
    for yv in np.arange(0.0, y1 + 0.5 * ystep, ystep):
        _, v = px(x0, yv)
        cv2.line(img, (left, int(round(v))), (w - right, int(round(v))), grey, 1)
        cv2.putText(img, f"{yv:g}", (8, int(round(v)) + 4), font, 0.4, black, 1, cv2.LINE_AA)
    xstep = max(1.0, _nice_step(x1 - x0))
    for xv in np.arange(math.ceil(x0 / xstep) * xstep, x1 + 1e-9, xstep):
        u, _ = px(xv, 0)
        cv2.line(img, (int(round(u)), h - bottom), (int(round(u)), h - bottom + 4), black, 1)
        cv2.putText(img, f"{xv:g}", (int(round(u)) - 8, h - bottom + 18), font, 0.4, black, 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (w - right, h - bottom), black, 1)
    cv2.putText(img, "frame index", (w // 2 - 40, h - 12), font, 0.45, black, 1, cv2.LINE_AA)
    cv2.putText(img, "error (mm)", (8, 18), font, 0.45, black, 1, cv2.LINE_AA)
    for k, (label, x, y, color) in enumerate(series):
        rgb = tuple(int(round(255 * c)) for c in color)
        u, v = px(x, y)
        ok = np.isfinite(v)
        uv = np.rint(np.stack([u, np.where(ok, v, 0.0)], axis=1)).astype(np.int32)
        # one polyline per run of finite values: a missing value breaks the line, as in matplotlib
        runs = np.split(np.arange(len(uv)), np.flatnonzero(~ok))
        lines = [uv[r[ok[r]]] for r in runs if ok[r].sum() > 1]
        if lines:
            cv2.polylines(img, [ln.reshape(-1, 1, 2) for ln in lines], False, rgb, 2, cv2.LINE_AA)
        pts = uv[ok]
        for p in pts if len(pts) < 30 else ():
            cv2.circle(img, (int(p[0]), int(p[1])), 3, rgb, -1, cv2.LINE_AA)
        ly = top + 16 + 18 * k
        cv2.line(img, (left + 10, ly - 4), (left + 35, ly - 4), rgb, 2, cv2.LINE_AA)
        cv2.putText(img, label, (left + 42, ly), font, 0.45, black, 1, cv2.LINE_AA)
    return img


def format_metrics(m: dict) -> str:
    """A few lines for the terminal: the means of ``evaluate``'s per-frame metrics."""
    def f(v, unit=" mm"):
        return "-" if v is None else f"{v:.2f}{unit}"

    s = m["surface"]
    lines = [f"frames with a live model  {len(s['frames'])}",
             f"surface error mean        {f(s['mean_of_mean_mm'])} (per-frame mean, averaged)",
             f"surface error median      {f(s['mean_of_median_mm'])} (per-frame median, averaged)",
             f"completeness              {f(None if s['mean_completeness'] is None else 100 * s['mean_completeness'], ' %')}"
             f" (GT vertices facing the camera within {1e3 * m['completeness_radius_m']:g} mm of a surfel)"]
    j = m.get("joints")
    if j:
        lines += [f"joint error max           {f(j['mean_of_max_mm'])} (per-frame maximum, averaged over "
                  f"{len(j['frames'])} frames)",
                  f"joint error mean          {f(j['mean_of_mean_mm'])}"]
    else:
        lines.append("joint error               - (no body.npz)")
    lines.append(f"plot                      {m['plot'] or '-'} ({m['plot_backend'] or 'not drawn'})")
    return "\n".join(lines)
