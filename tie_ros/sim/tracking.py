"""Observed point clouds pull the twin's particles toward the scene (rclpy-free).

An observation is what a perception pipeline gives: a partial, noisy cloud with any
number of points and no correspondence to the particles, optionally labelled by
material. `Tracker.correct` turns it into a correction of one TwinState:

1. Registration, per material, on a working copy of the positions. First
   `height_passes` global fits per body: the vertical residuals of the observed points
   (each point's offset from its nearest particle) fitted by one vertical move linear in
   height (a lift and a stretch), applied to every particle of the body, seen or not. A
   model's water that sits low or packs denser is such a move, and the occluded part
   shares it. Horizontal moves are left to the local passes: with a side hidden, the
   seen points pull a body toward their side, and a global fit would carry that pull
   into the hidden part (it did on FluidFall's drops).
   Then a few iterations of a non-rigid ICP: every observed point's residual is its
   offset from its nearest particle, and each particle moves by the Gaussian-weighted
   mean of the residuals anchored around it, shrunk toward no move by a prior. Sensor
   noise averages out, a right prediction stays where it is, and a wrong one follows
   the smooth field of its observed neighbourhood; a point with no particle within
   `reach` is an outlier. The length scale goes from `coarse_spacings` to one spacing
   over the iterations (coarse first: the errors of a good model are smooth, and an
   occluded region next to an observed one shares them). Only particles within
   `support` of an observed point move, weighted down with their distance from it by
   the prior; farther ones keep the prediction.
2. The prediction is blended toward the registered positions with `gain`, each
   particle's move clipped to `max_correction`; a rigid body moves as a whole (the
   best rigid fit of its particles' moves).
3. Velocities take `velocity_gain` of the move spread over the time since the last
   correction (a twin that lags its observations also moves too slowly), then the
   scene's constraints put every particle back where it may be, with no velocity into
   the surface it was pushed out of.

When the observation is far from the prediction (mean distance from an observed point
to its nearest particle above `reinit_spacings` for `reinit_after` observations in a
row) the twin is re-initialised from it instead: each material's points voxelised at
the model's spacing and resampled to that material's particle count.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from tie_ros.core.neighbours import grid_neighbours
from tie_ros.core.rigid import project_rigid

PRIOR_MASS = 1.0     # zero-move prior in the smoothing, in units of one observed point's weight
MIN_RIGID_POINTS = 3  # a rigid body needs this many observed particles for a rigid fit
MIN_HEIGHT_FIT_POINTS = 10  # a body's global height fit needs this many observed points
BODY_LINK_SPACINGS = 2.0    # particles this near each other belong to one body in the height fits
KERNEL_REACH = 2.0    # Gaussian weights are cut off at this many sigmas (exp(-2) = 0.14 there)


@dataclass
class TrackingConfig:
    """How observations correct the twin (lengths in model particle spacings)."""

    gain: float = 1.0                    # fraction of the registered move applied, (0, 1]
    height_passes: int = 3               # global vertical fits (linear in height) before the local ones
    iterations: int = 6                  # registration iterations per observation, coarse to fine
    coarse_spacings: float = 5.0         # length scale of the first iteration (the last one's is 1)
    support_spacings: float = 10.0       # only particles this near an observed point move
    reach_spacings: float = 10.0         # a point farther than this from every particle is ignored
    max_correction_spacings: float = 2.0  # largest move of one particle per observation
    velocity_gain: float = 0.3           # fraction of move / time-since-last-correction added to velocities
    reinit_spacings: float = 4.0         # discrepancy that counts toward a re-initialisation
    reinit_after: int = 3                # that many observations in a row -> re-initialise (0: never)

    RANGES = {"gain": (1e-6, 1.0), "height_passes": (0, 10), "iterations": (1, 20), "coarse_spacings": (1.0, 10.0),
              "support_spacings": (0.5, 100.0),
              "reach_spacings": (0.0, 100.0), "max_correction_spacings": (0.0, 100.0),
              "velocity_gain": (0.0, 1.0), "reinit_spacings": (0.1, 1000.0), "reinit_after": (0, 1000)}

    def __post_init__(self):
        for name, (lo, hi) in self.RANGES.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not lo <= value <= hi:
                raise ValueError(f"tracking.{name} = {value!r}: must be a number in [{lo}, {hi}]")
        if not all(float(getattr(self, name)).is_integer() for name in ("height_passes", "iterations", "reinit_after")):
            raise ValueError("tracking.height_passes, tracking.iterations and tracking.reinit_after must be integers")


@dataclass
class Observation:
    """An observed cloud: positions (M, 3) in the twin's frame, material (M,) as the
    model's material indices or None (any material), stamp in seconds."""

    positions: np.ndarray
    material: np.ndarray | None = None
    stamp: float = 0.0


@dataclass
class Correction:
    """What one observation did (distances in metres)."""

    discrepancy_before: float    # mean distance observed point -> nearest particle, before
    discrepancy_after: float     # the same after the correction
    moved: int                   # particles moved
    reinitialised: bool = False


def _groups(state_material: np.ndarray, observed_material):
    """(particle mask, observed-point mask) per material that the observation labels
    (one group of everything when it carries no labels)."""
    if observed_material is None:
        yield np.ones(len(state_material), bool), slice(None)
        return
    for k in np.unique(observed_material):
        particles = state_material == k
        if particles.any():
            yield particles, observed_material == k


def discrepancy(positions: np.ndarray, material: np.ndarray, obs: Observation) -> float:
    """Mean distance from each observed point to the nearest particle of its material
    (one-sided: occluded particles are not counted against the prediction)."""
    total, count = 0.0, 0
    for particles, points in _groups(material, obs.material):
        q = obs.positions[points]
        if len(q):
            distance, _ = cKDTree(positions[particles]).query(q, k=1)
            total, count = total + float(distance.sum()), count + len(q)
    return total / count if count else 0.0


@njit(cache=True, nogil=True)
def _csr_sums(indptr, members, recv, src, values, weights, sigma):
    """For each receiver r: W[r] = sum of w(r, s) and V[r] = sum of w(r, s) values[s] over
    its CSR row of sources s, w = weights[s] exp(-|r - s|^2 / 2 sigma^2)."""
    total, acc = np.zeros(recv.shape[0]), np.zeros((recv.shape[0], values.shape[1]))
    inv = -0.5 / sigma ** 2
    for r in range(recv.shape[0]):
        for e in range(indptr[r], indptr[r + 1]):
            s = members[e]
            d2 = (recv[r, 0] - src[s, 0]) ** 2 + (recv[r, 1] - src[s, 1]) ** 2 + (recv[r, 2] - src[s, 2]) ** 2
            w = weights[s] * np.exp(inv * d2)
            total[r] += w
            for k in range(values.shape[1]):
                acc[r, k] += w * values[s, k]
    return total, acc


def _kernel_sums(recv, src, values, weights, sigma, radius):
    """(W, V) of _csr_sums over the sources within `radius` of each receiver, found by
    the project's grid search (neighbours.grid_neighbours), or by a KD-tree where the
    grid does not fit (an outlier point far from the rest)."""
    if len(recv) == 0 or len(src) == 0:
        return np.zeros(len(recv)), np.zeros((len(recv), values.shape[1]))
    csr = grid_neighbours(recv, src, radius)
    if csr is None:
        rows = cKDTree(src).query_ball_point(recv, radius)
        indptr = np.zeros(len(recv) + 1, np.int64)
        indptr[1:] = np.cumsum([len(row) for row in rows])
        csr = indptr, np.fromiter((s for row in rows for s in row), np.int64, int(indptr[-1]))
    return _csr_sums(*csr, recv, src, np.ascontiguousarray(values), np.ascontiguousarray(weights, np.float64), sigma)


def _register(p: np.ndarray, q: np.ndarray, movable: np.ndarray, spacing: float, sigma: float,
              config: TrackingConfig) -> np.ndarray:
    """One registration pass of particles p (n, 3) to observed points q (m, 3) at length
    scale sigma -> displacement (n, 3), zero where `movable` (n,) is False.

    Each observed point's residual is its offset from its nearest particle; a particle's
    move is the Gaussian-weighted mean of the residuals anchored near it, shrunk toward
    zero by PRIOR_MASS. A prediction that is right leaves only the sensor noise as
    residuals, so it stays put (matching each particle to the mean of the points around
    it instead moved a perfect prediction by 9 mm RMS on BoxBath, 30 % of points seen)."""
    p, q = np.ascontiguousarray(p, np.float64), np.ascontiguousarray(q, np.float64)
    distance, nearest = cKDTree(p).query(q, k=1, distance_upper_bound=config.reach_spacings * spacing)
    hit = np.isfinite(distance)   # a point farther than reach from every particle is an outlier
    anchors = np.ascontiguousarray(p[nearest[hit]])
    residuals = np.ascontiguousarray(q[hit] - anchors)
    move = np.zeros_like(p)
    rows = np.flatnonzero(movable)
    if len(rows) and len(anchors):
        weight, pulled = _kernel_sums(np.ascontiguousarray(p[rows]), anchors, residuals, np.ones(len(anchors)),
                                      sigma, KERNEL_REACH * sigma)
        move[rows] = pulled / (weight + PRIOR_MASS)[:, None]
    return move


def _height_fit(anchor_z: np.ndarray, residual_z: np.ndarray, z: np.ndarray, spacing: float) -> np.ndarray:
    """One body's global pass: the vertical residuals (m,) of observed points at their
    nearest particles' heights anchor_z (m,), least-squares fitted by dz(z) = t + g (z - z0)
    (z is up, as gravity in every scene) -> that dz at every particle height z (n,). Ridge
    terms shrink t and g toward no move when few points are seen."""
    if len(anchor_z) < MIN_HEIGHT_FIT_POINTS:
        return np.zeros_like(z)
    z0 = anchor_z.mean()
    design = np.stack([anchor_z - z0, np.ones(len(anchor_z))], axis=1)
    # the gradient's ridge weighs as much as all anchors one spacing from z0 would
    ridge = np.diag([PRIOR_MASS * len(anchor_z) * spacing ** 2, PRIOR_MASS])
    coef = np.linalg.solve(design.T @ design + ridge, design.T @ residual_z)
    return np.stack([z - z0, np.ones(len(z))], axis=1) @ coef


def bodies(p: np.ndarray, spacing: float) -> tuple[int, np.ndarray]:
    """(count, body index (n,)) of the connected parts of p: particles within
    BODY_LINK_SPACINGS of each other are one body (two drops before they merge are two)."""
    pairs = cKDTree(p).query_pairs(BODY_LINK_SPACINGS * spacing, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(p), len(p)))
    return connected_components(graph, directed=False)


def _height_fits(p: np.ndarray, q: np.ndarray, body: tuple[int, np.ndarray], spacing: float,
                 config: TrackingConfig) -> np.ndarray:
    """One global pass over particles p (n, 3) -> their move (n, 3), zero in x and y: per
    body (bodies(p)), _height_fit of the observed points q (m, 3) whose nearest particle
    (within `reach`) is in it."""
    distance, nearest = cKDTree(p).query(q, k=1, distance_upper_bound=config.reach_spacings * spacing)
    hit = np.isfinite(distance)
    anchors = nearest[hit]
    residual_z = q[hit, 2] - p[anchors, 2]
    count, index = body
    move = np.zeros_like(p)
    for b in range(count):
        members, points = index == b, index[anchors] == b
        move[members, 2] = _height_fit(p[anchors[points], 2], residual_z[points], p[members, 2], spacing)
    return move


def voxel_resample(points: np.ndarray, spacing: float, count: int | None = None, seed: int = 0) -> np.ndarray:
    """Points voxelised at `spacing` (one centroid per occupied voxel); with `count`,
    resampled to exactly that many (a random subset, or the voxels plus jittered copies)."""
    points = np.asarray(points, dtype=np.float64)
    keys = np.floor(points / spacing).astype(np.int64)
    _, voxel, sizes = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    voxel = voxel.reshape(-1)
    centres = np.stack([np.bincount(voxel, points[:, a]) for a in range(3)], axis=1) / sizes[:, None]
    if count is None or count == len(centres):
        return centres
    rng = np.random.default_rng(seed)
    if count < len(centres):
        return centres[np.sort(rng.choice(len(centres), count, replace=False))]
    extra = centres[rng.integers(0, len(centres), count - len(centres))]
    return np.concatenate([centres, extra + rng.uniform(-0.3, 0.3, extra.shape) * spacing])


class Tracker:
    """Corrects a Simulator's states with observations; counts what it did."""

    def __init__(self, config: TrackingConfig, spacing: float):
        self.config, self.spacing = config, float(spacing)
        self.far_in_a_row = 0
        self.last_time: float | None = None
        self.corrections = 0
        self.reinits = 0
        self.last: Correction | None = None

    def reset(self) -> None:
        self.far_in_a_row, self.last_time, self.last = 0, None, None

    def correct(self, sim, state, obs: Observation):
        """-> (corrected TwinState, Correction). `sim`: the twin's Simulator (its rigid rest
        shapes, constraints and dt)."""
        before = discrepancy(state.positions, state.material, obs)
        far = before > self.config.reinit_spacings * self.spacing
        self.far_in_a_row = self.far_in_a_row + 1 if far else 0
        if self.config.reinit_after and self.far_in_a_row >= self.config.reinit_after:
            new = self._reinitialised(sim, state, obs)
            self.far_in_a_row, self.reinits = 0, self.reinits + 1
            report = Correction(before, discrepancy(new.positions, new.material, obs), len(new.positions), True)
        else:
            new = self._pulled(sim, state, obs)
            moved = int((new.positions != state.positions).any(axis=1).sum())
            report = Correction(before, discrepancy(new.positions, new.material, obs), moved)
        self.corrections += 1
        self.last_time, self.last = state.time, report
        return new, report

    def _pulled(self, sim, state, obs: Observation):
        cfg, work = self.config, state.positions.copy()
        for particles, points in _groups(state.material, obs.material):
            q = obs.positions[points]
            if len(q) == 0:
                continue
            body = bodies(work[particles], self.spacing) if cfg.height_passes else None
            for _ in range(cfg.height_passes):
                work[particles] += _height_fits(work[particles], q, body, self.spacing, cfg)
            near, _ = cKDTree(q).query(work[particles], k=1)
            movable = near <= cfg.support_spacings * self.spacing
            for sigma in np.geomspace(cfg.coarse_spacings, 1.0, cfg.iterations) * self.spacing:
                work[particles] += _register(work[particles], q, movable, self.spacing, sigma, cfg)
        delta = cfg.gain * (work - state.positions)
        length = np.linalg.norm(delta, axis=1, keepdims=True)
        limit = cfg.max_correction_spacings * self.spacing
        delta *= np.minimum(1.0, limit / np.maximum(length, 1e-12))
        positions = state.positions + delta
        for k, rest in sim.rigid_rest.items():   # a rigid body moves as a whole
            members = state.material == k
            if np.count_nonzero(delta[members].any(axis=1)) >= MIN_RIGID_POINTS:
                positions[members] = project_rigid(rest, positions[members])
            else:
                positions[members] = state.positions[members]
        return self._consistent(sim, state, positions)

    def _consistent(self, sim, state, positions):
        """Velocities that follow the move, then the scene's constraints."""
        history = state.velocity_history.copy()
        elapsed = sim.dt if self.last_time is None else float(np.clip(state.time - self.last_time, sim.dt, 0.5))
        history += self.config.velocity_gain * (positions - state.positions) / elapsed
        if sim.physics.constraints == "project":
            projected, pushed = sim.geometry.solids.project(positions, state.material, list(sim.rigid_rest),
                                                            state.container_pose, state.gripper_poses)
            normal = projected[pushed] - positions[pushed]
            normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
            into = np.minimum(np.einsum("hnk,nk->hn", history[:, pushed], normal), 0.0)
            history[:, pushed] -= into[..., None] * normal[None]
            positions = projected
        return dataclasses.replace(state, positions=positions, velocity_history=history)

    def _reinitialised(self, sim, state, obs: Observation):
        """The observation, per material resampled to that material's particle count; a
        material the observation does not show keeps its particles."""
        positions = state.positions.copy()
        for particles, points in _groups(state.material, obs.material):
            q = obs.positions[points]
            if len(q):
                positions[particles] = voxel_resample(q, self.spacing, int(particles.sum()))
        new = dataclasses.replace(state, positions=positions, velocity_history=np.zeros_like(state.velocity_history))
        sim.set_rest_shapes(new)
        if sim.physics.constraints == "project":
            new.positions, _ = sim.geometry.solids.project(positions, state.material, list(sim.rigid_rest),
                                                           state.container_pose, state.gripper_poses)
        return new


def synthetic_observation(truth: np.ndarray, material: np.ndarray, rng: np.random.Generator,
                          fraction: float = 0.3, noise: float = 0.002, hidden_above_y: float | None = None,
                          stamp: float = 0.0) -> Observation:
    """What a camera might give of a true frame: `fraction` of the particles at random,
    Gaussian noise of `noise` m, points with y above `hidden_above_y` occluded."""
    keep = rng.random(len(truth)) < fraction
    if hidden_above_y is not None:
        keep &= truth[:, 1] <= hidden_above_y
    points = truth[keep] + rng.normal(0.0, noise, (int(keep.sum()), 3))
    return Observation(points, np.asarray(material)[keep].astype(np.int64), stamp)


@dataclass
class ObserveOptions:
    """How evaluate --observe sees the truth: rate, fraction of the particles, noise, occlusion."""

    rate_hz: float = 10.0
    fraction: float = 0.3
    noise_m: float = 0.002
    occlude: bool = True

    def every(self, dt: float) -> int:
        return max(1, int(round(1.0 / (self.rate_hz * dt))))


class SyntheticCamera:
    """Observations of an episode's true frames for offline evaluation: every `every`
    frames a fraction of the particles with noise; the half with y above the frame-0
    median is hidden (a camera looking along +y sees the near half)."""

    def __init__(self, truth: np.ndarray, material: np.ndarray, every: int, fraction: float = 0.3,
                 noise: float = 0.002, occlude: bool = True, seed: int = 0):
        self.truth, self.material, self.every = truth, np.asarray(material, np.int64), int(every)
        self.fraction, self.noise = float(fraction), float(noise)
        self.hidden_above_y = float(np.median(truth[0][:, 1])) if occlude else None
        self.rng = np.random.default_rng(seed)

    def observe(self, frame: int) -> Observation | None:
        if frame % self.every or frame >= len(self.truth):
            return None
        return synthetic_observation(self.truth[frame], self.material, self.rng, self.fraction, self.noise,
                                     self.hidden_above_y)


class TrackedSteps:
    """A rollout's `correct` hook: after each step, the camera's observation of that
    frame (if any) corrects the state (rollout(..., correct=TrackedSteps(...)))."""

    def __init__(self, sim, tracker: Tracker, camera: SyntheticCamera, start: int = 0):
        self.sim, self.tracker, self.camera, self.start = sim, tracker, camera, start
        self.reports: list[Correction] = []

    def __call__(self, k: int, state):
        obs = self.camera.observe(self.start + k)
        if obs is None:
            return state
        state, report = self.tracker.correct(self.sim, state, obs)
        self.reports.append(report)
        return state
