"""Scene symmetries about the gravity axis (tie_ros.core.symmetry): plain maths checks."""
import numpy as np
import pytest

from tie_ros.core import symmetry
from tie_ros.core.constraints import SceneConstraints
from tie_ros.core.episode import BoxShape
from tie_ros.core.kinematics import quat_to_matrix, transform_points
from tie_ros.data.scenes.common import box_walls


def random_pose(rng):
    q = rng.normal(size=4)
    return np.r_[rng.normal(size=3), q / np.linalg.norm(q)]


@pytest.mark.parametrize("mode,count", [("none", 1), ("mirror", 4), ("dihedral", 8)])
def test_the_maps_fix_gravity_and_are_distinct(mode, count):
    maps = symmetry.AUGMENTS[mode]
    assert len(maps) == count and np.array_equal(maps[0], np.eye(3))
    assert len({m.tobytes() for m in maps}) == count
    for a in maps:
        np.testing.assert_array_equal(a @ [0, 0, -9.81], [0, 0, -9.81])
        np.testing.assert_allclose(a @ a.T, np.eye(3))


@pytest.mark.parametrize("k", range(8))
def test_a_mapped_pose_moves_points_as_the_map_does(k):
    """transform(mapped pose, mapped local point) == map(transform(pose, local point))."""
    a = symmetry.AUGMENTS["dihedral"][k]
    rng = np.random.default_rng(k)
    pose, local = random_pose(rng), rng.normal(size=(5, 3))
    mapped = symmetry.map_poses(a, pose)
    np.testing.assert_allclose(transform_points(symmetry.map_points(a, local), mapped),
                               symmetry.map_points(a, transform_points(local, pose)), atol=1e-12)
    assert np.linalg.det(quat_to_matrix(mapped[3:])) == pytest.approx(1.0)


@pytest.mark.parametrize("k", range(8))
def test_a_mapped_scene_counts_and_features_as_the_original(k):
    """Leak counts are the same and boundary features map with the points: the container
    walls and a tilted gripper box, both mapped, at mapped poses."""
    a = symmetry.AUGMENTS["dihedral"][k]
    rng = np.random.default_rng(10 + k)
    walls = box_walls(0.3, 0.2, 0.25, 0.05)
    grippers = [BoxShape("finger", [0.02, 0.05, 0.08], list(random_pose(rng)))]
    container, gripper = random_pose(rng), random_pose(rng)[None]
    points = rng.uniform(-0.4, 0.4, size=(600, 3)) + container[:3]
    scene = SceneConstraints(walls, grippers, 0.0)
    mapped = SceneConstraints(symmetry.map_shapes(a, walls), symmetry.map_shapes(a, grippers), 0.0)
    before = scene.violations(points, container, gripper)
    after = mapped.violations(symmetry.map_points(a, points), symmetry.map_poses(a, container),
                              symmetry.map_poses(a, gripper))
    assert before == after and before["inside_wall"] > 0 and before["outside_container"] > 0
    features = scene.boundary_features(points, container, gripper, 0.1)
    mapped_features = mapped.boundary_features(symmetry.map_points(a, points), symmetry.map_poses(a, container),
                                               symmetry.map_poses(a, gripper), 0.1)
    assert (features[:, 3] > 0).sum() > 50
    np.testing.assert_allclose(mapped_features[:, :3], symmetry.map_points(a, features[:, :3]), atol=1e-9)
    np.testing.assert_allclose(mapped_features[:, 3], features[:, 3], atol=1e-9)
