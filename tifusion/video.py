"""Images and videos of a reconstruction: the live model beside the input depth, and a turntable.

- ``FrameCompositor``: one frame's picture, ``(H, 2W, 3)`` uint8 RGB. Left: the live surfels
  drawn from the input camera (``camera_from_intrinsics``), coloured by their normals (default) or
  by their observed colours, with an optional posed body mesh over them; right: the input depth,
  colour-mapped. One ``OfflineRenderer`` of the input size draws every frame and the turntable.
- ``Mp4Writer``: MP4 through OpenCV's ``VideoWriter`` (fourcc ``mp4v``), written to a temporary
  file beside the target and renamed over it when closed.
- ``render_turntable``: N views of the reference model on a circle around it (``orbit_cameras``).
- ``RunRenderer``: the per-frame sink a reconstruction loop (or ``render_run``) feeds:
  ``add_frame(index, live_surfels, depth, body_mesh=None)`` per frame, ``finish()`` at the end.
- ``render_run(out)``: ``tifusion render OUT``, after the fact, from the files a run wrote
  (``check_run`` checks them first, without Taichi).

Files, under ``OUT/renders/``: ``frames/frame_{index:05d}.png`` (index = the input frame index),
``live.mp4`` (the frames in order), ``turntable/view_{k:03d}.png`` and ``turntable.mp4``. Each
is written atomically (temporary file, then rename).

Drawing decisions:

- Normal shading colours a surfel ``0.5 + 0.5 (nx, -ny, -nz)`` (its camera-frame normal in the
  x right / y up / z towards-the-viewer convention of normal maps): a surface facing the camera is
  light blue, one facing right is pink, one facing up is light green. Colour shading draws the
  stored RGB. Both are drawn unlit (``Lighting.flat()``): GGUI lights particles as spheres, not
  with the surfel's normal, so lighting would add nothing true. Each surfel is a disc of its own
  radius (metres), ``fy r / z`` pixels across at depth z.
- The body mesh: GGUI 1.7.4 draws meshes and particles opaque (no alpha in ``scene.mesh`` or
  ``scene.particles``), so the body is drawn in a second pass on its own (Lambert-lit,
  ``body_color``) and alpha-blended in numpy over its silhouette with weight ``body_alpha``
  (default 0.4). It is therefore seen *through* the surfels, in front of them or not, which is
  what a fit check wants: where the body and the model disagree, both stay visible.
- The depth half uses OpenCV's TURBO colour map, near = red, far = blue, over a display range
  (``depth_range`` metres; by default the 1st to 99th percentile of the frame's valid depth;
  ``RunRenderer`` fixes the first frame's range for the whole video so colours do not flicker).
  Pixels without a measurement (depth 0 or not finite) are black (0, 0, 0) and no valid pixel is:
  the colour map never yields black.
- GGUI's camera puts the principal point at the image centre and has one focal length (see
  ``tifusion.render``). The compositor draws with fy and shifts the picture by the principal
  point's offset rounded to whole pixels, so a surfel lands within half a pixel of its pinhole
  projection; fx != fy (beyond ``render.ASPECT_TOL``) is not corrected and warns once.
- MP4 frames must have even sizes for the mp4v encoder (FFmpeg silently crops an odd one): an
  odd width or height is padded by one black column / row at the right / bottom.
"""

import errno
import math
import os
import secrets
import sys
import warnings
from pathlib import Path

import numpy as np

from . import render
from .render import Lighting, MeshLayer, PointLayer, camera_from_intrinsics, orbit_cameras, save_png

__all__ = ["FrameCompositor", "Mp4Writer", "RunRenderer", "VideoWriterError", "colorize_depth",
           "depth_display_range", "normal_colors", "check_run", "render_run", "render_turntable", "turntable_cameras",
           "SHADES"]

SHADES = ("normal", "color")
BODY_RGB = (0.95, 0.78, 0.30)
BODY_ALPHA = 0.4
DEFAULT_RADIUS_M = 0.003          # used for surfels that come without a radius
TURNTABLE_FOV_DEG = 40.0
TURNTABLE_ELEVATION_DEG = 10.0
TURNTABLE_MARGIN = 1.15           # camera distance / the distance at which the model just fits
DEFAULT_FPS = 30.0


class VideoWriterError(OSError):
    """OpenCV cannot open (or finish) an MP4 file; names the file."""


# ---------------------------------------------------------------------------------------------
# Colours
# ---------------------------------------------------------------------------------------------


def normal_colors(normals) -> np.ndarray:
    """(n, 3) float32 RGB in [0, 1] of camera-frame unit normals (n, 3): 0.5 + 0.5 (nx, -ny, -nz)."""
    n = np.asarray(normals, dtype=np.float32).reshape(-1, 3)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(length > 1e-12, n / np.maximum(length, 1e-12), np.float32(0.0))
    return np.clip(0.5 + 0.5 * n * np.array([1.0, -1.0, -1.0], np.float32), 0.0, 1.0).astype(np.float32)


def depth_display_range(depth, percentiles=(1.0, 99.0)) -> tuple[float, float]:
    """(near, far) metres: the given percentiles of the valid (> 0, finite) depth; (0.5, 4.5) if none."""
    d = np.asarray(depth, dtype=np.float32)
    valid = d[np.isfinite(d) & (d > 0)]
    if valid.size == 0:
        return 0.5, 4.5
    near, far = (float(x) for x in np.percentile(valid, percentiles))
    return near, max(far, near + 1e-3)


def colorize_depth(depth, depth_range=None) -> np.ndarray:
    """A depth image (H, W) metres as (H, W, 3) uint8 RGB: TURBO, near red, far blue, invalid black.

    ``depth_range`` = (near, far) metres (default ``depth_display_range(depth)``); depths outside
    it are clamped to its ends.
    """
    import cv2

    d = np.asarray(depth, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"depth must be an (H, W) image in metres, got shape {d.shape}")
    valid = np.isfinite(d) & (d > 0)
    near, far = depth_display_range(d) if depth_range is None else (float(depth_range[0]), float(depth_range[1]))
    if not far > near:
        raise ValueError(f"depth_range must be (near, far) with far > near, got {depth_range!r}")
    t = np.clip((far - np.where(valid, d, far)) / (far - near), 0.0, 1.0)       # 1 = near
    bgr = cv2.applyColorMap(np.rint(255.0 * t).astype(np.uint8), cv2.COLORMAP_TURBO)
    rgb = bgr[..., ::-1]
    return np.ascontiguousarray(np.where(valid[..., None], rgb, np.uint8(0)))


def _shift_image(img: np.ndarray, dx: int, dy: int, fill) -> np.ndarray:
    """``img`` moved right by dx and down by dy pixels, uncovered pixels set to ``fill``."""
    if dx == 0 and dy == 0:
        return img
    h, w = img.shape[:2]
    out = np.empty_like(img)
    out[...] = np.asarray(fill, dtype=img.dtype)
    ys, yd = (slice(0, h - dy), slice(dy, h)) if dy >= 0 else (slice(-dy, h), slice(0, h + dy))
    xs, xd = (slice(0, w - dx), slice(dx, w)) if dx >= 0 else (slice(-dx, w), slice(0, w + dx))
    if abs(dx) < w and abs(dy) < h:
        out[yd, xd] = img[ys, xs]
    return out


def _intrinsics_values(intrinsics) -> dict:
    """width, height, fx, fy, cx, cy of an ``Intrinsics`` or of a mapping with those keys."""
    keys = ("width", "height", "fx", "fy", "cx", "cy")
    if isinstance(intrinsics, dict):
        missing = [k for k in keys if k not in intrinsics]
        if missing:
            raise ValueError(f"intrinsics: missing {', '.join(missing)}")
        vals = {k: intrinsics[k] for k in keys}
    else:
        vals = {k: getattr(intrinsics, k) for k in keys}
    vals["width"], vals["height"] = int(vals["width"]), int(vals["height"])
    for k in keys[2:]:
        vals[k] = float(vals[k])
    return vals


def _surfel_arrays(surfels: dict, what: str):
    """position (n, 3), normal (n, 3) or None, color (n, 3) or None, radius (n,) of a surfel dict."""
    if "position" not in surfels:
        raise ValueError(f"{what}: needs 'position' (n, 3) metres")
    pos = np.asarray(surfels["position"], dtype=np.float32).reshape(-1, 3)
    n = len(pos)
    normal = surfels.get("normal")
    normal = None if normal is None else np.asarray(normal, dtype=np.float32).reshape(-1, 3)
    color = surfels.get("color")
    color = None if color is None else np.asarray(color).reshape(-1, 3)
    radius = surfels.get("radius")
    radius = (np.full(n, DEFAULT_RADIUS_M, np.float32) if radius is None
              else np.asarray(radius, dtype=np.float32).reshape(-1))
    for name, a in (("normal", normal), ("color", color), ("radius", radius)):
        if a is not None and len(a) != n:
            raise ValueError(f"{what}: '{name}' has {len(a)} rows for {n} positions")
    keep = np.isfinite(pos).all(axis=1) & np.isfinite(radius) & (radius >= 0)
    if normal is not None:
        keep &= np.isfinite(normal).all(axis=1)
    if not keep.all():
        pos, radius = pos[keep], radius[keep]
        normal = None if normal is None else normal[keep]
        color = None if color is None else color[keep]
    return pos, normal, color, radius


def _body_layer(body_mesh, color) -> MeshLayer | None:
    """A MeshLayer of ``body_mesh``: a MeshLayer, (vertices, faces) or {"vertices", "faces"}."""
    if body_mesh is None:
        return None
    if isinstance(body_mesh, MeshLayer):
        return body_mesh
    if isinstance(body_mesh, dict):
        v, f = body_mesh["vertices"], body_mesh["faces"]
    else:
        v, f = body_mesh
    return MeshLayer(np.asarray(v, dtype=np.float32), np.asarray(f), colors=color)


# ---------------------------------------------------------------------------------------------
# One frame
# ---------------------------------------------------------------------------------------------


class FrameCompositor:
    """Draws frames (H, 2W, 3) uint8 of one camera: the live surfels beside the input depth.

    Args:
        intrinsics: the input camera: a ``tifusion.io.Intrinsics`` or a mapping with width,
            height (pixels), fx, fy, cx, cy (pixels).
        shade: "normal" (default) or "color" (see the module docstring).
        body_alpha: weight of the body mesh in the blend over its silhouette, in [0, 1].
        body_color: RGB in [0, 1] of the body mesh.
        depth_range: (near, far) metres of the depth colour map, or None for each frame's own.
        background: RGB in [0, 1] behind the surfels.
        renderer: an open ``OfflineRenderer`` of the input size to draw with (it stays open on
            ``close``); by default the compositor opens its own and closes it on ``close``.

    Needs ``tifusion.init`` first and a Vulkan device (``render.RenderUnavailable`` otherwise).
    Only one GGUI window can be open per process (``tifusion.render``): close other renderers
    first, and close this one (``close`` or ``with``) before opening another.
    """

    def __init__(self, intrinsics, *, shade: str = "normal", body_alpha: float = BODY_ALPHA,
                 body_color=BODY_RGB, depth_range=None, background=(0.0, 0.0, 0.0), renderer=None):
        if shade not in SHADES:
            raise ValueError(f"shade must be one of {', '.join(SHADES)}, not {shade!r}")
        if not 0.0 <= float(body_alpha) <= 1.0:
            raise ValueError(f"body_alpha must lie in [0, 1], got {body_alpha}")
        k = _intrinsics_values(intrinsics)
        self.width, self.height = k["width"], k["height"]
        self.fx, self.fy, self.cx, self.cy = k["fx"], k["fy"], k["cx"], k["cy"]
        self.shade = shade
        self.body_alpha = float(body_alpha)
        self.body_color = tuple(float(c) for c in body_color)
        self.depth_range = None if depth_range is None else (float(depth_range[0]), float(depth_range[1]))
        self.background = tuple(float(c) for c in background)
        w, h = self.width, self.height
        # GGUI draws with the principal point at the centre: draw the centred camera of focal fy,
        # then move the picture by the real principal point's offset (whole pixels).
        self.camera = camera_from_intrinsics(self.fy, self.fy, (w - 1) / 2.0, (h - 1) / 2.0, w, h)
        self.shift = (int(round(self.cx - (w - 1) / 2.0)), int(round(self.cy - (h - 1) / 2.0)))
        if abs(self.fx - self.fy) > render.ASPECT_TOL * self.fy:
            warnings.warn(f"FrameCompositor: fx / fy = {self.fx / self.fy:.4f}; the surfels are drawn with "
                          f"fy for both axes, so they are stretched horizontally by that much against the "
                          f"depth image", UserWarning, stacklevel=2)
        if renderer is None:
            self.renderer = render.OfflineRenderer(w, h, background=self.background)
            self._owns_renderer = True
        else:
            if (renderer.width, renderer.height) != (w, h):
                raise ValueError(f"renderer draws {renderer.width}x{renderer.height}, the camera is {w}x{h}")
            self.renderer = renderer
            self._owns_renderer = False

    # -- lifetime ------------------------------------------------------------------------------

    def close(self) -> None:
        """Close the renderer if the compositor opened it (safe to call twice)."""
        if self._owns_renderer and self.renderer is not None:
            self.renderer.close()
        self.renderer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- drawing -------------------------------------------------------------------------------

    def surfel_colors(self, normal, color, what: str = "surfels") -> np.ndarray | None:
        """The per-surfel RGB of the chosen shading: (n, 3) float32 in [0, 1] or uint8."""
        if self.shade == "normal":
            if normal is None:
                raise ValueError(f"{what}: shade='normal' needs 'normal' (n, 3)")
            return normal_colors(normal)
        if color is None:
            raise ValueError(f"{what}: shade='color' needs 'color' (n, 3) uint8 (or float in [0, 1])")
        return np.ascontiguousarray(color)

    def render_surfels(self, surfels: dict, camera=None, *, what: str = "surfels") -> np.ndarray:
        """(H, W, 3) uint8 of surfels (position (n, 3) m, normal, color (n, 3) uint8, radius (n,) m).

        ``camera`` defaults to the input camera (whose picture is then shifted to the real
        principal point); another ``LookAtCamera`` of the same size is drawn as it is.
        """
        self._check_open()
        pos, normal, color, radius = _surfel_arrays(surfels, what)
        points = None
        if len(pos):
            points = PointLayer(pos, self.surfel_colors(normal, color, what), radius)
        img = self.renderer.render(self.camera if camera is None else camera, points=points,
                                   lighting=Lighting.flat(), background=self.background)
        return self._shifted(img, self.background) if camera is None else img

    def render_body(self, body_mesh) -> tuple[np.ndarray, np.ndarray]:
        """The body mesh alone from the input camera: (H, W, 3) uint8 image and (H, W) bool silhouette."""
        self._check_open()
        layer = _body_layer(body_mesh, self.body_color)
        # Drawn on black under Lambert light with an ambient term: every covered pixel is lit
        # above black (ambient 0.3 x a non-black colour), so "not black" is the silhouette.
        img = self.renderer.render(self.camera, mesh=layer, lighting=Lighting(), background=(0.0, 0.0, 0.0))
        img = self._shifted(img, (0.0, 0.0, 0.0))
        return img, img.max(axis=2) > 0

    def composite(self, surfels: dict, depth, body_mesh=None) -> np.ndarray:
        """One frame, (H, 2W, 3) uint8 RGB: the live surfels (with the body blended over them) | depth.

        surfels: dict of numpy arrays in the input camera's frame (x right, y down, z forward),
            metres: position (n, 3); normal (n, 3) unit (shade "normal"); color (n, 3) uint8
            (shade "color"); radius (n,) metres (default 3 mm). Non-finite rows are dropped.
        depth: (H, W) metres, 0 = no measurement.
        body_mesh: None, a ``MeshLayer``, (vertices (N, 3) m, faces (F, 3)) or a dict of both.
        """
        d = np.asarray(depth, dtype=np.float32)
        if d.shape != (self.height, self.width):
            raise ValueError(f"depth is {d.shape[1] if d.ndim == 2 else '?'}x{d.shape[0]}, "
                             f"the camera is {self.width}x{self.height}")
        left = self.render_surfels(surfels, what="live surfels")
        if body_mesh is not None:
            body, mask = self.render_body(body_mesh)
            a = self.body_alpha
            blend = np.rint((1.0 - a) * left[mask].astype(np.float32) + a * body[mask].astype(np.float32))
            left[mask] = np.clip(blend, 0, 255).astype(np.uint8)
        right = colorize_depth(d, self.depth_range)
        return np.ascontiguousarray(np.concatenate([left, right], axis=1))

    def _shifted(self, img, fill):
        fill = np.rint(np.asarray(fill, dtype=np.float64) * 255.0).astype(np.uint8)
        return _shift_image(img, self.shift[0], self.shift[1], fill)

    def _check_open(self):
        if self.renderer is None:
            raise RuntimeError("FrameCompositor: used after close()")


# ---------------------------------------------------------------------------------------------
# MP4
# ---------------------------------------------------------------------------------------------


class Mp4Writer:
    """Frames (H, W, 3) uint8 RGB to an MP4 file (OpenCV ``VideoWriter``, fourcc ``mp4v``).

    The file is written as ``.<name>.<random>.tmp.mp4`` beside ``path`` and renamed over
    ``path`` by ``close()``; ``abort()`` (or an exception inside a ``with`` block) removes it,
    leaving whatever was at ``path`` before. The size is fixed by the first frame (padded to even
    sizes, see the module docstring). ``close()`` with no frame written writes nothing and
    returns None. Raises ``VideoWriterError`` (an OSError naming the file) when OpenCV cannot
    open a writer (an OpenCV build without FFmpeg, an unwritable folder).
    """

    def __init__(self, path, fps: float = DEFAULT_FPS, fourcc: str = "mp4v"):
        self.path = Path(path)
        self.fps = float(fps)
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"fps must be a positive number, got {fps!r}")
        if len(fourcc) != 4:
            raise ValueError(f"fourcc must be 4 characters, got {fourcc!r}")
        self.fourcc = fourcc
        self.frames = 0
        self.size = None                # (width, height) of the frames given, before padding
        self._writer = None
        self._tmp = None
        self._done = False
        self._result = None

    def _open(self, width: int, height: int):
        import cv2

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.parent / f".{self.path.stem}.{secrets.token_hex(6)}.tmp{self.path.suffix or '.mp4'}"
        padded = (width + width % 2, height + height % 2)
        writer = cv2.VideoWriter(str(self._tmp), cv2.VideoWriter_fourcc(*self.fourcc), self.fps, padded)
        if not writer.isOpened():
            writer.release()
            self._remove_tmp()
            raise VideoWriterError(errno.EIO, f"OpenCV could not open a video writer (fourcc "
                                              f"{self.fourcc!r}, {padded[0]}x{padded[1]}); its build may lack "
                                              f"FFmpeg video output, or the folder is not writable",
                                   str(self.path))
        self._writer = writer
        self.size = (width, height)

    def write(self, image) -> None:
        """Append one frame: (H, W, 3) uint8 RGB, the size of the first frame."""
        if self._done:
            raise RuntimeError(f"Mp4Writer({self.path}): write after close() or abort()")
        img = np.asarray(image)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValueError(f"frames must be (H, W, 3) uint8 RGB, got {img.dtype} {img.shape}")
        h, w = img.shape[:2]
        if self._writer is None:
            self._open(w, h)
        elif (w, h) != self.size:
            raise ValueError(f"frame {self.frames} is {w}x{h}, the video is {self.size[0]}x{self.size[1]}")
        bgr = img[..., ::-1]
        if w % 2 or h % 2:
            bgr = np.pad(bgr, ((0, h % 2), (0, w % 2), (0, 0)))
        self._writer.write(np.ascontiguousarray(bgr))
        self.frames += 1

    def close(self) -> Path | None:
        """Finish the file and move it over ``path``; returns the path (None if no frame came)."""
        if self._done:
            return self._result
        self._done = True
        if self._writer is None:
            return None
        self._writer.release()
        self._writer = None
        try:
            if not self._tmp.is_file() or self._tmp.stat().st_size == 0:
                raise VideoWriterError(errno.EIO, "OpenCV wrote no video data", str(self.path))
            os.replace(self._tmp, self.path)
        except BaseException:
            self._remove_tmp()
            raise
        self._tmp = None
        self._result = self.path
        return self.path

    def abort(self) -> None:
        """Drop the unfinished file (safe after close)."""
        self._done = True
        if self._writer is not None:
            self._writer.release()
            self._writer = None
        self._remove_tmp()

    def _remove_tmp(self):
        if self._tmp is not None:
            try:
                self._tmp.unlink()
            except FileNotFoundError:
                pass
            self._tmp = None

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        if exc_type is None:
            self.close()
        else:
            self.abort()


# ---------------------------------------------------------------------------------------------
# Turntable
# ---------------------------------------------------------------------------------------------


def turntable_cameras(positions, n: int, size: tuple[int, int], *, fov_deg: float = TURNTABLE_FOV_DEG,
                      elevation_deg: float = TURNTABLE_ELEVATION_DEG) -> list:
    """``n`` cameras around a point cloud (M, 3) metres, each seeing all of it at ``size`` = (W, H).

    Centre: the middle of the 1st-99th percentile box of the points (a few stray surfels do not
    move it). Distance: the 99th percentile of the points' distance to the centre, over the sine
    of half the narrower field of view, times ``TURNTABLE_MARGIN``. View 0 looks from the side of
    the capturing camera (``orbit_cameras``' default), up = -y of the camera frame.
    """
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0:
        raise ValueError("turntable_cameras: no points")
    lo, hi = np.percentile(p, [1.0, 99.0], axis=0)
    centre = 0.5 * (lo + hi)
    reach = max(float(np.percentile(np.linalg.norm(p - centre, axis=1), 99.0)), 1e-3)
    w, h = size
    half_v = math.radians(fov_deg) / 2.0
    half_h = math.atan(math.tan(half_v) * w / h)
    distance = TURNTABLE_MARGIN * reach / math.sin(min(half_v, half_h))
    return orbit_cameras(centre, distance, n, elevation_deg, fov_deg=fov_deg, size=(int(w), int(h)),
                         z_near=max(1e-3, 0.05 * (distance - reach)), z_far=4.0 * (distance + reach))


def render_turntable(compositor: FrameCompositor, ref_surfels: dict, n: int) -> list[np.ndarray]:
    """``n`` (H, W, 3) uint8 views of the reference surfels around the model (``turntable_cameras``).

    Shaded as the compositor's frames; normal colours are those of the reference frame's normals,
    so they stay on the model as it turns (a given side keeps its colour).
    """
    if n <= 0:
        raise ValueError(f"turntable views must be > 0, got {n}")
    pos = np.asarray(ref_surfels["position"], dtype=np.float32).reshape(-1, 3)
    if len(pos) == 0:
        raise ValueError("render_turntable: the reference model has no surfels")
    cams = turntable_cameras(pos, n, (compositor.width, compositor.height))
    return [compositor.render_surfels(ref_surfels, cam, what="reference surfels") for cam in cams]


# ---------------------------------------------------------------------------------------------
# A run's renders
# ---------------------------------------------------------------------------------------------


class RunRenderer:
    """Writes a run's renders into ``OUT/renders`` frame by frame (module docstring).

    Made for a reconstruction loop::

        rr = RunRenderer(seq.intrinsics, out, fps=30)
        for frame in seq:
            ...                                     # track and fuse
            rr.add_frame(frame.index, fusion.live_surfels(), frame.depth)
        rr.finish(ref_surfels)                      # closes live.mp4, draws the turntable
        rr.close()                                  # or use it as a context manager

    ``live_surfels``: a dict of numpy arrays as ``FrameCompositor.composite`` takes (position,
    normal, radius, and color for ``shade="color"``; ``SurfelFusion.live_surfels()`` qualifies
    for the normal shading). ``finish(ref_surfels)`` takes the reference surfels the same way;
    without them it reads ``OUT/surfels_ref.ply`` if that exists, else draws no turntable.
    ``close()`` without ``finish()`` (or an exception in a ``with`` block) drops the unfinished
    MP4 and keeps the PNGs written so far. Needs ``tifusion.init`` and Vulkan (``FrameCompositor``).

    Args:
        intrinsics: the input camera (``Intrinsics`` or a mapping, see ``FrameCompositor``).
        out: the run's output folder; renders go to ``out/renders``.
        shade: "normal" or "color".
        fps: frame rate of both MP4 files (default: the intrinsics' fps, else 30).
        turntable_views: number of turntable views (0: none).
        write_frames: also write each frame as a PNG (default True).
        body_alpha: see ``FrameCompositor``.
    """

    def __init__(self, intrinsics, out, *, shade: str = "normal", fps: float | None = None,
                 turntable_views: int = 36, write_frames: bool = True, body_alpha: float = BODY_ALPHA):
        if int(turntable_views) < 0:
            raise ValueError(f"turntable_views must be >= 0, got {turntable_views}")
        if fps is None:
            fps = getattr(intrinsics, "fps", None) if not isinstance(intrinsics, dict) else intrinsics.get("fps")
        self.fps = float(fps) if fps else DEFAULT_FPS
        self.out = Path(out)
        self.dir = self.out / "renders"
        self.frames_dir = self.dir / "frames"
        self.turntable_views = int(turntable_views)
        self.write_frames = bool(write_frames)
        self.compositor = FrameCompositor(intrinsics, shade=shade, body_alpha=body_alpha)
        self.video = Mp4Writer(self.dir / "live.mp4", self.fps)
        self.frame_files: list[Path] = []
        self.frame_indices: list[int] = []
        self._finished = None

    def add_frame(self, index: int, live_surfels: dict, depth, body_mesh=None) -> np.ndarray:
        """Draw frame ``index`` (the input frame index), write its PNG and append it to live.mp4.

        Returns the (H, 2W, 3) uint8 image. The first frame fixes the depth colour range.
        """
        if self._finished is not None:
            raise RuntimeError("RunRenderer: add_frame after finish()")
        if self.compositor.depth_range is None:
            self.compositor.depth_range = depth_display_range(depth)
        img = self.compositor.composite(live_surfels, depth, body_mesh)
        if self.write_frames:
            self.frames_dir.mkdir(parents=True, exist_ok=True)
            self.frame_files.append(save_png(self.frames_dir / f"frame_{int(index):05d}.png", img))
        self.video.write(img)
        self.frame_indices.append(int(index))
        return img

    def finish(self, ref_surfels: dict | None = None) -> dict:
        """Close live.mp4 and draw the turntable; returns the paths written (a dict)."""
        if self._finished is not None:
            return self._finished
        live = self.video.close()
        if ref_surfels is None and (self.out / "surfels_ref.ply").is_file() and self.turntable_views:
            from .run_files import read_surfels_ply

            ref_surfels = read_surfels_ply(self.out / "surfels_ref.ply")
        views, table_mp4 = [], None
        if ref_surfels is not None and self.turntable_views and len(np.asarray(ref_surfels["position"])):
            tdir = self.dir / "turntable"
            tdir.mkdir(parents=True, exist_ok=True)
            with Mp4Writer(self.dir / "turntable.mp4", self.fps) as writer:
                for k, img in enumerate(render_turntable(self.compositor, ref_surfels, self.turntable_views)):
                    views.append(save_png(tdir / f"view_{k:03d}.png", img))
                    writer.write(img)
            table_mp4 = writer.path
        self._finished = {"frames": list(self.frame_files), "frame_indices": list(self.frame_indices),
                          "live_mp4": live, "turntable": views, "turntable_mp4": table_mp4}
        return self._finished

    def close(self) -> None:
        """Drop an unfinished live.mp4 and close the renderer (safe to call twice)."""
        if self._finished is None:
            self.video.abort()
        self.compositor.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def check_run(out, *, gt_body: bool = False, sequence=None) -> dict:
    """The files ``render_run`` will read, checked without Taichi: a RunFilesError names the first
    missing or inconsistent one. Returns the plan (run, intrinsics, sequence, saved frames).

    ``sequence`` replaces the input folder named in run.json (which holds the path as the run
    was given it: a relative path holds only from the folder the run was started in)."""
    from .io import open_sequence
    from .run_files import RunFilesError, read_run, run_intrinsics, saved_live_frames

    out = Path(out)
    run = read_run(out)
    intr = run_intrinsics(run, out / "run.json")
    if sequence is not None:
        seq_path = sequence
    else:
        seq_path = run.get("sequence")
        if not seq_path or not Path(seq_path).is_dir():
            raise RunFilesError(out / "run.json", f"names the sequence {seq_path!r}, which is not a folder here "
                                                  f"(give its place with --sequence)")
    seq = open_sequence(seq_path, on_bad_frame="skip")
    positions = {idx: k for k, idx in enumerate(seq.indices)}
    saved = saved_live_frames(out, seq.indices)
    for idx, ply in saved:
        if idx not in positions:
            raise RunFilesError(ply, f"frame {idx} is not a frame of the sequence {seq.path} "
                                     f"(frames {seq.indices[0]}..{seq.indices[-1]})")
    if gt_body and not (seq.path / "gt.npz").is_file():
        raise RunFilesError(seq.path / "gt.npz", "no such file: --gt-body needs the sequence's ground truth")
    return {"out": out, "run": run, "intrinsics": intr, "sequence": seq, "positions": positions, "saved": saved}


def render_run(out, *, shade: str = "normal", turntable_views: int = 36, fps: float | None = None,
               gt_body: bool = False, sequence=None, progress: bool = False) -> dict:
    """``tifusion render OUT``: draw the renders of a finished run from its files (module docstring).

    Per saved live model (``run_files.saved_live_frames``: ``OUT/live/surfels_live_NNNNN.ply``, or
    ``surfels_live_final.ply`` for the last frame), the input depth of that frame from the
    sequence named in ``OUT/run.json`` and, when ``OUT/body.npz`` holds ``vertices`` and
    ``faces`` for the frame, the tracked body. ``gt_body=True`` overlays the ground-truth body of
    the sequence's ``gt.npz`` instead. The turntable shows ``OUT/surfels_ref.ply``. ``sequence``
    replaces the input folder run.json names (``check_run``).

    Needs ``tifusion.init``. Returns ``RunRenderer.finish``'s dict. Raises ``RunFilesError``
    (naming the file) for a missing or inconsistent input (``check_run``).
    """
    from .run_files import read_surfels_ply

    plan = check_run(out, gt_body=gt_body, sequence=sequence)
    out, seq, positions, saved = plan["out"], plan["sequence"], plan["positions"], plan["saved"]
    body_of = _body_meshes(out, seq, gt_body)
    with RunRenderer(plan["intrinsics"], out, shade=shade, fps=fps, turntable_views=turntable_views) as rr:
        for k, (idx, ply) in enumerate(saved):
            frame = seq[positions[idx]]
            rr.add_frame(idx, read_surfels_ply(ply), frame.depth, body_of(idx))
            if progress:
                sys.stderr.write(f"render {k + 1}/{len(saved)} (frame {idx})\n")
        ref = out / "surfels_ref.ply"
        return rr.finish(read_surfels_ply(ref) if ref.is_file() else None)


def _body_meshes(out: Path, seq, gt_body: bool):
    """A function frame index -> body mesh (vertices, faces) or None, for ``render_run``."""
    from .run_files import read_body_npz

    if gt_body:
        gt = seq.gt()
        from .body.model import SMPLModel

        model = SMPLModel.from_name(str(np.asarray(gt["model"]).reshape(-1)[0]))
        frames = np.asarray(gt.get("frame_index", np.arange(len(gt["poses"])))).reshape(-1)
        where = {int(i): t for t, i in enumerate(frames)}
        faces = model.faces

        def from_gt(idx):
            t = where.get(int(idx))
            if t is None:
                return None
            return model.forward(gt["betas"], gt["poses"][t], gt["trans"][t]).vertices, faces

        return from_gt
    body = read_body_npz(out / "body.npz")
    if body is not None and "vertices" not in body and "poses" in body:
        # the tracked parameters, posed with the run's model (run.json: body.model)
        from .body.model import SMPLModel
        from .run_files import read_run

        info = (read_run(out) or {}).get("body") or {}
        model = SMPLModel.from_name(str(info.get("model") or "builtin"))
        where = {int(i): t for t, i in enumerate(body["frame_index"])}

        def from_params(idx):
            t = where.get(int(idx))
            if t is None:
                return None
            return model.forward(body["betas"], body["poses"][t], body["trans"][t]).vertices, model.faces

        return from_params
    if body is None or "vertices" not in body:
        return lambda idx: None
    where = {int(i): t for t, i in enumerate(body["frame_index"])}
    return lambda idx: ((body["vertices"][where[idx]], body["faces"]) if idx in where else None)
