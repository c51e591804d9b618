"""RGB-D sequence IO: the three readers, the tifusion-layout writer, every error path.

Sequences are small (64x48, a handful of frames) and built inside each test. The tifusion
layout is written both by SequenceWriter (round trips) and by hand with cv2.imwrite (error
cases and the readers' independence from the writer); TUM and VolumeDeform folders are always
written by hand.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import threading
import time

import cv2
import numpy as np
import pytest

from tifusion.io import (BODY25_NAMES, BadIntrinsicsError, BadJSONError, DepthFormatError, Frame,
                         ImageReadError, Intrinsics, LayoutError, MissingFramesError,
                         MissingIntrinsicsError, NoFramesError, SequenceError, SequenceWarning,
                         SequenceWriter, SizeMismatchError, TUM_CAMERAS, associate_timestamps,
                         open_sequence)
from tifusion.io import writer as writer_module

W, H = 64, 48
DEPTH_SCALE = 1000.0
# Quantisation bound of stored depth (half a raw step), plus float32 rounding of metres <= 4 m.
TOL_DEPTH = 0.5 / DEPTH_SCALE + 1e-6
TOL_DEPTH_TUM = 0.5 / 5000.0 + 1e-6
TOL_EXACT = 0.0     # integer-valued data (raw depth, colour, keypoints) must round-trip exactly
TOL_F64 = 1e-9

PREFETCH_THREAD = "tifusion-io-prefetch"


# ----------------------------------------------------------------------------------------------
# Builders


@pytest.fixture
def rng(rng_seed):
    return np.random.default_rng(rng_seed)


@pytest.fixture
def intr() -> Intrinsics:
    return Intrinsics(width=W, height=H, fx=60.0, fy=61.0, cx=31.5, cy=23.5,
                      depth_scale=DEPTH_SCALE, fps=30.0)


def _frame_data(rng, n):
    """n frames of (depth metres with holes, colour, mask, keypoints)."""
    out = []
    for _ in range(n):
        depth = rng.uniform(0.4, 3.5, (H, W)).astype(np.float32)
        depth[rng.random((H, W)) < 0.1] = 0.0
        color = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        mask = rng.random((H, W)) < 0.4
        kp = np.column_stack([rng.uniform(0, W, 25), rng.uniform(0, H, 25),
                              rng.uniform(0, 1, 25)]).astype(np.float32)
        out.append((depth, color, mask, kp))
    return out


def _write_png(path, image):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), image)


def _raw_depth(rng, scale=DEPTH_SCALE, shape=(H, W)):
    raw = rng.integers(int(0.5 * scale), int(3.0 * scale), shape).astype(np.uint16)
    raw[:3, :3] = 0
    return raw


def _hand_tifusion(root, intr, rng, indices=range(5), *, color=True):
    """A tifusion-layout folder written with cv2/json only; returns {index: raw depth}."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "intrinsics.json").write_text(json.dumps(intr.to_dict()))
    raws = {}
    for i in indices:
        raws[i] = _raw_depth(rng)
        _write_png(root / "depth" / f"{i:06d}.png", raws[i])
        if color:
            _write_png(root / "color" / f"{i:06d}.png",
                       rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
    return raws


def _prefetch_threads():
    return [t for t in threading.enumerate() if t.name == PREFETCH_THREAD and t.is_alive()]


def _wait_no_prefetch_threads(timeout=2.0):
    deadline = time.monotonic() + timeout
    for t in _prefetch_threads():
        t.join(max(0.0, deadline - time.monotonic()))
    return _prefetch_threads()


# ----------------------------------------------------------------------------------------------
# Intrinsics


def test_intrinsics_json_round_trip_and_K(tmp_path, intr):
    p = intr.to_json(tmp_path / "intrinsics.json")
    back = Intrinsics.from_json(p)
    assert back == intr
    np.testing.assert_allclose(back.K, [[60.0, 0, 31.5], [0, 61.0, 23.5], [0, 0, 1]],
                               atol=TOL_F64)
    assert not [n for n in os.listdir(tmp_path) if n.endswith(".tmp")]


@pytest.mark.parametrize("change, key", [
    ({"fx": -1.0}, "fx"), ({"fy": 0}, "fy"), ({"width": 0}, "width"), ({"height": 47.5}, "height"),
    ({"depth_scale": float("nan")}, "depth_scale"), ({"cx": "31"}, "cx"),
    ({"depth_min": 2.0, "depth_max": 1.0}, "depth_max"), ({"fps": -30}, "fps"),
])
def test_bad_intrinsics_values_name_file_and_key(tmp_path, intr, change, key):
    doc = {**intr.to_dict(), **change}
    p = tmp_path / "intrinsics.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(BadIntrinsicsError) as info:
        Intrinsics.from_json(p)
    assert "intrinsics.json" in str(info.value) and repr(key) in str(info.value)


def test_bad_intrinsics_missing_and_unknown_keys(tmp_path, intr):
    p = tmp_path / "intrinsics.json"
    doc = intr.to_dict()
    del doc["fx"]
    p.write_text(json.dumps(doc))
    with pytest.raises(BadIntrinsicsError, match=r"intrinsics\.json.*missing key.*'fx'"):
        Intrinsics.from_json(p)
    p.write_text(json.dumps({**intr.to_dict(), "depth_sacle": 1000}))
    with pytest.raises(BadIntrinsicsError, match=r"unknown key.*'depth_sacle'"):
        Intrinsics.from_json(p)


def test_intrinsics_json_syntax_error_names_line_and_column(tmp_path):
    p = tmp_path / "intrinsics.json"
    p.write_text('{\n  "width": 64,\n  "height": 48,,\n}\n')
    with pytest.raises(BadJSONError) as info:
        Intrinsics.from_json(p)
    err = info.value
    assert "intrinsics.json" in str(err) and "line 3" in str(err)
    assert (err.line, err.column) == (3, 16)  # the second comma


def test_intrinsics_constructor_validates():
    with pytest.raises(BadIntrinsicsError, match="'fx'"):
        Intrinsics(width=W, height=H, fx=0.0, fy=1.0, cx=0.0, cy=0.0)


# ----------------------------------------------------------------------------------------------
# The tifusion layout: round trip through the writer


def test_tifusion_round_trip(tmp_path, rng, intr):
    data = _frame_data(rng, 5)
    data[1][0][5, 7] = np.nan  # NaN is stored as "no measurement"
    gt = {"joints": rng.normal(size=(5, 24, 3)), "betas": rng.normal(size=10).astype(np.float32)}
    w = SequenceWriter(tmp_path / "seq", intr)
    for i, (depth, color, mask, kp) in enumerate(data):
        w.write_frame(i, depth, color=color, mask=mask, keypoints=kp)
    w.write_gt(gt)

    seq = open_sequence(tmp_path / "seq")
    assert seq.layout == "tifusion" and seq.intrinsics == intr and seq.has_color
    assert seq.indices == [0, 1, 2, 3, 4] and len(seq) == 5
    frames = list(seq)
    assert [f.index for f in frames] == seq.indices
    for f, (depth, color, mask, kp) in zip(frames, data):
        expected = np.nan_to_num(depth, nan=0.0)
        assert f.depth.dtype == np.float32 and f.depth.shape == (H, W)
        np.testing.assert_allclose(f.depth, expected, rtol=0, atol=TOL_DEPTH)
        np.testing.assert_array_equal(f.depth == 0, expected == 0)
        np.testing.assert_array_equal(f.color, color)
        np.testing.assert_array_equal(f.mask, mask)
        np.testing.assert_allclose(f.keypoints, kp, rtol=0, atol=TOL_EXACT)
        assert f.timestamp == pytest.approx(f.index / 30.0, abs=TOL_F64)
        assert f.source.endswith(f"{f.index:06d}.png")
    back = seq.gt()
    assert set(back) == set(gt)
    for key in gt:
        np.testing.assert_allclose(back[key], gt[key], rtol=0, atol=TOL_EXACT)
        assert back[key].dtype == gt[key].dtype
    assert seq.skipped == []


def test_hand_written_tifusion_layout_reads_raw_depth(tmp_path, rng, intr):
    raws = _hand_tifusion(tmp_path, intr, rng, indices=range(3), color=False)
    seq = open_sequence(tmp_path)
    assert not seq.has_color
    for f in seq:
        assert f.color is None and f.mask is None and f.keypoints is None
        np.testing.assert_allclose(f.depth, raws[f.index] / DEPTH_SCALE, rtol=0,
                                   atol=TOL_DEPTH - 0.5 / DEPTH_SCALE)


def test_depth_range_from_intrinsics_zeroes_out_of_range(tmp_path, rng, intr):
    limited = Intrinsics(**{**intr.to_dict(), "depth_min": 1.0, "depth_max": 2.0})
    raws = _hand_tifusion(tmp_path, limited, rng, indices=range(1))
    d = open_sequence(tmp_path)[0].depth
    metres = raws[0] / DEPTH_SCALE
    inside = (metres >= 1.0) & (metres <= 2.0)
    np.testing.assert_array_equal(d > 0, inside)
    np.testing.assert_allclose(d[inside], metres[inside], rtol=0, atol=1e-6)


def test_indices_start_at_100_and_frame_selection(tmp_path, rng, intr):
    _hand_tifusion(tmp_path, intr, rng, indices=range(100, 106))
    seq = open_sequence(tmp_path)
    assert seq.indices == list(range(100, 106))
    assert seq[0].index == 100 and seq[-1].index == 105
    assert seq[0].timestamp == pytest.approx(100 / 30.0, abs=TOL_F64)
    assert open_sequence(tmp_path, frames=(101, 103)).indices == [101, 102]
    assert open_sequence(tmp_path, frames=slice(100, None, 2)).indices == [100, 102, 104]
    assert open_sequence(tmp_path, frames=slice(None, 102)).indices == [100, 101]
    with pytest.raises(NoFramesError, match="100..105"):
        open_sequence(tmp_path, frames=(0, 50))


def test_gap_in_frame_numbers_raises_listing_missing(tmp_path, rng, intr):
    _hand_tifusion(tmp_path, intr, rng, indices=[100, 101, 103, 104, 107])
    with pytest.raises(MissingFramesError) as info:
        open_sequence(tmp_path)
    err = info.value
    assert err.missing == [102, 105, 106]
    assert "depth" in str(err) and "102" in str(err) and "105-106" in str(err)
    # a selection that avoids the gap is fine
    assert open_sequence(tmp_path, frames=(100, 102)).indices == [100, 101]


def test_gap_under_skip_warns_and_records(tmp_path, rng, intr, caplog):
    _hand_tifusion(tmp_path, intr, rng, indices=[100, 101, 103])
    with caplog.at_level(logging.WARNING, logger="tifusion.io"):
        with pytest.warns(SequenceWarning, match=r"missing 102"):
            seq = open_sequence(tmp_path, on_bad_frame="skip")
    assert seq.indices == [100, 101, 103]
    assert [i for i, _ in seq.skipped] == [102]
    assert any("missing 102" in r.getMessage() for r in caplog.records)
    assert [f.index for f in seq] == [100, 101, 103]


def test_missing_colour_for_one_frame_warns_and_gives_none(tmp_path, rng, intr):
    _hand_tifusion(tmp_path, intr, rng, indices=range(4))
    os.unlink(tmp_path / "color" / "000002.png")
    with pytest.warns(SequenceWarning, match=r"no colour image for frame\(s\) 2 "):
        seq = open_sequence(tmp_path)
    frames = list(seq)
    assert [f.color is None for f in frames] == [False, False, True, False]


def test_openpose_keypoints_best_person_coco_and_empty(tmp_path, rng, intr):
    _hand_tifusion(tmp_path, intr, rng, indices=range(3), color=False)
    kdir = tmp_path / "keypoints"
    kdir.mkdir()
    weak = rng.uniform(0, 40, (25, 3)).astype(np.float32)
    weak[:, 2] = 0.1
    strong = rng.uniform(0, 40, (25, 3)).astype(np.float32)
    strong[:, 2] = 0.9
    people = [{"pose_keypoints_2d": weak.ravel().tolist()},
              {"pose_keypoints_2d": strong.ravel().tolist()}]
    (kdir / "000000.json").write_text(json.dumps({"version": 1.3, "people": people}))
    coco = rng.uniform(1, 40, (18, 3)).astype(np.float32)
    # OpenPose's own file name for an image 000001.png
    (kdir / "000001_keypoints.json").write_text(
        json.dumps({"version": 1.3, "people": [{"pose_keypoints_2d": coco.ravel().tolist()}]}))
    (kdir / "000002.json").write_text(json.dumps({"version": 1.3, "people": []}))
    f0, f1, f2 = list(open_sequence(tmp_path))
    np.testing.assert_allclose(f0.keypoints, strong, rtol=0, atol=TOL_EXACT)
    # COCO-18 → BODY_25 by joint name; MidHip and the feet are "not detected"
    coco_names = ["Nose", "Neck", "RShoulder", "RElbow", "RWrist", "LShoulder", "LElbow",
                  "LWrist", "RHip", "RKnee", "RAnkle", "LHip", "LKnee", "LAnkle", "REye", "LEye",
                  "REar", "LEar"]
    for c, name in enumerate(coco_names):
        np.testing.assert_allclose(f1.keypoints[BODY25_NAMES.index(name)], coco[c], rtol=0,
                                   atol=TOL_EXACT)
    absent = [BODY25_NAMES.index(n) for n in ("MidHip", "LBigToe", "LSmallToe", "LHeel",
                                              "RBigToe", "RSmallToe", "RHeel")]
    np.testing.assert_array_equal(f1.keypoints[absent], 0.0)
    assert f2.keypoints is None


# ----------------------------------------------------------------------------------------------
# TUM RGB-D


def _tum_folder(root, rng, depth_ts, rgb_ts):
    """A TUM folder; rgb image j is filled with the value 10 + j so pairings can be read back."""
    root.mkdir(parents=True)
    raws = []
    lines = ["# depth maps", "# file: 'test.bag'", "# timestamp filename"]
    for t in depth_ts:
        raw = _raw_depth(rng, scale=5000.0, shape=(480, 640))
        _write_png(root / "depth" / f"{t:.6f}.png", raw)
        raws.append(raw)
        lines.append(f"{t:.6f} depth/{t:.6f}.png")
    (root / "depth.txt").write_text("\n".join(lines) + "\n")
    lines = ["# color images", "# timestamp filename"]
    for j, t in enumerate(rgb_ts):
        _write_png(root / "rgb" / f"{t:.6f}.png", np.full((480, 640, 3), 10 + j, np.uint8))
        lines.append(f"{t:.6f} rgb/{t:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(lines) + "\n")
    return raws


def test_tum_round_trip_association_and_intrinsics(tmp_path, rng):
    t0 = 1305031102.175304
    depth_ts = [t0 + k / 30.0 for k in range(5)]
    # rgb: jittered partners for depth 0, 1, 3, 4; none within 20 ms of depth 2 (its nearest
    # rgb is 25 ms away and nearer still to depth 3's partner); one surplus rgb at the end.
    rgb_ts = [depth_ts[0] + 0.004, depth_ts[1] - 0.006, depth_ts[2] + 0.025,
              depth_ts[3] + 0.002, depth_ts[4] - 0.009, depth_ts[4] + 0.5]
    root = tmp_path / "rgbd_dataset_freiburg1_xyz"
    raws = _tum_folder(root, rng, depth_ts, rgb_ts)
    with pytest.warns(SequenceWarning, match=r"rgb\.txt.*depth frame\(s\) 2;"):
        seq = open_sequence(root)
    assert seq.layout == "tum" and seq.indices == [0, 1, 2, 3, 4]
    assert (seq.intrinsics.fx, seq.intrinsics.fy, seq.intrinsics.cx, seq.intrinsics.cy) == \
        TUM_CAMERAS["fr1"]
    assert seq.intrinsics.depth_scale == 5000.0
    frames = list(seq)
    for f, raw, t in zip(frames, raws, depth_ts):
        np.testing.assert_allclose(f.depth, raw / 5000.0, rtol=0, atol=TOL_DEPTH_TUM - 0.5 / 5000)
        assert f.timestamp == pytest.approx(t, abs=1e-6)
    paired_rgb = [None if f.color is None else int(f.color[0, 0, 0]) - 10 for f in frames]
    assert paired_rgb == [0, 1, None, 3, 4]

    # the calibration by name, and the default for an unnamed folder
    with pytest.warns(SequenceWarning):
        assert open_sequence(root, tum_camera="fr3").intrinsics.fx == TUM_CAMERAS["fr3"][0]
    other = tmp_path / "my_capture"
    _tum_folder(other, rng, depth_ts[:2], rgb_ts[:2])
    assert open_sequence(other).intrinsics.fx == TUM_CAMERAS["default"][0]


def test_associate_timestamps_matches_tum_reference(rng):
    def reference(first, second, max_dt):  # associate.py's rule, written out naively
        pairs = sorted((abs(a - b), i, j) for i, a in enumerate(first)
                       for j, b in enumerate(second) if abs(a - b) < max_dt)
        out, used_a, used_b = [-1] * len(first), set(), set()
        for _, i, j in pairs:
            if i not in used_a and j not in used_b:
                out[i] = j
                used_a.add(i)
                used_b.add(j)
        return out

    for _ in range(20):
        first = np.sort(rng.uniform(0, 3, 60))
        second = rng.uniform(0, 3, 70)  # unsorted on purpose
        got = associate_timestamps(first, second, 0.02)
        assert got.tolist() == reference(first.tolist(), second.tolist(), 0.02)
    # one-to-one: the nearer depth frame wins the shared rgb frame
    assert associate_timestamps([0.0, 0.03], [0.018], 0.02).tolist() == [-1, 0]


def test_tum_depth_only_and_given_intrinsics(tmp_path, rng):
    root = tmp_path / "tum"
    _tum_folder(root, rng, [1.0, 1.1], [])
    os.unlink(root / "rgb.txt")
    given = Intrinsics(width=640, height=480, fx=500.0, fy=500.0, cx=320.0, cy=240.0,
                       depth_scale=5000.0)
    seq = open_sequence(root, intrinsics=given)
    assert seq.intrinsics == given and not seq.has_color
    assert [f.color for f in seq] == [None, None]
    raw = cv2.imread(str(root / "depth" / "1.000000.png"), cv2.IMREAD_UNCHANGED)
    scaled = open_sequence(root, depth_scale=1000.0)
    np.testing.assert_allclose(scaled[0].depth, raw / 1000.0, rtol=0, atol=1e-6)


def test_tum_listed_depth_file_absent(tmp_path, rng):
    root = tmp_path / "tum"
    _tum_folder(root, rng, [1.0, 1.1, 1.2], [1.0, 1.1, 1.2])
    os.unlink(root / "depth" / "1.100000.png")
    with pytest.raises(MissingFramesError, match=r"depth\.txt.*frame\(s\) 1,.*1\.100000\.png"):
        open_sequence(root)
    with pytest.warns(SequenceWarning, match="do not exist"):
        seq = open_sequence(root, on_bad_frame="skip")
    assert seq.indices == [0, 2] and [i for i, _ in seq.skipped] == [1]


# ----------------------------------------------------------------------------------------------
# VolumeDeform / SurfelWarp


def test_volumedeform_round_trip(tmp_path, rng, intr):
    raws, colors = [], []
    for i in range(4):
        raws.append(_raw_depth(rng))
        colors.append(rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
        _write_png(tmp_path / f"frame-{i:06d}.depth.png", raws[-1])
        _write_png(tmp_path / f"frame-{i:06d}.color.png", cv2.cvtColor(colors[-1],
                                                                       cv2.COLOR_RGB2BGR))
    with pytest.raises(MissingIntrinsicsError, match="intrinsics.json"):
        open_sequence(tmp_path)
    # a camera matrix text file (4x4), size from the first depth image
    (tmp_path / "depthIntrinsics.txt").write_text(
        "570 0 320 0\n0 571 240 0\n0 0 1 0\n0 0 0 1\n")
    seq = open_sequence(tmp_path)
    assert seq.layout == "volumedeform"
    assert (seq.intrinsics.fx, seq.intrinsics.fy, seq.intrinsics.width) == (570.0, 571.0, W)
    intr.to_json(tmp_path / "intrinsics.json")  # ours takes precedence
    seq = open_sequence(tmp_path)
    assert seq.intrinsics == intr and seq.indices == [0, 1, 2, 3]
    for f, raw, color in zip(seq.frames(), raws, colors):
        np.testing.assert_allclose(f.depth, raw / 1000.0, rtol=0, atol=TOL_DEPTH - 0.5e-3)
        np.testing.assert_array_equal(f.color, color)


# ----------------------------------------------------------------------------------------------
# Error cases: each names the file


def test_empty_folder_is_layout_error(tmp_path):
    with pytest.raises(LayoutError) as info:
        open_sequence(tmp_path)
    msg = str(info.value)
    assert str(tmp_path) in msg
    assert "depth.txt" in msg and "intrinsics.json" in msg and "frame-NNNNNN.depth.png" in msg
    with pytest.raises(LayoutError, match="no such folder"):
        open_sequence(tmp_path / "absent")


def test_missing_intrinsics_json(tmp_path, rng, intr):
    _hand_tifusion(tmp_path, intr, rng, indices=range(2))
    os.unlink(tmp_path / "intrinsics.json")
    with pytest.raises(MissingIntrinsicsError) as info:
        open_sequence(tmp_path)
    assert "intrinsics.json" in str(info.value)
    assert open_sequence(tmp_path, intrinsics=intr).indices == [0, 1]  # given instead


def test_bad_intrinsics_in_sequence(tmp_path, rng, intr):
    _hand_tifusion(tmp_path, intr, rng, indices=range(2))
    (tmp_path / "intrinsics.json").write_text('{"width": 64 "height": 48}')
    with pytest.raises(BadJSONError, match=r"intrinsics\.json.*line 1, column 14"):
        open_sequence(tmp_path)
    (tmp_path / "intrinsics.json").write_text(json.dumps({"width": 64, "height": 48}))
    with pytest.raises(BadIntrinsicsError, match=r"intrinsics\.json.*'fx'"):
        open_sequence(tmp_path)


def _corrupt(path, how):
    data = path.read_bytes()
    if how == "truncated":
        path.write_bytes(data[:len(data) // 2])
    elif how == "garbage":
        path.write_bytes(bytes(np.random.default_rng(1).integers(0, 256, 500, dtype=np.uint8)))
    elif how == "flipped":
        mid = len(data) // 2
        path.write_bytes(data[:mid] + bytes([data[mid] ^ 0xFF]) + data[mid + 1:])
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "no_iend":  # cut exactly at a chunk boundary: only the missing IEND shows it
        path.write_bytes(data[:-12])


@pytest.mark.parametrize("how, match", [
    ("truncated", "truncated PNG"), ("garbage", "not a PNG"), ("flipped", "CRC mismatch"),
    ("empty", "empty file"), ("no_iend", "IEND"),
])
def test_damaged_depth_png_is_image_read_error(tmp_path, rng, intr, how, match):
    _hand_tifusion(tmp_path, intr, rng, indices=range(3))
    bad = tmp_path / "depth" / "000001.png"
    _corrupt(bad, how)
    seq = open_sequence(tmp_path)
    assert seq[0].index == 0
    with pytest.raises(ImageReadError, match=match) as info:
        seq[1]
    assert "000001.png" in str(info.value) and info.value.index == 1
    assert info.value.path == str(bad)


def test_damaged_colour_png_is_image_read_error(tmp_path, rng, intr):
    _hand_tifusion(tmp_path, intr, rng, indices=range(2))
    _corrupt(tmp_path / "color" / "000000.png", "truncated")
    with pytest.raises(ImageReadError, match=r"color.000000\.png.*truncated"):
        open_sequence(tmp_path)[0]


@pytest.mark.parametrize("image, match", [
    (np.full((H, W), 100, np.uint8), "8-bit grayscale"),
    (np.full((H, W, 3), 100, np.uint8), "8-bit RGB"),
    (np.full((H, W, 3), 1000, np.uint16), "16-bit RGB"),
])
def test_wrong_depth_format(tmp_path, rng, intr, image, match):
    _hand_tifusion(tmp_path, intr, rng, indices=range(2))
    _write_png(tmp_path / "depth" / "000001.png", image)
    with pytest.raises(DepthFormatError, match=match) as info:
        open_sequence(tmp_path)[1]
    assert "000001.png" in str(info.value) and "16-bit" in str(info.value)


def test_size_mismatches(tmp_path, rng, intr):
    _hand_tifusion(tmp_path, intr, rng, indices=range(3))
    _write_png(tmp_path / "depth" / "000000.png", np.ones((H + 2, W), np.uint16))
    _write_png(tmp_path / "color" / "000001.png", np.zeros((H, W - 4, 3), np.uint8))
    _write_png(tmp_path / "mask" / "000000.png", np.zeros((H, W), np.uint8))
    _write_png(tmp_path / "mask" / "000001.png", np.zeros((H, W), np.uint8))
    _write_png(tmp_path / "mask" / "000002.png", np.zeros((H // 2, W), np.uint8))
    seq = open_sequence(tmp_path)
    with pytest.raises(SizeMismatchError, match=r"depth.000000\.png.*64x50.*64x48"):
        seq[0]
    with pytest.raises(SizeMismatchError, match=r"color.000001\.png.*60x48"):
        seq[1]
    with pytest.raises(SizeMismatchError, match=r"mask.000002\.png.*64x24"):
        seq[2]


@pytest.mark.parametrize("text, match", [
    ('{"version": 1.3, "people": [{"pose_keypoints_2d": [1, 2, 3,]}]}', "line 1, column"),
    ('{"version": 1.3}', "no 'people' list"),
    ('{"people": [{"pose_keypoints_2d": [1, 2, 3]}]}', "3 values"),
    ('{"people": [{"pose_keypoints_2d": ' + json.dumps([1.0] * 74 + ["x"]) + '}]}',
     "not a finite number"),
])
def test_bad_keypoint_json(tmp_path, rng, intr, text, match):
    _hand_tifusion(tmp_path, intr, rng, indices=range(1))
    (tmp_path / "keypoints").mkdir()
    (tmp_path / "keypoints" / "000000.json").write_text(text)
    with pytest.raises(BadJSONError, match=match) as info:
        open_sequence(tmp_path)[0]
    assert "000000.json" in str(info.value)


def test_frame_rejects_nan_depth():
    depth = np.ones((H, W), np.float32)
    depth[3, 4] = np.nan
    with pytest.raises(DepthFormatError, match="1 NaN"):
        Frame(index=0, timestamp=None, depth=depth, source="cam0")


def test_errors_are_sequence_errors_with_path_and_index(tmp_path, rng, intr):
    _hand_tifusion(tmp_path, intr, rng, indices=range(2))
    _corrupt(tmp_path / "depth" / "000001.png", "garbage")
    with pytest.raises(SequenceError) as info:
        list(open_sequence(tmp_path))
    assert info.value.index == 1 and info.value.path.endswith("000001.png")


# ----------------------------------------------------------------------------------------------
# on_bad_frame="skip"


def test_skip_corrupt_frame_in_the_middle(tmp_path, rng, intr, caplog):
    _hand_tifusion(tmp_path, intr, rng, indices=range(5))
    _corrupt(tmp_path / "depth" / "000002.png", "truncated")
    _write_png(tmp_path / "depth" / "000003.png", np.zeros((H, W), np.uint8))
    seq = open_sequence(tmp_path, on_bad_frame="skip")
    with caplog.at_level(logging.WARNING, logger="tifusion.io"):
        with pytest.warns(SequenceWarning) as record:
            got = [f.index for f in seq]
    assert got == [0, 1, 4]
    messages = [str(w.message) for w in record]
    assert any("000002.png" in m and "truncated" in m for m in messages)
    assert any("000003.png" in m and "8-bit" in m for m in messages)
    assert [i for i, _ in seq.skipped] == [2, 3]
    assert "000002.png" in seq.skipped[0][1]
    assert sum("skipping frame" in r.getMessage() for r in caplog.records) == 2
    # the same through the prefetcher
    seq = open_sequence(tmp_path, on_bad_frame="skip")
    with pytest.warns(SequenceWarning) as record:
        assert [f.index for f in seq.frames(prefetch=2)] == [0, 1, 4]
    assert ["000002.png" in str(w.message) for w in record] == [True, False]
    assert [i for i, _ in seq.skipped] == [2, 3]


def test_malformed_tum_list_and_bad_gt(tmp_path, rng, intr):
    tum = tmp_path / "tum"
    tum.mkdir()
    (tum / "depth.txt").write_text("# header\n1.0 depth/1.png\nnot-a-time depth/2.png\n")
    with pytest.raises(LayoutError, match=r"depth\.txt: line 3: expected 'timestamp filename'"):
        open_sequence(tum)
    seq_dir = tmp_path / "seq"
    _hand_tifusion(seq_dir, intr, rng, indices=range(1))
    np.savez(seq_dir / "gt.npz", x=np.array([{"a": 1}], dtype=object))
    with pytest.raises(SequenceError, match=r"gt\.npz: not a readable \.npz of plain arrays"):
        open_sequence(seq_dir).gt()
    assert open_sequence(tmp_path / "seq", frames=(0, 1)).indices == [0]


def test_io_does_not_import_taichi():
    code = "import sys, tifusion.io; assert 'taichi' not in sys.modules, 'taichi imported'"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_on_bad_frame_is_checked(tmp_path):
    with pytest.raises(ValueError, match="on_bad_frame"):
        open_sequence(tmp_path, on_bad_frame="ignore")


# ----------------------------------------------------------------------------------------------
# The prefetching iterator


def test_prefetch_yields_what_iteration_yields(tmp_path, rng, intr):
    w = SequenceWriter(tmp_path / "seq", intr, fsync=False)
    for i, (depth, color, mask, kp) in enumerate(_frame_data(rng, 7)):
        w.write_frame(i + 10, depth, color=color, mask=mask, keypoints=kp)
    seq = open_sequence(tmp_path / "seq")
    plain = list(seq)
    for prefetch in (1, 3, 16):
        fetched = list(seq.frames(prefetch=prefetch))
        assert [f.index for f in fetched] == [f.index for f in plain]
        for a, b in zip(fetched, plain):
            np.testing.assert_array_equal(a.depth, b.depth)
            np.testing.assert_array_equal(a.color, b.color)
            np.testing.assert_array_equal(a.mask, b.mask)
            np.testing.assert_array_equal(a.keypoints, b.keypoints)
    assert _wait_no_prefetch_threads() == []


def test_prefetch_raises_at_the_bad_frame(tmp_path, rng, intr):
    _hand_tifusion(tmp_path, intr, rng, indices=range(6))
    _corrupt(tmp_path / "depth" / "000003.png", "truncated")
    seq = open_sequence(tmp_path)
    got = []
    with pytest.raises(ImageReadError) as info:
        for f in seq.frames(prefetch=4):
            got.append(f.index)
    assert got == [0, 1, 2]
    assert info.value.index == 3 and "000003.png" in str(info.value)
    assert _wait_no_prefetch_threads() == []


def test_prefetch_stops_cleanly_when_consumer_stops_early(tmp_path, rng, intr):
    _hand_tifusion(tmp_path, intr, rng, indices=range(12))
    seq = open_sequence(tmp_path)
    for n, f in enumerate(seq.frames(prefetch=2)):
        if n == 1:
            break
    assert _wait_no_prefetch_threads() == []
    # an explicit close, and a with block
    it = seq.frames(prefetch=2)
    assert next(it).index == 0
    it.close()
    assert _wait_no_prefetch_threads() == []
    with pytest.raises(StopIteration):
        next(it)
    with seq.frames(prefetch=3) as it:
        assert next(it).index == 0
    assert _wait_no_prefetch_threads() == []


# ----------------------------------------------------------------------------------------------
# The writer: determinism, atomicity, overwrite


def _tree_bytes(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def test_writer_is_deterministic(tmp_path, rng, intr):
    data = _frame_data(rng, 3)
    gt = {"verts": rng.normal(size=(3, 10, 3)), "names": np.array(["a", "bc"])}
    for name in ("a", "b"):
        w = SequenceWriter(tmp_path / name, intr, fsync=False)
        for i, (depth, color, mask, kp) in enumerate(data):
            w.write_frame(i, depth, color=color, mask=mask, keypoints=kp)
        w.write_gt(gt)
    a, b = _tree_bytes(tmp_path / "a"), _tree_bytes(tmp_path / "b")
    assert len(a) == 1 + 3 * 4 + 1
    assert a == b


def test_writer_quantisation_rule(tmp_path, intr):
    depth = np.zeros((H, W), np.float32)
    depth[0, :6] = [0.0, 1.0004, 1.0006, np.nan, -1.0, 70.0]
    SequenceWriter(tmp_path, intr).write_frame(0, depth)
    raw = cv2.imread(str(tmp_path / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    assert raw[0, :6].tolist() == [0, 1000, 1001, 0, 0, 65535]


def _no_temp_files(root):
    return [p.name for p in root.rglob("*") if p.name.endswith(".tmp")]


def test_failed_encode_leaves_earlier_file_intact(tmp_path, rng, intr, monkeypatch):
    w = SequenceWriter(tmp_path, intr, fsync=False)
    depth, color, mask, kp = _frame_data(rng, 1)[0]
    w.write_frame(0, depth, color=color)
    before = _tree_bytes(tmp_path)

    def boom(*args, **kwargs):
        raise RuntimeError("encoder failed")

    monkeypatch.setattr(cv2, "imencode", boom)
    with pytest.raises(RuntimeError, match="encoder failed"):
        w.write_frame(0, depth * 2, color=255 - color)
    assert _tree_bytes(tmp_path) == before
    assert _no_temp_files(tmp_path) == []


def test_failed_replace_leaves_earlier_file_intact(tmp_path, rng, intr, monkeypatch):
    w = SequenceWriter(tmp_path, intr, fsync=False)
    depth, color, mask, kp = _frame_data(rng, 1)[0]
    w.write_frame(0, depth, color=color)
    w.write_gt({"x": np.arange(3)})
    before = _tree_bytes(tmp_path)

    def boom(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="No space"):
        w.write_frame(0, depth * 2, color=255 - color)
    with pytest.raises(OSError, match="No space"):
        w.write_gt({"x": np.arange(5)})
    monkeypatch.undo()
    assert _tree_bytes(tmp_path) == before
    assert _no_temp_files(tmp_path) == []
    np.testing.assert_array_equal(open_sequence(tmp_path)[0].color, color)


def test_writer_refuses_existing_sequence_and_overwrite_clears_it(tmp_path, rng, intr):
    data = _frame_data(rng, 4)
    w = SequenceWriter(tmp_path, intr, fsync=False)
    for i, (depth, *_rest) in enumerate(data):
        w.write_frame(i, depth)
    (tmp_path / "notes.txt").write_text("kept")
    with pytest.raises(FileExistsError, match="overwrite=True"):
        SequenceWriter(tmp_path, intr)
    w = SequenceWriter(tmp_path, intr, overwrite=True, fsync=False)
    for i, (depth, *_rest) in enumerate(data[:2]):
        w.write_frame(i, depth)
    assert open_sequence(tmp_path).indices == [0, 1]  # no stale frames 2, 3
    assert (tmp_path / "notes.txt").read_text() == "kept"


def test_writer_rejects_bad_input(tmp_path, intr):
    w = SequenceWriter(tmp_path, intr, fsync=False)
    with pytest.raises(ValueError, match="shape"):
        w.write_frame(0, np.zeros((H, W + 1), np.float32))
    with pytest.raises(TypeError, match="float metres"):
        w.write_frame(0, np.zeros((H, W), np.uint16))
    with pytest.raises(ValueError, match="object arrays"):
        w.write_gt({"x": np.array([{}, 1], dtype=object)})
    assert not (tmp_path / "depth" / "000000.png").exists()
    assert writer_module.quantize_depth(np.array([0.25]), 4.0).tolist() == [1]
