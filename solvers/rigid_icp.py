"""Rigid projective point-to-plane ICP: the global motion found before every frame's non-rigid solve.

ALGORITHM.md §3.2 (SurfelWarp): "a 3-iteration rigid ICP first". The camera is fixed; the rigid
transform T = (R, t) found here maps the previous live model into the current camera frame,
x ↦ R x + t, and ``RigidICP.apply`` moves the whole live model by it (positions and normals), so
the deformation graph only has to explain what is left.

Correspondences (Rusinkiewicz & Levoy 2001, projective association). Each live surfel i < count
with confidence c_i ≥ c_min is moved by the current T, p = R x_i + t, n = R n_i, and projected with
the frame's intrinsics, (u, v) = (f_x p_x / p_z + c_x, f_y p_y / p_z + c_y). Its partner is the
depth pixel [i, j] = [round(v), round(u)] (pixel centres at integer coordinates, as in
``fields.frame``) when p_z > MIN_DEPTH, the pixel is inside the image, has a complete measurement
(``valid == PIXEL_SURFEL``: vertex q and normal m), is foreground (``only_foreground``), and

    ‖p − q‖ ≤ max_distance (3 cm)   and   n · m ≥ min_normal_dot (0.7).

Energy and step. Point-to-plane residual against the measured tangent plane, r = mᵀ(p − q). A
twist ξ = (ω, v) (radians, metres) acts on the left, T ← exp(ξ^) T (``solvers.dualquat``'s
convention); to first order p moves by [−[p]× | I] ξ, so

    r(ξ) ≈ r + J ξ,   J = ((p × m)ᵀ, mᵀ)          (``ti_point_to_plane_jacobian``).

One Gauss–Newton step solves (Σ w JᵀJ) ξ = −Σ w Jᵀ r (6×6, Cholesky) and composes exp(ξ^) T with
the SE(3) exponential (rotation exp([ω]×), translation J_l(ω) v). Weights w are 1, or the IRLS
weights of a robust loss on r with scale s (``robust``): Huber, w = min(1, s/|r|); Geman–McClure
ψ(r) = r²/(r² + s²), w = (s²/(r² + s²))² (ψ'(r)/(2r), scaled to w(0) = 1).

A step is skipped, and flagged in ``status``, when fewer than ``min_correspondences`` pairs were
found (``STATUS_TOO_FEW``) or the 6×6 system is singular (``STATUS_SINGULAR``: a Cholesky pivot
at or below ``PIVOT_REL`` times its diagonal entry, i.e. some motion leaves every residual
unchanged, like a slide along a plane). The transform then stays as it is, and the remaining
iterations of that solve do no work (the same state would fail again).

Device side. Each iteration is three top-level tasks, with no host read in between iterations;
on CUDA a solve of at most ``MAX_UNROLLED_ITERATIONS`` iterations (SurfelWarp's 3) is one kernel
launch (the iterations unrolled into its tasks), a longer one (and any on the CPU) a launch per
iteration:

1. lanes (``lanes`` threads, default 32768): lane k matches surfels k, k + lanes, … (neighbouring
   lanes read neighbouring rows) and sums its terms — the 21 upper entries of Σ w JᵀJ, the 6 of
   Σ w Jᵀr, Σ r² and the pair count — in float64 registers, then stores them to a
   (29, lanes) float64 scratch;
2. a reduction over the lanes: 29 × 256 threads each add lanes/256 partials and ``atomic_add``
   into the 29 accumulators;
3. one serial task: unpack the normal equations (kept in ``normal_matrix``/``rhs`` for
   inspection), count and RMS residual, solve, compose, flags, iteration history.

Why float64 and lanes. A float32 sum of ~500k terms loses ~3 digits of the 6×6 sums, and the
rotation/translation coupling of a small scene leaves the system only moderately conditioned.
Float64 costs little here (a few multiply-adds per pair; CPU and CUDA, the two backends
``tifusion.init`` starts, both have it), but Taichi reduces atomics per warp on CUDA only for
f32/i32: 500k float64 atomics on the same 29 addresses would serialise. The per-lane partials
cut that to 29 × 256 atomics; only their order varies between runs (float64 rounding, ~1e-16).

Field arguments (1-D, any length; rows ``0..count-1`` are read): positions ``ti.Vector.field(3,
f32)`` metres or a 4-float record (x, y, z, confidence) like ``Surfels.live_pos_conf`` (a 3-float
position has no confidence and always passes the c_min test); normals ``ti.Vector.field(3, f32)``
unit, or (nx, ny, nz, radius) like ``Surfels.live_normal_radius``. ``count``: a Python int or a 0-D
i32 field (``Surfels.count``, read on the device), clamped to the fields' length. ``frame``: a
``fields.frame.Frame`` after ``solvers.preprocess.preprocess`` (vertex, normal, valid, foreground,
intrinsics). Kernels compile once per distinct set of field arguments and robust kind.
"""


import dataclasses
import math

import numpy as np
import taichi as ti
from tifusion.fields.oriented import data_oriented
from taichi.lang import impl as _ti_impl

from .correspondence import MIN_DEPTH, ti_projective_partner  # noqa: F401  (MIN_DEPTH re-exported)

from .geometry import np_rodrigues, np_so3_left_jacobian, ti_rodrigues, ti_so3_left_jacobian

# A Cholesky pivot of the 6×6 system at or below PIVOT_REL times its own diagonal entry means a
# direction the data do not constrain (a plane leaves 3: its two slides and the spin about its
# normal; their pivots are float32 rounding, ~1e-14 relative). Relative to the column's own
# diagonal, the test does not depend on the units of rotations (m²) against translations (1).
PIVOT_REL = 1e-10

# Surfels nearer than this to the camera plane (metres) are not projected.

# Threads of the reduction's second stage (see the module docstring); lanes are a multiple of it.
REDUCE_THREADS = 256
DEFAULT_LANES = 32768

# Accumulator layout: the upper triangle of Σ w JᵀJ (row-major, a ≤ b), then Σ w Jᵀ r, Σ r², count.
_UPPER = [(a, b) for a in range(6) for b in range(a, 6)]
_N_UPPER = len(_UPPER)          # 21
_ACC_RHS = _N_UPPER             # 21..26
_ACC_R2 = _N_UPPER + 6          # 27
_ACC_COUNT = _N_UPPER + 7       # 28
N_ACC = _N_UPPER + 8            # 29

#: ``status`` bits (0 = every iteration took its step).
STATUS_TOO_FEW = 1       # an iteration found fewer than min_correspondences pairs: step skipped
STATUS_SINGULAR = 2      # an iteration's 6×6 system was singular: step skipped

ROBUST_KINDS = {"none": 0, "huber": 1, "geman_mcclure": 2}

#: the most iterations ``RigidICP.solve`` runs as one launch (each is a few µs of device tasks,
#: and a Python-side launch tens of µs on a GPU); more run one launch each (an unrolled copy per
#: iteration count is compiled).
MAX_UNROLLED_ITERATIONS = 4

# ``report`` layout: R row-major (9), t (3), residual, correspondences, status, iterations, steps.
_REPORT_LEN = 17


def _require_taichi() -> None:
    """Raise a clear error when a solver is built before ``tifusion.init``."""
    if _ti_impl.get_runtime().prog is None:
        raise RuntimeError("tifusion.init(arch=...) must be called before building fields")


# ---------------------------------------------------------------------------- options, result


@dataclasses.dataclass
class RigidICPOptions:
    """Options of the rigid ICP (kernel arguments, except ``robust``: changing them never recompiles)."""

    iterations: int = 3
    """Gauss–Newton iterations (kernel launches) per solve (SurfelWarp: 3); at least 1."""

    max_distance: float = 0.03
    """Metres. Largest ‖p − q‖ of a correspondence (ALGORITHM.md §3.2: 3 cm)."""

    min_normal_dot: float = 0.7
    """Unitless, in [−1, 1]. Smallest dot of the moved surfel normal with the pixel's normal."""

    min_confidence: float = 0.0
    """Observations. Only surfels with confidence ≥ this enter (SurfelWarp: 10 after the first
    frames). Ignored for 3-float position fields, which carry no confidence."""

    only_foreground: bool = True
    """The partner pixel must be foreground (``Frame.foreground`` = 1)."""

    robust: str = "none"
    """IRLS weight of the residuals: "none", "huber" or "geman_mcclure" (a compile-time switch:
    each kind used compiles the iteration kernel once)."""

    robust_scale: float = 0.01
    """Metres. The Huber threshold δ, or the Geman–McClure σ; unused with robust = "none"."""

    min_correspondences: int = 100
    """Fewest pairs an iteration needs to take its step; below it the step is skipped and
    ``STATUS_TOO_FEW`` is set. At least 6 (the unknowns)."""

    def validate(self) -> "RigidICPOptions":
        """Raise ValueError on an out-of-range option; return self."""
        if int(self.iterations) != self.iterations or self.iterations < 1:
            raise ValueError(f"RigidICPOptions.iterations must be an integer >= 1, not {self.iterations!r}")
        if not (self.max_distance > 0.0 and math.isfinite(self.max_distance)):
            raise ValueError(f"RigidICPOptions.max_distance must be finite and > 0, not {self.max_distance!r}")
        if not (-1.0 <= self.min_normal_dot <= 1.0):
            raise ValueError(f"RigidICPOptions.min_normal_dot must be in [-1, 1], not {self.min_normal_dot!r}")
        if not math.isfinite(self.min_confidence):
            raise ValueError(f"RigidICPOptions.min_confidence must be finite, not {self.min_confidence!r}")
        if self.robust not in ROBUST_KINDS:
            raise ValueError(f"RigidICPOptions.robust must be one of {sorted(ROBUST_KINDS)}, not {self.robust!r}")
        if not (self.robust_scale > 0.0 and math.isfinite(self.robust_scale)):
            raise ValueError(f"RigidICPOptions.robust_scale must be finite and > 0, not {self.robust_scale!r}")
        if int(self.min_correspondences) != self.min_correspondences or self.min_correspondences < 6:
            raise ValueError("RigidICPOptions.min_correspondences must be an integer >= 6, not "
                             f"{self.min_correspondences!r}")
        return self


@dataclasses.dataclass
class RigidICPResult:
    """What the last ``solve`` left on the device (read by ``RigidICP.result`` in one host read)."""

    transform: np.ndarray    # (4, 4) float64: the rigid transform, previous live model → camera
    residual: float          # metres: RMS point-to-plane residual of the last iteration's pairs
    correspondences: int     # pairs found by the last iteration that ran
    status: int              # STATUS_* bits, 0 when every iteration took its step
    iterations: int          # iterations that evaluated correspondences
    steps: int               # of those, the ones that updated the transform

    @property
    def too_few(self) -> bool:
        return bool(self.status & STATUS_TOO_FEW)

    @property
    def singular(self) -> bool:
        return bool(self.status & STATUS_SINGULAR)

    @property
    def ok(self) -> bool:
        return self.status == 0


# ---------------------------------------------------------------------------- math and twins


@ti.func
def ti_point_to_plane_jacobian(p, m):
    """d/dξ of r(ξ) = mᵀ(exp(ξ^) p − q) at ξ = 0: the 6-vector (p × m, m); p (3,) metres, m (3,) unit."""
    c = p.cross(m)
    return ti.Vector([c[0], c[1], c[2], m[0], m[1], m[2]])


def np_point_to_plane_jacobian(p, m):
    """Twin of ``ti_point_to_plane_jacobian``: (..., 3) × (..., 3) → (..., 6), float64."""
    p = np.asarray(p, dtype=np.float64)
    m = np.asarray(m, dtype=np.float64)
    return np.concatenate([np.cross(p, m), m], axis=-1)


@ti.func
def ti_se3_left_update(R, t, xi):
    """exp(ξ^) ∘ (R, t) for a twist ξ = (ω, v) (6,): (exp([ω]×) R, exp([ω]×) t + J_l(ω) v)."""
    omega = ti.Vector([xi[0], xi[1], xi[2]])
    v = ti.Vector([xi[3], xi[4], xi[5]])
    dR = ti_rodrigues(omega)
    return dR @ R, dR @ t + ti_so3_left_jacobian(omega) @ v


def np_se3_left_update(R, t, xi):
    """Twin of ``ti_se3_left_update``: R (..., 3, 3), t (..., 3), ξ (..., 6) → (R', t'), float64."""
    R, t, xi = (np.asarray(a, dtype=np.float64) for a in (R, t, xi))
    dR = np_rodrigues(xi[..., :3])
    V = np_so3_left_jacobian(xi[..., :3])
    return dR @ R, np.einsum("...ij,...j->...i", dR, t) + np.einsum("...ij,...j->...i", V, xi[..., 3:])


@ti.func
def ti_solve_spd6(A, b):
    """x with A x = b for a symmetric positive definite 6×6 A (float64), and ok (i32).

    Cholesky A = L Lᵀ, then two triangular solves. ok = 0 (and x = 0) when a pivot is at or below
    PIVOT_REL times its diagonal entry (A singular, or not positive definite). Static loops:
    with runtime ones A and L are indexed at run time and CUDA keeps them in local memory
    (576 B a thread), which the driver reserves for every thread the card can hold."""
    L = ti.Matrix.zero(ti.f64, 6, 6)
    x = ti.Vector.zero(ti.f64, 6)
    ok = 1
    for c in ti.static(range(6)):
        s = A[c, c]
        for k in ti.static(range(c)):
            s -= L[c, k] * L[c, k]
        if not (s > PIVOT_REL * A[c, c] and s > 0.0):
            ok = 0
            s = 1.0
        d = ti.sqrt(s)
        L[c, c] = d
        for r in ti.static(range(c + 1, 6)):
            e = A[r, c]
            for k in ti.static(range(c)):
                e -= L[r, k] * L[c, k]
            L[r, c] = e / d
    if ok != 0:
        y = ti.Vector.zero(ti.f64, 6)
        for r in ti.static(range(6)):
            e = b[r]
            for k in ti.static(range(r)):
                e -= L[r, k] * y[k]
            y[r] = e / L[r, r]
        for r in ti.static(range(5, -1, -1)):
            e = y[r]
            for k in ti.static(range(r + 1, 6)):
                e -= L[k, r] * x[k]
            x[r] = e / L[r, r]
    return x, ok


def np_solve_spd6(A, b):
    """Twin of ``ti_solve_spd6`` for A (..., 6, 6), b (..., 6): (x, ok), float64 (x = 0 where not ok)."""
    A = np.asarray(A, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    L = np.zeros_like(A)
    ok = np.ones(A.shape[:-2], dtype=bool)
    for c in range(6):
        s = A[..., c, c] - np.sum(L[..., c, :c] ** 2, axis=-1)
        good = (s > PIVOT_REL * A[..., c, c]) & (s > 0.0)
        ok &= good
        d = np.sqrt(np.where(good, s, 1.0))
        L[..., c, c] = d
        for r in range(c + 1, 6):
            L[..., r, c] = (A[..., r, c] - np.sum(L[..., r, :c] * L[..., c, :c], axis=-1)) / d
    x = np.zeros(b.shape)
    if np.any(ok):
        x[ok] = np.linalg.solve(A[ok], b[ok][..., None])[..., 0]
    return x, ok


def _domain_point_normal(rng, m, scale):
    """Points ~1 m in front of the camera and unit normals; row 0 zero."""
    p = rng.normal(0.0, 0.3 * scale, (m, 3)) + np.array([0.0, 0.0, scale])
    n = rng.normal(size=(m, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    p[0] = 0.0
    n[0] = 0.0
    return [p, n]


def _domain_rigid_twist(rng, m, scale):
    """Rotations (any angle), translations ~N(0, 1), twists ~N(0, scale²) with row 0 zero."""
    R = np_rodrigues(rng.normal(0.0, 1.5, (m, 3)))
    t = rng.normal(0.0, 1.0, (m, 3))
    xi = rng.normal(0.0, scale, (m, 6))
    xi[0] = 0.0
    return [R, t, xi]


# (name, device function, numpy twin, input sizes, output shape(s), input scale, input domain),
# in the extended format of solvers.dualquat.TWINS; float32 on the device.
TWINS = [
    ("point_to_plane_jacobian", ti_point_to_plane_jacobian, np_point_to_plane_jacobian, (3, 3), (6,), 1.0,
     _domain_point_normal),
    ("se3_left_update", ti_se3_left_update, np_se3_left_update, ((3, 3), 3, 6), [(3, 3), (3,)], 0.5,
     _domain_rigid_twist),
    ("se3_left_update_small", ti_se3_left_update, np_se3_left_update, ((3, 3), 3, 6), [(3, 3), (3,)], 0.01,
     _domain_rigid_twist),
]
#: Float64 device functions (same entry format, float64 fields): tested on SPD and singular systems.
TWINS_F64 = [
    ("solve_spd6", ti_solve_spd6, np_solve_spd6, ((6, 6), 6), [(6,), ()], 1.0, None),
]


# ---------------------------------------------------------------------------- device helpers


@ti.func
def _func_split_rt(T):
    """(R 3×3, t 3) of a 4×4 rigid transform [R t; 0 1]."""
    return (ti.Matrix([[T[0, 0], T[0, 1], T[0, 2]], [T[1, 0], T[1, 1], T[1, 2]], [T[2, 0], T[2, 1], T[2, 2]]]),
            ti.Vector([T[0, 3], T[1, 3], T[2, 3]]))


@ti.func
def _func_rt_matrix(R, t):
    """The 4×4 [R t; 0 1] of R (3×3) and t (3)."""
    return ti.Matrix([[R[0, 0], R[0, 1], R[0, 2], t[0]], [R[1, 0], R[1, 1], R[1, 2], t[1]],
                      [R[2, 0], R[2, 1], R[2, 2], t[2]], [0.0, 0.0, 0.0, 1.0]])


@ti.func
def _func_xyz(v):
    """The first three components of a 3- or 4-float record."""
    return ti.Vector([v[0], v[1], v[2]])


@ti.func
def _func_store_xyz(out: ti.template(), i, xyz):
    """out[i].xyz ← xyz; a 4-float record keeps its 4th float."""
    if ti.static(out.n == 4):
        out[i] = ti.Vector([xyz[0], xyz[1], xyz[2], out[i][3]])
    else:
        out[i] = xyz


@ti.func
def _func_live_count(pos: ti.template(), nrm: ti.template(), count_field: ti.template(), count_arg,
                     use_field: ti.template()):
    """The live surfel count (the 0-D field's or the argument), clamped to the fields' length."""
    n = count_arg
    if ti.static(use_field):
        n = count_field[None]
    return ti.max(ti.min(n, ti.static(min(pos.shape[0], nrm.shape[0]))), 0)


@ti.func
def _func_robust_weight(r, scale, robust: ti.template()):
    """IRLS weight of residual r (metres) for the robust kind (module docstring), 1 for "none"."""
    w = 1.0
    if ti.static(robust == ROBUST_KINDS["huber"]):
        a = ti.abs(r)
        if a > scale:
            w = scale / a
    elif ti.static(robust == ROBUST_KINDS["geman_mcclure"]):
        s2 = scale * scale
        q = s2 / (r * r + s2)
        w = q * q
    return w


# ---------------------------------------------------------------------------- the solver


@data_oriented
class RigidICP:
    """Rigid projective point-to-plane ICP on the device (see the module docstring).

    ``solve`` runs ``options.iterations`` Gauss–Newton iterations (on CUDA one launch for up to
    ``MAX_UNROLLED_ITERATIONS``, else one each; no host read)
    and leaves the transform in the 0-D field ``transform``; ``result`` reads it with the
    residual, count and flags in one host read; ``apply`` moves the live surfels by it.

    Args:
        options: default options of ``solve`` (a call may pass its own).
        lanes: threads of the correspondence pass (a multiple of ``REDUCE_THREADS``); a
            compile-time size. The default keeps a large GPU busy at 500k surfels.
        history_capacity: iterations whose residual and count are kept per solve.
    """

    def __init__(self, options: RigidICPOptions | None = None, lanes: int = DEFAULT_LANES,
                 history_capacity: int = 32):
        _require_taichi()
        if int(lanes) < REDUCE_THREADS or int(lanes) % REDUCE_THREADS != 0:
            raise ValueError(f"RigidICP: lanes must be a positive multiple of {REDUCE_THREADS}, not {lanes}")
        if int(history_capacity) < 1:
            raise ValueError(f"RigidICP: history_capacity must be >= 1, not {history_capacity}")
        self.options = (options or RigidICPOptions()).validate()
        self.lanes = int(lanes)
        #: solves of up to MAX_UNROLLED_ITERATIONS iterations in one launch (False: one launch an
        #: iteration, the same tasks). On by default on CUDA (a launch costs tens of µs there);
        #: off on the CPU (launches are cheap; each iteration count would compile its own copy).
        self.unroll = _ti_impl.current_cfg().arch == ti.cuda
        self.history_capacity = int(history_capacity)

        # ---- state (0-D) ---------------------------------------------------------------------
        #: 4×4 f32: the current rigid transform [R t; 0 1] (R unitless, t metres), mapping the
        #: previous live model into the current camera frame.
        self.transform = ti.Matrix.field(4, 4, ti.f32, shape=())
        #: 6×6 f64: Σ w JᵀJ of the last iteration that ran (rows/cols ω then v; units m², m, 1).
        self.normal_matrix = ti.Matrix.field(6, 6, ti.f64, shape=())
        #: 6-vector f64: Σ w Jᵀ r of the same iteration (metres² for ω rows, metres for v rows).
        self.rhs = ti.Vector.field(6, ti.f64, shape=())
        #: f64, metres²: Σ r² (unweighted) of the same iteration's pairs.
        self.residual_sq = ti.field(ti.f64, shape=())
        #: f32, metres: RMS residual √(Σ r² / count) of the same pairs (0 without pairs).
        self.residual = ti.field(ti.f32, shape=())
        #: i32: pairs found by the same iteration.
        self.correspondences = ti.field(ti.i32, shape=())
        #: i32: STATUS_* bits of the current solve.
        self.status = ti.field(ti.i32, shape=())
        #: i32: iterations that evaluated correspondences / took their step, in the current solve.
        self.iterations = ti.field(ti.i32, shape=())
        self.steps = ti.field(ti.i32, shape=())
        #: i32: 1 while the solve is iterating, 0 after a skipped step (later launches do nothing).
        self.active = ti.field(ti.i32, shape=())
        #: (history_capacity,) f32 metres / i32: RMS residual and pair count of iteration k.
        self.history_residual = ti.field(ti.f32, shape=self.history_capacity)
        self.history_count = ti.field(ti.i32, shape=self.history_capacity)
        #: (17,) f64: transform, residual, count, status, iterations, steps: ``result``'s one read.
        self.report = ti.field(ti.f64, shape=_REPORT_LEN)

        # ---- scratch -------------------------------------------------------------------------
        #: (N_ACC, lanes) f64: each lane's partial sums (lane index fastest: coalesced stores).
        self._partial = ti.field(ti.f64, shape=(N_ACC, self.lanes))
        #: (N_ACC,) f64: the reduced sums; zero between iterations.
        self._acc = ti.field(ti.f64, shape=N_ACC)
        #: 0-D i32 standing in for the count field when the count comes as a Python int.
        self._no_count = ti.field(ti.i32, shape=())

        #: 4×4 f32: the solve's starting transform (``solve``'s ``initial``; the identity unless
        #: given), read by the iteration kernels from the device (no matrix argument: their
        #: launches stay on the fast path).
        self.initial = ti.Matrix.field(4, 4, ti.f32, shape=())
        self.transform[None] = np.eye(4, dtype=np.float32)
        self.initial[None] = np.eye(4, dtype=np.float32)
        self._initial_identity = True

    # ------------------------------------------------------------------------ kernels

    @ti.kernel
    def _kernel_iterate(self, pos: ti.template(), nrm: ti.template(), count_field: ti.template(),
                        count_arg: ti.i32, use_field: ti.template(), frame: ti.template(),
                        it: ti.i32, max_dist: ti.f32, min_dot: ti.f32, c_min: ti.f32, only_fg: ti.i32,
                        robust_scale: ti.f32, min_corr: ti.i32, robust: ti.template()):
        """One Gauss–Newton iteration (module docstring); ``it`` = 0 starts a solve from init."""
        self._func_iterate(pos, nrm, count_field, count_arg, use_field, frame, it, max_dist, min_dot, c_min,
                           only_fg, robust_scale, min_corr, robust)

    @ti.kernel
    def _kernel_iterations(self, pos: ti.template(), nrm: ti.template(), count_field: ti.template(),
                           count_arg: ti.i32, use_field: ti.template(), frame: ti.template(),
                           it0: ti.i32, max_dist: ti.f32, min_dot: ti.f32, c_min: ti.f32, only_fg: ti.i32,
                           robust_scale: ti.f32, min_corr: ti.i32, robust: ti.template(), n: ti.template()):
        """Iterations it0 … it0 + n − 1 in one launch (``_kernel_iterate``'s tasks, unrolled)."""
        for k in ti.static(range(n)):
            self._func_iterate(pos, nrm, count_field, count_arg, use_field, frame, it0 + k, max_dist, min_dot,
                               c_min, only_fg, robust_scale, min_corr, robust)

    @ti.func
    def _func_iterate(self, pos: ti.template(), nrm: ti.template(), count_field: ti.template(), count_arg,
                      use_field: ti.template(), frame: ti.template(), it, max_dist, min_dot,
                      c_min, only_fg, robust_scale, min_corr, robust: ti.template()):
        """``_kernel_iterate``'s body: top-level loops (the caller's tasks) and one serial part."""
        LANES = ti.static(self.lanes)
        # 1. per-lane correspondences and float64 partial sums
        for lane in range(LANES):
            acc = ti.Vector.zero(ti.f64, N_ACC)
            if it == 0 or self.active[None] != 0:
                R, t = _func_split_rt(self.initial[None])
                if it != 0:
                    T = self.transform[None]
                    R, t = _func_split_rt(T)
                n_live = _func_live_count(pos, nrm, count_field, count_arg, use_field)
                i = lane
                while i < n_live:
                    keep = True
                    if ti.static(pos.n == 4):
                        keep = pos[i][3] >= c_min
                    if keep:
                        p = R @ _func_xyz(pos[i]) + t
                        n = R @ _func_xyz(nrm[i])
                        pix = ti_projective_partner(frame, p, n, max_dist * max_dist, min_dot, only_fg)
                        if pix >= 0:
                            a = pix // frame.width
                            b = pix - a * frame.width
                            m = frame.normal[a, b]
                            r = m.dot(p - frame.vertex[a, b])
                            w = ti.cast(_func_robust_weight(r, robust_scale, robust), ti.f64)
                            J = ti.cast(ti_point_to_plane_jacobian(p, m), ti.f64)
                            rd = ti.cast(r, ti.f64)
                            for k in ti.static(range(_N_UPPER)):
                                acc[k] += w * J[_UPPER[k][0]] * J[_UPPER[k][1]]
                            for k in ti.static(range(6)):
                                acc[_ACC_RHS + k] += w * J[k] * rd
                            acc[_ACC_R2] += rd * rd
                            acc[_ACC_COUNT] += 1.0
                    i += LANES
                for k in ti.static(range(N_ACC)):
                    self._partial[k, lane] = acc[k]
        # 2. reduce the lanes: REDUCE_THREADS threads per entry, then one atomic each
        for k, s in ti.ndrange(N_ACC, REDUCE_THREADS):
            if it == 0 or self.active[None] != 0:
                part = ti.f64(0.0)
                for q in range(LANES // REDUCE_THREADS):
                    part += self._partial[k, s + q * REDUCE_THREADS]
                ti.atomic_add(self._acc[k], part)
        # 3. serial: normal equations, step, composition, flags
        if it == 0:
            self.transform[None] = self.initial[None]
            self.status[None] = 0
            self.iterations[None] = 0
            self.steps[None] = 0
            self.active[None] = 1
        if self.active[None] != 0:
            A = ti.Matrix.zero(ti.f64, 6, 6)
            g = ti.Vector.zero(ti.f64, 6)
            for k in ti.static(range(_N_UPPER)):
                A[_UPPER[k][0], _UPPER[k][1]] = self._acc[k]
                A[_UPPER[k][1], _UPPER[k][0]] = self._acc[k]
            for k in ti.static(range(6)):
                g[k] = self._acc[_ACC_RHS + k]
            r2 = self._acc[_ACC_R2]
            cnt = ti.cast(self._acc[_ACC_COUNT], ti.i32)
            for k in ti.static(range(N_ACC)):
                self._acc[k] = 0.0
            self.normal_matrix[None] = A
            self.rhs[None] = g
            self.residual_sq[None] = r2
            self.correspondences[None] = cnt
            rms = ti.f32(0.0)
            if cnt > 0:
                rms = ti.cast(ti.sqrt(r2 / ti.cast(cnt, ti.f64)), ti.f32)
            self.residual[None] = rms
            if it < self.history_capacity:
                self.history_residual[it] = rms
                self.history_count[it] = cnt
            self.iterations[None] += 1
            if cnt < min_corr:
                self.status[None] |= STATUS_TOO_FEW
                self.active[None] = 0
            else:
                x, ok = ti_solve_spd6(A, -g)
                if ok == 0:
                    self.status[None] |= STATUS_SINGULAR
                    self.active[None] = 0
                else:
                    T = self.transform[None]
                    R, t = _func_split_rt(T)
                    R2, t2 = ti_se3_left_update(R, t, ti.cast(x, ti.f32))
                    self.transform[None] = ti.Matrix([[R2[0, 0], R2[0, 1], R2[0, 2], t2[0]],
                                                      [R2[1, 0], R2[1, 1], R2[1, 2], t2[1]],
                                                      [R2[2, 0], R2[2, 1], R2[2, 2], t2[2]],
                                                      [0.0, 0.0, 0.0, 1.0]])
                    self.steps[None] += 1
            T = self.transform[None]
            for a, b in ti.static(ti.ndrange(3, 3)):
                self.report[3 * a + b] = ti.cast(T[a, b], ti.f64)
            for a in ti.static(range(3)):
                self.report[9 + a] = ti.cast(T[a, 3], ti.f64)
            self.report[12] = ti.cast(rms, ti.f64)
            self.report[13] = ti.cast(cnt, ti.f64)
            self.report[14] = ti.cast(self.status[None], ti.f64)
            self.report[15] = ti.cast(self.iterations[None], ti.f64)
            self.report[16] = ti.cast(self.steps[None], ti.f64)

    @ti.kernel
    def _kernel_match(self, pos: ti.template(), nrm: ti.template(), count_field: ti.template(),
                      count_arg: ti.i32, use_field: ti.template(), frame: ti.template(),
                      out_pixel: ti.template(), max_dist: ti.f32, min_dot: ti.f32, c_min: ti.f32,
                      only_fg: ti.i32):
        """out_pixel[i] = partner pixel i·W + j of surfel i under the current transform, or −1."""
        T = self.transform[None]
        R, t = _func_split_rt(T)
        n_live = _func_live_count(pos, nrm, count_field, count_arg, use_field)
        for i in range(out_pixel.shape[0]):
            pix = -1
            if i < n_live:
                keep = True
                if ti.static(pos.n == 4):
                    keep = pos[i][3] >= c_min
                if keep:
                    pix = ti_projective_partner(frame, R @ _func_xyz(pos[i]) + t, R @ _func_xyz(nrm[i]),
                                      max_dist * max_dist, min_dot, only_fg)
            out_pixel[i] = pix

    @ti.kernel
    def _kernel_apply(self, pos: ti.template(), nrm: ti.template(), count_field: ti.template(),
                      count_arg: ti.i32, use_field: ti.template()):
        """Rows i < count: x ← R x + t, n ← R n (4th floats kept)."""
        n_live = _func_live_count(pos, nrm, count_field, count_arg, use_field)
        for i in range(ti.static(min(pos.shape[0], nrm.shape[0]))):
            if i < n_live:
                T = self.transform[None]
                R, t = _func_split_rt(T)
                _func_store_xyz(pos, i, R @ _func_xyz(pos[i]) + t)
                _func_store_xyz(nrm, i, R @ _func_xyz(nrm[i]))

    @ti.kernel
    def _kernel_set_initial(self, R: ti.types.matrix(3, 3, ti.f32), t: ti.types.vector(3, ti.f32)):
        self.initial[None] = _func_rt_matrix(R, t)

    @ti.kernel
    def _kernel_set_transform(self, R: ti.types.matrix(3, 3, ti.f32), t: ti.types.vector(3, ti.f32)):
        self.transform[None] = _func_rt_matrix(R, t)

    # ------------------------------------------------------------------------ Python entry points

    def _count_source(self, count):
        """(field, int argument, use-field switch) of a count given as an int or a 0-D field."""
        if isinstance(count, (int, np.integer)):
            if int(count) < 0:
                raise ValueError(f"RigidICP: count must be >= 0, not {count}")
            return self._no_count, int(count), 0
        if getattr(count, "shape", None) != () or not hasattr(count, "to_numpy"):
            raise TypeError("RigidICP: count must be an int or a 0-D i32 field")
        return count, 0, 1

    @staticmethod
    def _split_transform(T, what):
        """(R (3, 3) f32, t (3,) f32) of a rigid 4×4 (or 3×4) transform; validated."""
        T = np.asarray(T, dtype=np.float64)
        if T.shape not in ((4, 4), (3, 4)) or not np.all(np.isfinite(T)):
            raise ValueError(f"RigidICP.{what}: the transform must be a finite 4x4 or 3x4 array, got {T.shape}")
        R, t = T[:3, :3], T[:3, 3]
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-4 or np.linalg.det(R) <= 0.0:
            raise ValueError(f"RigidICP.{what}: the rotation part is not a rotation matrix")
        if T.shape == (4, 4) and np.abs(T[3] - (0.0, 0.0, 0.0, 1.0)).max() > 0.0:
            raise ValueError(f"RigidICP.{what}: the last row must be (0, 0, 0, 1)")
        return ti.Matrix(R.astype(np.float32).tolist()), ti.Vector(t.astype(np.float32).tolist())

    @staticmethod
    def _check_fields(surfel_pos, surfel_normal):
        for name, f in (("surfel_pos", surfel_pos), ("surfel_normal", surfel_normal)):
            if getattr(f, "n", None) not in (3, 4) or len(f.shape) != 1 or getattr(f, "m", 1) != 1:
                raise TypeError(f"RigidICP: {name} must be a 1-D field of 3- or 4-float vectors")

    def solve(self, surfel_pos, surfel_normal, count, frame, initial=None,
              options: RigidICPOptions | None = None):
        """Align the live surfels to ``frame``; return the 0-D 4×4 field ``transform`` (no host read).

        ``surfel_pos``/``surfel_normal``/``count``: see the module docstring (e.g.
        ``surfels.live_pos_conf, surfels.live_normal_radius, surfels.count``). ``frame``: the
        preprocessed current frame. ``initial``: the starting transform, (4, 4) array-like, or
        None for the identity. ``options``: this call's options (default: the solver's).
        One launch (up to MAX_UNROLLED_ITERATIONS iterations) or one per iteration, no host
        read; ``result()`` reads the outcome.
        """
        o = (options or self.options).validate()
        self._check_fields(surfel_pos, surfel_normal)
        if not getattr(frame, "intrinsics_set", True):
            raise ValueError("RigidICP.solve: the frame has no intrinsics (Frame.set_intrinsics)")
        if initial is not None:
            self._kernel_set_initial(*self._split_transform(initial, "solve"))
            self._initial_identity = False
        elif not self._initial_identity:
            self._kernel_set_initial(*self._split_transform(np.eye(4), "solve"))
            self._initial_identity = True
        cf, carg, use_field = self._count_source(count)
        robust = ROBUST_KINDS[o.robust]
        args = (float(o.max_distance), float(o.min_normal_dot), float(o.min_confidence), int(bool(o.only_foreground)),
                float(o.robust_scale), int(o.min_correspondences), robust)
        n = int(o.iterations)
        if 0 < n <= MAX_UNROLLED_ITERATIONS and self.unroll:
            self._kernel_iterations(surfel_pos, surfel_normal, cf, carg, use_field, frame, 0, *args, n)
            return self.transform
        for it in range(n):                                  # launches only, no host read
            self._kernel_iterate(surfel_pos, surfel_normal, cf, carg, use_field, frame, it, *args)
        return self.transform

    def result(self) -> RigidICPResult:
        """The outcome of the last ``solve`` (one host read)."""
        r = self.report.to_numpy().astype(np.float64)
        T = np.eye(4)
        T[:3, :3] = r[:9].reshape(3, 3)
        T[:3, 3] = r[9:12]
        return RigidICPResult(transform=T, residual=float(r[12]), correspondences=int(r[13]),
                              status=int(r[14]), iterations=int(r[15]), steps=int(r[16]))

    def history(self) -> tuple:
        """(RMS residual (k,) float64 metres, pair count (k,) int) of the last solve's iterations."""
        k = min(int(self.iterations[None]), self.history_capacity)
        return (self.history_residual.to_numpy()[:k].astype(np.float64),
                self.history_count.to_numpy()[:k].astype(np.int64))

    def apply(self, surfel_pos, surfel_normal, count) -> None:
        """Move live rows i < count by ``transform`` in place: x ← R x + t, n ← R n (one launch).

        4-float records keep their 4th float (confidence, radius). After a solve whose steps were
        skipped (``status`` ≠ 0) the transform is the last one reached (the start, when the first
        step failed). Once applied, the next frame's solve starts naturally from the identity."""
        self._check_fields(surfel_pos, surfel_normal)
        cf, carg, use_field = self._count_source(count)
        self._kernel_apply(surfel_pos, surfel_normal, cf, carg, use_field)

    def match(self, surfel_pos, surfel_normal, count, frame, out_pixel,
              options: RigidICPOptions | None = None) -> None:
        """Projective partners under the current ``transform`` (one launch).

        ``out_pixel``: (≥ rows,) i32 field; row i gets the flat pixel index i·W + j of surfel i's
        partner, or −1 (no partner, a rejected surfel, or i ≥ count). The same test the solve uses.
        """
        o = (options or self.options).validate()
        self._check_fields(surfel_pos, surfel_normal)
        cf, carg, use_field = self._count_source(count)
        self._kernel_match(surfel_pos, surfel_normal, cf, carg, use_field, frame, out_pixel,
                           float(o.max_distance), float(o.min_normal_dot), float(o.min_confidence),
                           int(bool(o.only_foreground)))

    def set_transform(self, transform) -> None:
        """Write ``transform`` ((4, 4) or (3, 4) rigid, array-like) into the device field (one launch)."""
        R, t = self._split_transform(transform, "set_transform")
        self._kernel_set_transform(R, t)
