"""Plan tracking (doe_ros/eval/tracking.py): references are followed, vehicle limits always hold."""

from __future__ import annotations

import math

import numpy as np
import pytest

from doe_ros.eval.tracking import PlanTracker, TrackerConfig, arc_length, constant_velocity_plan, slip_angle
from doe_ros.world.geometry import compose_pose, relative_pose


def _follow(reference, speed: float, steps: int, config: TrackerConfig = TrackerConfig()) -> list[float]:
    """Track `reference(t) -> odom pose` re-planned every step (as in the closed loop); position errors."""
    tracker = PlanTracker(config, speed=speed)
    pose = reference(0.0)
    errors = []
    for k in range(steps):
        plan = np.array([relative_pose(pose, reference(0.5 * (k + j))) for j in range(1, 7)])
        pose = compose_pose(pose, tracker.step(plan).motion)
        errors.append(float(np.linalg.norm(pose[:2] - reference(0.5 * (k + 1))[:2])))
    return errors


def test_straight_plan_is_followed_exactly():
    tracker = PlanTracker(speed=10.0)
    step = tracker.step(constant_velocity_plan(np.array([5.0, 0.0, 0.0]), 6))
    np.testing.assert_allclose(step.motion, [5.0, 0.0, 0.0], atol=1e-9)
    assert step.speed == pytest.approx(10.0)
    assert step.accel == pytest.approx(0.0, abs=1e-9)


def test_accelerating_straight_plan_reaches_the_waypoint():
    # From 10 m/s, 5.5 m in 0.5 s needs a = 2 (5.5 - 5) / 0.25 = 4 m/s^2 > 3: clipped, so 5.375 m.
    step = PlanTracker(speed=10.0).step(np.array([[5.5, 0.0, 0.0]]))
    assert step.accel == pytest.approx(3.0)
    assert step.motion[0] == pytest.approx(10.0 * 0.5 + 0.5 * 3.0 * 0.25)
    # 5.2 m needs 1.6 m/s^2: within limits, reached exactly.
    step = PlanTracker(speed=10.0).step(np.array([[5.2, 0.0, 0.0]]))
    assert step.motion[0] == pytest.approx(5.2)


@pytest.mark.parametrize("radius,speed", [(50.0, 10.0), (-30.0, 8.0), (15.0, 5.0)])
def test_turning_reference_is_followed_within_tolerance(radius, speed):
    def circle(t: float) -> np.ndarray:
        th = speed * t / radius
        return np.array([radius * math.sin(th), radius * (1.0 - math.cos(th)), th])

    errors = _follow(circle, speed, steps=12)
    assert max(errors) < 0.3, errors


def test_limits_hold_for_an_impossible_plan():
    cfg = TrackerConfig()
    tracker = PlanTracker(cfg, speed=10.0)
    # An untrained model's kind of plan: 25 m sideways-right in 0.5 s, then wild waypoints.
    plan = np.array([[20.0, -15.0, -1.1], [-5.0, 30.0, 2.0], [40.0, 40.0, 0.0]])
    for _ in range(8):
        step = tracker.step(plan)
        assert -cfg.max_decel - 1e-9 <= step.accel <= cfg.max_accel + 1e-9
        assert step.max_abs_steer <= cfg.max_steer + 1e-9
        assert step.max_steer_rate <= cfg.max_steer_rate + 1e-9
        assert 0.0 <= step.speed <= cfg.max_speed
        # A kinematic bicycle cannot turn faster than its steering allows.
        max_yaw_rate = max(10.0, step.speed) * math.sin(slip_angle(cfg.max_steer)) / (0.5 * cfg.length)
        assert abs(step.motion[2]) <= max_yaw_rate * cfg.step_s + 1e-9


def test_waypoint_behind_brakes_to_a_stop_without_reversing():
    tracker = PlanTracker(speed=2.0)
    for _ in range(3):
        step = tracker.step(np.array([[-3.0, 0.0, 0.0]]))
        assert step.motion[0] >= 0.0
    assert tracker.speed == 0.0


def test_arc_length_and_constant_velocity_plan():
    assert arc_length(10.0, 0.0) == pytest.approx(10.0)
    r = 20.0
    th = 0.5  # quarter-ish arc: chord endpoint of a circle of radius r turned by th
    assert arc_length(r * math.sin(th), r * (1 - math.cos(th))) == pytest.approx(r * th)
    plan = constant_velocity_plan(np.array([4.0, 0.0, 0.1]), 3)
    assert plan.shape == (3, 3)
    np.testing.assert_allclose(plan[:, 2], [0.1, 0.2, 0.3])
    np.testing.assert_allclose(plan[1, :2], [4.0 + 4.0 * math.cos(0.1), 4.0 * math.sin(0.1)])


def test_the_expert_s_own_roundabout_drive_is_followed_with_its_slip():
    """The world moves its cars (the expert included) as centre-referenced bicycles that slip sideways in a
    turn; tracking the expert's own plans must reproduce its heading, not only its path (a rear-axle model
    turned 0.07 rad a step away from the expert's heading here)."""
    from doe_ros.world.episode import _run_expert
    from doe_ros.world.sim import WorldSim

    sim = WorldSim("roundabout", {"frames": 40})
    try:
        states = _run_expert(sim, 7, 40)
    finally:
        sim.close()
    poses = [s.ego_pose for s in states]
    tracker = PlanTracker(speed=states[0].ego_speed)
    position, heading = [], []
    for k in range(len(poses) - 6):
        plan = np.array([relative_pose(poses[k], poses[k + j]) for j in range(1, 7)])
        motion = tracker.step(plan).motion
        position.append(float(np.hypot(*(motion[:2] - plan[0, :2]))))
        heading.append(abs(math.remainder(motion[2] - plan[0, 2], 2 * math.pi)))
    assert len(heading) >= 30 and max(np.abs(np.diff([p[2] for p in poses]))) > 0.1  # it does turn
    assert np.mean(heading) < 0.03 and np.mean(position) < 0.15, (np.mean(heading), np.mean(position))
