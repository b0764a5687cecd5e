"""predictor: the tie_ros digital-twin node (`ros2 run tie_ros predictor`).

A thin rclpy shell: it declares the parameters of node_params.PARAMETERS and wires
topics, a service, timers, the clock's jumps and parameter sets to NodeCore (the node
without rclpy: the Twin, the stepping thread, the PreviewService, logs and
diagnostics). No physics, no model code and no bookkeeping here.  Run with --help
for parameters and topics."""
from __future__ import annotations

import functools
import signal
import sys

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

from tie_ros.ros import node_params as params
from tie_ros.ros import ros_convert as rc
from tie_ros.ros.node_core import NodeCore, StartupError
from tie_ros.ros.node_params import LOG_THROTTLE_S, PARAMETERS, PLAN_QUEUE_DEPTH, USAGE  # noqa: F401 (tests)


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
                self.core.callback_failed(method.__name__, err)
            except Exception:  # noqa: BLE001
                print(f"predictor: {method.__name__} failed: {err}", file=sys.stderr)
            if len(args) == 2 and hasattr(args[1], "success"):  # a service: answer anyway
                args[1].success, args[1].message = False, f"{type(err).__name__}: {err}"
                return args[1]
            return None
    return wrapper


def descriptor(spec: params.Param) -> ParameterDescriptor:
    """The rcl ParameterDescriptor of one parameter of the spec: its range or choices."""
    d = ParameterDescriptor(description=spec.description)
    if spec.range and isinstance(spec.default, float):
        d.floating_point_range = [FloatingPointRange(from_value=float(spec.range[0]), to_value=float(spec.range[1]))]
    elif spec.range:
        d.integer_range = [IntegerRange(from_value=int(spec.range[0]), to_value=int(spec.range[1]), step=1)]
    elif spec.choices:
        d.additional_constraints = f"one of: {', '.join(spec.choices)}"
    return d


class PredictorNode(Node):
    """The predictor node; see node_params.USAGE for its interface. Stepping and previews
    run on threads of NodeCore's, so every executor callback is short and one executor
    thread serves them all (see main)."""

    def __init__(self, **kwargs):
        super().__init__(params.NODE_NAME, **kwargs)
        for spec in PARAMETERS.values():
            try:
                self.declare_parameter(spec.name, spec.default, descriptor(spec))
            except Exception as err:  # noqa: BLE001 - rclpy's invalid type / value exceptions
                raise StartupError(f"parameter {spec.name}: {err}") from None
        self.core = NodeCore({name: self.get_parameter(name).value for name in PARAMETERS}, self._now,
                             lambda: self.get_clock().ros_time_is_active, self._log, self._on_tick, self._on_plan)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        sensor = qos_profile_sensor_data
        reliable = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
        self.create_subscription(PoseArray, "gripper_poses", self._on_grippers, sensor)
        self.create_subscription(PoseStamped, "container_pose", self._on_container, sensor)
        self.create_subscription(PointCloud2, "~/initial_state", self._on_initial_state, reliable)
        self.create_subscription(PointCloud2, "~/observed_particles", self._on_observed, sensor)
        self.create_subscription(MultiDOFJointTrajectory, "~/preview/plan", self._queue_plan,
                                 QoSProfile(depth=PLAN_QUEUE_DEPTH, reliability=ReliabilityPolicy.RELIABLE))
        self.particles_pub = self.create_publisher(PointCloud2, "particles", reliable)
        self.preview_pub = self.create_publisher(
            PointCloud2, "~/preview/particles",
            QoSProfile(depth=params.PREVIEW_QUEUE_DEPTH, reliability=ReliabilityPolicy.RELIABLE))
        self.preview_done_pub = self.create_publisher(String, "~/preview/done", QoSProfile(depth=10))
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", QoSProfile(depth=10))
        self.create_service(Trigger, "~/reset", self._on_reset)
        self._timer = self.create_timer(1.0 / self.core.p["rate_hz"], self.core.wake)
        # diagnostics on the steady clock: reported even while a replayed /clock is paused
        self.create_timer(params.DIAGNOSTICS_PERIOD_S, self._publish_diagnostics,
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._jump_handle = self.get_clock().create_jump_callback(
            JumpThreshold(min_forward=None, min_backward=Duration(nanoseconds=-1), on_clock_change=True),
            post_callback=self.core.time_jump)
        self.core.start()
        twin, p = self.core.twin, self.core.p
        self.get_logger().info(
            f"twin ready: model {twin.model_name}, scene {twin.scene_name}, {twin.num_particles} particles, "
            f"{twin.num_grippers} gripper(s), dt {twin.dt:.4g} s, rate {p['rate_hz']:g} Hz, frame {p['frame_id']!r}")

    def close(self) -> None:
        """Stop the stepping and preview threads and the preview worker."""
        self.core.close()

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _log(self, level: str, line: str) -> None:
        # one call site per severity: rclpy refuses a severity change at one call site
        if level == "info":
            self.get_logger().info(line)
        elif level == "error":
            self.get_logger().error(line)
        else:
            self.get_logger().warning(line)

    def _on_set_parameters(self, changes):
        rate = self.core.p["rate_hz"]
        reason = self.core.set_parameters([(c.name, c.value) for c in changes])
        if reason:
            return SetParametersResult(successful=False, reason=reason)
        if self.core.p["rate_hz"] != rate:
            self._timer.cancel()
            self.destroy_timer(self._timer)
            self._timer = self.create_timer(1.0 / self.core.p["rate_hz"], self.core.wake)
        return SetParametersResult(successful=True)

    # -------------------------------------------------------- inputs
    @guarded
    def _on_grippers(self, msg):
        self.core.poses(lambda: rc.pose_array_to_numpy(msg, self.core.p["frame_id"]))

    @guarded
    def _on_container(self, msg):
        self.core.poses(lambda: rc.pose_stamped_to_numpy(msg, self.core.p["frame_id"]), container=True)

    @guarded
    def _on_initial_state(self, msg):
        self.core.initial_state(lambda twin: rc.cloud_to_numpy(msg, self.core.p["frame_id"], twin.max_particles))

    @guarded
    def _on_observed(self, msg):
        self.core.observed(lambda twin: rc.cloud_to_numpy(msg, self.core.p["frame_id"], twin.max_particles,
                                                          "observed_particles", require_material=False))

    @guarded
    def _on_reset(self, request, response):
        response.success, response.message = True, self.core.reset()
        return response

    # -------------------------------------------------------- outputs
    @guarded
    def _on_tick(self):
        """On the stepping thread: step the twin, publish its new states."""
        p = self.core.p
        self.core.step(lambda state: self.particles_pub.publish(
            rc.state_to_cloud(state, p["frame_id"], p["publish_velocities"])))

    @guarded
    def _queue_plan(self, msg):
        """Plan subscription: hand the plan to the preview thread (one plan at a time)."""
        refused = self.core.previews.submit(msg)
        if refused is not None:
            self.preview_done_pub.publish(String(data=rc.done_message(**refused)))

    @guarded
    def _on_plan(self, msg):
        """On the preview thread: roll one plan out, publish its clouds and done message."""
        twin, p = self.core.twin, self.core.p
        frame, with_vel = p["frame_id"], p["publish_velocities"]
        done = self.core.previews.run(twin, lambda: rc.plan_to_points(msg, twin.gripper_names, frame),
                                      p["preview_max_steps"], lambda state, t: self.preview_pub.publish(
                                          rc.state_to_cloud(state, frame, with_vel, stamp=t)))
        self.preview_done_pub.publish(String(data=rc.done_message(**done)))

    @guarded
    def _publish_diagnostics(self):
        model, level, message, values = self.core.diagnostics(self.get_parameter("use_sim_time").value)
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [rc.diagnostic_status(f"{self.get_name()}: twin", model, level, message, values)]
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
