"""Description fact accuracy: exact facts, toleranced distance/speed, missing facts, overall pooling."""

from __future__ import annotations

import math

import pytest

from doe_ros.eval.metrics.facts import LEAD_STATE, NOT_STATED, FactSpec, fact_accuracy, fact_confusion, with_lead_state
from doe_ros.world.narrator import parse_facts


def test_fact_accuracy_by_hand():
    truth = [
        {"lane_index": 1, "lead_present": True, "lead_distance": 20.0, "lead_rel_speed": -2.0, "action": "keep"},
        {"lane_index": 0, "lead_present": False, "lead_distance": None, "lead_rel_speed": None, "action": "left"},
    ]
    predicted = [
        # lane right, lead right, distance off by 1.9 (within 2 m), speed off by 1.5 (outside 1 m/s), action right
        {"lane_index": 1, "lead_present": True, "lead_distance": 21.9, "lead_rel_speed": -0.5, "action": "keep"},
        # lane wrong, lead right, action missing (counts as wrong); distance/speed not in the GT -> not scored
        {"lane_index": 2, "lead_present": False, "lead_distance": 35.0},
    ]
    r = fact_accuracy(predicted, truth)
    f = r["per_fact"]
    assert f["lane_index"]["accuracy"] == 0.5 and f["lead_present"]["accuracy"] == 1.0
    assert (f["lead_distance"]["right"], f["lead_distance"]["compared"]) == (1, 1)
    assert (f["lead_rel_speed"]["right"], f["lead_rel_speed"]["compared"]) == (0, 1)
    assert f["action"]["accuracy"] == 0.5
    # Pooled: right 1 + 2 + 1 + 0 + 1 = 5 of compared 2 + 2 + 1 + 1 + 2 = 8.
    assert r["overall"] == pytest.approx(5 / 8) and r["num_samples"] == 2


def test_custom_specs_and_edge_cases():
    r = fact_accuracy([{"gap": "12"}], [{"gap": 10.0}], specs=[FactSpec("gap", tolerance=2.0), FactSpec("x")])
    assert r["per_fact"]["gap"]["accuracy"] == 1.0       # numeric strings are parsed, |12 - 10| <= 2
    assert math.isnan(r["per_fact"]["x"]["accuracy"])    # never in the GT
    assert fact_accuracy([{"gap": "far"}], [{"gap": 10.0}], specs=[FactSpec("gap", 2.0)])["overall"] == 0.0
    with pytest.raises(ValueError):
        fact_accuracy([{}], [])


def test_fact_confusion_by_hand():
    truth = [{"action": "keep"}, {"action": "keep"}, {"action": "stop"}, {"action": None}, {"action": "left"}]
    predicted = [{"action": "keep"}, {"action": "stop"}, {"action": "stop"}, {"action": "keep"}, {}]
    conf = fact_confusion(predicted, truth, "action")
    # the sample without a GT action is not counted; the one stating none goes to the last column
    assert conf["counts"] == {"keep": {"keep": 1, "stop": 1}, "left": {NOT_STATED: 1}, "stop": {"stop": 1}}
    assert conf["labels"] == ["keep", "left", "stop", NOT_STATED]
    assert list(conf["counts"]) == ["keep", "left", "stop"]
    assert fact_confusion([{"n": 3}], [{"n": 4}], "n") == {"labels": ["3", "4"], "counts": {"4": {"3": 1}}}
    with pytest.raises(ValueError):
        fact_confusion([{}], [], "action")


def test_lead_state_follows_the_lead_sentence_the_narrator_parses():
    near = parse_facts("The lead vehicle is 23.40 m ahead; its relative speed is -1.2 m/s.")
    far = parse_facts("The lead vehicle is more than 50 m ahead.")
    assert with_lead_state(near)[LEAD_STATE] == "near" and with_lead_state(far)[LEAD_STATE] == "far"
    assert with_lead_state({"lead_present": False, "lead_far": False})[LEAD_STATE] == "none"
    assert LEAD_STATE not in with_lead_state({"lane_count": 2})  # no lead sentence: nothing stated
    # a near lead described as far: the distance is missed for want of a number, not a wrong one
    conf = fact_confusion([with_lead_state(far)], [with_lead_state(near)], LEAD_STATE)
    assert conf["counts"] == {"near": {"far": 1}}
