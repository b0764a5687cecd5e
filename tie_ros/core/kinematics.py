"""Kinematic objects (container walls, grippers) as point sets. Pure numpy.

Pose convention: pose7 = [x, y, z, qx, qy, qz, qw] (geometry_msgs order); a pose
maps local points into the parent frame: p_parent = R(q) p_local + t.
"""
from __future__ import annotations

import numpy as np


def sample_box_surface(half_extents, spacing: float) -> np.ndarray:
    """Points on the surface of an axis-aligned box centred at the origin (local frame).

    Each axis of length 2h is divided into max(1, ceil(2h/spacing)) equal intervals,
    so the spacing is at most `spacing`; all lattice points on the six faces (edges
    and corners once) are returned, in a deterministic order. A zero half extent
    gives a flat plate (all its lattice points). Returns (P, 3) float64.
    """
    h = np.asarray(half_extents, dtype=np.float64).reshape(3)
    if np.any(h < 0) or spacing <= 0:
        raise ValueError("half_extents must be >= 0 and spacing > 0")
    n = [max(1, int(np.ceil(2 * hi / spacing - 1e-9))) + 1 if hi > 0 else 1 for hi in h]
    axes = [np.linspace(-hi, hi, ni) if ni > 1 else np.zeros(1) for hi, ni in zip(h, n)]
    idx = []
    for ax in range(3):
        others = [a for a in range(3) if a != ax]
        g0, g1 = np.meshgrid(np.arange(n[others[0]]), np.arange(n[others[1]]), indexing="ij")
        for side in {0, n[ax] - 1}:
            tri = np.empty((g0.size, 3), dtype=np.int64)
            tri[:, ax] = side
            tri[:, others[0]] = g0.ravel()
            tri[:, others[1]] = g1.ravel()
            idx.append(tri)
    idx = np.unique(np.concatenate(idx), axis=0)  # sorted lexicographically: deterministic
    return np.stack([axes[a][idx[:, a]] for a in range(3)], axis=1)


def quat_to_matrix(q) -> np.ndarray:
    """[qx, qy, qz, qw] (..., 4) -> rotation matrices (..., 3, 3); q is normalised first."""
    q = np.asarray(q, dtype=np.float64)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm == 0):
        raise ValueError("zero quaternion")
    x, y, z, w = np.moveaxis(q / norm, -1, 0)
    m = np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], axis=-1)
    return m.reshape(q.shape[:-1] + (3, 3))


def quat_multiply(a, b) -> np.ndarray:
    """Hamilton product a * b, both [qx, qy, qz, qw]."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ], axis=-1)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """v rotated by [qx, qy, qz, qw] q (unit), both broadcasting over leading axes."""
    q = np.asarray(q, float)
    u, w = q[..., :3], q[..., 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_conj(q: np.ndarray) -> np.ndarray:
    """The conjugate (the inverse of a unit quaternion)."""
    return q * np.array([-1.0, -1.0, -1.0, 1.0])


def slerp(q0: np.ndarray, q1: np.ndarray, u) -> np.ndarray:
    """Spherical interpolation along the shortest arc; u outside [0, 1] extrapolates."""
    q0, q1 = np.asarray(q0, np.float64), np.asarray(q1, np.float64)
    u = np.asarray(u, np.float64)
    q1 = np.where((np.sum(q0 * q1, axis=-1) < 0)[..., None], -q1, q1)
    rel = quat_multiply(quat_conj(q0), q1)
    v, w = rel[..., :3], rel[..., 3]
    n = np.linalg.norm(v, axis=-1)
    half = np.arctan2(n, w) * u
    scale = np.where(n > 1e-12, np.sin(half) / np.maximum(n, 1e-12), u)
    step = np.concatenate([v * scale[..., None], np.cos(half)[..., None]], axis=-1)
    out = quat_multiply(q0, step)
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def transform_points(points_local, pose7) -> np.ndarray:
    """Map (P, 3) local points by pose [x, y, z, qx, qy, qz, qw] -> (P, 3)."""
    pose = np.asarray(pose7, dtype=np.float64).reshape(7)
    pts = np.asarray(points_local, dtype=np.float64).reshape(-1, 3)
    return pts @ quat_to_matrix(pose[3:]).T + pose[:3]


def compose(pose_a, pose_b) -> np.ndarray:
    """Pose of b's frame in a's parent: a ∘ b (apply b, then a)."""
    a = np.asarray(pose_a, dtype=np.float64).reshape(7)
    b = np.asarray(pose_b, dtype=np.float64).reshape(7)
    t = quat_to_matrix(a[3:]) @ b[:3] + a[:3]
    q = quat_multiply(a[3:] / np.linalg.norm(a[3:]), b[3:] / np.linalg.norm(b[3:]))
    if q[3] < 0:  # canonical sign
        q = -q
    return np.concatenate([t, q])


def invert(pose7) -> np.ndarray:
    """Inverse pose: compose(pose, invert(pose)) == identity."""
    p = np.asarray(pose7, dtype=np.float64).reshape(7)
    q = p[3:] / np.linalg.norm(p[3:])
    qi = np.array([-q[0], -q[1], -q[2], q[3]])
    return np.concatenate([-(quat_to_matrix(qi) @ p[:3]), qi])


def rigid_point_velocities(points_world, pose7, linear, angular) -> np.ndarray:
    """Velocities of points of a rigid body moving with twist (linear velocity of the
    body origin, angular velocity, both in the world frame): v = v0 + w x (p - origin)."""
    pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    origin = np.asarray(pose7, dtype=np.float64).reshape(7)[:3]
    return np.asarray(linear, dtype=np.float64) + np.cross(np.asarray(angular, dtype=np.float64), pts - origin)
