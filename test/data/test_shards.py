"""doe_ros/data/shards.py: write/read round trip, episode windows, memory-mapped images, manifest."""

from __future__ import annotations

import json

import numpy as np
import pytest

from doe_ros.data.schema import from_world
from doe_ros.data.shards import ShardDataset, write_shards
from doe_ros.errors import UserError


def _episodes(make_episode):
    return [from_world(make_episode(seed=1, frames=5)), from_world(make_episode(seed=2, frames=3, scenario="merge")),
            from_world(make_episode(seed=3, frames=4))]


def test_round_trip_across_shard_boundaries(make_episode, tmp_path):
    episodes = _episodes(make_episode)
    write_shards(episodes, tmp_path / "ds", shard_size=4, generator={"who": "test"})
    ds = ShardDataset(tmp_path / "ds")
    samples = [s for e in episodes for s in e.samples]
    assert len(ds) == len(samples) == 12
    assert [s["count"] for s in ds.manifest["shards"]] == [4, 4, 4]
    for i, want in enumerate(samples):
        got = ds[i]
        np.testing.assert_array_equal(got.image, want.image)
        assert got.stamp_ns == want.stamp_ns and got.episode_id == want.episode_id
        np.testing.assert_allclose(got.ego_pose, want.ego_pose)
        assert (got.ego_motion is None) == (want.ego_motion is None)
        if want.ego_motion is not None:
            np.testing.assert_allclose(got.ego_motion, want.ego_motion)
        np.testing.assert_allclose(got.future_plan, want.future_plan)
        np.testing.assert_array_equal(got.future_valid, want.future_valid)
        assert (got.description, got.action_text, got.facts) == (want.description, want.action_text, want.facts)
        assert [q.question for q in got.qa] == [q.question for q in want.qa]
        np.testing.assert_allclose(got.qa[1].trajectory, want.qa[1].trajectory)
        assert [(a.agent_id, a.x, a.category, a.color) for a in got.agents] == [
            (a.agent_id, a.x, a.category, a.color) for a in want.agents]
        np.testing.assert_array_equal(np.isnan(got.agents[0].future), np.isnan(want.agents[0].future))
        assert got.agents[1].future is None
        assert got.camera == want.camera
    assert ds[-1].stamp_ns == samples[-1].stamp_ns
    with pytest.raises(IndexError):
        ds[12]


def test_manifest_records_counts_split_and_generator(make_episode, tmp_path):
    write_shards(_episodes(make_episode), tmp_path / "ds", shard_size=100, split="train", generator={"who": "test"})
    manifest = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    assert manifest["split"] == "train"
    assert manifest["counts"] == {"samples": 12, "episodes": 3, "shards": 1}
    assert manifest["scenarios"] == {"highway": 2, "merge": 1}
    assert manifest["seeds"] == {"highway": [1, 3], "merge": [2]}
    assert manifest["image_size"] == [64, 36] and manifest["plan_steps"] == 6
    assert manifest["generator"] == {"who": "test"}
    assert [e["episode_id"] for e in manifest["episodes"]] == ["highway_000001", "merge_000002", "highway_000003"]
    with pytest.raises(UserError, match="exists already"):
        write_shards(_episodes(make_episode), tmp_path / "ds", shard_size=100)


def test_windows_stay_inside_one_episode(make_episode, tmp_path):
    write_shards(_episodes(make_episode), tmp_path / "ds", shard_size=4)
    ds = ShardDataset(tmp_path / "ds")
    w = ds.windows(3)
    # episode lengths 5, 3, 4 -> 3 + 1 + 2 windows of 3 consecutive frames
    assert w.shape == (6, 3)
    for row in w:
        assert len({ds.episode_of(int(i)) for i in row}) == 1
        frames = [ds[int(i)].frame_index for i in row]
        assert frames == list(range(frames[0], frames[0] + 3))
    assert ds.windows(6).shape == (0, 6)
    assert list(ds.episode_range(1)) == [5, 6, 7]


def test_images_are_memory_mapped(make_episode, tmp_path):
    episodes = _episodes(make_episode)
    write_shards(episodes, tmp_path / "ds", shard_size=5)
    ds = ShardDataset(tmp_path / "ds")
    arrays = ds.images
    assert all(isinstance(a, np.memmap) for a in arrays)
    assert arrays[0].shape == (5, 36, 64, 3) and arrays[0].dtype == np.uint8
    np.testing.assert_array_equal(ds.image(6), episodes[1].samples[1].image)
    assert not ds.image(6).flags.writeable


def test_refuses_held_out_seeds_in_a_training_split(make_episode, tmp_path):
    held = from_world(make_episode(seed=900_003, frames=2))
    with pytest.raises(UserError, match="held-out split 'heldout-v1'"):
        write_shards([held], tmp_path / "train", split="train")
    assert not (tmp_path / "train" / "manifest.json").exists()
    write_shards([held], tmp_path / "eval", split="heldout-v1")
    assert ShardDataset(tmp_path / "eval").split == "heldout-v1"


def test_missing_manifest_is_a_clear_error(tmp_path):
    with pytest.raises(UserError, match="manifest.json.*does not exist"):
        ShardDataset(tmp_path)
