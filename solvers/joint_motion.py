"""The body pose inside the warp-field Gauss–Newton solve (ALGORITHM.md §3.2, DoubleFusion).

``BodyCoupling`` plugs into ``WarpSolver`` (its ``coupling`` hook) and turns the node-twist
solve into the joint solve of E_motion over the node twists ξ_k and the body unknowns
y = (θ (3K, radians), β (B, held within a frame), t (3, metres)):

    E_motion = λ_data E_data + λ_reg E_reg + λ_bind E_bind + λ_body E_body.

- λ_data E_data, λ_reg E_reg: the warp solver's terms (graph-warped surfels against the depth
  map; ARAP between graph neighbours). On-body edges are reweighted by eq. 11's Huber weight of
  the skinning-weight difference of their two body vertices, ρ(d²) = 1 for d² ≤ δ, δ/d² above
  (``huber_delta``, δ = 0.2), so edges across a joint may bend (``WarpSolver.edge_weight``).
- E_body, the body layer of the data term: the body fitter's robust point-to-surface rows at
  this frame (``solvers.body_fit``: the frame's person points to the posed body, the visible
  body samples to the points, BODY_25 keypoints when the frame has them), its joint-limit rows
  and its temporal rows towards the predicted pose (``BodyFitter.track``'s objective at
  ``sigma``). Depth drives θ directly through it, and it carries the tracking where the fused
  surface is still thin. (The body layer here is fitted to the frame's points rather than
  reached through the on-body surfels' skinned positions: the points are the same depth pixels,
  and the fitter's rows are tested against finite differences already.)
- E_bind (eq. 9) = Σ_{on-body nodes k} ‖T_k g_k − x̂_k(y)‖²: each on-body node (placed at a body
  vertex by ``BodyBinder.initialise_graph``) is tied to that vertex posed by the body. This is the
  coupling: ∂r/∂ξ_k = [−[T_k g_k]× | I] (exact at ξ = 0, the twist on the left),
  ∂r/∂y = −∂x̂_k/∂y (the body model's analytic vertex Jacobians, ``solvers.lbs``).

One Gauss–Newton step solves, in the unknowns (Δξ, Δy),

    [A  B] [Δξ]     [g_n]        A: the node blocks (warp terms + E_bind's node part),
    [Bᵀ C] [Δy] = − [g_b]        C: dense (U × U), λ_body JᵀWJ of E_body + E_bind's body part,
                                 B: E_bind's coupling, −λ_bind J_nkᵀ ∂x̂_k/∂y per on-body node.

The body block is dense and strongly coupled inside (a joint moves everything below it), so a
6×6 block-Jacobi preconditioner would serve it badly. The body unknowns are therefore
whitened: with C + μ(diag C + floor) = L Lᵀ (a dense Cholesky on the device, one CUDA thread
block), Δy = L⁻ᵀ Δz turns the body block into the identity, the coupling into B L⁻ᵀ (three
triangular solves per on-body node) and the body gradient into L⁻¹ g_b. The whitened system
goes into the warp solver's block-sparse matrix as ⌈U/6⌉ extra 6×6 block rows after the live
nodes, PCG solves it with the same preconditioner (exact on the body rows), and Δy = L⁻ᵀ Δz
updates the body. μ (``body_damping``) is a Levenberg–Marquardt damping of the body block
only. This is exactly the joint Gauss–Newton step (to PCG's tolerance): the whitening changes
the variables, not the system.

Launches per Gauss–Newton step, on top of the warp solver's three: the body rows (LBS with
Jacobians, the body KNN, the rows: ~4), their normal equations (1), the bind rows (1), the body
system and its factor (1), the whitened coupling (1), the body update (1). No host read inside;
``prepare`` (the frame's person points) reads a few values once per frame.
"""

import dataclasses
import math

import numpy as np
import taichi as ti
from tifusion.fields.oriented import data_oriented

from tifusion.fields.graph import NODE_NEIGHBOURS

from .body_binding import ti_skin_weight_distance2
from .dense_cholesky import (_block_sync, block_solve_available, block_solve_works,
                             ti_block_masked_cholesky_solve, ti_masked_cholesky_solve)
from .dualquat import ti_dq_transform_point, ti_twist_point_jacobian

#: threads of the one-block kernels of the coupling (the pose block's factor and solves).
COUPLING_BLOCK = 128

#: ``history`` columns: E_bind (m², without λ), E_body (the fitter's objective at σ, without λ).
_HIST_BIND = 0
_HIST_BODY = 1


@dataclasses.dataclass
class JointMotionOptions:
    """Weights of the joint motion solve (``BodyCoupling``; read at every frame, no recompile)."""

    lambda_bind: float = 1.0
    """Weight of E_bind (ALGORITHM.md eq. 9), unitless (E_bind in metres²)."""

    lambda_body: float = 1e5
    """Weight of E_body, unitless. E_body is the body fitter's objective: its point terms are
    means over the points and body samples (about 1e-4 m² for a good fit), while E_data and
    E_bind sum their pairs and nodes. Chosen 2026-12-20 on the 640x480 wave and squat (first 40
    frames, ``track_first`` on; the mean of the per-frame maximum joint error): at 1e3 (a body
    layer weighed like about a thousand surfel pairs) and 1e4 E_bind drags a waving hand or a
    bending leg along with nodes that lost it (wave 25 cm / squat 19 cm by frames 12–27; also
    at 1e3 with λ_bind 0.05 or a body damping of 1); at 1e5 the body keeps to its own data
    (wave ≤ 3.1 cm, squat ≤ 5.3 cm over the 40 frames) and E_bind moves the nodes to it."""

    huber_delta: float = 0.2
    """δ of eq. 11's reweighting of on-body ARAP edges by the skinning-weight difference d² of
    their body vertices: weight 1 for d² ≤ δ, δ/d² above. 0 turns the reweighting off."""

    body_damping: float = 1e-3
    """Levenberg–Marquardt μ of the body block: C + μ (diag C + floor) (relative, unitless)."""

    damping_floor: float = 1e-6
    """The floor of the body block's damping (units of C's diagonal, m² per rad²)."""

    sigma_start: float = 0.03
    """Geman–McClure scale of the body rows at the first Gauss–Newton step, metres; it falls
    geometrically to ``sigma_end`` at the last (the tracker's schedule)."""

    sigma_end: float = 0.015
    """Scale of the body rows at the last step (and of the reported objective), metres."""

    track_first: bool = True
    """Start each frame's joint solve from the body tracked alone on the frame (``BodyFitter.track``,
    its own LM from the constant-velocity prediction), not from the prediction itself. Measured
    2026-12-20 on the 640x480 wave (the joint solve from the prediction): where the warp field
    loses the fast waving hand, E_bind drags the body's hand along with its nodes (the robust body
    rows no longer see the hand's points), and it does not come back (58 cm mean of per-frame
    maxima over 150 frames); started from the tracked body, the body's own fit re-acquires the
    limb every frame."""

    track_first_iterations: int = 8
    """LM iterations of that start (``BodyFitter.track``'s ``iterations``). 8, the tracker's
    count before it dropped to 5 (``BodyFitOptions.track_iterations``): the joint solve's
    Gauss–Newton steps start from the body converged as the joint mode was measured, and with a
    5-iteration start one of the joint test's frames rose in E_motion at its second step (by
    0.07 %); the start's extra iterations cost ~1.5 ms a frame of device time in this mode only.
    """

    def validate(self) -> "JointMotionOptions":
        """Raise ValueError on an out-of-range option; return self."""
        for name in ("lambda_bind", "lambda_body", "huber_delta", "body_damping", "damping_floor"):
            v = getattr(self, name)
            if not (v >= 0.0 and math.isfinite(v)):
                raise ValueError(f"JointMotionOptions.{name} must be finite and >= 0, not {v!r}")
        for name in ("sigma_start", "sigma_end"):
            v = getattr(self, name)
            if not (v > 0.0 and math.isfinite(v)):
                raise ValueError(f"JointMotionOptions.{name} must be finite and > 0, not {v!r}")
        if not (isinstance(self.track_first_iterations, int) and self.track_first_iterations >= 0):
            raise ValueError(f"JointMotionOptions.track_first_iterations must be an int >= 0, "
                             f"not {self.track_first_iterations!r}")
        return self


def body_block_rows(num_unknowns: int) -> int:
    """6×6 block rows that hold ``num_unknowns`` body unknowns (the last one zero-padded)."""
    return (int(num_unknowns) + 5) // 6


def np_huber_edge_weight(d2, delta):
    """Eq. 11's weight of an edge whose skinning weights differ by d² (float64 twin)."""
    d2 = np.asarray(d2, np.float64)
    if delta <= 0.0:
        return np.ones_like(d2)
    return np.where(d2 <= delta, 1.0, delta / np.maximum(d2, 1e-30))


@data_oriented
class BodyCoupling:
    """The body unknowns of the joint solve, attached to a ``WarpSolver`` (module docstring).

    Args:
        warp: the ``WarpSolver`` (built with ``extra_rows >= body_block_rows(fitter.U)`` and room
            for ``extra_pairs``: ⌈U/6⌉ coupling blocks per on-body node plus the body rows).
        fitter: the ``BodyFitter`` whose rows are E_body (its ``x_cur`` holds y).
        binder: the ``BodyBinder`` whose ``node_body_vertex`` marks the on-body nodes.
        options: ``JointMotionOptions``.

    Per frame: ``set_frame(frame, x0, keypoints)`` (the start y (U,) and the frame's person
    points; raises ValueError when the frame has too few), then ``warp.solve()`` runs the joint
    solve; ``result()`` reads y and the objectives (one host read). ``detach`` / ``attach`` turn
    the coupling off and on for the next solves.
    """

    def __init__(self, warp, fitter, binder, options: JointMotionOptions | None = None):
        self.warp = warp
        self.fitter = fitter
        self.binder = binder
        self.body = fitter.body
        self.graph = warp.graph
        self.options = (options or JointMotionOptions()).validate()
        U = int(fitter.U)
        self.U = U
        self.M = body_block_rows(U)
        if warp.extra_rows < self.M:
            raise ValueError(f"BodyCoupling: the warp solver has {warp.extra_rows} extra block rows, "
                             f"the body needs {self.M}")
        self.block_solve = block_solve_available()
        n_cap = self.graph.capacity
        #: (3·node cap, U) f32: ∂x̂_k/∂y of the on-body nodes (rows 3k + axis), metres per unknown.
        self.jx = ti.field(ti.f32, shape=(3 * n_cap, U))
        #: (3·node cap, U) f32: L⁻¹ ∂x̂_kᵀ/∂y, the whitened coupling rows.
        self.wjx = ti.field(ti.f32, shape=(3 * n_cap, U))
        #: (node cap,) vec3 f32: E_bind residual T_k g_k − x̂_k (metres), on-body nodes.
        self.bind_res = ti.Vector.field(3, ti.f32, shape=n_cap)
        #: (node cap,) i32 the on-body nodes in use, compacted; 0-D i32 their count.
        self.on_list = ti.field(ti.i32, shape=n_cap)
        self.n_on = ti.field(ti.i32, shape=())
        #: (U, U) f64 body block C, (U,) f64 body gradient g_b, (U, U) f64 factor L, scratch.
        self.C = ti.field(ti.f64, shape=(U, U))
        self.gb = ti.field(ti.f64, shape=U)
        self.L = ti.field(ti.f64, shape=(U, U))
        self.tmp = ti.field(ti.f64, shape=U)
        #: (U,) f64: the body rows' rhs −L⁻¹ g_b.
        self.rb = ti.field(ti.f64, shape=U)
        self.dy = ti.field(ti.f64, shape=U)
        self.flag = ti.field(ti.i32, shape=())
        self.ok = ti.field(ti.i32, shape=())
        #: 0-D f64: E_bind (m²) of the last linearisation.
        self.e_bind = ti.field(ti.f64, shape=())
        #: (history cap, 2) f64: E_bind and E_body at the state before step k (the last entry: final).
        self.history = ti.field(ti.f64, shape=(warp.history_capacity, 2))
        #: (U + 4,) f64: y, E_body, E_bind, on-body nodes, factor ok — one read.
        self.packed = ti.field(ti.f64, shape=U + 4)
        self.attached = False
        self._sigmas = []
        self._it = 0
        self._pending = None
        #: the body unknowns take part in the current / last solve
        self.active = False
        #: why the last solve ran without the body (too few person points), or None
        self.last_error = None

    # ------------------------------------------------------------------ host API
    def attach(self) -> None:
        """Make the warp solver's next solves joint."""
        self.warp.coupling = self
        self.attached = True

    def detach(self) -> None:
        """Back to the node twists alone (the extra rows unused)."""
        self.warp.coupling = None
        self.warp.extra_active[None] = 0
        self.attached = False

    def set_start(self, x0, keypoints=None, use_mask=None, before=None) -> None:
        """The start of the next solve; its ``begin`` collects the person points of the warp
        solver's (preprocessed) frame. With ``track_first`` (default) x0 is the previous frame's y
        (U,) and ``before`` the one before it: the body is first tracked alone on the frame
        (``BodyFitter.track``: its LM from the constant-velocity prediction) and the joint solve
        starts there; otherwise x0 itself is the start."""
        self._pending = (np.asarray(x0, np.float64).reshape(-1).copy(), keypoints, use_mask,
                         None if before is None else np.asarray(before, np.float64).reshape(-1).copy())

    def set_frame(self, frame, x0, keypoints=None, use_mask=None, rot_mean=None, prepared: bool = False) -> int:
        """The frame's person points and the start y = x0 (U,) (θ, β, t); the temporal rows pull
        towards ``rot_mean`` (K, 3) (default x0's pose). Returns the point count; raises
        ValueError (``BodyFitter.prepare``) when the frame has too few person points.
        ``prepared``: the fitter already holds this frame's points and keypoints (a ``track`` on
        it just ran), so they are not collected again."""
        f = self.fitter
        x0 = np.asarray(x0, np.float64).reshape(-1)
        if x0.shape != (self.U,) or not np.all(np.isfinite(x0)):
            raise ValueError(f"BodyCoupling.set_frame: x0 must be {self.U} finite values (θ, β, t)")
        n = f.num_points if prepared else f.prepare(frame, use_mask=use_mask, keypoints=keypoints)
        K = f.K
        mean = (x0[: 3 * K].reshape(K, 3) if rot_mean is None else np.asarray(rot_mean, np.float64)).copy()
        mean[0] = 0.0
        f.rot_mean.from_numpy(mean.astype(np.float32))
        f._w_rot = f.options.w_track_temporal
        f._w_kp = f.options.w_keypoints_fine
        f._rigid = False
        act = np.ones(self.U, np.int32)
        for j in np.flatnonzero(f.prior["locked"]):
            act[3 * j: 3 * j + 3] = 0
        if not f.options.track_shape:
            act[3 * K: 3 * K + f.B] = 0
        f.active.from_numpy(act)
        f.x_cur.from_numpy(x0)
        return n

    def track_start(self, previous, keypoints=None, use_mask=None, before=None) -> np.ndarray:
        """y (U,) of ``BodyFitter.track`` on the warp solver's frame from ``previous``."""
        f = self.fitter
        res = f.track(self.warp.frame, previous, keypoints=keypoints, use_mask=use_mask, before=before,
                      iterations=self.options.track_first_iterations)
        return np.r_[res.pose, res.betas, res.trans]

    def restore_fitter(self) -> None:
        """The fitter's own prior target and weights again (after the frame's solves)."""
        f = self.fitter
        f.rot_mean.from_numpy(f.prior_mean.astype(np.float32))
        f._w_rot = f.options.w_small_rotation
        f._w_kp = f.options.w_keypoints

    def begin(self) -> None:
        """Start of a joint solve (called by ``WarpSolver.solve``): the pending start's person
        points (``set_start``), edge weights, extra rows. A frame with too few person points
        leaves the body out of this solve (``last_error`` says why)."""
        o = self.options.validate()
        self.last_error = None
        self.active = True
        if self._pending is not None:
            x0, kp, use_mask, before = self._pending
            self._pending = None
            try:
                if o.track_first:
                    x0 = self.track_start(x0, kp, use_mask, before)     # collects the frame's points
                self.set_frame(self.warp.frame, x0, keypoints=kp, use_mask=use_mask, prepared=o.track_first)
            except ValueError as exc:
                self.last_error = str(exc)
                self.active = False
        if not self.active:
            self.warp.extra_active[None] = 0
            self.warp.edge_weight.fill(1.0)
            return
        n = int(self.warp.options.gn_iterations)
        self._sigmas = list(np.geomspace(o.sigma_start, o.sigma_end, n)) if n > 1 else [o.sigma_end] * max(n, 1)
        self._it = 0
        self._kernel_edge_weights(self.body, float(o.huber_delta))
        self.warp.extra_active[None] = self.M
        if self.block_solve and not block_solve_works(self.U):
            self.block_solve = False

    def _body_rows(self, sigma: float) -> None:
        f = self.fitter
        f._set_scales(float(sigma))
        f._eval(f.x_cur, True, 0)             # LBS + Jacobians at y, KNN, rows, E_body → e_cur

    def after_linearize(self, it: int) -> None:
        """After the warp solver's assembly at step ``it``: the body rows and the coupling."""
        if not self.active:
            return
        o = self.options
        f = self.fitter
        self._it = it
        self._body_rows(self._sigmas[min(it, len(self._sigmas) - 1)])
        f._kernel_normal_equations(f.num_points)
        self._kernel_bind(self.body, float(o.lambda_bind), int(it), 1)
        self._kernel_body_system(float(o.lambda_body), float(o.lambda_bind))
        if self.block_solve:
            self._kernel_factor_block(float(o.body_damping), float(o.damping_floor))
        else:
            self._kernel_factor(float(o.body_damping), float(o.damping_floor))
        self._kernel_whiten(float(o.lambda_bind))

    def after_step(self) -> None:
        """After the PCG and the node update: Δy = L⁻ᵀ Δz, y += Δy."""
        if self.active:
            if self.block_solve:
                self._kernel_update_block()
            else:
                self._kernel_update()

    def finish(self, it: int) -> None:
        """After the last step: E_body and E_bind of the final state into the history."""
        if not self.active:
            return
        self._body_rows(self.options.sigma_end)
        self._kernel_bind(self.body, float(self.options.lambda_bind), int(it), 0)
        self.warp.extra_active[None] = 0

    def result(self) -> dict:
        """y (U,), E_body at ``sigma_end``, E_bind (m²), on-body nodes in the bind term and whether
        every body factorisation succeeded — one host read."""
        self._kernel_pack()
        p = self.packed.to_numpy()
        U = self.U
        return {"x": p[:U].copy(), "e_body": float(p[U]), "e_bind": float(p[U + 1]), "on_body_nodes": int(p[U + 2]),
                "factor_ok": bool(p[U + 3] > 0.5)}

    def energy_history(self, iterations: int) -> dict:
        """Per state (before step k, then the final one): E_bind and E_body (float64), and
        E_motion = the warp solver's λ-weighted energy + λ_bind E_bind + λ_body E_body. The body
        rows' σ follows the schedule, so compare E_motion between states only at a constant σ
        (``sigma_start`` = ``sigma_end``)."""
        h = self.history.to_numpy()[: iterations + 1]
        warp = self.warp.history()["energy"][: iterations + 1]
        o = self.options
        return {"bind": h[:, _HIST_BIND], "body": h[:, _HIST_BODY],
                "motion": warp + o.lambda_bind * h[:, _HIST_BIND] + o.lambda_body * h[:, _HIST_BODY]}

    def system_numpy(self) -> dict:
        """The unwhitened body pieces of the last step (host reads, float64): ``C`` (U, U),
        ``g_b`` (U,), ``L`` (U, U) lower factor of the damped C, ``jx`` (3n, U) ∂x̂/∂y per
        on-body node (rows 3k + axis of node k), ``on`` the on-body nodes in use, ``bind_res``
        (n, 3)."""
        n = self.graph.node_count()
        on = np.sort(self.on_list.to_numpy()[: int(self.n_on[None])])
        return {"C": self.C.to_numpy(), "g_b": self.gb.to_numpy(), "L": np.tril(self.L.to_numpy()),
                "jx": self.jx.to_numpy()[: 3 * n].astype(np.float64), "on": on,
                "bind_res": self.bind_res.to_numpy()[:n].astype(np.float64)}

    # ------------------------------------------------------------------ kernels
    @ti.kernel
    def _kernel_edge_weights(self, body: ti.template(), delta: ti.f32):
        """Eq. 11: on-body edges (both nodes at body vertices) weigh ρ(‖𝒲_i − 𝒲_j‖²)."""
        G = self.graph
        NB = ti.static(NODE_NEIGHBOURS)
        for t in range(G.capacity * NB):
            j = t // NB
            e = t - j * NB
            w = 1.0
            if j < G.count[None] and delta > 0.0:
                i = -1
                nb = G.neighbours[j]
                for s in ti.static(range(NB)):
                    if s == e:
                        i = nb[s]
                if i >= 0 and i < G.count[None]:
                    a = self.binder.node_body_vertex[j]
                    b = self.binder.node_body_vertex[i]
                    if a >= 0 and b >= 0:
                        d2 = ti_skin_weight_distance2(body, a, b)
                        if d2 > delta:
                            w = delta / d2
            self.warp.edge_weight[j, e] = w

    @ti.kernel
    def _kernel_bind(self, body: ti.template(), lam: ti.f32, it: ti.i32, assemble: ti.i32):
        """E_bind rows of the on-body nodes: residuals, energy, (``assemble``) the node blocks and
        rhs, ∂x̂/∂y rows (held unknowns' columns zero), the compacted node list; history slot it."""
        G = self.graph
        K3 = ti.static(3 * self.fitter.K)
        B = ti.static(self.fitter.B)
        U = ti.static(self.U)
        self.n_on[None] = 0
        self.e_bind[None] = 0.0
        for k in range(G.capacity):
            if k < G.count[None]:
                v = self.binder.node_body_vertex[k]
                if v >= 0:
                    p = ti_dq_transform_point(G.dq[k], G.ref_pos[k])
                    r = p - body.vertices[v]
                    self.bind_res[k] = r
                    self.e_bind[None] += ti.cast(r.dot(r), ti.f64)
                    if assemble != 0:
                        q = ti.atomic_add(self.n_on[None], 1)
                        self.on_list[q] = k
                        Jn = ti_twist_point_jacobian(p)
                        self.warp.rhs[k] += -lam * (Jn.transpose() @ r)
                        self.warp.matrix.add_block(k, k, lam * (Jn.transpose() @ Jn))
                        for c in range(U):
                            d = ti.Vector([0.0, 0.0, 0.0])
                            if self.fitter.active[c] != 0:
                                if c < K3:
                                    d = body.jac_pose[c, v]
                                elif c < K3 + B:
                                    d = body.jac_betas[c - K3, v]
                                else:
                                    d[c - K3 - B] = 1.0
                            for a in ti.static(range(3)):
                                self.jx[3 * k + a, c] = d[a]
        for _ in range(1):
            if it < self.history.shape[0]:
                self.history[it, _HIST_BIND] = self.e_bind[None]
                self.history[it, _HIST_BODY] = self.fitter.e_cur[None]

    @ti.kernel
    def _kernel_body_system(self, lam_body: ti.f64, lam_bind: ti.f64):
        """C = λ_body A_fit + λ_bind Σ_k Jxᵀ Jx, g_b = λ_body g_fit − λ_bind Σ_k Jxᵀ r_k."""
        for p in range(self.fitter.n_pairs):
            a = self.fitter.pair_a[p]
            b = self.fitter.pair_b[p]
            acc = lam_body * self.fitter.A[a, b]
            s = ti.cast(0.0, ti.f64)
            for q in range(self.n_on[None]):
                k = self.on_list[q]
                for d in ti.static(range(3)):
                    s += ti.cast(self.jx[3 * k + d, a] * self.jx[3 * k + d, b], ti.f64)
            acc += lam_bind * s
            self.C[a, b] = acc
            self.C[b, a] = acc
        for a in range(self.U):
            s = ti.cast(0.0, ti.f64)
            for q in range(self.n_on[None]):
                k = self.on_list[q]
                r = self.bind_res[k]
                for d in ti.static(range(3)):
                    s += ti.cast(self.jx[3 * k + d, a] * r[d], ti.f64)
            self.gb[a] = lam_body * self.fitter.g[a] - lam_bind * s

    @ti.func
    def _func_rhs_start(self, i):
        """−g_b[i] on the free unknowns while the factor is good, else 0 (the forward solve's start)."""
        s = -self.gb[i]
        if self.fitter.active[i] == 0 or self.ok[None] != 1:
            s = 0.0
        return s

    @ti.kernel
    def _kernel_factor(self, mu: ti.f64, floor: ti.f64):
        """L Lᵀ = C + μ(diag C + floor) (held unknowns: identity) and the body rows' rhs
        rb = −L⁻¹ g_b, in one thread (the CPU's version)."""
        U = ti.static(self.U)
        for _ in range(1):
            self.ok[None] = ti_masked_cholesky_solve(self.C, self.gb, self.fitter.active, self.L, self.tmp,
                                                     U, mu, floor, 1e-12)
            for i in range(U):
                s = self._func_rhs_start(i)
                for m in range(i):
                    s -= self._func_lij(i, m) * self.rb[m]
                self.rb[i] = s / self._func_lii(i)

    @ti.kernel
    def _kernel_factor_block(self, mu: ti.f64, floor: ti.f64):
        """``_kernel_factor`` by one CUDA thread block (the forward solve column by column)."""
        U = ti.static(self.U)
        BD = ti.static(COUPLING_BLOCK)
        ti.loop_config(block_dim=BD)
        for t in range(BD):
            ok = ti_block_masked_cholesky_solve(t, BD, self.C, self.gb, self.fitter.active, self.L,
                                                self.tmp, U, mu, floor, 1e-12, self.flag)
            if t == 0:
                self.ok[None] = ok
            i0 = t
            while i0 < U:
                r0 = -self.gb[i0]
                if self.fitter.active[i0] == 0 or ok != 1:
                    r0 = 0.0
                self.rb[i0] = r0
                i0 += BD
            _block_sync()
            for k in range(U):
                if t == 0:
                    self.rb[k] = self.rb[k] / ti.select(ok == 1, self.L[k, k], ti.cast(1.0, ti.f64))
                _block_sync()
                yk = self.rb[k]
                i = k + 1 + t
                while i < U:
                    if ok == 1:
                        self.rb[i] = self.rb[i] - self.L[i, k] * yk
                    i += BD
                _block_sync()

    @ti.func
    def _func_lii(self, i):
        return ti.select(self.ok[None] == 1, self.L[i, i], ti.cast(1.0, ti.f64))

    @ti.func
    def _func_lij(self, i, j):
        return ti.select(self.ok[None] == 1, self.L[i, j], ti.cast(0.0, ti.f64))

    @ti.kernel
    def _kernel_whiten(self, lam: ti.f32):
        """The whitened coupling blocks −λ J_nᵀ (L⁻¹ Jxᵀ)ᵀ, the body rows' identity blocks and
        rhs rb = −L⁻¹ g_b (module docstring). A failed factorisation (``ok`` 0) leaves the body
        unknowns out of this step: the coupling and the body rhs are zero."""
        G = self.graph
        U = ti.static(self.U)
        M = ti.static(self.M)
        base = G.count[None]
        for q in range(self.n_on[None]):
            k = self.on_list[q]
            for d in ti.static(range(3)):
                for i in range(U):
                    s = ti.cast(self.jx[3 * k + d, i], ti.f64)
                    for m in range(i):
                        s -= self._func_lij(i, m) * ti.cast(self.wjx[3 * k + d, m], ti.f64)
                    val = s / self._func_lii(i)
                    if self.ok[None] != 1:
                        val = 0.0
                    self.wjx[3 * k + d, i] = ti.cast(val, ti.f32)
            p = ti_dq_transform_point(G.dq[k], G.ref_pos[k])
            Jn = ti_twist_point_jacobian(p)
            for m in range(M):
                W = ti.Matrix.zero(ti.f32, 3, 6)
                for d in ti.static(range(3)):
                    for b in ti.static(range(6)):
                        c = 6 * m + b
                        if c < U:
                            W[d, b] = self.wjx[3 * k + d, c]
                self.warp.matrix.add_block(k, base + m, -lam * (Jn.transpose() @ W))
        for m in range(M):
            self.warp.matrix.add_block(base + m, base + m, ti.Matrix.identity(ti.f32, 6))
            v = ti.Vector([0.0] * 6)
            for b in ti.static(range(6)):
                c = 6 * m + b
                if c < U:
                    v[b] = ti.cast(self.rb[c], ti.f32)
            self.warp.rhs[base + m] = v

    @ti.func
    def _func_dz(self, base, i):
        """Δz_i: entry i of the solution's body rows."""
        z = self.warp.twist[base + i // 6]
        s = ti.cast(0.0, ti.f64)
        for b in ti.static(range(6)):
            if i % 6 == b:
                s = ti.cast(z[b], ti.f64)
        return s

    @ti.kernel
    def _kernel_update(self):
        """Δy = L⁻ᵀ Δz (Δz: the solution's body rows), y += Δy on the free unknowns; one thread."""
        U = ti.static(self.U)
        base = self.graph.count[None]
        for _ in range(1):
            for ii in range(U):
                i = U - 1 - ii
                s = self._func_dz(base, i)
                for m in range(i + 1, U):
                    s -= self._func_lij(m, i) * self.dy[m]
                self.dy[i] = s / self._func_lii(i)
            for i in range(U):
                if self.fitter.active[i] != 0 and self.ok[None] == 1:
                    self.fitter.x_cur[i] += self.dy[i]

    @ti.kernel
    def _kernel_update_block(self):
        """``_kernel_update`` by one CUDA thread block (the backward solve column by column)."""
        U = ti.static(self.U)
        BD = ti.static(COUPLING_BLOCK)
        base = self.graph.count[None]
        ti.loop_config(block_dim=BD)
        for t in range(BD):
            ok = self.ok[None]
            i0 = t
            while i0 < U:
                self.dy[i0] = self._func_dz(base, i0)
                i0 += BD
            _block_sync()
            for kk in range(U):
                k = U - 1 - kk
                if t == 0:
                    self.dy[k] = self.dy[k] / ti.select(ok == 1, self.L[k, k], ti.cast(1.0, ti.f64))
                _block_sync()
                xk = self.dy[k]
                i = t
                while i < k:
                    if ok == 1:
                        self.dy[i] = self.dy[i] - self.L[k, i] * xk
                    i += BD
                _block_sync()
            i1 = t
            while i1 < U:
                if self.fitter.active[i1] != 0 and ok == 1:
                    self.fitter.x_cur[i1] += self.dy[i1]
                i1 += BD

    @ti.kernel
    def _kernel_pack(self):
        U = ti.static(self.U)
        for i in range(U):
            self.packed[i] = self.fitter.x_cur[i]
        self.packed[U] = self.fitter.e_cur[None]
        self.packed[U + 1] = self.e_bind[None]
        self.packed[U + 2] = ti.cast(self.n_on[None], ti.f64)
        self.packed[U + 3] = ti.cast(self.ok[None], ti.f64)
