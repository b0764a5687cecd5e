"""benchmark training: every case runs in real processes (DDP over gloo included) and
prints its samples per second beside the one-thread baseline."""
import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def run(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tie_ros.tools.benchmark", "training", *args], capture_output=True,
                          text=True, cwd=REPO, timeout=timeout)


def test_every_case_trains_and_is_compared_with_one_thread():
    proc = run("--steps", "1", "--batch", "1")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    rows = {}
    for line in proc.stdout.splitlines():
        match = re.match(r"(.+?)\s+([\d.]+)\s+([\d.]+)x$", line)
        if match:
            rows[match.group(1).strip()] = (float(match.group(2)), float(match.group(3)))
    assert set(rows) == {"one process, 1 thread", "1 thread, a row per kinematic token", "one process, 2 threads",
                         "two runs at once, 1 thread each", "DDP, 2 ranks of 1 thread"}, proc.stdout
    assert rows["one process, 1 thread"][1] == 1.0
    assert all(rate > 0 for rate, _ in rows.values())
    assert re.search(r"best use of the cores: .+ \([\d.]+ samples/s\)", proc.stdout), proc.stdout


def test_bad_options_get_one_line():
    for args, expected in ((("--steps", "0"), "--steps and --batch must be at least 1"),
                           (("--bag", "/no/such/bag"), "--bag /no/such/bag: no such file or folder")):
        proc = run(*args, timeout=60)
        assert proc.returncode == 2 and expected in proc.stderr.strip().splitlines()[-1], proc.stderr
