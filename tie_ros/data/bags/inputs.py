"""Where an episode's description comes from: the scene (a scene file, else the bag's
scene info, else none), and for the container and every gripper the topic (or fixed
pose) its pose is read from, checked against the topics the bag holds."""
from __future__ import annotations

from pathlib import Path

from tie_ros.data.bags.messages import POSEARRAY, POSESTAMPED, BagError, TopicNames
from tie_ros.data.bags.options import ReadOptions, ReadReport
from tie_ros.data.scene_file import IDENTITY, PoseSource, SceneError, scene_from_text


def scene_of(path: Path, options: ReadOptions, text: str | None, topics: TopicNames, report: ReadReport):
    """The scene to build the episode from: the scene file, else the bag's scene info, else None."""
    if options.scene is not None:
        if text:
            report.notes.append("the bag's own scene info replaced by the scene file")
        report.scene_info = "file"
        return options.scene
    if not text:
        return None
    try:
        return scene_from_text(text, f"{path}: scene info on {topics.scene_info}")
    except SceneError as err:
        raise BagError(f"{err} (or override it: bag2data --scene FILE, template: bag2data --scene-template)") from None


def pose_plan(scene, topics: TopicNames, nonempty: set, first_poses) -> tuple[PoseSource, list[PoseSource]]:
    """Where the container pose and each gripper pose come from."""
    container = scene.container_pose if scene is not None else None
    if container is None:
        container = PoseSource(topic=topics.container) if topics.container in nonempty else PoseSource(fixed=IDENTITY)
    if scene is not None:
        grippers = [g.pose or PoseSource(topic=topics.grippers, index=k) for k, g in enumerate(scene.grippers)]
    else:
        count = len(first_poses.poses) if first_poses is not None else 0
        grippers = [PoseSource(topic=topics.grippers, index=k) for k in range(count)]
    return container, grippers


def check_pose_topics(path, scene, container: PoseSource, grippers: list[PoseSource], topics, have, nonempty,
                       listing) -> None:
    """BagError naming the fix when a pose is to come from a topic that is missing, empty
    or of another type."""
    if container.topic is None and scene is not None and scene.container_walls and scene.container_pose is None:
        raise BagError(f"{path}: the scene has container walls but topic {topics.container} is missing or empty "
                       f"(topics: {listing}); pass the right name (--container-topic) or give the scene "
                       f"container_pose: {{fixed: [0, 0, 0, 0, 0, 0, 1]}} if the container does not move")
    for what, source in [("container_pose", container)] + [(f"gripper_shapes[{k}].pose", g)
                                                           for k, g in enumerate(grippers)]:
        topic = source.topic
        if topic is None or topic in nonempty:
            continue
        if topic in have and not have[topic] & {POSESTAMPED, POSEARRAY}:
            expected = POSEARRAY if topic == topics.grippers else POSESTAMPED
            raise BagError(f"{path}: topic {topic} has type {'/'.join(sorted(have[topic]))}, expected {expected}; "
                           f"pass the right topic name")
        if topic == topics.grippers:
            raise BagError(f"{path}: the scene has {len(grippers)} gripper(s) but topic {topics.grippers} is "
                           f"missing or empty (topics: {listing}); pass the right name (--gripper-topic)")
        raise BagError(f"{path}: {what}: topic {topic} is {'empty' if topic in have else 'not in the bag'} "
                       f"(topics: {listing}); name the right topic or give a fixed pose")
