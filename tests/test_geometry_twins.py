"""Every ti_* device function against its float64 numpy twin (solvers.geometry.TWINS)."""

from __future__ import annotations

import numpy as np
import pytest
import taichi as ti

from conftest import TOL_F32
from tifusion.solvers import geometry


def _make_runner(fn, in_dim, out_shape, m):
    inp = ti.Vector.field(in_dim, ti.f32, shape=m)
    if len(out_shape) == 2:
        out = ti.Matrix.field(out_shape[0], out_shape[1], ti.f32, shape=m)
    else:
        out = ti.Vector.field(out_shape[0], ti.f32, shape=m)

    @ti.kernel
    def run():
        for i in range(m):
            out[i] = fn(inp[i])

    return inp, out, run


@pytest.mark.parametrize("twin", geometry.TWINS, ids=[t[0] for t in geometry.TWINS])
def test_twin_pair(twin):
    name, ti_fn, np_fn, in_dims, out_shape, scale = twin
    m = 257
    rng = np.random.default_rng(abs(hash(name)) % 2**32)
    x = rng.normal(0, scale, (m, in_dims[0])).astype(np.float32)
    x[0] = 0.0  # the exact zero input is a case of its own (series branch)
    inp, out, run = _make_runner(ti_fn, in_dims[0], out_shape, m)
    inp.from_numpy(x)
    run()
    ref = np_fn(x.astype(np.float64))
    got = out.to_numpy()
    assert got.shape == ref.shape
    assert np.abs(got - ref).max() <= TOL_F32 * max(1.0, np.abs(ref).max())
    assert np.abs(ref).max() > 0.1  # not a vacuous comparison


def test_rodrigues_twin_is_a_rotation():
    rng = np.random.default_rng(1)
    R = geometry.np_rodrigues(rng.normal(0, 2, (50, 3)))
    assert np.abs(np.einsum("nab,nac->nbc", R, R) - np.eye(3)).max() <= 1e-12
    assert np.abs(np.linalg.det(R) - 1).max() <= 1e-12
