"""Checkpoints of a fusion run: the engine's whole state in one compressed ``.npz`` file.

A checkpoint holds ``SurfelFusion.state_dict()`` (surfels, graph, node index, counters, the
configuration and intrinsics it ran with) and a caller's ``extra`` dict (``tifusion reconstruct``
keeps its per-frame records and its place in the sequence there). File layout, format
``FORMAT_VERSION``:

- ``meta``: a 0-D unicode array holding one JSON object: ``format``, ``tifusion`` (version),
  ``taichi`` (version), ``arch`` ("cuda" or "cpu", the run's), ``state`` and ``extra``, the
  two trees with every numpy array (and numpy scalar) replaced by ``{"__array__": key}``;
- one entry per array under its key: ``state/surfels/live_pos_conf``, ``extra/...``; arrays keep
  their dtypes and shapes (float32 positions stay float32: a restored run is bit-identical).

``save_checkpoint`` writes it atomically (a temporary file beside the target, flushed to disk with
fsync, then renamed over it), so a run killed at any moment leaves the previous checkpoint or the
new one, never a partial file. Files are read with ``allow_pickle=False``. Every fault a user can
meet (no file, a truncated or corrupt one, another format version, another configuration or
camera) raises ``CheckpointError``: one line naming the file.
"""

import json
import logging
import zipfile
import zlib
from pathlib import Path

import numpy as np

from .io.atomic import atomic_write

log = logging.getLogger("tifusion.checkpoint")

#: Version of the file layout above; ``load_checkpoint`` refuses any other.
FORMAT_VERSION = 1

_ARRAY = "__array__"


class CheckpointError(ValueError):
    """A checkpoint file is missing, unreadable or does not fit the run; names the file."""

    def __init__(self, path, reason: str):
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


def _pack(tree, key: str, arrays: dict):
    """``tree`` with its arrays moved into ``arrays`` (JSON-ready: tuples become lists)."""
    if isinstance(tree, (np.ndarray, np.generic)):
        arrays[key] = np.asarray(tree)
        return {_ARRAY: key}
    if isinstance(tree, dict):
        for k in tree:
            if not isinstance(k, str):
                raise TypeError(f"save_checkpoint: key {k!r} under {key} is not a string")
        return {k: _pack(v, f"{key}/{k}", arrays) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return [_pack(v, f"{key}/{i}", arrays) for i, v in enumerate(tree)]
    if isinstance(tree, Path):
        return str(tree)
    if tree is None or isinstance(tree, (bool, int, float, str)):
        return tree
    raise TypeError(f"save_checkpoint: {key} is a {type(tree).__name__}, not an array or a plain value")


def _unpack(tree, arrays: dict):
    if isinstance(tree, dict):
        if set(tree) == {_ARRAY}:
            return arrays[tree[_ARRAY]]
        return {k: _unpack(v, arrays) for k, v in tree.items()}
    if isinstance(tree, list):
        return [_unpack(v, arrays) for v in tree]
    return tree


def save_checkpoint(path, engine, extra: dict | None = None) -> Path:
    """Write ``engine.state_dict()`` and ``extra`` (a dict of arrays and plain values) to
    ``path`` as one compressed ``.npz``, atomically (module docstring). Returns the path."""
    import taichi as ti

    from . import __version__, current_arch

    path = Path(path)
    arrays = {}
    meta = {"format": FORMAT_VERSION, "tifusion": __version__,
            "taichi": ".".join(str(v) for v in ti.__version__), "arch": current_arch(),
            "state": _pack(engine.state_dict(), "state", arrays), "extra": _pack(extra or {}, "extra", arrays)}
    arrays["meta"] = np.array(json.dumps(meta))
    atomic_write(path, lambda fh: np.savez_compressed(fh, **arrays), binary=True, fsync=True)
    return path


def load_checkpoint(path, *, config=None, intrinsics=None) -> dict:
    """Read a checkpoint; returns ``{"path", "format", "tifusion", "taichi", "arch", "state",
    "extra"}`` with the state and extra trees as saved (arrays as numpy arrays).

    ``config`` (a Config or its ``to_dict()``) and ``intrinsics`` (an ``Intrinsics``), when
    given, must be those the state was saved with. Raises CheckpointError naming the file when
    it is missing, truncated or corrupt, of another format version, or does not fit.
    """
    from .surfel_fusion import state_mismatch

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "no such checkpoint file")
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}      # reads every member: CRC errors surface here
        meta = json.loads(str(arrays.pop("meta")))
        if not isinstance(meta, dict):
            raise ValueError("the metadata is not a JSON object")
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
        raise CheckpointError(path, f"not a readable checkpoint, truncated or corrupt "
                                    f"({type(exc).__name__}: {exc})") from None
    if meta.get("format") != FORMAT_VERSION:
        raise CheckpointError(path, f"checkpoint format {meta.get('format')!r} (written by tifusion "
                                    f"{meta.get('tifusion', '?')}); this tifusion reads format {FORMAT_VERSION}")
    try:
        state = _unpack(meta["state"], arrays)
        extra = _unpack(meta.get("extra", {}), arrays)
    except (KeyError, TypeError) as exc:
        raise CheckpointError(path, f"not a complete checkpoint (no array {exc})") from None
    why = state_mismatch(state, config, intrinsics)
    if why:
        raise CheckpointError(path, f"cannot continue this run: {why}")
    return {"path": str(path), "format": meta["format"], "tifusion": meta.get("tifusion"),
            "taichi": meta.get("taichi"), "arch": meta.get("arch"), "state": state, "extra": extra}


def restore_checkpoint(checkpoint, engine) -> dict:
    """Load a checkpoint (a path, or what ``load_checkpoint`` returned) into ``engine``
    (``SurfelFusion.load_state_dict``); returns the loaded dict. Faults raise CheckpointError."""
    from . import current_arch

    ck = checkpoint if isinstance(checkpoint, dict) else load_checkpoint(
        checkpoint, config=engine.config, intrinsics=engine.intrinsics)
    try:
        engine.load_state_dict(ck["state"])
    except (ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(ck["path"], f"cannot be restored: {exc}") from None
    if ck.get("arch") and current_arch() and ck["arch"] != current_arch():
        log.warning("%s was written on %s and is continued on %s: results agree within float "
                    "tolerance, not bit for bit", ck["path"], ck["arch"], current_arch())
    return ck
