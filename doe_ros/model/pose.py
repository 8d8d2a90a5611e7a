"""Planar SE(2) pose math shared by every layer (numpy only: world/ and data/ import it without torch).

Poses are (x, y, yaw) in a right-handed frame (x forward, y left, yaw counter-clockwise; metres, radians).
A plan is cumulative poses in the ego frame of its frame; the per-step form holds each waypoint's motion
in the previous waypoint's frame (the first one: in the ego frame), like `Frame.ego_motion`.
"""

from __future__ import annotations

import math

import numpy as np


def wrap_angle(a):
    """Angle(s) wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def relative_pose(ref: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Pose(s) (..., 3) expressed in the frame of `ref` (3,): the motion from `ref` to `pose`."""
    pose = np.asarray(pose, dtype=np.float64)
    c, s = np.cos(ref[2]), np.sin(ref[2])
    dx, dy = pose[..., 0] - ref[0], pose[..., 1] - ref[1]
    out = np.empty_like(pose)
    out[..., 0] = c * dx + s * dy
    out[..., 1] = -s * dx + c * dy
    out[..., 2] = wrap_angle(pose[..., 2] - ref[2])
    return out


def compose_pose(ref: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Pose(s) `local` (..., 3) given in the frame of `ref` (3,), mapped into `ref`'s parent frame."""
    local = np.asarray(local, dtype=np.float64)
    c, s = np.cos(ref[2]), np.sin(ref[2])
    out = np.empty_like(local)
    out[..., 0] = ref[0] + c * local[..., 0] - s * local[..., 1]
    out[..., 1] = ref[1] + s * local[..., 0] + c * local[..., 1]
    out[..., 2] = wrap_angle(ref[2] + local[..., 2])
    return out


def poses_to_steps(poses: np.ndarray) -> np.ndarray:
    """(p, 3) cumulative ego-frame poses -> (p, 3) motions, each in the previous waypoint's frame."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    out = np.empty_like(poses)
    prev = np.zeros(3)
    for i, pose in enumerate(poses):
        out[i] = relative_pose(prev, pose)
        prev = pose
    return out


def steps_to_poses(steps: np.ndarray) -> np.ndarray:
    """(p, 3) per-step motions -> (p, 3) cumulative poses in the frame of the start."""
    steps = np.asarray(steps, dtype=np.float64).reshape(-1, 3)
    out = np.empty_like(steps)
    pose = np.zeros(3)
    for i, step in enumerate(steps):
        pose = compose_pose(pose, step)
        out[i] = pose
    return out


def quaternion_yaw(w: float, x: float, y: float, z: float) -> float:
    """The heading (rotation about +z) of a unit quaternion; roll and pitch are ignored (planar)."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
