"""The two records every reader returns: :class:`Intrinsics` (the camera) and :class:`Frame`.

Units: pixels for sizes, focal lengths and principal points; metres for depth; seconds for
timestamps. A raw depth value divided by ``depth_scale`` is metres (1000 for millimetre
sensors such as Kinect v2, RealSense and Azure Kinect recordings; 5000 for TUM RGB-D).
"""

from __future__ import annotations

import json
import math
import numbers
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .atomic import atomic_write_bytes
from .errors import BadIntrinsicsError, BadJSONError, DepthFormatError, MissingIntrinsicsError, \
    SizeMismatchError

__all__ = ["Intrinsics", "Frame", "INTRINSICS_KEYS", "read_json"]

#: Keys of ``intrinsics.json``: the first seven are required, the last three optional.
INTRINSICS_KEYS = ("width", "height", "fx", "fy", "cx", "cy", "depth_scale",
                   "depth_min", "depth_max", "fps")
_REQUIRED = INTRINSICS_KEYS[:7]


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole depth camera: image size, focal lengths, principal point and depth units.

    Attributes:
        width, height: image size, pixels (positive integers).
        fx, fy: focal lengths, pixels (positive).
        cx, cy: principal point, pixels (x right, y down, origin at the top-left pixel's centre).
        depth_scale: raw depth units per metre (a raw value / depth_scale = metres); positive.
        depth_min, depth_max: the sensor's valid depth range, metres, or None for no bound;
            readers set depth outside [depth_min, depth_max] to 0 (no measurement).
        fps: frame rate, frames per second, or None; readers of the tifusion layout then give
            frame ``i`` the timestamp ``i / fps``.

    Construction validates every value and raises :class:`BadIntrinsicsError` naming the key.
    Colour images, where a sequence has them, are registered to the depth camera: the same
    intrinsics hold for both.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale: float = 1000.0
    depth_min: float | None = None
    depth_max: float | None = None
    fps: float | None = None

    def __post_init__(self):
        values = _checked({k: getattr(self, k) for k in INTRINSICS_KEYS}, None)
        for key, value in values.items():
            object.__setattr__(self, key, value)

    @property
    def K(self) -> np.ndarray:
        """The (3, 3) float64 camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], pixels."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width): the shape of a depth image of this camera."""
        return (self.height, self.width)

    def to_dict(self) -> dict:
        """The JSON form: every required key, and the optional ones that are set."""
        return {k: getattr(self, k) for k in INTRINSICS_KEYS if getattr(self, k) is not None}

    @classmethod
    def from_dict(cls, values: dict, *, source=None) -> "Intrinsics":
        """Build from a dict with the keys of ``intrinsics.json``; ``source`` names it in errors.

        Raises BadIntrinsicsError for a missing or unknown key or an invalid value.
        """
        if not isinstance(values, dict):
            raise BadIntrinsicsError(source, "expected a JSON object of camera parameters, "
                                             f"got {type(values).__name__}")
        unknown = sorted(set(values) - set(INTRINSICS_KEYS))
        if unknown:
            raise BadIntrinsicsError(source, f"unknown key(s) {', '.join(map(repr, unknown))}; "
                                             f"allowed keys are {', '.join(INTRINSICS_KEYS)}")
        missing = [k for k in _REQUIRED if k not in values]
        if missing:
            raise BadIntrinsicsError(source, f"missing key(s) {', '.join(map(repr, missing))}")
        return cls(**_checked({k: values.get(k) for k in INTRINSICS_KEYS}, source))

    @classmethod
    def from_json(cls, path) -> "Intrinsics":
        """Read an ``intrinsics.json``.

        Raises MissingIntrinsicsError when the file does not exist, BadJSONError (with line and
        column) for a syntax error and BadIntrinsicsError (naming the key) for bad content.
        """
        path = Path(path)
        if not path.is_file():
            raise MissingIntrinsicsError(path, "no intrinsics file: the camera parameters "
                                               f"({', '.join(_REQUIRED)}) are needed")
        return cls.from_dict(read_json(path, error=BadIntrinsicsError), source=path)

    def to_json(self, path, *, fsync: bool = True) -> Path:
        """Write ``intrinsics.json`` atomically (see :func:`atomic_write_bytes`); returns the
        path."""
        text = json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n"
        return atomic_write_bytes(path, text.encode("utf-8"), fsync=fsync)


def read_json(path, *, error=BadJSONError, index: int | None = None):
    """Parse a UTF-8 JSON file; a syntax error is BadJSONError naming the line and column.

    ``error`` is the class raised when the file cannot be read at all.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise error(path, f"cannot read the file ({exc.strerror or exc})", index=index) from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise BadJSONError(path, f"not UTF-8 text (byte {exc.start})", index=index) from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise BadJSONError(path, f"invalid JSON at line {exc.lineno}, column {exc.colno}: "
                                 f"{exc.msg}", line=exc.lineno, column=exc.colno,
                           index=index) from None
    except RecursionError:
        raise BadJSONError(path, "invalid JSON: nested too deeply", index=index) from None


def _checked(values: dict, source) -> dict:
    """Validated, type-normalised intrinsics values (ints for sizes, floats for the rest)."""

    def bad(key, why):
        return BadIntrinsicsError(source, f"key {key!r}: {why}, got {values[key]!r}")

    def real(key):
        v = values[key]
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
            raise bad(key, "expected a finite number")
        return float(v)

    out = {}
    for key in ("width", "height"):
        v = values[key]
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not float(v).is_integer():
            raise bad(key, "expected a whole number of pixels")
        if v <= 0:
            raise bad(key, "must be positive")
        out[key] = int(v)
    for key in ("fx", "fy", "depth_scale"):
        out[key] = real(key)
        if out[key] <= 0:
            raise bad(key, "must be positive")
    for key in ("cx", "cy"):
        out[key] = real(key)
    for key in ("depth_min", "depth_max", "fps"):
        out[key] = None if values[key] is None else real(key)
    if out["depth_min"] is not None and out["depth_min"] < 0:
        raise bad("depth_min", "must be >= 0 metres")
    if out["depth_max"] is not None and out["depth_max"] <= 0:
        raise bad("depth_max", "must be positive metres")
    if (out["depth_min"] is not None and out["depth_max"] is not None
            and out["depth_min"] >= out["depth_max"]):
        raise bad("depth_max", f"must exceed depth_min = {out['depth_min']}")
    if out["fps"] is not None and out["fps"] <= 0:
        raise bad("fps", "must be positive")
    return out


@dataclass
class Frame:
    """One RGB-D frame as read from disk.

    Attributes:
        index: the frame number (from the file name; for TUM the position in ``depth.txt``).
        timestamp: seconds, or None where the layout has no clock.
        depth: (H, W) float32, metres; 0 = no measurement. Never NaN, infinite or negative.
        color: (H, W, 3) uint8 RGB registered to the depth image, or None.
        mask: (H, W) bool person mask, or None.
        keypoints: (25, 3) float32 OpenPose BODY_25 keypoints (x px, y px, confidence), or None
            (no keypoint file, or nobody detected). Undetected joints have confidence 0.
        source: the depth file path, for messages.

    Construction checks dtypes and shapes (ValueError for a wrong dtype of colour, mask or
    keypoints, SizeMismatchError for a colour or mask image of another size than the depth,
    DepthFormatError for a depth array that is not finite, non-negative float32).
    """

    index: int
    timestamp: float | None
    depth: np.ndarray
    color: np.ndarray | None = None
    mask: np.ndarray | None = None
    keypoints: np.ndarray | None = None
    source: str | None = None

    def __post_init__(self):
        src = self.source
        d = self.depth
        if not isinstance(d, np.ndarray) or d.ndim != 2 or d.dtype != np.float32:
            raise DepthFormatError(src, "depth must be an (H, W) float32 array of metres, got "
                                        f"{_describe_array(d)}", index=self.index)
        if d.size:
            lo, hi = d.min(), d.max()  # NaN propagates through min, so lo >= 0 fails for it
            if not (lo >= 0 and hi < np.inf):
                n_bad = int(np.count_nonzero(~np.isfinite(d) | (d < 0)))
                raise DepthFormatError(src, f"depth has {n_bad} NaN, infinite or negative "
                                            "values; use 0 for no measurement", index=self.index)
        shape = d.shape
        if self.color is not None:
            c = self.color
            if (not isinstance(c, np.ndarray) or c.ndim != 3 or c.shape[2] != 3
                    or c.dtype != np.uint8):
                raise ValueError(f"{src}: frame {self.index}: color must be an (H, W, 3) uint8 "
                                 f"RGB array, got {_describe_array(c)}")
            if c.shape[:2] != shape:
                raise SizeMismatchError(src, f"colour image is {c.shape[1]}x{c.shape[0]} but the "
                                             f"depth is {shape[1]}x{shape[0]}", index=self.index)
        if self.mask is not None:
            m = self.mask
            if not isinstance(m, np.ndarray) or m.ndim != 2 or m.dtype != np.bool_:
                raise ValueError(f"{src}: frame {self.index}: mask must be an (H, W) bool array, "
                                 f"got {_describe_array(m)}")
            if m.shape != shape:
                raise SizeMismatchError(src, f"mask is {m.shape[1]}x{m.shape[0]} but the depth "
                                             f"is {shape[1]}x{shape[0]}", index=self.index)
        if self.keypoints is not None:
            k = self.keypoints
            if not isinstance(k, np.ndarray) or k.shape != (25, 3) or k.dtype != np.float32:
                raise ValueError(f"{src}: frame {self.index}: keypoints must be a (25, 3) float32 "
                                 f"array, got {_describe_array(k)}")

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) of the depth image."""
        return self.depth.shape


def _describe_array(a) -> str:
    if isinstance(a, np.ndarray):
        return f"{a.dtype} array of shape {a.shape}"
    return type(a).__name__
