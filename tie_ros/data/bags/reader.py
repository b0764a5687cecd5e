"""Reading one episode from a rosbag2 folder or a bare .mcap file, in steps: read the
raw messages, choose the scene, decode and order the ground truth, match the poses to
its frames, keep the longest contiguous run, assemble the Episode (see the package
docstring for the rules)."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import Reader

from tie_ros.data.bags.assemble import MatchedFrames, build_episode
from tie_ros.data.bags.inputs import check_pose_topics, pose_plan, scene_of
from tie_ros.data.bags.messages import (POINTCLOUD2, POSEARRAY, POSESTAMPED, SCENE_INFO_KEY, STRING, BagError, TopicNames,
                                   norm_type, typestore)
from tie_ros.data.bags.options import ReadOptions, ReadReport
from tie_ros.data.bags.stamps import contiguous_run, frame_period, match, sorted_unique, stamped
from tie_ros.core.episode import Episode


@dataclass
class RawBag:
    """A bag's messages before decoding, for the topics the reader uses."""
    path: Path
    have: dict[str, set]            # every topic -> its message types
    listing: str                    # the topics and types, for error messages
    items: dict[str, list]          # topic -> [(log ns, CDR bytes)] in bag order
    custom: str | None              # scene info from metadata.yaml custom_data
    types: dict[str, str] = field(init=False)

    def __post_init__(self):
        self.types = {t: next(iter(v)) for t, v in self.have.items()}


def _bag_files(path: Path) -> Path:
    """Check the path's shape; return the path rosbags should open."""
    if not path.exists():
        raise BagError(f"{path}: no such file or folder; pass a rosbag2 folder or a .mcap file")
    if path.is_dir():
        if not (path / "metadata.yaml").is_file():
            mcaps = sorted(p.name for p in path.glob("*.mcap"))
            hint = (f"it holds {', '.join(mcaps[:3])}: pass the .mcap file itself" if mcaps
                    else "pass a bag folder written by ros2 bag record or write_episode_bag, or a .mcap file")
            raise BagError(f"{path}: folder has no metadata.yaml, so it is not a rosbag2 bag; {hint}")
        return path
    if path.suffix != ".mcap":
        raise BagError(f"{path}: not a .mcap file or rosbag2 folder; only MCAP storage is supported")
    return path


def _corrupt(path: Path, err: Exception) -> BagError:
    text = str(err).strip().rstrip(".").replace("\n", " ") or type(err).__name__
    return BagError(f"{path}: cannot read the bag, the .mcap is truncated or corrupt ({text}); "
                    f"re-record it or try `pymcap-cli recover`")


def _check_topics(path: Path, have: dict[str, set], listing: str, topics: TopicNames) -> None:
    if topics.gt not in have:
        raise BagError(f"{path}: ground-truth topic {topics.gt} is not in the bag (topics: {listing}); "
                       f"pass the right name (--gt-topic)")
    for topic, msgtype in ((topics.gt, POINTCLOUD2), (topics.scene_info, STRING)):
        if topic in have and have[topic] != {msgtype}:
            raise BagError(f"{path}: topic {topic} has type {'/'.join(sorted(have[topic]))}, expected {msgtype}; "
                           f"pass the right topic name")


def _read_raw(path: Path, src: Path, topics: TopicNames) -> RawBag:
    """The undecoded messages of the ground truth, the scene info and every pose topic."""
    try:
        reader = Reader(src)
        reader.open()
    except Exception as err:  # ReaderError, FileNotFoundError, struct errors, YAML errors, ...
        raise _corrupt(path, err) from None
    try:
        have: dict[str, set] = {}
        for c in reader.connections:
            have.setdefault(c.topic, set()).add(norm_type(c.msgtype))
        listing = ", ".join(f"{t} ({'/'.join(sorted(v))})" for t, v in sorted(have.items())) or "none"
        _check_topics(path, have, listing, topics)
        wanted = {topics.gt, topics.scene_info} | {t for t, v in have.items() if v & {POSESTAMPED, POSEARRAY}}
        conns = [c for c in reader.connections if c.topic in wanted]
        meta = getattr(getattr(reader, "storage", None), "metadata", None)
        custom = (getattr(meta, "custom", None) or {}).get(SCENE_INFO_KEY)
        raw_items: dict[str, list] = {t: [] for t in wanted}
        try:
            for conn, log_ns, raw in reader.messages(connections=conns):
                raw_items[conn.topic].append((int(log_ns), raw))
        except Exception as err:
            raise _corrupt(path, err) from None
    finally:
        try:
            reader.close()
        except Exception:
            pass
    return RawBag(path, have, listing, raw_items, custom)


def _decode(path, topic: str, msgtype: str, items) -> list:
    ts = typestore()
    out = []
    for log_ns, raw in items:
        try:
            out.append((log_ns, ts.deserialize_cdr(raw, msgtype)))
        except Exception as err:
            raise BagError(f"{path}: a {msgtype} message on {topic} at log time {log_ns / 1e9:.9f} s "
                           f"does not decode ({type(err).__name__}: {err}); the bag is corrupt") from None
    return out


def _scene(raw: RawBag, options: ReadOptions, topics: TopicNames, report: ReadReport):
    """The scene from the scene file, the scene info topic or custom_data (None: no scene)."""
    info_msgs = _decode(raw.path, topics.scene_info, STRING, raw.items.get(topics.scene_info, [])[:1])
    text = info_msgs[0][1].data if info_msgs else raw.custom
    report.scene_info = "topic" if info_msgs else "custom_data" if raw.custom else "absent"
    return scene_of(raw.path, options, text, topics, report)


def _ground_truth(raw: RawBag, topics: TopicNames, report: ReadReport) -> list:
    """The ground-truth clouds (stamp ns, message), sorted and de-duplicated by stamp;
    their raw messages leave `raw`."""
    gt = _decode(raw.path, topics.gt, POINTCLOUD2, raw.items[topics.gt])
    if not gt:
        raise BagError(f"{raw.path}: topic {topics.gt} has no messages; nothing to read")
    del raw.items[topics.gt]
    return sorted_unique(stamped(gt, topics.gt, report), topics.gt, report)


def _stream(raw: RawBag, topic: str, report: ReadReport) -> list:
    """One pose topic's messages (stamp ns, message), sorted and de-duplicated."""
    decoded = _decode(raw.path, topic, raw.types[topic], raw.items.get(topic, []))
    return sorted_unique(stamped(decoded, topic, report), topic, report) if decoded else []


def _first_pose_array(raw: RawBag, scene, topics: TopicNames, nonempty: set):
    """Without a scene the first PoseArray counts the grippers (None: no such message)."""
    if scene is not None or topics.grippers not in nonempty:
        return None
    if raw.types[topics.grippers] != POSEARRAY:
        raise BagError(f"{raw.path}: topic {topics.grippers} has type {raw.types[topics.grippers]}, expected "
                       f"{POSEARRAY}; pass the right topic name")
    return _decode(raw.path, topics.grippers, POSEARRAY, raw.items[topics.grippers][:1])[0][1]


def _matched_inputs(raw: RawBag, scene, topics: TopicNames, frame_ns: np.ndarray, dt_ns: float,
                    report: ReadReport):
    """(container source, gripper sources, topic -> message per frame, frames that have
    every pose) with every pose topic matched to the frames within dt/2."""
    if scene is None and topics.grippers not in raw.have:
        report.notes.append(f"no {topics.grippers}: no grippers")
    nonempty = {t for t, items in raw.items.items() if items and t != topics.scene_info}
    container, grippers = pose_plan(scene, topics, nonempty, _first_pose_array(raw, scene, topics, nonempty))
    check_pose_topics(raw.path, scene, container, grippers, topics, raw.have, nonempty, raw.listing)
    if container.topic is None and scene is None:
        report.notes.append(f"no {topics.container}: container at the origin")
    used = sorted({s.topic for s in [container] + grippers if s.topic})
    tol = dt_ns / 2
    matched = {t: match(frame_ns, _stream(raw, t, report), tol) for t in used}
    keep = np.ones(len(frame_ns), dtype=bool)
    for i in range(len(frame_ns)):
        if any(matched[t][i] is None for t in used):
            keep[i] = False
            report.frames_without_inputs.append(frame_ns[i] / 1e9)
    return container, grippers, matched, keep


def read_episode(path: str | Path, topics: TopicNames = TopicNames(),
                 options: ReadOptions | None = None) -> tuple[Episode, ReadReport]:
    """Read one episode from a rosbag2 folder or a bare .mcap file (see the package docstring)."""
    path = Path(path)
    options = options or ReadOptions()
    report = ReadReport(path=str(path))
    raw = _read_raw(path, _bag_files(path), topics)
    scene = _scene(raw, options, topics, report)
    clouds = _ground_truth(raw, topics, report)
    frame_ns = np.array([s for s, _ in clouds], dtype=np.int64)
    dt = frame_period(path, scene, options, frame_ns, report)
    dt_ns = dt * 1e9
    container, grippers, matched, keep = _matched_inputs(raw, scene, topics, frame_ns, dt_ns, report)
    run = contiguous_run(path, frame_ns, dt_ns, keep, topics.gt, sorted(matched), report)
    frames = MatchedFrames(clouds, frame_ns, run, dt, container, grippers, matched)
    episode = build_episode(path, scene, options, frames, topics, report)
    report.frames, report.particles = episode.num_frames, episode.num_particles
    return episode, report
