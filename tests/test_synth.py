"""The synthetic generator end to end: ground truth consistency, depth on the GT surface, determinism."""

import filecmp
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import SHARED, TOL_LBS
from tifusion import SMPLModel
from tifusion.io import open_sequence
from tifusion.metrics import point_mesh_distance
from tifusion.synth.scene import SynthOptions, generate

TOL_SURFACE = 5e-4   # back-projected noise-free depth to the GT body surface, metres (the bound)


@pytest.fixture(scope="module")
def body():
    return SMPLModel.builtin()


@pytest.fixture(scope="module")
def clean_seq(body, tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "clean"
    # depth_scale 5000: quantisation 0.1 mm, so the check measures the renderer, not the rounding
    opts = SynthOptions(frames=4, width=160, height=120, motion="squat", noise="none", seed=3,
                        depth_scale=5000.0)
    generate(out, opts, model=body, progress=False)
    return out


def test_gt_joints_equal_forward_of_stored_params(body, clean_seq):
    gt = open_sequence(clean_seq).gt()
    assert gt["joints"].shape == (4, body.num_joints, 3)
    assert list(gt["joint_names"]) == body.joint_names
    for t in range(4):
        out = body.forward(gt["betas"], gt["poses"][t], gt["trans"][t])
        assert np.abs(out.joints - gt["joints"][t]).max() <= TOL_LBS * 2
    # camera frame: the body stands in front of the camera, head up (smaller y) in the image
    j = gt["joints"][0]
    head, pelvis = body.joint_names.index("Head"), 0
    assert 1.5 < j[pelvis, 2] < 4.0 and j[head, 1] < j[pelvis, 1]


def test_clean_depth_lies_on_gt_body_surface(body, clean_seq):
    seq = open_sequence(clean_seq)
    gt = seq.gt()
    intr = seq.intrinsics
    import cv2

    for t in (0, 3):
        frame = seq[t]
        label = cv2.imread(str(clean_seq / "label" / f"{t:06d}.png"), cv2.IMREAD_UNCHANGED)
        v, u = np.nonzero((label == 1) & (frame.depth > 0))
        assert v.size > 300
        z = frame.depth[v, u].astype(np.float64)
        pts = np.stack([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z], 1)
        verts = body.forward(gt["betas"], gt["poses"][t], gt["trans"][t]).vertices
        dist = point_mesh_distance(pts[:: max(1, len(pts) // 400)], verts, body.faces)
        assert np.percentile(dist, 99) <= TOL_SURFACE
        assert np.median(dist) <= TOL_SURFACE / 2


def test_labels_masks_and_keypoints(clean_seq):
    seq = open_sequence(clean_seq)
    f = seq[1]
    import cv2

    label = cv2.imread(str(clean_seq / "label" / "000001.png"), cv2.IMREAD_UNCHANGED)
    assert set(np.unique(label)) >= {1, 2, 3, 4}          # person, clothing, object, background
    assert np.array_equal(f.mask, (label == 1) | (label == 2))
    assert f.color is not None and f.color[label == 2].mean(axis=0)[2] > f.color[label == 2].mean(axis=0)[0]
    assert f.keypoints is not None and (f.keypoints[:, 2] > 0).sum() >= 12
    # visible keypoints fall on the person or the object
    kp = f.keypoints[f.keypoints[:, 2] > 0]
    ui = np.clip(np.rint(kp[:, 0]).astype(int), 0, 159)
    vi = np.clip(np.rint(kp[:, 1]).astype(int), 0, 119)
    near = [label[max(0, y - 2): y + 3, max(0, x - 2): x + 3] for x, y in zip(ui, vi)]
    assert np.mean([np.isin(n, (1, 2, 3)).any() for n in near]) >= 0.9
    gt = seq.gt()
    assert gt["surface_points"].shape == (4, 4096, 3) and np.isfinite(gt["surface_points"]).all()
    assert np.isfinite(gt["object_pose"]).all()


def test_same_seed_gives_identical_files(body, tmp_path):
    opts = SynthOptions(frames=2, width=96, height=72, motion="wave", seed=11)
    a, b = tmp_path / "a", tmp_path / "b"
    generate(a, opts, model=body, progress=False)
    generate(b, opts, model=body, progress=False)
    files = sorted(str(p.relative_to(a)) for p in a.rglob("*") if p.is_file())
    assert len(files) >= 10
    match, mismatch, errors = filecmp.cmpfiles(a, b, files, shallow=False)
    assert not mismatch and not errors
    c = tmp_path / "c"
    generate(c, SynthOptions(frames=2, width=96, height=72, motion="wave", seed=12), model=body, progress=False)
    assert not filecmp.cmp(a / "depth" / "000000.png", c / "depth" / "000000.png", shallow=False)


def test_synth_cli_with_bvh_clip(tmp_path):
    bvh = SHARED / "data" / "mocap" / "cmu_scaled_131_01.bvh"
    if not bvh.exists():
        pytest.skip(f"{bvh} not found")
    out = tmp_path / "walk"
    env = dict(os.environ)
    proc = subprocess.run([sys.executable, "-m", "tifusion", "synth", str(out), "--bvh", str(bvh), "--frames", "3",
                           "--size", "80x60", "--arch", "cpu", "--quiet", "--no-object"],
                          capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    seq = open_sequence(out)
    assert len(seq) == 3 and seq.gt()["motion"].item() != "wave"
    # any SMPL-format file by --model (here the built-in body exported in the smplx layout)
    model_npz = tmp_path / "model.npz"
    assert subprocess.run([sys.executable, "-m", "tifusion", "body", "export", "--out", str(model_npz)],
                          capture_output=True, timeout=120).returncode == 0
    proc = subprocess.run([sys.executable, "-m", "tifusion", "synth", str(tmp_path / "m"), "--model", str(model_npz),
                           "--frames", "1", "--size", "64x48", "--arch", "cpu", "--quiet", "--motion", "arms",
                           "--camera-distance", "3.0"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert str(model_npz.resolve()) == str(np.asarray(open_sequence(tmp_path / "m").gt()["model"]).reshape(-1)[0])
    bad = subprocess.run([sys.executable, "-m", "tifusion", "synth", str(tmp_path / "x"), "--motion", "moonwalk",
                          "--frames", "1", "--arch", "cpu"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "moonwalk" in bad.stderr and "Traceback" not in bad.stderr


def test_point_mesh_distance_against_brute_force():
    """The metric used above, against an all-faces brute force on a small random mesh."""
    from tifusion.metrics import point_triangle_distance

    rng = np.random.default_rng(2)
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    pts = rng.normal(0, 0.2, (60, 3))
    got = point_mesh_distance(pts, v, f)
    tri = v[f]
    brute = np.array([point_triangle_distance(np.repeat(p[None], len(f), 0), tri[:, 0], tri[:, 1], tri[:, 2]).min()
                      for p in pts])
    assert np.abs(got - brute).max() <= 1e-12
    # and the exact geometry of one triangle
    a, b, c = (np.array([[0, 0, 0.]]), np.array([[1, 0, 0.]]), np.array([[0, 1, 0.]]))
    for p, d in (([0.2, 0.2, 0.5], 0.5), ([2, 0, 0], 1.0), ([-1, -1, 0], np.sqrt(2)), ([0.5, 0.5, 0.1], 0.1)):
        assert abs(point_triangle_distance(np.array([p], float), a, b, c)[0] - d) <= 1e-12
