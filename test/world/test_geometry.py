"""Poses, boxes, the drivable grid and trajectory checks (doe_ros/world/geometry.py)."""

import ast
import pathlib

import numpy as np

from doe_ros.world.geometry import (DrivableGrid, box_corners, boxes_overlap, check_trajectory, compose_pose,
                                    relative_pose, wrap_angle)

WORLD = pathlib.Path(__file__).resolve().parents[2] / "doe_ros" / "world"


def test_relative_and_compose_are_inverse():
    rng = np.random.default_rng(0)
    for _ in range(20):
        ref = rng.uniform([-50, -50, -np.pi], [50, 50, np.pi])
        pose = rng.uniform([-50, -50, -np.pi], [50, 50, np.pi])
        np.testing.assert_allclose(compose_pose(ref, relative_pose(ref, pose)), [*pose[:2], wrap_angle(pose[2])],
                                   atol=1e-9)


def test_relative_pose_is_right_handed():
    # A point 1 m to the left of an ego facing +y (yaw +90 deg) lies at odom x - 1.
    local = relative_pose(np.array([10.0, 5.0, np.pi / 2]), np.array([9.0, 5.0, np.pi / 2]))
    np.testing.assert_allclose(local, [0.0, 1.0, 0.0], atol=1e-12)


def test_boxes_overlap():
    a = box_corners(0.0, 0.0, 0.0, 4.0, 2.0)
    assert boxes_overlap(a, box_corners(3.9, 0.0, 0.0, 4.0, 2.0))
    assert not boxes_overlap(a, box_corners(4.1, 0.0, 0.0, 4.0, 2.0))
    # rotated 45 deg: corner reach is sqrt(2) * 1 = 1.41 m beyond the centre across the diagonal
    assert not boxes_overlap(a, box_corners(0.0, 2.5, np.pi / 4, 2.0, 2.0))
    assert boxes_overlap(a, box_corners(0.0, 2.3, np.pi / 4, 2.0, 2.0))


def _strip_grid() -> DrivableGrid:
    """A 4 m wide, 200 m long straight lane from x = 0, centred on y = 0."""
    quad = np.array([[[0.0, 2.0], [200.0, 2.0], [200.0, -2.0], [0.0, -2.0]]])
    return DrivableGrid.from_quads(quad)


def test_drivable_grid():
    grid = _strip_grid()
    assert grid.contains(np.array([[10.0, 0.0], [150.0, 1.5]])).all()
    assert not grid.contains(np.array([[10.0, 3.0], [-20.0, 0.0], [500.0, 0.0]])).any()


def test_check_trajectory_labels():
    grid = _strip_grid()
    ego = np.array([5.0, 0.0, 0.0])
    straight = np.array([[5.0 * (k + 1), 0.0] for k in range(6)])
    # A car 30 m ahead, stopped: driving through it collides; the same car driving away does not.
    stopped = (7, np.vstack([[30.0, 0.0, 0.0]] * 7), 4.5, 2.0)
    moving = (8, np.array([[30.0 + 10.0 * k, 0.0, 0.0] for k in range(7)]), 4.5, 2.0)
    res = check_trajectory(straight, ego, (4.5, 2.0), [stopped], grid)
    assert res.label == "collision" and res.agent_id == 7 and res.step == 6
    assert check_trajectory(straight, ego, (4.5, 2.0), [moving], grid).label == "safe"
    swerve = straight + [0.0, 5.0]
    res = check_trajectory(swerve, ego, (4.5, 2.0), [moving], grid)
    assert res.label == "offroad" and res.step == 1
    # Unknown future (NaN) never collides.
    ghost = (9, np.vstack([[30.0, 0.0, 0.0]] + [[np.nan] * 3] * 6), 4.5, 2.0)
    assert check_trajectory(straight[:2], ego, (4.5, 2.0), [ghost], grid).label == "safe"


def test_world_layer_imports_nothing_above_it():
    # below the world: errors, and the model layer's numpy-only pose math (one SE(2) implementation)
    allowed = ("doe_ros.world", "doe_ros.errors", "doe_ros.model.pose")
    banned_roots = {"torch", "rclpy"}
    for path in [*WORLD.glob("*.py"), WORLD.parent / "model" / "pose.py"]:
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            for name in names:
                assert name.split(".")[0] not in banned_roots, f"{path.name} imports {name}"
                if name.startswith("doe_ros"):
                    assert name.startswith(allowed), f"{path.name} imports {name}"
