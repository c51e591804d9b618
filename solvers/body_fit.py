"""First-frame body fit: β, θ and the root translation from one depth frame, from any pose.

ALGORITHM.md §2 and issue 5 ("First frame (and every reinitialisation)"). The thesis took the
first pose from a network on the RGB image; here it comes from the depth itself:

1. Person points. With a mask, the frame's foreground (``solvers.preprocess`` already keeps
   mask ∩ valid depth ∩ range); without one, ``solvers.person_segmentation`` (floor and wall
   planes out, the nearest region in). Points are taken on a stride-``data_stride_px`` grid of
   the person pixels and compacted in row order (a per-row count, a serial prefix over rows and
   a per-row write: deterministic, no atomics).
2. Hypotheses: every starting pose of ``poses`` (``POSES``: arms down / A-pose / T-pose / up /
   reaching forward / folded across the chest, and a squat) × every heading of ``headings_deg``
   (a turn about the vertical: facing the camera, ±90°, 180°). A pose aims its named bones at
   directions of the body's frame, parents first; the upper arm (thigh) is twisted about itself
   so the elbow (knee) reaches its target by a flex alone, inside the joint-limit box. Each
   starts with β = 0, its pelvis 8 cm behind the person points' centroid, upright in the camera
   frame.
3. Per hypothesis, a rigid stage (``rigid_iterations``: only the root rotation and translation
   are free, i.e. a 6-DoF ICP of the body to the points, re-associating every iteration; its
   Jacobian columns ω_c × (x − P_root) are formed in the row kernel, so the stage skips the LBS
   Jacobian pass), then Levenberg–Marquardt over (θ, β, translation) for ``coarse_iterations``.
   The ``keep_best`` hypotheses with the lowest objective go on for ``fine_iterations``; the
   lowest objective at the end is the result. The robust scale σ falls geometrically from
   ``sigma_start`` to ``sigma_mid`` over the coarse stage and to ``sigma_end`` over the fine one
   (wide basins first, precise fits last); every hypothesis runs the same schedule, so their
   objectives are compared at the same σ. Keypoints weigh ``w_keypoints`` in the rigid and
   coarse stages (they pick the heading and the limbs' sides among the hypotheses) and
   ``w_keypoints_fine`` in the fine one (the depth sets the final pose; the keypoints' pixel
   noise is ~1 cm at the person).

Objective, E(x) = Σ_rows c_r ρ(r_r) with x = (θ (3K), β (B), t (3)), U = 3K + B + 3 unknowns:

* data → body, one row per person point p (P rows): the nearest posed body vertex v (exact, the
  ``BodyKNN`` hash grid) and its normal n, r = nᵀ(p − v), Geman–McClure ρ(r) = σ² r²/(r² + σ²),
  c = ``w_data_to_body`` / P.
* body → data, one row per body sample vertex (a ~``body_sample_spacing`` voxel subsample of the
  template, V rows): a vertex facing the camera (nᵀv < 0) is projected into the depth map; when
  the pixel is a person pixel with a normal m and vertex q, r = mᵀ(v − q), unless v lies more
  than ``occlusion_margin`` deeper than q (occluded: the row costs nothing); otherwise the row
  costs the saturated c σ² (a visible vertex with no data under it is as bad as an outlier, so
  leaving the data is never free). c = ``w_body_to_data`` / V.
* keypoints (2 rows per BODY_25 point with confidence ≥ ``keypoint_min_confidence``): the mapped
  joint or vertex X (``body25_mapping``: the table of ``tifusion.body.keypoints``) projected,
  r = s (π(X) − k) with s = z̄ / f (z̄ the points' mean depth), i.e. the image-plane error in
  metres at the person's distance; ρ is Geman–McClure with scale s · ``keypoint_sigma_px`` (a
  robust kernel in pixels); c = w · confidence / 25, w the stage's keypoint weight. A third,
  one-sided row per seen point keeps its joint from hiding behind the surface seen around its
  pixel: r = max(0, z(X) − z_max), z_max the median person depth in a small window plus the
  joint's ``KEYPOINT_DEPTH_BEHIND`` plus ``keypoint_depth_margin``, plain square,
  c = ``w_keypoint_depth`` · confidence.
* pose prior (``solvers.body_prior``): per limited joint three rows, the excess of its limit-frame
  coordinates over the table's range (0 inside), c = ``w_joint_limit``; per non-root joint three
  rows θ_j − θ̄_j (the small-rotation penalty towards the relaxed standing pose θ̄ of
  ``RELAXED_POSE``: a limb the camera cannot see settles hanging, not at the rest A-pose),
  c = ``w_small_rotation``; plain squares.
* shape prior: B rows β_b, c = ``w_shape``.

Normals and associations are held fixed within a step (the usual point-to-plane linearisation);
the Jacobians of v and X come from the LBS pass's analytic Jacobians (``solvers.lbs``). IRLS:
the rows carry weights c ω(r), ω = (σ²/(r² + σ²))² (ψ'(r)/2r of Geman–McClure).

Device side, per LM iteration (no host read): set the parameters, LBS forward + Jacobian, each
point's nearest body vertex (on a GPU an exhaustive scan, ``solvers.knn.NearestPoint``; on the CPU
``BodyKNN``'s grid build + query — the same vertices), one row kernel (residuals, weights, dense
Jacobian rows (U, R) f32 and the energy, summed per lane then over lanes), the normal equations
(one thread per upper-triangle entry of JᵀWJ and per entry of JᵀWr, each summing the live rows —
the frame's points, then every row after the point block — in float64: per-thread sums, no
atomics), the damped solve (A + λ diag(A)) δ = −g by a dense float64 Cholesky (U = 106 for the
built-in body: one CUDA thread block on a GPU, one thread on the CPU; ``solvers.dense_cholesky``),
then the trial point's energy (forward + nearest vertices + rows without Jacobian), and one serial
accept/reject task (λ ÷ 3 on success, × 4 on failure). The host reads the state once per hypothesis stage.
"""

import dataclasses
import math
import os

import numpy as np
import taichi as ti
from tifusion.fields.oriented import data_oriented
from scipy.spatial.transform import Rotation

from tifusion.fields.frame import PIXEL_SURFEL

from .body_prior import pose_prior_arrays
from .dense_cholesky import (SOLVE_BLOCK, block_solve_available, block_solve_works, ti_block_masked_cholesky_solve,
                             ti_lane_partial_sums, ti_masked_cholesky_solve, ti_tiled_normal_equations,
                             tiled_normal_equations_works, tiled_partials)
from .geometry import ti_so3_left_jacobian
from .knn import BODY_SOLVERS_GRID, BodyKNN, KNNOutputs, KNNOptions, NearestPoint
from .lbs import pose_from_vector, ti_pose_from_vector
from .person_segmentation import PersonSegmenter, SegmentationOptions

#: Starting poses of the hypotheses, in the body's frame (+x the body's left, +y up, +z its
#: front), given for the left side (the right one mirrors x): "arms" the world directions of the
#: upper arm (shoulder → elbow) and the forearm (elbow → wrist); "legs" those of the thigh (hip →
#: knee) and the shin (knee → ankle), the foot then kept level, None standing; "lean" degrees
#: of forward trunk bend, shared over the spine joints. Every bone not named keeps its rest
#: orientation relative to its parent. The set spans the poses a wide LM basin cannot cross
#: between: arms at the sides, out, overhead, reaching forward, folded across the chest, and
#: a squat (hips and knees bent, trunk forward, arms forward for balance).
POSES = {
    "down": {"arms": ((0.17, -0.98, 0.0), (0.17, -0.95, 0.26))},
    "a": {"arms": ((0.71, -0.71, 0.0), (0.68, -0.68, 0.26))},
    "t": {"arms": ((1.0, 0.0, 0.0), (0.97, 0.0, 0.26))},
    "up": {"arms": ((0.34, 0.94, 0.0), (0.33, 0.91, 0.26))},
    "forward": {"arms": ((0.15, -0.1, 0.98), (0.1, -0.05, 1.0))},
    "crossed": {"arms": ((-0.05, -0.55, 0.83), (-0.95, 0.1, 0.3))},
    "squat": {"arms": ((0.15, -0.1, 0.98), (0.1, -0.05, 1.0)),
              "legs": ((0.1, -0.2, 0.97), (0.0, -0.9, -0.42)), "lean": 30.0},
}
#: The relaxed standing pose the small-rotation prior pulls towards (a hidden limb settles there).
RELAXED_POSE = "down"

#: row lanes of the normal equations' partial sums.
#: threads per normal-matrix entry on a GPU (``ti_lane_partial_sums``): 128 took 91 µs an
#: evaluation at the fit's size (U = 106, 37 held, 5600 rows) against 164 µs at 32 (H200,
#: 2026-12-23, ``benchmarks/micro_normal_equations.py``).
NE_LANES = 128
#: rows per tile and threads per block of ``ti_tiled_normal_equations`` (the GPU's default way to
#: form the normal equations: each Jacobian value read once per tile, not once per entry).
NE_CHUNK = 32
NE_BLOCK = 256
_LANES = 256
#: The person points' candidate strides: ``data_stride_px`` plus these (one pass counts the
#: points of every candidate; the smallest whose points fit ``max_points`` is used).
STRIDE_STEPS = (0, 1, 2, 3, 4, 5, 6, 7, 9, 11, 15, 19, 23, 31, 47, 63)
_MIN_Z = 0.05          # metres: body points nearer the camera plane are not projected
#: ``track_relax``: a joint whose seen fraction (``BodyFitter.joint_seen``) reaches this is not
#: relaxed at all (about half of a segment's camera-facing side: a segment's samples face the
#: camera at most about half of them).
TRACK_SEEN_FULL = 0.25
#: ``joint_seen``: a body sample counts as seen when the surface at its pixel lies within this
#: of it along the pixel's normal, metres.
TRACK_SEEN_GATE_M = 0.03


@dataclasses.dataclass
class BodyFitOptions:
    """Options of the first-frame body fit. Lengths in metres, angles in degrees (hypotheses)."""

    poses: tuple = ("down", "a", "t", "up", "forward", "crossed", "squat")
    """Starting poses of the hypotheses (keys of ``POSES``)."""
    headings_deg: tuple = (0.0, 90.0, -90.0, 180.0)
    """Turns of the hypotheses about the vertical, degrees (0: facing the camera)."""
    rigid_iterations: int = 5
    """Iterations of the rigid (root rotation + translation) stage per hypothesis."""
    coarse_iterations: int = 10
    """LM iterations over all unknowns for every hypothesis."""
    fine_iterations: int = 25
    """LM iterations for the ``keep_best`` best hypotheses."""
    keep_best: int = 3
    """Hypotheses that go on to the fine stage."""
    sigma_start: float = 0.10
    """Geman–McClure scale at the first iteration, metres."""
    sigma_mid: float = 0.04
    """Scale at the end of the coarse stage, metres."""
    sigma_end: float = 0.015
    """Scale at the end of the fine stage, metres."""
    w_data_to_body: float = 1.0
    """Weight of the data → body term (a mean over the points), unitless."""
    w_body_to_data: float = 1.0
    """Weight of the body → data term (a mean over the body samples), unitless."""
    w_keypoints: float = 2.0
    """Weight of the keypoint term in the rigid and coarse stages (a mean over the 25 points
    times confidence), unitless: there the keypoints pick the heading and the limbs' sides."""
    w_keypoints_fine: float = 0.2
    """Weight of the keypoint term in the fine stage, unitless: there the depth leads."""
    keypoint_sigma_px: float = 6.0
    """Geman–McClure scale of the keypoint rows, pixels."""
    keypoint_min_confidence: float = 0.05
    """Keypoints below this confidence are not used."""
    keypoint_hypothesis: bool = True
    """With keypoints, one more hypothesis (run first): the body aimed at the keypoints lifted
    into 3-D by the depth under them (``BodyFitter.keypoint_hypothesis``)."""
    w_joint_limit: float = 1e-2
    """Weight of the joint-limit rows, m² per rad² of excess."""
    w_small_rotation: float = 2e-6
    """Weight of the small-rotation rows, m² per rad²."""
    w_shape: float = 2e-6
    """Weight of the shape prior rows, m² per unit β²."""
    lm_lambda: float = 1e-2
    """Initial Levenberg–Marquardt damping (relative to diag(JᵀWJ))."""
    data_stride_px: int = 1
    """Person pixels are sampled every this many pixels per axis."""
    max_points: int = 4000
    """Person points used at most: the smallest stride (``data_stride_px`` + ``STRIDE_STEPS``)
    whose points fit is used (at the largest, rows past the cap are left out)."""
    body_sample_spacing: float = 0.03
    """Voxel size of the body → data vertex subsample, metres."""
    min_points: int = 50
    """Fewer person points than this is an error (no person in the frame)."""
    occlusion_margin: float = 0.05
    """Metres: a body sample deeper than the surface seen at its pixel by more than this is
    occluded (by another body part, the held object) and its body → data row costs nothing, so
    a hidden limb is not drawn onto the surface in front of it; 0 turns the test off (every
    camera-facing sample over a person pixel is matched)."""
    pelvis_behind: float = 0.08
    """Hypotheses put the pelvis this far behind the points' centroid along the ray, metres."""
    track_iterations: int = 5
    """LM iterations of ``track`` (a frame warm-started from the previous frame's body). 5, not
    the earlier 8: the same joint errors on the four 150-frame evaluations (BENCHMARKS.md,
    2026-12-24) for 3/8 less of the body's device time."""
    track_sigma_start: float = 0.03
    """Geman–McClure scale of ``track``'s first iteration, metres; it falls geometrically to
    ``sigma_end`` over the iterations (a limb that moved a few centimetres is still pulled in)."""
    w_track_temporal: float = 3e-4
    """Weight of ``track``'s temporal rows θ_j − θ_j(previous frame) per non-root joint, m² per
    rad² (they take the place of the small-rotation rows): a limb the camera stops seeing stays
    where it was instead of following stray points."""
    track_prediction: float = 0.7
    """Unitless, in [0, 1.5]. ``track`` with the frame before the last: the warm start (and the
    temporal rows' target) is the last body moved on by this fraction of its last frame-to-frame
    motion (per joint, R = (R₁ R₀ᵀ)^a R₁; translation t₁ + a (t₁ − t₀)); 0 starts at the last body."""
    track_relax: float = 0.0
    """Unitless, in [0, 1]. ``track``'s temporal rows pull a joint the camera does not see
    towards the relaxed pose (``RELAXED_POSE``): its target is the prediction turned a_j of the
    way there (per joint R = (R_relaxed R_predᵀ)^a_j R_pred), a_j = a · max(0, 1 − s_j /
    ``TRACK_SEEN_FULL``) with s_j the joint's seen fraction at the last frame's result
    (``joint_seen``: the skinning weight of its body samples that face the camera over a person
    pixel within ``TRACK_SEEN_GATE_M`` of the surface there, over that of all its samples). A
    hidden foot or a hand behind the torso relaxes back over ~1/a frames instead of keeping
    whatever it drifted to; a seen joint keeps the prediction. 0: off (the default). Measured
    2026-12-24 at 640×480 over 150 frames (BENCHMARKS.md): a = 0.05 leaves the wave as it was,
    but the turn's hidden feet keep their yaw (their heels are seen) and the squat's forward arms
    and the CMU walk's limbs get worse (walk 17.8 cm mean of per-frame maxima)."""
    track_hidden_temporal: float = 1.0
    """Unitless, >= 1: ``track``'s temporal row weight of a joint the camera does not see is
    ``w_track_temporal`` × (1 + (this − 1) · h_j), h_j = max(0, 1 − s_j / s_full) with s_j its
    seen fraction at the last frame's result (as ``track_relax``) and s_full
    ``track_hidden_seen_full``: a hidden limb is held where it was, a seen one stays as free as
    before. 1: off."""
    track_hidden_seen_full: float = TRACK_SEEN_FULL
    """Unitless, in (0, 1]: the seen fraction from which ``track_hidden_temporal`` no longer
    applies (it applies fully at 0)."""
    w_keypoint_depth: float = 1e-3
    """Weight of the one-sided keypoint depth rows, m⁻² (0: off): per seen BODY_25 point
    (confidence ≥ ``keypoint_min_confidence``), energy w·conf·max(0, z − z_max)² with z the
    mapped joint's depth and z_max the median depth of the person pixels around the keypoint plus
    ``KEYPOINT_DEPTH_BEHIND`` plus ``keypoint_depth_margin``: a joint the detector reports is
    taken not to lie far behind the surface over it (a hand put behind the torso on its
    keypoint's ray while the camera sees it in front). Measured 2026-12-24 (640×480, 150 frames,
    "track", this 2-core CPU; BENCHMARKS.md), 1e-3 with a 0.15 m margin against off: the CMU walk
    12.99 → 11.41 cm mean of per-frame maxima (8.35 → 7.01 cm and 45 → 25 frames over 10 cm on
    the core joints; 67 → 72 frames over 10 cm on all joints, at finger ends), the turn 4.58 →
    4.50 cm, the wave and the squat unchanged to the digit. With the earlier 0.04 m margin the
    rows also pulled the side-on turn's far hand — which detectors report though it is behind
    the torso — onto the front (turn 4.2 → 5.8 cm)."""
    keypoint_depth_margin: float = 0.15
    """Metres a reported joint may lie behind the surface seen over its keypoint beyond its
    ``KEYPOINT_DEPTH_BEHIND`` before its depth row acts: about a trunk's thickness, since a
    detector reports a hand or an elbow hidden just behind the torso (the synthetic detector: up
    to 12 cm behind the surface at its pixel)."""
    track_shape: bool = False
    """``track`` moves β too; off: β is held within a frame (it is refined after fusion)."""

    def validate(self) -> "BodyFitOptions":
        if not self.poses or any(a not in POSES for a in self.poses):
            raise ValueError(f"BodyFitOptions.poses must be a non-empty list of {sorted(POSES)}, "
                             f"not {self.poses!r}")
        if not self.headings_deg or not all(math.isfinite(float(h)) for h in self.headings_deg):
            raise ValueError(f"BodyFitOptions.headings_deg must be finite degrees, not {self.headings_deg!r}")
        for name, lo in (("rigid_iterations", 0), ("coarse_iterations", 0), ("fine_iterations", 0),
                         ("track_iterations", 1),
                         ("keep_best", 1), ("data_stride_px", 1), ("max_points", 1), ("min_points", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < lo:
                raise ValueError(f"BodyFitOptions.{name} must be an integer >= {lo}, not {v!r}")
        for name in ("sigma_start", "sigma_mid", "sigma_end", "keypoint_sigma_px", "lm_lambda",
                     "body_sample_spacing", "track_sigma_start"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"BodyFitOptions.{name} must be finite and > 0, not {v!r}")
        if not (math.isfinite(self.track_prediction) and 0.0 <= self.track_prediction <= 1.5):
            raise ValueError(f"BodyFitOptions.track_prediction must be in [0, 1.5], not {self.track_prediction!r}")
        if not (math.isfinite(self.track_hidden_seen_full) and 0.0 < self.track_hidden_seen_full <= 1.0):
            raise ValueError(f"BodyFitOptions.track_hidden_seen_full must be in (0, 1], not {self.track_hidden_seen_full!r}")
        if not (math.isfinite(self.track_hidden_temporal) and self.track_hidden_temporal >= 1.0):
            raise ValueError(f"BodyFitOptions.track_hidden_temporal must be >= 1, not {self.track_hidden_temporal!r}")
        if not (math.isfinite(self.track_relax) and 0.0 <= self.track_relax <= 1.0):
            raise ValueError(f"BodyFitOptions.track_relax must be in [0, 1], not {self.track_relax!r}")
        for name in ("w_data_to_body", "w_body_to_data", "w_keypoints", "w_keypoints_fine", "w_joint_limit",
                     "w_small_rotation", "w_shape", "keypoint_min_confidence", "pelvis_behind",
                     "w_track_temporal", "occlusion_margin", "w_keypoint_depth", "keypoint_depth_margin"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"BodyFitOptions.{name} must be finite and >= 0, not {v!r}")
        return self

    def hypotheses(self) -> list:
        """[(pose, heading degrees), ...] in the order they run."""
        return [(a, float(h)) for a in self.poses for h in self.headings_deg]


#: The hypothesis key of a warm start (``fit(start=...)``, ``track``).
PREVIOUS = ("previous", 0.0)
#: The hypothesis key of the keypoints lifted into 3-D (``BodyFitter.keypoint_hypothesis``).
KEYPOINTS = ("keypoints", 0.0)
#: BODY_25 index → metres a lifted keypoint's joint lies behind the surface seen over it (about
#: the limb's or the trunk's half-thickness); points not named take 0.04.
KEYPOINT_DEPTH_BEHIND = {1: 0.05, 2: 0.05, 5: 0.05, 3: 0.035, 6: 0.035, 4: 0.025, 7: 0.025,
                         8: 0.08, 9: 0.07, 12: 0.07, 10: 0.05, 13: 0.05, 11: 0.04, 14: 0.04}


@dataclasses.dataclass
class BodyFitResult:
    """Result of ``BodyFitter.fit``: float64 numpy.

    betas (B,), pose (3K,) axis-angle radians root first, trans (3,) metres — camera frame, so
    ``SMPLModel.forward(betas, pose, trans)`` gives the fitted body in the depth camera's frame;
    residual: the objective at the end (``sigma_end``); hypothesis: (arm pose, heading) chosen;
    residuals: {(arm pose, heading): objective at the end of its last stage} (coarse ones at
    ``sigma_mid``, the fine ones at ``sigma_end``); points: person points used.
    """

    betas: np.ndarray
    pose: np.ndarray
    trans: np.ndarray
    residual: float
    hypothesis: tuple
    residuals: dict
    points: int
    #: ``track`` only: the worst seen keypoint's image distance from its joint of the result, in
    #: metres at the person's depth (``BodyFitter.keypoint_error``; 0 without keypoints), and
    #: the body fields are left posed at the result; None elsewhere.
    keypoint_error: float | None = None


def body25_mapping(model) -> tuple:
    """(joint (25,) i32, vertex (25,) i32): the body joint or template vertex of every BODY_25
    point (−1 where none), the table of ``tifusion.body.keypoints`` (module docstring there)."""
    from tifusion.body.keypoints import BODY25_JOINT_ROLES, face_vertices
    from tifusion.synth.motions import roles_for

    roles = roles_for(model)
    joint = np.full(25, -1, np.int32)
    vertex = np.full(25, -1, np.int32)
    for b, (role, which) in BODY25_JOINT_ROLES.items():
        if roles.has(role):
            joint[b] = roles.index[role][which]
    rest = model.forward(np.zeros(model.num_betas)).joints_rest
    for b, vi in face_vertices(model.data.v_template, rest, roles).items():
        vertex[b] = vi
    return joint, vertex


def _arc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) least rotation taking unit a onto unit b (a half turn about a normal when opposite)."""
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.clip(np.dot(a, b), -1.0, 1.0))
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        n = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(n) < 1e-6:
            n = np.cross(a, [0.0, 1.0, 0.0])
        return Rotation.from_rotvec(math.pi * n / np.linalg.norm(n)).as_matrix()
    return Rotation.from_rotvec(axis / s * math.atan2(s, c)).as_matrix()


def _hinge_fit(d: np.ndarray, axis: np.ndarray, t: np.ndarray) -> tuple:
    """(angle error, ψ): the turn ψ about unit ``axis`` taking unit d nearest to unit t, radians."""
    a = axis / np.linalg.norm(axis)
    dp, tp = d - a * (a @ d), t - a * (a @ t)
    psi = math.atan2(a @ np.cross(dp, tp), dp @ tp)
    r = Rotation.from_rotvec(psi * a).apply(d)
    return float(math.acos(np.clip(r @ t, -1.0, 1.0))), psi


def _voxel_subsample(points: np.ndarray, spacing: float) -> np.ndarray:
    """Indices of one point per occupied voxel (the one nearest the voxel centre), sorted."""
    cell = np.floor(points / spacing).astype(np.int64)
    centre = (cell + 0.5) * spacing
    d = np.linalg.norm(points - centre, axis=1)
    key = cell - cell.min(0)
    dims = key.max(0) + 1
    flat = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
    order = np.lexsort((d, flat))
    first = np.ones(order.size, bool)
    first[1:] = flat[order[1:]] != flat[order[:-1]]
    return np.sort(order[first]).astype(np.int32)


# Entries of BodyFitter.fused_params.
_FUSED_PARAMS = 11


@data_oriented
class BodyFitter:
    """Fits an ``SMPLModel`` to preprocessed frames of H × W pixels (see the module docstring).

    Build after ``tifusion.init``; it owns the scratch fields of one problem size::

        fitter = BodyFitter(model, height, width, BodyFitOptions())
        result = fitter.fit(frame, keypoints=kp)      # frame: fields.frame.Frame, preprocessed
    """

    def __init__(self, model, height: int, width: int, options: BodyFitOptions | None = None,
                 segmentation: SegmentationOptions | None = None, keypoint_map=None,
                 block_solve: bool | None = None, lane_sums: bool | None = None,
                 exhaustive_nearest: bool | None = None, normal_equations: str | None = None):
        self.model = model
        self.body = model.fields
        self.options = (options or BodyFitOptions()).validate()
        self.height, self.width = int(height), int(width)
        k, b = model.num_joints, model.num_betas
        self.K, self.B = k, b
        self.U = 3 * k + b + 3
        self.segmenter = PersonSegmenter(self.height, self.width, segmentation)

        rest = model.forward(np.zeros(b))
        #: (K, 3) f64 rest joints (β = 0), model frame, metres: the hypotheses' bone directions
        #: and lengths (read once here, not per hypothesis).
        self._rest_joints = rest.joints_rest.astype(np.float64)
        prior = pose_prior_arrays(model.joint_names, rest.joints_rest, model.parents)
        self.prior = prior
        self.sample_index = _voxel_subsample(rest.vertices.astype(np.float64), self.options.body_sample_spacing)
        self.P_cap = int(self.options.max_points)
        self.V = int(self.sample_index.size)
        self.n_kp_rows = 75        # per BODY_25 point: u, v and the one-sided depth row
        self.n_prior_rows = 3 * k + 3 * k + max(b, 1)
        self.R = self.P_cap + self.V + self.n_kp_rows + self.n_prior_rows
        U, R = self.U, self.R
        if keypoint_map is None:
            try:
                keypoint_map = body25_mapping(model)
            except ValueError:
                keypoint_map = (np.full(25, -1, np.int32), np.full(25, -1, np.int32))
        self.kp_joint_np = np.asarray(keypoint_map[0], np.int32)
        self.kp_vertex_np = np.asarray(keypoint_map[1], np.int32)

        # ---- static data -------------------------------------------------------------------
        #: (V,) i32: template vertices of the body → data term.
        self.sample = ti.field(ti.i32, shape=self.V)
        self.sample.from_numpy(self.sample_index)
        #: (K,) mat3 f32 limit frames (rows: flex, twist, side directions); (K,) vec3 f32 lo/hi
        #: radians; (K,) i32 1 = limited.
        self.lim_frame = ti.Matrix.field(3, 3, ti.f32, shape=k)
        self.lim_lo = ti.Vector.field(3, ti.f32, shape=k)
        self.lim_hi = ti.Vector.field(3, ti.f32, shape=k)
        self.lim_on = ti.field(ti.i32, shape=k)
        self.lim_frame.from_numpy(prior["frames"].astype(np.float32))
        self.lim_lo.from_numpy(prior["lo"].astype(np.float32))
        self.lim_hi.from_numpy(prior["hi"].astype(np.float32))
        self.lim_on.from_numpy(prior["limited"].astype(np.int32))
        #: (K,) vec3 f32: the relaxed pose (``RELAXED_POSE``, root zero) the small-rotation rows
        #: pull towards, axis-angle radians.
        self.prior_mean = self.pose_template(RELAXED_POSE)
        self.prior_mean[0] = 0.0
        self.rot_mean = ti.Vector.field(3, ti.f32, shape=k)
        self.rot_mean.from_numpy(self.prior_mean.astype(np.float32))
        #: (K,) vec3 f32: a copy of ``prior_mean`` on the device (``rot_mean`` restored from it).
        self.prior_mean_f = ti.Vector.field(3, ti.f32, shape=k)
        self.prior_mean_f.from_numpy(self.prior_mean.astype(np.float32))
        self._w_rot = self.options.w_small_rotation
        #: (K,) f32: per-joint factor of the small-rotation / temporal rows' weight (1 outside
        #: ``track``; there 1 + (track_hidden_temporal − 1) · h_j, see the option).
        self.temporal_scale = ti.field(ti.f32, shape=k)
        self.temporal_scale.fill(1.0)
        #: (25,) i32: BODY_25 point → joint / template vertex (−1 none).
        self.kp_joint = ti.field(ti.i32, shape=25)
        self.kp_vertex = ti.field(ti.i32, shape=25)
        self.kp_joint.from_numpy(self.kp_joint_np)
        self.kp_vertex.from_numpy(self.kp_vertex_np)
        #: (U(U+1)/2,) i32: upper-triangle pairs (a ≤ b) of the normal matrix.
        pa, pb = np.triu_indices(U)
        self.n_pairs = int(pa.size)
        self.pair_a = ti.field(ti.i32, shape=self.n_pairs)
        self.pair_b = ti.field(ti.i32, shape=self.n_pairs)
        self.pair_a.from_numpy(pa.astype(np.int32))
        self.pair_b.from_numpy(pb.astype(np.int32))

        # ---- per-frame data ------------------------------------------------------------------
        #: (H, W) u8: the person pixels used (mask or segmentation).
        self.person = ti.field(ti.u8, shape=(self.height, self.width))
        #: (P_cap,) vec3 f32 person points, camera frame, metres; 0-D i32 count.
        self.points = ti.Vector.field(3, ti.f32, shape=self.P_cap)
        self.n_points = ti.field(ti.i32, shape=())
        #: (S, H) i32 per-candidate-stride, per-row point counts; (S,) totals; (H,) offsets of
        #: the compaction at the chosen stride; (S,) the candidates' steps; 0-D the stride used.
        ns = len(STRIDE_STEPS)
        self.stride_count = ti.field(ti.i32, shape=(ns, self.height))
        self.stride_total = ti.field(ti.i32, shape=ns)
        self.row_offset = ti.field(ti.i32, shape=self.height)
        self.stride_steps = ti.field(ti.i32, shape=ns)
        self.stride_steps.from_numpy(np.asarray(STRIDE_STEPS, np.int32))
        self.stride_used = ti.field(ti.i32, shape=())
        #: 0-D vec6 f32: (centroid xyz metres, count kept, person pixels at the stride, stride).
        self.stats = ti.Vector.field(6, ti.f32, shape=())
        #: (_FUSED_PARAMS,) f64: the one-launch LM kernels' weights, written by ``iterate`` only
        #: when they change (a launch's scalar arguments cost the host µs each, every launch):
        #: w_data_to_body, w_body_to_data / V, w_kp / 25, keypoint_min_confidence, w_joint_limit,
        #: w_rot, w_shape, w_keypoint_depth, keypoint_sigma_px (px), keypoints on (0/1),
        #: occlusion margin (metres; 1e9: off).
        self.fused_params = ti.field(ti.f64, shape=_FUSED_PARAMS)
        self._fused_params_host = None
        #: the last ``prepare`` left its statistics on the device unread (``track`` on a GPU
        #: reads them with its result).
        self._stats_pending = False
        #: (previous x, frame, seen) of a ``track_launch`` waiting for its ``track_result``.
        self._track_pending = None
        self._lane_v = ti.Vector.field(4, ti.f64, shape=_LANES)
        #: (25,) vec3 f32 observed keypoints (u, v pixels, confidence).
        self.kp_obs = ti.Vector.field(3, ti.f32, shape=25)
        #: (25,) f32: the deepest a seen keypoint's joint may lie (the surface seen around its
        #: pixel plus KEYPOINT_DEPTH_BEHIND plus ``keypoint_depth_margin``), metres; 0: no bound.
        self.kp_zmax = ti.field(ti.f32, shape=25)
        #: scratch of ``_kernel_keypoint_zmax``: per keypoint its window's person-pixel count and
        #: the two middle depths (metres).
        self._kp_n = ti.field(ti.i32, shape=25)
        self._kp_mid = ti.Vector.field(2, ti.f32, shape=25)
        #: 0-D f32: ``keypoint_error``'s largest keypoint distance, pixels.
        self.kp_err = ti.field(ti.f32, shape=())
        #: (25,) f32: KEYPOINT_DEPTH_BEHIND per BODY_25 point (0.04 where not named), metres.
        self.kp_behind = ti.field(ti.f32, shape=25)
        self.kp_behind.from_numpy(np.array([KEYPOINT_DEPTH_BEHIND.get(b, 0.04) for b in range(25)], np.float32))

        self.knn = BodyKNN(point_capacity=model.num_vertices, options=KNNOptions(), shared_grid=BODY_SOLVERS_GRID)
        self.knn_out = KNNOutputs(self.P_cap)
        #: the data → body rows' nearest vertex by an exhaustive scan (``NearestPoint``, no grid
        #: to build: the GPU's default) or by ``BodyKNN``'s grid (the CPU's); the same vertices.
        self.exhaustive_nearest = block_solve_available() if exhaustive_nearest is None else bool(exhaustive_nearest)
        self.nearest = NearestPoint(self.P_cap, model.num_vertices)
        #: with the exhaustive scan, each LM iteration is one launch (``_kernel_iterate``) instead
        #: of ten (each launch from Python costs tens of µs); the same arithmetic either way. A
        #: benchmark may turn it off by the environment (``TIFUSION_BODY_FUSED=0``).
        self.fused = os.environ.get("TIFUSION_BODY_FUSED", "1") != "0"

        # ---- LM state and scratch ------------------------------------------------------------
        #: (U,) f64: current and trial unknowns (θ radians, β, translation metres); (U,) i32 free.
        self.x_cur = ti.field(ti.f64, shape=U)
        self.x_trial = ti.field(ti.f64, shape=U)
        self.active = ti.field(ti.i32, shape=U)
        # The rows live in two buffers, b = 0, 1: the current point's (``cur``) and the trial's.
        # The trial is evaluated with its Jacobian, so an accepted step only swaps the buffers
        # and a rejected one keeps the current rows: an LM iteration evaluates the body once.
        #: (2R,) f32 residuals (metres or radians), row weights c·ω, row energies c·ρ; buffer b's
        #: row r at b·R + r.
        self.res = ti.field(ti.f32, shape=2 * R)
        self.wgt = ti.field(ti.f32, shape=2 * R)
        self.row_e = ti.field(ti.f32, shape=2 * R)
        #: (2R,) i32: how a row's weight and energy follow the robust scale σ (``_func_reweight``):
        #: 0 not at all, 1 / 2 Geman–McClure data → body / body → data, 3 the unmatched body
        #: vertex's constant c·σ².
        self.row_cls = ti.field(ti.i32, shape=2 * R)
        #: (2U, R) f32: dense Jacobian rows, unknown-major (a thread of the normal equations reads
        #: two contiguous unknown rows); buffer b's unknown q at row b·U + q.
        self.jac = ti.field(ti.f32, shape=(2 * U, R))
        #: 0-D i32: the buffer of the current point's rows (0 or 1).
        self.cur = ti.field(ti.i32, shape=())
        #: (U, U) f64 normal matrix JᵀWJ, (U,) f64 gradient JᵀWr, (U, U) f64 Cholesky factor, step.
        self.A = ti.field(ti.f64, shape=(U, U))
        self.g = ti.field(ti.f64, shape=U)
        self.L = ti.field(ti.f64, shape=(U, U))
        #: how the normal equations are formed: "entry" (one thread per entry down the rows:
        #: the CPU's), "lanes" (NE_LANES threads per entry, ``ti_lane_partial_sums``) or "tiled"
        #: (row tiles in shared memory, ``ti_tiled_normal_equations``: the GPU's default); the
        #: same sums to float64 rounding. ``lane_sums`` True / False picks "lanes" / "entry".
        if normal_equations is None:
            normal_equations = ("tiled" if block_solve_available() else "entry") if lane_sums is None else (
                "lanes" if lane_sums else "entry")
        if normal_equations not in ("entry", "lanes", "tiled"):
            raise ValueError(f"BodyFitter: normal_equations must be entry, lanes or tiled, not {normal_equations!r}")
        if normal_equations == "tiled" and block_solve_available() and not tiled_normal_equations_works(
                U, NE_BLOCK, NE_CHUNK):
            normal_equations = "lanes"                 # (logged by the check)
        self._ne_mode = normal_equations
        self._ne_tiles = tiled_partials(R, NE_CHUNK)
        n_part = max(NE_LANES, self._ne_tiles)
        #: (U(U+1)/2 · n,) / (U · n,) f64: per-lane (or per-tile) partial sums of A and g.
        self.A_part = ti.field(ti.f64, shape=self.n_pairs * n_part)
        self.g_part = ti.field(ti.f64, shape=U * n_part)
        #: the tiled sums' scratch where they run in one thread (not CUDA): one tile, f32.
        self._tile_J = ti.field(ti.f32, shape=NE_CHUNK * (U | 1))
        self._tile_w = ti.field(ti.f32, shape=NE_CHUNK)
        self._tile_r = ti.field(ti.f32, shape=NE_CHUNK)
        self.delta = ti.field(ti.f64, shape=U)
        #: 0-D f64: λ, E(x_cur), E(x_trial); i32: the solve succeeded, steps accepted.
        self.lam = ti.field(ti.f64, shape=())
        self.e_cur = ti.field(ti.f64, shape=())
        self.e_trial = ti.field(ti.f64, shape=())
        self.solve_ok = ti.field(ti.i32, shape=())
        self.solve_flag = ti.field(ti.i32, shape=())
        #: the normal equations are solved by one thread block (CUDA) instead of one thread.
        self.block_solve = block_solve_available() if block_solve is None else bool(block_solve)
        self.accepted = ti.field(ti.i32, shape=())
        self._lane_e = ti.field(ti.f64, shape=_LANES)
        #: (U + 9 + K,) f64: x_cur, E, accepted steps (, ``track``: keypoint error px, ``stats``,
        #: each joint's seen fraction) — the one read per stage.
        self.packed = ti.field(ti.f64, shape=U + 9 + k)
        #: (2, K) f32: per joint, the skinning weight of the body samples seen at ``track``'s
        #: result (row 0) and of all samples (row 1); see ``joint_seen``.
        self._seen_w = ti.field(ti.f32, shape=(2, k))
        #: (K,) f64: each joint's seen fraction at the last ``track``'s result (measured only
        #: with ``track_relax`` on, the one user; None otherwise or before a ``track``).
        self.joint_seen = None
        # ``track``'s one upload (x0, active, rot_mean, keypoints, temporal scales: (2U + 4K + 75,)
        # f64), staged
        from tifusion.fields.staging import HostToDevice

        self._stage_in = HostToDevice("BodyFitter.track start", (2 * U + 4 * k + 75,), np.float64)
        # runtime scalars of the row kernel
        #: 0-D vec5 f32: (σ data, σ keypoints, keypoint scale s, keypoints on, occlusion margin m).
        self.scales = ti.Vector.field(5, ti.f32, shape=())
        self._rigid = False
        self._w_kp = self.options.w_keypoints
        #: the current buffer's rows are not those of x_cur in this stage: the next ``iterate``
        #: evaluates them first (set by ``run_stage``, ``track`` and ``prepare``).
        self._need_eval = True

    # =========================================================================== host side
    @staticmethod
    def _keypoint_array(keypoints) -> np.ndarray:
        """(25, 3) float32 of BODY_25 (u, v, confidence), zeros for None; ValueError if malformed."""
        if keypoints is None:
            return np.zeros((25, 3), np.float32)
        kp = np.asarray(keypoints, dtype=np.float64)
        if kp.shape != (25, 3):
            raise ValueError(f"keypoints: expected (25, 3) BODY_25 (u, v, confidence), got {kp.shape}")
        if not np.all(np.isfinite(kp)):
            raise ValueError("keypoints: holds NaN or infinite values")
        return kp.astype(np.float32)

    def prepare(self, frame, use_mask=None, keypoints=None, _uploaded: bool = False, _defer: bool = False,
                _stage=None):
        """Person pixels and points of a preprocessed ``frame``; keypoints (25, 3) or None.

        ``use_mask``: True uses the frame's mask (its foreground), False segments, None reads
        ``frame.has_mask``. Returns the number of points (one host read). Raises ValueError when
        there are fewer than ``min_points`` (naming the frame) or the keypoints are malformed.
        ``_uploaded`` / ``_stage``: ``track``'s (its keypoints already in its staged upload; that
        upload, (array, λ), unpacked first — with a given mask in the same launch as the rest).
        """
        o = self.options
        self._frame = frame
        if (frame.height, frame.width) != (self.height, self.width):
            raise ValueError(f"BodyFitter: frame is {frame.width}x{frame.height}, fitter {self.width}x{self.height}")
        if use_mask is None:
            host = getattr(frame, "host_has_mask", None)       # the upload's flag, kept on the host
            use_mask = bool(frame.has_mask[None]) if host is None else bool(host)
        zmax_args = (int(keypoints is not None and o.w_keypoint_depth > 0), max(2, int(round(self.width / 160))),
                     float(o.keypoint_min_confidence), float(o.keypoint_depth_margin))
        self.has_keypoints = keypoints is not None
        if use_mask and _stage is not None and _uploaded and self.fused:
            # ``track``'s start (its staged upload, ``_stage`` = (array, λ)) and the steps below in
            # one launch: the mask, the keypoints' depth bounds, the points at the chosen stride
            self._kernel_track_begin(*_stage, frame, *zmax_args, int(o.data_stride_px))
        else:
            if _stage is not None:
                self._kernel_stage_in(*_stage)
            if use_mask:
                self._kernel_copy_mask(frame)
            else:
                self.segmenter.segment(frame)
                self._kernel_copy_segmentation()
            if not _uploaded:                  # (``track`` uploads them with its start)
                self.kp_obs.from_numpy(self._keypoint_array(keypoints))
            self._kernel_keypoint_zmax(frame, *zmax_args)
            # the smallest candidate stride whose points fit P_cap, chosen on the device
            self._kernel_collect(frame, int(o.data_stride_px))
        self._frame = frame
        self._need_eval = True
        if _defer:
            self._stats_pending = True
            self.num_points = None
            return None
        return self._take_stats(self.stats.to_numpy(), frame)

    def _take_stats(self, st, frame) -> int:
        """Check and keep the person points' statistics (``stats``, read): ValueError naming the
        frame when there are fewer than ``min_points`` or they hold NaN."""
        o = self.options
        self._stats_pending = False
        n = min(int(round(float(st[4]))), self.P_cap)
        self.stride = int(round(float(st[5])))
        if n < o.min_points:
            raise ValueError(f"frame: only {n} person points (need {o.min_points}): no person in the "
                             "depth frame, or the mask / segmentation is empty")
        if not np.all(np.isfinite(st[:3])):
            raise ValueError("frame: the person points hold NaN or infinite values")
        self.centroid = st[:3].astype(np.float64)
        self.num_points = n
        host_k = getattr(frame, "host_intrinsics", None)      # kept on the host by set_intrinsics
        fx = float(frame.intrinsics[None][0]) if host_k is None else float(host_k[0])
        self._kp_scale = float(self.centroid[2]) / fx
        return n

    def pose_template(self, name: str) -> np.ndarray:
        """(K, 3) local axis-angle of the ``POSES`` entry ``name`` (root zero), float64.

        Bones are aimed in order (parents first): a named bone's world rotation is the least
        swing that takes its inherited rest direction onto the target; the rest follow their
        parent (a foot below an aimed shin is levelled back to its rest orientation)."""
        spec = POSES[name]
        dirs = {}
        for side, sx in (("left", 1.0), ("right", -1.0)):
            m = np.array([sx, 1.0, 1.0])
            for key in ("arms", "legs"):
                if spec.get(key) is not None:
                    dirs[side, key] = tuple(np.asarray(d, np.float64) * m for d in spec[key])
        return self.aimed_pose(dirs, spec.get("lean", 0.0))

    def aimed_pose(self, dirs: dict, lean_deg: float = 0.0) -> np.ndarray:
        """(K, 3) local axis-angle (root zero) aiming the limbs of ``dirs`` (see ``pose_template``).

        ``dirs``: {(side, limb): (d1, d2)} with side "left" / "right" and limb "arms" (upper arm,
        forearm) or "legs" (thigh, shin), each d a direction (3,) in the body's frame (+x its
        left, +y up, +z its front), not necessarily unit; a limb not named keeps its rest
        orientation. ``lean_deg``: forward trunk bend shared over the spine joints."""
        k = self.K
        pose = np.zeros((k, 3))
        roles = self._roles()
        if roles is None:
            return pose
        rest = self._rest_joints
        parents = np.asarray(self.model.parents)
        targets, level = {}, set()
        for side in ("left", "right"):
            chains = [("arms", f"{side}_upper_arm", f"{side}_forearm", f"{side}_hand"),
                      ("legs", f"{side}_upper_leg", f"{side}_lower_leg", f"{side}_foot")]
            for key, a, b, c in chains:
                if dirs.get((side, key)) is None or not all(roles.has(r) for r in (a, b, c)):
                    continue
                d1, d2 = (np.asarray(d, np.float64) for d in dirs[side, key])
                targets[roles.joint(a)] = (roles.joint(b), d1 / np.linalg.norm(d1))
                targets[roles.joint(b)] = (roles.joint(c), d2 / np.linalg.norm(d2))
                if key == "legs":
                    level.add(roles.joint(c))
        lean = {}
        if lean_deg and roles.has("spine"):
            chain = roles.chain("spine")
            for j in chain:
                lean[j] = math.radians(lean_deg) / len(chain)
        world = np.zeros((k, 3, 3))
        hinge = {targets[j][0]: j for j in targets if targets[j][0] in targets}
        frames = self.prior["frames"]
        for j in range(k):
            Wp = world[parents[j]] if parents[j] >= 0 else np.eye(3)
            L = np.eye(3)
            if j in hinge.values():
                # the upper bone: aimed, then twisted so its child (elbow / knee) reaches its own
                # target by a flex alone (about the child's limit-frame flex axis)
                child, t = targets[j]
                d = rest[child] - rest[j]
                W0 = _arc(Wp @ (d / np.linalg.norm(d)), t) @ Wp
                gc, t2 = targets[child]
                dc = rest[gc] - rest[child]
                dc /= np.linalg.norm(dc)
                best = None
                for phi in np.radians(np.arange(-90.0, 91.0, 2.0)):
                    W1 = Rotation.from_rotvec(phi * t).as_matrix() @ W0
                    err, _ = _hinge_fit(W1 @ dc, W1 @ frames[child][0], t2)
                    key = (round(err, 3), abs(phi))
                    if best is None or key < best[0]:
                        best = (key, W1)
                L = Wp.T @ best[1]
            elif j in hinge:
                _, t = targets[j]
                d = rest[targets[j][0]] - rest[j]
                axis_local = frames[j][0]
                _, psi = _hinge_fit(Wp @ (d / np.linalg.norm(d)), Wp @ axis_local, t)
                L = Rotation.from_rotvec(psi * axis_local).as_matrix()
            elif j in targets:
                child, t = targets[j]
                d = rest[child] - rest[j]
                d = Wp @ (d / np.linalg.norm(d))
                L = Wp.T @ _arc(d, t) @ Wp
            elif j in lean:
                L = Rotation.from_rotvec([lean[j], 0.0, 0.0]).as_matrix()
            elif j in level:
                L = Wp.T
            world[j] = Wp @ L
            if j > 0:
                pose[j] = Rotation.from_matrix(L).as_rotvec()
        pose[np.asarray(self.prior["locked"], bool)] = 0.0
        return pose

    def keypoint_hypothesis(self, keypoints):
        """x (U,) aimed at the BODY_25 ``keypoints`` (25, 3) lifted into 3-D, or None.

        Call after ``prepare`` (it reads the frame's vertex map and the person pixels once). A
        point with confidence ≥ ``keypoint_min_confidence`` is lifted along its pixel's ray to the
        median depth of the person pixels in a window around it plus ``KEYPOINT_DEPTH_BEHIND`` (the
        joint lies behind the surface seen). The shoulders and hips (the chains' first joints)
        keep their lifted depths; each elbow, wrist, knee and ankle is put on its own ray at the
        built-in bone length (β = 0) from its parent, the nearer or farther of the two solutions
        whichever is closer to its lifted depth (a point over an occluding limb or under no
        person pixel keeps the bone length; one beyond reach takes the ray's point nearest the
        parent). The root turns so that its left axis runs along the shoulders' and hips'
        right → left and its up axis from the mid-hip (else the ankles' or the knees' midpoint)
        to the neck (else the camera's up); the limbs aim at the lifted
        points in the root's frame (``aimed_pose``; a limb whose points are missing keeps
        ``RELAXED_POSE`` for an arm, the rest pose for a leg); the pelvis sits at the lifted mid-hip,
        else midway between the lifted hips, else the rest trunk length below the lifted neck
        along the up axis, else ``pelvis_behind`` behind the points' centroid. None when the keypoints give no
        left-right axis (no shoulder or hip pair and no side alone) or the frame has no camera."""
        roles = self._roles()
        host_k = getattr(self._frame, "host_intrinsics", None)
        if roles is None or host_k is None or keypoints is None:
            return None
        kp = np.asarray(keypoints, np.float64).reshape(25, 3)
        fx, fy, cx, cy = (float(v) for v in host_k)
        H, W = self.height, self.width
        person = self.person.to_numpy() != 0
        z = self._frame.vertex.to_numpy()[..., 2].astype(np.float64)
        ok = person & np.isfinite(z) & (z > 0)
        rad = max(2, int(round(W / 160)))
        seen = kp[:, 2] >= self.options.keypoint_min_confidence

        def ray(b):
            return np.array([(kp[b, 0] - cx) / fx, (kp[b, 1] - cy) / fy, 1.0])

        def depth(b):
            u, v = int(round(kp[b, 0])), int(round(kp[b, 1]))
            i0, i1, j0, j1 = max(v - rad, 0), min(v + rad + 1, H), max(u - rad, 0), min(u + rad + 1, W)
            if i0 >= i1 or j0 >= j1:
                return None
            zz = z[i0:i1, j0:j1][ok[i0:i1, j0:j1]]
            return float(np.median(zz)) + KEYPOINT_DEPTH_BEHIND.get(b, 0.04) if zz.size else None

        lifted = {}
        for b in range(25):
            if seen[b]:
                d = depth(b)
                if d is not None:
                    lifted[b] = ray(b) * d
        rest = self._rest_joints

        def bone(parent_pos, b, length):
            r = ray(b)
            a, bb, c = r @ r, -2.0 * r @ parent_pos, parent_pos @ parent_pos - length * length
            disc = bb * bb - 4.0 * a * c
            if disc < 0:
                return r * (r @ parent_pos) / a
            roots = ((-bb - math.sqrt(disc)) / (2 * a), (-bb + math.sqrt(disc)) / (2 * a))
            if b in lifted:
                s = min(roots, key=lambda t: abs(t - lifted[b][2]))
            else:
                s = min(roots, key=lambda t: abs(t - parent_pos[2]))
            return r * s

        # the root's axes in the camera frame
        left = np.zeros(3)
        for lb, rb in ((5, 2), (12, 9)):
            if lb in lifted and rb in lifted:
                d = lifted[lb] - lifted[rb]
                left += d / max(np.linalg.norm(d), 1e-9)
        if not left.any():
            n_left = int(seen[[5, 6, 7, 12, 13, 14]].sum())
            n_right = int(seen[[2, 3, 4, 9, 10, 11]].sum())
            if n_left == n_right:
                return None
            view = self.centroid / max(np.linalg.norm(self.centroid), 1e-9)
            left = -view if n_left > n_right else view       # the side seen faces the camera
        up = np.array([0.0, -1.0, 0.0])
        for lower in ((8,), (11, 14), (10, 13)):         # mid-hip, else the ankles, else the knees
            if 1 in lifted and all(b in lifted for b in lower):
                d = lifted[1] - np.mean([lifted[b] for b in lower], axis=0)
                if np.linalg.norm(d) > 0.1:
                    up = d / np.linalg.norm(d)
                    break
        left = left - (left @ up) * up
        if np.linalg.norm(left) < 1e-6:
            return None
        left /= np.linalg.norm(left)
        R = np.stack([left, up, np.cross(left, up)], axis=1)    # body → camera (columns x, y, z)
        relaxed = POSES[RELAXED_POSE]["arms"]
        dirs = {}
        for side, sx, (s, e, w), (h, k_, a_) in (("left", 1.0, (5, 6, 7), (12, 13, 14)),
                                                   ("right", -1.0, (2, 3, 4), (9, 10, 11))):
            for key, (p0, p1, p2), chain in (("arms", (s, e, w), (f"{side}_upper_arm", f"{side}_forearm", f"{side}_hand")),
                                            ("legs", (h, k_, a_), (f"{side}_upper_leg", f"{side}_lower_leg", f"{side}_foot"))):
                if not all(roles.has(c) for c in chain):
                    continue
                j0, j1, j2 = (roles.joint(c) for c in chain)
                if p0 in lifted and seen[p1]:
                    q1 = bone(lifted[p0], p1, np.linalg.norm(rest[j1] - rest[j0]))
                    d1 = R.T @ (q1 - lifted[p0])
                    d2 = d1
                    if seen[p2]:
                        q2 = bone(q1, p2, np.linalg.norm(rest[j2] - rest[j1]))
                        d2 = R.T @ (q2 - q1)
                    if np.linalg.norm(d1) > 1e-6 and np.linalg.norm(d2) > 1e-6:
                        dirs[side, key] = (d1, d2)
                        continue
                if key == "arms":
                    m = np.array([sx, 1.0, 1.0])
                    dirs[side, key] = tuple(np.asarray(d, np.float64) * m for d in relaxed)
        pose = self.aimed_pose(dirs)
        pose[0] = Rotation.from_matrix(R).as_rotvec()
        if 8 in lifted:
            pelvis = lifted[8]
        elif 9 in lifted and 12 in lifted:
            pelvis = 0.5 * (lifted[9] + lifted[12])
        elif 1 in lifted and roles.has("neck"):
            pelvis = lifted[1] - up * np.linalg.norm(rest[roles.index["neck"][0]] - rest[0])
        else:
            view = self.centroid / max(np.linalg.norm(self.centroid), 1e-9)
            pelvis = self.centroid + self.options.pelvis_behind * view
        x = np.zeros(self.U)
        x[: 3 * self.K] = pose.reshape(-1)
        x[3 * self.K + self.B:] = pelvis - rest[0]
        return x

    def hypothesis_params(self, name: str, heading_deg: float) -> np.ndarray:
        """Initial x (U,) of one hypothesis (see the module docstring)."""
        k, b = self.K, self.B
        x = np.zeros(self.U)
        pose = self.pose_template(name)
        rest = self._rest_joints
        R_cm = np.diag([1.0, -1.0, -1.0])
        yaw = Rotation.from_euler("y", heading_deg, degrees=True).as_matrix()
        pose[0] = Rotation.from_matrix(R_cm @ yaw).as_rotvec()
        ray = self.centroid / max(np.linalg.norm(self.centroid), 1e-9)
        pelvis = self.centroid + self.options.pelvis_behind * ray
        x[: 3 * k] = pose.reshape(-1)
        x[3 * k + b:] = pelvis - rest[0]
        return x

    def _roles(self):
        from tifusion.synth.motions import roles_for

        try:
            return roles_for(self.model)
        except ValueError:
            return None

    def _sigmas(self, start, end, n):
        if n <= 0:
            return []
        if n == 1:
            return [end]
        return list(np.geomspace(start, end, n))

    def run_stage(self, x0, iterations: int, sigmas, rigid: bool = False, keypoint_weight=None,
                  hold_shape: bool = False) -> tuple:
        """Run LM from x0 (None: continue from x_cur); returns (x (U,), E, accepted steps) — one read.

        ``rigid``: only the root rotation and translation move (their Jacobian columns are
        formed in the row kernel, no LBS Jacobian pass); ``keypoint_weight``: the keypoint
        term's weight in this stage (None: ``w_keypoints``); ``hold_shape``: β stays at x0's."""
        self._rigid = bool(rigid)
        self._w_kp = self.options.w_keypoints if keypoint_weight is None else float(keypoint_weight)
        self.active.from_numpy(self._active_mask(rigid, hold_shape))
        if x0 is not None:
            self.x_cur.from_numpy(np.asarray(x0, np.float64))
        self._kernel_reset_lm(self.options.lm_lambda)
        self._need_eval = True
        for it in range(iterations):
            self.iterate(float(sigmas[it]))
        if iterations == 0:
            self.evaluate_current(float(sigmas[-1]) if len(sigmas) else self.options.sigma_end)
        out = self.packed_state()
        return out[: self.U].copy(), float(out[self.U]), int(out[self.U + 1])

    def _active_mask(self, rigid: bool, hold_shape: bool) -> np.ndarray:
        """(U,) i32: 1 for the unknowns a stage moves (``run_stage``'s ``rigid``, ``hold_shape``)."""
        K, B = self.K, self.B
        act = np.zeros(self.U, np.int32)
        if rigid:
            act[0:3] = 1
            act[3 * K + B:] = 1
        else:
            act[:] = 1
            for j in np.flatnonzero(self.prior["locked"]):
                act[3 * j: 3 * j + 3] = 0
            if hold_shape:
                act[3 * K: 3 * K + B] = 0
        return act

    def packed_state(self) -> np.ndarray:
        self._kernel_pack()
        return self.packed.to_numpy()

    def _set_scales(self, sigma):
        o = self.options
        self.scales[None] = [sigma, o.keypoint_sigma_px * self._kp_scale, self._kp_scale,
                             1.0 if self.has_keypoints else 0.0,
                             o.occlusion_margin if o.occlusion_margin > 0 else 1e9]

    def _eval(self, x_field, with_jac: bool, target: int):
        pose_from_vector(self.body, x_field, jacobian=with_jac and not self._rigid)    # one launch
        if self.exhaustive_nearest and not self.nearest.works():
            self.exhaustive_nearest = False
        if self.exhaustive_nearest:
            self.nearest.query(self.body.vertices, self.model.num_vertices, self.points, self.num_points,
                               self.knn_out.indices)
        else:
            self.knn.build(self.body.vertices, self.model.num_vertices)
            self.knn.query(self.points, self.num_points, *self.knn_out.fields())
        self._rows(with_jac, target)

    def _rows(self, with_jac, target):
        o = self.options
        self._kernel_rows(self.body, self._frame, self.knn_out.indices, self.num_points,
                          o.w_data_to_body / max(self.num_points, 1), o.w_body_to_data / self.V,
                          self._w_kp / 25.0, o.keypoint_min_confidence, o.w_joint_limit,
                          self._w_rot, o.w_shape, int(with_jac), int(self._rigid), target,
                          o.w_keypoint_depth)

    def evaluate_current(self, sigma):
        """E(x_cur) at σ into e_cur (rows and the full Jacobian at x_cur left in the scratch)."""
        if self._stats_pending:
            self._take_stats(self.stats.to_numpy(), self._frame)
        self._rigid = False
        self._set_scales(sigma)
        self._eval(self.x_cur, True, 0)

    def _fused_ok(self) -> bool:
        """The LM iteration runs as one launch: ``fused`` on, the exhaustive scan chosen and its
        self-check passed."""
        return self.fused and self.exhaustive_nearest and self.nearest.works()

    def iterate(self, sigma):
        """One LM iteration at robust scale σ (metres); launches only (one, with ``fused`` and
        the exhaustive nearest scan: ``_kernel_iterate``; plus one at a stage's start).

        The first iteration of a stage (``run_stage``, ``track``, after ``prepare``) evaluates
        the rows at x_cur; every iteration then reweights the current rows at σ, solves, and
        evaluates the trial with its Jacobian into the other buffer, which an accepted step makes
        the current one: the body is posed, and its nearest vertices found, once an iteration."""
        if self._fused_ok():
            if self.block_solve and not block_solve_works(self.U):
                self.block_solve = False
            o = self.options
            params = (float(o.w_data_to_body), float(o.w_body_to_data / self.V), float(self._w_kp / 25.0),
                      float(o.keypoint_min_confidence), float(o.w_joint_limit), float(self._w_rot),
                      float(o.w_shape), float(o.w_keypoint_depth), float(o.keypoint_sigma_px),
                      1.0 if self.has_keypoints else 0.0,
                      float(o.occlusion_margin) if o.occlusion_margin > 0 else 1e9)
            if params != self._fused_params_host:
                self.fused_params.from_numpy(np.asarray(params, np.float64))
                self._fused_params_host = params
            args = (self.body, self._frame, bool(self._rigid), self.model.num_vertices, float(sigma))
            if self._need_eval:
                self._kernel_eval_current(*args)
                self._need_eval = False
            self._kernel_iterate(*args)
            return
        if self._stats_pending:
            self._take_stats(self.stats.to_numpy(), self._frame)
        self._set_scales(sigma)
        if self._need_eval:
            self._eval(self.x_cur, True, 0)
            self._need_eval = False
        o = self.options
        self._kernel_reweight(o.w_data_to_body / max(self.num_points, 1), o.w_body_to_data / self.V, float(sigma))
        self._kernel_normal_equations(self.num_points)
        self._solve()
        self._eval(self.x_trial, True, 1)
        self._kernel_accept()

    def fit(self, frame, keypoints=None, use_mask=None, start=None) -> BodyFitResult:
        """Fit the body to a preprocessed ``frame``; ``keypoints`` (25, 3) BODY_25 pixels or None.

        ``start``: an extra hypothesis x (U,) = (θ, β, t), e.g. the last well-tracked body
        (a reinitialisation warm-started from it); it runs first, as ``("previous", 0.0)``."""
        o = self.options
        self._frame = frame
        self.prepare(frame, use_mask=use_mask, keypoints=keypoints)
        s_coarse = self._sigmas(o.sigma_start, o.sigma_mid, o.coarse_iterations)
        s_fine = self._sigmas(o.sigma_mid, o.sigma_end, o.fine_iterations)
        s_rigid = [o.sigma_start] * o.rigid_iterations
        results = {}
        states = {}
        hyps = o.hypotheses()
        if start is not None:
            start = np.asarray(start, np.float64).reshape(-1)
            if start.shape != (self.U,) or not np.all(np.isfinite(start)):
                raise ValueError(f"BodyFitter.fit: start must be {self.U} finite values (θ, β, t)")
            hyps = [PREVIOUS] + hyps
        x_kp = self.keypoint_hypothesis(keypoints) if keypoints is not None and o.keypoint_hypothesis else None
        if x_kp is not None:
            hyps = [KEYPOINTS] + hyps
        for hyp in hyps:
            if hyp == PREVIOUS:
                x0 = start.copy()
            elif hyp == KEYPOINTS:
                x0 = x_kp
            else:
                x0 = self.hypothesis_params(*hyp)
            if o.rigid_iterations:
                x0, _, _ = self.run_stage(x0, o.rigid_iterations, s_rigid, rigid=True)
            x, e, _ = self.run_stage(x0, o.coarse_iterations, s_coarse or [o.sigma_mid])
            results[hyp] = e
            states[hyp] = x
        best = sorted(results, key=lambda h: results[h])[: o.keep_best]
        final = {}
        for hyp in best:
            x, e, _ = self.run_stage(states[hyp], o.fine_iterations, s_fine or [o.sigma_end],
                                     keypoint_weight=o.w_keypoints_fine)
            results[hyp] = e
            final[hyp] = (x, e)
        chosen = min(final, key=lambda h: final[h][1])
        x, e = final[chosen]
        K, B = self.K, self.B
        return BodyFitResult(betas=x[3 * K: 3 * K + B].copy(), pose=x[: 3 * K].copy(),
                             trans=x[3 * K + B:].copy(), residual=float(e), hypothesis=chosen,
                             residuals=dict(results), points=self.num_points)

    def predict(self, previous, before) -> np.ndarray:
        """x (U,) one frame on from ``before`` → ``previous`` (each x = (θ, β, t)): every joint's
        rotation and the translation moved on by ``track_prediction`` of their last motion
        (rotations composed, not axis-angle vectors extrapolated); β as in ``previous``."""
        from scipy.spatial.transform import Rotation

        a = float(self.options.track_prediction)
        x1 = np.asarray(previous, np.float64).reshape(-1).copy()
        if a == 0.0 or before is None:
            return x1
        x0 = np.asarray(before, np.float64).reshape(-1)
        K, B = self.K, self.B
        r1 = Rotation.from_rotvec(x1[: 3 * K].reshape(K, 3))
        r0 = Rotation.from_rotvec(x0[: 3 * K].reshape(K, 3))
        x1[: 3 * K] = (Rotation.from_rotvec(a * (r1 * r0.inv()).as_rotvec()) * r1).as_rotvec().reshape(-1)
        x1[3 * K + B:] += a * (x1[3 * K + B:] - x0[3 * K + B:])
        return x1

    def _temporal_target(self, x0) -> np.ndarray:
        """(K, 3) axis-angle radians: the temporal rows' target of ``track`` from its start x0 —
        x0's joint rotations, each turned ``track_relax`` of the way to the relaxed pose; the
        root's row is 0 (the root has no temporal row)."""
        K = self.K
        mean = np.asarray(x0, np.float64)[: 3 * K].reshape(K, 3).copy()
        a = float(self.options.track_relax) * self.relax_fractions()
        if np.any(a > 0.0):
            from scipy.spatial.transform import Rotation

            rp = Rotation.from_rotvec(mean)
            rr = Rotation.from_rotvec(np.asarray(self.prior_mean, np.float64).reshape(K, 3))
            mean = (Rotation.from_rotvec(a[:, None] * (rr * rp.inv()).as_rotvec()) * rp).as_rotvec()
        mean[0] = 0.0
        return mean

    def relax_fractions(self, seen_full: float = TRACK_SEEN_FULL) -> np.ndarray:
        """(K,) in [0, 1]: how hidden each joint is, 1 − s_j / ``seen_full`` clipped (s_j =
        ``joint_seen``; ``track_relax`` uses TRACK_SEEN_FULL); 0 for every joint before a
        ``track`` measured them."""
        if self.joint_seen is None:
            return np.zeros(self.K)
        return np.clip(1.0 - np.asarray(self.joint_seen, np.float64) / float(seen_full), 0.0, 1.0)

    def track(self, frame, previous, keypoints=None, use_mask=None, iterations=None, before=None) -> BodyFitResult:
        """The body in a preprocessed ``frame``, warm-started from the previous frame's.

        ``previous``: x (U,) = (θ (3K), β (B), t (3)) of the last frame (``BodyFitResult``'s
        pose, betas, trans stacked). One LM stage of ``track_iterations`` (or ``iterations``)
        over θ and t (β too with ``track_shape``) on the objective of ``fit``, its robust scale
        falling from ``track_sigma_start`` to ``sigma_end``; keypoints, when given, weigh
        ``w_keypoints_fine``. ``before``: x of the frame before ``previous`` (None: none), for the
        constant-velocity start of ``predict``. ``residual`` is the objective at ``sigma_end``
        (comparable with ``fit``'s). Raises ValueError as ``prepare`` does (no person in the
        frame), or on a malformed ``previous`` / ``before``.

        ``track_launch`` then ``track_result``: the same, with the host free between the two (the
        launches queued, nothing read until ``track_result``)."""
        self.track_launch(frame, previous, keypoints=keypoints, use_mask=use_mask, iterations=iterations,
                          before=before)
        return self.track_result()

    def track_launch(self, frame, previous, keypoints=None, use_mask=None, iterations=None, before=None) -> None:
        """``track``'s launches (its one upload included), reading nothing where the LM runs as
        one launch an iteration (``fused``; else the point statistics are read here). The result
        waits on the device for ``track_result``; other work may be queued in between, as long
        as it leaves the body's fields, the frame's depth, vertex and foreground maps and this
        fitter's fields alone. Raises what ``track`` raises before its launches (a malformed
        ``previous`` / ``before``; without ``fused``, too few person points)."""
        self._track_pending = None
        o = self.options
        x0 = np.asarray(previous, np.float64).reshape(-1)
        for name, v in (("previous", x0), ("before", before)):
            if v is not None and (np.shape(v) != (self.U,) or not np.all(np.isfinite(v))):
                raise ValueError(f"BodyFitter.track: {name} must be {self.U} finite values (θ, β, t)")
        x0 = self.predict(x0, before)
        n = int(o.track_iterations if iterations is None else iterations)
        kp = self._keypoint_array(keypoints)
        K = self.K
        mean = self._temporal_target(x0)
        # one upload (x0, active, the temporal rows' target, keypoints), then launches only
        # until the one read of the result
        scale = np.ones(K)
        if o.track_hidden_temporal != 1.0 and self.joint_seen is not None:
            scale += (o.track_hidden_temporal - 1.0) * self.relax_fractions(o.track_hidden_seen_full)
        staged = self._stage_in.put(np.concatenate([x0, self._active_mask(False, not o.track_shape),
                                                    mean.reshape(-1), kp.reshape(-1).astype(np.float64), scale]))
        self._need_eval = True
        self._w_rot = o.w_track_temporal
        self._rigid = False
        self._w_kp = o.w_keypoints_fine
        defer = self._fused_ok()                  # the point statistics come with the result
        seen = bool(o.track_relax > 0.0 or o.track_hidden_temporal != 1.0)   # their only users
        try:
            self.prepare(frame, use_mask=use_mask, keypoints=keypoints, _uploaded=True, _defer=defer,
                         _stage=(staged, self.options.lm_lambda))
            sig = self._sigmas(o.track_sigma_start, o.sigma_end, n)
            for it in range(n):
                self.iterate(float(sig[it]))
            if n == 0:
                self.evaluate_current(o.sigma_end)
            self._kernel_finish(self.body, self._frame, float(o.keypoint_min_confidence), seen)
        except BaseException:
            self._kernel_restore_rot_mean()
            raise
        finally:
            self._w_rot = o.w_small_rotation
        self._track_pending = (np.asarray(previous, np.float64).reshape(-1).copy(), frame, seen)

    @property
    def track_pending(self) -> bool:
        """A ``track_launch`` waits for its ``track_result``."""
        return self._track_pending is not None

    def track_result(self) -> BodyFitResult:
        """The last ``track_launch``'s result (one host read); ValueError (too few person points:
        the body fields back at ``previous``) as ``track``. RuntimeError without a launch."""
        pending = self._track_pending
        if pending is None:
            raise RuntimeError("BodyFitter.track_result: no track_launch is waiting for its result")
        self._track_pending = None
        previous, frame, seen = pending
        K, B = self.K, self.B
        out = self.packed.to_numpy()
        if self._stats_pending:
            try:
                self._take_stats(out[self.U + 3: self.U + 9], frame)
            except ValueError:                    # no person: the body fields back at `previous`
                self.x_cur.from_numpy(previous)
                pose_from_vector(self.body, self.x_cur)
                raise
        x, e = out[: self.U].copy(), float(out[self.U])
        self.joint_seen = out[self.U + 9: self.U + 9 + self.K].copy() if seen else None
        kp_err = float(out[self.U + 2]) * self._kp_scale if self.has_keypoints else 0.0
        return BodyFitResult(betas=x[3 * K: 3 * K + B].copy(), pose=x[: 3 * K].copy(),
                             trans=x[3 * K + B:].copy(), residual=e, hypothesis=PREVIOUS,
                             residuals={PREVIOUS: e}, points=self.num_points, keypoint_error=kp_err)

    def keypoint_error(self) -> float:
        """The largest image-plane distance between a seen keypoint of the last ``prepare`` and
        its joint (or vertex) of the body as the model's fields are posed now, in metres at the
        person's depth (pixels × mean depth / f); 0 without seen keypoints. One small read."""
        if not self.has_keypoints:
            return 0.0
        self._kernel_keypoint_error(self.body, self._frame, float(self.options.keypoint_min_confidence))
        return float(self.kp_err[None]) * self._kp_scale

    # ---- inspection (tests) ----------------------------------------------------------------
    def rows_numpy(self) -> dict:
        """Residuals, weights, energies (R,) and the Jacobian (R, U) of the current buffer (the
        last ``evaluate_current``'s, or the point the last iteration left as x_cur)."""
        b, R, U = int(self.cur[None]), self.R, self.U
        return {"res": self.res.to_numpy()[b * R: (b + 1) * R], "wgt": self.wgt.to_numpy()[b * R: (b + 1) * R],
                "row_e": self.row_e.to_numpy()[b * R: (b + 1) * R],
                "jac": self.jac.to_numpy()[b * U: (b + 1) * U].T, "knn": self.knn_out.indices.to_numpy()[:, 0],
                "P": self.num_points, "V": self.V, "P_cap": self.P_cap}

    # =========================================================================== kernels
    @ti.kernel
    def _kernel_copy_mask(self, frame: ti.template()):
        self._func_copy_mask(frame)

    @ti.func
    def _func_copy_mask(self, frame: ti.template()):
        for i, j in self.person:
            self.person[i, j] = frame.foreground[i, j]

    @ti.kernel
    def _kernel_keypoint_zmax(self, frame: ti.template(), on: ti.i32, rad: ti.i32, min_conf: ti.f32,
                              margin: ti.f32):
        self._func_keypoint_zmax(frame, on, rad, min_conf, margin)

    @ti.func
    def _func_keypoint_zmax(self, frame: ti.template(), on, rad, min_conf, margin):
        """``kp_zmax``: per seen keypoint, the median depth of the person pixels with a surface in
        the (2 rad + 1)² window around it (numpy's median: the mean of the two middle values
        for an even count, ranks by (depth, pixel)) plus its ``kp_behind`` plus ``margin``; 0
        where unseen, off the image or without such pixels, and everywhere when ``on`` is 0.
        One thread per (keypoint, window pixel) finds that pixel's rank (a thread per keypoint
        ranking its whole window took 0.9 ms a frame on an H200)."""
        side = 2 * rad + 1
        for k in range(25):
            n = 0
            obs = self.kp_obs[k]
            if on != 0 and obs[2] >= min_conf:
                u = ti.cast(ti.round(obs[0]), ti.i32)
                v = ti.cast(ti.round(obs[1]), ti.i32)
                for a in range(side * side):
                    i, j = v - rad + a // side, u - rad + a % side
                    if 0 <= i and i < self.height and 0 <= j and j < self.width:
                        if self._func_zmax_pixel(frame, i, j):
                            n += 1
            self._kp_n[k] = n
            self._kp_mid[k] = ti.Vector([0.0, 0.0])
        for k, a in ti.ndrange(25, side * side):
            n = self._kp_n[k]
            if n > 0:
                obs = self.kp_obs[k]
                u = ti.cast(ti.round(obs[0]), ti.i32)
                v = ti.cast(ti.round(obs[1]), ti.i32)
                i, j = v - rad + a // side, u - rad + a % side
                if 0 <= i and i < self.height and 0 <= j and j < self.width:
                    if self._func_zmax_pixel(frame, i, j):
                        za = frame.vertex[i, j][2]
                        rank = 0
                        for b in range(side * side):
                            i2, j2 = v - rad + b // side, u - rad + b % side
                            if 0 <= i2 and i2 < self.height and 0 <= j2 and j2 < self.width:
                                if self._func_zmax_pixel(frame, i2, j2):
                                    zb = frame.vertex[i2, j2][2]
                                    if zb < za or (zb == za and i2 * self.width + j2 < i * self.width + j):
                                        rank += 1
                        # ranks are distinct: one thread writes each middle value
                        if rank == (n - 1) // 2:
                            self._kp_mid[k][0] = za
                        if rank == n // 2:
                            self._kp_mid[k][1] = za
        for k in range(25):
            out = 0.0
            if self._kp_n[k] > 0:
                out = 0.5 * (self._kp_mid[k][0] + self._kp_mid[k][1]) + self.kp_behind[k] + margin
            self.kp_zmax[k] = out

    @ti.func
    def _func_keypoint_point(self, body: ti.template(), k):
        """BODY_25 point k's body point: (X, 1 if mapped, joint or vertex index, 1.0 for a joint
        / 2.0 for a vertex — the row kernel's ``sign`` marker)."""
        jt = self.kp_joint[k]
        vt = self.kp_vertex[k]
        X = ti.Vector([0.0, 0.0, 1.0])
        ok = 0
        idx = jt
        mark = 1.0
        if jt >= 0:
            X = body.joints[jt]
            ok = 1
        elif vt >= 0:
            X = body.vertices[vt]
            ok = 1
            idx = vt
            mark = 2.0
        return X, ok, idx, mark

    @ti.kernel
    def _kernel_keypoint_error(self, body: ti.template(), frame: ti.template(), min_conf: ti.f32):
        self._func_keypoint_error(body, frame, min_conf)

    @ti.func
    def _func_keypoint_error(self, body: ti.template(), frame: ti.template(), min_conf):
        intr = frame.intrinsics[None]
        self.kp_err[None] = 0.0
        for k in range(25):
            obs = self.kp_obs[k]
            X, ok, _i, _m = self._func_keypoint_point(body, k)
            if obs[2] >= min_conf and ok == 1:
                if X[2] > _MIN_Z:
                    du = intr[0] * X[0] / X[2] + intr[2] - obs[0]
                    dv = intr[1] * X[1] / X[2] + intr[3] - obs[1]
                    ti.atomic_max(self.kp_err[None], ti.sqrt(du * du + dv * dv))

    @ti.func
    def _func_zmax_pixel(self, frame: ti.template(), i, j):
        z = frame.vertex[i, j][2]
        return self.person[i, j] != 0 and z > 0.0 and z == z and z < 1e30

    @ti.kernel
    def _kernel_copy_segmentation(self):
        for i, j in self.person:
            self.person[i, j] = self.segmenter.person[i, j]

    @ti.kernel
    def _kernel_collect(self, frame: ti.template(), s0: ti.i32):
        self._func_collect(frame, s0)

    @ti.kernel
    def _kernel_track_begin(self, stage_in: ti.types.ndarray(dtype=ti.f64, ndim=1), lam: ti.f64,
                            frame: ti.template(), on: ti.i32, rad: ti.i32, min_conf: ti.f32, margin: ti.f32,
                            s0: ti.i32):
        """``track``'s start with a given mask, in one launch: ``_kernel_stage_in``, then
        ``prepare``'s ``_kernel_copy_mask``, ``_kernel_keypoint_zmax`` and ``_kernel_collect`` (their
        tasks in the same order as the four launches')."""
        self._func_stage_in(stage_in, lam)
        self._func_copy_mask(frame)
        self._func_keypoint_zmax(frame, on, rad, min_conf, margin)
        self._func_collect(frame, s0)

    @ti.func
    def _func_collect(self, frame: ti.template(), s0):
        """The person points at the smallest candidate stride (s0 + ``STRIDE_STEPS``) whose count
        fits P_cap (else the largest), compacted in row order, and their statistics."""
        H, W = self.height, self.width
        NS = ti.static(len(STRIDE_STEPS))
        for k in range(NS):
            self.stride_total[k] = 0
        for k, i in ti.ndrange(NS, H):
            st = s0 + self.stride_steps[k]
            c = 0
            if i % st == 0:
                for jj in range((W + st - 1) // st):
                    if self.person[i, jj * st] != 0:
                        c += 1
            self.stride_count[k, i] = c
            ti.atomic_add(self.stride_total[k], c)
        for _ in range(1):
            pick = NS - 1
            for kk in range(NS):               # descending: ends at the smallest that fits
                k = NS - 1 - kk
                if self.stride_total[k] <= self.P_cap:
                    pick = k
            self.stride_used[None] = s0 + self.stride_steps[pick]
            acc = 0
            for i in range(H):
                self.row_offset[i] = acc
                acc += self.stride_count[pick, i]
            self.n_points[None] = acc
        for i in range(H):
            stride = self.stride_used[None]
            if i % stride == 0:
                o = self.row_offset[i]
                for jj in range((W + stride - 1) // stride):
                    j = jj * stride
                    if self.person[i, j] != 0:
                        if o < self.P_cap:
                            self.points[o] = frame.vertex[i, j]
                        o += 1
        for lane in range(_LANES):
            acc = ti.Vector([0.0, 0.0, 0.0, 0.0], dt=ti.f64)
            n = ti.min(self.n_points[None], self.P_cap)
            for s in range((n - lane + _LANES - 1) // _LANES):
                p = self.points[lane + s * _LANES]
                acc += ti.Vector([p[0], p[1], p[2], 1.0], dt=ti.f64)
            self._lane_v[lane] = acc
        for _ in range(1):
            acc = ti.Vector([0.0, 0.0, 0.0, 0.0], dt=ti.f64)
            for lane in range(_LANES):
                acc += self._lane_v[lane]
            m = ti.max(acc[3], 1.0)
            self.stats[None] = ti.Vector([acc[0] / m, acc[1] / m, acc[2] / m, acc[3],
                                          ti.cast(self.n_points[None], ti.f64),
                                          ti.cast(self.stride_used[None], ti.f64)], dt=ti.f32)

    @ti.func
    def _func_gm(self, r, sigma):
        """(energy σ²r²/(r²+σ²), IRLS weight (σ²/(r²+σ²))²) of Geman–McClure."""
        s2 = sigma * sigma
        d = r * r + s2
        return s2 * r * r / d, (s2 / d) * (s2 / d)

    @ti.kernel
    def _kernel_rows(self, body: ti.template(), frame: ti.template(), nn: ti.template(), n_pts: ti.i32,
                     c_d2b: ti.f32, c_b2d: ti.f32, c_kp: ti.f32, kp_min_conf: ti.f32, c_lim: ti.f32,
                     c_small: ti.f32, c_shape: ti.f32, with_jac: ti.i32, rigid: ti.i32, target: ti.i32,
                     c_kpd: ti.f32):
        self._func_rows(body, frame, nn, n_pts, c_d2b, c_b2d, c_kp, kp_min_conf, c_lim, c_small, c_shape,
                        with_jac, rigid, target, c_kpd, self.scales[None])

    @ti.func
    def _func_rows(self, body: ti.template(), frame: ti.template(), nn: ti.template(), n_pts, c_d2b, c_b2d,
                   c_kp, kp_min_conf, c_lim, c_small, c_shape, with_jac, rigid, target, c_kpd, sc):
        """The rows, their IRLS weights and energies, the Jacobian (``with_jac``) and their sum
        into E(x_cur) (``target`` 0: the current buffer) or E(x_trial) (1: the other buffer);
        ``sc`` the 5 scales of ``scales``. Top-level loops (the kernel's parallel tasks)."""
        K = ti.static(self.K)
        B = ti.static(self.B)
        U = ti.static(self.U)
        P = ti.static(self.P_cap)
        V = ti.static(self.V)
        base_kp = ti.static(self.P_cap + self.V)
        base_lim = ti.static(self.P_cap + self.V + self.n_kp_rows)
        base_small = ti.static(self.P_cap + self.V + self.n_kp_rows + 3 * self.K)
        base_shape = ti.static(self.P_cap + self.V + self.n_kp_rows + 6 * self.K)
        sigma = sc[0]
        intr = frame.intrinsics[None]
        fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
        # rigid stage: ∂x/∂θ_root,c = ω_c × (x − P_root) for every body point x, ω = J_l(θ_root) e_c
        Jl = ti_so3_left_jacobian(body.pose[0])
        p_root = body.joints[0]
        R = ti.static(self.R)
        for r in range(self.R):
            buf = self.cur[None]
            if target != 0:
                buf = 1 - buf
            res = 0.0
            w = 0.0
            e = 0.0
            cls = 0           # how w and e follow σ (``row_cls``)
            kind = 0          # 0 none, 1 vertex point-to-plane, 2 keypoint, 3 prior (own columns)
            vi = -1
            nrm = ti.Vector([0.0, 0.0, 0.0])
            pos = ti.Vector([0.0, 0.0, 0.0])
            sign = 1.0
            if r < P:
                if r < n_pts:
                    vi = nn[r][0]
                    if vi >= 0:
                        v = body.vertices[vi]
                        nrm = body.normals[vi]
                        pos = v
                        res = nrm.dot(self.points[r] - v)
                        ee, ww = self._func_gm(res, sigma)
                        e = c_d2b * ee
                        w = c_d2b * ww
                        cls = 1
                        sign = -1.0
                        kind = 1
            elif r < P + V:
                vi = self.sample[r - P]
                v = body.vertices[vi]
                facing, on_data, pi, pj = self._func_sample_pixel(frame, v, body.normals[vi], fx, fy, cx, cy)
                if facing == 1:
                    e = c_b2d * sigma * sigma
                    cls = 3
                    if on_data == 1:
                        q = frame.vertex[pi, pj]
                        if v[2] > q[2] + sc[4]:
                            e = 0.0               # behind the surface seen: occluded, free
                            cls = 0
                        else:
                            nrm = frame.normal[pi, pj]
                            pos = v
                            res = nrm.dot(v - q)
                            ee, ww = self._func_gm(res, sigma)
                            e = c_b2d * ee
                            w = c_b2d * ww
                            cls = 2
                            kind = 1
            elif r < base_lim:
                k = (r - base_kp) // 3
                axis = (r - base_kp) % 3
                obs = self.kp_obs[k]
                if axis == 2:
                    # one-sided depth row: a seen keypoint's joint is not hidden behind the
                    # surface seen at its pixel (plain square of the excess over kp_zmax)
                    zmax = self.kp_zmax[k]
                    if sc[3] > 0.5 and obs[2] >= kp_min_conf and zmax > 0.0:
                        X, ok, vk, sk = self._func_keypoint_point(body, k)
                        if ok == 1:
                            ex = ti.max(X[2] - zmax, 0.0)
                            res = ex
                            w = c_kpd * obs[2]
                            e = c_kpd * obs[2] * ex * ex
                            kind = 2
                            pos = X
                            nrm = ti.Vector([0.0, 0.0, 1.0])
                            if ex <= 0.0:
                                nrm = ti.Vector([0.0, 0.0, 0.0])
                            vi = vk
                            sign = sk
                elif sc[3] > 0.5 and obs[2] >= kp_min_conf:
                    X, ok, vk, sk = self._func_keypoint_point(body, k)
                    if ok == 1 and X[2] > _MIN_Z:
                        f = fx
                        c0 = cx
                        if axis == 1:
                            f = fy
                            c0 = cy
                        proj = f * X[axis] / X[2] + c0
                        res = sc[2] * (proj - obs[axis])
                        ee, ww = self._func_gm(res, sc[1])
                        e = c_kp * obs[2] * ee
                        w = c_kp * obs[2] * ww
                        kind = 2
                        pos = X
                        # d res / d X = s (f / z e_axis − f x_axis / z² e_z)
                        nrm = ti.Vector([0.0, 0.0, 0.0])
                        nrm[axis] = sc[2] * f / X[2]
                        nrm[2] = -sc[2] * f * X[axis] / (X[2] * X[2])
                        vi = vk
                        sign = sk            # 2 marks a vertex keypoint (vertex Jacobians)
            elif r < base_small:
                j = (r - base_lim) // 3
                a = (r - base_lim) % 3
                if self.lim_on[j] != 0:
                    Fm = self.lim_frame[j]
                    th = body.pose[j]
                    phi = Fm[a, 0] * th[0] + Fm[a, 1] * th[1] + Fm[a, 2] * th[2]
                    ex = ti.max(phi - self.lim_hi[j][a], 0.0) + ti.min(phi - self.lim_lo[j][a], 0.0)
                    res = ex
                    w = c_lim
                    e = c_lim * ex * ex
                    kind = 3
            elif r < base_shape:
                j = (r - base_small) // 3
                a = (r - base_small) % 3
                if j > 0:
                    res = body.pose[j][a] - self.rot_mean[j][a]
                    w = c_small * self.temporal_scale[j]
                    e = w * res * res
                    kind = 4
            else:
                bi = r - base_shape
                if bi < B:
                    res = body.betas[bi]
                    w = c_shape
                    e = c_shape * res * res
                    kind = 5
            self.res[buf * R + r] = res
            self.wgt[buf * R + r] = w
            self.row_e[buf * R + r] = e
            self.row_cls[buf * R + r] = cls
            if with_jac != 0:
                for q in range(U):
                    val = 0.0
                    if rigid != 0 and (kind == 1 or kind == 2) and q < 3 * K + B:
                        if q < 3:
                            e_c = ti.Vector([ti.cast(q == 0, ti.f32), ti.cast(q == 1, ti.f32),
                                             ti.cast(q == 2, ti.f32)])
                            om = Jl @ e_c
                            s_r = sign
                            if kind == 2:
                                s_r = 1.0
                            val = s_r * nrm.dot(om.cross(pos - p_root))
                    elif kind == 1:
                        if q < 3 * K:
                            val = sign * nrm.dot(body.jac_pose[q, vi])
                        elif q < 3 * K + B:
                            val = sign * nrm.dot(body.jac_betas[q - 3 * K, vi])
                        else:
                            val = sign * nrm[q - 3 * K - B]
                    elif kind == 2:
                        if sign > 1.5:
                            if q < 3 * K:
                                val = nrm.dot(body.jac_pose[q, vi])
                            elif q < 3 * K + B:
                                val = nrm.dot(body.jac_betas[q - 3 * K, vi])
                            else:
                                val = nrm[q - 3 * K - B]
                        else:
                            if q < 3 * K:
                                val = nrm.dot(body.jac_joints_pose[q, vi])
                            elif q < 3 * K + B:
                                val = nrm.dot(body.jac_joints_betas[q - 3 * K, vi])
                            else:
                                val = nrm[q - 3 * K - B]
                    elif kind == 3:
                        j = (r - base_lim) // 3
                        a = (r - base_lim) % 3
                        if q // 3 == j and res != 0.0:
                            val = self.lim_frame[j][a, q % 3]
                    elif kind == 4:
                        if q == r - base_small:
                            val = 1.0
                    elif kind == 5:
                        if q == 3 * K + (r - base_shape):
                            val = 1.0
                    self.jac[buf * U + q, r] = val
        self._func_sum_energy(target)

    @ti.func
    def _func_sum_energy(self, target):
        """Σ row_e of the current (``target`` 0) or the other buffer into e_cur or e_trial
        (float64, lane partial sums: two top-level loops)."""
        R = ti.static(self.R)
        for lane in range(_LANES):
            buf = self.cur[None]
            if target != 0:
                buf = 1 - buf
            acc = ti.cast(0.0, ti.f64)
            for s in range((self.R - lane + _LANES - 1) // _LANES):
                acc += ti.cast(self.row_e[buf * R + lane + s * _LANES], ti.f64)
            self._lane_e[lane] = acc
        for _ in range(1):
            acc = ti.cast(0.0, ti.f64)
            for lane in range(_LANES):
                acc += self._lane_e[lane]
            if target == 0:
                self.e_cur[None] = acc
            else:
                self.e_trial[None] = acc

    @ti.func
    def _func_reweight(self, c_d2b, c_b2d, sigma):
        """The current buffer's weights and energies at robust scale σ (from its residuals and
        ``row_cls``; the same expressions as ``_func_rows``'), then E(x_cur) into e_cur."""
        R = ti.static(self.R)
        for r in range(self.R):
            o = self.cur[None] * R + r
            cls = self.row_cls[o]
            if cls == 1 or cls == 2:
                c = c_d2b
                if cls == 2:
                    c = c_b2d
                ee, ww = self._func_gm(self.res[o], sigma)
                self.row_e[o] = c * ee
                self.wgt[o] = c * ww
            elif cls == 3:
                self.row_e[o] = c_b2d * sigma * sigma
        self._func_sum_energy(0)

    @ti.kernel
    def _kernel_reweight(self, c_d2b: ti.f32, c_b2d: ti.f32, sigma: ti.f32):
        self._func_reweight(c_d2b, c_b2d, sigma)

    @ti.kernel
    def _kernel_normal_equations(self, n_pts: ti.i32):
        self._func_normal_equations(n_pts)

    @ti.func
    def _func_normal_equations(self, n_pts):
        """JᵀWJ and JᵀWr over the live rows: the n_pts point rows, then every row from P_cap on.

        On CUDA each (pair, lane) thread sums every ``NE_LANES``-th live row (a warp reads
        consecutive rows of two Jacobian columns), then one thread per pair adds its lanes; on
        the CPU one thread per pair runs down the contiguous rows (cache-friendly there). Float64
        sums in registers, no atomics."""
        P = ti.static(self.P_cap)
        R = ti.static(self.R)
        U = ti.static(self.U)
        L = ti.static(NE_LANES)
        n_live = n_pts + (R - P)
        if ti.static(self._ne_mode == "tiled"):
            BD = ti.static(NE_BLOCK if block_solve_available() else 1)
            ti_tiled_normal_equations(BD, NE_CHUNK, self._ne_tiles, self.n_pairs, U, self.pair_a, self.pair_b,
                                      self.active, self.wgt, self.jac, self.res, self.A_part, self.g_part, self.A,
                                      self.g, n_pts, P - n_pts, n_live, self.cur, R, self._tile_J, self._tile_w,
                                      self._tile_r)
        elif ti.static(self._ne_mode == "entry"):
            for p in range(self.n_pairs):
                ro = self.cur[None] * R
                jo = self.cur[None] * U
                a = self.pair_a[p]
                b = self.pair_b[p]
                acc = ti.cast(0.0, ti.f64)
                if self.active[a] != 0 and self.active[b] != 0:
                    for r in range(n_pts):
                        acc += ti.cast(self.wgt[ro + r] * self.jac[jo + a, r] * self.jac[jo + b, r], ti.f64)
                    for r in range(P, R):
                        acc += ti.cast(self.wgt[ro + r] * self.jac[jo + a, r] * self.jac[jo + b, r], ti.f64)
                self.A[a, b] = acc
                self.A[b, a] = acc
            for a in range(self.U):
                ro = self.cur[None] * R
                jo = self.cur[None] * U
                acc = ti.cast(0.0, ti.f64)
                if self.active[a] != 0:
                    for r in range(n_pts):
                        acc += ti.cast(self.wgt[ro + r] * self.jac[jo + a, r] * self.res[ro + r], ti.f64)
                    for r in range(P, R):
                        acc += ti.cast(self.wgt[ro + r] * self.jac[jo + a, r] * self.res[ro + r], ti.f64)
                self.g[a] = acc
        else:
            ti_lane_partial_sums(self.n_pairs, self.U, L, self.pair_a, self.pair_b, self.active, self.wgt, self.jac,
                                 self.res, self.A_part, self.g_part, n_pts, P - n_pts, n_live, self.cur, R)
            for p in range(self.n_pairs):
                a = self.pair_a[p]
                b = self.pair_b[p]
                acc = ti.cast(0.0, ti.f64)
                for lane in range(L):
                    acc += self.A_part[p * L + lane]
                self.A[a, b] = acc
                self.A[b, a] = acc
            for a in range(self.U):
                acc = ti.cast(0.0, ti.f64)
                for lane in range(L):
                    acc += self.g_part[a * L + lane]
                self.g[a] = acc

    def _solve(self):
        """Damped Cholesky solve of (A + λ diag(A)) δ = −g into x_trial: by one CUDA thread block
        on the GPU once ``block_solve_works`` vouched for it, else in one thread
        (``solvers.dense_cholesky``)."""
        if self.block_solve and not block_solve_works(self.U):
            self.block_solve = False
        if self.block_solve:
            self._kernel_solve_block()
        else:
            self._kernel_solve()

    @ti.kernel
    def _kernel_solve_block(self):
        self._func_solve_block()

    @ti.func
    def _func_solve_block(self):
        U = ti.static(self.U)
        ti.loop_config(block_dim=SOLVE_BLOCK)
        for t in range(SOLVE_BLOCK):
            lam = self.lam[None]
            ok = ti_block_masked_cholesky_solve(t, SOLVE_BLOCK, self.A, self.g, self.active, self.L,
                                                self.delta, U, lam, 0.0, 1e-12, self.solve_flag)
            i = t
            while i < U:
                step = ti.cast(0.0, ti.f64)
                if ok == 1 and self.active[i] != 0:
                    step = self.delta[i]
                self.x_trial[i] = self.x_cur[i] + step
                i += SOLVE_BLOCK
            if t == 0:
                self.solve_ok[None] = ok

    @ti.kernel
    def _kernel_solve(self):
        self._func_solve()

    @ti.func
    def _func_solve(self):
        U = ti.static(self.U)
        for _ in range(1):
            lam = self.lam[None]
            ok = ti_masked_cholesky_solve(self.A, self.g, self.active, self.L, self.delta, U, lam, 0.0, 1e-12)
            for i in range(U):
                step = ti.cast(0.0, ti.f64)
                if ok == 1 and self.active[i] != 0:
                    step = self.delta[i]
                self.x_trial[i] = self.x_cur[i] + step
            self.solve_ok[None] = ok

    @ti.kernel
    def _kernel_accept(self):
        self._func_accept()

    @ti.func
    def _func_accept(self):
        for _ in range(1):
            if self.solve_ok[None] == 1 and self.e_trial[None] < self.e_cur[None]:
                for i in range(self.U):
                    self.x_cur[i] = self.x_trial[i]
                self.e_cur[None] = self.e_trial[None]
                self.cur[None] = 1 - self.cur[None]          # the trial's rows are the current ones
                self.lam[None] = ti.max(self.lam[None] / 3.0, 1e-9)
                self.accepted[None] += 1
            else:
                self.lam[None] = ti.min(self.lam[None] * 4.0, 1e9)

    @ti.kernel
    def _kernel_iterate(self, body: ti.template(), frame: ti.template(), rigid: ti.template(),
                        n_vertices: ti.i32, sigma: ti.f32):
        """One LM iteration in one launch (``iterate`` with the exhaustive nearest scan): the
        current rows reweighted at σ, normal equations, the damped solve into x_trial, the body at
        x_trial with its Jacobians, nearest vertices, its rows into the other buffer, and the
        step's acceptance — each stage the same code as the separate kernels', as this kernel's
        tasks. The point count and the keypoint scale (mean depth / f) come from ``prepare``'s
        fields, not the host, the weights from ``fused_params``."""
        n_pts, c_d2b, sc, c_b2d, c_kp, kp_min_conf, c_lim, c_small, c_shape, c_kpd = \
            self._func_fused_scalars(frame, sigma)
        self._func_reweight(c_d2b, c_b2d, sigma)
        self._func_normal_equations(n_pts)
        if ti.static(self.block_solve):
            self._func_solve_block()
        else:
            self._func_solve()
        ti_pose_from_vector(body, self.x_trial, ti.static(not rigid))
        self.nearest.func_query(body.vertices, n_vertices, self.points, n_pts, self.knn_out.indices)
        self._func_rows(body, frame, self.knn_out.indices, n_pts, c_d2b, c_b2d, c_kp, kp_min_conf, c_lim, c_small,
                        c_shape, 1, ti.static(1 if rigid else 0), 1, c_kpd, sc)
        self._func_accept()

    @ti.func
    def _func_fused_scalars(self, frame: ti.template(), sigma):
        """The one-launch kernels' point count, data → body weight c_d2b, the 5 scales of
        ``scales`` (from ``prepare``'s fields, in float64, then rounded, as the host computes
        them for the separate kernels) and the other weights of ``fused_params`` as float32:
        c_b2d, c_kp, kp_min_conf, c_lim, c_small, c_shape, c_kpd (the order of the kernels'
        former arguments; a top-level stretch, so the caller's first serial task)."""
        P = ti.static(self.fused_params)
        w_d2b = P[0]
        kp_sigma_px = P[8]
        kp_on = ti.cast(P[9], ti.f32)
        occlusion = ti.cast(P[10], ti.f32)
        n_pts = ti.min(self.n_points[None], self.P_cap)
        c_d2b = ti.cast(w_d2b / ti.max(ti.cast(n_pts, ti.f64), 1.0), ti.f32)
        kp_scale64 = ti.cast(self.stats[None][2], ti.f64) / ti.cast(frame.intrinsics[None][0], ti.f64)
        sc = ti.Vector([sigma, ti.cast(kp_sigma_px * kp_scale64, ti.f32), ti.cast(kp_scale64, ti.f32), kp_on,
                        occlusion])
        return (n_pts, c_d2b, sc, ti.cast(P[1], ti.f32), ti.cast(P[2], ti.f32), ti.cast(P[3], ti.f32),
                ti.cast(P[4], ti.f32), ti.cast(P[5], ti.f32), ti.cast(P[6], ti.f32), ti.cast(P[7], ti.f32))

    @ti.kernel
    def _kernel_eval_current(self, body: ti.template(), frame: ti.template(), rigid: ti.template(),
                             n_vertices: ti.i32, sigma: ti.f32):
        """A stage's first evaluation in one launch (``_kernel_iterate``'s companion): the body
        at x_cur with its Jacobians, nearest vertices and its rows into the current buffer."""
        n_pts, c_d2b, sc, c_b2d, c_kp, kp_min_conf, c_lim, c_small, c_shape, c_kpd = \
            self._func_fused_scalars(frame, sigma)
        ti_pose_from_vector(body, self.x_cur, ti.static(not rigid))
        self.nearest.func_query(body.vertices, n_vertices, self.points, n_pts, self.knn_out.indices)
        self._func_rows(body, frame, self.knn_out.indices, n_pts, c_d2b, c_b2d, c_kp, kp_min_conf, c_lim, c_small,
                        c_shape, 1, ti.static(1 if rigid else 0), 0, c_kpd, sc)

    @ti.kernel
    def _kernel_stage_in(self, stage_in: ti.types.ndarray(dtype=ti.f64, ndim=1), lam: ti.f64):
        """Unpack ``stage_in`` (x0, active, the temporal rows' target, keypoints: ``track``'s one
        upload, staged by ``fields.staging`` on CUDA) and reset the LM state."""
        self._func_stage_in(stage_in, lam)

    @ti.func
    def _func_stage_in(self, stage_in: ti.template(), lam):
        """``_kernel_stage_in``'s body (top-level loops)."""
        U = ti.static(self.U)
        K = ti.static(self.K)
        for i in range(U):
            self.x_cur[i] = stage_in[i]
            self.active[i] = ti.cast(stage_in[U + i], ti.i32)
        for j in range(K):
            o = 2 * U + 3 * j
            self.rot_mean[j] = ti.Vector([stage_in[o], stage_in[o + 1], stage_in[o + 2]], dt=ti.f32)
        for k in range(25):
            o = 2 * U + 3 * K + 3 * k
            self.kp_obs[k] = ti.Vector([stage_in[o], stage_in[o + 1], stage_in[o + 2]], dt=ti.f32)
        for j in range(K):
            self.temporal_scale[j] = ti.cast(stage_in[2 * U + 3 * K + 75 + j], ti.f32)
        for _ in range(1):
            self._func_reset_lm(lam)

    @ti.func
    def _func_restore_rot_mean(self):
        for j in range(self.K):
            self.rot_mean[j] = self.prior_mean_f[j]
            self.temporal_scale[j] = 1.0

    @ti.kernel
    def _kernel_restore_rot_mean(self):
        self._func_restore_rot_mean()

    @ti.kernel
    def _kernel_finish(self, body: ti.template(), frame: ti.template(), min_conf: ti.f32, seen: ti.template()):
        """``track``'s end in one launch: the body posed at x_cur, the keypoint error there, the
        small-rotation rows' own target back, and the packed result (x, E, steps, error px; with
        ``seen``, a compile-time flag, each joint's seen fraction too)."""
        ti_pose_from_vector(body, self.x_cur, False)
        self._func_keypoint_error(body, frame, min_conf)
        self._func_restore_rot_mean()
        self._func_pack()
        for _ in range(1):
            self.packed[self.U + 2] = ti.cast(self.kp_err[None], ti.f64)
            st = self.stats[None]
            for c in ti.static(range(6)):
                self.packed[self.U + 3 + c] = ti.cast(st[c], ti.f64)
        if ti.static(seen):
            self._func_joint_seen(body, frame)

    @ti.func
    def _func_joint_seen(self, body: ti.template(), frame: ti.template()):
        """``joint_seen`` of the body as posed: per joint, the skinning weight of the body samples
        that face the camera and project onto a person pixel whose surface lies within
        TRACK_SEEN_GATE_M of them along its normal (not occluded, not off the data), over the
        weight of all its samples, into ``packed[U + 9 + j]`` (a joint without samples: its
        parent's). Three top-level loops."""
        K = ti.static(self.K)
        S = ti.static(body.max_influences)
        for j in range(K):
            self._seen_w[0, j] = 0.0
            self._seen_w[1, j] = 0.0
        intr = frame.intrinsics[None]
        fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
        for r in range(self.V):
            vi = self.sample[r]
            v = body.vertices[vi]
            _, on_data, pi, pj = self._func_sample_pixel(frame, v, body.normals[vi], fx, fy, cx, cy)
            seen = 0
            if on_data == 1 and ti.abs(frame.normal[pi, pj].dot(v - frame.vertex[pi, pj])) <= TRACK_SEEN_GATE_M:
                seen = 1
            for k in ti.static(range(S)):
                j = body.skin_joint[k, vi]
                if j >= 0:
                    w = body.skin_weight[k, vi]
                    ti.atomic_add(self._seen_w[1, j], w)
                    if seen == 1:
                        ti.atomic_add(self._seen_w[0, j], w)
        # serial, parents first: a joint without samples (a finger end) takes its parent's
        ti.loop_config(serialize=True)
        for j in range(K):
            f = 1.0
            if self._seen_w[1, j] > 0.0:
                f = ti.cast(self._seen_w[0, j] / self._seen_w[1, j], ti.f64)
            else:
                p = body.parents[j]
                if 0 <= p < j:
                    f = self.packed[self.U + 9 + p]
            self.packed[self.U + 9 + j] = f

    @ti.func
    def _func_sample_pixel(self, frame: ti.template(), v, nb, fx, fy, cx, cy):
        """Where a body sample (position v, normal nb, camera frame) meets the data: (facing: it
        faces the camera in front of the camera plane; on_data: it also projects inside the image
        onto a person pixel with a surface; the pixel's row and column)."""
        facing = 0
        on_data = 0
        pi = 0
        pj = 0
        if nb.dot(v) < 0.0 and v[2] > _MIN_Z:
            facing = 1
            pj = ti.cast(ti.round(fx * v[0] / v[2] + cx), ti.i32)
            pi = ti.cast(ti.round(fy * v[1] / v[2] + cy), ti.i32)
            if 0 <= pi < self.height and 0 <= pj < self.width:
                if self.person[pi, pj] != 0 and frame.valid[pi, pj] == PIXEL_SURFEL:
                    on_data = 1
        return facing, on_data, pi, pj

    @ti.func
    def _func_reset_lm(self, lam):
        self.lam[None] = lam
        self.accepted[None] = 0
        self.e_cur[None] = 1e30

    @ti.kernel
    def _kernel_reset_lm(self, lam: ti.f64):
        self._func_reset_lm(lam)

    @ti.func
    def _func_pack(self):
        """x_cur, E and the accepted steps into ``packed`` (two top-level loops)."""
        for i in range(self.U):
            self.packed[i] = self.x_cur[i]
        for _ in range(1):
            self.packed[self.U] = self.e_cur[None]
            self.packed[self.U + 1] = ti.cast(self.accepted[None], ti.f64)

    @ti.kernel
    def _kernel_pack(self):
        self._func_pack()
