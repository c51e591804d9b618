"""Surfel fusion (ALGORITHM.md §3.3; SurfelWarp's numbers): the index map, association of depth
pixels to live surfels, fusion, candidate surfels appended through the inverse warp, and the
removal of unstable and redundant surfels. Everything works in the live frame on ``S_live``.

Index map (``render_index_map``, one launch). Every live surfel is projected with the depth
intrinsics into the frame's s× supersampled image (s = ``Frame.index_map_supersample``, 4): a
surfel at pixel coordinates (u, v) falls in cell (⌊s(v + ½)⌋, ⌊s(u + ½)⌋), so depth pixel (i, j),
whose centre is (u, v) = (j, i), owns exactly the s × s cells ``[s·i, s·i + s) × [s·j, s·j + s)``.
Each cell keeps the surfel nearest the camera: a 32-bit z-buffer ``atomic_min`` over ``bits(z)``
(positive f32 compare like their bit patterns), then an ``atomic_min`` of the ids of the surfels
whose ``bits(z)`` is the cell's, so the nearest wins and ties go to the smaller id;
``frame.index_map`` gets the id (−1 = empty). (Two 32-bit passes, not one 64-bit pass over a packed
``bits(z) << 32 | id``: the same result, and 20 MB less at 640×480 and s = 4.)

Association (``fuse_and_collect_candidates``, first loop). A depth pixel with a complete surfel
measurement (``valid == PIXEL_SURFEL``) in the foreground looks at the surfels of its s × s
block and keeps at most one: |z_surfel − z_pixel| ≤ ``depth_threshold`` (SurfelWarp's 3 mm, a
depth difference along the optical axis as in SurfelWarp), n_surfel · n_pixel ≥
``normal_threshold`` (0.8), the highest confidence, and on equal confidence the one nearest the
measurement (smallest |Δz|; then the smaller id). "Nearest" is read as nearest the measurement,
the better match, where SurfelWarp's code takes the one nearest the camera; the two differ only
between equally confident surfels that both pass the 3 mm test. ``match`` holds the chosen id per
pixel. Every surfel lies in one cell, hence in one pixel's block: a surfel is matched by at most
one pixel, and the fusion loop has one writer per surfel (no atomics, deterministic).

Fusion (second loop). The measurement (x, n, r) carries the weight w = ``measurement_weight``
(1: every observation counts once, as SurfelWarp's constant per-pixel confidence does; a
per-pixel weight would replace this constant):

    v ← (c v + w x) / (c + w),  n ← normalise(c n + w n_x),  rgb ← round((c rgb + w rgb_x) / (c + w)),
    r ← min(r, r_x),  c ← min(c + w, max_confidence),  t_obs ← t.

(SurfelWarp divides by the capped weight; dividing by c + w keeps the average a true weighted
mean once c reaches the cap.) The fused surfel is brought back to ``S_ref`` with the inverse of
its own warp: W = normalise(Σ_k s_k w_k q̂_k) blended from its stored nodes and weights (the
forward warp's blend), v_ref = W⁻¹ v, n_ref = R(W)ᵀ n. With the stored weights unchanged, the
forward warp of the new reference surfel gives back the fused live one exactly (up to f32
rounding): ref and live stay consistent. The weights themselves are not recomputed at the moved
reference position (a fused surfel moves by at most the 3 mm gate, a second-order change of the
blend); ``GraphBuilder.update_surfel_nodes`` refreshes them when the pipeline asks.

Candidates. An unmatched measurement pixel (valid, foreground, with a normal) is a candidate
surfel unless (a) its view is too oblique, −n·x/‖x‖ < ``min_view_cos`` (SurfelWarp's 0.4), or
(b) the model already covers it: a live surfel of the pixels within ± ``append_window_px``
(1 px: SurfelWarp's append search window) has |Δz| ≤ ``occupied_depth`` and a normal dot >
``occupied_normal_dot`` (SurfelWarp's 0.3). (b) keeps a surface tracked a few mm off, or whose
surfels drifted out of one pixel's block into the next, from growing a second layer; the depth
gate lets a hand in front of the body, or a surface revealed behind it, still be appended.
SurfelWarp is stricter: no model surfel at all within ±2 px. Either way a hole in the model
narrower than the window stays open until the reinitialisation (ALGORITHM.md §3.3).

Appends (``append_candidates``, one launch). For each candidate at x (live frame):

1. its 4 nearest live nodes g̃_k = q̂_k g_k closer than ``node_search_radius``, by a brute-force
   scan of the nodes (SurfelWarp's ``KNNBruteForceLiveNodes``: a few thousand nodes, candidates
   usually in the hundreds; no index to rebuild and no host read for the node count, which a
   ``PointHashGrid.build`` would need). The cost grows as candidates × nodes: should frames with
   tens of thousands of candidates matter, a ``BodyKNN`` over ``live_pos`` is the replacement.
   The first loop of the launch refreshes ``graph.live_pos`` from ``ref_pos`` and ``dq``
   (``refresh_live_nodes``);
2. topology check: node k is dropped when ‖q̂_k⁻¹ x − q̂_0⁻¹ x‖ > ``topology_threshold``, node 0
   being the nearest: the reference positions the candidate would have if it moved with node k or
   with node 0 disagree (a hand touching the face: face nodes are near in the live frame but would
   put the surfel back where the face was);
3. coverage: the nearest node within ``nearest_node_max`` (SurfelWarp: 2 r_node = 5 cm) and the
   unnormalised weight Σ_k exp(−‖x − g̃_k‖² / (2 r_node²)) of the kept nodes above ``delta_nn``
   (the thesis' δ_nn). A candidate failing this is an outlier for now and is not appended; it is
   flagged ``PIX_UNCOVERED`` in ``pixel_status``: these are the ones that seed new nodes later;
4. strain check (SurfelWarp's ``is_compressive_mapped``): with W̃(y) the blend of the kept nodes
   at live-frame weights of y, the reference offsets of x + h e_a (h = ``strain_step``, 5 mm)
   against x must not stretch: Σ_a max(0, (W̃(x + h e_a)⁻¹(x + h e_a) − W̃(x)⁻¹ x)_a − h) / h ≤
   ``strain_max`` (0.3). SurfelWarp re-finds the nodes of each displaced point; here they keep the
   candidate's node set, whose topology step 2 has settled;
5. the surfel is appended with t_init = t_obs = t, confidence 1, live = the measurement, and
   v_ref = W̃(x)⁻¹ x, n_ref = R(W̃(x))ᵀ n (``warp.inverse_warp_live_weights``' rule). It keeps the
   kept nodes (nearest first, −1 padding) with their weights recomputed in the reference frame,
   exp(−‖v_ref − g_k‖² / (2 r_node²)) normalised: where the neighbourhood moves rigidly these equal
   the live ones and the forward warp returns x exactly.

Accepted candidates are appended in image (row-major) order by a two-level prefix sum over the
pixels, as one block reserved at the live count: rows are deterministic and spatially coherent.
What does not fit the capacity is counted in ``surfels.dropped`` and flagged ``PIX_DROPPED``;
``surfels.last_append_start/last_append_count`` give the rows (``GraphBuilder.grow`` takes them).

Removal (``remove_unstable_and_redundant``, two launches). A surfel is removed when unstable for
long, t − t_init > ``unstable_age`` (30 frames) with c < ``unstable_confidence`` (10), or redundant:
more than ``redundant_count`` (48) surfels 0–``redundant_depth`` (3 mm) in front of it (closer to
the camera) with agreeing normals (dot ≥ 0.8). The redundant count is SurfelWarp's approximation
through the index map: the surfels of the cells within ± ``redundant_window_px`` pixels (±8 cells)
of its own cell, itself excluded; 48 is its 4 · 4 · 3 (three surfels a pixel over a 4 × 4-pixel
window). A surfel is also removed when the sensor sees through it (a free-space violation, as
ElasticFusion cleans its model): its live position projects to a pixel whose measured (filtered)
depth lies more than ``free_space_margin`` (5 cm) behind it, and so do the four neighbouring
pixels that have depth (so that a silhouette's mixed pixels never count). That is where a lost
limb's surfels end up — hanging in the air the limb has left, the wall or the torso visible
through them — and no other rule removes them before they are 30 frames old. Pixels without
depth say nothing. As in SurfelWarp, a surfel fused in this frame is kept (``keep_observed``).
Rows are then compacted (``Surfels.compact``, stable).

Order of ``step(t)``: render, fuse, remove, append. Removal runs before the append so that the
appended rows stay the last, contiguous block for ``GraphBuilder.grow``; new surfels have
t_init = t and cannot be unstable, and their redundancy is checked next frame. After the removal
the index map and ``match`` hold pre-compaction ids: render again before using them.

Host traffic: none inside any call; ``stats()`` reads the counters (one small read) on demand.
Launches per frame: render 1, fuse 1, removal 2 (mark + compact), append 1.
"""


import dataclasses
import math

import numpy as np
import taichi as ti
from tifusion.fields.oriented import data_oriented

from tifusion.fields.frame import PIXEL_SURFEL
from tifusion.fields.surfels import ti_pack_rgb8, ti_unpack_rgb8

from .dualquat import ti_dq_blend4, ti_dq_conj, ti_dq_identity, ti_dq_transform_normal, ti_dq_transform_point

# Per-pixel outcome of the last fusion/append (``SurfelFuser.pixel_status``).
PIX_NONE = 0        #: no surfel measurement here (invalid, no normal, or background)
PIX_MATCHED = 1     #: fused into the live surfel ``match[i, j]``
PIX_OCCUPIED = 2    #: unmatched, but a live surfel close by covers it: not a candidate
PIX_GRAZING = 3     #: unmatched, seen too obliquely: not a candidate
PIX_CANDIDATE = 4   #: a candidate, not yet resolved by append_candidates
PIX_APPENDED = 5    #: appended as a new surfel
PIX_UNCOVERED = 6   #: a candidate too far from the graph: not appended; seeds nodes later
PIX_STRAINED = 7    #: a candidate rejected by the strain check
PIX_DROPPED = 8     #: accepted, but the surfel container was full

# Counters of the last calls (``SurfelFuser.stats``); each call resets its own.
STAT_NAMES = ("matched", "candidates", "occupied", "grazing", "appended", "uncovered", "strained",
              "dropped", "topology_nodes_dropped", "removed_unstable", "removed_redundant",
              "removed_free_space")
(_ST_MATCHED, _ST_CANDIDATES, _ST_OCCUPIED, _ST_GRAZING, _ST_APPENDED, _ST_UNCOVERED, _ST_STRAINED,
 _ST_DROPPED, _ST_TOPOLOGY, _ST_UNSTABLE, _ST_REDUNDANT, _ST_FREE_SPACE) = range(len(STAT_NAMES))

# Pixels scanned serially by one thread of the append's prefix sum; chunk sums are scanned again
# in groups of as many (640 × 480 pixels: 2400 chunks, 19 groups).
APPEND_CHUNK = 128

# The empty z-buffer key (larger than any bits(z) << 32 | id with z a finite positive f32).
_EMPTY_BITS = 0x7FFFFFFF       # above every positive finite f32's bit pattern; also the empty id

# Append modes of the one append kernel.
_MODE_FIRST_FRAME = 0
_MODE_CANDIDATES = 1
_MODE_REINIT = 2      # append this frame's uncovered / strained candidates with ref = live


@dataclasses.dataclass
class FusionOptions:
    """Options of the fusion (kernel arguments at every call: changing them recompiles nothing)."""

    depth_threshold: float = 0.003
    """Metres. A surfel matches a pixel when their depths differ by at most this (SurfelWarp's
    3 mm; the thesis prints 1 mm)."""

    normal_threshold: float = 0.8
    """Unitless. ... and their unit normals have a dot product of at least this."""

    measurement_weight: float = 1.0
    """Confidence a measurement adds to the surfel it is fused into (and its weight in the
    averages): 1 = one count per observation."""

    max_confidence: float = 2400.0
    """Confidence cap (SurfelWarp's 2400)."""

    min_view_cos: float = 0.4
    """Unitless. A candidate needs −n·x/‖x‖ ≥ this (SurfelWarp's view-direction check, 0.4 ≈ 66°);
    −1 disables the check."""

    append_window_px: int = 1
    """Pixels. Half width of the window whose live surfels can mark an unmatched pixel as already
    covered (SurfelWarp: ±1 px for a surfel within 3 mm, ±2 px for any surfel); −1 disables the
    rule."""

    occupied_depth: float = 0.01
    """Metres. A live surfel of that window covers the pixel when its depth is within this of the
    measurement's ..."""

    occupied_normal_dot: float = 0.3
    """Unitless. ... and its normal's dot with the measured one exceeds this (SurfelWarp's 0.3)."""

    node_search_radius: float = 0.1
    """Metres. Live nodes farther than this from a candidate are not its neighbours (4 r_node:
    their Gaussian weight is below exp(−8))."""

    nearest_node_max: float = 0.05
    """Metres. A candidate needs its nearest live node within this (SurfelWarp: 2 r_node)."""

    topology_threshold: float = 0.03
    """Metres. A neighbour k is dropped when ‖q̂_k⁻¹ x − q̂_0⁻¹ x‖ exceeds this (of the order of
    the motion solver's 3 cm correspondence gate: a rigid or smoothly bending neighbourhood stays
    well below it, a node of another body part touching this one far above)."""

    delta_nn: float = 0.1
    """Unitless. A candidate is appended only when the unnormalised Gaussian weights of its kept
    nodes sum to more than this (the thesis' δ_nn; a single node at 2 r_node weighs 0.135)."""

    strain_step: float = 0.005
    """Metres. Finite-difference step of the strain check (SurfelWarp's 5 mm)."""

    strain_max: float = 0.3
    """Unitless. Largest accepted volume strain of the inverse warp at a candidate (SurfelWarp's 0.3)."""

    unstable_age: int = 30
    """Frames. A surfel older than this (t − t_init > unstable_age) ..."""

    unstable_confidence: float = 10.0
    """... with a confidence below this is removed as unstable (SurfelWarp: 30 frames, c < 10)."""

    redundant_window_px: int = 2
    """Pixels. Half width of the window (±2 px = ±8 cells at 4×) in which the surfels in front of a
    surfel are counted; −1 disables the redundancy rule."""

    redundant_depth: float = 0.003
    """Metres. A surfel of the window is "in front" when it is 0 to this much closer to the camera."""

    redundant_normal_dot: float = 0.8
    """Unitless. ... and its normal's dot with the surfel's is at least this."""

    redundant_count: int = 48
    """A surfel with more than this many surfels in front of it is removed (SurfelWarp's 4·4·3)."""

    free_space_margin: float = 0.05
    """Metres. A surfel (not fused this frame) is removed when the measured depth at its pixel and
    at its four neighbours with depth lies more than this behind it (module docstring); ≤ 0
    disables the rule."""

    keep_observed: bool = True
    """A surfel fused in the current frame is never removed (SurfelWarp)."""

    refresh_live_nodes: bool = True
    """The append launch first recomputes ``graph.live_pos`` = q̂_k g_k, so the candidates' node
    search sees the graph as the current node transforms warp it."""

    def validate(self) -> "FusionOptions":
        """Raise ValueError on an out-of-range option; return self."""
        for name in ("depth_threshold", "measurement_weight", "max_confidence", "occupied_depth",
                     "node_search_radius", "nearest_node_max", "topology_threshold", "strain_step",
                     "redundant_depth"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"FusionOptions.{name} must be finite and > 0, not {v!r}")
        for name in ("normal_threshold", "min_view_cos", "occupied_normal_dot", "redundant_normal_dot"):
            v = getattr(self, name)
            if not -1.0 <= v <= 1.0:
                raise ValueError(f"FusionOptions.{name} must be in [-1, 1], not {v!r}")
        for name in ("delta_nn", "strain_max", "unstable_confidence"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"FusionOptions.{name} must be finite and >= 0, not {v!r}")
        for name, lo in (("append_window_px", -1), ("redundant_window_px", -1), ("unstable_age", 0),
                         ("redundant_count", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < lo:
                raise ValueError(f"FusionOptions.{name} must be an integer >= {lo}, not {v!r}")
        if self.append_window_px > 64 or self.redundant_window_px > 64:
            raise ValueError("FusionOptions: window half widths above 64 px are not supported")
        return self


# ---------------------------------------------------------------------------- math and twins


@ti.func
def ti_project(p, k):
    """Pixel coordinates (u, v) of a camera-frame point p (3,), z > 0, with k = (fx, fy, cx, cy)."""
    return ti.Vector([k[0] * p[0] / p[2] + k[2], k[1] * p[1] / p[2] + k[3]])


def np_project(p, k):
    """(..., 3) points, (..., 4) intrinsics → (..., 2) pixel coordinates, float64."""
    p, k = np.asarray(p, np.float64), np.asarray(k, np.float64)
    return np.stack([k[..., 0] * p[..., 0] / p[..., 2] + k[..., 2],
                     k[..., 1] * p[..., 1] / p[..., 2] + k[..., 3]], -1)


@ti.func
def ti_fuse_point(v, c, x, w):
    """Weighted mean (c v + w x) / (c + w) of two points (3,) with weights c, w ≥ 0, c + w > 0."""
    return (c * v + w * x) / (c + w)


def np_fuse_point(v, c, x, w):
    """(..., 3), (...,), (..., 3), (...,) → (..., 3), float64."""
    v, x = np.asarray(v, np.float64), np.asarray(x, np.float64)
    c, w = np.asarray(c, np.float64)[..., None], np.asarray(w, np.float64)[..., None]
    return (c * v + w * x) / (c + w)


@ti.func
def ti_fuse_normal(n, c, m, w):
    """normalise(c n + w m) of unit normals n, m (3,) with weights c, w ≥ 0; m when that vanishes."""
    s = c * n + w * m
    out = m
    norm = s.norm()
    if norm > 1e-12:
        out = s / norm
    return out


def np_fuse_normal(n, c, m, w):
    """(..., 3), (...,), (..., 3), (...,) → (..., 3) unit normals, float64."""
    n, m = np.asarray(n, np.float64), np.asarray(m, np.float64)
    s = np.asarray(c, np.float64)[..., None] * n + np.asarray(w, np.float64)[..., None] * m
    norm = np.linalg.norm(s, axis=-1, keepdims=True)
    return np.where(norm > 1e-12, s / np.where(norm > 1e-12, norm, 1.0), m)


def _domain_project(rng, m, scale):
    p = np.c_[rng.uniform(-0.8, 0.8, (m, 2)), rng.uniform(0.3, 4.0, m)]
    k = np.c_[rng.uniform(100.0, 600.0, (m, 2)), rng.uniform(0.0, 640.0, (m, 2))]
    return [p, k]


def _domain_fuse(rng, m, scale):
    v = rng.normal(0.0, scale, (m, 3))
    x = rng.normal(0.0, scale, (m, 3))
    return [v, rng.uniform(0.0, 2400.0, (m, 1)), x, rng.uniform(0.1, 5.0, (m, 1))]


def _domain_fuse_normal(rng, m, scale):
    n = rng.normal(size=(m, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    mm = n + rng.normal(0.0, 0.3, (m, 3))
    mm /= np.linalg.norm(mm, axis=1, keepdims=True)
    return [n, rng.uniform(0.0, 50.0, (m, 1)), mm, rng.uniform(0.1, 5.0, (m, 1))]


def _scalar(f):
    """Adapter: the twin test passes weights as (1,) vectors."""
    return lambda v, c, x, w: f(v, np.asarray(c)[..., 0], x, np.asarray(w)[..., 0])


@ti.func
def _ti_fuse_point_v(v, c, x, w):
    return ti_fuse_point(v, c[0], x, w[0])


@ti.func
def _ti_fuse_normal_v(n, c, m, w):
    return ti_fuse_normal(n, c[0], m, w[0])


# (name, device function, numpy twin, input sizes, output shape, input scale, input domain), the
# layout of dualquat.TWINS; scalar weights travel as (1,) vectors.
TWINS = [
    ("project", ti_project, np_project, (3, 4), (2,), 1.0, _domain_project),
    ("fuse_point", _ti_fuse_point_v, _scalar(np_fuse_point), (3, 1, 3, 1), (3,), 1.0, _domain_fuse),
    ("fuse_normal", _ti_fuse_normal_v, _scalar(np_fuse_normal), (3, 1, 3, 1), (3,), 1.0, _domain_fuse_normal),
]


# ---------------------------------------------------------------------------- device helpers


@ti.func
def _func_xyz(v):
    return ti.Vector([v[0], v[1], v[2]])


@ti.func
def _func_slot_dq(node_dq: ti.template(), j):
    """node_dq[j], or the identity for a padding slot (j < 0)."""
    q = ti_dq_identity()
    if j >= 0:
        q = node_dq[j]
    return q


@ti.func
def _func_blend(node_dq: ti.template(), ids, w):
    """Blended unit DQ of 4 node slots (ids ivec4, −1 padding; weights vec4); identity if none."""
    wm = ti.Vector([ti.select(ids[k] >= 0, w[k], 0.0) for k in ti.static(range(4))])
    return ti_dq_blend4(_func_slot_dq(node_dq, ids[0]), _func_slot_dq(node_dq, ids[1]),
                        _func_slot_dq(node_dq, ids[2]), _func_slot_dq(node_dq, ids[3]), wm)


@ti.func
def _func_weights(x, ids, node_pos: ti.template(), inv_two_r2):
    """Normalised Gaussian weights (vec4) of x to the slots' nodes, 0 for padding; evaluated
    relative to the nearest slot, exp(−(d_k² − d_min²)/(2 r²)), so they never underflow to 0/0."""
    d2 = ti.Vector([0.0, 0.0, 0.0, 0.0])
    d2min = 1e30
    for k in ti.static(range(4)):
        if ids[k] >= 0:
            d = x - _func_xyz(node_pos[ids[k]])
            d2[k] = d.dot(d)
            d2min = ti.min(d2min, d2[k])
    w = ti.Vector([0.0, 0.0, 0.0, 0.0])
    for k in ti.static(range(4)):
        if ids[k] >= 0:
            w[k] = ti.exp(-(d2[k] - d2min) * inv_two_r2)
    total = w.sum()
    if total > 0.0:
        w /= total
    return w


# ---------------------------------------------------------------------------- the fuser


@data_oriented
class SurfelFuser:
    """Fusion of one depth frame into the live surfels (see the module docstring).

    Args:
        surfels: the ``Surfels`` container (its ``live_*`` records are the live model).
        graph: the ``DeformationGraph``; ``dq`` in the dualquat layout (real wxyz, dual wxyz).
        frame: the preprocessed ``Frame`` of the current time (its intrinsics, maps and index map).
        options: ``FusionOptions`` (read at every call).

    Fields it owns (all scratch of the current frame, rewritten by the calls):

    - ``depth_bits`` (s·H, s·W) i32: the z-buffer of the index map, bits(z) of the nearest
      surfel (z metres, > 0), ``_EMPTY_BITS`` where none;
    - ``match`` (H, W) i32: the surfel fused with each pixel, −1 none (pre-compaction ids);
    - ``pixel_status`` (H, W) i32: ``PIX_*``, what became of each pixel;
    - ``keep`` (surfel capacity,) i32: the removal's keep flags;
    - per pixel (H·W,), flat index i·W + j: ``_flag`` i32 (appended), ``_dest`` i32 (its rank),
      ``_cand_ids`` ivec4 (kept nodes) and ``_cand_dq`` vec8 (the inverse of their blend at the
      candidate, real wxyz, dual wxyz);
    - prefix-sum scratch (per chunk / group of pixels) and ``_stats`` (len(STAT_NAMES),) i32.
    """

    def __init__(self, surfels, graph, frame, options: "FusionOptions | None" = None):
        self.surfels = surfels
        self.graph = graph
        self.frame = frame
        self.options = (options or FusionOptions()).validate()
        h, w, s = frame.height, frame.width, frame.index_map_supersample
        self.n_pixels = h * w
        self.depth_bits = ti.field(ti.i32, shape=(s * h, s * w))
        self.match = ti.field(ti.i32, shape=(h, w))
        self.pixel_status = ti.field(ti.i32, shape=(h, w))
        self.keep = ti.field(ti.i32, shape=surfels.capacity)
        self._flag = ti.field(ti.i32, shape=self.n_pixels)
        self._dest = ti.field(ti.i32, shape=self.n_pixels)
        self._cand_ids = ti.Vector.field(4, ti.i32, shape=self.n_pixels, layout=ti.Layout.SOA)
        self._cand_dq = ti.Vector.field(8, ti.f32, shape=self.n_pixels, layout=ti.Layout.SOA)
        self._n_chunks = (self.n_pixels + APPEND_CHUNK - 1) // APPEND_CHUNK
        self._n_groups = (self._n_chunks + APPEND_CHUNK - 1) // APPEND_CHUNK
        self._chunk_sum = ti.field(ti.i32, shape=self._n_chunks)
        self._chunk_off = ti.field(ti.i32, shape=self._n_chunks)
        self._group_sum = ti.field(ti.i32, shape=self._n_groups)
        self._group_off = ti.field(ti.i32, shape=self._n_groups)
        self._append_base = ti.field(ti.i32, shape=())
        self._append_fit = ti.field(ti.i32, shape=())
        self._stats = ti.field(ti.i32, shape=len(STAT_NAMES))
        self.match.fill(-1)

    # ------------------------------------------------------------------ host API

    def render_index_map(self) -> None:
        """Project the live surfels into ``frame.index_map`` (nearest per cell). One launch."""
        self._kernel_render()

    def fuse_and_collect_candidates(self, t: int) -> None:
        """Associate, fuse (live and reference records) and mark candidate pixels for frame t.
        Needs a current index map. One launch."""
        o = self.options.validate()
        self._kernel_fuse(int(t), float(o.depth_threshold), float(o.normal_threshold),
                          float(o.measurement_weight), float(o.max_confidence), float(o.min_view_cos),
                          int(o.append_window_px), float(o.occupied_depth), float(o.occupied_normal_dot))

    def append_candidates(self, t: int) -> None:
        """Resolve the candidate pixels (nodes, topology, coverage, strain) and append the accepted
        ones in image order through the inverse warp. One launch, nothing read back."""
        self._append(int(t), _MODE_CANDIDATES)

    def append_uncovered(self, t: int) -> None:
        """Reinitialisation helper: append the unmatched pixels this frame left out (uncovered,
        strained, or occupied by a surfel that did not match — after the reset only matched
        surfels remain, so the occupant is usually gone), as new surfels with ref = live and no nodes (valid only while
        every node transform is the identity, i.e. right after a reinitialisation reset). One
        launch, nothing read back."""
        self._append(int(t), _MODE_REINIT)

    def remove_unstable_and_redundant(self, t: int) -> None:
        """Mark unstable and redundant surfels and compact the container. Two launches."""
        o = self.options.validate()
        self._kernel_mark_removal(int(t), int(o.unstable_age), float(o.unstable_confidence),
                                  int(bool(o.keep_observed)), int(o.redundant_window_px),
                                  float(o.redundant_depth), float(o.redundant_normal_dot),
                                  int(o.redundant_count), float(o.free_space_margin))
        self.surfels.compact(self.keep)

    def step(self, t: int) -> None:
        """One frame of fusion: render, fuse, remove, append (five launches, no host read)."""
        self.render_index_map()
        self.fuse_and_collect_candidates(t)
        self.remove_unstable_and_redundant(t)
        self.append_candidates(t)

    def first_frame(self, t: int = 0) -> None:
        """Empty the surfels and create one from every valid foreground pixel with a normal:
        confidence 1, ref = live, no nodes (identity warp), t_init = t_obs = t, image order.
        The graph is then sampled from them by ``GraphBuilder.initialise``. One launch."""
        self._append(int(t), _MODE_FIRST_FRAME)

    def stats(self) -> dict:
        """Counters of the last calls, ``STAT_NAMES`` (one host read)."""
        v = self._stats.to_numpy()
        return {name: int(v[k]) for k, name in enumerate(STAT_NAMES)}

    def _append(self, t, mode):
        o = self.options.validate()
        self._kernel_append(t, mode, int(bool(o.refresh_live_nodes)), float(o.node_search_radius) ** 2,
                            float(o.nearest_node_max) ** 2, float(o.topology_threshold), float(o.delta_nn),
                            float(o.strain_step), float(o.strain_max))

    # ------------------------------------------------------------------ device helpers

    @ti.func
    def _func_seen_through(self, p, margin):
        """1 when the filtered depth at p's pixel, and at each of its 4 neighbours that has depth,
        is more than ``margin`` (metres) behind p (p in the camera frame); 0 otherwise."""
        f = self.frame
        out = 0
        if p[2] > 0.0:
            uv = ti_project(p, f.intrinsics[None])
            j = ti.cast(ti.round(uv[0]), ti.i32)
            i = ti.cast(ti.round(uv[1]), ti.i32)
            if i >= 1 and i < f.height - 1 and j >= 1 and j < f.width - 1:
                zc = f.depth[i, j]
                if zc > p[2] + margin:
                    out = 1
                    for k in ti.static(range(4)):
                        ii = i + ti.static((1, -1, 0, 0)[k])
                        jj = j + ti.static((0, 0, 1, -1)[k])
                        z = f.depth[ii, jj]
                        if z > 0.0 and z <= p[2] + margin:
                            out = 0
        return out

    @ti.func
    def _func_cell(self, p):
        """Index-map cell (row, col) of a live position p (3,), or (−1, −1) outside the image."""
        f = self.frame
        S = ti.static(f.index_map_supersample)
        cell = ti.Vector([-1, -1])
        if p[2] > 0.0:
            uv = ti_project(p, f.intrinsics[None])
            fu = S * (uv[0] + 0.5)
            fv = S * (uv[1] + 0.5)
            if fu >= 0.0 and fu < S * f.width and fv >= 0.0 and fv < S * f.height:
                cell = ti.Vector([ti.cast(ti.floor(fv), ti.i32), ti.cast(ti.floor(fu), ti.i32)])
        return cell

    @ti.func
    def _func_occupied(self, i, j, x, n, window_px, depth, normal_dot):
        """1 when a live surfel of the pixels within ±window_px of (i, j) has |Δz| ≤ depth and a
        normal dot with n above normal_dot, else 0."""
        f = self.frame
        s = self.surfels
        S = ti.static(f.index_map_supersample)
        found = 0
        r0 = ti.max(i - window_px, 0) * S
        r1 = ti.min(i + window_px + 1, f.height) * S
        c0 = ti.max(j - window_px, 0) * S
        c1 = ti.min(j + window_px + 1, f.width) * S
        for r in range(r0, r1):
            for c in range(c0, c1):
                sid = f.index_map[r, c]
                if found == 0 and sid >= 0:
                    if ti.abs(s.live_pos_conf[sid][2] - x[2]) <= depth and \
                            _func_xyz(s.live_normal_radius[sid]).dot(n) > normal_dot:
                        found = 1
        return found

    @ti.func
    def _func_pixel_color(self, i, j):
        """The pixel's packed colour (0 without a colour map)."""
        col = ti.u32(0)
        if ti.static(self.frame.has_color):
            col = ti_pack_rgb8(self.frame.color[i, j])
        return col

    @ti.func
    def _func_evaluate_candidate(self, p, i, j, search_r2, nearest_max2, topology_threshold, delta_nn,
                                 strain_step, strain_max):
        """Nodes, topology, coverage and strain of candidate pixel (i, j) (flat p): the new
        ``PIX_*`` status (PIX_CANDIDATE = accepted; its nodes and weights go to _cand_*)."""
        g = self.graph
        x = self.frame.vertex[i, j]
        r_node = g.node_radius[None]
        inv_two_r2 = 0.5 / (r_node * r_node)
        # 1. the 4 nearest live nodes within the search radius (ascending k: ties keep the smaller)
        bd = ti.Vector([search_r2] * 4)
        bi = ti.Vector([-1] * 4)
        for k in range(g.count[None]):
            d = g.live_pos[k] - x
            d2 = d.dot(d)
            if d2 < bd[3]:
                bd[3] = d2
                bi[3] = k
                for u in ti.static(range(3, 0, -1)):
                    if bd[u] < bd[u - 1]:
                        td, tk = bd[u], bi[u]
                        bd[u], bi[u] = bd[u - 1], bi[u - 1]
                        bd[u - 1], bi[u - 1] = td, tk
        status = PIX_UNCOVERED
        if bi[0] >= 0 and bd[0] <= nearest_max2:
            # 2. topology: drop the nodes whose inverse motion disagrees with the nearest's
            y0 = ti_dq_transform_point(ti_dq_conj(g.dq[bi[0]]), x)
            ids = ti.Vector([bi[0], -1, -1, -1])
            d2s = ti.Vector([bd[0], 0.0, 0.0, 0.0])
            kept = 1
            for k in range(1, 4):
                if bi[k] >= 0:
                    yk = ti_dq_transform_point(ti_dq_conj(g.dq[bi[k]]), x)
                    if (yk - y0).norm() > topology_threshold:
                        ti.atomic_add(self._stats[_ST_TOPOLOGY], 1)
                    else:
                        ids[kept] = bi[k]
                        d2s[kept] = bd[k]
                        kept += 1
            # 3. coverage: the unnormalised weight of the kept nodes
            w = ti.Vector([0.0, 0.0, 0.0, 0.0])
            for k in ti.static(range(4)):
                if ids[k] >= 0:
                    w[k] = ti.exp(-d2s[k] * inv_two_r2)
            w_sum = w.sum()
            if w_sum > delta_nn:
                # 4. the inverse warp at x (a = 0) and one step along each axis (a = 1..3): the
                #    strain counts extension only. One runtime loop keeps one copy of the blend.
                v_ref = x
                q_inv = ti_dq_identity()
                strain = 0.0
                for a in range(4):
                    e = ti.Vector([ti.select(a == 1, 1.0, 0.0), ti.select(a == 2, 1.0, 0.0),
                                   ti.select(a == 3, 1.0, 0.0)])
                    xa = x + strain_step * e
                    qa = ti_dq_conj(_func_blend(g.dq, ids, _func_weights(xa, ids, g.live_pos, inv_two_r2)))
                    ya = ti_dq_transform_point(qa, xa)
                    if a == 0:
                        v_ref = ya
                        q_inv = qa
                    else:
                        dx = (ya - v_ref).dot(e) - strain_step
                        if dx > 0.0:
                            strain += dx / strain_step
                if strain > strain_max:
                    status = PIX_STRAINED
                else:
                    status = PIX_CANDIDATE
                    self._cand_ids[p] = ids
                    self._cand_dq[p] = q_inv
        return status

    # ------------------------------------------------------------------ kernels

    @ti.kernel
    def _kernel_render(self):
        """The z-buffer of the live surfels into depth_bits, then their ids into frame.index_map."""
        s = self.surfels
        f = self.frame
        for I in ti.grouped(self.depth_bits):
            self.depth_bits[I] = _EMPTY_BITS
            f.index_map[I] = _EMPTY_BITS
        for i in range(ti.min(s.count[None], s.capacity)):
            if i < s.count[None]:
                p = _func_xyz(s.live_pos_conf[i])
                cell = self._func_cell(p)
                if cell[0] >= 0:
                    ti.atomic_min(self.depth_bits[cell[0], cell[1]], ti.bit_cast(p[2], ti.i32))
        for i in range(ti.min(s.count[None], s.capacity)):
            if i < s.count[None]:
                p = _func_xyz(s.live_pos_conf[i])
                cell = self._func_cell(p)
                if cell[0] >= 0:
                    if ti.bit_cast(p[2], ti.i32) == self.depth_bits[cell[0], cell[1]]:
                        ti.atomic_min(f.index_map[cell[0], cell[1]], i)
        for I in ti.grouped(f.index_map):
            if f.index_map[I] == _EMPTY_BITS:
                f.index_map[I] = -1

    @ti.kernel
    def _kernel_fuse(self, t: ti.i32, depth_threshold: ti.f32, normal_threshold: ti.f32, w_meas: ti.f32,
                     max_confidence: ti.f32, min_view_cos: ti.f32, window_px: ti.i32, occupied_depth: ti.f32,
                     occupied_normal_dot: ti.f32):
        """Association + candidates (reads only), then fusion (one writer per surfel)."""
        s = self.surfels
        f = self.frame
        g = self.graph
        S = ti.static(f.index_map_supersample)
        for k in ti.static((_ST_MATCHED, _ST_CANDIDATES, _ST_OCCUPIED, _ST_GRAZING)):
            self._stats[k] = 0
        # 1. association and candidates
        for i, j in ti.ndrange(f.height, f.width):
            m = -1
            status = PIX_NONE
            if f.valid[i, j] == PIXEL_SURFEL and f.foreground[i, j] != 0:
                x = f.vertex[i, j]
                n = f.normal[i, j]
                best_c = 0.0
                best_dz = 0.0
                for a, b in ti.ndrange(S, S):
                    sid = f.index_map[S * i + a, S * j + b]
                    if sid >= 0:
                        pc = s.live_pos_conf[sid]
                        dz = ti.abs(pc[2] - x[2])
                        if dz <= depth_threshold and _func_xyz(s.live_normal_radius[sid]).dot(n) >= normal_threshold:
                            c = pc[3]
                            if m < 0 or c > best_c or (c == best_c and (dz < best_dz or (dz == best_dz and sid < m))):
                                m = sid
                                best_c = c
                                best_dz = dz
                if m >= 0:
                    status = PIX_MATCHED
                    ti.atomic_add(self._stats[_ST_MATCHED], 1)
                elif -n.dot(x) < min_view_cos * x.norm():
                    status = PIX_GRAZING
                    ti.atomic_add(self._stats[_ST_GRAZING], 1)
                elif window_px >= 0 and self._func_occupied(i, j, x, n, window_px, occupied_depth,
                                                            occupied_normal_dot) != 0:
                    status = PIX_OCCUPIED
                    ti.atomic_add(self._stats[_ST_OCCUPIED], 1)
                else:
                    status = PIX_CANDIDATE
                    ti.atomic_add(self._stats[_ST_CANDIDATES], 1)
            self.match[i, j] = m
            self.pixel_status[i, j] = status
        # 2. fusion of the matched pairs, live then reference
        for i, j in ti.ndrange(f.height, f.width):
            m = self.match[i, j]
            if m >= 0:
                x = f.vertex[i, j]
                pc = s.live_pos_conf[m]
                nr = s.live_normal_radius[m]
                c = pc[3]
                v = ti_fuse_point(_func_xyz(pc), c, x, w_meas)
                nn = ti_fuse_normal(_func_xyz(nr), c, f.normal[i, j], w_meas)
                r = ti.min(nr[3], f.radius[i, j])
                c_new = ti.min(c + w_meas, max_confidence)
                if ti.static(f.has_color):
                    old = ti.cast(ti_unpack_rgb8(s.color[m]), ti.f32)
                    obs = ti.cast(f.color[i, j], ti.f32)
                    mix = (c * old + w_meas * obs) / (c + w_meas) + 0.5
                    s.color[m] = ti_pack_rgb8(ti.cast(ti.math.clamp(mix, 0.0, 255.0), ti.i32))
                s.live_pos_conf[m] = ti.Vector([v[0], v[1], v[2], c_new])
                s.live_normal_radius[m] = ti.Vector([nn[0], nn[1], nn[2], r])
                s.t_obs[m] = t
                qi = ti_dq_conj(_func_blend(g.dq, s.node_ids[m], s.node_weights[m]))
                vr = ti_dq_transform_point(qi, v)
                nref = ti_dq_transform_normal(qi, nn)
                s.ref_pos_conf[m] = ti.Vector([vr[0], vr[1], vr[2], c_new])
                s.ref_normal_radius[m] = ti.Vector([nref[0], nref[1], nref[2], r])

    @ti.kernel
    def _kernel_mark_removal(self, t: ti.i32, unstable_age: ti.i32, unstable_confidence: ti.f32,
                             keep_observed: ti.i32, window_px: ti.i32, redundant_depth: ti.f32,
                             redundant_normal_dot: ti.f32, redundant_count: ti.i32, free_margin: ti.f32):
        """keep[i] = 0 for unstable, redundant or seen-through live surfels (module docstring)."""
        s = self.surfels
        f = self.frame
        S = ti.static(f.index_map_supersample)
        self._stats[_ST_UNSTABLE] = 0
        self._stats[_ST_REDUNDANT] = 0
        self._stats[_ST_FREE_SPACE] = 0
        for i in range(ti.min(s.count[None], s.capacity)):
            if i < s.count[None]:
                keep = 1
                if keep_observed == 0 or s.t_obs[i] != t:
                    pc = s.live_pos_conf[i]
                    if t - s.t_init[i] > unstable_age and pc[3] < unstable_confidence:
                        keep = 0
                        ti.atomic_add(self._stats[_ST_UNSTABLE], 1)
                    elif window_px >= 0:
                        p = _func_xyz(pc)
                        cell = self._func_cell(p)
                        if cell[0] >= 0:
                            n = _func_xyz(s.live_normal_radius[i])
                            half = window_px * S
                            r0 = ti.max(cell[0] - half, 0)
                            r1 = ti.min(cell[0] + half + 1, S * f.height)
                            c0 = ti.max(cell[1] - half, 0)
                            c1 = ti.min(cell[1] + half + 1, S * f.width)
                            front = 0
                            for r in range(r0, r1):
                                for c in range(c0, c1):
                                    sid = f.index_map[r, c]
                                    if sid >= 0 and sid != i:
                                        dz = p[2] - s.live_pos_conf[sid][2]
                                        if dz >= 0.0 and dz <= redundant_depth and \
                                                _func_xyz(s.live_normal_radius[sid]).dot(n) >= redundant_normal_dot:
                                            front += 1
                            if front > redundant_count:
                                keep = 0
                                ti.atomic_add(self._stats[_ST_REDUNDANT], 1)
                    if keep != 0 and free_margin > 0.0 and self._func_seen_through(_func_xyz(pc), free_margin):
                        keep = 0
                        ti.atomic_add(self._stats[_ST_FREE_SPACE], 1)
                self.keep[i] = keep

    @ti.kernel
    def _kernel_append(self, t: ti.i32, mode: ti.i32, refresh_live_nodes: ti.i32, search_r2: ti.f32,
                       nearest_max2: ti.f32, topology_threshold: ti.f32, delta_nn: ti.f32,
                       strain_step: ti.f32, strain_max: ti.f32):
        """Decide the pixels to append, scan them in image order, write the rows."""
        s = self.surfels
        f = self.frame
        g = self.graph
        W = ti.static(f.width)
        NP = ti.static(self.n_pixels)
        F = ti.static(APPEND_CHUNK)
        n0 = ti.static(self._n_chunks)
        n1 = ti.static(self._n_groups)
        for k in ti.static((_ST_APPENDED, _ST_UNCOVERED, _ST_STRAINED, _ST_DROPPED, _ST_TOPOLOGY)):
            self._stats[k] = 0
        if mode == _MODE_FIRST_FRAME:
            s.count[None] = 0
            s.dropped[None] = 0
        # 1. the live graph
        for k in range(ti.min(g.count[None], g.capacity)):
            if mode == _MODE_CANDIDATES and refresh_live_nodes != 0 and k < g.count[None]:
                g.live_pos[k] = ti_dq_transform_point(g.dq[k], g.ref_pos[k])
        # 2. which pixels are appended
        for p in range(NP):
            i = p // W
            j = p - i * W
            flag = 0
            if mode == _MODE_FIRST_FRAME:
                status = PIX_NONE
                if f.valid[i, j] == PIXEL_SURFEL and f.foreground[i, j] != 0:
                    flag = 1
                    status = PIX_CANDIDATE
                self.pixel_status[i, j] = status
                self.match[i, j] = -1
            elif mode == _MODE_REINIT:
                st = self.pixel_status[i, j]
                if st == PIX_UNCOVERED or st == PIX_STRAINED or st == PIX_OCCUPIED:
                    flag = 1
            elif self.pixel_status[i, j] == PIX_CANDIDATE:
                status = self._func_evaluate_candidate(p, i, j, search_r2, nearest_max2, topology_threshold,
                                                       delta_nn, strain_step, strain_max)
                if status == PIX_CANDIDATE:
                    flag = 1
                elif status == PIX_UNCOVERED:
                    ti.atomic_add(self._stats[_ST_UNCOVERED], 1)
                else:
                    ti.atomic_add(self._stats[_ST_STRAINED], 1)
                self.pixel_status[i, j] = status
            self._flag[p] = flag
        # 3. flagged pixels per chunk of F
        for c in range(n0):
            acc = 0
            for u in range(F):
                p = c * F + u
                if p < NP:
                    acc += self._flag[p]
            self._chunk_sum[c] = acc
        # 4. exclusive scan of the chunk sums within each group of F chunks
        for gi in range(n1):
            acc = 0
            for u in range(F):
                c = gi * F + u
                if c < n0:
                    self._chunk_off[c] = acc
                    acc += self._chunk_sum[c]
            self._group_sum[gi] = acc
        # 5. scan of the group sums and the block reservation (one thread)
        for _ in range(1):
            acc = 0
            for gi in range(n1):
                self._group_off[gi] = acc
                acc += self._group_sum[gi]
            base = s.count[None]
            fit = ti.max(ti.min(acc, s.capacity - base), 0)
            self._append_base[None] = base
            self._append_fit[None] = fit
            s.count[None] = base + fit
            s.dropped[None] += acc - fit
            s.last_append_start[None] = base
            s.last_append_count[None] = fit
            self._stats[_ST_APPENDED] = fit
            self._stats[_ST_DROPPED] = acc - fit
        # 6. rank of every flagged pixel
        for c in range(n0):
            o = self._group_off[c // F] + self._chunk_off[c]
            for u in range(F):
                p = c * F + u
                if p < NP and self._flag[p] != 0:
                    self._dest[p] = o
                    o += 1
        # 7. the rows
        for p in range(NP):
            if self._flag[p] != 0:
                i = p // W
                j = p - i * W
                d = self._dest[p]
                if d < self._append_fit[None]:
                    row = self._append_base[None] + d
                    x = f.vertex[i, j]
                    n = f.normal[i, j]
                    r = f.radius[i, j]
                    s._func_init(row, x, 1.0, n, r, self._func_pixel_color(i, j), t)
                    if mode == _MODE_CANDIDATES:
                        ids = self._cand_ids[p]
                        qi = self._cand_dq[p]
                        vr = ti_dq_transform_point(qi, x)
                        nref = ti_dq_transform_normal(qi, n)
                        s.ref_pos_conf[row] = ti.Vector([vr[0], vr[1], vr[2], 1.0])
                        s.ref_normal_radius[row] = ti.Vector([nref[0], nref[1], nref[2], r])
                        r_node = g.node_radius[None]
                        s.node_ids[row] = ids
                        s.node_weights[row] = _func_weights(vr, ids, g.ref_pos, 0.5 / (r_node * r_node))
                    self.pixel_status[i, j] = PIX_APPENDED
                else:
                    self.pixel_status[i, j] = PIX_DROPPED
