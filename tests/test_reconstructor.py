"""The engine with the body (Reconstructor) on a short synthetic sequence."""

import numpy as np
import pytest
from test_surfels_graph import check_edges, check_surfel_nodes

from tifusion import SMPLModel
from tifusion.config import Config
from tifusion.io import open_sequence
from tifusion.solvers.body_fit import BodyFitOptions
from tifusion.reconstructor import STATUS_REINITIALISED, STATUS_TRACKED, Reconstructor
from tifusion.synth.scene import SynthOptions, generate

TOL_FIT_CM = 5.0          # mean joint error of the first-frame fit (the initialisation bound)
TOL_JOINTS_M = 1e-5       # recorded joints against a forward pass of the recorded parameters
#: Fewer starting poses than the defaults (the full set is measured by benchmarks/eval_body_init.py).
FAST_FIT = BodyFitOptions(poses=("down", "a"), headings_deg=(0.0, 180.0), rigid_iterations=3, coarse_iterations=6,
                          fine_iterations=12, keep_best=1)


@pytest.fixture(scope="module")
def body():
    return SMPLModel.builtin()


def test_reconstructor_runs_with_the_body(body, tmp_path):
    """All the body solvers beside the engine in one runtime (their sparse grids reserved: past
    the first 1024 SNode ids the sparse runtime is corrupted), the first frame fitted, the
    later ones tracked, and the records consistent."""
    seq_path = tmp_path / "seq"
    generate(seq_path, SynthOptions(frames=3, width=160, height=120, motion="rest"), model=body, progress=False)
    seq = open_sequence(seq_path)
    gt = seq.gt()
    r = Reconstructor(Config(), body, seq.intrinsics, fit_options=FAST_FIT)
    infos = []
    try:
        r.run(seq, callback=lambda rc, info: infos.append(info))
    finally:
        r.release()
    assert [i["body_status"] for i in infos] == [STATUS_REINITIALISED, STATUS_TRACKED, STATUS_TRACKED]
    arrays = r.body_arrays()
    K = body.num_joints
    assert arrays["poses"].shape == (3, 3 * K) and arrays["joints"].shape == (3, K, 3)
    assert list(arrays["frames"]) == [0, 1, 2] and list(arrays["joint_names"]) == list(body.joint_names)
    err = 100 * np.linalg.norm(arrays["joints"][0] - gt["joints"][0], axis=1).mean()
    assert err <= TOL_FIT_CM, err
    j = body.forward(arrays["betas"], arrays["poses"][-1], arrays["trans"][-1]).joints
    assert np.abs(j - arrays["joints"][-1]).max() <= TOL_JOINTS_M
    # every surfel was bound: on-body ones exist and no row beyond the live count was touched
    d = r.surfels.to_numpy()
    assert d["on_body"].sum() > 0.5 * len(d["on_body"])


def test_body_is_fitted_again_after_the_person_leaves(body, tmp_path, caplog):
    """The quality monitor: a frame with no person (empty depth) is skipped by the engine and
    the body kept; the next frame with the person fits the body again from the starting poses
    and the last good body ("reinitialised"), and tracking goes on from there. Then the keypoint
    trigger: frame 5, whose wrist keypoint sits ~1 m (at the person's depth) from the wrist (a
    false detection), is fitted again too (the reason logged); the refit cannot bring the wrist
    there (the arm is not that long), so the trigger rests and frame 6, with the same keypoint,
    is tracked."""
    import cv2

    seq_path = tmp_path / "seq"
    generate(seq_path, SynthOptions(frames=7, width=160, height=120, motion="rest"), model=body, progress=False)
    empty = seq_path / "depth" / "000002.png"
    assert empty.is_file()
    cv2.imwrite(str(empty), np.zeros((120, 160), np.uint16))
    seq = open_sequence(seq_path)
    gt = seq.gt()
    frames = [seq[i] for i in range(7)]
    for t in (5, 6):
        assert frames[t].keypoints is not None
        kp = np.asarray(frames[t].keypoints, np.float64).copy()
        kp[4, 0] += 1.0 * seq.intrinsics.fx / 2.5      # BODY_25 RWrist, ~1 m sideways at ~2.5 m
        kp[4, 2] = 0.9
        frames[t].keypoints = kp
    r = Reconstructor(Config(), body, seq.intrinsics, fit_options=FAST_FIT)
    assert r.refit_keypoint_m == Config().pipeline.body_refit_keypoint_m > 0
    infos, kp_errors = [], []
    try:
        with caplog.at_level("INFO", logger="tifusion"):
            for fr in frames:
                infos.append(r.process(fr))
                kp_errors.append(r.last_keypoint_error)
    finally:
        r.release()                 # its sparse grids go back to the runtime for the next one
    with pytest.raises(RuntimeError, match="released"):
        r.process(seq[0])
    arrays = r.body_arrays()
    assert "skipped" in infos[2]
    assert list(arrays["status"]) == [STATUS_REINITIALISED, STATUS_TRACKED, "skipped", STATUS_REINITIALISED,
                                      STATUS_TRACKED, STATUS_REINITIALISED, STATUS_TRACKED]
    assert kp_errors[4] < r.refit_keypoint_m < min(kp_errors[5], kp_errors[6])
    messages = [rec.getMessage() for rec in caplog.records]
    assert any("off the tracked body" in m for m in messages)
    assert any("the keypoint trigger rests" in m for m in messages)
    for t in (3, 4):
        err = 100 * np.linalg.norm(arrays["joints"][t] - gt["joints"][t], axis=1).mean()
        assert err <= TOL_FIT_CM, (t, err)



def test_growth_read_deferred_past_the_body(body, tmp_path):
    """With the node and edge scans (CUDA's default, forced here) the engine leaves each growth
    call's result unread while the body's result is read (the device samples nodes while the host
    goes on) and reads it after: each frame's dict then holds the graph's counts, and the edges
    and the grown rows' surfel nodes are those of cKDTree. (That a deferred growth call gives the
    reading call's graph: ``test_node_scan_matches_the_index``.) The body's tracking is launched
    inside the engine's frame, before its read after fusion, and read after the engine's frame:
    each frame's body is the one ``track`` gives on that frame from the same start."""
    seq_path = tmp_path / "seq"
    generate(seq_path, SynthOptions(frames=5, width=160, height=120, motion="wave", seed=5), model=body,
             progress=False)
    seq = open_sequence(seq_path)
    r = Reconstructor(Config(), body, seq.intrinsics, fit_options=FAST_FIT)
    try:
        frames = list(seq.frames())
        r.process(frames[0])                              # builds the engine and the body solvers
        b = r.engine.builder
        b.node_scan = b.edge_scan = True
        fitter, engine = r._fitter, r.engine
        seen, launches, reads = [], [], []
        launch, result, track = fitter.track_launch, fitter.track_result, fitter.track
        read_after_fusion = engine._read_after_fusion

        def track_launch(*a, **k):
            launches.append((a[1].copy(), None if k["before"] is None else k["before"].copy()))
            return launch(*a, **k)

        fitter.track_launch = track_launch
        fitter.track_result = lambda: seen.append(b.pending) or result()
        fitter.track = lambda *a, **k: pytest.fail("the body tracked after the engine's frame")
        engine._read_after_fusion = lambda: reads.append(len(launches)) or read_after_fusion()
        grew = []
        for f in frames[1:-1]:
            info = r.process(f)
            assert not b.pending and r.engine._pending_out is None
            g = r.engine.graph
            assert (info["nodes"], info["dropped_nodes"]) == (g.node_count(), int(g.dropped[None]))
            grew.append(info.get("append_count", 0) > 0)
            assert info["body_status"] == "tracked" and 0.0 < info["body_launch"] <= info["body"]
            # launched before the engine's read after fusion; the same start tracked again after
            # the frame: the same body
            assert reads[-1] == len(launches) == len(reads)
            x0, before = launches[-1]
            fitter.track_launch, fitter.track_result = launch, result
            again = track(r.engine.frame, x0, keypoints=getattr(f, "keypoints", None), before=before)
            fitter.track_launch = track_launch
            fitter.track_result = lambda: seen.append(b.pending) or result()
            rec = r.body_records[-1]
            np.testing.assert_allclose(again.pose, rec["pose"], rtol=0, atol=1e-6)
            np.testing.assert_allclose(again.trans, rec["trans"], rtol=0, atol=1e-6)
        # TIFUSION_BODY_EARLY=0 (``early_body``): the body tracked after the engine's frame
        r.early_body = False
        late = []
        fitter.track = lambda *a, **k: late.append(1) or track(*a, **k)
        info = r.process(frames[-1])
        assert late == [1] and "body_launch" not in info and info["body_status"] == "tracked"
        assert reads[-1] == len(launches) - 1       # the engine's read came before the launch
        assert (info["nodes"], info["dropped_nodes"]) == (r.engine.graph.node_count(),
                                                         int(r.engine.graph.dropped[None]))
        grew.append(info.get("append_count", 0) > 0)
        assert len(launches) == len(frames) - 1
        assert any(grew) and seen == grew           # pending while the body was read, where it grew
        d, g = r.surfels.to_numpy(), r.engine.graph.to_numpy()
        check_edges(g, b.options.max_edge_length)
        rows = np.arange(info["append_start"], info["append_start"] + info["append_count"])
        assert len(rows)
        check_surfel_nodes(d, g, rows)
    finally:
        r.release()
