"""LBS kernels and their Jacobians against independent float64 numpy references."""

from __future__ import annotations

import numpy as np
import pytest
import taichi as ti

from body_reference import fd_jacobian, np_lbs, random_model
from conftest import TOL_F32, TOL_LBS
from tifusion import SMPLModel

TOL_JAC = 1e-5   # float32 analytic Jacobian vs float64 central differences, relative to max(1, |J|)


@pytest.fixture(scope="module")
def random_data():
    return random_model(seed=3)


@pytest.fixture(scope="module")
def random_smpl(random_data):
    return SMPLModel(random_data)


def _random_params(model, rng, pose_scale=0.6, beta_scale=1.5):
    return (rng.normal(0, beta_scale, model.num_betas),
            rng.normal(0, pose_scale, 3 * model.num_joints),
            rng.normal(0, 0.5, 3))


def test_lbs_matches_numpy_random_model(random_smpl, random_data):
    assert random_smpl.num_joints != 24 and random_data.posedirs is not None
    rng = np.random.default_rng(11)
    for trial in range(4):
        betas, pose, trans = _random_params(random_smpl, rng)
        out = random_smpl.forward(betas, pose, trans)
        ref = np_lbs(random_data, betas, pose, trans)
        assert out.vertices.dtype == np.float32 and out.vertices.shape == (random_smpl.num_vertices, 3)
        assert np.abs(out.vertices - ref["vertices"]).max() <= TOL_LBS
        assert np.abs(out.joints - ref["joints"]).max() <= TOL_LBS
        assert np.abs(out.transforms - ref["transforms"]).max() <= TOL_LBS
        assert np.abs(out.v_shaped - ref["v_shaped"]).max() <= TOL_LBS
        assert np.abs(out.v_rest_posed - ref["v_rest_posed"]).max() <= TOL_LBS
        # normals: compare where the reference normal is well defined
        good = np.linalg.norm(ref["normals"], axis=1) > 0.5
        assert np.abs(out.normals[good] - ref["normals"][good]).max() <= 1e-3


def test_host_joints_match_the_reference(random_smpl, random_data):
    """``joints_np`` (the recorded joints: float64 numpy, no device) against the independent
    float64 reference, and against the device pass; fewer betas than the model's are padded."""
    rng = np.random.default_rng(12)
    for trial in range(3):
        betas, pose, trans = _random_params(random_smpl, rng)
        if trial == 2:
            betas = betas[:2]
        ref = np_lbs(random_data, betas, pose, trans)["joints"]
        got = random_smpl.joints_np(betas, pose, trans)
        assert got.dtype == np.float64 and got.shape == (random_smpl.num_joints, 3)
        assert np.abs(got - ref).max() <= 1e-10
        assert np.abs(random_smpl.posed_joints(betas, pose, trans) - got).max() <= TOL_LBS


def test_lbs_small_angles_and_zero_pose(random_smpl, random_data):
    rng = np.random.default_rng(5)
    for scale in (0.0, 1e-4, 1e-2, 0.04, 0.06):
        pose = rng.normal(0, 1, 3 * random_smpl.num_joints) * scale
        out = random_smpl.forward(None, pose, None)
        ref = np_lbs(random_data, None, pose, np.zeros(3))
        assert np.abs(out.vertices - ref["vertices"]).max() <= TOL_LBS


def test_transforms_reproduce_vertices(random_smpl, random_data):
    rng = np.random.default_rng(8)
    betas, pose, trans = _random_params(random_smpl, rng)
    out = random_smpl.forward(betas, pose, trans)
    W = random_data.weights.toarray()
    T = np.einsum("nk,kab->nab", W, out.transforms.astype(np.float64))
    v = np.einsum("nab,nb->na", T[:, :3, :3], out.v_rest_posed) + T[:, :3, 3]
    assert np.abs(v - out.vertices).max() <= TOL_LBS


@pytest.mark.parametrize("which", ["pose", "betas", "trans"])
def test_jacobians_match_finite_differences(random_smpl, random_data, which):
    rng = np.random.default_rng({"pose": 1, "betas": 2, "trans": 3}[which])
    betas, pose, trans = _random_params(random_smpl, rng)
    jac = random_smpl.jacobians(betas, pose, trans)
    jv, jj = fd_jacobian(random_data, betas, pose, trans, which)
    scale = max(1.0, np.abs(jv).max())
    assert jac[which].shape == jv.shape
    assert np.abs(jac[which] - jv).max() <= TOL_JAC * scale
    assert np.abs(jac["joints_" + which] - jj).max() <= TOL_JAC * scale
    assert np.abs(jv).max() > 1e-3  # the test exercises a non-trivial Jacobian


def test_jacobian_at_zero_pose(random_smpl, random_data):
    k = random_smpl.num_joints
    jac = random_smpl.jacobians(None, np.zeros(3 * k), None)
    jv, _ = fd_jacobian(random_data, np.zeros(random_smpl.num_betas), np.zeros(3 * k), np.zeros(3), "pose")
    assert np.abs(jac["pose"] - jv).max() <= TOL_JAC


def test_forward_rejects_bad_parameters(random_smpl):
    k = random_smpl.num_joints
    with pytest.raises(ValueError, match="pose"):
        random_smpl.forward(None, np.zeros(3 * k + 1), None)
    with pytest.raises(ValueError, match="betas"):
        random_smpl.forward(np.zeros(random_smpl.num_betas + 1), None, None)
    with pytest.raises(ValueError, match="NaN"):
        random_smpl.forward(None, np.full(3 * k, np.nan), None)
    out = random_smpl.forward(np.ones(2), None, None)  # fewer betas are padded with zeros
    assert np.isfinite(out.vertices).all()


def test_model_without_posedirs_and_single_joint():
    data = random_model(seed=9, n=50, parents=(-1,), b=2, influences=1, posedirs=False)
    model = SMPLModel(data)
    rng = np.random.default_rng(0)
    pose, betas, trans = rng.normal(0, 1, 3), rng.normal(0, 1, 2), rng.normal(0, 1, 3)
    out = model.forward(betas, pose, trans)
    ref = np_lbs(data, betas, pose, trans)
    assert np.abs(out.vertices - ref["vertices"]).max() <= TOL_LBS
    jac = model.jacobians(betas, pose, trans)
    jv, _ = fd_jacobian(data, betas, pose, trans, "pose")
    assert np.abs(jac["pose"] - jv).max() <= TOL_JAC * max(1.0, np.abs(jv).max())


@pytest.fixture(scope="module")
def builtin_smpl():
    return SMPLModel.builtin()


def test_lbs_matches_numpy_builtin(builtin_smpl):
    data = builtin_smpl.data
    assert builtin_smpl.num_joints == 31 and builtin_smpl.joint_names[0] == "Hips"
    rng = np.random.default_rng(21)
    for trial in range(3):
        betas, pose, trans = _random_params(builtin_smpl, rng, pose_scale=0.4, beta_scale=1.0)
        out = builtin_smpl.forward(betas, pose, trans)
        ref = np_lbs(data, betas, pose, trans)
        assert np.abs(out.vertices - ref["vertices"]).max() <= TOL_LBS
        assert np.abs(out.joints - ref["joints"]).max() <= TOL_LBS


def test_jacobians_builtin_subset(builtin_smpl):
    """Pose/shape Jacobians of the built-in body: a few joints' columns and two betas vs FD."""
    data = builtin_smpl.data
    rng = np.random.default_rng(4)
    betas, pose, trans = _random_params(builtin_smpl, rng, pose_scale=0.3, beta_scale=1.0)
    jac = builtin_smpl.jacobians(betas, pose, trans)
    h = 1e-6
    cols = [0, 4, 3 * 7 + 2, 3 * 20 + 1, 3 * 30]  # root, a leg, the spine, an arm, the last joint
    for c in cols:
        pp, pm = pose.copy(), pose.copy()
        pp[c] += h
        pm[c] -= h
        d = (np_lbs(data, betas, pp, trans)["vertices"] - np_lbs(data, betas, pm, trans)["vertices"]) / (2 * h)
        assert np.abs(jac["pose"][:, :, c] - d).max() <= TOL_JAC * max(1.0, np.abs(d).max())
    for b in (0, 3):
        bp, bm = betas.copy(), betas.copy()
        bp[b] += h
        bm[b] -= h
        d = (np_lbs(data, bp, pose, trans)["vertices"] - np_lbs(data, bm, pose, trans)["vertices"]) / (2 * h)
        assert np.abs(jac["betas"][:, :, b] - d).max() <= TOL_JAC * max(1.0, np.abs(d).max())
        assert np.abs(d).max() > 1e-3


def test_params_from_vector_unpacks_the_solver_layout(random_smpl):
    """The body solvers' stacked unknowns (θ (3K), β (B), t (3)) land in the body's fields."""
    from tifusion.solvers.lbs import params_from_vector

    f = random_smpl.fields
    K, B = random_smpl.num_joints, random_smpl.num_betas
    x_np = np.random.default_rng(3).normal(size=3 * K + B + 3)
    x = ti.field(ti.f64, shape=len(x_np))
    x.from_numpy(x_np)
    params_from_vector(f, x)
    st = f.to_numpy()
    assert np.abs(st["pose"].reshape(-1) - x_np[:3 * K]).max() <= TOL_F32
    assert np.abs(st["betas"][:B] - x_np[3 * K:3 * K + B]).max() <= TOL_F32
    assert np.abs(st["trans"] - x_np[3 * K + B:]).max() <= TOL_F32


# every field that params_from_vector, lbs_forward and lbs_jacobian write
_FORWARD_FIELDS = ("pose", "betas", "trans", "joints_rest", "rot_local", "rot_global", "joints",
                   "transforms", "v_shaped", "v_rest_posed", "vertices", "normals")
_JACOBIAN_FIELDS = ("axis_world", "drot_local", "jac_joints_betas", "dtrans_dbeta", "jac_joints_pose",
                    "jac_pose", "jac_betas")
_BETA_FIELDS = ("betas", "jac_joints_betas", "dtrans_dbeta", "jac_betas")    # (1, ...) dummies when B = 0


@pytest.mark.parametrize("which", ["random", "builtin", "single_joint", "no_betas"])
def test_pose_from_vector_matches_the_separate_passes(which, request):
    """The fused ``pose_from_vector`` (four device tasks) writes what ``params_from_vector`` +
    ``lbs_forward`` (+ ``lbs_jacobian``) write, with and without the Jacobians; also for one
    joint without pose blendshapes and for a model without betas."""
    from tifusion.solvers.lbs import lbs_forward, lbs_jacobian, params_from_vector, pose_from_vector

    if which == "random":
        model = request.getfixturevalue("random_smpl")
    elif which == "builtin":
        model = request.getfixturevalue("builtin_smpl")
    elif which == "single_joint":
        model = SMPLModel(random_model(seed=9, n=50, parents=(-1,), b=2, influences=1, posedirs=False))
    else:
        model = SMPLModel(random_model(seed=10, n=60, parents=(-1, 0, 1), b=0, influences=2))
    f = model.fields
    K, B = model.num_joints, model.num_betas
    rng = np.random.default_rng(31)
    x_np = np.concatenate([rng.normal(0, 0.4, 3 * K), rng.normal(0, 1.0, B), rng.normal(0, 0.5, 3)])
    x = ti.field(ti.f64, shape=len(x_np))
    x.from_numpy(x_np)

    def run(fn):
        for name in _FORWARD_FIELDS + _JACOBIAN_FIELDS:   # a sentinel: unwritten fields show
            getattr(f, name).fill(7.0)
        fn()
        return {name: getattr(f, name).to_numpy() for name in _FORWARD_FIELDS + _JACOBIAN_FIELDS}

    for jacobian in (True, False):
        def separate():
            params_from_vector(f, x)
            lbs_forward(f)
            if jacobian:
                lbs_jacobian(f)

        ref = run(separate)
        got = run(lambda: pose_from_vector(f, x, jacobian=jacobian))
        for name in _FORWARD_FIELDS + (_JACOBIAN_FIELDS if jacobian else ()):
            if B or name not in _BETA_FIELDS:                       # the pass wrote the field
                assert np.all(got[name] != 7.0), name
            np.testing.assert_allclose(got[name], ref[name], rtol=1e-6, atol=1e-7, err_msg=name)
        for name in () if jacobian else _JACOBIAN_FIELDS:            # untouched without Jacobians
            assert np.all(got[name] == 7.0), name
