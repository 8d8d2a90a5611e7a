"""`doe-ros eval` (doe_ros/eval/dataset.py) on small real shards: hand-checkable baselines, every task runs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from doe_ros.cli import main as cli_main
from doe_ros.data.schema import Agent, EpisodeData, EpisodeMeta, Sample
from doe_ros.data.shards import ShardDataset, write_shards
from doe_ros.eval.dataset import EvalConfig, constant_velocity_baseline, evaluate, stated_facts, write_report
from doe_ros.eval.metrics.facts import LEAD_STATE

FRAMES = 12
STEPS = 6
PERIOD = 500_000_000


def accelerating_episode(episode_id: str, seed: int, scenario: str = "highway") -> EpisodeData:
    """Straight ego whose step length grows by 1 m per frame: step i moves 10 + i metres."""
    rng = np.random.default_rng(seed)
    x = np.concatenate([[0.0], np.cumsum(10.0 + np.arange(FRAMES + STEPS))])  # x[i] = pose of frame i
    samples = []
    for i in range(FRAMES):
        future = np.arange(i + 1, i + 1 + STEPS)
        valid = future < FRAMES
        plan = np.zeros((STEPS, 3))
        plan[:, 0] = x[future] - x[i]
        plan[~valid] = 0.0
        samples.append(Sample(
            image=rng.integers(0, 256, size=(36, 64, 3), dtype=np.uint8),
            stamp_ns=i * PERIOD,
            ego_pose=np.array([x[i], 0.0, 0.0]),
            ego_speed=(9.0 + i) / 0.5,  # the speed of the last step (9 + i m in 0.5 s)
            ego_motion=None if i == 0 else np.array([x[i] - x[i - 1], 0.0, 0.0]),
            future_plan=plan,
            future_valid=valid,
            # A car far to the left: present for the collision metric, never hit.
            agents=(Agent(agent_id=1, x=5.0, y=30.0, yaw=0.0, length=4.5, width=1.9, height=1.5,
                          future=np.column_stack([5.0 + 10 * np.arange(1, STEPS + 1), np.full(STEPS, 30.0),
                                                  np.zeros(STEPS)])),),
            description=f"The ego lane ahead is empty. Frame {i}.",
            facts={"lane_index": 1, "lead_present": False, "lead_distance": None, "lead_rel_speed": None,
                   "action": "speed_up"},
            scenario=scenario, episode_id=episode_id, frame_index=i,
        ))
    meta = EpisodeMeta(episode_id=episode_id, scenario=scenario, source="test")
    return EpisodeData(meta=meta, samples=tuple(samples))


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    out = tmp_path_factory.mktemp("shards")
    write_shards([accelerating_episode("a", 1), accelerating_episode("b", 2)], out, shard_size=7)
    return out


def test_constant_velocity_l2_is_hand_checkable(shards, tmp_path):
    metrics = evaluate(EvalConfig(task="planning", data=str(shards), model="none"), progress=False)
    cv = metrics["planning"]["constant_velocity"]
    # Frames with all 6 future steps: 0..5 of each episode. Frame i repeats its last step, 9 + i m (frame 0
    # has no motion: its speed, 18 m/s, gives the same 9 m), while the truth grows by 1 m per step:
    # e_k = k (k + 1) / 2 = 1, 3, 6, 10, 15, 21.
    assert cv["num_samples"] == 12 and cv["num_skipped"] == 12
    assert cv["l2_1s"] == pytest.approx((1 + 3) / 2)
    assert cv["l2_2s"] == pytest.approx((1 + 3 + 6 + 10) / 4)
    assert cv["l2_3s"] == pytest.approx((1 + 3 + 6 + 10 + 15 + 21) / 6)
    assert cv["l2_1s_uniad"] == pytest.approx(3.0) and cv["l2_3s_uniad"] == pytest.approx(21.0)
    assert cv["collision_avg"] == 0.0
    # ... all of it behind the expert, none of it beside: at waypoint 2k-1 the error is -e_{2k-1}
    assert [cv[f"longitudinal_bias_{k}s"] for k in (1, 2, 3)] == pytest.approx([-3.0, -10.0, -21.0])
    assert cv["longitudinal_abs_3s"] == pytest.approx(21.0)
    assert cv["lateral_bias_3s"] == pytest.approx(0.0) and cv["lateral_abs_3s"] == pytest.approx(0.0)
    assert "by_scenario" not in metrics  # one scenario: the totals say it all
    expert = metrics["planning"]["expert"]
    assert expert["l2_avg"] == 0.0 and expert["num_samples"] == 12
    assert "model" not in metrics["planning"]
    report = write_report(metrics, tmp_path)
    assert report.is_file() and (tmp_path / "l2_vs_horizon.png").is_file()
    assert json.loads((tmp_path / "metrics.json").read_text())["planning"]["constant_velocity"]["l2_1s"] == 2.0


def test_constant_velocity_plan_of_a_first_frame_uses_the_speed():
    sample = accelerating_episode("c", 3).samples[0]
    plan = constant_velocity_baseline(sample, 3)
    np.testing.assert_allclose(plan[:, 0], [9.0, 18.0, 27.0])


def test_planning_by_scenario(tmp_path):
    data = tmp_path / "shards"
    # the second episode accelerates the same way: its CV errors are the first's; 18 frames with all 6 futures
    episodes = [accelerating_episode("a", 1, "merge"), accelerating_episode("b", 2, "highway"),
                accelerating_episode("c", 3, "merge")]
    write_shards(episodes, data, shard_size=7)
    metrics = evaluate(EvalConfig(task="planning", data=str(data), model="none"), progress=False)
    by = metrics["by_scenario"]
    assert list(by) == ["highway", "merge"]
    assert [by[g]["constant_velocity"]["num_samples"] for g in by] == [6, 12]
    assert [by[g]["expert"]["num_skipped"] for g in by] == [6, 12]
    for g in by:
        assert by[g]["constant_velocity"]["l2_3s"] == pytest.approx(56 / 6)
        assert by[g]["constant_velocity"]["longitudinal_bias_1s"] == pytest.approx(-3.0)
    report = write_report(metrics, tmp_path / "report")
    assert "by scenario" in report.read_text()


def test_planning_with_an_untrained_model_over_two_workers(shards, tmp_path):
    cfg = EvalConfig(task="planning", data=str(shards), model="random-tiny", workers=2, limit=8)
    metrics = evaluate(cfg, progress=False)
    model = metrics["planning"]["model"]
    assert model["num_samples"] + model["num_skipped"] == 8
    # one predictions.jsonl line per sample: the plan beside the expert's, and why it collides where it does
    write_report(metrics, tmp_path / "report")
    lines = [json.loads(x) for x in (tmp_path / "report" / "predictions.jsonl").read_text().splitlines()]
    assert [p["index"] for p in lines] == list(range(8))
    assert sum(p["scored"] for p in lines) == model["num_samples"]
    assert sum(p["collision"] is not None for p in lines) == model["collided_samples"]
    assert all(np.shape(p["plan"]) == np.shape(p["expert"]) == (STEPS, 3) for p in lines)
    assert "predictions" not in json.loads((tmp_path / "report" / "metrics.json").read_text())
    assert np.isfinite(model["l2_avg"]) and model["l2_avg"] > 0
    # the workers' weight forms: a random-init model runs exact whatever this CPU's "auto" would pick
    assert (metrics["model"]["prefill_dtype"], metrics["model"]["decode_weights"]) == ("weights", "weights")
    # Sharding does not change the baseline: the same samples as a one-process run.
    single = evaluate(EvalConfig(task="planning", data=str(shards), model="none", limit=8), progress=False)
    assert metrics["planning"]["constant_velocity"] == single["planning"]["constant_velocity"]


def test_video_and_vqa_tasks_through_the_cli(shards, tmp_path, capsys):
    out = tmp_path / "video"
    assert cli_main(["eval", "video", "--data", str(shards), "--model", "random-tiny", "--limit", "4",
                     "--out", str(out), "--no-progress"]) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    video = json.loads((out / "metrics.json").read_text())["video"]
    assert line["task"] == "video" and (out / "report.md").is_file()
    for key in ("model_psnr_0.5s", "model_ssim_1.5s", "copy_last_frame_psnr_0.5s", "model_fid_0.5s",
                "copy_last_codes_psnr_0.5s", "tokenizer_ssim_1.5s"):
        assert video[key] is not None, key
    for key in ("model_code_match_0.5s", "copy_last_codes_code_match_1.5s"):
        assert 0.0 <= video[key] <= 1.0, key
    assert "copy_last_frame_code_match_0.5s" not in video and "tokenizer_code_match_0.5s" not in video
    # teacher-forced at +0.5 s: an untrained model spreads its mass over the 64 codes of the tiny codebook
    assert 0.0 <= video["model_teacher_forced_code_match_0.5s"] <= 1.0
    assert video["model_teacher_forced_nll_0.5s"] > 1.0
    out = tmp_path / "vqa"
    assert cli_main(["eval", "vqa", "--data", str(shards), "--model", "random-tiny", "--limit", "3", "--no-meteor",
                     "--out", str(out), "--no-progress"]) == 0
    vqa = json.loads((out / "metrics.json").read_text())
    assert vqa["descriptions"]["ROUGE-L"] is not None
    assert vqa["facts"]["per_fact"]["lane_index"]["compared"] == 3
    # the action's confusion table holds every scored sample once, in the row of its true action; the data
    # has no lane counts, so no table for them
    conf = vqa["facts"]["confusion"]
    assert list(conf["action"]["counts"]) == ["speed_up"] and "lane_count" not in conf
    assert sum(conf["action"]["counts"]["speed_up"].values()) == 3
    assert "action: true (rows) vs stated (columns)" in (out / "report.md").read_text()
    assert vqa["answers"] is None and "answers" in vqa["reasons"]  # these samples carry no QA pairs
    # every sample's generated texts, beside the references, in predictions.jsonl (not in metrics.json)
    lines = [json.loads(x) for x in (out / "predictions.jsonl").read_text(encoding="utf-8").splitlines()]
    data = ShardDataset(shards)
    assert [p["index"] for p in lines] == [0, 1, 2] and "predictions" not in vqa
    assert all(p["reference"] == data[p["index"]].description and isinstance(p["description"], str)
               and isinstance(p["action_text"], str) and p["qa"] == [] for p in lines)


def test_stated_facts_keep_the_lead_sentence_and_take_the_action_from_its_own_text():
    far = stated_facts("It drives in lane 2 of 4, counted from the left. The lead vehicle is more than 50 m ahead.",
                       "Slow down.")
    assert far == {"lane_index": 2, "lane_count": 4, "lead_present": True, "lead_distance": None,
                   "lead_rel_speed": None, LEAD_STATE: "far", "action": "slow_down"}
    near = stated_facts("The lead vehicle is 23.40 m ahead; its relative speed is -1.2 m/s. Slow down.")
    assert near[LEAD_STATE] == "near" and near["lead_distance"] == 23.4 and "action" not in near
