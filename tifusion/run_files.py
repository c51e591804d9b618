"""Reading what ``tifusion reconstruct`` wrote into its output folder OUT (numpy only, no Taichi).

The files read here, and what each reader returns:

- ``run.json`` (``read_run``): the run's summary; ``run["sequence"]`` is the input folder and
  ``run["intrinsics"]`` its camera (``run_intrinsics``).
- surfel PLYs (``read_surfels_ply``): ``surfels_ref.ply``, ``surfels_live_final.ply`` and, with
  ``reconstruct --save-every N``, ``live/surfels_live_{frame:05d}.ply``, where ``frame`` is the
  frame index (the number in the input's file names, ``Frame.index``). Their vertex properties
  are ``tifusion.reconstruct.PLY_PROPERTIES``; any binary little-endian vertex PLY holding those
  names is read.
- ``saved_live_frames``: (frame index, PLY path) of every saved live model, in frame order; a run
  without ``live/`` gives the final live model alone, at the last processed frame
  (``timings.json``), or the sequence's last frame when there is no ``timings.json``.
- ``body.npz`` (``read_body_npz``): the tracked body, when the run wrote one: ``joints`` (T, K, 3)
  metres in the camera frame of each frame, the frame indices (key ``frame_index``; ``frames``,
  ``frame_indices`` and ``indices`` are accepted too), ``joint_names`` (K,) and, optionally,
  ``vertices`` (T, N, 3) metres with ``faces`` (F, 3).

Every fault is a ``RunFilesError`` naming the file, which the command line prints on one line.
"""

import json
import re
import zipfile
from pathlib import Path

import numpy as np

from .io.errors import SequenceError

__all__ = ["RunFilesError", "read_run", "run_intrinsics", "read_surfels_ply", "saved_live_frames",
           "read_body_npz", "LIVE_DIR", "LIVE_PATTERN", "BODY_FRAME_KEYS"]

#: Folder of OUT holding the live models saved every N frames, and their file names.
LIVE_DIR = "live"
LIVE_PATTERN = re.compile(r"surfels_live_(\d+)\.ply")
#: Keys of body.npz that may hold the frame indices, in the order they are looked for.
BODY_FRAME_KEYS = ("frame_index", "frames", "frame_indices", "indices")

_PLY_SCALARS = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
                "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
                "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


class RunFilesError(SequenceError):
    """A file of a reconstruction's output folder is missing, malformed or inconsistent.

    A ``SequenceError`` (it reads ``<path>: <fault>``), so the command line reports it on one
    line with exit status 2, like the faults of the input sequence.
    """


def read_run(out) -> dict:
    """``OUT/run.json`` as a dict; a RunFilesError when OUT is not a reconstruction's output."""
    path = Path(out) / "run.json"
    if not path.is_file():
        where = "no such folder" if not Path(out).is_dir() else "no such file"
        raise RunFilesError(path, f"{where}: not the output folder of `tifusion reconstruct`")
    try:
        run = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RunFilesError(path, f"not readable JSON ({exc})") from None
    if not isinstance(run, dict):
        raise RunFilesError(path, "not a JSON object")
    return run


def run_intrinsics(run: dict, path="run.json"):
    """The ``Intrinsics`` stored in a run summary (``read_run``)."""
    from .io.errors import BadIntrinsicsError
    from .io.frames import Intrinsics

    values = run.get("intrinsics")
    if not isinstance(values, dict):
        raise RunFilesError(path, "has no 'intrinsics' object")
    try:
        return Intrinsics.from_dict({k: v for k, v in values.items() if v is not None}, source=path)
    except BadIntrinsicsError as exc:
        raise RunFilesError(path, f"bad intrinsics: {exc.reason}") from None


def read_surfels_ply(path) -> dict:
    """A surfel PLY as numpy arrays: position (n, 3) f32 metres, normal (n, 3) f32 unit,
    color (n, 3) uint8 RGB, confidence (n,) f32 observations, radius (n,) f32 metres.

    Reads binary little-endian PLYs whose first element is ``vertex`` and holds at least the
    properties of ``tifusion.reconstruct.PLY_PROPERTIES`` (others are ignored).
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise RunFilesError(path, "no such file") from None
    except OSError as exc:
        raise RunFilesError(path, f"unreadable ({exc.strerror or exc})") from None
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise RunFilesError(path, "not a PLY file (no 'ply' magic or no end_header)")
    lines = data[:end].decode("ascii", errors="replace").splitlines()
    fmt = next((ln.split()[1] for ln in lines if ln.startswith("format ")), None)
    if fmt != "binary_little_endian":
        raise RunFilesError(path, f"PLY format {fmt!r}: only binary_little_endian is read")
    n, fields, element = None, [], None
    for ln in lines:
        words = ln.split()
        if not words:
            continue
        if words[0] == "element":
            if element == "vertex":
                break                                   # vertices come first; later elements are ignored
            element = words[1]
            if element != "vertex":
                raise RunFilesError(path, f"first PLY element is {element!r}, expected 'vertex'")
            n = int(words[2])
        elif words[0] == "property" and element == "vertex":
            if words[1] == "list" or words[1] not in _PLY_SCALARS:
                raise RunFilesError(path, f"unsupported vertex property {' '.join(words[1:])!r}")
            fields.append((words[2], "<" + _PLY_SCALARS[words[1]]))
    if n is None:
        raise RunFilesError(path, "no vertex element")
    from .reconstruct import PLY_PROPERTIES

    missing = [name for name, _ in PLY_PROPERTIES if name not in dict(fields)]
    if missing:
        raise RunFilesError(path, f"vertex properties {', '.join(missing)} missing")
    dtype = np.dtype(fields)
    body = data[end + len(b"end_header\n"):]
    if len(body) < n * dtype.itemsize:
        raise RunFilesError(path, f"truncated: {n} vertices need {n * dtype.itemsize} bytes, "
                                  f"{len(body)} present")
    rec = np.frombuffer(body, dtype=dtype, count=n)

    def stack(*names, dt=np.float32):
        return np.ascontiguousarray(np.stack([rec[k] for k in names], axis=-1).astype(dt))

    return {"position": stack("x", "y", "z"), "normal": stack("nx", "ny", "nz"),
            "color": stack("red", "green", "blue", dt=np.uint8),
            "confidence": rec["confidence"].astype(np.float32), "radius": rec["radius"].astype(np.float32)}


def _last_processed_index(out: Path) -> int | None:
    path = out / "timings.json"
    if not path.is_file():
        return None
    try:
        timings = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RunFilesError(path, f"not readable JSON ({exc})") from None
    done = [t.get("index") for t in timings if isinstance(t, dict) and "skipped" not in t]
    done = [int(i) for i in done if isinstance(i, (int, float))]
    return done[-1] if done else None


def saved_live_frames(out, sequence_indices=None) -> list[tuple[int, Path]]:
    """(frame index, PLY path) of each saved live model of OUT, in frame order (module docstring).

    ``sequence_indices``: the input's frame indices, used only when neither ``live/`` nor
    ``timings.json`` tells which frame the final live model belongs to.
    """
    out = Path(out)
    live = out / LIVE_DIR
    if live.is_dir():
        found = []
        for p in live.iterdir():
            m = LIVE_PATTERN.fullmatch(p.name)
            if m and p.is_file():
                found.append((int(m.group(1)), p))
        if not found:
            raise RunFilesError(live, "holds no surfels_live_NNNNN.ply files")
        return sorted(found)
    final = out / "surfels_live_final.ply"
    if not final.is_file():
        raise RunFilesError(final, f"no such file (and no {LIVE_DIR}/ folder of saved live models)")
    index = _last_processed_index(out)
    if index is None:
        if not sequence_indices:
            raise RunFilesError(out / "timings.json", "missing or lists no processed frame, so the frame "
                                                      "of surfels_live_final.ply is unknown")
        index = int(list(sequence_indices)[-1])
    return [(index, final)]


def read_body_npz(path) -> dict | None:
    """``body.npz`` (module docstring) as a dict, or None when the file does not exist.

    Returns joints (T, K, 3) float64 metres, frame_index (T,) int64, joint_names (K,) str or
    None; betas (B,), poses (T, 3K), trans (T, 3) and status (T,) when present (``tifusion
    reconstruct`` writes them), and vertices (T, N, 3) / faces (F, 3) when present.
    """
    path = Path(path)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as npz:
            d = {k: npz[k] for k in npz.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as exc:
        raise RunFilesError(path, f"not a readable .npz of plain arrays ({type(exc).__name__}: {exc})") from None
    joints = d.get("joints")
    if joints is None or joints.ndim != 3 or joints.shape[2] != 3:
        raise RunFilesError(path, f"needs 'joints' of shape (T, K, 3), got "
                                  f"{None if joints is None else joints.shape}")
    key = next((k for k in BODY_FRAME_KEYS if k in d), None)
    if key is None:
        raise RunFilesError(path, f"holds no frame indices (one of {', '.join(BODY_FRAME_KEYS)})")
    frames = np.asarray(d[key]).reshape(-1)
    if len(frames) != len(joints) or not np.issubdtype(frames.dtype, np.number):
        raise RunFilesError(path, f"'{key}' must hold {len(joints)} frame indices (one per joints row), "
                                  f"got {frames.shape} {frames.dtype}")
    if len(np.unique(frames)) != len(frames):
        raise RunFilesError(path, f"'{key}' repeats frame indices")
    if not np.all(np.isfinite(joints)):
        raise RunFilesError(path, "'joints' holds NaN or infinite values")
    names = d.get("joint_names")
    if names is not None:
        names = [str(x) for x in np.asarray(names).reshape(-1)]
        if len(names) != joints.shape[1]:
            raise RunFilesError(path, f"{len(names)} joint_names for {joints.shape[1]} joints")
    out = {"joints": joints.astype(np.float64), "frame_index": frames.astype(np.int64), "joint_names": names}
    if all(k in d for k in ("betas", "poses", "trans")):
        betas, poses, trans = (np.asarray(d[k], np.float64) for k in ("betas", "poses", "trans"))
        if betas.ndim != 1 or poses.shape[:1] != (len(joints),) or trans.shape != (len(joints), 3):
            raise RunFilesError(path, f"'betas' (B,), 'poses' (T, 3K) and 'trans' (T, 3) for T = {len(joints)}, got "
                                      f"{betas.shape}, {poses.shape} and {trans.shape}")
        out["betas"], out["poses"], out["trans"] = betas, poses, trans
        if "status" in d:
            out["status"] = [str(x) for x in np.asarray(d["status"]).reshape(-1)]
    if "vertices" in d and "faces" in d:
        v, f = d["vertices"], d["faces"]
        if v.ndim != 3 or v.shape[0] != len(joints) or v.shape[2] != 3 or f.ndim != 2 or f.shape[1] != 3:
            raise RunFilesError(path, f"'vertices' must be (T, N, 3) and 'faces' (F, 3), got {v.shape} and {f.shape}")
        out["vertices"], out["faces"] = v.astype(np.float32), f.astype(np.int64)
    return out
