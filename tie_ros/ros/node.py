"""predictor: the tie_ros digital-twin node (`ros2 run tie_ros predictor`).

A thin rclpy shell around tie_ros.runtime.twin.Twin: parameters, topics, a timer, a service.
No physics and no model code here.  Run with --help for parameters and topics."""
from __future__ import annotations

import functools
import queue
import signal
import sys
import threading
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray, PoseStamped
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.clock import Clock, ClockType, JumpThreshold
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import MultiDOFJointTrajectory

from tie_ros.ros import ros_convert as rc
from tie_ros.ros.node_params import (DIAGNOSTICS_PERIOD_S, LOG_THROTTLE_S, NODE_NAME, PARAMETERS,  # noqa: F401
                                 PLAN_QUEUE_DEPTH, PREVIEW_QUEUE_DEPTH, RELOAD, USAGE, WORKER, LogThrottle,
                                 apply_live_settings, diagnostics_summary, validate_value)
from tie_ros.runtime.previews import run_preview
from tie_ros.runtime.twin import InputRejected
from tie_ros.runtime.twin_build import build_twin

class StartupError(RuntimeError):
    """Start-up problem reported as one line; the process exits non-zero."""


def guarded(method):
    """A callback that never raises into the executor (that would end the process):
    errors become a throttled error line and a diagnostics counter."""
    @functools.wraps(method)
    def wrapper(self, *args):
        try:
            return method(self, *args)
        except Exception as err:  # noqa: BLE001 - the node never dies
            if not self.context.ok():  # shutting down (SIGINT): handles go away under running callbacks
                return None
            try:
                self.twin.events["callback_error"] += 1
                self.twin.last_rejection = f"{method.__name__} failed: {type(err).__name__}: {err}"
                self._warn(f"error_{method.__name__}", self.twin.last_rejection, "error")
            except Exception:  # noqa: BLE001
                print(f"predictor: {method.__name__} failed: {err}", file=sys.stderr)
            if len(args) == 2 and hasattr(args[1], "success"):  # a service: answer anyway
                args[1].success, args[1].message = False, f"{type(err).__name__}: {err}"
                return args[1]
            return None
    return wrapper


class PredictorNode(Node):
    """The predictor node; see the module's USAGE for its interface."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self._throttle = LogThrottle(LOG_THROTTLE_S)
        self._declare_parameters()
        self.p = {name: self.get_parameter(name).value for name in PARAMETERS}
        for name, value in self.p.items():
            reason = validate_value(name, value)
            if reason:
                raise StartupError(f"parameter {reason}")
        self._apply_torch_threads(self.p["torch_threads"])
        try:
            self.twin = self._build(self.p)
        except ValueError as err:  # CheckpointError, SceneError (torch is imported lazily)
            raise StartupError(str(err)) from None
        self._worker = self._start_worker(self.p)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        # Stepping and previews run on threads of their own, woken by the tick timer and
        # the plan subscription, so every executor callback is short (a slow model or a
        # long preview never holds up inputs, services or diagnostics), and one executor
        # thread serves them all (see main). Callbacks that change the twin's state take
        # _twin_lock.
        self._twin_lock = threading.Lock()
        self._stopping = False
        self._tick_due = threading.Event()
        self._plans: queue.Queue = queue.Queue(maxsize=PLAN_QUEUE_DEPTH)
        sensor = qos_profile_sensor_data
        reliable = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
        self.create_subscription(PoseArray, "gripper_poses", self._on_grippers, sensor)
        self.create_subscription(PoseStamped, "container_pose", self._on_container, sensor)
        self.create_subscription(PointCloud2, "~/initial_state", self._on_initial_state, reliable)
        self.create_subscription(PointCloud2, "~/observed_particles", self._on_observed, sensor)
        self.create_subscription(MultiDOFJointTrajectory, "~/preview/plan", self._queue_plan,
                                 QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE))
        self.particles_pub = self.create_publisher(PointCloud2, "particles", reliable)
        self.preview_pub = self.create_publisher(
            PointCloud2, "~/preview/particles",
            QoSProfile(depth=PREVIEW_QUEUE_DEPTH, reliability=ReliabilityPolicy.RELIABLE))
        self.preview_done_pub = self.create_publisher(String, "~/preview/done", QoSProfile(depth=10))
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", QoSProfile(depth=10))
        self.create_service(Trigger, "~/reset", self._on_reset)
        self._timer = self.create_timer(1.0 / self.p["rate_hz"], self._tick_due.set)
        # diagnostics on the steady clock: reported even while a replayed /clock is paused
        self.create_timer(DIAGNOSTICS_PERIOD_S, self._publish_diagnostics,
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._jump_handle = self.get_clock().create_jump_callback(
            JumpThreshold(min_forward=None, min_backward=Duration(nanoseconds=-1), on_clock_change=True),
            post_callback=self._on_time_jump)
        self._halt_logged = False
        self._last_rejected_total = 0
        self._threads = [threading.Thread(target=loop, name=name, daemon=True)
                         for loop, name in ((self._step_loop, "twin_stepper"), (self._preview_loop, "previews"))]
        for thread in self._threads:
            thread.start()
        self.get_logger().info(
            f"twin ready: model {self.twin.model_name}, scene {self.twin.scene_name}, "
            f"{self.twin.num_particles} particles, {self.twin.num_grippers} gripper(s), dt {self.twin.dt:.4g} s, "
            f"rate {self.p['rate_hz']:g} Hz, frame {self.p['frame_id']!r}")

    # -------------------------------------------------------- parameters
    def _declare_parameters(self):
        for name, (default, desc, rng) in PARAMETERS.items():
            d = ParameterDescriptor(description=desc)
            if isinstance(rng, tuple) and not isinstance(rng[0], str):
                if isinstance(default, float):
                    d.floating_point_range = [FloatingPointRange(from_value=float(rng[0]), to_value=float(rng[1]))]
                else:
                    d.integer_range = [IntegerRange(from_value=int(rng[0]), to_value=int(rng[1]), step=1)]
            elif rng:
                d.additional_constraints = f"one of: {', '.join(rng)}"
            try:
                self.declare_parameter(name, default, d)
            except Exception as err:  # noqa: BLE001 - rclpy's invalid type / value exceptions
                raise StartupError(f"parameter {name}: {err}") from None

    def _build(self, p: dict):
        twin = build_twin(p["checkpoint"], p["scene"], device=p["device"], precision=p["precision"],
                          max_particles=p["max_particles"])   # a larger scene is refused here
        reason = apply_live_settings(p, twin)
        if reason:
            raise ValueError(reason)
        return twin

    def _start_worker(self, p: dict):
        if not p["preview_worker"]:
            return None
        from tie_ros.runtime.preview_worker import PreviewWorker
        try:
            return PreviewWorker(p["checkpoint"], p["scene"], p["device"], p["precision"], p["torch_threads"])
        except OSError as err:   # no process could be started: previews stay on a node thread
            self.get_logger().error(f"preview worker not started ({err}); previews run on a node thread")
            return None

    def close(self) -> None:
        """Stop the stepping and preview threads and the preview worker."""
        self._stopping = True
        self._tick_due.set()
        try:
            self._plans.put_nowait(None)
        except queue.Full:
            pass
        for thread in getattr(self, "_threads", []):
            thread.join(timeout=5.0)
        if self._worker is not None:
            self._worker.close()

    def _worker_status(self) -> str:
        worker = self._worker
        if worker is None:
            return "off (previews on a node thread)"
        worker.ready()
        return worker.state

    @staticmethod
    def _apply_torch_threads(n: int):
        if n > 0:
            import torch
            torch.set_num_threads(int(n))

    def _on_set_parameters(self, params):
        new = dict(self.p)
        for param in params:
            if param.name not in PARAMETERS:
                continue
            reason = validate_value(param.name, param.value)
            if reason:
                return self._refuse(reason)
            new[param.name] = param.value
        twin = self.twin
        if any(new[k] != self.p[k] for k in RELOAD) or new["max_particles"] < twin.num_particles:
            try:
                twin = self._build(new)
            except ValueError as err:  # CheckpointError, SceneError (torch is imported lazily)
                return self._refuse(str(err))
            self.get_logger().info(f"twin reloaded: model {twin.model_name}, scene {twin.scene_name}, "
                                   f"{twin.num_particles} particles")
        reason = apply_live_settings(new, twin)
        if reason:
            return self._refuse(reason)
        if new["torch_threads"] != self.p["torch_threads"]:
            self._apply_torch_threads(new["torch_threads"])
        if new["rate_hz"] != self.p["rate_hz"]:
            self._timer.cancel()
            self.destroy_timer(self._timer)
            self._timer = self.create_timer(1.0 / new["rate_hz"], self._tick_due.set)
        if any(new[k] != self.p[k] for k in WORKER):
            old, self._worker = self._worker, self._start_worker(new)
            if old is not None:
                old.close()
        self.twin, self.p = twin, new
        return SetParametersResult(successful=True)

    def _refuse(self, reason: str) -> SetParametersResult:
        """A refused parameter set: the caller gets the reason, the log a throttled line and
        /diagnostics a rejected_parameter count; the running twin is untouched."""
        self._rejected(InputRejected("parameter", reason))
        return SetParametersResult(successful=False, reason=reason)

    # -------------------------------------------------------- helpers
    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _warn(self, key: str, text: str, level: str = "warning"):
        """At most one line per key per LOG_THROTTLE_S, with the count suppressed since."""
        line = self._throttle.line(key, text, time.monotonic())
        if line is None:
            return
        # one call site per severity: rclpy refuses a severity change at one call site
        if level == "info":
            self.get_logger().info(line)
        elif level == "error":
            self.get_logger().error(line)
        else:
            self.get_logger().warning(line)

    def _rejected(self, err, twin=None):
        twin = twin or self.twin
        if not getattr(err, "counted", False):
            twin.count_rejection(err)
        self._warn(f"rejected_{err.reason}", f"rejected input ({err.reason}): {err}")

    # -------------------------------------------------------- inputs
    @guarded
    def _on_grippers(self, msg):
        try:
            stamp, poses = rc.pose_array_to_numpy(msg, self.p["frame_id"])
            self.twin.set_gripper_poses(stamp, poses, arrival=self._now())
        except InputRejected as err:
            self._rejected(err)
            return
        self._tick_due.set()   # a step that is due runs now, not at the next timer tick

    @guarded
    def _on_container(self, msg):
        try:
            stamp, pose = rc.pose_stamped_to_numpy(msg, self.p["frame_id"])
            self.twin.set_container_pose(stamp, pose, arrival=self._now())
        except InputRejected as err:
            self._rejected(err)
            return
        self._tick_due.set()   # a step that is due runs now, not at the next timer tick

    @guarded
    def _on_initial_state(self, msg):
        twin = self.twin
        try:
            stamp, pos, vel, mat = rc.cloud_to_numpy(msg, self.p["frame_id"], twin.max_particles)
            with self._twin_lock:
                twin.set_state(pos, vel, mat, stamp=stamp, voxelise=self.p["voxelise_initial_state"])
        except InputRejected as err:
            self._rejected(err, twin)
            return
        self._halt_logged = False
        self._warn("initial_state", f"twin re-initialised from ~/initial_state: {twin.num_particles} particles"
                   f"{'' if vel is not None else ' (no velocities: zero)'}", "info")

    @guarded
    def _on_observed(self, msg):
        if not self.p["tracking"]:
            self.twin.events["observation_ignored"] += 1
            return
        twin = self.twin
        try:
            stamp, pos, _vel, mat = rc.cloud_to_numpy(msg, self.p["frame_id"], twin.max_particles,
                                                      "observed_particles", require_material=False)
            if mat is None and self.p["observed_material"]:
                mat = [twin.material_names.index(self.p["observed_material"])] * len(pos)
            with self._twin_lock:
                twin.observe(pos, mat, stamp=stamp, arrival=self._now())
        except InputRejected as err:
            self._rejected(err, twin)

    @guarded
    def _on_reset(self, request, response):
        with self._twin_lock:
            self.twin.reset()
        self._halt_logged = False
        response.success = True
        response.message = f"reset to the initial state of {self.twin.scene_name} ({self.twin.num_particles} particles)"
        self._warn("reset", response.message, "info")
        return response

    def _on_time_jump(self, jump):
        try:
            if jump.clock_change != 0 or jump.delta.nanoseconds < 0:  # noqa: PLR2004
                with self._twin_lock:
                    self.twin.reset()
                self._halt_logged = False
                self._warn("time_jump", f"clock jumped back {-jump.delta.nanoseconds * 1e-9:.3f} s"
                           if jump.delta.nanoseconds < 0 else "clock type changed", "info")
                self._warn("time_jump_reset", "twin reset to the scene's initial state after the time jump", "info")
        except Exception as err:  # noqa: BLE001 - never let a jump callback kill the clock
            self._warn("time_jump_error", f"time jump handling failed: {err}", "error")

    # -------------------------------------------------------- stepping
    def _step_loop(self):
        """The stepping thread: one _on_tick per wake-up; wake-ups that come while a step
        runs fold into the next (Twin.tick catches up with the clock). It wakes on each
        timer tick, on each new pose and, on the wall clock, when the next step falls
        due: a step waits for no timer phase (pose-to-cloud latency about one step)."""
        while True:
            self._tick_due.wait(self._until_due())
            self._tick_due.clear()
            if self._stopping:
                return
            self._on_tick()

    def _until_due(self) -> float | None:
        """Seconds until the twin's next step is due on the wall clock. None (wait for a
        tick) under use_sim_time, where /clock moves time, with no step ahead, or with one
        already overdue: a twin that is behind, or whose step failed, goes at the
        timer's pace, not in a busy loop."""
        if self.get_clock().ros_time_is_active:
            return None
        due = self.twin.next_due()
        wait = None if due is None else due - self._now()
        return wait if wait is not None and wait > 0 else None

    @guarded
    def _on_tick(self):
        twin = self.twin
        now = self._now()  # read the clock outside the lock: jump callbacks take the lock too
        try:
            with self._twin_lock:
                states = twin.tick(now)
        except Exception as err:  # noqa: BLE001 - a model error must not kill the node
            twin.events["step_error"] += 1
            twin.last_rejection = f"step failed: {type(err).__name__}: {err}"
            self._warn("step_error", f"twin step failed: {type(err).__name__}: {err}", "error")
            return
        for state in states:
            self.particles_pub.publish(rc.state_to_cloud(state, self.p["frame_id"], self.p["publish_velocities"]))
        if twin.halted and not self._halt_logged:
            self.get_logger().error(f"{twin.halted}; not publishing until ~/reset or ~/initial_state")
            self._halt_logged = True

    # -------------------------------------------------------- preview
    @guarded
    def _queue_plan(self, msg):
        """Plan subscription: hand the plan to the preview thread (one plan at a time)."""
        try:
            self._plans.put_nowait(msg)
        except queue.Full:
            err = InputRejected("preview_busy", f"preview refused: {PLAN_QUEUE_DEPTH} plans already waiting")
            self._rejected(err)
            self.preview_done_pub.publish(String(data=rc.done_message(ok=False, steps=0, start_stamp=0.0,
                                                                      reason=f"{err.reason}: {err}")))

    def _preview_loop(self):
        while True:
            msg = self._plans.get()
            if msg is None or self._stopping:
                return
            self._on_plan(msg)

    @guarded
    def _on_plan(self, msg):
        twin, frame, with_vel = self.twin, self.p["frame_id"], self.p["publish_velocities"]
        try:
            stamp, points = rc.plan_to_points(msg, twin.gripper_names, frame)
        except InputRejected as err:
            self._rejected(err, twin)
            self.preview_done_pub.publish(String(data=rc.done_message(ok=False, steps=0, start_stamp=0.0,
                                                                      reason=f"{err.reason}: {err}")))
            return
        worker = self._worker if self._worker is not None and self._worker.ready() else None
        try:
            done, refused = run_preview(twin, points, stamp if stamp > 0 else twin.state.time,
                                        self.p["preview_max_steps"], worker,
                                        lambda state, t: self.preview_pub.publish(
                                            rc.state_to_cloud(state, frame, with_vel, stamp=t)))
        except Exception as err:  # noqa: BLE001
            self._warn("preview_error", f"preview failed: {type(err).__name__}: {err}", "error")
            done, refused = dict(ok=False, steps=0, start_stamp=0.0, reason=f"error: {type(err).__name__}: {err}"), None
        if refused is not None:
            self._rejected(refused, twin)
        if worker is not None and not worker.ready():
            self._warn("preview_worker", f"preview worker {worker.state}; previews now run on a node thread", "error")
        self.preview_done_pub.publish(String(data=rc.done_message(**done)))

    # -------------------------------------------------------- diagnostics
    @guarded
    def _publish_diagnostics(self):
        twin = self.twin
        now = self._now()
        status = twin.status(now)
        status.update(checkpoint_path=self.p["checkpoint"], rate_hz_target=self.p["rate_hz"],
                      frame_id=self.p["frame_id"], use_sim_time=self.get_parameter("use_sim_time").value,
                      preview_worker=self._worker_status())
        new_rejections = status["rejected_total"] - self._last_rejected_total
        self._last_rejected_total = status["rejected_total"]
        level, message = diagnostics_summary(status, twin.halted, new_rejections, twin.last_rejection, now)
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [rc.diagnostic_status(f"{self.get_name()}: twin", twin.model_name, level, message, status)]
        self.diag_pub.publish(array)


def _interrupt(signum, _frame):
    signal.signal(signum, signal.SIG_IGN)   # a second signal while shutting down changes nothing
    raise KeyboardInterrupt


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    user_args = argv[:argv.index("--ros-args")] if "--ros-args" in argv else argv
    if "-h" in user_args or "--help" in user_args:
        print(USAGE)
        return 0
    # SIGINT and SIGTERM (what launch and process managers send) end the spin below with
    # KeyboardInterrupt, so the stepping and preview threads stop before the context goes;
    # rclpy's own handlers shut the context down first, and a thread then still inside a
    # publish ended in RCLError tracebacks
    rclpy.init(args=["predictor"] + argv, signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _interrupt)
    node = None
    try:
        node = PredictorNode()
    except StartupError as err:
        print(f"predictor: error: {err}", file=sys.stderr, flush=True)
        rclpy.try_shutdown()
        return 1
    except Exception as err:  # noqa: BLE001 - still one line, never a traceback at start-up
        print(f"predictor: error: start-up failed: {type(err).__name__}: {err}", file=sys.stderr, flush=True)
        rclpy.try_shutdown()
        return 1
    except KeyboardInterrupt:
        rclpy.try_shutdown()
        return 0
    # one executor thread: every callback is short (stepping and previews have threads
    # of their own), and rclpy's MultiThreadedExecutor held the interpreter lock 30 % of
    # the time at 1000 particles while waiting on its pool, slowing the steps
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        executor.shutdown()
        node.close()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
