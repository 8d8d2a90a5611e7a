"""doe_ros/data/schema.py: conversion from the world and the ego-motion helper."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from doe_ros.data.schema import EpisodeMeta, ego_motion_between, episode_id_for, from_world


def test_ego_motion_between_is_in_the_first_pose_frame():
    np.testing.assert_allclose(ego_motion_between([0, 0, 0], [2, 1, 0.3]), [2, 1, 0.3])
    # Facing +y (yaw 90 deg), moving +y in odom is moving forward; moving -x is moving left.
    np.testing.assert_allclose(ego_motion_between([1, 1, math.pi / 2], [0, 3, math.pi / 2 + 0.1]), [2, 1, 0.1],
                               atol=1e-12)
    # Yaw wraps across +-pi.
    assert ego_motion_between([0, 0, 3.1], [0, 0, -3.1])[2] == pytest.approx(2 * math.pi - 6.2)


def test_from_world_keeps_everything(make_episode):
    world = make_episode(seed=5, frames=4, crashed=True)
    data = from_world(world, split="train")
    assert data.meta.episode_id == episode_id_for("highway", 5) == "highway_000005"
    assert data.meta.expert_crashed and data.meta.split == "train" and data.meta.source == "world"
    assert EpisodeMeta.from_dict(data.meta.to_dict()) == data.meta
    assert len(data) == 4
    s, f = data.samples[2], world.frames[2]
    np.testing.assert_array_equal(s.image, f.image)
    np.testing.assert_array_equal(s.future_plan, f.future_plan)
    assert s.facts["lane_index"] == 1 and s.facts["crashed"] is False and s.facts["on_road"] is True
    assert s.qa[1].label == "collision" and s.agents[0].color == (200, 30, 40)
    assert s.camera.width == 64 and s.camera.mount_z == 1.5
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.description = "x"
