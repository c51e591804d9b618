"""The built-in body (tifusion/data/builtin_body.npz): a valid, plausible human in SMPL's frame.

Reads the file with numpy alone, so these checks do not depend on the project's loader. The rebuild
test runs only when TIFUSION_ANNY_WHEEL names the anny 0.6.2 wheel (about a minute).
"""

from __future__ import annotations

import json
import os
import pathlib

import numpy as np
import pytest
import scipy.sparse as sp

from tifusion.body.data import BodyModelData

BUILTIN = pathlib.Path(__file__).resolve().parents[1] / "tifusion" / "data" / "builtin_body.npz"

TOL_ROW_SUM = 1e-3     # rows of the regressor and of the skinning weights sum to 1 (validate()'s bound)
TOL_REBUILD = 1e-6     # a rebuild reproduces the stored float32 arrays, metres / unitless
TOL_BBOX = 1e-6        # joints inside the mesh's bounding box, metres
MIN_SHAPE_CHANGE = 0.01  # +-2 sigma of a leading component moves some vertex by at least 1 cm, metres

EXPECTED_KEYS = {
    "v_template", "shapedirs", "J_regressor_csr_data", "J_regressor_csr_indices",
    "J_regressor_csr_indptr", "J_regressor_csr_shape", "weights_csr_data", "weights_csr_indices",
    "weights_csr_indptr", "weights_csr_shape", "kintree_table", "f", "joint_names", "meta_json",
}


def _csr(arrays, prefix):
    return sp.csr_matrix((arrays[f"{prefix}_csr_data"], arrays[f"{prefix}_csr_indices"],
                          arrays[f"{prefix}_csr_indptr"]),
                         shape=tuple(int(x) for x in arrays[f"{prefix}_csr_shape"]))


def _body(arrays) -> BodyModelData:
    return BodyModelData(
        v_template=arrays["v_template"], shapedirs=arrays["shapedirs"],
        posedirs=arrays.get("posedirs"), J_regressor=_csr(arrays, "J_regressor"),
        weights=_csr(arrays, "weights"), parents=arrays["kintree_table"][0], faces=arrays["f"],
        joint_names=list(arrays["joint_names"]), source=str(BUILTIN),
        meta=json.loads(str(arrays["meta_json"])),
    )


def _height(v):
    return float(v[:, 1].max() - v[:, 1].min())


def _signed_volume(v, f):
    return float(np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6.0)


@pytest.fixture(scope="module")
def arrays():
    with np.load(BUILTIN, allow_pickle=False) as npz:
        return {k: npz[k] for k in npz.files}


@pytest.fixture(scope="module")
def body(arrays):
    return _body(arrays).validate()


def test_keys_dtypes_and_licence(arrays):
    assert set(arrays) == EXPECTED_KEYS            # no posedirs: MakeHuman has no pose blendshapes
    assert arrays["v_template"].dtype == np.float32 and arrays["shapedirs"].dtype == np.float32
    assert arrays["f"].dtype == np.int32 and arrays["kintree_table"].dtype == np.int64
    meta = json.loads(str(arrays["meta_json"]))
    assert meta["licence"] == "CC0-1.0"
    assert meta["units"] == "metres"
    assert BUILTIN.stat().st_size <= 3_000_000


def test_validates_with_31_joints_and_10_betas(body):
    assert body.num_joints == 31
    assert body.joint_names[0] == "Hips" and body.parents[0] == -1
    assert body.num_betas == 10
    assert body.posedirs is None
    assert np.all(body.parents[1:] < np.arange(1, body.num_joints))
    # the CMU chain: knee under the hip, foot under the knee, head under the neck
    name = {n: j for j, n in enumerate(body.joint_names)}
    assert body.joint_names[body.parents[name["LeftLeg"]]] == "LeftUpLeg"
    assert body.joint_names[body.parents[name["LeftFoot"]]] == "LeftLeg"
    assert body.joint_names[body.parents[name["Head"]]] == "Neck1"


def test_mean_shape_is_an_upright_adult_facing_plus_z(body):
    v = body.v_template
    assert 1.5 <= _height(v) <= 1.95
    # the nose (frontmost head vertex) is in front (+Z); the toes point +Z
    head = v[v[:, 1] > v[:, 1].max() - 0.25]
    assert head[np.argmax(head[:, 2]), 2] > 0.1
    # outward winding: a closed-enough skin of a ~60 kg body encloses tens of litres
    assert 0.03 < _signed_volume(v, body.faces) < 0.15


def test_regressor_rows_and_joint_anatomy(body):
    jr = body.J_regressor
    assert np.all(jr.data >= 0.0)
    np.testing.assert_allclose(np.asarray(jr.sum(axis=1)).ravel(), 1.0, atol=TOL_ROW_SUM)
    v = body.v_template
    joints = jr @ v
    lo, hi = v.min(axis=0), v.max(axis=0)
    assert np.all(joints >= lo - TOL_BBOX) and np.all(joints <= hi + TOL_BBOX)
    j = {n: joints[k] for k, n in enumerate(body.joint_names)}
    # pelvis at the origin, like SMPL's template
    assert np.linalg.norm(j["Hips"]) < 0.01
    # left is +X, right is -X
    for side, sign in (("Left", 1.0), ("Right", -1.0)):
        for part in ("UpLeg", "Leg", "Foot", "Arm", "ForeArm", "Hand"):
            assert sign * j[side + part][0] > 0.05, side + part
    # knees about halfway between hips and ankles
    for side in ("Left", "Right"):
        hip, knee, ankle = j[side + "UpLeg"], j[side + "Leg"], j[side + "Foot"]
        frac = (hip[1] - knee[1]) / (hip[1] - ankle[1])
        assert 0.4 < frac < 0.6
    # shoulders at the top of the torso: above the chest joint, below the neck and head
    for side in ("Left", "Right"):
        assert j["Spine1"][1] < j[side + "Arm"][1] < j["Neck"][1] < j["Head"][1]
    # the ankles are near the soles
    assert j["LeftFoot"][1] - v[:, 1].min() < 0.12


@pytest.mark.parametrize("component", [0, 1, 2])
def test_two_sigma_shapes_stay_human(body, component):
    v0 = body.v_template
    for sign in (-2.0, 2.0):
        beta = np.zeros(body.num_betas)
        beta[component] = sign
        v = v0 + body.shapedirs @ beta
        assert 1.3 <= _height(v) <= 2.1
        assert np.abs(v - v0).max() > MIN_SHAPE_CHANGE
        assert _signed_volume(v, body.faces) > 0.0


def test_first_component_is_mostly_stature(body):
    # +beta_0 makes the body larger (the converter's sign rule): taller and more voluminous
    beta = np.zeros(body.num_betas)
    beta[0] = 2.0
    tall = body.v_template + body.shapedirs @ beta
    short = body.v_template - body.shapedirs @ beta
    assert _height(tall) - _height(short) > 0.2
    assert _signed_volume(tall, body.faces) > _signed_volume(short, body.faces)


def test_skinning_weight_rows_sum_to_one(body):
    w = body.weights
    assert np.all(w.data > 0.0)
    np.testing.assert_allclose(np.asarray(w.sum(axis=1)).ravel(), 1.0, atol=TOL_ROW_SUM)
    assert np.diff(w.indptr).min() >= 1 and np.diff(w.indptr).max() <= 8
    # the vertex lowest on the left sole follows a left-foot joint
    name = body.joint_names
    sole = int(np.argmin(np.where(body.v_template[:, 0] > 0, body.v_template[:, 1], np.inf)))
    dominant = name[w.indices[w.indptr[sole] + np.argmax(w.data[w.indptr[sole]:w.indptr[sole + 1]])]]
    assert dominant in ("LeftFoot", "LeftToeBase")


def _approx_equal(a, b, tol):
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_approx_equal(a[k], b[k], tol) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_approx_equal(x, y, tol) for x, y in zip(a, b))
    if isinstance(a, float):
        return abs(a - b) <= tol * max(1.0, abs(a))
    return a == b


@pytest.mark.skipif(not os.path.isfile(os.environ.get("TIFUSION_ANNY_WHEEL", "")),
                    reason="set TIFUSION_ANNY_WHEEL to anny-0.6.2-py3-none-any.whl to rebuild")
def test_rebuild_reproduces_the_committed_file(arrays):
    from tifusion.body.build_builtin import build

    rebuilt, _ = build(os.environ["TIFUSION_ANNY_WHEEL"], verbose=False)
    assert set(rebuilt) == set(arrays)
    for key in ("v_template", "shapedirs"):
        np.testing.assert_allclose(rebuilt[key], arrays[key], rtol=0.0, atol=TOL_REBUILD, err_msg=key)
    for prefix in ("J_regressor", "weights"):
        np.testing.assert_allclose(_csr(rebuilt, prefix).toarray(), _csr(arrays, prefix).toarray(),
                                   rtol=0.0, atol=TOL_REBUILD, err_msg=prefix)
    for key in ("f", "kintree_table", "joint_names", "J_regressor_csr_shape", "weights_csr_shape"):
        np.testing.assert_array_equal(rebuilt[key], arrays[key], err_msg=key)
    assert _approx_equal(json.loads(str(rebuilt["meta_json"])), json.loads(str(arrays["meta_json"])),
                         TOL_REBUILD)
