"""Deformation-graph construction: node sampling from reference surfels, graph growth, node edges
and the surfel → node skinning neighbours (ALGORITHM.md §1, §2.3, §3.3; SurfelWarp's numbers).

Node sampling (``GraphBuilder.sample_nodes``, one kernel launch). The sources are the surfels of
a row range that lie farther than ``coverage_factor · r_node`` from every existing node (all of
them when the graph is empty: the first frame; only the uncovered ones afterwards: growth).

1. Voxel subsampling. Sources are binned into voxels of ``voxel_factor · r_node`` (SurfelWarp:
   0.7 r_node) on the world lattice (voxel v covers [v·h, (v+1)·h)); each occupied voxel offers
   one candidate: the source nearest the voxel centre, ties to the smaller row (one 64-bit atomic
   max of a packed (distance, row) key). A candidate is a real surfel, so nodes lie on the
   surface (a voxel mean lies inside a curved patch) and the choice is deterministic.
2. Minimum spacing ``spacing_factor · r_node`` (SurfelWarp: 0.85 r_node). A candidate closer
   than that to an existing node is rejected. The rest are decided greedily in a fixed order that
   parallelises: voxels are grouped into cells of 2×2×2 voxels and the cells coloured by the
   parities of their coordinates (8 colours). Colours run one after another; the cells of one
   colour run in parallel, each deciding its up to 8 candidates in a fixed sub-voxel order:
   accepted unless an already accepted candidate is closer than the spacing. Two cells of one
   colour are two cells apart, and a candidate's conflicts lie within ±2 voxels (spacing ≤ 2
   voxels, checked by the options), so no cell reads what another is writing: the result is
   exactly the sequential greedy pass in (colour, cell, sub-voxel) order, with no host read.

   Guarantees (with f32 distances): (i) no two nodes of the graph are closer than the spacing;
   (ii) every source is within ``√3 · voxel_factor + spacing_factor`` r_node (≈ 2.06 r_node with
   SurfelWarp's factors) of a node: its voxel's candidate is at most a voxel diagonal away and is
   either a node or within the spacing of one; (iii) every node appended by a growth call was an
   uncovered source, so it is at least the coverage radius from every older node. The set of
   nodes is deterministic; their row order follows atomic scheduling. Not guaranteed: sources
   outside the voxel domain, in cells past the cell list, or refused by the node capacity (each is
   counted and logged as a warning).

3. New nodes get the transform of the ``node_init`` hook (identity by default; SurfelWarp blends
   the warp of the existing nodes at the new node's position: pass an object with a ``@ti.func
   node_dq(self, position)`` returning the (real wxyz, dual wxyz) vec8; it runs inside the
   sampling kernel while the node index still holds the nodes from before the call; a hook that
   also has a ``@ti.func func_blend_range(self, first)`` is called instead, once, after the
   call's nodes ``first..count-1`` are appended, to write their transforms with its own
   top-level loops, as ``tifusion.surfel_fusion.BlendedNodeInit`` does). Their live
   position is their reference position, their on-body flag the source surfel's.

Node queries. On the CPU they run on the node index (a ``PointHashGrid`` over the node positions,
owned by a ``BodyKNN``), rebuilt after every call that added nodes. On CUDA (``node_scan``) the
sampler's coverage and spacing tests and the surfel → node KNN of a growth call's rows scan the
nodes instead — a graph of ~1000 nodes is cheaper to scan than the index is to rebuild (22
device tasks) — with the same results, and the index is rebuilt only when something needs it
(``ensure_index``: a KNN of more rows than the scan takes, a saved state). After nodes are
added every node's edges are recomputed (``update_edges``): its 8 nearest other
nodes closer than ``max_edge_length`` (20 cm), exact, ties to the smaller index — on the CPU by a
ring search on that grid; on CUDA by a parallel scan (``edge_scan``): one thread per (node,
chunk of the nodes) keeps the chunk's 8 nearest, one thread per node merges the chunks' lists.
The ring search's time is its slowest thread's: a node with fewer than 8 others near it searches
out to ``max_edge_length`` (~5000 grid cells at 20 cm and r_node cells), 0.3–0.6 ms on an H100
for a graph of ~900 nodes; the scan gives the same 8 nodes in the same order (bitwise where
both kernels compute a distance alike: on CUDA the compiler may contract its multiply-adds
differently in the two, which can only reorder ties closer than float32 rounding). Surfel →
node neighbours (``update_surfel_nodes``) are the exact 4 nearest nodes of a surfel row range
(``BodyKNN.query_range`` on the index, or ``query_range_scan``), reweighted
w_k = exp(−d_k²/(2 r_node²)), normalised.
"""

import dataclasses
import logging
import math
import os

import taichi as ti
from tifusion.fields import sparse
from tifusion.fields.oriented import data_oriented
from tifusion.fields.graph import (DQ_IDENTITY, NODE_NEIGHBOURS, VOXEL_ACCEPTED, VOXEL_REJECTED,
                                   VOXEL_UNDECIDED)

from taichi.lang import impl as _ti_impl

from .knn import BodyKNN, KNNOptions, ti_insert_k

log = logging.getLogger("tifusion.graph_build")

# Coordinates (metres) beyond this are not sampled: they would overflow the voxel coordinates.
MAX_COORD_M = 1.0e4

# A finite stand-in for "no bound" (fast math may fold comparisons with inf).
_NO_BOUND = 1.0e30

# Relative shrink of the ring search's stop bound (squared f32 distances carry ~1e-7 error).
_BOUND_REL_SHRINK = 1e-6

# Slack of the voxel box pruning, absolute metres and relative to the coordinate magnitude.
_VOXEL_SLACK_ABS_M = 1e-6
_VOXEL_SLACK_REL = 4e-7

# The identity transform as Python floats (a compile-time constant of the kernels).
_DQ_IDENTITY = [float(x) for x in DQ_IDENTITY]

# Counters of the last sampling call (``GraphBuilder.stats``).
#: Chunks of the nodes that the edge scan's threads split a node's search into (its scratch is
#: the sampler's surfel-capacity ``_source``: fewer chunks where that is smaller).
EDGE_SCAN_CHUNKS = 8

STAT_NAMES = ("sources", "out_of_domain", "candidates", "rejected_by_existing", "cells_dropped",
              "accepted", "appended")
_ST_SOURCES, _ST_OUT_OF_DOMAIN, _ST_CANDIDATES, _ST_REJECTED_EXISTING, _ST_CELLS_DROPPED, \
    _ST_ACCEPTED, _ST_APPENDED = range(len(STAT_NAMES))


@dataclasses.dataclass
class GraphBuildOptions:
    """Options of the graph builder (passed to the kernels at every call: no recompile)."""

    voxel_factor: float = 0.7
    """Voxel edge of the node sampling, in units of r_node (SurfelWarp: 0.7)."""

    spacing_factor: float = 0.85
    """Minimum distance between nodes, in units of r_node (SurfelWarp: 0.85). At most
    2 · voxel_factor (the parallel greedy's conflicts must stay within ±2 voxels)."""

    coverage_factor: float = 1.0
    """A surfel seeds new nodes when no node is closer than this, in units of r_node
    (SurfelWarp: 1)."""

    max_edge_length: float = 0.20
    """Metres. Graph edges are the 8 nearest other nodes closer than this."""

    source_on_body: int = -1
    """Which surfels may seed nodes: -1 all, 0 far-body only, 1 on-body only."""

    index_cell_factor: float | None = 1.0
    """Cell edge of the node index grid, in units of r_node; None lets PointHashGrid pick it
    from the nodes' extent."""

    def validate(self) -> "GraphBuildOptions":
        """Raise ValueError on an out-of-range option; return self."""
        for name in ("voxel_factor", "spacing_factor", "coverage_factor", "max_edge_length"):
            v = getattr(self, name)
            if not (v > 0.0 and math.isfinite(v)):
                raise ValueError(f"GraphBuildOptions.{name} must be finite and > 0, not {v}")
        if self.spacing_factor > 2.0 * self.voxel_factor:
            raise ValueError(f"GraphBuildOptions.spacing_factor ({self.spacing_factor}) must be at most "
                             f"2 · voxel_factor ({2.0 * self.voxel_factor})")
        if self.source_on_body not in (-1, 0, 1):
            raise ValueError(f"GraphBuildOptions.source_on_body must be -1, 0 or 1, not {self.source_on_body}")
        c = self.index_cell_factor
        if c is not None and not (c > 0.0 and math.isfinite(c)):
            raise ValueError(f"GraphBuildOptions.index_cell_factor must be > 0 or None, not {c}")
        return self

    def coverage_bound(self) -> float:
        """Guaranteed distance from a sampled surfel to its nearest node, in units of r_node."""
        return max(math.sqrt(3.0) * self.voxel_factor + self.spacing_factor, self.coverage_factor)


@data_oriented
class IdentityNodeInit:
    """The default ``node_init`` hook: every new node starts at the identity transform."""

    @ti.func
    def node_dq(self, position):
        """(real wxyz, dual wxyz) of the identity, whatever the position (metres)."""
        return ti.Vector(_DQ_IDENTITY, dt=ti.f32)


# ---------------------------------------------------------------------------- device helpers


@ti.func
def _func_xyz(v):
    return ti.Vector([v[0], v[1], v[2]])


@ti.func
def _func_valid_position(p):
    """True for finite coordinates within MAX_COORD_M (exponent bits: safe under fast math)."""
    ok = True
    for a in ti.static(range(3)):
        if (ti.bit_cast(p[a], ti.i32) & 0x7F800000) == 0x7F800000 or ti.abs(p[a]) > MAX_COORD_M:
            ok = False
    return ok


@ti.func
def _func_sub_offset(t):
    """Offset (ivec3 in {0,1}³) of sub-voxel t = x + 2y + 4z of a 2×2×2 cell."""
    return ti.Vector([t & 1, (t >> 1) & 1, (t >> 2) & 1])


@ti.func
def _func_any_within(grid: ti.template(), q, radius):
    """1 when some point of the grid is closer than ``radius`` (metres) to q, else 0."""
    found = 0
    if grid.count[None] > 0:
        h = grid.cell_size[None]
        o = grid.origin[None]
        hi = grid.cell_hi[None]
        top = ti.cast(hi, ti.f32) + 1.0
        reach = radius + grid.bound_slack[None]
        lo_c = ti.math.clamp(ti.cast(ti.floor(ti.math.clamp((q - reach - o) / h, -1.0, top)), ti.i32), 0, hi)
        hi_c = ti.math.clamp(ti.cast(ti.floor(ti.math.clamp((q + reach - o) / h, -1.0, top)), ti.i32), 0, hi)
        r2 = radius * radius
        for cz in range(lo_c[2], hi_c[2] + 1):
            for cy in range(lo_c[1], hi_c[1] + 1):
                for cx in range(lo_c[0], hi_c[0] + 1):
                    if found == 0:
                        c = ti.Vector([cx, cy, cz])
                        n = grid.cell_count[c]
                        st = grid.cell_start[c]
                        for u in range(st, st + n):
                            d = grid.sorted_position[u] - q
                            if d.dot(d) < r2:
                                found = 1
    return found


@ti.func
def _func_any_node_within(grid: ti.template(), graph: ti.template(), scan: ti.template(), q, radius):
    """``_func_any_within`` on the node index (``scan`` 0) or by a scan of the graph's nodes
    (``scan`` 1: the same answer, the same float32 test, with no index). ``scan`` is static."""
    found = 0
    if ti.static(scan == 0):
        found = _func_any_within(grid, q, radius)
    else:
        r2 = radius * radius
        n = graph.count[None]
        k = 0
        while k < n and found == 0:
            d = graph.ref_pos[k] - q
            if d.dot(d) < r2:
                found = 1
            k += 1
    return found


@ti.func
def _func_shell_offset(r, t):
    """Offset of entry t of the cells at Chebyshev distance exactly r (24 r² + 2 of them, 1 for
    r = 0): the two z faces, then the two y faces without their z rims, then the x faces."""
    off = ti.Vector([0, 0, 0])
    if r > 0:
        s = 2 * r + 1
        m = s - 2
        if t < 2 * s * s:
            rem = t % (s * s)
            off = ti.Vector([rem % s - r, rem // s - r, r if t >= s * s else -r])
        elif t < 2 * s * s + 2 * s * m:
            u = t - 2 * s * s
            rem = u % (s * m)
            off = ti.Vector([rem % s - r, r if u >= s * m else -r, rem // s - r + 1])
        else:
            u = t - 2 * s * s - 2 * s * m
            rem = u % (m * m)
            off = ti.Vector([r if u >= m * m else -r, rem % m - r + 1, rem // m - r + 1])
    return off


@ti.func
def _func_outside_bound(grid: ti.template(), q, cc, r):
    """Lower bound (metres) on the distance from q to any grid point outside the cells within
    Chebyshev distance r of cell cc (the faces of that block on the sides where occupied cells
    remain); _NO_BOUND once the block covers the whole occupied range."""
    h = grid.cell_size[None]
    o = grid.origin[None]
    hi = grid.cell_hi[None]
    bound = _NO_BOUND
    for a in ti.static(range(3)):
        if cc[a] + r < hi[a]:
            bound = ti.min(bound, ti.max(o[a] + ti.cast(cc[a] + r + 1, ti.f32) * h - q[a], 0.0))
        if cc[a] - r > 0:
            bound = ti.min(bound, ti.max(q[a] - (o[a] + ti.cast(cc[a] - r, ti.f32) * h), 0.0))
    return bound


@ti.func
def _func_nearest_others(grid: ti.template(), q, self_index, max_d2):
    """The NODE_NEIGHBOURS nearest grid points to q other than ``self_index``, closer than
    sqrt(max_d2) metres: indices (ivec8, nearest first, ties by smaller index, -1 padding)."""
    best_i, _ = ti_grid_nearest_k(grid, q, self_index, max_d2, NODE_NEIGHBOURS)
    return best_i


@ti.func
def ti_grid_nearest_k(grid: ti.template(), q, self_index, max_d2, K: ti.template()):
    """The K nearest grid points to q other than ``self_index`` (−1: none excluded), closer than
    sqrt(max_d2) metres: (indices ivecK, nearest first, ties by smaller index, −1 padding; their
    squared distances vecK f32, m², ``max_d2`` in the padding).

    Ring search: scan the cells at Chebyshev distance r = 0, 1, ... from q's cell (skipping cells
    whose box is farther than the current worst), and stop once nothing outside the rings can
    beat the worst kept distance (which starts at max_d2) — or once the rings cover every
    occupied cell, so an unbounded search (max_d2 huge) is exact too.
    """
    best_d2 = ti.Vector([max_d2] * K, dt=ti.f32)
    best_i = ti.Vector([-1] * K, dt=ti.i32)
    if grid.count[None] > 0:
        h = grid.cell_size[None]
        o = grid.origin[None]
        hi = grid.cell_hi[None]
        slack = grid.bound_slack[None]
        top = ti.cast(hi, ti.f32) + 1.0
        cc = ti.math.clamp(ti.cast(ti.floor(ti.math.clamp((q - o) / h, -1.0, top)), ti.i32), 0, hi)
        r = 0
        done = 0
        while done == 0:
            n_shell = 1
            if r > 0:
                n_shell = 24 * r * r + 2
            for t in range(n_shell):
                c = cc + _func_shell_offset(r, t)
                if (c >= 0).all() and (c <= hi).all():
                    lo = o + ti.cast(c, ti.f32) * h
                    gap = ti.max(ti.max(lo - q, q - (lo + h)), 0.0)
                    gap = ti.max(gap - slack, 0.0)
                    if gap.dot(gap) <= best_d2[K - 1]:
                        n = grid.cell_count[c]
                        st = grid.cell_start[c]
                        for u in range(st, st + n):
                            j = grid.sorted_index[u]
                            d = grid.sorted_position[u] - q
                            d2 = d.dot(d)
                            if j != self_index and d2 < max_d2:
                                ti_insert_k(best_d2, best_i, d2, j, K)
            bound = _func_outside_bound(grid, q, cc, r)
            safe = bound * (1.0 - _BOUND_REL_SHRINK) - slack
            if bound >= _NO_BOUND or (safe > 0.0 and best_d2[K - 1] < safe * safe):
                done = 1
            r += 1
    return best_i, best_d2


# ---------------------------------------------------------------------------- the builder


@data_oriented
class GraphBuilder:
    """Samples, grows and connects a ``DeformationGraph`` from a ``Surfels`` container.

    Typical use (first frame, then every frame after fusion appended surfels)::

        builder = GraphBuilder(surfels, graph)
        builder.initialise()                         # sample all surfels, edges, skinning
        ...
        start, n = surfels.last_append_range()
        builder.grow(start, n)                       # nodes where the new surfels are uncovered

    The node index must describe the graph's current nodes: the builder keeps it so after its
    own changes (with ``node_scan``, lazily: ``ensure_index``); after changing the graph
    elsewhere (``from_numpy``, a reset), call ``build_index``. A sampling call after such a
    change without it (detected by the node count) raises.

    Host reads: each sampling call reads one small result vector (which also gives the node
    count the index rebuild needs) and, when nodes were added, r_node for the index cell size;
    ``update_edges`` and the kernels of ``update_surfel_nodes`` read nothing. With the node and
    edge scans a growth call can leave its read for later (``grow(..., defer=True)``, then
    ``finish_pending``): the edges then follow on the device, gated by the result there, and the
    new rows' node KNN scans up to a host bound (the known count plus the rows), stopping at the
    device's count — the same results as the reading call's.
    """

    def __init__(self, surfels, graph, options: "GraphBuildOptions | None" = None,
                 edge_scan: "bool | None" = None, node_scan: "bool | None" = None):
        self.surfels = surfels
        self.graph = graph
        self.options = (options or GraphBuildOptions()).validate()
        cuda = _ti_impl.current_cfg().arch == ti.cuda

        def default(name):                    # a benchmark's switch: TIFUSION_{EDGE,NODE}_SCAN=0/1
            env = os.environ.get(f"TIFUSION_{name}_SCAN")
            return (env != "0") if env else cuda

        #: node edges by the parallel scan (True) or the grid's ring search (False); None: the
        #: scan on CUDA, the ring search elsewhere (module docstring). The same edges either way.
        self.edge_scan = default("EDGE") if edge_scan is None else bool(edge_scan)
        #: the per-frame node queries — the sampler's coverage and spacing tests, the surfel →
        #: node KNN of up to ``knn.cell_parallel_capacity`` rows — by scanning the nodes, so a
        #: growth call does not rebuild the node index (True), or on the index (False); None:
        #: the scan on CUDA (either None default: ``TIFUSION_NODE_SCAN`` / ``TIFUSION_EDGE_SCAN``
        #: ``0`` or ``1`` when set). The same results either way. The index is then rebuilt only when a
        #: query needs it (``ensure_index``: a larger KNN, the ring-search edges, a saved state).
        self.node_scan = default("NODE") if node_scan is None else bool(node_scan)
        #: host-side counts: the nodes the index holds, the nodes the graph has (None: unknown).
        self._index_count = None
        self._nodes_host = None
        #: a deferred sampling call (``sample_nodes(defer=True)``) whose result is not read yet,
        #: and the host's upper bound on the node count meanwhile.
        self._pending = False
        self._nodes_bound = None
        #: ``last_counts`` of the last deferred call once read, kept when later calls replace
        #: ``last_counts``.
        self.deferred_counts = None
        # Node index for every neighbour query: a PointHashGrid of the node positions inside a
        # BodyKNN (exact 4-NN of surfels → nodes); node edges and the coverage tests scan its grid.
        self.knn = BodyKNN(graph.capacity, options=KNNOptions())
        cap = surfels.capacity
        #: (surfel cap,) i32: 1 when the surfel is a source of the current sampling call; the
        #: edge scan's per-(node, chunk) candidate lists between its two passes (scratch).
        self._source = ti.field(ti.i32, shape=cap)
        #: chunks of the edge scan: as many as its scratch holds, at most EDGE_SCAN_CHUNKS. Its
        #: candidate lists live in ``_source`` (free between sampling calls); where that holds
        #: less than one chunk's (node capacity × 8 entries) the ring search is used instead.
        per_chunk = graph.capacity * NODE_NEIGHBOURS
        self.edge_chunks = max(1, min(EDGE_SCAN_CHUNKS, cap // per_chunk))
        self.edge_scan = self.edge_scan and cap >= per_chunk
        #: (surfel cap,) ivec3 i32: the source's voxel (world coordinates, then local).
        self._voxel = ti.Vector.field(3, ti.i32, shape=cap, layout=ti.Layout.SOA)
        #: () f32, metres: spacing and coverage radii of the current call.
        self._spacing = ti.field(ti.f32, shape=())
        self._coverage = ti.field(ti.f32, shape=())
        #: (len(STAT_NAMES),) i32: counters of the last sampling call.
        self._stats = ti.field(ti.i32, shape=len(STAT_NAMES))
        #: () ivec8 i32: (first new node, node count after, index stale, nodes refused by the
        #: capacity, cells dropped, sources out of the voxel domain, graph.dropped, 0): one host read a call.
        self._result = ti.Vector.field(8, ti.i32, shape=())
        self._identity = IdentityNodeInit()

    # ------------------------------------------------------------------ host API

    def _surfel_range(self, start, count):
        start = int(start)
        if count is None:
            count = self.surfels.live_count() - start
        count = int(count)
        if start < 0 or count < 0 or start + count > self.surfels.capacity:
            raise ValueError(f"GraphBuilder: surfel rows {start}..{start + count} outside "
                             f"[0, {self.surfels.capacity}]")
        return start, count

    def build_index(self, count: int | None = None) -> int:
        """Rebuild the node index over the graph's first ``count`` nodes (default: all, a host
        read); returns the node count it holds. Also what to call after changing the graph
        outside the builder (``from_numpy``, a reset): the builder then knows its node count."""
        self.finish_pending()
        n = self.graph.node_count() if count is None else int(count)
        c = self.options.index_cell_factor
        cell = None if c is None else float(c) * float(self.graph.node_radius_host)
        self.knn.build(self.graph.ref_pos, n, cell)
        self._index_count = self._nodes_host = n
        return n

    def node_count_known(self) -> int:
        """The graph's node count as the builder last learnt it (a host read when unknown)."""
        self.finish_pending()
        if self._nodes_host is None:
            self._nodes_host = self.graph.node_count()
        return self._nodes_host

    def ensure_index(self) -> int:
        """Rebuild the node index when it does not hold the graph's nodes (``node_scan`` lets it
        fall behind); returns the node count."""
        n = self.node_count_known()
        if self._index_count != n:
            self.build_index(n)
        return n

    def index_loaded(self, count: int) -> None:
        """The node index and the graph were restored (``from_numpy``) holding ``count`` nodes."""
        self.discard_pending()
        self._index_count = self._nodes_host = int(count)

    def discard_pending(self) -> None:
        """Forget a deferred sampling call's result unread (the graph is being replaced)."""
        self._pending = False
        self._nodes_bound = None

    def can_defer(self, count: int) -> bool:
        """True when a growth call over ``count`` surfel rows can leave its result unread
        (``sample_nodes(defer=True)``): the node scan and the edge scan are on and the rows'
        node KNN fits one scan."""
        return self.node_scan and self.edge_scan and self.knn.scan_fits(count)

    @property
    def pending(self) -> bool:
        """A deferred sampling call's result is still unread (``finish_pending``)."""
        return self._pending

    def finish_pending(self):
        """Read a deferred sampling call's result (one host read) and act on it as
        ``sample_nodes`` does: ``last_counts``, the warnings, the error for a graph changed
        behind the builder. Returns ``(first, n_new)``, or None when nothing was pending."""
        if not self._pending:
            return None
        self._pending = False
        self._nodes_bound = None
        out = self._take_result(edges_done=True)
        self.deferred_counts = self.last_counts
        return out

    def sample_nodes(self, start: int = 0, count: int | None = None, node_init=None, defer: bool = False):
        """Sample nodes among surfel rows ``start..start+count-1`` (default: to the live count)
        that no node covers yet; append them, rebuild the index, recompute every node's edges.

        Returns ``(first, n_new)``: the new nodes are rows ``first..first+n_new-1``. With
        ``defer`` (``can_defer``: the node and edge scans on), nothing is read: the edges are
        recomputed on the device when nodes were added, the call returns None, and its result is
        read by ``finish_pending`` — called by every later method that needs it, so a frame's
        host can queue the next work while the device samples.
        """
        start, count = self._surfel_range(start, count)
        self.finish_pending()
        if defer and not self.can_defer(count):
            raise ValueError("GraphBuilder.sample_nodes: defer needs node_scan, edge_scan and at most "
                             f"{self.knn.cell_parallel_capacity} rows ({count} given)")
        opt = self.options.validate()
        known = -1 if self._nodes_host is None else int(self._nodes_host)
        self._kernel_sample(start, count, float(opt.voxel_factor), float(opt.spacing_factor),
                            float(opt.coverage_factor), int(opt.source_on_body), int(self.node_scan),
                            known, node_init or self._identity)
        if defer:
            # the edges follow on the device when nodes were added; the result waits for
            # finish_pending (the next call that needs it, or the caller's)
            self.update_edges(_gated=True)
            self._pending = True
            cap = int(self.graph.capacity)
            self._nodes_bound = cap if known < 0 else min(cap, known + count)
            self._nodes_host = None
            return None
        return self._take_result(edges_done=False)

    def _take_result(self, edges_done: bool):
        """The sampling call's one host read and what follows from it (``sample_nodes``)."""
        first, after, stale, refused, cells_dropped, outside, dropped_total, _ = (
            int(x) for x in self._result.to_numpy())
        self._nodes_host = after
        #: (node count, graph.dropped) after the last sampling call (from its one read).
        self.last_counts = (after, dropped_total)
        if stale:
            self._nodes_host = None
            raise RuntimeError("GraphBuilder.sample_nodes: the node index does not match the graph's node "
                               "count (the graph changed outside the builder): call build_index() first")
        if refused or cells_dropped or outside:
            log.warning("GraphBuilder: %d nodes refused by the graph capacity (%d), %d sampling cells past "
                        "the cell capacity, %d surfels outside the voxel domain; their surfels may stay "
                        "uncovered", refused, self.graph.capacity, cells_dropped, outside)
        if after > first and not edges_done:
            if not self.node_scan:
                self.build_index(after)
            elif not self.edge_scan:
                self.ensure_index()           # the ring search needs the index
            self.update_edges()
        return first, after - first

    def initialise(self, start: int = 0, count: int | None = None, node_init=None) -> int:
        """First frame: clear the graph, sample it from surfel rows ``start..start+count-1``,
        connect it and compute those surfels' node neighbours. Returns the node count."""
        self.finish_pending()
        self.graph.clear()
        self.build_index(0)
        _, n = self.sample_nodes(start, count, node_init)
        self.update_surfel_nodes(start, count)
        return n

    def grow(self, start: int, count: int, node_init=None, update_surfels: bool = True, defer: bool = False):
        """Growth after fusion appended rows ``start..start+count-1``: nodes where they are
        uncovered, new edges, and (``update_surfels``) those rows' node neighbours. Returns
        ``(first, n_new)``; with ``defer`` (``can_defer(count)``) None, read nothing: the result
        comes from ``finish_pending``."""
        out = self.sample_nodes(start, count, node_init, defer=defer)
        if update_surfels:
            self.update_surfel_nodes(start, count)
        return out

    def update_edges(self, chunks: int | None = None, _gated: bool = False) -> None:
        """Every node's 8 nearest other nodes closer than ``max_edge_length`` (one launch;
        ``edge_scan`` picks the way, not the result). With the scan, ``chunks`` (1 to
        ``edge_chunks``, default ``edge_chunks``) splits each node's search. Clobbers the
        sampler's scratch. ``_gated`` (a deferred sampling call's): only when that call added
        nodes, decided on the device."""
        max_d2 = float(self.options.max_edge_length) ** 2
        if self.edge_scan:
            n_ch = self.edge_chunks if chunks is None else int(chunks)
            if not 1 <= n_ch <= self.edge_chunks:
                raise ValueError(f"GraphBuilder.update_edges: chunks must be 1..{self.edge_chunks}, not {chunks}")
            self._kernel_node_edges_scan(max_d2, n_ch, int(_gated))
        else:
            self._kernel_node_edges(max_d2)

    def update_surfel_nodes(self, start: int = 0, count: int | None = None) -> None:
        """4 nearest nodes and Gaussian weights of surfel rows ``start..start+count-1``.

        Two launches: the exact KNN of the reference positions (read in place from their vec4
        records; by a scan of the nodes with ``node_scan`` where it fits, else on the index),
        then the weights. Clobbers the surfels' ``scratch_*`` fields.
        """
        start, count = self._surfel_range(start, count)
        if count == 0:
            return
        s = self.surfels
        if self.node_scan and self.knn.scan_fits(count):
            # with a deferred sampling call the node count is on the device only: scan up to the
            # host's bound and stop at the device's count
            n, on_device = ((self._nodes_bound, self.graph.count) if self._pending
                            else (self.node_count_known(), None))
            self.knn.query_range_scan(self.graph.ref_pos, n, s.ref_pos_conf, start, count, s.node_ids,
                                      s.node_weights, s.scratch_dist, s.scratch_flag, count_field=on_device)
        else:
            if self.node_scan:
                self.ensure_index()
            self.knn.query_range(s.ref_pos_conf, start, count, s.node_ids, s.node_weights, s.scratch_dist,
                                 s.scratch_flag)
        self._kernel_node_weights(start, count)

    def stats(self) -> dict:
        """Counters of the last sampling call (host reads): STAT_NAMES, plus ``cells``."""
        v = self._stats.to_numpy()
        out = {name: int(v[k]) for k, name in enumerate(STAT_NAMES)}
        out["cells"] = int(self.graph.n_cells[None])
        return out

    # ------------------------------------------------------------------ kernels

    @ti.kernel
    def _kernel_sample(self, start: ti.i32, count: ti.i32, voxel_factor: ti.f32, spacing_factor: ti.f32,
                       coverage_factor: ti.f32, source_on_body: ti.i32, scan: ti.template(), known: ti.i32,
                       node_init: ti.template()):
        """Node sampling among surfel rows start..start+count-1 (see the module docstring);
        ``scan`` 1 (a template value: each compiles only its own tests): the coverage and spacing
        tests scan the nodes (the index may be stale), and
        the call is refused as stale when the graph's node count is not ``known`` (the builder's
        count; −1: unknown) — with the index, when it is not the index's."""
        s = self.surfels
        g = self.graph
        grid = self.knn.grid
        NV = ti.static(g.voxel_cells_per_axis)
        B = ti.static(g.voxel_block_size)
        CAP = ti.static(s.capacity)
        CELLS = ti.static(g.cell_capacity)
        # Surfel loops run over the static capacity with a guard (a runtime bound would add a
        # serial task, one more GPU launch, per loop).
        #
        # 1. Clear the voxel grid: leaf bits, then blocks (their memory comes back zeroed).
        for I in ti.grouped(g.voxel_snode):
            ti.deactivate(g.voxel_snode, I)
        for Bk in ti.grouped(g.voxel_block_snode):
            sparse.ti_clear_claim(g._voxel_claim, Bk, NV // B)
            ti.deactivate(g.voxel_block_snode, Bk)

        # 2. Runtime scalars.
        r_node = g.node_radius[None]
        g.voxel_size[None] = voxel_factor * r_node
        self._spacing[None] = spacing_factor * r_node
        self._coverage[None] = coverage_factor * r_node
        g.voxel_base[None] = ti.Vector([2147483647, 2147483647, 2147483647])
        g.n_cells[None] = 0
        for k in ti.static(range(len(STAT_NAMES))):
            self._stats[k] = 0
        stale = 0
        if ti.static(scan == 0):
            if grid.count[None] != g.count[None]:
                stale = 1
        else:
            if known >= 0 and known != g.count[None]:
                stale = 1
        self._result[None] = ti.Vector([g.count[None], g.count[None], stale, 0, 0, 0, 0, 0])

        # 3. Sources: valid, of the requested kind, farther than the coverage radius from every
        #    node; their world voxel and the lowest one.
        for i in range(CAP):
            if start <= i and i < start + count:
                src = 0
                p = _func_xyz(s.ref_pos_conf[i])
                if self._result[None][2] == 0 and _func_valid_position(p) and (
                        source_on_body < 0 or s.on_body[i] == source_on_body):
                    if _func_any_node_within(grid, g, scan, p, self._coverage[None]) == 0:
                        src = 1
                        wv = ti.cast(ti.floor(p / g.voxel_size[None]), ti.i32)
                        self._voxel[i] = wv
                        ti.atomic_min(g.voxel_base[None], wv)
                        ti.atomic_add(self._stats[_ST_SOURCES], 1)
                self._source[i] = src
        # The domain starts at an even voxel so that 2×2×2 cells tile the world lattice.
        base = g.voxel_base[None]
        g.voxel_base[None] = base - (base & 1)

        # 4. Local voxels, domain check, one activation per pointer block (when many threads
        #    activate one block through their writes, each finding it empty takes its lock).
        #    Taichi 1.7 warns "Field index ... not int32" compiling ti.activate; the indices are
        #    i32 and the warning is harmless (see PointHashGrid).
        for i in range(CAP):
            if start <= i and i < start + count and self._source[i] == 1:
                v = self._voxel[i] - g.voxel_base[None]
                if (v >= 0).all() and (v < NV).all():
                    self._voxel[i] = v
                    b = v // B
                    if sparse.ti_claim_block(g._voxel_claim, b, NV // B) == 1:
                        ti.activate(g.voxel_block_snode, b)
                else:
                    self._source[i] = 0
                    ti.atomic_add(self._stats[_ST_OUT_OF_DOMAIN], 1)

        # 5. Each voxel's candidate: largest (inverted squared distance to the centre) << 32 |
        #    (CAP - row), i.e. nearest the centre, ties to the smaller row. Keys are > 0, so an
        #    occupied voxel has key != 0.
        for i in range(CAP):
            if start <= i and i < start + count and self._source[i] == 1:
                v = self._voxel[i]
                centre = (ti.cast(v + g.voxel_base[None], ti.f32) + 0.5) * g.voxel_size[None]
                d = _func_xyz(s.ref_pos_conf[i]) - centre
                inv = 0x7FFFFFFF - ti.bit_cast(d.dot(d), ti.i32)
                key = (ti.cast(inv, ti.i64) << 32) | ti.cast(CAP - i, ti.i64)
                ti.atomic_max(g.voxel_key[v], key)

        # 6. Candidates: position, rejection by existing nodes, and one entry per occupied cell
        #    in the cell list (written by the cell's first occupied sub-voxel).
        for i in range(CAP):
            if start <= i and i < start + count and self._source[i] == 1:
                v = self._voxel[i]
                key = g.voxel_key[v]
                if key - ((key >> 32) << 32) == CAP - i:
                    p = _func_xyz(s.ref_pos_conf[i])
                    g.voxel_pos[v] = p
                    g.voxel_src[v] = i
                    state = VOXEL_UNDECIDED
                    if _func_any_node_within(grid, g, scan, p, self._spacing[None]) != 0:
                        state = VOXEL_REJECTED
                        ti.atomic_add(self._stats[_ST_REJECTED_EXISTING], 1)
                    g.voxel_state[v] = state
                    ti.atomic_add(self._stats[_ST_CANDIDATES], 1)
                    cell = v // 2
                    sub = (v[0] & 1) + 2 * (v[1] & 1) + 4 * (v[2] & 1)
                    leader = 1
                    for t in range(8):
                        if t < sub and g.voxel_key[2 * cell + _func_sub_offset(t)] != 0:
                            leader = 0
                    if leader == 1:
                        k = ti.atomic_add(g.n_cells[None], 1)
                        if k < CELLS:
                            g.cell_list[k] = cell
                        else:
                            ti.atomic_add(self._stats[_ST_CELLS_DROPPED], 1)

        # 7. The spacing rule, one colour of cells after another (see the module docstring).
        for colour in ti.static(range(8)):
            for t in range(CELLS):
                if t < g.n_cells[None]:
                    cell = g.cell_list[t]
                    if (cell[0] & 1) + 2 * (cell[1] & 1) + 4 * (cell[2] & 1) == colour:
                        self._func_decide_cell(cell)

        # 8. Append the accepted candidates as nodes.
        for t in range(CELLS):
            if t < g.n_cells[None]:
                cell = g.cell_list[t]
                for sub in range(8):
                    u = 2 * cell + _func_sub_offset(sub)
                    if g.voxel_key[u] != 0 and g.voxel_state[u] == VOXEL_ACCEPTED:
                        ti.atomic_add(self._stats[_ST_ACCEPTED], 1)
                        k = g._func_append()
                        if k >= 0:
                            ti.atomic_add(self._stats[_ST_APPENDED], 1)
                            p = g.voxel_pos[u]
                            g.ref_pos[k] = p
                            g.live_pos[k] = p
                            if ti.static(hasattr(node_init, "func_blend_range")):
                                g.dq[k] = ti.Vector(_DQ_IDENTITY, dt=ti.f32)      # blended below
                            else:
                                g.dq[k] = node_init.node_dq(p)
                            g.neighbours[k] = ti.Vector([-1] * NODE_NEIGHBOURS, dt=ti.i32)
                            g.on_body[k] = s.on_body[g.voxel_src[u]]
        # 9. A hook with a range pass (BlendedNodeInit) initialises the appended nodes in parallel.
        if ti.static(hasattr(node_init, "func_blend_range")):
            node_init.func_blend_range(self._result[None][0])
        self._result[None][1] = g.count[None]
        self._result[None][3] = self._stats[_ST_ACCEPTED] - self._stats[_ST_APPENDED]
        self._result[None][4] = self._stats[_ST_CELLS_DROPPED]
        self._result[None][5] = self._stats[_ST_OUT_OF_DOMAIN]
        self._result[None][6] = g.dropped[None]

    @ti.func
    def _func_decide_cell(self, cell):
        """Decide the undecided candidates of one 2×2×2 cell in sub-voxel order: accepted unless
        an accepted candidate within ±2 voxels is closer than the spacing."""
        g = self.graph
        NV = ti.static(g.voxel_cells_per_axis)
        h = g.voxel_size[None]
        base = g.voxel_base[None]
        s2 = self._spacing[None] * self._spacing[None]
        for sub in range(8):
            u = 2 * cell + _func_sub_offset(sub)
            if g.voxel_key[u] != 0 and g.voxel_state[u] == VOXEL_UNDECIDED:
                p = g.voxel_pos[u]
                slack = _VOXEL_SLACK_ABS_M + _VOXEL_SLACK_REL * ti.abs(p).max()
                conflict = 0
                for o in range(125):
                    w = u + ti.Vector([o % 5 - 2, (o // 5) % 5 - 2, o // 25 - 2])
                    if conflict == 0 and (w >= 0).all() and (w < NV).all():
                        # The voxel's box against the spacing first (no memory access).
                        lo = ti.cast(w + base, ti.f32) * h
                        gap = ti.max(ti.max(lo - p, p - (lo + h)), 0.0)
                        gap = ti.max(gap - slack, 0.0)
                        if gap.dot(gap) < s2 and g.voxel_state[w] == VOXEL_ACCEPTED:
                            d = g.voxel_pos[w] - p
                            if d.dot(d) < s2:
                                conflict = 1
                g.voxel_state[u] = VOXEL_REJECTED if conflict == 1 else VOXEL_ACCEPTED

    @ti.kernel
    def _kernel_node_edges(self, max_d2: ti.f32):
        """Every live node's NODE_NEIGHBOURS nearest other nodes closer than sqrt(max_d2) m."""
        g = self.graph
        for k in range(g.capacity):
            if k < g.count[None]:
                g.neighbours[k] = _func_nearest_others(self.knn.grid, g.ref_pos[k], k, max_d2)

    @ti.kernel
    def _kernel_node_edges_scan(self, max_d2: ti.f32, n_chunks: ti.i32, gated: ti.i32):
        """``_kernel_node_edges`` by the parallel scan: thread (chunk c, node k) keeps the 8
        nearest of nodes [c·L, (c+1)·L) other than k closer than sqrt(max_d2) (L = ⌈n / chunks⌉;
        consecutive threads are consecutive nodes of one chunk, so a warp reads the same node);
        then thread k merges its chunks' lists in chunk order, the distances
        recomputed (the same float expression, so the same values). Lists in ``_source``.
        ``gated`` 1: only when the last sampling call added nodes (its result, on the device)."""
        g = self.graph
        K = ti.static(NODE_NEIGHBOURS)
        MCH = ti.static(self.edge_chunks)
        CAPN = ti.static(g.capacity)
        for t in range(MCH * CAPN):
            c = t // CAPN
            k = t % CAPN
            n = g.count[None]
            if gated != 0 and self._result[None][1] <= self._result[None][0]:
                n = 0
            NCH = n_chunks
            L = (n + NCH - 1) // NCH
            if c < NCH and k < n and c * L < n:
                q = g.ref_pos[k]
                best_d2 = ti.Vector([max_d2] * K, dt=ti.f32)
                best_i = ti.Vector([-1] * K, dt=ti.i32)
                for j in range(c * L, ti.min((c + 1) * L, n)):
                    d = g.ref_pos[j] - q
                    d2 = d.dot(d)
                    if j != k and d2 < max_d2:
                        ti_insert_k(best_d2, best_i, d2, j, K)
                for w in ti.static(range(K)):
                    self._source[(k * NCH + c) * K + w] = best_i[w]
        for k in range(CAPN):
            n = g.count[None]
            if gated != 0 and self._result[None][1] <= self._result[None][0]:
                n = 0
            if k < n:
                NCH = n_chunks
                L = (n + NCH - 1) // NCH
                q = g.ref_pos[k]
                best_d2 = ti.Vector([max_d2] * K, dt=ti.f32)
                best_i = ti.Vector([-1] * K, dt=ti.i32)
                for c in range(NCH):
                    if c * L < n:
                        for w in ti.static(range(K)):
                            j = self._source[(k * NCH + c) * K + w]
                            if j >= 0:
                                d = g.ref_pos[j] - q
                                ti_insert_k(best_d2, best_i, d.dot(d), j, K)
                g.neighbours[k] = best_i

    @ti.kernel
    def _kernel_node_weights(self, start: ti.i32, count: ti.i32):
        """Skinning weights exp(-d²/(2 r_node²)) of the KNN's nodes, normalised, for the rows.

        Computed relative to the nearest node, exp(-(d_k² - d_0²)/(2 r_node²)), which normalises
        to the same weights and cannot underflow to an all-zero row for a far surfel (plain f32
        exp(-d²/(2 r²)) is 0 beyond ~13 r_node, 33 cm). Far from every node the weights are
        ill-conditioned in f32 all the same: relative error about 1e-7 · d²/(2 r_node²).
        """
        s = self.surfels
        g = self.graph
        for i in range(s.capacity):
            if start <= i and i < start + count:
                r = g.node_radius[None]
                inv_2r2 = 0.5 / (r * r)
                ids = s.node_ids[i]
                p = _func_xyz(s.ref_pos_conf[i])
                d2 = ti.Vector([0.0, 0.0, 0.0, 0.0])
                for j in ti.static(range(4)):
                    if ids[j] >= 0:
                        d = g.ref_pos[ids[j]] - p
                        d2[j] = d.dot(d)
                w = ti.Vector([0.0, 0.0, 0.0, 0.0])
                w_sum = 0.0
                for j in ti.static(range(4)):
                    if ids[j] >= 0:
                        w[j] = ti.exp(-(d2[j] - d2[0]) * inv_2r2)
                        w_sum += w[j]
                if w_sum > 0.0:
                    w /= w_sum
                s.node_weights[i] = w
