"""Whole episodes (doe_ros/world/episode.py): determinism, plans, counterfactual labels, text."""

import re
from collections import Counter

import numpy as np
import pytest

from doe_ros.world.config import SCENARIOS
import doe_ros.world.episode as episode_module
from doe_ros.world.episode import generate_episode
from doe_ros.world.geometry import compose_pose
from doe_ros.world.narrator import parse_facts

SHORT = {"frames": 10}
SEEDS = (1, 2)


@pytest.fixture(scope="module")
def episodes():
    """Two short episodes per scenario."""
    return {(s, k): generate_episode(s, k, SHORT) for s in SCENARIOS for k in SEEDS}


def _same(a, b) -> bool:
    return (len(a.frames) == len(b.frames) and all(
        np.array_equal(x.image, y.image) and np.array_equal(x.ego_pose, y.ego_pose)
        and x.description == y.description and x.action_text == y.action_text
        and [q.answer for q in x.qa] == [q.answer for q in y.qa] for x, y in zip(a.frames, b.frames)))


def test_same_seed_same_episode_other_seed_differs(episodes):
    for scenario in ("highway", "intersection"):
        again = generate_episode(scenario, SEEDS[0], SHORT)
        assert _same(again, episodes[scenario, SEEDS[0]])
        assert not _same(episodes[scenario, SEEDS[0]], episodes[scenario, SEEDS[1]])
    # The fixture's second seed ran on an env reused from the first; a fresh env gives the same episode.
    episode_module._SIM_CACHE.clear()
    assert _same(generate_episode("merge", SEEDS[1], SHORT), episodes["merge", SEEDS[1]])


def test_frames_are_well_formed(episodes):
    for (scenario, _), ep in episodes.items():
        assert 1 <= len(ep.frames) <= SHORT["frames"]
        assert ep.config["scenario"] == scenario and ep.camera.width == 256
        for t, f in enumerate(ep.frames):
            assert f.index == t and f.stamp_ns == t * 500_000_000
            assert f.image.shape == (144, 256, 3) and f.image.dtype == np.uint8
            assert f.future_plan.shape == (6, 3) and f.future_valid.shape == (6,)
            assert (f.ego_motion is None) == (t == 0)
            for a in f.agents:
                assert a.future.shape == (6, 3)
                assert np.isnan(a.future[~f.future_valid]).all()
        crashed = [f.crashed for f in ep.frames]
        assert ep.expert_crashed == any(crashed) and not any(crashed[:-1])   # a crash ends the episode


def test_plan_matches_the_poses_of_the_next_frames(episodes):
    for ep in episodes.values():
        frames = ep.frames
        for t, f in enumerate(frames):
            for k in range(6):
                if t + k + 1 >= len(frames):
                    break
                assert f.future_valid[k]
                future = compose_pose(f.ego_pose, f.future_plan[k])
                assert np.hypot(*(future[:2] - frames[t + k + 1].ego_pose[:2])) < 0.01
            if t + 1 < len(frames):
                np.testing.assert_allclose(frames[t + 1].ego_motion, f.future_plan[0], atol=1e-9)


def test_counterfactual_labels_follow_the_geometry(episodes):
    seen = Counter()
    for ep in episodes.values():
        for f in ep.frames:
            for q in f.qa:
                if q.kind != "counterfactual":
                    continue
                seen[q.probe] += 1
                assert q.question.startswith("If you follow the trajectory [PT, (")
                if q.probe == "expert" and not ep.expert_crashed:
                    assert q.label == "safe", q.question
                if q.probe == "into_lead":
                    assert q.label == "collision", q.question
                    assert "collide" in q.answer or "collision" in q.answer
                if q.probe == "off_road":
                    assert q.label in ("offroad", "collision")
                    if ep.scenario in ("highway", "merge"):
                        assert q.label == "offroad"
                        assert "drivable area" in q.answer
    assert seen["expert"] > 0 and seen["into_lead"] > 0 and seen["off_road"] > 0


def test_text_parses_back_and_stays_in_number_range(episodes):
    number = re.compile(r"-?\d+\.\d+")
    for ep in episodes.values():
        for f in ep.frames:
            parsed = parse_facts(f.description + " " + f.action_text)
            for key, value in f.facts.items():
                assert parsed.get(key) == value, (key, f.description, f.action_text)
            texts = [f.description, f.action_text] + [q.question + " " + q.answer for q in f.qa]
            values = [float(x) for t in texts for x in number.findall(t)]
            assert all(-20.0 <= v < 60.0 for v in values)
            assert "rear" not in f.description and "behind" not in f.description   # front camera only
