"""Geometric error metrics against ground truth (numpy, float64; evaluation, not the hot path)."""

import numpy as np
from scipy.spatial import cKDTree


def point_triangle_distance(p, a, b, c):
    """Exact distance from points p (M, 3) to triangles (a, b, c) (M, 3) each, float64."""
    ab, ac, ap = b - a, c - a, p - a
    n = np.cross(ab, ac)
    nn = np.maximum((n * n).sum(1), 1e-30)
    # projection onto the plane, barycentric coordinates
    w = p - (ap * n).sum(1, keepdims=True) * n / nn[:, None]
    v0, v1, v2 = ab, ac, w - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = np.maximum(d00 * d11 - d01 * d01, 1e-30)
    bv = (d11 * d20 - d01 * d21) / den
    bw = (d00 * d21 - d01 * d20) / den
    inside = (bv >= 0) & (bw >= 0) & (bv + bw <= 1)
    d_in = np.linalg.norm(p - w, axis=1)

    def seg(p, x, y):
        d = y - x
        t = np.clip(((p - x) * d).sum(1) / np.maximum((d * d).sum(1), 1e-30), 0, 1)
        return np.linalg.norm(p - (x + t[:, None] * d), axis=1)

    d_edge = np.minimum(np.minimum(seg(p, a, b), seg(p, b, c)), seg(p, c, a))
    return np.where(inside, d_in, d_edge)


def point_mesh_distance(points, verts, faces, k=24):
    """Distance (metres) of each point (M, 3) to a triangle mesh (verts (N, 3), faces (F, 3)).

    Exact over the faces around each point's k nearest vertices, which holds the nearest face
    for any point near a reasonably regular mesh (the use here: live surfels against the GT
    surface); far points may be over-estimated.
    """
    verts = verts.astype(np.float64)
    _, nearest = cKDTree(verts).query(points, k=k)
    vf = [[] for _ in range(len(verts))]
    for fi, f in enumerate(faces):
        for vi in f:
            vf[vi].append(fi)
    best = np.full(len(points), np.inf)
    for i, p in enumerate(points):
        cand = np.unique(np.concatenate([vf[j] for j in nearest[i]]))
        tri = verts[faces[cand]]
        d = point_triangle_distance(np.repeat(p[None], len(cand), 0), tri[:, 0], tri[:, 1], tri[:, 2])
        best[i] = d.min()
    return best
