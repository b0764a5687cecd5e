"""What the bags hold: default topic names, message types, the ROS2_JAZZY typestore,
conversions between messages and plain numbers, and the one error every bag problem
raises."""
from __future__ import annotations

from dataclasses import dataclass

from rosbags.typesys import Stores, get_typestore

BAG_VERSION = 9  # rosbag2 metadata version on Jazzy
SCENE_INFO_KEY = "tie_ros/scene_info"  # key in metadata.yaml custom_data
FRAME_ID = "world"

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
POSEARRAY = "geometry_msgs/msg/PoseArray"
POSESTAMPED = "geometry_msgs/msg/PoseStamped"
CLOCK = "rosgraph_msgs/msg/Clock"
STRING = "std_msgs/msg/String"

_TYPESTORE = None


class BagError(ValueError):
    """A bag that cannot be written or read; the message is one line."""


def typestore():
    """The ROS2_JAZZY rosbags typestore (created once)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


@dataclass(frozen=True)
class TopicNames:
    gt: str = "/particles_gt"
    grippers: str = "/gripper_poses"
    container: str = "/container_pose"
    clock: str = "/clock"
    scene_info: str = "/tie_ros/scene_info"


def time_msg(ns: int):
    """builtin_interfaces/Time of a time in nanoseconds."""
    time = typestore().types["builtin_interfaces/msg/Time"]
    return time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def pose_msg(p):
    """geometry_msgs/Pose of [x, y, z, qx, qy, qz, qw]."""
    T = typestore().types
    return T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
        orientation=T["geometry_msgs/msg/Quaternion"](x=float(p[3]), y=float(p[4]), z=float(p[5]), w=float(p[6])))


def stamp_ns(stamp) -> int:
    """A message stamp (sec, nanosec) in nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def pose_list(p) -> list[float]:
    """[x, y, z, qx, qy, qz, qw] of a geometry_msgs/Pose."""
    return [p.position.x, p.position.y, p.position.z, p.orientation.x, p.orientation.y, p.orientation.z,
            p.orientation.w]


def norm_type(msgtype: str) -> str:
    """'pkg/Type' -> 'pkg/msg/Type' (bare .mcap files may name types either way)."""
    parts = msgtype.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else msgtype
