"""Rollout metrics (pure numpy/scipy). Arrays are (T, N, 3) unless stated; frame 0 is
the shared initial state.

- m3se: the paper's eq. 19, mean over materials of the per-material mean squared
  error ||q_hat - q||^2 (summed over x, y, z); equal to the MSE when K = 1.
- chamfer: mean nearest-neighbour distance, both directions, between the sets.
- emd: exact earth mover's distance between equal-size sets (optimal matching,
  scipy's linear_sum_assignment), mean matched distance.
- kinetic-energy error: error of sum 0.5 |v|^2 (unit mass per particle), relative to
  the true episode's mean kinetic energy.
- rigid-shape error: RMS residual of the best rigid fit of the rest shape.
- failure: first step where a rollout leaves physical bounds (see failure_step).
"""
from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from tie_ros.core.rigid import fit_rigid

HORIZONS = (1, 5, 10, 20, 50, 100)


def squared_error(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """||pred - true||^2 per particle, shape (..., N)."""
    return np.sum((np.asarray(pred, dtype=np.float64) - np.asarray(true, dtype=np.float64)) ** 2, axis=-1)


def m3se(pred: np.ndarray, true: np.ndarray, material: np.ndarray) -> float:
    """Mean over materials of the per-material mean squared error; any leading frame axes
    are averaged too."""
    err = squared_error(pred, true)
    return float(np.mean([err[..., material == k].mean() for k in np.unique(material)]))


def per_material_mse(pred, true, material, names) -> dict:
    err = squared_error(pred, true)
    return {names[k]: float(err[..., material == k].mean()) for k in np.unique(material)}


def m3se_per_step(pred: np.ndarray, true: np.ndarray, material: np.ndarray) -> np.ndarray:
    """(T,) M3SE of each frame."""
    err = squared_error(pred, true)
    return np.mean([err[:, material == k].mean(axis=1) for k in np.unique(material)], axis=0)


def horizon_errors(per_step: np.ndarray, horizons=HORIZONS) -> dict:
    """Error at the given rollout steps (frame h), where the rollout is long enough."""
    out = {f"h{h}": float(per_step[h]) for h in horizons if h < len(per_step)}
    out["full"] = float(np.mean(per_step[1:])) if len(per_step) > 1 else 0.0
    return out


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    if len(a) == 0 or len(b) == 0:
        return 0.0
    da, _ = cKDTree(b).query(a)
    db, _ = cKDTree(a).query(b)
    return float(0.5 * (da.mean() + db.mean()))


def emd(a: np.ndarray, b: np.ndarray) -> float:
    """Exact EMD (mean matched distance) for equal-size point sets."""
    if len(a) != len(b):
        raise ValueError(f"emd needs equal-size sets, got {len(a)} and {len(b)}")
    cost = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    rows, cols = linear_sum_assignment(cost)
    return float(cost[rows, cols].mean())


def kinetic_energy(velocities: np.ndarray) -> np.ndarray:
    return 0.5 * np.sum(np.asarray(velocities, dtype=np.float64) ** 2, axis=(-1, -2))


def kinetic_energy_error(pred_v: np.ndarray, true_v: np.ndarray) -> float:
    """Mean absolute error of the total kinetic energy over frames 1..T-1, relative to the
    true episode's mean kinetic energy (per-frame ratios blow up when the truth is at rest)."""
    kp, kt = kinetic_energy(pred_v[1:]), kinetic_energy(true_v[1:])
    return float(np.mean(np.abs(kp - kt)) / max(float(np.mean(kt)), 1e-12))


def rigid_shape_error(positions: np.ndarray, rest: np.ndarray) -> float:
    """RMS residual (metres) of the best rigid fit of `rest` onto each frame, averaged."""
    residuals = []
    for frame in positions:
        rotation, translation = fit_rigid(rest, frame)
        residuals.append(np.sqrt(np.mean(np.sum((rest @ rotation.T + translation - frame) ** 2, axis=-1))))
    return float(np.mean(residuals))


def failure_step(pred: np.ndarray, true: np.ndarray, material: np.ndarray, bounds: tuple[np.ndarray, np.ndarray],
                 spacing: float, error_threshold: float) -> tuple[int | None, str]:
    """First frame where the rollout fails, and why; (None, "") when it never does.

    - "non-finite": a NaN or inf anywhere;
    - "out of bounds": a particle more than 2 spacings outside the box `bounds`
      (lower, upper corners: the container or the truth's extent over the episode);
    - "density": the mean nearest-neighbour distance leaves [0.25, 4] x the truth's
      at that frame (collapse or explosion of the particle set);
    - "error": the frame's M3SE exceeds `error_threshold` (m^2).
    """
    lower, upper = (np.asarray(b) for b in bounds)
    margin = 2.0 * spacing
    per_step = m3se_per_step(np.nan_to_num(pred, nan=1e6, posinf=1e6, neginf=-1e6), true, material)
    for t in range(len(pred)):
        frame = pred[t]
        if not np.isfinite(frame).all():
            return t, "non-finite"
        if (frame < lower - margin).any() or (frame > upper + margin).any():
            return t, "out of bounds"
        if len(frame) > 1:
            spread_pred = cKDTree(frame).query(frame, k=2)[0][:, 1].mean()
            spread_true = cKDTree(true[t]).query(true[t], k=2)[0][:, 1].mean()
            if not 0.25 * spread_true <= spread_pred <= 4.0 * spread_true:
                return t, "density"
        if per_step[t] > error_threshold:
            return t, "error"
    return None, ""
