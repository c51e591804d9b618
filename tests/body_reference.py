"""Independent float64 references for the body tests: a random SMPL-format model and numpy LBS.

Written from the SMPL paper's equations, sharing no code with the kernels (rotations come
from scipy's Rotation, not from tifusion's own twins).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial.transform import Rotation

from tifusion.body.data import BodyModelData


def random_model(seed: int = 0, n: int = 240, parents=(-1, 0, 1, 2, 1, 4, 0, 6, 7), b: int = 6,
                 influences: int = 3, posedirs: bool = True) -> BodyModelData:
    """A random SMPL-format model with K = len(parents) joints (not 24) and pose blendshapes."""
    rng = np.random.default_rng(seed)
    parents = np.asarray(parents, dtype=np.int64)
    k = parents.shape[0]
    # joints spread like a small skeleton; vertices scattered around them
    joints = np.zeros((k, 3))
    for j in range(1, k):
        joints[j] = joints[parents[j]] + rng.normal(0, 0.15, 3)
    owner = rng.integers(0, k, n)
    v = joints[owner] + rng.normal(0, 0.05, (n, 3))
    shapedirs = rng.normal(0, 0.01, (n, 3, b))
    pd = rng.normal(0, 0.01, (n, 3, 9 * (k - 1))) if posedirs else None
    # sparse skinning weights: the owner joint plus up to influences-1 others
    rows, cols, vals = [], [], []
    for i in range(n):
        js = {int(owner[i])}
        while len(js) < influences:
            js.add(int(rng.integers(0, k)))
        w = rng.uniform(0.1, 1.0, len(js))
        w /= w.sum()
        rows += [i] * len(js)
        cols += sorted(js)
        vals += list(w)
    weights = sp.csr_matrix((vals, (rows, cols)), shape=(n, k))
    # sparse regressor: each joint averages ~8 of its vertices
    jr_rows, jr_cols, jr_vals = [], [], []
    for j in range(k):
        mine = np.flatnonzero(owner == j)
        if mine.size == 0:
            mine = rng.integers(0, n, 4)
        pick = rng.choice(mine, min(8, mine.size), replace=False)
        w = rng.uniform(0.5, 1.0, pick.size)
        w /= w.sum()
        jr_rows += [j] * pick.size
        jr_cols += list(pick)
        jr_vals += list(w)
    jreg = sp.csr_matrix((jr_vals, (jr_rows, jr_cols)), shape=(k, n))
    faces = rng.integers(0, n, (3 * n, 3))
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    return BodyModelData(v_template=v, shapedirs=shapedirs, posedirs=pd, J_regressor=jreg,
                         weights=weights, parents=parents, faces=faces,
                         joint_names=[f"j{j}" for j in range(k)], source="random").validate()


def np_lbs(data: BodyModelData, betas, pose, trans):
    """float64 SMPL forward pass: returns dict(vertices, joints, transforms, v_shaped, normals)."""
    k = data.num_joints
    betas = np.zeros(data.num_betas) if betas is None else np.asarray(betas, np.float64)
    bfull = np.zeros(data.num_betas)
    bfull[: betas.shape[0]] = betas
    pose = np.asarray(pose, np.float64).reshape(k, 3)
    trans = np.asarray(trans, np.float64).reshape(3)
    v_shaped = data.v_template + np.einsum("ncb,b->nc", data.shapedirs, bfull)
    J = data.J_regressor @ v_shaped
    R = Rotation.from_rotvec(pose).as_matrix()
    v_posed = v_shaped.copy()
    if data.posedirs is not None:
        feat = (R[1:] - np.eye(3)).reshape(-1)
        v_posed = v_posed + np.einsum("ncp,p->nc", data.posedirs, feat)
    A = np.zeros((k, 4, 4))
    for j in range(k):
        L = np.eye(4)
        L[:3, :3] = R[j]
        p = data.parents[j]
        L[:3, 3] = J[j] - (J[p] if p >= 0 else 0.0)
        A[j] = L if p < 0 else A[p] @ L
    G = A.copy()
    G[:, :3, 3] = A[:, :3, 3] - np.einsum("kab,kb->ka", A[:, :3, :3], J)
    G[:, :3, 3] += trans
    W = data.weights.toarray()
    Tv = np.einsum("nk,kab->nab", W, G)
    verts = np.einsum("nab,nb->na", Tv[:, :3, :3], v_posed) + Tv[:, :3, 3]
    f = data.faces
    fn = np.cross(verts[f[:, 1]] - verts[f[:, 0]], verts[f[:, 2]] - verts[f[:, 0]])
    vn = np.zeros_like(verts)
    for c in range(3):
        np.add.at(vn, f[:, c], fn)
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)
    return {"vertices": verts, "joints": A[:, :3, 3] + trans, "transforms": G,
            "v_shaped": v_shaped, "v_rest_posed": v_posed, "joints_rest": J, "normals": vn}


def fd_jacobian(data, betas, pose, trans, which: str, h: float = 1e-6):
    """Central finite differences of (vertices, joints) w.r.t. 'pose', 'betas' or 'trans'."""
    x0 = {"pose": np.asarray(pose, np.float64).reshape(-1).copy(),
          "betas": np.asarray(betas, np.float64).reshape(-1).copy(),
          "trans": np.asarray(trans, np.float64).reshape(-1).copy()}
    m = x0[which].shape[0]
    jv = np.zeros((data.num_vertices, 3, m))
    jj = np.zeros((data.num_joints, 3, m))
    for c in range(m):
        outs = []
        for s in (+1, -1):
            x = {key: val.copy() for key, val in x0.items()}
            x[which][c] += s * h
            outs.append(np_lbs(data, x["betas"], x["pose"], x["trans"]))
        jv[:, :, c] = (outs[0]["vertices"] - outs[1]["vertices"]) / (2 * h)
        jj[:, :, c] = (outs[0]["joints"] - outs[1]["joints"]) / (2 * h)
    return jv, jj
