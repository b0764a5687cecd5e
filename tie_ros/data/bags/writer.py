"""Writing an Episode as a rosbag2 folder: version 9 (Jazzy), storage mcap, CDR from
the ROS2_JAZZY typestore. The bag is built in a hidden sibling folder and renamed into
place at the end, so a crash never leaves a half bag under the final name."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer

from tie_ros.data.bags.messages import (BAG_VERSION, CLOCK, FRAME_ID, POINTCLOUD2, POSEARRAY, POSESTAMPED, SCENE_INFO_KEY,
                                   STRING, BagError, TopicNames, pose_msg, time_msg, typestore)
from tie_ros.core.cloud import make_cloud
from tie_ros.core.episode import Episode, info_to_json


def _stamp_ns(episode: Episode) -> np.ndarray:
    return np.round(episode.stamps() * 1e9).astype(np.int64)


def episode_messages(episode: Episode, topics: TopicNames = TopicNames()):
    """Yield (topic, msgtype, log time ns, CDR bytes) for an episode, in write order."""
    ts = typestore()
    T = ts.types
    info = info_to_json(episode.info())
    stamps = _stamp_ns(episode)
    for k, ns in enumerate(stamps):
        ns = int(ns)
        header = T["std_msgs/msg/Header"](stamp=time_msg(ns), frame_id=FRAME_ID)
        if k == 0:
            yield topics.scene_info, STRING, ns, ts.serialize_cdr(T[STRING](data=info), STRING)
        yield topics.clock, CLOCK, ns, ts.serialize_cdr(T[CLOCK](clock=time_msg(ns)), CLOCK)
        msg = T[POSESTAMPED](header=header, pose=pose_msg(episode.container_poses[k]))
        yield topics.container, POSESTAMPED, ns, ts.serialize_cdr(msg, POSESTAMPED)
        msg = T[POSEARRAY](header=header, poses=[pose_msg(p) for p in episode.gripper_poses[k]])
        yield topics.grippers, POSEARRAY, ns, ts.serialize_cdr(msg, POSEARRAY)
        msg = make_cloud(T[POINTCLOUD2], T["sensor_msgs/msg/PointField"], header, episode.positions[k],
                         episode.velocities[k], episode.particle_material)
        yield topics.gt, POINTCLOUD2, ns, ts.serialize_cdr(msg, POINTCLOUD2)


def _check_target(episode: Episode, path: Path, overwrite: bool) -> None:
    try:
        episode.validate()
    except ValueError as err:
        raise BagError(f"{path}: refusing to write an {err}") from None
    if path.exists() and not overwrite:
        raise BagError(f"{path}: already exists; pass overwrite=True or choose another path")
    if not path.parent.is_dir():
        raise BagError(f"{path}: parent folder {path.parent} does not exist; create it first")


def _write_messages(episode: Episode, bag: Path, topics: TopicNames) -> None:
    writer = Writer(bag, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
    writer.set_custom_data(SCENE_INFO_KEY, info_to_json(episode.info()))
    writer.open()
    conns = {}
    for topic, msgtype, ns, raw in episode_messages(episode, topics):
        if topic not in conns:
            conns[topic] = writer.add_connection(topic, msgtype, typestore=typestore())
        writer.write(conns[topic], ns, raw)
    writer.close()


def write_episode_bag(episode: Episode, path: str | Path, overwrite: bool = False,
                      topics: TopicNames = TopicNames()) -> Path:
    """Write `episode` as a rosbag2 folder (metadata.yaml + <name>.mcap) at `path`."""
    path = Path(path)
    _check_target(episode, path, overwrite)
    work = path.parent / f".{path.name}.tmp-{os.getpid()}"
    old = path.parent / f".{path.name}.old-{os.getpid()}"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir()
    try:
        bag = work / path.name  # build under the final name so the .mcap is named <name>.mcap
        _write_messages(episode, bag, topics)
        if path.exists():
            path.rename(old)
        bag.rename(path)
        shutil.rmtree(old, ignore_errors=True)
    except BagError:
        raise
    except Exception as err:  # library errors (disk full, permissions, ...)
        raise BagError(f"{path}: writing the bag failed: {type(err).__name__}: {err}") from None
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return path
