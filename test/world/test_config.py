"""Scenario presets and config validation (doe_ros/world/config.py)."""

import pytest

from doe_ros.errors import UserError
from doe_ros.world.config import SCENARIOS, default_config, resolve_config


def test_every_scenario_has_a_valid_preset():
    for scenario in SCENARIOS:
        cfg = resolve_config(scenario)
        assert cfg["scenario"] == scenario
        assert cfg["simulation_frequency"] % 2 == 0
        assert cfg == default_config(scenario)


def test_unknown_scenario_lists_the_choices():
    with pytest.raises(UserError) as err:
        default_config("parking")
    for scenario in SCENARIOS:
        assert scenario in str(err.value)


def test_unknown_key_lists_the_valid_keys():
    with pytest.raises(UserError) as err:
        resolve_config("highway", {"framez": 3})
    assert "framez" in str(err.value) and "frames" in str(err.value)
    with pytest.raises(UserError) as err:
        resolve_config("merge", {"camera": {"fov": 60}})
    assert "camera.fov" in str(err.value) and "fov_deg" in str(err.value)


def test_unknown_highway_env_key_is_rejected():
    with pytest.raises(UserError) as err:
        resolve_config("highway", {"env": {"lane_count": 3}})
    assert "lane_count" in str(err.value) and "lanes_count" in str(err.value)


@pytest.mark.parametrize("overrides", [
    {"frames": "many"},
    {"frames": 2.5},
    {"camera": 3},
    {"traffic": {"speed_scale": [1.2, 0.8]}},
    {"simulation_frequency": 15},       # 15 // 2 substeps would simulate 0.467 s per 0.5 s frame
    {"narrator": {"counterfactual": "yes"}},
    {"scenario": "merge"},
])
def test_malformed_values_are_rejected(overrides):
    with pytest.raises(UserError):
        resolve_config("highway", overrides)


def test_overrides_merge_into_the_preset():
    cfg = resolve_config("roundabout", {"frames": 5, "camera": {"width": 128, "height": 72}})
    assert cfg["frames"] == 5
    assert (cfg["camera"]["width"], cfg["camera"]["height"]) == (128, 72)
    assert cfg["camera"]["fov_deg"] == default_config("roundabout")["camera"]["fov_deg"]
