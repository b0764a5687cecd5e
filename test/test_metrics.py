"""Metrics against values computed by hand on tiny cases."""
import numpy as np
import pytest

from tie_ros import metrics


def test_m3se_by_hand_two_materials():
    true = np.zeros((1, 3, 3))
    pred = true.copy()
    pred[0, 0] = [1.0, 0.0, 0.0]      # material 0, error 1
    pred[0, 1] = [0.0, 2.0, 0.0]      # material 0, error 4
    pred[0, 2] = [0.0, 0.0, 3.0]      # material 1, error 9
    material = np.array([0, 0, 1])
    # material 0: (1 + 4) / 2 = 2.5, material 1: 9  ->  (2.5 + 9) / 2
    assert metrics.m3se(pred, true, material) == pytest.approx(5.75)


def test_m3se_is_mse_for_one_material():
    rng = np.random.default_rng(0)
    pred, true = rng.normal(size=(4, 10, 3)), rng.normal(size=(4, 10, 3))
    mse = np.mean(np.sum((pred - true) ** 2, axis=-1))
    assert metrics.m3se(pred, true, np.zeros(10, int)) == pytest.approx(mse)


def test_horizons_and_per_step():
    per_step = np.arange(12, dtype=float)
    out = metrics.horizon_errors(per_step)
    assert out["h1"] == 1 and out["h5"] == 5 and out["h10"] == 10 and "h20" not in out
    assert out["full"] == pytest.approx(np.mean(np.arange(1, 12)))


def test_chamfer_and_emd_by_hand():
    a = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    b = np.array([[0.0, 0, 1], [1.0, 0, 1]])
    assert metrics.chamfer(a, b) == pytest.approx(1.0)
    assert metrics.emd(a, b[::-1]) == pytest.approx(1.0)  # the optimal matching, not the given order
    assert metrics.chamfer(a, a) == 0.0


def test_kinetic_energy_error_by_hand():
    true_v = np.ones((3, 2, 3))        # KE per frame = 0.5 * 2 * 3 = 3
    pred_v = 2 * np.ones((3, 2, 3))    # KE = 12: error 9 against a mean true KE of 3
    assert metrics.kinetic_energy_error(pred_v, true_v) == pytest.approx(3.0)
    true_v[1] = 0.0                    # truth at rest in one frame: mean true KE 1.5
    assert metrics.kinetic_energy_error(pred_v, true_v) == pytest.approx((12 + 9) / 2 / 1.5)


def test_rigid_shape_error_zero_for_a_rotated_body():
    rest = np.random.default_rng(1).normal(size=(8, 3))
    angle = 0.7
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    frames = np.stack([rest @ rot.T + [1, 2, 3], rest])
    assert metrics.rigid_shape_error(frames, rest) < 1e-9
    bent = frames.copy()
    bent[0, 0] += 0.5
    assert metrics.rigid_shape_error(bent, rest) > 0.01


def _truth(steps=30, n=27, spacing=0.1):
    grid = np.stack(np.meshgrid(*[np.arange(3) * spacing] * 3), -1).reshape(-1, 3)[:n]
    drift = np.linspace(0, 0.2, steps)[:, None, None] * np.array([1.0, 0, 0])
    return grid[None] + drift


def test_failure_fires_on_an_exploding_rollout_and_not_on_truth():
    true = _truth()
    material = np.zeros(true.shape[1], int)
    bounds = (true.min(axis=(0, 1)), true.max(axis=(0, 1)))
    assert metrics.failure_step(true, true, material, bounds, 0.1, 0.01) == (None, "")
    exploding = true.copy()
    growth = np.exp(np.arange(len(true)) / 3.0)[:, None, None]
    centre = true.mean(axis=1, keepdims=True)
    exploding = centre + (true - centre) * growth
    step, why = metrics.failure_step(exploding, true, material, bounds, 0.1, 0.01)
    assert step is not None and 0 < step < len(true) and why in {"out of bounds", "density", "error"}
    nan_run = true.copy()
    nan_run[7, 3, 1] = np.nan
    assert metrics.failure_step(nan_run, true, material, bounds, 0.1, 1e9) == (7, "non-finite")


def test_evaluate_names_checkpoints_apart_when_their_files_share_a_name():
    from tie_ros.evaluate import model_names
    assert model_names(["runs/a/best.pt", "runs/b/best.pt", "x/rice.pt"]) == ["a/best", "b/best", "rice"]
    assert model_names(["runs/a/best.pt", "pf/a/best.pt"]) == ["runs/a/best", "pf/a/best"]
