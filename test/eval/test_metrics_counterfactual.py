"""Counterfactual keyword AP/AR (OmniDrive definition, regex extractor) on a hand-counted toy."""

from __future__ import annotations

import math

import pytest

from doe_ros.eval.metrics.counterfactual import counterfactual_scores, extract_categories


@pytest.mark.parametrize("text, expected", [
    # OmniDrive checklist phrasings (`describe_simulated`).
    ("Relatively safe", {"safety"}),
    ("Collide with: car at (12.3, -1.5)", {"collision"}),
    ("Run the red light", {"red_light"}),
    ("Out of the drivable area", {"drivable_area"}),
    ("Run the red light. Collide with: truck at (5.0, 0.0)", {"red_light", "collision"}),
    # Free text: negations, "unsafe", seeing (not running) a red light, staying inside the area.
    ("The ego vehicle would crash into the parked bus.", {"collision"}),
    ("This trajectory will not collide with any vehicle, it is safe.", {"safety"}),
    ("It is not safe: the car goes off-road.", {"drivable_area"}),
    ("The plan is unsafe.", set()),
    ("There is a red light ahead and the car stays within the drivable area.", set()),
    ("Following it, the ego would be safe but would collide with the van.", {"collision"}),
])
def test_extractor(text, expected):
    assert extract_categories(text) == expected


def test_ap_ar_by_hand():
    preds = {
        1: "The ego would collide with the truck ahead.",     # {collision}
        2: "Relatively safe.",                                 # {safety}
        3: "It would run the red light and collide with a car.",  # {red_light, collision}
        4: "Safe.",                                            # {safety}
        5: "The car would leave the drivable area.",           # {drivable_area}
    }
    gts = {
        1: "Collide with: truck at (8.0, 0.1)",                # {collision}
        2: "Collide with: car at (4.0, 2.0)",                  # {collision}
        3: "Run the red light",                                # {red_light}
        4: "Relatively safe",                                  # {safety}
        5: {"collision"},                                      # a checklist set given directly
    }
    s = counterfactual_scores(preds, gts)
    assert s["method"] == "keyword" and "regex" in s["label"] and s["num_samples"] == 5
    c = s["per_category"]
    # collision: predicted in {1, 3}, GT in {1, 2, 5}, TP {1} -> AP 1/2, AR 1/3.
    assert (c["collision"]["tp"], c["collision"]["num_pred"], c["collision"]["num_gt"]) == (1, 2, 3)
    assert c["collision"]["ap"] == pytest.approx(1 / 2) and c["collision"]["ar"] == pytest.approx(1 / 3)
    # safety: predicted {2, 4}, GT {4} -> AP 1/2, AR 1.
    assert (c["safety"]["ap"], c["safety"]["ar"]) == (0.5, 1.0)
    # red light: predicted {3}, GT {3} -> 1, 1.  drivable area: predicted {5}, GT none -> AP 0, AR undefined.
    assert (c["red_light"]["ap"], c["red_light"]["ar"]) == (1.0, 1.0)
    assert c["drivable_area"]["ap"] == 0.0 and math.isnan(c["drivable_area"]["ar"])
    assert s["ap_mean"] == pytest.approx((0.5 + 0.5 + 1.0 + 0.0) / 4)
    assert s["ar_mean"] == pytest.approx((1 / 3 + 1.0 + 1.0) / 3)


def test_world_labels_and_bad_input():
    s = counterfactual_scores({"a": "It goes off road.", "b": "safe"}, {"a": "offroad", "b": "safe"})
    assert s["per_category"]["drivable_area"]["tp"] == 1 and s["per_category"]["safety"]["tp"] == 1
    with pytest.raises(ValueError):
        counterfactual_scores({"a": "safe"}, {"a": {"speeding"}})
    with pytest.raises(ValueError):
        counterfactual_scores({"a": "safe"}, {"b": "safe"})
