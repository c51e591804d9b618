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


def vertex_face_table(faces, n_vertices: int) -> np.ndarray:
    """(N, D) int64: the faces around each vertex, padded with -1 (D = the largest vertex degree)."""
    f = np.asarray(faces, dtype=np.int64).reshape(-1)
    counts = np.bincount(f, minlength=n_vertices)
    order = np.argsort(f, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(len(f)) - np.repeat(starts, counts)
    table = np.full((n_vertices, max(1, int(counts.max(initial=0)))), -1, dtype=np.int64)
    table[f[order], slot] = order // 3
    return table


def point_mesh_distance(points, verts, faces, k=24, chunk_pairs=1 << 18):
    """Distance (metres) of each point (M, 3) to a triangle mesh (verts (N, 3), faces (F, 3)).

    Exact over the faces around each point's k nearest vertices, which holds the nearest face
    for any point near a reasonably regular mesh (the use here: live surfels against the GT
    surface); far points may be over-estimated. Vectorised over blocks of about
    ``chunk_pairs`` (point, candidate face) pairs, so memory stays bounded for any M.
    """
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    best = np.full(len(points), np.inf)
    if len(points) == 0 or len(faces) == 0:
        return best
    k = max(1, min(int(k), len(verts)))
    _, nearest = cKDTree(verts).query(points, k=k)
    nearest = np.asarray(nearest).reshape(len(points), k)
    table = vertex_face_table(faces, len(verts))
    width = k * table.shape[1]
    step = max(1, int(chunk_pairs) // width)
    for a in range(0, len(points), step):
        # candidate faces of each point, sorted so that repeats (a face around several of the
        # k vertices) sit side by side and are computed once
        cand = np.sort(table[nearest[a:a + step]].reshape(-1, width), axis=1)   # (c, k * D), -1 = none
        keep = cand >= 0
        keep[:, 1:] &= cand[:, 1:] != cand[:, :-1]
        rows, cols = np.nonzero(keep)                                             # row-major: grouped by row
        fi = cand[rows, cols]
        tri = verts[faces[fi]]                                                    # (pairs, 3, 3)
        d = point_triangle_distance(points[a + rows], tri[:, 0], tri[:, 1], tri[:, 2])
        counts = keep.sum(axis=1)
        has = counts > 0
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])[has]
        if len(d):
            best[a + np.flatnonzero(has)] = np.minimum.reduceat(d, starts)
    return best
