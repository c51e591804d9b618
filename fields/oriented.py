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
"""

import taichi as ti

__all__ = ["data_oriented"]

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


def data_oriented(cls: type) -> type:
    """``ti.data_oriented(cls)``, then reads of names that are not kernels bypass Taichi's
    Python ``__getattribute__`` (module docstring). Use it as the class decorator."""
    cls = ti.data_oriented(cls)
    taichi_getattribute = cls.__getattribute__

    def __getattribute__(self, item):
        if item in kernel_names(type(self)):
            return taichi_getattribute(self, item)
        return _object_getattribute(self, item)

    __getattribute__.__qualname__ = f"{cls.__qualname__}.__getattribute__"
    cls.__getattribute__ = __getattribute__
    return cls
