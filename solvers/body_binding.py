"""Binding surfels and graph nodes to the body (ALGORITHM.md §1 "Body", §2 step 3).

Three pieces, all on the device except the once-per-shape geodesic sampling
(``tifusion.solvers.body_geodesic``):

1. **Surfel → body binding** (``BodyBinder.classify_and_bind``). For surfel rows
   start..start+count-1: the exact 4 nearest posed body vertices of the reference position
   (``BodyKNN`` on the body's posed vertices), their weights w̄_i = 1/(d_i² + ε) normalised
   (``solvers.knn``, ε = WEIGHT_EPS_M2), written into ``surfels.body_ids`` / ``body_weights``, and
   the on-body flag ``surfels.on_body``.

   On-body rule: the distance from the surfel to the body surface, taken as the exact
   point-to-triangle distance to the faces around its 4 nearest vertices (their one-rings), is
   below ``on_body_threshold``. The thesis' code tested its nearest vertex against 12.5 cm; a
   vertex distance overestimates the surface distance by up to half an edge (the built-in body
   has edges up to 6 cm), and 12.5 cm takes in the floor around the feet, a held object and
   nearby background. 6 cm (the default) keeps loose clothing (the synthetic garment sits 1–4 cm
   off the body and sways up to 3 cm more) and a first-frame fit a couple of centimetres off,
   and leaves most of a held object and the background to the far-body layer. The closest point
   lies on a face of the nearest vertex's one-ring for any point near a reasonable mesh; far
   away, where the nearest vertex may miss the closest face, the estimate can only be too
   large, and such points are far-body either way.

   Interpolated skinning weights 𝒲(v) = Σ_i w̄_i 𝒲_{id_i} (a K-vector, K = the model's joint
   count) are not stored: at 500k surfels and K = 31 they would take 62 MB, and every user needs
   only a blend of them. The device functions ``ti_surfel_joint_weight`` (one joint's weight),
   ``ti_surfel_skin_transform`` (the blended 4×4 transform Σ_i w̄_i Σ_k 𝒲_ik G_k of thesis eq. 8
   in its linear-blend form) and ``ti_skin_surfel`` (a skinned position and normal) evaluate them
   from the 4 ids and weights through the body's sparse per-vertex influence lists.

2. **On-body nodes** (``BodyBinder.initialise_graph``). The body's rest-shape mesh is sampled
   once per shape as a geodesic net of spacing ``spacing_factor · r_node`` (default 0.85 r_node
   ≈ 2.1 cm, SurfelWarp's minimum node spacing, so on-body and far-body node densities match:
   2159 samples on the built-in body). Each body vertex belongs to its geodesically nearest
   sample. A sample becomes a node when some on-body surfel's nearest body vertex belongs to it
   (nodes only where surfels are observed, one pass over the surfels, no search), placed at the
   sample vertex's posed position (so on-body nodes lie on the posed body surface) with the
   identity transform. Every on-body surfel is then within (its nearest-vertex distance +
   spacing) of an on-body node: its nearest vertex is within the spacing of its sample along the
   mesh, and a mesh path is never shorter than the straight line (the net is measured on the rest
   shape; skinning stretches edges near the joints a little, so this holds to that stretch).

   Far-body nodes come from the existing voxel sampler (``GraphBuilder.sample_nodes`` with
   ``source_on_body = 0``) run after the on-body nodes, so far-body surfels already covered by an
   on-body node (within coverage_factor · r_node) seed nothing and far-body nodes keep the
   minimum spacing from on-body ones.

3. **Edges.** Far-body nodes keep the builder's edges: their 8 nearest nodes (any kind) closer
   than ``max_edge_length`` in space, which also ties a held object or a loose garment edge to
   the body's nodes. On-body nodes get geodesic edges instead: their 8 geodesically nearest
   on-body nodes among the sample's ``GEODESIC_TABLE`` nearest samples within
   ``max_edge_length`` along the mesh. A Euclidean 8-NN would join the two legs, or an arm and
   the torso, where they touch, and ARAP would then glue them together (on the test scene, arms
   down against the torso, 864 of 9656 Euclidean edges between on-body nodes join nodes 20 cm or
   more apart along the mesh). A node whose table holds fewer than 8 nodes of the current graph
   (at the edge of the observed region) keeps fewer edges. Surfel → node neighbours are the
   builder's (exact 4 nearest nodes in space, Gaussian weights).

Not covered here: graph growth in later frames. ``GraphBuilder.grow`` samples uncovered surfels
of any kind by voxels; a node it seeds from an on-body surfel carries the on-body flag but no
body vertex (``node_body_vertex`` -1). Placing later on-body nodes at samples needs the body
posed in the reference frame, which the tracker does not keep yet.

Frames. The binding works in the reference frame: call it when the body is posed to the
reference surfels (first frame or reinitialisation: S_ref = S_live and the body's forward pass
ran at the fitted pose), so ``body.vertices`` and ``surfels.ref_pos_conf`` share a frame.

Host reads: ``classify_and_bind`` with an explicit count reads nothing (``count=None`` reads the
live count); ``initialise_graph`` reads what the builder's calls read (the node count for the
index rebuild and the sampler's one result vector); ``prepare`` reads the rest shape and faces.
"""

import dataclasses
import math

import numpy as np
import taichi as ti
from tifusion.fields.oriented import data_oriented
from taichi.lang import impl as _ti_impl

from tifusion.fields.graph import NODE_NEIGHBOURS

from .body_geodesic import GEODESIC_TABLE, GeodesicSampling, geodesic_sampling
from .knn import BODY_SOLVERS_GRID, BodyKNN, KNNOptions


@dataclasses.dataclass
class BodyBindingOptions:
    """Options of the body binding (read at every call; changing them needs no recompile, except
    ``spacing_factor``, which takes a new ``prepare``)."""

    on_body_threshold: float = 0.06
    """Metres. A surfel is on-body when its distance to the body surface (the faces around its 4
    nearest vertices) is below this (the thesis' code: 12.5 cm to the nearest vertex)."""

    spacing_factor: float = 0.85
    """Geodesic spacing of the on-body node samples, in units of r_node (0.85: SurfelWarp's
    minimum node spacing)."""

    geodesic_edges: bool = True
    """On-body nodes take geodesic edges (see the module docstring); False keeps the builder's
    Euclidean edges for every node."""

    def validate(self) -> "BodyBindingOptions":
        """Raise ValueError on an out-of-range option; return self."""
        if not (self.on_body_threshold >= 0.0 and math.isfinite(self.on_body_threshold)):
            raise ValueError(f"BodyBindingOptions.on_body_threshold must be finite and >= 0, "
                             f"not {self.on_body_threshold}")
        if not (self.spacing_factor > 0.0 and math.isfinite(self.spacing_factor)):
            raise ValueError(f"BodyBindingOptions.spacing_factor must be finite and > 0, not {self.spacing_factor}")
        return self


# ---------------------------------------------------------------------------- geometry twins

# A triangle is degenerate when |ab × ac|² is at most this times |ab|² |ac|² (sin² of its angle
# at a): its distance is then that of its nearest edge.
DEGENERATE_REL = 1e-10


@ti.func
def _func_safe_ratio(num, den):
    """num / den, or 0 when den is not positive (a degenerate edge or face)."""
    r = 0.0
    if den > 0.0:
        r = num / den
    return r


@ti.func
def _func_segment_dist2(p, a, b):
    """Squared distance from p to the segment ab (a point when a = b)."""
    ab = b - a
    t = ti.math.clamp(_func_safe_ratio((p - a).dot(ab), ab.dot(ab)), 0.0, 1.0)
    d = p - (a + t * ab)
    return d.dot(d)


@ti.func
def ti_point_triangle_dist2(p, a, b, c):
    """Squared distance (m²) from point p to triangle abc (vec3 f32, metres).

    Closest point by Voronoi regions of the triangle (Ericson, Real-Time Collision Detection
    §5.1.5): a vertex, an edge or the face interior. A degenerate triangle (|ab × ac|² ≤ DEGENERATE_REL ·
    |ab|² |ac|²: collinear or coincident vertices), for which the region tests break down, is
    the nearest of its three edges.
    """
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = ab.dot(ap)
    d2 = ac.dot(ap)
    q = a
    nrm = ab.cross(ac)
    result = 0.0
    if nrm.dot(nrm) <= DEGENERATE_REL * ab.dot(ab) * ac.dot(ac):
        result = ti.min(_func_segment_dist2(p, a, b), _func_segment_dist2(p, b, c), _func_segment_dist2(p, a, c))
    else:
        if d1 <= 0.0 and d2 <= 0.0:
            q = a
        else:
            bp = p - b
            d3 = ab.dot(bp)
            d4 = ac.dot(bp)
            if d3 >= 0.0 and d4 <= d3:
                q = b
            else:
                vc = d1 * d4 - d3 * d2
                if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
                    q = a + _func_safe_ratio(d1, d1 - d3) * ab
                else:
                    cp = p - c
                    d5 = ab.dot(cp)
                    d6 = ac.dot(cp)
                    if d6 >= 0.0 and d5 <= d6:
                        q = c
                    else:
                        vb = d5 * d2 - d1 * d6
                        if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
                            q = a + _func_safe_ratio(d2, d2 - d6) * ac
                        else:
                            va = d3 * d6 - d5 * d4
                            if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
                                q = b + _func_safe_ratio(d4 - d3, (d4 - d3) + (d5 - d6)) * (c - b)
                            else:
                                den = va + vb + vc
                                q = a + ab * _func_safe_ratio(vb, den) + ac * _func_safe_ratio(vc, den)
        d = p - q
        result = d.dot(d)
    return result


def np_point_triangle_dist2(p, a, b, c) -> np.ndarray:
    """(...,) float64 squared distances from points p to triangles abc, all (..., 3) metres
    (twin of ti_point_triangle_dist2, the same Voronoi-region cases, vectorised)."""
    p, a, b, c = (np.asarray(x, dtype=np.float64) for x in (p, a, b, c))
    p, a, b, c = np.broadcast_arrays(p, a, b, c)
    ab, ac, ap, bp, cp = b - a, c - a, p - a, p - b, p - c

    def dot(x, y):
        return (x * y).sum(axis=-1)

    def ratio(num, den):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)[..., None]

    d1, d2, d3, d4, d5, d6 = dot(ab, ap), dot(ac, ap), dot(ab, bp), dot(ac, bp), dot(ab, cp), dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    q = a + ab * ratio(vb, va + vb + vc) + ac * ratio(vc, va + vb + vc)
    cases = [  # in reverse priority: later assignments win
        ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), b + ratio(d4 - d3, (d4 - d3) + (d5 - d6)) * (c - b)),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + ratio(d2, d2 - d6) * ac),
        ((d6 >= 0) & (d5 <= d6), c),
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + ratio(d1, d1 - d3) * ab),
        ((d3 >= 0) & (d4 <= d3), b),
        ((d1 <= 0) & (d2 <= 0), a),
    ]
    for m, x in cases:
        q = np.where(m[..., None], x, q)
    out = dot(p - q, p - q)

    def seg(u, v):
        uv = v - u
        t = np.clip(ratio(dot(p - u, uv), dot(uv, uv)), 0.0, 1.0)
        e = p - (u + t * uv)
        return dot(e, e)

    nrm = np.cross(ab, ac)
    degenerate = dot(nrm, nrm) <= DEGENERATE_REL * dot(ab, ab) * dot(ac, ac)
    if degenerate.any():
        out = np.where(degenerate, np.minimum(np.minimum(seg(a, b), seg(b, c)), seg(a, c)), out)
    return out


# ---------------------------------------------------------------------------- skinning blends


@ti.func
def ti_surfel_joint_weight(body: ti.template(), ids, w, k):
    """Interpolated skinning weight of joint k: Σ_i w̄_i 𝒲[ids_i, k] (ids ivec4, -1 padding;
    w vec4 normalised; ``body`` a BodyModelFields)."""
    acc = 0.0
    for i in ti.static(range(4)):
        if ids[i] >= 0:
            for s in range(ti.static(body.max_influences)):
                if body.skin_joint[s, ids[i]] == k:
                    acc += w[i] * body.skin_weight[s, ids[i]]
    return acc


@ti.func
def ti_surfel_skin_transform(body: ti.template(), ids, w):
    """The blended skinning transform Σ_i w̄_i Σ_k 𝒲[ids_i, k] G_k (mat4 f32; G_k =
    ``body.transforms``, rest space → posed space, metres). Linear blending: its 3×3 block is not
    a rotation in general (thesis eq. 8 blends the joint transforms the same way)."""
    G = ti.Matrix.zero(ti.f32, 4, 4)
    for i in ti.static(range(4)):
        if ids[i] >= 0:
            for s in range(ti.static(body.max_influences)):
                k = body.skin_joint[s, ids[i]]
                if k >= 0:
                    G += (w[i] * body.skin_weight[s, ids[i]]) * body.transforms[k]
    return G


@ti.func
def ti_skin_surfel(body: ti.template(), ids, w, position, normal):
    """A surfel skinned by its blended transform: (G [v; 1], normalise(R(G) n)), metres / unit."""
    G = ti_surfel_skin_transform(body, ids, w)
    x = ti.Vector([G[0, 0] * position[0] + G[0, 1] * position[1] + G[0, 2] * position[2] + G[0, 3],
                   G[1, 0] * position[0] + G[1, 1] * position[1] + G[1, 2] * position[2] + G[1, 3],
                   G[2, 0] * position[0] + G[2, 1] * position[1] + G[2, 2] * position[2] + G[2, 3]])
    n = ti.Vector([G[0, 0] * normal[0] + G[0, 1] * normal[1] + G[0, 2] * normal[2],
                   G[1, 0] * normal[0] + G[1, 1] * normal[1] + G[1, 2] * normal[2],
                   G[2, 0] * normal[0] + G[2, 1] * normal[1] + G[2, 2] * normal[2]])
    return x, n / ti.max(n.norm(), 1e-20)


@ti.func
def ti_skin_weight_distance2(body: ti.template(), a, b):
    """‖𝒲_a − 𝒲_b‖² between the skinning weights of body vertices a and b (the on-body ARAP
    edge reweighting of ALGORITHM.md §3.2), from the sparse influence lists."""
    S = ti.static(body.max_influences)
    acc = 0.0
    for s in range(S):
        ja = body.skin_joint[s, a]
        if ja >= 0:
            wa = body.skin_weight[s, a]
            wb = 0.0
            for t in range(S):
                if body.skin_joint[t, b] == ja:
                    wb += body.skin_weight[t, b]
            acc += wa * wa - 2.0 * wa * wb
        jb = body.skin_joint[s, b]
        if jb >= 0:
            acc += body.skin_weight[s, b] * body.skin_weight[s, b]
    return ti.max(acc, 0.0)


def np_interpolated_skinning_weights(weights, ids, w) -> np.ndarray:
    """(M, K) float64 Σ_i w̄_i 𝒲[ids_i] for ids (M, 4) (-1 padding) and w (M, 4); ``weights`` the
    (N, K) skinning weights, dense or scipy sparse (twin of ti_surfel_joint_weight)."""
    W = weights.toarray() if hasattr(weights, "toarray") else np.asarray(weights)
    W = np.asarray(W, dtype=np.float64)
    ids = np.asarray(ids)
    w = np.asarray(w, dtype=np.float64)
    out = np.zeros((len(ids), W.shape[1]))
    for i in range(ids.shape[1]):
        ok = ids[:, i] >= 0
        out[ok] += w[ok, i:i + 1] * W[ids[ok, i]]
    return out


# ---------------------------------------------------------------------------- the binder

_ND1I = ti.types.ndarray(dtype=ti.i32, ndim=1)
_ND2I = ti.types.ndarray(dtype=ti.i32, ndim=2)
_ND2F = ti.types.ndarray(dtype=ti.f32, ndim=2)
_ND3F = ti.types.ndarray(dtype=ti.f32, ndim=3)


@data_oriented
class BodyBinder:
    """Binds a ``Surfels`` container and the builder's ``DeformationGraph`` to a body.

    ``body``: the ``BodyModelFields`` (``SMPLModel.fields``) posed to the reference frame;
    ``builder``: the ``GraphBuilder`` of the surfels and the graph (its node index and options
    are used as they are). Typical first frame, after the body fit and ``lbs_forward``::

        binder = BodyBinder(surfels, model.fields, builder)
        binder.prepare()                 # once per body shape (host, ~1 s)
        binder.initialise()              # classify + bind all surfels, sample and connect nodes
    """

    def __init__(self, surfels, body, builder, options: "BodyBindingOptions | None" = None):
        self.surfels = surfels
        self.body = body
        self.builder = builder
        self.graph = builder.graph
        self.options = (options or BodyBindingOptions()).validate()
        n = int(body.num_vertices)
        self.num_vertices = n
        # Exact 4-NN of surfels among the posed body vertices (the thesis' 12.5 cm flag of BodyKNN
        # is overwritten by the surface-distance rule).
        self.knn = BodyKNN(n, options=KNNOptions(), shared_grid=BODY_SOLVERS_GRID)
        #: bind a frame's appended surfels by an exhaustive scan of the body vertices (one launch,
        #: no grid build: a GPU's default) when they fit ``BodyKNN.scan_fits``, else by the grid;
        #: the same neighbours either way.
        self.exhaustive = _ti_impl.current_cfg().arch == ti.cuda
        #: GeodesicSampling of the current shape (host), set by ``prepare``.
        self.sampling: GeodesicSampling | None = None

        # ---- geodesic sampling on the device (at most N samples) ---------------------------
        #: () i32: samples of the current shape.
        self.n_samples = ti.field(ti.i32, shape=())
        #: (N,) i32: body vertex of sample j (rows 0..n_samples-1).
        self.sample_vertex = ti.field(ti.i32, shape=n)
        #: (N,) i32: the sample whose geodesic Voronoi cell holds vertex v.
        self.vertex_sample = ti.field(ti.i32, shape=n)
        #: (N, GEODESIC_TABLE) i32: sample j's geodesically nearest other samples within the edge
        #: limit, nearest first, -1 padding.
        self.sample_neighbours = ti.field(ti.i32, shape=(n, GEODESIC_TABLE))
        #: (N,) i32: the node placed at sample j, -1 none (valid after ``initialise_graph``).
        self.sample_node = ti.field(ti.i32, shape=n)

        # ---- per node (graph capacity) -----------------------------------------------------
        cap = self.graph.capacity
        #: (node cap,) i32: the sample an on-body node sits at, -1 for far-body nodes.
        self.node_sample = ti.field(ti.i32, shape=cap)
        #: (node cap,) i32: the body vertex an on-body node sits at (x̂_i of the bind term,
        #: skinned with that vertex's weights), -1 for far-body nodes.
        self.node_body_vertex = ti.field(ti.i32, shape=cap)

        # ---- per surfel --------------------------------------------------------------------
        #: (surfel cap,) f32 metres: the surface distance of the last ``classify_and_bind`` rows
        #: (scratch, rows outside that range are stale).
        self.surface_distance = ti.field(ti.f32, shape=surfels.capacity)

    # ------------------------------------------------------------------ host API

    def prepare(self, rest_vertices=None, sampling: "GeodesicSampling | None" = None) -> GeodesicSampling:
        """Geodesic sampling of the body shape (host, once per β): from ``sampling`` if given,
        else from ``rest_vertices`` (N, 3) metres, default the body's ``v_shaped`` (run the
        forward pass at the shape first). The spacing is ``spacing_factor · r_node`` and the
        neighbour table's limit the builder's ``max_edge_length``."""
        if sampling is None:
            v = self.body.v_shaped.to_numpy() if rest_vertices is None else np.asarray(rest_vertices)
            spacing = float(self.options.spacing_factor) * float(self.graph.node_radius_host)
            sampling = geodesic_sampling(v, self.body.faces.to_numpy(), spacing,
                                         float(self.builder.options.max_edge_length))
        n = self.num_vertices
        m = sampling.num_samples
        if len(sampling.vertex_sample) != n:
            raise ValueError(f"BodyBinder.prepare: sampling of {len(sampling.vertex_sample)} vertices, "
                             f"the body has {n}")
        sv = np.full(n, -1, np.int32)
        sv[:m] = sampling.sample_vertex
        nb = np.full((n, GEODESIC_TABLE), -1, np.int32)
        nb[:m, :sampling.neighbours.shape[1]] = sampling.neighbours[:, :GEODESIC_TABLE]
        self.sample_vertex.from_numpy(sv)
        self.vertex_sample.from_numpy(sampling.vertex_sample.astype(np.int32))
        self.sample_neighbours.from_numpy(nb)
        self.n_samples[None] = m
        self.sampling = sampling
        return sampling

    def _surfel_range(self, start, count):
        return self.builder._surfel_range(start, count)

    def classify_and_bind(self, start: int = 0, count: int | None = None) -> None:
        """4 nearest posed body vertices, weights, surface distance and on-body flag of surfel
        rows ``start..start+count-1`` (default: to the live count, a host read). Two launches
        (``exhaustive``: the vertex scan), else two plus the KNN grid's build; clobbers the
        surfels' ``scratch_*`` fields. The reference positions are queried in place."""
        start, count = self._surfel_range(start, count)
        opt = self.options.validate()
        s = self.surfels
        if self.exhaustive and self.knn.scan_fits(count):
            if count == 0:
                return
            self.knn.query_range_scan(self.body.vertices, self.num_vertices, s.ref_pos_conf, start, count, s.body_ids,
                                      s.body_weights, s.scratch_dist, s.scratch_flag)
        else:
            self.knn.build(self.body.vertices, self.num_vertices)
            if count == 0:
                return
            self.knn.query_range(s.ref_pos_conf, start, count, s.body_ids, s.body_weights, s.scratch_dist,
                                 s.scratch_flag)
        self._kernel_classify(start, count, float(opt.on_body_threshold))

    def initialise_graph(self, start: int = 0, count: int | None = None, node_init=None) -> tuple:
        """Rebuild the graph from surfel rows ``start..start+count-1`` (classified already):
        on-body nodes at the geodesic samples their on-body surfels reach, far-body nodes by the
        voxel sampler from far-body surfels, edges (geodesic for on-body nodes), and the rows'
        surfel → node neighbours. ``node_init`` is passed to the voxel sampler (on-body nodes
        start at the identity). Returns ``(n_on_body, n_far_body)``."""
        if self.sampling is None:
            raise RuntimeError("BodyBinder.initialise_graph: call prepare() first")
        start, count = self._surfel_range(start, count)
        b = self.builder
        self.graph.clear()
        self._kernel_place_on_body_nodes(start, count)
        n_on = b.build_index()
        # The far-body pass: the builder's sampler with only far-body surfels as sources.
        saved = b.options
        b.options = dataclasses.replace(saved, source_on_body=0)
        try:
            _, n_far = b.sample_nodes(start, count, node_init)
        finally:
            b.options = saved
        if n_far == 0:
            b.update_edges()
        if self.options.geodesic_edges:
            self._kernel_geodesic_edges()
        b.update_surfel_nodes(start, count)
        return n_on, n_far

    def initialise(self, start: int = 0, count: int | None = None, node_init=None) -> tuple:
        """First frame / reinitialisation: ``classify_and_bind`` then ``initialise_graph``."""
        self.classify_and_bind(start, count)
        return self.initialise_graph(start, count, node_init)

    # ------------------------------------------------------------------ numpy views (tests, tools)

    def skinning_weights_numpy(self, start: int, count: int) -> np.ndarray:
        """(count, K) f32 interpolated skinning weights of surfel rows start.. (device function)."""
        out = np.zeros((int(count), self.body.num_joints), np.float32)
        if count:
            self._kernel_export_skinning(int(start), int(count), out)
        return out

    def skin_transforms_numpy(self, start: int, count: int) -> np.ndarray:
        """(count, 4, 4) f32 blended skinning transforms of surfel rows start.. (device function)."""
        out = np.zeros((int(count), 4, 4), np.float32)
        if count:
            self._kernel_export_transforms(int(start), int(count), out)
        return out

    def skin_surfels_numpy(self, start: int, count: int) -> tuple:
        """``(positions (count, 3), normals (count, 3))`` f32 of surfel rows start.. skinned by
        ``ti_skin_surfel`` from their reference position and normal."""
        x = np.zeros((int(count), 3), np.float32)
        nrm = np.zeros((int(count), 3), np.float32)
        if count:
            self._kernel_export_skinned(int(start), int(count), x, nrm)
        return x, nrm

    def edge_skin_distance2_numpy(self) -> np.ndarray:
        """(n_nodes, 8) f32 ‖𝒲_a − 𝒲_b‖² of every edge between two on-body nodes, -1 elsewhere."""
        n = self.graph.node_count()
        out = np.full((max(n, 1), NODE_NEIGHBOURS), -1.0, np.float32)
        if n:
            self._kernel_export_edge_skin(n, out)
        return out[:n]

    def node_binding_numpy(self) -> dict:
        """``node_sample``/``node_body_vertex`` (n_nodes,) i32 of the live nodes."""
        n = self.graph.node_count()
        return {"node_sample": self.node_sample.to_numpy()[:n],
                "node_body_vertex": self.node_body_vertex.to_numpy()[:n]}

    # ------------------------------------------------------------------ kernels

    @ti.kernel
    def _kernel_classify(self, start: ti.i32, count: ti.i32, threshold: ti.f32):
        """Surface distance over the one-rings of the 4 nearest vertices; the on-body flag."""
        s = self.surfels
        body = self.body
        for i in range(s.capacity):
            if start <= i and i < start + count:
                p = ti.Vector([s.ref_pos_conf[i][0], s.ref_pos_conf[i][1], s.ref_pos_conf[i][2]])
                ids = s.body_ids[i]
                best = ti.math.inf
                if ids[0] >= 0:
                    best = s.scratch_dist[i][0] * s.scratch_dist[i][0]
                for j in ti.static(range(4)):
                    v = ids[j]
                    if v >= 0:
                        for q in range(body.vf_indptr[v], body.vf_indptr[v + 1]):
                            f = body.faces[body.vf_faces[q]]
                            best = ti.min(best, ti_point_triangle_dist2(p, body.vertices[f[0]],
                                                                        body.vertices[f[1]],
                                                                        body.vertices[f[2]]))
                d = ti.sqrt(best)
                self.surface_distance[i] = d
                s.on_body[i] = 1 if (ids[0] >= 0 and d < threshold) else 0

    @ti.kernel
    def _kernel_place_on_body_nodes(self, start: ti.i32, count: ti.i32):
        """Mark the samples that on-body surfels reach (their nearest vertex's Voronoi cell) and
        append one on-body node per marked sample, at its posed vertex, identity transform."""
        s = self.surfels
        g = self.graph
        N = ti.static(self.num_vertices)
        for k in range(g.capacity):
            self.node_sample[k] = -1
            self.node_body_vertex[k] = -1
        for j in range(N):
            self.sample_node[j] = -1
        for i in range(s.capacity):
            if start <= i and i < start + count and s.on_body[i] != 0:
                v = s.body_ids[i][0]
                if v >= 0:
                    self.sample_node[self.vertex_sample[v]] = -2          # marked
        for j in range(N):
            if j < self.n_samples[None] and self.sample_node[j] == -2:
                k = g._func_append()
                self.sample_node[j] = k                                   # -1 when refused
                if k >= 0:
                    v = self.sample_vertex[j]
                    p = self.body.vertices[v]
                    g.ref_pos[k] = p
                    g.live_pos[k] = p
                    g.dq[k] = ti.Vector([1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
                    g.neighbours[k] = ti.Vector([-1] * NODE_NEIGHBOURS, dt=ti.i32)
                    g.on_body[k] = 1
                    self.node_sample[k] = j
                    self.node_body_vertex[k] = v

    @ti.kernel
    def _kernel_geodesic_edges(self):
        """On-body nodes: their NODE_NEIGHBOURS nearest on-body nodes along the mesh (from the
        sample's table, nearest first)."""
        g = self.graph
        K = ti.static(NODE_NEIGHBOURS)
        for k in range(g.capacity):
            if k < g.count[None] and self.node_sample[k] >= 0:
                j = self.node_sample[k]
                nb = ti.Vector([-1] * K, dt=ti.i32)
                c = 0
                for t in range(GEODESIC_TABLE):
                    m = self.sample_neighbours[j, t]
                    if m >= 0 and c < K:
                        node = self.sample_node[m]
                        if node >= 0:
                            for u in ti.static(range(K)):
                                if c == u:
                                    nb[u] = node
                            c += 1
                g.neighbours[k] = nb

    @ti.kernel
    def _kernel_export_skinning(self, start: ti.i32, count: ti.i32, out: _ND2F):
        s = self.surfels
        for r, k in ti.ndrange(count, self.body.num_joints):
            i = start + r
            out[r, k] = ti_surfel_joint_weight(self.body, s.body_ids[i], s.body_weights[i], k)

    @ti.kernel
    def _kernel_export_transforms(self, start: ti.i32, count: ti.i32, out: _ND3F):
        s = self.surfels
        for r in range(count):
            i = start + r
            G = ti_surfel_skin_transform(self.body, s.body_ids[i], s.body_weights[i])
            for a, b in ti.static(ti.ndrange(4, 4)):
                out[r, a, b] = G[a, b]

    @ti.kernel
    def _kernel_export_skinned(self, start: ti.i32, count: ti.i32, x: _ND2F, nrm: _ND2F):
        s = self.surfels
        for r in range(count):
            i = start + r
            pc = s.ref_pos_conf[i]
            nr = s.ref_normal_radius[i]
            p, n = ti_skin_surfel(self.body, s.body_ids[i], s.body_weights[i], ti.Vector([pc[0], pc[1], pc[2]]),
                                  ti.Vector([nr[0], nr[1], nr[2]]))
            for a in ti.static(range(3)):
                x[r, a] = p[a]
                nrm[r, a] = n[a]

    @ti.kernel
    def _kernel_export_edge_skin(self, n: ti.i32, out: _ND2F):
        g = self.graph
        for k in range(n):
            a = self.node_body_vertex[k]
            for e in ti.static(range(NODE_NEIGHBOURS)):
                m = g.neighbours[k][e]
                if a >= 0 and m >= 0:
                    b = self.node_body_vertex[m]
                    if b >= 0:
                        out[k, e] = ti_skin_weight_distance2(self.body, a, b)
