"""Replay a bundled bag through the live perception, planner and predictor nodes; print and save what they say.

All three nodes run in this process on one executor, sharing one model (like `bringup`). By default the
bag is played in lockstep: each camera frame is published once the nodes have answered the previous one,
so every frame gets a description, a plan and imagined frames whatever the model's speed; `--rate R`
plays it in real time x R instead (a slow model then drops frames, as on the vehicle). Every output
topic is recorded to the bag DIR/outputs, and DIR/summary.png shows input vs imagined frames and the
plans over the bag's odometry.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from doe_ros.errors import UserError
from doe_ros.resources import share_dirs

CAMERA_TOPIC = "/camera/front/image_raw"
ODOM_TOPIC = "/odom"
OUTPUT_TOPICS = ("/doe/description", "/doe/plan", "/doe/plan_markers", "/doe/imagined/image", "/diagnostics")
FRAME_TIMEOUT_S = 300.0  # longest wait for the nodes to answer one frame; the replay then goes on
RESEND_AFTER_S = 2.0  # a frame no node received by then was lost (best effort): publish it again
RESENDS = 3
RECORDER_READY_S = 15.0
SUMMARY_COLUMNS = 4  # frames shown in the summary picture
UNTRAINED_SEED = 0
UNTRAINED_FRAMES = 8  # default --frames with the untrained fallback model (~10-20 s a frame on a CPU)


def bundled_bags() -> list[Path]:
    """Bundled bags (rosbag2 folders): the checkout's bags/, else share/doe_ros/bags of the install."""
    found: list[Path] = []
    for base in share_dirs():
        found += sorted(p for p in (base / "bags").glob("*") if (p / "metadata.yaml").is_file())
    return found


def resolve_bag(arg: str | None) -> Path:
    """--bag, else the first bundled bag; UserError naming where it looked."""
    if arg:
        return Path(arg)
    bags = bundled_bags()
    if not bags:
        looked = ", ".join(str(base / "bags") for base in share_dirs()) or "no share folder found"
        raise UserError(f"no bundled bag found (looked in {looked}); pass --bag BAG")
    return bags[0]


def cache_dir() -> Path:
    """Where the demo keeps what it creates on first use ($XDG_CACHE_HOME/doe_ros)."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "doe_ros"


def resolve_model(arg: str | None) -> tuple[Path, bool]:
    """(checkpoint folder, untrained?): --model, else the built-in model, else a random-init one in the cache."""
    from doe_ros.ros.session import builtin_model_candidates

    if arg:
        return Path(arg), False
    for candidate in builtin_model_candidates():
        if candidate.is_dir():
            return candidate, False
    path = cache_dir() / "untrained_builtin"
    if not (path / "config.json").is_file():
        from doe_ros.model.config import DoeConfig
        from doe_ros.model.world_model import DoeWorldModel

        print(f"doe-ros demo: creating an untrained model in {path} (first use only)", flush=True)
        tmp = path.with_name(path.name + f".tmp{os.getpid()}")
        DoeWorldModel.random_init(DoeConfig.builtin(), seed=UNTRAINED_SEED).save_pretrained(tmp)
        tmp.rename(path)
    return path, True


@dataclass
class Outputs:
    """What the nodes published, as it arrives (filled by subscription callbacks)."""

    plans: dict[int, np.ndarray] = field(default_factory=dict)  # image stamp -> (p, 3)
    imagined: dict[int, list[np.ndarray]] = field(default_factory=dict)  # image stamp -> frames
    lock: threading.Lock = field(default_factory=threading.Lock)


def printable(text: str, limit: int = 100) -> str:
    """One line of model text for a terminal (control characters shown as '?')."""
    clean = "".join(c if c.isprintable() else "?" for c in text)
    return clean if len(clean) <= limit else clean[: limit - 3] + "..."


class LockstepReplay:
    """Publishes a bag's camera frames (and the odometry up to each frame) one at a time.

    `play(handled)` publishes frame i, then waits until `handled(i + 1)` is true before the next one.
    Messages are the bag's own CDR bytes, so the nodes see exactly what was recorded.
    """

    def __init__(self, node, bag: Path, camera_topic: str = CAMERA_TOPIC, odom_topic: str = ODOM_TOPIC,
                 max_frames: int = 0):
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        from doe_ros.ros.bagfile import read_messages
        from doe_ros.ros.msgtypes import message_class

        self.frames: list[tuple[int, bytes]] = []  # (log time, CDR)
        self.odom: list[tuple[int, bytes]] = []
        self.msgtype = ""
        for msg in read_messages(bag):
            if msg.topic == camera_topic:
                self.frames.append((msg.timestamp, msg.data))
                self.msgtype = msg.msgtype
            elif msg.topic == odom_topic:
                self.odom.append((msg.timestamp, msg.data))
        if not self.frames:
            raise UserError(f"bag {str(bag)!r} has no messages on {camera_topic}; expected sensor_msgs/Image frames")
        if max_frames:
            self.frames = self.frames[:max_frames]
        self.node = node
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._camera = node.create_publisher(message_class(self.msgtype), camera_topic, qos)
        self._odom = node.create_publisher(message_class("nav_msgs/msg/Odometry"), odom_topic, qos)
        self.stop = threading.Event()

    def wait_for_subscribers(self, count: int, timeout: float) -> bool:
        """Wait until `count` subscriptions (e.g. the nodes) matched the camera publisher."""
        deadline = time.monotonic() + timeout
        while self._camera.get_subscription_count() < count and time.monotonic() < deadline:
            self.stop.wait(0.02)
        return self._camera.get_subscription_count() >= count

    def play(self, handled: Callable[[int], bool], received: Callable[[int], bool] | None = None,
             timeout: float = FRAME_TIMEOUT_S) -> int:
        """Publish every frame in lockstep; returns how many frames the nodes handled in time.

        `handled(n)`: the nodes are done with n frames. `received(n)`, when given, says n frames arrived: a
        frame lost on the best-effort camera subscription is published again (a few times at most).
        """
        odom_i = 0
        done = 0
        for i, (stamp, data) in enumerate(self.frames):
            while odom_i < len(self.odom) and self.odom[odom_i][0] <= stamp:
                self._odom.publish(self.odom[odom_i][1])
                odom_i += 1
            for _ in range(RESENDS + 1):
                self._camera.publish(data)
                if received is None or self._wait(lambda: received(i + 1), RESEND_AFTER_S):
                    break
            self._wait(lambda: handled(i + 1), timeout)
            if self.stop.is_set():
                break
            done += int(handled(i + 1))
        return done

    def _wait(self, predicate: Callable[[], bool], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while not predicate() and time.monotonic() < deadline and not self.stop.is_set():
            self.stop.wait(0.01)
        return predicate()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`doe-ros demo [--bag B] [--model M] [--out DIR] [--rate R]`."""
    parser.add_argument("--bag", help="bag to replay (default: the first bundled bag)")
    parser.add_argument("--model", help="checkpoint folder (default: the built-in model)")
    parser.add_argument("--out", default="out/demo", help="output folder for the recorded bag and summary.png")
    parser.add_argument("--rate", type=float, default=0.0,
                        help="play in real time x RATE (frames are dropped when the model is slower); "
                             "0 (default) = lockstep, every frame answered")
    parser.add_argument("--horizon", type=int, default=2, help="imagined frames per camera frame (default 2)")
    parser.add_argument("--frames", type=int, default=0,
                        help=f"replay only the first N camera frames (0 = all; {UNTRAINED_FRAMES} with the untrained fallback)")


def run(args: argparse.Namespace) -> int:
    """The demo; returns the exit code."""
    from doe_ros.ros.bagfile import summarize
    from doe_ros.ros.env import prepare_ros_environment

    bag = resolve_bag(args.bag)
    summarize(bag)  # one clear error for a bad bag before anything starts
    out = Path(args.out)
    previous = out / "outputs"
    if previous.exists():
        if not (previous / "metadata.yaml").is_file():
            raise UserError(f"{previous} exists and is not a bag of an earlier demo; pass another --out")
        print(f"doe-ros demo: replacing the outputs of an earlier run in {previous}", flush=True)
        shutil.rmtree(previous)
    if args.rate < 0:
        raise UserError(f"--rate {args.rate} is negative; expected 0 (lockstep) or a speed factor > 0")
    if args.frames < 0 or not 1 <= args.horizon <= 12:
        raise UserError(f"--frames {args.frames} / --horizon {args.horizon}: expected frames >= 0 and 1 <= horizon <= 12")
    model, untrained = resolve_model(args.model)
    if untrained:
        print("doe-ros demo: NOTE: the built-in model is not installed; this runs an UNTRAINED random-init "
              f"model ({model}): descriptions, plans and imagined frames are noise. Pass --model CHECKPOINT.",
              flush=True)
        if args.frames == 0:  # an untrained model writes the longest texts: keep the default run short
            args.frames = UNTRAINED_FRAMES
            print(f"doe-ros demo: replaying the first {UNTRAINED_FRAMES} frames (--frames N to change)", flush=True)
    out.mkdir(parents=True, exist_ok=True)
    prepare_ros_environment()
    return _run_ros(bag, model, out, args)


def _run_ros(bag: Path, model: Path, out: Path, args: argparse.Namespace) -> int:
    import rclpy
    from nav_msgs.msg import Path as PathMsg
    from rclpy.context import Context
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions
    from sensor_msgs.msg import Image
    from visualization_msgs.msg import MarkerArray

    from doe_ros.ros.bag_play import BagPlayer, PlayOptions
    from doe_ros.ros.bag_record import BagRecorder
    from doe_ros.ros.bringup import create_nodes, executor_threads
    from doe_ros.ros.camera_node import OUTPUT_QOS
    from doe_ros.ros.convert import quaternion_to_yaw, time_to_ns
    from doe_ros.ros.env import SpinThread
    from doe_ros.ros.image_conv import compressed_to_rgb, image_to_rgb

    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)  # Ctrl-C: KeyboardInterrupt
    executor = MultiThreadedExecutor(num_threads=executor_threads(3) + 1, context=context)
    nodes = []
    demo = Node("doe_demo", context=context)
    executor.add_node(demo)

    spinner = SpinThread(executor, "demo-spin")
    recorder = None
    outputs = Outputs()
    code = 0
    try:
        print(f"doe-ros demo: loading model {model} ...", flush=True)
        nodes = create_nodes(context=context, parameter_overrides=[
            Parameter("model_path", value=str(model)), Parameter("horizon", value=int(args.horizon))])
        for node in nodes:
            executor.add_node(node)

        replay = LockstepReplay(demo, bag, max_frames=args.frames)
        frames = [_deserialize(data, replay.msgtype) for _, data in replay.frames]
        stamps = [time_to_ns(f.header.stamp) for f in frames]
        index = {stamp: i for i, stamp in enumerate(stamps)}
        t0 = time.monotonic()

        def on_plan(msg: PathMsg) -> None:
            plan = np.array([[p.pose.position.x, p.pose.position.y, quaternion_to_yaw(p.pose.orientation)] for p in msg.poses])
            with outputs.lock:
                outputs.plans[time_to_ns(msg.header.stamp)] = plan

        def on_markers(msg: MarkerArray) -> None:
            """The progress line: the planner's markers carry the frame stamp, the plan and the description."""
            line, text = msg.markers[0], msg.markers[1].text
            stamp = time_to_ns(line.header.stamp)
            end = f"({line.points[-1].x:+.1f}, {line.points[-1].y:+.1f}) m"
            print(f"[{index.get(stamp, -1) + 1}/{len(stamps)}] t={(stamp - stamps[0]) / 1e9:5.1f}s "
                  f"{time.monotonic() - t0:6.1f}s elapsed | plan end {end} | {printable(text)}", flush=True)

        step_ns = int(round(nodes[0].session.plan_dt_s * 1e9))
        # the predictor imagines at most one frame per waypoint of the plan
        horizon = min(int(args.horizon), int(nodes[0].session.model.config.horizon))
        group: list[np.ndarray] = []
        group_base = 0

        def on_imagined(msg: Image) -> None:
            # The predictor publishes a prediction's frames back to back, stamped +1..+horizon steps:
            # every `horizon` messages form one prediction for the input stamped one step before the first.
            nonlocal group_base
            if not group:
                group_base = time_to_ns(msg.header.stamp) - step_ns
            group.append(image_to_rgb(msg))
            if len(group) == horizon:
                with outputs.lock:
                    outputs.imagined[group_base] = list(group)
                group.clear()

        demo.create_subscription(PathMsg, "/doe/plan", on_plan, OUTPUT_QOS)
        demo.create_subscription(MarkerArray, "/doe/plan_markers", on_markers, OUTPUT_QOS)
        demo.create_subscription(Image, "/doe/imagined/image", on_imagined, OUTPUT_QOS)
        spinner.start()
        recorder = BagRecorder(demo, out / "outputs", list(OUTPUT_TOPICS)).start()
        if not recorder.wait_ready(RECORDER_READY_S):
            raise UserError(f"recorder did not find the output topics {recorder.missing} within {RECORDER_READY_S} s")
        replay.wait_for_subscribers(len(nodes), timeout=10.0)
        print(f"doe-ros demo: replaying {len(stamps)} frames of {bag}"
              + (f" at x{args.rate} real time" if args.rate > 0 else " in lockstep"), flush=True)

        def handled(n: int) -> bool:
            return all(frames_handled(node) >= n for node in nodes)

        def received(n: int) -> bool:
            return all(node.counters.snapshot()["received"] >= n for node in nodes)

        if args.rate > 0:
            BagPlayer(bag, demo, PlayOptions(rate=args.rate, topics=(CAMERA_TOPIC, ODOM_TOPIC))).play()
            deadline = time.monotonic() + FRAME_TIMEOUT_S
            while not all(node_idle(node) for node in nodes) and time.monotonic() < deadline:
                replay.stop.wait(0.05)
        else:
            try:
                replay.play(handled, received)
            except KeyboardInterrupt:  # keep what came so far: the bag is closed and the picture drawn
                print("doe-ros demo: interrupted; saving the outputs so far", flush=True)
                code = 130
        _wait_recorded(recorder, nodes, horizon)
        counts = recorder.stop()
        recorder = None
        _print_totals(nodes, counts)
        odom = [_odom_pose(data) for _, data in replay.odom]
        convert = image_to_rgb if replay.msgtype == "sensor_msgs/msg/Image" else compressed_to_rgb
        inputs = {stamp: convert(frame) for stamp, frame in zip(stamps, frames)}
        picture = save_summary(out / "summary.png", inputs, outputs, odom, title=f"{bag.name} - model {model.name}")
        print(f"doe-ros demo: outputs recorded to {out / 'outputs'}; summary picture {picture}", flush=True)
        return code
    finally:
        if recorder is not None:
            recorder.stop()
        spinner.stop()
        for node in nodes:
            node.destroy_node()
        demo.destroy_node()
        rclpy.try_shutdown(context=context)


def frames_handled(node) -> int:
    """Camera frames a node is done with (published, skipped, rejected or failed)."""
    c = node.counters.snapshot()
    return c["processed"] + c["skipped"] + c["rejected"] + c["errors"]


def node_idle(node) -> bool:
    """Every frame the node received is handled or was dropped."""
    c = node.counters.snapshot()
    return c["received"] == c["dropped"] + frames_handled(node)


def _deserialize(data: bytes, msgtype: str):
    from rclpy.serialization import deserialize_message

    from doe_ros.ros.msgtypes import message_class

    return deserialize_message(data, message_class(msgtype))


def _odom_pose(data: bytes) -> tuple[int, float, float, float]:
    from doe_ros.ros.convert import odometry_pose

    return odometry_pose(_deserialize(data, "nav_msgs/msg/Odometry"))


def _wait_recorded(recorder, nodes, horizon: int, timeout: float = 10.0) -> bool:
    """Wait until the recorder got every output the nodes published (delivery lags the publish call)."""
    perception, planner, predictor = (node.counters.snapshot()["processed"] for node in nodes)
    expected = {"/doe/description": perception, "/doe/plan": planner, "/doe/plan_markers": planner,
                "/doe/imagined/image": predictor * horizon}
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if all(recorder.counts.get(topic, 0) >= n for topic, n in expected.items()):
            return True
        threading.Event().wait(0.02)
    return False


def _print_totals(nodes, counts: dict[str, int]) -> None:
    for node in nodes:
        c = node.counters.snapshot()
        lat = node.latency.percentiles()
        lat_text = f"latency p50 {lat[0] * 1e3:.0f} ms p95 {lat[1] * 1e3:.0f} ms" if lat else "no output"
        print(f"  {node.get_name():10s} processed {c['processed']} dropped {c['dropped']} rejected {c['rejected']} "
              f"errors {c['errors']} | {lat_text}", flush=True)
    print("  recorded: " + ", ".join(f"{t} {n}" for t, n in counts.items()), flush=True)


def save_summary(path: Path, inputs: dict[int, np.ndarray], outputs: Outputs,
                 odom: list[tuple[int, float, float, float]], title: str) -> Path:
    """Input vs imagined frames (top) and a bird's-eye view of the plans over the odometry (bottom)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from doe_ros.ros.session import OdometryBuffer

    with outputs.lock:
        plans = dict(outputs.plans)
        imagined = {k: list(v) for k, v in outputs.imagined.items()}
    stamps = sorted(inputs)
    shown = [stamps[int(i)] for i in np.linspace(0, len(stamps) - 1, min(SUMMARY_COLUMNS, len(stamps)))] if stamps else []
    cols = max(1, len(shown))
    fig = plt.figure(figsize=(3.2 * cols, 9.0))
    grid = fig.add_gridspec(3, cols, height_ratios=[1, 1, 2.2])
    t0 = stamps[0] if stamps else 0
    for c, stamp in enumerate(shown):
        ax = fig.add_subplot(grid[0, c])
        ax.imshow(inputs[stamp])
        ax.set_title(f"input t={(stamp - t0) / 1e9:.1f}s", fontsize=9)
        ax.axis("off")
        ax = fig.add_subplot(grid[1, c])
        frames = imagined.get(stamp)
        if frames:
            ax.imshow(frames[0])
            ax.set_title(f"imagined t+0.5s ({len(frames)} frames)", fontsize=9)
        else:
            ax.text(0.5, 0.5, "no prediction", ha="center", va="center")
        ax.axis("off")
    ax = fig.add_subplot(grid[2, :])
    buffer = OdometryBuffer()
    for pose in odom:
        buffer.add(*pose)
    if odom:
        xy = np.array([[x, y] for _, x, y, _ in odom])
        ax.plot(xy[:, 0], xy[:, 1], "k-", lw=2, label="odometry (bag)")
    for i, (stamp, plan) in enumerate(sorted(plans.items())):
        pose = buffer.pose_at(stamp)
        if pose is None:
            pose = (0.0, 0.0, 0.0)  # no odometry: plans drawn in their own ego frame
        x0, y0, th = pose
        c, s = math.cos(th), math.sin(th)
        pts = np.vstack([[0.0, 0.0], plan[:, :2]])
        world = np.column_stack([x0 + c * pts[:, 0] - s * pts[:, 1], y0 + s * pts[:, 0] + c * pts[:, 1]])
        ax.plot(world[:, 0], world[:, 1], "-o", ms=2, lw=1, color="tab:green", alpha=0.6,
                label="plans (+3 s)" if i == 0 else None)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m, odom)")
    ax.set_ylabel("y (m, odom)")
    ax.grid(alpha=0.3)
    if odom or plans:
        ax.legend(loc="best", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
