"""Best rigid transform between point sets (Kabsch), shared by rollout and metrics."""
from __future__ import annotations

import numpy as np


def fit_rigid(rest: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation R and translation t minimising sum |R @ rest_i + t - target_i|^2."""
    rest_c, target_c = rest.mean(0), target.mean(0)
    u, _, vt = np.linalg.svd((rest - rest_c).T @ (target - target_c))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rotation = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return rotation, target_c - rotation @ rest_c


def project_rigid(rest: np.ndarray, target: np.ndarray) -> np.ndarray:
    """`rest` moved by the rigid transform that best fits `target`."""
    rotation, translation = fit_rigid(rest, target)
    return rest @ rotation.T + translation
