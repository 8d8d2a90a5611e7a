"""SE(2) pose math (doe_ros/model/pose.py): the one implementation every layer uses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from doe_ros.model.pose import compose_pose, poses_to_steps, quaternion_yaw, relative_pose, steps_to_poses


def test_se2_helpers_round_trip():
    poses = steps_to_poses(np.tile([8.0 * 0.5, 0.0, 0.05], (6, 1)))
    steps = poses_to_steps(poses)
    np.testing.assert_allclose(steps, np.tile([4.0, 0.0, 0.05], (6, 1)), atol=1e-12)
    np.testing.assert_allclose(steps_to_poses(steps), poses, atol=1e-12)
    a, b = np.array([1.0, 2.0, 0.3]), np.array([4.0, -1.0, -2.9])
    np.testing.assert_allclose(compose_pose(a, relative_pose(a, b)), b, atol=1e-12)
    assert -math.pi <= compose_pose(np.array([0, 0, 3.0]), np.array([0, 0, 0.5]))[2] < math.pi


def test_relative_pose_is_the_motion_in_the_first_pose_frame():
    # facing +y (left) and moving 2 m along +y is 2 m forward; turning to face -x is a CCW quarter turn
    np.testing.assert_allclose(relative_pose(np.array([1.0, 1.0, math.pi / 2]), np.array([1.0, 3.0, math.pi])),
                               [2.0, 0.0, math.pi / 2], atol=1e-12)


def test_quaternion_yaw():
    for yaw in (0.0, 0.4, -2.0, 3.0):
        assert quaternion_yaw(math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)) == pytest.approx(yaw, abs=1e-12)

