"""Helpers for tests that talk to real ROS 2 processes over Fast DDS.

* :func:`claim_domain_id` gives this test process its own ROS_DOMAIN_ID (1..101),
  held by an flock on a file in the machine-wide DOMAIN_LOCKS folder for the process's
  life (the kernel drops it when the process ends, so no lock goes stale), so parallel
  pytest workers, runs and checkouts on this machine never see each other's topics.
* :func:`sourced_env` is the environment after ``source install/setup.bash`` (what a
  user's shell has before ``ros2 run``), with ROS_LOG_DIR under .cache/ and discovery
  kept to this host (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, as conftest sets for
  every test process).
* :func:`executable` finds ``lib/tie_ros/NAME`` via ament_index_python's
  ``get_package_prefix('tie_ros')`` in that environment: the lookup ``ros2 run`` makes.
* :class:`NodeProcess` runs it with ``--ros-args`` and keeps its output in files.
* :class:`Probe` is an in-process rclpy node (own Context) that publishes inputs and
  records what the node under test publishes.
"""
from __future__ import annotations

import fcntl
import os
import signal
import subprocess
import tempfile
import time

import pytest
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CACHE = REPO / ".cache"
# one folder per machine, not per checkout: domain IDs are a machine-wide resource
DOMAIN_LOCKS = Path(tempfile.gettempdir()) / "tie_ros_domain_ids"
_DOMAIN_LOCK = None
_SOURCED: dict | None = None


def claim_domain_id() -> int:
    """A ROS_DOMAIN_ID (1..101) no other process on this machine using this helper
    holds; set in os.environ."""
    global _DOMAIN_LOCK
    if _DOMAIN_LOCK is not None:
        return int(os.environ["ROS_DOMAIN_ID"])
    folder = DOMAIN_LOCKS
    folder.mkdir(parents=True, exist_ok=True)
    try:
        folder.chmod(0o1777)   # other users' test runs take IDs here too (sticky, like /tmp)
    except PermissionError:    # someone else's folder: already shared
        pass
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    start = (os.getpid() + 17 * int("".join(c for c in worker if c.isdigit()) or 0)) % 101
    for k in range(101):
        domain = 1 + (start + k) % 101
        try:   # another user's lock file may not open for us: taken as held
            handle = open(folder / f"{domain}.lock", "a")   # "a": never truncates a holder's note
        except OSError:
            continue
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        handle.truncate(0)
        handle.write(f"{os.getpid()} {REPO}\n")        # who holds it, for a human looking
        handle.flush()
        _DOMAIN_LOCK = handle
        os.environ["ROS_DOMAIN_ID"] = str(domain)
        return domain
    raise RuntimeError("no free ROS_DOMAIN_ID in 1..101")


def sourced_env() -> dict:
    """os.environ as after `source install/setup.bash`, with our domain and log folder."""
    global _SOURCED
    setup = REPO / "install" / "setup.bash"
    if not setup.is_file():
        raise RuntimeError("install/setup.bash missing: run `make setup` (colcon build) first")
    if _SOURCED is None:
        base = {k: v for k, v in os.environ.items() if k not in ("AMENT_PREFIX_PATH", "PYTHONPATH")}
        out = subprocess.run(["bash", "-c", f"source {setup} && env -0"], env=base, cwd="/",
                             capture_output=True, check=True).stdout
        _SOURCED = dict(item.split("=", 1) for item in out.decode().split("\0") if "=" in item)
    env = dict(_SOURCED)
    env["ROS_DOMAIN_ID"] = str(claim_domain_id())
    env["ROS_LOG_DIR"] = str(CACHE / "ros_log")
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONUNBUFFERED"] = "1"
    env.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None)
    return env


def executable(name: str) -> Path:
    """lib/tie_ros/NAME found the way `ros2 run tie_ros NAME` finds it."""
    lookup = subprocess.run(
        [str(REPO / ".venv" / "bin" / "python"), "-c",
         "from ament_index_python.packages import get_package_prefix as p; print(p('tie_ros'))"],
        env=sourced_env(), cwd="/", capture_output=True, text=True, check=True)
    exe = Path(lookup.stdout.strip()) / "lib" / "tie_ros" / name
    if not exe.is_file():
        raise RuntimeError(f"{exe} not installed: run `make setup`")
    return exe


def write_params(path: Path, node: str, params: dict) -> Path:
    """A `node: ros__parameters:` YAML file."""
    import yaml
    path.write_text(yaml.safe_dump({node: {"ros__parameters": params}}))
    return path


class NodeProcess:
    """An installed executable running as its own process, output kept in files."""

    def __init__(self, name: str, workdir: Path, args: list[str] = (), params_file: Path | None = None,
                 ros_args: list[str] = ()):
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        ros = ["--ros-args"] + (["--params-file", str(params_file)] if params_file else []) + list(ros_args)
        self.argv = [str(executable(name)), *args, *(ros if len(ros) > 1 else [])]
        self._out = open(self.workdir / f"{name}.stdout", "w+")
        self._err = open(self.workdir / f"{name}.stderr", "w+")
        self.proc = subprocess.Popen(self.argv, env=sourced_env(), cwd=self.workdir,
                                     stdout=self._out, stderr=self._err)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def output(self) -> str:
        self._out.flush()
        self._err.flush()
        return (self.workdir / self._out.name).read_text() + (self.workdir / self._err.name).read_text()

    def stderr(self) -> str:
        return Path(self._err.name).read_text()

    def wait(self, timeout: float) -> int:
        return self.proc.wait(timeout=timeout)

    def children(self, marker: str) -> list[int]:
        """Pids of this process's child processes whose command line contains `marker`."""
        pids = []
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
                cmdline = (stat.parent / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            except (OSError, ValueError, IndexError):   # gone meanwhile
                continue
            if ppid == self.proc.pid and marker in cmdline:
                pids.append(int(stat.parent.name))
        return pids

    def stop(self, sig=signal.SIGINT, timeout: float = 15.0) -> int:
        """Send `sig` (default SIGINT, like Ctrl-C) and return the exit code."""
        if self.alive():
            self.proc.send_signal(sig)
            try:
                return self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                raise
        return self.proc.returncode


class Probe:
    """A test-side rclpy node with its own Context: publishers for the predictor's
    inputs, recorders for its outputs, service/parameter clients."""

    def __init__(self, target: str = "predictor"):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseArray, PoseStamped
        from rcl_interfaces.srv import SetParameters
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import PointCloud2
        from std_msgs.msg import String
        from std_srvs.srv import Trigger
        from trajectory_msgs.msg import MultiDOFJointTrajectory

        claim_domain_id()
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(f"probe_{os.getpid()}", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        reliable = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        self.particles, self.preview, self.done, self.diagnostics = [], [], [], []
        n = self.node
        n.create_subscription(PointCloud2, "/particles", self.particles.append, reliable)
        n.create_subscription(PointCloud2, f"/{target}/preview/particles", self.preview.append,
                              QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
        n.create_subscription(String, f"/{target}/preview/done", self.done.append, reliable)
        n.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, reliable)
        self.grippers = n.create_publisher(PoseArray, "/gripper_poses", qos_profile_sensor_data)
        self.container = n.create_publisher(PoseStamped, "/container_pose", qos_profile_sensor_data)
        self.initial_state = n.create_publisher(PointCloud2, f"/{target}/initial_state", reliable)
        self.plan = n.create_publisher(MultiDOFJointTrajectory, f"/{target}/preview/plan", reliable)
        self.clock = n.create_publisher(Clock, "/clock", reliable)
        self.reset_client = n.create_client(Trigger, f"/{target}/reset")
        self.param_client = n.create_client(SetParameters, f"/{target}/set_parameters")

    def spin_until(self, predicate, timeout: float = 10.0, step: float = 0.02) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=step)
            if predicate():
                return True
        return bool(predicate())

    def spin_for(self, seconds: float) -> None:
        self.spin_until(lambda: False, timeout=seconds)

    def wait_connected(self, timeout: float = 15.0) -> bool:
        """Every input publisher matched and services up: the node under test is listening."""
        pubs = (self.grippers, self.container, self.initial_state, self.plan)
        return self.spin_until(lambda: all(p.get_subscription_count() > 0 for p in pubs)
                               and self.reset_client.service_is_ready() and self.param_client.service_is_ready(),
                               timeout)

    def call(self, client, request, timeout: float = 15.0):
        future = client.call_async(request)
        self.spin_until(future.done, timeout)
        if not future.done():
            raise TimeoutError(f"service {client.srv_name} did not answer in {timeout} s")
        return future.result()

    def set_parameters(self, **values):
        """SetParameters results, one per value (successful, reason)."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter
        request = SetParameters.Request(parameters=[Parameter(k, value=v).to_parameter_msg()
                                                    for k, v in values.items()])
        return self.call(self.param_client, request).results

    def reset(self):
        from std_srvs.srv import Trigger
        return self.call(self.reset_client, Trigger.Request())

    def latest_diagnostics(self) -> dict:
        """key -> value of the latest predictor DiagnosticStatus (plus 'level', 'message')."""
        for array in reversed(self.diagnostics):
            for status in array.status:
                if "predictor" in status.name:
                    out = {kv.key: kv.value for kv in status.values}
                    out.update(level=int.from_bytes(status.level, "little") if isinstance(status.level, bytes)
                               else int(status.level), message=status.message)
                    return out
        return {}

    def close(self) -> None:
        import rclpy
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


# ---------------------------------------------------------------- a small real model and scene

def save_test_checkpoint(path: Path, episode, seed: int = 0, **model_overrides) -> Path:
    """A real TIE+ model with random weights (outputs meaningless but real), saved with
    as a Checkpoint for the episode's materials and dt."""
    import numpy as np
    import torch

    from tie_ros.models import ModelConfig, build_model
    from tie_ros.sim.checkpoint import Checkpoint

    torch.manual_seed(seed)
    options = dict(radius=0.05, hidden=32, heads=4, blocks=2, ffn=64)
    options.update(model_overrides)
    cfg = ModelConfig(**options)
    model = build_model(cfg, [m.name for m in episode.materials])
    pos, vel = episode.positions.reshape(-1, 3), episode.velocities.reshape(-1, 3)
    acc = np.diff(episode.velocities, axis=0).reshape(-1, 3)
    stats = {"position_mean": pos.mean(0), "position_std": pos.std(0) + 1e-6,
             "velocity_mean": vel.mean(0), "velocity_std": vel.std(0) + 1e-6,
             "acceleration_mean": acc.mean(0) * 0, "acceleration_std": 0.1 * acc.std(0) + 1e-6}
    return Checkpoint.of_model(model, cfg, materials=episode.materials, domain=episode.domain, dt=episode.dt,
                               radius=cfg.radius, spacing=episode.spacing,
                               stats={k: list(map(float, v)) for k, v in stats.items()}).save(path)


def small_scene(particles: int = 100, frames: int = 6):
    """conftest's synthetic episode with a compact container (few kinematic samples), so
    a random-weight model steps in milliseconds."""
    from conftest import make_episode
    from tie_ros.core.episode import BoxShape

    episode = make_episode(frames=frames, particles=particles, grippers=2)
    episode.container_walls = [BoxShape("floor", [0.15, 0.15, 0.01], [0.0, 0.0, -0.12, 0.0, 0.0, 0.0, 1.0])]
    episode.spacing = 0.04
    return episode


def plan_msg(points, names=("finger_0", "finger_1"), stamp_s: float | None = None):
    """A MultiDOFJointTrajectory plan: points are (time_from_start, (G, 7) poses) pairs."""
    from geometry_msgs.msg import Transform
    from trajectory_msgs.msg import MultiDOFJointTrajectory, MultiDOFJointTrajectoryPoint
    msg = MultiDOFJointTrajectory(joint_names=list(names))
    msg.header.frame_id = "world"
    if stamp_s is not None:
        msg.header.stamp.sec, msg.header.stamp.nanosec = int(stamp_s), int(round((stamp_s % 1) * 1e9))
    for t, poses in points:
        pt = MultiDOFJointTrajectoryPoint()
        pt.time_from_start.sec, pt.time_from_start.nanosec = int(t), int(round((t - int(t)) * 1e9))
        for p in poses:
            tf = Transform()
            tf.translation.x, tf.translation.y, tf.translation.z = map(float, p[:3])
            tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = map(float, p[3:])
            pt.transforms.append(tf)
        msg.points.append(pt)
    return msg


def base_params(ckpt, bag, **extra) -> dict:
    """The predictor parameters the process tests start from (a test checkpoint and scene)."""
    params = dict(checkpoint=str(ckpt), scene=str(bag), rate_hz=60.0, frame_id="world", torch_threads=1,
                  input_timeout_s=0.5, preview_max_steps=150, publish_velocities=True)
    params.update(extra)
    return params


@pytest.fixture(scope="module")
def probe():
    """A test-side rclpy node for the module's process tests (import it into the test module)."""
    p = Probe()
    yield p
    p.close()


def scene_files_in(folder):
    """A 100-particle test scene in `folder`: (folder, episode, test checkpoint, scene bag)."""
    from tie_ros.data.bags import write_episode_bag
    episode = small_scene(particles=100)
    ckpt = save_test_checkpoint(folder / "tiny.pt", episode, radius=0.04)
    return folder, episode, ckpt, write_episode_bag(episode, folder / "scene_bag")


def bag_messages(name: str) -> dict[str, list]:
    """topic -> a shipped bag's (bags/NAME) input and truth messages, as rclpy message
    instances in log order."""
    from geometry_msgs.msg import PoseArray, PoseStamped
    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import PointCloud2
    types = {"/gripper_poses": PoseArray, "/container_pose": PoseStamped, "/particles_gt": PointCloud2}
    (path,) = (REPO / "bags" / name).glob("*.mcap")
    out: dict[str, list] = {topic: [] for topic in types}
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(topics=list(types)):
            out[channel.topic].append(deserialize_message(message.data, types[channel.topic]))
    return out
