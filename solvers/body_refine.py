"""Body shape-and-pose refinement after fusion: β and θ (and the root translation) on E_shape.

ALGORITHM.md §3.4 (thesis eq. 12–14) and issue 5 ("After fusion: refine β and θ on E_shape").

    E_shape(x) = Σ_v c_v + Σ_u γ_u (x_u − x′_u)²,    x = (θ (3K), β (B), t (3)), U = 3K + B + 3,

with c_v = ψ(D_v) = D_v² / (D_v² + σ²) (Geman–McClure, unitless, ≤ 1) for a body vertex v that
has a pair, and c_v = ``dropped_cost`` (default 1, the saturation of ψ) for one that has none.
γ_u is γ₁ for the θ and β unknowns (E_sreg = γ₁‖β − β′‖² + γ₁‖θ − θ′‖², thesis eq. 14) and
``gamma_trans`` for the translation; x′ is the previous (β′, θ′, t′).

Signed distance D_v. The posed vertex v (``solvers.lbs``) takes its k ≤ 4 nearest live surfels
(exact k-NN on a ``PointHashGrid`` of the live positions, ``solvers.knn.BodyKNN`` with
``max_distance`` = the pair threshold). The pair exists when the nearest of them is on-body
(``surfels.on_body``), closer than ``pair_threshold``, and the interpolated plane faces the same
way as the body's vertex normal (n̄ · n_body ≥ ``normal_agreement``). Only the on-body surfels among
the k enter the interpolation, with inverse-distance weights w̃_j = 1 / (‖v − p_j‖² + ε),
w_j = w̃_j / Σ w̃: p̄ = Σ w_j p_j, m = Σ w_j n_j, n̄ = m / ‖m‖ and D = n̄ · (v − p̄) (point to the
interpolated surfel plane, metres). A pair whose normals cancel (‖m‖ < ``MIN_NORMAL_LENGTH``) is
dropped.

Why the dropped cost is 1, not 0: with 0 a step that takes vertices off the data (beyond the
threshold, onto far-body surfels) would lower E for free, and the line search would take it;
charging the saturated ψ makes leaving the data never cheaper than any fit, and E is nearly
bounded at the threshold (a vertex crossing it changes E by 1 − ψ(6 cm) = 0.31 at σ = 4 cm).
A fixed set of dropped vertices only adds a constant. ``dropped_cost = 0`` gives the literal "0 when far-body" of the thesis.

Jacobian. With the neighbour set and the gate held at the linearisation point, D is a smooth
function of v, and its gradient is exact (weights included, not only the plane normal):

    ∂D/∂v = n̄ + Σ_j ∂w_j/∂v [ u · n_j − n̄ · (p_j − p̄) ],   u = (I − n̄n̄ᵀ)(v − p̄) / ‖m‖,
    ∂w̃_j/∂v = −2 w̃_j² (v − p_j),  ∂w_j/∂v = (∂w̃_j/∂v − w_j Σ_l ∂w̃_l/∂v) / Σ_l w̃_l,

and the row of unknown u is ∂D/∂v · ∂v/∂x_u, with ∂v/∂θ, ∂v/∂β from the LBS Jacobian pass and
∂v/∂t = I. At a surfel's centre the IDW weights are flat and ∂D/∂v reduces to its normal (the
usual point-to-plane row). ε = ``INTERP_EPS_M2`` keeps the weights smooth at the surfel centres.

Solver (Levenberg–Marquardt with a backtracking line search), per iteration, all on the device:
set the parameters, LBS forward + Jacobian, KNN query of the N body vertices, one row kernel
(D, IRLS weight ω = σ² / (D² + σ²)², the row energy and the dense Jacobian rows (U, N) f32), the
normal equations (Σ_v ω JᵀJ + diag γ) and gradient (Σ_v ω J D + γ (x − x′)) as per-thread
partial sums over 32 row lanes (one thread per (entry, lane), summed in float64, then one thread
per entry over the lanes: no atomics), the damped solve (A + λ (diag A + ε_d)) δ = −g by a dense
float64 Cholesky in one device thread (U = 106 for the built-in body, ~2·10⁵ flops), then
``line_search_steps`` trial points x + α δ, α = 1, s, s², … (s = ``line_search_shrink``): the
first whose E is below the current E is taken (only decreasing steps are accepted). λ ÷
``lm_down`` when the full step is taken, unchanged when a shorter one is, × ``lm_up`` when none.
The trials after an accepted one still run (the host never looks), evaluating the accepted
point again; the costs are in ``benchmarks/bench_body_refine.py``.

The surfels do not move within a refine: their grid is built once per call. Host reads: one
per call (the packed result), plus one of ``surfels.count`` when the caller does not pass it.
The root translation is an unknown by default (``solve_translation``); set it False to hold it.
No pose prior (joint limits) here: the refine starts from a tracked pose and γ₁ holds it near.
"""

import dataclasses
import math

import numpy as np
import taichi as ti
from tifusion.fields.oriented import data_oriented

from .dense_cholesky import (SOLVE_BLOCK, block_solve_available, block_solve_works, ti_block_masked_cholesky_solve,
                             ti_lane_partial_sums, ti_masked_cholesky_solve)
from .knn import BODY_SOLVERS_GRID, K_NEIGHBOURS, BodyKNN, KNNOptions, KNNOutputs
from .lbs import pose_from_vector

#: Regulariser of the inverse-squared-distance interpolation weights, m²: (1 mm)². Surfels are
#: a few mm apart, so this rounds the weights' peaks at the surfel centres without flattening
#: the interpolation between them.
INTERP_EPS_M2 = 1e-6
#: Pairs whose interpolated normal is shorter than this are dropped (neighbour normals cancel).
MIN_NORMAL_LENGTH = 0.5
#: Row lanes of the normal-equation partial sums (a warp: adjacent lanes read adjacent rows).
NE_LANES = 32
#: Lanes of the energy reduction over the N vertex rows.
_E_LANES = 256
#: Added to diag(A) before damping, so that a column without data still gets a finite step.
_DIAG_FLOOR = 1e-9


@dataclasses.dataclass
class BodyRefineOptions:
    """Options of the body refinement (E_shape). Lengths in metres, angles in radians."""

    iterations: int = 6
    """Levenberg–Marquardt iterations per refine call (the thesis ran 6 GN iterations)."""
    gamma: float = 1.0
    """γ₁: weight of ‖β − β′‖² and ‖θ − θ′‖², per unit β² and per rad² (ψ is unitless)."""
    gamma_trans: float = 100.0
    """Weight of ‖t − t′‖² on the root translation, per m² (1 cm costs as much as 0.1 rad)."""
    solve_translation: bool = True
    """True: the root translation is an unknown; False: it is held at the given value."""
    hold_locked_joints: bool = True
    """Hold at θ′ the joints the pose-prior tables lock (``solvers.body_prior``: fingers, thumbs,
    the zero-length hip links): depth at body scale does not resolve them, and free they fold
    into neighbouring surfels (on the recovery test the finger and thumb vertices ended 5–9 cm
    off while every other part fitted to a few mm). Needs joint names (an ``SMPLModel``)."""
    held_joints: tuple = ()
    """Names of further joints held at θ′ (e.g. toes); unknown names are an error."""
    sigma: float = 0.04
    """Geman–McClure scale σ of ψ(D) = D² / (D² + σ²), metres. Wide enough that a limb off by
    10° (4 cm at the hand) still pulls; σ ≤ 2 cm stalled in local minima on the recovery test."""
    pair_threshold: float = 0.06
    """Surfels farther than this from a body vertex are not its neighbours, metres."""
    k_nearest: int = 4
    """Nearest live surfels interpolated per body vertex (1 … 4)."""
    normal_agreement: float = 0.0
    """A pair needs n̄ · n_body ≥ this (cosine; −1 switches the test off). 0 rejects only
    opposite-facing pairs (the back of a thin limb against its front surfels); on the recovery
    test (6 iterations) 0.5 / 0.3 / 0 / −1 left mean vertex errors of 9.8 / 9.2 / 4.5 / 7.7 mm:
    a stricter gate flips more pairs per step, and each flip is a jump of E."""
    dropped_cost: float = 1.0
    """E of a body vertex without a pair (1 = the saturation of ψ; see the module docstring)."""
    occlusion_margin: float = 0.03
    """With ``visible_only`` and a frame given to the refiner: a camera-facing vertex whose pixel
    in the frame's filtered depth holds a surface nearer than the vertex by more than this
    (metres) is occluded (an arm in front of the torso) and out of E like a back-facing one; a
    vertex over no depth at all still counts (it sticks out of the silhouette). Without it, on a
    synthetic wave frame without clothes or noise, E at the true pose exceeded E at a pose 2 cm
    (mean joint error) off: the self-occluded vertices, dropped at cost 1, pulled the body."""
    visible_only: bool = True
    """Only body vertices whose posed normal faces the camera (n · v < 0, camera at the origin of
    the live frame) enter E_data; the others are out of the sum, neither paired nor dropped.
    Seen from one camera the live surface is the front of the body: counting the unseen back as
    dropped (cost 1 each) pulls the body into the surface to pair more of it — on a synthetic
    wave sequence the root moved 6 cm toward the camera in one frame and the mean joint error
    went from 1.3 to 5.4 cm. Off: every vertex counts (surfels all round the body)."""
    lm_lambda: float = 1e-3
    """Initial Levenberg–Marquardt damping, relative to diag(A)."""
    lm_down: float = 3.0
    """λ is divided by this when the full step lowers E (> 1)."""
    lm_up: float = 4.0
    """λ is multiplied by this when no step of the line search lowers E (> 1)."""
    line_search_steps: int = 3
    """Trial steps per iteration, α = 1, s, s², … (≥ 1)."""
    line_search_shrink: float = 0.5
    """The factor s between trial steps (0 < s < 1)."""

    def validate(self) -> "BodyRefineOptions":
        """Raise ValueError naming the option that is out of range; return self."""
        for name, lo in (("iterations", 0), ("line_search_steps", 1), ("k_nearest", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ValueError(f"BodyRefineOptions.{name} must be an integer >= {lo}, not {v!r}")
        if self.k_nearest > K_NEIGHBOURS:
            raise ValueError(f"BodyRefineOptions.k_nearest must be at most {K_NEIGHBOURS}, not {self.k_nearest}")
        for name in ("sigma", "pair_threshold", "lm_lambda", "occlusion_margin"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"BodyRefineOptions.{name} must be finite and > 0, not {v!r}")
        for name in ("gamma", "gamma_trans", "dropped_cost"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"BodyRefineOptions.{name} must be finite and >= 0, not {v!r}")
        for name in ("lm_down", "lm_up"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 1):
                raise ValueError(f"BodyRefineOptions.{name} must be finite and > 1, not {v!r}")
        s = self.line_search_shrink
        if not (isinstance(s, (int, float)) and 0 < s < 1):
            raise ValueError(f"BodyRefineOptions.line_search_shrink must be in (0, 1), not {s!r}")
        a = self.normal_agreement
        if not (isinstance(a, (int, float)) and -1 <= a <= 1):
            raise ValueError(f"BodyRefineOptions.normal_agreement must be in [-1, 1], not {a!r}")
        for name in ("solve_translation", "hold_locked_joints", "visible_only"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"BodyRefineOptions.{name} must be a bool, not {getattr(self, name)!r}")
        if isinstance(self.held_joints, str) or not all(isinstance(n, str) for n in self.held_joints):
            raise ValueError(f"BodyRefineOptions.held_joints must be a list of joint names, not {self.held_joints!r}")
        return self


@dataclasses.dataclass
class BodyRefineResult:
    """Result of ``BodyRefiner.refine``; float64 numpy.

    betas (B,), pose (3K,) axis-angle radians root first, trans (3,) metres: the refined body
    (also left in the body fields, posed). energy: E_shape at the result; energies
    (iterations + 1,): E at the start and after each iteration (non-increasing); accepted:
    iterations whose line search found a lower E; iterations: iterations run; pairs /
    pairs_initial: body vertices with a surfel pair at the result / at the start.
    """

    betas: np.ndarray
    pose: np.ndarray
    trans: np.ndarray
    energy: float
    energies: np.ndarray
    accepted: int
    iterations: int
    pairs: int
    pairs_initial: int


@data_oriented
class BodyRefiner:
    """Refines β, θ (and t) of a body against the live surfels (see the module docstring).

    Build after ``tifusion.init``; it owns the scratch of one body and one surfel container::

        refiner = BodyRefiner(model, surfels, BodyRefineOptions())
        res = refiner.refine(betas_prev, pose_prev, trans_prev, surfel_count=n)

    ``model_or_fields``: an ``SMPLModel`` or its ``BodyModelFields`` (then ``joint_names`` names
    the joints for ``hold_locked_joints`` / ``held_joints``; without names none is held); ``surfels``: a
    ``fields.surfels.Surfels`` whose live records (``live_pos_conf``, ``live_normal_radius``,
    ``on_body``, rows 0..count-1) are the live surface.
    """

    def __init__(self, model_or_fields, surfels, options: BodyRefineOptions | None = None, joint_names=None,
                 frame=None):
        body = getattr(model_or_fields, "fields", model_or_fields)
        if joint_names is None and hasattr(model_or_fields, "joint_names"):
            joint_names = list(model_or_fields.joint_names)
        for attr in ("vertices", "jac_pose", "num_joints"):
            if not hasattr(body, attr):
                raise TypeError(f"BodyRefiner: model_or_fields must be an SMPLModel or BodyModelFields, "
                                f"not {type(model_or_fields).__name__}")
        for attr in ("live_pos_conf", "live_normal_radius", "on_body", "count"):
            if not hasattr(surfels, attr):
                raise TypeError(f"BodyRefiner: surfels must be a Surfels container, not {type(surfels).__name__}")
        self.body = body
        self.surfels = surfels
        #: the preprocessed ``Frame`` whose filtered depth decides occlusion (``occlusion_margin``),
        #: or None (no occlusion test).
        self.frame = frame
        self._has_frame = frame is not None
        self.options = (options or BodyRefineOptions()).validate()
        self.K, self.B, self.N = int(body.num_joints), int(body.num_betas), int(body.num_vertices)
        self.U = 3 * self.K + self.B + 3
        self.max_iterations = int(self.options.iterations)
        U, N = self.U, self.N
        self.joint_names = None if joint_names is None else [str(n) for n in joint_names]
        if self.joint_names is not None and len(self.joint_names) != self.K:
            raise ValueError(f"joint_names: {len(self.joint_names)} names for a body of {self.K} joints")
        self._locked = np.zeros(self.K, bool)
        if self.joint_names is not None:
            from .body_prior import pose_prior_arrays

            parents = body.parents.to_numpy()
            self._locked = pose_prior_arrays(self.joint_names, np.zeros((self.K, 3)), parents)["locked"]
        cap = int(surfels.capacity)

        # ---- surfel grid and the body-vertex neighbours ---------------------------------------
        #: (capacity,) vec3 f32: live surfel positions staged for the grid, metres.
        self.surfel_pos = ti.Vector.field(3, ti.f32, shape=cap, layout=ti.Layout.SOA)
        self.knn = BodyKNN(point_capacity=cap, options=self._knn_options(), shared_grid=BODY_SOLVERS_GRID)
        #: (N,) per body vertex: its 4 nearest live surfels (indices, weights, distances m, flag).
        self.nn = KNNOutputs(N)

        # ---- per-vertex rows ----------------------------------------------------------------
        #: (N,) f32: D (metres, 0 without a pair), IRLS weight ω (1/m² · unitless), row energy c_v.
        self.res = ti.field(ti.f32, shape=N)
        self.wgt = ti.field(ti.f32, shape=N)
        self.row_e = ti.field(ti.f32, shape=N)
        #: (N,) vec3 f32: ∂D/∂v (unitless), 0 without a pair.
        self.grad = ti.Vector.field(3, ti.f32, shape=N, layout=ti.Layout.SOA)
        #: (N,) i32: 1 when the vertex has a pair.
        self.paired = ti.field(ti.i32, shape=N)
        #: (U, N) f32: Jacobian rows ∂D_v/∂x_u, unknown-major (lanes read adjacent rows).
        self.jac = ti.field(ti.f32, shape=(U, N))

        # ---- normal equations and the solve ---------------------------------------------------
        pa, pb = np.triu_indices(U)
        self.n_pairs = int(pa.size)
        #: (U(U+1)/2,) i32: the upper-triangle entries (a ≤ b) of A.
        self.pair_a = ti.field(ti.i32, shape=self.n_pairs)
        self.pair_b = ti.field(ti.i32, shape=self.n_pairs)
        self.pair_a.from_numpy(pa.astype(np.int32))
        self.pair_b.from_numpy(pb.astype(np.int32))
        #: (U(U+1)/2 · L,) / (U · L,) f64: per-lane partial sums of A and g.
        self.A_part = ti.field(ti.f64, shape=self.n_pairs * NE_LANES)
        self.g_part = ti.field(ti.f64, shape=U * NE_LANES)
        #: (U, U) f64 A = Σ ω JᵀJ + diag γ; (U,) f64 g = Σ ω J D + γ (x − x′); factor; step.
        self.A = ti.field(ti.f64, shape=(U, U))
        self.g = ti.field(ti.f64, shape=U)
        self.L = ti.field(ti.f64, shape=(U, U))
        self.delta = ti.field(ti.f64, shape=U)

        # ---- LM state ---------------------------------------------------------------------------
        #: (U,) f64: unknowns x = (θ rad, β, t m): current, trial, accepted trial, previous x′.
        self.x_cur = ti.field(ti.f64, shape=U)
        self.x_trial = ti.field(ti.f64, shape=U)
        self.x_acc = ti.field(ti.f64, shape=U)
        self.x_prev = ti.field(ti.f64, shape=U)
        #: (U,) f64 regulariser weights γ_u; (U,) i32 1 = free unknown.
        self.reg_w = ti.field(ti.f64, shape=U)
        self.active = ti.field(ti.i32, shape=U)
        #: 0-D: λ; E at x_cur / at the trial / at the accepted trial; pairs at x_cur / trial.
        self.lam = ti.field(ti.f64, shape=())
        self.e_cur = ti.field(ti.f64, shape=())
        self.e_trial = ti.field(ti.f64, shape=())
        self.e_acc = ti.field(ti.f64, shape=())
        self.pairs_cur = ti.field(ti.i32, shape=())
        self.pairs_trial = ti.field(ti.i32, shape=())
        self.pairs_acc = ti.field(ti.i32, shape=())
        self.pairs_initial = ti.field(ti.i32, shape=())
        #: 0-D i32: the solve succeeded; a trial of this iteration was taken (and which, −1 none);
        #: iterations with a taken step.
        self.solve_ok = ti.field(ti.i32, shape=())
        self.solve_flag = ti.field(ti.i32, shape=())
        #: the normal equations are solved by one thread block (CUDA) instead of one thread.
        self.block_solve = block_solve_available()
        self.taken = ti.field(ti.i32, shape=())
        self.accepted = ti.field(ti.i32, shape=())
        #: (iterations + 1,) f64: E at the start and after each iteration.
        self.e_hist = ti.field(ti.f64, shape=self.max_iterations + 1)
        self._lane_e = ti.field(ti.f64, shape=_E_LANES)
        self._lane_n = ti.field(ti.i32, shape=_E_LANES)
        #: (U + iterations + 6,) f64: x, E history, accepted, iterations, pairs, pairs_initial,
        #: E: the one read per call.
        self.packed = ti.field(ti.f64, shape=U + self.max_iterations + 6)
        #: 0-D vec4 f32: (σ m, normal agreement, dropped cost, k) read by the row kernel.
        self.params = ti.Vector.field(5, ti.f32, shape=())
        self._count = 0

    # =========================================================================== host side
    def _knn_options(self) -> KNNOptions:
        o = self.options
        return KNNOptions(on_body_threshold=float(o.pair_threshold), max_distance=float(o.pair_threshold))

    def _vector(self, name, value, n, pad=False):
        a = np.asarray(value, dtype=np.float64).reshape(-1)
        if a.shape[0] != n and not (pad and a.shape[0] < n):
            raise ValueError(f"{name}: expected {n} values, got {a.shape[0]}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: holds NaN or infinite values")
        if pad:
            out = np.zeros(n)
            out[: a.shape[0]] = a
            a = out
        return a

    def prepare(self, betas_prev, pose_prev, trans, surfel_count=None) -> None:
        """Load x′ = x₀ = (θ′, β′, t′), stage the surfels and build their grid (no read when
        ``surfel_count`` is given). β′ (≤ B,) padded with zeros, θ′ (3K,) radians, t′ (3,) m."""
        K, B = self.K, self.B
        x = np.concatenate([self._vector("pose_prev", pose_prev, 3 * K),
                            self._vector("betas_prev", betas_prev, B, pad=True),
                            self._vector("trans", trans, 3)])
        self._set_problem(x, surfel_count)

    def _set_problem(self, x, surfel_count):
        o = self.options.validate()
        K, B, U = self.K, self.B, self.U
        if surfel_count is None:
            surfel_count = int(self.surfels.count[None])
        n = int(surfel_count)
        if n <= 0:
            raise ValueError(f"surfels: no live surfels (count {n}); the body refinement needs the live surface")
        if n > self.surfels.capacity:
            raise ValueError(f"surfel_count: {n} exceeds the surfel capacity {self.surfels.capacity}")
        self._count = n
        if x is None:
            self._kernel_x_from_body(self.body)
            self._kernel_copy(self.x_cur, self.x_prev)
        else:
            self.x_prev.from_numpy(x)
            self.x_cur.from_numpy(x)
        reg = np.full(U, float(o.gamma))
        reg[3 * K + B:] = float(o.gamma_trans)
        act = self.active_mask()
        reg[act == 0] = 0.0
        self.reg_w.from_numpy(reg)
        self.active.from_numpy(act)
        self.params[None] = [float(o.sigma), float(o.normal_agreement), float(o.dropped_cost), float(o.k_nearest),
                             float(o.occlusion_margin)]
        self.knn.options = self._knn_options()
        self._kernel_stage_surfels(self.surfels, n)
        self.knn.build(self.surfel_pos, n)

    def held_joint_mask(self) -> np.ndarray:
        """(K,) bool: joints held at θ′ under the current options."""
        o = self.options
        held = self._locked.copy() if o.hold_locked_joints else np.zeros(self.K, bool)
        for name in o.held_joints:
            if self.joint_names is None or name not in self.joint_names:
                raise ValueError(f"BodyRefineOptions.held_joints: no joint named {name!r} in the body")
            held[self.joint_names.index(name)] = True
        return held

    def active_mask(self) -> np.ndarray:
        """(U,) i32: 1 for the unknowns the refine moves (held joints and a held translation: 0)."""
        K, B = self.K, self.B
        act = np.ones(self.U, np.int32)
        act[: 3 * K] = np.repeat(~self.held_joint_mask(), 3)
        if not self.options.solve_translation:
            act[3 * K + B:] = 0
        return act

    def refine(self, betas_prev, pose_prev, trans, surfel_count=None, iterations=None) -> BodyRefineResult:
        """Refine from the previous (β′ (≤ B,), θ′ (3K,) radians, t′ (3,) metres).

        ``surfel_count``: live surfels (rows 0..n-1); None reads ``surfels.count`` (one more host
        read). ``iterations``: None = ``options.iterations`` (at most the value at construction).
        The refined parameters are also left in the body fields, posed (vertices, normals, joints).
        One host read at the end. Raises ValueError on NaN or mis-sized parameters (naming them),
        or when there are no live surfels.
        """
        self.prepare(betas_prev, pose_prev, trans, surfel_count)
        its = self._iterations(iterations)
        self.run(its)
        return self.result(its)

    def refine_from_fields(self, surfel_count=None, iterations=None, read: bool = True):
        """Device-state variant: x′ = x₀ from the body's own β, θ, t fields; the result is
        written back into them (posed).

        With ``read=False`` and ``surfel_count`` given no host read happens at all: the caller
        reads the body fields (or calls ``result``) when it needs them; returns None then.
        """
        self._set_problem(None, surfel_count)
        its = self._iterations(iterations)
        self.run(its)
        return self.result(its) if read else None

    def _iterations(self, iterations):
        its = self.options.iterations if iterations is None else iterations
        if isinstance(its, bool) or int(its) != its or not 0 <= its <= self.max_iterations:
            raise ValueError(f"iterations: must be an integer in [0, {self.max_iterations}] (the value "
                             f"at construction), not {its!r}")
        return int(its)

    def run(self, iterations: int) -> None:
        """The LM loop from x_cur (after ``prepare``): launches only, no host read."""
        o = self.options
        self._kernel_reset(float(o.lm_lambda))
        for it in range(iterations):
            self._eval(self.x_cur, True, 0)
            self._kernel_partials()
            self._kernel_reduce()
            if self.block_solve and not block_solve_works(self.U):
                self.block_solve = False
            if self.block_solve:
                self._kernel_solve_block(it)
            else:
                self._kernel_solve(it)
            for s in range(int(o.line_search_steps)):
                self._kernel_trial(float(o.line_search_shrink) ** s)
                self._eval(self.x_trial, False, 1)
                self._kernel_line_accept(s)
            self._kernel_finish(it, float(o.lm_down), float(o.lm_up))
        # the result posed in the body fields, with its own E and pairs
        self._eval(self.x_cur, False, 0)
        self._kernel_close(iterations)

    def result(self, iterations: int) -> BodyRefineResult:
        """Pack and read the state once."""
        self._kernel_pack(iterations)
        p = self.packed.to_numpy()
        K, B, U, M = self.K, self.B, self.U, self.max_iterations
        x = p[:U]
        tail = p[U + M + 1:]
        return BodyRefineResult(betas=x[3 * K: 3 * K + B].copy(), pose=x[: 3 * K].copy(), trans=x[3 * K + B:].copy(),
                                energy=float(tail[4]), energies=p[U: U + iterations + 1].copy(),
                                accepted=int(tail[0]), iterations=int(tail[1]), pairs=int(tail[2]),
                                pairs_initial=int(tail[3]))

    def _eval(self, x_field, with_jac: bool, target: int) -> None:
        pose_from_vector(self.body, x_field, jacobian=with_jac)     # one launch
        self.knn.query(self.body.vertices, self.N, *self.nn.fields())
        self._kernel_rows(self.body, self.surfels, int(with_jac), target)

    # ---- inspection (tests, tools) ---------------------------------------------------------
    def linearize(self, betas, pose, trans, betas_prev=None, pose_prev=None, trans_prev=None,
                  surfel_count=None) -> dict:
        """Rows and normal equations at x = (β, θ, t) with x′ = the ``*_prev`` (default x).

        Returns float numpy: res (N,) m, wgt (N,), row_e (N,), grad (N, 3), paired (N,),
        jac (N, U), nn_idx (N, 4), nn_dist (N, 4) m, A (U, U), g (U,), energy, pairs. Many reads.
        """
        K, B = self.K, self.B
        x = np.concatenate([self._vector("pose", pose, 3 * K), self._vector("betas", betas, B, pad=True),
                            self._vector("trans", trans, 3)])
        xp = np.concatenate([self._vector("pose_prev", pose if pose_prev is None else pose_prev, 3 * K),
                             self._vector("betas_prev", betas if betas_prev is None else betas_prev, B, pad=True),
                             self._vector("trans_prev", trans if trans_prev is None else trans_prev, 3)])
        self._set_problem(xp, surfel_count)
        self.x_cur.from_numpy(x)
        self._eval(self.x_cur, True, 0)
        self._kernel_partials()
        self._kernel_reduce()
        nn = self.nn.to_numpy()
        return {"res": self.res.to_numpy(), "wgt": self.wgt.to_numpy(), "row_e": self.row_e.to_numpy(),
                "grad": self.grad.to_numpy(), "paired": self.paired.to_numpy(), "jac": self.jac.to_numpy().T,
                "nn_idx": nn["idx"], "nn_dist": nn["dist"], "A": self.A.to_numpy(), "g": self.g.to_numpy(),
                "energy": float(self.e_cur[None]), "pairs": int(self.pairs_cur[None])}

    # =========================================================================== kernels
    @ti.kernel
    def _kernel_stage_surfels(self, surfels: ti.template(), n: ti.i32):
        for i in range(self.surfel_pos.shape[0]):
            if i < n:
                p = surfels.live_pos_conf[i]
                self.surfel_pos[i] = ti.Vector([p[0], p[1], p[2]])

    @ti.kernel
    def _kernel_x_from_body(self, body: ti.template()):
        K = ti.static(self.K)
        B = ti.static(self.B)
        for j in range(K):
            for c in ti.static(range(3)):
                self.x_cur[3 * j + c] = ti.cast(body.pose[j][c], ti.f64)
        for b in range(B):
            self.x_cur[3 * K + b] = ti.cast(body.betas[b], ti.f64)
        for c in range(3):
            self.x_cur[3 * K + B + c] = ti.cast(body.trans[None][c], ti.f64)

    @ti.kernel
    def _kernel_copy(self, src: ti.template(), dst: ti.template()):
        for i in src:
            dst[i] = src[i]

    @ti.kernel
    def _kernel_rows(self, body: ti.template(), surfels: ti.template(), with_jac: ti.i32, target: ti.i32):
        """D, ω, c_v and (with_jac) the Jacobian rows of every body vertex; E into e_cur / e_trial."""
        K = ti.static(self.K)
        B = ti.static(self.B)
        U = ti.static(self.U)
        N = ti.static(self.N)
        prm = self.params[None]
        sigma = prm[0]
        s2 = sigma * sigma
        agree = prm[1]
        dropped = prm[2]
        k_use = ti.cast(prm[3], ti.i32)
        for i in range(N):
            v = body.vertices[i]
            idx = self.nn.indices[i]
            res = 0.0
            w = 0.0
            e = dropped
            g = ti.Vector([0.0, 0.0, 0.0])
            ok = 0
            i0 = idx[0]
            if i0 >= 0:
                if surfels.on_body[i0] != 0:
                    ok = 1
            hidden = 0
            if ti.static(self.options.visible_only):
                if body.normals[i].dot(v) >= 0.0:     # faces away from the camera: not in E
                    ok = 0
                    hidden = 1
                if ti.static(self._has_frame):
                    F = self.frame
                    if hidden == 0 and v[2] > 1e-3:   # occluded: a nearer surface over its pixel
                        kk = F.intrinsics[None]
                        jj = ti.cast(ti.floor(kk[0] * v[0] / v[2] + kk[2] + 0.5), ti.i32)
                        ii = ti.cast(ti.floor(kk[1] * v[1] / v[2] + kk[3] + 0.5), ti.i32)
                        if ii >= 0 and ii < F.height and jj >= 0 and jj < F.width:
                            z = F.depth[ii, jj]
                            if z > 0.0 and z < v[2] - prm[4]:
                                ok = 0
                                hidden = 1
            if ok == 1:
                # inverse-distance weights of the on-body surfels among the k nearest
                wt = ti.Vector([0.0] * K_NEIGHBOURS)
                s_w = 0.0
                for j in ti.static(range(K_NEIGHBOURS)):
                    sj = idx[j]
                    if j < k_use and sj >= 0:
                        if surfels.on_body[sj] != 0:
                            p = surfels.live_pos_conf[sj]
                            d = v - ti.Vector([p[0], p[1], p[2]])
                            wt[j] = 1.0 / (d.dot(d) + INTERP_EPS_M2)
                            s_w += wt[j]
                pbar = ti.Vector([0.0, 0.0, 0.0])
                m = ti.Vector([0.0, 0.0, 0.0])
                for j in ti.static(range(K_NEIGHBOURS)):
                    if wt[j] > 0.0:
                        sj = idx[j]
                        p = surfels.live_pos_conf[sj]
                        q = surfels.live_normal_radius[sj]
                        pbar += (wt[j] / s_w) * ti.Vector([p[0], p[1], p[2]])
                        m += (wt[j] / s_w) * ti.Vector([q[0], q[1], q[2]])
                m_len = m.norm()
                if m_len < MIN_NORMAL_LENGTH:
                    ok = 0
                else:
                    nbar = m / m_len
                    if nbar.dot(body.normals[i]) < agree:
                        ok = 0
                    else:
                        r = v - pbar
                        res = nbar.dot(r)
                        dd = res * res + s2
                        e = res * res / dd
                        w = s2 / (dd * dd)
                        # exact ∂D/∂v with the neighbour set held (module docstring)
                        u = (r - nbar * res) / m_len
                        dsum = ti.Vector([0.0, 0.0, 0.0])
                        for j in ti.static(range(K_NEIGHBOURS)):
                            if wt[j] > 0.0:
                                p = surfels.live_pos_conf[idx[j]]
                                dsum += -2.0 * wt[j] * wt[j] * (v - ti.Vector([p[0], p[1], p[2]]))
                        g = nbar
                        for j in ti.static(range(K_NEIGHBOURS)):
                            if wt[j] > 0.0:
                                sj = idx[j]
                                p = surfels.live_pos_conf[sj]
                                q = surfels.live_normal_radius[sj]
                                pj = ti.Vector([p[0], p[1], p[2]])
                                dwt = -2.0 * wt[j] * wt[j] * (v - pj)
                                dw = (dwt - (wt[j] / s_w) * dsum) / s_w
                                coef = u.dot(ti.Vector([q[0], q[1], q[2]])) - nbar.dot(pj - pbar)
                                g += coef * dw
            if ok == 0:
                res = 0.0
                w = 0.0
                e = dropped * ti.cast(1 - hidden, ti.f32)
                g = ti.Vector([0.0, 0.0, 0.0])
            self.res[i] = res
            self.wgt[i] = w
            self.row_e[i] = e
            self.grad[i] = g
            self.paired[i] = ok
            if with_jac != 0:
                for q in range(U):
                    val = 0.0
                    if ok == 1:
                        if q < 3 * K:
                            val = g.dot(body.jac_pose[q, i])
                        elif q < 3 * K + B:
                            val = g.dot(body.jac_betas[q - 3 * K, i])
                        else:
                            val = g[q - 3 * K - B]
                    self.jac[q, i] = val
        for lane in range(_E_LANES):
            acc = ti.cast(0.0, ti.f64)
            cnt = 0
            for s in range((N - lane + _E_LANES - 1) // _E_LANES):
                r = lane + s * _E_LANES
                acc += ti.cast(self.row_e[r], ti.f64)
                cnt += self.paired[r]
            self._lane_e[lane] = acc
            self._lane_n[lane] = cnt
        for _ in range(1):
            acc = ti.cast(0.0, ti.f64)
            cnt = 0
            for lane in range(_E_LANES):
                acc += self._lane_e[lane]
                cnt += self._lane_n[lane]
            for u in range(U):
                x = self.x_cur[u]
                if target != 0:
                    x = self.x_trial[u]
                dx = x - self.x_prev[u]
                acc += self.reg_w[u] * dx * dx
            if target == 0:
                self.e_cur[None] = acc
                self.pairs_cur[None] = cnt
            else:
                self.e_trial[None] = acc
                self.pairs_trial[None] = cnt

    @ti.kernel
    def _kernel_partials(self):
        """Per-lane partial sums of Σ ω J_a J_b (upper triangle) and Σ ω J_a D, float64."""
        N = ti.static(self.N)
        ti_lane_partial_sums(self.n_pairs, self.U, NE_LANES, self.pair_a, self.pair_b, self.active, self.wgt,
                             self.jac, self.res, self.A_part, self.g_part, N, 0, N, None, N)

    @ti.kernel
    def _kernel_reduce(self):
        """A = Σ lanes + diag γ, g = Σ lanes + γ (x − x′) (inactive unknowns: 0)."""
        L = ti.static(NE_LANES)
        for p in range(self.n_pairs):
            a = self.pair_a[p]
            b = self.pair_b[p]
            acc = ti.cast(0.0, ti.f64)
            for lane in range(L):
                acc += self.A_part[p * L + lane]
            if a == b and self.active[a] != 0:
                acc += self.reg_w[a]
            self.A[a, b] = acc
            self.A[b, a] = acc
        for a in range(self.U):
            acc = ti.cast(0.0, ti.f64)
            for lane in range(L):
                acc += self.g_part[a * L + lane]
            if self.active[a] != 0:
                acc += self.reg_w[a] * (self.x_cur[a] - self.x_prev[a])
            self.g[a] = acc

    @ti.kernel
    def _kernel_solve(self, it: ti.i32):
        """(A + λ (diag A + ε)) δ = −g by a dense float64 Cholesky in one thread (the CPU's, and
        the GPU's fallback)."""
        U = ti.static(self.U)
        for _ in range(1):
            if it == 0:
                self.e_hist[0] = self.e_cur[None]
                self.pairs_initial[None] = self.pairs_cur[None]
            lam = self.lam[None]
            ok = ti_masked_cholesky_solve(self.A, self.g, self.active, self.L, self.delta, U, lam,
                                          _DIAG_FLOOR, 0.0)
            self.solve_ok[None] = ok
            self.taken[None] = -1

    @ti.kernel
    def _kernel_solve_block(self, it: ti.i32):
        """The same solve by one CUDA thread block (``solvers.dense_cholesky``)."""
        U = ti.static(self.U)
        ti.loop_config(block_dim=SOLVE_BLOCK)
        for t in range(SOLVE_BLOCK):
            lam = self.lam[None]
            ok = ti_block_masked_cholesky_solve(t, SOLVE_BLOCK, self.A, self.g, self.active, self.L,
                                                self.delta, U, lam, _DIAG_FLOOR, 0.0, self.solve_flag)
            if t == 0:
                if it == 0:
                    self.e_hist[0] = self.e_cur[None]
                    self.pairs_initial[None] = self.pairs_cur[None]
                self.solve_ok[None] = ok
                self.taken[None] = -1

    @ti.kernel
    def _kernel_trial(self, alpha: ti.f64):
        """x_trial = x_cur + α δ while no step of this iteration is taken (else the taken one)."""
        for i in range(self.U):
            if self.taken[None] < 0:
                self.x_trial[i] = self.x_cur[i] + alpha * self.delta[i]
            else:
                self.x_trial[i] = self.x_acc[i]

    @ti.kernel
    def _kernel_line_accept(self, s: ti.i32):
        for _ in range(1):
            if self.taken[None] < 0 and self.solve_ok[None] == 1 and self.e_trial[None] < self.e_cur[None]:
                self.taken[None] = s
                self.e_acc[None] = self.e_trial[None]
                self.pairs_acc[None] = self.pairs_trial[None]
                for i in range(self.U):
                    self.x_acc[i] = self.x_trial[i]

    @ti.kernel
    def _kernel_finish(self, it: ti.i32, down: ti.f64, up: ti.f64):
        for _ in range(1):
            s = self.taken[None]
            if s >= 0:
                for i in range(self.U):
                    self.x_cur[i] = self.x_acc[i]
                self.e_cur[None] = self.e_acc[None]
                self.pairs_cur[None] = self.pairs_acc[None]
                self.accepted[None] += 1
                if s == 0:
                    self.lam[None] = ti.max(self.lam[None] / down, 1e-12)
            else:
                self.lam[None] = ti.min(self.lam[None] * up, 1e12)
            self.e_hist[it + 1] = self.e_cur[None]

    @ti.kernel
    def _kernel_reset(self, lam: ti.f64):
        self.lam[None] = lam
        self.accepted[None] = 0
        self.taken[None] = -1

    @ti.kernel
    def _kernel_close(self, iterations: ti.i32):
        if iterations == 0:
            self.e_hist[0] = self.e_cur[None]
            self.pairs_initial[None] = self.pairs_cur[None]

    @ti.kernel
    def _kernel_pack(self, iterations: ti.i32):
        U = ti.static(self.U)
        M = ti.static(self.max_iterations)
        for i in range(U):
            self.packed[i] = self.x_cur[i]
        for i in range(M + 1):
            self.packed[U + i] = self.e_hist[i]
        for _ in range(1):
            self.packed[U + M + 1] = ti.cast(self.accepted[None], ti.f64)
            self.packed[U + M + 2] = ti.cast(iterations, ti.f64)
            self.packed[U + M + 3] = ti.cast(self.pairs_cur[None], ti.f64)
            self.packed[U + M + 4] = ti.cast(self.pairs_initial[None], ti.f64)
            self.packed[U + M + 5] = self.e_cur[None]
