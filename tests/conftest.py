"""Shared test set-up: one Taichi runtime per test module (kernels compile once per module).

``--arch cpu|cuda|auto`` picks the backend (default cpu). Containers are built inside
fixtures, never at import, so each module's ``ti.reset()`` leaves nothing dangling.
"""

from __future__ import annotations

import contextlib
import os
import pathlib

import pytest
import taichi as ti

import tifusion

# Under pytest-xdist (``-n 2``) each worker's Taichi CPU loops take one thread (Taichi reads
# TI_CPU_MAX_NUM_THREADS; subprocesses the tests start inherit it): two workers on two cores
# then share the machine instead of four spinning threads contending for it.
if os.environ.get("PYTEST_XDIST_WORKER") and "TI_CPU_MAX_NUM_THREADS" not in os.environ:
    os.environ["TI_CPU_MAX_NUM_THREADS"] = "1"

# Named tolerances: every comparison in the tests states one of these.
TOL_F32 = 5e-5      # float32 kernels against float64 references, metres / unitless
TOL_F64 = 1e-9      # float64 against float64
TOL_LBS = 1e-5      # posed vertices against the float64 numpy LBS, metres (the bound)

SHARED = pathlib.Path(__file__).resolve().parents[1].parent / "shared"

# Sparse grids reserved at the start of every module's runtime (default layouts): enough for
# the modules that build an engine per test (each takes one voxel grid and one or more point grids).
SPARSE_POOL_HASH = 24
SPARSE_POOL_VOXEL = 12


@contextlib.contextmanager
def launched_kernels():
    """The names of the Taichi kernels launched inside the ``with`` block, in order (a list that
    fills as they run): what a test of a launch count reads."""
    from taichi.lang import kernel_impl

    from tifusion.fields.oriented import LAUNCH_OBSERVERS

    call = kernel_impl.Kernel.__call__
    names = []

    def counted(kself, *a, **k):
        names.append(kself.func.__name__)
        return call(kself, *a, **k)

    def observed(kernel):                 # a fast launch (tifusion.fields.oriented)
        names.append(kernel.func.__name__)

    kernel_impl.Kernel.__call__ = counted
    LAUNCH_OBSERVERS.append(observed)
    try:
        yield names
    finally:
        kernel_impl.Kernel.__call__ = call
        LAUNCH_OBSERVERS.remove(observed)


def pytest_addoption(parser):
    parser.addoption("--arch", action="store", default="cpu", choices=["cpu", "cuda", "auto"],
                     help="Taichi backend for the tests (default: cpu)")


@pytest.fixture(scope="module", autouse=True)
def taichi_runtime(request):
    """Start Taichi for the module's tests, reset it afterwards."""
    arch = request.config.getoption("--arch")
    # The module's many reserved sparse grids (below) need more of Taichi's CUDA memory pool
    # than one reconstruction (tifusion.runtime.CUDA_POOL_GB): Taichi's own default of 1 GB.
    tifusion.init(arch=arch, debug=False, **({"device_memory_GB": 1.0} if arch != "cpu" else {}))
    # A module builds many containers in one runtime: their sparse grids are created first,
    # while SNode ids are low (tifusion.fields.sparse; past id 1024 the runtime is corrupted).
    from tifusion.fields.graph import DeformationGraph
    from tifusion.fields.hashgrid import PointHashGrid

    PointHashGrid.reserve(SPARSE_POOL_HASH)
    DeformationGraph.reserve(SPARSE_POOL_VOXEL)
    yield arch
    ti.reset()


@pytest.fixture(scope="session")
def rng_seed():
    return 20261213


def assert_one_line_error(status, err, needles, context=None):
    """A CLI failure as users must see it: exit status 2 and one ``tifusion: error:`` line on
    stderr holding every needle (the input it names)."""
    assert status == 2, (context, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tifusion: error:"), err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])

