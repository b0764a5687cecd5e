"""Symmetries of a scene about the gravity axis (z): reflections x -> -x, y -> -y and the
swap x <-> y, and their products. The physics of every domain is the same under them
(gravity is along -z, the teacher's materials are isotropic), so a training sample
mapped by one is another true sample: data augmentation at no recording cost.

A map A (a 3x3 signed permutation fixing z) takes points and velocities to A p and a
pose (t, R) to (A t, A R A^T): for a reflection (det A = -1) that is still a rotation,
whose quaternion is (det A * A v, w) for q = (v, w). A box with half extents h at a
pose becomes a box with half extents |A| h at the mapped pose.
"""
from __future__ import annotations

import dataclasses
import itertools

import numpy as np

from tie_ros.core.episode import BoxShape


def _maps(swap: bool) -> list[np.ndarray]:
    out = []
    for sx, sy in itertools.product((1.0, -1.0), repeat=2):
        out.append(np.diag([sx, sy, 1.0]))
        if swap:
            out.append(np.array([[0.0, sx, 0.0], [sy, 0.0, 0.0], [0.0, 0.0, 1.0]]))
    return out


# augment mode -> the maps drawn from (the identity first)
AUGMENTS = {"none": _maps(False)[:1], "mirror": _maps(False), "dihedral": _maps(True)}


def map_points(a: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points or velocities (..., 3) under map a."""
    return np.asarray(points, dtype=np.float64) @ a.T


def map_poses(a: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Poses [x, y, z, qx, qy, qz, qw] (..., 7) under map a."""
    poses = np.asarray(poses, dtype=np.float64)
    out = np.empty_like(poses)
    out[..., :3] = poses[..., :3] @ a.T
    out[..., 3:6] = np.linalg.det(a) * poses[..., 3:6] @ a.T
    out[..., 6] = poses[..., 6]
    return out


def map_shapes(a: np.ndarray, shapes: list[BoxShape]) -> list[BoxShape]:
    """Boxes (half extents in their own frame, offset pose in the parent's) under map a."""
    return [dataclasses.replace(s, half_extents=list(np.abs(a) @ np.asarray(s.half_extents, dtype=np.float64)),
                                offset=list(map_poses(a, np.asarray(s.offset, dtype=np.float64))))
            for s in shapes]
