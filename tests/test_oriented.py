"""``tifusion.fields.oriented.data_oriented``: the same behaviour as ``ti.data_oriented``, with
reads of non-kernel attributes sent past Taichi's Python ``__getattribute__``."""

import numpy as np
import pytest
import taichi as ti

from tifusion.fields.oriented import data_oriented, kernel_names


def _make(decorator):
    @decorator
    class Base:
        def __init__(self, n):
            self.x = ti.field(ti.f32, shape=n)
            self.scale = 2.0

        @property
        def doubled(self):
            return 2 * self.scale

        @ti.func
        def bump(self, i):
            self.x[i] += self.scale

        @ti.kernel
        def add(self, v: ti.f32):
            for i in self.x:
                self.x[i] += v

        @ti.kernel
        def add_from(self, other: ti.template()):
            for i in self.x:
                self.x[i] += other.x[i]

    @decorator
    class Child(Base):
        @ti.kernel
        def bump_all(self):
            for i in self.x:
                self.bump(i)

    return Base, Child


@pytest.mark.parametrize("fast", [False, True], ids=["taichi", "fast"])
def test_same_behaviour_as_taichi_data_oriented(fast):
    """Kernels (own and inherited, a template argument of the same kind), ti.func methods,
    properties and plain attributes behave alike under both decorators; instances keep their own
    compiled kernels."""
    Base, Child = _make(data_oriented if fast else ti.data_oriented)
    a, b = Base(4), Child(4)
    a.add(1.5)
    b.add(0.5)
    b.bump_all()                      # inherited field, a ti.func of the base, the child's kernel
    b.add_from(a)                     # a data-oriented object as a template argument
    np.testing.assert_allclose(a.x.to_numpy(), 1.5)
    np.testing.assert_allclose(b.x.to_numpy(), 0.5 + 2.0 + 1.5)
    b.scale = 3.0
    assert b.doubled == 6.0 and a.doubled == 4.0
    with pytest.raises(AttributeError):
        a.missing
    assert isinstance(b, Base) and b.__class__ is Child
    if fast:
        assert kernel_names(Child) == {"add", "add_from", "bump_all"}
        assert kernel_names(Base) == {"add", "add_from"}
        assert Child.__getattribute__.__qualname__.endswith("Child.__getattribute__")


def test_project_classes_use_the_fast_reads():
    """The package's data-oriented classes read plain attributes past Taichi's hook."""
    from tifusion.fields.surfels import Surfels
    from tifusion.solvers.body_fit import BodyFitter
    from tifusion.solvers.pcg import PCGSolver
    from tifusion.solvers.warp_solver import WarpSolver

    for cls in (Surfels, BodyFitter, PCGSolver, WarpSolver):
        assert cls.__getattribute__.__qualname__ == f"{cls.__qualname__}.__getattribute__", cls
        assert getattr(cls, "_data_oriented", False)
