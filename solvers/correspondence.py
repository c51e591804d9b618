"""Projective data association (Rusinkiewicz & Levoy 2001), shared by the rigid ICP and the warp solver.

A moved surfel (p, n) in the camera frame is projected with the frame's intrinsics to its
nearest pixel (pixel centres at integer coordinates); that pixel is its partner when it holds a
vertex with a normal (``valid == PIXEL_SURFEL``), is foreground (unless switched off), lies
within ``sqrt(max_dist2)`` metres of p, and its normal agrees (``n · normal ≥ min_dot``).
"""

import taichi as ti

from tifusion.fields.frame import PIXEL_SURFEL

# Metres: a point nearer the camera plane than this does not project (guards the division).
MIN_DEPTH = 1e-4


@ti.func
def ti_projective_partner(frame: ti.template(), p, n, max_dist2, min_dot, only_fg):
    """Flat index i·W + j of the projective partner pixel of (p, n) in ``frame``, or −1."""
    W = ti.static(frame.width)
    H = ti.static(frame.height)
    pix = -1
    if p[2] > MIN_DEPTH:
        k = frame.intrinsics[None]
        u = k[0] * p[0] / p[2] + k[2]
        v = k[1] * p[1] / p[2] + k[3]
        if u > -0.5 and u < W - 0.5 and v > -0.5 and v < H - 0.5:
            j = ti.min(ti.cast(ti.floor(u + 0.5), ti.i32), W - 1)
            i = ti.min(ti.cast(ti.floor(v + 0.5), ti.i32), H - 1)
            if ti.cast(frame.valid[i, j], ti.i32) == PIXEL_SURFEL and (
                    only_fg == 0 or frame.foreground[i, j] != 0):
                d = p - frame.vertex[i, j]
                if d.norm_sqr() <= max_dist2 and n.dot(frame.normal[i, j]) >= min_dot:
                    pix = i * W + j
    return pix
