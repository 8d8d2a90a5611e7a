"""A 30 Hz camera for 60 s into the in-process bringup at the model's natural speed: frames are dropped
and counted, never queued; memory stays flat after warm-up (bench/bench_nodes.py reports the same at the
built-in size)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="rclpy (ros-jazzy-rclpy wheels) not installed")

from rclpy.parameter import Parameter  # noqa: E402

from doe_ros.model.config import DoeConfig  # noqa: E402
from doe_ros.model.world_model import DoeWorldModel  # noqa: E402

NS = 1_000_000_000
RATE_HZ = 30.0
WARMUP_S = 3.0
MEASURE_S = 57.0  # + the warm-up: the 60 s
IMAGE_HW = (180, 320)


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory) -> Path:
    return DoeWorldModel.random_init(DoeConfig.tiny(), seed=0).save_pretrained(tmp_path_factory.mktemp("m") / "tiny")


def rss_bytes() -> int:
    """Resident set size of this process (Linux /proc)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096


class Camera30Hz:
    """Publishes distinct rgb8 frames at RATE_HZ from a thread, stamped with a simulated camera clock."""

    def __init__(self, node, topic: str = "/camera/front/image_raw"):
        from doe_ros.ros.camera_node import CAMERA_QOS

        from sensor_msgs.msg import Image

        self.pub = node.create_publisher(Image, topic, CAMERA_QOS)
        self.stop = threading.Event()
        self.published: list[int] = []  # stamps
        rng = np.random.default_rng(0)
        self._frames = [rng.integers(0, 256, (*IMAGE_HW, 3), dtype=np.uint8) for _ in range(8)]
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        from doe_ros.ros.convert import ns_to_time
        from doe_ros.ros.image_conv import rgb_to_image

        period = 1.0 / RATE_HZ
        start = time.monotonic()
        i = 0
        while not self.stop.is_set():
            stamp = 1000 * NS + int(i * NS / RATE_HZ)
            self.pub.publish(rgb_to_image(self._frames[i % len(self._frames)], ns_to_time(stamp), "camera_front"))
            self.published.append(stamp)
            i += 1
            self.stop.wait(max(0.0, start + i * period - time.monotonic()))  # fixed-rate schedule

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self.stop.set()
        self._thread.join(5)


def test_30hz_camera_drops_frames_without_queueing_or_leaking(ros, wait_for, model_dir):
    from nav_msgs.msg import Path as PathMsg

    from doe_ros.ros.bringup import create_nodes
    from doe_ros.ros.camera_node import OUTPUT_QOS

    nodes = create_nodes(context=ros.context, parameter_overrides=[
        Parameter("model_path", value=str(model_dir)), Parameter("horizon", value=1)])
    for node in nodes:
        ros.add(node)
    harness = ros.node("camera")
    plans: list[int] = []
    harness.create_subscription(PathMsg, "/doe/plan", lambda m: plans.append(m.header.stamp.sec * NS + m.header.stamp.nanosec), OUTPUT_QOS)
    camera = Camera30Hz(harness)
    assert wait_for(lambda: camera.pub.get_subscription_count() == 3, 10)
    camera.start()
    try:
        # warm-up: every node produced an output (model paths, caches and buffers allocated)
        assert wait_for(lambda: all(n.counters.snapshot()["processed"] >= 1 for n in nodes), 120)
        warm = threading.Event()
        warm.wait(WARMUP_S)
        rss0 = rss_bytes()
        processed0 = [n.counters.snapshot()["processed"] for n in nodes]
        done = threading.Event()
        done.wait(MEASURE_S)
        rss1 = rss_bytes()
    finally:
        camera.close()
    last_published = camera.published[-1]
    assert wait_for(lambda: all(n.counters.snapshot()["received"] == n.counters.snapshot()["dropped"]
                                + n.counters.snapshot()["processed"] for n in nodes), 120)

    for node, before in zip(nodes, processed0):
        c = node.counters.snapshot()
        assert c["rejected"] == 0 and c["errors"] == 0, c
        assert c["received"] >= 0.5 * len(camera.published), (node.get_name(), c, len(camera.published))  # best effort
        assert c["dropped"] > c["processed"] > before, (node.get_name(), c)  # slow model: most frames dropped
        p50, p95 = node.latency.percentiles()
        print(f"overload {node.get_name()}: received {c['received']} processed {c['processed']} dropped "
              f"{c['dropped']} | latency p50 {p50 * 1e3:.0f} ms p95 {p95 * 1e3:.0f} ms")
        # receipt -> publish: the inference time of one frame (plus a wait for the shared model), never a queue
        assert 0 < p50 <= p95 < 30.0
    # latest-frame slot: the last plan is for one of the newest frames, not for a stale queued one (a queue
    # would lag ~(1 - outputs/frames) * 10 s = ~9 s behind by now and keep growing)
    lag_bound = max(4.0, 2 * max(n.latency.percentiles()[1] for n in nodes) + 1.0)
    assert plans[-1] >= last_published - int(lag_bound * NS)
    # the nodes of one process join each other's frames instead of each computing its own
    shared = nodes[0].session.snapshot()
    assert shared["shared_frames"] > 0 and shared["describe_hits"] > 0, shared
    growth = (rss1 - rss0) / rss0
    print(f"overload RSS {rss0 / 2**20:.0f} -> {rss1 / 2**20:.0f} MiB ({growth:+.1%}) over {MEASURE_S:.0f} s")
    assert growth < 0.05, f"RSS grew {growth:.1%} ({rss0 / 2**20:.0f} -> {rss1 / 2**20:.0f} MiB)"
