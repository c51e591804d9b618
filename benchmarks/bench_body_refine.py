"""Body refinement (E_shape) benchmark: ms per refine call and per LM iteration, with stages.

    python benchmarks/bench_body_refine.py --arch cuda [--surfels 50000] [--json OUT.json]
    python benchmarks/bench_body_refine.py --arch cpu --repeats 3

Scene: the built-in body (13 380 vertices, 31 joints, 10 betas: U = 106 unknowns) posed and
shaped, ``--body-surfels`` surfels sampled on its surface (1 mm noise) plus far-body background
surfels on a wall 1 m behind it up to ``--surfels`` in all (the thesis timed 53 238 surfels).
The refine starts from β off by 0.5 and five joints off by 6–10°.

Figures are medians over ``--repeats`` calls, each followed by a device sync: ``refine`` is a
whole call (grid build, the iterations, the final pose, the one packed read); ``per iteration``
is (refine at 6 iterations − refine at 0) / 6; the stage rows time one launch group each, synced
(their sum exceeds the per-iteration figure by the syncs). The thesis' figures: one body GN
iteration 4.30 ms, six 26.0 ms.
"""

import argparse
import json
import pathlib
import platform
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))  # benchmarks/timing.py
from timing import time_calls  # noqa: E402

THESIS_MS = {"refine (6 iterations)": 26.0, "per iteration": 4.30}


def scene(model, n_body, n_total, seed=0):
    """(positions (M, 3), normals (M, 3), on_body (M,), x_start (β, θ, t)) of the benchmark scene."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    k, names = model.num_joints, model.joint_names
    betas = rng.normal(0.0, 0.8, model.num_betas)
    pose = np.zeros((k, 3))
    pose[0] = [0.05, 0.3, 0.02]
    for name, aa in (("LeftArm", [0, 0, -0.5]), ("RightArm", [0, 0, 0.6]), ("LeftForeArm", [0, -0.4, 0]),
                     ("RightUpLeg", [-0.3, 0, 0])):
        if name in names:
            pose[names.index(name)] = aa
    trans = np.array([0.1, -0.2, 2.5])
    out = model.forward(betas, pose.reshape(-1), trans)
    v, f, vn = out.vertices.astype(np.float64), model.faces, out.normals.astype(np.float64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    fi = rng.choice(len(f), n_body, p=area / area.sum())
    u = rng.random((n_body, 2))
    flip = u.sum(1) > 1
    u[flip] = 1 - u[flip]
    w0 = 1 - u.sum(1)
    p = w0[:, None] * a[fi] + u[:, :1] * b[fi] + u[:, 1:] * c[fi]
    n = w0[:, None] * vn[f[fi, 0]] + u[:, :1] * vn[f[fi, 1]] + u[:, 1:] * vn[f[fi, 2]]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    p += rng.normal(0.0, 0.001, (n_body, 1)) * n
    n_wall = max(n_total - n_body, 0)
    wall = np.c_[rng.uniform(-1.5, 1.5, n_wall), rng.uniform(-1.2, 1.2, n_wall), np.full(n_wall, 3.5)]
    wall_n = np.tile([0.0, 0.0, -1.0], (n_wall, 1))
    b0 = betas + 0.5 * rng.choice([-1.0, 1.0], model.num_betas)
    p0 = pose.copy()
    for name, deg in (("LeftArm", 10), ("RightForeArm", 8), ("LeftUpLeg", 7), ("Spine1", 6), ("Neck", 8)):
        if name in names:
            j = names.index(name)
            ax = rng.normal(size=3)
            ax /= np.linalg.norm(ax)
            p0[j] = (Rotation.from_rotvec(np.radians(deg) * ax) * Rotation.from_rotvec(p0[j])).as_rotvec()
    on_body = np.r_[np.ones(n_body, np.int32), np.zeros(n_wall, np.int32)]
    return np.r_[p, wall], np.r_[n, wall_n], on_body, (b0, p0.reshape(-1), trans)


def median_ms(fn, sync, repeats, warmup=2):
    for _ in range(warmup):
        fn()
        sync()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync()
        out.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", default="cuda", choices=["cuda", "cpu", "auto"])
    ap.add_argument("--surfels", type=int, default=53_238, help="live surfels in all")
    ap.add_argument("--body-surfels", type=int, default=20_000, help="of which on the body")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--json", type=pathlib.Path, default=None)
    args = ap.parse_args(argv)

    import taichi as ti

    import tifusion
    from tifusion import SMPLModel
    from tifusion.fields.surfels import Surfels
    from tifusion.solvers.body_refine import BodyRefineOptions, BodyRefiner
    from tifusion.solvers.lbs import lbs_forward, lbs_jacobian

    arch = tifusion.init(arch=args.arch)
    model = SMPLModel.builtin()
    n_total = max(args.surfels, args.body_surfels)
    pos, nrm, on_body, (b0, p0, t0) = scene(model, args.body_surfels, n_total)
    surfels = Surfels(capacity=n_total)
    surfels.from_numpy({"ref_pos_conf": np.c_[pos, np.ones(len(pos))].astype(np.float32),
                        "ref_normal_radius": np.c_[nrm, np.full(len(pos), 0.004)].astype(np.float32),
                        "on_body": on_body})
    opt = BodyRefineOptions()
    ref = BodyRefiner(model, surfels, opt)
    n = len(pos)
    sync = ti.sync

    res = ref.refine(b0, p0, t0, surfel_count=n)
    rows = {}
    rows["refine (6 iterations)"] = median_ms(lambda: ref.refine(b0, p0, t0, surfel_count=n), sync, args.repeats)
    rows["refine (0 iterations)"] = median_ms(lambda: ref.refine(b0, p0, t0, surfel_count=n, iterations=0),
                                              sync, args.repeats)
    rows["per iteration"] = (rows["refine (6 iterations)"] - rows["refine (0 iterations)"]) / 6.0
    # stages, at the start point (prepare once; each stage synced)
    ref.prepare(b0, p0, t0, surfel_count=n)
    body = model.fields
    stages = {
        "stage: surfel grid build": lambda: ref.knn.build(ref.surfel_pos, n),
        "stage: LBS forward": lambda: lbs_forward(body),
        "stage: LBS Jacobian": lambda: lbs_jacobian(body),
        "stage: KNN of body vertices": lambda: ref.knn.query(body.vertices, ref.N, *ref.nn.fields()),
        "stage: rows + Jacobian rows": lambda: ref._kernel_rows(body, surfels, 1, 0),
        "stage: rows (trial, no Jacobian)": lambda: ref._kernel_rows(body, surfels, 0, 1),
        "stage: normal equations (partials)": ref._kernel_partials,
        "stage: normal equations (reduce)": ref._kernel_reduce,
        "stage: Cholesky solve (1 thread)": lambda: ref._kernel_solve(1),
    }
    ref._kernel_set_params(body, ref.x_cur)
    lbs_forward(body)
    lbs_jacobian(body)
    ref.knn.query(body.vertices, ref.N, *ref.nn.fields())
    for name, fn in stages.items():
        thr, _ = time_calls(fn, sync, inner=5, repeats=max(args.repeats // 2, 3), warmup=2, latency_repeats=1)
        rows[name] = thr

    print(f"body refine on {arch} ({platform.node()}): {model.num_vertices} body vertices, U = {ref.U} unknowns, "
          f"{n} surfels ({args.body_surfels} on the body), {opt.line_search_steps} line-search steps")
    print(f"energy {res.energies[0]:.1f} -> {res.energy:.1f}, {res.accepted}/{res.iterations} steps taken, "
          f"pairs {res.pairs_initial} -> {res.pairs}")
    print(f"{'what':40s} {'ms':>9s} {'thesis ms':>10s}")
    for name, ms in rows.items():
        th = THESIS_MS.get(name)
        print(f"{name:40s} {ms:9.3f} {'' if th is None else f'{th:10.2f}'}")
    if args.json:
        args.json.write_text(json.dumps({"arch": arch, "host": platform.node(), "surfels": n,
                                         "body_surfels": args.body_surfels, "unknowns": ref.U,
                                         "ms": rows}, indent=2))
    return rows


if __name__ == "__main__":
    main()
