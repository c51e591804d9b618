"""Checkpoints: the engine's state round trip, ``tifusion reconstruct --checkpoint-every / --resume``
after a SIGKILL, bad checkpoints, and ``--save-every``.

Determinism. Float atomics make two multi-threaded CPU runs of the same sequence differ: on the
16-frame 160x120 sequence below (2 threads) two uninterrupted runs ended up to 6.4e-5 m apart in
surfel positions, 1e-2 in normals and 8.6e-3 in node dual-quaternion components, and the row
order of the nodes differed (it follows atomic scheduling). With one CPU thread
(``cpu_max_num_threads=1``, which Taichi also takes from ``TI_CPU_MAX_NUM_THREADS``) every run
is bit-identical, so these tests run single-threaded and compare with TOL_EXACT = 0: a resumed
or restored run must reproduce the uninterrupted one bit for bit, which any state the
checkpoint missed would break.

One engine per Taichi runtime: Taichi 1.7's LLVM runtime keeps per-SNode tables for the first
1024 SNode ids and one SurfelFusion takes about 580, so a second engine in the same runtime
overwrites the first one's sparse allocators (a segfault). The round trip therefore
restores into a fresh runtime (``tifusion.init`` again), as a resumed process does.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import types
import warnings

import numpy as np
import pytest
import trimesh

import tifusion
from tifusion import cli
from tifusion.checkpoint import CheckpointError, load_checkpoint, restore_checkpoint, save_checkpoint
from tifusion.config import Config
from tifusion.io import open_sequence
from tifusion.io.errors import SequenceWarning
from tifusion.io.png import encode_png
from tifusion.reconstruct import PLY_PROPERTIES
from tifusion.surfel_fusion import SurfelFusion
from tifusion.synth.scene import SynthOptions, generate

TOL_EXACT = 0.0          # single-threaded CPU runs are bit-identical (module docstring)
FRAMES = 16
CAPACITY = ["--set", "capacity.surfels=40000", "--set", "capacity.nodes=2048"]
# A reinitialisation every 3 processed frames: one before the first checkpoint, others after it.
# Fewer body-fit starting poses than the defaults (two fits per run: frame 0 and after the gap).
FAST_FIT = ["--set", 'body_fit.poses=["down", "a"]', "--set", "body_fit.headings_deg=[0.0]",
            "--set", "body_fit.fine_iterations=10", "--set", "body_fit.keep_best=1"]
RUN_ARGS = ["--arch", "cpu", "--quiet", *CAPACITY, "--set", "pipeline.reinit_every=3",
            "--checkpoint-every", "4", "--save-every", "2", *FAST_FIT]
SINGLE_THREAD = dict(os.environ, TI_CPU_MAX_NUM_THREADS="1")


@pytest.fixture(scope="module", autouse=True)
def taichi_runtime(request):
    """This module's runtime: single-threaded on the CPU (see the module docstring)."""
    arch = request.config.getoption("--arch")
    tifusion.init(arch=arch, debug=False, **({"cpu_max_num_threads": 1} if arch == "cpu" else {}))
    yield arch
    import taichi as ti

    ti.reset()


@pytest.fixture(scope="module")
def seq_path(tmp_path_factory):
    """16 frames at 160x120 (test_reconstruct's sizes): frame 1's depth PNG truncated (the reader
    skips it), frame 2's depth all zero (the engine skips it)."""
    seq = tmp_path_factory.mktemp("checkpoint") / "seq"
    generate(seq, SynthOptions(frames=FRAMES, width=160, height=120, motion="wave", noise="none", clothes=False,
                               object=False, seed=5), progress=False)
    png = seq / "depth" / "000001.png"
    b = png.read_bytes()
    png.write_bytes(b[: len(b) // 2])
    (seq / "depth" / "000002.png").write_bytes(encode_png(np.zeros((120, 160), np.uint16)))
    return seq


def _config():
    cfg = Config()
    cfg.capacity.surfels, cfg.capacity.nodes = 40000, 2048
    cfg.set("pipeline.reinit_every", "3")
    return cfg


def _assert_same(a, b, where="state"):
    """Nested dicts/lists of arrays and plain values equal: arrays with dtype, shape and values
    within TOL_EXACT."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), (where, sorted(set(a) ^ set(b)))
        for k in a:
            _assert_same(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, (np.ndarray, np.generic)):
        b = np.asarray(b)
        assert a.dtype == b.dtype and a.shape == b.shape, (where, a.dtype, b.dtype, a.shape, b.shape)
        assert np.array_equal(a, b) or np.allclose(a, b, rtol=0.0, atol=TOL_EXACT), where
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same(x, y, f"{where}/{i}")
    else:
        assert a == b, (where, a, b)


# ---------------------------------------------------------------------------- engine state


@pytest.fixture(scope="module")
def reference(seq_path, taichi_runtime):
    """One engine over the first 12 frames read, its state after the 7th (a reinitialisation
    and a skipped frame behind it) and numpy copies of the end; the runtime is re-initialised
    afterwards, so only numpy leaves the fixture."""
    seq = open_sequence(seq_path, on_bad_frame="skip")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SequenceWarning)
        frames = list(seq)                # 15 frames: index 1 is unreadable
    engine = SurfelFusion(_config(), seq.intrinsics)
    for fr in frames[:7]:
        engine.process(fr)
    state = engine.state_dict()
    for fr in frames[7:12]:
        engine.process(fr)
    end = {"surfels": engine.surfels.to_numpy(), "graph": engine.graph.to_numpy(),
           "reinit_log": list(engine.reinit_log), "timings": len(engine.timings)}
    tifusion.init(arch=taichi_runtime, debug=False, **({"cpu_max_num_threads": 1} if taichi_runtime == "cpu" else {}))
    return {"seq": seq, "frames": frames, "state": state, "end": end}


def test_state_round_trip_and_continuation(reference, tmp_path, taichi_runtime):
    state = reference["state"]
    assert state["counters"]["t"] == 6 and state["counters"]["skipped"][0][0] == 2
    assert state["counters"]["reinit_log"] == [[3, "periodic"]]
    assert state["surfels"]["count"] > 500 and state["graph"]["count"] > 20
    assert state["node_index"]["count"] == state["graph"]["count"]
    # a fresh engine (nothing processed, fields not built) takes the state: every array equal
    restored = SurfelFusion(_config(), reference["seq"].intrinsics)
    restored.load_state_dict(state)
    _assert_same(state, restored.state_dict())
    # through a checkpoint file as well
    path = save_checkpoint(tmp_path / "c.npz", restored, {"note": "x", "n": np.arange(3, dtype=np.int16)})
    ck = load_checkpoint(path, config=_config(), intrinsics=reference["seq"].intrinsics)
    _assert_same(state, ck["state"])
    _assert_same({"note": "x", "n": np.arange(3, dtype=np.int16)}, ck["extra"])
    assert ck["format"] == 1 and ck["arch"] == taichi_runtime
    # continued over the same 5 frames, it ends where the uninterrupted engine ended
    for fr in reference["frames"][7:12]:
        restored.process(fr)
    end = reference["end"]
    assert restored.reinit_log == end["reinit_log"] and len(restored.timings) == end["timings"]
    if taichi_runtime != "cpu":
        pytest.skip("bit-exact continuation needs the single-threaded CPU backend (float atomics)")
    _assert_same(end["surfels"], restored.surfels.to_numpy(), "surfels")
    _assert_same(end["graph"], restored.graph.to_numpy(), "graph")


def test_state_of_an_engine_that_has_not_run(reference):
    intr = reference["seq"].intrinsics
    empty = SurfelFusion(_config(), intr).state_dict()
    assert empty["built"] is False and "surfels" not in empty
    fresh = SurfelFusion(_config())                   # intrinsics come from the state
    fresh.load_state_dict(empty)
    assert fresh.intrinsics == intr and fresh.t == 0
    other = _config()
    other.set("fusion.depth_threshold", "0.05")
    with pytest.raises(ValueError, match=r"fusion\.depth_threshold"):
        SurfelFusion(other, intr).load_state_dict(empty)


def test_checkpoint_files_that_do_not_fit(reference, tmp_path):
    intr = reference["seq"].intrinsics
    # the saved state stands in for an engine: a second engine must not share the runtime
    path = save_checkpoint(tmp_path / "c.npz", types.SimpleNamespace(state_dict=lambda: reference["state"]), {})
    other = _config()
    other.set("warp_solver.gn_iterations", "7")
    with pytest.raises(CheckpointError, match=r"c\.npz: .*warp_solver\.gn_iterations"):
        load_checkpoint(path, config=other)
    import dataclasses

    with pytest.raises(CheckpointError, match=r"c\.npz: .*intrinsics \(fx 131\.25 vs 130"):
        load_checkpoint(path, config=_config(), intrinsics=dataclasses.replace(intr, fx=130.0))
    # another format version
    with np.load(path, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    meta = json.loads(str(arrays["meta"]))
    meta["format"] = 99
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez_compressed(tmp_path / "v99.npz", **arrays)
    with pytest.raises(CheckpointError, match=r"v99\.npz: checkpoint format 99"):
        load_checkpoint(tmp_path / "v99.npz")
    # restore_checkpoint checks against the engine's own configuration
    with pytest.raises(CheckpointError, match=r"c\.npz"):
        restore_checkpoint(path, SurfelFusion(other, intr))
    with pytest.raises(CheckpointError, match=r"nowhere\.npz: no such checkpoint file"):
        load_checkpoint(tmp_path / "nowhere.npz")


# ---------------------------------------------------------------------------- kill and resume


def _reconstruct(seq, out, *extra):
    return [sys.executable, "-m", "tifusion", "reconstruct", str(seq), "--out", str(out), *RUN_ARGS, *extra]


@pytest.fixture(scope="module")
def killed_and_resumed(seq_path, tmp_path_factory):
    """Run B uninterrupted, then run A (one CPU thread each; B first, so that A and its resumed
    run load the kernels B compiled from Taichi's offline cache); SIGKILL A once a checkpoint
    exists and a frame after it was done, then resume A. Returns the folders and a copy of the
    checkpoint A was resumed from."""
    root = tmp_path_factory.mktemp("kill")
    a, b = root / "A", root / "B"
    logs = {name: open(root / f"{name}.log", "w") for name in ("A", "B")}      # pipes could fill up
    proc_b = subprocess.Popen(_reconstruct(seq_path, b), env=SINGLE_THREAD, stdout=logs["B"], stderr=logs["B"])
    proc_b.wait(timeout=900)
    proc_a = subprocess.Popen(_reconstruct(seq_path, a), env=SINGLE_THREAD, stdout=logs["A"], stderr=logs["A"])
    # processed frames: indices 0, 3, 4, ...; checkpoint after the 4th (index 5), live PLYs after
    # every 2nd: index 7's is the 6th, done after the first checkpoint and before the second
    deadline = time.monotonic() + 300
    try:
        while not ((a / "checkpoint.npz").exists() and (a / "live" / "surfels_live_00007.ply").exists()):
            assert proc_a.poll() is None, (root / "A.log").read_text()[-3000:]
            assert time.monotonic() < deadline, "no checkpoint within 300 s"
            time.sleep(0.01)
    finally:
        proc_a.send_signal(signal.SIGKILL)
        proc_a.wait()
    killed = {"returncode": proc_a.returncode, "files": sorted(p.name for p in a.iterdir())}
    shutil.copy(a / "checkpoint.npz", root / "checkpoint_copy.npz")
    resumed = subprocess.run(_reconstruct(seq_path, a, "--resume"), env=SINGLE_THREAD, capture_output=True,
                             text=True, timeout=600)
    proc_b.wait(timeout=600)
    for fh in logs.values():
        fh.close()
    assert proc_b.returncode == 0, (root / "B.log").read_text()[-3000:]
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    return {"A": a, "B": b, "killed": killed, "resumed": resumed, "checkpoint": root / "checkpoint_copy.npz",
            "seq": seq_path}


def _ply(path):
    data = path.read_bytes()
    body = data[data.index(b"end_header\n") + len(b"end_header\n"):]
    return np.frombuffer(body, dtype=list(PLY_PROPERTIES))


def test_killed_run_resumes_to_the_uninterrupted_outputs(killed_and_resumed):
    r = killed_and_resumed
    a, b = r["A"], r["B"]
    assert r["killed"]["returncode"] == -signal.SIGKILL
    assert "surfels_live_final.ply" not in r["killed"]["files"], r["killed"]     # killed mid-run
    assert not (a / "checkpoint.npz").exists() and not (b / "checkpoint.npz").exists()  # removed when complete
    assert not list(a.glob(".*.tmp"))
    for name in ("surfels_live_final.ply", "surfels_ref.ply"):
        pa, pb = _ply(a / name), _ply(b / name)
        assert len(pa) == len(pb) > 500, name
        for field, _ in PLY_PROPERTIES:
            assert np.allclose(pa[field].astype(np.float64), pb[field], rtol=0.0, atol=TOL_EXACT), (name, field)
    za, zb = (dict(np.load(d / "body.npz")) for d in (a, b))
    assert set(za) == set(zb) >= {"betas", "poses", "trans", "joints", "joint_names", "frames", "status"}
    for k in za:
        assert za[k].dtype == zb[k].dtype and za[k].shape == zb[k].shape, k
        assert np.array_equal(za[k], zb[k]), k                # the body continues exactly as well
    assert list(za["frames"]) == list(range(FRAMES)[:1]) + list(range(2, FRAMES))   # index 1 unreadable
    assert za["status"][1] == "skipped" and za["status"][2] == "reinitialised"      # index 2 empty, then refit
    ta, tb = (json.loads((d / "timings.json").read_text()) for d in (a, b))
    assert len(ta) == len(tb) == FRAMES - 1                   # index 1 unreadable; index 2 read, skipped
    for x, y in zip(ta, tb):
        assert set(x) == set(y) and all(x[k] == y[k] for k in x if k in (
            "index", "frame", "surfels", "nodes", "skipped", "reinit_reason", "dropped_surfels")), (x, y)
    sa, sb = (json.loads((d / "run.json").read_text()) for d in (a, b))
    for key in ("frames_read", "frames_processed", "skipped", "reinitialisations", "surfels", "nodes",
                "dropped_surfels", "config", "intrinsics"):
        assert sa[key] == sb[key], key
    assert sa["frames_processed"] == FRAMES - 2 and [s["index"] for s in sa["skipped"]] == [1, 2]
    assert [x["frame"] for x in sa["reinitialisations"]] == [3, 6, 9, 12]
    ck = load_checkpoint(r["checkpoint"])
    done = ck["extra"]["last_index"]
    assert done in (5, 9)                                     # the checkpoint after 4 or 8 processed frames
    assert sb["resumed_from"] == [] and sa["resumed_from"] == [
        {"frame_index": done, "frames_read": done, "frames_processed": {5: 4, 9: 8}[done]}]
    log = (a / "run.log").read_text()
    assert "resumed from" in log and log.count("done:") == 1
    assert "resumed after" in r["resumed"].stdout


def test_save_every_writes_live_plys(killed_and_resumed):
    r = killed_and_resumed
    timings = {t["index"]: t for t in json.loads((r["B"] / "timings.json").read_text())}
    processed = [i for i, t in sorted(timings.items()) if "skipped" not in t]
    want = [f"surfels_live_{i:05d}.ply" for i in processed[1::2]]       # after every 2nd processed frame
    meshes = [f"body_{i:05d}.obj" for i in processed[1::2]]              # the posed body beside each
    for d in (r["A"], r["B"]):
        assert sorted(p.name for p in (d / "live").iterdir()) == sorted(want + meshes)
    for name in meshes:
        mesh = trimesh.load(r["B"] / "live" / name, process=False)
        assert len(mesh.faces) > 1000 and np.isfinite(mesh.vertices).all()
        assert 1.5 < np.median(mesh.vertices[:, 2]) < 3.5
        assert (r["A"] / "live" / name).read_bytes() == (r["B"] / "live" / name).read_bytes(), name
    for name in want:
        cloud = trimesh.load(r["B"] / "live" / name)
        assert len(cloud.vertices) == timings[int(name[13:18])]["surfels"]
        assert np.isfinite(cloud.vertices).all() and 1.5 < np.median(cloud.vertices[:, 2]) < 3.5
        assert (r["A"] / "live" / name).read_bytes() == (r["B"] / "live" / name).read_bytes(), name
    last = r["B"] / "live" / want[-1]
    assert want[-1] == f"surfels_live_{processed[-1]:05d}.ply"
    assert last.read_bytes() == (r["B"] / "surfels_live_final.ply").read_bytes()


# ---------------------------------------------------------------------------- errors
# These fail before Taichi starts (the checkpoint is read and checked first), so they run in
# this process without touching its runtime.


def _one_line_error(capsys, argv):
    status = cli.main(argv)
    err = capsys.readouterr().err.strip()
    assert status == 2, err
    assert err.startswith("tifusion: error:") and "\n" not in err and "Traceback" not in err, err
    return err


def test_bad_checkpoints_give_one_line_errors(killed_and_resumed, tmp_path, capsys):
    seq = killed_and_resumed["seq"]
    good = killed_and_resumed["checkpoint"].read_bytes()
    run = ["reconstruct", str(seq), *RUN_ARGS, "--resume", "--out"]
    # truncated
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "checkpoint.npz").write_bytes(good[: len(good) // 2])
    err = _one_line_error(capsys, run + [str(tmp_path / "t")])
    assert str(tmp_path / "t" / "checkpoint.npz") in err and "truncated or corrupt" in err, err
    # corrupt bytes in the middle of a member
    bad = bytearray(good)
    bad[len(bad) // 3: len(bad) // 3 + 64] = b"\x00" * 64
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "checkpoint.npz").write_bytes(bytes(bad))
    err = _one_line_error(capsys, run + [str(tmp_path / "c")])
    assert "checkpoint.npz" in err and "corrupt" in err, err
    # another configuration
    (tmp_path / "k").mkdir()
    (tmp_path / "k" / "checkpoint.npz").write_bytes(good)
    err = _one_line_error(capsys, run + [str(tmp_path / "k"), "--set", "fusion.depth_threshold=0.05"])
    assert "checkpoint.npz" in err and "fusion.depth_threshold" in err, err
    # another frame range
    err = _one_line_error(capsys, run + [str(tmp_path / "k"), "--frames", "0:12"])
    assert "checkpoint.npz" in err and "frames" in err, err
    # no checkpoint: nothing is created
    err = _one_line_error(capsys, run + [str(tmp_path / "none")])
    assert str(tmp_path / "none" / "checkpoint.npz") in err and "no checkpoint" in err, err
    assert not (tmp_path / "none").exists()
    err = _one_line_error(capsys, ["reconstruct", str(seq), "--out", str(tmp_path / "o"), "--save-every", "-1"])
    assert "--save-every" in err
