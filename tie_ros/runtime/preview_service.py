"""The predictor node's planner previews as plain logic (no rclpy): plans wait in
arrival order for a thread of their own (PLAN_QUEUE_DEPTH at most; the next is
refused as preview_busy), each is rolled out with previews.run_preview, in the preview
worker process while it answers (else on that thread), and the worker is started,
replaced and closed here. The node hands it plans and publishes what comes back."""
from __future__ import annotations

import queue
import threading
from typing import Callable

from tie_ros.runtime.preview_worker import PreviewWorker
from tie_ros.runtime.previews import run_preview
from tie_ros.runtime.twin_inputs import InputRejected
from tie_ros.sim.checkpoint import RuntimeOptions

PLAN_QUEUE_DEPTH = 5   # plans waiting for the preview thread (as the plan subscription's depth)


def refused_fields(err: InputRejected) -> dict:
    """The ~/preview/done fields of a plan refused before its rollout."""
    return dict(ok=False, steps=0, start_stamp=0.0, reason=f"{err.reason}: {err}")


class PreviewService:
    """Plans in arrival order on the "previews" thread, and the preview worker.

    handle(plan): called on that thread with each plan submitted (it calls run());
    report(err, twin=None): a refused plan (counted and logged by the caller);
    warn(key, text, level): a (throttled) log line."""

    def __init__(self, handle: Callable[[object], None], report: Callable[..., None],
                 warn: Callable[[str, str, str], None], depth: int = PLAN_QUEUE_DEPTH):
        self._handle, self._report, self._warn = handle, report, warn
        self.depth = int(depth)
        self.worker = None
        self._plans: queue.Queue = queue.Queue(maxsize=self.depth)
        self._stopping = False
        self._thread = threading.Thread(target=self._loop, name="previews", daemon=True)

    # -------------------------------------------------------- plans
    def start(self) -> None:
        """Start the preview thread."""
        self._thread.start()

    def submit(self, plan) -> dict | None:
        """Queue `plan` for the preview thread: None, or with `depth` already waiting the
        ~/preview/done fields of its refusal (preview_busy, reported)."""
        try:
            self._plans.put_nowait(plan)
            return None
        except queue.Full:
            err = InputRejected("preview_busy", f"preview refused: {self.depth} plans already waiting")
            self._report(err)
            return refused_fields(err)

    def _loop(self) -> None:
        while True:
            plan = self._plans.get()
            if plan is None or self._stopping:
                return
            self._handle(plan)

    def run(self, twin, plan_points: Callable[[], tuple], max_steps: int, publish) -> dict:
        """Roll one plan out on `twin`: `plan_points()` -> (start stamp, 0 = the twin's
        state time; twin_inputs.PlanPoint list), or InputRejected; `publish(state, stamp)`
        gets each step. -> the ~/preview/done fields. Refusals are reported, a rollout
        error and a worker lost on the way are logged."""
        try:
            stamp, points = plan_points()
        except InputRejected as err:
            self._report(err, twin)
            return refused_fields(err)
        worker = self.ready_worker()
        try:
            done, refused = run_preview(twin, points, stamp if stamp > 0 else twin.state.time, max_steps,
                                        worker, publish)
        except Exception as err:  # noqa: BLE001 - a failed rollout is a done message, not a dead thread
            self._warn("preview_error", f"preview failed: {type(err).__name__}: {err}", "error")
            done, refused = dict(ok=False, steps=0, start_stamp=0.0, reason=f"error: {type(err).__name__}: {err}"), None
        if refused is not None:
            self._report(refused, twin)
        if worker is not None and not worker.ready():
            self._warn("preview_worker", f"preview worker {worker.state}; previews now run on a node thread", "error")
        return done

    # -------------------------------------------------------- the worker process
    def use_worker(self, p: dict) -> str | None:
        """Start the preview worker for the node parameters `p` (checkpoint, scene, device,
        precision, torch_threads; none with preview_worker false) in place of the current
        one, which is then closed. -> the error line when no process could be started
        (previews stay on the preview thread), else None."""
        new, error = None, None
        if p["preview_worker"]:
            try:
                options = RuntimeOptions(device=p["device"], precision=p["precision"], threads=p["torch_threads"])
                new = PreviewWorker(p["checkpoint"], p["scene"], options)
            except OSError as err:
                error = f"preview worker not started ({err}); previews run on a node thread"
        old, self.worker = self.worker, new
        if old is not None:
            old.close()
        return error

    def ready_worker(self):
        """The worker if it is up and answering, else None (roll out on this thread)."""
        worker = self.worker
        return worker if worker is not None and worker.ready() else None

    def worker_status(self) -> str:
        """/diagnostics preview_worker: starting, ready, failed: <reason>, closed or off."""
        worker = self.worker
        if worker is None:
            return "off (previews on a node thread)"
        worker.ready()
        return worker.state

    def close(self) -> None:
        """Stop the preview thread (after the plan it is rolling out) and the worker."""
        self._stopping = True
        try:
            self._plans.put_nowait(None)
        except queue.Full:
            pass
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
        if self.worker is not None:
            self.worker.close()
