"""The node benchmark's camera process times each plan from its image's stamp (bench/bench_nodes.py)."""

from __future__ import annotations

import importlib
import threading
import time
from pathlib import Path

BENCH = Path(__file__).resolve().parents[2] / "bench"
DELAY_S = 0.05  # what the stand-in planner below takes per frame


def test_bench_camera_times_plans_from_the_image_stamp(ros, wait_for, monkeypatch):
    from nav_msgs.msg import Path as PathMsg
    from sensor_msgs.msg import Image

    from doe_ros.ros.camera_node import CAMERA_QOS, OUTPUT_QOS

    monkeypatch.syspath_prepend(str(BENCH))  # the camera's spawned process imports the module by name too
    bench_nodes = importlib.import_module("bench_nodes")

    # a stand-in planner: answers each image with a Path of the image's header, DELAY_S later
    relay = ros.node("relay")
    pub = relay.create_publisher(PathMsg, "/doe/plan", OUTPUT_QOS)
    pause = threading.Event()

    def on_image(msg) -> None:
        pause.wait(DELAY_S)
        plan = PathMsg()
        plan.header = msg.header
        pub.publish(plan)

    relay.create_subscription(Image, "/camera/front/image_raw", on_image, CAMERA_QOS)
    camera = bench_nodes.SyntheticCamera(10.0, (8, 8), None, subscribers=1)
    camera.process.start()
    try:
        assert camera.ready.wait(60)
        assert wait_for(lambda: pub.get_subscription_count() == 1, 30)
        t0 = time.monotonic()
        camera.go.set()
        pause.wait(3.0)
        t1 = time.monotonic()
    finally:
        camera.close()
    times = camera.plan_latencies(t0, t1)
    assert len(times) >= 10, times  # ~30 frames published, every one answered (best effort: most)
    # never less than the stand-in's delay (timed from just before the publish); the bound above is sanity only
    assert all(DELAY_S <= t < DELAY_S + 2.0 for t in times), times
    assert camera.plan_latencies(t1 + 10, t1 + 20) == []  # the window selects
