"""Taichi field container of the surfel model: ``S_ref`` and ``S_live`` on one index.

A surfel (ALGORITHM.md §1) is a position v ∈ R³, a unit normal n, a radius r > 0 (metres), a
confidence c, its creation and last-observation frames t_init / t_obs and a colour. Row i of
every per-surfel field describes the same surfel, in the reference frame (``ref_*``) and warped
into the current frame (``live_*``); colour and times are stored once. Each surfel also keeps its
4 nearest deformation-graph nodes with their skinning weights, its on-body flag and its 4 nearest
body vertices with their weights (written by the body KNN).

Layout. Per-surfel data are dense arrays of ``capacity`` rows plus a 0-D live count: rows
``0..count-1`` are live. Dense arrays beat a ``dynamic`` SNode here: row i is a plain offset
(a ``dynamic`` access walks its chunk list), appends reserve rows with one atomic add on the
count, and compaction keeps the live rows a prefix, so activity never needs a sparse structure.
Every vector field is SoA (``layout=ti.Layout.SOA``): one array per component, so neighbouring
threads (neighbouring surfels) read neighbouring addresses.

Appends. Device code reserves a row with ``_func_append`` (refused past capacity: it returns -1
and counts the surfel in ``dropped``; nothing is written out of bounds); ``append_from`` moves a
whole staging container's surfels in, in order, in one launch. The host path ``append_numpy``
raises ``CapacityError`` instead of dropping.

Compaction (``compact``) is stable: kept surfels keep their relative order, so the spatial
coherence of rows appended together (fusion appends in image order) survives and warps keep
reading neighbouring memory. It runs a device prefix sum over the keep flags and moves every
per-surfel field through a shadow copy of the fields (the same double buffer SurfelWarp keeps for
its surfel geometry): rows cannot be moved in place in parallel, since a row's destination may not
have been read yet.
"""

import numpy as np
import taichi as ti
from .oriented import data_oriented

from .alloc import ti_reserve_row
from taichi.lang import impl as _ti_impl

# SurfelWarp's surfel capacity.
SURFEL_CAPACITY = 500_000

# Chunk of the compaction's prefix sum: one thread scans this many keep flags serially, and the
# chunk sums are scanned again in groups of as many (two levels cover 128² · 128 ≈ 2M rows with
# a serial pass over at most 128 group sums; larger capacities only lengthen that pass).
COMPACT_CHUNK = 128

# The compaction moves rows through a shadow copy of the per-surfel fields in this many windows
# of destination rows, one after another, so the shadow holds capacity / COMPACT_WINDOWS rows
# (18 MB instead of 72 MB at the default capacity) for two more device tasks per window.
COMPACT_WINDOWS = 4

# Host-side row groups of the per-surfel fields: (name, components, numpy dtype). ``color`` is
# stored packed (one u32 a surfel) and exchanged with numpy as (n, 3) u8.
PER_SURFEL = (
    ("ref_pos_conf", 4, np.float32),
    ("ref_normal_radius", 4, np.float32),
    ("live_pos_conf", 4, np.float32),
    ("live_normal_radius", 4, np.float32),
    ("color", 3, np.uint8),
    ("t_init", 1, np.int32),
    ("t_obs", 1, np.int32),
    ("node_ids", 4, np.int32),
    ("node_weights", 4, np.float32),
    ("on_body", 1, np.int32),
    ("body_ids", 4, np.int32),
    ("body_weights", 4, np.float32),
)


class CapacityError(ValueError):
    """A host-side bulk append or load would exceed a container's capacity."""

    def __init__(self, what: str, count: int, requested: int, capacity: int):
        self.count = int(count)
        self.requested = int(requested)
        self.capacity = int(capacity)
        super().__init__(f"{what}: {self.count} live + {self.requested} new = "
                         f"{self.count + self.requested} > capacity {self.capacity}")


def _require_taichi() -> None:
    """Raise a clear error when a container is built before ``tifusion.init``."""
    if _ti_impl.get_runtime().prog is None:
        raise RuntimeError("tifusion.init(arch=...) must be called before building fields")


# ---------------------------------------------------------------------------- colour packing
# Integer bit packing, exact: each ti_* has an np_* twin (tests/test_surfels_graph.py checks the
# pairs; they are not in a float TWINS list, whose generic test feeds normal-distributed floats).


@ti.func
def ti_pack_rgb8(rgb):
    """Pack an RGB triple (ints in [0, 255], any int type) into one u32: r | g << 8 | b << 16."""
    r = ti.cast(rgb[0], ti.u32) & ti.u32(0xFF)
    g = ti.cast(rgb[1], ti.u32) & ti.u32(0xFF)
    b = ti.cast(rgb[2], ti.u32) & ti.u32(0xFF)
    return r | (g << ti.u32(8)) | (b << ti.u32(16))


@ti.func
def ti_unpack_rgb8(c):
    """The RGB triple (ivec3 in [0, 255]) of a packed u32 colour."""
    return ti.Vector([ti.cast(c & ti.u32(0xFF), ti.i32), ti.cast((c >> ti.u32(8)) & ti.u32(0xFF), ti.i32),
                      ti.cast((c >> ti.u32(16)) & ti.u32(0xFF), ti.i32)])


def np_pack_rgb8(rgb) -> np.ndarray:
    """(..., 3) u8 RGB → (...,) u32 packed as r | g << 8 | b << 16 (twin of ti_pack_rgb8)."""
    rgb = np.asarray(rgb).astype(np.uint32) & 0xFF
    return (rgb[..., 0] | (rgb[..., 1] << 8) | (rgb[..., 2] << 16)).astype(np.uint32)


def np_unpack_rgb8(c) -> np.ndarray:
    """(...,) u32 packed colour → (..., 3) u8 RGB (twin of ti_unpack_rgb8)."""
    c = np.asarray(c, dtype=np.uint32)
    return np.stack([c & 0xFF, (c >> 8) & 0xFF, (c >> 16) & 0xFF], axis=-1).astype(np.uint8)



# ---------------------------------------------------------------------------- the container


_ND2F = ti.types.ndarray(dtype=ti.f32, ndim=2)
_ND2I = ti.types.ndarray(dtype=ti.i32, ndim=2)
_ND1I = ti.types.ndarray(dtype=ti.i32, ndim=1)
_ND1U = ti.types.ndarray(dtype=ti.u32, ndim=1)


@data_oriented
class Surfels:
    """The surfel model: reference and live records on one index, dense SoA, a 0-D live count.

    All fields have ``capacity`` rows; rows ``0..count-1`` are live, the others are garbage.
    Units: metres for positions and radii, frames for times; confidence is a count of fused
    observations (SurfelWarp caps it at 2400).
    """

    def __init__(self, capacity: int = SURFEL_CAPACITY):
        _require_taichi()
        if capacity < 1:
            raise ValueError(f"Surfels: capacity must be >= 1, not {capacity}")
        self.capacity = int(capacity)
        cap = self.capacity

        # ---- state: one row per surfel -----------------------------------------------------
        #: (cap,) vec4 f32: reference position (x, y, z metres) and confidence c.
        self.ref_pos_conf = self._vec(4, ti.f32)
        #: (cap,) vec4 f32: reference unit normal (x, y, z) and radius r (metres, > 0).
        self.ref_normal_radius = self._vec(4, ti.f32)
        #: (cap,) vec4 f32: live position (metres) and confidence (the same c as ref).
        self.live_pos_conf = self._vec(4, ti.f32)
        #: (cap,) vec4 f32: live unit normal and radius (metres).
        self.live_normal_radius = self._vec(4, ti.f32)
        #: (cap,) u32: colour packed r | g << 8 | b << 16 (ti_pack_rgb8), one 4-byte load a surfel.
        self.color = ti.field(ti.u32, shape=cap)
        #: (cap,) i32: frame index of creation t_init and of the last observation t_obs.
        self.t_init = ti.field(ti.i32, shape=cap)
        self.t_obs = ti.field(ti.i32, shape=cap)
        #: (cap,) ivec4 i32: the 4 nearest graph nodes, nearest first, -1 padding.
        self.node_ids = self._vec(4, ti.i32)
        #: (cap,) vec4 f32: their skinning weights exp(-d²/(2 r_node²)), normalised; 0 padding.
        self.node_weights = self._vec(4, ti.f32)
        #: (cap,) i32 0/1: on-body flag (i32 so the body KNN writes it directly).
        self.on_body = ti.field(ti.i32, shape=cap)
        #: (cap,) ivec4 i32: the 4 nearest body vertices, -1 padding.
        self.body_ids = self._vec(4, ti.i32)
        #: (cap,) vec4 f32: their interpolation weights (normalised inverse squared distance).
        self.body_weights = self._vec(4, ti.f32)

        # ---- runtime scalars (0-D) ---------------------------------------------------------
        self.count = ti.field(ti.i32, shape=())              # live surfels
        self.dropped = ti.field(ti.i32, shape=())            # device appends refused (capacity)
        self.last_append_start = ti.field(ti.i32, shape=())  # first row of the last batch append
        self.last_append_count = ti.field(ti.i32, shape=())  # rows it appended
        self.last_removed = ti.field(ti.i32, shape=())       # rows the last compact removed

        # ---- scratch shared by the KNN passes over surfels ---------------------------------
        # BodyKNN queries read ref_pos_conf's xyz in place and write distances and a flag here.
        #: (cap,) vec4 f32, metres: KNN distances; (cap,) i32: KNN flag output.
        self.scratch_dist = self._vec(4, ti.f32)
        self.scratch_flag = ti.field(ti.i32, shape=cap)

        # ---- scratch of compact ------------------------------------------------------------
        self._per_surfel = [self.ref_pos_conf, self.ref_normal_radius, self.live_pos_conf,
                            self.live_normal_radius, self.color, self.t_init, self.t_obs, self.node_ids,
                            self.node_weights, self.on_body, self.body_ids, self.body_weights]
        #: rows a compaction window moves (⌈capacity / COMPACT_WINDOWS⌉) and the windows.
        self._window = -(-cap // COMPACT_WINDOWS)
        self._n_windows = -(-cap // self._window)
        #: shadow of every per-surfel field for one window: (window,) rows, same dtypes.
        self._shadow = [self._like(f, self._window) for f in self._per_surfel]
        #: (cap,) i32: source row of each destination row of the compaction.
        self._src = ti.field(ti.i32, shape=cap)
        self._n_chunks = (cap + COMPACT_CHUNK - 1) // COMPACT_CHUNK
        self._n_groups = (self._n_chunks + COMPACT_CHUNK - 1) // COMPACT_CHUNK
        #: kept rows per chunk, their offsets within a group; per-group sums and offsets.
        self._chunk_sum = ti.field(ti.i32, shape=self._n_chunks)
        self._chunk_off = ti.field(ti.i32, shape=self._n_chunks)
        self._group_sum = ti.field(ti.i32, shape=self._n_groups)
        self._group_off = ti.field(ti.i32, shape=self._n_groups)
        self._new_count = ti.field(ti.i32, shape=())
        self._first_hole = ti.field(ti.i32, shape=())        # first removed row (count if none)
        self._append_base = ti.field(ti.i32, shape=())
        self._append_fit = ti.field(ti.i32, shape=())

    def _vec(self, n, dtype):
        return ti.Vector.field(n, dtype, shape=self.capacity, layout=ti.Layout.SOA)

    def _like(self, f, rows):
        if isinstance(f, ti.MatrixField):
            return ti.Vector.field(f.n, f.dtype, shape=rows, layout=ti.Layout.SOA)
        return ti.field(f.dtype, shape=rows)

    # ------------------------------------------------------------------ device-side appends

    @ti.func
    def _func_append(self):
        """Reserve one row: its index, or -1 (and ``dropped`` + 1) when the container is full.

        An atomic add hands out the row; a refused thread takes its increment back, so ``count``
        ends at most at capacity. Inside the appending loop ``count`` may read above capacity for
        a moment: read it only after the loop.
        """
        return ti_reserve_row(self.count, self.dropped, ti.static(self.capacity))

    @ti.func
    def _func_init(self, i, position, confidence, normal, radius, color, t):
        """Write a new surfel into row i: ref = live, t_init = t_obs = t, no neighbours, far-body.

        ``position``/``normal`` vec3 f32 (metres / unit), ``confidence``/``radius`` f32,
        ``color`` packed u32, ``t`` i32 frame index.
        """
        pc = ti.Vector([position[0], position[1], position[2], confidence], dt=ti.f32)
        nr = ti.Vector([normal[0], normal[1], normal[2], radius], dt=ti.f32)
        self.ref_pos_conf[i] = pc
        self.live_pos_conf[i] = pc
        self.ref_normal_radius[i] = nr
        self.live_normal_radius[i] = nr
        self.color[i] = color
        self.t_init[i] = t
        self.t_obs[i] = t
        self.node_ids[i] = ti.Vector([-1, -1, -1, -1], dt=ti.i32)
        self.node_weights[i] = ti.Vector([0.0, 0.0, 0.0, 0.0], dt=ti.f32)
        self.on_body[i] = 0
        self.body_ids[i] = ti.Vector([-1, -1, -1, -1], dt=ti.i32)
        self.body_weights[i] = ti.Vector([0.0, 0.0, 0.0, 0.0], dt=ti.f32)

    def append_from(self, src: "Surfels", clear_source: bool = True) -> None:
        """Append all live surfels of ``src`` (another Surfels, e.g. a staging buffer), in order.

        One launch, no host read: the rows are reserved as one block at the current count; what
        does not fit is counted in ``dropped``. ``last_append_start``/``last_append_count`` give
        the rows written. ``clear_source`` empties ``src`` afterwards.
        """
        if src is self:
            raise ValueError("Surfels.append_from: source and destination are the same container")
        self._kernel_append_from(src, int(bool(clear_source)))

    @ti.kernel
    def _kernel_append_from(self, src: ti.template(), clear_source: ti.i32):
        n = src.count[None]
        base = self.count[None]
        fit = ti.max(ti.min(n, self.capacity - base), 0)
        self._append_base[None] = base
        self._append_fit[None] = fit
        self.count[None] = base + fit
        self.dropped[None] += n - fit
        self.last_append_start[None] = base
        self.last_append_count[None] = fit
        for j in range(src.capacity):
            if j < self._append_fit[None]:
                d = self._append_base[None] + j
                for k in ti.static(range(len(self._per_surfel))):
                    self._per_surfel[k][d] = src._per_surfel[k][j]
        if clear_source != 0:
            src.count[None] = 0

    # ------------------------------------------------------------------ compaction

    def compact(self, keep: ti.Field) -> None:
        """Remove the live surfels whose ``keep`` flag is 0, keeping the others' order (stable).

        ``keep``: an integer field of at least ``capacity`` rows, row i the flag of surfel i.
        One launch, no host read; ``count`` and ``last_removed`` are updated on the device.
        """
        if keep.shape[0] < self.capacity:
            raise ValueError(f"Surfels.compact: keep field has {keep.shape[0]} rows < capacity {self.capacity}")
        self._kernel_compact(keep)

    @ti.kernel
    def _kernel_compact(self, keep: ti.template()):
        F = ti.static(COMPACT_CHUNK)
        n0 = ti.static(self._n_chunks)
        n1 = ti.static(self._n_groups)
        self._first_hole[None] = self.count[None]
        # 1. kept rows per chunk (one thread a chunk: F contiguous flags) and the first hole
        for c in range(n0):
            n = self.count[None]
            s = 0
            for j in range(F):
                i = c * F + j
                if i < n:
                    if keep[i] != 0:
                        s += 1
                    else:
                        ti.atomic_min(self._first_hole[None], i)
            self._chunk_sum[c] = s
        # 2. exclusive scan of the chunk sums within each group of F chunks
        for g in range(n1):
            s = 0
            for j in range(F):
                c = g * F + j
                if c < n0:
                    self._chunk_off[c] = s
                    s += self._chunk_sum[c]
            self._group_sum[g] = s
        # 3. exclusive scan of the group sums (one thread; n1 ≤ 128 up to ~2M rows)
        for _ in range(1):
            s = 0
            for g in range(n1):
                self._group_off[g] = s
                s += self._group_sum[g]
            self._new_count[None] = s
        # 4. source row of every destination row
        for c in range(n0):
            n = self.count[None]
            o = self._group_off[c // F] + self._chunk_off[c]
            for j in range(F):
                i = c * F + j
                if i < n and keep[i] != 0:
                    self._src[o] = i
                    o += 1
        # 5. Destination rows from the first hole on (rows before it do not move), a window of
        #    WIN rows at a time: its sources into the shadow, then the shadow into its rows. A
        #    source row is never before its destination, so a window reads no row that an earlier
        #    window wrote, and writes none that a later window reads.
        WIN = ti.static(self._window)
        for w in ti.static(range(self._n_windows)):
            for t in range(WIN):
                j = self._first_hole[None] + w * WIN + t
                if j < self._new_count[None]:
                    i = self._src[j]
                    for k in ti.static(range(len(self._per_surfel))):
                        self._shadow[k][t] = self._per_surfel[k][i]
            for t in range(WIN):
                j = self._first_hole[None] + w * WIN + t
                if j < self._new_count[None]:
                    for k in ti.static(range(len(self._per_surfel))):
                        self._per_surfel[k][j] = self._shadow[k][t]
        self.last_removed[None] = self.count[None] - self._new_count[None]
        self.count[None] = self._new_count[None]

    def _check_range(self, what, start, count):
        if start < 0 or count < 0 or start + count > self.capacity:
            raise ValueError(f"Surfels.{what}: rows {start}..{start + count} outside [0, {self.capacity}]")

    # ------------------------------------------------------------------ host side

    def live_count(self) -> int:
        """The live count (a host read)."""
        return int(self.count[None])

    def last_append_range(self) -> tuple:
        """``(start, count)`` of the last ``append_from`` / ``append_numpy`` (host reads)."""
        return int(self.last_append_start[None]), int(self.last_append_count[None])

    def clear(self) -> None:
        """Empty the container (count and dropped to 0)."""
        self.count[None] = 0
        self.dropped[None] = 0
        self.last_append_start[None] = 0
        self.last_append_count[None] = 0
        self.last_removed[None] = 0

    @staticmethod
    def _rows(d: dict) -> dict:
        """Validated, typed per-surfel arrays of a numpy dict, defaults filled in."""
        known = {name for name, _, _ in PER_SURFEL} | {"count", "dropped"}
        unknown = set(d) - known
        if unknown:
            raise KeyError(f"Surfels: unknown keys {sorted(unknown)}")
        for need in ("ref_pos_conf", "ref_normal_radius"):
            if need not in d:
                raise KeyError(f"Surfels: missing key {need!r}")
        n = len(d["ref_pos_conf"])
        defaults = {"live_pos_conf": d["ref_pos_conf"], "live_normal_radius": d["ref_normal_radius"],
                    "node_ids": -1, "body_ids": -1}
        rows = {}
        for name, comps, dtype in PER_SURFEL:
            shape = (n, comps) if comps > 1 else (n,)
            value = d.get(name, defaults.get(name, 0))
            a = np.broadcast_to(np.asarray(value), shape) if np.ndim(value) == 0 else np.asarray(value)
            if a.shape != shape:
                raise ValueError(f"Surfels: {name!r} has shape {a.shape}, expected {shape}")
            rows[name] = np.ascontiguousarray(a, dtype=dtype)
        rows["color"] = np_pack_rgb8(rows["color"])
        return rows

    def append_numpy(self, d: dict) -> tuple:
        """Append surfels from numpy rows; returns ``(start, n)``. Raises CapacityError if they
        do not all fit (nothing is written then).

        Keys (n rows each): ``ref_pos_conf`` (n,4) f32 and ``ref_normal_radius`` (n,4) f32 are
        required; ``live_*`` default to the ref values, ``color`` (n,3) u8 to 0, ``t_init``/
        ``t_obs`` (n,) i32 to 0, ``node_ids``/``body_ids`` (n,4) i32 to -1, ``node_weights``/
        ``body_weights`` (n,4) f32 and ``on_body`` (n,) i32 to 0. Unknown keys are an error.
        """
        rows = self._rows(d)
        n = len(rows["t_init"])
        base = self.live_count()
        if base + n > self.capacity:
            raise CapacityError("Surfels.append_numpy", base, n, self.capacity)
        if n:
            self._kernel_import(base, n, *[rows[name] for name, _, _ in PER_SURFEL])
        self.count[None] = base + n
        self.last_append_start[None] = base
        self.last_append_count[None] = n
        return base, n

    def to_numpy(self) -> dict:
        """The live surfels as numpy, sliced to the count: one key per per-surfel field (shapes
        as in ``append_numpy``; ``color`` unpacked to (n,3) u8), plus ``count`` and ``dropped``."""
        n = self.live_count()
        out = {}
        for name, comps, dtype in PER_SURFEL:
            shape = (n, comps) if comps > 1 else (n,)
            out[name] = np.zeros(n, np.uint32) if name == "color" else np.zeros(shape, dtype)
        if n:
            self._kernel_export(n, *[out[name] for name, _, _ in PER_SURFEL])
        out["color"] = np_unpack_rgb8(out["color"])
        out["count"] = n
        out["dropped"] = int(self.dropped[None])
        return out

    def from_numpy(self, d: dict) -> None:
        """Replace the contents with a ``to_numpy`` dict (or any ``append_numpy`` dict)."""
        rows = self._rows(d)
        n = len(rows["t_init"])
        if "count" in d and int(d["count"]) != n:
            raise ValueError(f"Surfels.from_numpy: count {d['count']} != {n} rows")
        if n > self.capacity:
            raise CapacityError("Surfels.from_numpy", 0, n, self.capacity)
        self.clear()
        if n:
            self._kernel_import(0, n, *[rows[name] for name, _, _ in PER_SURFEL])
        self.count[None] = n
        self.dropped[None] = int(d.get("dropped", 0))

    @ti.kernel
    def _kernel_export(self, n: ti.i32, ref_pos_conf: _ND2F, ref_normal_radius: _ND2F, live_pos_conf: _ND2F,
                       live_normal_radius: _ND2F, color: _ND1U, t_init: _ND1I, t_obs: _ND1I, node_ids: _ND2I,
                       node_weights: _ND2F, on_body: _ND1I, body_ids: _ND2I, body_weights: _ND2F):
        for i in range(n):
            for c in ti.static(range(4)):
                ref_pos_conf[i, c] = self.ref_pos_conf[i][c]
                ref_normal_radius[i, c] = self.ref_normal_radius[i][c]
                live_pos_conf[i, c] = self.live_pos_conf[i][c]
                live_normal_radius[i, c] = self.live_normal_radius[i][c]
                node_ids[i, c] = self.node_ids[i][c]
                node_weights[i, c] = self.node_weights[i][c]
                body_ids[i, c] = self.body_ids[i][c]
                body_weights[i, c] = self.body_weights[i][c]
            color[i] = self.color[i]
            t_init[i] = self.t_init[i]
            t_obs[i] = self.t_obs[i]
            on_body[i] = self.on_body[i]

    @ti.kernel
    def _kernel_import(self, base: ti.i32, n: ti.i32, ref_pos_conf: _ND2F, ref_normal_radius: _ND2F,
                       live_pos_conf: _ND2F, live_normal_radius: _ND2F, color: _ND1U, t_init: _ND1I,
                       t_obs: _ND1I, node_ids: _ND2I, node_weights: _ND2F, on_body: _ND1I, body_ids: _ND2I,
                       body_weights: _ND2F):
        for j in range(n):
            i = base + j
            for c in ti.static(range(4)):
                self.ref_pos_conf[i][c] = ref_pos_conf[j, c]
                self.ref_normal_radius[i][c] = ref_normal_radius[j, c]
                self.live_pos_conf[i][c] = live_pos_conf[j, c]
                self.live_normal_radius[i][c] = live_normal_radius[j, c]
                self.node_ids[i][c] = node_ids[j, c]
                self.node_weights[i][c] = node_weights[j, c]
                self.body_ids[i][c] = body_ids[j, c]
                self.body_weights[i][c] = body_weights[j, c]
            self.color[i] = color[j]
            self.t_init[i] = t_init[j]
            self.t_obs[i] = t_obs[j]
            self.on_body[i] = on_body[j]
