#!/usr/bin/env python3
"""flex_to_bags: DPI-Net-format FleX episodes -> rosbag2 MCAP bags + one scene file.

    .venv/bin/python scripts/flex_to_bags.py SRC --domain BoxBath -o OUT [--spacing 0.05]

SRC is a folder of episode folders (0/, 1/, ... each holding 0.h5 ... T-1.h5), or a
DPI-Net data root whose train/ valid/ (test/) folders hold them; the split folders
are kept under OUT, so `bag2data OUT --split-by-folder --scene OUT/scene.yaml` keeps
DPI-Net's split.  The bags hold what a recorder of the FleX run would have seen, in
FleX's own frame (y up): /particles_gt (x y z vx vy vz), /gripper_poses (the shapes,
in file order) and /clock, and no scene info: OUT/scene.yaml says what they are (the
materials by index range, the walls, the shapes' boxes, spacing, dt, up_axis y), and
bag2data turns it all into z up.  docs/flex.md is the whole recipe.

Per frame file (DPI-Net's data.py): `positions` and `velocities` (N, 3); BoxBath also
`clusters` (its last axis counts the rigid particles, which come first); FluidShake and
RiceGrip append one row per shape (its centre) to `positions`, have `shape_quats`
(n_shapes, 4; qx qy qz qw) and `scene_params`; RiceGrip rows are 6 wide (rest position,
then position).  The container comes from `walls.h5` beside the episodes (dataset
`planes`, (K, 4) FleX planes n.x + w >= 0 inside, axis-aligned); without it only FleX's
ground plane y = 0 is a wall.  stat.h5 is not needed: bag2data computes its own.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

DOMAINS = ("BoxBath", "FluidFall", "FluidShake", "RiceGrip")
SPLITS = ("train", "valid", "test")
# DPI-Net's scene constants (utils.calc_box_init_FluidShake, data.gen_PyFleX RiceGrip)
SHAKE_HEIGHT, SHAKE_BORDER = 1.0, 0.025
RICE_GRIPPER_HALF = [0.15, 0.8, 0.15]


class FlexError(ValueError):
    """One line: which file, what is wrong, what to do."""


def parse_args(argv):
    p = argparse.ArgumentParser(prog="flex_to_bags", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("source", type=Path, help="folder of DPI-Net episode folders, or a root with train/ valid/")
    p.add_argument("-o", "--output", type=Path, required=True, help="folder for the bags and scene.yaml")
    p.add_argument("--domain", required=True, choices=DOMAINS)
    p.add_argument("--spacing", type=float, default=None,
                   help="particle spacing in FleX units (default: median neighbour distance of the first frame; "
                        "DPI-Net BoxBath: 0.05)")
    p.add_argument("--dt", type=float, default=1 / 60, help="seconds per frame (default 1/60, DPI-Net's)")
    p.add_argument("--walls", type=Path, default=None, help="walls.h5 (default: beside the episodes, if there)")
    p.add_argument("--episodes", type=int, default=0, help="convert at most this many per split (0: all)")
    p.add_argument("--force", action="store_true", help="replace bags and scene.yaml that exist")
    return p.parse_args(argv)


# --------------------------------------------------------------------------- reading

def episode_folders(source: Path) -> dict[str, list[Path]]:
    """split ('' when none) -> episode folders, in numeric order."""
    def episodes(folder):
        found = [p for p in folder.iterdir() if p.is_dir() and (p / "0.h5").is_file()]
        return sorted(found, key=lambda p: (not p.name.isdigit(), int(p.name) if p.name.isdigit() else 0, p.name))
    if not source.is_dir():
        raise FlexError(f"{source}: no such folder; pass the folder that holds the episode folders (0/, 1/, ...)")
    splits = {s: episodes(source / s) for s in SPLITS if (source / s).is_dir()}
    splits = {s: e for s, e in splits.items() if e} or {"": episodes(source)}
    if not any(splits.values()):
        raise FlexError(f"{source}: no episode folder (a folder with 0.h5) here or in train/ valid/ test/; "
                        f"pass DPI-Net's data folder, e.g. data/data_BoxBath")
    return splits


def read_frames(folder: Path) -> list[dict]:
    import h5py
    files = sorted((p for p in folder.glob("*.h5") if p.stem.isdigit()), key=lambda p: int(p.stem))
    if [int(p.stem) for p in files] != list(range(len(files))):
        raise FlexError(f"{folder}: frame files are not 0.h5 .. {len(files) - 1}.h5 without gaps; "
                        f"re-copy the episode or drop it")
    frames = []
    for f in files:
        try:
            with h5py.File(f, "r") as h5:
                frames.append({k: np.asarray(h5[k]) for k in h5.keys()})
        except OSError as err:
            raise FlexError(f"{f}: not a readable HDF5 file ({err}); re-copy it") from None
        for key in ("positions", "velocities"):
            if key not in frames[-1]:
                raise FlexError(f"{f}: no dataset {key!r} (has {', '.join(frames[-1]) or 'none'}); "
                                f"is this a DPI-Net episode?")
    if len(frames) < 2:
        raise FlexError(f"{folder}: {len(frames)} frame(s); an episode needs at least 2")
    return frames


def split_rows(frames: list[dict], domain: str, where: Path):
    """-> positions (T, N, 3), velocities (T, N, 3), shape poses (T, S, 7) in FleX's frame."""
    pos = np.stack([f["positions"] for f in frames]).astype(np.float64)
    vel = np.stack([f["velocities"] for f in frames]).astype(np.float64)
    if domain in ("FluidShake", "RiceGrip"):
        if "shape_quats" not in frames[0]:
            raise FlexError(f"{where}: {domain} frames need 'shape_quats'; is --domain right?")
        quats = np.stack([f["shape_quats"] for f in frames]).astype(np.float64)
        n_shapes = quats.shape[1]
        centres = pos[:, -n_shapes:, :3]
        pos, vel = pos[:, :-n_shapes], vel[:, :-n_shapes]
        if domain == "RiceGrip":   # rows: rest position, then position
            pos, vel = pos[..., 3:6], vel[..., 3:6]
        shapes = np.concatenate([centres, quats], axis=-1)
    else:
        shapes = np.zeros((len(frames), 0, 7))
    if pos.shape[-1] != 3:
        raise FlexError(f"{where}: positions have {pos.shape[-1]} columns, expected 3 for {domain}; "
                        f"is --domain right?")
    return pos.astype(np.float32), vel.astype(np.float32), shapes


def read_planes(path: Path) -> np.ndarray:
    import h5py
    try:
        with h5py.File(path, "r") as h5:
            name = "planes" if "planes" in h5 else next(iter(h5.keys()), None)
            planes = np.asarray(h5[name], dtype=np.float64) if name else np.zeros((0, 4))
    except OSError as err:
        raise FlexError(f"{path}: not a readable HDF5 file ({err})") from None
    if planes.ndim != 2 or planes.shape[1] != 4:
        raise FlexError(f"{path}: planes have shape {planes.shape}, expected (K, 4) rows nx ny nz w")
    return planes


# --------------------------------------------------------------------------- scene

def box(name, lower, upper) -> dict:
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    centre, half = (lower + upper) / 2, (upper - lower) / 2
    return {"name": name, "half_extents": [round(float(h), 6) for h in half],
            "offset": [round(float(c), 6) for c in centre] + [0.0, 0.0, 0.0, 1.0]}


def walls_from_planes(planes: np.ndarray, top: float, thickness: float, where: str) -> list[dict]:
    """Axis-aligned FleX planes -> solid boxes just outside them; open sides end at `top`
    (up) or at the other walls' outer faces."""
    lower, upper = np.full(3, -np.inf), np.full(3, np.inf)
    faces = []
    for k, (*normal, w) in enumerate(planes):
        normal = np.asarray(normal)
        axis = int(np.argmax(np.abs(normal)))
        if abs(abs(normal[axis]) - 1) > 1e-6 or np.sum(np.abs(normal) > 1e-6) != 1:
            raise FlexError(f"{where}: plane {k} ({normal}) is not axis-aligned; give the walls in the scene file "
                            f"by hand (container_walls)")
        sign = np.sign(normal[axis])
        at = -w / normal[axis]
        faces.append((axis, sign, at))
        if sign > 0:
            lower[axis] = max(lower[axis], at)
        else:
            upper[axis] = min(upper[axis], at)
    upper[1] = min(upper[1], top)
    outer_lo, outer_hi = lower - thickness, upper + thickness
    names = {(1, 1): "floor", (0, 1): "left", (0, -1): "right", (2, 1): "back", (2, -1): "front", (1, -1): "ceiling"}
    walls = []
    for axis, sign, at in faces:
        lo, hi = outer_lo.copy(), outer_hi.copy()
        lo[axis], hi[axis] = (at - thickness, at) if sign > 0 else (at, at + thickness)
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise FlexError(f"{where}: the planes leave the container open sideways; give the walls in the "
                            f"scene file by hand (container_walls)")
        walls.append(box(names.get((axis, int(sign)), f"wall_{len(walls)}"), lo, hi))
    return walls


def ground(extent_lo, extent_hi, thickness) -> list[dict]:
    """FleX's default ground plane y = 0 as a slab under everything the particles reach."""
    lo = np.array([extent_lo[0] - thickness, -thickness, extent_lo[2] - thickness])
    hi = np.array([extent_hi[0] + thickness, 0.0, extent_hi[2] + thickness])
    return [box("floor", lo, hi)]


def shape_boxes(domain: str, params: list[np.ndarray], n_shapes: int) -> list[dict]:
    """The kinematic shapes' boxes (DPI-Net's constants; FluidShake's floor and back/front
    walls at the longest box over the episodes: they reach past the side walls, which
    bound the water)."""
    if domain == "RiceGrip":
        return [{"name": f"gripper_{k}", "half_extents": RICE_GRIPPER_HALF, "pose": {"topic": "/gripper_poses",
                                                                                    "index": k}}
                for k in range(n_shapes)]
    dis_x = max(float(p[6]) for p in params)
    dis_z = float(params[0][7])
    h, b = SHAKE_HEIGHT, SHAKE_BORDER
    halves = [[dis_x / 2, b / 2, dis_z / 2], [b / 2, (h + b) / 2, dis_z / 2], [b / 2, (h + b) / 2, dis_z / 2],
              [(dis_x + 2 * b) / 2, (h + b) / 2, b / 2], [(dis_x + 2 * b) / 2, (h + b) / 2, b / 2]]
    names = ["floor", "wall_left", "wall_right", "wall_back", "wall_front"]
    return [{"name": names[k], "half_extents": [round(v, 6) for v in halves[k]],
             "pose": {"topic": "/gripper_poses", "index": k}} for k in range(n_shapes)]


def materials(domain: str, n_rigid: int) -> list[dict]:
    if domain == "BoxBath":
        return [{"name": "water", "kind": "fluid", "indices": "rest"},
                {"name": "rigid", "kind": "rigid", "indices": f"0:{n_rigid}"}]
    if domain == "RiceGrip":
        return [{"name": "dough", "kind": "plastic", "indices": "rest"}]
    return [{"name": "water", "kind": "fluid", "indices": "rest"}]


# --------------------------------------------------------------------------- writing

def write_bag(path: Path, positions, velocities, shapes, dt: float, start: float = 1.0) -> None:
    """A rosbag2 MCAP folder with the clouds, the shapes' poses and /clock (no scene info)."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    from tie_ros.data.bags.messages import (BAG_VERSION, CLOCK, FRAME_ID, POINTCLOUD2, POSEARRAY, pose_msg, time_msg,
                                       typestore)
    from tie_ros.core.cloud import make_cloud
    ts = typestore()
    T = ts.types
    work = path.parent / f".{path.name}.tmp-{os.getpid()}"
    shutil.rmtree(work, ignore_errors=True)
    writer = Writer(work, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    topics = [("/clock", CLOCK), ("/particles_gt", POINTCLOUD2)] + \
        ([("/gripper_poses", POSEARRAY)] if shapes.shape[1] else [])
    conns = {t: writer.add_connection(t, m, typestore=ts) for t, m in topics}
    for k in range(len(positions)):
        ns = int(round((start + k * dt) * 1e9))
        header = T["std_msgs/msg/Header"](stamp=time_msg(ns), frame_id=FRAME_ID)
        writer.write(conns["/clock"], ns, ts.serialize_cdr(T[CLOCK](clock=time_msg(ns)), CLOCK))
        if shapes.shape[1]:
            msg = T[POSEARRAY](header=header, poses=[pose_msg(p) for p in shapes[k]])
            writer.write(conns["/gripper_poses"], ns, ts.serialize_cdr(msg, POSEARRAY))
        cloud = make_cloud(T[POINTCLOUD2], T["sensor_msgs/msg/PointField"], header, positions[k], velocities[k])
        writer.write(conns["/particles_gt"], ns, ts.serialize_cdr(cloud, POINTCLOUD2))
    writer.close()
    shutil.rmtree(path, ignore_errors=True)
    work.rename(path)


def estimate_spacing(points: np.ndarray) -> float:
    from tie_ros.data.bags.assemble import nn_spacing
    return nn_spacing(points.astype(np.float32))


def scene_text(domain, dt, spacing, mats, walls, grippers, source) -> str:
    import yaml
    scene = {"version": 1, "domain": domain, "dt": dt, "spacing": round(float(spacing), 6), "up_axis": "y",
             "scale": 1.0, "materials": mats, "container_pose": {"fixed": [0, 0, 0, 0, 0, 0, 1]},
             "container_walls": walls, "gripper_shapes": grippers,
             "meta": {"source": str(source), "converter": "scripts/flex_to_bags.py"}}
    head = (f"# written by scripts/flex_to_bags.py from {source} (DPI-Net {domain}); FleX units and frame (y up):\n"
            f"# bag2data turns them into z up. Edit freely: bag2data --scene-template lists every key.\n")
    return head + yaml.safe_dump(scene, sort_keys=False, default_flow_style=None, width=110)


def convert(args) -> list[str]:
    splits = episode_folders(args.source)
    args.output.mkdir(parents=True, exist_ok=True)
    scene_path = args.output / "scene.yaml"
    if scene_path.exists() and not args.force:
        raise FlexError(f"{scene_path} exists; pass --force to replace it and the bags")
    lines, params, n_rigid, n_shapes = [], [], None, 0
    lo, hi, spacing = np.full(3, np.inf), np.full(3, -np.inf), args.spacing
    for split, folders in splits.items():
        for folder in folders[: args.episodes or None]:
            frames = read_frames(folder)
            pos, vel, shapes = split_rows(frames, args.domain, folder)
            if args.domain == "BoxBath":
                rigid = int(np.asarray(frames[0].get("clusters", np.zeros((1, 1, 1, 0)))).shape[-1])
                if n_rigid is not None and rigid != n_rigid:
                    raise FlexError(f"{folder}: {rigid} rigid particles, the first episode has {n_rigid}; "
                                    f"convert them into separate folders")
                n_rigid = rigid
            if "scene_params" in frames[0]:
                params.append(np.asarray(frames[0]["scene_params"], dtype=np.float64).reshape(-1))
            n_shapes = shapes.shape[1]
            if spacing is None:
                spacing = estimate_spacing(pos[0])
                lines.append(f"flex_to_bags: spacing {spacing:.4g} (FleX units) estimated from {folder}/0.h5")
            lo, hi = np.minimum(lo, pos.reshape(-1, 3).min(0)), np.maximum(hi, pos.reshape(-1, 3).max(0))
            bag = args.output / split / f"{args.domain.lower()}_{re.sub(r'[^A-Za-z0-9_]+', '_', folder.name)}"
            if bag.exists() and not args.force:
                raise FlexError(f"{bag} exists; pass --force to replace it")
            bag.parent.mkdir(parents=True, exist_ok=True)
            write_bag(bag, pos, vel, shapes, args.dt)
            lines.append(f"flex_to_bags: {folder} -> {bag} ({len(pos)} frames, {pos.shape[1]} particles, "
                         f"{n_shapes} shapes)")
    thickness = 2 * spacing
    walls_path = args.walls or next((p for p in (args.source / "walls.h5", args.source.parent / "walls.h5")
                                     if p.is_file()), None)
    if args.domain == "FluidShake":
        walls = []   # its walls move: they are the shapes
    elif walls_path is not None:
        walls = walls_from_planes(read_planes(walls_path), hi[1] + 4 * spacing, thickness, str(walls_path))
    else:
        walls = ground(lo, hi, thickness)
        lines.append("flex_to_bags: no walls.h5: the container is FleX's ground plane y = 0 only "
                     "(pass --walls or edit container_walls in scene.yaml)")
    grippers = shape_boxes(args.domain, params, n_shapes) if n_shapes else []
    scene_path.write_text(scene_text(args.domain, args.dt, spacing, materials(args.domain, n_rigid or 0),
                                     walls, grippers, args.source))
    split_hint = " --split-by-folder" if "" not in splits else ""
    lines.append(f"flex_to_bags: wrote {scene_path}; next: bag2data {args.output}{split_hint} --scene {scene_path} "
                 f"-o DATA")
    return lines


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.spacing is not None and args.spacing <= 0 or args.dt <= 0:
        print("flex_to_bags: --spacing and --dt must be positive", file=sys.stderr)
        return 1
    try:
        for line in convert(args):
            print(line)
    except FlexError as err:
        print(f"flex_to_bags: {err}", file=sys.stderr)
        return 1
    except ImportError as err:
        print(f"flex_to_bags: {err.name or err} is missing; pip install -r requirements.txt", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
