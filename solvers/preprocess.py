"""Per-frame depth preprocessing (ALGORITHM.md §3.1, SurfelWarp): one kernel launch per frame.

``preprocess(frame, options)`` reads ``frame.depth_raw`` and writes the frame's maps. The
kernel's top-level loops run one after another on the device (one Python-side launch):

1. crop, clip, bilateral filter, vertex map, foreground candidates (one pixel loop):
   the input depth of a pixel is its raw depth where it lies at least ``border_px`` from every
   image edge and inside [near, far] — ``near = max(depth_near, sensor depth_min)``,
   ``far = min(depth_far, sensor depth_max)`` — else 0 (no measurement). The filter averages
   the input over a (2·bilateral_radius + 1)² square window::

       D(p) = Σ_q w(p, q) z(q) / Σ_q w(p, q),
       w(p, q) = exp(−|p − q|² / (2 σ_s²) − (z(q) − z(p))² / (2 σ_r²))   over q with z(q) > 0,

   and an invalid centre stays 0 (the centre has weight 1, so the sum never vanishes).
   Neighbours outside the image or with no depth (including the cropped band) are left out of
   both sums, which is also the border rule. σ are those of the standard Gaussian
   (``exp(−d²/(2σ²))``, OpenCV's convention); SurfelWarp's code writes ``exp(−d²/σ²)``, i.e.
   its 4.5 px and 30 mm act like σ = 3.18 px and 21.2 mm here — set those to reproduce it.
   The crop keeps the full image size (the band is zeroed), so the intrinsics stay valid;
   SurfelWarp instead shrinks the image and shifts the principal point. Clipping happens
   before the filter, so out-of-range depth (a far wall) never enters an average.
   The vertex map back-projects the filtered depth: v = ((u − cx) z / fx, (v − cy) z / fy, z).
2. normals and radii (one pixel loop): principal component analysis of the vertex map over a
   (2·normal_radius + 1)² window (SurfelWarp: 7 × 7), counting only neighbours with depth whose
   depth differs from the centre's by at most ``normal_depth_jump``: a window straddling a depth
   discontinuity fits its own side only, so no normal is ever estimated across an edge. The
   pixel gets a normal when more than ``normal_min_valid`` of the window is such neighbours
   (SurfelWarp: more than half), else it keeps its vertex with ``valid = PIXEL_VERTEX``. The
   normal is the covariance's smallest eigenvector (``ti_smallest_eigenvector_sym3``), flipped
   to face the camera. The radius is SurfelWarp's ``compute_radius`` in metres with the actual
   focal length (SurfelWarp hard-codes 570 px): r = radius_scale · √2 · z · ½(1/fx + 1/fy) /
   max(|n_z|, radius_min_normal_z): the pixel footprint's half diagonal, grown as the surface
   turns away from the optical axis, capped at twice the facing value (|n_z| ≤ 0.5).
   (SurfelWarp's covariance loop also runs ``cy < y + halfsize``, a 6 × 6 sub-window; here the
   window is the same symmetric one as the centroid's.)
3. foreground: with a mask uploaded, the foreground is the mask where depth is valid and no
   farther than ``foreground_far`` (a sensor's silhouette pixels often read the background's
   depth while a segmentation mask still calls them the person: the range test drops them;
   set ``foreground_far`` beyond the scene to trust the mask alone). Without one, the candidates are pixels of valid depth up to ``foreground_far``; with
   ``foreground_largest_component`` the largest 4-connected component of them is kept, two
   neighbouring candidates being connected when their depths differ by at most
   ``foreground_depth_jump``. "Largest" rather than "nearest the camera": the nearest component
   is as often a speck of flying pixels or a hand held out as the body. Removing a floor or wall
   that touches the person within that range is a later pass's job. The components are found
   on the device by ``foreground_iterations`` rounds of min-label hooking and pointer jumping
   (a label is a pixel index; each round every connected pair of pixels with different labels
   hooks the larger root onto the smaller, then every pixel follows its chain to its root).
   Blobs and body silhouettes settle in two or three rounds (the hooks of a round form trees
   that the jumps flatten completely; only a hook that loses an ``atomic_min`` to a smaller
   label waits for the next round); a shape that needs more rounds than given (a tight spiral)
   comes out split, and ``frame.foreground_converged`` (set by one extra check pass, never read
   back by this module) is then 0. Ties between equally large components go to the one holding
   the smallest pixel index.

Outputs (see ``tifusion.fields.frame``): ``depth``, ``vertex``, ``normal``, ``radius``,
``valid``, ``foreground`` and the counts ``n_valid``, ``n_surfel``, ``n_foreground``.
"""


import dataclasses
import math

import numpy as np
import taichi as ti

from tifusion.fields.frame import PIXEL_EMPTY, PIXEL_SURFEL, PIXEL_VERTEX, Frame
from tifusion.fields.oriented import fast_kernel

# Largest window radii accepted (pixels): beyond these the per-pixel loops stop being cheap.
MAX_BILATERAL_RADIUS = 15
MAX_NORMAL_RADIUS = 7
MAX_FOREGROUND_ITERATIONS = 64

# Smallest eigenvector of a trace-normalised 3×3 covariance (eigenvalues λ0 ≤ λ1 ≤ λ2 in
# [0, 1], sum 1). EIG_ISOTROPIC_P2 bounds p² = tr((A − I/3)²)/6 below which the spread is the
# same in every direction. EIG_MIN_GAP bounds λ1 − λ0: when the two smallest eigenvalues meet
# the points lie on a line and the plane normal is undefined; near it the closed-form λ0 is
# ill-conditioned in float32 (its error grows like 1e-8 / gap, the normal's like 1e-8 / gap²).
# 1e-3 is a 7×7 window seen at about 88° from its normal, where |n_z| is ~0.03 anyway; at 80°
# (gap 0.03) the normal is still good to 1e-5 rad.
EIG_ISOTROPIC_P2 = 1e-10
EIG_MIN_GAP = 1e-3

_SQRT2 = math.sqrt(2.0)
_INT_MAX = 2147483647


@dataclasses.dataclass
class PreprocessOptions:
    """Options of the per-frame preprocessing (kernel arguments: changing them recompiles nothing,
    except ``foreground_iterations``, a loop count unrolled at compile time)."""

    border_px: int = 20
    """Pixels cropped at every image edge (set to no depth); SurfelWarp's 20."""

    bilateral_radius: int = 5
    """Half width of the square bilateral window, pixels: 5 = 11 × 11 (SurfelWarp). 0 turns the
    filter off (the filtered depth is the cropped, clipped input)."""

    sigma_space_px: float = 4.5
    """Spatial σ of the bilateral filter, pixels (standard Gaussian, see the module docstring)."""

    sigma_range_m: float = 0.03
    """Range σ of the bilateral filter, metres (30 mm; standard Gaussian)."""


    depth_near: float = 0.4
    """Metres. Depth below this is no measurement (also below the sequence's depth_min)."""

    depth_far: float = 4.0
    """Metres. Depth above this is no measurement (also above the sequence's depth_max)."""

    normal_radius: int = 3
    """Half width of the normal-estimation window, pixels: 3 = 7 × 7 (SurfelWarp)."""

    normal_min_valid: float = 0.5
    """A normal needs more than this fraction of the window to be same-surface neighbours
    (SurfelWarp: more than half)."""

    normal_depth_jump: float = 0.05
    """Metres. A neighbour whose depth differs from the centre's by more is another surface and
    stays out of the normal fit."""

    radius_scale: float = 1.0
    """Unitless multiplier of the surfel radius (1 = SurfelWarp's √2 · z / f)."""

    radius_min_normal_z: float = 0.5
    """|n_z| floor of the radius' slant term r ∝ 1 / max(|n_z|, this): SurfelWarp's 0.5 caps a
    grazing surfel at twice a facing one."""

    foreground_far: float = 3.0
    """Metres. Foreground pixels have valid depth up to this distance (with a mask as well)."""

    foreground_largest_component: bool = True
    """Without a mask, keep only the largest connected component of the candidates; False keeps
    every candidate (depth range only)."""

    foreground_depth_jump: float = 0.05
    """Metres. Neighbouring candidates whose depths differ by more are not connected."""

    foreground_iterations: int = 8
    """Rounds of the component labelling (hook + pointer jump): a compile-time count."""

    def validate(self) -> "PreprocessOptions":
        """Raise ValueError on an out-of-range option; return self."""
        def whole(name, lo, hi):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or not lo <= v <= hi:
                raise ValueError(f"PreprocessOptions.{name} must be an integer in [{lo}, {hi}], not {v!r}")

        def positive(name, allow_zero=False):
            v = getattr(self, name)
            if not (math.isfinite(v) and (v >= 0.0 if allow_zero else v > 0.0)):
                raise ValueError(f"PreprocessOptions.{name} must be finite and "
                                 f"{'>= 0' if allow_zero else '> 0'}, not {v!r}")

        whole("border_px", 0, 1 << 20)
        whole("bilateral_radius", 0, MAX_BILATERAL_RADIUS)
        whole("normal_radius", 1, MAX_NORMAL_RADIUS)
        whole("foreground_iterations", 1, MAX_FOREGROUND_ITERATIONS)
        for name in ("sigma_space_px", "sigma_range_m", "depth_far", "normal_depth_jump",
                     "radius_scale", "radius_min_normal_z", "foreground_far",
                     "foreground_depth_jump"):
            positive(name)
        positive("depth_near", allow_zero=True)
        if not self.depth_near < self.depth_far:
            raise ValueError(f"PreprocessOptions.depth_near ({self.depth_near}) must be below "
                             f"depth_far ({self.depth_far})")
        if not 0.0 <= self.normal_min_valid < 1.0:
            raise ValueError("PreprocessOptions.normal_min_valid must be in [0, 1), not "
                             f"{self.normal_min_valid!r}")
        if self.radius_min_normal_z > 1.0:
            raise ValueError("PreprocessOptions.radius_min_normal_z must be in (0, 1], not "
                             f"{self.radius_min_normal_z!r}")
        return self

    def normal_min_count(self) -> int:
        """Same-surface pixels (the centre included) a normal needs: more than the fraction of
        the window, and at least 3 (a plane through fewer points is not defined)."""
        n = (2 * self.normal_radius + 1) ** 2
        return int(min(n, max(3, math.floor(self.normal_min_valid * n) + 1)))


# ---------------------------------------------------------------------------- math and twins


@ti.func
def ti_clip_depth(z, near, far):
    """``z`` (metres) where it is finite and in [near, far], else 0 (no measurement).

    Finiteness is tested on the bits: fast math lets the compiler assume there is no NaN.
    """
    bits = ti.bit_cast(z, ti.i32)
    finite = (bits & 0x7F800000) != 0x7F800000
    out = 0.0
    if finite and z > 0.0 and z >= near and z <= far:
        out = z
    return out


def np_clip_depth(z, near, far):
    """Twin of ``ti_clip_depth`` for arrays, float64."""
    z = np.asarray(z, dtype=np.float64)
    ok = np.isfinite(z) & (z > 0.0) & (z >= near) & (z <= far)
    return np.where(ok, z, 0.0)


@ti.func
def ti_backproject(u, v, z, k):
    """Camera-frame point (metres) of pixel (u, v) at depth z; k = (fx, fy, cx, cy) pixels."""
    return ti.Vector([(u - k[2]) * z / k[0], (v - k[3]) * z / k[1], z])


def np_backproject(u, v, z, k):
    """Twin of ``ti_backproject``: arrays (...,) and k (..., 4) → (..., 3), float64."""
    u, v, z = (np.asarray(a, dtype=np.float64) for a in (u, v, z))
    k = np.asarray(k, dtype=np.float64)
    return np.stack([(u - k[..., 2]) * z / k[..., 0], (v - k[..., 3]) * z / k[..., 1], z], axis=-1)


@ti.func
def ti_surfel_radius(z, normal_z, pixel_pitch, scale, min_normal_z):
    """Surfel radius, metres: scale · √2 · z · pitch / max(|n_z|, min_normal_z).

    ``pixel_pitch`` = ½ (1/fx + 1/fy): the mean angle a pixel spans, radians."""
    return scale * _SQRT2 * z * pixel_pitch / ti.max(ti.abs(normal_z), min_normal_z)


def np_surfel_radius(z, normal_z, pixel_pitch, scale, min_normal_z):
    """Twin of ``ti_surfel_radius`` for arrays, float64."""
    z, nz = np.asarray(z, np.float64), np.asarray(normal_z, np.float64)
    return scale * _SQRT2 * z * pixel_pitch / np.maximum(np.abs(nz), min_normal_z)


@ti.func
def ti_smallest_eigenvector_sym3(c):
    """Unit eigenvector of the smallest eigenvalue of a symmetric PSD 3×3 matrix, or 0.

    ``c`` = (xx, xy, xz, yy, yz, zz), the upper triangle (a covariance). The matrix is scaled to
    unit trace; the smallest eigenvalue comes from the trigonometric closed form (Smith 1961),
    and the eigenvector is the longest cross product of two rows of A − λ I (the rows span the
    plane orthogonal to it). Returns 0 for a zero, isotropic or line-like matrix
    (``EIG_ISOTROPIC_P2``, ``EIG_MIN_GAP``). The sign is arbitrary.
    """
    n = ti.Vector([0.0, 0.0, 0.0])
    tr = c[0] + c[3] + c[5]
    if tr > 0.0:
        a = c / tr
        q = 1.0 / 3.0
        b00 = a[0] - q
        b11 = a[3] - q
        b22 = a[5] - q
        p2 = (b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (a[1] * a[1] + a[2] * a[2] + a[4] * a[4])) / 6.0
        if p2 > EIG_ISOTROPIC_P2:
            p = ti.sqrt(p2)
            det = (b00 * (b11 * b22 - a[4] * a[4]) - a[1] * (a[1] * b22 - a[4] * a[2])
                   + a[2] * (a[1] * a[4] - b11 * a[2]))
            r = ti.math.clamp(det / (2.0 * p2 * p), -1.0, 1.0)
            phi = ti.acos(r) / 3.0
            lam = q + 2.0 * p * ti.cos(phi + 2.0 * math.pi / 3.0)       # smallest
            lam_max = q + 2.0 * p * ti.cos(phi)
            gap = (1.0 - lam_max - lam) - lam                            # middle − smallest
            m0 = ti.Vector([a[0] - lam, a[1], a[2]])
            m1 = ti.Vector([a[1], a[3] - lam, a[4]])
            m2 = ti.Vector([a[2], a[4], a[5] - lam])
            best = m0.cross(m1)
            best2 = best.norm_sqr()
            x = m0.cross(m2)
            x2 = x.norm_sqr()
            if x2 > best2:
                best, best2 = x, x2
            y = m1.cross(m2)
            y2 = y.norm_sqr()
            if y2 > best2:
                best, best2 = y, y2
            if gap > EIG_MIN_GAP and best2 > 0.0:
                n = best / ti.sqrt(best2)
    return n


def np_smallest_eigenvector_sym3(c):
    """Twin of ``ti_smallest_eigenvector_sym3``: (..., 6) → (..., 3) by ``numpy.linalg.eigh``
    in float64, with the same rejection rules (0 rows); the sign is arbitrary."""
    c = np.asarray(c, dtype=np.float64)
    m = np.stack([np.stack([c[..., 0], c[..., 1], c[..., 2]], -1),
                  np.stack([c[..., 1], c[..., 3], c[..., 4]], -1),
                  np.stack([c[..., 2], c[..., 4], c[..., 5]], -1)], -2)
    tr = np.trace(m, axis1=-2, axis2=-1)
    a = m / np.where(tr > 0, tr, 1.0)[..., None, None]
    w, v = np.linalg.eigh(a)
    p2 = np.sum((a - np.eye(3) / 3.0) ** 2, axis=(-2, -1)) / 6.0
    ok = (tr > 0) & (p2 > EIG_ISOTROPIC_P2) & (w[..., 1] - w[..., 0] > EIG_MIN_GAP)
    return np.where(ok[..., None], v[..., :, 0], 0.0)


# (name, device function, numpy twin, argument sizes (1 = scalar), output size): one generic
# test (tests/test_preprocess.py) checks every pair on random inputs.
TWINS = [
    ("clip_depth", ti_clip_depth, np_clip_depth, (1, 1, 1), 1),
    ("backproject", ti_backproject, np_backproject, (1, 1, 1, 4), 3),
    ("surfel_radius", ti_surfel_radius, np_surfel_radius, (1, 1, 1, 1, 1), 1),
    ("smallest_eigenvector_sym3", ti_smallest_eigenvector_sym3, np_smallest_eigenvector_sym3, (6,), 3),
]


# ---------------------------------------------------------------------------- the kernel


@ti.func
def _func_input_depth(frame: ti.template(), i, j, border, near, far):
    """Cropped and clipped input depth of pixel [i, j] (metres; 0 = none)."""
    z = 0.0
    if (i >= border and i < frame.height - border and j >= border and j < frame.width - border):
        z = ti_clip_depth(frame.depth_raw[i, j], near, far)
    return z


@ti.func
def _func_visit_links(frame: ti.template(), p, depth_jump, hook: ti.template()):
    """The right and lower links of pixel p between foreground candidates of different labels.

    hook=True: hang the larger label's root under the smaller (``atomic_min``); hook=False:
    clear ``foreground_converged`` (a link between two labels means unfinished labelling).
    """
    a = frame.fg_label[p]
    if a >= 0:
        i = p // frame.width
        j = p - i * frame.width
        z = frame.depth[i, j]
        for k in ti.static(range(2)):
            ii = i + k
            jj = j + 1 - k
            if ii < frame.height and jj < frame.width:
                b = frame.fg_label[ii * frame.width + jj]
                if b >= 0 and b != a and ti.abs(frame.depth[ii, jj] - z) <= depth_jump:
                    if ti.static(hook):
                        ti.atomic_min(frame.fg_label[ti.max(a, b)], ti.min(a, b))
                    else:
                        frame.foreground_converged[None] = 0


@ti.func
def _func_best_label(key):
    """The root label packed in a component key (see the kernel), −1 for the empty key 0."""
    lab = -1
    if key > 0:
        lab = _INT_MAX - ti.cast(key & ti.i64(_INT_MAX), ti.i32)   # low word < 2³¹
    return lab


# Pixels per thread in the counting passes (see the end of _kernel_preprocess).
_COUNT_CHUNK = 64


@fast_kernel
@ti.kernel
def _kernel_preprocess(frame: ti.template(), border: ti.i32, depth_near: ti.f32, depth_far: ti.f32,
                       bl_radius: ti.i32, bl_space: ti.f32, bl_range: ti.f32,
                       nr_radius: ti.i32, nr_min_count: ti.i32, nr_jump: ti.f32,
                       r_scale: ti.f32, r_min_nz: ti.f32,
                       fg_far: ti.f32, fg_components: ti.i32, fg_jump: ti.f32,
                       fg_iterations: ti.template()):
    """All of §3.1 for one frame (see the module docstring). bl_space = 1/(2σ_s²) px⁻²,
    bl_range = 1/(2σ_r²) m⁻²."""
    H = ti.static(frame.height)
    W = ti.static(frame.width)
    frame.n_valid[None] = 0
    frame.n_surfel[None] = 0
    frame.n_foreground[None] = 0
    frame.foreground_converged[None] = 1
    frame.fg_best_key[None] = 0

    # 1. crop + clip + bilateral filter, vertex map, foreground candidates and their labels
    for i, j in ti.ndrange(H, W):
        rng = frame.depth_range[None]
        near = ti.max(depth_near, rng[0])
        far = ti.min(depth_far, rng[1])
        zc = _func_input_depth(frame, i, j, border, near, far)
        zf = zc
        if zc > 0.0 and bl_radius > 0:
            sw = 0.0
            sz = 0.0    # Σ w (z − zc): the offset from the centre keeps float32 digits
            for di in range(-bl_radius, bl_radius + 1):
                ii = i + di
                if ii >= 0 and ii < H:
                    for dj in range(-bl_radius, bl_radius + 1):
                        jj = j + dj
                        if jj >= 0 and jj < W:
                            z = _func_input_depth(frame, ii, jj, border, near, far)
                            if z > 0.0:
                                dz = z - zc
                                w = ti.exp(-ti.cast(di * di + dj * dj, ti.f32) * bl_space - dz * dz * bl_range)
                                sw += w
                                sz += w * dz
            zf = zc + sz / sw
        frame.depth[i, j] = zf
        v = ti.Vector([0.0, 0.0, 0.0])
        level = PIXEL_EMPTY
        if zf > 0.0:
            v = ti_backproject(ti.cast(j, ti.f32), ti.cast(i, ti.f32), zf, frame.intrinsics[None])
            level = PIXEL_VERTEX
        frame.vertex[i, j] = v
        frame.valid[i, j] = ti.cast(level, ti.u8)
        has_mask = frame.has_mask[None]
        cand = 0
        if zf > 0.0:
            if has_mask != 0:
                cand = 1 if (frame.mask_in[i, j] != 0 and zf <= fg_far) else 0
            elif zf <= fg_far:
                cand = 1
        frame.foreground[i, j] = ti.cast(cand, ti.u8)
        p = i * W + j
        label = -1
        if cand != 0 and fg_components != 0 and has_mask == 0:
            label = p
        frame.fg_label[p] = label
        frame.fg_count[p] = 0

    # 2. normals (PCA over same-surface neighbours) and radii
    for i, j in ti.ndrange(H, W):
        k = frame.intrinsics[None]
        pitch = 0.5 * (1.0 / k[0] + 1.0 / k[1])
        nrm = ti.Vector([0.0, 0.0, 0.0])
        radius = 0.0
        level = ti.cast(frame.valid[i, j], ti.i32)
        if level != PIXEL_EMPTY:
            vc = frame.vertex[i, j]
            zc = vc[2]
            cnt = 0
            s1 = ti.Vector([0.0, 0.0, 0.0])
            s2 = ti.Vector([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
            for di in range(-nr_radius, nr_radius + 1):
                ii = i + di
                if ii >= 0 and ii < H:
                    for dj in range(-nr_radius, nr_radius + 1):
                        jj = j + dj
                        if jj >= 0 and jj < W:
                            z = frame.depth[ii, jj]
                            if z > 0.0 and ti.abs(z - zc) <= nr_jump:
                                d = frame.vertex[ii, jj] - vc   # offsets from the centre
                                cnt += 1
                                s1 += d
                                s2 += ti.Vector([d[0] * d[0], d[0] * d[1], d[0] * d[2],
                                                 d[1] * d[1], d[1] * d[2], d[2] * d[2]])
            if cnt >= nr_min_count:
                m = s1 / cnt
                cov = s2 / cnt - ti.Vector([m[0] * m[0], m[0] * m[1], m[0] * m[2],
                                            m[1] * m[1], m[1] * m[2], m[2] * m[2]])
                n = ti_smallest_eigenvector_sym3(cov)
                if n.norm_sqr() > 0.0:
                    if n.dot(vc) > 0.0:
                        n = -n
                    nrm = n
                    radius = ti_surfel_radius(zc, n[2], pitch, r_scale, r_min_nz)
                    level = PIXEL_SURFEL
        frame.normal[i, j] = nrm
        frame.radius[i, j] = radius
        frame.valid[i, j] = ti.cast(level, ti.u8)

    # 3. foreground: connected components of the candidates (labels are −1 when not used)
    for _ in ti.static(range(fg_iterations)):
        for p in range(H * W):
            _func_visit_links(frame, p, fg_jump, True)
        for p in range(H * W):
            lab = frame.fg_label[p]
            if lab >= 0:
                while frame.fg_label[lab] != lab:
                    lab = frame.fg_label[lab]
                frame.fg_label[p] = lab
    # check (a link left between two labels: not converged) and component sizes at the roots
    # (contiguous runs of _COUNT_CHUNK pixels per thread: a run of one label costs one atomic)
    for c in range((H * W + _COUNT_CHUNK - 1) // _COUNT_CHUNK):
        run_lab = -1
        run_n = 0
        for k in range(_COUNT_CHUNK):
            p = c * _COUNT_CHUNK + k
            if p < H * W:
                _func_visit_links(frame, p, fg_jump, False)
                lab = frame.fg_label[p]
                if lab != run_lab:
                    if run_lab >= 0:
                        ti.atomic_add(frame.fg_count[run_lab], run_n)
                    run_lab = lab
                    run_n = 0
                run_n += 1
        if run_lab >= 0:
            ti.atomic_add(frame.fg_count[run_lab], run_n)
    # the largest component, ties to the smallest root, in one i64 atomic_max:
    # key = size · 2³² + (2³¹ − 1 − root)
    for p in range(H * W):
        if frame.fg_label[p] == p:
            key = (ti.cast(frame.fg_count[p], ti.i64) << 32) | ti.cast(_INT_MAX - p, ti.i64)
            ti.atomic_max(frame.fg_best_key[None], key)
    for i, j in ti.ndrange(H, W):
        f = ti.cast(frame.foreground[i, j], ti.i32)
        if fg_components != 0 and frame.has_mask[None] == 0:
            best = _func_best_label(frame.fg_best_key[None])
            f = 1 if (best >= 0 and frame.fg_label[i * W + j] == best) else 0
            frame.foreground[i, j] = ti.cast(f, ti.u8)
    # the counts: per-thread partial sums over _COUNT_CHUNK interleaved pixels, one atomic each
    # (a per-pixel atomic into one scalar serialises on a GPU: ~0.3 ms at 640x480)
    nt = ti.static((H * W + _COUNT_CHUNK - 1) // _COUNT_CHUNK)
    for c in range(nt):
        nv = 0
        ns = 0
        nf = 0
        for k in range(_COUNT_CHUNK):
            p = c + k * nt
            if p < H * W:
                a = p // W
                b = p - a * W
                lv = ti.cast(frame.valid[a, b], ti.i32)
                if lv >= PIXEL_VERTEX:
                    nv += 1
                if lv == PIXEL_SURFEL:
                    ns += 1
                nf += ti.cast(frame.foreground[a, b], ti.i32)
        if nv > 0:
            frame.n_valid[None] += nv
        if ns > 0:
            frame.n_surfel[None] += ns
        if nf > 0:
            frame.n_foreground[None] += nf
    frame.fg_best_count[None] = ti.cast(frame.fg_best_key[None] >> 32, ti.i32)
    frame.fg_best_label[None] = _func_best_label(frame.fg_best_key[None])


def preprocess(frame: Frame, options: PreprocessOptions | None = None) -> None:
    """Crop, clip and filter ``frame.depth_raw``; write the vertex, normal, radius, validity and
    foreground maps (module docstring). One kernel launch; no host read.

    The frame's intrinsics must have been set (``Frame.set_intrinsics``); its sensor range
    (``depth_range``) narrows [depth_near, depth_far] on the device.
    """
    o = (options or PreprocessOptions()).validate()
    if not frame.intrinsics_set:
        raise ValueError("preprocess: the frame has no intrinsics (Frame.set_intrinsics)")
    _kernel_preprocess(frame, int(o.border_px), float(o.depth_near), float(o.depth_far),
                       int(o.bilateral_radius), 0.5 / float(o.sigma_space_px) ** 2,
                       0.5 / float(o.sigma_range_m) ** 2,
                       int(o.normal_radius), o.normal_min_count(), float(o.normal_depth_jump),
                       float(o.radius_scale), float(o.radius_min_normal_z),
                       float(o.foreground_far), int(bool(o.foreground_largest_component)),
                       float(o.foreground_depth_jump), int(o.foreground_iterations))
