"""Stamped kinematic inputs of the twin and planner plans, as plain logic (no rclpy):
pose checks, interpolation, input tracks, plan schedules, and the errors inputs raise.

Kinematic inputs (gripper poses, container pose)
------------------------------------------------
Each input keeps its two latest stamped samples.  The poses used for the step that
ends at time t are interpolated between those samples at t (linear in position,
slerp in orientation), or extrapolated past the latest sample by at most
``max_extrapolation_s``.  The Simulator derives the kinematic velocities from the
state's poses and these next poses over ``dt``: velocities come from stamps, never
from arrival times.  A zero stamp means "now" (the arrival time).

Input timeout policy: an input not received for ``input_timeout_s`` (node clock) is
*held still* at its latest pose (no extrapolation); the twin keeps stepping and
:meth:`Twin.status` reports the input as stale.  When the input resumes, its track
restarts from the new sample (no interpolation across the gap).  An input never
received holds the scene's initial pose, which is not an error.  A track's first
sample, and its first after a timeout, *places* the object: the next step starts with
it at that pose, so an unobserved jump becomes no velocity instead of one step's worth.

Rejections (each raises :class:`InputRejected` with a short ``reason`` key and is
counted in ``Twin.rejected``): ``non_finite`` (NaN/inf), ``bad_quaternion`` (norm
off 1 by more than 1e-3; within that it is normalised), ``gripper_count``,
``stamp_backwards``, ``bad_cloud``, ``empty_cloud``, ``too_many_particles``,
``unknown_material``, ``bad_plan`` / ``empty_plan`` / ``plan_too_long``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tie_ros.core.kinematics import slerp

QUAT_TOLERANCE = 1e-3          # |‖q‖ - 1| up to this is normalised, beyond it rejected
DEFAULT_MAX_EXTRAPOLATION_S = 0.1
CONTAINER_JOINT = "container"   # joint name of the container in a preview plan


class InputRejected(ValueError):
    """An input the twin refuses; ``reason`` is a short key for counters."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


class SceneError(ValueError):
    """A scene (bag, config) that cannot be loaded or does not match the checkpoint."""


# ---------------------------------------------------------------- poses and quaternions

def interpolate_poses(p0: np.ndarray, p1: np.ndarray, u: float) -> np.ndarray:
    """Poses [x y z qx qy qz qw] (..., 7) at fraction u from p0 to p1 (u may exceed 1)."""
    pos = p0[..., :3] + u * (p1[..., :3] - p0[..., :3])
    return np.concatenate([pos, slerp(p0[..., 3:], p1[..., 3:], u)], axis=-1)


def check_poses(poses, what: str, count: int | None = None) -> np.ndarray:
    """Validated (n, 7) float64 poses: finite, unit quaternions (normalised when within
    QUAT_TOLERANCE), `count` of them if given.  Raises InputRejected."""
    arr = np.array(poses, dtype=np.float64)
    single = arr.shape == (7,)
    arr = arr.reshape(0, 7) if arr.size == 0 else np.atleast_2d(arr)
    if arr.ndim != 2 or arr.shape[1] != 7:
        raise InputRejected("bad_pose", f"{what}: poses must be (n, 7), got shape {np.shape(poses)}")
    if count is not None and arr.shape[0] != count:
        raise InputRejected("gripper_count", f"{what}: {arr.shape[0]} poses, the scene has {count} gripper(s)")
    if not np.isfinite(arr).all():
        raise InputRejected("non_finite", f"{what}: NaN or inf in pose")
    norm = np.linalg.norm(arr[:, 3:], axis=1)
    bad = np.abs(norm - 1.0) > QUAT_TOLERANCE
    if bad.any():
        raise InputRejected("bad_quaternion", f"{what}: quaternion norm {norm[bad][0]:.4g} is not 1 "
                            f"(tolerance {QUAT_TOLERANCE})")
    arr[:, 3:] /= norm[:, None]
    return arr[0] if single else arr


@dataclass
class _Sample:
    stamp: float
    poses: np.ndarray
    arrival: float


def _stamp_and_arrival(stamp: float, arrival: float) -> tuple[float, float]:
    """A zero stamp means the arrival time; an arrival before the node has a clock (0:
    use_sim_time before the first /clock) is taken to be the stamp, so that it does not
    look like a long gap before the next message (a track restart)."""
    if stamp <= 0:
        return arrival, arrival
    return stamp, arrival if arrival > 0 else stamp


class PoseTrack:
    """The two latest stamped samples of one kinematic input, interpolated in time."""

    def __init__(self, name: str):
        self.name = name
        self.samples: list[_Sample] = []
        self.received = 0
        self.restarted = False   # a first sample, or one after a timeout, not yet stepped with

    @property
    def latest(self) -> _Sample | None:
        return self.samples[-1] if self.samples else None

    def clear(self) -> None:
        self.samples = []

    def push(self, stamp: float, poses: np.ndarray, arrival: float, timeout: float) -> None:
        last = self.latest
        if last is not None and stamp < last.stamp:
            raise InputRejected("stamp_backwards", f"{self.name}: stamp {stamp:.6f} is before the previous "
                                f"{last.stamp:.6f}")
        sample = _Sample(float(stamp), poses, float(arrival))
        if last is None or arrival - last.arrival > timeout:
            self.samples = [sample]          # (re)started: no interpolation across the gap
            self.restarted = True
        elif stamp == last.stamp:
            self.samples[-1] = sample        # same instant again: the newer message wins
        else:
            self.samples = (self.samples + [sample])[-2:]
        self.received += 1

    def stale(self, now: float, timeout: float) -> bool:
        return self.latest is not None and now - self.latest.arrival > timeout

    def age(self, now: float) -> float | None:
        return None if self.latest is None else now - self.latest.arrival

    def at(self, t: float, now: float, timeout: float, max_extrapolation: float) -> np.ndarray | None:
        """Poses at time t (None if never received)."""
        if not self.samples:
            return None
        if len(self.samples) == 1 or self.stale(now, timeout):
            return self.latest.poses.copy()
        a, b = self.samples
        span = b.stamp - a.stamp
        u = (t - a.stamp) / span
        u = min(max(u, 0.0), 1.0 + max_extrapolation / span)
        return interpolate_poses(a.poses, b.poses, u)


# ---------------------------------------------------------------- plans

@dataclass
class PlanPoint:
    time_from_start: float
    grippers: np.ndarray                 # (G, 7)
    container: np.ndarray | None = None  # (7,) or None: hold the current container pose


def plan_schedule(points: list[PlanPoint], dt: float, grippers_now: np.ndarray, container_now: np.ndarray,
                  max_steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resample a plan at dt.  Time 0 is the current state (its poses, unless the plan
    has a point at 0).  Returns step times (n,), gripper poses (n, G, 7) and container
    poses (n, 7) for the n steps ending at dt, 2 dt, ..., the last clamped to the plan's
    last time.  Raises InputRejected."""
    if not points:
        raise InputRejected("empty_plan", "preview plan has no points")
    times = [float(p.time_from_start) for p in points]
    if not all(math.isfinite(t) for t in times) or times[0] < 0:
        raise InputRejected("bad_plan", "plan times must be finite and >= 0")
    if any(b <= a for a, b in zip(times, times[1:])):
        raise InputRejected("bad_plan", "plan times_from_start must be strictly increasing")
    if times[-1] <= 0:
        raise InputRejected("empty_plan", "plan ends at time_from_start 0: nothing to preview")
    g = grippers_now.shape[0]
    steps = int(math.ceil(times[-1] / dt - 1e-6))
    if steps > max_steps:
        raise InputRejected("plan_too_long", f"plan spans {steps} steps of {dt:.4g} s, the limit is {max_steps} "
                            "(parameter preview_max_steps)")
    knots_t, knots_g, knots_c = [], [], []
    if times[0] > 0:
        knots_t.append(0.0)
        knots_g.append(grippers_now)
        knots_c.append(container_now)
    held = container_now
    for p in points:
        knots_t.append(float(p.time_from_start))
        knots_g.append(check_poses(p.grippers, f"plan point at {p.time_from_start:.3f} s", g))
        if p.container is not None:
            held = check_poses(p.container, f"plan container at {p.time_from_start:.3f} s")
        knots_c.append(held)
    step_times = np.minimum(dt * np.arange(1, steps + 1), times[-1])
    out_g = np.empty((steps, g, 7))
    out_c = np.empty((steps, 7))
    for k, t in enumerate(step_times):
        i = min(int(np.searchsorted(knots_t, t, side="left")), len(knots_t) - 1)
        i = max(i, 1)
        u = (t - knots_t[i - 1]) / (knots_t[i] - knots_t[i - 1])
        out_g[k] = interpolate_poses(knots_g[i - 1], knots_g[i], u) if g else knots_g[i]
        out_c[k] = interpolate_poses(knots_c[i - 1], knots_c[i], u)
    return step_times, out_g, out_c


# ---------------------------------------------------------------- the twin


class WorkerError(RuntimeError):
    """The preview worker is not usable (failed to start, died, or stopped answering);
    defined here so that the twin catches it without importing the worker."""
