"""`doe-ros drive` (doe_ros/eval/drive.py): short real closed loops per policy, the metric pieces by hand."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from doe_ros.cli import main as cli_main
from doe_ros.eval.drive import (AGGREGATES, ComfortLimits, DriveConfig, comfort_values, is_comfortable, pdms,
                                progress_along, time_to_collision)
from doe_ros.eval.video import read_video_frames

EXPERT_FINE_SEEDS = (1, 2)  # highway seeds on which the IDM expert drives 3 s without a collision


def test_drive_every_policy_writes_json_with_the_metric_keys(tmp_path, capsys):
    out = tmp_path / "drive"
    code = cli_main(["drive", "--scenario", "highway", "--episodes", "2", "--seed", str(EXPERT_FINE_SEEDS[0]),
                     "--steps", "3", "--model", "random-tiny", "--imagined-steps", "2", "--imagined-warmup", "1",
                     "--videos", "1", "--video-format", "gif", "--out", str(out), "--no-progress"])
    assert code == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    results = json.loads((out / "drive_metrics.json").read_text())
    assert set(results["policies"]) == {"model", "expert", "constant-velocity"}
    for policy, block in results["policies"].items():
        assert set(block["metrics"]) == set(AGGREGATES), policy
        assert len(block["episodes"]) == 2
        assert printed["policies"][policy]["pdms"] == block["metrics"]["pdms"]
        for ep in block["episodes"]:
            assert 0.0 <= ep["pdms"] <= 1.0 and 0.0 <= ep["progress"] <= 1.0
    expert = results["policies"]["expert"]["metrics"]
    assert expert["collision_rate"] == 0.0 and expert["offroad_rate"] == 0.0
    assert expert["progress"] == 1.0 and expert["route_completion"] == 1.0
    steps = results["imagined_loop"]["per_step"]
    assert [s["step"] for s in steps] == [1, 2]
    assert all(s["pose_error_m"] is not None and s["ssim"] is not None for s in steps)
    assert (out / "report.md").is_file() and (out / "policies.png").is_file()
    assert len(results["videos"]) == 2  # one closed-loop and one imagined-loop video of the first episode
    assert read_video_frames(out / f"video_model_seed{EXPERT_FINE_SEEDS[0]}.gif") >= 1


def test_constant_velocity_drives_straight_on_an_empty_road_segment():
    from doe_ros.eval.drive import Driver

    driver = Driver(DriveConfig(scenario="highway", steps=4))
    try:
        ep = driver.episode("constant-velocity", EXPERT_FINE_SEEDS[1])
    finally:
        driver.close()
    poses = np.array(ep.poses)
    steps = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    # The first step sets the speed; every later step repeats it exactly (the tracker follows a straight plan).
    np.testing.assert_allclose(steps, steps[0], rtol=1e-6)
    np.testing.assert_allclose(poses[:, 2], poses[0, 2], atol=1e-9)


def _state(ego_speed: float, agents: list[tuple[float, float, float, float]]):
    """A minimal SimState view: ego at the origin heading +x; agents (x, y, yaw, speed), 4.5 x 1.9 m."""
    cars = [SimpleNamespace(pose=np.array([x, y, yaw]), speed=v, length=4.5, width=1.9) for x, y, yaw, v in agents]
    return SimpleNamespace(ego_pose=np.zeros(3), ego_speed=ego_speed, ego_size=(4.5, 1.9), agents=cars)


def test_time_to_collision_by_hand():
    cfg = DriveConfig()
    # Lead 20 m ahead (centres), 10 m/s slower: bumpers 15.5 m apart close at 10 m/s -> 1.55 s (0.1 s grid: 1.6).
    assert time_to_collision(_state(20.0, [(20.0, 0.0, 0.0, 10.0)]), cfg) == pytest.approx(1.6)
    assert time_to_collision(_state(20.0, [(20.0, 0.0, 0.0, 25.0)]), cfg) == math.inf      # pulling away
    assert time_to_collision(_state(20.0, [(20.0, 4.0, 0.0, 10.0)]), cfg) == math.inf      # next lane
    assert time_to_collision(_state(20.0, [(-20.0, 0.0, 0.0, 40.0)]), cfg) == math.inf     # behind: not counted


def test_comfort_and_progress_and_pdms_by_hand():
    dt = 0.5
    steady = np.array([[10.0 * k, 0.0, 0.0] for k in range(6)])
    values = comfort_values(steady, dt)
    assert values["max_abs_lon_jerk"] == 0.0 and values["max_abs_yaw_rate"] == 0.0
    assert is_comfortable(values, ComfortLimits())
    short = comfort_values(steady[:2], dt)  # one step: no acceleration or jerk to measure
    assert math.isnan(short["max_abs_lon_jerk"]) and math.isnan(short["max_lon_accel"])
    assert short["max_abs_yaw_rate"] == 0.0 and is_comfortable(short, ComfortLimits())
    # Speeds 20, 20, 30 m/s: +20 m/s^2 of acceleration is far outside the bounds.
    jumpy = np.array([[0.0, 0, 0], [10.0, 0, 0], [20.0, 0, 0], [35.0, 0, 0]])
    assert not is_comfortable(comfort_values(jumpy, dt), ComfortLimits())
    route = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    assert progress_along(route, np.array([10.0, 4.0])) == pytest.approx(14.0)
    assert progress_along(route, np.array([5.0, -3.0])) == pytest.approx(5.0)
    assert pdms(1, 1, 1, 1, 1) == pytest.approx(1.0)
    assert pdms(1, 1, 0.5, 1, 0) == pytest.approx((2.5 + 5) / 12)
    assert pdms(0, 1, 1, 1, 1) == 0.0
