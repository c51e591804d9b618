"""Open an RGB-D sequence folder and read its frames lazily, optionally prefetched.

Three layouts are recognised (``layout="auto"`` tries them in this order):

``tum``
    TUM RGB-D (also ETH3D, Bonn, ICL-NUIM in TUM form): ``depth.txt`` and ``rgb.txt`` list
    ``timestamp filename`` lines (``#`` starts a comment); depth PNGs hold 1/5000 m. Frame ``i``
    is the i-th line of ``depth.txt``, its timestamp that line's. Each depth frame is paired with
    the nearest rgb frame, one-to-one, greedily by smallest |Δt| among pairs with
    |Δt| < ``tum_max_dt`` (the rule of TUM's ``associate.py``). A depth frame left without a
    partner is kept with ``color=None`` and named in one warning when the sequence is opened:
    depth drives the reconstruction, and dropping the frame would open a gap in the motion.
    Surplus rgb frames are ignored. Intrinsics: given, or the published Freiburg calibration
    named by ``tum_camera`` or detected from a folder named ``rgbd_dataset_freiburgN_*``.
``tifusion``
    The project's own layout, written by :class:`tifusion.io.SequenceWriter`: ``intrinsics.json``,
    ``depth/NNNNNN.png`` and optional ``color/``, ``mask/``, ``keypoints/`` (``NNNNNN.json`` or
    OpenPose's ``NNNNNN_keypoints.json``) and ``gt.npz``.
``volumedeform``
    VolumeDeform / SurfelWarp: ``frame-NNNNNN.depth.png`` (millimetres) and
    ``frame-NNNNNN.color.png`` in one folder; intrinsics given, or from ``intrinsics.json`` in the
    folder, or from a 3x3 / 4x4 camera matrix in ``depthIntrinsics.txt`` or ``intrinsics.txt``
    (the image size then comes from the first depth PNG).

Frame numbers need not start at 0 but must be contiguous: a gap raises
:class:`MissingFramesError` (under ``on_bad_frame="skip"``, one warning listing the missing
numbers). A colour, mask or keypoint file missing for some frames but present for others gives
those frames ``None`` and one warning at open.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import queue
import re
import threading
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import (BadIntrinsicsError, LayoutError, MissingFramesError, MissingIntrinsicsError,
                     NoFramesError, SequenceError, SequenceWarning, SizeMismatchError)
from .frames import Frame, Intrinsics
from .keypoints import read_openpose_json
from .png import read_color_png, read_depth_png, read_mask_png, read_png

__all__ = ["open_sequence", "Sequence", "FramePrefetcher", "associate_timestamps",
           "TUM_CAMERAS", "TUM_DEPTH_SCALE", "LAYOUTS"]

log = logging.getLogger("tifusion.io")

LAYOUTS = ("tifusion", "tum", "volumedeform")

#: Published TUM RGB-D calibrations (fx, fy, cx, cy) in pixels for the 640x480 depth images;
#: "default" is the one the TUM tools assume for uncalibrated data.
TUM_CAMERAS = {
    "fr1": (517.3, 516.5, 318.6, 255.3),
    "fr2": (520.9, 521.0, 325.1, 249.7),
    "fr3": (535.4, 539.2, 320.1, 247.6),
    "default": (525.0, 525.0, 319.5, 239.5),
}
#: TUM depth PNGs: 5000 raw units per metre.
TUM_DEPTH_SCALE = 5000.0

_NUMBERED_PNG = re.compile(r"(\d+)\.png")
_NUMBERED_JSON = re.compile(r"(\d+)(?:_keypoints)?\.json")
_VD_DEPTH = re.compile(r"frame-(\d+)\.depth\.png")
_VD_COLOR = re.compile(r"frame-(\d+)\.color\.png")
_FREIBURG = re.compile(r"rgbd_dataset_freiburg([123])(?:_|$)")
_VD_MATRIX_FILES = ("depthIntrinsics.txt", "intrinsics.txt")
_LOOKED_FOR = ("depth.txt (+ rgb.txt) for TUM RGB-D; intrinsics.json with a depth/ folder for the "
               "tifusion layout; frame-NNNNNN.depth.png files for VolumeDeform/SurfelWarp")


@dataclass(frozen=True)
class _FrameFiles:
    """The files of one frame; ``depth`` always exists, the others may be None."""

    index: int
    timestamp: float | None
    depth: Path
    color: Path | None = None
    mask: Path | None = None
    keypoints: Path | None = None


# ----------------------------------------------------------------------------------------------
# Public entry point


def open_sequence(path, *, layout: str = "auto", intrinsics=None, on_bad_frame: str = "raise",
                  frames=None, tum_camera: str | None = None, tum_max_dt: float = 0.02,
                  depth_scale: float | None = None) -> "Sequence":
    """Open an RGB-D sequence folder; frames are read only when asked for.

    Args:
        path: the sequence folder.
        layout: "auto" (detect), "tifusion", "tum" or "volumedeform".
        intrinsics: an :class:`Intrinsics` or the path of an ``intrinsics.json``; replaces the
            layout's own intrinsics (for TUM: the named Freiburg calibration).
        on_bad_frame: "raise" (a bad frame raises when it is reached) or "skip" (it is skipped
            with a :class:`SequenceWarning` and a logged warning, and listed in
            ``Sequence.skipped``). Bad: unreadable, truncated or corrupt image, wrong size,
            non-16-bit depth, malformed keypoint JSON. Gaps in the frame numbers follow the same
            rule at open.
        frames: restrict to some frames: a ``slice`` or ``(start, stop)`` of frame indices (the
            numbers in the file names; for TUM, positions in ``depth.txt``), stop exclusive;
            a slice may have a positive step.
        tum_camera: "fr1", "fr2", "fr3" or "default": which TUM calibration to use; None
            detects it from the folder name, else "default".
        tum_max_dt: the largest |Δt|, seconds, at which a TUM rgb frame pairs with a depth frame.
        depth_scale: raw depth units per metre, replacing the layout's (5000 for TUM, else the
            intrinsics' ``depth_scale``).

    Raises:
        LayoutError: the folder matches no layout (the message says what was looked for).
        MissingIntrinsicsError, BadIntrinsicsError, BadJSONError: intrinsics missing or bad.
        MissingFramesError: gaps in the frame numbers, under on_bad_frame="raise".
        NoFramesError: no frames (in the selected range).
        ValueError, TypeError: an argument out of its domain.
    """
    path = Path(path)
    if on_bad_frame not in ("raise", "skip"):
        raise ValueError(f"on_bad_frame must be 'raise' or 'skip', not {on_bad_frame!r}")
    if layout != "auto" and layout not in LAYOUTS:
        raise ValueError(f"layout must be 'auto' or one of {', '.join(LAYOUTS)}, not {layout!r}")
    if depth_scale is not None and not (isinstance(depth_scale, (int, float))
                                        and math.isfinite(depth_scale) and depth_scale > 0):
        raise ValueError(f"depth_scale must be a positive number of raw units per metre, "
                         f"not {depth_scale!r}")
    if not (isinstance(tum_max_dt, (int, float)) and tum_max_dt > 0):
        raise ValueError(f"tum_max_dt must be a positive number of seconds, not {tum_max_dt!r}")
    if not path.exists():
        raise LayoutError(path, "no such folder")
    if not path.is_dir():
        raise LayoutError(path, "not a folder: a sequence is a folder of frames")
    given = _given_intrinsics(intrinsics)
    if layout == "auto":
        layout = _detect_layout(path)
    if layout == "tum":
        opened = _open_tum(path, given, tum_camera, tum_max_dt, depth_scale)
    elif tum_camera is not None:
        raise ValueError(f"tum_camera applies to TUM RGB-D sequences; {path} is in the "
                         f"{layout} layout")
    elif layout == "tifusion":
        opened = _open_tifusion(path, given, depth_scale)
    else:
        opened = _open_volumedeform(path, given, depth_scale)
    intr, intr_source, records = opened
    seq = Sequence(path, layout, intr, records, on_bad_frame=on_bad_frame,
                   intrinsics_source=intr_source)
    seq._select(frames)
    if layout == "tum":
        _check_tum_files(seq, tum_max_dt)
    return seq


# ----------------------------------------------------------------------------------------------
# The sequence


class Sequence:
    """An opened RGB-D sequence: its intrinsics and frames, read from disk lazily.

    Attributes:
        path: the sequence folder.
        layout: "tifusion", "tum" or "volumedeform".
        intrinsics: the depth camera's :class:`Intrinsics`.
        indices: the frame index of each frame, in order (``seq[i].index == seq.indices[i]``).
        on_bad_frame: "raise" or "skip".

    ``len(seq)`` counts frames found on disk; iteration reads them in order (skipping bad ones
    under "skip"); ``seq[i]`` reads the i-th, and raises for a bad frame whatever
    ``on_bad_frame`` says (it must return that frame or nothing). ``seq.frames(prefetch=4)``
    iterates like ``iter(seq)`` with reads done ahead on a background thread.
    """

    def __init__(self, path, layout: str, intrinsics: Intrinsics, records, *, on_bad_frame: str,
                 intrinsics_source: str | None = None):
        self.path = Path(path)
        self.layout = layout
        self.intrinsics = intrinsics
        self.on_bad_frame = on_bad_frame
        self._intrinsics_source = intrinsics_source or "the given intrinsics"
        self._records = list(records)
        self._skipped: dict[int, str] = {}
        self._lock = threading.Lock()

    # -- container protocol --------------------------------------------------------------------

    @property
    def indices(self) -> list[int]:
        return [r.index for r in self._records]

    @property
    def has_color(self) -> bool:
        """True when at least one frame has a colour image."""
        return any(r.color is not None for r in self._records)

    @property
    def skipped(self) -> list[tuple[int, str]]:
        """(index, reason) of every frame skipped so far (gaps included), in the order met."""
        with self._lock:
            return list(self._skipped.items())

    def __len__(self) -> int:
        return len(self._records)

    def __getitem__(self, i: int) -> Frame:
        if not isinstance(i, (int, np.integer)) or isinstance(i, bool):
            raise TypeError(f"Sequence indices must be integers, not {type(i).__name__}")
        n = len(self._records)
        if not -n <= i < n:
            raise IndexError(f"frame position {i} out of range for a sequence of {n} frames")
        return self._read_record(self._records[int(i)])

    def __iter__(self):
        return self._iter_records(self._records)

    def _iter_records(self, records):
        for rec in records:
            try:
                frame = self._read_record(rec)
            except SequenceError as err:
                if self.on_bad_frame == "skip":
                    self._skip(rec.index, err)
                    continue
                raise
            yield frame

    def frames(self, prefetch: int = 4, start: int | None = None):
        """Iterate like ``iter(self)``, reading up to ``prefetch`` frames ahead on a thread.

        Disk reads and PNG decoding (both release the GIL) then overlap the consumer's GPU
        work. A bad frame's error is raised (or, under "skip", its warning issued) when the
        consumer reaches that frame, in the consumer's thread. The returned
        :class:`FramePrefetcher` stops its thread when exhausted, on ``close()``, at the end of
        a ``with`` block, or when dropped (a ``for`` loop left by ``break``).
        ``prefetch=0`` reads in the calling thread. ``start``: a frame index; the frames before
        it are passed over unread (a resumed run goes on after the frames it has done).
        """
        if isinstance(prefetch, bool) or not isinstance(prefetch, int) or prefetch < 0:
            raise ValueError(f"prefetch must be a whole number of frames >= 0, not {prefetch!r}")
        if start is not None and (isinstance(start, bool) or not isinstance(start, (int, np.integer))):
            raise TypeError(f"start must be a frame index (an integer) or None, not {start!r}")
        records = self._records if start is None else [r for r in self._records if r.index >= start]
        if prefetch == 0:
            return self._iter_records(records)
        return FramePrefetcher(self, prefetch, records)

    def gt(self) -> dict | None:
        """The arrays of ``gt.npz`` in the sequence folder, or None when there is none.

        Read with ``allow_pickle=False``; raises SequenceError naming the file when it is not a
        readable .npz of plain arrays.
        """
        gt_path = self.path / "gt.npz"
        if not gt_path.is_file():
            return None
        try:
            with np.load(gt_path, allow_pickle=False) as npz:
                return {key: npz[key] for key in npz.files}
        except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as exc:
            raise SequenceError(gt_path, "not a readable .npz of plain arrays "
                                         f"({type(exc).__name__}: {exc})") from None

    def __repr__(self) -> str:
        i = self.intrinsics
        return (f"Sequence({str(self.path)!r}, layout={self.layout!r}, frames={len(self)}, "
                f"size={i.width}x{i.height}, color={self.has_color})")

    # -- reading -------------------------------------------------------------------------------

    def _read_record(self, rec: _FrameFiles) -> Frame:
        """Read one frame's files into a Frame; raises SequenceError subclasses."""
        intr = self.intrinsics
        raw = read_depth_png(rec.depth, index=rec.index)
        if raw.shape != intr.shape:
            raise SizeMismatchError(rec.depth, f"depth image is {raw.shape[1]}x{raw.shape[0]} but "
                                               f"the intrinsics ({self._intrinsics_source}) are "
                                               f"{intr.width}x{intr.height}", index=rec.index)
        depth = np.divide(raw, np.float32(intr.depth_scale), dtype=np.float32)
        if intr.depth_min is not None:
            depth[depth < intr.depth_min] = 0.0
        if intr.depth_max is not None:
            depth[depth > intr.depth_max] = 0.0
        color = mask = keypoints = None
        if rec.color is not None:
            color = read_color_png(rec.color, index=rec.index)
            if color.shape[:2] != raw.shape:
                raise SizeMismatchError(rec.color, f"colour image is {color.shape[1]}x"
                                                   f"{color.shape[0]} but the depth image "
                                                   f"{rec.depth.name} is {raw.shape[1]}x"
                                                   f"{raw.shape[0]}", index=rec.index)
        if rec.mask is not None:
            mask = read_mask_png(rec.mask, index=rec.index)
            if mask.shape != raw.shape:
                raise SizeMismatchError(rec.mask, f"mask is {mask.shape[1]}x{mask.shape[0]} but "
                                                  f"the depth image {rec.depth.name} is "
                                                  f"{raw.shape[1]}x{raw.shape[0]}",
                                        index=rec.index)
        if rec.keypoints is not None:
            keypoints = read_openpose_json(rec.keypoints, index=rec.index)
        return Frame(index=rec.index, timestamp=rec.timestamp, depth=depth, color=color,
                     mask=mask, keypoints=keypoints, source=str(rec.depth))

    def _skip(self, index: int, err: SequenceError, *, stacklevel: int = 3) -> None:
        """Record and report a skipped frame: a SequenceWarning and a logged warning."""
        with self._lock:
            self._skipped[index] = str(err)
        message = f"skipping frame {index}: {err}"
        log.warning("%s", message)
        warnings.warn(message, SequenceWarning, stacklevel=stacklevel)

    # -- set-up --------------------------------------------------------------------------------

    def _select(self, frames) -> None:
        """Keep the frames in ``frames``, check the kept numbers for gaps, warn about optional
        files missing for some frames."""
        records = sorted(self._records, key=lambda r: r.index)
        if not records:
            raise NoFramesError(self.path, f"no frames found in the {self.layout} layout")
        if frames is None:
            sel = slice(None)
        elif isinstance(frames, slice):
            sel = frames
        elif isinstance(frames, (tuple, list)) and len(frames) == 2:
            sel = slice(frames[0], frames[1])
        else:
            raise TypeError(f"frames must be a slice or a (start, stop) pair, not {frames!r}")
        for name in ("start", "stop", "step"):
            v = getattr(sel, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer))):
                raise TypeError(f"frames: {name} must be an integer or None, not {v!r}")
        step = 1 if sel.step is None else int(sel.step)
        if step <= 0:
            raise ValueError(f"frames: step must be positive, not {step}")
        first, last = records[0].index, records[-1].index
        start = first if sel.start is None else int(sel.start)
        stop = last + 1 if sel.stop is None else int(sel.stop)
        kept = [r for r in records if start <= r.index < stop and (r.index - start) % step == 0]
        if not kept:
            raise NoFramesError(self.path, f"no frames in the selected range {start}..{stop - 1} "
                                           f"(the sequence has frames {first}..{last})")
        # Expected frame numbers: the selection clipped to the numbers present on disk.
        lo = start + max(0, -(-(first - start) // step)) * step
        hi = min(stop, last + 1)
        present = np.fromiter((r.index for r in kept), dtype=np.int64, count=len(kept))
        n_expected = max(0, -(-(hi - lo) // step))
        if n_expected != len(kept):
            missing = np.setdiff1d(np.arange(lo, hi, step, dtype=np.int64), present).tolist()
            folder = kept[0].depth.parent
            reason = (f"frame numbers have gaps: missing {_ranges(missing)} "
                      f"({len(missing)} of {first}..{last}); frames are never silently skipped")
            if self.on_bad_frame == "raise":
                raise MissingFramesError(folder, reason + "; pass on_bad_frame='skip' to go on "
                                                          "without them", missing=missing)
            with self._lock:
                for i in missing:
                    self._skipped[i] = f"{folder}: frame {i}: no depth file"
            message = f"{folder}: {reason}"
            log.warning("%s", message)
            warnings.warn(message, SequenceWarning, stacklevel=3)
        self._records = kept
        for kind, label in (("color", "colour image"), ("mask", "mask"),
                            ("keypoints", "keypoint file")):
            absent = [r.index for r in kept if getattr(r, kind) is None]
            if kind == "color" and self.layout == "tum":
                continue  # TUM's unpaired depth frames are reported by _check_tum_files
            if absent and len(absent) < len(kept):
                message = (f"{self.path}: no {label} for frame(s) {_ranges(absent)} of "
                           f"{len(kept)}; those frames have {kind}=None")
                log.warning("%s", message)
                warnings.warn(message, SequenceWarning, stacklevel=3)


# ----------------------------------------------------------------------------------------------
# The prefetching iterator

_END = object()
_POLL_S = 0.05


class FramePrefetcher:
    """Iterator over a sequence's frames with reads done ahead on a daemon thread.

    A bounded queue of ``depth`` frames sits between the reader thread and the consumer.
    Errors travel through the queue and are raised by ``__next__`` at the frame they belong to;
    under on_bad_frame="raise" the thread stops after the first one. The thread holds no
    reference to this object, so dropping the iterator closes it.
    """

    def __init__(self, seq: Sequence, depth: int, records=None):
        self._seq = seq
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._done = False
        self._thread = threading.Thread(
            target=_produce, name="tifusion-io-prefetch", daemon=True,
            args=(seq._read_record, list(seq._records if records is None else records), self._queue, self._stop,
                  seq.on_bad_frame == "raise"))
        self._thread.start()

    def __iter__(self):
        return self

    def __next__(self) -> Frame:
        while True:
            if self._done:
                raise StopIteration
            item = self._get()
            if item is _END:
                self.close()
                raise StopIteration
            rec, frame, exc = item
            if exc is None:
                return frame
            if isinstance(exc, SequenceError) and self._seq.on_bad_frame == "skip":
                self._seq._skip(rec.index, exc)
                continue
            self.close()
            raise exc

    def _get(self):
        while True:
            try:
                return self._queue.get(timeout=_POLL_S)
            except queue.Empty:
                if not self._thread.is_alive():
                    try:
                        return self._queue.get_nowait()
                    except queue.Empty:
                        self._done = True
                        raise RuntimeError("the frame prefetch thread ended without "
                                           "a result") from None

    def close(self, timeout: float = 10.0) -> None:
        """Stop the reader thread and wait for it (it finishes the read in progress first)."""
        self._done = True
        self._stop.set()
        while True:  # free the queue so a blocked put returns and sees the stop flag
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout)

    def __enter__(self):
        return self

    def __exit__(self, *exc_info):
        self.close()

    def __del__(self):
        try:
            self.close(timeout=1.0)
        except Exception:  # pragma: no cover - interpreter shutdown
            pass


def _produce(read, records, q: queue.Queue, stop: threading.Event, stop_on_error: bool) -> None:
    """The reader thread: read each record, hand (record, frame, error) to the consumer."""

    def put(item) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=_POLL_S)
                return True
            except queue.Full:
                continue
        return False

    for rec in records:
        if stop.is_set():
            return
        try:
            item = (rec, read(rec), None)
        except Exception as exc:  # forwarded: the consumer raises it at this frame
            item = (rec, None, exc)
        if not put(item):
            return
        if item[2] is not None and (stop_on_error or not isinstance(item[2], SequenceError)):
            return
    put(_END)


# ----------------------------------------------------------------------------------------------
# Layout detection and the three layouts


def _detect_layout(path: Path) -> str:
    if (path / "depth.txt").is_file():
        return "tum"
    if (path / "depth").is_dir():
        return "tifusion"
    if any(_VD_DEPTH.fullmatch(e.name) for e in os.scandir(path)):
        return "volumedeform"
    if (path / "intrinsics.json").is_file():
        raise LayoutError(path, "intrinsics.json found but no depth/ folder and no "
                                "frame-NNNNNN.depth.png files beside it")
    raise LayoutError(path, f"not a recognised RGB-D sequence folder; looked for {_LOOKED_FOR}")


def _given_intrinsics(intrinsics) -> Intrinsics | None:
    if intrinsics is None or isinstance(intrinsics, Intrinsics):
        return intrinsics
    if isinstance(intrinsics, (str, os.PathLike)):
        return Intrinsics.from_json(intrinsics)
    raise TypeError("intrinsics must be an Intrinsics, the path of an intrinsics.json or None, "
                    f"not {type(intrinsics).__name__}")


def _with_scale(intr: Intrinsics, depth_scale) -> Intrinsics:
    if depth_scale is None or depth_scale == intr.depth_scale:
        return intr
    return dataclasses.replace(intr, depth_scale=float(depth_scale))


def _open_tifusion(path: Path, given, depth_scale):
    if given is not None:
        intr, source = given, "the given intrinsics"
    else:
        intr_path = path / "intrinsics.json"
        if not intr_path.is_file():
            raise MissingIntrinsicsError(intr_path, "no intrinsics file: a tifusion-layout "
                                                    "sequence needs intrinsics.json beside "
                                                    "depth/ (or pass intrinsics=)")
        intr, source = Intrinsics.from_json(intr_path), str(intr_path)
    depth_dir = path / "depth"
    if not depth_dir.is_dir():
        raise LayoutError(depth_dir, "no depth/ folder")
    depth = _scan(depth_dir, _NUMBERED_PNG)
    if not depth:
        raise NoFramesError(depth_dir, "no depth images named NNNNNN.png")
    optional = {}
    for kind, pattern in (("color", _NUMBERED_PNG), ("mask", _NUMBERED_PNG),
                          ("keypoints", _NUMBERED_JSON)):
        folder = path / kind
        optional[kind] = _scan(folder, pattern) if folder.is_dir() else {}
    fps = intr.fps
    records = [_FrameFiles(index=i, timestamp=None if fps is None else i / fps, depth=p,
                           color=optional["color"].get(i), mask=optional["mask"].get(i),
                           keypoints=optional["keypoints"].get(i))
               for i, p in depth.items()]
    return _with_scale(intr, depth_scale), source, records


def _open_volumedeform(path: Path, given, depth_scale):
    depth = _scan(path, _VD_DEPTH)
    if not depth:
        raise NoFramesError(path, "no frame-NNNNNN.depth.png files")
    color = _scan(path, _VD_COLOR)
    if given is not None:
        intr, source = given, "the given intrinsics"
    elif (path / "intrinsics.json").is_file():
        intr, source = Intrinsics.from_json(path / "intrinsics.json"), str(path / "intrinsics.json")
    else:
        matrix_file = next((path / n for n in _VD_MATRIX_FILES if (path / n).is_file()), None)
        if matrix_file is None:
            raise MissingIntrinsicsError(path, "no intrinsics for this VolumeDeform/SurfelWarp "
                                               "folder: looked for intrinsics.json and "
                                               f"{' / '.join(_VD_MATRIX_FILES)}; pass intrinsics=")
        _, header = read_png(depth[min(depth)])
        intr = _intrinsics_from_matrix(matrix_file, header.width, header.height)
        source = str(matrix_file)
    fps = intr.fps
    records = [_FrameFiles(index=i, timestamp=None if fps is None else i / fps, depth=p,
                           color=color.get(i))
               for i, p in depth.items()]
    return _with_scale(intr, depth_scale), source, records


def _open_tum(path: Path, given, tum_camera, max_dt, depth_scale):
    if given is not None and tum_camera is not None:
        raise ValueError("pass either intrinsics= or tum_camera=, not both")
    if given is not None:
        intr, source = given, "the given intrinsics"
        scale = TUM_DEPTH_SCALE if depth_scale is None else float(depth_scale)
        if depth_scale is None and intr.depth_scale != TUM_DEPTH_SCALE:
            message = (f"{path}: TUM depth images hold 1/{TUM_DEPTH_SCALE:g} m; the given "
                       f"intrinsics' depth_scale {intr.depth_scale:g} is replaced by "
                       f"{TUM_DEPTH_SCALE:g} (pass depth_scale= to choose another)")
            log.warning("%s", message)
            warnings.warn(message, SequenceWarning, stacklevel=3)
        intr = _with_scale(intr, scale)
    else:
        if tum_camera is None:
            m = _FREIBURG.match(path.resolve().name)
            tum_camera = f"fr{m.group(1)}" if m else "default"
        name = str(tum_camera).lower()
        if name not in TUM_CAMERAS:
            raise ValueError(f"tum_camera must be one of {', '.join(TUM_CAMERAS)}, "
                             f"not {tum_camera!r}")
        fx, fy, cx, cy = TUM_CAMERAS[name]
        intr = Intrinsics(width=640, height=480, fx=fx, fy=fy, cx=cx, cy=cy,
                          depth_scale=TUM_DEPTH_SCALE if depth_scale is None else depth_scale)
        source = f"TUM {name} calibration, 640x480"
    depth_list = _read_tum_list(path / "depth.txt")
    if not depth_list:
        raise NoFramesError(path / "depth.txt", "lists no depth images")
    rgb_list = _read_tum_list(path / "rgb.txt") if (path / "rgb.txt").is_file() else []
    rgb_of = np.full(len(depth_list), -1, dtype=np.int64)
    if rgb_list:
        rgb_of = associate_timestamps([t for t, _ in depth_list], [t for t, _ in rgb_list], max_dt)
    records = []
    for i, (t, name) in enumerate(depth_list):
        j = int(rgb_of[i])
        records.append(_FrameFiles(index=i, timestamp=t, depth=path / name,
                                   color=path / rgb_list[j][1] if j >= 0 else None))
    return intr, source, records


def _check_tum_files(seq: Sequence, max_dt: float) -> None:
    """After selection: listed depth files that are absent are gaps; absent colour files and
    unpaired depth frames give color=None and one warning each."""
    records = seq._records
    absent = [r.index for r in records if not r.depth.is_file()]
    if absent:
        example = next(r.depth for r in records if r.index == absent[0])
        reason = (f"depth.txt lists {len(absent)} depth image(s) that do not exist: frame(s) "
                  f"{_ranges(absent)}, e.g. {example}")
        if seq.on_bad_frame == "raise":
            raise MissingFramesError(seq.path / "depth.txt", reason, missing=absent)
        absent_set = set(absent)
        with seq._lock:
            for r in records:
                if r.index in absent_set:
                    seq._skipped[r.index] = f"{r.depth}: frame {r.index}: no such depth image"
        message = f"{seq.path / 'depth.txt'}: {reason}"
        log.warning("%s", message)
        warnings.warn(message, SequenceWarning, stacklevel=3)
        records = [r for r in records if r.index not in absent_set]
        if not records:
            raise NoFramesError(seq.path / "depth.txt", "none of the listed depth images exist")
    if (seq.path / "rgb.txt").is_file():
        unpaired = [r.index for r in records if r.color is None]
        if unpaired:
            message = (f"{seq.path / 'rgb.txt'}: no rgb frame within {max_dt:g} s of depth "
                       f"frame(s) {_ranges(unpaired)}; those frames have color=None")
            log.warning("%s", message)
            warnings.warn(message, SequenceWarning, stacklevel=3)
        lost = [r.index for r in records if r.color is not None and not r.color.is_file()]
        if lost:
            message = (f"{seq.path / 'rgb.txt'}: listed rgb image(s) missing for depth frame(s) "
                       f"{_ranges(lost)}; those frames have color=None")
            log.warning("%s", message)
            warnings.warn(message, SequenceWarning, stacklevel=3)
            lost_set = set(lost)
            records = [dataclasses.replace(r, color=None) if r.index in lost_set else r
                       for r in records]
    seq._records = records


def associate_timestamps(first, second, max_dt: float) -> np.ndarray:
    """Pair each timestamp of ``first`` with at most one of ``second``, one-to-one.

    Among all pairs with |t_first - t_second| < max_dt, pairs are taken greedily by smallest
    |Δt| (ties: earlier ``first``, then earlier ``second``), each timestamp used at most once
    — the rule of the TUM RGB-D benchmark's ``associate.py``. Returns an int64 array with, for
    each entry of ``first``, the position of its partner in ``second`` or -1.
    """
    a = np.asarray(first, dtype=np.float64).reshape(-1)
    b = np.asarray(second, dtype=np.float64).reshape(-1)
    out = np.full(a.shape[0], -1, dtype=np.int64)
    if a.size == 0 or b.size == 0:
        return out
    order = np.argsort(b, kind="stable")
    bs = b[order]
    lo = np.searchsorted(bs, a - max_dt, side="left")
    hi = np.searchsorted(bs, a + max_dt, side="right")
    counts = hi - lo
    total = int(counts.sum())
    if total == 0:
        return out
    ai = np.repeat(np.arange(a.size), counts)
    offsets = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    bj = order[np.repeat(lo, counts) + offsets]
    dt = np.abs(a[ai] - b[bj])
    keep = dt < max_dt
    ai, bj, dt = ai[keep], bj[keep], dt[keep]
    used_b = np.zeros(b.size, dtype=bool)
    # Greedy over candidate pairs only (a few per frame), smallest |Δt| first.
    for k in np.lexsort((bj, ai, dt)).tolist():
        i, j = int(ai[k]), int(bj[k])
        if out[i] < 0 and not used_b[j]:
            out[i] = j
            used_b[j] = True
    return out


# ----------------------------------------------------------------------------------------------
# Helpers


def _scan(folder: Path, pattern: re.Pattern) -> dict[int, Path]:
    """{frame index: path} of the files in ``folder`` whose names match ``pattern`` (group 1 is
    the number), ascending; two names for one number is a LayoutError."""
    found: dict[int, Path] = {}
    with os.scandir(folder) as entries:
        for entry in entries:
            m = pattern.fullmatch(entry.name)
            if m is None or not entry.is_file():
                continue
            i = int(m.group(1))
            if i in found:
                raise LayoutError(folder, f"two files for frame {i}: {found[i].name} and "
                                          f"{entry.name}")
            found[i] = Path(entry.path)
    return dict(sorted(found.items()))


def _read_tum_list(path: Path) -> list[tuple[float, str]]:
    """(timestamp, filename) of each ``timestamp filename`` line, sorted by timestamp."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise LayoutError(path, f"cannot read the TUM list file ({exc})") from None
    out = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split(maxsplit=1)
        try:
            t = float(parts[0])
        except ValueError:
            t = math.nan
        if len(parts) != 2 or not math.isfinite(t):
            raise LayoutError(path, f"line {lineno}: expected 'timestamp filename', got {line!r}")
        out.append((t, parts[1].strip()))
    out.sort(key=lambda item: item[0])
    return out


def _intrinsics_from_matrix(path: Path, width: int, height: int) -> Intrinsics:
    """Intrinsics from a whitespace-separated 3x3 or 4x4 camera matrix (fx at [0, 0], fy at
    [1, 1], cx at [0, 2], cy at [1, 2]); millimetre depth."""
    try:
        values = np.array(path.read_text(encoding="utf-8").split(), dtype=np.float64)
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise BadIntrinsicsError(path, f"expected a 3x3 or 4x4 camera matrix of numbers ({exc})") \
            from None
    if values.size not in (9, 16):
        raise BadIntrinsicsError(path, f"expected a 3x3 or 4x4 camera matrix, got {values.size} "
                                       "numbers")
    m = values.reshape(3 if values.size == 9 else 4, -1)
    try:
        return Intrinsics(width=width, height=height, fx=m[0, 0], fy=m[1, 1], cx=m[0, 2],
                          cy=m[1, 2], depth_scale=1000.0)
    except BadIntrinsicsError as exc:
        raise BadIntrinsicsError(path, exc.reason) from None


def _ranges(indices) -> str:
    """``[1, 2, 3, 7, 9, 10]`` → ``"1-3, 7, 9-10"`` (at most 20 runs shown)."""
    runs = []
    for i in sorted(indices):
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    text = [str(a) if a == b else f"{a}-{b}" for a, b in runs[:20]]
    if len(runs) > 20:
        text.append(f"... ({len(runs) - 20} more runs)")
    return ", ".join(text)
