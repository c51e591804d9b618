"""Atomic file writes: a temporary file beside the target, then ``os.replace``.

``os.replace`` within one directory is atomic, so a reader (or a run interrupted half-way) sees
the old file or the new one, never a partial one. Temporary files are named
``.<name>.<random>.tmp``; the readers' file patterns never match them.
"""

from __future__ import annotations

import errno
import os
import secrets
from pathlib import Path

__all__ = ["atomic_write", "atomic_write_bytes"]


def atomic_write(path, write, *, binary: bool = True, fsync: bool = True) -> Path:
    """Call ``write(fh)`` on a temporary file beside ``path``, then move it over ``path``.

    On any failure (including KeyboardInterrupt) the temporary file is removed and whatever was
    at ``path`` before is untouched. ``fsync=True`` flushes the data to the device before the
    rename, so the file also survives a power cut; without it a killed process still leaves no
    partial file. The new file keeps the permissions of the one it replaces (a new one gets
    0o666 less the umask, as ``open`` would give it). ``binary=False`` opens it as UTF-8 text.
    """
    path = Path(path)
    directory = path.parent
    for _ in range(100):
        tmp = directory / f".{path.name}.{secrets.token_hex(6)}.tmp"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            break
        except FileExistsError:
            continue
    else:  # pragma: no cover - 100 collisions of 48 random bits
        raise FileExistsError(errno.EEXIST, "could not create a temporary file", str(directory))
    try:
        with os.fdopen(fd, "wb" if binary else "w", **({} if binary else {"encoding": "utf-8"})) as fh:
            write(fh)
            fh.flush()
            if fsync:
                os.fsync(fh.fileno())
        try:
            os.chmod(tmp, path.stat().st_mode & 0o7777)
        except FileNotFoundError:
            pass
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def atomic_write_bytes(path, data: bytes, *, fsync: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically (see ``atomic_write``) and return the path."""
    return atomic_write(path, lambda fh: fh.write(data), binary=True, fsync=fsync)
