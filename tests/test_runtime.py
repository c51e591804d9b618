"""tifusion.runtime: the CUDA start options ``init`` fills in (pool, grid, block limit)."""

import pytest

from tifusion import runtime


def test_pool_default_env_and_explicit(monkeypatch):
    monkeypatch.delenv("TIFUSION_CUDA_POOL_GB", raising=False)
    assert runtime._cuda_pool_gb({}) == {"device_memory_GB": runtime.CUDA_POOL_GB}
    assert runtime._cuda_pool_gb({"device_memory_GB": 1.5}) == {"device_memory_GB": 1.5}
    assert runtime._cuda_pool_gb({"device_memory_fraction": 0.3}) == {"device_memory_fraction": 0.3}
    monkeypatch.setenv("TIFUSION_CUDA_POOL_GB", "0.5")
    assert runtime._cuda_pool_gb({"debug": False}) == {"debug": False, "device_memory_GB": 0.5}
    assert runtime._cuda_pool_gb({"device_memory_GB": 2.0}) == {"device_memory_GB": 2.0}   # the caller wins


@pytest.mark.parametrize("bad", ["lots", "0", "-1"])
def test_pool_env_refuses_bad_values(monkeypatch, bad):
    monkeypatch.setenv("TIFUSION_CUDA_POOL_GB", bad)
    with pytest.raises(ValueError, match="TIFUSION_CUDA_POOL_GB"):
        runtime._cuda_pool_gb({})


def test_grid_and_block_limits(monkeypatch):
    monkeypatch.delenv("TIFUSION_SATURATING_GRID", raising=False)
    monkeypatch.setattr(runtime, "_cuda_sm_count", lambda: 132)
    assert runtime._cuda_grid({}) == {"max_block_dim": runtime.CUDA_MAX_BLOCK_DIM,
                                      "saturating_grid_dim": 132 * runtime.CUDA_BLOCKS_PER_SM}
    got = runtime._cuda_grid({"saturating_grid_dim": 100, "max_block_dim": 1024})
    assert got == {"saturating_grid_dim": 100, "max_block_dim": 1024}            # the caller wins
    monkeypatch.setattr(runtime, "_cuda_sm_count", lambda: None)                 # no driver answer
    assert runtime._cuda_grid({}) == {"max_block_dim": runtime.CUDA_MAX_BLOCK_DIM}
    monkeypatch.setenv("TIFUSION_SATURATING_GRID", "0")
    assert runtime._cuda_grid({"debug": True}) == {"debug": True}                 # Taichi's defaults


def test_max_block_threads_is_the_running_limit():
    import taichi as ti

    assert runtime.max_block_threads() == int(ti.lang.impl.current_cfg().max_block_dim or 1024)
    assert runtime.max_block_threads() >= runtime.CUDA_MAX_BLOCK_DIM


def test_cli_names_the_pool_on_a_device_assert(monkeypatch, capsys):
    from tifusion import cli

    def boom(args):
        raise RuntimeError("[cuda_driver.h:operator()@92] CUDA Error CUDA_ERROR_ASSERT: device-side assert "
                           "triggered while calling stream_synchronize (cuStreamSynchronize)")

    monkeypatch.setattr(cli, "_cmd_config", boom)
    monkeypatch.setenv("TIFUSION_CUDA_POOL_GB", "0.3")
    assert cli.main(["config", "--dump"]) == cli.EXIT_DEVICE
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "TIFUSION_CUDA_POOL_GB" in err[0] and "0.3 GB" in err[0]

    def other(args):
        raise RuntimeError("something else")

    monkeypatch.setattr(cli, "_cmd_config", other)
    with pytest.raises(RuntimeError, match="something else"):       # not hidden: a traceback, as before
        cli.main(["config", "--dump"])
