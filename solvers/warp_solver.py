"""Non-rigid Gauss–Newton solve of the warp field: one 6-DoF twist per deformation-graph node.

ALGORITHM.md §3.2 without the body terms (E_bind, E_prior, the τ2/τ3 data terms and the pose
unknowns come later; see "Extending" below). The energy is

    E = λ_data E_data + λ_reg E_reg                                  (metres²)

over the node transforms q̂_k (unit dual quaternions, ``fields.graph``). A Gauss–Newton step
linearises E in one twist ξ_k = (ω_k, v_k) (radians, metres) per node, applied on the left in the
camera frame, q̂_k ← normalise(dq_from_twist(ξ_k) q̂_k) (``solvers.dualquat``'s convention), solves
the normal equations JᵀWJ Δ = −JᵀW r with block-Jacobi PCG and applies Δ. Every step starts at
ξ = 0 from the current transforms, so every Jacobian below is evaluated at ξ = 0.

Data term (point-to-plane, projective association: Rusinkiewicz & Levoy 2001). Each surfel
i < count with confidence c_i ≥ c_min is warped by the current node transforms,
ṽ = W(v) v, ñ = R(W(v)) n, W(v) = normalise(Σ_k s_k w_k q̂_k) (``ti_dq_blend4``'s blend, pivot
and antipodal signs s_k), and projected with the frame's intrinsics; the depth pixel [round(v),
round(u)] is its partner when it has a complete measurement (vertex u, normal n_u), is
foreground (``only_foreground``), ‖ṽ − u‖ ≤ 3 cm and ñ·n_u ≥ 0.7. Partners are found again at
every Gauss–Newton iteration. The residual is r = n_uᵀ(ṽ − u) against the *measured* tangent
plane: the measurement normal is a constant of the step, so r depends on the node twists only
through ṽ (a surfel-normal residual ñᵀ(ṽ − u) would add the rotation of ñ to the Jacobian, and
the surfel normal is an average of past frames, while n_u is what this frame measured); it is
also what SurfelWarp and the rigid ICP (``solvers.rigid_icp``) use.

Robust loss (Geman–McClure, solved by IRLS). ψ_σ(r) = σ² r² / (r² + σ²), σ = ``robust_sigma``
(1 cm by default: a third of the 3 cm gate, so a pair at the gate counts 1/16 of its squared
residual). ALGORITHM.md writes ψ(x) = x²/(x² + σ²) (unitless); the σ² factor only scales the
term, but keeps E_data in metres² like E_reg, so ψ_σ(r) ≈ r² for |r| ≪ σ and λ_reg = 2.3 keeps
SurfelWarp's balance against a squared point-to-plane data term. The IRLS weight is
w = ψ_σ'(r) / (2r) = (σ² / (r² + σ²))² (1 at r = 0); E_data = Σ ψ_σ(r_i) over the pairs.

Data Jacobian, exact for the dual-quaternion blend. Let Q = Σ_k s_k w_k q̂_k = c U with U the unit
blend and c = a + ε b a dual number (a = ‖Q_r‖, b = Q_r·Q_d / a; normalisation removes c). To
first order dq_from_twist(ξ) = 1 + ½ Ω, Ω = (0, ω) + ε (0, v), and normalise((1 + X) U) =
(1 + vec X) U, so the blend moves by the effective twist ξ_eff = Σ_k s_k w_k A_k ξ_k with

    A_k = [[α L(D_r), 0], [α L(D_d) + β L(D_r), α L(D_r)]],   D = q̂_k U* (r*, d*),
    α = 1/a,  β = −b/a²,  L(p) ω = vec((0, ω) p) = p_w ω − p_v × ω.

The point moves by [−[ṽ]× | I] ξ_eff, so ∂r/∂ξ_k = s_k w_k A_kᵀ g with g = (ṽ × n_u, n_u)
(``ti_blend_twist_pullback``). When the nodes of a surfel agree (D = ±1, Σ w = 1) this is
SurfelWarp's w_k g; when they differ by a few degrees the approximation is off by several per
cent, which the exact form avoids for a few more flops per slot (tests compare both with
float64 finite differences of the re-blended residual).

Regularisation (as-rigid-as-possible, eq. 10). E_reg = Σ_j Σ_{i ∈ N(j)} ‖T_i g_j − T_j g_j‖²
over the directed graph edges (``DeformationGraph.neighbours``, −1 padding), g_j the reference
node position, T the node transforms. With the twists, r_ij = exp(ξ_i) T_i g_j − exp(ξ_j) T_j g_j
and, at ξ = 0, ∂r/∂ξ_i = [−[T_i g_j]× | I], ∂r/∂ξ_j = −[−[T_j g_j]× | I] (exact first order).
Edge weights are 1 (the on-body Huber weights of eq. 11 plug in at ``_func_reg_edge``).

Assembly. JᵀWJ is assembled into a ``BlockSparseMatrix`` of 6×6 blocks, block row k = node k:
each pair adds λ_data w J_aᵀ J_b for its 10 slot pairs a ≤ b (node pairs sharing a surfel), each
edge adds its (i, i), (j, j) and (i, j) blocks; the right-hand side −JᵀW r goes to ``rhs``.
Assembled rather than matrix-free because the 10 PCG iterations of a step then run over the
node blocks (≈ 10 per node, a few thousand nodes) instead of re-reading every correspondence's
24 Jacobian entries and scattering them with atomics 10 times: the correspondences outnumber
the nodes ~100 to 1. The pattern is rebuilt at the first step of a solve (``clear``) and kept,
values zeroed, for the later ones (the zeroing is the linearisation's first loop; pairs new at
a later step are inserted).
Cost to watch on the GPU: the data assembly makes 10 ``add_block`` calls per pair (hash look-up
plus 36 float atomics); a node-sorted pair list (SurfelWarp's term-to-node index) would remove
the atomics, and is the next step if it shows in the profile.

Device side and launches. Per Gauss–Newton iteration: ``clear`` (1, first step only), the
linearisation (1: block zeroing, correspondences, both terms' energies, rhs and blocks as
top-level loops of one kernel), PCG's set-up with its first iterations (1; the two-task
iteration, ``PCGSolver._func_iteration_cg2``), the remaining iterations in launches of
``pcg_unroll`` (constructor; on CUDA all of them go into the first launch) and the copy of the
solution with the twist update (1, or on CUDA without a coupled solver none: the update's tasks
then open the next linearisation's launch, ``_kernel_update_linearize``): two launches a step on
CUDA, where each Python-side launch costs tens of microseconds and a top-level loop inside one
a few; 12 on the CPU with the default 10 PCG iterations (unrolled copies cost compilation time
there and buy nothing). After the loop: one more linearisation for the final energy (no
assembly; with the last update folded in) and one kernel that re-warps the live surfels and
nodes with the final transforms. With ``pcg_block`` (constructor, off by default) each step's
whole PCG is instead one task of one thread block (``PCGSolver._func_block_solve``): fewer device
tasks and a fraction of the unrolled iterations' compilation, but slower on a GPU at the sizes
measured. The linearisation's options are read from ``lin_params`` (written when they change),
not passed to each launch.
The Python loop only launches kernels; the one host read is the report at the end. (PCG is
driven through ``PCGSolver``'s fused kernels rather than ``PCGSolver.solve``, which ends with a
host read of its result.) Surfel and node counts are read on the device.

Extending. A new energy term is a ``_func_*`` of top-level loops (its residuals, energy into a
0-D field, rhs and ``add_block`` calls) called from ``_kernel_linearize``. New unknowns (the
body pose θ, root translation) become block rows after the nodes: raise ``n_rows`` and the
capacities, and apply their part of Δ in the update kernel.

Fields read: ``Surfels`` (ref_pos_conf, ref_normal_radius, node_ids, node_weights, count;
live_pos_conf / live_normal_radius written at the end), ``DeformationGraph`` (ref_pos, dq,
neighbours, count; dq and live_pos written), ``Frame`` after preprocessing (vertex, normal,
valid, foreground, intrinsics).
"""


import dataclasses
import logging
import math
import os

import numpy as np
import taichi as ti
from tifusion.fields.oriented import data_oriented
from taichi.lang import impl as _ti_impl

from .correspondence import MIN_DEPTH, ti_projective_partner  # noqa: F401  (MIN_DEPTH re-exported)
from tifusion.fields.graph import NODE_NEIGHBOURS

from .dualquat import (DQ_NORM_EPS, np_dq_conj, np_dq_from_qt, np_dq_mul, np_dq_normalize,
                       np_quat_from_rotvec, np_random_unit_dq, ti_dq_conj, ti_dq_dual, ti_dq_from_twist,
                       ti_dq_identity, ti_dq_mul, ti_dq_normalize, ti_dq_real, ti_dq_transform_normal,
                       ti_dq_transform_point, ti_twist_point_jacobian)
from .pcg import BLOCK_THREADS, BlockSparseMatrix, PCGOptions, PCGSolver, block_solve_available
from .warp import K_NODES

log = logging.getLogger("tifusion.warp_solver")

# Surfels nearer than this to the camera plane (metres) are not projected.

# Slot pairs (a, b), a ≤ b, of a surfel's K_NODES nodes: the blocks one data pair touches.
_SLOT_PAIRS = [(a, b) for a in range(K_NODES) for b in range(a, K_NODES)]
N_SLOT_PAIRS = len(_SLOT_PAIRS)         # 10

# Surfels per thread in the data term's residual loop (per-thread partial sums of the energy).
_DATA_CHUNK = 32

# ``report`` layout: iterations, energy, data energy, reg energy, pairs, dropped blocks.
_REPORT_LEN = 6


def _require_taichi() -> None:
    """Raise a clear error when a solver is built before ``tifusion.init``."""
    if _ti_impl.get_runtime().prog is None:
        raise RuntimeError("tifusion.init(arch=...) must be called before building fields")


# ---------------------------------------------------------------------------- options, result


@dataclasses.dataclass
class WarpSolverOptions:
    """Options of the warp-field solve (kernel arguments: changing them never recompiles)."""

    gn_iterations: int = 6
    """Gauss–Newton iterations per solve (SurfelWarp: 6); 0 only evaluates the energy."""

    pcg_iterations: int = 10
    """PCG iterations per Gauss–Newton step (SurfelWarp: 10)."""

    pcg_tolerance: float = 1e-5
    """Relative PCG residual (unitless) below which a step's solve stops early, on the device."""

    damping: float = 1e-6
    """λI added to JᵀWJ (units of its diagonal: metres² per radian² on ω rows, unitless on v
    rows). Tiny: only keeps the blocks of nodes without data or edges regular."""

    lambda_data: float = 1.0
    """Weight of E_data (SurfelWarp: 1)."""

    rotation_damping: float = 0.0
    """Metres² per radian². Levenberg–Marquardt damping μ‖ω_k‖² on the rotation part of every
    node's step only (translations stay free): holds node rotations that the data term barely
    observes (a patch's spin about its own normal) from drifting along soft modes. Off by
    default: measured 2026-12-14 (ti.cpu, 320x240, no noise), 0.1 brought a rigidly moving
    body's median node rotation error from 1.27° to 0.40° (max 16° → 3.2°) but raised the slow
    squat's frame-59 error from 1.05 to 1.37 mm (its Kinect-noise run: 3.93 → 4.46 mm)."""

    lambda_reg: float = 0.2
    """Weight of E_reg (SurfelWarp: 2.3). Lowered: measured on the built-in body's synthetic
    ``squat`` at 320x240 without noise (bilateral filter off, 25 frames), the live surfels' mean
    distance to the GT body was 14.5 mm with 2.3, 2.4 mm with 0.2 and 1.5 mm with 0.05 (which
    then broke away by frame 29). SurfelWarp's value balances many more surfels per node (its
    data term grows with image resolution while E_reg does not), so it over-stiffens the graph
    here. Re-tune with the body terms."""

    robust_sigma: float = 0.01
    """Metres. σ of the Geman–McClure loss ψ_σ(r) = σ² r² / (r² + σ²) (module docstring)."""

    max_distance: float = 0.03
    """Metres. Largest ‖ṽ − u‖ of a correspondence (ALGORITHM.md §3.2: 3 cm)."""

    min_normal_dot: float = 0.7
    """Unitless, in [−1, 1]. Smallest ñ·n_u of a correspondence (ALGORITHM.md §3.2: 0.7)."""

    min_confidence: float = 0.0
    """Observations. Only surfels with confidence ≥ this enter E_data (SurfelWarp: 10 after the
    first frames; the pipeline raises it once the model has been observed a few times)."""

    only_foreground: bool = True
    """The partner pixel must be foreground (``Frame.foreground`` = 1)."""

    def validate(self) -> "WarpSolverOptions":
        """Raise ValueError on an out-of-range option; return self."""
        for name in ("gn_iterations", "pcg_iterations"):
            v = getattr(self, name)
            if int(v) != v or v < 0:
                raise ValueError(f"WarpSolverOptions.{name} must be an integer >= 0, not {v!r}")
        for name in ("pcg_tolerance", "damping", "rotation_damping", "lambda_data", "lambda_reg"):
            v = getattr(self, name)
            if not (v >= 0.0 and math.isfinite(v)):
                raise ValueError(f"WarpSolverOptions.{name} must be finite and >= 0, not {v!r}")
        for name in ("robust_sigma", "max_distance"):
            v = getattr(self, name)
            if not (v > 0.0 and math.isfinite(v)):
                raise ValueError(f"WarpSolverOptions.{name} must be finite and > 0, not {v!r}")
        if not (-1.0 <= self.min_normal_dot <= 1.0):
            raise ValueError(f"WarpSolverOptions.min_normal_dot must be in [-1, 1], not {self.min_normal_dot!r}")
        if not math.isfinite(self.min_confidence):
            raise ValueError(f"WarpSolverOptions.min_confidence must be finite, not {self.min_confidence!r}")
        return self


@dataclasses.dataclass
class WarpSolverResult:
    """What the last ``solve`` reported (read from the device once, at its end)."""

    iterations: int          # Gauss–Newton steps applied
    energy: float            # metres²: λ_data E_data + λ_reg E_reg of the final transforms
    data_energy: float       # metres²: E_data (unweighted by λ_data) of the final transforms
    reg_energy: float        # metres²: E_reg (unweighted by λ_reg) of the final transforms
    correspondences: int     # data pairs of the final transforms
    dropped_blocks: int      # add_block calls that found no room in the matrix (0 when healthy)


# ---------------------------------------------------------------------------- math and twins


@ti.func
def _func_quat_lt(p, x):
    """L(p)ᵀ x = p_w x + p_v × x for a quaternion p (4,) and x (3,), where L(p) ω = vec((0, ω) p)."""
    pv = ti.Vector([p[1], p[2], p[3]])
    return p[0] * x + pv.cross(x)


@ti.func
def ti_blend_pullback_terms(Q):
    """(U, α, β) of a blend Q (8,) for ``ti_blend_pullback_with``: U (8,) the normalised blend,
    α = 1/‖Q_r‖ and β = −Q_r·Q_d/‖Q_r‖³; all zero when ‖Q_r‖ ≤ DQ_NORM_EPS (no blend). Computed
    once for a surfel, shared by its slots' pull-backs."""
    r = ti_dq_real(Q)
    d = ti_dq_dual(Q)
    a2 = r.dot(r)
    a = ti.sqrt(a2)
    U = ti.Vector([0.0] * 8)
    alpha = 0.0
    beta = 0.0
    if a > DQ_NORM_EPS:
        U = ti_dq_normalize(Q)
        alpha = 1.0 / a
        beta = -r.dot(d) / (a2 * a)
    return U, alpha, beta


@ti.func
def ti_blend_pullback_with(U, alpha, beta, q, g):
    """``ti_blend_twist_pullback`` from the blend's ``ti_blend_pullback_terms`` (zero for a blend
    without them: U = 0, α = β = 0)."""
    D = ti_dq_mul(q, ti_dq_conj(U))
    Dr = ti_dq_real(D)
    Dd = ti_dq_dual(D)
    gw = ti.Vector([g[0], g[1], g[2]])
    gv = ti.Vector([g[3], g[4], g[5]])
    jw = alpha * (_func_quat_lt(Dr, gw) + _func_quat_lt(Dd, gv)) + beta * _func_quat_lt(Dr, gv)
    jv = alpha * _func_quat_lt(Dr, gv)
    return ti.Vector([jw[0], jw[1], jw[2], jv[0], jv[1], jv[2]])


@ti.func
def ti_blend_twist_pullback(Q, q, g):
    """A(Q, q)ᵀ g (6,): how a blend's point residual with gradient g responds to one term's twist.

    Q (8,): the unnormalised blend Σ_k s_k w_k q̂_k; q (8,): one term's unit DQ q̂_k (unsigned);
    g (6,): the residual's gradient w.r.t. the effective twist of the normalised blend U (for a
    point-to-plane residual (ṽ × n_u, n_u)). A maps the term's twist ξ_k (left, camera frame) to
    U's effective twist per unit signed weight s_k w_k (module docstring); the data Jacobian
    of slot k is s_k w_k A(Q, q̂_k)ᵀ g. Zero when ‖Q_r‖ ≤ DQ_NORM_EPS (no blend).
    """
    U, alpha, beta = ti_blend_pullback_terms(Q)
    return ti_blend_pullback_with(U, alpha, beta, q, g)


def _np_quat_lt(p, x):
    return p[..., :1] * x + np.cross(p[..., 1:], x)


def np_blend_twist_pullback(Q, q, g):
    """Float64 twin of ``ti_blend_twist_pullback``: Q (..., 8), q (..., 8), g (..., 6) → (..., 6)."""
    Q, q, g = (np.asarray(x, dtype=np.float64) for x in (Q, q, g))
    r, d = Q[..., :4], Q[..., 4:]
    a2 = np.sum(r * r, axis=-1, keepdims=True)
    a = np.sqrt(a2)
    ok = a > DQ_NORM_EPS
    a_s = np.where(ok, a, 1.0)
    alpha = 1.0 / a_s
    beta = -np.sum(r * d, axis=-1, keepdims=True) / (a_s ** 3)
    D = np_dq_mul(q, np_dq_conj(np_dq_normalize(Q)))
    Dr, Dd = D[..., :4], D[..., 4:]
    gw, gv = g[..., :3], g[..., 3:]
    jw = alpha * (_np_quat_lt(Dr, gw) + _np_quat_lt(Dd, gv)) + beta * _np_quat_lt(Dr, gv)
    jv = alpha * _np_quat_lt(Dr, gv)
    return np.where(ok, np.concatenate([jw, jv], axis=-1), 0.0)


def _domain_blend_pullback(rng, m, scale):
    """Blends of four unit DQs spread by up to ~0.3 rad / 3 cm around a common motion, with
    weights summing to 0.5..2; q one of the four (random antipodal sign); g ~ N(0, scale²)."""
    base = np_random_unit_dq(rng, m, np.pi, 0.5)
    terms = [np_dq_mul(np_random_unit_dq(rng, m, 0.3, 0.03), base) for _ in range(4)]
    w = rng.uniform(0.05, 1.0, (m, 4))
    w *= rng.uniform(0.5, 2.0, (m, 1)) / w.sum(1, keepdims=True)
    Q = np.sum(w[..., None] * np.stack(terms, 1), axis=1)
    pick = rng.integers(0, 4, m)
    q = np.stack(terms, 1)[np.arange(m), pick]
    q *= np.where(rng.uniform(size=(m, 1)) < 0.5, -1.0, 1.0)
    identity = np_dq_from_qt(np_quat_from_rotvec(np.zeros(3)), np.zeros(3))
    Q[0], q[0] = identity, identity       # the identity blend: A = I
    return [Q, q, rng.normal(0.0, scale, (m, 6))]


# (name, device function, numpy twin, input sizes, output shape, input scale, input domain), in the
# format of solvers.dualquat.TWINS; float32 on the device.
TWINS = [
    ("blend_twist_pullback", ti_blend_twist_pullback, np_blend_twist_pullback, (8, 8, 6), (6,), 1.0,
     _domain_blend_pullback),
]


# ---------------------------------------------------------------------------- device helpers


@ti.func
def _func_xyz(v):
    """The first three components of a 3- or 4-float record."""
    return ti.Vector([v[0], v[1], v[2]])


@ti.func
def _func_reg_jacobians(pi, pj):
    """(∂r/∂ξ_i, ∂r/∂ξ_j), both 3×6, of r = T_i g_j − T_j g_j at ξ = 0; pi = T_i g_j, pj = T_j g_j."""
    return ti_twist_point_jacobian(pi), -ti_twist_point_jacobian(pj)


# ---------------------------------------------------------------------------- the solver


@data_oriented
class WarpSolver:
    """Gauss–Newton solve of the node transforms of ``graph`` against ``frame`` (module docstring).

    ``solve()`` runs ``gn_iterations`` steps on the device (no host read inside), leaves the new
    transforms in ``graph.dq`` and the re-warped model in the surfels' and nodes' live fields,
    and returns ``(iterations, energy)`` in one host read. One solver serves a sequence: the
    containers are fixed at construction, their counts are read on the device.

    Args:
        surfels, graph, frame: the ``Surfels``, ``DeformationGraph`` and (preprocessed) ``Frame``.
        options: default options of ``solve`` (a call may pass its own).
        pairs_per_node: capacity of the block matrix, in block pairs (upper triangle, diagonal
            included) per node of graph capacity; a node has its diagonal, its graph edges and
            the nodes it shares surfels with (≈ 8–12 pairs per node on a surface).
        history_capacity: energies kept per solve (at least gn_iterations + 1).
        pcg_unroll: PCG iterations compiled into one launch. None: all of them on CUDA (a
            launch from Python costs tens of µs there, a loop inside one a few), 1 on the CPU
            (where launches are cheap and each unrolled copy adds seconds of compilation per
            solver instance).
        pcg_block: threads of the one-block PCG (``PCGSolver._func_block_solve``: a step's whole
            PCG in one task of one thread block, one launch), 0 for the launch-per-task
            iterations above. None: ``TIFUSION_PCG_BLOCK`` when set (a benchmark's switch), else
            0. Values > 1 need CUDA; 1 runs the same code in one thread anywhere (tests).
    """

    def __init__(self, surfels, graph, frame, options: WarpSolverOptions | None = None,
                 pairs_per_node: int = 32, history_capacity: int = 64, pcg_unroll: int | None = None,
                 extra_rows: int = 0, extra_pairs: int = 0, pcg_block: int | None = None):
        _require_taichi()
        if int(pairs_per_node) < 1:
            raise ValueError(f"WarpSolver: pairs_per_node must be >= 1, not {pairs_per_node}")
        if int(history_capacity) < 1:
            raise ValueError(f"WarpSolver: history_capacity must be >= 1, not {history_capacity}")
        if int(extra_rows) < 0 or int(extra_pairs) < 0:
            raise ValueError(f"WarpSolver: extra_rows and extra_pairs must be >= 0, not {extra_rows}, {extra_pairs}")
        self.surfels = surfels
        self.graph = graph
        self.frame = frame
        self.options = (options or WarpSolverOptions()).validate()
        self.history_capacity = int(history_capacity)
        if pcg_unroll is None and os.environ.get("TIFUSION_PCG_UNROLL"):
            pcg_unroll = int(os.environ["TIFUSION_PCG_UNROLL"])     # a benchmark's override
        if pcg_unroll is None:
            pcg_unroll = 0 if _ti_impl.current_cfg().arch == ti.cuda else 1
        elif int(pcg_unroll) < 1:
            raise ValueError(f"WarpSolver: pcg_unroll must be >= 1 or None, not {pcg_unroll}")
        #: PCG iterations per launch (0: all of a step's).
        self.pcg_unroll = int(pcg_unroll)
        if pcg_block is None:
            pcg_block = int(os.environ.get("TIFUSION_PCG_BLOCK") or 0)
        pcg_block = int(pcg_block)
        if pcg_block and (pcg_block & (pcg_block - 1) or pcg_block > 1024 or pcg_block < 0):
            raise ValueError(f"WarpSolver: pcg_block must be 0 or a power of two <= 1024, not {pcg_block}")
        if pcg_block > 1 and not block_solve_available():
            raise ValueError(f"WarpSolver: pcg_block = {pcg_block} needs the CUDA backend (1 runs anywhere)")
        #: threads of the one-block PCG, 0: the launch-per-task iterations (may be changed
        #: between solves: the kernels take it as a compile-time argument).
        self.pcg_block = pcg_block
        #: without a coupling, each step's update runs in the next linearisation's launch
        #: (``_kernel_update_linearize``: one launch a step fewer). On by default on CUDA, where a
        #: launch costs tens of µs; off on the CPU, where launches are cheap and the fused kernel
        #: would compile the linearisation a second time. ``TIFUSION_FOLD_UPDATES`` = 0 / 1
        #: overrides it (a benchmark's baseline).
        env = os.environ.get("TIFUSION_FOLD_UPDATES")
        self.fold_updates = (env != "0") if env else _ti_impl.current_cfg().arch == ti.cuda
        self.last_result: WarpSolverResult | None = None
        n_cap = graph.capacity
        s_cap = surfels.capacity
        #: block rows after the live nodes that a coupled solver may use (``solvers.joint_motion``:
        #: the body pose); rows count .. count + extra_active − 1 of the system.
        self.extra_rows = int(extra_rows)
        #: 0-D i32: extra block rows in use this solve (0: the node twists alone).
        self.extra_active = ti.field(ti.i32, shape=())
        #: a coupled solver (``solvers.joint_motion.BodyCoupling``) or None: its ``begin()`` runs at
        #: the start of ``solve``, ``after_linearize(it)`` after each assembly, ``after_step()``
        #: after each step's update and ``finish()`` at the end (launches only).
        self.coupling = None
        #: (node cap, NODE_NEIGHBOURS) f32, unitless: weight of each directed ARAP edge (j, slot e)
        #: in E_reg (1 unless a coupled solver sets them: eq. 11's on-body reweighting).
        self.edge_weight = ti.field(ti.f32, shape=(n_cap, NODE_NEIGHBOURS))
        self.edge_weight.fill(1.0)
        rows_cap = n_cap + self.extra_rows

        #: JᵀWJ over the node twists: block row k = node k, 6×6 f32 blocks (units: metres² per
        #: radian² (ω, ω), metres per radian (ω, v), unitless (v, v)).
        self.matrix = BlockSparseMatrix(rows_cap, n_cap * int(pairs_per_node) + int(extra_pairs), block_size=6,
                                        dtype=ti.f32)
        self.pcg = PCGSolver(rows_cap, PCGOptions(), block_size=6, dtype=ti.f32)

        # ---- unknowns and right-hand side: (node cap + extra rows,) vec6 f32, SoA, rows < graph.count
        # live (then the coupled solver's extra rows) --
        #: the last step's twists ξ_k = (ω rad, v m), the PCG solution.
        self.twist = ti.Vector.field(6, ti.f32, shape=rows_cap, layout=ti.Layout.SOA)
        #: −JᵀW r of the last linearisation (metres² on ω rows, metres on v rows).
        self.rhs = ti.Vector.field(6, ti.f32, shape=rows_cap, layout=ti.Layout.SOA)

        # ---- data-term scratch: one row per surfel, rows of the last linearisation ----------
        #: (surfel cap,) i32: partner pixel i·W + j, −1 when none (or i ≥ count, or c < c_min).
        self.data_pixel = ti.field(ti.i32, shape=s_cap)
        #: (surfel cap,) f32, metres: residual n_uᵀ(ṽ − u); valid where data_pixel ≥ 0.
        self.data_residual = ti.field(ti.f32, shape=s_cap)
        #: (surfel cap,) f32, unitless: IRLS weight (σ²/(r² + σ²))²; valid where data_pixel ≥ 0.
        self.data_weight = ti.field(ti.f32, shape=s_cap)
        #: (surfel cap,) vec6 f32: g = (ṽ × n_u, n_u), the residual's gradient w.r.t. the effective
        #: twist of the surfel's normalised blend (metres on ω, unitless on v); valid where
        #: data_pixel ≥ 0. Slot k's Jacobian ∂r/∂ξ_k = s_k w_k A(Q, q̂_k)ᵀ g is recomputed from it
        #: where needed (``ti_blend_twist_pullback``): 24 bytes a surfel instead of the 96 of the
        #: four Jacobians (36 MB at the default capacity).
        self.data_gradient = ti.Vector.field(6, ti.f32, shape=s_cap, layout=ti.Layout.SOA)

        # ---- energies and counts of the last linearisation (0-D) -----------------------------
        #: f32, metres²: E_data = Σ ψ_σ(r) and E_reg = Σ ‖r_ij‖² (without the λ weights).
        self.energy_data = ti.field(ti.f32, shape=())
        self.energy_reg = ti.field(ti.f32, shape=())
        #: i32: data pairs found.
        self.pairs = ti.field(ti.i32, shape=())
        #: (history_capacity,) f64 metres² / i32: E_data, E_reg and pairs at the state before
        #: step k (k = 0 the start), the last entry the final state.
        self.history_data = ti.field(ti.f64, shape=self.history_capacity)
        self.history_reg = ti.field(ti.f64, shape=self.history_capacity)
        self.history_pairs = ti.field(ti.i32, shape=self.history_capacity)
        #: (2,) f64: λ_data, λ_reg of the solve (the history's total needs them).
        self._lambdas = ti.field(ti.f64, shape=2)
        #: (10,) f64: the linearisation's options, written by ``_linearize`` only when they change
        #: (a launch's scalar arguments cost the host µs each, every launch): λ_data, λ_reg,
        #: robust σ (m), max distance (m), min normal dot, min confidence, only foreground (0/1),
        #: rotation damping, PCG iterations, PCG tolerance² (the folded update's).
        self.lin_params = ti.field(ti.f64, shape=10)
        self._lin_params_host = None
        #: i32: steps applied in the current solve; add_block calls dropped over it.
        self.iterations = ti.field(ti.i32, shape=())
        self.dropped_blocks = ti.field(ti.i32, shape=())
        #: (6,) f64: the one host read of a solve (``_REPORT_LEN`` layout).
        self.report = ti.field(ti.f64, shape=_REPORT_LEN)
        #: (N_SLOT_PAIRS,) i32: slots a ≤ b of slot pair p.
        self._slot_a = ti.field(ti.i32, shape=N_SLOT_PAIRS)
        self._slot_b = ti.field(ti.i32, shape=N_SLOT_PAIRS)
        self._slot_a.from_numpy(np.array([a for a, _ in _SLOT_PAIRS], np.int32))
        self._slot_b.from_numpy(np.array([b for _, b in _SLOT_PAIRS], np.int32))

    # ------------------------------------------------------------------------ device pieces

    @ti.func
    def _func_node_dq(self, k):
        """graph.dq[k], or the identity for padding (k < 0)."""
        q = ti_dq_identity()
        if k >= 0:
            q = self.graph.dq[k]
        return q

    @ti.func
    def _func_signed_blend(self, idx, w):
        """(Q, sw): the unnormalised blend Σ_k s_k w_k q̂_k (8,) of a surfel's slots and the signed
        weights s_k w_k (4,) — ``ti_dq_blend4``'s pivot and antipodal rule; padding weighs 0."""
        wm = ti.Vector([ti.select(idx[k] >= 0, w[k], 0.0) for k in ti.static(range(K_NODES))])
        qs = [self._func_node_dq(idx[k]) for k in ti.static(range(K_NODES))]
        pivot = ti_dq_real(qs[0])
        wmax = wm[0]
        for k in ti.static(range(1, K_NODES)):
            if wm[k] > wmax:
                wmax = wm[k]
                pivot = ti_dq_real(qs[k])
        Q = ti.Vector([0.0] * 8)
        sw = ti.Vector([0.0] * K_NODES)
        for k in ti.static(range(K_NODES)):
            s = wm[k]
            if ti_dq_real(qs[k]).dot(pivot) < 0.0:
                s = -s
            sw[k] = s
            Q += s * qs[k]
        return Q, sw

    @ti.func
    def _func_reg_edge(self, j, e):
        """Edge e of node j: (i, r, pi, pj) with i the neighbour (−1: no edge), r = T_i g_j − T_j g_j
        (metres), pi = T_i g_j, pj = T_j g_j. (Per-edge weights, e.g. eq. 11's, belong here.)"""
        G = self.graph
        nb = G.neighbours[j]
        i = -1
        for s in ti.static(range(NODE_NEIGHBOURS)):
            if s == e:
                i = nb[s]
        r = ti.Vector([0.0, 0.0, 0.0])
        pi = ti.Vector([0.0, 0.0, 0.0])
        pj = ti.Vector([0.0, 0.0, 0.0])
        if i >= 0 and i < G.count[None] and i != j:
            gj = G.ref_pos[j]
            pi = ti_dq_transform_point(G.dq[i], gj)
            pj = ti_dq_transform_point(G.dq[j], gj)
            r = pi - pj
        else:
            i = -1
        return i, r, pi, pj

    @ti.func
    def _func_data_term(self, frame: ti.template(), assemble, lam, sigma, max_d2, min_dot, c_min, only_fg):
        """E_data: correspondences, residuals, weights and Jacobians into the scratch rows, energy,
        and (``assemble``) rhs and the slot-pair blocks. Two top-level loops."""
        S = self.surfels
        G = self.graph
        W = ti.static(frame.width)
        # Per-thread partial sums over _DATA_CHUNK interleaved surfels, one atomic per thread
        # and scalar, on a static grid (see the note above the block loop).
        nt = ti.static((S.capacity + _DATA_CHUNK - 1) // _DATA_CHUNK)
        for chunk in range(nt):
            e_acc = ti.cast(0.0, self.energy_data.dtype)
            n_acc = 0
            for kk in range(_DATA_CHUNK):
                i = chunk + kk * nt
                if i >= ti.min(S.count[None], S.capacity):
                    break
                pix = -1
                if i < S.count[None]:
                    pc = S.ref_pos_conf[i]
                    if pc[3] >= c_min:
                        idx = S.node_ids[i]
                        Q, sw = self._func_signed_blend(idx, S.node_weights[i])
                        if ti_dq_real(Q).norm() > DQ_NORM_EPS:
                            U = ti_dq_normalize(Q)
                            v = ti_dq_transform_point(U, _func_xyz(pc))
                            n = ti_dq_transform_normal(U, _func_xyz(S.ref_normal_radius[i]))
                            pix = ti_projective_partner(frame, v, n, max_d2, min_dot, only_fg)
                            if pix >= 0:
                                a = pix // W
                                b = pix - a * W
                                m = frame.normal[a, b]
                                r = m.dot(v - frame.vertex[a, b])
                                s2 = sigma * sigma       # (a local between loops: a serial task)
                                q = s2 / (r * r + s2)
                                w = q * q
                                e_acc += r * r * q
                                n_acc += 1
                                self.data_residual[i] = r
                                self.data_weight[i] = w
                                c = v.cross(m)
                                g = ti.Vector([c[0], c[1], c[2], m[0], m[1], m[2]])
                                self.data_gradient[i] = g
                                if assemble != 0:
                                    PU, pa, pb = ti_blend_pullback_terms(Q)
                                    for k in ti.static(range(K_NODES)):
                                        if idx[k] >= 0:
                                            J = sw[k] * ti_blend_pullback_with(PU, pa, pb, G.dq[idx[k]], g)
                                            self.rhs[idx[k]] += (-lam * w * r) * J
                self.data_pixel[i] = pix
            if n_acc > 0:
                self.energy_data[None] += e_acc
                self.pairs[None] += n_acc
        # The blocks: one thread per (pair, slot pair), so add_block is inlined once. Surfel loops
        # run to the live count (read on the device), not over the 500 000-row capacity; node
        # loops keep the static node capacity with guards (a runtime bound makes the CUDA
        # backend launch a device-filling grid, and every warp of it adds its partial energy
        # atomically into the one scalar).
        for t in range(ti.min(S.count[None], S.capacity) * N_SLOT_PAIRS):
            i = t // N_SLOT_PAIRS
            p = t - i * N_SLOT_PAIRS
            if assemble != 0 and i < S.count[None] and self.data_pixel[i] >= 0:
                sa = self._slot_a[p]
                sb = self._slot_b[p]
                idx = S.node_ids[i]
                ka = -1
                kb = -1
                for k in ti.static(range(K_NODES)):
                    if k == sa:
                        ka = idx[k]
                    if k == sb:
                        kb = idx[k]
                if ka >= 0 and kb >= 0:
                    # The slots' Jacobians again from the stored gradient (same inputs and code as
                    # the first loop; the graph is not written in between).
                    Q, sw = self._func_signed_blend(idx, S.node_weights[i])
                    swa = 0.0
                    swb = 0.0
                    for k in ti.static(range(K_NODES)):
                        if k == sa:
                            swa = sw[k]
                        if k == sb:
                            swb = sw[k]
                    g = self.data_gradient[i]
                    PU, pa, pb = ti_blend_pullback_terms(Q)
                    Ja = swa * ti_blend_pullback_with(PU, pa, pb, G.dq[ka], g)
                    Jb = swb * ti_blend_pullback_with(PU, pa, pb, G.dq[kb], g)
                    M = (lam * self.data_weight[i]) * Ja.outer_product(Jb)
                    if sa != sb and ka == kb:
                        M += M.transpose()          # two slots of one node: both cross terms
                    self.matrix.add_block(ka, kb, M)

    @ti.func
    def _func_reg_term(self, assemble, lam, mu_rot):
        """E_reg: energy and (``assemble``) rhs and the (i, i), (j, j), (i, j) blocks of every edge,
        each weighted by ``edge_weight``;
        with ``mu_rot`` > 0 also the rotation damping μ on each live node's ω diagonal (edge
        slot 0's thread adds it, so it costs no loop of its own)."""
        G = self.graph
        NB = ti.static(NODE_NEIGHBOURS)
        for t in range(G.capacity * NB):
            j = t // NB
            e = t - j * NB
            if e == 0 and assemble != 0 and mu_rot > 0 and j < G.count[None]:
                D = ti.Matrix.zero(ti.f32, 6, 6)
                for a in ti.static(range(3)):
                    D[a, a] = mu_rot
                self.matrix.add_block(j, j, D)
            if j < G.count[None]:
                i, r, pi, pj = self._func_reg_edge(j, e)
                we = self.edge_weight[j, e]
                if i >= 0 and we > 0.0:
                    self.energy_reg[None] += we * r.dot(r)
                    if assemble != 0:
                        Ji, Jj = _func_reg_jacobians(pi, pj)
                        lw = lam * we
                        self.rhs[i] += -lw * (Ji.transpose() @ r)
                        self.rhs[j] += -lw * (Jj.transpose() @ r)
                        for blk in range(3):
                            A = Ji
                            B = Ji
                            a = i
                            c = i
                            if blk == 1:
                                A = Jj
                                B = Jj
                                a = j
                                c = j
                            elif blk == 2:
                                B = Jj
                                c = j
                            self.matrix.add_block(a, c, lw * (A.transpose() @ B))

    # ------------------------------------------------------------------------ kernels

    @ti.kernel
    def _kernel_linearize(self, frame: ti.template(), it: ti.i32, assemble: ti.i32, zero_blocks: ti.i32):
        """Energies (and, with ``assemble``, JᵀWJ and −JᵀWr) at the current transforms; ``it`` is
        the history slot (0 starts a solve). ``zero_blocks``: first zero the matrix's stored
        blocks, keeping its pattern (the matrix's ``zero_values`` folded into this launch).
        The options come from ``lin_params``."""
        self._func_linearize(frame, it, assemble, zero_blocks)

    @ti.kernel
    def _kernel_update_linearize(self, close: ti.template(), frame: ti.template(), it: ti.i32, assemble: ti.i32,
                                 zero_blocks: ti.i32):
        """``_kernel_step_end`` (the step's update) then ``_kernel_linearize`` at the new
        transforms, in one launch: their tasks run in the same order as the two launches'."""
        n_pcg = ti.cast(self.lin_params[8], ti.i32)
        tol2 = self.lin_params[9]
        self._func_step_end(n_pcg, tol2, close)
        self._func_linearize(frame, it, assemble, zero_blocks)

    @ti.func
    def _func_linearize(self, frame: ti.template(), it, assemble, zero_blocks):
        """``_kernel_linearize``'s body (top-level statements and loops: the caller's tasks)."""
        P = ti.static(self.lin_params)
        lam_data = ti.cast(P[0], ti.f32)
        lam_reg = ti.cast(P[1], ti.f32)
        sigma = ti.cast(P[2], ti.f32)
        max_dist = ti.cast(P[3], ti.f32)
        min_dot = ti.cast(P[4], ti.f32)
        c_min = ti.cast(P[5], ti.f32)
        only_fg = ti.cast(P[6], ti.i32)
        mu_rot = ti.cast(P[7], ti.f32)
        G = self.graph
        if it == 0:
            self.iterations[None] = 0
            self.dropped_blocks[None] = 0
            self._lambdas[0] = ti.cast(lam_data, ti.f64)
            self._lambdas[1] = ti.cast(lam_reg, ti.f64)
        self.matrix.n_rows[None] = ti.min(G.count[None] + self.extra_active[None], self.matrix.capacity_rows)
        if zero_blocks != 0:
            self.matrix.dropped[None] = 0
        self.energy_data[None] = 0.0
        self.energy_reg[None] = 0.0
        self.pairs[None] = 0
        # rhs = 0 and (zero_blocks) the stored blocks = 0, in one loop (one device task)
        for t in range(ti.static(max(self.matrix.capacity_rows, self.matrix.capacity_pairs))):
            if t < self.matrix.capacity_rows:
                self.rhs[t] = ti.Vector([0.0] * 6)
            if zero_blocks != 0 and t < self.matrix.n_pairs[None] and t < self.matrix.capacity_pairs:
                self.matrix.blocks[t] = ti.Matrix.zero(self.matrix.dtype, 6, 6)
        self._func_data_term(frame, assemble, lam_data, sigma, max_dist * max_dist, min_dot, c_min, only_fg)
        self._func_reg_term(assemble, lam_reg, mu_rot)
        if it < self.history_capacity:
            self.history_data[it] = ti.cast(self.energy_data[None], ti.f64)
            self.history_reg[it] = ti.cast(self.energy_reg[None], ti.f64)
            self.history_pairs[it] = self.pairs[None]
        if assemble != 0:
            self.dropped_blocks[None] += self.matrix.dropped[None]

    @ti.func
    def _func_pcg_iterations(self, lam, tol2, m0, n: ti.template()):
        """PCG iterations m0 … m0 + n − 1 on ``matrix`` (the two-task iteration), unrolled (each
        a no-op once converged)."""
        for k in ti.static(range(n)):
            self.pcg._func_iteration_cg2(self.matrix, lam, tol2, m0 + k, 1)

    @ti.kernel
    def _kernel_step_begin(self, lam: ti.f64, tol2: ti.f64, n: ti.template()):
        """PCG set-up (cold start, block-Jacobi preconditioner) and its first ``n`` iterations."""
        self.pcg._func_begin_cold_cg2(self.matrix, self.rhs, lam, tol2)
        self._func_pcg_iterations(lam, tol2, 1, n)

    @ti.kernel
    def _kernel_step_iterate(self, lam: ti.f64, tol2: ti.f64, m0: ti.i32, n: ti.template()):
        """``n`` more PCG iterations, from iteration ``m0``."""
        self._func_pcg_iterations(lam, tol2, m0, n)

    @ti.kernel
    def _kernel_step_block(self, lam: ti.f64, tol2: ti.f64, n: ti.i32, BD: ti.template()):
        """The step's whole PCG (cold start) in one task of one block of ``BD`` threads."""
        ti.loop_config(block_dim=BD)
        for t in range(BD):
            self.pcg._func_block_solve(t, BD, self.matrix, self.rhs, lam, tol2, n, 1)

    @ti.kernel
    def _kernel_step_end(self, n_pcg: ti.i32, tol2: ti.f64, close: ti.template()):
        """Close the PCG after its iteration ``n_pcg`` (``close``: the two-task iteration's
        bookkeeping; the one-block solve closes itself), the solution into ``twist``, then
        q̂_k ← normalise(dq_from_twist(ξ_k) q̂_k)."""
        self._func_step_end(n_pcg, tol2, close)

    @ti.func
    def _func_step_end(self, n_pcg, tol2, close: ti.template()):
        """``_kernel_step_end``'s body (top-level loops)."""
        if ti.static(close):
            self.pcg._func_close_cg2(n_pcg, tol2, 1)
        G = self.graph
        for k in range(ti.static(self.twist.shape[0])):
            if k < self.pcg.n[None]:
                self.twist[k] = ti.cast(self.pcg.x[k], ti.f32)
            if k < G.count[None]:
                G.dq[k] = ti_dq_normalize(ti_dq_mul(ti_dq_from_twist(self.twist[k]), G.dq[k]))
        self.iterations[None] += 1

    def _step(self, o: "WarpSolverOptions", update: bool = True) -> None:
        """One Gauss–Newton step after the linearisation: PCG in launches of ``pcg_unroll``
        iterations, then (``update``) the update. Launches only. ``update=False`` leaves the
        update to the caller's next launch (``_kernel_update_linearize``)."""
        lam, tol2, n = float(o.damping), float(o.pcg_tolerance) ** 2, int(o.pcg_iterations)
        if self.pcg_block:
            self._kernel_step_block(lam, tol2, n, self.pcg_block)
        else:
            u = max(1, min(self.pcg_unroll or n, n)) if n else 0
            self._kernel_step_begin(lam, tol2, u)
            done = u
            while done < n:
                k = min(u, n - done)
                self._kernel_step_iterate(lam, tol2, done + 1, k)
                done += k
        if update:
            self._kernel_step_end(n, tol2, self.pcg_block == 0)

    @ti.kernel
    def _kernel_finish(self):
        """Live surfels and nodes from the final transforms, and the report."""
        S = self.surfels
        G = self.graph
        for i in range(ti.min(S.count[None], S.capacity)):
            if i < S.count[None]:
                Q, _sw = self._func_signed_blend(S.node_ids[i], S.node_weights[i])
                U = ti_dq_normalize(Q)
                pc = S.ref_pos_conf[i]
                nr = S.ref_normal_radius[i]
                v = ti_dq_transform_point(U, _func_xyz(pc))
                n = ti_dq_transform_normal(U, _func_xyz(nr))
                S.live_pos_conf[i] = ti.Vector([v[0], v[1], v[2], pc[3]])
                S.live_normal_radius[i] = ti.Vector([n[0], n[1], n[2], nr[3]])
        for k in range(G.capacity):
            if k < G.count[None]:
                G.live_pos[k] = ti_dq_transform_point(G.dq[k], G.ref_pos[k])
        ed = ti.cast(self.energy_data[None], ti.f64)
        er = ti.cast(self.energy_reg[None], ti.f64)
        self.report[0] = ti.cast(self.iterations[None], ti.f64)
        self.report[1] = self._lambdas[0] * ed + self._lambdas[1] * er
        self.report[2] = ed
        self.report[3] = er
        self.report[4] = ti.cast(self.pairs[None], ti.f64)
        self.report[5] = ti.cast(self.dropped_blocks[None], ti.f64)

    @ti.kernel
    def _kernel_reg_rows(self, node: ti.types.ndarray(dtype=ti.i32, ndim=1),
                         neighbour: ti.types.ndarray(dtype=ti.i32, ndim=1),
                         residual: ti.types.ndarray(dtype=ti.f32, ndim=2),
                         jac_i: ti.types.ndarray(dtype=ti.f32, ndim=3),
                         jac_j: ti.types.ndarray(dtype=ti.f32, ndim=3)):
        """Every edge slot (j, e) → row j·NB + e: node j, neighbour i (−1: none), r, ∂r/∂ξ_i, ∂r/∂ξ_j."""
        G = self.graph
        NB = ti.static(NODE_NEIGHBOURS)
        for t in range(G.capacity * NB):
            j = t // NB
            e = t - j * NB
            i = -1
            r = ti.Vector([0.0, 0.0, 0.0])
            Ji = ti.Matrix.zero(ti.f32, 3, 6)
            Jj = ti.Matrix.zero(ti.f32, 3, 6)
            if j < G.count[None]:
                i, r, pi, pj = self._func_reg_edge(j, e)
                if i >= 0:
                    Ji, Jj = _func_reg_jacobians(pi, pj)
            node[t] = j
            neighbour[t] = i
            for a in ti.static(range(3)):
                residual[t, a] = r[a]
                for b in ti.static(range(6)):
                    jac_i[t, a, b] = Ji[a, b]
                    jac_j[t, a, b] = Jj[a, b]

    # ------------------------------------------------------------------------ host API

    def _sync_lin_params(self, o: WarpSolverOptions) -> None:
        """``lin_params`` from the options (one launch, only when they changed)."""
        params = (float(o.lambda_data), float(o.lambda_reg), float(o.robust_sigma), float(o.max_distance),
                  float(o.min_normal_dot), float(o.min_confidence), float(bool(o.only_foreground)),
                  float(o.rotation_damping), float(int(o.pcg_iterations)), float(o.pcg_tolerance) ** 2)
        if params != self._lin_params_host:
            self.lin_params.from_numpy(np.asarray(params, np.float64))
            self._lin_params_host = params

    def _linearize(self, o: WarpSolverOptions, it: int, assemble: bool, zero_blocks: bool = False,
                   after_step: bool = False) -> None:
        """The linearisation at slot ``it``; ``after_step``: the pending step's update first, in
        the same launch (``_step(update=False)`` before)."""
        self._sync_lin_params(o)
        args = (self.frame, int(it), int(bool(assemble)), int(bool(zero_blocks)))
        if after_step:
            self._kernel_update_linearize(self.pcg_block == 0, *args)
        else:
            self._kernel_linearize(*args)

    def linearize(self, options: WarpSolverOptions | None = None) -> None:
        """Assemble JᵀWJ (``matrix``) and −JᵀWr (``rhs``) at the current transforms, without a step.

        For inspection and tests: ``data_rows``, ``reg_rows``, ``normal_equations`` read the result.
        Writes history slot 0. Two launches, no host read.
        """
        o = (options or self.options).validate()
        self.matrix.clear(None)
        self._linearize(o, 0, True)

    def solve(self, options: WarpSolverOptions | None = None, read: bool = True) -> tuple | None:
        """Run the Gauss–Newton iterations; return ``(iterations, energy)`` (metres²).

        Transforms start from ``graph.dq`` as they are; afterwards ``graph.dq``, ``graph.live_pos``
        and the surfels' ``live_*`` fields hold the result. The Python loop only launches kernels
        (module docstring for the count); the report is read once at the end and kept in
        ``last_result``. Logs a warning when the block matrix ran out of pairs.

        ``read=False`` skips that read (the solve is then launches only and returns None): a
        caller that reads ``report`` (6 f64, ``_REPORT_LEN``) together with its own values passes
        them to ``take_report`` instead.
        """
        o = (options or self.options).validate()
        n_gn = int(o.gn_iterations)
        if n_gn + 1 > self.history_capacity:
            raise ValueError(f"WarpSolver.solve: {n_gn} iterations need a history of {n_gn + 1} "
                             f"> history_capacity {self.history_capacity}")
        c = self.coupling
        if c is not None:
            c.begin()
        # Uncoupled, each step's update shares a launch with the next linearisation (coupled,
        # the coupling's own launches come between them)
        fold = c is None and self.fold_updates
        for it in range(n_gn):                                # launches only, no host read
            if it == 0:
                self.matrix.clear(None)                       # a new pattern each frame
            self._linearize(o, it, True, zero_blocks=it > 0,  # later steps keep the pattern
                            after_step=fold and it > 0)
            if c is not None:
                c.after_linearize(it)
            self._step(o, update=not fold)
            if c is not None:
                c.after_step()
        self._linearize(o, n_gn, False, after_step=fold and n_gn > 0)   # the final state's energy
        if c is not None:
            c.finish(n_gn)
        self._kernel_finish()
        self.last_result = None
        if not read:
            return None
        self.take_report(self.report.to_numpy())              # the one host read
        return self.last_result.iterations, self.last_result.energy

    def take_report(self, r) -> "WarpSolverResult":
        """``last_result`` from the 6 values of ``report`` read by the caller; logs the warning."""
        self.last_result = WarpSolverResult(iterations=int(r[0]), energy=float(r[1]), data_energy=float(r[2]),
                                            reg_energy=float(r[3]), correspondences=int(r[4]),
                                            dropped_blocks=int(r[5]))
        if self.last_result.dropped_blocks:
            log.warning("WarpSolver: %d block additions found no room in the %d-pair matrix: raise "
                        "pairs_per_node", self.last_result.dropped_blocks, self.matrix.capacity_pairs)
        return self.last_result

    # ------------------------------------------------------------------------ numpy views

    def history(self) -> dict:
        """The last solve's per-iteration values (host reads), entry k the state before step k and
        the last entry the final state: ``energy``, ``data``, ``reg`` (k + 1,) float64 metres²
        (energy = λ_data·data + λ_reg·reg) and ``pairs`` (k + 1,) int."""
        k = 0 if self.last_result is None else min(self.last_result.iterations + 1, self.history_capacity)
        lam = self._lambdas.to_numpy()
        data = self.history_data.to_numpy()[:k]
        reg = self.history_reg.to_numpy()[:k]
        return {"energy": lam[0] * data + lam[1] * reg, "data": data, "reg": reg,
                "pairs": self.history_pairs.to_numpy()[:k].astype(np.int64)}

    def energy_history(self) -> np.ndarray:
        """λ_data E_data + λ_reg E_reg (metres²) before each step of the last solve and at its end,
        (iterations + 1,) float64."""
        return self.history()["energy"]

    def data_rows(self) -> dict:
        """The data pairs of the last linearisation (host reads), one row per pair: ``surfel`` (m,)
        int, ``pixel`` (m,) flat i·W + j, ``node_ids`` (m, 4) int (−1 padding), ``residual`` (m,)
        metres, ``weight`` (m,) IRLS weight, ``jacobian`` (m, 4, 6) ∂r/∂ξ per slot, float64."""
        n = self.surfels.live_count()
        pix = self.data_pixel.to_numpy()[:n]
        sel = np.nonzero(pix >= 0)[0]
        return {"surfel": sel, "pixel": pix[sel].astype(np.int64),
                "node_ids": self.surfels.node_ids.to_numpy()[:n][sel].astype(np.int64),
                "residual": self.data_residual.to_numpy()[:n][sel].astype(np.float64),
                "weight": self.data_weight.to_numpy()[:n][sel].astype(np.float64),
                "jacobian": self._data_jacobians(sel)}

    def _data_jacobians(self, rows: np.ndarray) -> np.ndarray:
        """∂r/∂ξ_k of the given data rows (m,), (m, 4, 6) float64: the last linearisation's
        gradients through the blend at the graph's current transforms — the linearisation's own
        right after ``linearize`` (one launch; the device code the solver assembles with)."""
        rows = np.ascontiguousarray(rows, dtype=np.int32)
        out = np.zeros((max(len(rows), 1), K_NODES * 6), np.float32)
        if len(rows):
            self._kernel_data_jacobians(rows, out, len(rows))
        return out[:len(rows)].reshape(-1, K_NODES, 6).astype(np.float64)

    @ti.kernel
    def _kernel_data_jacobians(self, rows: ti.types.ndarray(dtype=ti.i32, ndim=1),
                               out: ti.types.ndarray(dtype=ti.f32, ndim=2), m: ti.i32):
        S = self.surfels
        G = self.graph
        for t in range(m):
            i = rows[t]
            idx = S.node_ids[i]
            Q, sw = self._func_signed_blend(idx, S.node_weights[i])
            g = self.data_gradient[i]
            PU, pa, pb = ti_blend_pullback_terms(Q)
            for k in ti.static(range(K_NODES)):
                if idx[k] >= 0:
                    J = sw[k] * ti_blend_pullback_with(PU, pa, pb, G.dq[idx[k]], g)
                    for c in ti.static(range(6)):
                        out[t, k * 6 + c] = J[c]

    def reg_rows(self) -> dict:
        """The regularisation edges at the current transforms (one launch, host reads), one row per
        edge: ``node`` j, ``neighbour`` i (m,) int, ``residual`` (m, 3) metres T_i g_j − T_j g_j,
        ``jac_i``, ``jac_j`` (m, 3, 6) ∂r/∂ξ_i and ∂r/∂ξ_j, float64."""
        rows = self.graph.capacity * NODE_NEIGHBOURS
        node = np.zeros(rows, np.int32)
        nb = np.zeros(rows, np.int32)
        res = np.zeros((rows, 3), np.float32)
        ji = np.zeros((rows, 3, 6), np.float32)
        jj = np.zeros((rows, 3, 6), np.float32)
        self._kernel_reg_rows(node, nb, res, ji, jj)
        sel = nb >= 0
        return {"node": node[sel].astype(np.int64), "neighbour": nb[sel].astype(np.int64),
                "residual": res[sel].astype(np.float64), "jac_i": ji[sel].astype(np.float64),
                "jac_j": jj[sel].astype(np.float64)}

    def normal_equations(self) -> tuple:
        """(JᵀWJ (6n, 6n), −JᵀWr (6n,)) of the last linearisation, float64, n = the live nodes."""
        n = self.graph.node_count()
        A = self.matrix.to_dense()
        if A.shape[0] < 6 * n:
            A = np.pad(A, ((0, 6 * n - A.shape[0]), (0, 6 * n - A.shape[0])))
        return A[:6 * n, :6 * n], self.rhs.to_numpy()[:n].reshape(-1).astype(np.float64)
