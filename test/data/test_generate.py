"""doe_ros/data/generate.py: the `doe-ros world` command, end to end through the installed entry point."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from doe_ros.data.bag import read_episode
from doe_ros.data.generate import keeps, parse_image_size, parse_scenarios, world_overrides
from doe_ros.data.shards import ShardDataset
from doe_ros.errors import UserError

ROOT = Path(__file__).resolve().parents[2]
DOE_ROS = Path(sys.executable).parent / "doe-ros"


def _doe_ros(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(DOE_ROS), *args], cwd=cwd, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})


def test_world_command_writes_a_bag(tmp_path):
    run = _doe_ros("world", "--scenario", "highway", "--episodes", "1", "--frames", "6", "--out", "tmp", cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    assert "wrote 1 bag(s)" in run.stdout
    bag = tmp_path / "tmp" / "highway_000000"
    episode = read_episode(bag)
    assert len(episode) == 6 and episode.meta.scenario == "highway" and episode.meta.seed == 0
    assert episode.meta.split == "train" and episode.samples[0].description
    assert episode.samples[0].image.shape == (144, 256, 3)
    again = _doe_ros("world", "--scenario", "highway", "--frames", "6", "--out", "tmp", cwd=tmp_path)
    assert again.returncode == 1 and "exists already" in again.stderr


def test_unknown_scenario_lists_the_valid_ones(tmp_path):
    run = _doe_ros("world", "--scenario", "highway", "parking", "--out", "x", cwd=tmp_path)
    assert run.returncode == 1
    assert "unknown scenario 'parking'; valid choices: highway, merge, roundabout, intersection, all" in run.stderr
    assert not (tmp_path / "x").exists()


def test_training_split_refuses_held_out_seeds(tmp_path):
    run = _doe_ros("world", "--scenario", "merge", "--episodes", "3", "--seed", "899998", "--out", "x", cwd=tmp_path)
    assert run.returncode == 1 and "overlaps the held-out split 'heldout-v1'" in run.stderr
    run = _doe_ros("world", "--scenario", "merge", "--split", "heldout", "--seed", "5", "--out", "x", cwd=tmp_path)
    assert run.returncode == 1 and "not in the held-out split" in run.stderr
    run = _doe_ros("world", "--scenario", "merge", "--split", "val", "--seed", "900000", "--out", "x", cwd=tmp_path)
    assert run.returncode == 1 and "not in the validation split 'val-v1'" in run.stderr
    assert not (tmp_path / "x").exists()


def test_shards_and_intersection_run_outside_the_parent_process(tmp_path):
    # If the intersection episode ran in this process, highway-env's IDMVehicle class state would change.
    script = (
        "import json, sys\n"
        "from highway_env.vehicle.behavior import IDMVehicle\n"
        "from doe_ros.cli import main\n"
        "before = (IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN)\n"
        "rc = main(['world', '--scenario', 'highway', 'intersection', '--frames', '4', '--format', 'shards',\n"
        "           '--image-size', '128x72', '--shard-size', '3', '--out', sys.argv[1]])\n"
        "after = (IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN)\n"
        "print(json.dumps({'rc': rc, 'same': before == after}))\n"
    )
    run = subprocess.run([sys.executable, "-c", script, str(tmp_path / "ds")], capture_output=True, text=True,
                         timeout=180, cwd=ROOT)
    assert run.returncode == 0, run.stderr
    result = json.loads(run.stdout.strip().splitlines()[-1])
    assert result == {"rc": 0, "same": True}
    ds = ShardDataset(tmp_path / "ds")
    manifest = ds.manifest
    excluded = manifest["generator"]["excluded_expert_crashed"]
    assert manifest["split"] == "train" and manifest["image_size"] == [128, 72]
    assert manifest["counts"]["episodes"] + len(excluded) == 2
    assert len(ds) == 4 * manifest["counts"]["episodes"]
    assert ds[0].image.shape == (72, 128, 3) and ds[0].scenario == "highway"
    assert ds.windows(4).shape == (manifest["counts"]["episodes"], 4)


def test_argument_parsing():
    assert parse_scenarios(["merge", "all"]) == ["merge", "highway", "roundabout", "intersection"]
    assert parse_image_size("320x180") == (320, 180)
    with pytest.raises(UserError, match="WIDTHxHEIGHT"):
        parse_image_size("320")
    assert world_overrides(12, "64x36") == {"frames": 12, "camera": {"width": 64, "height": 36}}
    with pytest.raises(UserError, match="--frames 0"):
        world_overrides(0, None)



def test_expert_crashes_are_dropped_from_training_splits_only():
    assert keeps("train", expert_crashed=False) and not keeps("train", expert_crashed=True)
    assert keeps("heldout-v1", expert_crashed=True) and keeps("val-v1", expert_crashed=True)


def test_world_command_reports_excluded_crashes(tmp_path):
    from doe_ros.world.episode import generate_episode

    overrides = {"frames": 8, "camera": {"width": 32, "height": 18}}
    crashed = {seed: generate_episode("roundabout", seed, overrides).expert_crashed for seed in (100, 101)}
    if not any(crashed.values()):  # the expert got better: the policy itself is tested above
        pytest.skip("roundabout seeds 100-101 no longer crash the expert; pick a crashing seed")
    run = _doe_ros("world", "--scenario", "roundabout", "--episodes", "2", "--seed", "100", "--frames", "8",
                   "--image-size", "32x18", "--out", "out", cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    for seed, did_crash in crashed.items():
        assert (tmp_path / "out" / f"roundabout_{seed:06d}").exists() != did_crash
    names = ", ".join(f"roundabout_{s:06d}" for s, c in crashed.items() if c)
    assert f"excluded {sum(crashed.values())} expert-crashed episode(s) from the training split: {names}" in run.stdout
