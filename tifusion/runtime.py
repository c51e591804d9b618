"""Owns the one call to ``ti.init``: library modules never initialise Taichi at import."""

from __future__ import annotations

import logging

log = logging.getLogger("tifusion")

_state = {"arch": None, "debug": False}


def _cuda_available() -> bool:
    """True when Taichi's CUDA backend can start on this machine."""
    try:
        from taichi._lib import core as _ti_core

        return bool(_ti_core.with_cuda())
    except Exception:  # pragma: no cover - taichi internals moved
        return False


#: CUDA per-thread stack limit set at start, bytes (see ``init``)
CUDA_STACK_BYTES = 256


def init(arch: str = "auto", debug: bool = False, cuda_stack_bytes: int | None = CUDA_STACK_BYTES, **kwargs) -> str:
    """Initialise Taichi for tifusion and return the arch that was started ("cuda" or "cpu").

    ``arch="auto"`` picks CUDA when the Taichi build has it and a device answers, else CPU,
    and logs which. ``debug=True`` turns on bounds checks and turns off fast math, so an
    out-of-range index raises instead of reading garbage. Extra keyword arguments go to
    ``ti.init`` (for example ``device_memory_GB``). Calling it again re-initialises Taichi:
    every field built before is invalid afterwards.

    On CUDA the context's per-thread stack limit is set to ``cuda_stack_bytes`` (default 256;
    None leaves the driver's 1 KiB): the driver reserves it for every resident thread of the
    card and raises it by itself for a kernel that needs more, so the default gives back ~100 MB
    of device memory that no kernel uses (``tifusion.fields.staging.cuda_stack_limit``).
    """
    import taichi as ti  # imported here: `import tifusion` (and numpy-only CLI commands) stay Taichi-free

    if arch not in ("auto", "cuda", "cpu"):
        raise ValueError(f"tifusion.init: arch must be 'auto', 'cuda' or 'cpu', not {arch!r}")
    opts = dict(debug=debug, fast_math=not debug, default_fp=ti.f32, default_ip=ti.i32,
                offline_cache=True, log_level=ti.WARN)
    opts.update(kwargs)
    chosen = arch
    if arch in ("auto", "cuda"):
        if arch == "cuda" or _cuda_available():
            try:
                ti.init(arch=ti.cuda, **opts)
                if ti.lang.impl.current_cfg().arch != ti.cuda:
                    raise RuntimeError("Taichi fell back from CUDA")
                chosen = "cuda"
            except Exception as exc:
                if arch == "cuda":
                    raise RuntimeError(f"tifusion.init: CUDA was asked for but could not start: {exc}") from exc
                chosen = "cpu"
        else:
            chosen = "cpu"
    if chosen == "cpu":
        ti.init(arch=ti.cpu, **opts)
    _state["arch"] = chosen
    _state["debug"] = debug
    if chosen == "cuda" and cuda_stack_bytes is not None:
        from tifusion.fields.staging import cuda_stack_limit

        try:
            cuda_stack_limit(int(cuda_stack_bytes))
        except Exception as exc:        # the driver's default stays: costs memory, not correctness
            log.warning("tifusion.init: the CUDA stack limit was not set (%s)", exc)
    log.info("tifusion: Taichi started on %s (debug=%s)", chosen, debug)
    if arch == "auto":
        print(f"[tifusion] using {chosen}" + (" (no CUDA device found)" if chosen == "cpu" else ""))
    return chosen


def current_arch() -> str | None:
    """The arch ``init`` started, or None before the first call."""
    return _state["arch"]


def require_init() -> None:
    """Raise a clear error when a container is built before ``tifusion.init``."""
    if _state["arch"] is None:
        raise RuntimeError("tifusion.init(arch=...) must be called before building fields or models")
