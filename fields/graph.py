"""Taichi field container of the deformation graph: nodes, their transforms and edges.

Nodes g_k are sampled from the reference surfels (``tifusion.solvers.graph_build``); each carries
a rigid transform as a unit dual quaternion, its live position, its 8 nearest nodes as graph edges
and an on-body flag (ALGORITHM.md §1). SurfelWarp's numbers: node radius r_node = 2.5 cm,
capacity 4096 nodes, edges no longer than 20 cm.

Dual-quaternion layout. ``dq[k]`` is 8 floats, **(real wxyz, dual wxyz)**, the layout of
``tifusion.solvers.dualquat`` (which holds the DQ algebra): components 0..3 the real (rotation)
quaternion q_r = (w, x, y, z) with w the scalar part, components 4..7 the dual part
q_d = ½ (0, t) ⊗ q_r for a translation t. Identity: real (1, 0, 0, 0), dual 0 (``DQ_IDENTITY``).

Layout. Nodes are dense SoA arrays of ``capacity`` rows with a 0-D live count (a few thousand
rows: a sparse SNode would only add a lookup). The node sampler's voxel grid is sparse:
``ti.root.pointer(ti.ijk, cells / block).bitmasked(ti.ijk, block)`` over voxel coordinates. The
surfels being sampled cover a thin shell of their bounding box, so pointer blocks are allocated
only where surfels are, and the bitmasked leaves keep per-voxel activity (a ``pointer → dense``
leaf would make every voxel of a touched block look occupied). It is scratch: rebuilt by every
sampling call, not part of ``to_numpy``. Neighbour queries between nodes and from surfels to
nodes do not use it: they run on a ``PointHashGrid`` of the node positions (through the
builder's ``BodyKNN``), whose cells store the points contiguously, which is what a k-NN scan
wants; the voxel grid is indexed per voxel, which is what one-candidate-per-voxel sampling wants.
"""

import numpy as np
import taichi as ti
from .oriented import data_oriented

from . import sparse
from .alloc import ti_reserve_row

#: Members of a sampling voxel (tifusion.fields.sparse layout).
VOXEL_MEMBERS = (("voxel_key", ti.i64, 1), ("voxel_src", ti.i32, 1), ("voxel_state", ti.i32, 1),
                 ("voxel_pos", ti.f32, 3))

from .surfels import CapacityError, _require_taichi

# SurfelWarp's numbers.
NODE_CAPACITY = 4096
NODE_RADIUS_M = 0.025

# Graph edges kept per node (a compile-time size).
NODE_NEIGHBOURS = 8

# (real wxyz, dual wxyz) of the identity transform (the layout of solvers/dualquat.py).
DQ_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], dtype=np.float32)

# Voxel states of the sampler (an inactive voxel reads 0 = undecided).
VOXEL_UNDECIDED = 0
VOXEL_ACCEPTED = 1
VOXEL_REJECTED = 2

#: Voxels per axis of a pointer block of the sampling grid. Taichi hands out a pointer SNode's
#: blocks from its memory pool in chunks of 16 384 blocks, the first at the first activation:
#: at 8 (512 voxels of 28 B) that chunk is 236 MB of the pool, at 4 (64 voxels) 29.5 MB, while a
#: sampling call touches some tens to a few thousand blocks.
VOXEL_BLOCK_SIZE = 4


@data_oriented
class DeformationGraph:
    """Graph nodes (dense SoA, 0-D count), r_node, and the sparse voxel grid of the node sampler.

    ``voxel_cells_per_axis`` (even, a multiple of ``voxel_block_size``) sets the sampler's domain:
    that many voxels of 0.7 r_node per axis from the sampled surfels' lowest corner (512 voxels
    of 1.75 cm span 8.96 m); ``cell_capacity`` bounds the occupied 2×2×2-voxel cells one sampling
    call can process (see ``tifusion.solvers.graph_build``).
    """

    @staticmethod
    def reserve(copies: int = 1, voxel_cells_per_axis: int = 512, voxel_block_size: int = VOXEL_BLOCK_SIZE) -> None:
        """Have the sparse sampling voxels of ``copies`` graphs ready (created now, while SNode
        ids are low, as far as free ones are missing) for graphs constructed later with the same
        layout (see ``tifusion.fields.sparse.reserve``)."""
        sparse.reserve(VOXEL_MEMBERS, int(voxel_cells_per_axis) // int(voxel_block_size),
                       int(voxel_block_size), copies)

    def release_sparse(self) -> None:
        """Hand the sampling voxels back to ``tifusion.fields.sparse`` for a later graph; node
        sampling on this graph must not run afterwards."""
        sparse.release(self._sparse)

    def __init__(self, capacity: int = NODE_CAPACITY, node_radius: float = NODE_RADIUS_M,
                 voxel_cells_per_axis: int = 512, voxel_block_size: int = VOXEL_BLOCK_SIZE, cell_capacity: int = 65536):
        _require_taichi()
        if capacity < 1:
            raise ValueError(f"DeformationGraph: capacity must be >= 1, not {capacity}")
        if not node_radius > 0.0:
            raise ValueError(f"DeformationGraph: node_radius must be > 0, not {node_radius}")
        if voxel_block_size < 2 or voxel_block_size % 2 or voxel_cells_per_axis % voxel_block_size:
            raise ValueError(f"DeformationGraph: voxel_block_size ({voxel_block_size}) must be even and "
                             f"divide voxel_cells_per_axis ({voxel_cells_per_axis})")
        if not 2 <= voxel_cells_per_axis <= 1024:
            raise ValueError(f"DeformationGraph: voxel_cells_per_axis must be in [2, 1024], not {voxel_cells_per_axis}")
        if cell_capacity < 1:
            raise ValueError(f"DeformationGraph: cell_capacity must be >= 1, not {cell_capacity}")
        self.capacity = int(capacity)
        self.voxel_cells_per_axis = int(voxel_cells_per_axis)
        self.voxel_block_size = int(voxel_block_size)
        self.cell_capacity = int(cell_capacity)
        cap = self.capacity

        # ---- state: one row per node -------------------------------------------------------
        #: (cap,) vec3 f32, metres: reference position g_k (a sampled reference surfel).
        self.ref_pos = ti.Vector.field(3, ti.f32, shape=cap, layout=ti.Layout.SOA)
        #: (cap,) vec3 f32, metres: node position in the live frame (the warp's image of g_k).
        self.live_pos = ti.Vector.field(3, ti.f32, shape=cap, layout=ti.Layout.SOA)
        #: (cap,) vec8 f32: unit dual quaternion, (real wxyz, dual wxyz); identity at sampling.
        self.dq = ti.Vector.field(8, ti.f32, shape=cap, layout=ti.Layout.SOA)
        #: (cap,) ivec8 i32: the 8 nearest other nodes closer than the edge limit, nearest first,
        #: -1 padding.
        self.neighbours = ti.Vector.field(NODE_NEIGHBOURS, ti.i32, shape=cap, layout=ti.Layout.SOA)
        #: (cap,) i32 0/1: on-body node (its source surfel was on-body).
        self.on_body = ti.field(ti.i32, shape=cap)

        # ---- runtime scalars (0-D) ---------------------------------------------------------
        self.count = ti.field(ti.i32, shape=())          # live nodes
        self.dropped = ti.field(ti.i32, shape=())        # node appends refused (capacity)
        self.node_radius = ti.field(ti.f32, shape=())    # r_node, metres
        self.node_radius[None] = float(node_radius)
        #: float, metres: host copy of ``node_radius`` (set with it here and in ``from_numpy``),
        #: so host code that needs r_node does not read the device.
        self.node_radius_host = float(node_radius)

        # ---- sampler scratch: sparse voxel grid --------------------------------------------
        nv, b = self.voxel_cells_per_axis, self.voxel_block_size
        # Per voxel (all 0 while inactive): voxel_key i64, the best candidate's packed
        # (inverted squared distance to the voxel centre) << 32 | (surfel capacity - surfel index);
        # voxel_src i32, that surfel's index; voxel_pos vec3 f32 metres, its reference position;
        # voxel_state i32, VOXEL_UNDECIDED / _ACCEPTED / _REJECTED.
        # A tree of its own with low SNode ids (tifusion.fields.sparse).
        grid = sparse.cells(VOXEL_MEMBERS, nv // b, b)
        self._sparse = grid
        self.voxel_key = grid["voxel_key"]
        self.voxel_src = grid["voxel_src"]
        self.voxel_state = grid["voxel_state"]
        self.voxel_pos = grid["voxel_pos"]
        self.voxel_block_snode = grid.block_snode
        self.voxel_snode = grid.cell_snode
        # (nv/b)³ bits (u32 words, sparse.claim_field): set while a sampling call has claimed
        # the block's activation.
        self._voxel_claim = sparse.claim_field(nv // b)
        #: () ivec3: world voxel coordinates of local voxel (0, 0, 0) (even, so 2×2×2 cells align).
        self.voxel_base = ti.Vector.field(3, ti.i32, shape=())
        #: () f32, metres: voxel edge of the last sampling call.
        self.voxel_size = ti.field(ti.f32, shape=())
        #: (cell_capacity,) ivec3: occupied 2×2×2-voxel cells (local cell coordinates), n_cells live.
        self.cell_list = ti.Vector.field(3, ti.i32, shape=self.cell_capacity, layout=ti.Layout.SOA)
        self.n_cells = ti.field(ti.i32, shape=())

    # ------------------------------------------------------------------ device side

    @ti.func
    def _func_append(self):
        """Reserve one node row: its index, or -1 (and ``dropped`` + 1) past capacity.

        Same contract as ``Surfels._func_append``: read ``count`` only after the appending loop.
        """
        return ti_reserve_row(self.count, self.dropped, ti.static(self.capacity))

    # ------------------------------------------------------------------ host side

    def node_count(self) -> int:
        """The live node count (a host read)."""
        return int(self.count[None])

    def clear(self) -> None:
        """Remove every node (count and dropped to 0); r_node is kept."""
        self.count[None] = 0
        self.dropped[None] = 0

    def to_numpy(self) -> dict:
        """The live nodes as numpy: ``ref_pos``/``live_pos`` (n,3) f32 m, ``dq`` (n,8) f32
        (real wxyz, dual wxyz), ``neighbours`` (n,8) i32, ``on_body`` (n,) i32, ``count``,
        ``dropped``, ``node_radius`` (m)."""
        n = self.node_count()
        return {
            "ref_pos": self.ref_pos.to_numpy()[:n],
            "live_pos": self.live_pos.to_numpy()[:n],
            "dq": self.dq.to_numpy()[:n],
            "neighbours": self.neighbours.to_numpy()[:n],
            "on_body": self.on_body.to_numpy()[:n],
            "count": n,
            "dropped": int(self.dropped[None]),
            "node_radius": float(self.node_radius[None]),
        }

    def from_numpy(self, d: dict) -> None:
        """Replace the nodes with a ``to_numpy`` dict. ``ref_pos`` is required; ``live_pos``
        defaults to it, ``dq`` to identity, ``neighbours`` to -1, ``on_body`` to 0; ``node_radius``
        and ``dropped`` are kept unless given. Unknown keys are an error."""
        known = {"ref_pos", "live_pos", "dq", "neighbours", "on_body", "count", "dropped", "node_radius"}
        unknown = set(d) - known
        if unknown:
            raise KeyError(f"DeformationGraph.from_numpy: unknown keys {sorted(unknown)}")
        ref = np.asarray(d["ref_pos"], np.float32).reshape(-1, 3)
        n = len(ref)
        if "count" in d and int(d["count"]) != n:
            raise ValueError(f"DeformationGraph.from_numpy: count {d['count']} != {n} rows")
        if n > self.capacity:
            raise CapacityError("DeformationGraph.from_numpy", 0, n, self.capacity)
        cap = self.capacity

        def padded(key, comps, dtype, default):
            full = np.empty((cap, comps) if comps > 1 else (cap,), dtype)
            full[...] = default
            if key in d:
                a = np.asarray(d[key], dtype)
                if a.shape != full[:n].shape:
                    raise ValueError(f"DeformationGraph.from_numpy: {key!r} has shape {a.shape}, "
                                     f"expected {full[:n].shape}")
                full[:n] = a
            return full

        ref_full = padded("ref_pos", 3, np.float32, 0.0)
        self.ref_pos.from_numpy(ref_full)
        live = padded("live_pos", 3, np.float32, 0.0)
        if "live_pos" not in d:
            live = ref_full
        self.live_pos.from_numpy(live)
        self.dq.from_numpy(padded("dq", 8, np.float32, DQ_IDENTITY))
        self.neighbours.from_numpy(padded("neighbours", NODE_NEIGHBOURS, np.int32, -1))
        self.on_body.from_numpy(padded("on_body", 1, np.int32, 0))
        self.count[None] = n
        if "dropped" in d:
            self.dropped[None] = int(d["dropped"])
        if "node_radius" in d:
            r = float(d["node_radius"])
            if not r > 0.0:
                raise ValueError(f"DeformationGraph.from_numpy: node_radius must be > 0, not {r}")
            self.node_radius[None] = r
            self.node_radius_host = r
