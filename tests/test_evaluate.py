"""``tifusion eval``: surface error, completeness and joint errors against a synthetic ground truth.

The run folders are built from the ground truth itself, so every metric has a known value:
surfels sampled on the GT posed mesh (surface error 0), the same pushed 5 mm out along their
faces' normals (5 mm), a body.npz of the GT joints plus known offsets (known joint errors).
Completeness is checked against a brute-force distance computation (no k-d tree).
"""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from tifusion import SMPLModel, cli
from tifusion.evaluate import evaluate, plot_metrics
from tifusion.reconstruct import surfels_ply_bytes
from tifusion.synth.scene import SynthOptions, generate
from conftest import assert_one_line_error

FRAMES = (10, 11, 12)           # the sequence's frame indices (start_index 10)
SHIFT_M = 0.005
JOINT_OFFSET_M = np.array([0.01, 0.0, 0.0])
JOINT_EXTRA_M = np.array([0.0, 0.03, 0.0])     # on one joint of the middle frame

# Named tolerances.
TOL_ON_SURFACE_MM = 1e-3       # float32 PLY positions 2.6 m away: a few 1e-4 mm of rounding
TOL_SHIFT_MEDIAN_MM = 0.02     # 5 mm along the face normal is exactly 5 mm off except near concave
TOL_SHIFT_MEAN_MM = 0.25       # folds (armpits, crotch, fingers), where the surface comes closer
TOL_JOINT_MM = 1e-6            # float64 joints: the errors are computed exactly
TOL_FRACTION = 1e-12


@pytest.fixture(scope="module")
def model(taichi_runtime):
    return SMPLModel.builtin()


@pytest.fixture(scope="module")
def gt_seq(model, tmp_path_factory):
    seq = tmp_path_factory.mktemp("eval") / "seq"
    generate(seq, SynthOptions(frames=len(FRAMES), width=64, height=48, motion="wave", noise="none", clothes=False,
                               object=False, keypoints=False, seed=3, start_index=FRAMES[0]),
             model=model, progress=False)
    with np.load(seq / "gt.npz") as npz:
        gt = {k: npz[k] for k in npz.files}
    assert list(gt["frame_index"]) == list(FRAMES)
    return seq, gt


def _posed(model, gt, t):
    out = model.forward(gt["betas"], gt["poses"][t], gt["trans"][t])
    return out.vertices.astype(np.float64), out.normals.astype(np.float64), model.faces


def _samples_on_mesh(verts, vertex_normals, faces, n, rng):
    """The mesh vertices plus n area-weighted samples on its faces: points (N + n, 3) and unit
    normals (N + n, 3): the vertex normals, then the sampled faces' normals."""
    a, b, c = (verts[faces[:, k]] for k in range(3))
    cross = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cross, axis=1)
    fn = cross / np.maximum(2.0 * area, 1e-30)[:, None]
    f = rng.choice(len(faces), size=n, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    pts = (1 - r1)[:, None] * a[f] + (r1 * (1 - r2))[:, None] * b[f] + (r1 * r2)[:, None] * c[f]
    return np.vstack([verts, pts]), np.vstack([vertex_normals, fn[f]])


def _write_ply(path, pos, normal):
    n = len(pos)
    path.write_bytes(surfels_ply_bytes(pos, normal, np.full((n, 3), 128, np.uint8), np.ones(n), np.full(n, 0.003)))


def _make_run(out, seq, clouds: dict, *, final_only=False):
    """A run folder whose live model at frame idx is clouds[idx] = (positions, normals)."""
    out.mkdir(parents=True)
    (out / "run.json").write_text(json.dumps({"sequence": str(seq), "intrinsics": {
        "width": 64, "height": 48, "fx": 52.5, "fy": 52.5, "cx": 31.5, "cy": 23.5, "depth_scale": 1000.0}}))
    if final_only:
        idx = max(clouds)
        _write_ply(out / "surfels_live_final.ply", *clouds[idx])
        (out / "timings.json").write_text(json.dumps([{"index": i} for i in sorted(clouds)]))
    else:
        (out / "live").mkdir()
        for idx, (pos, nrm) in clouds.items():
            _write_ply(out / "live" / f"surfels_live_{idx:05d}.ply", pos, nrm)
    return out


@pytest.fixture(scope="module")
def clouds(model, gt_seq):
    _, gt = gt_seq
    rng = np.random.default_rng(11)
    out = {}
    for t, idx in enumerate(FRAMES):
        verts, normals, faces = _posed(model, gt, t)
        out[idx] = _samples_on_mesh(verts, normals, faces, 4000, rng)
    return out


def test_surfels_on_the_gt_surface_score_zero_and_complete(model, gt_seq, clouds, tmp_path):
    seq, _ = gt_seq
    out = _make_run(tmp_path / "exact", seq, clouds)
    m = evaluate(out, seq, model=model)
    s = m["surface"]
    assert m["units"] == "mm" and s["frames"] == list(FRAMES)
    assert max(s["mean_mm"]) <= TOL_ON_SURFACE_MM and max(s["median_mm"]) <= TOL_ON_SURFACE_MM, s
    assert s["completeness"] == [1.0, 1.0, 1.0]
    assert m["joints"] is None
    assert json.loads((out / "metrics.json").read_text()) == json.loads(json.dumps(m))
    assert (out / "metrics.png").is_file() and m["plot_backend"] in ("matplotlib", "opencv")


def test_surfels_shifted_by_5mm_score_5mm(model, gt_seq, clouds, tmp_path):
    seq, _ = gt_seq
    shifted = {idx: (pos + SHIFT_M * nrm, nrm) for idx, (pos, nrm) in clouds.items()}
    m = evaluate(_make_run(tmp_path / "shifted", seq, shifted), seq, model=model)
    s = m["surface"]
    np.testing.assert_allclose(s["median_mm"], 1e3 * SHIFT_M, atol=TOL_SHIFT_MEDIAN_MM)
    np.testing.assert_allclose(s["mean_mm"], 1e3 * SHIFT_M, atol=TOL_SHIFT_MEAN_MM)
    assert all(v <= 1e3 * SHIFT_M + TOL_ON_SURFACE_MM for v in s["mean_mm"])   # never farther than the push
    assert s["completeness"] == [1.0, 1.0, 1.0]                                 # 5 mm is inside the 1 cm radius
    m = evaluate(tmp_path / "shifted", seq, model=model, max_points=500)
    assert all(n <= 500 for n in m["surface"]["points_used"])
    np.testing.assert_allclose(m["surface"]["median_mm"], 1e3 * SHIFT_M, atol=10 * TOL_SHIFT_MEDIAN_MM)


def test_completeness_of_half_a_model_against_brute_force(model, gt_seq, clouds, tmp_path):
    seq, gt = gt_seq
    half = {}
    for idx, (pos, nrm) in clouds.items():
        keep = pos[:, 0] < np.median(pos[:, 0])
        half[idx] = (pos[keep], nrm[keep])
    m = evaluate(_make_run(tmp_path / "half", seq, half, final_only=True), seq, model=model, plot=False)
    assert m["surface"]["frames"] == [FRAMES[-1]]          # no live/: the final model, at the last frame
    verts, normals, _ = _posed(model, gt, len(FRAMES) - 1)
    facing = verts[(normals * verts).sum(axis=1) < 0]
    pts = half[FRAMES[-1]][0].astype(np.float32).astype(np.float64)
    covered = np.zeros(len(facing), bool)
    for a in range(0, len(facing), 256):
        d2 = ((facing[a:a + 256, None, :] - pts[None]) ** 2).sum(axis=2)
        covered[a:a + 256] = d2.min(axis=1) <= 0.01 ** 2
    expected = covered.mean()
    assert 0.2 < expected < 0.8
    assert abs(m["surface"]["completeness"][0] - expected) <= TOL_FRACTION
    assert not (tmp_path / "half" / "metrics.png").exists()


def test_joint_errors_of_a_known_offset(model, gt_seq, clouds, tmp_path):
    seq, gt = gt_seq
    out = _make_run(tmp_path / "body", seq, clouds)
    names = list(gt["joint_names"])
    k_extra = 3
    joints = gt["joints"] + JOINT_OFFSET_M
    joints[1, k_extra] += JOINT_EXTRA_M
    order = np.arange(len(names))[::-1]                         # stored in another order, matched by name
    stored = np.concatenate([joints[:, order], np.zeros((len(FRAMES), 1, 3))], axis=1)
    np.savez(out / "body.npz", joints=stored, frame_index=np.array(FRAMES),
             joint_names=np.array([names[j] for j in order] + ["nose"]))
    m = evaluate(out, seq, model=model)
    j = m["joints"]
    base = 1e3 * np.linalg.norm(JOINT_OFFSET_M)
    big = 1e3 * np.linalg.norm(JOINT_OFFSET_M + JOINT_EXTRA_M)
    k = len(names)
    np.testing.assert_allclose(j["max_mm"], [base, big, base], atol=TOL_JOINT_MM)
    np.testing.assert_allclose(j["mean_mm"], [base, ((k - 1) * base + big) / k, base], atol=TOL_JOINT_MM)
    assert abs(j["mean_of_max_mm"] - (2 * base + big) / 3) <= TOL_JOINT_MM
    assert j["frames"] == list(FRAMES) and j["left_out"] == ["nose"] and len(j["joint_names"]) == k
    assert json.loads((out / "metrics.json").read_text())["joints"]["max_mm"] == j["max_mm"]


def test_plot_is_written_without_matplotlib(tmp_path, monkeypatch):
    metrics = {"surface": {"frames": [0, 1, 2, 3], "mean_mm": [1.0, 2.5, None, 2.0]},
               "joints": {"frames": [0, 1, 2, 3], "max_mm": [20.0, 35.0, 28.0, 30.0], "mean_mm": [8.0, 9, 10, 9]}}
    for name in [n for n in sys.modules if n == "matplotlib" or n.startswith("matplotlib.")] or ["matplotlib"]:
        monkeypatch.setitem(sys.modules, name, None)                    # import matplotlib... -> ImportError
    assert plot_metrics(metrics, tmp_path / "p.png") == "opencv"
    img = cv2.imread(str(tmp_path / "p.png"))[..., ::-1]
    assert img.shape == (450, 800, 3)
    for rgb in ((31, 120, 181), (214, 38, 41), (255, 128, 13)):        # each curve is drawn
        assert (np.abs(img.astype(int) - rgb).max(axis=2) <= 10).sum() > 100, rgb
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.png"]


def test_plot_with_matplotlib(tmp_path):
    pytest.importorskip("matplotlib")
    metrics = {"surface": {"frames": [0, 1], "mean_mm": [1.0, 2.0]}, "joints": None}
    assert plot_metrics(metrics, tmp_path / "p.png") == "matplotlib"
    assert cv2.imread(str(tmp_path / "p.png")) is not None


def test_eval_command(model, gt_seq, clouds, tmp_path, capsys, taichi_runtime):
    seq, gt = gt_seq
    good = _make_run(tmp_path / "good", seq, clouds)
    empty = tmp_path / "empty"
    empty.mkdir()
    no_gt = tmp_path / "no_gt"
    no_gt.mkdir()
    stray = _make_run(tmp_path / "stray", seq, {99: clouds[FRAMES[0]]})
    late = _make_run(tmp_path / "late", seq, clouds)
    np.savez(late / "body.npz", joints=gt["joints"], frame_index=np.array([10, 11, 40]))
    flat = _make_run(tmp_path / "flat", seq, clouds)
    np.savez(flat / "body.npz", joints=gt["joints"].reshape(len(FRAMES), -1), frame_index=np.array(FRAMES))
    for argv, needles in (([str(empty), "--gt", str(seq)], ("run.json",)),
                          ([str(good), "--gt", str(no_gt)], ("gt.npz",)),
                          ([str(good), "--gt", str(tmp_path / "nowhere")], ("nowhere",)),
                          ([str(stray), "--gt", str(seq)], ("surfels_live_00099.ply", "frame 99", "10..12")),
                          ([str(late), "--gt", str(seq)], ("body.npz", "40")),
                          ([str(flat), "--gt", str(seq)], ("body.npz", "(T, K, 3)")),
                          ([str(good), "--gt", str(seq), "--completeness-radius", "0"], ("--completeness-radius",))):
        status = cli.main(["eval", *argv, "--arch", "cpu"])
        assert_one_line_error(status, capsys.readouterr().err, needles, argv)
    assert not (stray / "metrics.json").exists() and not (late / "metrics.json").exists()
    # a good run, in a child process (the command starts Taichi itself)
    res = subprocess.run([sys.executable, "-m", "tifusion", "eval", str(good), "--gt", str(seq), "--arch",
                          taichi_runtime], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "surface error mean" in res.stdout and "metrics.json" in res.stdout
    m = json.loads((good / "metrics.json").read_text())
    assert m["surface"]["frames"] == list(FRAMES) and max(m["surface"]["mean_mm"]) <= TOL_ON_SURFACE_MM
    assert cv2.imread(str(good / "metrics.png")) is not None
    assert not [p for p in good.rglob(".*")]                               # no temporary files left
