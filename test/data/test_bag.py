"""doe_ros/data/bag.py: episode <-> rosbag2 MCAP, byte-identical output, read-back of any camera bag."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from doe_ros.data import bag as bagmod
from doe_ros.data.bag import read_episode, topic_counts, write_episode
from doe_ros.data.schema import FRAME_PERIOD_NS, ego_motion_between, from_world
from doe_ros.errors import UserError
from doe_ros.world.geometry import compose_pose

TS = get_typestore(Stores.ROS2_JAZZY)


def _files(path: Path) -> dict[str, bytes]:
    return {f.name: f.read_bytes() for f in sorted(path.iterdir())}


def _write_twice(episode, tmp_path: Path, name: str) -> tuple[Path, Path]:
    a = write_episode(episode, tmp_path / "a" / name)
    b = write_episode(episode, tmp_path / "b" / name)
    return a, b


def test_same_episode_gives_byte_identical_bag(make_episode, tmp_path):
    a, b = _write_twice(from_world(make_episode(seed=4)), tmp_path, "ep")
    assert _files(a) == _files(b)
    assert set(_files(a)) == {"metadata.yaml", "ep.mcap"}


def test_same_seed_real_episode_is_byte_identical_and_seeds_differ(make_real_episode, tmp_path):
    from doe_ros.world.episode import generate_episode

    first = from_world(generate_episode("highway", 11, {"frames": 5}))
    again = from_world(generate_episode("highway", 11, {"frames": 5}))
    other = from_world(generate_episode("highway", 12, {"frames": 5}))
    a = write_episode(first, tmp_path / "a" / "ep")
    b = write_episode(again, tmp_path / "b" / "ep")
    c = write_episode(other, tmp_path / "c" / "ep")
    assert _files(a) == _files(b)
    assert _files(a)["ep.mcap"] != _files(c)["ep.mcap"]


def test_round_trip_restores_every_field(make_episode, tmp_path):
    episode = from_world(make_episode(seed=2, frames=9))
    t0 = time.perf_counter()
    path = write_episode(episode, tmp_path / "ep")
    seconds = time.perf_counter() - t0
    size = sum(f.stat().st_size for f in path.iterdir())
    print(f"bag write: {len(episode)} frames in {seconds * 1e3:.1f} ms ({len(episode) / seconds:.0f} frames/s), {size} B")
    back = read_episode(path)
    assert back.meta == episode.meta
    assert len(back) == len(episode)
    for s, r in zip(episode.samples, back.samples):
        assert r.stamp_ns == s.stamp_ns
        np.testing.assert_array_equal(r.image, s.image)
        np.testing.assert_allclose(r.ego_pose, s.ego_pose, atol=1e-9)
        assert r.ego_speed == pytest.approx(s.ego_speed)
        if s.ego_motion is None:
            assert r.ego_motion is None
        else:
            np.testing.assert_allclose(r.ego_motion, s.ego_motion, atol=1e-9)
        np.testing.assert_array_equal(r.future_valid, s.future_valid)
        np.testing.assert_allclose(r.future_plan[s.future_valid], s.future_plan[s.future_valid], atol=1e-9)
        assert (r.description, r.action_text, r.facts) == (s.description, s.action_text, s.facts)
        assert [(q.kind, q.question, q.answer, q.label) for q in r.qa] == [
            (q.kind, q.question, q.answer, q.label) for q in s.qa]
        np.testing.assert_allclose(r.qa[1].trajectory, s.qa[1].trajectory)
        assert [a.agent_id for a in r.agents] == [a.agent_id for a in s.agents]
        for ra, sa in zip(r.agents, s.agents):
            got = (ra.x, ra.y, ra.yaw, ra.length, ra.width, ra.height, ra.speed)
            want = (sa.x, sa.y, sa.yaw, sa.length, sa.width, sa.height, sa.speed)
            np.testing.assert_allclose(got, want, atol=1e-9)
            assert (ra.category, ra.color) == (sa.category, sa.color)
            if sa.future is None:
                assert ra.future is None
            else:
                np.testing.assert_array_equal(np.isnan(ra.future), np.isnan(sa.future))
                np.testing.assert_allclose(ra.future, sa.future, atol=1e-9)
        assert r.camera == s.camera and r.episode_id == s.episode_id and r.frame_index == s.frame_index


def test_topic_counts_and_contract_fields(make_episode, tmp_path):
    episode = from_world(make_episode(frames=5))
    path = write_episode(episode, tmp_path / "ep")
    per_frame = [bagmod.TOPIC_IMAGE, bagmod.TOPIC_ODOM, bagmod.TOPIC_DESCRIPTION, bagmod.TOPIC_ACTION,
                 bagmod.TOPIC_PLAN, bagmod.TOPIC_OBJECTS, bagmod.TOPIC_QA, bagmod.TOPIC_FRAME,
                 bagmod.TOPIC_CAMERA_INFO]
    assert topic_counts(path) == {**{t: 5 for t in per_frame}, bagmod.TOPIC_EPISODE: 1}
    assert "version: 9" in (path / "metadata.yaml").read_text()
    with Reader(path) as reader:
        seen = {}
        for conn, log_ns, raw in reader.messages():
            msg = TS.deserialize_cdr(raw, conn.msgtype)
            seen.setdefault(conn.topic, (conn, log_ns, msg))
        image_conn, image_log, image = seen[bagmod.TOPIC_IMAGE]
        assert image.encoding == "rgb8" and image.header.frame_id == "camera_front"
        assert image.header.stamp.sec * 10**9 + image.header.stamp.nanosec == image_log == episode.samples[0].stamp_ns
        assert image_conn.ext.offered_qos_profiles[0].reliability.name == "BEST_EFFORT"
        odom = seen[bagmod.TOPIC_ODOM][2]
        assert (odom.header.frame_id, odom.child_frame_id) == ("odom", "base_link")
        plan = seen[bagmod.TOPIC_PLAN][2]
        assert plan.header.frame_id == "base_link"
        stamps = [p.header.stamp.sec * 10**9 + p.header.stamp.nanosec for p in plan.poses]
        assert stamps == [image_log + (k + 1) * FRAME_PERIOD_NS for k in range(len(plan.poses))]
        markers = seen[bagmod.TOPIC_OBJECTS][2].markers
        assert [m.type for m in markers] == [1, 1] and markers[0].header.frame_id == "base_link"
        assert markers[0].header.stamp == image.header.stamp
        assert seen[bagmod.TOPIC_EPISODE][0].ext.offered_qos_profiles[0].durability.name == "TRANSIENT_LOCAL"


def test_gt_plan_matches_the_odometry_of_the_next_frames(make_real_episode, tmp_path):
    path = write_episode(from_world(make_real_episode("highway", 3, 10)), tmp_path / "ep")
    back = read_episode(path)
    poses = np.stack([s.ego_pose for s in back.samples])
    checked = 0
    for i, sample in enumerate(back.samples):
        for k in np.flatnonzero(sample.future_valid):
            if i + k + 1 >= len(poses):
                break  # the world knows the expert's future past the last emitted frame; no odometry for it
            seen = ego_motion_between(poses[i], poses[i + k + 1])
            assert np.hypot(*(seen[:2] - sample.future_plan[k, :2])) < 0.01, (i, k)
            checked += 1
    assert checked >= 30


def _foreign_bag(path: Path, with_camera: bool = True) -> None:
    """A bag as another recorder writes it: bgr8 images at 2 Hz, odometry at 10 Hz, no ground truth."""
    T = TS.types
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        odom_c = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=TS)
        img_c = w.add_connection("/cam/image", "sensor_msgs/msg/Image", typestore=TS) if with_camera else None
        for j in range(21):  # 2 s of odometry: x = 8 m/s * t, yaw = 0.1 rad/s * t
            t = 10**18 + j * 100_000_000
            sec = j * 0.1
            pose = bagmod._pose(8.0 * sec, 0.0, 0.1 * sec)
            twist = T["geometry_msgs/msg/Twist"](linear=bagmod._vector3(8.0, 0, 0), angular=bagmod._vector3(0, 0, 0.1))
            msg = T["nav_msgs/msg/Odometry"](
                header=bagmod._header(t, "odom"), child_frame_id="base_link",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)))
            w.write(odom_c, t, TS.serialize_cdr(msg, odom_c.msgtype))
            if img_c is not None and j % 5 == 2:  # images between odometry messages' stamps: +0.25 s, ...
                stamp = t + 50_000_000
                bgr = np.zeros((4, 6, 3), np.uint8)
                bgr[..., 0] = 255  # blue in BGR
                img = T["sensor_msgs/msg/Image"](header=bagmod._header(stamp, "cam"), height=4, width=6, encoding="bgr8",
                                                  is_bigendian=0, step=18, data=bgr.reshape(-1))
                w.write(img_c, stamp, TS.serialize_cdr(img, img_c.msgtype))


def test_reads_a_foreign_bag_without_ground_truth(tmp_path):
    _foreign_bag(tmp_path / "foreign")
    episode = read_episode(tmp_path / "foreign")
    assert episode.meta.source == "rosbag2" and episode.meta.episode_id == "foreign"
    assert len(episode) == 4
    first = episode.samples[0]
    assert first.image.shape == (4, 6, 3) and (first.image[..., 2] == 255).all()  # now RGB
    # Interpolated odometry at 0.25 s: x = 2 m, yaw = 0.025 rad.
    np.testing.assert_allclose(first.ego_pose, [2.0, 0.0, 0.025], atol=1e-6)
    assert first.ego_motion is None and first.ego_speed == pytest.approx(8.0)
    np.testing.assert_allclose(episode.samples[1].ego_motion, ego_motion_between([2.0, 0, 0.025], [6.0, 0, 0.075]),
                               atol=1e-6)
    assert not first.future_valid.any() and first.agents == () and first.description == ""


def test_clear_errors(make_episode, tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        read_episode(tmp_path / "missing")
    (tmp_path / "plain").mkdir()
    with pytest.raises(UserError, match="no metadata.yaml"):
        read_episode(tmp_path / "plain")
    _foreign_bag(tmp_path / "nocam", with_camera=False)
    with pytest.raises(UserError, match=r"no camera topic.*/odom \(nav_msgs/msg/Odometry\)"):
        read_episode(tmp_path / "nocam")
    mcap = tmp_path / "nocam" / "nocam.mcap"
    mcap.write_bytes(mcap.read_bytes()[:40])
    with pytest.raises(UserError, match="cannot read bag"):
        read_episode(tmp_path / "nocam")
    with pytest.raises(UserError, match="exists already"):
        write_episode(from_world(make_episode(frames=2)), tmp_path / "plain")


def test_plan_poses_compose_back_to_odom(make_episode, tmp_path):
    # The plan is in base_link of its frame: composing it with the frame's odom pose lands on later poses.
    episode = from_world(make_episode(frames=7))
    back = read_episode(write_episode(episode, tmp_path / "ep"))
    s = back.samples[0]
    world = compose_pose(s.ego_pose, s.future_plan[s.future_valid])
    later = np.stack([x.ego_pose for x in back.samples[1:1 + len(world)]])
    np.testing.assert_allclose(world, later, atol=1e-9)


def test_bundled_demo_bags_follow_the_contract():
    bags = sorted((Path(__file__).resolve().parents[2] / "bags").glob("*_000007"))
    assert [b.name.split("_")[0] for b in bags] == ["highway", "intersection", "merge", "roundabout"]
    assert sum(f.stat().st_size for b in bags for f in b.iterdir()) <= 15 * 2**20
    for bag in bags:
        counts = topic_counts(bag)
        assert counts[bagmod.TOPIC_IMAGE] == 40 and counts[bagmod.TOPIC_EPISODE] == 1
        assert set(counts) == set(bagmod.BAG_TOPICS)
        episode = read_episode(bag)
        assert episode.meta.seed == 7 and episode.meta.split == "train" and not episode.meta.expert_crashed
        assert all(s.description and s.qa and s.future_valid[0] for s in episode.samples)


def test_reads_compressed_camera_topics(tmp_path):
    import cv2

    T = TS.types
    rgb = np.zeros((8, 10, 3), np.uint8)
    rgb[:, :5] = (255, 0, 0)
    ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    assert ok
    with Writer(tmp_path / "c", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection(bagmod.TOPIC_IMAGE_COMPRESSED, "sensor_msgs/msg/CompressedImage", typestore=TS)
        for k in range(2):
            msg = T["sensor_msgs/msg/CompressedImage"](header=bagmod._header(k * FRAME_PERIOD_NS, "cam"), format="png",
                                                       data=png.reshape(-1))
            w.write(conn, k * FRAME_PERIOD_NS, TS.serialize_cdr(msg, conn.msgtype))
    episode = read_episode(tmp_path / "c")
    assert len(episode) == 2 and episode.samples[0].ego_pose is None and episode.samples[1].ego_motion is None
    np.testing.assert_array_equal(episode.samples[1].image, rgb)
    assert episode.samples[1].stamp_ns == FRAME_PERIOD_NS
