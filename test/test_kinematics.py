import numpy as np
import pytest

from tie_ros.core.kinematics import (compose, invert, quat_to_matrix, rigid_point_velocities,
                                sample_box_surface, transform_points)


def test_box_surface_points_on_faces_and_spacing():
    h = np.array([0.1, 0.05, 0.2])
    p = sample_box_surface(h, 0.03)
    assert p.shape[1] == 3 and len(p) == len(np.unique(p, axis=0))
    on_face = np.isclose(np.abs(p), h).any(axis=1)
    assert on_face.all()
    assert (np.abs(p) <= h + 1e-12).all()
    # every corner present, faces covered at <= spacing
    for c in np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).T.reshape(-1, 3):
        assert np.isclose(p, c * h).all(axis=1).any()
    top = p[np.isclose(p[:, 2], h[2])]
    xs = np.unique(top[:, 0])
    assert np.diff(xs).max() <= 0.03 + 1e-12
    np.testing.assert_array_equal(p, sample_box_surface(h, 0.03))  # deterministic


def test_box_surface_cube_count_and_plate():
    assert len(sample_box_surface([0.1] * 3, 0.05)) == 5 ** 3 - 3 ** 3
    plate = sample_box_surface([0.1, 0.1, 0.0], 0.1)
    assert plate.shape == (9, 3) and np.all(plate[:, 2] == 0)
    with pytest.raises(ValueError):
        sample_box_surface([0.1, 0.1, 0.1], 0.0)


def test_quaternion_matrix():
    np.testing.assert_allclose(quat_to_matrix([0, 0, 0, 1]), np.eye(3))
    s = np.sqrt(0.5)
    Rz = quat_to_matrix([0, 0, s, s])  # 90 deg about z
    np.testing.assert_allclose(Rz @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    rng = np.random.default_rng(0)
    q = rng.normal(size=(5, 4))
    R = quat_to_matrix(q)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), (5, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0)


def test_transform_compose_invert():
    rng = np.random.default_rng(1)
    a = np.concatenate([rng.normal(size=3), rng.normal(size=4)])
    b = np.concatenate([rng.normal(size=3), rng.normal(size=4)])
    pts = rng.normal(size=(7, 3))
    np.testing.assert_allclose(transform_points(pts, compose(a, b)),
                               transform_points(transform_points(pts, b), a), atol=1e-12)
    ident = compose(a, invert(a))
    np.testing.assert_allclose(ident, [0, 0, 0, 0, 0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(transform_points(pts, [1, 2, 3, 0, 0, 0, 1]), pts + [1, 2, 3])


def test_rigid_point_velocities():
    v = rigid_point_velocities([[1, 0, 0]], [0, 0, 0, 0, 0, 0, 1], [0, 0, 1], [0, 0, 2])
    np.testing.assert_allclose(v, [[0, 2, 1]])
