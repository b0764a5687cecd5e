"""Planner previews in a process of their own (no rclpy here).

A preview rolled out on a thread of the node competes with the live twin for the
interpreter lock: on the 1000-particle RiceGrip block two stepping threads each ran
35 % slower than one alone.  The worker is a child Python process that builds the same
simulator (same checkpoint, scene, device and precision) and rolls out the plans it is
sent, so a preview runs on another core at full speed and the live twin keeps its pace.

Protocol over a socket pair (multiprocessing.connection framing, pickled tuples):
  child -> ("ready", info) once built, or ("error", text) and exit;
  parent -> ("plan", state, rigid_rest, containers, grippers): the child answers
  ("step", state) per step (it stops after a non-finite one: the caller judges it),
  then ("done", seconds), or ("failed", step, text) for a model error;
  parent -> None, or its end closing: the child exits.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np

import tie_ros
from tie_ros.runtime.twin_inputs import WorkerError  # noqa: F401 (callers catch it as preview_worker.WorkerError)

STEP_TIMEOUT_S = 30.0    # longest wait for one step's answer before giving the worker up


class PreviewWorker:
    """Start the child at once; it reports ready in the background (a few seconds:
    imports, kernels, model).  Until `ready()` the caller rolls previews out itself."""

    def __init__(self, checkpoint: str, scene: str, options):
        """options: the checkpoint.RuntimeOptions (device, precision, threads) the child
        builds its twin with."""
        parent, child = socket.socketpair()
        self._conn = Connection(os.dup(parent.fileno()))
        parent.close()
        fd = child.fileno()
        # the child imports the very tie_ros this process runs (installed or source tree),
        # not whatever the working directory holds: -P, and that copy first on the path
        root = str(Path(tie_ros.__file__).resolve().parent.parent)
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([root] + [p for p in os.environ.get("PYTHONPATH", "")
                                                                    .split(os.pathsep) if p]))
        cmd = [sys.executable, "-P", "-m", "tie_ros.runtime.preview_worker", str(fd), checkpoint, scene,
               options.to_json()]
        self._proc = subprocess.Popen(cmd, pass_fds=(fd,), stdin=subprocess.DEVNULL, env=env)
        child.close()
        self.state = "starting"       # starting | ready | failed: <reason> | closed
        self.info: dict = {}
        self._starting = threading.Lock()   # diagnostics and previews both ask ready()

    def ready(self) -> bool:
        """True once the child has built its simulator (never blocks)."""
        if self.state == "starting" and self._starting.acquire(blocking=False):
            try:
                if self._conn.poll(0):
                    kind, payload = self._conn.recv()
                    if kind == "ready":
                        self.state, self.info = "ready", payload
                    else:
                        self._fail(str(payload))
                elif self._proc.poll() is not None:
                    self._fail(f"exited with code {self._proc.returncode} while starting")
            except (EOFError, OSError, ValueError) as err:
                self._fail(f"lost while starting: {err}")
            finally:
                self._starting.release()
        return self.state == "ready"

    def rollout(self, state, rigid_rest: dict, containers: np.ndarray, grippers: np.ndarray):
        """Yield the TwinState after each step of the plan rolled out from `state`.
        Raises WorkerError if the worker dies or stalls (it is then given up), or
        RuntimeError for a model error in the rollout (the worker stays)."""
        if not self.ready():
            raise WorkerError(f"preview worker not ready ({self.state})")
        try:
            self._conn.send(("plan", state, rigid_rest, np.asarray(containers), np.asarray(grippers)))
        except (OSError, ValueError) as err:
            self._fail(f"lost: {err}")
            raise WorkerError(self.state) from None
        finished = False
        try:
            while True:
                message = self._receive()
                if message[0] == "step":
                    yield message[1]
                elif message[0] == "done":
                    finished = True
                    return
                else:
                    finished = True
                    raise RuntimeError(f"preview worker, step {message[1]}: {message[2]}")
        finally:
            if not finished and self.state == "ready":   # the caller stopped early: skip the rest
                try:
                    while self._receive()[0] == "step":
                        pass
                except WorkerError:
                    pass

    def _receive(self):
        try:
            if not self._conn.poll(STEP_TIMEOUT_S):
                raise WorkerError(f"no answer for {STEP_TIMEOUT_S:g} s")
            return self._conn.recv()
        except (EOFError, OSError, ValueError) as err:   # ValueError: closed meanwhile (a reload)
            self._fail(f"lost: {err}")
            raise WorkerError(self.state) from None
        except WorkerError as err:
            self._fail(str(err))
            raise

    def _fail(self, reason: str) -> None:
        self.state = f"failed: {reason}"
        self._stop(wait_s=0.0)

    def close(self) -> None:
        if not self.state.startswith("failed"):
            self.state = "closed"
        self._stop(wait_s=2.0)

    def _stop(self, wait_s: float) -> None:
        try:
            self._conn.send(None)
        except (OSError, ValueError):
            pass
        if wait_s:
            try:
                self._proc.wait(timeout=wait_s)
            except subprocess.TimeoutExpired:
                pass
        if self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait()
        self._conn.close()


# ---------------------------------------------------------------- the child

def _serve(conn: Connection, checkpoint: str, scene: str, options) -> None:
    options.apply_threads()
    # the twin's modules (the models, the bag reader) only in the child (see PreviewWorker)
    from tie_ros.runtime.twin_build import build_twin
    try:
        began = time.perf_counter()
        twin = build_twin(checkpoint, scene, options=options)
    except Exception as err:  # noqa: BLE001 - reported to the parent, which falls back
        conn.send(("error", f"{type(err).__name__}: {err}"))
        return
    sim = twin.sim
    conn.send(("ready", {"model": twin.model_name, "build_s": round(time.perf_counter() - began, 2),
                         "tie_ros": str(Path(tie_ros.__file__).resolve())}))
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message is None:
            return
        _, state, rigid_rest, containers, grippers = message
        sim.rigid_rest = rigid_rest
        began, k = time.perf_counter(), 0
        try:
            for state in sim.unroll(state, containers, grippers, stop_on_non_finite=True):
                conn.send(("step", state))
                k += 1
            conn.send(("done", time.perf_counter() - began))
        except (EOFError, OSError):
            return
        except Exception as err:  # noqa: BLE001 - one failed plan, the worker stays
            conn.send(("failed", k + 1, f"{type(err).__name__}: {err}"))   # k steps went through


def main(argv: list[str]) -> int:
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # a Ctrl-C reaches the whole group: the parent ends us
    # torch and the models load only now, with SIGINT ignored (see PreviewWorker)
    from tie_ros.sim.checkpoint import RuntimeOptions
    fd, checkpoint, scene, options = argv   # options: RuntimeOptions.to_json()
    conn = Connection(int(fd))
    try:
        _serve(conn, checkpoint, scene, RuntimeOptions.from_json(options))
    finally:
        conn.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
