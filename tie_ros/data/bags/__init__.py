"""Write an :class:`~tie_ros.core.episode.Episode` to a bag and read one back.

Topics (defaults; every name is an option when reading, see :class:`TopicNames`)::

    /gripper_poses        geometry_msgs/msg/PoseArray   one pose per gripper, in order
    /container_pose       geometry_msgs/msg/PoseStamped pose of the container frame
    /clock                rosgraph_msgs/msg/Clock       one per frame (for use_sim_time replay)
    /particles_gt         sensor_msgs/msg/PointCloud2   ground truth, layout in tie_ros.core.cloud
    /tie_ros/scene_info   std_msgs/msg/String           info_to_json(episode.info()), once

Every message has header.stamp = frame time (frame_id "world") and log time = that
stamp in nanoseconds; the scene info is logged at the first frame stamp, before the
frame's other messages.  The scene info JSON is also stored in the bag's
metadata.yaml ``custom_data`` under the key ``tie_ros/scene_info``.

Writing (:func:`write_episode_bag`): a rosbag2 folder, version 9 (Jazzy), storage
mcap, written with rosbags' Writer and CDR from the ROS2_JAZZY typestore.  The bag
is built in a hidden sibling folder and renamed into place at the end, so a crash
never leaves a half bag under the final name.

Reading (:func:`read_episode`) takes a rosbag2 folder or a bare ``.mcap`` file
(Foxglove, mcap-ros2-support, ...), both through rosbags' Reader, decoding with the
ROS2_JAZZY typestore.  Messages are matched by header.stamp, not by arrival order:

* ground-truth clouds define the frames; a gripper/container pose belongs to the
  frame whose stamp is nearest, within dt/2;
* out-of-order messages are sorted by stamp (counted in the report);
* duplicated stamps keep the first message in bag order (counted in the report);
* missing frames (a gap in the stamps, or a frame whose input poses are missing)
  are reported, and the episode is cut to the **longest contiguous run** of frames
  (the earliest such run on a tie).  An Episode has a uniform time grid, so
  splitting would make several episodes from one bag; the report lists the gaps and
  the number of frames dropped so the caller can decide to skip the bag;
* if the cloud has no vx/vy/vz, velocities are central finite differences of the
  positions (``numpy.gradient``) and the report says so;
* if header stamps are all equal (a publisher that does not stamp), log times are
  used instead (noted in the report).

The scene (materials, walls, grippers and where their poses come from, spacing, dt,
up axis, scale) comes from ``options.scene`` (a scene file, :mod:`tie_ros.data.scene_file`)
when given, else from ``/tie_ros/scene_info`` or ``custom_data`` (the same schema, JSON
or YAML text), and is turned into z up and metres.  Pose topics are those the scene
names, by default ``/container_pose`` and element k of ``/gripper_poses``; every one is
matched to the frames as above.

Without any scene the Episode is built from what the bag has plus :class:`ReadOptions`:
dt from the median stamp spacing, materials ``material_<k>`` of kind
``options.material_kind`` (default fluid) from the cloud's material labels (required
then), no container walls, and one zero-size placeholder ``BoxShape`` per gripper (an
Episode needs one shape per gripper pose; pass ``options.gripper_shapes`` for real
ones); spacing from ``options.spacing`` or the median nearest-neighbour distance of
frame 0.  (bag2data refuses such bags unless asked: see its --material-kind.)

Every problem with the input raises :class:`BagError` (a ``ValueError``) with one
line naming the file, the problem and what to do.

Modules: ``messages`` (topics, types, typestore, BagError), ``writer``, ``reader``
(the read in steps) with ``inputs`` (scene and pose sources), ``stamps`` (ordering,
matching, the frame grid) and ``assemble`` (arrays and the Episode), ``options``
(ReadOptions, ReadReport) and ``find`` (find_bags). Import from ``tie_ros.data.bags``.
"""
from __future__ import annotations

from tie_ros.data.bags.find import find_bags
from tie_ros.data.bags.messages import (BAG_VERSION, CLOCK, FRAME_ID, POINTCLOUD2, POSEARRAY, POSESTAMPED, SCENE_INFO_KEY,
                                   STRING, BagError, TopicNames, typestore)
from tie_ros.data.bags.options import ReadOptions, ReadReport
from tie_ros.data.bags.reader import read_episode
from tie_ros.data.bags.writer import episode_messages, write_episode_bag

__all__ = ["BAG_VERSION", "CLOCK", "FRAME_ID", "POINTCLOUD2", "POSEARRAY", "POSESTAMPED", "SCENE_INFO_KEY", "STRING",
           "BagError", "ReadOptions", "ReadReport", "TopicNames", "episode_messages", "find_bags", "read_episode",
           "typestore", "write_episode_bag"]
