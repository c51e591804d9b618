"""Person segmentation of a preprocessed depth frame without a mask: planes out, nearest region in.

Rule (ALGORITHM.md §2 / issue 5: "the foreground region nearest the camera, separated from
floor and wall planes"), all in kernels on the frame's vertex map:

1. Planes (up to ``max_planes``, one pass each). RANSAC: ``ransac_hypotheses`` threads each draw
   three valid, not yet removed pixels with a seeded integer hash (deterministic on every
   backend), fit the plane through them and count the inliers among the pixels of a stride-
   ``sample_stride_px`` grid: distance ≤ ``plane_threshold`` and, where the pixel has a normal,
   |n · n_plane| ≥ ``plane_normal_dot``. One serial task picks the plane with the most inliers
   and accepts it as background only when (a) its inliers are at least ``min_plane_fraction``
   of the sampled valid pixels and (b) at least ``min_border_fraction`` of the sampled valid
   pixels in the outer band (``border_band_px`` inside the frame's valid area, i.e. the image
   edge after the preprocessing crop) are its inliers. (b) is what separates a floor or wall,
   which runs out of the picture, from the front of a person standing flat-on (a T-pose's chest
   and arms are planar to a few cm too, but a person in view rarely fills the image border).
   Every pixel of an accepted plane within the threshold (all pixels, not the sample) is removed.
2. Regions: the remaining valid pixels nearer than ``max_depth`` are split into 4-connected
   components (neighbours connected when their depths differ by at most ``depth_jump``) by
   ``component_rounds`` rounds of min-label propagation with pointer jumping.
3. The person is the component of at least ``min_region_px`` pixels with the smallest mean
   depth (the region nearest the camera); ties go to the smaller label.

``PersonSegmenter.segment(frame)`` writes ``person`` ((H, W) u8, 1 = person) and, in
``region_count``/``region_depth``, the chosen region's size and mean depth; nothing is read back.
"""


import dataclasses
import math

import numpy as np
import taichi as ti
from tifusion.fields.oriented import data_oriented

from tifusion.fields.frame import PIXEL_EMPTY, PIXEL_SURFEL

_BIG = 2147483647
_KEY_NONE = 9223372036854775807


@dataclasses.dataclass
class SegmentationOptions:
    """Options of ``PersonSegmenter`` (kernel arguments; only the hypothesis count is a size)."""

    plane_threshold: float = 0.03
    """Metres: a pixel within this distance of a background plane belongs to it."""
    plane_normal_dot: float = 0.8
    """|cos| between a pixel's normal and the plane's above which it may be an inlier."""
    max_planes: int = 2
    """Background planes removed at most (floor and back wall)."""
    ransac_hypotheses: int = 256
    """Planes tried per pass (threads)."""
    sample_stride_px: int = 2
    """Pixels between inlier-count samples, per axis."""
    min_plane_fraction: float = 0.08
    """A plane must hold this fraction of the sampled valid pixels to be background."""
    border_band_px: int = 6
    """Width of the outer band of the valid area used by the border test, pixels."""
    min_border_fraction: float = 0.2
    """A plane must hold this fraction of the band's sampled valid pixels to be background."""
    max_depth: float = 4.0
    """Metres: farther pixels are never the person."""
    depth_jump: float = 0.05
    """Metres: neighbours whose depths differ by more are not connected."""
    component_rounds: int = 48
    """Rounds of label propagation + pointer jumping."""
    min_region_px: int = 100
    """Smallest region that may be the person, pixels."""
    seed: int = 1

    def validate(self) -> "SegmentationOptions":
        for name in ("plane_threshold", "max_depth", "depth_jump"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"SegmentationOptions.{name} must be finite and > 0, not {v!r}")
        for name in ("plane_normal_dot", "min_plane_fraction", "min_border_fraction"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"SegmentationOptions.{name} must be in [0, 1], not {v!r}")
        for name, lo in (("max_planes", 0), ("ransac_hypotheses", 1), ("sample_stride_px", 1),
                         ("border_band_px", 1), ("component_rounds", 1), ("min_region_px", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < lo:
                raise ValueError(f"SegmentationOptions.{name} must be an integer >= {lo}, not {v!r}")
        return self


@ti.func
def _func_hash(x):
    """A 32-bit integer hash (lowbias32), as u32."""
    h = ti.cast(x, ti.u32)
    h ^= h >> 16
    h *= ti.u32(0x7FEB352D)
    h ^= h >> 15
    h *= ti.u32(0x846CA68B)
    h ^= h >> 16
    return h


@data_oriented
class PersonSegmenter:
    """Scratch and kernels of the mask-free person segmentation for H × W frames (see module doc)."""

    def __init__(self, height: int, width: int, options: SegmentationOptions | None = None):
        self.options = (options or SegmentationOptions()).validate()
        self.height, self.width = int(height), int(width)
        shape = (self.height, self.width)
        m = int(self.options.ransac_hypotheses)
        self.num_hypotheses = m
        #: (H, W) u8: 1 = the person (the output).
        self.person = ti.field(ti.u8, shape=shape)
        #: (H, W) u8: 1 = removed as a background plane.
        self.plane = ti.field(ti.u8, shape=shape)
        #: (H·W,) i32 component label (a flat pixel index, −1 none); per-root count and depth sum.
        self.label = ti.field(ti.i32, shape=self.height * self.width)
        self.count = ti.field(ti.i32, shape=self.height * self.width)
        self.depth_sum = ti.field(ti.f32, shape=self.height * self.width)
        #: (M,) vec4 f32 plane (n, d) with n·x + d = 0, metres; (M,) i32 inlier / border counts.
        self.hyp_plane = ti.Vector.field(4, ti.f32, shape=m)
        self.hyp_in = ti.field(ti.i32, shape=m)
        self.hyp_border = ti.field(ti.i32, shape=m)
        #: 0-D: sampled valid pixels and border pixels; the accepted plane (n, d), its flag.
        self.n_sampled = ti.field(ti.i32, shape=())
        self.n_border = ti.field(ti.i32, shape=())
        #: i32 0-D: pixels between the image edge and the valid area (the preprocessing crop).
        self.crop = ti.field(ti.i32, shape=())
        self.best_plane = ti.Vector.field(4, ti.f32, shape=())
        self.plane_ok = ti.field(ti.i32, shape=())
        #: i32 0-D: planes removed in the last call.
        self.planes_removed = ti.field(ti.i32, shape=())
        #: i64 0-D packed (mean depth in 0.1 mm, label) of the chosen region; its size and depth.
        self.best_key = ti.field(ti.i64, shape=())
        self.region_count = ti.field(ti.i32, shape=())
        self.region_depth = ti.field(ti.f32, shape=())
        self._lanes = 64
        self._lane_a = ti.field(ti.i32, shape=self._lanes)
        self._lane_b = ti.field(ti.i32, shape=self._lanes)

    # ------------------------------------------------------------------ host side
    def segment(self, frame) -> None:
        """Write ``person`` for a preprocessed ``frame`` (fields.frame.Frame); no host read."""
        if (frame.height, frame.width) != (self.height, self.width):
            raise ValueError(f"PersonSegmenter: frame is {frame.width}x{frame.height}, segmenter "
                             f"{self.width}x{self.height}")
        o = self.options.validate()
        self._kernel_reset()
        for p in range(int(o.max_planes)):
            self._kernel_plane_pass(frame, int(o.seed) * 7919 + 104729 * p, o.plane_threshold,
                                    o.plane_normal_dot, int(o.sample_stride_px), int(o.border_band_px),
                                    o.min_plane_fraction, o.min_border_fraction)
        self._kernel_regions_init(frame, o.max_depth)
        for _ in range(int(o.component_rounds)):
            self._kernel_regions_round(frame, o.depth_jump)
        self._kernel_regions_select(frame, int(o.min_region_px))

    def to_numpy(self) -> dict:
        return {"person": self.person.to_numpy(), "plane": self.plane.to_numpy(),
                "planes_removed": int(self.planes_removed[None]),
                "region_count": int(self.region_count[None]),
                "region_depth": float(self.region_depth[None])}

    # ------------------------------------------------------------------ kernels
    @ti.kernel
    def _kernel_reset(self):
        for i, j in self.plane:
            self.plane[i, j] = ti.u8(0)
        self.planes_removed[None] = 0

    @ti.func
    def _func_candidate(self, frame: ti.template(), i, j):
        return frame.valid[i, j] != PIXEL_EMPTY and self.plane[i, j] == 0

    @ti.kernel
    def _kernel_plane_pass(self, frame: ti.template(), seed: ti.i32, thr: ti.f32, ndot: ti.f32,
                           stride: ti.i32, band: ti.i32, min_frac: ti.f32, min_border: ti.f32):
        H, W = self.height, self.width
        # the preprocessing crop leaves a zero band at the image edges: the border band starts at
        # the smallest distance of any valid pixel to an edge (per-lane partials, then one task)
        for lane in range(self._lanes):
            a = _BIG
            for s in range((H * W - lane + self._lanes - 1) // self._lanes):
                r = lane + s * self._lanes
                i = r // W
                j = r % W
                if frame.valid[i, j] != PIXEL_EMPTY:
                    a = ti.min(a, ti.min(ti.min(i, H - 1 - i), ti.min(j, W - 1 - j)))
            self._lane_a[lane] = a
        for _ in range(1):
            crop = _BIG
            for lane in range(self._lanes):
                crop = ti.min(crop, self._lane_a[lane])
            self.crop[None] = crop
        # sampled valid pixels and border pixels (per-lane partials)
        for lane in range(self._lanes):
            crop = self.crop[None]
            ns = 0
            nb = 0
            rows = (H + stride - 1) // stride
            cols = (W + stride - 1) // stride
            for q in range((rows * cols - lane + self._lanes - 1) // self._lanes):
                s = lane + q * self._lanes
                i = (s // cols) * stride
                j = (s % cols) * stride
                if self._func_candidate(frame, i, j):
                    ns += 1
                    e = ti.min(ti.min(i, H - 1 - i), ti.min(j, W - 1 - j))
                    if e < crop + band:
                        nb += 1
            self._lane_a[lane] = ns
            self._lane_b[lane] = nb
        for hyp in range(self.num_hypotheses):
            crop = self.crop[None]
            # three random candidate pixels
            pts = ti.Matrix.zero(ti.f32, 3, 3)
            found = 0
            for t in range(96):
                if found < 3:
                    h = _func_hash(seed + hyp * 977 + t * 131071)
                    pix = ti.cast(h % ti.u32(H * W), ti.i32)
                    i = pix // W
                    j = pix % W
                    if self._func_candidate(frame, i, j):
                        p = frame.vertex[i, j]
                        for c in ti.static(range(3)):
                            pts[found, c] = p[c]
                        found += 1
            plane = ti.Vector([0.0, 0.0, 0.0, 0.0])
            n_in = 0
            n_bd = 0
            if found == 3:
                a = ti.Vector([pts[0, 0], pts[0, 1], pts[0, 2]])
                b = ti.Vector([pts[1, 0], pts[1, 1], pts[1, 2]])
                c = ti.Vector([pts[2, 0], pts[2, 1], pts[2, 2]])
                n = (b - a).cross(c - a)
                ln = n.norm()
                if ln > 1e-6:
                    n = n / ln
                    d = -n.dot(a)
                    plane = ti.Vector([n[0], n[1], n[2], d])
                    rows = (H + stride - 1) // stride
                    cols = (W + stride - 1) // stride
                    for s in range(rows * cols):
                        i = (s // cols) * stride
                        j = (s % cols) * stride
                        if self._func_candidate(frame, i, j):
                            p = frame.vertex[i, j]
                            if ti.abs(n.dot(p) + d) <= thr:
                                m = frame.normal[i, j]
                                if frame.valid[i, j] != PIXEL_SURFEL or ti.abs(m.dot(n)) >= ndot:
                                    n_in += 1
                                    e = ti.min(ti.min(i, H - 1 - i), ti.min(j, W - 1 - j))
                                    if e < crop + band:
                                        n_bd += 1
            self.hyp_plane[hyp] = plane
            self.hyp_in[hyp] = n_in
            self.hyp_border[hyp] = n_bd
        for _ in range(1):
            ns = 0
            nb = 0
            for lane in range(self._lanes):
                ns += self._lane_a[lane]
                nb += self._lane_b[lane]
            best = -1
            best_in = 0
            for hyp in range(self.num_hypotheses):
                if self.hyp_in[hyp] > best_in:
                    best_in = self.hyp_in[hyp]
                    best = hyp
            ok = 0
            if best >= 0 and ns > 0:
                if best_in >= min_frac * ns and self.hyp_border[best] >= min_border * ti.max(nb, 1):
                    ok = 1
            self.plane_ok[None] = ok
            if ok == 1:
                self.best_plane[None] = self.hyp_plane[best]
                self.planes_removed[None] += 1
            self.n_sampled[None] = ns
            self.n_border[None] = nb
        for i, j in self.plane:
            if self.plane_ok[None] == 1 and frame.valid[i, j] != PIXEL_EMPTY:
                q = self.best_plane[None]
                n = ti.Vector([q[0], q[1], q[2]])
                p = frame.vertex[i, j]
                if ti.abs(n.dot(p) + q[3]) <= thr:
                    m = frame.normal[i, j]
                    if frame.valid[i, j] != PIXEL_SURFEL or ti.abs(m.dot(n)) >= ndot:
                        self.plane[i, j] = ti.u8(1)

    @ti.kernel
    def _kernel_regions_init(self, frame: ti.template(), max_depth: ti.f32):
        for i, j in self.person:
            r = i * self.width + j
            lab = -1
            if self._func_candidate(frame, i, j) and frame.vertex[i, j][2] <= max_depth:
                lab = r
            self.label[r] = lab
            self.count[r] = 0
            self.depth_sum[r] = 0.0

    @ti.kernel
    def _kernel_regions_round(self, frame: ti.template(), jump: ti.f32):
        H, W = self.height, self.width
        # hook: every pixel lowers its root's label to the smallest label among linked neighbours
        for i, j in self.person:
            r = i * W + j
            lab = self.label[r]
            if lab >= 0:
                z = frame.vertex[i, j][2]
                best = lab
                for di, dj in ti.static(((0, 1), (1, 0), (0, -1), (-1, 0))):
                    ii = i + di
                    jj = j + dj
                    if 0 <= ii < H and 0 <= jj < W:
                        ln = self.label[ii * W + jj]
                        if ln >= 0 and ti.abs(frame.vertex[ii, jj][2] - z) <= jump:
                            best = ti.min(best, ln)
                if best < lab:
                    ti.atomic_min(self.label[lab], best)
                    ti.atomic_min(self.label[r], best)
        # pointer jumping
        for r in self.label:
            lab = self.label[r]
            if lab >= 0:
                for _ in range(8):
                    lab = self.label[lab]
                self.label[r] = lab

    @ti.kernel
    def _kernel_regions_select(self, frame: ti.template(), min_px: ti.i32):
        W = self.width
        for r in self.label:
            lab = self.label[r]
            if lab >= 0:
                root = lab
                for _ in range(16):
                    root = self.label[root]
                self.label[r] = root
                ti.atomic_add(self.count[root], 1)
                ti.atomic_add(self.depth_sum[root], frame.vertex[r // W, r % W][2])
        self.best_key[None] = ti.i64(_KEY_NONE)
        for r in self.label:
            if self.label[r] == r and self.count[r] >= min_px:
                mean = self.depth_sum[r] / self.count[r]
                key = (ti.cast(mean * 1e4, ti.i64) << 32) | ti.cast(r, ti.i64)
                ti.atomic_min(self.best_key[None], key)
        for _ in range(1):
            key = self.best_key[None]
            cnt = 0
            dep = 0.0
            if key != ti.i64(_KEY_NONE):
                root = ti.cast(key & ti.i64(0xFFFFFFFF), ti.i32)
                cnt = self.count[root]
                dep = self.depth_sum[root] / ti.max(cnt, 1)
            self.region_count[None] = cnt
            self.region_depth[None] = dep
        for i, j in self.person:
            key = self.best_key[None]
            v = ti.u8(0)
            if key != ti.i64(_KEY_NONE):
                root = ti.cast(key & ti.i64(0xFFFFFFFF), ti.i32)
                if self.label[i * W + j] == root:
                    v = ti.u8(1)
            self.person[i, j] = v
