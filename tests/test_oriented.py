"""``tifusion.fields.oriented.data_oriented``: the same behaviour as ``ti.data_oriented``, with
reads of non-kernel attributes sent past Taichi's Python ``__getattribute__``."""

import numpy as np
import pytest
import taichi as ti

from tifusion.fields.oriented import data_oriented, fast_kernel, kernel_names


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


# ------------------------------------------------------------------------------ fast launches

@data_oriented
class _Scalars:
    def __init__(self, n):
        self.x = ti.field(ti.f64, shape=n)
        self.y = ti.field(ti.f64, shape=n)

    @ti.kernel
    def mix(self, a: ti.f32, b: ti.f64, c: ti.i32, d: ti.u32, e: ti.i64):
        for i in self.x:
            self.x[i] = a + b * i + c - d + e

    @ti.kernel
    def scaled(self, f: ti.template(), s: ti.f64, twice: ti.template()):
        for i in f:
            v = s * f[i]
            if ti.static(twice):
                v *= 2.0
            self.y[i] = v

    @ti.kernel
    def offsets(self, o: ti.template(), s: ti.f64):
        for i in self.x:
            self.x[i] = s + o[0] + o[1]

    @ti.kernel
    def total(self) -> ti.f64:
        t = 0.0
        for i in self.x:
            t += self.x[i]
        return t

    @ti.kernel
    def add_array(self, a: ti.types.ndarray(dtype=ti.f64, ndim=1)):
        for i in self.x:
            self.x[i] += a[i]


def _count_fast():
    from tifusion.fields.oriented import LAUNCH_OBSERVERS

    seen = []
    LAUNCH_OBSERVERS.append(seen.append)
    return seen, lambda: LAUNCH_OBSERVERS.remove(seen.append)


def test_fast_launch_matches_taichi_for_scalar_arguments():
    """Repeated calls (fast after the first) give Taichi's results for every scalar kind,
    negative and large values included, with the arguments changing between calls."""
    from tifusion.fields.oriented import FAST_LAUNCH, FastKernel

    s = _Scalars(5)
    assert isinstance(s.mix, FastKernel) and s.mix is s.mix
    seen, stop = _count_fast()
    try:
        for a, b, c, d, e in [(0.5, 0.25, -3, 7, 2**40), (1.5, -2.0, 4, 0, -5), (-1e3, 1e-3, 0, 2**31, 1)]:
            s.mix(a, b, c, d, e)
            want = np.float32(a) + b * np.arange(5) + c - d + e
            np.testing.assert_allclose(s.x.to_numpy(), want, rtol=1e-12)
    finally:
        stop()
    assert len(seen) == (2 if FAST_LAUNCH else 0)      # the first call compiles through Taichi


def test_fast_launch_template_arguments():
    """A new template value (a field, a flag) compiles a new instance; earlier ones are reused;
    tuples are keyed by value; a kernel Taichi forgot (compiled instances cleared) is compiled
    again."""
    s = _Scalars(4)
    f = ti.field(ti.f64, shape=4)
    g = ti.field(ti.f64, shape=4)
    f.from_numpy(np.arange(4.0))
    g.from_numpy(np.arange(4.0) + 10)
    cases = [(f, 1.0, False), (g, 2.0, False), (f, 3.0, True), (f, 0.5, False), (g, 1.0, True)]
    for field, sc, twice in cases * 2:
        s.scaled(field, sc, twice)
        np.testing.assert_allclose(s.y.to_numpy(), sc * field.to_numpy() * (2 if twice else 1))
    assert len(s.scaled.primal.compiled_kernels) == 4
    for o in [(1, 2), (1, 2), (3, 4)]:
        s.offsets(tuple(o), 0.5)
        np.testing.assert_allclose(s.x.to_numpy(), 0.5 + sum(o))
    s.scaled.primal.compiled_kernels.clear()
    s.scaled(g, 3.0, False)
    np.testing.assert_allclose(s.y.to_numpy(), 3.0 * g.to_numpy())


def test_fast_launch_falls_back_and_checks_types():
    """Keyword calls, array arguments and return values take Taichi's path and work; a float
    for an integer argument is refused as Taichi refuses it, on the first call and after."""
    from taichi.lang.exception import TaichiRuntimeTypeError

    s = _Scalars(3)
    s.mix(1.0, 0.0, 0, 0, 0)
    s.mix(a=1.0, b=1.0, c=0, d=0, e=0)
    np.testing.assert_allclose(s.x.to_numpy(), np.float32(1.0) + np.arange(3))
    assert s.total() == pytest.approx(3 + 3.0)
    s.add_array(np.ones(3))
    s.add_array(np.ones(3))
    assert s.total() == pytest.approx(12.0)
    for _ in range(2):
        with pytest.raises(TaichiRuntimeTypeError):
            s.mix(1.0, 0.0, 1.5, 0, 0)
    s.mix(np.float32(2.0), np.float64(0.0), np.int32(1), np.uint32(1), np.int64(0))
    np.testing.assert_allclose(s.x.to_numpy(), 2.0)


def test_instance_attribute_shadows_a_kernel():
    """An instance attribute set under a kernel's name is read instead of the kernel (as in
    Python and under ``ti.data_oriented``); deleting it brings the kernel back."""
    s = _Scalars(2)
    s.mix(1.0, 0.0, 0, 0, 0)
    calls = []
    s.mix = lambda *a: calls.append(a)
    s.mix(9.0, 0.0, 0, 0, 0)
    assert calls == [(9.0, 0.0, 0, 0, 0)]
    np.testing.assert_allclose(s.x.to_numpy(), 1.0)
    del s.mix
    s.mix(2.0, 0.0, 0, 0, 0)
    np.testing.assert_allclose(s.x.to_numpy(), 2.0)


@fast_kernel
@ti.kernel
def _module_kernel(dst: ti.template(), src: ti.template(), n: ti.i32, s: ti.f32):
    for i in range(n):
        dst[i] = s * src[i]


def test_module_level_fast_kernel():
    """``fast_kernel`` on a module-level kernel: fields as template arguments, scalars varying;
    fast launches after the first call of each field pair."""
    from tifusion.fields.oriented import FAST_LAUNCH

    a, b, c = (ti.field(ti.f32, shape=6) for _ in range(3))
    a.from_numpy(np.arange(6, dtype=np.float32))
    seen, stop = _count_fast()
    try:
        for n, sc in [(6, 2.0), (3, 0.5), (6, -1.0)]:
            _module_kernel(b, a, n, sc)
            want = np.where(np.arange(6) < n, sc * np.arange(6), b.to_numpy())
            np.testing.assert_allclose(b.to_numpy(), want)
        _module_kernel(c, b, 6, 1.0)
        np.testing.assert_allclose(c.to_numpy(), b.to_numpy())
    finally:
        stop()
    assert len(seen) == (2 if FAST_LAUNCH else 0)
    with pytest.raises(TypeError):
        fast_kernel(lambda: None)
