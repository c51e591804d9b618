"""``SurfelFusion``: the body-free SurfelWarp engine — one call per depth frame.

Per frame (ALGORITHM.md §3.1–3.3), each step a few kernel launches on the containers in
``fields/``:

1. upload + preprocess the depth (``solvers.preprocess``);
2. first frame: surfels from every valid foreground pixel, the deformation graph sampled from
   them (``solvers.graph_build``), identity warp; done;
3. rigid projective ICP of the live surfels against the frame (``solvers.rigid_icp``), folded
   into every node transform (left-multiplied), then the surfels and nodes re-warped;
4. the non-rigid Gauss–Newton solve of the node twists (``solvers.warp_solver``, when present);
5. fusion: index map, association, fusion, removal, append (``solvers.fusion``);
6. graph growth over the appended surfels, new nodes taking the blended warp of the nodes
   around them, then the appended surfels' node neighbours;
7. reinitialisation (``reinitialise``) when ``pipeline.reinit_every`` frames have passed since
   the last one, or when the tracking-quality trigger fires: more than
   ``pipeline.reinit_unexplained`` of the frame's foreground measurements were neither fused
   nor covered by the model (a lost part), at least ``pipeline.reinit_min_gap`` frames after
   the previous one. ``reinit_log`` lists them.

Python only orchestrates: no loop over elements, and host reads are the few counts the
graph-growth step needs (documented there), the per-frame counts of the returned dict and, with
the quality trigger on, the fusion counters (one small read).

``state_dict()`` / ``load_state_dict()`` capture and restore everything a run carries from one
frame to the next (``tifusion.checkpoint`` writes it to one file), so a run can stop after any
frame and go on later as if it had not stopped.
"""

import copy
import json
import logging
import time

import taichi as ti
from tifusion.fields.oriented import data_oriented

from .config import Config
from .solvers.dualquat import ti_dq_blend4, ti_dq_from_rt, ti_dq_identity, ti_dq_mul, ti_dq_normalize
from .solvers.warp import ti_warp_counted

log = logging.getLogger("tifusion.fusion")

#: Layout version of ``SurfelFusion.state_dict``; ``load_state_dict`` refuses any other.
STATE_VERSION = 1

# Surfels' 0-D counters beside count and dropped (``Surfels.to_numpy`` holds those two).
_SURFEL_COUNTERS = ("last_append_start", "last_append_count", "last_removed")


def _plain(tree):
    """``tree`` as JSON would give it back (tuples become lists): the form compared below."""
    return json.loads(json.dumps(tree))


def _tree_differences(a, b, prefix: str = "") -> list:
    """Dotted keys where two nested dicts of plain values differ (a key missing on one side too)."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for key in sorted(set(a) | set(b), key=str):
            where = f"{prefix}.{key}" if prefix else str(key)
            if key not in a or key not in b:
                out.append(where)
            else:
                out += _tree_differences(a[key], b[key], where)
        return out
    return [] if json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True) else [prefix or "(value)"]


def _intrinsics_dict(intr):
    from .io.frames import INTRINSICS_KEYS

    return None if intr is None else {k: getattr(intr, k) for k in INTRINSICS_KEYS}


def state_mismatch(state: dict, config=None, intrinsics=None) -> str:
    """Why ``state`` (a ``SurfelFusion.state_dict``) cannot continue a run with ``config`` (a
    Config or its ``to_dict()``) on a camera with ``intrinsics`` (an ``Intrinsics`` or its dict),
    or "" when it can; None skips that check.

    The message names the first kind of mismatch and the keys that differ, on one line.
    """
    if not isinstance(state, dict) or "version" not in state:
        return "not a SurfelFusion state (no version)"
    if state["version"] != STATE_VERSION:
        return f"state layout version {state['version']!r}, this tifusion reads version {STATE_VERSION}"
    want = config.to_dict() if hasattr(config, "to_dict") else config
    diff = [] if config is None else _tree_differences(_plain(state.get("config")), _plain(want))
    if diff:
        more = f" and {len(diff) - 5} more" if len(diff) > 5 else ""
        return (f"it was saved with a different configuration ({', '.join(diff[:5])}{more} differ)")
    if intrinsics is not None and state.get("intrinsics") is not None:
        mine = _intrinsics_dict(intrinsics) if not isinstance(intrinsics, dict) else intrinsics
        diff = _tree_differences(_plain(state["intrinsics"]), _plain(mine))
        if diff:
            pairs = ", ".join(f"{k} {state['intrinsics'].get(k)!r} vs {mine.get(k)!r}" for k in diff)
            return f"it was saved for other camera intrinsics ({pairs})"
    return ""


#: Old nodes a thread of ``BlendedNodeInit``'s parallel scan covers (its chunk).
BLEND_SCAN_CHUNK = 64


@data_oriented
class BlendedNodeInit:
    """Node-initialisation hook for graph growth: a new node at reference position g takes the
    dual-quaternion blend of the 4 nearest existing nodes (Gaussian weights, r_node), as
    SurfelWarp does, so surfels that gain the new node keep the warp they had.

    The nodes that may be blended are those that existed before the growth call: rows below
    the call's first new node inside the sampler (``func_blend_range``); for ``node_dq``, the
    nodes of ``grid``, the ``GraphBuilder``'s node index (current while the sampler runs on it;
    with the builder's ``node_scan`` it may hold fewer, so the sampler uses the parallel path).
    The 4 nearest come from a scan of those nodes (ties to the smaller node index).

    Inside the sampler (``func_blend_range``, called by ``GraphBuilder`` after it has appended a
    call's nodes) the scan is parallel: one thread per (new node, chunk of ``BLEND_SCAN_CHUNK``
    old nodes) keeps its chunk's 4 nearest, then one thread per new node merges the chunks'
    lists in chunk order — the same 4 nodes in the same order as one thread scanning them all
    (``node_dq``, which the first ``max_new`` new nodes of a call no longer wait for: on an H100
    that one-thread scan of ~900 nodes was 0.35 ms a frame, the sampler's longest task). New nodes
    past ``max_new`` in one call (a first frame's graph, a reinitialisation) scan in one thread.
    Scratch: ``max_new`` × ⌈capacity / chunk⌉ × 4 candidates (0.5 MB at the defaults).
    """

    def __init__(self, graph, grid, max_new: int = 256):
        self.graph = graph
        #: a ``PointHashGrid`` over the existing nodes' reference positions (its count is used).
        self.grid = grid
        if int(max_new) < 1:
            raise ValueError(f"BlendedNodeInit: max_new must be >= 1, not {max_new}")
        #: new nodes of one growth call blended by the parallel scan (the rest: one thread each).
        self.max_new = int(max_new)
        self.n_chunks = max(1, -(-int(graph.capacity) // BLEND_SCAN_CHUNK))
        shape = (self.max_new, self.n_chunks, 4)
        #: per (new node, chunk): its 4 nearest old nodes (−1 padding) and squared distances, m².
        self._cand_i = ti.field(ti.i32, shape=shape)
        self._cand_d = ti.field(ti.f32, shape=shape)

    @ti.func
    def _func_insert4(self, best_i, best_d, k, d):
        """The sorted 4-list with candidate (k, d) inserted when strictly nearer than its last."""
        if d < best_d[3]:
            # replace the last, bubble it up (static indices)
            best_d[3] = d
            best_i[3] = k
            for s in ti.static(range(3, 0, -1)):
                if best_d[s] < best_d[s - 1]:
                    best_d[s], best_d[s - 1] = best_d[s - 1], best_d[s]
                    best_i[s], best_i[s - 1] = best_i[s - 1], best_i[s]
        return best_i, best_d

    @ti.func
    def _func_nearest4(self, position, n):
        """Indices (ivec4, nearest first, −1 padding) and squared distances (vec4, m²) of the 4
        nearest of the first ``n`` nodes."""
        g = self.graph
        best_d = ti.Vector([1e30, 1e30, 1e30, 1e30])
        best_i = ti.Vector([-1, -1, -1, -1])
        for k in range(n):
            best_i, best_d = self._func_insert4(best_i, best_d, k, (g.ref_pos[k] - position).norm_sqr())
        return best_i, best_d

    @ti.func
    def _func_blend(self, best_i, best_d):
        """The Gaussian-weighted blend of the listed nodes' transforms (identity for none)."""
        g = self.graph
        out = ti_dq_identity()
        if best_i[0] >= 0:
            r2 = g.node_radius[None] * g.node_radius[None]
            w = ti.Vector([0.0, 0.0, 0.0, 0.0])
            q = ti.Matrix.zero(ti.f32, 4, 8)
            for s in ti.static(range(4)):
                if best_i[s] >= 0:
                    w[s] = ti.exp(-(best_d[s] - best_d[0]) / (2.0 * r2))
                    for c in ti.static(range(8)):
                        q[s, c] = g.dq[best_i[s]][c]
            out = ti_dq_blend4(ti.Vector([q[0, c] for c in ti.static(range(8))]),
                               ti.Vector([q[1, c] for c in ti.static(range(8))]),
                               ti.Vector([q[2, c] for c in ti.static(range(8))]),
                               ti.Vector([q[3, c] for c in ti.static(range(8))]), w)
        return out

    @ti.func
    def node_dq(self, position):
        """The blended transform (real wxyz, dual wxyz) for a node at ``position`` (metres), by a
        scan in the calling thread."""
        best_i, best_d = self._func_nearest4(position, self.grid.count[None])
        return self._func_blend(best_i, best_d)

    @ti.func
    def func_blend_range(self, first):
        """``g.dq`` of the nodes ``first..g.count-1`` (appended by this growth call), blended from
        the ``first`` old nodes by the parallel scan (class docstring). Two top-level loops:
        called at a kernel's top level, its tasks."""
        g = self.graph
        C = ti.static(BLEND_SCAN_CHUNK)
        NCH = ti.static(self.n_chunks)
        MN = ti.static(self.max_new)
        for t in range(MN * NCH):
            j = t // NCH
            c = t % NCH
            n_old = first
            if first + j < g.count[None] and c * C < n_old:
                p = g.ref_pos[first + j]
                best_d = ti.Vector([1e30, 1e30, 1e30, 1e30])
                best_i = ti.Vector([-1, -1, -1, -1])
                for u in range(C):
                    k = c * C + u
                    if k < n_old:
                        best_i, best_d = self._func_insert4(best_i, best_d, k, (g.ref_pos[k] - p).norm_sqr())
                for s in ti.static(range(4)):
                    self._cand_i[j, c, s] = best_i[s]
                    self._cand_d[j, c, s] = best_d[s]
        for j in range(g.capacity):
            if first + j < g.count[None]:
                best_d = ti.Vector([1e30, 1e30, 1e30, 1e30])
                best_i = ti.Vector([-1, -1, -1, -1])
                if j < MN:
                    n_old = first
                    for c in range(NCH):
                        if c * C < n_old:
                            for s in ti.static(range(4)):
                                k = self._cand_i[j, c, s]
                                if k >= 0:
                                    best_i, best_d = self._func_insert4(best_i, best_d, k, self._cand_d[j, c, s])
                else:
                    best_i, best_d = self._func_nearest4(g.ref_pos[first + j], first)
                g.dq[first + j] = self._func_blend(best_i, best_d)


@data_oriented
class _Reinit:
    """Reinitialisation pass: keep the surfels observed at frame t, make live the new reference."""

    @ti.kernel
    def mark(self, s: ti.template(), keep: ti.template(), t: ti.i32):
        for i in range(s.count[None]):
            k = 0
            if s.t_obs[i] == t:
                k = 1
            keep[i] = k
            s.ref_pos_conf[i] = s.live_pos_conf[i]
            s.ref_normal_radius[i] = s.live_normal_radius[i]


# Layout of SurfelFusion._pack (f64): what one frame reads back after fusion.
(_PACK_APPEND_START, _PACK_APPEND_COUNT, _PACK_SURFELS, _PACK_NODES, _PACK_DROPPED_SURFELS,
 _PACK_DROPPED_NODES) = range(6)
_PACK_REPORT = 6          # then the solver's report (its length), then the fusion counters


@data_oriented
class _Counts:
    """The per-frame counts packed into one small field, so reading them is one host read."""

    @ti.kernel
    def gather(self, s: ti.template(), g: ti.template(), out: ti.template()):
        out[0] = s.count[None]
        out[1] = g.count[None]
        out[2] = s.dropped[None]
        out[3] = g.dropped[None]

    @ti.kernel
    def gather_after_fusion(self, s: ti.template(), g: ti.template(), stats: ti.template(),
                            report: ti.template(), out: ti.template()):
        """``_PACK_*`` layout: the append range, the counts, the solver's report and the fusion
        counters, read together once after fusion (f64 holds every count exactly)."""
        out[_PACK_APPEND_START] = ti.cast(s.last_append_start[None], ti.f64)
        out[_PACK_APPEND_COUNT] = ti.cast(s.last_append_count[None], ti.f64)
        out[_PACK_SURFELS] = ti.cast(s.count[None], ti.f64)
        out[_PACK_NODES] = ti.cast(g.count[None], ti.f64)
        out[_PACK_DROPPED_SURFELS] = ti.cast(s.dropped[None], ti.f64)
        out[_PACK_DROPPED_NODES] = ti.cast(g.dropped[None], ti.f64)
        for k in ti.static(range(report.shape[0])):
            out[_PACK_REPORT + k] = ti.cast(report[k], ti.f64)
        for k in ti.static(range(stats.shape[0])):
            out[_PACK_REPORT + report.shape[0] + k] = ti.cast(stats[k], ti.f64)


@data_oriented
class _RigidFold:
    """Left-multiplies every node transform by the rigid ICP transform, then re-warps the live
    surfels and nodes (one launch)."""

    @ti.kernel
    def fold_and_warp(self, graph: ti.template(), transform: ti.template(), surfels: ti.template()):
        """Every node transform q̂_k ← normalise(q_T q̂_k), then every live surfel and node warped
        from the new transforms (the engine's ``_rewarp``), in one launch."""
        T = transform[None]
        R = ti.Matrix([[T[0, 0], T[0, 1], T[0, 2]], [T[1, 0], T[1, 1], T[1, 2]], [T[2, 0], T[2, 1], T[2, 2]]])
        t = ti.Vector([T[0, 3], T[1, 3], T[2, 3]])
        q = ti_dq_from_rt(R, t)
        for k in range(graph.count[None]):
            graph.dq[k] = ti_dq_normalize(ti_dq_mul(q, graph.dq[k]))
        s = surfels
        ti_warp_counted(s.ref_pos_conf, s.ref_normal_radius, s.node_ids, s.node_weights, graph.dq,
                        s.live_pos_conf, s.live_normal_radius, s.count, graph.ref_pos, graph.live_pos, graph.count)


class SurfelFusion:
    """Fuse a depth sequence into a warped surfel model (no body model).

    ``SurfelFusion(config).process(frame)`` advances one frame (a ``tifusion.io.Frame``, depth
    in metres) given the sequence's ``tifusion.io.Intrinsics``; the fields live in
    ``self.surfels``, ``self.graph`` and ``self.frame``. ``run(sequence)`` loops.
    """

    def __init__(self, config: Config | None = None, intrinsics=None, profile: bool = False,
                 solver_extra_rows: int = 0, solver_extra_pairs: int = 0):
        self.config = config or Config()
        #: block rows (and block pairs) the warp solver keeps for a coupled solver's unknowns
        #: (``solvers.joint_motion``: the body pose); 0 for the node twists alone.
        self._extra = (int(solver_extra_rows), int(solver_extra_pairs))
        #: sync the device after each stage so per-stage times are device times (benchmarks)
        self.profile = bool(profile)
        self.intrinsics = intrinsics
        self.t = 0
        self._built = False
        self.timings = []
        #: (frame, reason) of every reinitialisation: reason "periodic" or "quality".
        self.reinit_log = []
        #: fraction of the last frame's foreground measurements the model left unexplained
        #: (read only while the quality trigger is on).
        self.unexplained = 0.0
        self._last_reinit = 0
        #: (frame index, reason) of the frames ``process`` skipped (too little foreground).
        self.skipped = []
        self._pending_out = None          # the dict of a process(finish=False) left to finish_frame
        #: reinitialisations so far (one per ``reinit_log`` entry).
        self.reinitialisations = 0

    # ---- construction ----------------------------------------------------------------------
    def _build(self, intr):
        from tifusion.fields.frame import Frame
        from tifusion.fields.graph import DeformationGraph
        from tifusion.fields.surfels import Surfels
        from tifusion.solvers.fusion import SurfelFuser
        from tifusion.solvers.graph_build import GraphBuilder
        from tifusion.solvers.rigid_icp import RigidICP

        c = self.config
        self.intrinsics = intr
        self.frame = Frame(intr.height, intr.width, intrinsics=intr)
        self.surfels = Surfels(c.capacity.surfels)
        self.graph = DeformationGraph(c.capacity.nodes, node_radius=c.warp.node_radius)
        self.builder = GraphBuilder(self.surfels, self.graph, c.graph)
        self.fuser = SurfelFuser(self.surfels, self.graph, self.frame, c.fusion)
        self.icp = RigidICP(c.rigid_icp)
        self._fold = _RigidFold()
        self._counts_kernel = _Counts()
        #: (4,) i32: live surfels, live nodes, dropped surfels, dropped nodes (one read per frame).
        self._counts = ti.field(ti.i32, shape=4)
        from tifusion.solvers.fusion import STAT_NAMES as _FUSION_STATS

        try:
            from tifusion.solvers.warp_solver import _REPORT_LEN
        except ImportError:
            _REPORT_LEN = 6
        self._n_report = int(_REPORT_LEN)     # WarpSolver.report's length (a zero stand-in without one)
        #: (_PACK_REPORT + report + fusion counters,) f64: the one read after fusion (_PACK_*).
        self._pack = ti.field(ti.f64, shape=_PACK_REPORT + self._n_report + len(_FUSION_STATS))
        self._no_report = ti.field(ti.f64, shape=self._n_report)
        #: fusion counters of the last frame (``solvers.fusion.STAT_NAMES``), from the packed read.
        self.fusion_stats = {}
        self._reinit = _Reinit()
        self._keep = ti.field(ti.i32, shape=c.capacity.surfels)
        self._node_init = BlendedNodeInit(self.graph, self.builder.knn.grid)
        self.solver = None
        try:
            from tifusion.solvers.warp_solver import WarpSolver

            self.solver = WarpSolver(self.surfels, self.graph, self.frame, c.warp_solver,
                                     extra_rows=self._extra[0], extra_pairs=self._extra[1])
        except ImportError:
            log.warning("the non-rigid warp solver is not available: tracking is rigid only")
        self._built = True

    # ---- per frame ---------------------------------------------------------------------------
    def _rewarp(self):
        """Every live surfel and node warped from the current transforms: one launch, the live
        counts read on the device."""
        from tifusion.solvers.warp import warp_counted

        s, g = self.surfels, self.graph
        warp_counted(s.ref_pos_conf, s.ref_normal_radius, s.node_ids, s.node_weights, g.dq,
                     s.live_pos_conf, s.live_normal_radius, s.count, g.ref_pos, g.live_pos, g.count)

    def process(self, frame, finish: bool = True, before_read=None) -> dict:
        """Advance one frame; returns a dict of per-stage milliseconds and counts.

        A frame with too little foreground (``pipeline.min_foreground_fraction``) leaves the
        model as it was: the dict then has ``skipped`` (the reason), and ``self.skipped`` lists it.

        ``finish=False`` (a caller that queues more work on the frame, as ``Reconstructor`` does
        with the body): the graph growth's result may stay unread and the device unsynced, so the
        host goes on while the device samples; ``nodes`` and ``dropped_nodes`` of the dict are then
        None until ``finish_frame()`` (which the caller must call; any later engine call that
        needs them calls it too) fills them in the same dict.

        ``before_read``: a callable (no arguments) run once the frame's warp solve and fusion are
        queued, before the frame's read after fusion waits for them — a caller's launches that
        need neither (``Reconstructor`` queues the body's tracking there, so the host makes them
        while the device solves). Not called on the first frame or a skipped frame. It should
        not raise: an exception propagates out of ``process`` with the frame half done.
        """
        from tifusion.solvers.preprocess import preprocess

        if getattr(self, "_released", False):
            raise RuntimeError("SurfelFusion.process: this engine was released (release())")
        self.finish_frame()
        if not self._built:
            if self.intrinsics is None:
                raise ValueError("SurfelFusion: intrinsics are needed (pass them to the constructor)")
            self._build(self.intrinsics)
        tm = {}
        sync = ti.sync if self.profile else (lambda: None)
        t0 = time.perf_counter()
        self.frame.upload(frame.depth, frame.color, frame.mask, frame_index=self.t)
        sync()
        tm["upload"] = time.perf_counter() - t0
        t00 = time.perf_counter()
        preprocess(self.frame, self.config.preprocess)
        sync()
        tm["preprocess"] = time.perf_counter() - t00
        t1 = time.perf_counter()
        if self.t > 0:
            # queued before the foreground read, so the host launches it while the device
            # preprocesses; it writes only the ICP's own fields, so a frame skipped below is
            # left as it was all the same
            s = self.surfels
            self.icp.solve(s.live_pos_conf, s.live_normal_radius, s.count, self.frame)
        fg = int(self.frame.n_foreground[None])
        need = self.config.pipeline.min_foreground_fraction * self.frame.height * self.frame.width
        if fg < max(need, 1.0):
            reason = (f"{getattr(frame, 'source', None) or 'frame'}: only {fg} foreground pixels "
                      f"(< {self.config.pipeline.min_foreground_fraction:g} of the image): no person in view")
            log.warning("skipped frame %s: %s", getattr(frame, "index", "?"), reason)
            self.skipped.append((getattr(frame, "index", None), reason))
            out = {"upload": 1e3 * tm["upload"], "preprocess": 1e3 * tm["preprocess"], "total": 1e3 * (time.perf_counter() - t0),
                   "frame": self.t, "skipped": reason, "surfels": self.surfels.live_count(),
                   "nodes": self.graph.node_count()}
            return out
        if self.t == 0:
            t1 = time.perf_counter()
            self.fuser.first_frame(0)
            self.builder.initialise()
            self._rewarp()
            sync()
            tm["first_frame"] = time.perf_counter() - t1
        else:
            s = self.surfels
            self._fold.fold_and_warp(self.graph, self.icp.transform, self.surfels)
            sync()
            tm["rigid_icp"] = time.perf_counter() - t1
            if self.solver is not None:
                t2 = time.perf_counter()
                self.solver.solve(self._solver_options(), read=False)     # its report comes below
                sync()
                tm["warp_solve"] = time.perf_counter() - t2
            t3 = time.perf_counter()
            self.fuser.step(self.t)
            sync()
            tm["fusion"] = time.perf_counter() - t3
            t4 = time.perf_counter()
            if before_read is not None:
                before_read()
            pk = self._read_after_fusion()                                # one host read
            start, count = int(pk[_PACK_APPEND_START]), int(pk[_PACK_APPEND_COUNT])
            counts = [int(pk[_PACK_SURFELS]), int(pk[_PACK_NODES]), int(pk[_PACK_DROPPED_SURFELS]),
                      int(pk[_PACK_DROPPED_NODES])]
            if count:
                # one host read; left for finish_frame when the caller has more to queue
                defer = not finish and self.builder.can_defer(count)
                self.builder.grow(start, count, node_init=self._node_init, defer=defer)
                if defer:
                    counts[1] = counts[3] = None
                else:
                    counts[1], counts[3] = self.builder.last_counts
                from tifusion.solvers.warp import warp_nodes_counted, warp_surfels

                warp_surfels(s.ref_pos_conf, s.ref_normal_radius, s.node_ids, s.node_weights, self.graph.dq,
                             s.live_pos_conf, s.live_normal_radius, start, count)
                warp_nodes_counted(self.graph.ref_pos, self.graph.dq, self.graph.live_pos, self.graph.count)
            sync()
            tm["graph"] = time.perf_counter() - t4
            reason = self._reinit_reason()
            if reason:
                t5 = time.perf_counter()
                self.reinitialise(reason)
                sync()
                tm["reinit"] = time.perf_counter() - t5
                counts = None
        if self.t == 0:
            counts = None
        if counts is None:                    # first frame, reinitialisation: read them afresh
            self._counts_kernel.gather(self.surfels, self.graph, self._counts)
            counts = [int(v) for v in self._counts.to_numpy()]               # one host read
        pending = counts[1] is None
        if not pending:
            ti.sync()
        tm["total"] = time.perf_counter() - t0
        out = {k: 1e3 * v for k, v in tm.items()}
        n_s, n_n, d_s, d_n = counts
        out.update(frame=self.t, surfels=n_s, nodes=n_n, dropped_surfels=d_s, dropped_nodes=d_n)
        if self.t > 0 and not (self.reinit_log and self.reinit_log[-1][0] == self.t):
            out.update(append_start=start, append_count=count)     # the rows fusion appended
        self._log_drops(out, ("surfels",) if pending else ("surfels", "nodes"))
        if self.reinit_log and self.reinit_log[-1][0] == self.t:
            out["reinit_reason"] = self.reinit_log[-1][1]
        self.timings.append(out)
        self._pending_out = out if pending else None
        self.t += 1
        return out

    def finish_frame(self) -> None:
        """Complete the last ``process(frame, finish=False)``: read the graph growth's result
        (one host read, ``GraphBuilder.finish_pending``) into its dict's ``nodes`` and
        ``dropped_nodes``. Nothing to do (no read) when nothing is pending."""
        out = self._pending_out
        if out is None:
            return
        self._pending_out = None
        self.builder.finish_pending()
        out["nodes"], out["dropped_nodes"] = self.builder.deferred_counts
        self._log_drops(out, ("nodes",))

    def _log_drops(self, out: dict, what: tuple) -> None:
        """Warn when frame ``out`` dropped surfels / nodes the capacity had no room for (its
        counters against the previous frame's)."""
        i = len(self.timings) - 1
        if self.timings and self.timings[-1] is out:
            i -= 1
        for name in what:
            key, cap = f"dropped_{name}", getattr(self.config.capacity, name)
            before = self.timings[i][key] if i >= 0 else 0
            if out[key] > before:
                log.warning("frame %d: %d new %s did not fit the capacity of %d and were dropped "
                            "(capacity.%s; %d dropped so far)", out["frame"], out[key] - before, name, cap, name,
                            out[key])

    def _solver_options(self):
        """The warp solver's options for this frame: SurfelWarp's confidence gate from
        ``solver_confident_after`` on."""
        p = self.config.pipeline
        o = self.config.warp_solver
        if self.t >= p.solver_confident_after and o.min_confidence < p.solver_min_confidence:
            import dataclasses

            o = dataclasses.replace(o, min_confidence=float(p.solver_min_confidence))
        return o

    def _read_after_fusion(self):
        """The append range, the counts, the solver's report and the fusion counters in one host
        read (``_PACK_*``); hands the report to the solver and keeps the counters."""
        from tifusion.solvers.fusion import STAT_NAMES as names

        report = self.solver.report if self.solver is not None else self._no_report
        self._counts_kernel.gather_after_fusion(self.surfels, self.graph, self.fuser._stats, report, self._pack)
        pk = self._pack.to_numpy()
        if self.solver is not None:
            self.solver.take_report(pk[_PACK_REPORT:_PACK_REPORT + self._n_report])
        base = _PACK_REPORT + self._n_report
        self.fusion_stats = {name: int(pk[base + k]) for k, name in enumerate(names)}
        return pk

    def _reinit_reason(self) -> str:
        """"periodic" when ``reinit_every`` frames have passed since the last reinitialisation,
        "quality" when the unexplained fraction of this frame's foreground measurements exceeds
        ``reinit_unexplained`` (the fusion counters of the packed read after fusion), else ""."""
        p = self.config.pipeline
        since = self.t - self._last_reinit
        if p.reinit_every and since >= p.reinit_every:
            return "periodic"
        if p.reinit_unexplained > 0.0:
            st = self.fusion_stats
            seen = st["matched"] + st["occupied"] + st["grazing"] + st["candidates"]
            self.unexplained = st["candidates"] / seen if seen else 0.0
            if since >= p.reinit_min_gap and self.unexplained > p.reinit_unexplained:
                return "quality"
        return ""

    def reinitialise(self, reason: str = "requested") -> None:
        """SurfelWarp's periodic reinitialisation (ALGORITHM.md §3.3): keep the surfels observed
        in the current frame, reset S_ref to their live positions, add the frame's pixels the old
        graph left uncovered, resample the graph from all of them with identity transforms and
        recompute their node neighbours. Drift and surfels left
        behind by lost tracking do not outlive it."""
        self.finish_frame()
        self._reinit.mark(self.surfels, self._keep, self.t)
        self.surfels.compact(self._keep)
        self.fuser.append_uncovered(self.t)     # what the old graph could not cover joins now
        self.builder.initialise()
        self._rewarp()
        self.reinitialisations += 1
        self.reinit_log.append((self.t, reason))
        self._last_reinit = self.t

    def run(self, sequence, callback=None, max_frames=None):
        """Process every frame of a ``tifusion.io`` sequence (prefetched); returns the timings."""
        if self.intrinsics is None:
            self.intrinsics = sequence.intrinsics
        for i, fr in enumerate(sequence.frames(prefetch=4)):
            if max_frames is not None and i >= max_frames:
                break
            info = self.process(fr)
            if callback is not None:
                callback(self, info)
        return self.timings

    def release(self) -> None:
        """Hand this engine's sparse grids (graph sampling voxels, the node index) back for a
        later engine in the same Taichi runtime (``tifusion.fields.sparse``: sparse grids must
        have low SNode ids, so a runtime can only create a few engines' worth). The engine must
        not process frames afterwards; its fields stay readable."""
        self.finish_frame()
        if self._built:
            self.graph.release_sparse()
            self.builder.knn.grid.release()
            self._built = False
            self._released = True

    def live_surfels(self) -> dict:
        """numpy copies of the live surfels: position (n, 3), normal (n, 3), confidence, radius."""
        d = self.surfels.to_numpy()
        return {"position": d["live_pos_conf"][:, :3], "confidence": d["live_pos_conf"][:, 3],
                "normal": d["live_normal_radius"][:, :3], "radius": d["live_normal_radius"][:, 3]}

    # ---- checkpoints -------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything the next frame depends on, as numpy arrays and plain Python values.

        Keys:

        - ``version`` (``STATE_VERSION``), ``config`` (``Config.to_dict()``), ``intrinsics``
          (dict of ``tifusion.io.frames.INTRINSICS_KEYS``, or None), ``built`` (bool);
        - ``counters``: ``t`` (frames processed), ``last_reinit``, ``unexplained``,
          ``reinitialisations``, ``reinit_log`` [[frame, reason]], ``skipped``
          [[index, reason]] and ``timings`` (the per-frame dicts ``process`` returned);
        - when built: ``surfels`` (``Surfels.to_numpy()``: live rows, ``count``, ``dropped``,
          plus ``last_append_start``/``last_append_count``/``last_removed``), ``graph``
          (``DeformationGraph.to_numpy()``: nodes, transforms, edges, ``dropped``, r_node) and
          ``node_index`` (the graph builder's ``PointHashGrid.to_numpy()``: the node positions
          in cell order with the cell ranges, which the next growth step's coverage tests and
          the skinning KNN read; restored as saved, not rebuilt, since its cell order follows
          atomic scheduling).

        Not saved, being rewritten before they are read in every frame: the frame and its maps,
        the fusion's index map, matches and counters, the node sampler's voxel grid (cleared by
        every sampling call), the rigid ICP's transform and sums (each solve starts at the
        identity), the warp solver's matrix, twists and PCG vectors (cleared and cold-started
        every solve), the reinitialisation's keep flags and the node-growth count.
        Sizes: surfel rows (count, ...) and node rows (node count, ...); shapes and units as in
        the containers' ``to_numpy``.
        """
        self.finish_frame()
        c = {"t": int(self.t), "last_reinit": int(self._last_reinit), "unexplained": float(self.unexplained),
             "reinitialisations": int(self.reinitialisations),
             "reinit_log": [[int(t), str(r)] for t, r in self.reinit_log],
             "skipped": [[None if i is None else int(i), str(r)] for i, r in self.skipped],
             "timings": _plain(self.timings)}
        d = {"version": STATE_VERSION, "config": _plain(self.config.to_dict()),
             "intrinsics": _plain(_intrinsics_dict(self.intrinsics)), "built": bool(self._built), "counters": c}
        if self._built:
            s = self.surfels.to_numpy()
            for name in _SURFEL_COUNTERS:
                s[name] = int(getattr(self.surfels, name)[None])
            d["surfels"] = s
            d["graph"] = self.graph.to_numpy()
            self.builder.ensure_index()          # node_scan may have left it behind
            d["node_index"] = self.builder.knn.grid.to_numpy()
        return d

    def load_state_dict(self, d: dict) -> None:
        """Restore a ``state_dict()``: afterwards ``process`` goes on as the saved engine would.

        Works on a fresh engine (its fields are built first, from the saved intrinsics when it
        was given none) as on one that has run. Raises ValueError, before changing anything,
        when the state's version, configuration or (when this engine has them) intrinsics
        differ from this engine's, or when its node index does not match its graph.

        One engine per Taichi runtime: Taichi 1.7's LLVM runtime keeps per-SNode tables for
        SNode ids below 1024 and an engine takes about 580, so building a second engine beside
        a live one corrupts the first one's sparse allocators. To restore in the process that
        saved the state, call ``tifusion.init`` again first (the old engine is then gone).
        """
        why = state_mismatch(d, self.config, self.intrinsics)
        if why:
            raise ValueError(f"SurfelFusion.load_state_dict: {why}")
        if d["built"]:
            for key in ("surfels", "graph", "node_index"):
                if key not in d:
                    raise ValueError(f"SurfelFusion.load_state_dict: a built state without {key!r}")
            if int(d["node_index"]["count"]) != int(d["graph"]["count"]):
                raise ValueError(f"SurfelFusion.load_state_dict: the node index holds {int(d['node_index']['count'])} "
                                 f"nodes, the graph {int(d['graph']['count'])}")
        if self.intrinsics is None and d.get("intrinsics") is not None:
            from .io.frames import Intrinsics

            self.intrinsics = Intrinsics(**d["intrinsics"])
        if d["built"] and not self._built:
            if self.intrinsics is None:
                raise ValueError("SurfelFusion.load_state_dict: intrinsics are needed (pass them to the constructor)")
            self._build(self.intrinsics)
        self._pending_out = None                 # a frame of the state replaced: nothing to finish
        if self._built:
            self.builder.discard_pending()
        if d["built"]:
            s = dict(d["surfels"])
            counters = {name: int(s.pop(name, 0)) for name in _SURFEL_COUNTERS}
            self.surfels.from_numpy(s)
            for name, value in counters.items():
                getattr(self.surfels, name)[None] = value
            self.graph.from_numpy(dict(d["graph"]))
            self.builder.knn.grid.from_numpy(d["node_index"])
            self.builder.index_loaded(int(d["graph"]["count"]))
        elif self._built:
            self.surfels.clear()
            self.graph.clear()
            self.builder.build_index(0)
        c = d["counters"]
        self.t = int(c["t"])
        self._last_reinit = int(c["last_reinit"])
        self.unexplained = float(c["unexplained"])
        self.reinitialisations = int(c["reinitialisations"])
        self.reinit_log = [(int(t), str(r)) for t, r in c["reinit_log"]]
        self.skipped = [(None if i is None else int(i), str(r)) for i, r in c["skipped"]]
        self.timings = copy.deepcopy(list(c["timings"]))

