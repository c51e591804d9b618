"""Kinect-like depth-sensor noise on rendered depth images, with a counter-based RNG.

The model ("kinect"), per pixel p of the clean depth z(p) (metres, 0 = no surface), in order:

1. lateral jitter at depth edges: p is an edge pixel when one of its 4 neighbours differs in
   validity (surface / no surface) or in depth by more than ``edge_threshold``. With probability
   ``edge_jitter_prob`` an edge pixel reads its depth (and normal) from one of its 8 neighbours,
   picked uniformly — the choice made here for the structured-light sensor's lateral
   uncertainty, which shows as silhouettes that fray by about a pixel: the offset across an
   edge has σ = √(0.75 p) px, 0.61 px at p = 0.5 and 0.87 px at p = 1 (Nguyen et al. fit
   σ_L ≈ 0.8 px at small incidence angles). A hole may grow, or a surface spill, by one pixel;
   interiors are untouched;
2. grazing-angle dropout: 0 when the angle θ between the surface normal and the viewing ray
   exceeds ``max_incidence_deg`` (75°: the projected pattern is too stretched to decode);
3. random dropout: 0 with probability ``dropout_rate``;
4. axial noise: z + σ(z, θ)·g, g ~ N(0, 1), with Nguyen, Izadi & Lovell (2012)
   σ(z, θ) = 0.0012 + 0.0019 (z − 0.4)² + (0.0001 / √z) · θ² / (π/2 − θ)² metres; the angular term
   (their fit for 10°–60°) is ``axial_angle_coeff`` and can be set to 0;
5. quantisation to the depth unit: round to 1 / ``depth_scale`` metres (``depth_scale = 0``
   keeps float depth). A uniform rounding error adds (1/depth_scale)² / 12 to the variance:
   0.29 mm rms at 1/1000 m;
6. range: 0 outside [``depth_min``, ``depth_max``] (applied to the noisy value).

Model "none" copies the clean depth unchanged (no quantisation, no range limit).

Randomness: every random number is a pure function of (seed, frame, pixel, stream) — an
integer hash (Wellons' "lowbias32" finaliser) chained over seed, frame and pixel into a pixel
key once per pixel, then one more hash per draw of key and stream, mapped to a float in [0, 1),
and Box–Muller for Gaussians. The same seed, frame and pixel give the same noise
whatever the thread order, on CPU and CUDA: the integers are bit-identical everywhere, the
floats agree to float32 rounding of log/cos/sqrt. Each stage draws from its own stream
(``STREAM_*``), so switching a stage on or off does not reshuffle the others.

Twins: each ``ti_*`` device function has a numpy twin ``np_*``; ``TWINS`` lists them as
``(name, ti_func, np_func, arg_kinds, out_kind, tol)`` where an arg kind is ``"u32"`` (uniform
over all 32-bit words) or ``("f32", lo, hi)`` (uniform in [lo, hi]), ``out_kind`` is ``"u32"`` or
``"f32"`` and ``tol`` is 0 for bit-exact pairs, else the bound on |ti − np| / max(1, max |np|).
"""


import math
from dataclasses import dataclass, fields as dc_fields

import numpy as np
import taichi as ti
from tifusion.fields.oriented import data_oriented

from ..runtime import require_init

__all__ = ["NoiseOptions", "DepthNoise", "apply_noise", "TWINS", "NOISE_MODELS",
           "ti_hash_u32", "np_hash_u32", "ti_pixel_key", "np_pixel_key", "ti_stream_u32", "np_stream_u32",
           "ti_hash4_u32", "np_hash4_u32", "ti_uniform01", "np_uniform01",
           "ti_uniform", "np_uniform", "ti_box_muller", "np_box_muller", "ti_gaussian", "np_gaussian",
           "ti_axial_sigma", "np_axial_sigma"]

NOISE_MODELS = ("kinect", "none")

# Streams of the counter-based RNG, one per use.
STREAM_AXIAL_U1 = 0
STREAM_AXIAL_U2 = 1
STREAM_DROPOUT = 2
STREAM_EDGE = 3
STREAM_EDGE_DIR = 4

# Salts of the hash chain (2^32 / golden ratio and murmur3's first finaliser constant) and
# lowbias32's multipliers.
_HASH_SEED_SALT = 0x9E3779B9
_HASH_STREAM_SALT = 0x85EBCA6B
_MUL_A = 0x7FEB352D
_MUL_B = 0x846CA68B
_U24 = 1.0 / 16777216.0   # 2^-24


# ---- counter-based RNG ------------------------------------------------------------------------
@ti.func
def ti_hash_u32(x):
    """lowbias32 integer finaliser (C. Wellons): u32 → u32, a bijection with good avalanche."""
    h = ti.cast(x, ti.u32)
    h ^= h >> 16
    h *= ti.u32(_MUL_A)
    h ^= h >> 15
    h *= ti.u32(_MUL_B)
    h ^= h >> 16
    return h


@ti.func
def ti_pixel_key(seed, frame, pixel):
    """Key of (seed, frame, pixel) → u32, chained lowbias32 (the seed–frame part is loop-invariant)."""
    h = ti_hash_u32(ti.cast(seed, ti.u32) ^ ti.u32(_HASH_SEED_SALT))
    h = ti_hash_u32(h ^ ti.cast(frame, ti.u32))
    return ti_hash_u32(h ^ ti.cast(pixel, ti.u32))


@ti.func
def ti_stream_u32(key, stream):
    """Random word of stream ``stream`` under a pixel key: one hash per draw."""
    return ti_hash_u32(ti.cast(key, ti.u32) ^ ti_hash_u32(ti.cast(stream, ti.u32) ^ ti.u32(_HASH_STREAM_SALT)))


@ti.func
def ti_hash4_u32(seed, frame, pixel, stream):
    """Random word of (seed, frame, pixel, stream): ``ti_stream_u32(ti_pixel_key(seed, frame, pixel), stream)``."""
    return ti_stream_u32(ti_pixel_key(seed, frame, pixel), stream)


@ti.func
def ti_uniform01(h):
    """u32 → float in [0, 1): the top 24 bits times 2^-24 (exact in float32)."""
    return ti.cast(ti.cast(h, ti.u32) >> 8, ti.f32) * _U24


@ti.func
def ti_uniform(key, stream):
    """Uniform float in [0, 1) of stream ``stream`` under a pixel key."""
    return ti_uniform01(ti_stream_u32(key, stream))


@ti.func
def ti_box_muller(u1, u2):
    """One standard normal from u1 ∈ (0, 1], u2 ∈ [0, 1): √(−2 ln u1) · cos(2π u2)."""
    return ti.sqrt(-2.0 * ti.log(u1)) * ti.cos(2.0 * math.pi * u2)


@ti.func
def ti_gaussian(key, stream):
    """Standard normal under a pixel key, from streams ``stream`` (u1) and ``stream + 1`` (u2)."""
    u1 = 1.0 - ti_uniform(key, stream)          # (0, 1]: the log stays finite
    u2 = ti_uniform(key, ti.cast(stream, ti.u32) + ti.u32(1))
    return ti_box_muller(u1, u2)


@ti.func
def ti_axial_sigma(z, theta, a0=0.0012, a2=0.0019, z0=0.4, angle_coeff=0.0001):
    """Axial depth σ, metres, at depth z (m) and incidence angle θ (rad, < π/2): Nguyen et al. 2012."""
    r = theta / (0.5 * math.pi - theta)
    return a0 + a2 * (z - z0) * (z - z0) + angle_coeff / ti.sqrt(z) * r * r


def _u32(x) -> np.ndarray:
    return np.asarray(x).astype(np.uint64) & np.uint64(0xFFFFFFFF)


def _np_hash_u64(h: np.ndarray) -> np.ndarray:
    """lowbias32 on uint64 holders of 32-bit words (products stay below 2^64: no overflow)."""
    m = np.uint64(0xFFFFFFFF)
    h = h ^ (h >> np.uint64(16))
    h = (h * np.uint64(_MUL_A)) & m
    h = h ^ (h >> np.uint64(15))
    h = (h * np.uint64(_MUL_B)) & m
    h = h ^ (h >> np.uint64(16))
    return h


def np_hash_u32(x) -> np.ndarray:
    """Twin of ``ti_hash_u32``: (...) integers (taken mod 2^32) → (...) uint32."""
    return _np_hash_u64(_u32(x)).astype(np.uint32)


def np_pixel_key(seed, frame, pixel) -> np.ndarray:
    """Twin of ``ti_pixel_key`` (broadcasting) → uint32."""
    h = _np_hash_u64(_u32(seed) ^ np.uint64(_HASH_SEED_SALT))
    h = _np_hash_u64(h ^ _u32(frame))
    return _np_hash_u64(h ^ _u32(pixel)).astype(np.uint32)


def np_stream_u32(key, stream) -> np.ndarray:
    """Twin of ``ti_stream_u32`` → uint32."""
    return _np_hash_u64(_u32(key) ^ _np_hash_u64(_u32(stream) ^ np.uint64(_HASH_STREAM_SALT))).astype(np.uint32)


def np_hash4_u32(seed, frame, pixel, stream) -> np.ndarray:
    """Twin of ``ti_hash4_u32`` → uint32."""
    return np_stream_u32(np_pixel_key(seed, frame, pixel), stream)


def np_uniform01(h) -> np.ndarray:
    """Twin of ``ti_uniform01`` → float32 in [0, 1), bit-identical."""
    return ((_u32(h) >> np.uint64(8)).astype(np.float32) * np.float32(_U24)).astype(np.float32)


def np_uniform(key, stream) -> np.ndarray:
    """Twin of ``ti_uniform`` → float32, bit-identical."""
    return np_uniform01(np_stream_u32(key, stream))


def np_box_muller(u1, u2) -> np.ndarray:
    """Twin of ``ti_box_muller``, float64."""
    u1 = np.asarray(u1, dtype=np.float64)
    u2 = np.asarray(u2, dtype=np.float64)
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)


def np_gaussian(key, stream) -> np.ndarray:
    """Twin of ``ti_gaussian``, float64 (its uniforms are the exact float32 ones)."""
    u1 = 1.0 - np_uniform(key, stream).astype(np.float64)
    u2 = np_uniform(key, _u32(stream) + np.uint64(1)).astype(np.float64)
    return np_box_muller(u1, u2)


def np_axial_sigma(z, theta, a0=0.0012, a2=0.0019, z0=0.4, angle_coeff=0.0001) -> np.ndarray:
    """Twin of ``ti_axial_sigma``, float64, metres."""
    z = np.asarray(z, dtype=np.float64)
    theta = np.asarray(theta, dtype=np.float64)
    r = theta / (0.5 * np.pi - theta)
    return a0 + a2 * (z - z0) ** 2 + angle_coeff / np.sqrt(z) * r * r


TOL_TWIN_F32 = 5e-5   # float32 device math against float64 numpy, relative to max(1, |ref|)

TWINS = [
    ("hash_u32", ti_hash_u32, np_hash_u32, ("u32",), "u32", 0.0),
    ("pixel_key", ti_pixel_key, np_pixel_key, ("u32", "u32", "u32"), "u32", 0.0),
    ("stream_u32", ti_stream_u32, np_stream_u32, ("u32", "u32"), "u32", 0.0),
    ("hash4_u32", ti_hash4_u32, np_hash4_u32, ("u32", "u32", "u32", "u32"), "u32", 0.0),
    ("uniform01", ti_uniform01, np_uniform01, ("u32",), "f32", 0.0),
    ("uniform", ti_uniform, np_uniform, ("u32", "u32"), "f32", 0.0),
    ("box_muller", ti_box_muller, np_box_muller, (("f32", _U24, 1.0), ("f32", 0.0, 1.0)), "f32", TOL_TWIN_F32),
    ("gaussian", ti_gaussian, np_gaussian, ("u32", "u32"), "f32", TOL_TWIN_F32),
    ("axial_sigma", ti_axial_sigma, np_axial_sigma, (("f32", 0.3, 6.0), ("f32", 0.0, 1.35)), "f32", TOL_TWIN_F32),
]


# ---- options ----------------------------------------------------------------------------------
@dataclass
class NoiseOptions:
    """Depth-noise options (runtime values: changing them needs no recompile).

    model: "kinect" (the model of the module docstring) or "none" (clean depth copied).
    seed: RNG seed (taken mod 2^32). depth_scale: depth units per metre of the sensor's
    integer output; depth is rounded to 1/depth_scale m (0: no rounding). depth_min,
    depth_max: valid range, metres. sigma_a0, sigma_a2 (m, m⁻¹), sigma_z0 (m),
    axial_angle_coeff (m^1.5): σ(z, θ) = a0 + a2 (z − z0)² + c/√z · θ²/(π/2 − θ)².
    max_incidence_deg: grazing dropout above this angle between normal and ray, degrees.
    dropout_rate: probability of a random dropout per pixel. edge_threshold: depth jump that
    makes an edge, metres. edge_jitter_prob: probability that an edge pixel takes a neighbour's
    depth.
    """

    model: str = "kinect"
    seed: int = 0
    depth_scale: float = 1000.0
    depth_min: float = 0.4
    depth_max: float = 4.5
    sigma_a0: float = 0.0012
    sigma_a2: float = 0.0019
    sigma_z0: float = 0.4
    axial_angle_coeff: float = 0.0001
    max_incidence_deg: float = 75.0
    dropout_rate: float = 0.005
    edge_threshold: float = 0.05
    edge_jitter_prob: float = 0.5

    def validate(self) -> "NoiseOptions":
        if self.model not in NOISE_MODELS:
            raise ValueError(f"NoiseOptions.model must be one of {NOISE_MODELS}, not {self.model!r}")
        if self.depth_scale < 0:
            raise ValueError("NoiseOptions.depth_scale must be ≥ 0 (0: no quantisation)")
        if not 0 <= self.depth_min < self.depth_max:
            raise ValueError("NoiseOptions: need 0 ≤ depth_min < depth_max")
        for name in ("dropout_rate", "edge_jitter_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"NoiseOptions.{name} must lie in [0, 1]")
        if not 0.0 < self.max_incidence_deg <= 90.0:
            raise ValueError("NoiseOptions.max_incidence_deg must lie in (0, 90]")
        if min(self.sigma_a0, self.sigma_a2, self.axial_angle_coeff, self.edge_threshold) < 0:
            raise ValueError("NoiseOptions: σ coefficients and edge_threshold must be ≥ 0")
        return self

    @classmethod
    def from_dict(cls, d: dict) -> "NoiseOptions":
        """From a TOML table; unknown keys are an error."""
        known = {f.name for f in dc_fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise KeyError(f"NoiseOptions: unknown keys {sorted(unknown)}")
        return cls(**d).validate()


# ---- the noise pass ---------------------------------------------------------------------------
@data_oriented
class DepthNoise:
    """Applies the depth-noise model to (H, W) depth + normal fields; owns the noisy depth.

    ``apply(rasterizer, frame)`` reads a ``DepthRasterizer``'s ``depth``, ``normal`` and
    ``intrinsics`` fields on the device (one kernel launch, no host sync) and writes
    ``self.depth``; ``apply_numpy`` does the same for numpy images. Options sit in 0-D fields.
    """

    def __init__(self, width: int, height: int, options: NoiseOptions | None = None):
        require_init()
        self.width, self.height = int(width), int(height)
        H, W = self.height, self.width
        self.depth = ti.field(ti.f32, shape=(H, W))     # (H, W) noisy depth, metres; 0 = no reading
        # parameters, 0-D
        self.seed = ti.field(ti.u32, shape=())           # RNG seed
        self.depth_scale = ti.field(ti.f32, shape=())    # units per metre (0: none)
        self.depth_min = ti.field(ti.f32, shape=())      # metres
        self.depth_max = ti.field(ti.f32, shape=())      # metres
        self.sigma = ti.Vector.field(4, ti.f32, shape=())  # (a0 m, a2 m⁻¹, z0 m, angle coeff m^1.5)
        self.cos_max_incidence = ti.field(ti.f32, shape=())  # cos of the grazing limit
        self.dropout_rate = ti.field(ti.f32, shape=())   # probability
        self.edge_threshold = ti.field(ti.f32, shape=())  # metres
        self.edge_jitter_prob = ti.field(ti.f32, shape=())  # probability
        self._np_inputs = None                           # (depth, normal, intrinsics) fields of apply_numpy
        self.options = None
        self.set_options(options or NoiseOptions())

    def set_options(self, options: NoiseOptions) -> None:
        """Write the options into the parameter fields (only when they changed)."""
        options.validate()
        if options == self.options:
            return
        self.seed[None] = int(options.seed) & 0xFFFFFFFF
        self.depth_scale[None] = float(options.depth_scale)
        self.depth_min[None] = float(options.depth_min)
        self.depth_max[None] = float(options.depth_max)
        self.sigma[None] = ti.Vector([options.sigma_a0, options.sigma_a2, options.sigma_z0,
                                      options.axial_angle_coeff])
        self.cos_max_incidence[None] = float(np.cos(np.radians(options.max_incidence_deg)))
        self.dropout_rate[None] = float(options.dropout_rate)
        self.edge_threshold[None] = float(options.edge_threshold)
        self.edge_jitter_prob[None] = float(options.edge_jitter_prob)
        self.options = NoiseOptions(**{f.name: getattr(options, f.name) for f in dc_fields(options)})

    @ti.kernel
    def _kernel_copy(self, depth: ti.template()):
        for v, u in self.depth:
            self.depth[v, u] = depth[v, u]

    @ti.kernel
    def _kernel_kinect(self, depth: ti.template(), normal: ti.template(), intrinsics: ti.template(),
                       frame: ti.i32):
        H, W = ti.static(self.height, self.width)
        intr = intrinsics[None]
        fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
        seed = self.seed[None]
        sig = self.sigma[None]
        scale = self.depth_scale[None]
        dmin, dmax = self.depth_min[None], self.depth_max[None]
        cos_max = self.cos_max_incidence[None]
        rate = self.dropout_rate[None]
        thr = self.edge_threshold[None]
        p_edge = self.edge_jitter_prob[None]
        fr = ti.cast(frame, ti.u32)
        for v, u in self.depth:
            key = ti_pixel_key(seed, fr, v * W + u)
            z_here = depth[v, u]
            su, sv = u, v
            # 1. lateral jitter at depth edges (out-of-image neighbours count as the pixel itself)
            if p_edge > 0.0:
                edge = False
                for k in ti.static(range(4)):
                    qu = ti.min(ti.max(u + ti.static((-1, 1, 0, 0)[k]), 0), W - 1)
                    qv = ti.min(ti.max(v + ti.static((0, 0, -1, 1)[k]), 0), H - 1)
                    zq = depth[qv, qu]
                    if (zq > 0.0) != (z_here > 0.0) or ti.abs(zq - z_here) > thr:
                        edge = True
                if edge and ti_uniform(key, STREAM_EDGE) < p_edge:
                    # one of the 8 neighbours: cell 0..8 of the 3 × 3 block, skipping the centre (4)
                    pick = ti.cast(ti_stream_u32(key, STREAM_EDGE_DIR) % ti.u32(8), ti.i32)
                    cell = pick + ti.select(pick >= 4, 1, 0)
                    su = ti.min(ti.max(u + cell % 3 - 1, 0), W - 1)
                    sv = ti.min(ti.max(v + cell // 3 - 1, 0), H - 1)
            z = depth[sv, su]
            out = 0.0
            if z > 0.0:
                n = normal[sv, su]
                d = ti.Vector([(ti.cast(su, ti.f32) - cx) / fx, (ti.cast(sv, ti.f32) - cy) / fy, 1.0])
                cos_i = 1.0
                if n.norm_sqr() > 0.0:   # no normal given: no grazing test, θ = 0
                    cos_i = ti.abs(n.dot(d)) / (n.norm() * d.norm())
                # 2. grazing angle, 3. random dropout
                if cos_i >= cos_max and ti_uniform(key, STREAM_DROPOUT) >= rate:
                    theta = ti.acos(ti.min(cos_i, 1.0))
                    # 4. axial noise
                    s = ti_axial_sigma(z, theta, sig[0], sig[1], sig[2], sig[3])
                    zn = z + s * ti_gaussian(key, STREAM_AXIAL_U1)
                    # 5. quantisation
                    if scale > 0.0:
                        zn = ti.floor(zn * scale + 0.5) / scale
                    # 6. range
                    if zn >= dmin and zn <= dmax:
                        out = zn
            self.depth[v, u] = out

    def apply_fields(self, depth, normal, intrinsics, frame: int) -> None:
        """Noise of (H, W) f32 ``depth`` (m), (H, W) vec3 ``normal`` and a 0-D vec4 ``intrinsics``
        field (fx, fy, cx, cy) into ``self.depth``; one launch, no host sync."""
        if tuple(depth.shape) != (self.height, self.width):
            raise ValueError(f"DepthNoise: depth is {tuple(depth.shape)}, expected {(self.height, self.width)}")
        if self.options.model == "none":
            self._kernel_copy(depth)
        else:
            self._kernel_kinect(depth, normal, intrinsics, int(frame))

    def apply(self, rasterizer, frame: int) -> None:
        """Noise of a ``DepthRasterizer``'s current depth image into ``self.depth``."""
        self.apply_fields(rasterizer.depth, rasterizer.normal, rasterizer.intrinsics, frame)

    def apply_numpy(self, depth: np.ndarray, normal: np.ndarray | None, intrinsics, frame: int) -> np.ndarray:
        """Numpy in, numpy out: depth (H, W) m, normal (H, W, 3) or None (no grazing test),
        intrinsics (fx, fy, cx, cy) pixels → noisy depth (H, W) float32."""
        if self._np_inputs is None:
            H, W = self.height, self.width
            self._np_inputs = (ti.field(ti.f32, shape=(H, W)), ti.Vector.field(3, ti.f32, shape=(H, W)),
                               ti.Vector.field(4, ti.f32, shape=()))
        fd, fn, fi = self._np_inputs
        fd.from_numpy(np.ascontiguousarray(depth, dtype=np.float32))
        if normal is None:
            fn.fill(0.0)
        else:
            fn.from_numpy(np.ascontiguousarray(normal, dtype=np.float32))
        fi[None] = ti.Vector([float(x) for x in intrinsics])
        self.apply_fields(fd, fn, fi, frame)
        return self.depth.to_numpy()

    def to_numpy(self) -> dict:
        """{"depth": (H, W) float32 noisy depth, metres}."""
        return {"depth": self.depth.to_numpy()}


def apply_noise(source, options: NoiseOptions | None = None, frame: int = 0, normal=None, intrinsics=None,
                noise: DepthNoise | None = None) -> np.ndarray:
    """Noisy depth as numpy, from a ``DepthRasterizer`` (its current images) or a numpy depth image.

    With a numpy ``source`` (H, W), ``normal`` (H, W, 3) is optional and ``intrinsics``
    (fx, fy, cx, cy) required. Pass the same ``noise`` (a ``DepthNoise`` of the image size)
    for every frame of a sequence: without one a new DepthNoise, with new fields, is built.
    """
    if isinstance(source, np.ndarray):
        h, w = source.shape
        if noise is None:
            noise = DepthNoise(w, h, options)
        elif options is not None:
            noise.set_options(options)
        if intrinsics is None:
            raise ValueError("apply_noise: a numpy depth image needs intrinsics (fx, fy, cx, cy)")
        return noise.apply_numpy(source, normal, intrinsics, frame)
    if noise is None:
        noise = DepthNoise(source.width, source.height, options)
    elif options is not None:
        noise.set_options(options)
    noise.apply(source, frame)
    return noise.depth.to_numpy()
