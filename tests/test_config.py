"""Configuration: defaults, TOML files, overrides, unknown keys refused, the dump round-trips."""

import subprocess
import sys

import pytest

from tifusion.config import Config, ConfigError


def test_defaults_carry_the_algorithm_numbers():
    c = Config()
    assert c.rigid_icp.iterations == 3 and c.rigid_icp.max_distance == pytest.approx(0.03)
    assert c.preprocess.border_px == 20 and c.preprocess.bilateral_radius == 5
    assert c.pcg.max_iterations == 10
    assert c.capacity.surfels == 500_000 and c.capacity.nodes == 4096


def test_file_then_overrides(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[rigid_icp]\niterations = 5\nmax_distance = 0.02\n[capacity]\nsurfels = 1000\n")
    c = Config.load(f)
    assert c.rigid_icp.iterations == 5 and c.rigid_icp.max_distance == pytest.approx(0.02)
    assert c.capacity.surfels == 1000
    c.set("rigid_icp.iterations", "7")      # command line beats the file
    assert c.rigid_icp.iterations == 7
    assert c.preprocess.border_px == 20      # untouched sections keep their defaults


@pytest.mark.parametrize("text, needle", [
    ("[rigid_icp]\nfoo = 1\n", "rigid_icp.foo"),
    ("[nonsense]\na = 1\n", "nonsense"),
    ("[rigid_icp]\niterations = 'three'\n", "rigid_icp.iterations"),
    ("[rigid_icp\n", "not valid TOML"),
])
def test_bad_files_name_the_file_and_key(tmp_path, text, needle):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as err:
        Config.load(f)
    assert needle in str(err.value) and "bad.toml" in str(err.value)


def test_dump_round_trips(tmp_path):
    c = Config()
    c.set("rigid_icp.max_distance", "0.025")
    f = tmp_path / "dump.toml"
    f.write_text(c.dump_toml())
    assert Config.load(f).to_dict() == c.to_dict()


def test_config_cli(tmp_path):
    out = subprocess.run([sys.executable, "-m", "tifusion", "config", "--dump"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0 and "[rigid_icp]" in out.stdout and "metres" in out.stdout.lower()
    bad = tmp_path / "bad.toml"
    bad.write_text("[rigid_icp]\nfoo = 1\n")
    out = subprocess.run([sys.executable, "-m", "tifusion", "config", "--file", str(bad)], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 2 and "rigid_icp.foo" in out.stderr and "Traceback" not in out.stderr
    missing = subprocess.run([sys.executable, "-m", "tifusion", "config", "--file", str(tmp_path / "nope.toml")],
                             capture_output=True, text=True, timeout=120)
    assert missing.returncode == 2 and "nope.toml" in missing.stderr
