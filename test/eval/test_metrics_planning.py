"""Planning L2 (averaged vs UniAD per-step), collision (ST-P3 / OmniDrive / Doe-1 reductions), VAD masking."""

from __future__ import annotations

import math

import numpy as np
import pytest

from doe_ros.eval.metrics.planning import (
    OMNIDRIVE,
    SKIPPED,
    STP3,
    Agent,
    PlanningAccumulator,
    box_collisions,
    collision_kind,
    l2_errors,
    track_errors,
)

ALL_VALID = np.ones((1, 6), dtype=bool)


def straight(xs, y: float = 0.0) -> np.ndarray:
    """A (6, 2) plan along x at lateral offset y."""
    return np.stack([np.asarray(xs, dtype=float), np.full(6, y)], axis=-1)


def parked(x: float, y: float = 0.0, length: float = 3.0, width: float = 2.0, category: str = "car") -> Agent:
    """A box that stays at (x, y) for all 6 future steps."""
    return Agent(x, y, 0.0, length, width, np.tile([x, y, 0.0], (6, 1)), category)


def test_l2_both_conventions_on_two_samples():
    gt = np.zeros((2, 6, 3))
    pred = np.zeros((2, 6, 3))
    pred[0, :, 0] = 1.0                 # sample A: error 1 m at every step
    pred[1, 4, :2] = (3.0, 4.0)         # sample B: 0, 0, 0, 0, 5, 2
    pred[1, 5, :2] = (0.0, 2.0)
    pred[:, :, 2] = 0.7                 # yaw differs, and must be ignored
    np.testing.assert_allclose(l2_errors(pred, gt), [[1] * 6, [0, 0, 0, 0, 5, 2]])

    acc = PlanningAccumulator()
    acc.add(pred, gt, np.ones((2, 6), bool), None)
    m = acc.compute()
    # Averaged (VAD/Doe-1): 1 s = mean(A over 2, B over 2) = (1 + 0)/2; 2 s = (1 + 0)/2; 3 s = (1 + 7/6)/2.
    assert m["l2_1s"] == pytest.approx(0.5)
    assert m["l2_2s"] == pytest.approx(0.5)
    assert m["l2_3s"] == pytest.approx(13 / 12)
    assert m["l2_avg"] == pytest.approx((0.5 + 0.5 + 13 / 12) / 3)
    # Per-step (UniAD): steps 1, 3, 5 -> (1+0)/2, (1+0)/2, (1+2)/2.
    assert m["l2_1s_uniad"] == pytest.approx(0.5)
    assert m["l2_2s_uniad"] == pytest.approx(0.5)
    assert m["l2_3s_uniad"] == pytest.approx(1.5)
    assert m["l2_avg_uniad"] == pytest.approx((0.5 + 0.5 + 1.5) / 3)
    assert m["num_samples"] == 2 and m["num_skipped"] == 0
    assert m["collision_3s"] == 0 and m["collision_omnidrive_3s"] == 0


def test_plan_through_parked_box_collides_at_step_3_only():
    # Box x in [22.5, 25.5], y in [-1, 1]. ST-P3 ego box spans x in [p - 1.542, p + 2.542]: at p = 18 it
    # ends at 20.54 (1.96 m short), at p = 24 it covers the box, at p = 30 it starts at 28.46 (past it).
    # OmniDrive's box is shifted 0.985793 m further: [p - 0.556, p + 3.528] -> 21.53 at p = 18, 29.44 at 30.
    pred = straight([6, 12, 18, 24, 30, 36])
    gt = straight([2, 4, 6, 8, 10, 12])      # the expert stops well before the box
    agents = [parked(24.0)]
    expected = [False, False, False, True, False, False]
    np.testing.assert_array_equal(box_collisions(pred, agents, STP3), expected)
    np.testing.assert_array_equal(box_collisions(pred, agents, OMNIDRIVE), expected)
    assert not box_collisions(gt, agents, STP3).any()

    acc = PlanningAccumulator()
    acc.add(pred[None], gt[None], ALL_VALID, [agents])
    m = acc.compute()
    # ST-P3/VAD: fraction of colliding steps in the first 2k: 0/2, 1/4, 1/6.
    assert (m["collision_1s"], m["collision_2s"]) == (0.0, 0.25)
    assert m["collision_3s"] == pytest.approx(1 / 6)
    assert m["collision_avg"] == pytest.approx((0 + 0.25 + 1 / 6) / 3)
    # UniAD: the flag at steps 1, 3, 5.
    assert (m["collision_1s_uniad"], m["collision_2s_uniad"], m["collision_3s_uniad"]) == (0.0, 1.0, 0.0)
    # OmniDrive: max over the first 2k steps -> 0, 1, 1; Doe-1: mean like VAD.
    assert (m["collision_omnidrive_1s"], m["collision_omnidrive_2s"], m["collision_omnidrive_3s"]) == (0, 1, 1)
    assert m["collision_omnidrive_avg"] == pytest.approx(2 / 3)
    assert (m["collision_doe1_1s"], m["collision_doe1_2s"]) == (0.0, 0.25)
    assert m["collision_doe1_3s"] == pytest.approx(1 / 6)


def test_collisions_are_sorted_by_why():
    expert = straight([6, 12, 18, 24, 30, 36])
    # drives on into a box the expert stops short of: 6 m ahead of the expert where it first collides
    stopper = straight([2, 4, 6, 8, 10, 12])
    assert collision_kind(track_errors(expert[None], stopper[None])[0], box_collisions(expert, [parked(24.0)], STP3)) \
        == "ahead"
    # turns off to the left where the expert goes straight, into a box on the left
    turn = np.stack([np.array([6, 12, 17, 21, 24, 26.0]), np.array([0, 0.5, 2, 4, 7, 10.0])], axis=-1)
    assert collision_kind(track_errors(turn[None], expert[None])[0], box_collisions(turn, [parked(24.0, 7.0)], STP3)) \
        == "another_way"
    # crawls while a car comes up from behind at 8 m a step: caught at step 1, 8 m behind the expert
    chaser = Agent(-10.0, 0.0, 0.0, 3.0, 2.0, np.column_stack([-10 + 8.0 * np.arange(1, 7), np.zeros(6), np.zeros(6)]))
    slow = straight([2, 4, 6, 8, 10, 12])
    hit = box_collisions(slow, [chaser], STP3)
    assert hit[1] and not hit[0]
    assert collision_kind(track_errors(slow[None], expert[None])[0], hit) == "behind"
    assert collision_kind(track_errors(expert[None], expert[None])[0], np.zeros(6, bool)) is None

    acc = PlanningAccumulator()
    valid = np.ones((5, 6), bool)
    valid[4, -1] = False  # a fifth sample without a whole future: left out
    outcomes = acc.add(np.stack([expert, turn, slow, expert, turn]), np.stack([stopper, expert, expert, expert, expert]),
                       valid, [[parked(24.0)], [parked(24.0, 7.0)], [chaser], [], [parked(24.0, 7.0)]])
    assert outcomes[3] is None
    assert outcomes == ["ahead", "another_way", "behind", None, SKIPPED]
    m = acc.compute()
    assert (m["collided_samples"], m["collided_ahead"], m["collided_another_way"], m["collided_behind"],
            m["collided_other"]) == (3, 1, 1, 1, 0)


def test_plan_beside_the_box_does_not_collide():
    # Same plan 3.5 m to the left: the ego box's right edge is at 3.5 - 0.925 = 2.575 m, the box ends at 1 m.
    pred = straight([6, 12, 18, 24, 30, 36], y=3.5)
    assert not box_collisions(pred, [parked(24.0)], STP3).any()
    assert not box_collisions(pred, [parked(24.0)], OMNIDRIVE).any()
    # Moved to y = 2.0 the edge is at 1.075 m: still clear; at y = 1.5 (edge 0.575 m) it overlaps.
    assert not box_collisions(straight([6, 12, 18, 24, 30, 36], y=2.0), [parked(24.0)], STP3).any()
    assert box_collisions(straight([6, 12, 18, 24, 30, 36], y=1.5), [parked(24.0)], STP3)[3]


def test_gt_collision_steps_are_masked():
    # ST-P3/OmniDrive `m2 = logical_not(gt_box_coll)`: the expert also hits the box at step 3, so that step
    # does not count for the prediction.
    pred = straight([6, 12, 18, 24, 30, 36])
    gt = straight([6, 12, 18, 24, 30, 36], y=0.5)
    acc = PlanningAccumulator()
    acc.add(pred[None], gt[None], ALL_VALID, [[parked(24.0)]])
    m = acc.compute()
    assert m["collision_3s"] == 0 and m["collision_omnidrive_3s"] == 0 and m["collision_2s_uniad"] == 0


def test_omnidrive_box_is_yaw_aware_and_agent_futures_respect_nan():
    # Plan heading +y (left) at 2 m per step. A 1x1 box at (0, 6.5) (y in [6, 7]) is there only at step 1.
    # OmniDrive rotates the ego box by the segment heading (90 deg): at (0, 4) it spans y in
    # [4 + 1.486 - 2.042, 4 + 1.486 + 2.042] = [3.44, 7.53], x in [-0.925, 0.925] -> hits the box.
    # ST-P3's axis-aligned box at (0, 4) spans y in [4 - 0.925, 4 + 0.925] = [3.075, 4.925] -> misses.
    plan = np.stack([np.zeros(6), 2.0 * np.arange(1, 7)], axis=-1)
    future = np.full((6, 3), np.nan)
    future[1] = (0.0, 6.5, 0.0)
    agent = Agent(0.0, 6.5, 0.0, 1.0, 1.0, future)
    np.testing.assert_array_equal(box_collisions(plan, [agent], OMNIDRIVE), [0, 1, 0, 0, 0, 0])
    assert not box_collisions(plan, [agent], STP3).any()
    # Present at every step, it is also hit from (0, 6) ([5.44, 9.53]) but not from (0, 2) ([1.44, 5.53])
    # or (0, 8) ([7.44, 11.53]).
    always = Agent(0.0, 6.5, 0.0, 1.0, 1.0, np.tile([0.0, 6.5, 0.0], (6, 1)))
    np.testing.assert_array_equal(box_collisions(plan, [always], OMNIDRIVE), [0, 1, 1, 0, 0, 0])


def test_categories_pedestrians_count_only_for_stp3():
    # ST-P3 ORs pedestrians into the occupancy; OmniDrive is "vehicle only"; barriers count for neither.
    pred = straight([6, 12, 18, 24, 30, 36])
    ped = parked(24.0, length=0.8, width=0.8, category="pedestrian")
    assert box_collisions(pred, [ped], STP3)[3]
    assert not box_collisions(pred, [ped], OMNIDRIVE).any()
    assert box_collisions(pred, [parked(24.0, category="vehicle.truck")], OMNIDRIVE)[3]
    assert not box_collisions(pred, [parked(24.0, category="barrier")], STP3).any()


def test_invalid_futures_follow_the_vad_rule():
    gt = np.zeros((3, 6, 2))
    pred = np.zeros((3, 6, 2))
    pred[0, :, 0] = 2.0                       # valid, error 2 everywhere
    pred[1, :, 0] = 100.0                     # partially invalid: must vanish from sums and count
    pred[2, :, 0] = 4.0                       # valid, error 4
    valid = np.ones((3, 6), bool)
    valid[1, 5] = False
    acc = PlanningAccumulator()
    acc.add(pred, gt, valid, [[], [parked(0.0)], []])
    m = acc.compute()
    assert m["num_samples"] == 2 and m["num_skipped"] == 1
    assert m["l2_3s"] == pytest.approx(3.0) and m["l2_1s_uniad"] == pytest.approx(3.0)


def test_track_errors_follow_the_expert_heading():
    # the expert drives along +y (yaw 90 deg): ahead of it is +y, its left is -x
    gt = np.array([[[0.0, 5.0, math.pi / 2]]])
    for pred, along_across in (([0.0, 6.0], [1.0, 0.0]), ([-1.0, 5.0], [0.0, 1.0]), ([2.0, 3.0], [-2.0, -2.0])):
        np.testing.assert_allclose(track_errors(np.array([[pred]]), gt)[0, 0], along_across, atol=1e-12)
    # 2-column plans: the ego axes
    np.testing.assert_allclose(track_errors(np.array([[[1.0, -2.0]]]), np.zeros((1, 1, 2)))[0, 0], [1.0, -2.0])


def test_groups_are_scored_apart():
    gt = np.tile(straight(np.arange(1, 7) * 5.0)[None], (4, 1, 1))
    pred = gt + np.array([[[1.0, 0.0]], [[3.0, 0.0]], [[0.0, 2.0]], [[0.0, 0.0]]])
    valid = np.ones((4, 6), bool)
    valid[3, 5] = False
    acc = PlanningAccumulator()
    acc.add(pred, gt, valid, groups=["a", "a", "b", "b"])
    assert acc.groups == ["a", "b"] and acc.num_skipped == 1
    a, b, both = acc.compute("a"), acc.compute("b"), acc.compute()
    assert a["num_samples"] == 2 and a["num_skipped"] == 0 and b["num_samples"] == 1 and b["num_skipped"] == 1
    assert a["l2_3s"] == pytest.approx(2.0) and a["longitudinal_bias_3s"] == pytest.approx(2.0)
    assert b["lateral_bias_1s"] == pytest.approx(2.0) and b["longitudinal_abs_1s"] == pytest.approx(0.0)
    assert both["num_samples"] == 3 and both["l2_1s"] == pytest.approx(2.0)
    only_a = PlanningAccumulator()
    only_a.add(pred[:2], gt[:2], valid[:2])
    assert only_a.compute() == a


def test_accumulates_batches_and_handles_empty():
    assert math.isnan(PlanningAccumulator().compute().get("l2_1s", math.nan))
    gt = np.zeros((1, 6, 2))
    acc = PlanningAccumulator()
    acc.add(gt + [1.0, 0.0], gt, ALL_VALID)
    acc.add(gt + [3.0, 0.0], gt, ALL_VALID)
    assert acc.compute()["l2_2s"] == pytest.approx(2.0)
    with pytest.raises(ValueError):
        acc.add(np.zeros((1, 6, 2)), np.zeros((1, 5, 2)), ALL_VALID)


def test_built_in_world_agent_boxes_are_accepted():
    # The world's AgentBox has the same x/y/yaw/length/width/future/category attributes (duck-typed).
    from doe_ros.world.types import AgentBox

    box = AgentBox(agent_id=1, x=24.0, y=0.0, yaw=0.0, length=3.0, width=2.0, height=1.5, speed=0.0,
                   future=np.tile([24.0, 0.0, 0.0], (6, 1)))
    np.testing.assert_array_equal(box_collisions(straight([6, 12, 18, 24, 30, 36]), [box], STP3),
                                  [0, 0, 0, 1, 0, 0])
