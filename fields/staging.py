"""Host arrays handed to a kernel's ``ti.types.ndarray`` arguments without a round trip.

On CUDA, Taichi treats a numpy argument as host memory: each launch allocates a device buffer,
copies the array in, waits for the stream, runs the kernel, waits again, copies the array back
and frees the buffer — two full pipeline drains and a device-to-host copy per call, for data the
kernel only reads (a 640×480 frame's depth, colour and mask cost ~1.5 ms a frame that way on an
H100). An argument whose pointer is device memory is passed straight through instead.

``HostToDevice`` keeps, per argument, a device buffer and a page-locked host buffer of a fixed
shape and dtype, allocated once through the CUDA driver in the context Taichi uses (the
device's primary context, default stream). ``put(array)`` copies the array into the page-locked
buffer (after the previous copy out of it has finished: an event), queues an asynchronous copy
to the device buffer on the default stream — ordered before every later kernel, after every
earlier one — and returns a numpy array *header* over the device buffer, to be passed to the
kernel and nothing else (its memory is not host memory: reading it on the host would fault).

On any other arch, or where the driver cannot be reached, ``put`` returns the host array itself
(C-contiguous, the dtype asked for): the CPU backend reads host memory directly, and the CUDA
fallback is Taichi's own copying path. ``TIFUSION_STAGED_UPLOAD=0`` turns the staging off.

The buffers live until ``release()`` (or the process's end): a few megabytes per 640×480 frame
container. The kernel must only *read* such an argument: writes would land in the device buffer and never
come back (with the numpy fallback they would, so results would differ by arch).
"""

from __future__ import annotations

import ctypes
import logging
import os

import numpy as np
import taichi as ti

log = logging.getLogger(__name__)

_CU_EVENT_DISABLE_TIMING = 0x2
_driver = None          # the loaded libcuda, False where it cannot be used
_driver_arch = None     # the Taichi arch it was decided for (a re-init on another arch decides again)


class _DeviceArray:
    """An ``__array_interface__`` over a device address (numpy builds a header, touches nothing)."""

    def __init__(self, address: int, shape: tuple, dtype: np.dtype):
        self.__array_interface__ = {"version": 3, "data": (int(address), False), "shape": tuple(shape),
                                    "typestr": np.dtype(dtype).str, "strides": None}


def _cuda_driver():
    """libcuda with the entry points used here, or False (not CUDA, not found, turned off)."""
    global _driver, _driver_arch
    from taichi.lang import impl

    cfg = impl.current_cfg()
    if _driver is not None and _driver_arch == cfg.arch:
        return _driver
    _driver, _driver_arch = False, cfg.arch
    try:
        if cfg.arch != ti.cuda:
            return _driver
        lib = ctypes.CDLL("libcuda.so.1")
        vp, sz = ctypes.c_void_p, ctypes.c_size_t
        for name, args in (("cuInit", [ctypes.c_uint]),
                           ("cuDeviceGet", [ctypes.POINTER(ctypes.c_int), ctypes.c_int]),
                           ("cuDevicePrimaryCtxRetain", [ctypes.POINTER(vp), ctypes.c_int]),
                           ("cuCtxSetCurrent", [vp]),
                           ("cuMemAlloc_v2", [ctypes.POINTER(ctypes.c_uint64), sz]),
                           ("cuMemFree_v2", [ctypes.c_uint64]),
                           ("cuMemHostAlloc", [ctypes.POINTER(vp), sz, ctypes.c_uint]),
                           ("cuMemFreeHost", [vp]),
                           ("cuMemcpyHtoDAsync_v2", [ctypes.c_uint64, vp, sz, vp]),
                           ("cuEventCreate", [ctypes.POINTER(vp), ctypes.c_uint]),
                           ("cuEventRecord", [vp, vp]),
                           ("cuEventSynchronize", [vp]),
                           ("cuEventDestroy_v2", [vp]),
                           ("cuCtxSetLimit", [ctypes.c_int, sz]),
                           ("cuCtxGetLimit", [ctypes.POINTER(sz), ctypes.c_int])):
            fn = getattr(lib, name)
            fn.argtypes, fn.restype = args, ctypes.c_int
        dev, ctx = ctypes.c_int(0), vp()
        # Taichi runs on device 0's primary context (retained here too: the same context)
        for rc in (lib.cuInit(0), lib.cuDeviceGet(ctypes.byref(dev), 0),
                   lib.cuDevicePrimaryCtxRetain(ctypes.byref(ctx), dev)):
            if rc != 0:
                raise OSError(f"CUDA driver call failed ({rc})")
        lib._tifusion_ctx = ctx
        _driver = lib
    except Exception as e:  # no driver, another arch, an old driver: Taichi's own copying path
        log.info("staged uploads off (%s): kernels take host arrays through Taichi's copies", e)
        _driver = False
    return _driver


_CU_LIMIT_STACK_SIZE = 0


def cuda_stack_limit(set_to: int | None = None) -> int | None:
    """The CUDA context's per-thread stack limit in bytes, after setting it to ``set_to`` when
    given; None where the driver is not in use (another arch, no driver).

    The driver reserves the limit for every thread the card can hold at once (132 SMs × 2048 on
    an H100 or H200: 1 KiB, its default, is ~280 MB of device memory) and raises it by itself
    when a kernel needs more (tifusion's largest need 192 B since its 6×6 solves are unrolled, 624 B
    before; measured on an H200), so a small
    limit at start only gives back what no kernel uses."""
    lib = _cuda_driver()
    if not lib:
        return None
    _check(lib.cuCtxSetCurrent(lib._tifusion_ctx), "cuCtxSetCurrent")
    if set_to is not None:
        _check(lib.cuCtxSetLimit(_CU_LIMIT_STACK_SIZE, int(set_to)), "setting the stack limit")
    v = ctypes.c_size_t()
    _check(lib.cuCtxGetLimit(ctypes.byref(v), _CU_LIMIT_STACK_SIZE), "reading the stack limit")
    return int(v.value)


def _check(rc: int, what: str):
    if rc != 0:
        raise RuntimeError(f"HostToDevice: {what} failed (CUDA error {rc})")


class HostToDevice:
    """One kernel argument's staging: a fixed ``shape`` and ``dtype`` (see the module docstring).

    ``name`` appears in errors. ``put(a)`` returns what to pass to the kernel; ``a`` must have
    the shape (any dtype numpy can cast safely-ish with ``astype``: it is converted)."""

    def __init__(self, name: str, shape: tuple, dtype):
        self.name = str(name)
        self.shape = tuple(int(s) for s in shape)
        self.dtype = np.dtype(dtype)
        self.nbytes = int(np.prod(self.shape)) * self.dtype.itemsize
        self._lib = _cuda_driver() if os.environ.get("TIFUSION_STAGED_UPLOAD", "1") != "0" else False
        self._dev = self._host = self._event = None
        if self._lib and self.nbytes > 0:
            lib = self._lib
            _check(lib.cuCtxSetCurrent(lib._tifusion_ctx), "cuCtxSetCurrent")
            d, h, ev = ctypes.c_uint64(), ctypes.c_void_p(), ctypes.c_void_p()
            _check(lib.cuMemAlloc_v2(ctypes.byref(d), self.nbytes), f"device buffer for {self.name}")
            self._dev = d.value
            _check(lib.cuMemHostAlloc(ctypes.byref(h), self.nbytes, 0), f"page-locked buffer for {self.name}")
            self._host = h
            _check(lib.cuEventCreate(ctypes.byref(ev), _CU_EVENT_DISABLE_TIMING), "cuEventCreate")
            self._event = ev
            self._host_view = np.ctypeslib.as_array(
                (ctypes.c_uint8 * self.nbytes).from_address(h.value)).view(self.dtype).reshape(self.shape)
            self._device_view = np.asarray(_DeviceArray(self._dev, self.shape, self.dtype))

    @property
    def staged(self) -> bool:
        """True when ``put`` returns a device buffer (CUDA), False for the host array itself."""
        return self._dev is not None

    def put(self, a) -> np.ndarray:
        a = np.asarray(a)
        if a.shape != self.shape:
            raise ValueError(f"{self.name}: shape {a.shape}, expected {self.shape}")
        if self._dev is None:
            return np.ascontiguousarray(a, dtype=self.dtype)
        lib = self._lib
        _check(lib.cuCtxSetCurrent(lib._tifusion_ctx), "cuCtxSetCurrent")
        _check(lib.cuEventSynchronize(self._event), "waiting for the previous copy")   # the host buffer is free
        np.copyto(self._host_view, a, casting="unsafe")
        _check(lib.cuMemcpyHtoDAsync_v2(self._dev, self._host, self.nbytes, None), f"copying {self.name}")
        _check(lib.cuEventRecord(self._event, None), "cuEventRecord")
        return self._device_view

    def release(self) -> None:
        """Free the buffers (after the device is done with them). Idempotent."""
        if self._dev is None:
            return
        lib = self._lib
        ti.sync()
        lib.cuCtxSetCurrent(lib._tifusion_ctx)
        lib.cuEventDestroy_v2(self._event)
        lib.cuMemFreeHost(self._host)
        lib.cuMemFree_v2(self._dev)
        self._dev = self._host = self._event = None
        self._host_view = self._device_view = None
