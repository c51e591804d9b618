"""``tifusion reconstruct`` end to end on a small synthetic sequence with bad frames (in process)."""

import json

import numpy as np
import pytest
import trimesh

from tifusion import cli
from tifusion.io.png import encode_png
from tifusion.reconstruct import PLY_PROPERTIES, surfels_ply_bytes
from tifusion.synth.scene import SynthOptions, generate


#: Fewer body-fit starting poses than the defaults (the full set: benchmarks/eval_body_init.py).
FAST_FIT = ["--set", 'body_fit.poses=["down", "a"]', "--set", "body_fit.headings_deg=[0.0, 180.0]",
            "--set", "body_fit.fine_iterations=12", "--set", "body_fit.keep_best=1"]
TOL_JOINTS_CM = 5.0     # mean joint error of every frame with the body (the fit's bound)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """8 frames at 160x120 (the sizes and capacities of test_surfel_fusion's runs): frame 3's
    depth PNG truncated, frame 5's all zero, frame 6's 8-bit."""
    root = tmp_path_factory.mktemp("reconstruct")
    seq = root / "seq"
    generate(seq, SynthOptions(frames=8, width=160, height=120, motion="wave", noise="none", clothes=False,
                               object=False, seed=5), progress=False)
    d = seq / "depth"
    b = (d / "000003.png").read_bytes()
    (d / "000003.png").write_bytes(b[: len(b) // 2])
    (d / "000005.png").write_bytes(encode_png(np.zeros((120, 160), np.uint16)))
    (d / "000006.png").write_bytes(encode_png(np.full((120, 160), 200, np.uint8)))
    out = root / "out"
    status = cli.main(["reconstruct", str(seq), "--out", str(out), "--arch", "cpu", "--quiet",
                       "--set", "capacity.surfels=40000", "--set", "capacity.nodes=2048", *FAST_FIT])
    return status, seq, out


def test_outputs_exist_and_parse(run):
    status, seq, out = run
    assert status == 0
    summary = json.loads((out / "run.json").read_text())
    timings = json.loads((out / "timings.json").read_text())
    skipped = {s["index"]: s["reason"] for s in summary["skipped"]}
    assert set(skipped) == {3, 5, 6}, skipped
    assert "truncated" in skipped[3] and "foreground" in skipped[5] and "000006.png" in skipped[6]
    assert summary["frames_processed"] == 5 and len(timings) == 6      # frame 5 was read, then skipped
    assert summary["surfels"] > 500 and summary["nodes"] > 20
    assert summary["config"]["capacity"]["surfels"] == 40000
    log = (out / "run.log").read_text()
    assert "skipped" in log and "done" in log
    for name in ("surfels_ref.ply", "surfels_live_final.ply"):
        cloud = trimesh.load(out / name)
        assert len(cloud.vertices) == summary["surfels"]
        assert np.isfinite(cloud.vertices).all()
        assert 1.5 < np.median(cloud.vertices[:, 2]) < 3.5                 # the body, 2.6 m away
        raw = cloud.metadata["_ply_raw"]["vertex"]["data"]
        assert set(n for n, _ in PLY_PROPERTIES) <= set(raw.dtype.names)
        nrm = np.stack([raw["nx"], raw["ny"], raw["nz"]], -1)
        assert np.allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-3)
        assert (raw["confidence"] >= 1).all() and (raw["radius"] > 0).all()


def test_body_npz_follows_the_sequence(run):
    """body.npz: one record per frame that reached the engine; the frame the engine skipped
    (no person) keeps the body and the next one is fitted again; joints near the ground truth."""
    status, seq, out = run
    assert status == 0
    summary = json.loads((out / "run.json").read_text())
    with np.load(out / "body.npz") as z:
        body = {k: z[k] for k in z.files}
    assert list(body["frames"]) == [0, 1, 2, 4, 5, 7]                  # 3 and 6 unreadable
    assert list(body["status"]) == ["reinitialised", "tracked", "tracked", "tracked", "skipped", "reinitialised"]
    T, K = len(body["frames"]), len(body["joint_names"])
    assert body["poses"].shape == (T, 3 * K) and body["trans"].shape == (T, 3) and body["joints"].shape == (T, K, 3)
    assert body["betas"].ndim == 1 and np.isfinite(body["joints"]).all()
    gt = np.load(seq / "gt.npz")
    where = {int(i): t for t, i in enumerate(gt["frame_index"])}
    for t, idx in enumerate(body["frames"]):
        err = 100 * np.linalg.norm(body["joints"][t] - gt["joints"][where[int(idx)]], axis=1).mean()
        assert err <= TOL_JOINTS_CM, (int(idx), err)
    assert summary["body"]["frames"] == T and summary["body"]["reinitialised"] == 2


def test_summary_counts_the_reinitialisations():
    from tifusion.reconstruct import _reinit_text

    assert _reinit_text([]) == "none"
    assert _reinit_text([{"frame": 27, "reason": "quality"}, {"frame": 30, "reason": "periodic"}]) == \
        "2: frame 27 (quality), frame 30 (periodic)"


def test_ply_writer_round_trip():
    rng = np.random.default_rng(0)
    n = 50
    pos = rng.normal(size=(n, 3))
    nrm = rng.normal(size=(n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    col = rng.integers(0, 256, (n, 3))
    data = surfels_ply_bytes(pos, nrm, col, rng.uniform(1, 9, n), rng.uniform(1e-3, 5e-3, n))
    body = data[data.index(b"end_header\n") + len(b"end_header\n"):]
    rec = np.frombuffer(body, dtype=[(k, t) for k, t in PLY_PROPERTIES])
    assert np.allclose(np.stack([rec["x"], rec["y"], rec["z"]], -1), pos, atol=1e-6)
    assert np.array_equal(np.stack([rec["red"], rec["green"], rec["blue"]], -1), col)
    with pytest.raises(ValueError, match="non-finite"):
        surfels_ply_bytes(np.full((1, 3), np.nan), nrm[:1], col[:1], [1.0], [1e-3])


def test_bad_arguments_give_one_line_errors(run, tmp_path, capsys):
    _, seq, _ = run
    bad_model = tmp_path / "bad_model.npz"
    np.savez(bad_model, v_template=np.zeros((3, 3)))                  # no faces, weights, ...
    for argv, needle in (
            (["reconstruct", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")], "nowhere"),
            (["reconstruct", str(seq), "--out", str(tmp_path / "o"), "--config", str(tmp_path / "x.toml")], "x.toml"),
            (["reconstruct", str(seq), "--out", str(tmp_path / "o"), "--set", "warp.bogus=1"], "bogus"),
            (["reconstruct", str(seq), "--out", str(tmp_path / "o"), "--frames", "3-5"], "--frames"),
            (["reconstruct", str(seq), "--out", str(tmp_path / "o"), "--model", str(tmp_path / "nobody.npz")],
             "nobody.npz"),
            (["reconstruct", str(seq), "--out", str(tmp_path / "o"), "--model", str(bad_model)], "bad_model.npz")):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("tifusion: error:") and "\n" not in err and needle in err, err
    assert not (tmp_path / "o").exists()
    # every frame blank: a clear error, no model files
    blank = tmp_path / "blank"
    import shutil
    shutil.copytree(seq, blank)
    for png in (blank / "depth").glob("*.png"):
        png.write_bytes(encode_png(np.zeros((120, 160), np.uint16)))
    assert cli.main(["reconstruct", str(blank), "--out", str(tmp_path / "b"), "--arch", "cpu", "--quiet",
                     "--set", "capacity.surfels=40000", "--set", "capacity.nodes=2048"]) == 2
    err = capsys.readouterr().err.strip()
    assert "could be processed" in err and "\n" not in err, err
    assert not (tmp_path / "b" / "surfels_live_final.ply").exists() and (tmp_path / "b" / "run.log").exists()


def test_package_exposes_the_engine():
    import tifusion
    from tifusion.config import Config
    from tifusion.surfel_fusion import SurfelFusion

    assert tifusion.SurfelFusion is SurfelFusion and tifusion.Config is Config


def _video_frames(path):
    import cv2

    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(img)
    cap.release()
    return frames


def test_render_flag_draws_every_processed_frame(run, tmp_path):
    """``--render``: one composite per processed frame (PNG and live.mp4), the surfel half shows
    the person where the depth half has the near body, and a turntable of the reference."""
    from tifusion import render

    if not render.vulkan_available():
        pytest.skip("no Vulkan device: GGUI cannot render (apt-get install mesa-vulkan-drivers libvulkan1)")
    import cv2

    _, seq, _ = run
    out = tmp_path / "rendered"
    status = cli.main(["reconstruct", str(seq), "--out", str(out), "--arch", "cpu", "--quiet", "--render", "--model", "none",
                       "--turntable-views", "4", "--set", "capacity.surfels=40000", "--set", "capacity.nodes=2048"])
    assert status == 0
    summary = json.loads((out / "run.json").read_text())
    pngs = sorted((out / "renders" / "frames").glob("frame_*.png"))
    assert [int(p.stem.split("_")[1]) for p in pngs] == [0, 1, 2, 4, 7]          # the processed frames
    assert summary["renders"]["frames"] == 5
    assert len(_video_frames(out / "renders" / "live.mp4")) == 5
    assert len(_video_frames(out / "renders" / "turntable.mp4")) == 4
    img = cv2.imread(str(pngs[-1]))[:, :, ::-1]
    h, w = img.shape[0], img.shape[1] // 2
    assert (h, w) == (120, 160)
    left, right = img[:, :w].astype(int), img[:, w:].astype(int)
    drawn = left.sum(-1) > 30                                   # surfels on the black background
    assert 200 < drawn.sum() < 0.5 * h * w
    # the drawn person sits where the depth half is valid (the depth map shows the scene)
    assert (right[drawn].sum(-1) > 0).mean() > 0.95


def test_demo_command_runs_end_to_end(tmp_path):
    """``tifusion demo`` (small): sequence, reconstruction, renders, metrics and the summary."""
    import subprocess
    import sys

    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "tifusion", "demo", "--out", str(out), "--arch", "cpu",
                           "--frames", "5", "--size", "320x240", "--quiet"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "surface error mean" in proc.stdout and "frames processed   5 of 5 read" in proc.stdout
    metrics = json.loads((out / "run" / "metrics.json").read_text())
    err = metrics["surface"]["mean_of_mean_mm"]
    assert err is not None and 0.0 < err < 40.0          # garment and object count against the bare body
    assert (out / "sequence" / "gt.npz").is_file() and (out / "run" / "surfels_ref.ply").is_file()
    from tifusion import render

    if render.vulkan_available():
        assert (out / "run" / "renders" / "live.mp4").is_file()
