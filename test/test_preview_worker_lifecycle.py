"""README claims about the preview worker process, with real processes: it exits with
its parent (a plain Python parent, and the installed predictor node, each SIGKILLed so
nothing of theirs runs on exit), and before it reports ready previews run on a node
thread and give the same states the worker gives once it is up.  The node tests need
`make setup` (they start the installed executable over Fast DDS)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ros_helpers import (NodeProcess, base_params, plan_msg, probe,  # noqa: F401 (probe: a fixture)
                         scene_files_in, write_params)

REPO = Path(__file__).resolve().parents[1]
DT = 1.0 / 60.0
MARKER = "tie_ros.runtime.preview_worker"


# ---------------------------------------------------------------- processes

def proc_start_time(pid: int) -> int | None:
    """The kernel's start time of `pid` (field 22 of /proc/PID/stat), None if it is gone
    or a zombie: it runs no more (its parent, or init, only has to reap it)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return None if fields[0] in ("Z", "X") else int(fields[19])


def wait_for(predicate, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while not predicate() and time.monotonic() < end:
        time.sleep(0.02)
    return bool(predicate())


def wait_gone(pid: int, started: int, timeout: float) -> bool:
    """True once the process `pid` that started at `started` is no longer running
    (a recycled pid with another start time counts as gone)."""
    return wait_for(lambda: proc_start_time(pid) != started, timeout)


def cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def kill_leftover(pid: int, started: int | None) -> None:
    """Clean up after a failed test: an orphaned worker must not outlive it."""
    if started is not None and proc_start_time(pid) == started:
        os.kill(pid, signal.SIGKILL)


@pytest.fixture(scope="module")
def scene_files(tmp_path_factory):
    return scene_files_in(tmp_path_factory.mktemp("worker_lifecycle"))


PARENT = """
import sys, time
from tie_ros.runtime.preview_worker import PreviewWorker
from tie_ros.sim.checkpoint import RuntimeOptions
checkpoint, scene, wait = sys.argv[1:]
worker = PreviewWorker(checkpoint, scene, RuntimeOptions(precision="fp32", threads=1))
print("worker", worker._proc.pid, flush=True)
if wait == "ready":
    end = time.monotonic() + 120
    while not worker.ready() and worker.state == "starting" and time.monotonic() < end:
        time.sleep(0.02)
    print("state", worker.state, flush=True)
time.sleep(600)
"""


@pytest.mark.parametrize("when", ["ready", "starting"])
def test_worker_exits_when_its_python_parent_is_killed(scene_files, when):
    """A parent that dies without closing anything (SIGKILL) leaves no worker behind:
    one idle and ready (waiting for a plan), or one still building its simulator."""
    folder, _episode, ckpt, bag = scene_files
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    parent = subprocess.Popen([sys.executable, "-c", PARENT, str(ckpt), str(bag), when], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env, cwd=folder)
    pid = started = None
    try:
        first = parent.stdout.readline().split()
        assert first[:1] == ["worker"], first + [parent.stderr.read() if parent.poll() is not None else ""]
        pid = int(first[1])
        started = proc_start_time(pid)
        assert started is not None, "the worker is not running"
        if when == "ready":
            assert parent.stdout.readline().split() == ["state", "ready"]
        else:   # still building (its cmdline is set once exec has gone through)
            assert wait_for(lambda: MARKER.encode() in cmdline(pid), 10.0), cmdline(pid)
        parent.kill()                          # SIGKILL: no close(), no atexit, no finally
        parent.wait(timeout=10)
        # ready: it is waiting on the socket and sees its end close; starting: it finds
        # out when it reports ready (after its build, a few seconds on a busy CPU)
        assert wait_gone(pid, started, timeout=5.0 if when == "ready" else 60.0), \
            f"preview worker {pid} outlived its SIGKILLed parent ({when})"
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        if pid is not None:
            kill_leftover(pid, started)


# ---------------------------------------------------------------- the predictor node





def worker_status(probe, predicate, timeout):
    """The latest `preview_worker` diagnostics value once `predicate` holds for it."""
    def value():
        return probe.latest_diagnostics().get("preview_worker", "")
    probe.spin_until(lambda: value() != "" and predicate(value()), timeout)
    return value()


def find_worker(node: NodeProcess, timeout: float = 60.0) -> int:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        found = node.children(MARKER)
        if found:
            (pid,) = found
            return pid
        assert node.alive(), f"predictor exited:\n{node.output()}"
        time.sleep(0.01)
    raise AssertionError(f"no preview worker child after {timeout} s:\n{node.output()}")


def run_preview(probe, msg, steps: int):
    """Publish a plan; -> (its done summary, the positions of its `steps` preview clouds)."""
    from tie_ros.core.cloud import unpack_cloud
    done_before, clouds_before = len(probe.done), len(probe.preview)
    probe.plan.publish(msg)
    assert probe.spin_until(lambda: len(probe.done) > done_before, 60), "no ~/preview/done"
    done = json.loads(probe.done[done_before].data)
    assert done["ok"] and done["steps"] == steps, done
    assert probe.spin_until(lambda: len(probe.preview) >= clouds_before + steps, 10)
    return done, [unpack_cloud(m)[0] for m in probe.preview[clouds_before:clouds_before + steps]]


class HeldNode:
    """The installed predictor (use_sim_time, no /clock: the twin never steps) whose
    preview worker was stopped (SIGSTOP) as soon as it existed: seconds before it could
    have imported torch, so it cannot have reported ready."""

    def __init__(self, folder: Path, ckpt, bag):
        params = write_params(folder / "p.yaml", "predictor", base_params(ckpt, bag, use_sim_time=True, precision="fp32", preview_worker=True))
        self.node = NodeProcess("predictor", folder / "run", params_file=params)
        try:
            self.worker = find_worker(self.node)
        except BaseException:
            self.node.stop()
            raise
        os.kill(self.worker, signal.SIGSTOP)
        self.held = True
        self.started = proc_start_time(self.worker)

    def release(self):
        if self.held:
            os.kill(self.worker, signal.SIGCONT)
            self.held = False


@pytest.fixture(scope="module")
def held_node(scene_files, probe, tmp_path_factory):
    _folder, _episode, ckpt, bag = scene_files
    held = HeldNode(tmp_path_factory.mktemp("held_node"), ckpt, bag)
    try:
        assert probe.wait_connected(timeout=60), held.node.output()
        yield held
    finally:
        held.release()
        held.node.stop()
        kill_leftover(held.worker, held.started)


def test_preview_before_the_worker_is_up_runs_on_a_node_thread_with_the_same_states(held_node, probe):
    """While the worker has not reported ready the plan runs on a node thread; released,
    the worker reports ready and the same plan from the same state runs in it and gives
    the same clouds."""
    if not held_node.held:
        pytest.skip("the worker of this module's node was already released")
    seen = len(probe.diagnostics)        # two reports after the stop: neither can be from before it
    assert probe.spin_until(lambda: len(probe.diagnostics) >= seen + 2, 15), held_node.node.output()
    assert probe.latest_diagnostics().get("preview_worker") == "starting", probe.latest_diagnostics()
    g0 = np.array([[0.05, 0, 0.1, 0, 0, 0, 1], [0.10, 0, 0.1, 0, 0, 0, 1]])
    g1 = g0 + [0.03, 0, -0.02, 0, 0, 0, 0]
    points = [(10 * DT, g0), (30 * DT, g1)]
    early, here = run_preview(probe, plan_msg(points, stamp_s=100.0), 30)
    assert early["ran_in"] == "node thread", early
    held_node.release()
    assert worker_status(probe, lambda s: s != "starting", 60) == "ready", held_node.node.output()
    late, there = run_preview(probe, plan_msg(points, stamp_s=200.0), 30)
    assert late["ran_in"] == "worker", late
    assert not np.array_equal(here[0], here[-1])      # the plan moved something
    for k, (a, b) in enumerate(zip(here, there)):
        np.testing.assert_array_equal(a, b, err_msg=f"preview step {k + 1}: node thread vs worker")


def test_worker_exits_when_the_predictor_node_is_killed(held_node, probe):
    """(After the test above, on the same node.) SIGKILL: the node runs no shutdown code."""
    held_node.release()
    assert worker_status(probe, lambda s: s != "starting", 60) == "ready", held_node.node.output()
    assert proc_start_time(held_node.worker) == held_node.started
    held_node.node.proc.kill()
    held_node.node.proc.wait(timeout=10)
    assert wait_gone(held_node.worker, held_node.started, timeout=5.0), \
        f"preview worker {held_node.worker} outlived the SIGKILLed predictor"
