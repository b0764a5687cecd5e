"""`ros2 run tie_ros NAME` looks the package up in the ament index and runs
lib/tie_ros/NAME: do exactly that, from a shell that sourced install/setup.bash."""
import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
EXECUTABLES = ["predictor", "record_scenes", "bag2data", "train", "evaluate", "benchmark"]


def run_sourced(command: str, timeout: float = 120) -> subprocess.CompletedProcess:
    setup = REPO / "install" / "setup.bash"
    if not setup.is_file():
        pytest.fail("install/setup.bash missing: run `make setup` (colcon build) first")
    env = {k: v for k, v in os.environ.items() if k not in ("AMENT_PREFIX_PATH", "PYTHONPATH")}
    return subprocess.run(["bash", "-c", f"source {setup} && {command}"], cwd="/", env=env,
                          capture_output=True, text=True, timeout=timeout)


def package_prefix() -> Path:
    lookup = run_sourced(
        f"{REPO}/.venv/bin/python -c \"from ament_index_python.packages import get_package_prefix as p; "
        f"print(p('tie_ros'))\"")
    assert lookup.returncode == 0, lookup.stderr
    return Path(lookup.stdout.strip())


def test_package_is_in_the_ament_index():
    prefix = package_prefix()
    assert prefix == REPO / "install" / "tie_ros"
    assert (prefix / "share" / "tie_ros" / "package.xml").is_file()


@pytest.mark.parametrize("name", EXECUTABLES)
def test_executable_runs_help(name):
    exe = package_prefix() / "lib" / "tie_ros" / name
    assert exe.is_file(), f"{exe} not installed"
    result = run_sourced(f"{exe} --help")
    assert result.returncode == 0, result.stderr
    assert "usage" in result.stdout.lower()
    assert "Traceback" not in result.stderr
