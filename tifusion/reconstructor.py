"""``Reconstructor``: the surfel engine with the body — one call per depth frame.

``Reconstructor(config, model).process(frame)`` runs ``SurfelFusion`` (preprocessing, rigid ICP,
the warp-field solve, fusion, graph growth, reinitialisation) and keeps an SMPL-format body in
step with the fused surface:

1. first processed frame: the body is fitted to the frame's person points from several
   starting poses (``solvers.body_fit``: segmentation, rigid alignment, Levenberg–Marquardt over
   β, θ and the root translation, BODY_25 keypoints when the frame carries them), then the
   surfels are bound to it (``solvers.body_binding``: on-body / far-body flag, 4 nearest body
   vertices);
2. every later frame (``body_mode``, default "track"): θ and the root translation are fitted
   to the frame's person points warm-started from the last frame (``BodyFitter.track``: the
   first-frame objective, one LM stage, β held, started at a constant-velocity prediction,
   temporal rows holding unseen limbs); "refine"
   instead refines β, θ and t against the fused live on-body surfels (``solvers.body_refine``,
   E_shape), and "track+refine" does both; "joint" solves θ and the root translation inside
   the warp field's Gauss–Newton solve (``solvers.joint_motion``: E_bind between the on-body
   nodes, which the first frame samples on the body, and their body vertices; the body
   fitter's rows as the body layer), each frame starting from the body tracked alone. The
   rows fusion appended are bound to the body; after a reinitialisation of the surfel model
   every surfel is bound again.
3. quality monitor: after frames without a person, when a frame's tracking objective is
   above ``refit_factor`` × the median of the last ``REFIT_WINDOW`` tracked frames', or when a
   confident keypoint lies farther than ``pipeline.body_refit_keypoint_m`` from its tracked
   joint (``refit_keypoint_m``), the body is fitted again from the starting poses and from the
   last good body (status "reinitialised"). When such a refit leaves a keypoint still that far
   off (a wrong detection, a limb the depth cannot place), the keypoint trigger rests for
   ``REFIT_WINDOW`` frames.

Measured on the synthetic sequences (``benchmarks/eval_tracking.py``, BENCHMARKS.md), "track"
follows the body and "track+refine" drifts with the fused surface; "joint" is better on the CMU
walk and the squat and a little worse on the wave and the turn, so "track" is the default
(``pipeline.body_mode``).

Per-frame records (``body_records``): frame index, status (``"reinitialised"``: the body was
fitted from its starting poses; ``"tracked"``: refined from the previous frame; ``"skipped"``:
the engine skipped the frame, the body kept), β, θ (3K,), translation (3,), joints (K, 3) in
the camera frame of that frame, metres and radians. ``body_arrays()`` stacks them in the layout
of ``body.npz``.
"""

import logging
import os
import time

import numpy as np
import taichi as ti

from .config import Config

log = logging.getLogger("tifusion.reconstructor")

#: Tracking status values of the per-frame records (``body.npz`` ``status``).
STATUS_TRACKED = "tracked"
STATUS_REINITIALISED = "reinitialised"
STATUS_SKIPPED = "skipped"
#: ``body_mode`` values: "track" fits the body to each frame's person points warm-started from
#: the last frame (``BodyFitter.track``); "refine" refines it against the fused live surfels
#: (``BodyRefiner``); "track+refine" does both, in that order; "joint" solves θ and t inside the
#: warp field's Gauss–Newton solve (``solvers.joint_motion``), with on-body nodes sampled on the
#: body and bound to it.
BODY_MODES = ("track", "refine", "track+refine", "joint")
#: Tracked frames whose objectives the quality monitor's median is taken over.
REFIT_WINDOW = 10


def _model_of(model):
    from .body.model import SMPLModel

    if model is None or (isinstance(model, str) and model == "builtin"):
        return SMPLModel.builtin()
    if isinstance(model, SMPLModel):
        return model
    return SMPLModel.from_name(model)


class Reconstructor:
    """Surfel fusion plus the body (module docstring).

    Args:
        config: a ``tifusion.Config`` (default: the defaults).
        model: ``"builtin"``, a path of an SMPL-format model file, or an ``SMPLModel``.
        intrinsics: the sequence's ``tifusion.io.Intrinsics`` (or given at ``run``).
        body: False runs the surfel engine alone (no body records).
        fit_options / refine_options / binding_options: options of the three body solvers
            (``BodyFitOptions``, ``BodyRefineOptions``, ``BodyBindingOptions``); None takes the
            configuration's ``body_fit``, ``body_refine`` and ``body_binding`` sections.
        refit_factor: the objective trigger of the quality monitor (× the recent median).
        refit_keypoint_m: the keypoint trigger, metres (None: ``pipeline.body_refit_keypoint_m``;
            0 off).

    Attributes: ``engine`` (the ``SurfelFusion``: its ``surfels``, ``graph`` and ``frame``
    fields), ``model`` (the ``SMPLModel``; its ``fields`` hold the body posed at the last frame),
    ``body_records`` (list of per-frame dicts, see the module docstring).
    """

    def __init__(self, config: Config | None = None, model="builtin", intrinsics=None, body: bool = True,
                 fit_options=None, refine_options=None, binding_options=None, profile: bool = False,
                 body_mode: str | None = None, refit_factor: float = 3.0, refit_keypoint_m: float | None = None):
        from .surfel_fusion import SurfelFusion

        self.config = config or Config()
        if body_mode is None:
            body_mode = self.config.pipeline.body_mode
        if body_mode not in BODY_MODES:
            raise ValueError(f"Reconstructor: body_mode must be one of {BODY_MODES}, not {body_mode!r}")
        extra = (0, 0)
        self.use_body = bool(body)
        self.model = _model_of(model) if self.use_body else None
        if self.use_body and body_mode == "joint":
            from .solvers.joint_motion import body_block_rows

            m = body_block_rows(3 * self.model.num_joints + self.model.num_betas + 3)
            cap = int(self.config.capacity.nodes)
            extra = (m, m * min(cap, self.model.num_vertices) + m)
        if body:
            # The point grids of the graph builder and of the three body solvers (which share one,
            # solvers.knn.BODY_SOLVERS_GRID), created while SNode ids are low (see tifusion.fields.sparse:
            # sparse grids past the first 1024 ids corrupt the runtime).
            from .fields.hashgrid import PointHashGrid

            PointHashGrid.reserve(2)
        self.engine = SurfelFusion(self.config, intrinsics, profile=profile, solver_extra_rows=extra[0],
                                   solver_extra_pairs=extra[1])
        self._coupling = None
        self._early = None          # (host ms, error) of the body's launches inside the engine's frame
        #: the track modes launch the body's tracking inside the engine's frame (``process``);
        #: False: after it, as the synced stage timings do (``TIFUSION_BODY_EARLY=0``, read here:
        #: a benchmark's baseline).
        self.early_body = os.environ.get("TIFUSION_BODY_EARLY", "1") != "0"
        self._fit_options = fit_options
        self._refine_options = refine_options
        self._binding_options = binding_options
        self._fitter = self._refiner = self._binder = None
        #: how the body follows a frame (``BODY_MODES``)
        self.body_mode = body_mode
        #: a tracked frame whose objective exceeds this × the recent median is fitted again
        self.refit_factor = float(refit_factor)
        #: a tracked frame whose worst confident keypoint is off by more than this (metres in the
        #: image plane at the person's depth) is fitted again; 0 turns the test off
        self.refit_keypoint_m = float(self.config.pipeline.body_refit_keypoint_m if refit_keypoint_m is None
                                      else refit_keypoint_m)
        self.last_keypoint_error = None
        self.last_body_residual = None
        self._residuals = []
        self._x_before = None           # x of the frame before the last tracked one (the prediction)
        #: frames left in which the keypoint trigger rests (after a refit that did not bring the
        #: keypoints near the body: a wrong detection would otherwise refit every frame)
        self._kp_quiet = 0
        self.body_records = []
        #: (β (B,), θ (3K,), t (3,)) of the last fitted or refined body, float64, or None.
        self.body_params = None

    # ---- the engine's view ------------------------------------------------------------------
    @property
    def surfels(self):
        return self.engine.surfels

    @property
    def graph(self):
        return self.engine.graph

    @property
    def frame(self):
        return self.engine.frame

    @property
    def intrinsics(self):
        return self.engine.intrinsics

    @property
    def skipped(self):
        """(index, reason) of the frames the engine skipped."""
        return self.engine.skipped

    @property
    def reinit_log(self):
        """(frame, reason) of the engine's reinitialisations of the surfel model."""
        return self.engine.reinit_log

    @property
    def unexplained(self) -> float:
        return self.engine.unexplained

    @property
    def timings(self):
        return self.engine.timings

    def state_dict(self) -> dict:
        """The engine's ``state_dict()`` plus ``body``: ``mode``, ``params`` (``betas``, ``pose``,
        ``trans`` float64, or None before the first fit), ``records`` (``body_records``),
        ``residuals`` (the quality monitor's window) and ``last_residual``. The surfels' body
        binding (on-body flags, nearest body vertices and weights) is in the engine's surfels."""
        d = self.engine.state_dict()
        params = None
        if self.body_params is not None:
            b, p, tr = self.body_params
            params = {"betas": np.asarray(b, np.float64), "pose": np.asarray(p, np.float64),
                      "trans": np.asarray(tr, np.float64)}
        d["body"] = {"use_body": self.use_body, "mode": self.body_mode, "params": params,
                     "records": [dict(r) for r in self.body_records],
                     "residuals": [float(v) for v in self._residuals],
                     "x_before": None if self._x_before is None else np.asarray(self._x_before, np.float64),
                     "keypoint_quiet": int(self._kp_quiet),
                     "last_residual": None if self.last_body_residual is None else float(self.last_body_residual)}
        seen = None if self._fitter is None else self._fitter.joint_seen
        # the per-joint seen fractions of the last tracked frame (``body_fit.track_relax`` reads them)
        d["body"]["joint_seen"] = None if seen is None else np.asarray(seen, np.float64)
        if self._coupling is not None:
            # "joint": which nodes are bound to which body vertex (E_bind), and whether it is on
            d["body"]["node_body_vertex"] = self._binder.node_body_vertex.to_numpy()
            d["body"]["joint_attached"] = bool(self._coupling.attached)
        return d

    def load_state_dict(self, d: dict) -> None:
        """Restore a ``state_dict()``; afterwards ``process`` goes on as the saved reconstructor
        would. Raises ValueError (before changing anything) when the state is not one of a
        reconstructor with the same body setting, or as ``SurfelFusion.load_state_dict`` does."""
        from .surfel_fusion import state_mismatch

        body = d.get("body")
        if not isinstance(body, dict) or bool(body.get("use_body")) != self.use_body:
            raise ValueError("Reconstructor.load_state_dict: not the state of a reconstructor "
                             f"{'with' if self.use_body else 'without'} the body")
        engine_state = {k: v for k, v in d.items() if k != "body"}
        why = state_mismatch(engine_state, self.engine.config, self.engine.intrinsics)
        if why:
            raise ValueError(f"Reconstructor.load_state_dict: {why}")
        e = self.engine
        if self.use_body and self._fitter is None:
            # every field before the first launch, as in process()
            if not e._built:
                if e.intrinsics is None and engine_state.get("intrinsics") is not None:
                    from .io.frames import Intrinsics

                    e.intrinsics = Intrinsics(**engine_state["intrinsics"])
                if e.intrinsics is None:
                    raise ValueError("Reconstructor.load_state_dict: intrinsics are needed")
                e._build(e.intrinsics)
            self._build_body()
        e.load_state_dict(engine_state)
        self.body_mode = str(body.get("mode", self.body_mode))
        params = body.get("params")
        self.body_params = None if params is None else (
            np.asarray(params["betas"], np.float64), np.asarray(params["pose"], np.float64),
            np.asarray(params["trans"], np.float64))
        self.body_records = [dict(r) for r in body.get("records", [])]
        self._residuals = [float(v) for v in body.get("residuals", [])]
        xb = body.get("x_before")
        self._x_before = None if xb is None else np.asarray(xb, np.float64)
        self._kp_quiet = int(body.get("keypoint_quiet", 0))
        self.last_body_residual = body.get("last_residual")
        if self._fitter is not None:
            seen = body.get("joint_seen")
            self._fitter.joint_seen = None if seen is None else np.asarray(seen, np.float64)
        if self.use_body and self.body_params is not None:
            self.model.forward(*self.body_params)          # the body fields posed as saved
        if self._coupling is not None:
            nbv = body.get("node_body_vertex")
            if nbv is not None:
                self._binder.node_body_vertex.from_numpy(np.asarray(nbv, np.int32))
            if body.get("joint_attached"):
                self._coupling.attach()
            else:
                self._coupling.detach()

    def live_surfels(self) -> dict:
        """numpy copies of the live surfels (``SurfelFusion.live_surfels``)."""
        return self.engine.live_surfels()

    def body_mesh(self):
        """(vertices (N, 3) float32 metres, faces (F, 3) int) of the body at the last frame, or None."""
        if self.body_params is None:
            return None
        out = self.model.forward(*self.body_params)
        return out.vertices, self.model.faces

    # ---- per frame ----------------------------------------------------------------------------
    def _build_body(self):
        from .solvers.body_binding import BodyBinder, BodyBindingOptions
        from .solvers.body_fit import BodyFitOptions, BodyFitter
        from .solvers.body_refine import BodyRefineOptions, BodyRefiner

        e = self.engine
        c = self.config
        self._fitter = BodyFitter(self.model, e.frame.height, e.frame.width,
                                  self._fit_options or getattr(c, "body_fit", None) or BodyFitOptions())
        self._refiner = BodyRefiner(self.model, e.surfels,
                                    self._refine_options or getattr(c, "body_refine", None) or BodyRefineOptions(),
                                    frame=e.frame)
        self._binder = BodyBinder(e.surfels, self.model.fields, e.builder,
                                  self._binding_options or getattr(c, "body_binding", None) or BodyBindingOptions())
        if self.body_mode == "joint" and e.solver is not None:
            from .solvers.joint_motion import BodyCoupling, JointMotionOptions

            self._coupling = BodyCoupling(e.solver, self._fitter, self._binder,
                                          getattr(c, "joint_motion", None) or JointMotionOptions())

    def _record(self, frame, status, t_ms):
        b, p, tr = self.body_params
        joints = self.model.joints_np(b, p, tr)           # host float64: no device round trip
        self.body_records.append({"frame": int(getattr(frame, "index", len(self.body_records))),
                                  "status": status, "betas": np.array(b, np.float64),
                                  "pose": np.array(p, np.float64), "trans": np.array(tr, np.float64),
                                  "joints": np.asarray(joints, np.float64), "ms": float(t_ms)})

    def _fit(self, frame):
        """Fit the body to the engine's preprocessed frame and bind every surfel to it."""
        kp = getattr(frame, "keypoints", None)
        res = self._fitter.fit(self.engine.frame, keypoints=kp)
        self.body_params = (res.betas.copy(), res.pose.copy(), res.trans.copy())
        self.model.pose_fields(*self.body_params)        # the body fields posed at the fit
        n = self.engine.surfels.live_count()
        if n:
            self._bind_all(n)
        log.info("body fitted at frame %s from the %s start (residual %.4g, %d points)",
                 getattr(frame, "index", "?"), res.hypothesis, res.residual, res.points)

    def _bind_all(self, n: int) -> None:
        """Bind surfel rows 0..n−1 to the body posed in the reference frame; in "joint" mode also
        rebuild the graph with on-body nodes on the body (``BodyBinder.initialise``) and re-warp."""
        if self._coupling is None:
            self._binder.classify_and_bind(0, n)
            return
        if self._binder.sampling is None:
            self._binder.prepare()
        self._binder.initialise(0, n, node_init=None)
        self.engine._rewarp()
        self._coupling.attach()

    def _x(self, params):
        b, p, tr = params
        return np.r_[np.asarray(p, np.float64), np.asarray(b, np.float64), np.asarray(tr, np.float64)]

    def _refit(self, frame, why: str) -> str:
        """Fit the body again from the starting poses and from the last good body."""
        kp = getattr(frame, "keypoints", None)
        res = self._fitter.fit(self.engine.frame, keypoints=kp, start=self._x(self.body_params))
        self.body_params = (res.betas.copy(), res.pose.copy(), res.trans.copy())
        self.model.pose_fields(*self.body_params)
        self.last_body_residual = res.residual
        self._residuals = []
        self._x_before = None
        log.info("frame %s: body fitted again (%s); objective %.4g from the %s start",
                 getattr(frame, "index", "?"), why, res.residual, res.hypothesis)
        return STATUS_REINITIALISED

    def _track_body(self, frame, info) -> str:
        """The body at a processed frame after the first (``body_mode``); returns the status.

        Quality monitor ("track" modes): after frames the engine skipped (no person in view)
        and when the tracking objective exceeds ``refit_factor`` × the median of the last
        ``REFIT_WINDOW`` tracked frames', the body is fitted again (``BodyFitter.fit`` from its
        starting poses plus the last good body) and the frame is recorded "reinitialised"."""
        mode = self.body_mode
        b, p, tr = self.body_params
        if mode in ("track", "track+refine", "joint"):
            if self.body_records and self.body_records[-1]["status"] == STATUS_SKIPPED:
                return self._refit(frame, "the person was out of view")
            kp = getattr(frame, "keypoints", None)
            try:
                if mode == "joint":
                    res = self._joint_result()
                elif self._early is not None:         # launched inside the engine's frame
                    err = self._early[1]
                    if err is not None:
                        raise err
                    res = self._fitter.track_result()
                else:
                    res = self._fitter.track(self.engine.frame, self._x(self.body_params), keypoints=kp,
                                             before=self._x_before)
            except ValueError as exc:              # too few person points: the body stays as it was
                log.warning("frame %s: body not tracked: %s", getattr(frame, "index", "?"), exc)
                self._x_before = None
                return STATUS_SKIPPED
            self._lap(info, "body_track")
            self.last_body_residual = res.residual
            # "track" leaves the body fields posed at its result and measured the keypoint error;
            # the joint solve's body is posed here (its fitter holds the frame's keypoints)
            posed = res.keypoint_error is not None
            if kp is not None:
                if posed:
                    kp_err = res.keypoint_error
                else:
                    self.model.pose_fields(res.betas, res.pose, res.trans)
                    posed = True
                    kp_err = self._fitter.keypoint_error()
                self.last_keypoint_error = kp_err
                if self._kp_quiet > 0:
                    self._kp_quiet -= 1
                elif self.refit_keypoint_m > 0 and kp_err > self.refit_keypoint_m:
                    status = self._refit(frame, f"a keypoint {100 * kp_err:.0f} cm off the tracked body")
                    after = self._fitter.keypoint_error()
                    if after > self.refit_keypoint_m:
                        self._kp_quiet = REFIT_WINDOW
                        log.info("frame %s: the refit leaves a keypoint %.0f cm off: the keypoint trigger rests "
                                 "for %d frames", getattr(frame, "index", "?"), 100 * after, REFIT_WINDOW)
                    return status
            window = self._residuals[-REFIT_WINDOW:]
            if len(window) >= 3 and res.residual > self.refit_factor * float(np.median(window)):
                return self._refit(frame, f"tracking objective {res.residual:.3g} above {self.refit_factor:g}× "
                                          f"the recent median {float(np.median(window)):.3g}")
            self._residuals.append(res.residual)
            self._x_before = self._x(self.body_params)
            b, p, tr = res.betas, res.pose, res.trans
            if not posed:                          # (the tracker or the keypoint check posed them)
                self.model.pose_fields(b, p, tr)
            self._lap(info, "body_check")
        if mode in ("refine", "track+refine"):
            res = self._refiner.refine(b, p, tr, surfel_count=int(info["surfels"]))
            b, p, tr = res.betas, res.pose, res.trans
        self.body_params = (np.asarray(b, np.float64), np.asarray(p, np.float64), np.asarray(tr, np.float64))
        return STATUS_TRACKED

    def _lap(self, info, name: str) -> None:
        """With the engine's ``profile`` on: the device synced and ``info[name]`` = ms since the
        last lap (the body stage's parts: the tracking solve, the checks, the binding)."""
        if not self.engine.profile:
            return
        ti.sync()
        now = time.perf_counter()
        info[name] = 1e3 * (now - self._t_lap)
        self._t_lap = now

    def _joint_result(self):
        """The body the joint solve of this frame left (``BodyFitResult``); ValueError when the
        frame had too few person points (the solve then ran on the node twists alone)."""
        from .solvers.body_fit import PREVIOUS, BodyFitResult

        c = self._coupling
        if c.last_error is not None:
            raise ValueError(c.last_error)
        r = c.result()
        x = r["x"]
        K, B = self.model.num_joints, self.model.num_betas
        return BodyFitResult(betas=x[3 * K: 3 * K + B].copy(), pose=x[: 3 * K].copy(), trans=x[3 * K + B:].copy(),
                             residual=r["e_body"], hypothesis=PREVIOUS, residuals={PREVIOUS: r["e_body"]},
                             points=self._fitter.num_points)

    def process(self, frame) -> dict:
        """Advance one frame (a ``tifusion.io.Frame``); the engine's dict plus ``body`` (ms) and
        ``body_status``; when the body's tracking was queued inside the engine's frame (below),
        ``body_launch``: the host ms of those launches, counted in ``body`` and also inside the
        engine's ``total``."""
        if getattr(self, "_released", False):
            raise RuntimeError("Reconstructor.process: this reconstructor was released (release())")
        if self.use_body and self._fitter is None:
            # Every field is allocated before the first kernel runs: the body solvers' fields
            # join the engine's before any launch (sparse grids of a tree added after kernels
            # have run crashed the CPU backend in graph sampling).
            e = self.engine
            if not e._built:
                if e.intrinsics is None:
                    raise ValueError("Reconstructor: intrinsics are needed (pass them to the constructor)")
                e._build(e.intrinsics)
            self._build_body()
        if self._coupling is not None and self._coupling.attached and self.body_params is not None:
            # the joint solve starts from the body tracked alone on the frame (track_first), else
            # from the constant-velocity prediction of the body
            c = self._coupling
            if c.options.track_first:
                c.set_start(self._x(self.body_params), keypoints=getattr(frame, "keypoints", None),
                            before=self._x_before)
            else:
                c.set_start(self._fitter.predict(self._x(self.body_params), self._x_before),
                            keypoints=getattr(frame, "keypoints", None))
        # With the body, the engine leaves its graph growth's result unread (finish=False): the
        # host queues the body's work while the device samples nodes, and reads it afterwards.
        # Tracked alone ("track" modes), the body needs neither the warp solve nor fusion: its
        # launches are queued before the engine's read after fusion (``before_read``), while
        # the device solves, and its result is read after the engine's frame. Not with the
        # engine's synced stage timings (``profile``), which time the body apart.
        self._early = None
        early = None
        if (self.use_body and self._coupling is None and self.body_params is not None
                and self.body_mode in ("track", "track+refine") and self.early_body and not self.engine.profile
                and not (self.body_records and self.body_records[-1]["status"] == STATUS_SKIPPED)):
            def early():
                self._launch_track(frame)
        info = self.engine.process(frame, finish=not self.use_body, before_read=early)
        try:
            if self._coupling is not None:
                self._coupling.restore_fitter()
            if not self.use_body:
                return info
            return self._process_body(frame, info)
        finally:
            self.engine.finish_frame()

    def _launch_track(self, frame) -> None:
        """The body's tracking launches for ``frame`` (``BodyFitter.track_launch``), queued
        inside the engine's frame; ``_early`` keeps (host ms, the ValueError it raised or None)
        for ``_track_body``."""
        t0 = time.perf_counter()
        err = None
        try:
            self._fitter.track_launch(self.engine.frame, self._x(self.body_params),
                                      keypoints=getattr(frame, "keypoints", None), before=self._x_before)
        except ValueError as exc:
            err = exc
        self._early = (1e3 * (time.perf_counter() - t0), err)

    def _process_body(self, frame, info) -> dict:
        """``process``'s body part, after the engine's frame."""
        t0 = self._t_lap = time.perf_counter()
        if "skipped" in info:
            self._x_before = None
            if self.body_params is not None:
                self._record(frame, STATUS_SKIPPED, 0.0)
            info["body_status"] = STATUS_SKIPPED
            return info
        if self.body_params is None:
            self._fit(frame)
            status = STATUS_REINITIALISED
        else:
            status = self._track_body(frame, info)
            # the body has been read: the growth's result is ready on the device, so its read
            # costs no wait
            self.engine.finish_frame()
            # the body fields are posed at the result: bind what fusion appended, or everything
            # after the surfel model was rebuilt
            if "reinit_reason" in info:
                if info["surfels"]:
                    self._bind_all(int(info["surfels"]))
            elif info.get("append_count"):
                self._binder.classify_and_bind(int(info["append_start"]), int(info["append_count"]))
            self._lap(info, "body_bind")
        ms = 1e3 * (time.perf_counter() - t0)
        if self._early is not None:               # (its launches ran inside the engine's frame)
            info["body_launch"] = self._early[0]
            ms += self._early[0]
        info["body"] = ms
        info["body_status"] = status
        self._record(frame, status, ms)
        return info

    def run(self, sequence, callback=None, max_frames=None) -> list:
        """Process every frame of a ``tifusion.io`` sequence (prefetched); returns the records."""
        if self.engine.intrinsics is None:
            self.engine.intrinsics = sequence.intrinsics
        for i, fr in enumerate(sequence.frames(prefetch=4)):
            if max_frames is not None and i >= max_frames:
                break
            info = self.process(fr)
            if callback is not None:
                callback(self, info)
        return self.body_records

    def release(self) -> None:
        """Hand the sparse grids of the engine and of the body solvers back for a later
        ``Reconstructor`` in the same Taichi runtime (``tifusion.fields.sparse``). This one must
        not process frames afterwards; its fields and records stay readable."""
        self.engine.release()
        for solver in (self._fitter, self._refiner, self._binder):
            if solver is not None and getattr(solver, "knn", None) is not None:
                solver.knn.grid.release()
                solver.knn = None
        self._fitter = self._refiner = self._binder = None
        self._released = True

    # ---- outputs ------------------------------------------------------------------------------
    def body_arrays(self) -> dict:
        """The records stacked as ``body.npz`` holds them: ``betas`` (B,) (the last frame's),
        ``poses`` (T, 3K), ``trans`` (T, 3), ``joints`` (T, K, 3) camera frame metres,
        ``joint_names`` (K,), ``frames`` (T,) frame indices, ``status`` (T,) strings."""
        r = self.body_records
        K = self.model.num_joints
        B = self.model.num_betas
        return {
            "betas": r[-1]["betas"] if r else np.zeros(B),
            "poses": np.array([x["pose"] for x in r]).reshape(-1, 3 * K),
            "trans": np.array([x["trans"] for x in r]).reshape(-1, 3),
            "joints": np.array([x["joints"] for x in r]).reshape(-1, K, 3),
            "joint_names": np.array(self.model.joint_names),
            "frames": np.array([x["frame"] for x in r], np.int64),
            "status": np.array([x["status"] for x in r]),
        }
