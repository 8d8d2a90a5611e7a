"""`doe-ros replay` (doe_ros/eval/replay.py, align.py): a real bag through the live nodes, scored."""

from __future__ import annotations

import json

import numpy as np
import pytest

from doe_ros.cli import main as cli_main
from doe_ros.eval.align import align
from doe_ros.eval.replay import description_keys, imagined_keys, planning_keys

STEP = 500_000_000


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory):
    """A 6-frame bag of a real built-in highway episode, written by the data layer."""
    from doe_ros.data.bag import write_episode
    from doe_ros.data.schema import from_world
    from doe_ros.world.episode import generate_episode

    path = tmp_path_factory.mktemp("bags") / "highway6"
    return write_episode(from_world(generate_episode("highway", 3, {"frames": 6})), path)


def test_replay_writes_every_metric_key_and_the_report(small_bag, tmp_path, domain_id, capsys):
    pytest.importorskip("rclpy", reason="rclpy (ros-jazzy-rclpy wheels) not installed")
    out = tmp_path / "replay"
    assert cli_main(["replay", str(small_bag), "--out", str(out), "--model", "random-tiny", "--no-meteor"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    result = json.loads((out / "metrics.json").read_text())
    m = result["metrics"]
    assert set(m["planning"]) == set(planning_keys()) == set(m["planning_constant_velocity"])
    assert set(m["description"]) == set(description_keys())
    assert set(m["imagined"]) == set(imagined_keys())
    for section in ("planning", "planning_constant_velocity", "description", "imagined"):
        for key, value in m[section].items():
            assert value is not None or f"{section}.{key}" in m["null_reasons"], (section, key)
    # Lockstep: every frame got a plan, a description and a 3-frame prediction, all aligned by stamp.
    assert result["counts"]["inputs"] == result["counts"]["plans"] == 6
    assert result["counts"]["descriptions"] == result["counts"]["imagined_sets"] == 6
    assert result["unaligned"] == [] and summary["unaligned"] == 0
    assert m["planning"]["num_samples"] == 6 and m["planning"]["l2_avg"] > 0
    # The expert keeps its lane at ~25 m/s: constant velocity is far closer to it than an untrained model.
    assert m["planning_constant_velocity"]["l2_avg"] < m["planning"]["l2_avg"]
    assert m["imagined"]["num_samples_0.5s"] == 5 and m["imagined"]["num_samples_1.5s"] == 3
    assert m["imagined"]["copy_last_psnr_0.5s"] > m["imagined"]["psnr_0.5s"]
    assert m["description"]["num_samples"] == 6 and m["description"]["ROUGE-L"] is not None
    assert "description.METEOR" in m["null_reasons"]
    for name in ("report.md", "l2_vs_horizon.png", "bev_00.png", "frames.png"):
        assert (out / name).is_file(), name
    assert (out / "outputs" / "metadata.yaml").is_file()
    assert "ground truth" in (out / "report.md").read_text()


def _write_bag(path, topic: str, msgtype: str, messages: list[tuple[int, object]]):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection(topic, msgtype, typestore=ts)
        for stamp, msg in messages:
            w.write(conn, stamp, ts.serialize_cdr(msg, msgtype))
    return path


def _camera_only_messages(n: int) -> list[tuple[int, object]]:
    from rosbags.typesys import Stores, get_typestore

    T = get_typestore(Stores.ROS2_JAZZY).types
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        stamp = 1_000 * STEP + i * STEP
        header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=stamp // 10**9,
                                                                                   nanosec=stamp % 10**9),
                                          frame_id="camera_front")
        pixels = rng.integers(0, 256, size=(36, 64, 3), dtype=np.uint8)
        out.append((stamp, T["sensor_msgs/msg/Image"](header=header, height=36, width=64, encoding="rgb8",
                                                      is_bigendian=0, step=64 * 3, data=pixels.reshape(-1))))
    return out


def test_camera_only_bag_replays_with_reasons_for_every_missing_metric(tmp_path, domain_id):
    pytest.importorskip("rclpy", reason="rclpy (ros-jazzy-rclpy wheels) not installed")
    bag = _write_bag(tmp_path / "camera_only", "/camera/front/image_raw", "sensor_msgs/msg/Image",
                     _camera_only_messages(3))
    out = tmp_path / "out"
    assert cli_main(["replay", str(bag), "--out", str(out), "--model", "random-tiny", "--no-meteor"]) == 0
    m = json.loads((out / "metrics.json").read_text())["metrics"]
    assert m["planning"]["l2_avg"] is None
    assert "no ground-truth plan" in m["null_reasons"]["planning.l2_avg"]
    assert "no ground-truth description" in m["null_reasons"]["description.ROUGE-L"]
    # Imagined frames still have the bag's later frames to compare with.
    assert m["imagined"]["num_samples_0.5s"] == 2 and m["imagined"]["psnr_0.5s"] is not None
    assert (out / "report.md").is_file()


def test_bag_without_camera_is_one_line_listing_its_topics(tmp_path, capsys):
    from rosbags.typesys import Stores, get_typestore

    string = get_typestore(Stores.ROS2_JAZZY).types["std_msgs/msg/String"]
    bag = _write_bag(tmp_path / "no_camera", "/chatter", "std_msgs/msg/String", [(1, string(data="hi"))])
    code = cli_main(["replay", str(bag), "--out", str(tmp_path / "out"), "--model", "random-tiny"])
    err = capsys.readouterr().err.strip()
    assert code == 1
    assert len(err.splitlines()) == 1
    assert "no camera topic" in err and "/chatter (std_msgs/msg/String)" in err
    assert not (tmp_path / "out").exists()


def test_alignment_by_stamp_names_what_does_not_match():
    inputs = [0, STEP, 2 * STEP]
    plan = np.zeros((6, 3))
    img = np.zeros((4, 4, 3), np.uint8)
    result = align(
        inputs,
        plans=[(0, plan), (STEP, plan), (STEP, plan + 1), (7 * STEP + 3, plan)],
        marker_texts=[(0, "a"), (STEP, "b")],
        descriptions=["a", "b"],
        # Prediction of input 0 (+1, +2), of input STEP (+1 only), and a run starting at 9 steps: no input.
        imagined=[(STEP, img), (2 * STEP, img), (2 * STEP, img + 1), (9 * STEP, img)],
        step_ns=STEP, horizon=2)
    assert sorted(result.plans) == [0, STEP]
    assert result.descriptions == {0: "a", STEP: "b"}
    assert set(result.imagined[0]) == {1, 2} and set(result.imagined[STEP]) == {1}
    assert result.imagined[STEP][1][0, 0, 0] == 1
    reasons = {(u.topic, u.stamp_ns): u.reason for u in result.unaligned}
    assert "second plan" in reasons[("/doe/plan", STEP)]
    assert "matches no input" in reasons[("/doe/plan", 7 * STEP + 3)]
    assert "no plan was recorded" in reasons[("/doe/plan", 2 * STEP)]
    assert "no input frame" in reasons[("/doe/imagined/image", 9 * STEP)]
    # Two unstamped descriptions for three inputs cannot be matched by order.
    assert "cannot be matched by order" in reasons[("/doe/description", 2 * STEP)]


def test_unstamped_descriptions_align_by_order_when_complete():
    result = align([0, STEP], plans=[], marker_texts=[], descriptions=["x", "y"], imagined=[], step_ns=STEP,
                   horizon=2)
    assert result.descriptions == {0: "x", STEP: "y"}
    assert set(result.description_source.values()) == {"order"}
