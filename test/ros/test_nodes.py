"""perception / planner / predictor on real topics: a bag (written here with rosbags) replayed into the
in-process bringup and recorded with BagRecorder, the three nodes as separate processes, the demo, and
one-line errors for a missing or corrupt checkpoint."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("rclpy", reason="rclpy (ros-jazzy-rclpy wheels) not installed")

from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime  # noqa: E402
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from doe_ros.model.config import DoeConfig  # noqa: E402
from doe_ros.model.transformer import auto_decode_weights, auto_prefill_dtype, form_name  # noqa: E402
from doe_ros.model.world_model import DoeWorldModel  # noqa: E402

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
REPO = Path(__file__).resolve().parents[2]
NS = 1_000_000_000
T0 = 1_700_000_000 * NS
FRAME_NS = NS // 2  # 2 Hz camera, as DESIGN.md
ODOM_NS = NS // 10
SPEED = 4.0  # m/s straight ahead along +x of odom
IMAGE_HW = (48, 80)
_Z = QosTime(0, 0)
SENSOR_QOS = Qos(QosHistory.KEEP_LAST, 5, QosReliability.BEST_EFFORT, QosDurability.VOLATILE, _Z, _Z,
                 QosLiveliness.AUTOMATIC, _Z, False)
RELIABLE_QOS = Qos(QosHistory.KEEP_LAST, 10, QosReliability.RELIABLE, QosDurability.VOLATILE, _Z, _Z,
                   QosLiveliness.AUTOMATIC, _Z, False)
OUTPUTS = ["/doe/description", "/doe/plan", "/doe/plan_markers", "/doe/imagined/image", "/diagnostics"]
NODE_TIMEOUT = 120.0


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory) -> Path:
    """A real (untrained) tiny checkpoint, loaded by path like a user would."""
    return DoeWorldModel.random_init(DoeConfig.tiny(), seed=0).save_pretrained(tmp_path_factory.mktemp("m") / "tiny")


def _time(ns: int):
    return T["builtin_interfaces/msg/Time"](sec=ns // NS, nanosec=ns % NS)


def _header(ns: int, frame: str):
    return T["std_msgs/msg/Header"](stamp=_time(ns), frame_id=frame)


def _odometry(ns: int):
    x = SPEED * (ns - T0) / NS
    P, Q, V = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"], T["geometry_msgs/msg/Vector3"]
    pose = T["geometry_msgs/msg/Pose"](position=P(x=x, y=0.0, z=0.0), orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0))
    twist = T["geometry_msgs/msg/Twist"](linear=V(x=SPEED, y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=0.0))
    return T["nav_msgs/msg/Odometry"](
        header=_header(ns, "odom"), child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)))


def _image(i: int, ns: int):
    h, w = IMAGE_HW
    rgb = np.random.default_rng(i).integers(0, 256, (h, w, 3), dtype=np.uint8)
    return T["sensor_msgs/msg/Image"](header=_header(ns, "camera_front"), height=h, width=w, encoding="rgb8",
                                     is_bigendian=0, step=w * 3, data=rgb.reshape(-1))


def write_bag(path: Path, frames: int) -> list[int]:
    """An MCAP bag (metadata v9) with `frames` 2 Hz camera images and 10 Hz odometry; the image stamps."""
    stamps = [T0 + i * FRAME_NS for i in range(frames)]
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        cam = w.add_connection("/camera/front/image_raw", "sensor_msgs/msg/Image", typestore=TS,
                               offered_qos_profiles=[SENSOR_QOS])
        odom = w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=TS, offered_qos_profiles=[RELIABLE_QOS])
        end = stamps[-1]
        odom_stamps = list(range(T0, end + 1, ODOM_NS))
        events = sorted([(t, 0, None) for t in odom_stamps] + [(t, 1, i) for i, t in enumerate(stamps)])
        for t, kind, i in events:
            if kind == 0:
                w.write(odom, t, TS.serialize_cdr(_odometry(t), "nav_msgs/msg/Odometry"))
            else:
                w.write(cam, t, TS.serialize_cdr(_image(i, t), "sensor_msgs/msg/Image"))
    return stamps


class Collector:
    """Subscriptions on the outputs, keeping every message (rclpy objects)."""

    def __init__(self, node):
        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import Path as PathMsg
        from sensor_msgs.msg import Image
        from std_msgs.msg import String

        from doe_ros.ros.camera_node import OUTPUT_QOS

        self.lock = threading.Lock()
        self.msgs: dict[str, list] = {"description": [], "plan": [], "imagined": [], "diagnostics": []}
        for key, cls, topic in [("description", String, "/doe/description"), ("plan", PathMsg, "/doe/plan"),
                                ("imagined", Image, "/doe/imagined/image"),
                                ("diagnostics", DiagnosticArray, "/diagnostics")]:
            node.create_subscription(cls, topic, self._keep(key), OUTPUT_QOS)

    def _keep(self, key):
        def callback(msg) -> None:
            with self.lock:
                self.msgs[key].append(msg)
        return callback

    def count(self, key: str) -> int:
        with self.lock:
            return len(self.msgs[key])

    def statuses(self) -> dict[str, dict[str, str]]:
        """Newest key/values per status name."""
        with self.lock:
            out = {}
            for array in self.msgs["diagnostics"]:
                for st in array.status:
                    out[st.name] = {"level": st.level, "hardware_id": st.hardware_id, **{kv.key: kv.value for kv in st.values}}
            return out


def _stamp(msg) -> int:
    return msg.header.stamp.sec * NS + msg.header.stamp.nanosec


def assert_outputs(col: Collector, stamps: list[int], horizon: int, plan_len: int = 6) -> None:
    """Each input frame: one description, one Path with the right stamps, `horizon` imagined frames."""
    with col.lock:
        descriptions, plans, imagined = list(col.msgs["description"]), list(col.msgs["plan"]), list(col.msgs["imagined"])
    assert len(descriptions) == len(stamps) and all(isinstance(d.data, str) for d in descriptions)
    assert [_stamp(p) for p in plans] == stamps
    for path in plans:
        assert path.header.frame_id == "base_link" and len(path.poses) == plan_len
        base = _stamp(path)
        assert [_stamp(p) for p in path.poses] == [base + k * FRAME_NS for k in range(1, plan_len + 1)]
        assert all(math.isfinite(p.pose.position.x) and p.header.frame_id == "base_link" for p in path.poses)
    assert [_stamp(m) for m in imagined] == [s + k * FRAME_NS for s in stamps for k in range(1, horizon + 1)]
    for m in imagined:
        assert (m.encoding, m.height, m.width, m.step, m.header.frame_id) == ("rgb8", 32, 64, 64 * 3, "camera_front")
        assert len(m.data) == 32 * 64 * 3


def test_bag_replay_into_inprocess_bringup_records_every_output(ros, wait_for, tmp_path, model_dir):
    from rclpy.parameter import Parameter
    from rclpy.serialization import deserialize_message
    from nav_msgs.msg import Path as PathMsg
    from sensor_msgs.msg import Image

    from std_msgs.msg import String

    from doe_ros.ros.bag_record import BagRecorder
    from doe_ros.ros.bagfile import read_messages
    from doe_ros.ros.bringup import create_nodes
    from doe_ros.ros.camera_node import OUTPUT_QOS
    from doe_ros.ros.demo import LockstepReplay

    frames = 4
    stamps = write_bag(tmp_path / "in", frames)
    nodes = create_nodes(context=ros.context, parameter_overrides=[
        Parameter("model_path", value=str(model_dir)), Parameter("horizon", value=1),
        Parameter("diagnostic_updater.period", value=0.5)])
    for node in nodes:
        ros.add(node)
    assert len({id(n.session) for n in nodes}) == 1  # one model for the process
    harness = ros.node("harness")
    col = Collector(harness)
    answers: list[str] = []
    harness.create_subscription(String, "/doe/answer", lambda m: answers.append(m.data), OUTPUT_QOS)
    questions = harness.create_publisher(String, "/doe/question", OUTPUT_QOS)
    assert wait_for(lambda: questions.get_subscription_count() == 1, 10)
    questions.publish(String(data="What is in front of the car?"))  # before any frame
    assert wait_for(lambda: len(answers) == 1, 30)
    assert answers[0].startswith("I cannot answer yet: no camera frame received yet")
    recorder = BagRecorder(harness, tmp_path / "out", OUTPUTS).start()
    assert recorder.wait_ready(15)
    replay = LockstepReplay(harness, tmp_path / "in")
    assert replay.wait_for_subscribers(3, timeout=10)
    assert wait_for(lambda: all(s.get_publisher_count() > 0 for s in recorder.subscriptions), 10)

    def handled(n: int) -> bool:
        return all(node.counters.snapshot()["processed"] >= n for node in nodes)

    assert replay.play(handled, timeout=NODE_TIMEOUT) == frames
    assert wait_for(lambda: col.count("imagined") >= frames and col.count("plan") >= frames, 10)
    assert_outputs(col, stamps, horizon=1)
    questions.publish(String(data="What is in front of the car?"))
    assert wait_for(lambda: len(answers) == 2, 60)
    assert isinstance(answers[1], str) and not answers[1].startswith("I cannot answer")
    assert nodes[0].session.snapshot()["answer_calls"] == 1

    # One shared session did each frame's work once: perception's description served the planner.
    shared = nodes[0].session.snapshot()
    assert (shared["frames"], shared["describe_calls"], shared["plan_calls"], shared["imagine_calls"]) == (frames,) * 4
    assert shared["describe_hits"] >= frames and shared["plan_hits"] >= frames
    assert shared["motion_odom"] >= frames - 1  # ego motion from /odom between frame stamps
    window = nodes[0].session.window(stamps[-1])
    np.testing.assert_allclose(window[-1].ego_motion, [SPEED * 0.5, 0.0, 0.0], atol=1e-6)

    assert wait_for(lambda: all(col.statuses().get(f"{n}: inference", {}).get("frames processed") == str(frames)
                                for n in ("perception", "planner", "predictor")), 10)
    status = col.statuses()["planner: inference"]
    assert status["level"] == b"\x00" and status["hardware_id"] == "tiny@cpu" and status["model"] == "tiny"
    assert float(status["latency p50 (ms)"]) > 0 and status["frames rejected"] == "0"
    # the weight forms "auto" picks for fp32 weights on this CPU, as the parameters name them
    auto = (auto_prefill_dtype("cpu", torch.float32), auto_decode_weights("cpu", torch.float32))
    assert (status["prefill_dtype in use"], status["decode_weights in use"]) == tuple(map(form_name, auto))

    counts = recorder.stop()
    assert counts["/doe/plan"] == frames and counts["/doe/imagined/image"] == frames
    recorded = list(read_messages(tmp_path / "out", ["/doe/plan", "/doe/imagined/image"]))
    plans = [deserialize_message(m.data, PathMsg) for m in recorded if m.topic == "/doe/plan"]
    assert [_stamp(p) for p in plans] == stamps
    images = [deserialize_message(m.data, Image) for m in recorded if m.topic == "/doe/imagined/image"]
    assert [_stamp(i) for i in images] == [s + FRAME_NS for s in stamps]


def test_planner_and_predictor_without_perception_every_n_and_frame_id(ros, wait_for, tmp_path, model_dir):
    from rclpy.parameter import Parameter

    from doe_ros.ros.bringup import create_nodes
    from doe_ros.ros.demo import LockstepReplay
    from doe_ros.ros.planner import PlannerNode
    from doe_ros.ros.predictor import PredictorNode

    frames = 4
    stamps = write_bag(tmp_path / "in", frames)
    nodes = create_nodes(context=ros.context, classes=(PlannerNode, PredictorNode), parameter_overrides=[
        Parameter("model_path", value=str(model_dir)), Parameter("plan_horizon", value=3),
        Parameter("every_n", value=2), Parameter("horizon", value=2), Parameter("camera_frame_id", value="cam_pred")])
    for node in nodes:
        ros.add(node)
    harness = ros.node("harness")
    col = Collector(harness)
    replay = LockstepReplay(harness, tmp_path / "in")
    assert replay.wait_for_subscribers(2, timeout=10)

    def handled(n: int) -> bool:
        return all(sum(node.counters.snapshot()[k] for k in ("processed", "skipped")) >= n for node in nodes)

    assert replay.play(handled, timeout=NODE_TIMEOUT) == frames
    assert wait_for(lambda: col.count("plan") == frames and col.count("imagined") == 4, 10)
    with col.lock:
        assert all(len(p.poses) == 3 for p in col.msgs["plan"])  # plan_horizon
        imagined = list(col.msgs["imagined"])
    # every_n=2: frames 0 and 2, two frames each (horizon), stamped +0.5 s and +1.0 s, the configured frame id
    assert [_stamp(m) for m in imagined] == [stamps[i] + k * FRAME_NS for i in (0, 2) for k in (1, 2)]
    assert {m.header.frame_id for m in imagined} == {"cam_pred"}
    assert nodes[1].counters.snapshot()["skipped"] == 2
    shared = nodes[0].session.snapshot()
    assert shared["plan_calls"] == frames and shared["describe_calls"] == frames  # without perception


def _node_process(name: str, model_dir: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", f"doe_ros.ros.{name}", "--ros-args", "-p", f"model_path:={model_dir}", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO,
        env=dict(os.environ, OMP_NUM_THREADS="1"))  # three processes share the cores


def test_a_node_alone_spins_single_threaded_and_several_share_a_multithreaded_executor(ros):
    """`ros2 run doe_ros planner` spins one node on a SingleThreadedExecutor (no callback of it blocks; less
    Python per event holding the model thread's GIL); bringup's nodes get a MultiThreadedExecutor."""
    from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor

    from doe_ros.ros.bringup import executor_threads, make_executor

    alone, shared = make_executor(1, ros.context), make_executor(3, ros.context)
    try:
        assert type(alone) is SingleThreadedExecutor
        assert isinstance(shared, MultiThreadedExecutor) and shared._executor._max_workers == executor_threads(3)
    finally:
        alone.shutdown()
        shared.shutdown()


def test_three_nodes_as_separate_processes(ros, wait_for, tmp_path, model_dir):
    from doe_ros.ros.demo import LockstepReplay

    frames = 2
    stamps = write_bag(tmp_path / "in", frames)
    procs = {name: _node_process(name, model_dir, "-p", "horizon:=1") for name in ("perception", "planner", "predictor")}
    try:
        harness = ros.node("harness")
        col = Collector(harness)
        replay = LockstepReplay(harness, tmp_path / "in")
        # each process subscribes to the camera once it loaded its own model
        assert replay.wait_for_subscribers(3, timeout=NODE_TIMEOUT), {n: p.poll() for n, p in procs.items()}
        assert wait_for(lambda: harness.count_publishers("/doe/imagined/image") == 1
                        and harness.count_publishers("/doe/plan") == 1
                        and harness.count_publishers("/doe/description") == 1, 20)

        def handled(n: int) -> bool:
            return col.count("description") >= n and col.count("plan") >= n and col.count("imagined") >= n

        assert replay.play(handled, timeout=NODE_TIMEOUT) == frames
        assert_outputs(col, stamps, horizon=1)
        assert wait_for(lambda: {"perception: inference", "planner: inference", "predictor: inference"}
                        <= set(col.statuses()), 10)
    finally:
        procs["perception"].send_signal(signal.SIGINT)
        procs["planner"].send_signal(signal.SIGTERM)
        procs["predictor"].send_signal(signal.SIGINT)
        results = {name: (p.wait(30), p.stdout.read()) for name, p in procs.items()}
    for name, (rc, out) in results.items():
        assert rc == 0, f"{name} exited {rc}:\n{out}"
        assert "terminate called" not in out and "Traceback" not in out, out


def _one_error_line(proc: subprocess.CompletedProcess, program: str, *needles: str) -> None:
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 1, proc.stderr
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"{program}: error: ")
    for needle in needles:
        assert needle in lines[0]


def test_missing_and_corrupt_checkpoint_exit_with_one_error_line(tmp_path, domain_id, model_dir):
    missing = tmp_path / "no_such_model"
    # the console script when installed (pip install -e .), as a user runs it
    script = Path(sys.executable).parent / "bringup"
    bringup = [str(script)] if script.exists() else [sys.executable, "-m", "doe_ros.ros.bringup"]
    proc = subprocess.run([*bringup, "--ros-args", "-p", f"model_path:={missing}"],
                          capture_output=True, text=True, timeout=60, cwd=REPO)
    _one_error_line(proc, "bringup", str(missing), "does not exist")

    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "config.json").write_text((model_dir / "config.json").read_text())
    (corrupt / "model.safetensors").write_bytes(b"not a safetensors file")
    proc = subprocess.run([sys.executable, "-m", "doe_ros.ros.planner", "--ros-args", "-p", f"model_path:={corrupt}"],
                          capture_output=True, text=True, timeout=60, cwd=REPO)
    _one_error_line(proc, "planner", str(corrupt))


def test_demo_replays_a_bag_records_outputs_and_draws_a_summary(tmp_path, domain_id, model_dir):
    frames = 2
    write_bag(tmp_path / "in.mcap", frames)
    out = tmp_path / "demo"
    env = dict(os.environ, MPLBACKEND="Agg")
    proc = subprocess.run([sys.executable, "-m", "doe_ros.cli", "demo", "--bag", str(tmp_path / "in.mcap"),
                           "--model", str(model_dir), "--out", str(out), "--horizon", "1"],
                          capture_output=True, text=True, timeout=NODE_TIMEOUT, cwd=REPO, env=env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    progress = [line for line in proc.stdout.splitlines() if line.startswith("[")]
    assert [line.split("]")[0] for line in progress] == [f"[{i}/{frames}" for i in range(1, frames + 1)]
    assert "plan end (" in progress[-1]
    assert (out / "summary.png").stat().st_size > 10_000
    from doe_ros.ros.bagfile import summarize

    topics = {t.name: t.count for t in summarize(out / "outputs").topics}
    assert topics["/doe/plan"] == frames and topics["/doe/description"] == frames
    assert topics["/doe/imagined/image"] == frames

    # a second run replaces the outputs of the first; a folder that is not the demo's own is refused
    again = subprocess.run([sys.executable, "-m", "doe_ros.cli", "demo", "--bag", str(tmp_path / "in.mcap"),
                            "--model", str(model_dir), "--out", str(out), "--horizon", "1", "--frames", "1"],
                           capture_output=True, text=True, timeout=NODE_TIMEOUT, cwd=REPO, env=env)
    assert again.returncode == 0 and "replacing the outputs of an earlier run" in again.stdout, again.stderr
    assert {t.name: t.count for t in summarize(out / "outputs").topics}["/doe/plan"] == 1
    (tmp_path / "other" / "outputs").mkdir(parents=True)
    refused = subprocess.run([sys.executable, "-m", "doe_ros.cli", "demo", "--bag", str(tmp_path / "in.mcap"),
                              "--model", str(model_dir), "--out", str(tmp_path / "other")],
                             capture_output=True, text=True, timeout=60, cwd=REPO, env=env)
    assert refused.returncode == 1 and "is not a bag of an earlier demo" in refused.stderr
