"""Turning matched bag messages into an Episode: the clouds' positions, velocities and
labels, the container and gripper poses, and the scene (a description, turned into z up
and metres; or, without one, what the bag has plus ReadOptions)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tie_ros.data.bags.messages import BagError, TopicNames, pose_list
from tie_ros.data.bags.options import ReadOptions, ReadReport
from tie_ros.core.cloud import MATERIAL_FIELDS, CloudError, cloud_field_names, unpack_cloud
from tie_ros.core.episode import MATERIAL_KINDS, BoxShape, Episode, Material
from tie_ros.data.scene_file import IDENTITY, PoseSource, SceneError, convert_box, convert_poses, convert_vectors


@dataclass
class MatchedFrames:
    """The ground truth and the poses matched to its frames, as the reader found them."""
    clouds: list                # (stamp ns, PointCloud2), sorted and de-duplicated
    frame_ns: np.ndarray        # their stamps
    run: np.ndarray             # indices of the frames the episode keeps (one contiguous run)
    dt: float
    container: PoseSource
    grippers: list[PoseSource]
    matched: dict               # pose topic -> its message per frame (None: none within dt/2)


def build_episode(path: Path, scene, options: ReadOptions, frames: MatchedFrames, topics: TopicNames,
                  report: ReadReport) -> Episode:
    """The validated Episode of the frames' run."""
    f = frames
    positions, velocities, mat0 = _cloud_arrays(path, f.clouds, f.frame_ns, f.run, f.dt, scene is None, topics, report)
    cp, gp = _pose_arrays(path, f.container, f.grippers, f.matched, f.frame_ns, f.run, topics)
    start_ns = int(f.frame_ns[f.run[0]])
    if scene is None:
        episode = _legacy_episode(path, options, report, f.dt, positions, velocities, cp, gp, mat0, start_ns)
    else:
        labels = _labels(path, scene, positions.shape[1], f.clouds[f.run[0]][1], mat0, topics)
        if mat0 is not None and scene.particle_material is not None and not np.array_equal(mat0, labels):
            raise BagError(f"{path}: material labels in {topics.gt} differ from the scene info; re-record the bag "
                           f"or pass a scene file (bag2data --scene FILE)")
        episode = _scene_episode(path, scene, options, report, f.dt, positions, velocities, cp, gp, labels,
                                 start_ns, len(f.run))
    try:
        episode.validate()
    except ValueError as err:
        raise BagError(f"{path}: the bag gives an {err}") from None
    return episode


def nn_spacing(pos: np.ndarray) -> float:
    """Median distance from (up to 2000 of) the points to their nearest other point."""
    if len(pos) < 2:
        return 0.0
    pts = pos[np.linspace(0, len(pos) - 1, min(len(pos), 2000)).astype(int)].astype(np.float64)
    best = []
    for a in range(0, len(pts), 256):
        d = np.sum((pts[a:a + 256, None, :] - pos[None, :, :]) ** 2, axis=-1)
        d[d == 0] = np.inf  # the point itself (and exact duplicates)
        best.append(np.sqrt(d.min(axis=1)))
    return float(np.median(np.concatenate(best)))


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


def _pose_at(path, msg, source: PoseSource, what: str, stamp_s: float) -> list[float]:
    if hasattr(msg, "poses"):
        index = source.index or 0
        if index >= len(msg.poses):
            raise BagError(f"{path}: {source.topic} has {len(msg.poses)} pose(s) at t={stamp_s:.6f} s, but {what} "
                           f"takes index {index}; fix the index or the gripper list")
        return pose_list(msg.poses[index])
    return pose_list(msg.pose)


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
        spacing = nn_spacing(positions[0])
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
        spacing = nn_spacing(positions[0])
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
