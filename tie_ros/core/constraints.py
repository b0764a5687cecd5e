"""The scene's solid geometry as hard constraints, leak counts and boundary features.

Every kinematic object is a solid box (a container wall, a gripper finger) with a pose.
The container's inside is the free region the walls enclose: in the container frame,
an axis-aligned box found by casting rays from the walls' centre (open sides are
unbounded, e.g. the top of an open box, or every side but the floor).

- project(): after a model step, every particle that ended inside a box grown by the
  margin is moved to the nearest face of the grown box, and every particle outside
  the container's inside shrunk by the margin is clamped back in (the teacher keeps
  particle centres half a spacing from every surface, so the default margin is half a
  spacing). Rigid bodies move as a whole: the largest correction of any of their
  particles per axis, applied to all of them.
- violations(): per frame, the particles outside the container or inside a wall or a
  gripper (the boxes as they are, no margin): what a leak looks like.
- boundary_features(): for each particle, the vector from the nearest kinematic surface
  point and a closeness, both zero beyond the interaction radius (GNS/LagrangeBench give
  their models the clipped wall distances in the same spirit).

The per-particle passes are numba kernels (one loop over particles x boxes); placing the
handful of boxes for a pose is numpy.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tie_ros.core.kinematics import quat_to_matrix

from numba import njit

BOUNDARY_FEATURES = 4   # (p - q) / R for the nearest surface point q within R, and 1 - |p - q| / R


@njit(cache=True, nogil=True)
def _push_out(points, centres, rotations, reach, c_origin, c_rot, lower, upper, rounds):
    """Each point moved out of every box grown to `reach` (to the nearest face) and
    clamped into [lower, upper] in the container frame, `rounds` times over."""
    out = points.copy()
    local = np.empty(3)
    for i in range(len(out)):
        for _ in range(rounds):
            for b in range(len(centres)):
                for c in range(3):
                    local[c] = ((out[i, 0] - centres[b, 0]) * rotations[b, 0, c]
                                + (out[i, 1] - centres[b, 1]) * rotations[b, 1, c]
                                + (out[i, 2] - centres[b, 2]) * rotations[b, 2, c])
                axis, least = -1, np.inf
                for c in range(3):
                    depth = reach[b, c] - abs(local[c])
                    if depth <= 0.0:
                        axis = -2
                        break
                    if depth < least:
                        axis, least = c, depth
                if axis < 0:
                    continue
                local[axis] = reach[b, axis] if local[axis] >= 0.0 else -reach[b, axis]
                for c in range(3):
                    out[i, c] = (centres[b, c] + rotations[b, c, 0] * local[0] + rotations[b, c, 1] * local[1]
                                 + rotations[b, c, 2] * local[2])
            clamped = False
            for c in range(3):
                local[c] = ((out[i, 0] - c_origin[0]) * c_rot[0, c] + (out[i, 1] - c_origin[1]) * c_rot[1, c]
                            + (out[i, 2] - c_origin[2]) * c_rot[2, c])
                inside = min(max(local[c], lower[c]), upper[c])
                clamped = clamped or inside != local[c]
                local[c] = inside
            if clamped:   # only then: a point inside stays bit for bit where it is
                for c in range(3):
                    out[i, c] = (c_origin[c] + c_rot[c, 0] * local[0] + c_rot[c, 1] * local[1]
                                 + c_rot[c, 2] * local[2])
    return out

@njit(cache=True, nogil=True)
def _nearest_surface(points, centres, rotations, half, radius, out):
    """out[i] = ((p - q) / R, 1 - |p - q| / R) for the nearest box surface point q within R."""
    local = np.empty(3)
    q = np.empty(3)
    for i in range(len(points)):
        best = radius
        for b in range(len(centres)):
            for c in range(3):
                local[c] = ((points[i, 0] - centres[b, 0]) * rotations[b, 0, c]
                            + (points[i, 1] - centres[b, 1]) * rotations[b, 1, c]
                            + (points[i, 2] - centres[b, 2]) * rotations[b, 2, c])
            inside = True
            axis, least = 0, np.inf
            for c in range(3):
                q[c] = min(max(local[c], -half[b, c]), half[b, c])
                depth = half[b, c] - abs(local[c])
                if depth < 0.0:
                    inside = False
                if depth < least:
                    axis, least = c, depth
            if inside:   # the nearest face
                q[axis] = half[b, axis] if local[axis] >= 0.0 else -half[b, axis]
            d = np.sqrt((local[0] - q[0]) ** 2 + (local[1] - q[1]) ** 2 + (local[2] - q[2]) ** 2)
            if d < best or (inside and best == radius):
                best = d
                for c in range(3):   # (p - q) in the world frame
                    out[i, c] = (rotations[b, c, 0] * (local[0] - q[0]) + rotations[b, c, 1] * (local[1] - q[1])
                                 + rotations[b, c, 2] * (local[2] - q[2])) / radius
                out[i, 3] = 1.0 - d / radius
    return out


@dataclass(frozen=True)
class PlacedBoxes:
    """Oriented boxes in the world: centres (B, 3), rotations (B, 3, 3), half extents (B, 3)."""

    centres: np.ndarray
    rotations: np.ndarray
    half: np.ndarray

    def __len__(self) -> int:
        return len(self.half)

    def local(self, points: np.ndarray) -> np.ndarray:
        """(B, N, 3) the points in each box's frame."""
        return np.einsum("nc,bcd->bnd", points, self.rotations) - np.einsum("bc,bcd->bd", self.centres,
                                                                            self.rotations)[:, None]

    def inside(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """(N,) True where a point lies strictly inside some box grown by `margin`."""
        if len(self) == 0:
            return np.zeros(len(points), bool)
        return (np.abs(self.local(points)) < self.half[:, None] + margin).all(axis=2).any(axis=0)

    @staticmethod
    def join(a: "PlacedBoxes", b: "PlacedBoxes") -> "PlacedBoxes":
        return PlacedBoxes(*(np.concatenate([x, y]) for x, y in zip((a.centres, a.rotations, a.half),
                                                                     (b.centres, b.rotations, b.half))))


class BoxSet:
    """Boxes fixed in their parents' frames (walls in the container frame, one finger per
    gripper), placed in the world for given parent poses in a few array operations."""

    def __init__(self, half_extents: list, offsets: list):
        offsets = np.asarray(offsets, dtype=np.float64).reshape(-1, 7)
        self.half = np.asarray(half_extents, dtype=np.float64).reshape(-1, 3)
        self.offset_t = offsets[:, :3]
        self.offset_r = quat_to_matrix(offsets[:, 3:]) if len(offsets) else np.zeros((0, 3, 3))

    def place(self, parent_poses) -> PlacedBoxes:
        """parent_poses (7,) for all the boxes or (B, 7), one per box."""
        poses = np.asarray(parent_poses, dtype=np.float64).reshape(-1, 7)
        if len(self.half) == 0:
            return PlacedBoxes(np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3)))
        parent_r = quat_to_matrix(poses[:, 3:])
        centres = np.einsum("bij,bj->bi", np.broadcast_to(parent_r, (len(self.half), 3, 3)), self.offset_t) \
            + poses[:, :3]
        return PlacedBoxes(centres, parent_r @ self.offset_r, self.half)


def container_inside(walls: list) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper corner (container frame, +-inf where open) of the free box the
    walls (episode.BoxShape, offsets in the container frame) enclose: rays from the walls'
    centre along +-x, +-y, +-z stop at the first wall face they meet. When that centre
    is inside a wall (a floor alone), the rays start just above the walls instead."""
    lower, upper = np.full(3, -np.inf), np.full(3, np.inf)
    if not walls:
        return lower, upper
    boxes = BoxSet([w.half_extents for w in walls], [w.offset for w in walls]).place([0, 0, 0, 0, 0, 0, 1.0])
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    lo = np.array([(c + (corners * h) @ r.T).min(0) for c, r, h in zip(boxes.centres, boxes.rotations, boxes.half)])
    hi = np.array([(c + (corners * h) @ r.T).max(0) for c, r, h in zip(boxes.centres, boxes.rotations, boxes.half)])
    seed = 0.5 * (lo.min(0) + hi.max(0))
    if boxes.inside(seed[None])[0]:
        seed[2] = hi.max(0)[2] + 1e-6
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        crossed = ((lo[:, others] <= seed[others]) & (seed[others] <= hi[:, others])).all(axis=1)
        ahead = crossed & (lo[:, axis] >= seed[axis])
        behind = crossed & (hi[:, axis] <= seed[axis])
        if ahead.any():
            upper[axis] = lo[ahead, axis].min()
        if behind.any():
            lower[axis] = hi[behind, axis].max()
    return lower, upper


class SceneConstraints:
    """The solid geometry of one scene (walls in the container frame, gripper boxes in
    their gripper frames) for given poses: projection, leak counts, boundary features."""

    def __init__(self, walls: list, grippers: list, margin: float):
        self.wall_boxes = BoxSet([w.half_extents for w in walls], [w.offset for w in walls])
        self.gripper_boxes = BoxSet([g.half_extents for g in grippers], [g.offset for g in grippers])
        self.inside_lower, self.inside_upper = container_inside(walls)
        self.margin = float(margin)

    def walls(self, container_pose) -> PlacedBoxes:
        return self.wall_boxes.place(container_pose)

    def grippers(self, gripper_poses) -> PlacedBoxes:
        return self.gripper_boxes.place(gripper_poses)

    def solids(self, container_pose, gripper_poses) -> PlacedBoxes:
        """Every box placed for these poses; the last two placements are kept (a step asks
        for the same poses several times, and threads may share this object)."""
        key = np.asarray(container_pose, np.float64).tobytes() + np.asarray(gripper_poses, np.float64).tobytes()
        recent = self.__dict__.get("_recent", ())
        for k, boxes in recent:
            if k == key:
                return boxes
        boxes = PlacedBoxes.join(self.walls(container_pose), self.grippers(gripper_poses))
        self.__dict__["_recent"] = recent[-1:] + ((key, boxes),)
        return boxes

    @staticmethod
    def _frame(container_pose):
        pose = np.asarray(container_pose, dtype=np.float64).reshape(7)
        return pose[:3].copy(), quat_to_matrix(pose[3:])

    def outside_container(self, points: np.ndarray, container_pose, margin: float = 0.0) -> np.ndarray:
        origin, rotation = self._frame(container_pose)
        local = (points - origin) @ rotation
        return ((local < self.inside_lower + margin) | (local > self.inside_upper - margin)).any(axis=1)

    def corrected(self, points: np.ndarray, container_pose, gripper_poses) -> np.ndarray:
        """Each point moved to the nearest allowed place (two rounds: a push out of a
        gripper may land outside the container and the clamp back in a gripper)."""
        boxes = self.solids(container_pose, gripper_poses)
        origin, rotation = self._frame(container_pose)
        m = self.margin
        return _push_out(np.ascontiguousarray(points, dtype=np.float64), boxes.centres, boxes.rotations,
                         boxes.half + m, origin, rotation, self.inside_lower + m, self.inside_upper - m, 2)

    def project(self, positions: np.ndarray, material: np.ndarray, rigid_materials, container_pose,
                gripper_poses) -> tuple[np.ndarray, np.ndarray]:
        """-> (positions corrected, bool mask of the particles that moved). Rigid bodies
        (the particles of each material in rigid_materials) are translated as a whole:
        per axis, the largest correction any of their particles needs."""
        corrected = self.corrected(positions, container_pose, gripper_poses)
        for k in rigid_materials:
            members = material == k
            if not (corrected[members] != positions[members]).any():
                continue   # no particle of the body needs moving
            body = positions[members]
            for _ in range(3):   # a translation out of one wall may push into another
                shift = self.corrected(body, container_pose, gripper_poses) - body
                step = shift.max(axis=0, initial=0.0) + shift.min(axis=0, initial=0.0)
                if not step.any():
                    break
                body = body + step
            corrected[members] = body
        moved = (corrected != positions).any(axis=1)
        return corrected, moved

    def violations(self, points: np.ndarray, container_pose, gripper_poses) -> dict:
        """Particle counts outside the container, inside a wall, inside a gripper (no margin;
        a particle exactly on a surface counts as inside the container; a non-finite one
        as outside)."""
        lost = ~np.isfinite(points).all(axis=1)
        with np.errstate(invalid="ignore"):
            return {"outside_container": int((self.outside_container(points, container_pose) | lost).sum()),
                    "inside_wall": int(self.walls(container_pose).inside(points).sum()),
                    "inside_gripper": int(self.grippers(gripper_poses).inside(points).sum())}

    def boundary_features(self, points: np.ndarray, container_pose, gripper_poses, radius: float) -> np.ndarray:
        """(N, 4) float64: (p - q) / R and 1 - |p - q| / R for the nearest kinematic surface
        point q, zero where it is farther than R (inside a box: the nearest face's)."""
        boxes = self.solids(container_pose, gripper_poses)
        out = np.zeros((len(points), BOUNDARY_FEATURES))
        return _nearest_surface(np.ascontiguousarray(points, dtype=np.float64), boxes.centres, boxes.rotations,
                                boxes.half, float(radius), out)
