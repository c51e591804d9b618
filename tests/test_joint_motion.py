"""The joint motion solve (solvers.joint_motion): the body pose inside the warp field's GN solve.

One short synthetic sequence (160x120, ``wave``) runs through ``Reconstructor(body_mode="joint")``;
the checks then take the solver apart at its final state against float64 numpy: the bind rows and
their Jacobians (finite differences of a numpy LBS), the body block, eq. 11's edge weights, the
whitened joint system assembled into the block matrix, and the body update.
"""

import numpy as np
import pytest
import scipy.linalg

from body_reference import fd_jacobian, np_lbs
from tifusion import SMPLModel
from tifusion.config import Config
from tifusion.io import open_sequence
from tifusion.reconstructor import STATUS_REINITIALISED, STATUS_TRACKED, Reconstructor
from tifusion.solvers.body_fit import BodyFitOptions
from tifusion.solvers.dualquat import np_dq_from_twist, np_dq_mul, np_dq_transform_point
from tifusion.solvers.joint_motion import JointMotionOptions, body_block_rows, np_huber_edge_weight
from tifusion.synth.scene import SynthOptions, generate

FAST_FIT = BodyFitOptions(poses=("down", "a"), headings_deg=(0.0, 180.0), rigid_iterations=3, coarse_iterations=6,
                          fine_iterations=12, keep_best=1)
FRAMES = 4
SIGMA = 0.015           # constant body-row scale: E_motion comparable between the steps of a frame


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    body = SMPLModel.builtin()
    seq_path = tmp_path_factory.mktemp("joint") / "seq"
    generate(seq_path, SynthOptions(frames=FRAMES, width=160, height=120, motion="wave"), model=body, progress=False)
    seq = open_sequence(seq_path)
    cfg = Config(joint_motion=JointMotionOptions(sigma_start=SIGMA, sigma_end=SIGMA))
    r = Reconstructor(cfg, body, seq.intrinsics, fit_options=FAST_FIT, body_mode="joint")
    hist, infos = [], []

    def cb(rc, info):
        infos.append(info)
        c = rc._coupling
        if info.get("body_status") == STATUS_TRACKED and c.active:
            hist.append(c.energy_history(rc.engine.solver.last_result.iterations))

    r.run(seq, callback=cb)
    yield {"r": r, "body": body, "gt": seq.gt(), "hist": hist, "infos": infos, "seq": seq}
    r.release()


def _linearise(r):
    """Assemble the joint system at the current state: the warp part alone first (A0, rhs0),
    then with the coupling; returns both dense systems and the coupling's pieces."""
    c = r._coupling
    w = r.engine.solver
    o = r.engine._solver_options()
    c.begin()
    w.matrix.clear(None)
    w.extra_active[None] = 0
    w._linearize(o, 0, True)
    n = r.graph.node_count()
    A0 = w.matrix.to_dense()[: 6 * n, : 6 * n]
    rhs0 = w.rhs.to_numpy()[:n].reshape(-1).astype(np.float64)
    w.extra_active[None] = c.M
    w.matrix.clear(None)
    w._linearize(o, 0, True)
    c.after_linearize(0)
    m = n + c.M
    Hw = w.matrix.to_dense()
    Hw = np.pad(Hw, ((0, max(0, 6 * m - Hw.shape[0])),) * 2)[: 6 * m, : 6 * m]
    rw = w.rhs.to_numpy()[:m].reshape(-1).astype(np.float64)
    return {"A0": A0, "rhs0": rhs0, "Hw": Hw, "rw": rw, "n": n, "sys": c.system_numpy(),
            "rows": c.fitter.rows_numpy(), "x": c.fitter.x_cur.to_numpy(), "active": c.fitter.active.to_numpy()}


@pytest.fixture(scope="module")
def lin(run):
    return _linearise(run["r"])


def test_joint_mode_tracks_and_binds_nodes(run):
    r, gt = run["r"], run["gt"]
    a = r.body_arrays()
    assert list(a["status"]) == ["reinitialised"] + [STATUS_TRACKED] * (FRAMES - 1)
    for t in range(FRAMES):
        err = 100 * np.linalg.norm(a["joints"][t] - gt["joints"][t], axis=1)
        assert err.mean() <= 5.0, (t, err.mean())
    nbv = r._binder.node_body_vertex.to_numpy()[: r.graph.node_count()]
    assert (nbv >= 0).sum() > 20                  # on-body nodes sampled on the body


def test_joint_solve_lowers_e_motion(run):
    """At a constant body-row scale, E_motion falls over every tracked frame's first steps."""
    assert len(run["hist"]) == FRAMES - 1
    for h in run["hist"]:
        e = h["motion"]
        assert np.all(np.diff(e[:3]) < 0), e
        assert e[-1] < e[0]


def test_body_block_matches_numpy(run, lin):
    """C = λ_body JᵀWJ of the body rows + λ_bind Σ Jxᵀ Jx, g_b likewise (float64 numpy from the rows)."""
    o = run["r"]._coupling.options
    rows, s, act = lin["rows"], lin["sys"], lin["active"]
    P, Pc = rows["P"], rows["P_cap"]
    live = np.r_[np.arange(P), np.arange(Pc, rows["res"].shape[0])]
    J = rows["jac"][live].astype(np.float64) * (act != 0)
    wr = rows["wgt"][live].astype(np.float64)
    A_fit = J.T @ (wr[:, None] * J)
    g_fit = J.T @ (wr * rows["res"][live])
    jx = s["jx"].reshape(-1, 3, s["jx"].shape[1])[s["on"]].reshape(-1, s["jx"].shape[1])
    br = s["bind_res"][s["on"]].reshape(-1)
    C = o.lambda_body * A_fit + o.lambda_bind * jx.T @ jx
    gb = o.lambda_body * g_fit - o.lambda_bind * jx.T @ br
    sc = np.abs(C).max()
    np.testing.assert_allclose(s["C"], C, atol=2e-4 * sc, rtol=0)
    np.testing.assert_allclose(s["g_b"], gb, atol=2e-4 * np.abs(gb).max() + 1e-12, rtol=0)


def test_bind_rows_and_jacobians_against_numpy(run, lin):
    """r_k = T_k g_k − x̂_k against a float64 LBS, ∂x̂_k/∂y against its finite differences."""
    r, body = run["r"], run["body"]
    s, x = lin["sys"], lin["x"]
    K, B = body.num_joints, body.num_betas
    on = s["on"]
    assert on.size > 20
    vid = r._binder.node_body_vertex.to_numpy()[on]
    g = r.graph.to_numpy()
    p = np_dq_transform_point(g["dq"][on].astype(np.float64), g["ref_pos"][on].astype(np.float64))
    pose, betas, trans = x[: 3 * K], x[3 * K: 3 * K + B], x[3 * K + B:]
    ref = np_lbs(body.data, betas, pose, trans)
    np.testing.assert_allclose(s["bind_res"][on], p - ref["vertices"][vid], atol=2e-5)
    jv, _ = fd_jacobian(body.data, betas, pose, trans, "pose", h=1e-5)
    act = lin["active"]
    jx = s["jx"].reshape(-1, 3, x.size)[on]
    fd = jv[vid] * (act[: 3 * K] != 0)
    err = np.abs(jx[:, :, : 3 * K] - fd)
    assert err.max() <= 2e-3 * max(np.abs(fd).max(), 1e-3) + 1e-5, err.max()
    np.testing.assert_allclose(jx[:, :, 3 * K + B:], np.broadcast_to(np.eye(3), (on.size, 3, 3)), atol=0)
    assert np.all(jx[:, :, 3 * K: 3 * K + B] == 0.0)     # β is held within a frame


def test_bind_node_jacobian_against_finite_differences(run, lin):
    """∂r_k/∂ξ_k of E_bind (the twist applied on the left of node k's transform, as the update
    does) against central differences of the re-transformed node, float64; this is the 3×6
    block the assembled system uses (checked against it in test_whitened_system_matches_numpy)."""
    r = run["r"]
    s = lin["sys"]
    g = r.graph.to_numpy()
    h = 1e-6
    for k in s["on"][:: max(1, s["on"].size // 25)]:
        dq = g["dq"][k].astype(np.float64)
        gk = g["ref_pos"][k].astype(np.float64)
        p = np_dq_transform_point(dq, gk)
        Jn = np.zeros((3, 6))
        Jn[:, :3] = -np.array([[0, -p[2], p[1]], [p[2], 0, -p[0]], [-p[1], p[0], 0]])
        Jn[:, 3:] = np.eye(3)
        fd = np.zeros((3, 6))
        for c in range(6):
            e = np.zeros(6)
            e[c] = h
            plus = np_dq_transform_point(np_dq_mul(np_dq_from_twist(e), dq), gk)
            minus = np_dq_transform_point(np_dq_mul(np_dq_from_twist(-e), dq), gk)
            fd[:, c] = (plus - minus) / (2 * h)
        np.testing.assert_allclose(Jn, fd, atol=1e-6)


def test_whitened_system_matches_numpy(run, lin):
    """The block matrix and rhs equal Tᵀ H T and Tᵀ(−g), T = blockdiag(I, L⁻ᵀ), with H the joint
    Gauss–Newton matrix built in numpy (warp part + bind rows + damped body block) and L its
    body block's numpy Cholesky factor."""
    r = run["r"]
    c = r._coupling
    o = c.options
    n, s, U = lin["n"], lin["sys"], c.U
    act = lin["active"]
    M = body_block_rows(U)
    H = np.zeros((6 * n + 6 * M,) * 2)
    g = np.zeros(6 * n + 6 * M)
    H[: 6 * n, : 6 * n] = lin["A0"]
    g[: 6 * n] = lin["rhs0"]
    gr = r.graph.to_numpy()
    Cd = s["C"].copy()
    d = np.diag(Cd).copy()
    Cd[np.diag_indices(U)] = d + o.body_damping * (d + o.damping_floor) + 1e-12
    held = act == 0
    Cd[held, :] = 0.0
    Cd[:, held] = 0.0
    Cd[held, held] = 1.0
    jx = s["jx"].reshape(-1, 3, U)
    for k in s["on"]:
        pk = np_dq_transform_point(gr["dq"][k].astype(np.float64), gr["ref_pos"][k].astype(np.float64))
        Jn = np.zeros((3, 6))
        Jn[:, :3] = -np.array([[0, -pk[2], pk[1]], [pk[2], 0, -pk[0]], [-pk[1], pk[0], 0]])
        Jn[:, 3:] = np.eye(3)
        rk = s["bind_res"][k]
        H[6 * k: 6 * k + 6, 6 * k: 6 * k + 6] += o.lambda_bind * Jn.T @ Jn
        g[6 * k: 6 * k + 6] += -o.lambda_bind * Jn.T @ rk
        B = -o.lambda_bind * Jn.T @ jx[k]
        H[6 * k: 6 * k + 6, 6 * n: 6 * n + U] += B
        H[6 * n: 6 * n + U, 6 * k: 6 * k + 6] += B.T
    H[6 * n: 6 * n + U, 6 * n: 6 * n + U] = Cd
    gb = np.where(held, 0.0, s["g_b"])
    g[6 * n: 6 * n + U] = -gb
    for i in range(U, 6 * M):
        H[6 * n + i, 6 * n + i] = 1.0
    L = np.linalg.cholesky(Cd)
    T = np.eye(H.shape[0])
    T[6 * n: 6 * n + U, 6 * n: 6 * n + U] = scipy.linalg.solve_triangular(L, np.eye(U), lower=True).T
    Hw = T.T @ H @ T
    rw = T.T @ g
    np.testing.assert_allclose(np.tril(s["L"]), L, atol=1e-6 * np.abs(L).max())
    sc = np.abs(Hw).max()
    np.testing.assert_allclose(lin["Hw"], Hw, atol=1e-4 * sc, rtol=0)
    np.testing.assert_allclose(lin["rw"], rw, atol=1e-4 * np.abs(rw).max(), rtol=0)


def test_body_update_is_the_back_substitution(run, lin):
    """y += L⁻ᵀ z from the solution's body rows (held unknowns stay)."""
    r = run["r"]
    c = r._coupling
    w = r.engine.solver
    n, U = lin["n"], c.U
    rng = np.random.default_rng(3)
    z = rng.normal(0, 1e-3, 6 * c.M).astype(np.float32)
    tw = w.twist.to_numpy()
    tw[n: n + c.M] = z.reshape(c.M, 6)
    w.twist.from_numpy(tw)
    x0 = c.fitter.x_cur.to_numpy()
    c._kernel_update()
    dx = c.fitter.x_cur.to_numpy() - x0
    L = np.tril(c.L.to_numpy())
    expect = scipy.linalg.solve_triangular(L.T, z[:U].astype(np.float64), lower=False)
    act = lin["active"] != 0
    np.testing.assert_allclose(dx[act], expect[act], atol=1e-9 + 1e-6 * np.abs(expect).max())
    assert np.all(dx[~act] == 0.0)
    c.fitter.x_cur.from_numpy(x0)


def test_on_body_edges_are_reweighted(run):
    """Eq. 11: an edge between two on-body nodes weighs ρ(‖𝒲_a − 𝒲_b‖²) (Huber, δ = 0.2)."""
    r, body = run["r"], run["body"]
    c = r._coupling
    c._kernel_edge_weights(body.fields, float(c.options.huber_delta))
    n = r.graph.node_count()
    nb = r.graph.neighbours.to_numpy()[:n]
    vid = r._binder.node_body_vertex.to_numpy()[:n]
    w = r.engine.solver.edge_weight.to_numpy()[:n]
    W = body.data.weights.toarray().astype(np.float64)
    checked = low = 0
    for j in range(n):
        for e in range(nb.shape[1]):
            i = nb[j, e]
            if i < 0 or i >= n or i == j:
                continue
            if vid[j] >= 0 and vid[i] >= 0:
                d2 = np.sum((W[vid[j]] - W[vid[i]]) ** 2)
                assert abs(w[j, e] - np_huber_edge_weight(d2, c.options.huber_delta)) <= 1e-5, (j, e)
                checked += 1
                low += w[j, e] < 0.99
            else:
                assert w[j, e] == 1.0
    assert checked > 50 and low > 0


def test_keypoint_trigger_refits_in_joint_mode(run, caplog):
    """The quality monitor's keypoint trigger acts in the joint mode too: the last frame again
    with its right wrist's keypoint ~1 m (at the person's depth) off the tracked wrist is fitted
    again ("reinitialised", the reason logged). Last in this file: it changes the run's state."""
    r, seq = run["r"], run["seq"]
    fr = seq[FRAMES - 1]
    assert fr.keypoints is not None
    kp = np.asarray(fr.keypoints, np.float64).copy()
    kp[4, 0] += 1.0 * seq.intrinsics.fx / 2.5              # BODY_25 RWrist, ~1 m sideways at ~2.5 m
    kp[4, 2] = 0.9
    fr.keypoints = kp
    with caplog.at_level("INFO", logger="tifusion"):
        info = r.process(fr)
    assert info["body_status"] == STATUS_REINITIALISED, info["body_status"]
    assert r.last_keypoint_error > r.refit_keypoint_m
    assert any("off the tracked body" in rec.getMessage() for rec in caplog.records)
