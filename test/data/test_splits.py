"""doe_ros/data/splits.py: the held-out split and the disjointness rule."""

from __future__ import annotations

import pytest

from doe_ros.data.splits import HELDOUT_SPLIT, SCENARIOS, VALIDATION_SPLIT, check_disjoint, check_heldout
from doe_ros.errors import UserError


def test_heldout_split_is_every_scenario_times_a_hundred_seeds():
    assert HELDOUT_SPLIT.name == "heldout-v1"
    assert HELDOUT_SPLIT.seeds == range(900_000, 900_100)
    assert len(HELDOUT_SPLIT.pairs()) == 100 * len(SCENARIOS) and set(SCENARIOS) == set(HELDOUT_SPLIT.scenarios)


def test_overlap_is_refused():
    check_disjoint(range(0, 1000))
    check_disjoint([899_999, 900_100])
    with pytest.raises(UserError, match=r"overlaps the held-out split 'heldout-v1' \(2 seed\(s\): 900000, 900099\)"):
        check_disjoint([5, 900_000, 900_099])
    with pytest.raises(UserError, match="held-out"):
        check_disjoint([900_050], scenario="intersection")
    check_disjoint([900_050], scenario="nuscenes")  # not a built-in scenario: nothing held out
    with pytest.raises(UserError, match=r"overlaps the validation split 'val-v1' \(1 seed\(s\): 800099\)"):
        check_disjoint([799_999, 800_099, 800_100])


def test_heldout_generation_must_stay_inside_the_split():
    check_heldout("merge", range(900_000, 900_100))
    with pytest.raises(UserError, match=r"\[900100\].*not in the held-out split"):
        check_heldout("merge", [900_099, 900_100])
    check_heldout("merge", [800_000, 800_099], VALIDATION_SPLIT)
    with pytest.raises(UserError, match=r"\[900000\].*not in the validation split 'val-v1'"):
        check_heldout("merge", [900_000], VALIDATION_SPLIT)
