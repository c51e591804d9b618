"""Owns the one call to ``ti.init``: library modules never initialise Taichi at import."""

from __future__ import annotations

import logging
import os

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
CUDA_STACK_BYTES = 128

#: Taichi's CUDA memory pool (``ti.init(device_memory_GB=...)``), GB, unless the caller or
#: ``TIFUSION_CUDA_POOL_GB`` gives another (see ``init``). What a ``Reconstructor`` takes from it is
#: fixed by its sparse trees (Taichi's node and element lists, each pointer level's first chunk of
#: 16 384 blocks), not by the scene: with the body solvers' shared point grid more than 0.08 GB
#: (0.06 and 0.08 ran out in the first frame, H200), and the code before it, with two trees
#: more, ran in 0.14 GB but not in 0.12 (H100), both 2026-12-25.
CUDA_POOL_GB = 0.14


#: Thread blocks per SM that Taichi's grid-stride loops are launched with on CUDA (its
#: ``saturating_grid_dim`` = SMs × this): 16 blocks of 128 threads fill an SM's 2048 threads.
#: Taichi's own default (SMs × 64) is 4× that, and it keeps a 20-byte random state for each of
#: ``saturating_grid_dim × max_block_dim`` threads: 173 MB on an H100, 22 MB at 16 with
#: ``CUDA_MAX_BLOCK_DIM``.
CUDA_BLOCKS_PER_SM = 16

#: Largest thread block on CUDA (``ti.init(max_block_dim=...)``): the package's block-wide
#: kernels take at most 512 threads, and Taichi keeps a random state for each of
#: ``saturating_grid_dim × max_block_dim`` threads (the card's 1024 doubles them).
CUDA_MAX_BLOCK_DIM = 512


def _cuda_sm_count() -> int | None:
    """The first CUDA device's multiprocessor count from the driver, or None (no driver)."""
    import ctypes

    try:
        lib = ctypes.CDLL("libcuda.so.1")
    except OSError:
        return None
    n, dev = ctypes.c_int(), ctypes.c_int()
    if lib.cuInit(0) != 0 or lib.cuDeviceGet(ctypes.byref(dev), 0) != 0:
        return None
    if lib.cuDeviceGetAttribute(ctypes.byref(n), 16, dev) != 0:   # CU_DEVICE_ATTRIBUTE_MULTIPROCESSOR_COUNT
        return None
    return int(n.value) if n.value > 0 else None


def _cuda_grid(kwargs) -> dict:
    """``kwargs`` for ``ti.init`` on CUDA with ``saturating_grid_dim`` filled in (SMs ×
    ``CUDA_BLOCKS_PER_SM``) unless given; ``TIFUSION_SATURATING_GRID=0`` keeps Taichi's."""
    if os.environ.get("TIFUSION_SATURATING_GRID", "1") == "0":
        return kwargs
    out = dict(kwargs)
    out.setdefault("max_block_dim", CUDA_MAX_BLOCK_DIM)
    sms = _cuda_sm_count()
    if sms is not None:
        out.setdefault("saturating_grid_dim", sms * CUDA_BLOCKS_PER_SM)
    return out


def max_block_threads() -> int:
    """The largest thread block a kernel may ask for (``ti.loop_config(block_dim=...)``) on the
    running arch: Taichi's ``max_block_dim`` (1024 on the CPU)."""
    import taichi as ti

    return int(ti.lang.impl.current_cfg().max_block_dim or 1024)


def _cuda_pool_gb(kwargs) -> dict:
    """``kwargs`` for ``ti.init`` on CUDA with the memory pool's size filled in."""
    if "device_memory_GB" in kwargs or "device_memory_fraction" in kwargs:
        return kwargs
    env = os.environ.get("TIFUSION_CUDA_POOL_GB")
    gb = CUDA_POOL_GB
    if env:
        try:
            gb = float(env)
        except ValueError:
            raise ValueError(f"TIFUSION_CUDA_POOL_GB must be a number of GB, not {env!r}") from None
        if not gb > 0:
            raise ValueError(f"TIFUSION_CUDA_POOL_GB must be > 0, not {env!r}")
    return dict(kwargs, device_memory_GB=gb)


def init(arch: str = "auto", debug: bool = False, cuda_stack_bytes: int | None = CUDA_STACK_BYTES, **kwargs) -> str:
    """Initialise Taichi for tifusion and return the arch that was started ("cuda" or "cpu").

    ``arch="auto"`` picks CUDA when the Taichi build has it and a device answers, else CPU,
    and logs which. ``debug=True`` turns on bounds checks and turns off fast math, so an
    out-of-range index raises instead of reading garbage. Extra keyword arguments go to
    ``ti.init`` (for example ``device_memory_GB``). Calling it again re-initialises Taichi:
    every field built before is invalid afterwards.

    On CUDA the context's per-thread stack limit is set to ``cuda_stack_bytes`` (default 128;
    None leaves the driver's 1 KiB): the driver reserves it for every resident thread of the
    card and raises it by itself for a kernel that needs more, so the default gives back ~230 MB
    (H100) of device memory that no kernel uses (``tifusion.fields.staging.cuda_stack_limit``).

    On CUDA Taichi reserves its memory pool, from which the sparse grids' blocks come, at start:
    ``CUDA_POOL_GB`` (0.14 GB) unless ``device_memory_GB`` / ``device_memory_fraction`` is
    passed or ``TIFUSION_CUDA_POOL_GB`` is set (Taichi's own default is 1 GB). A scene whose
    sparse grids outgrow it stops on a device-side assert (``tifusion`` says so in one line); raise it then. Grid-stride
    loops are launched with ``CUDA_BLOCKS_PER_SM`` blocks per SM (``saturating_grid_dim``) and
    blocks are at most ``CUDA_MAX_BLOCK_DIM`` threads (``max_block_dim``) unless given, which
    also shrinks the random states Taichi keeps per launchable thread (173 → 22 MB on an H100);
    ``TIFUSION_SATURATING_GRID=0`` keeps Taichi's defaults for both.

    Taichi logs errors only (its compile warnings about the package's kernels are known and
    harmless): set ``TI_LOG_LEVEL=warn`` (or pass ``log_level``) to see them.
    """
    import taichi as ti  # imported here: `import tifusion` (and numpy-only CLI commands) stay Taichi-free

    if arch not in ("auto", "cuda", "cpu"):
        raise ValueError(f"tifusion.init: arch must be 'auto', 'cuda' or 'cpu', not {arch!r}")
    opts = dict(debug=debug, fast_math=not debug, default_fp=ti.f32, default_ip=ti.i32, offline_cache=True)
    if not os.environ.get("TI_LOG_LEVEL"):
        # Taichi's compile-time warnings (the first run of every kernel) are about the package's
        # own kernels, known and harmless (e.g. Taichi 1.7's "Field index ... not int32" on every
        # ti.activate), and would bury a user's progress bar: errors only, unless TI_LOG_LEVEL
        # (e.g. "warn") or a log_level argument asks for more.
        opts["log_level"] = ti.ERROR
    opts.update(kwargs)
    chosen = arch
    if arch in ("auto", "cuda"):
        if arch == "cuda" or _cuda_available():
            try:
                ti.init(arch=ti.cuda, **_cuda_grid(_cuda_pool_gb(opts)))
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
