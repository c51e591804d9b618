"""Taichi field container of one depth frame: the raw input, the preprocessed maps, the index map.

Pixel convention (every (H, W) field here): element ``[i, j]`` is image row ``i`` (v, down) and
column ``j`` (u, right); pixel centres sit at integer coordinates, so pixel ``[i, j]`` looks along
the ray through (u, v) = (j, i). Camera frame: OpenCV (x right, y down, z forward), metres.
Depth 0 means "no measurement" in every depth field, and so does a zero vertex or normal.

Layout. Every pixel is live in every frame and the image size is fixed for a sequence, so all
per-pixel data sit in dense (H, W) fields, row-major (``j`` fastest): neighbouring threads of a
``ti.ndrange(H, W)`` loop read neighbouring addresses, and the window loops of the filters read a
few cache lines per row. Vector maps are SoA (x, y, z planes). A sparse SNode would only add an
activity lookup to every access and save nothing: invalid pixels are marked by value (0 depth,
``valid == PIXEL_EMPTY``), not by absence.

The frame holds what ``tifusion.solvers.preprocess`` writes (filtered depth, vertex, normal and
radius maps, validity, foreground) and the fusion's 4× supersampled index map, which this
container only allocates (filled with −1 = empty at construction; rendering it is the fusion's
job). Upload and preprocessing leave it untouched.

This is the device-side frame; ``tifusion.io.frames.Frame`` is the numpy record a reader returns.
"""


import numpy as np
import taichi as ti
from .oriented import data_oriented
from taichi.lang import impl as _ti_impl

# Levels of ``Frame.valid`` (u8): what a pixel can be used for after preprocessing.
PIXEL_EMPTY = 0     #: no depth (none measured, cropped, clipped or not finite)
PIXEL_VERTEX = 1    #: a vertex, but no normal (too few same-surface neighbours): not a surfel
PIXEL_SURFEL = 2    #: vertex, normal and radius: a complete surfel measurement

# Supersampling factor of the fusion's index map (SurfelWarp renders it at 4× per axis).
INDEX_MAP_SUPERSAMPLE = 4

# numpy dtypes of the per-pixel fields, as to_numpy returns them and from_numpy takes them.
_PIXEL_DTYPES = {"depth_raw": np.float32, "depth": np.float32, "vertex": np.float32,
                 "normal": np.float32, "radius": np.float32, "valid": np.uint8,
                 "foreground": np.uint8, "mask_in": np.uint8, "index_map": np.int32,
                 "color": np.uint8}

# Sensor range written by ``set_intrinsics`` when the sequence gives no bound, metres.
NO_DEPTH_MIN = 0.0
NO_DEPTH_MAX = 1.0e30


def _require_taichi() -> None:
    """Raise a clear error when a container is built before ``tifusion.init``."""
    if _ti_impl.get_runtime().prog is None:
        raise RuntimeError("tifusion.init(arch=...) must be called before building fields")


@ti.func
def _func_sanitised_depth(z):
    """``z`` (f32 metres) where it is a finite positive number, else 0.

    Finiteness is tested on the bits (exponent all ones = inf or NaN): under fast math the
    compiler may assume no NaN and fold ``z == z`` or reorder comparisons, a bit test it cannot.
    """
    bits = ti.bit_cast(z, ti.i32)
    finite = (bits & 0x7F800000) != 0x7F800000
    out = 0.0
    if finite and z > 0.0:
        out = z
    return out


@data_oriented
class Frame:
    """The fields of one depth frame of H × W pixels (see the module docstring for conventions).

    Build it after ``tifusion.init``; the image size is fixed for the container's life, and
    intrinsics, sensor range and frame index are runtime values in 0-D fields (changing them
    recompiles nothing). ``upload`` writes one frame's numpy arrays in one kernel launch;
    ``tifusion.solvers.preprocess.preprocess`` then fills the maps in one more.

    Args:
        height, width: image size, pixels.
        intrinsics: optional camera (anything with ``fx, fy, cx, cy`` in pixels and, optionally,
            ``depth_min``/``depth_max`` in metres or None, e.g. ``tifusion.io.Intrinsics``);
            see ``set_intrinsics``. Its ``width``/``height``, when present, must match.
        has_color: allocate the colour map (False saves 3 bytes a pixel for depth-only input).
        index_map_supersample: the index map is (s·H, s·W); SurfelWarp's 4 by default.
    """

    def __init__(self, height: int, width: int, intrinsics=None, has_color: bool = True,
                 index_map_supersample: int = INDEX_MAP_SUPERSAMPLE):
        _require_taichi()
        if int(height) < 1 or int(width) < 1:
            raise ValueError(f"Frame: image size must be positive, not {width}x{height}")
        if int(index_map_supersample) < 1:
            raise ValueError(f"Frame: index_map_supersample must be >= 1, not {index_map_supersample}")
        self.height = int(height)
        self.width = int(width)
        #: Pixels per frame: the capacity of every per-pixel field.
        self.capacity = self.height * self.width
        self.has_color = bool(has_color)
        self.index_map_supersample = int(index_map_supersample)
        shape = (self.height, self.width)
        s = self.index_map_supersample

        # ---- input (written by upload) ----------------------------------------------------
        #: (H, W) f32, metres: the depth as uploaded; NaN, inf and negative values stored as 0.
        self.depth_raw = ti.field(ti.f32, shape=shape)
        #: (H, W) u8 vec3, RGB registered to the depth camera (only when has_color).
        self.color = ti.Vector.field(3, ti.u8, shape=shape, layout=ti.Layout.SOA) if self.has_color else None
        #: (H, W) u8, the person mask given with the frame (1 = person); all 0 when none given.
        self.mask_in = ti.field(ti.u8, shape=shape)

        # ---- preprocessed maps (written by solvers.preprocess) ------------------------------
        #: (H, W) f32, metres: cropped, clipped and bilateral-filtered depth; 0 = invalid.
        self.depth = ti.field(ti.f32, shape=shape)
        #: (H, W) vec3 f32, metres, camera frame: back-projected filtered depth; 0 where invalid.
        self.vertex = ti.Vector.field(3, ti.f32, shape=shape, layout=ti.Layout.SOA)
        #: (H, W) vec3 f32, unit, facing the camera (n · vertex < 0); 0 where not estimated.
        self.normal = ti.Vector.field(3, ti.f32, shape=shape, layout=ti.Layout.SOA)
        #: (H, W) f32, metres: surfel radius of the pixel's measurement; 0 where no normal.
        self.radius = ti.field(ti.f32, shape=shape)
        #: (H, W) u8: PIXEL_EMPTY / PIXEL_VERTEX / PIXEL_SURFEL.
        self.valid = ti.field(ti.u8, shape=shape)
        #: (H, W) u8: 1 = foreground (the person), only where depth is valid.
        self.foreground = ti.field(ti.u8, shape=shape)

        # ---- the fusion's index map (allocated here, rendered by the fusion) ----------------
        #: (s·H, s·W) i32: surfel index per supersampled pixel, −1 = empty.
        self.index_map = ti.field(ti.i32, shape=(s * self.height, s * self.width))

        # ---- runtime scalars (0-D) ------------------------------------------------------------
        #: vec4 f32 (fx, fy, cx, cy), pixels.
        self.intrinsics = ti.Vector.field(4, ti.f32, shape=())
        #: vec2 f32 (depth_min, depth_max), metres: the sequence's valid sensor range
        #: ((NO_DEPTH_MIN, NO_DEPTH_MAX) when it gives none); preprocessing clips to it too.
        self.depth_range = ti.Vector.field(2, ti.f32, shape=())
        #: i32, the frame number of the current content (−1 before the first upload).
        self.frame_index = ti.field(ti.i32, shape=())
        #: i32, 1 when the last upload came with a person mask (mask_in is meaningful).
        self.has_mask = ti.field(ti.i32, shape=())
        #: i32 counts after preprocessing: pixels with a vertex (valid ≥ PIXEL_VERTEX), with a
        #: complete surfel (valid == PIXEL_SURFEL), in the foreground.
        self.n_valid = ti.field(ti.i32, shape=())
        self.n_surfel = ti.field(ti.i32, shape=())
        self.n_foreground = ti.field(ti.i32, shape=())
        #: i32, 1 when the foreground's component labelling converged within its iterations
        #: (always 1 when no labelling ran); see solvers.preprocess.
        self.foreground_converged = ti.field(ti.i32, shape=())

        # ---- scratch of the foreground's connected components ------------------------------
        #: (H·W,) i32, flat pixel index i·W + j: the component label (a pixel index, −1 = not a
        #: candidate) and, at root pixels, the component's pixel count.
        self.fg_label = ti.field(ti.i32, shape=self.capacity)
        self.fg_count = ti.field(ti.i32, shape=self.capacity)
        #: i32 0-D: size and root label of the selected (largest) component (0 and −1 when
        #: none); fg_best_key, i64 0-D, is the packed key the selection reduces over.
        self.fg_best_count = ti.field(ti.i32, shape=())
        self.fg_best_label = ti.field(ti.i32, shape=())
        self.fg_best_key = ti.field(ti.i64, shape=())

        # the upload's arguments, staged on CUDA (fields.staging: no copy back, no stream waits);
        # stand-ins for the optional ones (an ndarray argument needs an array), staged once
        from tifusion.fields.staging import HostToDevice

        shape = (self.height, self.width)
        self._stage_depth = HostToDevice("Frame.upload depth", shape, np.float32)
        self._stage_color = HostToDevice("Frame.upload colour", shape + (3,), np.uint8) if self.has_color else None
        self._stage_mask = HostToDevice("Frame.upload mask", shape, np.uint8)
        self._stage_none = (HostToDevice("no colour", (1, 1, 3), np.uint8), HostToDevice("no mask", (1, 1), np.uint8))
        self._no_color = self._stage_none[0].put(np.zeros((1, 1, 3), np.uint8))
        self._no_mask = self._stage_none[1].put(np.zeros((1, 1), np.uint8))

        #: Python-side bookkeeping (never read by a kernel): True once intrinsics were written.
        self.intrinsics_set = False
        self.host_intrinsics = None
        self.host_has_mask = None

        self.index_map.fill(-1)
        self.frame_index[None] = -1
        self.depth_range[None] = [NO_DEPTH_MIN, NO_DEPTH_MAX]
        self.foreground_converged[None] = 1
        if intrinsics is not None:
            self.set_intrinsics(intrinsics)

    # ------------------------------------------------------------------ input

    def set_intrinsics(self, intrinsics) -> None:
        """Write the camera: ``fx, fy, cx, cy`` (pixels) and the sensor range
        (``depth_min``/``depth_max`` metres, each None or absent for no bound). One launch."""
        w, h = getattr(intrinsics, "width", None), getattr(intrinsics, "height", None)
        if w is not None and h is not None and (int(w), int(h)) != (self.width, self.height):
            raise ValueError(f"Frame.set_intrinsics: the camera is {w}x{h} but the frame is "
                             f"{self.width}x{self.height}")
        k = [float(intrinsics.fx), float(intrinsics.fy), float(intrinsics.cx), float(intrinsics.cy)]
        if not (np.all(np.isfinite(k)) and k[0] > 0 and k[1] > 0):
            raise ValueError(f"Frame.set_intrinsics: fx, fy must be positive and all finite, got {k}")
        lo = getattr(intrinsics, "depth_min", None)
        hi = getattr(intrinsics, "depth_max", None)
        lo = NO_DEPTH_MIN if lo is None else float(lo)
        hi = NO_DEPTH_MAX if hi is None else float(hi)
        if not lo < hi:
            raise ValueError(f"Frame.set_intrinsics: depth_min {lo} must be below depth_max {hi}")
        self._kernel_set_camera(k[0], k[1], k[2], k[3], lo, hi)
        self.intrinsics_set = True
        #: (fx, fy, cx, cy) pixels as written, for host code that must not read the device.
        self.host_intrinsics = tuple(k)

    @ti.kernel
    def _kernel_set_camera(self, fx: ti.f32, fy: ti.f32, cx: ti.f32, cy: ti.f32,
                           depth_min: ti.f32, depth_max: ti.f32):
        self.intrinsics[None] = ti.Vector([fx, fy, cx, cy])
        self.depth_range[None] = ti.Vector([depth_min, depth_max])

    def upload(self, depth_np: np.ndarray, color_np: np.ndarray | None = None,
               mask_np: np.ndarray | None = None, frame_index: int | None = None) -> None:
        """Copy one frame's arrays into the fields: one kernel launch, no host read.

        Args:
            depth_np: (H, W) float32 metres, 0 = no measurement (NaN, inf and negative values
                are stored as 0).
            color_np: (H, W, 3) uint8 RGB, or None (the colour map is then zeroed). Ignored
                when the frame has no colour map.
            mask_np: (H, W) bool or uint8 person mask (non-zero = person), or None: the
                foreground then comes from depth alone (``has_mask`` = 0).
            frame_index: the frame number, or None to count on from the previous upload
                (on the device: the first upload without one is frame 0).

        All arrays go through one ndarray-argument kernel that writes every field: a
        ``from_numpy`` per field would cost a launch each. On CUDA the arrays are staged
        (``fields.staging``): copied asynchronously, with no wait for the device.
        """
        shape = (self.height, self.width)
        depth_np = np.asarray(depth_np)
        if depth_np.shape != shape:
            raise ValueError(f"Frame.upload: depth is {depth_np.shape}, expected {shape}")
        has_color = color_np is not None and self.has_color
        if has_color:
            color_np = np.asarray(color_np)
            if color_np.shape != shape + (3,) or color_np.dtype != np.uint8:
                raise ValueError(f"Frame.upload: colour must be an {shape + (3,)} uint8 array, got "
                                 f"{color_np.dtype} {color_np.shape}")
            color_np = self._stage_color.put(color_np)
        else:
            color_np = self._no_color
        has_mask = mask_np is not None
        if has_mask:
            mask_np = np.asarray(mask_np)
            if mask_np.shape != shape:
                raise ValueError(f"Frame.upload: mask is {mask_np.shape}, expected {shape}")
            if mask_np.dtype == np.bool_:
                mask_np = mask_np.view(np.uint8)
            elif mask_np.dtype != np.uint8:
                mask_np = (mask_np != 0).view(np.uint8)
            mask_np = self._stage_mask.put(mask_np)
        else:
            mask_np = self._no_mask
        index = -1 if frame_index is None else int(frame_index)
        if frame_index is not None and index < 0:
            raise ValueError(f"Frame.upload: frame_index must be >= 0, not {frame_index}")
        depth_np = self._stage_depth.put(depth_np)
        self._kernel_upload(depth_np, color_np, mask_np, int(has_color), int(has_mask), index)
        #: the last upload carried a mask (the host's copy of ``has_mask``).
        self.host_has_mask = has_mask

    @ti.kernel
    def _kernel_upload(self, depth: ti.types.ndarray(dtype=ti.f32, ndim=2),
                       color: ti.types.ndarray(dtype=ti.u8, ndim=3),
                       mask: ti.types.ndarray(dtype=ti.u8, ndim=2),
                       has_color: ti.i32, has_mask: ti.i32, frame_index: ti.i32):
        if frame_index >= 0:
            self.frame_index[None] = frame_index
        else:
            self.frame_index[None] += 1
        self.has_mask[None] = has_mask
        for i, j in ti.ndrange(self.height, self.width):
            self.depth_raw[i, j] = _func_sanitised_depth(depth[i, j])
            m = ti.u8(0)
            if has_mask != 0:
                m = ti.u8(1) if mask[i, j] != 0 else ti.u8(0)
            self.mask_in[i, j] = m
            if ti.static(self.has_color):
                c = ti.Vector([0, 0, 0], dt=ti.u8)
                if has_color != 0:
                    c = ti.Vector([color[i, j, 0], color[i, j, 1], color[i, j, 2]], dt=ti.u8)
                self.color[i, j] = c

    # ------------------------------------------------------------------ numpy views

    def to_numpy(self) -> dict:
        """Every field as numpy (tests, debugging, ``from_numpy``).

        Keys: ``depth_raw``, ``depth``, ``radius`` (H, W) f32 m; ``vertex``, ``normal``
        (H, W, 3) f32; ``valid``, ``foreground``, ``mask_in`` (H, W) u8; ``color`` (H, W, 3) u8
        (only with a colour map); ``index_map`` (s·H, s·W) i32; ``intrinsics`` (4,) f32
        (fx, fy, cx, cy); ``depth_range`` (2,) f32 m; ``frame_index``, ``has_mask``,
        ``n_valid``, ``n_surfel``, ``n_foreground``, ``foreground_converged`` ints.
        """
        out = {
            "depth_raw": self.depth_raw.to_numpy(),
            "depth": self.depth.to_numpy(),
            "vertex": self.vertex.to_numpy(),
            "normal": self.normal.to_numpy(),
            "radius": self.radius.to_numpy(),
            "valid": self.valid.to_numpy(),
            "foreground": self.foreground.to_numpy(),
            "mask_in": self.mask_in.to_numpy(),
            "index_map": self.index_map.to_numpy(),
            "intrinsics": self.intrinsics.to_numpy().astype(np.float32),
            "depth_range": self.depth_range.to_numpy().astype(np.float32),
        }
        if self.has_color:
            out["color"] = self.color.to_numpy()
        for key in ("frame_index", "has_mask", "n_valid", "n_surfel", "n_foreground",
                    "foreground_converged"):
            out[key] = int(getattr(self, key)[None])
        return out

    def from_numpy(self, d: dict) -> None:
        """Write the fields named in ``d`` (a ``to_numpy`` dict, or part of one); others stay.

        ``depth_raw`` is sanitised like ``upload`` does (non-finite or negative → 0). One
        launch per field written: for restoring state, not for the per-frame path.
        """
        for key, dtype in _PIXEL_DTYPES.items():
            if key not in d:
                continue
            field = getattr(self, key)
            if field is None:
                raise ValueError("Frame.from_numpy: this frame has no colour map")
            a = np.asarray(d[key])
            if a.shape != self._shape_of(key):
                raise ValueError(f"Frame.from_numpy: {key} is {a.shape}, expected {self._shape_of(key)}")
            if key == "depth_raw":
                a = np.where(np.isfinite(a) & (a > 0), a, 0)
            field.from_numpy(np.ascontiguousarray(a, dtype=dtype))
        if "intrinsics" in d:
            self.intrinsics[None] = np.asarray(d["intrinsics"], np.float32)
            self.intrinsics_set = True
        if "depth_range" in d:
            self.depth_range[None] = np.asarray(d["depth_range"], np.float32)
        for key in ("frame_index", "has_mask", "n_valid", "n_surfel", "n_foreground",
                    "foreground_converged"):
            if key in d:
                getattr(self, key)[None] = int(d[key])

    def _shape_of(self, key: str) -> tuple:
        s = self.index_map_supersample
        if key == "index_map":
            return (s * self.height, s * self.width)
        if key in ("vertex", "normal", "color"):
            return (self.height, self.width, 3)
        return (self.height, self.width)
