"""highway-env stepping, the expert and commanded egos, ego conventions (doe_ros/world/sim.py)."""

import numpy as np
import pytest
from highway_env.vehicle.behavior import IDMVehicle

from doe_ros.world.config import SCENARIOS
from doe_ros.world.geometry import relative_pose
from doe_ros.world.sim import CommandedVehicle, TrafficVehicle, WorldSim, idm_class_state


def _poses(scenario: str, seed: int, steps: int) -> np.ndarray:
    sim = WorldSim(scenario)
    states = [sim.reset(seed)] + [sim.step_expert() for _ in range(steps)]
    return np.array([[*s.ego_pose, *(a.pose[0] for a in s.agents)] for s in states], dtype=object)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_same_seed_same_traffic_other_seed_differs(scenario):
    a, b, c = _poses(scenario, 11, 4), _poses(scenario, 11, 4), _poses(scenario, 12, 4)
    assert all(np.array_equal(np.array(x, float), np.array(y, float)) for x, y in zip(a, b))
    assert not all(len(x) == len(y) and np.array_equal(np.array(x, float), np.array(y, float)) for x, y in zip(a, c))


def test_per_vehicle_sizes_refresh_the_collision_diagonal():
    sim = WorldSim("highway")
    sim.reset(3)
    vehicles = sim.env.road.vehicles
    lengths = {round(v.LENGTH, 3) for v in vehicles}
    assert len(lengths) > len(vehicles) // 2
    for v in vehicles:
        assert v.diagonal == pytest.approx(np.hypot(v.LENGTH, v.WIDTH))


def test_commanded_ego_moves_exactly_as_commanded():
    sim = WorldSim("roundabout")
    first = sim.reset(4, ego="commanded")
    assert isinstance(sim.ego, CommandedVehicle)
    prev = first.ego_pose
    for motion in ([4.0, 0.0, 0.0], [3.5, 0.4, 0.1], [3.0, -0.3, -0.2]):
        st = sim.step_motion(np.array(motion))
        np.testing.assert_allclose(relative_pose(prev, st.ego_pose), motion, atol=1e-9)
        assert st.ego_speed == pytest.approx(np.hypot(*motion[:2]) / 0.5, rel=0.2)
        prev = st.ego_pose
    frame = sim.observe()
    np.testing.assert_allclose(frame.ego_motion, [3.0, -0.3, -0.2], atol=1e-9)
    assert frame.image.shape == (144, 256, 3) and frame.description
    with pytest.raises(ValueError):
        sim.step_expert()


def test_commanded_ego_into_the_lead_crashes():
    sim = WorldSim("merge")
    st = sim.reset(5, ego="commanded")
    for _ in range(20):
        if st.lead_distance is not None and st.lead_distance < 40:
            break
        st = sim.step_motion([10.0, 0.0, 0.0])
    assert st.lead_distance is not None
    lead = next(a for a in st.agents if a.agent_id == st.lead_id)
    local = relative_pose(st.ego_pose, lead.pose)
    st = sim.step_motion([local[0] + 0.5 * lead.speed, local[1], 0.0])
    assert st.crashed


def test_left_is_positive_y():
    # highway lane ids grow to the right (y-right world); in odom, lane 1 of N (leftmost) has the largest y.
    sim = WorldSim("highway", {"env_choices": {"lanes_count": [4]}})
    by_lane = {}
    for seed in range(6):
        st = sim.reset(seed)
        by_lane[st.lane_index] = st.ego_pose[1]
    ordered = [by_lane[k] for k in sorted(by_lane)]
    assert len(ordered) >= 2 and all(a > b for a, b in zip(ordered, ordered[1:]))
    st = sim.reset(0)
    assert st.left_lane == "none" if st.lane_index == 1 else st.left_lane in ("free", "occupied")


def _class_state():
    return [{k: v for k, v in vars(cls).items() if k.isupper()} for cls in (IDMVehicle, TrafficVehicle)]


def test_intersection_does_not_leak_idm_class_attributes():
    before = _class_state()
    sim = WorldSim("intersection")
    sim.reset(2)
    for _ in range(3):
        sim.step_expert()
    assert _class_state() == before
    # ... while its own steps run with the values intersection-v2 wanted.
    assert sim._idm_overrides[TrafficVehicle]["DISTANCE_WANTED"] == 7


def test_idm_class_state_restores_on_error():
    before = IDMVehicle.COMFORT_ACC_MAX
    with pytest.raises(RuntimeError), idm_class_state({IDMVehicle: {"COMFORT_ACC_MAX": 99.0}}):
        assert IDMVehicle.COMFORT_ACC_MAX == 99.0
        raise RuntimeError("boom")
    assert IDMVehicle.COMFORT_ACC_MAX == before
