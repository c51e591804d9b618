"""Offline images of meshes and surfels through Taichi GGUI's hidden window, on CPU or CUDA.

GGUI always draws through Vulkan, whatever ``ti.init`` arch runs the kernels: on a CUDA machine
the NVIDIA Vulkan driver, on a CPU-only machine Mesa's software driver lavapipe (Debian/Ubuntu
packages ``mesa-vulkan-drivers`` and ``libvulkan1``; Taichi's own library also links
``libX11.so.6``). No display, X server, libGL or libEGL is involved: the window is created with
``show_window=False`` and only its image buffer is read back.

What Taichi 1.7.4's GGUI does (checked on lavapipe and on an NVIDIA H100, ``ti.cpu`` and
``ti.cuda``), and the decisions taken here because of it:

- ``Window.get_image_buffer_as_numpy()`` returns ``(W, H, 4)`` float32 in [0, 1], quantised to
  8 bits, first axis = image column left to right, second axis = image row *bottom to top*
  (OpenGL order). ``_buffer_to_image`` turns it into an ``(H, W, 3)`` uint8 image whose rows run
  top to bottom. ``Window.save_image`` writes the same picture, already upright.
- A capture draws the frame declared since the last capture, then clears it: a second capture
  with no new ``scene.*``/``canvas.scene`` calls returns the bare background, and so does
  ``save_image`` after ``get_image_buffer_as_numpy`` on the same frame. So every frame is
  declared again from the renderer's fields and captured exactly once.
- Stale captures: none seen, on either driver, neither the very first capture of a new window
  nor any of 200 captures that switched between scenes. The project's habit stays cheap anyway:
  ``warmup_frames`` throw-away frames when the window opens, and ``frames_per_capture`` (default
  1) frames per image, only the last one kept.
- ``scene.mesh`` without transforms reads an uninitialised buffer (see ``__init__``): meshes
  vanished at random. Meshes are drawn with ``scene.mesh_instance`` and an identity transform.
- One window at a time. Taichi creates one Dear ImGui context per window but never makes it
  current, so all windows share the first one's; destroying a window while another is open
  crashes the next frame of the survivor (segfault on lavapipe). ``OfflineRenderer`` refuses to
  open while another one is open; close it and open one of another size when needed (about
  0.1 s on lavapipe, 0.4 s on CUDA). ImGui also writes ``imgui.ini`` into the current directory
  when a window is destroyed; ``_destroy_window`` does that inside a scratch directory.
- ``ti.reset()``: the window outlives it, but it holds the Taichi program current at its
  creation and the renderer's fields die with that program, so the renderer refuses to draw
  afterwards; ``close()`` it (that still works) and build a new one.
- ``scene.particles`` takes a radius in world units but sizes the sprite as
  ``r * W / (2 tan(fov_y / 2) * distance)`` pixels, which is too large by W/H and uses the
  distance to the eye instead of the depth. ``_func_sprite_radius`` undoes both, so a point of
  radius r at depth z covers a disc of ``fy * r / z`` pixels, as a pinhole camera would show it.
  Per-point radii and per-point colours are supported. Particles are lit as spheres (Lambert,
  normals of a sphere), meshes with their vertex normals; there is no anti-aliasing.
- GGUI's perspective camera knows only a vertical field of view and the window's aspect ratio:
  square pixels and the principal point at the image centre ((W - 1) / 2, (H - 1) / 2 in
  OpenCV's pixel-centre convention). See ``camera_from_intrinsics``.
- GGUI copies the fields it is given into a new host staging array on every ``scene.*`` call
  (its own, not avoidable from outside); the renderer's own fields are made only when a bigger
  input than ever before arrives.
"""

import math
import os
import pathlib
import tempfile
import warnings
import weakref
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import taichi as ti
from tifusion.fields.oriented import data_oriented
from taichi.lang import impl as _ti_impl

from .runtime import require_init

__all__ = [
    "LookAtCamera",
    "Lighting",
    "MeshLayer",
    "PointLayer",
    "OfflineRenderer",
    "RenderUnavailable",
    "camera_from_intrinsics",
    "orbit_cameras",
    "save_png",
    "vulkan_available",
]

Vec3 = tuple[float, float, float]

DEFAULT_MESH_COLOR: Vec3 = (0.72, 0.72, 0.72)
DEFAULT_POINT_COLOR: Vec3 = (0.85, 0.35, 0.2)

# A principal point farther than this from the image centre (pixels), or fx and fy differing
# by more than this fraction, cannot be drawn by GGUI's camera without visible error.
PRINCIPAL_POINT_TOL_PX = 1.0
ASPECT_TOL = 1e-3


class RenderUnavailable(RuntimeError):
    """GGUI cannot open a window here: no Vulkan loader or driver answers."""


_vulkan_probe: dict[str, bool] = {}


def vulkan_available() -> bool:
    """True when Taichi finds a Vulkan device (GGUI's only backend). Probed once per process."""
    if "ok" not in _vulkan_probe:
        try:
            from taichi._lib import core as _ti_core

            _vulkan_probe["ok"] = bool(_ti_core.GGUI_AVAILABLE) and bool(_ti_core.with_vulkan())
        except Exception:  # pragma: no cover - taichi internals moved
            _vulkan_probe["ok"] = False
    return _vulkan_probe["ok"]


# ---------------------------------------------------------------------------------------------
# Cameras
# ---------------------------------------------------------------------------------------------


def _as_vec3(v, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers, got {v!r}")
    return a


@dataclass(frozen=True)
class LookAtCamera:
    """A pinhole camera placed by eye, target and up, with a vertical field of view.

    Positions are in metres, in whatever world frame the scene is drawn in. ``up`` is the
    direction that points to the top of the image; for the project's OpenCV camera frame
    (x right, y down, z forward) that is ``(0, -1, 0)``, the default. The horizontal field of
    view follows from the image's aspect ratio (square pixels), and the principal point is the
    image centre. ``size`` = (width, height) in pixels, when set, is checked against the
    renderer so a camera made for other intrinsics is never drawn silently at the wrong size.
    """

    eye: Vec3 = (0.0, 0.0, 0.0)
    target: Vec3 = (0.0, 0.0, 1.0)
    up: Vec3 = (0.0, -1.0, 0.0)
    fov_deg: float = 45.0
    """Vertical field of view, degrees, in (0, 180)."""
    z_near: float = 0.01
    """Near clipping distance, metres."""
    z_far: float = 100.0
    """Far clipping distance, metres."""
    size: tuple[int, int] | None = None

    def __post_init__(self):
        eye = _as_vec3(self.eye, "eye")
        target = _as_vec3(self.target, "target")
        up = _as_vec3(self.up, "up")
        fwd = target - eye
        if np.linalg.norm(fwd) < 1e-12:
            raise ValueError("LookAtCamera: eye and target coincide")
        if np.linalg.norm(np.cross(fwd / np.linalg.norm(fwd), up)) < 1e-6 * max(np.linalg.norm(up), 1e-30):
            raise ValueError("LookAtCamera: up is parallel to the viewing direction (or zero)")
        if not 0.0 < float(self.fov_deg) < 180.0:
            raise ValueError(f"LookAtCamera: fov_deg must lie in (0, 180), got {self.fov_deg}")
        if not 0.0 < float(self.z_near) < float(self.z_far):
            raise ValueError("LookAtCamera: need 0 < z_near < z_far")
        object.__setattr__(self, "eye", tuple(float(x) for x in eye))
        object.__setattr__(self, "target", tuple(float(x) for x in target))
        object.__setattr__(self, "up", tuple(float(x) for x in up))
        if self.size is not None:
            w, h = (int(s) for s in self.size)
            object.__setattr__(self, "size", (w, h))

    def rotation_cam_to_world(self) -> np.ndarray:
        """(3, 3) columns = the OpenCV camera axes (x right, y down, z forward) in world coordinates."""
        eye, target, up = (np.asarray(x) for x in (self.eye, self.target, self.up))
        z = target - eye
        z /= np.linalg.norm(z)
        y = -(up - np.dot(up, z) * z)
        y /= np.linalg.norm(y)
        x = np.cross(y, z)
        return np.stack([x, y, z], axis=1)

    def intrinsics(self, width: int, height: int) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in pixels of the image this camera draws at ``width`` x ``height``.

        OpenCV convention: pixel (u, v) has its centre at integer coordinates, so the image
        centre is ((W - 1) / 2, (H - 1) / 2).
        """
        f = 0.5 * height / math.tan(math.radians(self.fov_deg) / 2.0)
        return f, f, (width - 1) / 2.0, (height - 1) / 2.0

    def project(self, points, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (M, 2) (u right, v down) and depths (M,) in metres of world points."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        pc = (p - np.asarray(self.eye)) @ self.rotation_cam_to_world()
        fx, fy, cx, cy = self.intrinsics(width, height)
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([fx * pc[:, 0] / z + cx, fy * pc[:, 1] / z + cy], axis=1)
        return uv, z


def camera_from_intrinsics(fx: float, fy: float, cx: float, cy: float, width: int, height: int, *,
                           cam_to_world=None, z_near: float = 0.01, z_far: float = 100.0) -> LookAtCamera:
    """The GGUI camera that sees what an OpenCV pinhole camera (x right, y down, z forward) sees.

    Without ``cam_to_world`` the camera sits at the world origin looking down +z, with image
    up = -y: position (0, 0, 0), lookat (0, 0, 1), up (0, -1, 0). ``cam_to_world`` (4, 4) places
    it elsewhere (columns of its rotation = camera axes in world coordinates). The vertical field
    of view is ``2 atan(H / (2 fy))``.

    Limitation: GGUI's projection has no principal-point offset and no separate fx, so the
    image is exact only for cx = (W - 1) / 2, cy = (H - 1) / 2 and fx = fy. Otherwise the drawn
    image is shifted by (cx - (W - 1) / 2, cy - (H - 1) / 2) pixels and scaled horizontally by
    fy / fx relative to the real camera; a ``UserWarning`` says so when the offset exceeds
    ``PRINCIPAL_POINT_TOL_PX`` or fx and fy differ by more than ``ASPECT_TOL``. Crop or pad the
    image (or warp it with the residual homography) where that matters.
    """
    width, height = int(width), int(height)
    if width <= 0 or height <= 0 or fx <= 0 or fy <= 0:
        raise ValueError("camera_from_intrinsics: need positive width, height, fx and fy")
    dx, dy = cx - (width - 1) / 2.0, cy - (height - 1) / 2.0
    if max(abs(dx), abs(dy)) > PRINCIPAL_POINT_TOL_PX or abs(fx - fy) > ASPECT_TOL * fy:
        warnings.warn(
            f"camera_from_intrinsics: GGUI draws with the principal point at the image centre and "
            f"fx = fy; this camera's principal point is off by ({dx:.2f}, {dy:.2f}) px and "
            f"fx / fy = {fx / fy:.4f}, so the image will be shifted / stretched by that much",
            UserWarning, stacklevel=2)
    fov_deg = math.degrees(2.0 * math.atan(0.5 * height / fy))
    if cam_to_world is None:
        eye, target, up = (0.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, -1.0, 0.0)
    else:
        t = np.asarray(cam_to_world, dtype=np.float64)
        if t.shape != (4, 4):
            raise ValueError("camera_from_intrinsics: cam_to_world must be a (4, 4) matrix")
        r, o = t[:3, :3], t[:3, 3]
        eye, target, up = tuple(o), tuple(o + r[:, 2]), tuple(-r[:, 1])
    return LookAtCamera(eye=eye, target=target, up=up, fov_deg=fov_deg, z_near=z_near, z_far=z_far,
                        size=(width, height))


def orbit_cameras(center, radius: float, n: int, elevation_deg: float = 15.0, *, fov_deg: float = 40.0,
                  up=(0.0, -1.0, 0.0), start=(0.0, 0.0, -1.0), size: tuple[int, int] | None = None,
                  z_near: float = 0.01, z_far: float = 100.0) -> list[LookAtCamera]:
    """``n`` cameras on a circle of ``radius`` metres around ``center``, all looking at it (a turntable).

    The circle lies in the plane normal to ``up`` (default -y: the project's OpenCV world, where
    y points down), raised by ``elevation_deg`` towards ``up``. The first camera sits in the
    direction ``start`` from the centre (default -z: on the side of the capturing camera at the
    origin, so view 0 resembles the input view); the others follow at equal azimuth steps,
    turning right-handedly about ``up``.
    """
    if n <= 0 or radius <= 0:
        raise ValueError("orbit_cameras: need n > 0 and radius > 0")
    c = _as_vec3(center, "center")
    u = _as_vec3(up, "up")
    u /= np.linalg.norm(u)
    a = _as_vec3(start, "start")
    a = a - np.dot(a, u) * u
    if np.linalg.norm(a) < 1e-9:
        raise ValueError("orbit_cameras: start must not be parallel to up")
    a /= np.linalg.norm(a)
    b = np.cross(u, a)
    el = math.radians(elevation_deg)
    cams = []
    for k in range(n):
        az = 2.0 * math.pi * k / n
        d = math.cos(el) * (math.cos(az) * a + math.sin(az) * b) + math.sin(el) * u
        cams.append(LookAtCamera(eye=tuple(c + radius * d), target=tuple(c), up=tuple(u), fov_deg=fov_deg,
                                 z_near=z_near, z_far=z_far, size=size))
    return cams


# ---------------------------------------------------------------------------------------------
# Scene content
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Lighting:
    """Lambert lighting: ``ambient`` + a headlight at the camera eye + optional point lights.

    Colours are RGB in [0, 1]; a pixel is ``albedo * (ambient + sum_i light_i * cos_i)``.
    ``Lighting.flat()`` (ambient 1, no lights) draws every albedo exactly: label and mask images.
    """

    ambient: Vec3 = (0.3, 0.3, 0.3)
    headlight: Vec3 | None = (0.7, 0.7, 0.7)
    """Colour of a point light at the camera eye; None for none."""
    point_lights: tuple[tuple[Vec3, Vec3], ...] = field(default_factory=tuple)
    """Extra ((x, y, z) position in metres, (r, g, b) colour) lights, world frame."""

    @classmethod
    def flat(cls) -> "Lighting":
        return cls(ambient=(1.0, 1.0, 1.0), headlight=None, point_lights=())


@dataclass(frozen=True)
class MeshLayer:
    """A triangle mesh to draw: vertices (N, 3) metres, faces (F, 3) vertex indices.

    ``normals`` (N, 3) are optional (area-weighted vertex normals are computed on the device
    otherwise); ``colors`` is None (grey), one RGB colour, or (N, 3) per-vertex RGB, float in
    [0, 1] or uint8. Meshes are drawn two-sided, so open surfaces and either winding show.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None = None
    colors: np.ndarray | Sequence[float] | None = None


@dataclass(frozen=True)
class PointLayer:
    """Points (M, 3) metres drawn as shaded spheres: surfels.

    ``radius`` is one radius or (M,) per-point radii, metres; ``colors`` as for ``MeshLayer``.
    """

    points: np.ndarray
    colors: np.ndarray | Sequence[float] | None = None
    radius: float | np.ndarray = 0.004


def _colour_spec(colors, n: int, default: Vec3, what: str):
    """(uniform RGB tuple, None) or (None, per-element (n, 3) float32 array in [0, 1])."""
    if colors is None:
        return default, None
    c = np.asarray(colors)
    scale = 1.0 / 255.0 if c.dtype == np.uint8 else 1.0
    c = c.astype(np.float32) * np.float32(scale)
    if c.shape == (3,):
        per = None
        uniform = tuple(float(x) for x in c)
        check = c
    elif c.shape == (n, 3):
        per, uniform, check = np.ascontiguousarray(c), None, c
    else:
        raise ValueError(f"{what} colors must be one RGB colour or ({n}, 3), got shape {c.shape}")
    if check.size and (not np.all(np.isfinite(check)) or check.min() < 0.0 or check.max() > 1.0):
        raise ValueError(f"{what} colors must lie in [0, 1] (float) or be uint8")
    return uniform, per


def _vec3_array(a, name: str) -> np.ndarray:
    arr = np.ascontiguousarray(np.asarray(a, dtype=np.float32))
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    return arr


def _next_capacity(n: int, current: int) -> int:
    """Smallest power of two >= n, never below the current capacity (or 64)."""
    return max(current, 64, 1 << max(0, int(n - 1).bit_length()))


# ---------------------------------------------------------------------------------------------
# Kernels
# ---------------------------------------------------------------------------------------------


@ti.kernel
def _kernel_load_vec3(src: ti.types.ndarray(dtype=ti.math.vec3, ndim=1), dst: ti.template()):
    for i in range(src.shape[0]):
        dst[i] = src[i]


@ti.kernel
def _kernel_load_indices(src: ti.types.ndarray(dtype=ti.i32, ndim=1), dst: ti.template()):
    for i in range(src.shape[0]):
        dst[i] = src[i]


@ti.kernel
def _kernel_vertex_normals(vertices: ti.template(), indices: ti.template(), normals: ti.template(),
                           n_vertices: ti.i32, n_faces: ti.i32):
    """Area-weighted vertex normals: the sum of the adjacent faces' (unnormalised) cross products."""
    for i in range(n_vertices):
        normals[i] = ti.math.vec3(0.0)
    for f in range(n_faces):
        ia, ib, ic = indices[3 * f], indices[3 * f + 1], indices[3 * f + 2]
        a, b, c = vertices[ia], vertices[ib], vertices[ic]
        n = (b - a).cross(c - a)
        ti.atomic_add(normals[ia], n)
        ti.atomic_add(normals[ib], n)
        ti.atomic_add(normals[ic], n)
    for i in range(n_vertices):
        n = normals[i]
        length = n.norm()
        normals[i] = n / length if length > 1e-20 else ti.math.vec3(0.0, 0.0, -1.0)


@ti.func
def _func_sprite_radius(p, r, eye, forward, aspect_hw):
    """The radius to hand GGUI so that its sprite of a point at p covers fy * r / depth pixels.

    GGUI draws r_in * W / (2 tan(fov_y / 2) * |p - eye|) pixels; a pinhole shows
    r * H / (2 tan(fov_y / 2) * depth), hence r_in = r * (H / W) * |p - eye| / depth.
    """
    d = p - eye
    depth = ti.max(d.dot(forward), 1e-9)
    return r * aspect_hw * d.norm() / depth


@ti.kernel
def _kernel_radius_uniform(points: ti.template(), radius: ti.template(), n: ti.i32, r: ti.f32,
                           eye: ti.math.vec3, forward: ti.math.vec3, aspect_hw: ti.f32):
    for i in range(n):
        radius[i] = _func_sprite_radius(points[i], r, eye, forward, aspect_hw)


@ti.kernel
def _kernel_radius_per_point(points: ti.template(), src: ti.types.ndarray(dtype=ti.f32, ndim=1),
                             radius: ti.template(), eye: ti.math.vec3, forward: ti.math.vec3,
                             aspect_hw: ti.f32):
    for i in range(src.shape[0]):
        radius[i] = _func_sprite_radius(points[i], src[i], eye, forward, aspect_hw)


# ---------------------------------------------------------------------------------------------
# The renderer
# ---------------------------------------------------------------------------------------------


def _destroy_window(window) -> None:
    """Destroy a GGUI window with a scratch directory as the working directory.

    GGUI's Dear ImGui context writes ``imgui.ini`` into the current directory when the window
    is destroyed (explicitly or when the process ends); Taichi offers no way to turn that off.
    """
    try:
        cwd = os.getcwd()
    except OSError:
        window.destroy()
        return
    with tempfile.TemporaryDirectory(prefix="tifusion-ggui-") as scratch:
        os.chdir(scratch)
        try:
            window.destroy()
        finally:
            os.chdir(cwd)


# The one open window of this process (GGUI cannot keep several safely: see OfflineRenderer).
_open_window: dict = {}


def _release_window(window, token) -> None:
    """Destroy the process's open window (finalizer of its renderer: close, collection or exit)."""
    if _open_window.get("token") is token:
        _open_window.clear()
    _destroy_window(window)


def _buffer_to_image(buf: np.ndarray) -> np.ndarray:
    """GGUI's (W, H, 4) float buffer, rows bottom-up, to an (H, W, 3) uint8 image, rows top-down."""
    rgb = buf[:, ::-1, :3].transpose(1, 0, 2)
    return np.ascontiguousarray(np.rint(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8))


@data_oriented
class OfflineRenderer:
    """One hidden GGUI window of ``width`` x ``height`` pixels and the fields that feed it.

    Fields (capacity grows to the next power of two when an input is larger than any before;
    the old fields' SNode tree is destroyed then, never per frame):

    - mesh group, ``cap_v`` vertices / ``cap_f`` faces:
      ``mesh_vertices`` (cap_v,) vec3 f32, metres; ``mesh_normals`` (cap_v,) vec3 f32, unit;
      ``mesh_colors`` (cap_v,) vec3 f32, RGB in [0, 1]; ``mesh_indices`` (3 cap_f,) i32, the
      faces' vertex indices, flat (GGUI's index layout; also read by the normal kernel).
    - point group, ``cap_p`` points: ``points`` (cap_p,) vec3 f32, metres; ``point_colors``
      (cap_p,) vec3 f32, RGB in [0, 1]; ``point_radius`` (cap_p,) f32, the radius handed to
      GGUI (already corrected by ``_func_sprite_radius``, so not metres).

    Build it after ``tifusion.init`` (CPU or CUDA: GGUI draws through Vulkan either way) and
    reuse it for every image of that size; it is invalid after ``ti.reset``. Raises
    ``RenderUnavailable`` when no Vulkan device exists.
    """

    def __init__(self, width: int, height: int, *, background: Vec3 = (0.0, 0.0, 0.0),
                 warmup_frames: int = 2, frames_per_capture: int = 1):
        require_init()
        self.width, self.height = int(width), int(height)
        if self.width <= 0 or self.height <= 0:
            raise ValueError("OfflineRenderer: width and height must be positive")
        self.background = tuple(float(x) for x in background)
        self.frames_per_capture = max(1, int(frames_per_capture))
        if not vulkan_available():
            raise RenderUnavailable(
                "Taichi GGUI needs a Vulkan driver and none was found (on a CPU-only Debian/Ubuntu "
                "machine: apt-get install mesa-vulkan-drivers libvulkan1)")
        owner = _open_window.get("owner")
        if owner is not None and owner() is not None:
            raise RuntimeError("OfflineRenderer: another renderer is still open; close() it first (GGUI "
                               "windows share one Dear ImGui context, and closing one of several "
                               "crashes the others)")
        try:
            self._window = ti.ui.Window("tifusion offline", (self.width, self.height), vsync=False,
                                        show_window=False)
        except RuntimeError as exc:
            raise RenderUnavailable(f"Taichi GGUI could not open an offscreen window: {exc}") from exc
        self._runtime = weakref.ref(_ti_impl.get_runtime())
        # Runs at close(), when the renderer is collected, or at interpreter exit, whichever
        # comes first (it holds the window, not the renderer). Destroying the one open window
        # after ti.reset() ran cleanly on lavapipe and on NVIDIA, so close() always destroys it.
        token = object()
        _open_window.update(token=token, owner=weakref.ref(self))
        self._finalizer = weakref.finalize(self, _release_window, self._window, token)
        self._canvas = self._window.get_canvas()
        self._scene = self._window.get_scene()
        self._camera = ti.ui.Camera()
        self._mesh_tree = None
        self._point_tree = None
        # GGUI's mesh shader computes model = I * (1 - has_attr) + transform * has_attr and
        # scene.mesh leaves the transform buffer uninitialised, so a NaN/inf left there removes
        # the mesh (meshes vanished at random on lavapipe). Every mesh goes through
        # mesh_instance with this (1, 4, 4) identity instead.
        fb = ti.FieldsBuilder()
        self._identity = ti.Matrix.field(4, 4, ti.f32)
        fb.dense(ti.i, 1).place(self._identity)
        self._identity_tree = fb.finalize()
        self._identity.from_numpy(np.eye(4, dtype=np.float32)[None])
        self.cap_v = self.cap_f = self.cap_p = 0
        for _ in range(max(0, int(warmup_frames))):
            self._declare_frame(LookAtCamera(), None, None, Lighting.flat(), self.background)
            self._window.get_image_buffer_as_numpy()

    # -- lifetime ------------------------------------------------------------------------------

    def _check_alive(self):
        if self._window is None:
            raise RuntimeError("OfflineRenderer: used after close()")
        if self._runtime() is not _ti_impl.get_runtime():
            raise RuntimeError("OfflineRenderer: Taichi was reset or re-initialised since this renderer "
                               "was built; build a new one")

    def close(self) -> None:
        """Destroy the window and the fields (safe to call twice, and after ``ti.reset``)."""
        if self._window is None:
            return
        if self._runtime() is _ti_impl.get_runtime():
            for tree in (self._mesh_tree, self._point_tree, self._identity_tree):
                if tree is not None:
                    tree.destroy()
        self._finalizer()
        self._mesh_tree = self._point_tree = self._identity_tree = None
        self._window = self._canvas = self._scene = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- fields --------------------------------------------------------------------------------

    def _ensure_mesh_capacity(self, n_vertices: int, n_faces: int) -> None:
        if n_vertices <= self.cap_v and n_faces <= self.cap_f:
            return
        cap_v, cap_f = _next_capacity(n_vertices, self.cap_v), _next_capacity(n_faces, self.cap_f)
        if self._mesh_tree is not None:
            self._mesh_tree.destroy()
        fb = ti.FieldsBuilder()
        self.mesh_vertices = ti.Vector.field(3, ti.f32)
        self.mesh_normals = ti.Vector.field(3, ti.f32)
        self.mesh_colors = ti.Vector.field(3, ti.f32)
        self.mesh_indices = ti.field(ti.i32)
        for f in (self.mesh_vertices, self.mesh_normals, self.mesh_colors):
            fb.dense(ti.i, cap_v).place(f)
        fb.dense(ti.i, 3 * cap_f).place(self.mesh_indices)
        self._mesh_tree = fb.finalize()
        self.cap_v, self.cap_f = cap_v, cap_f

    def _ensure_point_capacity(self, n_points: int) -> None:
        if n_points <= self.cap_p:
            return
        cap_p = _next_capacity(n_points, self.cap_p)
        if self._point_tree is not None:
            self._point_tree.destroy()
        fb = ti.FieldsBuilder()
        self.points = ti.Vector.field(3, ti.f32)
        self.point_colors = ti.Vector.field(3, ti.f32)
        self.point_radius = ti.field(ti.f32)
        for f in (self.points, self.point_colors, self.point_radius):
            fb.dense(ti.i, cap_p).place(f)
        self._point_tree = fb.finalize()
        self.cap_p = cap_p

    # -- loading -------------------------------------------------------------------------------

    def _load_mesh(self, mesh: MeshLayer):
        """Copy a mesh into the fields; returns what ``scene.mesh`` needs to declare it."""
        v = _vec3_array(mesh.vertices, "vertices")
        faces = np.asarray(mesh.faces)
        if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
            raise ValueError(f"faces must be an integer array of shape (F, 3), got {faces.dtype} {faces.shape}")
        n, nf = v.shape[0], faces.shape[0]
        if n == 0 or nf == 0:
            return None
        if faces.min() < 0 or faces.max() >= n:
            raise ValueError(f"faces index vertices outside [0, {n})")
        faces = np.ascontiguousarray(faces, dtype=np.int32)
        uniform, per_vertex = _colour_spec(mesh.colors, n, DEFAULT_MESH_COLOR, "mesh")
        self._ensure_mesh_capacity(n, nf)
        _kernel_load_vec3(v, self.mesh_vertices)
        _kernel_load_indices(faces.reshape(-1), self.mesh_indices)
        if mesh.normals is None:
            _kernel_vertex_normals(self.mesh_vertices, self.mesh_indices, self.mesh_normals, n, nf)
        else:
            nrm = _vec3_array(mesh.normals, "normals")
            if nrm.shape[0] != n:
                raise ValueError(f"normals must have shape ({n}, 3), got {nrm.shape}")
            _kernel_load_vec3(nrm, self.mesh_normals)
        if per_vertex is not None:
            _kernel_load_vec3(per_vertex, self.mesh_colors)
        return dict(n_indices=3 * nf, n_vertices=n, uniform=uniform, per_vertex=per_vertex is not None)

    def _load_points(self, pts: PointLayer, camera: LookAtCamera):
        p = _vec3_array(pts.points, "points")
        m = p.shape[0]
        if m == 0:
            return None
        uniform, per_point = _colour_spec(pts.colors, m, DEFAULT_POINT_COLOR, "point")
        radius = np.asarray(pts.radius, dtype=np.float32)
        if radius.ndim == 0:
            if not (np.isfinite(radius) and radius >= 0):
                raise ValueError("point radius must be finite and >= 0")
        elif radius.shape != (m,) or not np.all(np.isfinite(radius)) or radius.min() < 0:
            raise ValueError(f"point radius must be one number or ({m},) finite values >= 0")
        self._ensure_point_capacity(m)
        _kernel_load_vec3(p, self.points)
        if per_point is not None:
            _kernel_load_vec3(per_point, self.point_colors)
        eye = ti.math.vec3(*camera.eye)
        fwd = ti.math.vec3(*camera.rotation_cam_to_world()[:, 2])
        aspect_hw = self.height / self.width
        if radius.ndim == 0:
            _kernel_radius_uniform(self.points, self.point_radius, m, float(radius), eye, fwd, aspect_hw)
        else:
            _kernel_radius_per_point(self.points, np.ascontiguousarray(radius), self.point_radius, eye, fwd,
                                     aspect_hw)
        return dict(n_points=m, uniform=uniform, per_point=per_point is not None)

    # -- drawing -------------------------------------------------------------------------------

    def _declare_frame(self, camera: LookAtCamera, mesh_args, point_args, lighting: Lighting, background):
        cam = self._camera
        cam.position(*camera.eye)
        cam.lookat(*camera.target)
        cam.up(*camera.up)
        cam.projection_mode(ti.ui.ProjectionMode.Perspective)
        cam.fov(float(camera.fov_deg))
        cam.z_near(float(camera.z_near))
        cam.z_far(float(camera.z_far))
        scene = self._scene
        scene.set_camera(cam)
        scene.ambient_light(tuple(float(x) for x in lighting.ambient))
        if lighting.headlight is not None:
            scene.point_light(camera.eye, tuple(float(x) for x in lighting.headlight))
        for pos, col in lighting.point_lights:
            scene.point_light(tuple(float(x) for x in pos), tuple(float(x) for x in col))
        if lighting.headlight is None and not lighting.point_lights:
            # GGUI sizes its light buffer by the light count and binds it unconditionally; keep
            # it non-empty. A black light adds nothing to the image.
            scene.point_light(camera.eye, (0.0, 0.0, 0.0))
        if mesh_args is not None:
            # mesh_instance with an explicit identity, not mesh: see _identity in __init__.
            scene.mesh_instance(self.mesh_vertices, indices=self.mesh_indices, normals=self.mesh_normals,
                                color=mesh_args["uniform"] or DEFAULT_MESH_COLOR,
                                per_vertex_color=self.mesh_colors if mesh_args["per_vertex"] else None,
                                two_sided=True, transforms=self._identity, vertex_count=mesh_args["n_vertices"],
                                index_count=mesh_args["n_indices"])
        if point_args is not None:
            scene.particles(self.points, radius=0.0,
                            color=point_args["uniform"] or DEFAULT_POINT_COLOR,
                            per_vertex_color=self.point_colors if point_args["per_point"] else None,
                            per_vertex_radius=self.point_radius, index_count=point_args["n_points"])
        self._canvas.set_background_color(tuple(float(x) for x in background))
        self._canvas.scene(scene)

    def render(self, camera: LookAtCamera, *, mesh: MeshLayer | None = None, points: PointLayer | None = None,
               lighting: Lighting | None = None, background: Vec3 | None = None) -> np.ndarray:
        """Draw a mesh and/or points (depth-tested together) and return an (H, W, 3) uint8 RGB image."""
        self._check_alive()
        if camera.size is not None and camera.size != (self.width, self.height):
            raise ValueError(f"camera was made for a {camera.size[0]}x{camera.size[1]} image, this renderer "
                             f"draws {self.width}x{self.height}")
        lighting = Lighting() if lighting is None else lighting
        background = self.background if background is None else tuple(float(x) for x in background)
        mesh_args = self._load_mesh(mesh) if mesh is not None else None
        point_args = self._load_points(points, camera) if points is not None else None
        buf = None
        for _ in range(self.frames_per_capture):
            self._declare_frame(camera, mesh_args, point_args, lighting, background)
            buf = self._window.get_image_buffer_as_numpy()
        return _buffer_to_image(buf)

    def render_mesh(self, vertices, faces, *, camera: LookAtCamera, normals=None, colors=None,
                    lighting: Lighting | None = None, background: Vec3 | None = None) -> np.ndarray:
        """Draw one triangle mesh; see ``MeshLayer`` for the arguments. Returns (H, W, 3) uint8."""
        return self.render(camera, mesh=MeshLayer(vertices, faces, normals, colors), lighting=lighting,
                           background=background)

    def render_points(self, points, *, camera: LookAtCamera, colors=None, radius: float | np.ndarray = 0.004,
                      lighting: Lighting | None = None, background: Vec3 | None = None) -> np.ndarray:
        """Draw points as spheres of ``radius`` metres (one or per point). Returns (H, W, 3) uint8."""
        return self.render(camera, points=PointLayer(points, colors, radius), lighting=lighting,
                           background=background)


# ---------------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------------


def save_png(path, image) -> pathlib.Path:
    """Write an RGB(A) or grey image as PNG, atomically: a temporary file beside it, then os.replace.

    ``image``: (H, W) grey, (H, W, 3) RGB or (H, W, 4) RGBA, uint8 or uint16 (a depth map in mm,
    say). A reader sees either the old file or the whole new one; if anything fails, the old
    file is left as it was and the temporary file is removed.
    """
    path = pathlib.Path(path)
    img = np.asarray(image)
    import cv2  # here, not at import: drawing needs no OpenCV

    if img.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"save_png: image must be uint8 or uint16, got {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_RGBA2BGRA)
    elif img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    elif img.ndim != 2:
        raise ValueError(f"save_png: image must be (H, W), (H, W, 3) or (H, W, 4), got {img.shape}")
    if img.size == 0:
        raise ValueError("save_png: empty image")
    ok, encoded = cv2.imencode(".png", np.ascontiguousarray(img))
    if not ok:
        raise OSError(f"save_png: PNG encoding failed for {path}")
    from .io.atomic import atomic_write_bytes

    atomic_write_bytes(path, encoded.tobytes(), fsync=True)
    return path
