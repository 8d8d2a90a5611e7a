"""Malformed camera input interleaved with valid frames: the nodes never die, warn (throttled, naming the
problem), count every bad frame as rejected in /diagnostics, and answer every valid frame."""

from __future__ import annotations

import array
import threading
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("rclpy", reason="rclpy (ros-jazzy-rclpy wheels) not installed")

from builtin_interfaces.msg import Time  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import CompressedImage, Image  # noqa: E402
from std_msgs.msg import Header  # noqa: E402

from doe_ros.model.config import DoeConfig  # noqa: E402
from doe_ros.model.world_model import DoeWorldModel  # noqa: E402
from doe_ros.ros.image_conv import array_to_image, rgb_to_compressed  # noqa: E402

NS = 1_000_000_000
T0 = 50 * NS


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory) -> Path:
    return DoeWorldModel.random_init(DoeConfig.tiny(), seed=0).save_pretrained(tmp_path_factory.mktemp("m") / "tiny")


def _t(ns: int) -> Time:
    return Time(sec=ns // NS, nanosec=ns % NS)


def _rgb(seed: int, h: int = 24, w: int = 40) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _raw(stamp: int, **fields) -> Image:
    """An rgb8 24x40 Image whose fields can be broken one at a time."""
    base = dict(height=24, width=40, encoding="rgb8", is_bigendian=0, step=120)
    base.update(fields)
    data = fields.pop("data", None)
    if data is None:
        data = bytes(base["step"] * base["height"])
    base["data"] = array.array("B", data)
    return Image(header=Header(stamp=_t(stamp), frame_id="camera_front"), **base)


def _compressed(stamp: int, data: bytes, fmt: str = "jpeg") -> CompressedImage:
    return CompressedImage(header=Header(stamp=_t(stamp), frame_id="camera_front"), format=fmt,
                           data=array.array("B", data))


def _jpeg() -> bytes:
    return bytes(rgb_to_compressed(_rgb(0), _t(0), "c").data)


def _png_with_size(w: int, h: int) -> bytes:
    png = bytearray(cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))[1].tobytes())
    png[16:24] = w.to_bytes(4, "big") + h.to_bytes(4, "big")
    return bytes(png)


# (ImageError kind, what the warning must name, message builder taking the stamp and the previous valid one)
MALFORMED: list[tuple[str, str, Callable[[int, int], object]]] = [
    ("unknown_encoding", "unsupported image encoding 'yuv422'", lambda s, p: _raw(s, encoding="yuv422")),
    ("unknown_encoding", "unsupported image encoding ''", lambda s, p: _raw(s, encoding="")),
    ("unknown_encoding", "unsupported image encoding '32FC1'", lambda s, p: _raw(s, encoding="32FC1", step=160)),
    ("unknown_encoding", "'bayer_rggb8'", lambda s, p: _raw(s, encoding="bayer_rggb8", step=40)),
    ("zero_size", "zero size (40x0)", lambda s, p: _raw(s, height=0, data=b"")),
    ("zero_size", "zero size (0x24)", lambda s, p: _raw(s, width=0, step=0, data=b"")),
    ("too_large", "too large (100000x100000)", lambda s, p: _raw(s, height=100_000, width=100_000, step=300_000, data=b"\x00")),
    ("step_too_small", "step 100 is smaller than width*channels*bytes = 120", lambda s, p: _raw(s, step=100)),
    ("step_unaligned", "step 81 is not a multiple", lambda s, p: _raw(s, encoding="mono16", step=81)),
    ("truncated", "truncated: 2000 bytes", lambda s, p: _raw(s, data=bytes(2000))),
    ("length_mismatch", "2885 bytes, expected step*height = 2880", lambda s, p: _raw(s, data=bytes(2885))),
    ("duplicate_stamp", "repeats the previous frame's stamp", lambda s, p: _raw(p, data=_rgb(1).tobytes())),
    ("stamp_backwards", "is older than the previous frame", lambda s, p: _raw(p - NS // 5, data=_rgb(1).tobytes())),
    ("empty", "compressed image has no data", lambda s, p: _compressed(s, b"")),
    ("corrupt", "starts with 47494638", lambda s, p: _compressed(s, b"GIF89a" + bytes(64))),
    ("unknown_format", "unsupported compressed format 'tiff'", lambda s, p: _compressed(s, _jpeg(), "tiff")),
    ("compressed_depth", "is a depth image", lambda s, p: _compressed(s, _jpeg(), "16UC1; compressedDepth png")),
    ("format_mismatch", "says png but the data is a jpeg stream", lambda s, p: _compressed(s, _jpeg(), "rgb8; png compressed rgb8")),
    ("corrupt", "corrupt jpeg header", lambda s, p: _compressed(s, _jpeg()[:6])),
    ("corrupt", "corrupt jpeg data", lambda s, p: _compressed(s, _jpeg()[:200])),
    ("too_large", "png image is too large (100000x100000)", lambda s, p: _compressed(s, _png_with_size(100_000, 100_000), "png")),
    ("corrupt", "corrupt png header", lambda s, p: _compressed(s, b"\x89PNG\r\n\x1a\n" + bytes(4), "png")),
    ("zero_size", "png image has zero size (0x0)", lambda s, p: _compressed(s, _png_with_size(0, 0), "png")),
]


def _valid(i: int, stamp: int):
    """Valid frames of several kinds: raw rgb8/bgr8-padded/mono16 big-endian/1x1, JPEG, PNG."""
    rgb = _rgb(100 + i)
    kind = i % 6
    if kind == 0:
        return array_to_image(rgb, "rgb8", _t(stamp), "camera_front")
    if kind == 1:
        msg = array_to_image(np.ascontiguousarray(rgb[:, :, ::-1]), "bgr8", _t(stamp), "camera_front")
        rows = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.step)
        msg.data = array.array("B", np.hstack([rows, np.zeros((msg.height, 8), np.uint8)]).tobytes())
        msg.step += 8
        return msg
    if kind == 2:
        return array_to_image(rgb[:, :, 0].astype(np.uint16) * 257, "mono16", _t(stamp), "camera_front", big_endian=True)
    if kind == 3:
        return array_to_image(rgb[:1, :1], "rgb8", _t(stamp), "camera_front")
    return rgb_to_compressed(rgb, _t(stamp), "camera_front", codec="jpeg" if kind == 4 else "png")


def test_malformed_frames_are_rejected_counted_and_warned_about(ros, wait_for, model_dir):
    from rcl_interfaces.msg import Log
    from diagnostic_msgs.msg import DiagnosticArray
    from std_msgs.msg import String
    from nav_msgs.msg import Path as PathMsg

    from doe_ros.ros.bringup import create_nodes
    from doe_ros.ros.camera_node import CAMERA_QOS, OUTPUT_QOS, WARN_EVERY_S
    from doe_ros.ros.perception import PerceptionNode
    from doe_ros.ros.planner import PlannerNode

    assert len(MALFORMED) >= 20
    nodes = create_nodes(context=ros.context, classes=(PerceptionNode, PlannerNode), parameter_overrides=[
        Parameter("model_path", value=str(model_dir)), Parameter("diagnostic_updater.period", value=0.2)])
    for node in nodes:
        ros.add(node)
    harness = ros.node("fuzzer")
    lock = threading.Lock()
    got: dict[str, list] = {"description": [], "plan": [], "rosout": [], "diag": []}

    def keep(key):
        def cb(msg):
            with lock:
                got[key].append(msg)
        return cb

    harness.create_subscription(String, "/doe/description", keep("description"), OUTPUT_QOS)
    harness.create_subscription(PathMsg, "/doe/plan", keep("plan"), OUTPUT_QOS)
    harness.create_subscription(Log, "/rosout", keep("rosout"), 100)
    harness.create_subscription(DiagnosticArray, "/diagnostics", keep("diag"), OUTPUT_QOS)
    image_pub = harness.create_publisher(Image, "/camera/front/image_raw", CAMERA_QOS)
    compressed_pub = harness.create_publisher(CompressedImage, "/camera/front/image_raw/compressed", CAMERA_QOS)
    assert wait_for(lambda: image_pub.get_subscription_count() == 2 and compressed_pub.get_subscription_count() == 2, 10)

    def handled(node) -> int:
        c = node.counters.snapshot()
        return c["processed"] + c["rejected"] + c["errors"]

    def send(msg) -> None:
        """Publish (again, if a best-effort sample got lost) until both nodes received it, then wait for both."""
        before = [(n.counters.snapshot()["received"], handled(n)) for n in nodes]
        pub = compressed_pub if isinstance(msg, CompressedImage) else image_pub
        for _ in range(5):
            pub.publish(msg)
            if wait_for(lambda: all(n.counters.snapshot()["received"] > r for n, (r, _) in zip(nodes, before)), 3):
                break
        assert wait_for(lambda: all(handled(n) > h for n, (_, h) in zip(nodes, before)), 120)

    stamp = T0
    valid = 0
    for i, (_, _, make) in enumerate(MALFORMED):
        if i % 3 == 0:  # a valid frame every third message
            send(_valid(valid, stamp))
            valid += 1
            stamp += NS // 2
        send(make(stamp, stamp - NS // 2))
    # The same problem again at once: counted, but not warned about again (throttled per kind).
    for _ in range(3):
        send(_raw(stamp, encoding="yuv422"))
    send(_valid(valid, stamp))
    valid += 1

    rejected = len(MALFORMED) + 3
    assert len({kind for kind, _, _ in MALFORMED}) >= 12
    for node in nodes:
        c = node.counters.snapshot()
        assert (c["processed"], c["rejected"], c["errors"]) == (valid, rejected, 0), (node.get_name(), c)
    assert wait_for(lambda: len(got["description"]) == valid and len(got["plan"]) == valid, 10)
    with lock:
        assert [p.header.stamp.sec * NS + p.header.stamp.nanosec for p in got["plan"]] == [
            T0 + k * NS // 2 for k in range(valid)]

    def warnings(node_name: str) -> list[tuple[float, str]]:
        with lock:
            return [(m.stamp.sec + m.stamp.nanosec * 1e-9, m.msg) for m in got["rosout"]
                    if m.name == node_name and m.level == Log.WARN]

    # Throttled per kind of problem: each kind is named at least once (its first frame), and no kind is
    # warned about twice within WARN_EVERY_S; the frames in between only count.
    first_of_kind = {kind: needle for kind, needle, _ in reversed(MALFORMED)}
    assert wait_for(lambda: all(sum(needle in t for _, t in warnings(n)) >= 1
                                for n in ("perception", "planner") for needle in first_of_kind.values()), 10)
    for node_name in ("perception", "planner"):
        texts = warnings(node_name)
        assert all("rejected camera frame" in t for _, t in texts), texts
        assert len(texts) < rejected  # throttled: fewer warnings than bad frames
        for kind in first_of_kind:
            stamps = sorted(t for t, text in texts if any(needle in text for k, needle, _ in MALFORMED if k == kind))
            assert all(b - a >= WARN_EVERY_S - 0.1 for a, b in zip(stamps, stamps[1:])), (node_name, kind, stamps)

    def status(name: str) -> dict[str, str]:
        with lock:
            for array_msg in reversed(got["diag"]):
                for st in array_msg.status:
                    if st.name == name:
                        return {"level": st.level, **{kv.key: kv.value for kv in st.values}}
        return {}

    assert wait_for(lambda: all(status(f"{n}: inference").get("frames rejected") == str(rejected)
                                and status(f"{n}: inference").get("frames processed") == str(valid)
                                for n in ("perception", "planner")), 10)
    with lock:
        levels = {st.level for a in got["diag"] for st in a.status if st.name == "perception: inference"}
    assert b"\x01" in levels  # WARN while bad frames arrived
    assert all(n.context.ok() for n in nodes)
