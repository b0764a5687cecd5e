"""The live digital twin, as pure logic (no rclpy): a Simulator plus an initial state,
driven by stamped kinematic inputs.  The predictor node (tie_ros.node) is a thin
shell around :class:`Twin`; everything here is testable without DDS.

Time
----
All times are seconds on the node's clock (ROS time: wall time, or /clock under
use_sim_time).  The twin's state carries the time it describes (``state.time``).
After construction, :meth:`Twin.reset` or an un-stamped :meth:`Twin.set_state` the
twin is *unanchored*: the first :meth:`Twin.tick` with a clock (``now > 0``) declares
the state to be the state at ``now`` and returns it unchanged.  From then on every
tick advances the state in whole steps of the model's ``dt`` until it is within half a
step of ``now`` (at most ``max_steps_per_tick`` steps per tick).  A twin that falls
more than ``max_lag_s`` behind the clock (a model slower than real time, a paused
process) is re-synchronised: its time jumps to ``now`` (counted as ``lag_resync``);
the particles keep their state and the kinematic objects take their poses at the new
time, so the published stamps stay close to the clock and the next step sees the
objects' motion over one ``dt``.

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

Non-finite state: if a step produces NaN/inf the twin *halts*: it keeps its last
finite state, ticks return nothing (the node publishes nothing), ``status()`` says
so, and :meth:`reset` or :meth:`set_state` recovers.
"""
from __future__ import annotations

import dataclasses
import math
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tie_ros.kinematics import quat_multiply as quat_mul
from tie_ros.tracking import Observation, Tracker, TrackingConfig, voxel_resample

QUAT_TOLERANCE = 1e-3          # |‖q‖ - 1| up to this is normalised, beyond it rejected
DEFAULT_INPUT_TIMEOUT_S = 0.5
DEFAULT_MAX_EXTRAPOLATION_S = 0.1
DEFAULT_MAX_LAG_S = 0.5
DEFAULT_MAX_STEPS_PER_TICK = 3
DEFAULT_MAX_PARTICLES = 20000
CONTAINER_JOINT = "container"   # joint name of the container in a preview plan


class InputRejected(ValueError):
    """An input the twin refuses; ``reason`` is a short key for counters."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


class SceneError(ValueError):
    """A scene (bag, config) that cannot be loaded or does not match the checkpoint."""


# ---------------------------------------------------------------- poses and quaternions

def quat_conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([-1.0, -1.0, -1.0, 1.0])


def slerp(q0: np.ndarray, q1: np.ndarray, u) -> np.ndarray:
    """Spherical interpolation along the shortest arc; u outside [0, 1] extrapolates."""
    q0, q1 = np.asarray(q0, np.float64), np.asarray(q1, np.float64)
    u = np.asarray(u, np.float64)
    q1 = np.where((np.sum(q0 * q1, axis=-1) < 0)[..., None], -q1, q1)
    rel = quat_mul(quat_conj(q0), q1)
    v, w = rel[..., :3], rel[..., 3]
    n = np.linalg.norm(v, axis=-1)
    half = np.arctan2(n, w) * u
    scale = np.where(n > 1e-12, np.sin(half) / np.maximum(n, 1e-12), u)
    step = np.concatenate([v * scale[..., None], np.cos(half)[..., None]], axis=-1)
    out = quat_mul(q0, step)
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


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

@dataclass
class PreviewResult:
    states: list                # TwinState per step, the plan's poses applied
    times_from_start: np.ndarray
    elapsed_s: float


@dataclass
class _Timing:
    window: deque = field(default_factory=lambda: deque(maxlen=120))

    def add(self, value: float) -> None:
        self.window.append(value)

    @property
    def last(self) -> float:
        return self.window[-1] if self.window else float("nan")

    @property
    def mean(self) -> float:
        return float(np.mean(self.window)) if self.window else float("nan")

    @property
    def median(self) -> float:
        """Robust to the odd slow step (a page-in, another process taking the core)."""
        return float(np.median(self.window)) if self.window else float("nan")


class Twin:
    """A Simulator and its scene's initial state, stepped in time with the latest inputs.

    `simulator` needs ``step(state, container_next, grippers_next) -> state``,
    ``set_rest_shapes(state)``, ``dt``, ``geometry.num_grippers`` and
    ``material_names`` (what :class:`tie_ros.rollout.Simulator` has)."""

    def __init__(self, simulator, initial_state, *, gripper_names: list[str] | None = None,
                 model_name: str = "", scene_name: str = "",
                 input_timeout_s: float = DEFAULT_INPUT_TIMEOUT_S,
                 max_extrapolation_s: float = DEFAULT_MAX_EXTRAPOLATION_S,
                 max_lag_s: float = DEFAULT_MAX_LAG_S,
                 max_steps_per_tick: int = DEFAULT_MAX_STEPS_PER_TICK,
                 max_particles: int = DEFAULT_MAX_PARTICLES,
                 tracking: TrackingConfig | None = None):
        self.sim = simulator
        self.initial = initial_state.copy()
        self.num_grippers = int(simulator.geometry.num_grippers)
        if self.initial.gripper_poses.shape != (self.num_grippers, 7):
            raise SceneError(f"initial state has {len(self.initial.gripper_poses)} gripper poses, "
                             f"the simulator {self.num_grippers}")
        self.gripper_names = list(gripper_names or [f"gripper_{i}" for i in range(self.num_grippers)])
        self.model_name, self.scene_name = model_name, scene_name
        self.input_timeout_s = float(input_timeout_s)
        self.max_extrapolation_s = float(max_extrapolation_s)
        self.max_lag_s = float(max_lag_s)
        self.max_steps_per_tick = int(max_steps_per_tick)
        self.max_particles = int(max_particles)
        self.rejected: Counter = Counter()
        self.events: Counter = Counter()          # resets, lag_resync, halts, previews, ...
        self.last_rejection = ""
        self.step_time = _Timing()
        self.preview_time = _Timing()
        self._step_clock: deque = deque(maxlen=240)   # node-clock times of recent steps
        self.steps = 0
        self.tracker = Tracker(tracking or TrackingConfig(), simulator.spacing)
        self.tracking_time = _Timing()
        self.observed_at: float | None = None   # node-clock arrival of the last observation used
        self._pending = None                    # (Observation, arrival) for the next tick
        self.reset(count=False)

    # ------------------------------------------------------------ properties
    @property
    def dt(self) -> float:
        return float(self.sim.dt)

    @property
    def material_names(self) -> list[str]:
        return list(self.sim.material_names)

    @property
    def num_particles(self) -> int:
        return int(self.state.positions.shape[0])

    @property
    def anchored(self) -> bool:
        return self._anchored

    # ------------------------------------------------------------ state changes
    def reset(self, count: bool = True) -> None:
        """Back to the scene's initial state (unanchored; inputs forgotten)."""
        self.state = self.initial.copy()
        self.sim.set_rest_shapes(self.state)
        self._anchored = False
        self.halted = ""
        self.grippers = PoseTrack("gripper_poses")
        self.container = PoseTrack("container_pose")
        self.tracker.reset()
        self._pending = None
        if count:
            self.events["reset"] += 1

    def _check_cloud(self, positions, material, what: str, need_material: bool = True):
        """(positions (N, 3) float64, material (N,) int64 or None) of an observed cloud, or
        InputRejected (counted) naming what is wrong."""
        try:
            pos = np.asarray(positions, dtype=np.float64)
            if pos.ndim != 2 or pos.shape[1] != 3:
                raise InputRejected("bad_cloud", f"{what}: positions must be (N, 3), got {pos.shape}")
            n = pos.shape[0]
            if n == 0:
                raise InputRejected("empty_cloud", f"{what}: the cloud has no points")
            if n > self.max_particles:
                raise InputRejected("too_many_particles", f"{what}: {n} points > max_particles {self.max_particles}")
            if not np.isfinite(pos).all():
                raise InputRejected("non_finite", f"{what}: the cloud has NaN or inf positions")
            if material is None:
                if need_material:
                    raise InputRejected("bad_cloud", f"{what}: the cloud has no material labels")
                return pos, None
            mat = np.asarray(material).astype(np.int64)
            if mat.shape != (n,):
                raise InputRejected("bad_cloud", f"{what}: material must be ({n},), got {mat.shape}")
            known = len(self.sim.material_names)
            if mat.min() < 0 or mat.max() >= known:
                bad = int(mat[(mat < 0) | (mat >= known)][0])
                names = ", ".join(f"{i}={m}" for i, m in enumerate(self.sim.material_names))
                raise InputRejected("unknown_material", f"{what}: material label {bad} unknown to the model ({names})")
            return pos, mat
        except InputRejected as err:
            self._reject(err)
            raise

    def set_state(self, positions, velocities=None, material=None, stamp: float | None = None,
                  voxelise: bool = False) -> None:
        """Re-initialise from an observed cloud.  Kinematic objects keep their current
        poses; inputs are kept.  A stamp (> 0) sets the state's time, else the next tick does.
        `voxelise` (a sensor's cloud, not one point per particle): one particle per occupied
        voxel of the model's spacing and material, at rest."""
        pos, mat = self._check_cloud(positions, material, "initial_state")
        vel = np.zeros_like(pos) if velocities is None else np.asarray(velocities, dtype=np.float64)
        try:
            if vel.shape != pos.shape:
                raise InputRejected("bad_cloud", f"initial_state: velocities must be {pos.shape}, got {vel.shape}")
            if not np.isfinite(vel).all():
                raise InputRejected("non_finite", "initial_state: the cloud has NaN or inf velocities")
        except InputRejected as err:
            self._reject(err)
            raise
        if voxelise:
            pos, mat = _voxelised(pos, mat, self.sim.spacing)
            vel = np.zeros_like(pos)
            self.events["set_state_resampled"] += 1
        history = self.state.velocity_history.shape[0]
        new = dataclasses.replace(self.state, positions=pos, velocity_history=np.repeat(vel[None], history, axis=0),
                                  material=mat, container_pose=self.state.container_pose.copy(),
                                  gripper_poses=self.state.gripper_poses.copy())
        self.state = new
        self.sim.set_rest_shapes(new)
        self.tracker.reset()
        self._pending = None
        self.halted = ""
        if stamp is not None and stamp > 0:
            self.state.time = float(stamp)
            self._anchored = True
        else:
            self._anchored = False
        self.events["set_state"] += 1

    def observe(self, positions, material=None, stamp: float = 0.0, arrival: float = 0.0) -> None:
        """Queue an observed cloud (any number of points; material labels as model indices,
        or None: any material) to correct the state at the next tick (tie_ros.tracking; a
        newer observation replaces one not yet used). InputRejected for a bad cloud, a
        halted twin, or a stamp older than input_timeout_s against the state's time."""
        pos, mat = self._check_cloud(positions, material, "observed_particles", need_material=False)
        try:
            if self.halted:
                raise InputRejected("halted", f"observed_particles: twin is halted: {self.halted}")
            if stamp > 0 and self._anchored and self.state.time - stamp > self.input_timeout_s:
                raise InputRejected("stale_observation", f"observed_particles: stamp {stamp:.3f} is "
                                    f"{self.state.time - stamp:.3f} s behind the twin (> input_timeout_s)")
        except InputRejected as err:
            self._reject(err)
            raise
        if self._pending is not None:
            self.events["observation_superseded"] += 1
        self._pending = (Observation(pos, mat, float(stamp)), float(arrival))

    def _apply_observation(self) -> None:
        if self._pending is None:
            return
        (obs, arrival), self._pending = self._pending, None
        start = time.perf_counter()
        self.state, report = self.tracker.correct(self.sim, self.state, obs)
        self.tracking_time.add(time.perf_counter() - start)
        if report.reinitialised:
            self.events["tracking_reinit"] += 1
        self.observed_at = arrival

    # ------------------------------------------------------------ inputs
    def count_rejection(self, err: InputRejected) -> None:
        """Count a rejection (the twin's own ones are counted where they are raised)."""
        self.rejected[err.reason] += 1
        self.last_rejection = str(err)
        err.counted = True

    _reject = count_rejection

    def set_gripper_poses(self, stamp: float, poses, arrival: float) -> None:
        try:
            arr = check_poses(np.reshape(poses, (-1, 7)) if np.size(poses) % 7 == 0 else poses,
                              "gripper_poses", self.num_grippers)
            stamp, arrival = _stamp_and_arrival(stamp, arrival)
            self.grippers.push(stamp, arr, arrival, self.input_timeout_s)
        except InputRejected as err:
            self._reject(err)
            raise

    def set_container_pose(self, stamp: float, pose, arrival: float) -> None:
        try:
            arr = check_poses(pose, "container_pose")
            if arr.shape != (7,):
                raise InputRejected("bad_pose", "container_pose: need one pose")
            stamp, arrival = _stamp_and_arrival(stamp, arrival)
            self.container.push(stamp, arr, arrival, self.input_timeout_s)
        except InputRejected as err:
            self._reject(err)
            raise

    def next_poses(self, t: float, now: float) -> tuple[np.ndarray, np.ndarray]:
        """Container (7,) and gripper (G, 7) poses for a step ending at time t."""
        c = self.container.at(t, now, self.input_timeout_s, self.max_extrapolation_s)
        g = self.grippers.at(t, now, self.input_timeout_s, self.max_extrapolation_s)
        return (self.state.container_pose.copy() if c is None else c,
                self.state.gripper_poses.copy() if g is None else g)

    # ------------------------------------------------------------ stepping
    def step(self, now: float | None = None):
        """One model step of dt with the poses at the new time.  Returns the new state,
        or None if it came out non-finite (then the twin halts on its last good state)."""
        if self.halted:
            return None
        t = self.state.time + self.dt
        container_next, grippers_next = self.next_poses(t, t if now is None else now)
        start = time.perf_counter()
        new = self.sim.step(self._placed(self.state, t if now is None else now), container_next, grippers_next)
        self.step_time.add(time.perf_counter() - start)
        new.time = t
        if not new.is_finite():
            self.halted = f"model state became non-finite at t={t:.3f} s (step {self.steps + 1}); reset to recover"
            self.events["non_finite"] += 1
            return None
        self.state = new
        self.steps += 1
        self._step_clock.append(t if now is None else now)
        return new

    def _placed(self, state, now: float):
        """`state` with each object whose track (re)started since the last step put at the
        track's pose at the state's time: the step then sees only the motion the samples
        show, not the unobserved jump from where the object was held (one step's velocity)."""
        placed = {}
        for track, key in ((self.grippers, "gripper_poses"), (self.container, "container_pose")):
            if track.restarted:
                track.restarted = False
                placed[key] = track.at(state.time, now, self.input_timeout_s, self.max_extrapolation_s)
        return dataclasses.replace(state, **placed) if placed else state

    def tick(self, now: float) -> list:
        """Advance to the node clock `now`; returns the states to publish, oldest first."""
        if self.halted or now <= 0:
            return []
        self._apply_observation()
        if not self._anchored:
            self.state.time = float(now)
            self._anchored = True
            return [self.state]
        lag = now - self.state.time
        if abs(lag) > self.max_lag_s:
            # the particles keep their state; the kinematic objects move to their poses at
            # the new time, so the next step sees their motion over one dt, not the
            # whole skipped span squeezed into one step (a velocity spike of lag / dt)
            t = float(now) - self.dt
            container, grippers = self.next_poses(t, now)
            self.state = dataclasses.replace(self.state, time=t, container_pose=container, gripper_poses=grippers)
            self.events["lag_resync"] += 1
        out = []
        while now >= self.state.time + 0.5 * self.dt and len(out) < self.max_steps_per_tick:
            new = self.step(now)
            if new is None:
                break
            out.append(new)
        return out

    def next_due(self) -> float | None:
        """Clock time at which tick() will take the next step (None: unanchored or halted)."""
        if self.halted or not self._anchored:
            return None
        return self.state.time + 0.5 * self.dt

    # ------------------------------------------------------------ preview
    def preview(self, points: list[PlanPoint], max_steps: int, on_state=None, worker=None) -> PreviewResult:
        """Roll a plan out from a copy of the current state; the twin is not touched.
        `on_state(k, time_from_start, state)` is called per step as it is computed.
        `worker`: a ready preview_worker.PreviewWorker to roll out in (another process);
        if it fails the rollout goes on here from the last state it delivered."""
        start_state = self.state.copy()
        try:
            if self.halted:
                raise InputRejected("halted", f"twin is halted: {self.halted}")
            times, grippers, containers = plan_schedule(points, self.dt, start_state.gripper_poses,
                                                        start_state.container_pose, max_steps)
        except InputRejected as err:
            self._reject(err)
            raise
        began = time.perf_counter()
        states: list = []
        for state in self._preview_steps(start_state, containers, grippers, worker, states):
            k = len(states)
            state.time = start_state.time + float(times[k])
            if not state.is_finite():
                err = InputRejected("preview_non_finite", f"preview state became non-finite at step {k + 1}")
                self._reject(err)
                raise err
            states.append(state)
            if on_state is not None:
                on_state(k, float(times[k]), state)
        elapsed = time.perf_counter() - began
        self.preview_time.add(elapsed)
        self.events["preview"] += 1
        return PreviewResult(states, times, elapsed)

    def _preview_steps(self, state, containers, grippers, worker, done: list):
        """The states after each plan step: from the worker while it answers, then here
        (`done`: the states the caller has taken so far)."""
        if worker is not None:
            from tie_ros.preview_worker import WorkerError
            try:
                yield from worker.rollout(state, self.sim.rigid_rest, containers, grippers)
                return
            except WorkerError:
                self.events["preview_worker_lost"] += 1
                state = done[-1] if done else state
        yield from self.sim.unroll(state, containers[len(done):], grippers[len(done):])

    # ------------------------------------------------------------ reporting
    def achieved_rate(self, window_s: float = 2.0) -> float:
        """Steps per second of node-clock time over the last `window_s` of steps."""
        if len(self._step_clock) < 2:
            return 0.0
        end = self._step_clock[-1]
        span = min(window_s, end - self._step_clock[0])
        if span <= 0:
            return 0.0
        return sum(1 for t in self._step_clock if end - t < span) / span

    def status(self, now: float) -> dict:
        """What diagnostics report: plain JSON-able values."""
        def age(track):
            a = track.age(now)
            return "never" if a is None else round(a, 3)
        stale = [tr.name for tr in (self.grippers, self.container) if tr.stale(now, self.input_timeout_s)]
        return {
            "model": self.model_name,
            "precision": "bf16" if getattr(self.sim.model_config, "bf16", False) else "fp32",
            "scene": self.scene_name,
            "particles": self.num_particles,
            "materials": ",".join(f"{i}={m}" for i, m in enumerate(self.material_names)),
            "grippers": ",".join(self.gripper_names),
            "dt_s": self.dt,
            "constraints": self.sim.physics.constraints,
            **{f"particles_{k}": v for k, v in self.sim.violations(self.state).items()},
            "state_time_s": round(self.state.time, 6),
            "state_finite": not self.halted,
            "halted": self.halted,
            "steps": self.steps,
            "step_time_ms_last": round(1000 * self.step_time.last, 3),
            "step_time_ms_mean": round(1000 * self.step_time.mean, 3),
            "step_time_ms_median": round(1000 * self.step_time.median, 3),
            "achieved_rate_hz": round(self.achieved_rate(), 2),
            "lag_s": round(now - self.state.time, 4) if self._anchored else 0.0,
            "max_lag_s": self.max_lag_s,
            "gripper_input_age_s": age(self.grippers),
            "container_input_age_s": age(self.container),
            "stale_inputs": ",".join(stale) or "none",
            "input_timeout_policy": "hold still",
            "rejected_total": sum(self.rejected.values()),
            **{f"rejected_{k}": v for k, v in sorted(self.rejected.items())},
            "last_rejection": self.last_rejection,
            **{f"events_{k}": v for k, v in sorted(self.events.items())},
            "preview_ms_last": round(1000 * self.preview_time.last, 2),
            **self._tracking_status(now),
        }

    def _tracking_status(self, now: float) -> dict:
        last = self.tracker.last
        return {
            "observation_age_s": "never" if self.observed_at is None else round(now - self.observed_at, 3),
            "tracking_corrections": self.tracker.corrections,
            "tracking_reinits": self.tracker.reinits,
            "tracking_discrepancy_before_m": None if last is None else round(last.discrepancy_before, 5),
            "tracking_discrepancy_after_m": None if last is None else round(last.discrepancy_after, 5),
            "tracking_particles_moved_last": 0 if last is None else last.moved,
            "tracking_ms_last": round(1000 * self.tracking_time.last, 2),
            "tracking_ms_mean": round(1000 * self.tracking_time.mean, 2),
        }


def _voxelised(positions: np.ndarray, material: np.ndarray, spacing: float):
    """One point per occupied voxel of side `spacing` and material."""
    parts = [(voxel_resample(positions[material == k], spacing), k) for k in np.unique(material)]
    return (np.concatenate([p for p, _ in parts]),
            np.concatenate([np.full(len(p), k, np.int64) for p, k in parts]))


# ---------------------------------------------------------------- building a twin

def episode_for_scene(scene: str):
    """(Episode with at least frame 0, label) for a bag path, a shipped bag name, or a
    config/scenes name/file (the teacher simulates the first frames: slow)."""
    path = Path(scene)
    looks_like_path = path.parent != Path(".") or path.suffix != ""
    if looks_like_path and not path.exists():
        raise SceneError(f"scene not found: {path} (a rosbag2 folder, a .mcap file, a shipped bag name "
                         "or a config/scenes name)")
    candidates = [path] if looks_like_path else [d / scene for d in shipped_bag_dirs()]
    for c in candidates:
        if c.exists() and (c.is_dir() or c.suffix == ".mcap"):
            from tie_ros.bags import read_episode
            try:
                episode, _report = read_episode(c)
            except Exception as err:  # noqa: BLE001 - bag readers raise many types
                raise SceneError(f"scene bag {c} is not readable: {err}") from None
            return episode, str(c)
    if path.suffix in ("", ".yaml", ".yml"):
        try:
            from tie_ros import scenes
            cfg = scenes.load_scene(scene)
        except Exception as err:  # noqa: BLE001
            raise SceneError(f"scene {scene!r} is neither a bag nor a scene config: {err}") from None
        try:
            return scenes.simulate(cfg, seed=0, num_frames=2), f"{scene} (teacher, seed 0)"
        except Exception as err:  # noqa: BLE001 - the teacher raises many types
            raise SceneError(f"scene {scene!r}: the teacher simulation failed: {type(err).__name__}: {err}") from None
    raise SceneError(f"scene {scene!r} not found (a rosbag2 folder, a .mcap file, a shipped bag name "
                     "or a config/scenes name)")


def shipped_bag_dirs() -> list[Path]:
    dirs = []
    try:
        from ament_index_python.packages import get_package_share_directory
        dirs.append(Path(get_package_share_directory("tie_ros")) / "bags")
    except Exception:  # noqa: BLE001 - not in a sourced workspace
        pass
    return dirs + [Path(__file__).resolve().parent.parent / "bags"]


def build_twin(checkpoint: str, scene: str, device: str = "cpu", precision: str = "auto", **twin_options) -> Twin:
    """Load a checkpoint (CheckpointError) and a scene (SceneError), check they match,
    and return the Twin at the scene's first frame."""
    from tie_ros import checkpoint as ckpt
    payload = ckpt.load(checkpoint)
    episode, label = episode_for_scene(scene)
    return twin_from_episode(payload, episode, device=device, precision=precision, scene_name=label,
                             model_name=Path(payload["path"]).stem, **twin_options)


def twin_from_episode(payload: dict, episode, device: str = "cpu", scene_name: str = "", model_name: str = "",
                      precision: str = "auto", **twin_options) -> Twin:
    from tie_ros import checkpoint as ckpt
    known = [m["name"] for m in payload["materials"]]
    missing = [m.name for m in episode.materials if m.name not in known]
    if missing:
        raise SceneError(f"scene {scene_name} has material(s) {', '.join(missing)} the checkpoint does not know "
                         f"(it knows {', '.join(known)})")
    max_particles = twin_options.get("max_particles", DEFAULT_MAX_PARTICLES)
    if episode.num_particles > max_particles:
        raise SceneError(f"scene {scene_name} has {episode.num_particles} particles > max_particles {max_particles}")
    if episode.num_particles == 0:
        raise SceneError(f"scene {scene_name} has no particles")
    sim = ckpt.simulator(payload, episode.container_walls, episode.gripper_shapes, device=device,
                         precision=precision)
    state = sim.initial_state(episode, 0)
    names = [g.name for g in episode.gripper_shapes]
    # one throw-away step: compiles (or loads) the inference kernels and sizes the
    # GEMMs now, not on the first live step
    sim.predict_velocities(state, state.container_pose, state.gripper_poses)
    return Twin(sim, state, gripper_names=names, scene_name=scene_name, model_name=model_name, **twin_options)
