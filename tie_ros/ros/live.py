"""Live replay: a bag's inputs go over real ROS 2 topics into a running predictor node
(its own process, found like `ros2 run` finds it), under use_sim_time with /clock
from the bag, and what the node publishes is recorded and scored.

Lock-step: for each frame k the replayer publishes the poses stamped t_k, then
/clock = t_k, and waits for the cloud stamped t_k before going on. The node steps on
its own timer exactly as in deployment; lock-step only keeps the replay from running
ahead of a slow model, so live and offline scores of one bag agree.
"""
from __future__ import annotations

import os
import signal
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tie_ros.core.cloud import unpack_cloud

REPO = Path(__file__).resolve().parents[2]


class LiveError(RuntimeError):
    pass


def predictor_command() -> list[str]:
    """How to start lib/tie_ros/predictor: directly in a sourced workspace (found through the
    ament index, as `ros2 run` does), else through this checkout's install/setup.bash."""
    try:   # ament_index_python only inside a sourced ROS workspace
        from ament_index_python.packages import get_package_prefix
        exe = Path(get_package_prefix("tie_ros")) / "lib" / "tie_ros" / "predictor"
        if exe.is_file():
            return [str(exe)]
    except Exception:  # not sourced: use the colcon install next to the sources
        pass
    setup = REPO / "install" / "setup.bash"
    exe = REPO / "install" / "tie_ros" / "lib" / "tie_ros" / "predictor"
    if not exe.is_file() or not setup.is_file():
        raise LiveError("predictor executable not found: run `make setup` (colcon build) or source install/setup.bash")
    return ["bash", "-c", f'source "{setup}" && exec "$0" "$@"', str(exe)]


@dataclass
class LiveResult:
    positions: np.ndarray          # (T, N, 3) predicted, frame 0 = the bag's initial state
    velocities: np.ndarray
    latency_s: list[float]         # /clock publish -> cloud received, per frame
    wall_s: float                  # frames 1..T after the twin was anchored
    diagnostics: dict = field(default_factory=dict)  # last values the node reported


def _pose(msg_cls, array):
    # rclpy and the ROS messages only where ROS is talked to: evaluate imports this module without ROS
    from geometry_msgs.msg import Point, Quaternion
    return msg_cls(position=Point(x=float(array[0]), y=float(array[1]), z=float(array[2])),
                   orientation=Quaternion(x=float(array[3]), y=float(array[4]), z=float(array[5]), w=float(array[6])))


def ros_arguments(params: dict) -> list[str]:
    """`--ros-args -p NAME:=VALUE ...` for `params` (bools as true/false, as ROS reads them)."""
    argv = ["--ros-args"]
    for key, value in params.items():
        argv += ["-p", f"{key}:={str(value).lower() if isinstance(value, bool) else value}"]
    return argv


def replay_params(bag: str | Path, checkpoint: str, extra_params: dict | None = None) -> dict:
    """The predictor parameters of a replay: the bag as the scene, /clock from the replayer."""
    # a replay sends no plans: no preview worker competing for the CPU while it starts
    return {"checkpoint": str(checkpoint), "scene": str(Path(bag).resolve()), "use_sim_time": True,
            "preview_worker": False, **(extra_params or {})}


def input_messages(episode, k: int, stamps=None) -> tuple:
    """(PoseArray of the grippers, PoseStamped of the container) of frame `k`, stamped
    with its time, in frame "world": what the replayer publishes for that frame."""
    # ROS messages (ros_convert's too) only here: see _pose
    from geometry_msgs.msg import Pose, PoseArray, PoseStamped
    from std_msgs.msg import Header

    from tie_ros.ros.ros_convert import seconds_to_stamp
    stamps = episode.stamps() if stamps is None else stamps
    header = Header(stamp=seconds_to_stamp(stamps[k]), frame_id="world")
    return (PoseArray(header=header, poses=[_pose(Pose, p) for p in episode.gripper_poses[k]]),
            PoseStamped(header=header, pose=_pose(Pose, episode.container_poses[k])))


def frame_of(t: float, t0: float, dt: float, last: int) -> int | None:
    """The frame 0..last a cloud stamped `t` is the state of (within a quarter step), or None."""
    k = int(round((t - t0) / dt))
    return k if 0 <= k <= last and abs(t0 + k * dt - t) < 0.25 * dt else None


def predictor_values(msg) -> dict:
    """key -> value of the predictor's DiagnosticStatus entries in a DiagnosticArray."""
    return {kv.key: kv.value for status in msg.status if "predictor" in status.name for kv in status.values}


def cloud_arrays(clouds: list) -> tuple[np.ndarray, np.ndarray]:
    """(positions (T, N, 3), velocities (T, N, 3), zeros where a cloud has none) of PointCloud2s, float64."""
    positions, velocities = [], []
    for msg in clouds:
        pos, vel, _material = unpack_cloud(msg)
        positions.append(pos.astype(np.float64))
        velocities.append((vel if vel is not None else np.zeros_like(pos)).astype(np.float64))
    return np.stack(positions), np.stack(velocities)


class PredictorSession:
    """A predictor process started with `params`, plus an in-process rclpy node (its own
    Context) to talk to it. spin_until() raises LiveError if the process has died."""

    def __init__(self, params: dict, log_path: Path, name: str = "tie_ros_client"):
        # rclpy only in a session: see _pose
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        argv = predictor_command() + ros_arguments(params)
        env = {**os.environ, "ROS_LOG_DIR": os.environ.get("ROS_LOG_DIR", str(REPO / ".cache" / "ros_log"))}
        env.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None)
        self.log = open(log_path, "w+")
        self.process = subprocess.Popen(argv, env=env, stdout=self.log, stderr=subprocess.STDOUT)
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(f"{name}_{os.getpid()}", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin_until(self, predicate=None, timeout: float = 10.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.process.poll() is not None:
                self.log.seek(0)
                tail = self.log.read().strip().splitlines()[-1:] or ["(no output)"]
                raise LiveError(f"predictor exited with code {self.process.returncode}: {tail[0]}")
            # blocks until a message or the deadline (at most 50 ms between process checks):
            # a 2 ms poll woke this process ~500 times a second and each wake-up preempted
            # whatever ran on that core (the predictor's preview worker)
            self.executor.spin_once(timeout_sec=min(0.05, max(0.0, end - time.monotonic())))
            if predicate is not None and predicate():
                return True
        return False

    def close(self) -> None:
        """SIGINT (as Ctrl-C), then kill if it does not exit within 15 s."""
        import rclpy   # see __init__
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.process.kill()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)
        self.log.close()


def replay(bag: str | Path, checkpoint: str, steps: int | None = None, frame_timeout_s: float = 10.0,
           extra_params: dict | None = None, log_dir: Path | None = None) -> LiveResult:
    # rclpy and the ROS messages (ros_convert's too) only in a replay: see _pose
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseArray, PoseStamped
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import PointCloud2

    from tie_ros.ros.ros_convert import seconds_to_stamp, stamp_to_seconds

    from tie_ros.data.bags import read_episode   # the bag reader too: see evaluate.load_sources
    episode, _ = read_episode(bag)
    last = episode.num_frames - 1 if steps is None else min(steps, episode.num_frames - 1)
    stamps = episode.stamps()
    log_dir = Path(log_dir or tempfile.mkdtemp(prefix="tie_ros_live_"))
    log_dir.mkdir(parents=True, exist_ok=True)
    session = PredictorSession(replay_params(bag, checkpoint, extra_params), log_dir / "predictor.log",
                               "tie_ros_replay")
    node, spin_until = session.node, session.spin_until
    clouds: dict[int, tuple[float, PointCloud2]] = {}
    diagnostics: dict = {}

    def on_cloud(msg):
        k = frame_of(stamp_to_seconds(msg.header.stamp), stamps[0], episode.dt, last)
        if k is not None and k not in clouds:
            clouds[k] = (time.perf_counter(), msg)

    def on_diagnostics(msg):
        diagnostics.update(predictor_values(msg))

    reliable = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(PointCloud2, "/particles", on_cloud, reliable)
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, reliable)
    grippers = node.create_publisher(PoseArray, "/gripper_poses", qos_profile_sensor_data)
    container = node.create_publisher(PoseStamped, "/container_pose", qos_profile_sensor_data)
    clock = node.create_publisher(Clock, "/clock", reliable)

    def publish_inputs(k):
        poses, container_pose = input_messages(episode, k, stamps)
        grippers.publish(poses)
        container.publish(container_pose)

    latency: list[float] = []
    started = time.perf_counter()
    try:
        if not spin_until(lambda: grippers.get_subscription_count() > 0 and clock.get_subscription_count() > 0, 60):
            raise LiveError("predictor did not subscribe to its inputs within 60 s")
        # Anchor the twin: its initial state is the bag's frame 0 at the clock's first time.
        def anchored():
            publish_inputs(0)
            clock.publish(Clock(clock=seconds_to_stamp(stamps[0])))
            return spin_until(lambda: 0 in clouds, 0.2)
        if not spin_until(anchored, 30):
            raise LiveError("predictor published no state for the bag's first frame within 30 s")
        started = time.perf_counter()
        for k in range(1, last + 1):
            publish_inputs(k)
            sent = time.perf_counter()
            clock.publish(Clock(clock=seconds_to_stamp(stamps[k])))
            if not spin_until(lambda: k in clouds, frame_timeout_s):
                raise LiveError(f"no cloud stamped for frame {k} within {frame_timeout_s} s")
            latency.append(clouds[k][0] - sent)
        spin_until(lambda: bool(diagnostics), 2.0)
    finally:
        wall = time.perf_counter() - started
        session.close()
    positions, velocities = cloud_arrays([clouds[k][1] for k in range(last + 1)])
    return LiveResult(positions, velocities, latency, wall, diagnostics)
