"""Kinematic plan tracking: the ego follows a planned trajectory with steering and acceleration limits.

A plan is (p, 3) cumulative ego-frame poses at +0.5 s ... (DESIGN.md). Each 0.5 s step the tracker
picks one longitudinal acceleration that would reach the first waypoint's arc length in time (clipped to
the limits, never reversing), and steers by pure pursuit towards the first waypoint (the second once the
first is closer than `lookahead_min`), with a steering angle and rate limit. It integrates at `dt` and
returns the executed motion (dx, dy, dyaw) of the step in the start ego frame: exactly what
`WorldSim.step_motion` takes. So a model's plan is never teleported: impossible plans are followed as far
as a car could.

The car is the world's own: highway-env moves every vehicle, the expert whose drives the model learned
from included, as a kinematic bicycle referenced at its centre (`Vehicle.step`, highway-env 1.12): the
centre moves along heading + slip angle beta, beta = atan(lr / L * tan(steer)), and the heading turns at
speed * sin(beta) / lr, with the axles at lr = L / 2 from the centre (L = `Vehicle.LENGTH`, 5 m) and
steering up to pi / 3 (`ControlledVehicle.MAX_STEERING_ANGLE`). In a turn such a car's centre slips
sideways of its heading, and the expert's plans carry that slip: a rear-axle bicycle (no slip) followed the
expert's own val-v1 plans with a heading error of 0.068 rad per 0.5 s step in the roundabout (0.033 at
intersections) against 0.021 (0.009) with this model. The steering rate limit, which highway-env
does not have, is the one of the values 1-4 rad/s whose tracking of the expert's val-v1 plans was closest
(`max_steer_rate`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from doe_ros.model.pose import steps_to_poses

LR_OVER_LENGTH = 0.5  # highway-env's bicycle: centre to rear axle over the wheelbase (LENGTH / 2 over LENGTH)
MAX_SIN_SLIP = 0.999  # pure pursuit asks for at most this sin(slip angle) (a circle of radius lr / 0.999)


@dataclass(frozen=True)
class TrackerConfig:
    """Vehicle limits and integration settings of the tracker."""

    length: float = 5.0             # m, highway-env's Vehicle.LENGTH: the axles sit length / 2 from the centre
    max_steer: float = math.pi / 3  # rad at the front wheels (highway-env's ControlledVehicle.MAX_STEERING_ANGLE)
    max_steer_rate: float = 2.0     # rad/s; following the expert's val-v1 plans (mean position / heading error
    # per 0.5 s step, roundabout): 1.0 -> 0.113 m / 0.023 rad, 1.5 -> 0.105 / 0.021, 2.0 -> 0.099 / 0.021,
    # 3.0 -> 0.100 / 0.022, 4.0 -> 0.100 / 0.022; on the highway the error grows with the rate (0.013 -> 0.025 m)
    max_accel: float = 3.0          # m/s^2
    max_decel: float = 6.0          # m/s^2 (braking)
    max_speed: float = 40.0         # m/s
    lookahead_min: float = 2.0      # m; closer targets are passed over for the next waypoint
    step_s: float = 0.5             # s between plan waypoints (2 Hz)
    dt: float = 0.05                # s integration step


@dataclass(frozen=True)
class TrackStep:
    """What one tracked 0.5 s step did."""

    motion: np.ndarray      # (3,) dx, dy, dyaw in the ego frame at the step start
    speed: float            # m/s at the end of the step
    accel: float            # m/s^2 commanded over the step (after limits)
    steer: float            # rad at the end of the step
    max_abs_steer: float    # rad, largest steering angle during the step
    max_steer_rate: float   # rad/s, largest steering rate during the step
    path: np.ndarray        # (n + 1, 3) integrated poses in the start ego frame, start included


def arc_length(x: float, y: float) -> float:
    """Length of the circular arc from the origin (heading +x) to (x, y): chord * theta / sin(theta)."""
    chord = math.hypot(x, y)
    if chord < 1e-9:
        return 0.0
    theta = math.atan2(y, x)  # half the turning angle of the arc
    if abs(theta) < 1e-6:
        return chord
    if abs(theta) >= math.pi / 2:  # behind or beside: the arc would be a U-turn; use the chord
        return chord
    return chord * theta / math.sin(theta)


class PlanTracker:
    """Stateful tracker: keeps the speed and steering angle between steps."""

    def __init__(self, config: TrackerConfig = TrackerConfig(), speed: float = 0.0):
        """Start at `speed` m/s with straight wheels."""
        self.config = config
        self.speed = float(speed)
        self.steer = 0.0

    def reset(self, speed: float) -> None:
        """New episode: speed `speed`, wheels straight."""
        self.speed, self.steer = float(speed), 0.0

    def step(self, plan: np.ndarray) -> TrackStep:
        """Follow `plan` (p >= 1, 2|3) for one step; returns the executed motion and the controls."""
        cfg = self.config
        plan = np.asarray(plan, dtype=np.float64)
        if plan.ndim != 2 or plan.shape[0] < 1 or plan.shape[1] < 2 or not np.all(np.isfinite(plan[:, :2])):
            raise ValueError(f"plan must be a finite (p >= 1, 2|3) array, got shape {plan.shape}")
        target = plan[0, :2]
        v0 = self.speed
        # Constant acceleration that covers the arc to waypoint 1 in one step: s = v0 T + a T^2 / 2.
        s = arc_length(*target) if target[0] > 0 else 0.0
        accel = 2.0 * (s - v0 * cfg.step_s) / cfg.step_s ** 2
        accel = float(np.clip(accel, -cfg.max_decel, cfg.max_accel))
        n = int(round(cfg.step_s / cfg.dt))
        x = y = yaw = 0.0
        v, delta = v0, self.steer
        path = [(0.0, 0.0, 0.0)]
        max_abs_steer, max_rate = abs(delta), 0.0
        lr = LR_OVER_LENGTH * cfg.length  # centre to either axle
        for _ in range(n):
            course = yaw + slip_angle(delta)  # the direction the centre moves in
            aim = self._aim(plan, x, y, course)
            if aim is not None:
                # the centre's path through the target, tangent to its course: curvature = sin(beta) / lr
                lx, ly = aim
                sin_beta = float(np.clip(2.0 * ly / (lx * lx + ly * ly) * lr, -MAX_SIN_SLIP, MAX_SIN_SLIP))
                wanted = steer_for_slip(math.asin(sin_beta))
            else:
                wanted = 0.0
            wanted = float(np.clip(wanted, -cfg.max_steer, cfg.max_steer))
            change = float(np.clip(wanted - delta, -cfg.max_steer_rate * cfg.dt, cfg.max_steer_rate * cfg.dt))
            delta += change
            max_rate = max(max_rate, abs(change) / cfg.dt)
            max_abs_steer = max(max_abs_steer, abs(delta))
            v_next = float(np.clip(v + accel * cfg.dt, 0.0, cfg.max_speed))
            v_mid = 0.5 * (v + v_next)  # trapezoid: exact distance under constant acceleration
            beta = slip_angle(delta)
            yaw_rate = v_mid * math.sin(beta) / lr
            course_mid = yaw + 0.5 * yaw_rate * cfg.dt + beta
            x += v_mid * math.cos(course_mid) * cfg.dt
            y += v_mid * math.sin(course_mid) * cfg.dt
            yaw += yaw_rate * cfg.dt
            v = v_next
            path.append((x, y, yaw))
        self.speed, self.steer = v, delta
        return TrackStep(motion=np.array([x, y, yaw]), speed=v, accel=(v - v0) / cfg.step_s, steer=delta,
                         max_abs_steer=max_abs_steer, max_steer_rate=max_rate, path=np.array(path))

    def _aim(self, plan: np.ndarray, x: float, y: float, course: float) -> tuple[float, float] | None:
        """The pursuit target in the frame of the centre's motion (x along `course`): the first waypoint ahead
        beyond lookahead_min."""
        c, s = math.cos(course), math.sin(course)
        for px, py in plan[:, :2]:
            dx, dy = px - x, py - y
            lx, ly = c * dx + s * dy, -s * dx + c * dy
            if lx > 0 and math.hypot(lx, ly) >= self.config.lookahead_min:
                return lx, ly
        return None


def slip_angle(steer: float) -> float:
    """The angle between a centre-referenced bicycle's heading and its centre's motion (axles at +-L / 2:
    tan(beta) = lr / L * tan(steer) with lr / L = 1 / 2)."""
    return math.atan(LR_OVER_LENGTH * math.tan(steer))


def steer_for_slip(beta: float) -> float:
    """The steering angle that gives slip angle `beta` (the inverse of `slip_angle`)."""
    return math.atan(math.tan(beta) / LR_OVER_LENGTH)


def constant_velocity_plan(motion: np.ndarray, steps: int) -> np.ndarray:
    """(steps, 3) cumulative poses repeating `motion` (dx, dy, dyaw) per step: the constant-velocity baseline."""
    return steps_to_poses(np.tile(np.asarray(motion, dtype=np.float64).reshape(1, 3), (steps, 1)))
