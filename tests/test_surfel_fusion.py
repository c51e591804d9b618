"""The body-free pipeline end to end on short synthetic sequences (SurfelFusion)."""

import numpy as np
import pytest

from tifusion.metrics import point_mesh_distance
from tifusion import SMPLModel
from tifusion.config import Config
from tifusion.io import open_sequence
from tifusion.surfel_fusion import SurfelFusion
from tifusion.synth.scene import SynthOptions, generate

TOL_TRACK_MM = 2.0   # mean live-surfel distance to the GT body after 10 frames of a slow squat, mm


@pytest.fixture(scope="module")
def body():
    return SMPLModel.builtin()


def _run(body, tmp, motion, frames, **overrides):
    out = tmp / motion
    generate(out, SynthOptions(frames=frames, width=160, height=120, motion=motion, noise="none",
                               clothes=False, object=False, seed=5), model=body, progress=False)
    seq = open_sequence(out)
    cfg = Config()
    cfg.set("preprocess.bilateral_radius", "0")   # isolate tracking from the filter's smoothing bias
    cfg.capacity.surfels, cfg.capacity.nodes = 40_000, 2048
    for key, value in overrides.items():
        cfg.set(key.replace("__", "."), value)
    fusion = SurfelFusion(cfg, seq.intrinsics)
    gt = seq.gt()
    errors, counts = [], []
    for t, fr in enumerate(seq):
        info = fusion.process(fr)
        live = fusion.live_surfels()["position"]
        verts = body.forward(gt["betas"], gt["poses"][t], gt["trans"][t]).vertices
        d = point_mesh_distance(live[:: max(1, len(live) // 300)].astype(np.float64), verts, body.faces)
        errors.append(1e3 * d.mean())
        counts.append(info["surfels"])
    return errors, counts, fusion


def test_static_body_does_not_drift(body, tmp_path_factory):
    errors, counts, fusion = _run(body, tmp_path_factory.mktemp("rest"), "rest", 5)
    assert errors[0] <= 1.0 and max(errors) - min(errors) <= 0.2, errors
    assert counts[-1] == counts[0]
    assert fusion.graph.node_count() > 20


def test_slow_squat_is_tracked(body, tmp_path_factory):
    errors, counts, _ = _run(body, tmp_path_factory.mktemp("squat"), "squat", 10)
    assert errors[-1] <= TOL_TRACK_MM, errors
    assert counts[-1] <= 1.5 * counts[0], counts


def test_reinitialisation_keeps_observed_surfels(body, tmp_path_factory):
    errors, counts, fusion = _run(body, tmp_path_factory.mktemp("reinit"), "rest", 5, pipeline__reinit_every="2")
    assert fusion.reinitialisations == 2                      # at frames 2 and 4
    assert counts[-1] == counts[0] and max(errors) - min(errors) <= 0.2, (counts, errors)
    d = fusion.surfels.to_numpy()
    assert np.allclose(d["ref_pos_conf"][:, :3], d["live_pos_conf"][:, :3], atol=1e-5)
    assert (d["t_obs"] == 4).all()                            # only surfels seen at the last reinit remain
    assert fusion.graph.node_count() > 20
