"""Body KNN: the 4 nearest body vertices of every surfel, their blend weights and on-body flag.

Each query (a surfel position) scans the cells of a ``PointHashGrid`` around it, nearest first,
until no unvisited cell can hold a point closer than its 4th best neighbour; queries that rings
0..max_rings cannot settle fall back to an exact scan of all points. One kernel launch per query
call and no host read, so the pipeline can run it every frame on its own surfel fields::

    knn = BodyKNN(point_capacity=6890, options=KNNOptions())
    out = KNNOutputs(capacity=max_surfels)
    knn.build(body_vertices, 6890)                 # once per frame, after the body pass
    knn.query(surfels.position, n_surfels, *out.fields())
    knn.query_range(surfels.position, first_new, n_new, *out.fields())   # appended surfels only

Results, per query row i (index into the query field):

- ``indices[i]`` (4,) i32: point indices ordered by distance (ties by smaller index), -1 padding;
- ``weights[i]`` (4,) f32: ``w_j = 1 / (d_j² + WEIGHT_EPS_M2)`` normalised over the valid slots,
  0 for padding (all 0 when no neighbour is valid);
- ``distances[i]`` (4,) f32 metres, +inf for padding;
- ``on_body[i]`` i32: 1 when the nearest distance is below ``on_body_threshold``, else 0.

Exactness contract. With ``max_distance = None`` the neighbours are the exact 4 nearest points
(fewer only when the grid holds fewer than 4 points). With ``max_distance = R`` they are the
exact nearest among the points at distance < R: slots whose neighbour would lie at distance
≥ R are padding (index -1, weight 0, distance +inf), so a query with no point closer than R
reports four padding slots and on_body 0. Either way, "exact" is up to float32 rounding of
distances (a neighbour may swap with one whose float32 distance differs by about an ulp).
"""

import dataclasses
import math
import weakref

import numpy as np
import taichi as ti
from tifusion.fields.oriented import data_oriented
from taichi.lang import impl as _ti_impl

from tifusion.fields.hashgrid import BLOCK_SIZE as HASH_BLOCK_SIZE, PointHashGrid

#: The ``shared_grid`` name of the body solvers' KNNs (first-frame fit, binding, refinement):
#: each builds its grid right before its queries, so the three share one sparse tree.
BODY_SOLVERS_GRID = "body-solvers"

# Neighbours per query: fixed (the blend and the deformation terms use 4), a compile-time size.
K_NEIGHBOURS = 4

# Rings the search's offset table covers: the largest KNNOptions.max_rings (a static size).
MAX_RINGS = 4

# Regulariser of the inverse-squared-distance weights, m²: (10 µm)². Keeps a query sitting on a
# vertex finite (weight ≈ 1 on that vertex) without moving any weight of a query ≥ 1 mm away by
# more than 1e-4 relative.
WEIGHT_EPS_M2 = 1e-10

# Relative shrink of the ring bound before the stop test, on top of the grid's absolute slack:
# squared float32 distances carry a few 1e-7 relative error.
_BOUND_REL_SHRINK = 1e-6


@dataclasses.dataclass
class KNNOptions:
    """Options of the body KNN (read at every call: changing them needs no recompile)."""

    on_body_threshold: float = 0.125
    """Metres. A query is on the body when its nearest vertex is closer than this (the reference
    work's 0.125 m)."""

    max_rings: int = 4
    """Rings of cells searched around a query's cell before the exact all-points fallback
    (rings 0..max_rings, i.e. up to a (2·max_rings+1)³ block; 0 = the query's cell only);
    at most ``MAX_RINGS``."""

    max_distance: float | None = None
    """Metres, or None. When set, neighbours at distance ≥ max_distance are reported as padding
    (index -1, weight 0, distance +inf); the search stops as soon as nothing closer can exist, so
    far queries (background surfels) cost almost nothing. None: the exact 4 nearest, always."""

    cell_parallel_max: int | None = None
    """Queries per call up to which the cell-parallel kernel runs (also bounded by BodyKNN's
    cell_parallel_capacity); 0 always runs the query-parallel one. Results are the same. None:
    4096 on a GPU, 0 on the CPU backend (its few threads are busy with one query each already,
    and splitting only adds work: 100 queries took 0.62 ms against 0.23 ms there)."""

    def validate(self) -> "KNNOptions":
        """Raise ValueError on an out-of-range option; return self."""
        if not (self.on_body_threshold >= 0.0 and math.isfinite(self.on_body_threshold)):
            raise ValueError(f"KNNOptions.on_body_threshold must be finite and >= 0, not {self.on_body_threshold}")
        if int(self.max_rings) != self.max_rings or not 0 <= self.max_rings <= MAX_RINGS:
            raise ValueError(f"KNNOptions.max_rings must be an integer in [0, {MAX_RINGS}], not {self.max_rings}")
        cpm = self.cell_parallel_max
        if cpm is not None and (int(cpm) != cpm or cpm < 0):
            raise ValueError(f"KNNOptions.cell_parallel_max must be an integer >= 0, not {self.cell_parallel_max}")
        if self.max_distance is not None and not (self.max_distance > 0.0):
            raise ValueError(f"KNNOptions.max_distance must be > 0 or None, not {self.max_distance}")
        return self


@data_oriented
class KNNOutputs:
    """Per-query KNN results, dense (capacity,) arrays, SoA; rows are query indices.

    The pipeline may keep these fields in its own surfel container instead: the query methods
    take the four fields, not this class.
    """

    def __init__(self, capacity: int):
        if _ti_impl.get_runtime().prog is None:
            raise RuntimeError("tifusion.init(arch=...) must be called before building fields")
        if capacity < 1:
            raise ValueError(f"KNNOutputs: capacity must be >= 1, not {capacity}")
        self.capacity = int(capacity)
        # indices: vec4 i32, point indices nearest first, -1 padding.
        self.indices = ti.Vector.field(K_NEIGHBOURS, ti.i32, shape=self.capacity, layout=ti.Layout.SOA)
        # weights: vec4 f32, unitless, sum 1 over valid slots (0 padding).
        self.weights = ti.Vector.field(K_NEIGHBOURS, ti.f32, shape=self.capacity, layout=ti.Layout.SOA)
        # distances: vec4 f32, metres, +inf padding.
        self.distances = ti.Vector.field(K_NEIGHBOURS, ti.f32, shape=self.capacity, layout=ti.Layout.SOA)
        # on_body: i32 0/1.
        self.on_body = ti.field(ti.i32, shape=self.capacity)

    def fields(self) -> tuple:
        """``(indices, weights, distances, on_body)``, the argument order of the query methods."""
        return self.indices, self.weights, self.distances, self.on_body

    def to_numpy(self, count: int | None = None) -> dict:
        """``dict(idx (n,4) i32, weights (n,4) f32, dist (n,4) f32 m, on_body (n,) i32)``,
        the first ``count`` rows (default all)."""
        n = self.capacity if count is None else int(count)
        return {"idx": self.indices.to_numpy()[:n], "weights": self.weights.to_numpy()[:n],
                "dist": self.distances.to_numpy()[:n], "on_body": self.on_body.to_numpy()[:n]}

    def from_numpy(self, d: dict) -> None:
        """Write rows ``0..len(d['idx'])`` from a ``to_numpy`` dict; later rows are left as they are."""
        n = len(d["idx"])
        if n > self.capacity:
            raise ValueError(f"KNNOutputs.from_numpy: {n} rows > capacity {self.capacity}")
        for name, key in (("indices", "idx"), ("weights", "weights"), ("distances", "dist"), ("on_body", "on_body")):
            field = getattr(self, name)
            full = field.to_numpy()
            full[:n] = d[key]
            field.from_numpy(full)


# ---------------------------------------------------------------------------- device helpers


def _check_rows(what: str, queries, start, count, outputs) -> tuple:
    """(start, count) as ints after checking rows start..start+count of ``queries`` and of every
    output field exist; ValueError naming the call otherwise."""
    start, count = int(start), int(count)
    end = start + count
    if start < 0 or count < 0:
        raise ValueError(f"BodyKNN.{what}: start ({start}) and count ({count}) must be >= 0")
    if end > queries.shape[0]:
        raise ValueError(f"BodyKNN.{what}: rows {start}..{end} exceed the query field ({queries.shape[0]})")
    for f in outputs:
        if end > f.shape[0]:
            raise ValueError(f"BodyKNN.{what}: rows {start}..{end} exceed an output field ({f.shape[0]})")
    return start, count


@ti.func
def _func_query(queries: ti.template(), i):
    """Query i's position (3,) metres: a vec3 field's row, or the xyz of a vec4 row (the surfels'
    position + confidence records are queried in place, not copied)."""
    v = queries[i]
    return ti.Vector([v[0], v[1], v[2]])


@ti.func
def _func_before(d2_a, i_a, d2_b, i_b):
    """True when candidate (d2_a, i_a) ranks before (d2_b, i_b): nearer, or as near and smaller index."""
    return (d2_a < d2_b) or (d2_a == d2_b and i_a < i_b)


@ti.func
def ti_insert_k(best_d2: ti.template(), best_i: ti.template(), d2, idx, K: ti.template()):
    """Insert a candidate into a sorted K-slot list (in place: nearest first, ties by smaller
    index); the last slot falls off."""
    if _func_before(d2, idx, best_d2[K - 1], best_i[K - 1]):
        best_d2[K - 1] = d2
        best_i[K - 1] = idx
        for j in ti.static(range(K - 1, 0, -1)):
            if _func_before(best_d2[j], best_i[j], best_d2[j - 1], best_i[j - 1]):
                td, ti_ = best_d2[j], best_i[j]
                best_d2[j], best_i[j] = best_d2[j - 1], best_i[j - 1]
                best_d2[j - 1], best_i[j - 1] = td, ti_


@ti.func
def _func_insert(best_d2: ti.template(), best_i: ti.template(), d2, idx):
    """Insert a candidate into the sorted 4-slot list (in place); the 4th slot falls off."""
    ti_insert_k(best_d2, best_i, d2, idx, K_NEIGHBOURS)


# Points loaded per step of a range scan: the loads of a step are independent, so one thread
# waits for one memory round trip per step instead of one per point.
_SCAN_CHUNK = 4


@ti.func
def _func_scan_range(grid: ti.template(), q, first, last, best_d2: ti.template(), best_i: ti.template()):
    """Offer points ``first..last-1`` of the grid's cell order to the list (index read lazily)."""
    t = first
    while t < last:
        d2 = ti.Vector([0.0] * _SCAN_CHUNK, dt=ti.f32)
        for u in ti.static(range(_SCAN_CHUNK)):
            if t + u < last:
                diff = grid.sorted_position[t + u] - q
                d2[u] = diff.dot(diff)
        # A runtime loop over the chunk keeps one copy of the insertion (compile time).
        for u in range(_SCAN_CHUNK):
            du = d2[0]
            for w in ti.static(range(1, _SCAN_CHUNK)):
                if u == w:
                    du = d2[w]
            if t + u < last and du <= best_d2[K_NEIGHBOURS - 1]:
                _func_insert(best_d2, best_i, du, grid.sorted_index[t + u])
        t += _SCAN_CHUNK


@ti.func
def _func_cell_range(grid: ti.template(), q, c, worst_d2):
    """(first, last) slots of cell ``c``'s points, or an empty range when the cell's box is
    already farther than ``worst_d2`` (m²) from q or the cell is empty."""
    h = grid.cell_size[None]
    lo = grid.origin[None] + ti.cast(c, ti.f32) * h
    # Distance from q to the cell's box, shrunk by the slack so rounding never prunes a cell
    # that holds a better point.
    gap = ti.max(ti.max(lo - q, q - (lo + h)), 0.0)
    gap = ti.max(gap - grid.bound_slack[None], 0.0)
    first = 0
    last = 0
    if gap.dot(gap) <= worst_d2:
        # Both reads at once (an inactive cell reads 0 and is not activated).
        n = grid.cell_count[c]
        s = grid.cell_start[c]
        if n > 0:
            first = s
            last = s + n
    return first, last


@ti.func
def _func_unvisited_bound(grid: ti.template(), q, cc, r):
    """Lower bound (metres) on the distance from q to any point outside the block of rings 0..r.

    The block is the cells within Chebyshev distance r of cell ``cc``; every point lies in the
    occupied range [0, cell_hi]. A point outside the block on axis a's upper side has cell
    coordinate ≥ cc_a + r + 1, hence position ≥ origin_a + (cc_a + r + 1)·h, hence distance ≥
    that face minus q_a (≥ 0 is all one may claim when q is past the face); likewise below.
    Sides with no occupied cell beyond the block contribute nothing. For a query inside its
    cell this is r·h plus its distance to the nearest face of its own cell. It holds for any
    ``cc``, so a query outside the occupied range (clamped to its edge cell) is covered too.
    Returns +inf once the block covers the whole occupied range.
    """
    h = grid.cell_size[None]
    o = grid.origin[None]
    hi = grid.cell_hi[None]
    bound = ti.math.inf
    for a in ti.static(range(3)):
        if cc[a] + r < hi[a]:
            bound = ti.min(bound, ti.max(o[a] + ti.cast(cc[a] + r + 1, ti.f32) * h - q[a], 0.0))
        if cc[a] - r > 0:
            bound = ti.min(bound, ti.max(q[a] - (o[a] + ti.cast(cc[a] - r, ti.f32) * h), 0.0))
    return bound


def np_offset_table(max_rings: int):
    """Cell offsets of rings 0..max_rings in visiting order, with a lower bound on their distance.

    Offsets are written relative to the query's octant: on each axis, +1 is the neighbour across
    the face the query is nearer to (the kernel multiplies by the sign of that side). A query in
    the near half of its cell is at least 0 from the near face and h/2 from the far face, so the
    points of offset d are at least ``lb(d)·h`` away, with per axis ``d - 1`` for d > 0,
    ``|d| - 1/2`` for d < 0, 0 for d = 0, combined as a Euclidean norm. Sorted by that bound
    (then ring, then lexicographically, so the order is fixed), the search may stop at the first
    entry whose bound exceeds its 4th best distance.

    Returns ``offsets`` (E, 3) i32, ``lower_bound`` (E,) f32 in cell units, ``ring`` (E,) i32
    (Chebyshev radius), ``ring_end`` (max_rings + 1,) i32: entries to scan for a runtime
    max_rings = m are ``0..ring_end[m]-1`` (skipping those with ring > m).
    """
    r = np.arange(-max_rings, max_rings + 1)
    d = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)
    per_axis = np.where(d > 0, d - 1.0, np.where(d < 0, -d - 0.5, 0.0))
    lb = np.sqrt((per_axis ** 2).sum(axis=1))
    ring = np.abs(d).max(axis=1)
    order = np.lexsort((d[:, 2], d[:, 1], d[:, 0], ring, lb))
    d, lb, ring = d[order], lb[order], ring[order]
    ring_end = np.array([np.nonzero(ring <= m)[0].max() + 1 for m in range(max_rings + 1)], np.int32)
    return d.astype(np.int32), lb.astype(np.float32), ring.astype(np.int32), ring_end


@data_oriented
class BodyKNN:
    """The 4 nearest body vertices of surfels, on a ``PointHashGrid`` rebuilt per frame.

    ``build`` snapshots the points into the grid (one launch); ``query``/``query_range`` run one
    launch each and read nothing back. Options are passed to the kernels at every call.

    Search, per query: visit the cells of rings 0..max_rings in the order of the offset table
    (``np_offset_table``), nearest octant first; skip a cell whose box is farther than the
    current 4th best, and stop at the first entry whose lower bound, or the bound on everything
    outside the rings (``_func_unvisited_bound``), exceeds it. A query the rings cannot settle
    scans all points (exact). Two early outs: with ``max_distance``, a query farther than that
    from the points' box is all padding at once; a query farther than ``max_rings`` cells from
    the box goes straight to the exact scan, which the rings could not avoid anyway.

    Two kernels, same results. Query-parallel (one thread per query) suits full frames: tens of
    thousands of threads hide the memory latency of each query's chain of cell lookups. A call
    of a few hundred queries (the surfels a frame appends) cannot hide it, and its time is one
    warp's divergent walk; the cell-parallel kernel gives each (query, cell of rings 0..1) pair
    its own thread, writing the cell's best 4 to scratch, then merges per query and goes on
    with the table from ring 2 where needed. ``query_range`` runs it when ``count`` is at most
    ``options.cell_parallel_max`` and ``cell_parallel_capacity``.
    """

    def __init__(self, point_capacity: int, options: "KNNOptions | None" = None,
                 cells_per_axis: int = 256, block_size: int = HASH_BLOCK_SIZE, cell_parallel_capacity: int = 4096,
                 shared_grid: str | None = None):
        self.options = (options or KNNOptions()).validate()
        #: ``shared_grid``: a name; the grids of the BodyKNNs given the same one share their sparse
        #: cells (``PointHashGrid(shared=...)``), for users that build before every query.
        self.grid = PointHashGrid(point_capacity, cells_per_axis=cells_per_axis, block_size=block_size,
                                  shared=shared_grid)
        offsets, lower_bound, ring, ring_end = np_offset_table(MAX_RINGS)
        n = len(offsets)
        # Static search tables, (E,) with E = (2·MAX_RINGS + 1)³, in visiting order:
        # offset vec3 i32 (octant-relative cell offset), offset_lb f32 (cell units),
        # offset_ring i32; ring_end (MAX_RINGS + 1,) i32.
        self.offset = ti.Vector.field(3, ti.i32, shape=n, layout=ti.Layout.SOA)
        self.offset_lb = ti.field(ti.f32, shape=n)
        self.offset_ring = ti.field(ti.i32, shape=n)
        self.ring_end = ti.field(ti.i32, shape=MAX_RINGS + 1)
        self.offset.from_numpy(offsets)
        self.offset_lb.from_numpy(lower_bound)
        self.offset_ring.from_numpy(ring)
        self.ring_end.from_numpy(ring_end)
        # Cell-parallel scratch, (cell_parallel_capacity · 27,) SoA: the best 4 of one query in
        # one cell of rings 0..1; split_d2 vec4 f32 m², split_index vec4 i32 (-1 none).
        self.cell_parallel_capacity = max(int(cell_parallel_capacity), 1)
        self._cells_near = int(ring_end[1])            # 27 entries: rings 0..1
        slots = self.cell_parallel_capacity * self._cells_near
        self.split_d2 = ti.Vector.field(K_NEIGHBOURS, ti.f32, shape=slots, layout=ti.Layout.SOA)
        self.split_index = ti.Vector.field(K_NEIGHBOURS, ti.i32, shape=slots, layout=ti.Layout.SOA)

        #: points per thread of ``query_range_scan`` (its (query, chunk) candidates use the
        #: cell-parallel scratch: at most 27 chunks a query).
        self.scan_chunk = max(-(-int(point_capacity) // self._cells_near), 1)
        self.point_capacity = int(point_capacity)
        #: () i32: the stand-in count field of a ``query_range_scan`` given its count by the host.
        self._no_count = ti.field(ti.i32, shape=())

    def build(self, points: ti.Field, n: int, cell_size: float | None = None) -> None:
        """Bin the first ``n`` points of ``points`` (vec3 f32 field, metres); see PointHashGrid.build."""
        self.grid.build(points, n, cell_size)

    def scan_fits(self, count: int) -> bool:
        """True when ``query_range_scan`` takes ``count`` queries in one call."""
        return 0 <= int(count) <= self.cell_parallel_capacity

    def query_range_scan(self, points: ti.Field, n: int, queries: ti.Field, start: int, count: int,
                         indices: ti.Field, weights: ti.Field, distances: ti.Field, on_body: ti.Field,
                         count_field: ti.Field | None = None) -> None:
        """``query_range`` by an exhaustive scan of the first ``n`` of ``points`` (no grid: no
        ``build``), the same results (the same float32 distances, ties by smaller index, the
        same ``max_distance`` rule and weights). One launch: (query, chunk of ``scan_chunk``
        points) threads keep their 4 best, then one thread per query merges its chunks' — on
        a GPU cheaper than building the grid for the few hundred surfels a frame appends. At
        most ``cell_parallel_capacity`` queries (``scan_fits``) and ``point_capacity`` points.
        ``count_field``: a 0-d i32 field holding the point count on the device (a count the
        host has not read); ``n`` is then an upper bound and the scan stops at the smaller."""
        if int(count) > self.cell_parallel_capacity:
            raise ValueError(f"BodyKNN.query_range_scan: {int(count)} queries, at most {self.cell_parallel_capacity}")
        start, count = _check_rows("query_range_scan", queries, start, count, (indices, weights, distances, on_body))
        n = int(n)
        if not 0 <= n <= self.point_capacity:
            raise ValueError(f"BodyKNN.query_range_scan: {n} points, capacity {self.point_capacity}")
        if count == 0:
            return
        opt = self.options.validate()
        max_d2 = math.inf if opt.max_distance is None else float(opt.max_distance) ** 2
        counted = count_field is not None
        self._kernel_scan_range(points, n, count_field if counted else self._no_count, counted, queries, start,
                                count, max_d2, float(opt.on_body_threshold), indices, weights, distances, on_body)

    def query(self, queries: ti.Field, m: int, indices: ti.Field, weights: ti.Field,
              distances: ti.Field, on_body: ti.Field) -> None:
        """KNN of ``queries[0:m]`` (vec3 f32 field, metres; or vec4 whose xyz are used) into rows
        0..m-1 of the outputs."""
        self.query_range(queries, 0, m, indices, weights, distances, on_body)

    def query_range(self, queries: ti.Field, start: int, count: int, indices: ti.Field,
                    weights: ti.Field, distances: ti.Field, on_body: ti.Field) -> None:
        """KNN of ``queries[start:start+count]`` into the same rows; other rows are not written."""
        start, count = _check_rows("query_range", queries, start, count, (indices, weights, distances, on_body))
        self.grid.require_current("BodyKNN.query_range")
        if count == 0:
            return
        opt = self.options.validate()
        max_d2 = math.inf if opt.max_distance is None else float(opt.max_distance) ** 2
        args = (queries, start, count, int(opt.max_rings), max_d2, float(opt.on_body_threshold),
                indices, weights, distances, on_body)
        split_max = opt.cell_parallel_max
        if split_max is None:
            split_max = 0 if _ti_impl.current_cfg().arch == ti.cpu else 4096
        if count <= min(split_max, self.cell_parallel_capacity):
            self._kernel_query_cell_parallel(*args)
        else:
            self._kernel_query(*args)

    # -------------------------------------------------------------- device side

    @ti.func
    def _func_setup(self, q, max_rings, max_d2):
        """Per-query search state: (state, centre cell, octant side, bound outside the rings).

        state 0: search the table; 1: done (no point can be within max_distance, or none at
        all); 2: go straight to the exact scan (too far from the points for the rings).
        """
        grid = self.grid
        h = grid.cell_size[None]
        hi = grid.cell_hi[None]
        gap = ti.max(ti.max(grid.bbox_lo[None] - q, q - grid.bbox_hi[None]), 0.0)
        box_d = ti.max(ti.sqrt(gap.dot(gap)) - grid.bound_slack[None], 0.0)
        state = 0
        if grid.count[None] == 0 or box_d * box_d >= max_d2:
            state = 1
        elif box_d > ti.cast(max_rings, ti.f32) * h:
            state = 2
        rel = q - grid.origin[None]
        cc = ti.math.clamp(ti.cast(ti.floor(rel / h), ti.i32), 0, hi)
        # The side of its cell the query is nearer to (+1 upper) on each axis; a query outside the
        # occupied range gets the side the cells are on, which keeps the table's bounds valid.
        side = ti.Vector([1, 1, 1], dt=ti.i32)
        for a in ti.static(range(3)):
            if rel[a] < (ti.cast(cc[a], ti.f32) + 0.5) * h:
                side[a] = -1
        outside = _func_unvisited_bound(grid, q, cc, max_rings)
        return state, cc, side, outside

    @ti.func
    def _func_entry_range(self, q, cc, side, k, max_rings, worst_d2):
        """Slot range of table entry k's cell (empty beyond max_rings or the occupied range)."""
        first = 0
        last = 0
        if self.offset_ring[k] <= max_rings:
            c = cc + self.offset[k] * side
            if (c >= 0).all() and (c <= self.grid.cell_hi[None]).all():
                first, last = _func_cell_range(self.grid, q, c, worst_d2)
        return first, last

    @ti.func
    def _func_search_from(self, q, k_first, state, cc, side, outside, max_rings, max_d2,
                          best_d2: ti.template(), best_i: ti.template()):
        """Continue the table walk at entry k_first, then settle; exact fallback if needed.

        One loop, one scan site: each step yields the slot range to scan (a cell's, or all
        points for the fallback), so the insertion code is compiled once per kernel.
        """
        grid = self.grid
        h = grid.cell_size[None]
        slack = grid.bound_slack[None]
        k = k_first
        k_end = self.ring_end[max_rings]
        while state != 1:
            first = 0
            last = 0
            worst = best_d2[K_NEIGHBOURS - 1]
            if state == 2:
                for j in ti.static(range(K_NEIGHBOURS)):
                    best_d2[j] = max_d2
                    best_i[j] = -1
                last = grid.count[None]
                state = 1
            elif k < k_end:
                stop_at = ti.min(self.offset_lb[k] * h, outside) * (1.0 - _BOUND_REL_SHRINK) - slack
                if self.offset_ring[k] <= max_rings and stop_at > 0.0 and worst < stop_at * stop_at:
                    state = 1
                else:
                    first, last = self._func_entry_range(q, cc, side, k, max_rings, worst)
                k += 1
            else:
                safe = outside * (1.0 - _BOUND_REL_SHRINK) - slack
                if outside == ti.math.inf or (safe > 0.0 and worst < safe * safe):
                    state = 1
                else:
                    state = 2
            if last > first:
                _func_scan_range(grid, q, first, last, best_d2, best_i)

    @ti.func
    def _func_write(self, i, best_d2, best_i, on_body_threshold, indices: ti.template(),
                    weights: ti.template(), distances: ti.template(), on_body: ti.template()):
        """Weights, distances and the on-body flag of row i from its sorted 4 best."""
        w = ti.Vector([0.0] * K_NEIGHBOURS, dt=ti.f32)
        d = ti.Vector([ti.math.inf] * K_NEIGHBOURS, dt=ti.f32)
        w_sum = 0.0
        for j in ti.static(range(K_NEIGHBOURS)):
            if best_i[j] >= 0:
                w[j] = 1.0 / (best_d2[j] + WEIGHT_EPS_M2)
                d[j] = ti.sqrt(best_d2[j])
                w_sum += w[j]
        if w_sum > 0.0:
            w /= w_sum
        indices[i] = best_i
        weights[i] = w
        distances[i] = d
        on_body[i] = 1 if (best_i[0] >= 0 and d[0] < on_body_threshold) else 0

    @ti.kernel
    def _kernel_scan_range(self, points: ti.template(), n_bound: ti.i32, count_field: ti.template(),
                           counted: ti.template(), queries: ti.template(), start: ti.i32,
                           count: ti.i32, max_d2: ti.f32, on_body_threshold: ti.f32, indices: ti.template(),
                           weights: ti.template(), distances: ti.template(), on_body: ti.template()):
        CH = ti.static(self.scan_chunk)
        NC = ti.static(self._cells_near)
        n_chunks = (n_bound + CH - 1) // CH
        # chunk-major: the threads of a warp take adjacent queries and read the same points
        for t in range(count * n_chunks):
            c = t // count
            qi = t - c * count
            q = _func_query(queries, start + qi)
            best_d2 = ti.Vector([max_d2] * K_NEIGHBOURS, dt=ti.f32)
            best_i = ti.Vector([-1] * K_NEIGHBOURS, dt=ti.i32)
            n = n_bound
            if ti.static(counted):
                n = ti.min(n_bound, count_field[None])
            for j in range(c * CH, ti.min(c * CH + CH, n)):
                diff = points[j] - q
                d2 = diff.dot(diff)
                if d2 <= best_d2[K_NEIGHBOURS - 1]:
                    _func_insert(best_d2, best_i, d2, j)
            self.split_d2[qi * NC + c] = best_d2
            self.split_index[qi * NC + c] = best_i
        for qi in range(count):
            best_d2 = ti.Vector([max_d2] * K_NEIGHBOURS, dt=ti.f32)
            best_i = ti.Vector([-1] * K_NEIGHBOURS, dt=ti.i32)
            for c in range(n_chunks):
                cd = self.split_d2[qi * NC + c]
                ci = self.split_index[qi * NC + c]
                for k in ti.static(range(K_NEIGHBOURS)):
                    if ci[k] >= 0 and cd[k] <= best_d2[K_NEIGHBOURS - 1]:
                        _func_insert(best_d2, best_i, cd[k], ci[k])
            self._func_write(start + qi, best_d2, best_i, on_body_threshold, indices, weights, distances, on_body)

    @ti.kernel
    def _kernel_query(self, queries: ti.template(), start: ti.i32, count: ti.i32, max_rings: ti.i32,
                      max_d2: ti.f32, on_body_threshold: ti.f32, indices: ti.template(),
                      weights: ti.template(), distances: ti.template(), on_body: ti.template()):
        """Query-parallel KNN of queries[start:start+count] into the same output rows.

        ``max_d2``: squared max distance, m² (+inf: none). ``on_body_threshold``: metres. The
        loop runs over the query field's static length with a guard: a runtime range bound
        would add a serial task (another GPU launch) to every call.
        """
        for i in range(queries.shape[0]):
            if start <= i and i < start + count:
                q = _func_query(queries, i)
                best_d2 = ti.Vector([max_d2] * K_NEIGHBOURS, dt=ti.f32)
                best_i = ti.Vector([-1] * K_NEIGHBOURS, dt=ti.i32)
                state, cc, side, outside = self._func_setup(q, max_rings, max_d2)
                self._func_search_from(q, 0, state, cc, side, outside, max_rings, max_d2, best_d2, best_i)
                self._func_write(i, best_d2, best_i, on_body_threshold, indices, weights, distances, on_body)

    @ti.kernel
    def _kernel_query_cell_parallel(self, queries: ti.template(), start: ti.i32, count: ti.i32,
                                    max_rings: ti.i32, max_d2: ti.f32, on_body_threshold: ti.f32,
                                    indices: ti.template(), weights: ti.template(),
                                    distances: ti.template(), on_body: ti.template()):
        """Cell-parallel KNN of queries[start:start+count] (count ≤ cell_parallel_capacity)."""
        n_near = ti.static(self._cells_near)
        # One thread per (query, cell of rings 0..1): that cell's best 4, no pruning but max_d2.
        for t in range(self.split_d2.shape[0]):
            j = t // n_near
            if j < count:
                q = _func_query(queries, start + j)
                best_d2 = ti.Vector([max_d2] * K_NEIGHBOURS, dt=ti.f32)
                best_i = ti.Vector([-1] * K_NEIGHBOURS, dt=ti.i32)
                state, cc, side, outside = self._func_setup(q, max_rings, max_d2)
                if state == 0:
                    first, last = self._func_entry_range(q, cc, side, t - j * n_near, max_rings, max_d2)
                    _func_scan_range(self.grid, q, first, last, best_d2, best_i)
                self.split_d2[t] = best_d2
                self.split_index[t] = best_i
        # One thread per query: merge, continue the walk from ring 2 if the bound asks, write.
        for j in range(self.cell_parallel_capacity):
            if j < count:
                i = start + j
                q = _func_query(queries, i)
                best_d2 = ti.Vector([max_d2] * K_NEIGHBOURS, dt=ti.f32)
                best_i = ti.Vector([-1] * K_NEIGHBOURS, dt=ti.i32)
                state, cc, side, outside = self._func_setup(q, max_rings, max_d2)
                if state == 0:
                    # Merge in table order, stopping where the table walk would: the cells left
                    # cannot beat the 4th best (each step waits for one scratch round trip).
                    h = self.grid.cell_size[None]
                    slack = self.grid.bound_slack[None]
                    e = 0
                    while e < n_near:
                        stop_at = ti.min(self.offset_lb[e] * h, outside) * (1.0 - _BOUND_REL_SHRINK) - slack
                        if stop_at > 0.0 and best_d2[K_NEIGHBOURS - 1] < stop_at * stop_at:
                            break
                        cand_d2 = self.split_d2[j * n_near + e]
                        cand_i = self.split_index[j * n_near + e]
                        for u in ti.static(range(K_NEIGHBOURS)):
                            if cand_i[u] >= 0:
                                _func_insert(best_d2, best_i, cand_d2[u], cand_i[u])
                        e += 1
                self._func_search_from(q, n_near, state, cc, side, outside, max_rings, max_d2, best_d2, best_i)
                self._func_write(i, best_d2, best_i, on_body_threshold, indices, weights, distances, on_body)


# ---------------------------------------------------------------------------- numpy convenience

# knn_numpy's fields, reused while the Taichi runtime lives and they are large enough: every new
# field is a new kernel instantiation (a compile), so fresh fields per call would recompile.
_workspace: dict = {}


def _numpy_workspace(n_points: int, n_queries: int) -> dict:
    runtime = _ti_impl.get_runtime()
    ws = _workspace
    alive = ws.get("runtime") is not None and ws["runtime"]() is runtime and runtime.prog is not None
    if not alive or ws["points"].shape[0] < n_points or ws["queries"].shape[0] < n_queries:
        cap_p = max(1 << max(n_points - 1, 0).bit_length(), ws["points"].shape[0] if alive else 1024)
        cap_q = max(1 << max(n_queries - 1, 0).bit_length(), ws["queries"].shape[0] if alive else 1024)
        ws.clear()
        ws["runtime"] = weakref.ref(runtime)
        ws["points"] = ti.Vector.field(3, ti.f32, shape=cap_p, layout=ti.Layout.SOA)
        ws["queries"] = ti.Vector.field(3, ti.f32, shape=cap_q, layout=ti.Layout.SOA)
        ws["knn"] = BodyKNN(cap_p)
        ws["out"] = KNNOutputs(cap_q)
    return ws


def knn_numpy(points, queries, k: int = K_NEIGHBOURS, on_body_threshold: float = 0.125,
              max_rings: int = 4, max_distance: float | None = None,
              cell_size: float | None = None) -> dict:
    """KNN of ``queries`` (M,3) among ``points`` (N,3), metres, through the device kernels.

    Returns ``dict(idx (M,4) i32, weights (M,4) f32, dist (M,4) f32 m, on_body (M,) i32)``
    with the module's contract. ``k`` must be 4. Fields are kept between calls (grown to the next
    power of two when needed) so repeated calls do not recompile; it does host round trips and
    is meant for tests and the CLI, not for the per-frame pipeline.
    """
    if k != K_NEIGHBOURS:
        raise ValueError(f"knn_numpy: k is fixed at {K_NEIGHBOURS}, not {k}")
    if _ti_impl.get_runtime().prog is None:
        raise RuntimeError("tifusion.init(arch=...) must be called before knn_numpy")
    p = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
    q = np.ascontiguousarray(queries, dtype=np.float32).reshape(-1, 3)
    n, m = len(p), len(q)
    ws = _numpy_workspace(n, m)
    pad_p = np.zeros((ws["points"].shape[0], 3), np.float32)
    pad_p[:n] = p
    pad_q = np.zeros((ws["queries"].shape[0], 3), np.float32)
    pad_q[:m] = q
    ws["points"].from_numpy(pad_p)
    ws["queries"].from_numpy(pad_q)
    knn: BodyKNN = ws["knn"]
    knn.options = KNNOptions(on_body_threshold=on_body_threshold, max_rings=max_rings,
                             max_distance=max_distance).validate()
    knn.build(ws["points"], n, cell_size)
    knn.query(ws["queries"], m, *ws["out"].fields())
    return ws["out"].to_numpy(m)


# ---------------------------------------------------------------------------- exhaustive nearest

#: Points one thread of ``NearestPoint`` scans: the point set is split into chunks of this many,
#: one thread per (query, chunk).
NEAREST_CHUNK = 128

# The key of "no point yet": the largest int64 (every real key, with its non-negative float32
# squared distance in the high word, is smaller).
_KEY_NONE = (1 << 63) - 1


@data_oriented
class NearestPoint:
    """The exact nearest point of a small point set (the body's vertices, ≤ a few 10⁴) to each of
    up to ``query_capacity`` queries, by an exhaustive scan — no grid to build.

    One thread per (query, chunk of ``NEAREST_CHUNK`` points) finds the best of its chunk, and the
    chunks meet in a 64-bit atomic min of the key (float32 bits of the squared distance) << 32 |
    index: exact up to float32 rounding of the squared distances, ties to the smaller index (as
    ``BodyKNN``), and the same result whatever the order the threads run in. One launch, two
    device tasks, no host read. On a GPU, for a few thousand queries against ~10⁴ points, the scan
    (~10⁵ threads of 128 points) costs far less than ``BodyKNN``'s grid build plus query; on the
    CPU's few threads the grid is the faster one::

        nearest = NearestPoint(query_capacity=4000, point_capacity=13380)
        nearest.query(body.vertices, 13380, points, n_points, knn_out.indices)

    Writes ``indices[i][0]`` (the nearest point's index, or -1 when there are no points) and sets
    the row's slots 1..3 to -1, for rows 0..m-1; other rows are not written.
    """

    def __init__(self, query_capacity: int, point_capacity: int):
        if _ti_impl.get_runtime().prog is None:
            raise RuntimeError("tifusion.init(arch=...) must be called before building fields")
        if query_capacity < 1 or point_capacity < 1:
            raise ValueError(f"NearestPoint: capacities must be >= 1, not {query_capacity}, {point_capacity}")
        self.query_capacity = int(query_capacity)
        self.point_capacity = int(point_capacity)
        self.chunks = -(-self.point_capacity // NEAREST_CHUNK)
        #: (query_capacity,) i64: the running key of each query; _KEY_NONE between calls.
        self.key = ti.field(ti.i64, shape=self.query_capacity)
        self.key.from_numpy(np.full(self.query_capacity, _KEY_NONE, np.int64))

    def works(self) -> bool:
        """Run the scan once on seeded points and queries (its own fields, this object's kernel
        instantiated on them) against numpy; True when every nearest index agrees (the points
        are far apart: no ties). Callers that default to the scan (the body fit on a GPU) check
        it once and fall back to the grid with a logged warning otherwise, so a device or
        compiler without 64-bit atomics costs speed, not correctness. Cached per object."""
        import logging

        if getattr(self, "_works", None) is not None:
            return self._works
        why = ""
        try:
            rng = np.random.default_rng(7)
            n, m = min(self.point_capacity, 3 * NEAREST_CHUNK + 5), min(self.query_capacity, 257)
            p = (np.arange(n)[:, None] * np.array([0.01, 0.0, 0.0]) + rng.uniform(0, 0.002, (n, 3))).astype(np.float32)
            q = (p[rng.integers(0, n, m)] + rng.uniform(-0.003, 0.003, (m, 3))).astype(np.float32)
            pf = ti.Vector.field(3, ti.f32, shape=n)
            qf = ti.Vector.field(3, ti.f32, shape=m)
            out = ti.Vector.field(K_NEIGHBOURS, ti.i32, shape=m)
            pf.from_numpy(p)
            qf.from_numpy(q)
            self._kernel_query(pf, n, qf, m, out)
            got = out.to_numpy()
            d2 = ((q[:, None, :].astype(np.float64) - p[None, :, :]) ** 2).sum(axis=2)
            ok = bool(np.array_equal(got[:, 0], d2.argmin(axis=1)) and np.all(got[:, 1:] == -1))
            why = "" if ok else "its indices differ from numpy's"
        except Exception as exc:          # a compile or launch failure
            ok, why = False, f"{type(exc).__name__}: {exc}"
        if not ok:
            logging.getLogger("tifusion").warning("the exhaustive nearest-point scan failed its check (%s): "
                                                  "the grid is used instead", why)
        self._works = ok
        return ok

    def query(self, points: ti.Field, n: int, queries: ti.Field, m: int, indices: ti.Field) -> None:
        """Nearest of ``points[0:n]`` (vec3 f32, metres) to each of ``queries[0:m]`` (vec3 f32,
        metres) into ``indices[0:m]`` (vec4 i32 rows: the index in slot 0, -1 in slots 1..3)."""
        n, m = int(n), int(m)
        if not 0 <= n <= min(self.point_capacity, points.shape[0]):
            raise ValueError(f"NearestPoint.query: n = {n} points, more than the capacity "
                             f"{self.point_capacity} or the field's {points.shape[0]}")
        if not 0 <= m <= min(self.query_capacity, queries.shape[0], indices.shape[0]):
            raise ValueError(f"NearestPoint.query: m = {m} queries, more than the capacity "
                             f"{self.query_capacity} or a field's length")
        if m == 0:
            return
        self._kernel_query(points, n, queries, m, indices)

    @ti.kernel
    def _kernel_query(self, points: ti.template(), n: ti.i32, queries: ti.template(), m: ti.i32,
                      indices: ti.template()):
        self.func_query(points, n, queries, m, indices)

    @ti.func
    def func_query(self, points: ti.template(), n, queries: ti.template(), m, indices: ti.template()):
        """``query``'s two top-level loops, for a caller's kernel (its top level: they run as the
        kernel's parallel tasks); ``n`` ≤ the point capacity, ``m`` ≤ the query capacity."""
        Q = ti.static(self.query_capacity)
        # (query, chunk) threads, the queries of one chunk adjacent: a warp reads the same point.
        for t in range(Q * self.chunks):
            c = t // Q
            i = t - c * Q
            first = c * NEAREST_CHUNK
            if i < m and first < n:
                q = queries[i]
                best_d2 = ti.math.inf
                best_j = -1
                last = ti.min(first + NEAREST_CHUNK, n)
                for j in range(first, last):          # ascending: a tie keeps the smaller index
                    d2 = (points[j] - q).norm_sqr()
                    if d2 < best_d2:
                        best_d2 = d2
                        best_j = j
                if best_j >= 0:
                    key = (ti.cast(ti.bit_cast(best_d2, ti.i32), ti.i64) << 32) | ti.cast(best_j, ti.i64)
                    ti.atomic_min(self.key[i], key)
        # decode, and leave every key at _KEY_NONE for the next call
        for i in range(Q):
            if i < m:
                key = self.key[i]
                idx = -1
                if key != ti.i64(_KEY_NONE):
                    idx = ti.cast(key & ti.i64(0xFFFFFFFF), ti.i32)
                indices[i] = ti.Vector([idx, -1, -1, -1])
                self.key[i] = ti.i64(_KEY_NONE)
