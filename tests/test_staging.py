"""fields.staging: host arrays handed to kernels. On ti.cpu (the default test arch) ``put``
returns the host array; under ``--arch cuda`` it returns a device buffer, and the tests check
that each kernel sees exactly the array put before it (the copies are asynchronous, queued on
the stream the kernels run on, the host buffer reused once the previous copy is done)."""

import numpy as np
import pytest
import taichi as ti

from tifusion.fields.staging import HostToDevice

ROUNDS, N = 24, 4099      # a length that is no multiple of a warp or a block


@pytest.fixture(scope="module")
def sink():
    out = ti.field(ti.f32, shape=(ROUNDS, N))

    @ti.kernel
    def copy_row(src: ti.types.ndarray(dtype=ti.f32, ndim=1), r: ti.i32):
        for i in range(N):
            out[r, i] = src[i] * 2.0 + 1.0

    @ti.kernel
    def copy_grid(src: ti.types.ndarray(dtype=ti.u8, ndim=3), dst: ti.types.ndarray(dtype=ti.i32, ndim=1)):
        for i, j, c in ti.ndrange(src.shape[0], src.shape[1], src.shape[2]):
            dst[(i * src.shape[1] + j) * src.shape[2] + c] = ti.cast(src[i, j, c], ti.i32)

    return out, copy_row, copy_grid


def test_each_launch_sees_its_own_array(sink, rng_seed):
    """Many puts, each followed by a kernel, the host array changed in place between them: every
    kernel read the values of its own put (float64 input converted to the stage's float32)."""
    out, copy_row, _ = sink
    rng = np.random.default_rng(rng_seed)
    stage = HostToDevice("test rows", (N,), np.float32)
    src = np.empty(N, np.float64)
    want = np.empty((ROUNDS, N), np.float64)
    for r in range(ROUNDS):
        src[:] = rng.normal(size=N)               # the caller's buffer, rewritten every round
        want[r] = src.astype(np.float32).astype(np.float64) * 2.0 + 1.0
        copy_row(stage.put(src), r)
    got = out.to_numpy().astype(np.float64)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
    stage.release()
    stage.release()                               # idempotent


def test_layout_of_a_multidimensional_array(sink, rng_seed):
    """(H, W, 3) uint8 as a kernel indexes it: element (i, j, c) at the row-major offset."""
    _, _, copy_grid = sink
    rng = np.random.default_rng(rng_seed + 1)
    img = rng.integers(0, 256, size=(7, 13, 3), dtype=np.uint8)
    stage = HostToDevice("test image", img.shape, np.uint8)
    dst = np.zeros(img.size, np.int32)
    copy_grid(stage.put(img), dst)
    np.testing.assert_array_equal(dst, img.reshape(-1).astype(np.int32))


def test_wrong_shape_is_refused():
    stage = HostToDevice("Frame.upload depth", (4, 5), np.float32)
    with pytest.raises(ValueError, match="Frame.upload depth.*expected \\(4, 5\\)"):
        stage.put(np.zeros((5, 4), np.float32))


def test_staged_only_on_cuda():
    from taichi.lang import impl

    stage = HostToDevice("probe", (3,), np.float32)
    a = np.arange(3, dtype=np.float64)
    got = stage.put(a)
    if impl.current_cfg().arch != ti.cuda:
        assert not stage.staged
        assert got.dtype == np.float32 and got.flags.c_contiguous
        np.testing.assert_array_equal(got, a)
    else:                                         # the driver path, not Taichi's copies
        assert stage.staged and got.shape == (3,) and got.dtype == np.float32


def test_cuda_stack_limit():
    """tifusion.init sets the CUDA stack limit low (the driver raises it for a kernel that needs
    more); off CUDA there is no limit to read."""
    from taichi.lang import impl

    from tifusion.fields.staging import cuda_stack_limit
    from tifusion.runtime import CUDA_STACK_BYTES

    if impl.current_cfg().arch != ti.cuda:
        assert cuda_stack_limit() is None and cuda_stack_limit(512) is None
        return
    before = cuda_stack_limit()
    assert CUDA_STACK_BYTES <= before < 1024           # 256 at init, grown only by kernels' needs
    assert cuda_stack_limit(before + 64) == before + 64
    cuda_stack_limit(before)
