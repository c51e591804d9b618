"""A uniform spatial hash grid over a point set, on a sparse SNode (pointer → bitmasked).

The grid is the acceleration structure of the body KNN (``tifusion.solvers.knn``): the body's
vertices are binned into cubic cells once per frame, and every surfel query then scans only the
cells around it. It stores a snapshot of the point positions in cell order, so a query reads
each cell's points contiguously and never gathers through the caller's point field.
"""

import logging

import numpy as np
import taichi as ti
from .oriented import data_oriented
from taichi.lang import impl as _ti_impl

from . import sparse

log = logging.getLogger("tifusion.hashgrid")

#: Members of a grid cell (tifusion.fields.sparse layout): points in the cell, first slot.
CELL_MEMBERS = (("cell_count", ti.i32, 1), ("cell_start", ti.i32, 1))

# Smallest cell edge, metres: keeps a degenerate cloud (all points equal, extent 0) well defined.
MIN_CELL_SIZE_M = 1e-6

# Scale of the default cell edge against the coarsest spacing estimate (see default_cell_size).
# On a 6890-vertex body (53 238 queries within 3 cm of it, one H200) the full query took
# 0.24 ms with 3.5 cm cells against 0.28 ms with the unscaled 4.8 cm (about 9 points a cell).
DEFAULT_CELL_FACTOR = 0.75

# Slack on every "no unvisited point is closer than this" bound, as (absolute metres, relative
# to the coordinate scale |origin| + extent). It covers float32 rounding between the binning
# ``floor((p - origin) / h)`` and the face positions ``origin + i * h`` a query derives:
# one ulp of a 10 m coordinate is 1e-6 m, the relative term keeps a few ulps of margin.
BOUND_SLACK_ABS_M = 1e-6
BOUND_SLACK_REL = 4e-7


def _require_taichi() -> None:
    """Raise a clear error when a container is built before ``tifusion.init``."""
    if _ti_impl.get_runtime().prog is None:
        raise RuntimeError("tifusion.init(arch=...) must be called before building fields")


def default_cell_size(extent, count: int) -> float:
    """The cell edge (metres) ``build`` picks when none is given: numpy twin of the device rule.

    ``extent`` is the points' bounding-box size (3,) in metres. With e0 ≥ e1 ≥ e2 the sorted
    extents and n points, the rule is ``DEFAULT_CELL_FACTOR · max(cbrt(e0·e1·e2 / n),
    sqrt(e0·e1 / n), e0 / n)``: the mean spacing of n points spread through the box as a volume,
    over its largest face as a surface, or along its longest edge as a line, whichever is
    coarsest. A closed surface (a body, a sphere) gets the volume estimate, about twice its true
    vertex spacing, so an occupied cell holds a handful of points (about 5 on a body) and most
    queries within a few cm settle in the 2×2×2 cells around them; a flat or thin cloud, whose
    box volume is near zero, still gets cells of about its spacing instead of nearly empty ones.
    The result is floored at ``MIN_CELL_SIZE_M``; ``build`` may still enlarge it to fit the
    index domain.
    """
    e = np.sort(np.asarray(extent, dtype=np.float64))[::-1]
    n = max(int(count), 1)
    h = DEFAULT_CELL_FACTOR * max(np.cbrt(e[0] * e[1] * e[2] / n), np.sqrt(e[0] * e[1] / n), e[0] / n)
    return float(max(h, MIN_CELL_SIZE_M))


@ti.func
def _func_order_key(v):
    """Order-preserving i32 keys of a float32 vector: a < b exactly when key(a) < key(b)."""
    k = ti.Vector([0, 0, 0], dt=ti.i32)
    for a in ti.static(range(3)):
        b = ti.bit_cast(v[a], ti.i32)
        k[a] = b if b >= 0 else b ^ 0x7FFFFFFF
    return k


@ti.func
def _func_order_key_inverse(k):
    """The float32 vector of ``_func_order_key`` keys (the map is its own inverse on the bits)."""
    v = ti.Vector([0.0, 0.0, 0.0], dt=ti.f32)
    for a in ti.static(range(3)):
        b = k[a] if k[a] >= 0 else k[a] ^ 0x7FFFFFFF
        v[a] = ti.bit_cast(b, ti.f32)
    return v


#: Cells per axis of a pointer block (the bitmasked leaf's edge). Taichi hands out a pointer
#: SNode's blocks from its memory pool in chunks of 16 384 blocks, the first chunk at the first
#: activation: at 8 (512 cells of 8 B) a grid's first chunk is 68 MB of the pool, at 4 (64 cells)
#: 8.5 MB, while a body or a frame's surfels occupy some tens to hundreds of blocks.
BLOCK_SIZE = 4


@data_oriented
class PointHashGrid:
    """Points binned into the cubic cells of a uniform grid, each cell a contiguous index range.

    Layout. The index domain is ``cells_per_axis``³ cells (default 256³) with cell (0, 0, 0) at
    ``origin``, the points' bounding-box minimum; a cell's edge is ``cell_size`` metres. Cells
    live in ``ti.root.pointer(ti.ijk, cells_per_axis / block_size).bitmasked(ti.ijk, block_size)``
    with ``cell_count`` and ``cell_start`` placed under the bitmasked leaf. Activity is sparse: a
    body covers a few per cent of its own bounding box and far less of the domain, so pointer
    blocks are allocated only where points are (a dense 256³ pair of i32 fields would be 128 MiB,
    almost all zero), and bitmasked leaves let the struct-for that assigns ranges visit only the
    occupied cells instead of every cell of an occupied block (``pointer → dense`` would). Reading
    a cell that is not active returns 0 and activates nothing, so a query may probe any cell.

    Build (one kernel, no host read): deactivate the old cells, reduce the bounding box, pick
    ``origin`` and ``cell_size``, activate each occupied block once, count points per cell (the
    atomic adds activate cells and hand each point its slot within its cell), give every active
    cell a contiguous range with one atomic counter, scatter point indices and positions into
    cell order. The order of cells, and of points within a cell, depends on atomic scheduling;
    every consumer must treat it as arbitrary.
    """

    @staticmethod
    def reserve(copies: int = 1, cells_per_axis: int = 256, block_size: int = BLOCK_SIZE) -> None:
        """Have the sparse cells of ``copies`` grids ready (created now, while SNode ids are low,
        as far as free ones are missing) for grids constructed later with the same layout (see
        ``tifusion.fields.sparse.reserve``)."""
        sparse.reserve(CELL_MEMBERS, int(cells_per_axis) // int(block_size), int(block_size), copies)

    def release(self) -> None:
        """Hand the sparse cells back to ``tifusion.fields.sparse`` for a later grid; this grid
        must not be used afterwards."""
        sparse.release(self._sparse)

    def __init__(self, capacity: int, cells_per_axis: int = 256, block_size: int = BLOCK_SIZE,
                 shared: str | None = None):
        _require_taichi()
        if capacity < 1:
            raise ValueError(f"PointHashGrid: capacity must be >= 1, not {capacity}")
        if block_size < 1 or cells_per_axis % block_size != 0:
            raise ValueError(f"PointHashGrid: cells_per_axis ({cells_per_axis}) must be a multiple "
                             f"of block_size ({block_size})")
        if cells_per_axis < 2 or cells_per_axis > 1024:
            raise ValueError(f"PointHashGrid: cells_per_axis must be in [2, 1024], not {cells_per_axis}")
        self.capacity = int(capacity)
        self.cells_per_axis = int(cells_per_axis)
        self.block_size = int(block_size)

        # --- cells: sparse, indexed by integer cell coordinates in [0, cells_per_axis)³ ---
        # cell_count: i32, points in the cell. cell_start: i32, first slot of the cell's range in
        # sorted_index / sorted_position. Both 0 (and inactive) for empty cells.
        # A tree of its own with low SNode ids (tifusion.fields.sparse; PointHashGrid.reserve).
        # ``shared``: the cells of the grids constructed with the same name (and layout) are one
        # tree (tifusion.fields.sparse.shared): each build takes them over, and a grid whose cells
        # another has rebuilt since refuses to be read until it is built again.
        nb = self.cells_per_axis // self.block_size
        if shared is None:
            grid = sparse.cells(CELL_MEMBERS, nb, self.block_size)
        else:
            grid = sparse.shared(CELL_MEMBERS, nb, self.block_size, shared)
        self._sparse = grid
        self.cell_count = grid["cell_count"]
        self.cell_start = grid["cell_start"]
        self.block_snode = grid.block_snode
        self.cell_snode = grid.cell_snode

        # --- points in cell order: dense (capacity,), the first `count` entries are live ---
        # sorted_index: i32, index into the caller's point field. sorted_position: vec3 f32,
        # metres, the point's position at build time (SoA: x, y, z arrays).
        self.sorted_index = ti.field(ti.i32, shape=self.capacity)
        self.sorted_position = ti.Vector.field(3, ti.f32, shape=self.capacity, layout=ti.Layout.SOA)
        # point_slot: i32 (capacity,), scratch: a point's rank within its cell during build.
        self.point_slot = ti.field(ti.i32, shape=self.capacity)

        # --- runtime scalars (0-D) ---
        self.count = ti.field(ti.i32, shape=())                 # live points
        self.origin = ti.Vector.field(3, ti.f32, shape=())      # metres, corner of cell (0,0,0)
        self.cell_size = ti.field(ti.f32, shape=())             # metres, cell edge
        self.bbox_lo = ti.Vector.field(3, ti.f32, shape=())     # metres, points' box minimum
        self.bbox_hi = ti.Vector.field(3, ti.f32, shape=())     # metres, points' box maximum
        self.cell_hi = ti.Vector.field(3, ti.i32, shape=())     # largest occupied-range cell coords
        self.bound_slack = ti.field(ti.f32, shape=())           # metres, see BOUND_SLACK_*
        self.n_cells = ti.field(ti.i32, shape=())               # active cells
        self.cell_size_requested = ti.field(ti.f32, shape=())   # metres, before fitting the domain
        self.cell_size_enlarged = ti.field(ti.i32, shape=())    # 1 when the domain forced a bigger cell
        self._fill = ti.field(ti.i32, shape=())                 # scratch: range allocator
        # scratch: _block_claim, (cells_per_axis / block_size)³ bits (u32 words,
        # sparse.claim_field), set while a build has claimed the block's activation (cleared with
        # the blocks at the next build). They go with the tree's active blocks, so they are the
        # tree's: every grid on these cells uses the same bits.
        self._blocks_per_axis = nb
        if grid.claims is None:
            grid.claims = sparse.claim_field(nb)
        self._block_claim = grid.claims
        # scratch: bounding box as order-preserving i32 keys of the f32 coordinates
        self._bbox_key_lo = ti.Vector.field(3, ti.i32, shape=())
        self._bbox_key_hi = ti.Vector.field(3, ti.i32, shape=())

    # ------------------------------------------------------------------ build

    def build(self, points: ti.Field, count: int, cell_size: float | None = None) -> None:
        """Bin the first ``count`` points of ``points`` (vec3 f32 field, metres) into the grid.

        ``cell_size`` (metres) None picks ``default_cell_size`` of the points' box on the device.
        When the box does not fit ``cells_per_axis`` cells of that size, the cell is enlarged to
        ``extent_max / (cells_per_axis - 1)`` instead of failing; ``cell_size_enlarged`` records
        it and, only when this module's logger is at DEBUG (the check reads the flag back, a host
        sync), a debug message says so. One kernel launch; no host sync otherwise.
        """
        count = int(count)
        if count < 0 or count > self.capacity:
            raise ValueError(f"PointHashGrid.build: count {count} outside [0, {self.capacity}]")
        if count > points.shape[0]:
            raise ValueError(f"PointHashGrid.build: count {count} > points field size {points.shape[0]}")
        requested = 0.0
        if cell_size is not None:
            if not (cell_size > 0.0 and np.isfinite(cell_size)):
                raise ValueError(f"PointHashGrid.build: cell_size must be a positive finite number, not {cell_size}")
            requested = float(cell_size)
        self._kernel_build(points, count, requested)
        self._sparse.owner = self
        if log.isEnabledFor(logging.DEBUG) and self.cell_size_enlarged[None]:
            log.debug("PointHashGrid: the points' extent does not fit %d cells of %.6g m; cell size "
                      "enlarged to %.6g m", self.cells_per_axis, self.cell_size_requested[None],
                      self.cell_size[None])

    @ti.func
    def _func_cell_of(self, p):
        """Cell coordinates (ivec3) of position ``p`` (metres), clamped to the occupied range."""
        c = ti.cast(ti.floor((p - self.origin[None]) / self.cell_size[None]), ti.i32)
        return ti.math.clamp(c, 0, self.cell_hi[None])

    @ti.kernel
    def _kernel_build(self, points: ti.template(), count: ti.i32, requested_cell_size: ti.f32):
        # Point loops run over the static capacity with a guard: a range with a runtime bound
        # costs an extra serial task (one more GPU launch inside the call) per loop.
        #
        # Old cells out: leaf bits first, then the blocks (what SNode.deactivate_all does, here
        # inside the same launch so a per-frame rebuild costs one kernel call, not three).
        # Taichi 1.7 warns "Field index ... not int32" when compiling ti.activate/ti.deactivate
        # (its own deactivate_all kernel does too); the indices are i32, the warning is harmless.
        for I in ti.grouped(self.cell_snode):
            ti.deactivate(self.cell_snode, I)
        for B in ti.grouped(self.block_snode):   # block coordinates
            sparse.ti_clear_claim(self._block_claim, B, ti.static(self._blocks_per_axis))
            ti.deactivate(self.block_snode, B)

        # Bounding box with integer atomics on order-preserving keys: float atomic min/max are
        # compare-and-swap loops on CUDA, and thousands of them on one address took 6.6 ms on an
        # H100 for 6890 points; native i32 min/max take microseconds.
        self._bbox_key_lo[None] = ti.Vector([2147483647, 2147483647, 2147483647])
        self._bbox_key_hi[None] = ti.Vector([-2147483648, -2147483648, -2147483648])
        self._fill[None] = 0
        self.n_cells[None] = 0
        self.count[None] = count
        for p in range(self.capacity):
            if p < count:
                key = _func_order_key(points[p])
                ti.atomic_min(self._bbox_key_lo[None], key)
                ti.atomic_max(self._bbox_key_hi[None], key)

        # Serial: origin, cell size (default rule = default_cell_size), domain fit.
        lo = _func_order_key_inverse(self._bbox_key_lo[None])
        hi = _func_order_key_inverse(self._bbox_key_hi[None])
        if count == 0:
            lo = ti.Vector([0.0, 0.0, 0.0])
            hi = lo
        self.bbox_lo[None] = lo
        self.bbox_hi[None] = hi
        e = hi - lo
        e0 = e.max()
        e2 = e.min()
        e1 = e.sum() - e0 - e2
        n = ti.cast(ti.max(count, 1), ti.f32)
        h = requested_cell_size
        if h <= 0.0:
            h = DEFAULT_CELL_FACTOR * ti.max(ti.pow(e0 * e1 * e2 / n, 1.0 / 3.0), ti.sqrt(e0 * e1 / n), e0 / n)
        h = ti.max(h, MIN_CELL_SIZE_M)
        self.cell_size_requested[None] = h
        fit = e0 / ti.cast(self.cells_per_axis - 1, ti.f32)
        self.cell_size_enlarged[None] = 0
        if h < fit:
            h = fit
            self.cell_size_enlarged[None] = 1
        self.origin[None] = lo
        self.cell_size[None] = h
        self.cell_hi[None] = ti.math.clamp(ti.cast(ti.floor(e / h), ti.i32), 0, self.cells_per_axis - 1)
        self.bound_slack[None] = BOUND_SLACK_ABS_M + BOUND_SLACK_REL * (ti.abs(lo).max() + e0)

        # Blocks first, one claimant each: when thousands of points activate a block through
        # their atomic adds, each one finding it still empty takes the block's lock (serialised
        # per warp on CUDA): 0.27 ms for 6890 points on an H100, against microseconds this way.
        for p in range(self.capacity):
            if p < count:
                b = self._func_cell_of(points[p]) // self.block_size
                if sparse.ti_claim_block(self._block_claim, b, ti.static(self._blocks_per_axis)) == 1:
                    ti.activate(self.block_snode, b)
        # Count (the atomic adds activate cells; the old value is the point's rank in its cell),
        # give each active cell a range, scatter.
        for p in range(self.capacity):
            if p < count:
                c = self._func_cell_of(points[p])
                self.point_slot[p] = ti.atomic_add(self.cell_count[c], 1)
        for I in ti.grouped(self.cell_count):
            self.cell_start[I] = ti.atomic_add(self._fill[None], self.cell_count[I])
            ti.atomic_add(self.n_cells[None], 1)
        for p in range(self.capacity):
            if p < count:
                c = self._func_cell_of(points[p])
                slot = self.cell_start[c] + self.point_slot[p]
                self.sorted_index[slot] = p
                self.sorted_position[slot] = points[p]

    # ------------------------------------------------------------------ numpy views

    @ti.kernel
    def _kernel_export_cells(self, cells: ti.types.ndarray(dtype=ti.i32, ndim=2),
                             ranges: ti.types.ndarray(dtype=ti.i32, ndim=2)):
        self._fill[None] = 0
        for I in ti.grouped(self.cell_count):
            k = ti.atomic_add(self._fill[None], 1)
            for a in ti.static(range(3)):
                cells[k, a] = I[a]
            ranges[k, 0] = self.cell_start[I]
            ranges[k, 1] = self.cell_count[I]

    @ti.kernel
    def _kernel_import_cells(self, cells: ti.types.ndarray(dtype=ti.i32, ndim=2),
                             ranges: ti.types.ndarray(dtype=ti.i32, ndim=2)):
        for I in ti.grouped(self.cell_snode):
            ti.deactivate(self.cell_snode, I)
        for I in ti.grouped(self.block_snode):
            # a claim left set would stop the next build from activating the block up front
            sparse.ti_clear_claim(self._block_claim, I, ti.static(self._blocks_per_axis))
            ti.deactivate(self.block_snode, I)
        for k in range(cells.shape[0]):
            c = ti.Vector([cells[k, 0], cells[k, 1], cells[k, 2]])
            self.cell_start[c] = ranges[k, 0]
            self.cell_count[c] = ranges[k, 1]

    @property
    def shared(self) -> str | None:
        """The name of the cells this grid shares with others (None: its own)."""
        return self._sparse.shared

    def require_current(self, what: str) -> None:
        """Refuse (RuntimeError naming ``what``) to read a shared grid whose cells another grid
        has rebuilt since this one wrote them. No device access."""
        if self._sparse.shared is not None and self._sparse.owner is not self:
            raise RuntimeError(f"{what}: the point grid's cells (shared as {self._sparse.shared!r}) "
                               f"were rebuilt by another user since this grid's build; build it again first")

    def to_numpy(self) -> dict:
        """The grid's state as numpy, sliced to the live count (tests, debugging, from_numpy).

        Keys: ``origin`` (3,) f32 m, ``cell_size`` f32 m, ``cell_size_requested`` f32 m,
        ``cell_size_enlarged`` bool, ``count`` int, ``bbox_lo``/``bbox_hi`` (3,) f32 m,
        ``cell_hi`` (3,) i32, ``bound_slack`` f32 m, ``sorted_index`` (count,) i32,
        ``sorted_position`` (count, 3) f32 m, ``cells`` (C, 3) i32 active cell coordinates and
        ``cell_start``/``cell_count`` (C,) i32 their ranges, ordered by ``cell_start``.
        """
        self.require_current("PointHashGrid.to_numpy")
        n = int(self.count[None])
        n_cells = int(self.n_cells[None])
        cells = np.zeros((max(n_cells, 1), 3), dtype=np.int32)
        ranges = np.zeros((max(n_cells, 1), 2), dtype=np.int32)
        if n_cells:
            self._kernel_export_cells(cells, ranges)
        order = np.argsort(ranges[:n_cells, 0], kind="stable")
        return {
            "origin": self.origin.to_numpy().astype(np.float32),
            "cell_size": np.float32(self.cell_size[None]),
            "cell_size_requested": np.float32(self.cell_size_requested[None]),
            "cell_size_enlarged": bool(self.cell_size_enlarged[None]),
            "count": n,
            "bbox_lo": self.bbox_lo.to_numpy().astype(np.float32),
            "bbox_hi": self.bbox_hi.to_numpy().astype(np.float32),
            "cell_hi": self.cell_hi.to_numpy().astype(np.int32),
            "bound_slack": np.float32(self.bound_slack[None]),
            "sorted_index": self.sorted_index.to_numpy()[:n],
            "sorted_position": self.sorted_position.to_numpy()[:n],
            "cells": cells[:n_cells][order],
            "cell_start": ranges[:n_cells, 0][order],
            "cell_count": ranges[:n_cells, 1][order],
        }

    def from_numpy(self, d: dict) -> None:
        """Restore a state written by ``to_numpy`` (this grid's domain and capacity must fit it)."""
        n = int(d["count"])
        if n > self.capacity:
            raise ValueError(f"PointHashGrid.from_numpy: count {n} > capacity {self.capacity}")
        cells = np.ascontiguousarray(d["cells"], dtype=np.int32).reshape(-1, 3)
        if cells.size and (cells.min() < 0 or cells.max() >= self.cells_per_axis):
            raise ValueError("PointHashGrid.from_numpy: cell coordinates outside this grid's domain")
        ranges = np.ascontiguousarray(np.stack([np.asarray(d["cell_start"], np.int32),
                                                np.asarray(d["cell_count"], np.int32)], axis=1).reshape(-1, 2))
        if int(ranges[:, 1].sum()) != n:
            raise ValueError("PointHashGrid.from_numpy: cell counts do not add up to count")
        self._kernel_import_cells(cells, ranges)
        self._sparse.owner = self
        index = np.zeros(self.capacity, dtype=np.int32)
        index[:n] = d["sorted_index"]
        position = np.zeros((self.capacity, 3), dtype=np.float32)
        position[:n] = d["sorted_position"]
        self.sorted_index.from_numpy(index)
        self.sorted_position.from_numpy(position)
        self.count[None] = n
        self.n_cells[None] = len(cells)
        self.origin[None] = np.asarray(d["origin"], np.float32)
        self.cell_size[None] = float(d["cell_size"])
        self.cell_size_requested[None] = float(d["cell_size_requested"])
        self.cell_size_enlarged[None] = int(bool(d["cell_size_enlarged"]))
        self.bbox_lo[None] = np.asarray(d["bbox_lo"], np.float32)
        self.bbox_hi[None] = np.asarray(d["bbox_hi"], np.float32)
        self.cell_hi[None] = np.asarray(d["cell_hi"], np.int32)
        self.bound_slack[None] = float(d["bound_slack"])
