"""The substep loop of the teacher scenes (steps 1-4 of tie_ros.data.scenes.common's
docstring) on a built newton model and SolverImplicitMPM.

Nothing here knows a Setup: common.run_setup hands in pose functions of time and
arrays, so this module needs nothing of common (common imports it, not the other
way round: no import cycle).
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from tie_ros.core.kinematics import quat_multiply
from tie_ros.core.rigid import fit_rigid

# SolverSettings fields copied unchanged onto SolverImplicitMPM.Config (names, strings, flags)
_PASSED_SETTINGS = ("strain_basis", "collider_basis", "velocity_basis", "warmstart_mode", "transfer_scheme",
                    "integration_scheme", "carry_residual_strain", "solver")


def solver_config(SolverImplicitMPM, sc, spacing: float):
    """SolverImplicitMPM.Config from the scene's SolverSettings `sc`; the voxel size is
    relative to the particle spacing."""
    config = SolverImplicitMPM.Config()
    config.voxel_size = float(sc.voxel_factor) * spacing
    config.max_iterations = int(sc.max_iterations)
    config.tolerance = float(sc.tolerance)
    for name in _PASSED_SETTINGS:
        setattr(config, name, getattr(sc, name))
    config.air_drag = float(sc.air_drag)
    return config


def body_twists(p0: np.ndarray, p1: np.ndarray, h: float) -> np.ndarray:
    """(B, 6) [linear, angular] velocity taking poses p0 to p1 in time h."""
    lin = (p1[:, :3] - p0[:, :3]) / h
    q0 = p0[:, 3:].copy()
    q0[:, :3] *= -1.0
    dq = quat_multiply(p1[:, 3:], q0)
    dq *= np.where(dq[:, 3:4] < 0.0, -1.0, 1.0)
    ang = 2.0 * dq[:, :3] / h
    return np.concatenate([lin, ang], axis=1)


def rigid_fit_velocity(rel: np.ndarray, vel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid velocity (v, w) with vel ~ v + w x rel (rel centred)."""
    v = vel.mean(axis=0)
    dv = vel - v
    inertia = (rel * rel).sum() * np.eye(3) - rel.T @ rel
    torque = np.cross(rel, dv).sum(axis=0)
    w = np.linalg.lstsq(inertia, torque, rcond=None)[0]
    return v, w


class RigidShape:
    """The rigid particles (BoxBath's cube) and their rest shape, centred: shape matching
    keeps them one rigid body although MPM deforms them a little every substep."""

    def __init__(self, index: np.ndarray, rest_positions: np.ndarray):
        self.index = index
        rest = rest_positions.astype(float)
        self.rest = rest - rest.mean(axis=0)

    @classmethod
    def of(cls, labels: np.ndarray, rigid_label: int | None, positions: np.ndarray) -> RigidShape | None:
        """The particles labelled `rigid_label`, None when there are none."""
        index = np.flatnonzero(labels == rigid_label) if rigid_label is not None else np.zeros(0, int)
        return cls(index, positions[index]) if len(index) else None

    def snap(self, q: np.ndarray, qd: np.ndarray) -> None:
        """Replace positions by the best rigid fit of the rest shape, velocities by the
        fitted rigid motion (in place)."""
        cur = q[self.index].astype(float)
        r, c = fit_rigid(self.rest, cur)
        rel = self.rest @ r.T
        v, w = rigid_fit_velocity(rel, qd[self.index].astype(float))
        q[self.index] = (rel + c).astype(np.float32)
        qd[self.index] = (v + np.cross(w, rel)).astype(np.float32)

    def fitted(self, p: np.ndarray) -> np.ndarray:
        """(R, 3) float32: the rest shape at its best rigid fit to the rigid particles of `p`."""
        r, c = fit_rigid(self.rest, p[self.index].astype(float))
        return (self.rest @ r.T + c).astype(np.float32)

    def motion_velocity(self, p: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """(R, 3) float32: the rigid motion best fitting velocities `qd` about positions `p`."""
        rel = p[self.index].astype(float) - p[self.index].astype(float).mean(0)
        v, w = rigid_fit_velocity(rel, qd[self.index].astype(float))
        return (v + np.cross(w, rel)).astype(np.float32)


def _clamp_floor(local: np.ndarray, vel: np.ndarray, margin: float) -> bool:
    lo = local[:, 2] < margin
    if not lo.any():
        return False
    local[lo, 2] = margin
    vel[lo, 2] = np.maximum(vel[lo, 2], 0.0)
    return True


def _clamp_sides(local: np.ndarray, vel: np.ndarray, inner_half_xy, margin: float) -> bool:
    changed = False
    for axis, half in enumerate(inner_half_xy):
        half = half - margin
        over, under = local[:, axis] > half, local[:, axis] < -half
        if over.any() or under.any():
            local[over, axis] = half
            vel[over, axis] = np.minimum(vel[over, axis], 0.0)
            local[under, axis] = -half
            vel[under, axis] = np.maximum(vel[under, axis], 0.0)
            changed = True
    return changed


def clamp_into_container(q: np.ndarray, qd: np.ndarray, c0: np.ndarray, c: np.ndarray, h: float, margin: float,
                         inner_half_xy) -> None:
    """Step 3 of a substep, in place: clamp particles into the container at pose `c` (it
    was at `c0` h earlier) shrunk by `margin`, the clamped normal velocity made
    non-penetrating relative to the container. The arrays are written back only when a
    particle was clamped (the float64 round trip would otherwise still be a no-op)."""
    cv = (c[:3] - c0[:3]) / h
    local = q.astype(float) - c[:3]
    vel = qd.astype(float) - cv
    floor = _clamp_floor(local, vel, margin)
    sides = _clamp_sides(local, vel, inner_half_xy, margin) if inner_half_xy is not None else False
    if floor or sides:
        q[:] = (local + c[:3]).astype(np.float32)
        qd[:] = (vel + cv).astype(np.float32)


class Substepper:
    """The particle state of one run and the substep that advances it by h (steps 1-4).

    `body_poses(t)` gives the (B, 7) world poses of the kinematic boxes (None when there
    are none), `container_pose(t)` the container's (7,) pose; both are read at max(t, 0),
    so the settling phase before t = 0 sees the scene as it starts."""

    def __init__(self, model, solver, h: float, margin: float, body_poses: Callable | None,
                 container_pose: Callable, inner_half_xy, rigid: RigidShape | None, project_outside: bool,
                 rigid_writeback: bool):
        self.solver, self.h, self.margin = solver, h, margin
        self.body_poses, self.container_pose, self.inner_half_xy = body_poses, container_pose, inner_half_xy
        self.rigid, self.project_outside = rigid, project_outside
        self.rigid_writeback = rigid_writeback
        self.state = state = model.state()
        if hasattr(state, "mpm") and hasattr(state.mpm, "particle_Jp"):
            state.mpm.particle_Jp.fill_(1.0)
        self.q = state.particle_q.numpy()     # CPU arrays: numpy views share the memory
        self.qd = state.particle_qd.numpy()

    def set_bodies(self, t: float) -> None:
        """Step 1: boxes at their poses at t, moving with the velocity that reaches t + h."""
        if self.body_poses is None:
            return
        tk0, tk1 = max(t, 0.0), max(t + self.h, 0.0)
        p0, p1 = self.body_poses(tk0), self.body_poses(tk1)
        self.state.body_q.assign(p0.astype(np.float32))
        self.state.body_qd.assign(body_twists(p0, p1, self.h).astype(np.float32))

    def clamp(self, t: float) -> None:
        """Step 3: clamp into the container as it is at t + h (the end of the substep from t)."""
        c0 = np.asarray(self.container_pose(max(t, 0.0)), float)
        c = np.asarray(self.container_pose(max(t + self.h, 0.0)), float)
        clamp_into_container(self.q, self.qd, c0, c, self.h, self.margin, self.inner_half_xy)

    def substep(self, t: float) -> None:
        self.set_bodies(t)
        self.solver.step(self.state, self.state, None, None, self.h)
        if self.project_outside:
            self.solver.project_outside(self.state, self.state, self.h)
        self.clamp(t)
        if self.rigid is not None and self.rigid_writeback:
            self.rigid.snap(self.q, self.qd)

    def settle(self, settle_frames, dt, substeps: int) -> None:
        """The unrecorded frames before t = 0: the initial lattice comes to rest under gravity
        with everything at its t = 0 pose. Starts by pushing particles out of the boxes and
        into the container, so no substep begins with one inside a wall."""
        self.set_bodies(-float(settle_frames) * dt)
        if self.project_outside:
            self.solver.project_outside(self.state, self.state, self.h)
        self.clamp(-self.h - float(settle_frames) * dt)
        t = -float(settle_frames) * dt
        for _ in range(int(settle_frames) * substeps):
            self.substep(t)
            t += self.h

    def frame(self) -> np.ndarray:
        """The positions to record now: a copy, the rigid particles at their rigid fit."""
        p = self.q.copy()
        if self.rigid is not None:
            p[self.rigid.index] = self.rigid.fitted(p)
        return p

    def record(self, num_frames: int, dt, substeps: int, progress=None) -> tuple[np.ndarray, np.ndarray]:
        """(num_frames, N, 3) positions of frames dt apart from t = 0, and the (N, 3) velocities
        at frame 0 (the solver's, rigid ones replaced by the fitted rigid motion)."""
        positions = np.zeros((num_frames, len(self.q), 3), np.float32)
        v0 = np.zeros((len(self.q), 3), np.float32)
        positions[0] = self.frame()
        v0[:] = self.qd
        if self.rigid is not None:
            v0[self.rigid.index] = self.rigid.motion_velocity(positions[0], self.qd)
        if progress is not None:
            progress(0)
        for k in range(1, num_frames):
            for j in range(substeps):
                self.substep((k - 1) * dt + j * self.h)
            positions[k] = self.frame()
            if progress is not None:
                progress(k)
        return positions, v0
