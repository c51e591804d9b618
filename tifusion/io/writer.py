"""Write RGB-D sequences in the tifusion layout (see :mod:`tifusion.io.readers`).

Every file is written atomically (a temporary file beside it, then ``os.replace``), so an
interrupted run leaves whole files only, and ``intrinsics.json`` is written first, so a folder
with frames always says how to read them. PNGs are encoded at a fixed zlib level and
``gt.npz`` is a zip with fixed member timestamps: writing the same data twice gives
byte-identical files, which keeps synthetic test sequences reproducible and diffable.
"""

from __future__ import annotations

import io
import os
import re
import zipfile
from pathlib import Path

import cv2
import numpy as np

from .atomic import atomic_write_bytes
from .frames import Intrinsics
from .keypoints import openpose_json
from .png import encode_png

__all__ = ["SequenceWriter", "quantize_depth"]

_LAYOUT_ENTRIES = ("intrinsics.json", "depth", "color", "mask", "keypoints", "gt.npz")
_FRAME_FILES = {"depth": re.compile(r"\d+\.png"), "color": re.compile(r"\d+\.png"),
                "mask": re.compile(r"\d+\.png"),
                "keypoints": re.compile(r"\d+(?:_keypoints)?\.json")}
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)  # the earliest date a zip entry can carry
_GT_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def quantize_depth(depth_m: np.ndarray, depth_scale: float) -> np.ndarray:
    """Metres to raw uint16 depth: ``round(depth * depth_scale)`` clipped to [0, 65535].

    0 (and NaN, ±inf, negative values) become 0, "no measurement"; depth beyond
    65535 / depth_scale metres is clipped to 65535. A read gives back the depth within
    0.5 / depth_scale metres.
    """
    d = np.asarray(depth_m, dtype=np.float64)
    raw = np.rint(d * depth_scale)
    raw[~np.isfinite(raw) | (raw < 0)] = 0
    return np.minimum(raw, 65535).astype(np.uint16)


class SequenceWriter:
    """Write frames into ``path`` in the tifusion layout::

        path/intrinsics.json, depth/NNNNNN.png, color/NNNNNN.png, mask/NNNNNN.png,
        keypoints/NNNNNN.json, gt.npz

    ``intrinsics.json`` is written by the constructor. ``overwrite=False`` refuses a folder that
    already holds any tifusion-layout entry (other files are fine); ``overwrite=True`` first
    deletes the frame files, ``intrinsics.json`` and ``gt.npz`` of an earlier sequence there, so
    frames of a longer earlier run cannot mix with the new ones (files of other names are left
    alone). ``fsync=False`` skips flushing each file to the device before its rename — faster
    when recording; an interrupted process still leaves no partial file, only a power cut can.
    """

    def __init__(self, path, intrinsics: Intrinsics, *, overwrite: bool = False,
                 fsync: bool = True):
        if not isinstance(intrinsics, Intrinsics):
            raise TypeError(f"intrinsics must be an Intrinsics, not {type(intrinsics).__name__}")
        self.path = Path(path)
        self.intrinsics = intrinsics
        self.fsync = fsync
        if self.path.exists() and not self.path.is_dir():
            raise FileExistsError(f"{self.path}: exists and is not a folder")
        existing = [n for n in _LAYOUT_ENTRIES if (self.path / n).exists()]
        if existing and not overwrite:
            raise FileExistsError(f"{self.path}: already holds a sequence ({', '.join(existing)}); "
                                  "pass overwrite=True to replace it")
        self.path.mkdir(parents=True, exist_ok=True)
        if existing:
            self._clear()
        for kind in ("depth", "color", "mask", "keypoints"):
            (self.path / kind).mkdir(exist_ok=True)
        intrinsics.to_json(self.path / "intrinsics.json", fsync=fsync)

    def __enter__(self):
        return self

    def __exit__(self, *exc_info):
        return None

    def _clear(self) -> None:
        for name in ("intrinsics.json", "gt.npz"):
            target = self.path / name
            if target.is_file():
                target.unlink()
        for kind, pattern in _FRAME_FILES.items():
            folder = self.path / kind
            if folder.is_dir():
                for entry in os.scandir(folder):
                    if entry.is_file() and pattern.fullmatch(entry.name):
                        os.unlink(entry.path)

    def frame_paths(self, index: int) -> dict[str, Path]:
        """Where frame ``index``'s files go: {"depth", "color", "mask", "keypoints"} → path."""
        stem = f"{index:06d}"
        return {"depth": self.path / "depth" / f"{stem}.png",
                "color": self.path / "color" / f"{stem}.png",
                "mask": self.path / "mask" / f"{stem}.png",
                "keypoints": self.path / "keypoints" / f"{stem}.json"}

    def write_frame(self, index: int, depth_m: np.ndarray, color: np.ndarray | None = None,
                    mask: np.ndarray | None = None,
                    keypoints: np.ndarray | None = None) -> dict[str, Path]:
        """Write one frame; returns the paths written.

        Args:
            index: the frame number (>= 0), the file name ``NNNNNN`` (six digits or more).
            depth_m: (H, W) float depth in metres, (H, W) the intrinsics' size; 0 or NaN = no
                measurement. Stored as :func:`quantize_depth` with the intrinsics' depth_scale.
            color: (H, W, 3) uint8 RGB, or None.
            mask: (H, W) bool or uint8 (non-zero = person), or None; stored as 0 / 255.
            keypoints: (25, 3) (x px, y px, confidence) OpenPose BODY_25, or None (no file).

        Raises ValueError (or TypeError) naming the argument for input of the wrong shape or
        dtype; nothing is written for the frame then. Files are encoded before any is written.
        """
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or index < 0:
            raise ValueError(f"frame index must be an integer >= 0, not {index!r}")
        index = int(index)
        shape = self.intrinsics.shape
        depth_m = np.asarray(depth_m)
        if depth_m.shape != shape:
            raise ValueError(f"frame {index}: depth_m has shape {depth_m.shape}; the intrinsics "
                             f"say {shape}")
        if not np.issubdtype(depth_m.dtype, np.floating):
            raise TypeError(f"frame {index}: depth_m must be float metres, not {depth_m.dtype} "
                            "(raw integer depth has no unit)")
        encoded = {"depth": encode_png(quantize_depth(depth_m, self.intrinsics.depth_scale))}
        if color is not None:
            color = np.asarray(color)
            if color.shape != shape + (3,) or color.dtype != np.uint8:
                raise ValueError(f"frame {index}: color must be a {shape + (3,)} uint8 RGB array, "
                                 f"got {color.dtype} {color.shape}")
            encoded["color"] = encode_png(cv2.cvtColor(color, cv2.COLOR_RGB2BGR))
        if mask is not None:
            mask = np.asarray(mask)
            if mask.shape != shape or not (mask.dtype == np.bool_ or mask.dtype == np.uint8):
                raise ValueError(f"frame {index}: mask must be a {shape} bool or uint8 array, "
                                 f"got {mask.dtype} {mask.shape}")
            encoded["mask"] = encode_png(np.where(mask != 0, np.uint8(255), np.uint8(0)))
        if keypoints is not None:
            kp = np.asarray(keypoints)
            if kp.shape != (25, 3) or not np.issubdtype(kp.dtype, np.number):
                raise ValueError(f"frame {index}: keypoints must be a (25, 3) array, got "
                                 f"{kp.dtype} {kp.shape}")
            if not np.isfinite(kp).all():
                raise ValueError(f"frame {index}: keypoints hold NaN or infinite values")
            encoded["keypoints"] = openpose_json(kp)
        paths = self.frame_paths(index)
        written = {}
        for kind, data in encoded.items():
            written[kind] = atomic_write_bytes(paths[kind], data, fsync=self.fsync)
        return written

    def write_gt(self, arrays: dict) -> Path:
        """Write ``gt.npz`` (ground truth) from a dict of name → numeric or string array.

        Readable with ``np.load(allow_pickle=False)``, so object arrays are refused
        (ValueError); names must be identifiers. Deterministic: the same arrays give the same
        bytes. Returns the path.
        """
        if not isinstance(arrays, dict):
            raise TypeError(f"write_gt takes a dict of arrays, not {type(arrays).__name__}")
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for key in sorted(arrays):
                if not isinstance(key, str) or not _GT_KEY.fullmatch(key):
                    raise ValueError(f"gt key {key!r}: names must be identifiers")
                arr = np.asanyarray(arrays[key])
                if arr.dtype.hasobject:
                    raise ValueError(f"gt key {key!r}: object arrays cannot be read without "
                                     "pickle; store numbers or strings")
                member = io.BytesIO()
                np.lib.format.write_array(member, np.ascontiguousarray(arr), allow_pickle=False)
                info = zipfile.ZipInfo(f"{key}.npy", date_time=_ZIP_EPOCH)
                info.compress_type = zipfile.ZIP_DEFLATED
                info.external_attr = 0o644 << 16
                zf.writestr(info, member.getvalue())
        return atomic_write_bytes(self.path / "gt.npz", buf.getvalue(), fsync=self.fsync)
