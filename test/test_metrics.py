"""Metrics against values computed by hand on tiny cases."""
import numpy as np
import pytest

from tie_ros.core import metrics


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


def _two_frames():
    """Frame 0: squared errors 1, 4 (material 0) and 9 (material 1); frame 1: 0, 0, 4."""
    true = np.zeros((2, 3, 3))
    pred = true.copy()
    pred[0, 0], pred[0, 1], pred[0, 2] = [1.0, 0, 0], [0, 2.0, 0], [0, 0, 3.0]
    pred[1, 2] = [0, 2.0, 0]
    return pred, true


def test_m3se_per_step_by_hand():
    pred, true = _two_frames()
    material = np.array([0, 0, 1])
    # frame 0: ((1 + 4) / 2 + 9) / 2 = 5.75; frame 1: (0 + 4) / 2 = 2 (the plain MSE would be 3 and 4/3)
    np.testing.assert_allclose(metrics.m3se_per_step(pred, true, material), [5.75, 2.0])
    assert metrics.m3se(pred, true, material) == pytest.approx((5.75 + 2.0) / 2)


def test_per_material_mse_by_hand():
    pred, true = _two_frames()
    # over both frames: material 0 (1 + 4 + 0 + 0) / 4, material 2 (9 + 4) / 2; absent material 1 not listed
    out = metrics.per_material_mse(pred, true, np.array([0, 0, 2]), ["dough", "water", "rice"])
    assert out == {"dough": pytest.approx(1.25), "rice": pytest.approx(6.5)}


def test_chamfer_by_hand():
    a = np.array([[0.0, 0, 0], [3.0, 0, 0]])
    b = np.array([[0.0, 0, 0], [1.0, 0, 0], [1.0, 1, 0]])
    # a -> b: 0, 2 (mean 1); b -> a: 0, 1, sqrt 2 (mean (1 + sqrt 2) / 3); the mean of the two.
    # One direction gives 1 or 0.80, squared distances 1.5, the sum of the two 1.80.
    expected = 0.5 * (1.0 + (1.0 + np.sqrt(2.0)) / 3.0)
    assert metrics.chamfer(a, b) == pytest.approx(expected)
    assert metrics.chamfer(b, a) == pytest.approx(expected)
    assert metrics.chamfer(a, a) == 0.0


def test_emd_by_hand():
    a = np.array([[0.0, 0, 0], [1.0, 0, 0], [5.0, 0, 0]])
    b = np.array([[0.0, 0, 2], [1.0, 0, 0], [5.0, 0, 1]])
    # the optimal matching pairs them in order: distances 2, 0, 1 -> mean 1 (squared: 5/3,
    # sum: 3, RMS: 1.29); given reversed, so the matching, not the order, must be found
    assert metrics.emd(a, b[::-1]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="equal-size"):
        metrics.emd(a, b[:2])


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
    growth = np.exp(np.arange(len(true)) / 3.0)[:, None, None]
    centre = true.mean(axis=1, keepdims=True)
    exploding = centre + (true - centre) * growth
    # M3SE = (g - 1)^2 x 0.02 (the grid's mean squared distance to its centre) passes 0.01
    # at g = 1.71, frame 2; without that threshold the grid's half width 0.1 g leaves the
    # bounds' 0.1 + 2 spacings at g > 3, frame 4 (before the density bound 4x, frame 5)
    assert metrics.failure_step(exploding, true, material, bounds, 0.1, 0.01) == (2, "error")
    assert metrics.failure_step(exploding, true, material, bounds, 0.1, 1e9) == (4, "out of bounds")
    nan_run = true.copy()
    nan_run[7, 3, 1] = np.nan
    assert metrics.failure_step(nan_run, true, material, bounds, 0.1, 1e9) == (7, "non-finite")


def _one_step(change, threshold=1e9, pad=0.0):
    """failure_step on [truth, change(truth)] of a 3x3x3 grid (spacing 0.1), with the
    grid's own box (widened by pad) as bounds: only the check under test can fire."""
    true = np.repeat(_truth(steps=1), 2, axis=0)
    pred = true.copy()
    change(pred[1])
    bounds = (true[0].min(axis=0) - pad, true[0].max(axis=0) + pad)
    return metrics.failure_step(pred, true, np.zeros(27, int), bounds, 0.1, threshold)


@pytest.mark.parametrize("axis,sign", [(0, 1), (2, -1)])
@pytest.mark.parametrize("spacings,fails", [(1.99, False), (2.01, True)])
def test_failure_bounds_margin_is_two_spacings(axis, sign, spacings, fails):
    corner = 26 if sign > 0 else 0                       # the grid's highest or lowest particle

    def change(frame):
        frame[corner, axis] += sign * spacings * 0.1
    assert _one_step(change) == ((1, "out of bounds") if fails else (None, ""))


@pytest.mark.parametrize("factor,fails", [(0.2525, False), (0.2475, True), (3.96, False), (4.04, True)])
def test_failure_density_bounds_are_a_quarter_and_four_times(factor, fails):
    def change(frame):    # scaled about its centre: every nearest-neighbour distance times factor
        centre = frame.mean(axis=0)
        frame[:] = centre + (frame - centre) * factor
    assert _one_step(change, pad=100.0) == ((1, "density") if fails else (None, ""))


@pytest.mark.parametrize("threshold,fails", [(0.0101, False), (0.0099, True)])
def test_failure_error_threshold(threshold, fails):
    def change(frame):    # every particle 0.1 m off in x: M3SE 0.01 m^2, within the margin
        frame[:, 0] += 0.1
    assert _one_step(change, threshold) == ((1, "error") if fails else (None, ""))


def test_evaluate_names_checkpoints_apart_when_their_files_share_a_name():
    from tie_ros.tools.evaluate import model_names
    assert model_names(["runs/a/best.pt", "runs/b/best.pt", "x/rice.pt"]) == ["a/best", "b/best", "rice"]
    assert model_names(["runs/a/best.pt", "pf/a/best.pt"]) == ["runs/a/best", "pf/a/best"]
