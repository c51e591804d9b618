"""Body-model benchmark: LBS, body Jacobian, body KNN and appended KNN, with a torch LBS peer.

Prints a table of medians (milliseconds) beside the reference thesis' figures (its Tables 1
and 3). Run on the CUDA device:

    python benchmarks/bench_body.py --arch cuda [--json OUT.json]

Timing: each figure is the median over ``--repeats`` batches of ``--inner`` back-to-back calls
followed by one device sync, divided by ``--inner`` (the per-frame cost inside a pipeline that
launches without syncing), after warm-up. ``latency`` columns time single calls with a sync
each (what a caller that reads the result at once sees). Inputs are random, never zeros.
"""

import argparse
import json
import platform
import pathlib
import sys
import time

import numpy as np

import scipy.sparse as sp

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))  # benchmarks/timing.py
from timing import time_calls  # noqa: E402

THESIS_MS = {"lbs": 1.05, "jacobian": 1.14, "knn": 8.18, "knn_appended": 0.33}
TARGET_MS = {"lbs": 0.10, "jacobian": 0.2, "knn": 0.3, "knn_appended": 0.05}
SMPL_PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21]


def smpl_like_model(n=6890, parents=SMPL_PARENTS, b=10, influences=4, seed=0):
    """A random SMPL-sized model (6890 vertices, 24 joints, 10 betas, full pose blendshapes)."""
    from tifusion.body.data import BodyModelData

    rng = np.random.default_rng(seed)
    parents = np.asarray(parents)
    k = len(parents)
    joints = np.zeros((k, 3))
    for j in range(1, k):
        joints[j] = joints[parents[j]] + rng.normal(0, 0.15, 3)
    owner = rng.integers(0, k, n)
    v = joints[owner] + rng.normal(0, 0.05, (n, 3))
    cols = np.stack([owner] + [rng.integers(0, k, n) for _ in range(influences - 1)], 1)
    w = rng.uniform(0.1, 1, (n, influences))
    dense = np.zeros((n, k))
    np.add.at(dense, (np.repeat(np.arange(n), influences), cols.ravel()), w.ravel())
    dense /= dense.sum(1, keepdims=True)
    jr = np.zeros((k, n))
    for j in range(k):
        pick = rng.choice(n, 20, replace=False)
        jr[j, pick] = 1 / 20
    f = rng.integers(0, n, (2 * n, 3))
    return BodyModelData(v_template=v, shapedirs=rng.normal(0, 0.01, (n, 3, b)),
                         posedirs=rng.normal(0, 0.01, (n, 3, 9 * (k - 1))),
                         J_regressor=sp.csr_matrix(jr), weights=sp.csr_matrix(dense),
                         parents=parents, faces=f, joint_names=[f"j{j}" for j in range(k)],
                         source="random-smpl-like").validate()




def surface_queries(vertices, faces, m, rng, offset=0.03):
    """m points near the mesh surface: random barycentric points pushed ±offset along normals."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(fn, axis=1)
    fn = fn / np.maximum(area[:, None], 1e-12)
    pick = rng.choice(len(faces), m, p=area / area.sum())
    u = rng.random((m, 2))
    flip = u.sum(1) > 1
    u[flip] = 1 - u[flip]
    p = tri[pick, 0] + u[:, :1] * (tri[pick, 1] - tri[pick, 0]) + u[:, 1:] * (tri[pick, 2] - tri[pick, 0])
    return (p + fn[pick] * rng.uniform(-offset, offset, (m, 1))).astype(np.float32)


# ---- torch peer -------------------------------------------------------------------------------
def torch_peer(data, betas, pose, device, batch):
    """A batched torch LBS (own code, the textbook formulation) and smplx's lbs when importable."""
    import torch

    n, k = data.num_vertices, data.num_joints
    f = torch.float32
    T = torch.tensor(data.v_template, dtype=f, device=device)
    S = torch.tensor(data.shapedirs, dtype=f, device=device)
    P = torch.tensor(data.posedirs.reshape(n * 3, -1).T, dtype=f, device=device)  # (P, 3N)
    JR = torch.tensor(data.J_regressor.toarray(), dtype=f, device=device)
    W = torch.tensor(data.weights.toarray(), dtype=f, device=device)
    par = torch.tensor(data.parents, device=device)
    bt = torch.tensor(np.tile(betas, (batch, 1)), dtype=f, device=device)
    pt = torch.tensor(np.tile(pose, (batch, 1)), dtype=f, device=device)

    def rodrigues(r):
        ang = torch.linalg.norm(r + 1e-8, dim=1, keepdim=True)
        ax = r / ang
        c, s = torch.cos(ang)[:, :, None], torch.sin(ang)[:, :, None]
        x, y, z = ax[:, 0], ax[:, 1], ax[:, 2]
        zero = torch.zeros_like(x)
        K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], 1).view(-1, 3, 3)
        return torch.eye(3, device=device, dtype=f) + s * K + (1 - c) * (K @ K)

    def own_lbs():
        vs = T + torch.einsum("bl,ncl->bnc", bt, S)
        J = torch.einsum("kn,bnc->bkc", JR, vs)
        R = rodrigues(pt.view(-1, 3)).view(batch, k, 3, 3)
        feat = (R[:, 1:] - torch.eye(3, device=device)).reshape(batch, -1)
        vp = vs + (feat @ P).view(batch, n, 3)
        rel = J.clone()
        rel[:, 1:] = J[:, 1:] - J[:, par[1:]]
        L = torch.zeros(batch, k, 4, 4, device=device, dtype=f)
        L[:, :, :3, :3] = R
        L[:, :, :3, 3] = rel
        L[:, :, 3, 3] = 1
        chain = [L[:, 0]]
        for j in range(1, k):
            chain.append(chain[int(data.parents[j])] @ L[:, j])
        A = torch.stack(chain, 1)
        G = A.clone()
        G[:, :, :3, 3] = A[:, :, :3, 3] - torch.einsum("bkij,bkj->bki", A[:, :, :3, :3], J)
        Tv = torch.einsum("nk,bkij->bnij", W, G)
        return torch.einsum("bnij,bnj->bni", Tv[:, :, :3, :3], vp) + Tv[:, :, :3, 3]

    peers = {"torch (own batched LBS)": own_lbs}
    try:
        from smplx.lbs import lbs as smplx_lbs  # benchmark peer only; never part of tifusion

        pose_t = pt
        peers["smplx.lbs"] = lambda: smplx_lbs(bt, pose_t, T, S, P, JR, par, W)[0]
    except Exception as exc:  # smplx absent
        print(f"  (smplx peer not available: {exc})")
    return peers, own_lbs


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", default="cuda", choices=["cuda", "cpu", "auto"])
    ap.add_argument("--inner", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=21)
    ap.add_argument("--queries", type=int, default=53238)
    ap.add_argument("--appended", type=int, default=100)
    ap.add_argument("--no-peer", action="store_true")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    import taichi as ti

    import tifusion
    from tifusion import SMPLModel
    from tifusion.solvers.lbs import lbs_forward, lbs_jacobian

    arch = tifusion.init(args.arch)
    device_name = platform.processor() or platform.machine()
    try:
        import torch

        if torch.cuda.is_available():
            device_name = torch.cuda.get_device_name(0)
    except Exception:
        torch = None
    rng = np.random.default_rng(7)
    rows = []
    results = {"arch": arch, "device": device_name, "date": time.strftime("%Y-%m-%d"), "rows": rows}

    models = []
    try:
        models.append(("built-in", SMPLModel.builtin()))
    except (FileNotFoundError, ImportError) as exc:
        print(f"  (built-in body missing: {exc})")
    smpl_data = smpl_like_model()
    models.append(("random 6890 v / 24 j, full posedirs", SMPLModel(smpl_data)))

    for label, model in models:
        f = model.fields
        betas = rng.normal(0, 1, model.num_betas)
        pose = rng.normal(0, 0.3, 3 * model.num_joints)
        model.forward(betas, pose, rng.normal(0, 0.1, 3))
        thr, lat = time_calls(lambda: lbs_forward(f), ti.sync, args.inner, args.repeats)
        rows.append(dict(op="LBS", model=label, n=model.num_vertices, k=model.num_joints, ms=thr,
                         latency_ms=lat, thesis_ms=THESIS_MS["lbs"], target_ms=TARGET_MS["lbs"]))
        thr, lat = time_calls(lambda: lbs_jacobian(f), ti.sync, args.inner, args.repeats)
        rows.append(dict(op="body Jacobian", model=label, n=model.num_vertices, k=model.num_joints, ms=thr,
                         latency_ms=lat, thesis_ms=THESIS_MS["jacobian"], target_ms=TARGET_MS["jacobian"]))

    # KNN of surface-like points against the posed body (6890 vertices: the SMPL-sized case;
    # the surface comes from the built-in mesh when present, resampled to 6890 vertices)
    from tifusion.solvers.knn import BodyKNN, KNNOptions, KNNOutputs

    base = models[0][1]
    out = base.forward(rng.normal(0, 1, base.num_betas), rng.normal(0, 0.2, 3 * base.num_joints), None)
    verts = out.vertices
    if verts.shape[0] > 6890:  # the SMPL-sized case: 6890 of the built-in body's vertices
        verts = verts[np.sort(rng.choice(verts.shape[0], 6890, replace=False))]
    queries = surface_queries(out.vertices, base.faces, args.queries, rng)
    pts_f = ti.Vector.field(3, ti.f32, shape=verts.shape[0])
    pts_f.from_numpy(verts.astype(np.float32))
    q_f = ti.Vector.field(3, ti.f32, shape=queries.shape[0])
    q_f.from_numpy(queries)
    knn = BodyKNN(point_capacity=verts.shape[0], options=KNNOptions())
    res = KNNOutputs(capacity=queries.shape[0])
    knn.build(pts_f, verts.shape[0])
    knn.query(q_f, queries.shape[0], *res.fields())
    # correctness of what is timed: the exact 4 neighbours of cKDTree
    from scipy.spatial import cKDTree

    d_ref, _ = cKDTree(verts.astype(np.float64)).query(queries.astype(np.float64), k=4)
    got = res.to_numpy(queries.shape[0])
    err = float(np.abs(np.sort(got["dist"], axis=1) - d_ref).max())
    print(f"  KNN vs cKDTree: max |Δ distance| = {err:.2e} m over {queries.shape[0]} queries")
    first_new = queries.shape[0] - args.appended
    thr, lat = time_calls(lambda: knn.build(pts_f, verts.shape[0]), ti.sync, args.inner, args.repeats)
    rows.append(dict(op="KNN grid build", model="6890 v", n=6890, k=4, ms=thr, latency_ms=lat,
                     thesis_ms=None, target_ms=None))
    thr, lat = time_calls(lambda: knn.query(q_f, queries.shape[0], *res.fields()), ti.sync, args.inner,
                          args.repeats)
    rows.append(dict(op=f"KNN {args.queries} pts", model="6890 v", n=args.queries, k=4, ms=thr,
                     latency_ms=lat, thesis_ms=THESIS_MS["knn"], target_ms=TARGET_MS["knn"]))
    thr, lat = time_calls(lambda: (knn.build(pts_f, verts.shape[0]), knn.query(q_f, queries.shape[0], *res.fields())),
                          ti.sync, args.inner, args.repeats)
    rows.append(dict(op=f"KNN build + {args.queries} pts", model="6890 v", n=args.queries, k=4, ms=thr,
                     latency_ms=lat, thesis_ms=THESIS_MS["knn"], target_ms=None))
    thr, lat = time_calls(lambda: knn.query_range(q_f, first_new, args.appended, *res.fields()), ti.sync,
                          args.inner, args.repeats)
    rows.append(dict(op=f"appended KNN {args.appended} pts", model="6890 v", n=args.appended, k=4,
                     ms=thr, latency_ms=lat, thesis_ms=THESIS_MS["knn_appended"],
                     target_ms=TARGET_MS["knn_appended"]))

    # peers on the same GPU, same model, same parameters
    if not args.no_peer and torch is not None and torch.cuda.is_available() and arch == "cuda":
        betas = rng.normal(0, 1, 10)
        pose = rng.normal(0, 0.3, 72)
        model = models[-1][1]
        ours = model.forward(betas, pose, None).vertices
        ti_ms = [r for r in rows if r["op"] == "LBS" and r["model"].startswith("random")][0]["ms"]
        for batch in (1, 64):
            peers, own = torch_peer(smpl_data, betas, pose, "cuda", batch)
            if batch == 1:
                err = float((own()[0].cpu().numpy() - ours).__abs__().max())
                print(f"  torch peer vs tifusion LBS, max |Δ| = {err:.2e} m")
            for name, fn in peers.items():
                thr, lat = time_calls(fn, torch.cuda.synchronize, 20, args.repeats)
                rows.append(dict(op=f"peer LBS: {name}, batch {batch}", model="random 6890 v / 24 j",
                                 n=6890, k=24, ms=thr / batch, latency_ms=lat, thesis_ms=THESIS_MS["lbs"],
                                 target_ms=None, ratio_vs_tifusion=(thr / batch) / ti_ms))

    print(f"\nbody benchmark — {device_name} ({arch}), {results['date']}")
    print(f"{'operation':44s} {'model':36s} {'ms/call':>9s} {'latency':>9s} {'thesis':>8s} {'target':>8s} {'x thesis':>9s}")
    for r in rows:
        th, tg = r["thesis_ms"], r["target_ms"]
        extra = f"  (peer / tifusion = {r['ratio_vs_tifusion']:.1f}x)" if "ratio_vs_tifusion" in r else ""
        th_s = f"{th:.2f}" if th else "-"
        tg_s = f"{tg:.2f}" if tg else "-"
        sp_s = f"{th / r['ms']:.1f}" if th else "-"
        print(f"{r['op']:44s} {r['model']:36s} {r['ms']:9.4f} {r['latency_ms']:9.4f} "
              f"{th_s:>8s} {tg_s:>8s} {sp_s:>9s}{extra}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
