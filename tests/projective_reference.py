"""Float64 numpy reference of projective data association, shared by the ICP and warp-solver tests.

Written from the rule in ALGORITHM.md §3.2 (project with the intrinsics, nearest pixel, distance
and normal tests), independent of ``solvers/correspondence.py``.
"""

import numpy as np

from tifusion.fields.frame import PIXEL_SURFEL

# Decisions closer than these to a threshold are rounding-sensitive: tests exclude them.
MARGIN_PX = 1e-3
MARGIN_M = 1e-6
MARGIN_DOT = 1e-5


def np_projective_match(p, n, conf, maps, K, o, min_depth):
    """(partner flat pixel i·W + j or −1 per point, ambiguous mask) for camera-frame points p, n.

    ``maps``: dict of (H, W) ``valid``, ``foreground``, ``vertex``, ``normal``; ``K`` = (fx, fy,
    cx, cy); ``o``: options with ``min_confidence``, ``only_foreground``, ``max_distance``,
    ``min_normal_dot``.
    """
    H, W = maps["valid"].shape
    z = p[:, 2]
    ok = (conf >= o.min_confidence) & (z > min_depth)
    zs = np.where(ok, z, 1.0)
    u = K[0] * p[:, 0] / zs + K[2]
    v = K[1] * p[:, 1] / zs + K[3]
    ok &= (u > -0.5) & (u < W - 0.5) & (v > -0.5) & (v < H - 0.5)
    j = np.clip(np.floor(u + 0.5), 0, W - 1).astype(int)
    i = np.clip(np.floor(v + 0.5), 0, H - 1).astype(int)
    ok &= maps["valid"][i, j] == PIXEL_SURFEL
    if o.only_foreground:
        ok &= maps["foreground"][i, j] != 0
    d = np.linalg.norm(p - maps["vertex"][i, j].astype(np.float64), axis=1)
    dot = np.sum(n * maps["normal"][i, j].astype(np.float64), axis=1)
    ambiguous = ((np.abs(u + 0.5 - np.round(u + 0.5)) < MARGIN_PX) | (np.abs(v + 0.5 - np.round(v + 0.5)) < MARGIN_PX)
                 | (np.abs(d - o.max_distance) < MARGIN_M) | (np.abs(dot - o.min_normal_dot) < MARGIN_DOT))
    ok &= (d <= o.max_distance) & (dot >= o.min_normal_dot)
    return np.where(ok, i * W + j, -1), ambiguous
