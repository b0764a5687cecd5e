"""benchmark busy: its whole path on a tiny case (no timing asserts) and the busy process's lifetime."""
from __future__ import annotations

import os

from conftest import make_episode

from tie_ros.tools import bench_busy, benchmark
from tie_ros.data.bags import write_episode_bag


def test_busy_benchmark_path(tmp_path, capsys):
    bag = write_episode_bag(make_episode(frames=4, particles=40, grippers=2), tmp_path / "tiny")
    args = ["busy", "--steps", "2", "--train-steps", "1", "--repeats", "1", "--threads", "1,0",
            "--train-bag", str(bag)]
    assert benchmark.main(args) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert "CPUs" in lines[0] and "busy = one nice-10 process" in lines[0]
    assert "busy/idle" in lines[1] and len(lines) == 6, out
    assert sum("(default)" in line for line in lines) == 2
    assert all(line.rstrip().endswith("x") for line in lines[2:])


def test_busy_process_is_stopped_and_ended():
    with bench_busy.BusyCore() as busy:
        pid = busy.proc.pid
        state = open(f"/proc/{pid}/stat").read().split()[2]
        assert state == "T"                  # paused between busy phases
        busy.resume()
        assert open(f"/proc/{pid}/stat").read().split()[2] in "RS"
        assert os.getpriority(os.PRIO_PROCESS, pid) == 10
    assert busy.proc.poll() is not None      # killed and reaped


def test_busy_errors(capsys):
    assert bench_busy.main(["--bag", "/nonexistent/bag"]) == 2
    assert "no such file" in capsys.readouterr().err
