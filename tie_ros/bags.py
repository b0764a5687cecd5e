"""Write an :class:`~tie_ros.episode.Episode` to a bag and read one back.

Topics (defaults; every name is an option when reading, see :class:`TopicNames`)::

    /gripper_poses        geometry_msgs/msg/PoseArray   one pose per gripper, in order
    /container_pose       geometry_msgs/msg/PoseStamped pose of the container frame
    /clock                rosgraph_msgs/msg/Clock       one per frame (for use_sim_time replay)
    /particles_gt         sensor_msgs/msg/PointCloud2   ground truth, layout in tie_ros.cloud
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
up axis, scale) comes from ``options.scene`` (a scene file, :mod:`tie_ros.scene_file`)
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
"""
from __future__ import annotations

import dataclasses
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tie_ros.cloud import MATERIAL_FIELDS, CloudError, cloud_field_names, make_cloud, unpack_cloud
from tie_ros.episode import BoxShape, Episode, Material, MATERIAL_KINDS, info_to_json
from tie_ros.scene_file import (IDENTITY, PoseSource, Scene, SceneError, convert_box, convert_poses, convert_vectors,
                                scene_from_text)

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
        from rosbags.typesys import Stores, get_typestore
        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


@dataclass(frozen=True)
class TopicNames:
    gt: str = "/particles_gt"
    grippers: str = "/gripper_poses"
    container: str = "/container_pose"
    clock: str = "/clock"
    scene_info: str = "/tie_ros/scene_info"


@dataclass
class ReadOptions:
    """`scene` replaces the bag's own scene info; the rest is used only for what a bag
    without any scene cannot tell."""
    domain: str = "unknown"
    material_kind: str = "fluid"           # kind of every material_<k>
    spacing: float | None = None           # None: median nearest-neighbour distance of frame 0
    dt: float | None = None                # None: median spacing of the ground-truth stamps
    gripper_shapes: list[BoxShape] | None = None
    container_walls: list[BoxShape] | None = None
    scene: Scene | None = None             # a scene file (scene_file.load_scene_file): replaces the bag's own


@dataclass
class ReadReport:
    """What read_episode found and did besides plain decoding."""
    path: str
    frames: int = 0
    particles: int = 0
    scene_info: str = "topic"                                # "topic" | "custom_data" | "absent"
    duplicates: dict[str, int] = field(default_factory=dict)  # topic -> messages dropped (same stamp)
    out_of_order: dict[str, int] = field(default_factory=dict)  # topic -> messages older than a predecessor
    gaps: list[tuple[float, float, int]] = field(default_factory=list)  # (stamp before, stamp after, frames missing)
    frames_without_inputs: list[float] = field(default_factory=list)    # stamps of clouds lacking a pose
    dropped_frames: int = 0                                   # frames cut away to keep one contiguous run
    velocities_from_differences: bool = False
    notes: list[str] = field(default_factory=list)

    @property
    def clean(self) -> bool:
        return not (self.duplicates or self.out_of_order or self.gaps or self.frames_without_inputs
                    or self.dropped_frames or self.velocities_from_differences or self.scene_info == "absent")

    def summary(self) -> str:
        parts = [f"{self.frames} frames x {self.particles} particles", f"scene info: {self.scene_info}"]
        if self.duplicates:
            parts.append("duplicates " + ", ".join(f"{t}: {n}" for t, n in self.duplicates.items()))
        if self.out_of_order:
            parts.append("out of order " + ", ".join(f"{t}: {n}" for t, n in self.out_of_order.items()))
        if self.gaps:
            parts.append(f"{len(self.gaps)} gap(s), {sum(g[2] for g in self.gaps)} frame(s) missing")
        if self.frames_without_inputs:
            parts.append(f"{len(self.frames_without_inputs)} frame(s) without input poses")
        if self.dropped_frames:
            parts.append(f"{self.dropped_frames} frame(s) dropped (kept the longest contiguous run)")
        if self.velocities_from_differences:
            parts.append("velocities from finite differences")
        parts.extend(self.notes)
        return "; ".join(parts)


# --------------------------------------------------------------------------- writing

def _stamp_ns(episode: Episode) -> np.ndarray:
    return np.round(episode.stamps() * 1e9).astype(np.int64)


def _time(ns: int):
    return typestore().types["builtin_interfaces/msg/Time"](sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def _pose(p):
    T = typestore().types
    return T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
        orientation=T["geometry_msgs/msg/Quaternion"](x=float(p[3]), y=float(p[4]), z=float(p[5]), w=float(p[6])))


def episode_messages(episode: Episode, topics: TopicNames = TopicNames()):
    """Yield (topic, msgtype, log time ns, CDR bytes) for an episode, in write order."""
    ts = typestore()
    T = ts.types
    info = info_to_json(episode.info())
    stamps = _stamp_ns(episode)
    for k, ns in enumerate(stamps):
        ns = int(ns)
        header = T["std_msgs/msg/Header"](stamp=_time(ns), frame_id=FRAME_ID)
        if k == 0:
            yield topics.scene_info, STRING, ns, ts.serialize_cdr(T[STRING](data=info), STRING)
        yield topics.clock, CLOCK, ns, ts.serialize_cdr(T[CLOCK](clock=_time(ns)), CLOCK)
        msg = T[POSESTAMPED](header=header, pose=_pose(episode.container_poses[k]))
        yield topics.container, POSESTAMPED, ns, ts.serialize_cdr(msg, POSESTAMPED)
        msg = T[POSEARRAY](header=header, poses=[_pose(p) for p in episode.gripper_poses[k]])
        yield topics.grippers, POSEARRAY, ns, ts.serialize_cdr(msg, POSEARRAY)
        msg = make_cloud(T[POINTCLOUD2], T["sensor_msgs/msg/PointField"], header, episode.positions[k],
                         episode.velocities[k], episode.particle_material)
        yield topics.gt, POINTCLOUD2, ns, ts.serialize_cdr(msg, POINTCLOUD2)


def write_episode_bag(episode: Episode, path: str | Path, overwrite: bool = False,
                      topics: TopicNames = TopicNames()) -> Path:
    """Write `episode` as a rosbag2 folder (metadata.yaml + <name>.mcap) at `path`."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    path = Path(path)
    try:
        episode.validate()
    except ValueError as err:
        raise BagError(f"{path}: refusing to write an {err}") from None
    if path.exists() and not overwrite:
        raise BagError(f"{path}: already exists; pass overwrite=True or choose another path")
    if not path.parent.is_dir():
        raise BagError(f"{path}: parent folder {path.parent} does not exist; create it first")
    work = path.parent / f".{path.name}.tmp-{os.getpid()}"
    old = path.parent / f".{path.name}.old-{os.getpid()}"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir()
    try:
        bag = work / path.name  # build under the final name so the .mcap is named <name>.mcap
        writer = Writer(bag, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
        writer.set_custom_data(SCENE_INFO_KEY, info_to_json(episode.info()))
        writer.open()
        conns = {}
        for topic, msgtype, ns, raw in episode_messages(episode, topics):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=typestore())
            writer.write(conns[topic], ns, raw)
        writer.close()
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


# --------------------------------------------------------------------------- reading

def _norm_type(msgtype: str) -> str:
    parts = msgtype.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else msgtype


def _ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _pose_array(p) -> list[float]:
    return [p.position.x, p.position.y, p.position.z, p.orientation.x, p.orientation.y, p.orientation.z,
            p.orientation.w]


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


def _stamps_sorted(items, topic: str, report: ReadReport):
    """items: list of (stamp_ns, payload) in bag order -> sorted, de-duplicated."""
    stamps = np.array([s for s, _ in items], dtype=np.int64)
    if len(stamps) > 1:
        late = int(np.sum(stamps[1:] < np.maximum.accumulate(stamps)[:-1]))
        if late:
            report.out_of_order[topic] = late
    order = np.argsort(stamps, kind="stable")  # stable: the first in bag order comes first
    out, seen = [], set()
    for i in order:
        s = int(stamps[i])
        if s in seen:
            report.duplicates[topic] = report.duplicates.get(topic, 0) + 1
            continue
        seen.add(s)
        out.append(items[i])
    return out


def _match(frame_ns: np.ndarray, items, tol_ns: float):
    """For each frame stamp the payload of the nearest item within tol (or None)."""
    if not items:
        return [None] * len(frame_ns)
    st = np.array([s for s, _ in items], dtype=np.int64)
    idx = np.clip(np.searchsorted(st, frame_ns), 0, len(st) - 1)
    prev = np.clip(idx - 1, 0, len(st) - 1)
    best = np.where(np.abs(st[prev] - frame_ns) < np.abs(st[idx] - frame_ns), prev, idx)
    return [items[b][1] if abs(int(st[b]) - int(f)) <= tol_ns else None for b, f in zip(best, frame_ns)]


def _nn_spacing(pos: np.ndarray) -> float:
    if len(pos) < 2:
        return 0.0
    pts = pos[np.linspace(0, len(pos) - 1, min(len(pos), 2000)).astype(int)].astype(np.float64)
    best = []
    for a in range(0, len(pts), 256):
        d = np.sum((pts[a:a + 256, None, :] - pos[None, :, :]) ** 2, axis=-1)
        d[d == 0] = np.inf  # the point itself (and exact duplicates)
        best.append(np.sqrt(d.min(axis=1)))
    return float(np.median(np.concatenate(best)))


def _scene_of(path: Path, options: ReadOptions, text: str | None, topics: TopicNames, report: ReadReport):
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


def _pose_plan(scene, topics: TopicNames, nonempty: set, first_poses) -> tuple[PoseSource, list[PoseSource]]:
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


def _check_pose_topics(path, scene, container: PoseSource, grippers: list[PoseSource], topics, have, nonempty,
                       listing):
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


def _pose_at(path, msg, source: PoseSource, what: str, stamp_s: float) -> list[float]:
    if hasattr(msg, "poses"):
        index = source.index or 0
        if index >= len(msg.poses):
            raise BagError(f"{path}: {source.topic} has {len(msg.poses)} pose(s) at t={stamp_s:.6f} s, but {what} "
                           f"takes index {index}; fix the index or the gripper list")
        return _pose_array(msg.poses[index])
    return _pose_array(msg.pose)


def _cloud_field(msg, name: str):
    """The cloud with field `name` read as its material label (unpack_cloud's layout handling)."""
    fields = [f for f in msg.fields if f.name not in MATERIAL_FIELDS or f.name == name]
    fields = [dataclasses.replace(f, name="material") if f.name == name else f for f in fields]
    return dataclasses.replace(msg, fields=fields)


def _labels(path, scene, n, first_cloud, mat0, topics) -> np.ndarray:
    where = "" if scene.where.startswith(str(path)) else f"{path}: "   # a scene file: name the bag too
    fields = {}
    for name in scene.fields_needed():
        if name not in cloud_field_names(first_cloud):
            raise BagError(f"{where}{scene.where}: a material selects points by field {name!r} but the cloud on "
                           f"{topics.gt} has fields {', '.join(cloud_field_names(first_cloud))}; name one of those")
        try:
            fields[name] = unpack_cloud(_cloud_field(first_cloud, name), require_material=True)[2]
        except CloudError as err:
            raise BagError(f"{path}: {topics.gt}: field {name!r}: {err}") from None
    try:
        return scene.labels(n, fields, mat0)
    except SceneError as err:
        raise BagError(f"{where}{err}") from None


def _legacy_episode(path, options: ReadOptions, report, dt, positions, velocities, cp, gp, mat0, start_ns):
    """A bag without any scene description: what the bag has plus ReadOptions."""
    if options.material_kind not in MATERIAL_KINDS:
        raise BagError(f"material kind {options.material_kind!r} is not one of {', '.join(MATERIAL_KINDS)}")
    n, n_grippers = positions.shape[1], gp.shape[1]
    labels = mat0 if mat0 is not None else np.zeros(n, dtype=np.int32)
    count = int(labels.max()) + 1 if n else 1
    shapes = options.gripper_shapes
    if shapes is None:
        shapes = [BoxShape(f"gripper_{g}", [0.0, 0.0, 0.0]) for g in range(n_grippers)]
        if n_grippers:
            report.notes.append("gripper shapes unknown: zero-size placeholders")
    elif len(shapes) != n_grippers:
        raise BagError(f"{path}: {len(shapes)} gripper shape(s) given but the bag has {n_grippers} gripper(s)")
    spacing = options.spacing
    if spacing is None:
        spacing = _nn_spacing(positions[0])
        report.notes.append(f"spacing {spacing:.4g} m estimated from frame 0")
    report.notes.append("no scene info: built from the bag and read options")
    return Episode(
        domain=options.domain, dt=dt, materials=[Material(f"material_{i}", options.material_kind)
                                                 for i in range(count)],
        particle_material=labels.astype(np.int32), positions=positions, velocities=velocities,
        container_poses=cp, container_walls=list(options.container_walls or []), gripper_poses=gp,
        gripper_shapes=list(shapes), spacing=float(spacing), start_time=start_ns / 1e9,
        meta={"source": str(path), "scene_info": "absent"})


def _scene_episode(path, scene, options, report, dt, positions, velocities, cp, gp, labels, start_ns, frames):
    """An episode from a scene description, turned into metres and z up."""
    walls, grippers = scene.container_walls, [g.shape for g in scene.grippers]
    spacing = scene.spacing
    if not scene.identity_frame:
        up, s = scene.up_axis, scene.scale
        positions, velocities = convert_vectors(positions, up, s), convert_vectors(velocities, up, s)
        cp, gp = convert_poses(cp, up, s), convert_poses(gp, up, s)
        walls = [convert_box(w, up, s) for w in walls]
        grippers = [convert_box(g, up, s) for g in grippers]
        spacing = spacing * s if spacing is not None else None
        report.notes.append(f"converted to z up, metres (up_axis {up}, scale {s:g})")
    if spacing is None:
        spacing = _nn_spacing(positions[0])
        report.notes.append(f"spacing {spacing:.4g} m estimated from frame 0")
    start_time = scene.start_time if scene.start_time is not None else start_ns / 1e9
    if round(start_time * 1e9) != start_ns:
        start_time = start_ns / 1e9
    if scene.num_frames is not None and scene.num_frames != frames:
        report.notes.append(f"scene info says {scene.num_frames} frames, read {frames}")
    meta = dict(scene.meta) if scene.meta or report.scene_info != "file" else {"scene": scene.where}
    return Episode(
        domain=scene.domain or options.domain, dt=dt, materials=[m.material for m in scene.materials],
        particle_material=labels, positions=positions, velocities=velocities, container_poses=cp,
        container_walls=list(walls), gripper_poses=gp, gripper_shapes=list(grippers), spacing=float(spacing),
        start_time=start_time, meta=meta)


def _read_raw(path: Path, src: Path, topics: TopicNames):
    """-> (topic -> types, listing, topic -> [(log ns, raw)], custom scene info) for the
    ground truth, the scene info and every pose topic."""
    from rosbags.rosbag2 import Reader
    try:
        reader = Reader(src)
        reader.open()
    except Exception as err:  # ReaderError, FileNotFoundError, struct errors, YAML errors, ...
        raise _corrupt(path, err) from None
    try:
        have: dict[str, set] = {}
        for c in reader.connections:
            have.setdefault(c.topic, set()).add(_norm_type(c.msgtype))
        listing = ", ".join(f"{t} ({'/'.join(sorted(v))})" for t, v in sorted(have.items())) or "none"
        if topics.gt not in have:
            raise BagError(f"{path}: ground-truth topic {topics.gt} is not in the bag (topics: {listing}); "
                           f"pass the right name (--gt-topic)")
        for topic, msgtype in ((topics.gt, POINTCLOUD2), (topics.scene_info, STRING)):
            if topic in have and have[topic] != {msgtype}:
                raise BagError(f"{path}: topic {topic} has type {'/'.join(sorted(have[topic]))}, expected {msgtype}; "
                               f"pass the right topic name")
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
    return have, listing, raw_items, custom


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


def read_episode(path: str | Path, topics: TopicNames = TopicNames(),
                 options: ReadOptions | None = None) -> tuple[Episode, ReadReport]:
    """Read one episode from a rosbag2 folder or a bare .mcap file (see module docstring)."""
    path = Path(path)
    options = options or ReadOptions()
    report = ReadReport(path=str(path))
    have, listing, raw_items, custom = _read_raw(path, _bag_files(path), topics)
    types = {t: next(iter(v)) for t, v in have.items()}
    info_msgs = _decode(path, topics.scene_info, STRING, raw_items.get(topics.scene_info, [])[:1])
    text = info_msgs[0][1].data if info_msgs else custom
    report.scene_info = "topic" if info_msgs else "custom_data" if custom else "absent"
    scene = _scene_of(path, options, text, topics, report)

    def stamped(items, what):
        out = [(_ns(m.header.stamp), m) for _, m in items]
        if len(out) > 1 and len({s for s, _ in out}) == 1 and len({ln for ln, _ in items}) > 1:
            report.notes.append(f"{what} header stamps are all equal: used log times")
            out = list(items)
        return out

    def stream(topic):
        decoded = _decode(path, topic, types[topic], raw_items.get(topic, []))
        return _stamps_sorted(stamped(decoded, topic), topic, report) if decoded else []

    # ground truth: stamps
    gt = _decode(path, topics.gt, POINTCLOUD2, raw_items[topics.gt])
    if not gt:
        raise BagError(f"{path}: topic {topics.gt} has no messages; nothing to read")
    del raw_items[topics.gt]
    clouds = _stamps_sorted(stamped(gt, topics.gt), topics.gt, report)
    frame_ns = np.array([s for s, _ in clouds], dtype=np.int64)

    if scene is not None and scene.dt:
        dt = float(scene.dt)
    elif options.dt:
        dt = float(options.dt)
    elif len(frame_ns) > 1:
        dt = float(np.median(np.diff(frame_ns))) / 1e9
        report.notes.append(f"dt {dt:.6g} s inferred from stamps")
    else:
        dt = 1.0
        report.notes.append("one frame only: dt set to 1 s")
    if not dt > 0:
        raise BagError(f"{path}: dt must be positive, got {dt}")
    dt_ns = dt * 1e9

    # inputs matched by stamp
    if scene is None and topics.grippers not in have:
        report.notes.append(f"no {topics.grippers}: no grippers")
    nonempty = {t for t, items in raw_items.items() if items and t != topics.scene_info}
    first = None
    if scene is None and topics.grippers in nonempty:   # without a scene the first PoseArray counts the grippers
        if types[topics.grippers] != POSEARRAY:
            raise BagError(f"{path}: topic {topics.grippers} has type {types[topics.grippers]}, expected "
                           f"{POSEARRAY}; pass the right topic name")
        first = _decode(path, topics.grippers, POSEARRAY, raw_items[topics.grippers][:1])[0][1]
    container, grippers = _pose_plan(scene, topics, nonempty, first)
    _check_pose_topics(path, scene, container, grippers, topics, have, nonempty, listing)
    if container.topic is None and scene is None:
        report.notes.append(f"no {topics.container}: container at the origin")
    used = sorted({s.topic for s in [container] + grippers if s.topic})
    tol = dt_ns / 2
    matched = {t: _match(frame_ns, stream(t), tol) for t in used}
    keep = np.ones(len(frame_ns), dtype=bool)
    for i in range(len(frame_ns)):
        if any(matched[t][i] is None for t in used):
            keep[i] = False
            report.frames_without_inputs.append(frame_ns[i] / 1e9)

    # frame grid, gaps, longest contiguous run
    k = np.round((frame_ns - frame_ns[0]) / dt_ns).astype(np.int64)
    same = np.zeros(len(k), dtype=bool)
    same[1:] = k[1:] == k[:-1]
    if same.any():  # two stamps within one frame period: keep the first
        report.duplicates[topics.gt] = report.duplicates.get(topics.gt, 0) + int(same.sum())
        keep &= ~same
    for i in range(1, len(k)):
        if k[i] - k[i - 1] > 1:
            report.gaps.append((frame_ns[i - 1] / 1e9, frame_ns[i] / 1e9, int(k[i] - k[i - 1] - 1)))
    idx = np.flatnonzero(keep)
    if len(idx) == 0:
        raise BagError(f"{path}: no frame of {topics.gt} has matching input poses within dt/2; "
                       f"check the stamps of {', '.join(used)}")
    runs, start = [], 0
    for j in range(1, len(idx) + 1):
        if j == len(idx) or k[idx[j]] != k[idx[j - 1]] + 1:
            runs.append(idx[start:j])
            start = j
    run = max(runs, key=len)  # max keeps the first of equal-length runs
    report.dropped_frames = int(len(frame_ns) - int(same.sum()) - len(run))

    positions, velocities, mat0 = _cloud_arrays(path, clouds, frame_ns, run, dt, scene is None, topics, report)
    cp, gp = _pose_arrays(path, container, grippers, matched, frame_ns, run, topics)
    start_ns = int(frame_ns[run[0]])
    if scene is None:
        episode = _legacy_episode(path, options, report, dt, positions, velocities, cp, gp, mat0, start_ns)
    else:
        labels = _labels(path, scene, positions.shape[1], clouds[run[0]][1], mat0, topics)
        if mat0 is not None and scene.particle_material is not None and not np.array_equal(mat0, labels):
            raise BagError(f"{path}: material labels in {topics.gt} differ from the scene info; re-record the bag "
                           f"or pass a scene file (bag2data --scene FILE)")
        episode = _scene_episode(path, scene, options, report, dt, positions, velocities, cp, gp, labels,
                                 start_ns, len(run))
    try:
        episode.validate()
    except ValueError as err:
        raise BagError(f"{path}: the bag gives an {err}") from None
    report.frames, report.particles = episode.num_frames, episode.num_particles
    return episode, report


def _cloud_arrays(path, clouds, frame_ns, run, dt, need_material, topics, report):
    """Positions, velocities (differences if the cloud has none) and frame-0 labels of the run."""
    pos_l, vel_l, mat0, n0, has_vel = [], [], None, None, True
    for i in run:
        stamp_s = frame_ns[i] / 1e9
        try:
            p, v, m = unpack_cloud(clouds[i][1], require_material=need_material)
        except CloudError as err:
            hint = ("; without scene info the labels must come from the cloud: describe the materials in a scene "
                    "file instead (bag2data --scene FILE, template: bag2data --scene-template)"
                    if need_material and "material" in str(err) else "")
            raise BagError(f"{path}: {topics.gt} at t={stamp_s:.6f} s: {err}{hint}") from None
        if n0 is None:
            n0 = len(p)
        elif len(p) != n0:
            raise BagError(f"{path}: inconsistent particle counts: {topics.gt} has {len(p)} points at "
                           f"t={stamp_s:.6f} s but {n0} in the first frame; the model needs a fixed particle set")
        if not np.isfinite(p).all() or (v is not None and not np.isfinite(v).all()):
            raise BagError(f"{path}: {topics.gt} at t={stamp_s:.6f} s holds NaN or inf values; "
                           f"re-record or drop this bag")
        if m is not None:
            if mat0 is None:
                mat0 = m
            elif not np.array_equal(m, mat0):
                raise BagError(f"{path}: material labels change between frames (t={stamp_s:.6f} s); "
                               f"particles must keep their material")
        has_vel &= v is not None
        pos_l.append(p)
        vel_l.append(v)
    positions = np.stack(pos_l).astype(np.float32)
    if has_vel:
        velocities = np.stack(vel_l).astype(np.float32)
    else:
        report.velocities_from_differences = True
        velocities = (np.gradient(positions, dt, axis=0) if len(positions) > 1
                      else np.zeros_like(positions)).astype(np.float32)
    return positions, velocities, mat0


def _pose_arrays(path, container: PoseSource, grippers: list[PoseSource], matched, frame_ns, run, topics):
    """(T, 7) container and (T, G, 7) gripper poses of the run."""
    cp = np.tile(np.asarray(container.fixed or IDENTITY, dtype=np.float64), (len(run), 1))
    gp = np.zeros((len(run), len(grippers), 7))
    for g, source in enumerate(grippers):
        gp[:, g] = source.fixed or IDENTITY
    for j, i in enumerate(run):
        stamp_s = frame_ns[i] / 1e9
        if container.topic:
            cp[j] = _pose_at(path, matched[container.topic][i], container, "container_pose", stamp_s)
        for g, source in enumerate(grippers):
            if source.topic:
                msg = matched[source.topic][i]
                if source.topic == topics.grippers and hasattr(msg, "poses") and len(msg.poses) != len(grippers) \
                        and all(s.topic == topics.grippers for s in grippers):
                    raise BagError(f"{path}: {topics.grippers} has {len(msg.poses)} pose(s) at t={stamp_s:.6f} s, "
                                   f"expected {len(grippers)} (one per gripper)")
                gp[j, g] = _pose_at(path, msg, source, f"gripper_shapes[{g}]", stamp_s)
    if not (np.isfinite(gp).all() and np.isfinite(cp).all()):
        raise BagError(f"{path}: {topics.grippers} or {topics.container} holds NaN or inf values; "
                       f"re-record or drop this bag")
    return cp, gp


# --------------------------------------------------------------------------- finding bags

def _is_bag(path: Path) -> bool:
    return (path.is_dir() and ((path / "metadata.yaml").is_file() or any(path.glob("*.mcap")))) or \
        (path.is_file() and path.suffix == ".mcap")


def _bags_below(folder: Path, depth: int = 2) -> list[Path]:
    """The bags in `folder` and, `depth` levels down, in its sub-folders that are not
    bags themselves (e.g. train/ valid/ test/), sorted by path."""
    found = []
    for p in sorted(folder.iterdir()):
        if p.name.startswith("."):
            continue
        if _is_bag(p):
            found.append(p)
        elif p.is_dir() and depth > 1:
            found += _bags_below(p, depth - 1)
    return found


def find_bags(inputs, problems: list[str] | None = None) -> list[Path]:
    """Resolve inputs to bag paths, in order, without duplicates.

    Each input is a bag (rosbag2 folder or .mcap file), a folder of bags (its
    sub-folders holding metadata.yaml or .mcap files, and its .mcap files, sorted by
    name; and those in its sub-folders that are no bags, such as train/ valid/ test/)
    or a glob pattern.  An input that yields no bag raises BagError, or, when
    `problems` is a list, appends the error line there and goes on.
    """
    import glob as globlib
    found: list[Path] = []
    seen: set[Path] = set()

    def fail(line: str):
        if problems is None:
            raise BagError(line)
        problems.append(line)

    for item in inputs:
        item = str(item)
        paths: list[Path] = []
        if any(ch in item for ch in "*?["):
            matches = [Path(m) for m in sorted(globlib.glob(item))]
            paths = [m for m in matches if _is_bag(m)]
            if not paths:
                fail(f"{item}: the pattern matches no bag ({len(matches)} match(es), none a bag folder or .mcap)")
        else:
            path = Path(item)
            if not path.exists():
                fail(f"{path}: no such file or folder; pass a rosbag2 folder, a .mcap file or a folder of bags")
                continue
            if path.is_file() or (path / "metadata.yaml").is_file():
                paths = [path]  # read_episode says what is wrong with it
            else:
                paths = _bags_below(path)
                if not paths:
                    fail(f"{path}: folder holds no bag (no metadata.yaml, no .mcap, no bag sub-folders)")
        for p in paths:
            if p.resolve() not in seen:
                seen.add(p.resolve())
                found.append(p)
    return found
