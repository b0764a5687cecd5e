"""The predictor node without rclpy: its parameters, the Twin and a lock for the
callbacks that change its state, the stepping thread, the previews (PreviewService),
throttled log lines, rejection counting, parameter changes and the diagnostics values.
node.PredictorNode converts messages, hands them here and publishes what comes back;
everything here takes plain values and callables, so it runs without DDS."""
from __future__ import annotations

import threading
import time
from typing import Callable

import torch

from tie_ros.ros import node_params as params
from tie_ros.runtime.preview_service import PreviewService
from tie_ros.runtime.twin_inputs import InputRejected


class StartupError(RuntimeError):
    """Start-up problem reported as one line; the process exits non-zero."""


class NodeCore:
    """now(): the node clock in seconds; sim_time(): True while /clock drives it;
    log(level, line): an unthrottled log line (level info, warning or error);
    on_wake(): one step on the stepping thread (it calls step()); on_plan(plan): one
    plan on the preview thread (it calls previews.run()). StartupError (one line)
    when `p` holds a refused value or names a checkpoint or scene that cannot be
    loaded. start() starts the threads, close() stops them."""

    def __init__(self, p: dict, now: Callable[[], float], sim_time: Callable[[], bool],
                 log: Callable[[str, str], None], on_wake: Callable[[], None], on_plan: Callable[[object], None]):
        self.now, self._sim_time, self.log, self._on_wake = now, sim_time, log, on_wake
        self._throttle = params.LogThrottle(params.LOG_THROTTLE_S)
        for name, value in p.items():
            reason = params.validate_value(name, value)
            if reason:
                raise StartupError(f"parameter {reason}")
        self.p = dict(p)
        apply_torch_threads(self.p["torch_threads"])
        try:
            self.twin = params.build(self.p)
        except ValueError as err:  # CheckpointError, SceneError (torch is imported lazily)
            raise StartupError(str(err)) from None
        self.previews = PreviewService(on_plan, self.rejected, self.warn)
        self._log_error(self.previews.use_worker(self.p))
        self.lock = threading.Lock()
        self._tick_due = threading.Event()
        self._stopping = False
        self._halt_logged = False
        self._last_rejected_total = 0
        self._stepper = threading.Thread(target=self._step_loop, name="twin_stepper", daemon=True)

    def start(self) -> None:
        self._stepper.start()
        self.previews.start()

    def close(self) -> None:
        """Stop the stepping and preview threads and the preview worker."""
        self._stopping = True
        self._tick_due.set()
        self.previews.close()
        if self._stepper.is_alive():
            self._stepper.join(timeout=5.0)

    def wake(self) -> None:
        """Run a step now if one is due (the timer tick, a new pose)."""
        self._tick_due.set()

    # -------------------------------------------------------- logs and rejections
    def warn(self, key: str, text: str, level: str = "warning") -> None:
        """At most one line per key per LOG_THROTTLE_S, with the count suppressed since."""
        line = self._throttle.line(key, text, time.monotonic())
        if line is not None:
            self.log(level, line)

    def _log_error(self, error: str | None) -> None:
        if error:
            self.log("error", error)

    def rejected(self, err: InputRejected, twin=None) -> None:
        """A refused input: counted (rejected_<reason>, last_rejection) and a throttled warning."""
        twin = twin or self.twin
        if not getattr(err, "counted", False):
            twin.count_rejection(err)
        self.warn(f"rejected_{err.reason}", f"rejected input ({err.reason}): {err}")

    def callback_failed(self, name: str, err: Exception) -> None:
        """An unexpected error in callback `name`: counted (callback_error) and a throttled error line."""
        self.twin.events["callback_error"] += 1
        self.twin.last_rejection = f"{name} failed: {type(err).__name__}: {err}"
        self.warn(f"error_{name}", self.twin.last_rejection, "error")

    # -------------------------------------------------------- parameters
    def set_parameters(self, changes) -> str | None:
        """Apply the (name, value) `changes` all or none: a new twin where the model, scene
        or particle limit needs one, the live settings, torch threads, a new preview worker.
        -> the reason they are refused (counted as rejected_parameter), or None."""
        new, reason = params.merged_parameters(self.p, changes)
        twin = self.twin
        if not reason and params.needs_reload(self.p, new, twin.num_particles):
            try:
                twin = params.build(new)
            except ValueError as err:  # CheckpointError, SceneError (torch is imported lazily)
                reason = str(err)
            else:
                self.log("info", f"twin reloaded: model {twin.model_name}, scene {twin.scene_name}, "
                                 f"{twin.num_particles} particles")
        reason = reason or params.apply_live_settings(new, twin)
        if reason:
            self.rejected(InputRejected("parameter", reason))
            return reason
        if new["torch_threads"] != self.p["torch_threads"]:
            apply_torch_threads(new["torch_threads"])
        if any(new[k] != self.p[k] for k in params.WORKER):
            self._log_error(self.previews.use_worker(new))
        self.twin, self.p = twin, new
        return None

    # -------------------------------------------------------- inputs
    def poses(self, read: Callable[[], tuple], container: bool = False) -> None:
        """Gripper poses (or the container's): read() -> (stamp, poses) or InputRejected."""
        try:
            stamp, poses = read()
            twin = self.twin
            (twin.set_container_pose if container else twin.set_gripper_poses)(stamp, poses, arrival=self.now())
        except InputRejected as err:
            self.rejected(err)
            return
        self.wake()   # a step that is due runs now, not at the next timer tick

    def initial_state(self, read: Callable[[object], tuple]) -> None:
        """Re-initialise the twin: read(twin) -> (stamp, positions, velocities, material)."""
        twin = self.twin
        try:
            stamp, pos, vel, mat = read(twin)
            with self.lock:
                twin.set_state(pos, vel, mat, stamp=stamp, voxelise=self.p["voxelise_initial_state"])
        except InputRejected as err:
            self.rejected(err, twin)
            return
        self._halt_logged = False
        self.warn("initial_state", f"twin re-initialised from ~/initial_state: {twin.num_particles} particles"
                  f"{'' if vel is not None else ' (no velocities: zero)'}", "info")

    def observed(self, read: Callable[[object], tuple]) -> None:
        """A camera's cloud for tracking: read(twin) -> (stamp, positions, velocities, material or None)."""
        if not self.p["tracking"]:
            self.twin.events["observation_ignored"] += 1
            return
        twin = self.twin
        try:
            stamp, pos, _vel, mat = read(twin)
            if mat is None and self.p["observed_material"]:
                mat = [twin.material_names.index(self.p["observed_material"])] * len(pos)
            with self.lock:
                twin.observe(pos, mat, stamp=stamp, arrival=self.now())
        except InputRejected as err:
            self.rejected(err, twin)

    def reset(self) -> str:
        """Back to the scene's initial state -> the ~/reset answer."""
        with self.lock:
            self.twin.reset()
        self._halt_logged = False
        message = f"reset to the initial state of {self.twin.scene_name} ({self.twin.num_particles} particles)"
        self.warn("reset", message, "info")
        return message

    def time_jump(self, jump) -> None:
        """A clock jump (rclpy TimeJump: clock_change, a ClockChange; delta.nanoseconds):
        back in time, or ROS time switched on or off, resets the twin."""
        try:
            switched = getattr(jump.clock_change, "name", "") in ("ROS_TIME_ACTIVATED", "ROS_TIME_DEACTIVATED")
            if switched or jump.delta.nanoseconds < 0:
                with self.lock:
                    self.twin.reset()
                self._halt_logged = False
                self.warn("time_jump", f"clock jumped back {-jump.delta.nanoseconds * 1e-9:.3f} s"
                          if jump.delta.nanoseconds < 0 else "clock type changed", "info")
                self.warn("time_jump_reset", "twin reset to the scene's initial state after the time jump", "info")
        except Exception as err:  # noqa: BLE001 - never let a jump callback kill the clock
            self.warn("time_jump_error", f"time jump handling failed: {err}", "error")

    # -------------------------------------------------------- stepping
    def _step_loop(self) -> None:
        """The stepping thread: one on_wake per wake-up; wake-ups that come while a step
        runs fold into the next (Twin.tick catches up with the clock). It wakes on each
        timer tick, on each new pose and, on the wall clock, when the next step falls
        due: a step waits for no timer phase (pose-to-cloud latency about one step)."""
        while True:
            self._tick_due.wait(self.until_due())
            self._tick_due.clear()
            if self._stopping:
                return
            self._on_wake()

    def until_due(self) -> float | None:
        """Seconds until the twin's next step is due on the wall clock. None (wait for a
        tick) under use_sim_time, where /clock moves time, with no step ahead, or with one
        already overdue: a twin that is behind, or whose step failed, goes at the
        timer's pace, not in a busy loop."""
        if self._sim_time():
            return None
        due = self.twin.next_due()
        wait = None if due is None else due - self.now()
        return wait if wait is not None and wait > 0 else None

    def step(self, publish: Callable[[object], None]) -> None:
        """Step the twin up to the clock; publish(state) each new state. A failed step is
        counted (step_error) and logged; a halted twin (non-finite state) is logged once."""
        twin = self.twin
        now = self.now()  # read the clock outside the lock: jump callbacks take the lock too
        try:
            with self.lock:
                states = twin.tick(now)
        except Exception as err:  # noqa: BLE001 - a model error must not kill the node
            twin.events["step_error"] += 1
            twin.last_rejection = f"step failed: {type(err).__name__}: {err}"
            self.warn("step_error", f"twin step failed: {type(err).__name__}: {err}", "error")
            return
        for state in states:
            publish(state)
        if twin.halted and not self._halt_logged:
            self.log("error", f"{twin.halted}; not publishing until ~/reset or ~/initial_state")
            self._halt_logged = True

    # -------------------------------------------------------- diagnostics
    def diagnostics(self, use_sim_time: bool) -> tuple[str, str, str, dict]:
        """(model name, level ok|warn|error, message, values) of the twin's /diagnostics status."""
        twin = self.twin
        now = self.now()
        status = twin.status(now)
        status.update(checkpoint_path=self.p["checkpoint"], rate_hz_target=self.p["rate_hz"],
                      frame_id=self.p["frame_id"], use_sim_time=use_sim_time,
                      preview_worker=self.previews.worker_status())
        new_rejections = status["rejected_total"] - self._last_rejected_total
        self._last_rejected_total = status["rejected_total"]
        level, message = params.diagnostics_summary(status, twin.halted, new_rejections, twin.last_rejection, now)
        return twin.model_name, level, message, status


def apply_torch_threads(n: int) -> None:
    if n > 0:
        torch.set_num_threads(int(n))
