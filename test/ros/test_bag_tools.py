"""Bag and topic tools (doe_ros/ros/bag_play, bag_record, topic_echo, bag_info, bagfile) on real topics.

Bags are written here with rosbags (Image, Odometry, Path, String, MarkerArray); play/record run over
real rclpy topics in-process and through the real `doe-ros` CLI in subprocesses.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from doe_ros.errors import UserError
from doe_ros.ros.bag_play import BagPlayer, PlayOptions
from doe_ros.ros.bag_record import BagRecorder
from doe_ros.ros.bagfile import read_messages, summarize

rclpy = pytest.importorskip("rclpy", reason="rclpy (ros-jazzy-rclpy wheels) not installed")

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
REPO = Path(__file__).resolve().parents[2]
_INF = QosTime(9223372036, 854775807)

SENSOR_QOS = Qos(QosHistory.KEEP_LAST, 5, QosReliability.BEST_EFFORT, QosDurability.VOLATILE, _INF, _INF,
                 QosLiveliness.AUTOMATIC, _INF, False)
RELIABLE_QOS = Qos(QosHistory.KEEP_LAST, 10, QosReliability.RELIABLE, QosDurability.VOLATILE, _INF, _INF,
                   QosLiveliness.AUTOMATIC, _INF, False)
LATCHED_QOS = RELIABLE_QOS._replace(durability=QosDurability.TRANSIENT_LOCAL)

TOPICS = {
    "/camera/front/image_raw": ("sensor_msgs/msg/Image", SENSOR_QOS),
    "/odom": ("nav_msgs/msg/Odometry", RELIABLE_QOS),
    "/doe/gt/description": ("std_msgs/msg/String", LATCHED_QOS),
    "/doe/gt/plan": ("nav_msgs/msg/Path", RELIABLE_QOS),
    "/doe/gt/objects": ("visualization_msgs/msg/MarkerArray", RELIABLE_QOS),
}
RELIABLE_TOPICS = [t for t, (_, q) in TOPICS.items() if q.reliability == QosReliability.RELIABLE]
T0_NS = 1_700_000_000_123_456_789


def _time(ns: int):
    return T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)


def _header(ns: int, frame: str):
    return T["std_msgs/msg/Header"](stamp=_time(ns), frame_id=frame)


def _pose(x: float, y: float):
    P, Q = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"]
    return T["geometry_msgs/msg/Pose"](position=P(x=x, y=y, z=0.0), orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0))


def _vec(x: float = 0.0):
    return T["geometry_msgs/msg/Vector3"](x=x, y=0.0, z=0.0)


def make_message(topic: str, i: int, ns: int, image_hw: tuple[int, int] = (48, 64)):
    """A distinct message number `i` for `topic`, stamped `ns`."""
    if topic == "/camera/front/image_raw":
        h, w = image_hw
        data = ((np.arange(h * w * 3) + i) % 251).astype(np.uint8)
        return T["sensor_msgs/msg/Image"](header=_header(ns, "camera_front"), height=h, width=w, encoding="rgb8",
                                          is_bigendian=0, step=w * 3, data=data)
    if topic == "/odom":
        cov = np.arange(36, dtype=np.float64) * 0.01
        pose = T["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(float(i), 0.5), covariance=cov)
        twist = T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=_vec(5.0 + i), angular=_vec()), covariance=cov)
        return T["nav_msgs/msg/Odometry"](header=_header(ns, "odom"), child_frame_id="base_link", pose=pose, twist=twist)
    if topic == "/doe/gt/description":
        return T["std_msgs/msg/String"](data=f"frame {i}: two cars ahead, keep lane")
    if topic == "/doe/gt/plan":
        poses = [T["geometry_msgs/msg/PoseStamped"](header=_header(ns + k * 500_000_000, "base_link"),
                                                     pose=_pose(2.5 * k, 0.1 * i)) for k in range(1, 7)]
        return T["nav_msgs/msg/Path"](header=_header(ns, "base_link"), poses=poses)
    if topic == "/doe/gt/objects":
        M = T["visualization_msgs/msg/Marker"]
        markers = [M(header=_header(ns, "base_link"), ns="agents", id=k, type=M.CUBE, action=M.ADD,
                     pose=_pose(10.0 * k, 3.5), scale=T["geometry_msgs/msg/Vector3"](x=4.5, y=1.8, z=1.5),
                     color=T["std_msgs/msg/ColorRGBA"](r=1.0, g=0.0, b=0.0, a=1.0),
                     lifetime=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0), frame_locked=False,
                     points=[], colors=[], texture_resource="",
                     texture=T["sensor_msgs/msg/CompressedImage"](header=_header(0, ""), format="",
                                                                  data=np.zeros(0, np.uint8)),
                     uv_coordinates=[], text="", mesh_resource="",
                     mesh_file=T["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8)),
                     mesh_use_embedded_materials=False)
                   for k in range(i % 3 + 1)]
        return T["visualization_msgs/msg/MarkerArray"](markers=markers)
    raise KeyError(topic)


@dataclass
class WrittenBag:
    """What a test bag holds: path and, in log order, (topic, stamp ns, CDR bytes)."""

    path: Path
    messages: list[tuple[str, int, bytes]]

    def per_topic(self) -> dict[str, list[bytes]]:
        out: dict[str, list[bytes]] = {}
        for topic, _, data in self.messages:
            out.setdefault(topic, []).append(data)
        return out


def write_bag(path: Path, frames: int = 8, period_ns: int = 100_000_000, storage: str = "mcap",
              topics: list[str] | None = None, gap_ns: int = 20_000_000) -> WrittenBag:
    """`frames` frames, `period_ns` apart; within a frame the topics follow each other `gap_ns` apart."""
    topics = topics or list(TOPICS)
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
    written = []
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns = {t: w.add_connection(t, TOPICS[t][0], typestore=TS, offered_qos_profiles=[TOPICS[t][1]]) for t in topics}
        for i in range(frames):
            for j, topic in enumerate(topics):
                ns = T0_NS + i * period_ns + j * gap_ns
                data = bytes(TS.serialize_cdr(make_message(topic, i, ns), TOPICS[topic][0]))
                w.write(conns[topic], ns, data)
                written.append((topic, ns, data))
    return WrittenBag(path, written)


def doe_ros(*args: str, timeout: float = 60, **kwargs) -> subprocess.CompletedProcess:
    """Run the real `doe-ros` CLI in a subprocess (inherits ROS_DOMAIN_ID from the test's env)."""
    env = dict(os.environ)
    return subprocess.run([sys.executable, "-m", "doe_ros.cli", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=timeout, **kwargs)


def popen_doe_ros(*args: str) -> subprocess.Popen:
    """Start the real `doe-ros` CLI in the background."""
    return subprocess.Popen([sys.executable, "-m", "doe_ros.cli", *args], cwd=REPO, env=dict(os.environ),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@contextmanager
def doe_ros_process(*args: str) -> Iterator[subprocess.Popen]:
    """`popen_doe_ros(*args)`, killed on leaving the block if it is still running."""
    proc = popen_doe_ros(*args)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


# --- in-process play/record helpers ------------------------------------------------------------------


def record_playback(ros, wait_for, bag: WrittenBag, out: Path, options: PlayOptions, storage: str = "mcap"):
    """Play `bag` in-process into an in-process recorder writing `out`; returns the player."""
    player = BagPlayer(bag.path, ros.node("player"), options).prepare()
    topics = sorted({t for t, _, _ in bag.messages})
    recorder = BagRecorder(ros.node("recorder"), out, topics, storage=storage).start()
    try:
        assert recorder.wait_ready(10), f"recorder never saw {recorder.missing}"
        # both sides matched, so not even the best-effort camera's first frame is lost to discovery
        assert wait_for(lambda: all(s.get_publisher_count() > 0 for s in recorder.subscriptions), 10)
        expected = len(bag.messages)
        player.start()
        assert player.wait(30) and player.error is None
        assert wait_for(lambda: sum(recorder.counts.values()) >= expected, 10), recorder.counts
    except BaseException:
        recorder.abort()
        raise
    recorder.stop()
    player.close()
    return player


def recorded(out: Path) -> list[tuple[str, int, bytes]]:
    return [(m.topic, m.timestamp, m.data) for m in read_messages(out)]


def assert_one_line_error(proc: subprocess.CompletedProcess, command: str, rc: int, *needles: str) -> str:
    """The CLI failed with `rc`, one line on stderr naming the problem, no traceback."""
    err = proc.stderr.strip()
    assert proc.returncode == rc, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout, proc.stderr
    if rc == 1:
        lines = [line for line in err.splitlines() if line.strip()]
        assert len(lines) == 1, err
        assert lines[0].startswith(f"doe-ros {command}: error: "), err
    for needle in needles:
        assert needle in err, err
    print(f"{command}: {err.splitlines()[-1]}")
    return err


# --- play -> record ----------------------------------------------------------------------------------

def test_play_record_round_trip_is_byte_identical_and_ordered(ros, wait_for, tmp_path):
    bag = write_bag(tmp_path / "in", frames=6)
    record_playback(ros, wait_for, bag, tmp_path / "out", PlayOptions(rate=2.0, match_timeout_s=10, match_all=True))

    got = recorded(tmp_path / "out")
    got_per_topic: dict[str, list[bytes]] = {}
    for topic, _, data in got:
        got_per_topic.setdefault(topic, []).append(data)
    assert got_per_topic == bag.per_topic()  # every message, byte-identical, in order per topic
    # receive stamps keep the cross-topic order too (messages are >= 10 ms apart at rate 2)
    assert [t for t, _, _ in got] == [t for t, _, _ in bag.messages]

    # the recorder stored its publishers' QoS, which the player took from the input bag
    topics = {t.name: t for t in summarize(tmp_path / "out").topics}
    for name, (msgtype, qos) in TOPICS.items():
        assert topics[name].msgtype == msgtype
        assert [(q.reliability, q.durability) for q in topics[name].qos] == [(qos.reliability, qos.durability)]


def test_played_intervals_follow_recorded_ones(ros, wait_for, tmp_path):
    rate = 2.0
    bag = write_bag(tmp_path / "in", frames=10, period_ns=100_000_000, storage="sqlite3",
                    topics=["/odom", "/doe/gt/plan"], gap_ns=30_000_000)
    record_playback(ros, wait_for, bag, tmp_path / "out", PlayOptions(rate=rate, match_timeout_s=10, match_all=True), storage="sqlite3")

    got = recorded(tmp_path / "out")
    assert [d for _, _, d in got] == [d for _, _, d in bag.messages]
    want = np.diff([ns for _, ns, _ in bag.messages]) / rate / 1e9
    have = np.diff([ns for _, ns, _ in got]) / 1e9
    err = np.abs(have - want)
    span = (got[-1][1] - got[0][1]) / 1e9 - (bag.messages[-1][1] - bag.messages[0][1]) / rate / 1e9
    print(f"interval error over {len(err)} intervals: mean {err.mean() * 1e3:.2f} ms, "
          f"max {err.max() * 1e3:.2f} ms; total span error {span * 1e3:.2f} ms")
    assert err.mean() < 0.05 and abs(span) < 0.25  # generous: a loaded, shared 2-core box


def test_play_options_topics_offset_loop_and_clock(ros, wait_for, tmp_path):
    from rclpy.qos import qos_profile_sensor_data
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import String

    bag = write_bag(tmp_path / "in", frames=5, period_ns=50_000_000, topics=["/doe/gt/description", "/odom"])
    node = ros.node("listener")
    strings: list[str] = []
    clocks: list[int] = []
    subs = [node.create_subscription(String, "/doe/gt/description", lambda m: strings.append(m.data), 10),
            node.create_subscription(Clock, "/clock", lambda m: clocks.append(m.clock.sec * 10**9 + m.clock.nanosec),
                                     qos_profile_sensor_data)]  # /clock is best effort
    seen: list[str] = []
    options = PlayOptions(topics=("/doe/gt/description",), start_offset_s=0.1, loop=True, clock=True,
                          clock_hz=100.0, rate=4.0, match_timeout_s=10)
    player_node = ros.node("player")
    node_waitables = list(player_node.waitables)  # the node's own (its /parameter_events publisher's)
    player = BagPlayer(bag.path, player_node, options, on_message=lambda m: seen.append(m.topic)).prepare()
    # nothing of the player's is in the spinning executor's wait set, so closing it mid-spin cannot race with it
    assert list(player_node.waitables) == node_waitables
    assert wait_for(lambda: all(s.get_publisher_count() > 0 for s in subs), 10)
    with player:
        assert wait_for(lambda: player.loops >= 2, 20)
    assert player.done.wait(5) and player.error is None
    print(f"{player.loops} loops, {len(strings)} strings, {len(clocks)} clock messages")
    assert set(seen) == {"/doe/gt/description"}
    # frames 2.. start at +0.1 s; in every loop
    assert strings[:3] == [f"frame {i}: two cars ahead, keep lane" for i in (2, 3, 4)]
    assert clocks and min(clocks) >= T0_NS + 100_000_000 and max(clocks) <= bag.messages[-1][1]


def test_cli_play_subprocess_into_recorder(ros, wait_for, tmp_path):
    bag = write_bag(tmp_path / "in", frames=4, topics=RELIABLE_TOPICS)
    recorder = BagRecorder(ros.node("recorder"), tmp_path / "out", RELIABLE_TOPICS)
    # The player only sees its own side of the match; --delay gives the recorder's side time to match
    # the player's writers (what DDS sends before that is lost even when reliable).
    with doe_ros_process("play", str(bag.path), "--rate", "4", "--wait-for-subscribers", "20", "--wait-for-all",
                         "--delay", "1") as proc:
        recorder.start()
        assert recorder.wait_ready(20), f"no publisher from `doe-ros play` for {recorder.missing}"
        stdout, stderr = proc.communicate(timeout=60)
        assert proc.returncode == 0, stderr
        assert f"played {len(bag.messages)} messages" in stdout
        assert wait_for(lambda: sum(recorder.counts.values()) >= len(bag.messages), 10), recorder.counts
    recorder.stop()
    got: dict[str, list[bytes]] = {}
    for topic, _, data in recorded(tmp_path / "out"):
        got.setdefault(topic, []).append(data)
    # Between processes DDS pads each payload to a multiple of 4 bytes and does not say so in the CDR
    # header (ros2 bag record stores the same padded bytes); everything else is byte-identical.
    want = {t: [d + b"\0" * (-len(d) % 4) for d in v] for t, v in bag.per_topic().items()}
    assert got == want


def test_cli_play_loop_stops_cleanly_on_sigterm(ros, wait_for, tmp_path):
    from std_msgs.msg import String

    bag = write_bag(tmp_path / "in", frames=3, period_ns=20_000_000, topics=["/doe/gt/description"])
    got: list[str] = []
    ros.node("listener").create_subscription(String, "/doe/gt/description", lambda m: got.append(m.data), 10)
    with doe_ros_process("play", str(bag.path), "--loop", "--rate", "2") as proc:
        assert wait_for(lambda: len(got) > 6 or proc.poll() is not None, 30), "no loop played"  # > 2 loops
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 0, stderr
    assert "played" in stdout and "Traceback" not in stderr and "terminate called" not in stderr


def test_stop_writes_messages_the_executor_has_not_delivered_yet(ros, wait_for, tmp_path):
    # The recorder's node is never spun: its subscription holds the messages until stop() takes them.
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import QoSProfile
    from std_msgs.msg import String

    pub = ros.node("talker").create_publisher(String, "/held", QoSProfile(depth=10))
    idle = Node("idle_recorder", context=ros.context)
    try:
        recorder = BagRecorder(idle, tmp_path / "held", ["/held"]).start()
        assert recorder.wait_ready(10), recorder.missing
        assert wait_for(lambda: pub.get_subscription_count() > 0, 10)
        for i in range(5):
            pub.publish(String(data=f"m{i}"))
        assert pub.wait_for_all_acked(rclpy.duration.Duration(seconds=10))
        assert recorder.stop() == {"/held": 5}
    finally:
        idle.destroy_node()
    assert [deserialize(m.data) for m in read_messages(tmp_path / "held")] == [f"m{i}" for i in range(5)]


def deserialize(data: bytes) -> str:
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import String

    return deserialize_message(data, String).data


def test_cli_record_subprocess_stops_cleanly_on_sigint(ros, wait_for, tmp_path):
    from rclpy.qos import DurabilityPolicy, QoSProfile
    from std_msgs.msg import String

    node = ros.node("talker")
    pub = node.create_publisher(String, "/chatter", QoSProfile(depth=10, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    out = tmp_path / "rec"
    with doe_ros_process("record", str(out), "/chatter", "--storage", "sqlite3", "--timeout", "20") as proc:
        assert wait_for(lambda: pub.get_subscription_count() > 0 or proc.poll() is not None, 20)
        assert proc.poll() is None, proc.communicate()
        sent = [f"hello {i}" for i in range(5)]
        for text in sent:
            pub.publish(String(data=text))
        assert pub.wait_for_all_acked(rclpy.duration.Duration(seconds=10))
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 0, stderr
    assert "terminate called" not in stderr
    assert "recorded 5 messages" in stdout, (stdout, stderr)
    s = summarize(out)
    assert s.storage == "sqlite3" and s.message_count == 5
    (topic,) = s.topics
    assert topic.msgtype == "std_msgs/msg/String"
    assert topic.qos[0].durability.name == "TRANSIENT_LOCAL"
    from rclpy.serialization import deserialize_message

    assert [deserialize_message(m.data, String).data for m in read_messages(out)] == sent
    meta = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9


def test_recorder_default_is_mcap_v9(ros, wait_for, tmp_path):
    from std_msgs.msg import String

    pub = ros.node("talker").create_publisher(String, "/x", 10)
    with BagRecorder(ros.node("recorder"), tmp_path / "b", ["x"]) as rec:
        assert rec.wait_ready(10)
        assert wait_for(lambda: pub.get_subscription_count() > 0, 10)
        pub.publish(String(data="one"))
        assert wait_for(lambda: rec.counts["/x"] == 1, 10)
    meta = yaml.safe_load((tmp_path / "b" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap"
    assert (tmp_path / "b" / "b.mcap").is_file()


# --- echo --------------------------------------------------------------------------------------------

def test_cli_echo_prints_a_published_path(ros, tmp_path):
    from rclpy.serialization import deserialize_message
    from nav_msgs.msg import Path as PathMsg

    bag = write_bag(tmp_path / "in", frames=1, topics=["/doe/gt/plan"])
    msg = deserialize_message(bag.messages[0][2], PathMsg)
    node = ros.node("planner")
    pub = node.create_publisher(PathMsg, "/x", 10)
    node.create_timer(0.05, lambda: pub.publish(msg))  # keeps publishing until echo got one
    proc = doe_ros("echo", "/x", "--once", "--timeout", "10", timeout=60)
    assert proc.returncode == 0, proc.stderr
    print(proc.stdout[:400])
    text, sep, rest = proc.stdout.partition("\n---\n")
    assert sep and rest.strip() == "", proc.stdout
    printed = yaml.safe_load(text)
    assert printed["header"]["frame_id"] == "base_link"
    assert printed["header"]["stamp"] == {"sec": T0_NS // 10**9, "nanosec": T0_NS % 10**9}
    assert len(printed["poses"]) == 6
    assert [p["pose"]["position"]["x"] for p in printed["poses"]] == [2.5 * k for k in range(1, 7)]
    assert "  stamp:\n    sec:" in text  # nested fields indented like ros2 topic echo


def test_echo_format_summarizes_big_arrays_and_selects_fields():
    from rclpy.serialization import deserialize_message
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import Image

    from doe_ros.ros.topic_echo import format_message, get_field

    img = deserialize_message(bytes(TS.serialize_cdr(make_message("/camera/front/image_raw", 0, T0_NS, (480, 640)),
                                                     "sensor_msgs/msg/Image")), Image)
    text = format_message(img)
    assert "data: <921600 bytes>" in text and "encoding: rgb8" in text and len(text) < 400, text
    odom = deserialize_message(bytes(TS.serialize_cdr(make_message("/odom", 3, T0_NS), "nav_msgs/msg/Odometry")), Odometry)
    tree = yaml.safe_load(format_message(odom))
    assert tree["pose"]["covariance"] == pytest.approx(list(np.arange(36) * 0.01))  # 36 values: printed in full
    assert format_message(get_field(odom, "pose.pose.position.x")) == "3.0"
    with pytest.raises(UserError, match="no field 'nope'.*expected one of: header, child_frame_id, pose, twist"):
        get_field(odom, "nope")


# --- info --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_cli_info_counts(tmp_path, storage):
    bag = write_bag(tmp_path / "bag", frames=3, storage=storage)
    proc = doe_ros("info", str(bag.path))
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    print(out)
    assert f"Messages:          {len(bag.messages)}" in out
    assert f"Storage id:        {storage}" in out
    for topic, (msgtype, _) in TOPICS.items():
        assert f"Topic: {topic} | Type: {msgtype} | Count: 3 | Serialization Format: cdr" in out
    assert "QoS: best_effort, volatile, keep_last(5)" in out
    duration_ns = bag.messages[-1][1] - bag.messages[0][1]
    assert f"Duration:          {duration_ns / 1e9:.3f}s" in out
    assert f"({T0_NS // 10**9}.{T0_NS % 10**9:09d})" in out and "UTC" in out


# --- bad input ---------------------------------------------------------------------------------------

def _truncated_bag(tmp_path: Path) -> Path:
    bag = write_bag(tmp_path / "trunc", frames=2)
    mcap = bag.path / "trunc.mcap"
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    return bag.path


def _unknown_storage_bag(tmp_path: Path) -> Path:
    bag = write_bag(tmp_path / "weird", frames=1)
    meta = bag.path / "metadata.yaml"
    meta.write_text(meta.read_text().replace("storage_identifier: mcap", "storage_identifier: rosbag_v1"))
    return bag.path


@pytest.mark.parametrize("command,make,needles", [
    ("info", lambda p: p / "missing", ["does not exist", "expected a rosbag2 folder"]),
    ("play", lambda p: p / "missing", ["does not exist"]),
    ("info", lambda p: p, ["has no metadata.yaml", "not a rosbag2 bag"]),
    ("info", _truncated_bag, ["cannot read bag", "trunc", "truncated"]),
    ("play", _truncated_bag, ["truncated"]),
    ("info", _unknown_storage_bag, ["'rosbag_v1' not supported", "expected storage 'mcap' or 'sqlite3'"]),
])
def test_cli_bad_bag_input(tmp_path, domain_id, command, make, needles):
    proc = doe_ros(command, str(make(tmp_path)))
    assert_one_line_error(proc, command, 1, *needles)


def test_cli_bad_play_topic_and_offset(tmp_path, domain_id):
    bag = write_bag(tmp_path / "b", frames=2, topics=["/odom"])
    assert_one_line_error(doe_ros("play", str(bag.path), "--topics", "/nope"), "play", 1, "has no topic /nope", "/odom")
    assert_one_line_error(doe_ros("play", str(bag.path), "--start-offset", "9"), "play", 1, "past the end")


def test_cli_usage_errors_exit_2(tmp_path, domain_id):
    assert_one_line_error(doe_ros("record", str(tmp_path / "o"), "/x", "--storage", "rosbag_v1"), "record", 2,
                          "invalid choice: 'rosbag_v1'")
    assert_one_line_error(doe_ros("play", str(tmp_path), "--rate", "0"), "play", 2, "is not > 0")
    assert not (tmp_path / "o").exists()


def test_cli_record_existing_output_is_refused(tmp_path, domain_id):
    (tmp_path / "o").mkdir()
    assert_one_line_error(doe_ros("record", str(tmp_path / "o"), "/x"), "record", 1, "exists already")


def test_cli_echo_and_record_time_out_on_unpublished_topic(tmp_path, domain_id):
    echo = popen_doe_ros("echo", "/nobody", "--timeout", "2")
    record = doe_ros("record", str(tmp_path / "never"), "/nobody", "/nobody2", "--timeout", "2")
    echo_out, echo_err = echo.communicate(timeout=60)
    assert_one_line_error(subprocess.CompletedProcess(echo.args, echo.returncode, echo_out, echo_err), "echo", 1,
                          "/nobody has no publisher within 2 s")
    assert_one_line_error(record, "record", 1, "no publisher for /nobody, /nobody2 within 2 s", "was removed")
    assert not (tmp_path / "never").exists()  # no half-written bag left behind


# --- env and msgtypes ---

def test_prepare_ros_environment_adds_the_prefix_once(monkeypatch):
    from doe_ros.ros.env import prepare_ros_environment

    assert (Path(sys.prefix) / "share" / "ament_index").is_dir()  # the wheels' environment
    monkeypatch.setenv("AMENT_PREFIX_PATH", "/opt/overlay")
    prepare_ros_environment()
    prepare_ros_environment()
    assert os.environ["AMENT_PREFIX_PATH"] == f"/opt/overlay{os.pathsep}{sys.prefix}"
    monkeypatch.delenv("AMENT_PREFIX_PATH")
    prepare_ros_environment()
    assert os.environ["AMENT_PREFIX_PATH"] == sys.prefix


# --- msgtypes ----------------------------------------------------------------------------------------

def test_qos_conversions_and_recorder_rule():
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from doe_ros.ros.msgtypes import from_rclpy_qos, playback_qos, subscription_qos, to_rclpy_qos

    profile = to_rclpy_qos(SENSOR_QOS)
    assert profile.reliability == ReliabilityPolicy.BEST_EFFORT and profile.depth == 5
    assert from_rclpy_qos(profile) == SENSOR_QOS
    assert playback_qos([]).reliability == ReliabilityPolicy.RELIABLE
    assert playback_qos([SENSOR_QOS]).reliability == ReliabilityPolicy.BEST_EFFORT
    mixed = playback_qos([SENSOR_QOS, LATCHED_QOS])
    assert (mixed.reliability, mixed.durability) == (ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE)
    reliable, latched = QoSProfile(depth=1), QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    best_effort = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
    assert subscription_qos([reliable, best_effort]).reliability == ReliabilityPolicy.BEST_EFFORT
    assert subscription_qos([reliable]).reliability == ReliabilityPolicy.RELIABLE
    assert subscription_qos([latched, latched]).durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert subscription_qos([latched, reliable]).durability == DurabilityPolicy.VOLATILE


def test_message_class_and_definitions(tmp_path, monkeypatch):
    from nav_msgs.msg import Path as PathMsg

    from doe_ros.ros.msgtypes import MessageDefinitions, message_class

    assert message_class("nav_msgs/msg/Path") is PathMsg and message_class("nav_msgs/Path") is PathMsg
    with pytest.raises(UserError, match="cannot import Python module 'no_such_pkg.msg'"):
        message_class("no_such_pkg/msg/Thing")
    with pytest.raises(UserError, match="has no message 'Nope'"):
        message_class("std_msgs/msg/Nope")
    defs = MessageDefinitions()
    msgdef, digest = defs.get("nav_msgs/msg/Path")
    assert digest.startswith("RIHS01_") and "geometry_msgs/PoseStamped" in msgdef
    # a type rosbags does not know is read from an installed package's share/<pkg>/msg/*.msg
    share = tmp_path / "share"
    (share / "demo_pkg" / "msg").mkdir(parents=True)
    (share / "demo_pkg" / "msg" / "Thing.msg").write_text("std_msgs/Header header\ndemo_pkg/Part part\n")
    (share / "demo_pkg" / "msg" / "Part.msg").write_text("float64 value\n")
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(tmp_path))
    msgdef, digest = defs.get("demo_pkg/msg/Thing")
    assert "MSG: demo_pkg/Part" in msgdef and digest.startswith("RIHS01_")
    with pytest.raises(UserError, match="no message definition for 'demo_pkg/msg/Missing'"):
        defs.get("demo_pkg/msg/Missing")
