"""First-frame body fit: options, segmentation, Jacobians of every term against float64 finite
differences, and the fit on small synthetic first frames against ground truth joints."""

import dataclasses

import numpy as np
import pytest

from body_reference import np_lbs
from conftest import TOL_F32, launched_kernels
from tifusion import SMPLModel
from tifusion.fields.frame import Frame
from tifusion.io import open_sequence
from tifusion.solvers.body_fit import POSES, BodyFitOptions, BodyFitter
from tifusion.solvers.body_prior import np_limit_residual, pose_prior_arrays
from tifusion.solvers.preprocess import PreprocessOptions, preprocess
from tifusion.synth.scene import SynthOptions, generate

W, H = 160, 120
TOL_JAC = 3e-4          # float32 Jacobian rows vs float64 central differences, per unit of x
TOL_RES = 2e-5          # float32 residuals vs the float64 twin, metres / radians
FD_STEP = 1e-6
JOINT_ERR_NO_KP = 0.05  # metres, mean over the model's joints (the bound)
JOINT_ERR_KP = 0.05     # metres, with keypoints, 160x120 and the 6 test hypotheses (measured 4.5 cm,
                        # was 5.5): the low resolution's guard; the 320x240 evaluation reaches the
                        # issue's 3 cm on 15 of 20 frames (benchmarks/results/body_init_eval.md)
SEG_IOU = 0.85
POSE_AIM_DEG = 3.0      # degrees: a starting pose's bone against its table direction

PRE = PreprocessOptions(border_px=4, bilateral_radius=2, foreground_far=4.5)
FAST = BodyFitOptions(poses=("down", "a", "up"), headings_deg=(0.0, 180.0), rigid_iterations=3,
                      coarse_iterations=6, fine_iterations=14, keep_best=1)


@pytest.fixture(scope="module")
def model():
    return SMPLModel.builtin()


@pytest.fixture(scope="module")
def scenes(tmp_path_factory, model):
    """Three first frames: standing (rest), arms overhead (the arms motion at 2 s), turned 180°."""
    root = tmp_path_factory.mktemp("bodyfit")
    specs = {"rest": (SynthOptions(frames=1, motion="rest", seed=3), 0),
             "arms_up": (SynthOptions(frames=3, fps=1.0, motion="arms", seed=4), 2),
             "turned": (SynthOptions(frames=2, fps=0.4, motion="turn", seed=5), 1)}
    out = {}
    for name, (opt, idx) in specs.items():
        opt = dataclasses.replace(opt, width=W, height=H)
        generate(root / name, opt, model=model, progress=False)
        seq = open_sequence(root / name)
        out[name] = (seq, seq[idx], seq.gt()["joints"][idx])
    return out


@pytest.fixture(scope="module")
def fitter(model):
    return BodyFitter(model, H, W, FAST)


def _frame(seq, fr, with_mask):
    f = Frame(H, W, seq.intrinsics)
    f.upload(fr.depth, mask_np=fr.mask if with_mask else None)
    preprocess(f, PRE)
    return f


def _joint_error(model, res, joints):
    out = model.forward(res.betas, res.pose, res.trans)
    return float(np.linalg.norm(out.joints - joints, axis=1).mean())


def test_options_are_validated():
    for bad in (dict(poses=("sideways",)), dict(sigma_end=0.0), dict(keep_best=0),
                dict(w_shape=-1.0), dict(headings_deg=(float("nan"),))):
        with pytest.raises(ValueError, match=next(iter(bad))):
            BodyFitOptions(**bad).validate()


def test_prior_tables_cover_both_skeletons(model):
    from tifusion.body.io import SMPL_JOINT_NAMES
    from tifusion.solvers.body_prior import LIMITS_SMPL, limit_table_for

    assert limit_table_for(model.joint_names)[0] == "builtin"
    assert limit_table_for(SMPL_JOINT_NAMES)[0] == "smpl" and set(LIMITS_SMPL) == set(SMPL_JOINT_NAMES)
    rest = model.forward().joints_rest
    pr = pose_prior_arrays(model.joint_names, rest, model.parents)
    # the frames are orthonormal; raising the left arm sideways is positive "side"
    assert np.abs(np.einsum("kab,kcb->kac", pr["frames"], pr["frames"]) - np.eye(3)).max() <= TOL_F32
    names = model.joint_names
    for side in ("Left", "Right"):
        ua = names.index(f"{side}Arm")
        fa = names.index(f"{side}ForeArm")
        bone = rest[fa] - rest[ua]
        side_axis = pr["frames"][ua][2]
        raised = np.cross(side_axis, bone)      # a small positive turn about the axis moves the bone so
        assert raised[1] > 0                    # the elbow goes up, on both sides
    knee = names.index("LeftLeg")
    th = np.zeros((model.num_joints, 3))
    th[knee] = -0.5 * pr["frames"][knee][0]     # flex −0.5 rad: a normal knee bend, inside the range
    assert np.abs(np_limit_residual(th, pr["frames"], pr["lo"], pr["hi"], pr["limited"])).max() == 0.0
    th[knee] = 0.5 * pr["frames"][knee][0]      # the knee bending forward: outside
    assert np_limit_residual(th, pr["frames"], pr["lo"], pr["hi"], pr["limited"])[knee, 0] > 0.4


def test_segmentation_without_mask(scenes, fitter):
    for name in ("rest", "arms_up"):
        seq, fr, _ = scenes[name]
        f = _frame(seq, fr, with_mask=False)
        fitter.segmenter.segment(f)
        d = fitter.segmenter.to_numpy()
        person = d["person"].astype(bool)
        truth = fr.mask & (f.to_numpy()["valid"] > 0)
        iou = (person & truth).sum() / (person | truth).sum()
        assert d["planes_removed"] == 2, name        # floor and wall
        assert iou >= SEG_IOU, (name, iou)
        assert not (person & d["plane"].astype(bool)).any()


def test_no_person_is_an_error(scenes, fitter):
    seq, fr, _ = scenes["rest"]
    f = Frame(H, W, seq.intrinsics)
    f.upload(np.zeros((H, W), np.float32))
    preprocess(f, PRE)
    with pytest.raises(ValueError, match="person points"):
        fitter.prepare(f, use_mask=False)
    good = _frame(seq, fr, with_mask=True)
    kp = np.full((25, 3), np.nan)
    with pytest.raises(ValueError, match="keypoints"):
        fitter.prepare(good, keypoints=kp)


def test_jacobians_against_finite_differences(scenes, fitter, model):
    seq, fr, _ = scenes["rest"]
    f = _frame(seq, fr, with_mask=True)
    fitter.prepare(f, use_mask=True, keypoints=fr.keypoints)
    K, B = model.num_joints, model.num_betas
    rng = np.random.default_rng(7)
    x = fitter.hypothesis_params("a", 10.0)
    x[3: 3 * K] += rng.normal(0, 0.25, 3 * K - 3)          # a bent pose, some joints past limits
    x[3 * K: 3 * K + B] = rng.normal(0, 0.5, B)
    fitter.x_cur.from_numpy(x)
    # keypoint depth bounds set so that every other seen point's row is active (its joint 3 cm
    # past the bound) and the rest inactive (5 cm short of it)
    o0 = np_lbs(model.data, x[3 * K: 3 * K + B], x[: 3 * K], x[3 * K + B:])
    zj = np.array([o0["joints"][j][2] if j >= 0 else o0["vertices"][vv][2]
                   for j, vv in zip(fitter.kp_joint_np, fitter.kp_vertex_np)])
    zmax = np.where(np.arange(25) % 2 == 0, zj - 0.03, zj + 0.05)
    fitter.kp_zmax.from_numpy(zmax.astype(np.float32))
    zmax = fitter.kp_zmax.to_numpy().astype(np.float64)
    sigma = 0.05
    was = fitter.options.w_keypoint_depth
    fitter.options.w_keypoint_depth = 1e-3               # the depth rows on (whatever the default)
    try:
        fitter.evaluate_current(sigma)
    finally:
        fitter.options.w_keypoint_depth = was
    rows = fitter.rows_numpy()
    P, V, Pc = rows["P"], rows["V"], rows["P_cap"]
    NKP = fitter.n_kp_rows
    intr = f.intrinsics.to_numpy()
    fr_np = f.to_numpy()
    out32 = model.forward(x[3 * K: 3 * K + B], x[: 3 * K], x[3 * K + B:])
    prior = fitter.prior
    sample = fitter.sample_index
    kp_scale = fitter._kp_scale
    kp = fr.keypoints

    # frozen associations: data → body vertex and normal; body → data pixel and its plane
    d2b = np.arange(min(P, 40))
    nn = rows["knn"][d2b]
    pts = fitter.points.to_numpy()[d2b].astype(np.float64)
    n_d2b = out32.normals[nn].astype(np.float64)
    b2d = np.flatnonzero(rows["wgt"][Pc: Pc + V] > 0)[:40]
    vb = out32.vertices[sample[b2d]].astype(np.float64)
    u = np.rint(intr[0] * vb[:, 0] / vb[:, 2] + intr[2]).astype(int)
    v = np.rint(intr[1] * vb[:, 1] / vb[:, 2] + intr[3]).astype(int)
    q = fr_np["vertex"][v, u].astype(np.float64)
    m = fr_np["normal"][v, u].astype(np.float64)
    kp_rows = np.flatnonzero(rows["wgt"][Pc + V: Pc + V + NKP] > 0)
    assert b2d.size >= 20 and kp_rows.size >= 20 and d2b.size >= 20
    depth_rows = kp_rows[kp_rows % 3 == 2]
    assert np.sum(rows["res"][Pc + V + depth_rows] > 0) >= 5 and np.sum(rows["res"][Pc + V + depth_rows] == 0) >= 5

    def twin(xx):
        o = np_lbs(model.data, xx[3 * K: 3 * K + B], xx[: 3 * K], xx[3 * K + B:])
        r1 = np.einsum("nc,nc->n", n_d2b, pts - o["vertices"][nn])
        r2 = np.einsum("nc,nc->n", m, o["vertices"][sample[b2d]] - q)
        r3 = []
        for rr in kp_rows:
            k, axis = divmod(int(rr), 3)
            X = o["joints"][fitter.kp_joint_np[k]] if fitter.kp_joint_np[k] >= 0 else \
                o["vertices"][fitter.kp_vertex_np[k]]
            if axis == 2:                    # the one-sided depth row
                r3.append(max(X[2] - zmax[k], 0.0))
                continue
            f_, c_ = (intr[0], intr[2]) if axis == 0 else (intr[1], intr[3])
            r3.append(kp_scale * (f_ * X[axis] / X[2] + c_ - kp[k, axis]))
        r4 = np_limit_residual(xx[: 3 * K], prior["frames"], prior["lo"], prior["hi"],
                               prior["limited"]).reshape(-1)
        r5 = xx[3: 3 * K] - fitter.prior_mean.reshape(-1)[3:]
        r6 = xx[3 * K: 3 * K + B]
        return np.concatenate([r1, r2, np.array(r3), r4, r5, r6])

    base_lim = Pc + V + NKP
    idx = np.concatenate([d2b, Pc + b2d, Pc + V + kp_rows, base_lim + np.arange(3 * K),
                          base_lim + 3 * K + np.arange(3, 3 * K), base_lim + 6 * K + np.arange(B)])
    r64 = twin(x)
    assert np.abs(rows["res"][idx] - r64).max() <= TOL_RES
    assert np.abs(r64[len(d2b) + len(b2d) + len(kp_rows):][: 3 * K]).max() > 0   # some limits active
    # columns: the root, a leg, an arm, the head, every β, the translation
    names = model.joint_names
    cols = [0, 1, 2] + [3 * names.index(n) + c for n in ("LeftUpLeg", "RightForeArm", "Head")
                        for c in range(3)] + list(range(3 * K, 3 * K + B + 3))
    J = rows["jac"][idx][:, cols]
    for ci, c in enumerate(cols):
        xp, xm = x.copy(), x.copy()
        xp[c] += FD_STEP
        xm[c] -= FD_STEP
        fd = (twin(xp) - twin(xm)) / (2 * FD_STEP)
        # rows whose limit switches on/off within the step are not differentiable there
        assert np.abs(J[:, ci] - fd).max() <= TOL_JAC * max(1.0, np.abs(fd).max()), c


def test_keypoint_depth_bounds_against_numpy(scenes, fitter):
    """``kp_zmax``: per seen keypoint the median depth of the person pixels with a surface in its
    window plus the point's KEYPOINT_DEPTH_BEHIND plus the margin, against numpy; 0 unseen."""
    from tifusion.solvers.body_fit import KEYPOINT_DEPTH_BEHIND

    seq, fr, _ = scenes["arms_up"]
    f = _frame(seq, fr, with_mask=True)
    kp = np.asarray(fr.keypoints, np.float64).copy()
    kp[3, 2] = 0.0                                        # one point unseen
    was = fitter.options.w_keypoint_depth
    fitter.options.w_keypoint_depth = 1e-3               # the depth rows on (whatever the default)
    try:
        fitter.prepare(f, use_mask=True, keypoints=kp)
        got = fitter.kp_zmax.to_numpy()
        fitter.prepare(f, use_mask=True)                  # no keypoints: no bounds
        none = fitter.kp_zmax.to_numpy()
        fitter.options.w_keypoint_depth = 0.0
        fitter.prepare(f, use_mask=True, keypoints=kp)    # the rows off: no bounds
        off = fitter.kp_zmax.to_numpy()
    finally:
        fitter.options.w_keypoint_depth = was
    o = fitter.options
    z = f.to_numpy()["vertex"][..., 2].astype(np.float64)
    ok = (fitter.person.to_numpy() != 0) & np.isfinite(z) & (z > 0)
    rad = max(2, int(round(W / 160)))
    n_checked = 0
    for b in range(25):
        ref = 0.0
        if kp[b, 2] >= o.keypoint_min_confidence:
            u, v = int(np.rint(kp[b, 0])), int(np.rint(kp[b, 1]))
            i0, i1, j0, j1 = max(v - rad, 0), min(v + rad + 1, H), max(u - rad, 0), min(u + rad + 1, W)
            zz = z[i0:i1, j0:j1][ok[i0:i1, j0:j1]] if i0 < i1 and j0 < j1 else np.zeros(0)
            if zz.size:
                ref = float(np.median(zz)) + KEYPOINT_DEPTH_BEHIND.get(b, 0.04) + o.keypoint_depth_margin
                n_checked += 1
        assert abs(got[b] - ref) <= 1e-5, (b, got[b], ref)
    assert n_checked >= 10 and got[3] == 0.0
    assert np.all(none == 0.0) and np.all(off == 0.0)


def test_body_to_data_rows_classify_the_samples(scenes, fitter, model):
    """Every body → data row against a numpy classification of its sample (float64 forward pass
    of the twin): back-facing → no row; camera-facing over a person pixel → point-to-plane on it,
    unless deeper than the surface there by more than ``occlusion_margin`` (occluded: costs
    nothing); camera-facing elsewhere → the saturated c σ²."""
    from tifusion.fields.frame import PIXEL_SURFEL

    seq, fr, _ = scenes["turned"]
    f = _frame(seq, fr, with_mask=True)
    fitter.prepare(f, use_mask=True)
    K, B = model.num_joints, model.num_betas
    x = fitter.hypothesis_params("forward", 30.0)       # arms reaching, turned off the true heading
    fitter.x_cur.from_numpy(x)
    sigma = 0.04
    fitter.evaluate_current(sigma)
    rows = fitter.rows_numpy()
    Pc, V = rows["P_cap"], rows["V"]
    o = np_lbs(model.data, x[3 * K: 3 * K + B], x[: 3 * K], x[3 * K + B:])
    vb = o["vertices"][fitter.sample_index]
    nb = o["normals"][fitter.sample_index]
    intr = f.intrinsics.to_numpy().astype(np.float64)
    fr_np = f.to_numpy()
    person = fitter.person.to_numpy() != 0
    u = np.rint(intr[0] * vb[:, 0] / vb[:, 2] + intr[2]).astype(int)
    v = np.rint(intr[1] * vb[:, 1] / vb[:, 2] + intr[3]).astype(int)
    facing = (np.einsum("nc,nc->n", nb, vb) < 0) & (vb[:, 2] > 0.05)
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    ui, vi = np.clip(u, 0, W - 1), np.clip(v, 0, H - 1)
    data = inside & person[vi, ui] & (fr_np["valid"][vi, ui] == PIXEL_SURFEL)
    q = fr_np["vertex"][vi, ui].astype(np.float64)
    occluded = facing & data & (vb[:, 2] > q[:, 2] + fitter.options.occlusion_margin)
    matched = facing & data & ~occluded
    empty = facing & ~data
    # samples within float32 rounding of a class boundary are left out
    near = np.abs(np.einsum("nc,nc->n", nb, vb)) < 1e-4
    near |= np.abs(vb[:, 2] - q[:, 2] - fitter.options.occlusion_margin) < 1e-4
    e, w_, r_ = (rows[k][Pc: Pc + V] for k in ("row_e", "wgt", "res"))
    c = fitter.options.w_body_to_data / V
    for cls in (matched, occluded, empty):
        assert (cls & ~near).sum() >= 5, (matched.sum(), occluded.sum(), empty.sum())
    assert np.all(e[~facing & ~near] == 0) and np.all(w_[~facing & ~near] == 0)
    assert np.all(e[occluded & ~near] == 0) and np.all(w_[occluded & ~near] == 0)
    assert np.allclose(e[empty & ~near], c * sigma ** 2, rtol=1e-5) and np.all(w_[empty & ~near] == 0)
    mm = matched & ~near
    m = fr_np["normal"][vi, ui].astype(np.float64)
    r64 = np.einsum("nc,nc->n", m[mm], vb[mm] - q[mm])
    assert np.abs(r_[mm] - r64).max() <= TOL_RES
    assert np.all(w_[mm] > 0)


def test_exhaustive_nearest_gives_the_grid_rows(scenes, fitter, model):
    """The data → body rows with each point's nearest vertex from the exhaustive scan (the GPU's
    path) and from the grid (the CPU's): the same vertices, so the same rows and energy."""
    seq, fr, _ = scenes["arms_up"]
    f = _frame(seq, fr, with_mask=True)
    fitter.prepare(f, use_mask=True)
    fitter.x_cur.from_numpy(fitter.hypothesis_params("a", 20.0))
    was = fitter.exhaustive_nearest
    out = {}
    try:
        for flag in (False, True):
            fitter.exhaustive_nearest = flag
            fitter.evaluate_current(0.04)
            out[flag] = (fitter.rows_numpy(), float(fitter.e_cur[None]))
    finally:
        fitter.exhaustive_nearest = was
    (grid, e_grid), (scan, e_scan) = out[False], out[True]
    n = fitter.num_points
    assert n > 200
    same = grid["knn"][:n] == scan["knn"][:n]
    assert same.mean() > 0.99            # the rest: float32 ties between two vertices
    np.testing.assert_allclose(scan["res"][:n][same], grid["res"][:n][same], rtol=0, atol=1e-7)
    np.testing.assert_array_equal(scan["row_e"][n:], grid["row_e"][n:])
    assert abs(e_scan - e_grid) <= 1e-4 * abs(e_grid)


def test_fused_iteration_matches_the_separate_kernels(scenes, fitter):
    """With the exhaustive scan an LM iteration is one launch (``_kernel_iterate``): the same
    stages in the same order, so the same unknowns, objective and accepted steps as the
    separate kernels (to float32 rounding), in a rigid and a full stage (keypoints on)."""
    seq, fr, _ = scenes["turned"]
    f = _frame(seq, fr, with_mask=True)
    fitter.prepare(f, use_mask=True, keypoints=fr.keypoints)
    x0 = fitter.hypothesis_params("a", 150.0)
    was = fitter.exhaustive_nearest, fitter.fused
    out = {}
    try:
        fitter.exhaustive_nearest = True
        for fused in (False, True):
            fitter.fused = fused
            xr, er, nr = fitter.run_stage(x0, 2, [0.08, 0.06], rigid=True)
            x, e, n = fitter.run_stage(xr, 3, [0.06, 0.04, 0.03])
            out[fused] = (xr, er, nr, x, e, n)
    finally:
        fitter.exhaustive_nearest, fitter.fused = was
    sep, one = out[False], out[True]
    assert sep[2] >= 1 and sep[5] >= 1               # steps were taken in both stages
    assert np.abs(sep[3] - x0).max() > 1e-3
    for i in (0, 3):                                  # unknowns (float32 rows: the compiler may
        np.testing.assert_allclose(one[i], sep[i], rtol=0, atol=1e-6)   # contract them differently)
    for i in (1, 4):
        assert abs(one[i] - sep[i]) <= 1e-5 * abs(sep[i])
    assert (one[2], one[5]) == (sep[2], sep[5])


def test_rigid_columns_match_the_full_jacobian(scenes, fitter, model):
    """The rigid stage forms the root-rotation and translation columns in the row kernel (no LBS
    Jacobian pass): they must equal the full pass's columns at the same x, every row kind."""
    seq, fr, _ = scenes["rest"]
    f = _frame(seq, fr, with_mask=True)
    fitter.prepare(f, use_mask=True, keypoints=fr.keypoints)
    K, B = model.num_joints, model.num_betas
    x = fitter.hypothesis_params("crossed", 30.0)
    x[3: 3 * K] += np.random.default_rng(3).normal(0, 0.2, 3 * K - 3)
    fitter.x_cur.from_numpy(x)
    fitter.evaluate_current(0.05)
    full = fitter.rows_numpy()
    fitter._rigid = True
    fitter._set_scales(0.05)
    fitter._eval(fitter.x_cur, True, 0)
    rigid = fitter.rows_numpy()
    fitter._rigid = False
    cols = [0, 1, 2] + list(range(3 * K + B, 3 * K + B + 3))
    live = np.flatnonzero(full["wgt"] > 0)
    assert np.abs(full["res"] - rigid["res"]).max() == 0.0
    assert np.abs(full["jac"][live][:, cols]).max() > 0.1
    assert np.abs(full["jac"][live][:, cols] - rigid["jac"][live][:, cols]).max() <= TOL_JAC


def test_pose_templates_reach_their_targets_inside_the_limits(fitter, model):
    """Every starting pose aims its named bones at the table's directions (float64 forward pass
    of the twin) without leaving the joint-limit box: the prior does not fight a hypothesis."""
    from tifusion.synth.motions import roles_for

    roles = roles_for(model)
    pr = fitter.prior
    for name, spec in POSES.items():
        th = fitter.pose_template(name)
        assert np.abs(np_limit_residual(th.reshape(-1), pr["frames"], pr["lo"], pr["hi"],
                                        pr["limited"])).max() == 0.0, name
        o = np_lbs(model.data, np.zeros(model.num_betas), th.reshape(-1), np.zeros(3))
        J = o["joints"]
        for side, sx in (("left", 1.0), ("right", -1.0)):
            for key, bones in (("arms", ("upper_arm", "forearm", "hand")),
                               ("legs", ("upper_leg", "lower_leg", "foot"))):
                if spec.get(key) is None:
                    continue
                for (a, b), target in zip(((bones[0], bones[1]), (bones[1], bones[2])), spec[key]):
                    d = J[roles.joint(f"{side}_{b}")] - J[roles.joint(f"{side}_{a}")]
                    t = np.asarray(target) * [sx, 1.0, 1.0]
                    cos = d @ t / (np.linalg.norm(d) * np.linalg.norm(t))
                    assert cos >= np.cos(np.radians(POSE_AIM_DEG)), (name, side, a, b, cos)


@pytest.mark.parametrize("mode", ["entry", "lanes", "tiled"])
def test_normal_equations_match_numpy(scenes, fitter, model, mode):
    """JᵀWJ and JᵀWr over the live rows (the points, then the rows from P_cap on) against float64
    numpy from the rows, per entry (the CPU's), by lane partial sums, and by row tiles (CUDA's;
    on the CPU its tiles run one after another in one thread)."""
    fit = fitter if mode == fitter._ne_mode else BodyFitter(model, H, W, FAST, normal_equations=mode)
    seq, fr, _ = scenes["rest"]
    f = _frame(seq, fr, with_mask=True)
    fit.prepare(f, use_mask=True)
    x = fit.hypothesis_params("a", 10.0)
    fit.x_cur.from_numpy(x)
    act = np.ones(fit.U, np.int32)
    act[5] = 0                                            # a held unknown: its row and column are 0
    fit.active.from_numpy(act)
    fit.evaluate_current(0.05)
    fit._kernel_normal_equations(fit.num_points)
    rows = fit.rows_numpy()
    live = np.r_[np.arange(rows["P"]), np.arange(rows["P_cap"], len(rows["res"]))]
    J = rows["jac"][live].astype(np.float64) * act
    w = rows["wgt"][live].astype(np.float64)
    A_ref = J.T @ (w[:, None] * J)
    g_ref = J.T @ (w * rows["res"][live].astype(np.float64))
    A, g = fit.A.to_numpy(), fit.g.to_numpy()
    assert np.abs(A - A_ref).max() <= 1e-5 * np.abs(A_ref).max()
    assert np.abs(g - g_ref).max() <= 1e-5 * np.abs(g_ref).max()
    assert np.all(A[5] == 0.0) and g[5] == 0.0


def test_lm_lowers_the_objective(scenes, fitter):
    seq, fr, _ = scenes["rest"]
    f = _frame(seq, fr, with_mask=True)
    fitter.prepare(f, use_mask=True)
    x0 = fitter.hypothesis_params("a", 0.0)
    _, e_rigid0, _ = fitter.run_stage(x0, 0, [0.05])
    _, e_rigid, acc = fitter.run_stage(x0, 3, [0.05] * 3, rigid=True)
    assert acc >= 1 and e_rigid < e_rigid0


@pytest.mark.parametrize("name", ["rest", "arms_up", "turned"])
def test_fit_without_keypoints(scenes, fitter, model, name):
    seq, fr, joints = scenes[name]
    f = _frame(seq, fr, with_mask=(name != "rest"))      # the rest frame goes through segmentation
    res = fitter.fit(f)
    err = _joint_error(model, res, joints)
    assert err <= JOINT_ERR_NO_KP, (name, err, res.hypothesis)
    assert res.residuals[res.hypothesis] == res.residual


def test_fit_with_keypoints(scenes, fitter, model):
    seq, fr, joints = scenes["arms_up"]
    f = _frame(seq, fr, with_mask=True)
    res = fitter.fit(f, keypoints=fr.keypoints)
    err = _joint_error(model, res, joints)
    assert err <= JOINT_ERR_KP, err


KP_LIFT_ERR = 0.10      # metres: the lifted hypothesis' main joints (mean) from the GT before any LM step
KP_LIFT_AXIS_DEG = 20.0  # degrees: its root's up and left axes from the GT root's


def test_keypoint_error_against_numpy(scenes, fitter, model):
    """``keypoint_error`` (the quality monitor's keypoint trigger) against the float64 twin: the
    largest pixel distance of a seen keypoint to its mapped joint / vertex, times z̄ / f."""
    seq, fr, _ = scenes["turned"]
    f = _frame(seq, fr, with_mask=True)
    kp = np.asarray(fr.keypoints, np.float64)
    fitter.prepare(f, use_mask=True, keypoints=kp)
    K, B = model.num_joints, model.num_betas
    x = fitter.hypothesis_params("a", 60.0)
    model.pose_fields(x[3 * K: 3 * K + B], x[: 3 * K], x[3 * K + B:])
    got = fitter.keypoint_error()
    o = np_lbs(model.data, x[3 * K: 3 * K + B], x[: 3 * K], x[3 * K + B:])
    intr = f.intrinsics.to_numpy().astype(np.float64)
    best = 0.0
    for b in range(25):
        j, v = fitter.kp_joint_np[b], fitter.kp_vertex_np[b]
        if kp[b, 2] < fitter.options.keypoint_min_confidence or (j < 0 and v < 0):
            continue
        X = o["joints"][j] if j >= 0 else o["vertices"][v]
        d = np.hypot(intr[0] * X[0] / X[2] + intr[2] - kp[b, 0], intr[1] * X[1] / X[2] + intr[3] - kp[b, 1])
        best = max(best, d)
    ref = best * fitter._kp_scale
    assert ref > 0.05                        # a wrong heading: far off
    assert abs(got - ref) <= 1e-4 * ref + 1e-6
    fitter.prepare(f, use_mask=True)         # no keypoints: 0
    assert fitter.keypoint_error() == 0.0


@pytest.mark.parametrize("name,idx", [("rest", 0), ("arms_up", 2), ("turned", 1)])
def test_keypoint_hypothesis_starts_near_the_body(scenes, fitter, model, name, idx):
    """The keypoints lifted into 3-D by the depth under them give a start (before any LM step)
    whose main joints (float64 forward pass of the twin) are near the ground truth and whose root
    is turned like the true one; with no usable keypoint there is no such hypothesis."""
    from scipy.spatial.transform import Rotation

    seq, fr, joints = scenes[name]
    f = _frame(seq, fr, with_mask=True)
    fitter.prepare(f, keypoints=fr.keypoints)
    x = fitter.keypoint_hypothesis(fr.keypoints)
    assert x is not None and x.shape == (fitter.U,) and np.all(np.isfinite(x))
    K, B = fitter.K, fitter.B
    J = np_lbs(model.data, x[3 * K: 3 * K + B], x[: 3 * K], x[3 * K + B:])["joints"]
    main = np.unique(fitter.kp_joint_np[fitter.kp_joint_np >= 0])
    err = np.linalg.norm(J[main] - joints[main], axis=1).mean()
    assert err <= KP_LIFT_ERR, (name, err)
    gt_pose = seq.gt()["poses"][idx]
    R_est = Rotation.from_rotvec(x[:3]).as_matrix()
    R_gt = Rotation.from_rotvec(gt_pose[:3]).as_matrix()
    for axis in (0, 1):                         # the body's left and up axes in the camera frame
        ang = np.degrees(np.arccos(np.clip(R_est[:, axis] @ R_gt[:, axis], -1.0, 1.0)))
        assert ang <= KP_LIFT_AXIS_DEG, (name, axis, ang)
    blind = np.array(fr.keypoints, np.float64)
    blind[:, 2] = 0.0
    assert fitter.keypoint_hypothesis(blind) is None


# ---------------------------------------------------------------------------- frame-to-frame tracking

TRACK_ERR = 0.035       # metres: mean joint error of each tracked frame from the GT body (measured 2.0-2.6 cm, 160x120)
TRACK_HAND_GAIN = 0.7   # the waving hand's error after tracking, at most this × holding the last pose (measured ≤ 0.5)


@pytest.fixture(scope="module")
def waving(tmp_path_factory, model):
    """Four frames of the wave at 10 frames/s (three times a camera's motion per frame)."""
    out = tmp_path_factory.mktemp("track") / "wave"
    generate(out, SynthOptions(frames=4, fps=10.0, motion="wave", width=W, height=H, seed=6),
             model=model, progress=False)
    seq = open_sequence(out)
    return seq, seq.gt()


def _x_of(fitter, gt, t):
    return np.r_[gt["poses"][t], gt["betas"], gt["trans"][t]]


def test_track_follows_the_motion_from_the_last_frame(waving, fitter, model):
    """From the GT body of frame 0, each frame tracked from the previous result: every frame's
    mean joint error stays small, the waving hand is followed (its error well below that of
    holding the previous frame's pose), and β is held."""
    seq, gt = waving
    hand = int(np.argmax(np.linalg.norm(gt["joints"][3] - gt["joints"][0], axis=1)))   # the joint that moved most
    x = _x_of(fitter, gt, 0)
    for t in (1, 2, 3):
        prev = x.copy()
        res = fitter.track(_frame(seq, seq[t], with_mask=True), prev, keypoints=seq[t].keypoints)
        assert res.hypothesis == ("previous", 0.0) and np.isfinite(res.residual)
        np.testing.assert_array_equal(res.betas, gt["betas"].astype(np.float64))
        x = np.r_[res.pose, res.betas, res.trans]
        joints = model.forward(res.betas, res.pose, res.trans).joints
        err = np.linalg.norm(joints - gt["joints"][t], axis=1)
        held = np.linalg.norm(model.forward(prev[3 * fitter.K: 3 * fitter.K + fitter.B], prev[: 3 * fitter.K],
                                            prev[3 * fitter.K + fitter.B:]).joints - gt["joints"][t], axis=1)
        assert err.mean() <= TRACK_ERR, (t, err.mean())
        assert err[hand] <= TRACK_HAND_GAIN * held[hand], (t, err[hand], held[hand])


def test_joint_seen_against_numpy(waving, fitter, model):
    """``track``'s per-joint seen fraction at its result against float64 numpy: the skinning
    weight of the body samples that face the camera and project onto a person pixel with a
    surface within TRACK_SEEN_GATE_M along its normal, over that of all the joint's samples
    (a joint without samples takes its parent's); the raised arm's hand is seen, a finger end
    behind it is not measured on its own."""
    from tifusion.fields.frame import PIXEL_SURFEL
    from tifusion.solvers.body_fit import TRACK_SEEN_GATE_M

    seq, gt = waving
    f1 = _frame(seq, seq[1], with_mask=True)
    was = fitter.options.track_relax
    try:
        fitter.options.track_relax = 0.0                   # measured only where they are used
        fitter.track(f1, _x_of(fitter, gt, 0), keypoints=seq[1].keypoints)
        assert fitter.joint_seen is None
        fitter.options.track_relax = 0.05
        fitter.joint_seen = None                           # (so this track's start is not relaxed)
        res = fitter.track(f1, _x_of(fitter, gt, 0), keypoints=seq[1].keypoints)
    finally:
        fitter.options.track_relax = was
    got = np.asarray(fitter.joint_seen, np.float64)
    out = model.forward(res.betas, res.pose, res.trans)
    v, n = out.vertices.astype(np.float64), out.normals.astype(np.float64)
    fr = f1.to_numpy()
    fx, fy, cx, cy = (float(c) for c in fr["intrinsics"])
    person = fitter.person.to_numpy()
    samples = fitter.sample.to_numpy()
    W8 = model.data.weights.tocsr()
    # a sample within 0.1 mm of the gate may fall either way in float32: bounds with it out / in
    seen_w = np.zeros((2, fitter.K))
    all_w = np.zeros(fitter.K)
    for vi in samples:
        p, nb = v[vi], n[vi]
        seen = (False, False)
        if nb @ p < 0 and p[2] > 0.05:
            u, w = int(np.round(fx * p[0] / p[2] + cx)), int(np.round(fy * p[1] / p[2] + cy))
            if 0 <= w < H and 0 <= u < W and person[w, u] and fr["valid"][w, u] == PIXEL_SURFEL:
                d = abs(fr["normal"][w, u].astype(np.float64) @ (p - fr["vertex"][w, u]))
                seen = (d <= TRACK_SEEN_GATE_M - 1e-4, d <= TRACK_SEEN_GATE_M + 1e-4)
        row = W8.getrow(int(vi))
        all_w[row.indices] += row.data
        for b in (0, 1):
            if seen[b]:
                seen_w[b, row.indices] += row.data
    want = np.full((2, fitter.K), -1.0)
    want[:, all_w > 0] = seen_w[:, all_w > 0] / all_w[all_w > 0]
    for j, par in enumerate(model.parents):
        if want[0, j] < 0:
            want[:, j] = want[:, par] if 0 <= par < j else 1.0
    assert (got >= want[0] - 1e-5).all() and (got <= want[1] + 1e-5).all(), np.c_[got, want.T]
    assert (want[1] - want[0]).max() < 0.2                 # the bounds are tight enough to test
    assert got.max() > 0.2 and (got >= 0).all() and (got <= 1).all()


def test_track_on_the_gpu_path(waving, fitter, model):
    """``track`` as it runs on a GPU (the exhaustive nearest scan, one launch per LM iteration,
    the point statistics read with the result), run here: the CPU path's result; an empty frame
    is refused after the solve with the body fields posed back at the start."""
    seq, gt = waving
    K, B = fitter.K, fitter.B
    x = _x_of(fitter, gt, 0)
    f1 = _frame(seq, seq[1], with_mask=True)
    ref = fitter.track(f1, x, keypoints=seq[1].keypoints)
    was = fitter.exhaustive_nearest, fitter.fused
    try:
        fitter.exhaustive_nearest, fitter.fused = True, True
        got = fitter.track(f1, x, keypoints=seq[1].keypoints)
        assert not fitter._stats_pending and got.points == ref.points > 200
        np.testing.assert_allclose(np.r_[got.pose, got.trans], np.r_[ref.pose, ref.trans], rtol=0, atol=1e-3)
        assert abs(got.keypoint_error - ref.keypoint_error) <= 1e-3 and got.keypoint_error > 0.0
        empty = Frame(H, W, seq.intrinsics)
        empty.upload(np.zeros((H, W), np.float32))
        preprocess(empty, PRE)
        with pytest.raises(ValueError, match="person points"):
            fitter.track(empty, x, use_mask=False)
        joints = fitter.body.joints.to_numpy()
    finally:
        fitter.exhaustive_nearest, fitter.fused = was
    np.testing.assert_allclose(joints, model.forward(x[3 * K: 3 * K + B], x[: 3 * K], x[3 * K + B:]).joints,
                               rtol=0, atol=TOL_F32)


def test_track_start_in_one_launch_matches_four(waving, fitter):
    """With a mask, ``track``'s start (the staged upload, the person mask, the keypoints' depth
    bounds and the points at the chosen stride) is one launch (``_kernel_track_begin``): the
    same points, statistics, depth bounds and result as the four launches (``fused`` off)."""
    seq, gt = waving
    x = _x_of(fitter, gt, 0)
    f1 = _frame(seq, seq[1], with_mask=True)
    out = []
    was = fitter.fused
    try:
        for fused in (True, False):
            fitter.fused = fused
            with launched_kernels() as names:
                res = fitter.track(f1, x, keypoints=seq[1].keypoints)
            n = res.points
            out.append((res, fitter.points.to_numpy()[:n], fitter.stats.to_numpy(), fitter.kp_zmax.to_numpy(),
                        fitter.person.to_numpy(), names))
    finally:
        fitter.fused = was
    (a, pa, sa, za, ma, na), (b, pb, sb, zb, mb, nb) = out
    assert a.points == b.points > 200
    np.testing.assert_array_equal(pa, pb)
    np.testing.assert_array_equal(ma, mb)
    np.testing.assert_array_equal(za, zb)
    assert (za > 0).sum() >= 5                             # the keypoints' bounds are exercised
    np.testing.assert_allclose(sa, sb, rtol=1e-6, atol=0)
    np.testing.assert_allclose(np.r_[a.pose, a.trans], np.r_[b.pose, b.trans], rtol=0, atol=1e-5)
    begin = ("_kernel_stage_in", "_kernel_copy_mask", "_kernel_keypoint_zmax", "_kernel_collect")
    assert na.count("_kernel_track_begin") == 1 and not any(k in na for k in begin)
    assert nb.count("_kernel_track_begin") == 0 and all(nb.count(k) == 1 for k in begin)


def test_track_checks_its_start(waving, fitter):
    seq, gt = waving
    f = _frame(seq, seq[1], with_mask=True)
    with pytest.raises(ValueError, match="previous"):
        fitter.track(f, np.zeros(5))
    bad = _x_of(fitter, gt, 0)
    bad[4] = np.nan
    with pytest.raises(ValueError, match="finite"):
        fitter.track(f, bad)


def test_fit_from_a_warm_start(waving, fitter, model):
    """A refit with the last body as an extra hypothesis: it runs beside the starting poses and
    the fit lands on the frame's body."""
    seq, gt = waving
    f = _frame(seq, seq[2], with_mask=True)
    res = fitter.fit(f, start=_x_of(fitter, gt, 1))
    assert ("previous", 0.0) in res.residuals and res.residuals[res.hypothesis] == res.residual
    joints = model.forward(res.betas, res.pose, res.trans).joints
    assert np.linalg.norm(joints - gt["joints"][2], axis=1).mean() <= TRACK_ERR


def test_prediction_continues_the_last_motion(fitter):
    """predict: each joint turned on by track_prediction of its last turn (same axis: angles add
    linearly), the translation likewise, β as the last frame's; no prediction without before."""
    K, B = fitter.K, fitter.B
    a = fitter.options.track_prediction
    rng = np.random.default_rng(3)
    axes = rng.normal(size=(K, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    ang0, ang1 = rng.uniform(-1.0, 1.0, K), rng.uniform(-1.0, 1.0, K)
    x0 = np.r_[(axes * ang0[:, None]).ravel(), rng.normal(size=B), rng.normal(size=3)]
    x1 = np.r_[(axes * ang1[:, None]).ravel(), rng.normal(size=B), rng.normal(size=3)]
    xp = fitter.predict(x1, x0)
    want = ang1 + a * (ang1 - ang0)
    # compare rotations (axis-angle is unique only up to 2π wraps): rotate a probe vector
    from scipy.spatial.transform import Rotation
    got_r = Rotation.from_rotvec(xp[: 3 * K].reshape(K, 3))
    want_r = Rotation.from_rotvec(axes * want[:, None])
    assert (got_r.inv() * want_r).magnitude().max() < 1e-9
    np.testing.assert_allclose(xp[3 * K + B:], x1[3 * K + B:] + a * (x1[3 * K + B:] - x0[3 * K + B:]), atol=1e-12)
    np.testing.assert_array_equal(xp[3 * K: 3 * K + B], x1[3 * K: 3 * K + B])
    np.testing.assert_array_equal(fitter.predict(x1, None), x1)


def test_temporal_target_relaxes_towards_the_relaxed_pose(fitter):
    """track's temporal target: the start's joint rotations (root 0) with track_relax 0; with a,
    each joint on the geodesic from the start to the relaxed pose, a_j of the way (its angle to
    the start a_j·φ, to the relaxed pose (1 − a_j)·φ, φ their angle), a_j = a for a joint not
    seen, a/2 at half TRACK_SEEN_FULL, 0 at it or beyond."""
    from scipy.spatial.transform import Rotation

    from tifusion.solvers.body_fit import TRACK_SEEN_FULL

    K = fitter.K
    rng = np.random.default_rng(4)
    x0 = np.r_[rng.normal(size=3 * K) * 0.8, np.zeros(fitter.B + 3)]
    keep = fitter.options.track_relax, fitter.joint_seen
    relaxed = Rotation.from_rotvec(np.asarray(fitter.prior_mean, np.float64).reshape(K, 3))
    start = Rotation.from_rotvec(x0[: 3 * K].reshape(K, 3))
    phi = (relaxed * start.inv()).magnitude()
    seen = np.tile([0.0, 0.5 * TRACK_SEEN_FULL, TRACK_SEEN_FULL, 0.9], K)[:K]
    part = np.tile([1.0, 0.5, 0.0, 0.0], K)[:K]
    try:
        fitter.joint_seen = seen
        for a in (0.0, 0.25, 1.0):
            fitter.options.track_relax = a
            got = fitter._temporal_target(x0)
            assert got.shape == (K, 3) and np.all(got[0] == 0.0)
            r = Rotation.from_rotvec(got[1:])
            aj = a * part[1:]
            np.testing.assert_allclose((r * start[1:].inv()).magnitude(), aj * phi[1:], atol=1e-9)
            np.testing.assert_allclose((relaxed[1:] * r.inv()).magnitude(), (1 - aj) * phi[1:], atol=1e-9)
    finally:
        fitter.options.track_relax, fitter.joint_seen = keep


def test_hidden_joints_temporal_weight(waving, fitter, model):
    """track_hidden_temporal: the temporal rows' weight of joint j is w_track_temporal × (1 + (f − 1)
    h_j), h_j = clip(1 − s_j / s_full, 0, 1) from the last result's seen fractions: the
    factors ``track`` stages, and the rows' weights, against that formula in float64; after a whole
    ``track`` every factor is 1 again (the fit's small-rotation rows are unscaled)."""
    seq, gt = waving
    K = fitter.K
    f1 = _frame(seq, seq[1], with_mask=True)
    x = _x_of(fitter, gt, 0)
    was_opt, was_seen = fitter.options, fitter.joint_seen
    rng = np.random.default_rng(11)
    seen = rng.uniform(0.0, 0.5, K)
    s_full = 0.2
    seen[:3] = (0.0, s_full, 0.1)
    want = 1.0 + 6.0 * np.clip(1.0 - seen / s_full, 0.0, 1.0)
    try:
        fitter.options = dataclasses.replace(was_opt, track_hidden_temporal=7.0, track_hidden_seen_full=s_full)
        fitter.joint_seen = seen
        fitter._kernel_finish = lambda *a, **k: None    # stop before the finish resets the factors
        try:
            fitter.track(f1, x, iterations=0)
        finally:
            del fitter._kernel_finish
        np.testing.assert_allclose(fitter.temporal_scale.to_numpy(), want, rtol=1e-6)
        fitter._w_rot = fitter.options.w_track_temporal
        fitter.evaluate_current(0.02)
        rows = fitter.rows_numpy()
        base = rows["P_cap"] + rows["V"] + fitter.n_kp_rows + 3 * K
        wgt = rows["wgt"][base: base + 3 * K].reshape(K, 3).astype(np.float64)
        np.testing.assert_allclose(wgt[1:], (fitter.options.w_track_temporal * want[1:])[:, None] * np.ones(3),
                                   rtol=1e-6)
        assert np.all(wgt[0] == 0.0)                     # the root has no temporal row
        fitter.joint_seen = seen
        fitter.track(f1, x, iterations=1)
        assert np.all(fitter.temporal_scale.to_numpy() == 1.0)
        assert fitter.joint_seen is not None and fitter.joint_seen.shape == (K,)   # measured again
    finally:
        fitter.options, fitter.joint_seen = was_opt, was_seen
        fitter.temporal_scale.fill(1.0)
        fitter._w_rot = was_opt.w_small_rotation
