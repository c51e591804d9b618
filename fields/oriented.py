"""``data_oriented``: Taichi's ``ti.data_oriented`` with fast attribute reads.

Taichi 1.7's ``ti.data_oriented`` gives a class a Python ``__getattribute__`` that runs for every
attribute read of every instance — ``self.count``, ``self.options``, and the ``__class__`` and
``_data_oriented`` look-ups that Taichi's own launch code makes for each template argument of a
kernel (``isinstance`` falls back to ``__class__``): about 1 µs a read on this project's 2-core
CPU (0.56 µs for a plain attribute), some 1800 reads in a frame of the full system on the CPU's
path. Only reads of the class's kernels need it (they come back bound to the instance).
``data_oriented`` keeps Taichi's for those and sends every other read straight to
``object.__getattribute__`` (0.22 µs), with the same result: for a name that is not a kernel,
Taichi's returns ``object.__getattribute__``'s value too (properties included).

The kernel names of a type are collected once, over its whole MRO (kernels, properties whose
getter is a kernel, static and class methods wrapping one), the first time an instance of that
type is read from. A kernel attached to an instance after construction is not a class kernel
and needs no binding; it reads as before.

Fast launches. A read of a plain kernel method returns a ``FastKernel`` kept on the instance
(one per kernel name) instead of Taichi's fresh bound method. Its first call with a given set of
template arguments goes through Taichi's own launch (which compiles); after that, when the
kernel returns nothing, prints nothing, is not differentiated, and its other arguments are all
scalars (``ti.i32``, ``ti.f32``, ``ti.f64`` ...), a call only builds a launch context, sets the
scalars and launches the compiled kernel: Taichi's Python work for a call — its argument
processing, the template key's extraction (a weak reference made and hashed for ``self``), the
compilation look-up — is skipped. That work is most of a launch's host time on a GPU (on an H100
host: a one-task method launch 38.6 µs through Taichi, 11.9 µs fast; 2 ms of host work a frame of
the full system, whose ~45 launches a frame remain). Module-level kernels get the same with
``@fast_kernel`` above ``@ti.kernel`` (their template arguments are usually fields). Any other
call (keywords, a missing argument, an array, matrix or unhashable template argument, a kernel
with a return value) takes Taichi's path, as before; the argument type checks are Taichi's
(a float for an integer argument raises ``TaichiRuntimeTypeError``). A cached launch is dropped
when Taichi forgets the kernel's compiled form (``ti.reset``, a new ``ti.init``).
``TIFUSION_FAST_LAUNCH=0`` (read at import) turns it off, for a benchmark's baseline.
"""

import os

import numpy as np
import taichi as ti
from taichi.lang import impl
from taichi.lang.exception import TaichiRuntimeTypeError
from taichi.lang.kernel_impl import AutodiffMode
from taichi.types import primitive_types, template
from taichi.types.utils import is_signed

__all__ = ["data_oriented", "fast_kernel", "FastKernel", "FAST_LAUNCH", "LAUNCH_OBSERVERS"]

FAST_LAUNCH = os.environ.get("TIFUSION_FAST_LAUNCH", "1") != "0"
# Callables ``f(kernel)`` (a taichi.lang.kernel_impl.Kernel) told of every fast launch, for
# launch counters: a fast launch does not pass through ``Kernel.__call__``.
LAUNCH_OBSERVERS: list = []

_object_getattribute = object.__getattribute__
_KERNEL_NAMES: dict = {}


def _is_kernel(v) -> bool:
    if isinstance(v, property):
        v = v.fget
    elif isinstance(v, (staticmethod, classmethod)):
        v = v.__func__
    return hasattr(v, "_is_wrapped_kernel")


def kernel_names(t: type) -> frozenset:
    """The attribute names of type ``t`` (its MRO) that hold a Taichi kernel."""
    names = _KERNEL_NAMES.get(t)
    if names is None:
        names = frozenset(k for c in t.__mro__ for k, v in vars(c).items() if _is_kernel(v))
        _KERNEL_NAMES[t] = names
    return names


_FAST_NAMES: dict = {}


def fast_kernel_names(t: type) -> frozenset:
    """The names among ``kernel_names(t)`` that are plain kernel methods (not properties, static
    or class methods): those read as a ``FastKernel``."""
    names = _FAST_NAMES.get(t)
    if names is None:
        found = set()
        for k in kernel_names(t):
            for c in t.__mro__:
                if k in vars(c):
                    v = vars(c)[k]
                    if not isinstance(v, (property, staticmethod, classmethod)) and _is_kernel(v):
                        found.add(k)
                    break
        names = _FAST_NAMES[t] = frozenset(found)
    return names


_FLOAT, _INT, _UINT = 0, 1, 2
# compiled instances kept per kernel and instance; past it, calls with new template arguments
# take Taichi's path (a template argument made afresh for every call would otherwise grow it)
MAX_LAUNCHES = 64
_PRIMITIVE_TEMPLATE = (bool, int, float, str, type(None), np.integer, np.floating)


class _Launch:
    """One compiled instance of a kernel: Taichi's key for it, its C++ kernel and compiled data,
    and the template argument objects it was compiled for (kept so their ids stay theirs)."""

    __slots__ = ("key", "t_kernel", "compiled", "prog", "refs")

    def __init__(self, key, t_kernel, compiled, prog, refs):
        self.key, self.t_kernel, self.compiled, self.prog, self.refs = key, t_kernel, compiled, prog, refs


class FastKernel:
    """A kernel method bound to its instance, launched past Taichi's Python call path once it
    has been compiled for the call's template arguments (module docstring). Calls like the
    method it wraps; ``taichi_bound`` is Taichi's bound method."""

    __slots__ = ("owner", "primal", "taichi_bound", "_launches", "_nargs", "_templates", "_scalars",
                 "_eligible")

    def __init__(self, owner, primal, taichi_bound):
        self.owner = owner                    # None for a kernel that is not a method
        self.primal = primal                  # taichi.lang.kernel_impl.Kernel
        self.taichi_bound = taichi_bound
        self._launches = {}
        first = 0 if owner is None else 1
        self._nargs = len(primal.arguments) - first
        templates, scalars, eligible = [], [], FAST_LAUNCH
        for i, arg in enumerate(primal.arguments[first:]):
            ann = arg.annotation
            if isinstance(ann, template):
                templates.append(i)
            elif id(ann) in primitive_types.real_type_ids:
                scalars.append((i, len(scalars), _FLOAT, ann))
            elif id(ann) in primitive_types.integer_type_ids:
                scalars.append((i, len(scalars), _INT if is_signed(ann) else _UINT, ann))
            else:
                eligible = False
        self._templates = tuple(templates)
        self._scalars = tuple(scalars)
        self._eligible = (eligible and primal.return_type is None
                          and primal.autodiff_mode == AutodiffMode.NONE)

    def __call__(self, *args, **kwargs):
        if kwargs or not self._eligible or len(args) != self._nargs:
            return self.taichi_bound(*args, **kwargs)
        if self._templates:
            key = []
            for i in self._templates:
                a = args[i]
                key.append((type(a), a) if isinstance(a, _PRIMITIVE_TEMPLATE + (tuple,)) else id(a))
            key = tuple(key)
        else:
            key = None
        try:
            launch = self._launches.get(key)
        except TypeError:                    # a tuple holding something unhashable
            return self.taichi_bound(*args)
        if launch is None or self.primal.compiled_kernels.get(launch.key) is not launch.t_kernel:
            return self._first_call(key, args)
        return self._launch(launch, args)

    def _launch(self, launch, args):
        if LAUNCH_OBSERVERS:
            for f in LAUNCH_OBSERVERS:
                f(self.primal)
        ctx = launch.t_kernel.make_launch_context()
        for i, slot, kind, ann in self._scalars:
            v = args[i]
            if kind == _FLOAT:
                if not isinstance(v, (float, int, np.floating, np.integer)):
                    raise TaichiRuntimeTypeError.get((slot,), ann.to_string(), type(v))
                ctx.set_arg_float((slot,), float(v))
            else:
                if not isinstance(v, (int, np.integer)):
                    raise TaichiRuntimeTypeError.get((slot,), ann.to_string(), type(v))
                if kind == _INT:
                    ctx.set_arg_int((slot,), int(v))
                else:
                    ctx.set_arg_uint((slot,), int(v))
        launch.prog.launch_kernel(launch.compiled, ctx)

    def _first_call(self, key, args):
        """Taichi's launch (compiling if needed), then the compiled instance kept for the next
        calls with the same template arguments, where the kernel allows it."""
        out = self.taichi_bound(*args)
        primal = self.primal
        if primal.has_print:
            self._eligible = False
            return out
        try:
            tkey = primal.ensure_compiled(*((self.owner,) if self.owner is not None else ()), *args)
        except Exception:       # an argument Taichi's mapper cannot key: leave the slow path on
            self._eligible = False
            return out
        t_kernel = primal.compiled_kernels[tkey]
        prog = impl.get_runtime().prog
        compiled = prog.compile_kernel(prog.config(), prog.get_device_caps(), t_kernel)
        refs = tuple(args[i] for i in self._templates)
        if len(self._launches) < MAX_LAUNCHES or key in self._launches:
            self._launches[key] = _Launch(tkey, t_kernel, compiled, prog, refs)
        return out


def fast_kernel(kernel):
    """A module-level ``@ti.kernel`` function launched as a ``FastKernel`` (the decorator goes
    above ``@ti.kernel``)."""
    if not hasattr(kernel, "_primal"):
        raise TypeError(f"fast_kernel: {kernel!r} is not a Taichi kernel")
    return FastKernel(None, kernel._primal, kernel)


def data_oriented(cls: type) -> type:
    """``ti.data_oriented(cls)``, then reads of names that are not kernels bypass Taichi's
    Python ``__getattribute__``, and plain kernel methods read as ``FastKernel``s kept on the
    instance (module docstring). Use it as the class decorator."""
    cls = ti.data_oriented(cls)
    taichi_getattribute = cls.__getattribute__

    def __getattribute__(self, item):
        if item in kernel_names(type(self)):
            if item in fast_kernel_names(type(self)):
                # kept in the instance's __dict__ under the kernel's name, so an instance
                # attribute of that name set by hand shadows the kernel as it does in Python
                d = _object_getattribute(self, "__dict__")
                k = d.get(item)
                if k is None:
                    bound = taichi_getattribute(self, item)
                    if not isinstance(bound, FastKernel):  # (a base class's read made it already)
                        bound = FastKernel(self, bound._primal, bound)
                    k = d[item] = bound
                return k
            return taichi_getattribute(self, item)
        return _object_getattribute(self, item)

    __getattribute__.__qualname__ = f"{cls.__qualname__}.__getattribute__"
    cls.__getattribute__ = __getattribute__
    return cls
