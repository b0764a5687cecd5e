"""Shared fixtures: a small synthetic Episode factory."""
from __future__ import annotations

import os
from pathlib import Path

# Caches and logs stay inside the project, whoever runs pytest (make test sets them too).
_CACHE = Path(__file__).resolve().parents[1] / ".cache"
os.environ.setdefault("WARP_CACHE_PATH", str(_CACHE / "warp"))
os.environ.setdefault("ROS_LOG_DIR", str(_CACHE / "ros_log"))
os.environ.setdefault("MPLCONFIGDIR", str(_CACHE / "matplotlib"))
# DDS discovery stays on this host for the test process and everything it starts
# (ros_helpers gives each process its own ROS_DOMAIN_ID)
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from tie_ros.core.episode import BoxShape, Episode, Material


def make_episode(frames: int = 6, particles: int = 40, grippers: int = 2, seed: int = 0,
                 dt: float = 1.0 / 60.0, start_time: float = 1.0, domain: str = "RiceGrip") -> Episode:
    """A deterministic synthetic episode: 2 materials, `grippers` grippers, 2 walls."""
    rng = np.random.default_rng(seed)
    pos0 = rng.uniform(-0.1, 0.1, size=(particles, 3)).astype(np.float32)
    vel = rng.normal(0.0, 0.05, size=(frames, particles, 3)).astype(np.float32)
    positions = (pos0[None] + np.cumsum(vel, axis=0) * dt).astype(np.float32)
    material = (np.arange(particles) % 2).astype(np.int32)
    t = np.arange(frames)
    container = np.zeros((frames, 7))
    container[:, 0] = 0.01 * np.sin(t)
    container[:, 6] = 1.0
    gp = np.zeros((frames, grippers, 7))
    for g in range(grippers):
        gp[:, g, 0] = 0.05 * (g + 1) + 0.001 * t
        gp[:, g, 2] = 0.1
        gp[:, g, 5] = np.sin(0.01 * t)
        gp[:, g, 6] = np.cos(0.01 * t)
    return Episode(
        domain=domain,
        dt=dt,
        materials=[Material("dough", "plastic"), Material("water", "fluid")],
        particle_material=material,
        positions=positions,
        velocities=vel,
        container_poses=container,
        container_walls=[BoxShape("floor", [0.5, 0.5, 0.01], [0.0, 0.0, -0.01, 0.0, 0.0, 0.0, 1.0]),
                         BoxShape("wall_x", [0.01, 0.5, 0.2])],
        gripper_poses=gp,
        gripper_shapes=[BoxShape(f"finger_{g}", [0.01, 0.02, 0.05]) for g in range(grippers)],
        spacing=0.025,
        start_time=start_time,
        meta={"seed": seed, "simulator": "synthetic", "params": {"stiffness": 1.5}},
    )


@pytest.fixture
def episode_factory():
    return make_episode


@pytest.fixture
def episode():
    return make_episode()


# --------------------------------------------------------------- raw bag helpers

def episode_items(episode, topics=None):
    """The episode's messages as a mutable list of [topic, msgtype, log_ns, decoded msg]."""
    from tie_ros.data.bags import TopicNames, episode_messages, typestore
    ts = typestore()
    return [[t, mt, ns, ts.deserialize_cdr(raw, mt)] for t, mt, ns, raw in
            episode_messages(episode, topics or TopicNames())]


def write_raw_bag(path, items, custom=None):
    """A rosbag2 folder (rosbags Writer) from [topic, msgtype, log_ns, msg] items, in list order."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from tie_ros.data.bags import typestore
    ts = typestore()
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    for key, value in (custom or {}).items():
        writer.set_custom_data(key, value)
    writer.open()
    conns = {}
    for topic, msgtype, ns, msg in items:
        if topic not in conns:
            conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
        writer.write(conns[topic], int(ns), ts.serialize_cdr(msg, msgtype))
    writer.close()
    return path


def write_bare_mcap(path, items):
    """A bare .mcap written with mcap-ros2-support's writer (as Foxglove-like tools do)."""
    import dataclasses
    import types

    from mcap_ros2.writer import Writer
    from tie_ros.data.bags import typestore
    ts = typestore()
    with open(path, "wb") as f:
        writer = Writer(f)
        schemas = {}
        for topic, msgtype, ns, msg in items:
            if msgtype not in schemas:
                schemas[msgtype] = writer.register_msgdef(msgtype, ts.generate_msgdef(msgtype, ros_version=2)[0])
            if msgtype == "sensor_msgs/msg/PointCloud2":  # mcap_ros2 wants bytes for uint8[]
                fields = {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg) if f.name != "__msgtype__"}
                fields["data"] = bytes(msg.data)
                msg = types.SimpleNamespace(**fields)
            writer.write_message(topic, schemas[msgtype], msg, log_time=int(ns))
        writer.finish()
    return path


def cloud_msg(ns, positions, velocities=None, material=None, frame_id="world"):
    """A rosbags PointCloud2 of our layout."""
    from tie_ros.data.bags import typestore
    from tie_ros.core.cloud import make_cloud
    T = typestore().types
    header = T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=int(ns) // 10**9, nanosec=int(ns) % 10**9), frame_id=frame_id)
    return make_cloud(T["sensor_msgs/msg/PointCloud2"], T["sensor_msgs/msg/PointField"], header,
                      positions, velocities, material)


def make_dataset(root) -> Path:
    """Four small synthetic episodes written as real bags and converted by bag2data."""
    from tie_ros.data import bag2data
    from tie_ros.data.bags import write_episode_bag
    root = Path(root)
    (root / "bags").mkdir()
    for i in range(4):
        write_episode_bag(make_episode(frames=8, particles=30, seed=i), root / "bags" / f"ep{i}")
    assert bag2data.main([str(root / "bags"), "-o", str(root / "data"), "--no-progress"]) == 0
    return root / "data"


def assert_picture(path, min_bytes: int = 10_000) -> None:
    """A real, non-blank image file."""
    from PIL import Image
    path = Path(path)
    assert path.is_file() and path.stat().st_size > min_bytes, path
    assert np.asarray(Image.open(path).convert("L")).std() > 5, path
