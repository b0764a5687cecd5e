"""The live digital twin, as pure logic (no rclpy): a Simulator plus an initial state,
driven by stamped kinematic inputs.  The predictor node (tie_ros.ros.node) is a thin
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

Kinematic inputs and rejections: see :mod:`tie_ros.runtime.twin_inputs`.

Non-finite state: if a step produces NaN/inf the twin *halts*: it keeps its last
finite state, ticks return nothing (the node publishes nothing), ``status()`` says
so, and :meth:`reset` or :meth:`set_state` recovers.
"""
from __future__ import annotations

import dataclasses
import time
from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np

from tie_ros.sim.tracking import Observation, Tracker, TrackingConfig, voxel_resample
from tie_ros.runtime.twin_inputs import (CONTAINER_JOINT, DEFAULT_MAX_EXTRAPOLATION_S, InputRejected,  # noqa: F401
                                 PlanPoint, PoseTrack, SceneError, WorkerError, _stamp_and_arrival, check_poses,
                                 interpolate_poses, plan_schedule, slerp)

DEFAULT_INPUT_TIMEOUT_S = 0.5
DEFAULT_MAX_LAG_S = 0.5
DEFAULT_MAX_STEPS_PER_TICK = 3
DEFAULT_MAX_PARTICLES = 20000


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
    ``material_names`` (what :class:`tie_ros.sim.rollout.Simulator` has)."""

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
        or None: any material) to correct the state at the next tick (tie_ros.sim.tracking; a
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
            "precision": "bf16" if getattr(self.sim.model, "bf16", False) else "fp32",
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
