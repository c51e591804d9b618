"""Sparse cell grids (``pointer → bitmasked``), each in an SNode tree of its own with low ids.

Taichi's LLVM runtime (CPU and CUDA) keeps per-SNode tables of ``MAX_SNODE_ID`` = 1024 entries
(``taichi_max_num_snodes``: element lists, node allocators, ambient elements), indexed by the
SNode's id, and fills them for **every** SNode of a tree that holds a sparse SNode. Ids are
handed out program-wide in creation order, so a sparse grid created after a thousand other
SNodes (one ``SurfelFusion`` uses about a thousand: every vector or matrix component is one)
writes past those tables and corrupts the runtime: a crash later, elsewhere. Two rules keep it
safe, and this module implements both:

1. every sparse grid lives in a small tree of its own (``cells``), never in ``ti.root``'s
   tree with the dense fields created before it (which would make all of them count);
2. a grid whose ids would reach the limit is refused with a clear error instead; a program that
   builds many containers calls ``reserve`` first, which creates the grids it will need while
   the ids are still low, and ``cells`` then hands those out.

Grids are identified by their layout (member names and types, blocks per axis, block size);
a reservation is used by the next ``cells`` call with the same layout. Reservations belong to
one Taichi runtime and are dropped when it is reset.
"""

import taichi as ti
from taichi.lang import impl

#: Size of the Taichi runtime's per-SNode tables: every SNode of a tree holding a sparse SNode
#: must have a smaller id.
MAX_SNODE_ID = 1024

_state = {"runtime": None, "free": {}, "shared": {}}


class SparseCells:
    """One ``pointer(ti.ijk, blocks) → bitmasked(ti.ijk, block)`` grid and its member fields.

    ``block_snode``, ``cell_snode``: the two SNodes; ``fields``: name → the field placed in each
    cell (``ti.field`` or ``ti.Vector.field``); ``ids``: the tree's SNode ids. Host-side
    bookkeeping of its users: ``claims``, the block-claim bits that go with the tree's active
    blocks (``claim_field``; made by the first user that needs them); ``shared``, the name of a
    grid that ``shared`` hands to several users (None: one owner); ``owner``, the user whose
    contents the cells hold (set by that user when it writes them).
    """

    def __init__(self, block_snode, cell_snode, fields, ids, key=None):
        self.block_snode = block_snode
        self.cell_snode = cell_snode
        self.fields = fields
        self.ids = ids
        self.key = key
        self.claims = None
        self.shared = None
        self.owner = None

    def __getitem__(self, name):
        return self.fields[name]


def _free_lists():
    rt = impl.get_runtime().prog
    if _state["runtime"] is not rt:              # a new (or reset) Taichi runtime
        _state["runtime"] = rt
        _state["free"] = {}
        _state["shared"] = {}
    return _state["free"]


def _shared_table():
    _free_lists()
    return _state["shared"]


def _key(members, blocks, block):
    return tuple((name, str(dtype), int(n)) for name, dtype, n in members), int(blocks), int(block)


def _next_snode_id() -> int:
    """The id the next SNode will get: read off a one-field dense tree (dense trees are harmless
    at any id), so a grid that would pass the limit is refused before it exists."""
    fb = ti.FieldsBuilder()
    probe = ti.field(ti.i8)
    fb.dense(ti.i, 1).place(probe)
    fb.finalize()
    return probe.snode.ptr.id + 1


def _build(members, blocks, block) -> SparseCells:
    n_ids = 3 + sum(int(n) for _, _, n in members)          # root, pointer, bitmasked, members
    last = _next_snode_id() + n_ids - 1
    if last >= MAX_SNODE_ID:
        names = ", ".join(name for name, _, _ in members)
        raise RuntimeError(
            f"a sparse grid ({names}) would get SNode ids up to {last}, at or beyond the "
            f"{MAX_SNODE_ID} that Taichi's sparse runtime can hold (its per-SNode tables would be "
            f"overrun and memory corrupted); create sparse grids before the other containers: call "
            f"tifusion.fields.sparse.reserve(...) first (tifusion.Reconstructor does), or use fewer "
            f"containers in one Taichi runtime")
    fb = ti.FieldsBuilder()
    fields = {}
    for name, dtype, n in members:
        fields[name] = ti.field(dtype) if int(n) == 1 else ti.Vector.field(int(n), dtype)
    block_snode = fb.pointer(ti.ijk, int(blocks))
    cell_snode = block_snode.bitmasked(ti.ijk, int(block))
    cell_snode.place(*fields.values())
    ids = [block_snode.ptr.id, cell_snode.ptr.id]
    for f in fields.values():
        members_ = f._get_field_members() if hasattr(f, "_get_field_members") else [f]
        ids += [m.ptr.snode().id for m in members_]
    fb.finalize()
    if max(ids) >= MAX_SNODE_ID:       # the prediction above failed: say so rather than corrupt
        raise RuntimeError(f"sparse grid ({', '.join(fields)}) got SNode id {max(ids)} >= {MAX_SNODE_ID}")
    return SparseCells(block_snode, cell_snode, fields, ids, _key(members, blocks, block))


def reserve(members, blocks: int, block: int, copies: int = 1) -> None:
    """Have ``copies`` grids of this layout ready for later ``cells`` calls: as many are created
    now as are missing from those already free (reserved or released), so a second owner of
    the same grids (a new engine after ``release``) creates none.

    ``members``: sequence of (name, dtype, components) placed in every cell; ``blocks``: pointer
    blocks per axis; ``block``: cells per block per axis.
    """
    free = _free_lists().setdefault(_key(members, blocks, block), [])
    for _ in range(int(copies) - len(free)):
        free.append(_build(members, blocks, block))


def cells(members, blocks: int, block: int) -> SparseCells:
    """A grid of this layout: a reserved one if any is left, else a new tree (refused with a
    RuntimeError when its SNode ids would reach ``MAX_SNODE_ID``)."""
    free = _free_lists().get(_key(members, blocks, block))
    if free:
        return free.pop(0)
    return _build(members, blocks, block)


def shared(members, blocks: int, block: int, name: str) -> SparseCells:
    """The one grid of this layout that every call naming ``name`` gets, in this runtime (taken
    like ``cells`` at the first call). For users that each rewrite the whole grid before they
    read it, never holding contents across another user's turn: one sparse tree, and the memory
    Taichi's runtime keeps for it (its node and element lists, tens of MB of the CUDA pool),
    instead of one per user. A user marks the grid as its own when it writes it (``owner``) and
    checks that it still is before it reads (``tifusion.fields.hashgrid.PointHashGrid``)."""
    table = _shared_table()
    key = (str(name), _key(members, blocks, block))
    grid = table.get(key)
    if grid is None:
        grid = cells(members, blocks, block)
        grid.shared = str(name)
        table[key] = grid
    return grid


def reserved(members, blocks: int, block: int) -> int:
    """Grids of this layout reserved and not yet taken."""
    return len(_free_lists().get(_key(members, blocks, block), []))


def release(grid: SparseCells) -> None:
    """Hand a grid back for a later ``cells`` call with its layout (its owner must not use it
    again; the next owner finds it as it was left: every user clears it before each build).
    A shared grid stays its name's (``shared``): releasing it does nothing."""
    if grid.shared is not None:
        return
    grid.owner = None
    free = _free_lists().setdefault(grid.key, [])
    if all(g is not grid for g in free):
        free.append(grid)


# ---- block claims: one bit a pointer block -------------------------------------------------
# A build that activates blocks from many threads lets one thread per block do it (each thread
# finding a block empty would otherwise take its lock). The claim flags are one bit a block in
# u32 words, (blocks³ / 32) words: 0.26 MB for 128³ blocks, where an i32 a block was 8.4 MB.


def claim_words(blocks: int) -> int:
    """u32 words holding one claim bit for each of ``blocks``³ pointer blocks."""
    return max(-(-int(blocks) ** 3 // 32), 1)


def claim_field(blocks: int):
    """The (claim_words(blocks),) u32 claim bits of a grid of ``blocks``³ blocks, all 0."""
    return ti.field(ti.u32, shape=claim_words(blocks))


@ti.func
def _func_claim_slot(b, blocks):
    lin = (b[0] * blocks + b[1]) * blocks + b[2]
    return lin >> 5, ti.u32(1) << ti.cast(lin & 31, ti.u32)


@ti.func
def ti_claim_block(claims: ti.template(), b, blocks):
    """1 for the one caller that sets block ``b``'s (ivec3, block coordinates) claim bit, 0 for
    every other (``blocks``: blocks per axis)."""
    w, bit = _func_claim_slot(b, blocks)
    won = 0
    if (claims[w] & bit) == ti.u32(0):       # a plain read first: most callers find it claimed
        old = ti.atomic_or(claims[w], bit)
        won = ti.select((old & bit) == ti.u32(0), 1, 0)
    return won


@ti.func
def ti_clear_claim(claims: ti.template(), b, blocks):
    """Zero the word that holds block ``b``'s claim bit. Called for every active block of a grid
    in whose blocks each set bit was claimed (and activated), this clears all claims."""
    w, _ = _func_claim_slot(b, blocks)
    claims[w] = ti.u32(0)
