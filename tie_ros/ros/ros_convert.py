"""ROS message <-> numpy for the predictor node (rclpy message classes; no node here).

Everything that raises, raises :class:`tie_ros.runtime.twin_inputs.InputRejected` with a reason key,
so the node reports malformed messages the same way as rejected values.

Conventions
-----------
* A pose is ``[x, y, z, qx, qy, qz, qw]`` (geometry_msgs order), float64.
* Times are float seconds; ``builtin_interfaces/Time`` zero means "not stamped".
* A message whose header.frame_id is non-empty and differs from the node's
  ``frame_id`` is rejected (``frame_mismatch``): the node has no tf2 to transform it.
* Preview plans (trajectory_msgs/MultiDOFJointTrajectory): ``joint_names`` name the
  grippers (the scene's gripper names, or ``gripper_<i>``), each point holds one
  transform per joint in that order; an optional joint named ``container`` carries the
  container pose.  Empty ``joint_names`` means the scene's gripper order.  A zero
  header stamp means "from the twin's current state time".
"""
from __future__ import annotations

import json

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from tie_ros.core.cloud import CloudError, make_cloud, unpack_cloud
from tie_ros.runtime.twin_inputs import CONTAINER_JOINT, InputRejected, PlanPoint


def stamp_to_seconds(stamp) -> float:
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def seconds_to_stamp(t: float) -> Time:
    ns = max(int(round(float(t) * 1e9)), 0)
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def pose_to_array(pose) -> list[float]:
    p, q = pose.position, pose.orientation
    return [p.x, p.y, p.z, q.x, q.y, q.z, q.w]


def transform_to_array(tf) -> list[float]:
    t, q = tf.translation, tf.rotation
    return [t.x, t.y, t.z, q.x, q.y, q.z, q.w]


def check_frame(header, frame_id: str, what: str) -> None:
    if header.frame_id and header.frame_id != frame_id:
        raise InputRejected("frame_mismatch", f"{what}: frame_id {header.frame_id!r} != {frame_id!r} "
                            "(no tf2 here: publish in the twin's frame)")


def pose_array_to_numpy(msg, frame_id: str) -> tuple[float, np.ndarray]:
    """(stamp seconds, poses (G, 7)) of a geometry_msgs/PoseArray."""
    check_frame(msg.header, frame_id, "gripper_poses")
    poses = np.array([pose_to_array(p) for p in msg.poses], dtype=np.float64).reshape(-1, 7)
    return stamp_to_seconds(msg.header.stamp), poses


def pose_stamped_to_numpy(msg, frame_id: str) -> tuple[float, np.ndarray]:
    check_frame(msg.header, frame_id, "container_pose")
    return stamp_to_seconds(msg.header.stamp), np.array(pose_to_array(msg.pose), dtype=np.float64)


def state_to_cloud(state, frame_id: str, with_velocity: bool = True, stamp: float | None = None) -> PointCloud2:
    """PointCloud2 (fields x y z [vx vy vz] material, float32/uint32) of a TwinState;
    header.stamp = the state's time unless `stamp` is given."""
    header = Header(stamp=seconds_to_stamp(state.time if stamp is None else stamp), frame_id=frame_id)
    return make_cloud(PointCloud2, PointField, header, state.positions,
                      state.velocities if with_velocity else None, state.material)


def cloud_to_numpy(msg, frame_id: str, max_points: int, what: str = "initial_state", require_material: bool = True):
    """(stamp, positions, velocities or None, material or None) from an observed PointCloud2."""
    check_frame(msg.header, frame_id, what)
    n = int(msg.width) * int(msg.height)
    if n > max_points:  # before unpacking: never allocate for a huge cloud
        raise InputRejected("too_many_particles", f"{what}: {n} points > max_particles {max_points}")
    try:
        pos, vel, mat = unpack_cloud(msg, require_material=require_material)
    except CloudError as err:
        raise InputRejected("bad_cloud", f"{what}: {err}") from None
    if len(pos) == 0:
        raise InputRejected("empty_cloud", f"{what}: cloud has no points")
    return stamp_to_seconds(msg.header.stamp), pos, vel, mat


def plan_to_points(msg, gripper_names: list[str], frame_id: str) -> tuple[float, list[PlanPoint]]:
    """(plan start stamp seconds (0 = now), plan points) of a MultiDOFJointTrajectory."""
    check_frame(msg.header, frame_id, "preview plan")
    g = len(gripper_names)
    names = list(msg.joint_names)
    if not names:
        names = list(gripper_names)
    aliases = {n: i for i, n in enumerate(gripper_names)}
    aliases.update({f"gripper_{i}": i for i in range(g)})
    index, container_col = [None] * g, None
    for col, name in enumerate(names):
        if name == CONTAINER_JOINT:
            container_col = col
        elif name in aliases and index[aliases[name]] is None:
            index[aliases[name]] = col
        else:
            raise InputRejected("bad_plan", f"preview plan: joint {name!r} is not a gripper of this scene "
                                f"({', '.join(gripper_names) or 'none'}) nor {CONTAINER_JOINT!r}, or is repeated")
    if any(i is None for i in index):
        missing = [gripper_names[k] for k, i in enumerate(index) if i is None]
        raise InputRejected("gripper_count", f"preview plan names no transform for gripper(s) {', '.join(missing)}")
    points = []
    for k, pt in enumerate(msg.points):
        if len(pt.transforms) != len(names):
            raise InputRejected("bad_plan", f"preview plan point {k}: {len(pt.transforms)} transforms for "
                                f"{len(names)} joint(s)")
        tfs = [transform_to_array(tf) for tf in pt.transforms]
        grippers = np.array([tfs[i] for i in index], dtype=np.float64).reshape(g, 7)
        container = None if container_col is None else np.array(tfs[container_col], dtype=np.float64)
        t = float(pt.time_from_start.sec) + 1e-9 * float(pt.time_from_start.nanosec)
        points.append(PlanPoint(t, grippers, container))
    return stamp_to_seconds(msg.header.stamp), points


def done_message(**fields) -> str:
    """JSON text of a ~/preview/done message."""
    return json.dumps(fields, sort_keys=True)


def diagnostic_status(name: str, hardware_id: str, level: str, message: str, values: dict) -> DiagnosticStatus:
    levels = {"ok": DiagnosticStatus.OK, "warn": DiagnosticStatus.WARN, "error": DiagnosticStatus.ERROR,
              "stale": DiagnosticStatus.STALE}
    return DiagnosticStatus(level=levels[level], name=name, message=message, hardware_id=hardware_id,
                            values=[KeyValue(key=str(k), value=str(v)) for k, v in values.items()])
