"""Node benchmark: the predictor as its own process over Fast DDS, in real time.

For each scene size a RiceGrip-like bag (a dough block of N particles between the
scene's two grippers) is written, the predictor is started on it with the given
checkpoint, gripper poses are published at 60 Hz for a few seconds, and we measure:
  - pose -> cloud latency: publish time of the pose stamped t to the arrival of the
    first cloud stamped >= t (the whole path: DDS in, twin step, packing, DDS out);
  - achieved rate: clouds received per second;
  - node step time (its diagnostics);
  - preview: `previews` 100-point plans, one after the other (publish plan ->
    ~/preview/done received), against real time (steps x dt), next to the same rollout
    as often in this process with no node running, timed just before and just after
    (this VM's speed drifts by a third within minutes: the pair shows what the node
    costs). The first plan is the worker's first: a planner's first preview counts too.
    The plans are sent after the pose stream, while the live twin goes on stepping.
"""
from __future__ import annotations

import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Pose, PoseArray, Transform
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header, String
from trajectory_msgs.msg import MultiDOFJointTrajectory, MultiDOFJointTrajectoryPoint

from tie_ros.core.episode import Episode
from tie_ros.data.bags import read_episode, write_episode_bag
from tie_ros.ros.live import PredictorSession, _pose
from tie_ros.ros.ros_convert import seconds_to_stamp, stamp_to_seconds
from tie_ros.runtime.twin_build import build_twin, episode_for_scene
from tie_ros.sim.checkpoint import RuntimeOptions


def block_episode(template, n: int):
    """`template` (an Episode) with its dough replaced by a block of about n particles."""
    s = template.spacing
    p0 = template.positions[0]
    side = max(2, round((n / 2) ** (1 / 3)))
    counts = (2 * side, side, side) if n > 8 else (2, 2, 2)
    grid = np.stack(np.meshgrid(*[np.arange(c) for c in counts], indexing="ij"), -1).reshape(-1, 3)[:n]
    centre = np.array([p0[:, 0].mean(), p0[:, 1].mean(), 0.0])
    block = (grid - (np.array(counts) - 1) / 2 * np.array([1, 1, 0])) * s + centre + [0, 0, 0.5 * s]
    frames = 2
    positions = np.repeat(block[None].astype(np.float32), frames, axis=0)
    return Episode(domain=template.domain, dt=template.dt, materials=template.materials,
                   particle_material=np.zeros(len(block), np.int32), positions=positions,
                   velocities=np.zeros_like(positions), container_poses=template.container_poses[:frames],
                   container_walls=template.container_walls, gripper_poses=template.gripper_poses[:frames],
                   gripper_shapes=template.gripper_shapes, spacing=s, start_time=template.start_time,
                   meta={"benchmark": f"block of {len(block)} particles"})


def alone_rollout(bag: Path, checkpoint: str, precision: str = "auto"):
    """(simulator, start state) of the bag's scene, built in this process as the node
    builds its own: what rollout_alone_ms times."""
    twin = build_twin(checkpoint, str(bag), RuntimeOptions(precision=precision))
    return twin.sim, twin.state


def rollout_alone_ms(sim, start, steps: int, threads: int = 1, repeats: int = 1) -> list[float]:
    """The preview's work with no node around, `repeats` times: `steps` model steps from
    `start`, grippers held at their first poses, in this process (the node's torch
    threads), after a warm-up."""
    before = torch.get_num_threads()
    if threads > 0:
        torch.set_num_threads(threads)

    def roll(n):
        for _ in sim.unroll(start, [start.container_pose] * n, [start.gripper_poses] * n):
            pass
    try:
        with torch.no_grad():
            roll(10)                    # warm-up: buffers, GEMM shapes, caches after the node ran
            times = []
            for _ in range(repeats):
                began = time.perf_counter()
                roll(steps)
                times.append(1000 * (time.perf_counter() - began))
            return times
    finally:
        torch.set_num_threads(before)


class _NodeProbe:
    """The benchmark's end of the DDS link: subscriptions that stamp every cloud,
    preview answer and diagnostic with its arrival time, and the pose and plan
    publishers the node listens to."""

    def __init__(self, session):
        self.session = session
        self.node = node = session.node
        self.clouds: list[tuple[float, float]] = []     # (arrival wall time, cloud stamp)
        self.done: list[tuple[float, str]] = []         # (arrival wall time, preview result JSON)
        self.diag: dict[str, str] = {}                  # latest value of every diagnostic key
        reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        node.create_subscription(PointCloud2, "/particles", lambda m: self.clouds.append(
            (time.perf_counter(), stamp_to_seconds(m.header.stamp))), reliable)
        node.create_subscription(String, "/predictor/preview/done",
                                 lambda m: self.done.append((time.perf_counter(), m.data)), reliable)
        node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: self.diag.update(
            {kv.key: kv.value for st in m.status for kv in st.values}), reliable)
        self.grippers = node.create_publisher(PoseArray, "/gripper_poses", qos_profile_sensor_data)
        self.plan_pub = node.create_publisher(MultiDOFJointTrajectory, "/predictor/preview/plan", reliable)

    def spin(self, seconds: float, until=None):
        return self.session.spin_until(until, seconds)

    def wait_ready(self) -> None:
        """Until the node is connected both ways and streaming, and its preview worker is
        built (that takes the first second or so: measuring before would time the build)."""
        self.spin(60, lambda: self.grippers.get_subscription_count() > 0
                  and self.plan_pub.get_subscription_count() > 0 and len(self.clouds) > 3)
        self.spin(60, lambda: self.diag.get("preview_worker", "starting") != "starting")

    def stream_poses(self, base: np.ndarray, period: float, seconds: float):
        """Publish gripper poses (`base` swaying in x) every `period` s for `seconds` s.
        Returns (clouds received meanwhile, pose -> cloud latencies in s)."""
        sent = []
        start = time.perf_counter()
        k = 0
        while time.perf_counter() - start < seconds:
            now = self.node.get_clock().now()
            poses = base.copy()
            poses[:, 0] += 0.01 * np.sin(k * period) * np.array([1, -1])[: len(poses)]
            header = Header(stamp=now.to_msg(), frame_id="world")
            self.grippers.publish(PoseArray(header=header, poses=[_pose(Pose, p) for p in poses]))
            sent.append((time.perf_counter(), now.nanoseconds * 1e-9))
            k += 1
            self.spin(max(0.0, start + k * period - time.perf_counter()))   # keep to the schedule, not drift
        window = [c for c in self.clouds if c[0] >= start]
        return window, _latencies(sent[5:], window)     # the first few poses meet a stream still settling

    def run_previews(self, base: np.ndarray, dt: float, steps: int, previews: int):
        """Send `previews` plans holding the grippers at `base` for `steps` steps, each after
        the last one's answer. Returns (the node's results, round trips in ms); stops at
        the first plan unanswered within 300 s."""
        points = _hold_plan(base, dt, steps)
        results, round_trips = [], []
        for _ in range(previews):
            self.done.clear()
            sent_plan = time.perf_counter()
            self.plan_pub.publish(MultiDOFJointTrajectory(header=Header(frame_id="world"), points=points))
            self.spin(300, lambda: bool(self.done))
            if not self.done:
                break
            results.append(json.loads(self.done[0][1]))
            round_trips.append(1000 * (self.done[0][0] - sent_plan))
        return results, round_trips


def _latencies(sent: list[tuple[float, float]], clouds: list[tuple[float, float]]) -> list[float]:
    """For each (publish wall time, stamp) pose: seconds until the first cloud stamped at
    or after it arrived after it was sent; poses no such cloud answered are left out."""
    latency = []
    for wall, stamp in sent:
        later = [c[0] for c in clouds if c[1] >= stamp - 1e-6 and c[0] >= wall]
        if later:
            latency.append(later[0] - wall)
    return latency


def _hold_plan(base: np.ndarray, dt: float, steps: int) -> list:
    """`steps` MultiDOFJointTrajectory points dt apart, every gripper held at its `base` pose."""
    points = [MultiDOFJointTrajectoryPoint(
        transforms=[Transform() for _ in base], time_from_start=seconds_to_stamp((i + 1) * dt))
        for i in range(steps)]
    for point in points:
        for tf, pose in zip(point.transforms, base):
            tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in pose[:3])
            tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = (float(v) for v in pose[3:])
    return points


def _diag_float(diag: dict, key: str) -> float | None:
    return float(diag[key]) if key in diag else None


def measure(bag: Path, checkpoint: str, seconds: float, preview_steps: int, log: Path,
            params: dict | None = None, previews: int = 3) -> dict:
    """One row of the benchmark: stream poses to a predictor node on `bag`, then send it
    `previews` plans; the same rollout alone in this process before and after."""
    params = params or {}
    episode, _ = read_episode(bag)
    sim, start_state = alone_rollout(bag, checkpoint, params.get("precision", "auto"))
    threads = int(params.get("torch_threads", 1))
    alone_ms = rollout_alone_ms(sim, start_state, preview_steps, threads, previews)
    session = PredictorSession({"checkpoint": checkpoint, "scene": str(bag), **params}, log, "tie_ros_bench")
    probe = _NodeProbe(session)
    base = episode.gripper_poses[0]
    try:
        probe.wait_ready()
        window, latency = probe.stream_poses(base, episode.dt, seconds)
        results, round_trips = probe.run_previews(base, episode.dt, preview_steps, previews)
        probe.spin(1.5)
    finally:
        session.close()
    # before and after the node: the VM's drift shows in the spread
    alone_ms += rollout_alone_ms(sim, start_state, preview_steps, threads, previews)
    diag = probe.diag
    return {
        "particles": episode.num_particles,
        "latency_ms_median": 1000 * statistics.median(latency) if latency else None,
        "latency_ms_p95": 1000 * float(np.percentile(latency, 95)) if latency else None,
        "achieved_rate_hz": len(window) / seconds,
        "step_time_ms_mean": _diag_float(diag, "step_time_ms_mean"),
        "step_time_ms_median": _diag_float(diag, "step_time_ms_median"),
        "precision": diag.get("precision"),
        "preview_steps": results[0].get("steps") if results else None,
        "preview_ms": [r.get("elapsed_ms") for r in results],
        "preview_round_trip_ms": round_trips,
        "real_time_ms": 1000 * preview_steps * episode.dt,
        "rollout_alone_ms": alone_ms,
        "preview_ran_in": sorted({r.get("ran_in") for r in results}),
    }


def run(sizes=(250, 1000, 4000), checkpoint: str = "rice_grip_tie_plus", template_bag: str = "rice_grip",
        seconds: float = 4.0, preview_steps: int = 100, params: dict | None = None,
        previews: int = 3) -> list[dict]:
    template, _ = episode_for_scene(template_bag)
    folder = Path(tempfile.mkdtemp(prefix="tie_ros_bench_node_"))
    rows = []
    for n in sizes:
        bag = write_episode_bag(block_episode(template, n), folder / f"block_{n}")
        rows.append(measure(Path(bag), checkpoint, seconds, preview_steps, folder / f"predictor_{n}.log", params,
                            previews))
        print(format_row(rows[-1]), flush=True)
    return rows


def _spread(values: list, real_ms: float) -> str:
    """'median ms (min-max), median/real-time x', or n/a."""
    values = [v for v in values if v is not None]
    if not values:
        return "n/a"
    med = statistics.median(values)
    return f"{med:.0f} ms ({min(values):.0f}-{max(values):.0f}), {med / real_ms:.2f}x real time"


def format_row(r: dict) -> str:
    def f(v, spec=".1f"):
        return "n/a" if v is None else format(v, spec)
    real = r["real_time_ms"]
    return (f"{r['particles']:>6} particles | latency {f(r['latency_ms_median'])} ms median, "
            f"{f(r['latency_ms_p95'])} p95 | {f(r['achieved_rate_hz'])} clouds/s | step {f(r['step_time_ms_median'])} ms"
            f" median, {f(r['step_time_ms_mean'])} mean ({r.get('precision')})"
            f" | {len(r['preview_ms'])} previews of {r['preview_steps']} steps ({real:.0f} ms of real time;"
            f" first {f(r['preview_ms'][0] if r['preview_ms'] else None, '.0f')} ms): {_spread(r['preview_ms'], real)}"
            f" in {'/'.join(map(str, r['preview_ran_in']))}; alone, no node: {_spread(r['rollout_alone_ms'], real)}")
