"""Templates, fact parsing and action labels (doe_ros/world/narrator.py)."""

import itertools

import numpy as np
import pytest

from doe_ros.world.narrator import (ACTION_GROUPS, ACTIONS, DESCRIPTION_GROUPS, ZONE_PHRASES, action_label,
                                    action_sentence, describe, fmt1, fmt_point, parse_facts, render_template)
from doe_ros.world.sim import SimState


def _facts(**kw) -> dict:
    base = {"road": "merge", "zone": "merge_zone", "lane_index": 2, "lane_count": 3, "ego_speed": 24.5,
            "lead_present": True, "lead_far": False, "lead_distance": 32.0, "lead_rel_speed": -1.5,
            "left_lane": "free", "right_lane": "occupied", "merging_vehicle": True}
    base.update(kw)
    return base


def test_every_template_parses_back():
    for group, states in DESCRIPTION_GROUPS + ACTION_GROUPS:
        for fixed, templates in states:
            facts = _facts(**fixed, target_speed=24)
            for template in templates:
                text = render_template(template, facts)
                parsed = parse_facts(text)
                assert parsed, f"{group}: {text!r} did not parse"
                for key in set(parsed) - {"merging_vehicle"} if group != "merging" else parsed:
                    assert parsed[key] == facts[key], (group, text, key)


def test_every_scene_phrase_parses_back():
    for (road, zone) in ZONE_PHRASES:
        facts = _facts(road=road, zone=zone)
        assert {k: parse_facts(render_template(DESCRIPTION_GROUPS[0][1][0][1][0], facts))[k]
                for k in ("road", "zone")} == {"road": road, "zone": zone}


@pytest.mark.parametrize("lead", [
    {"lead_present": True, "lead_far": False, "lead_distance": 0.0, "lead_rel_speed": -19.9},
    {"lead_present": True, "lead_far": True, "lead_distance": None, "lead_rel_speed": None},
    {"lead_present": False, "lead_far": False, "lead_distance": None, "lead_rel_speed": None},
])
def test_descriptions_parse_to_their_facts(lead):
    for seed, (left, right) in enumerate(itertools.product(["none", "free", "occupied"], repeat=2)):
        for road, zone in ZONE_PHRASES:
            facts = _facts(road=road, zone=zone, left_lane=left, right_lane=right,
                           merging_vehicle=road == "merge" and seed % 2 == 0, **lead)
            text = describe(facts, np.random.default_rng(seed))
            assert parse_facts(text) == facts, text


def test_phrasing_varies_with_the_rng():
    texts = {describe(_facts(), np.random.default_rng(seed)) for seed in range(20)}
    assert len(texts) > 5


def test_numbers_are_written_plainly():
    assert fmt1(-0.04) == "0.0" and fmt1(24.46) == "24.5"
    assert fmt_point(12.344, -1.5) == "(12.34, -1.50)"


def _state(**kw) -> SimState:
    base = dict(time_s=0.0, ego_pose=np.zeros(3), ego_speed=20.0, ego_size=(4.5, 2.0), crashed=False, on_road=True,
                road_ended=False, agents=[], scenario="highway", zone="open", lane_key=("0", "1", 1), lane_index=2,
                lane_count=3, lane_width=4.0, left_lane="free", right_lane="free", left_room=6.0, right_room=6.0,
                lead_id=None, lead_distance=None, lead_rel_speed=None, merging_vehicle=False, lane_change=None)
    base.update(kw)
    return SimState(**base)


def test_action_labels():
    plan = np.zeros((6, 3))
    valid = np.ones(6, bool)
    assert action_label(_state(), 20.1, plan, valid) == "keep_lane"
    assert action_label(_state(), 0.2, plan, valid) == "stop"
    assert action_label(_state(lane_change="left"), 20.0, plan, valid) == "change_left"
    assert action_label(_state(), 18.0, plan, valid) == "slow_down"
    assert action_label(_state(lead_distance=20.0, lead_rel_speed=-3.0), 18.0, plan, valid) == "slow_down_for_lead"
    assert action_label(_state(), 22.0, plan, valid) == "speed_up"
    turning = plan.copy()
    turning[-1, 2] = -1.0
    assert action_label(_state(scenario="intersection"), 8.0, turning, valid) == "turn_right"
    for action in ACTIONS:
        assert parse_facts(action_sentence(action, 24, np.random.default_rng(0)))["action"] == action


def test_numbers_parse_whatever_their_decimals():
    # the model's number tokens decode with two decimals (0.02 steps) and may drop them: "16.70", "25"
    facts = parse_facts("Its speed is 25 m/s. The lead vehicle is 16.70 m ahead; its relative speed is -5.70 m/s.")
    assert facts["ego_speed"] == 25.0 and facts["lead_distance"] == 16.7 and facts["lead_rel_speed"] == -5.7
