"""Print messages of a topic as YAML, like `ros2 topic echo` (any type: it is read from the graph).

Nested fields are indented, messages are separated by `---`, and long numeric or byte arrays (image
pixels, point clouds) are summarized as `<921600 bytes>` instead of being dumped.
"""

from __future__ import annotations

import argparse
import array
import queue
import sys
import time
from typing import Any

import numpy as np
import yaml

from doe_ros.errors import UserError
from doe_ros.ros.bag_record import normalize_topic, seconds

# Arrays of primitives longer than this are summarized (a 36-element covariance still prints in full).
MAX_INLINE_ARRAY = 64
ECHO_DEPTH = 10  # ros2 topic echo's queue
_POLL_S = 0.05


_ARRAY_KINDS = {"b": "bytes", "B": "bytes", "f": "float32", "d": "float64", "h": "int16", "H": "uint16",
                "i": "int32", "I": "uint32", "l": "int64", "L": "uint64", "q": "int64", "Q": "uint64"}


def _primitive_array_kind(value: Any) -> str | None:
    """'bytes', 'float64', ... when `value` is an array of primitives, else None."""
    if isinstance(value, array.array):
        return _ARRAY_KINDS.get(value.typecode, value.typecode)
    if isinstance(value, np.ndarray):
        return "bytes" if value.dtype.itemsize == 1 and value.dtype.kind in "iu" else str(value.dtype)
    if isinstance(value, (list, tuple)) and value and isinstance(value[0], (bytes, int, float, bool)):
        return "bytes" if isinstance(value[0], bytes) else type(value[0]).__name__  # byte[]: 1-byte bytes
    return None


def to_tree(value: Any, max_array: int = MAX_INLINE_ARRAY) -> Any:
    """An rclpy message (or field value) as plain dicts/lists/scalars, big arrays summarized."""
    if hasattr(value, "get_fields_and_field_types"):
        return {name: to_tree(getattr(value, name), max_array) for name in value.get_fields_and_field_types()}
    kind = _primitive_array_kind(value)
    if kind is not None:
        if len(value) > max_array:  # summarize before converting: an image is ~1e6 elements
            return f"<{len(value)} bytes>" if kind == "bytes" else f"<{len(value)} values of {kind}>"
        return [to_tree(v, max_array) for v in (value.tolist() if hasattr(value, "tolist") else value)]
    if isinstance(value, (list, tuple)):
        return [to_tree(v, max_array) for v in value]
    if isinstance(value, bytes):  # a `byte` field is a 1-byte bytes object
        return value[0] if len(value) == 1 else list(value)
    if isinstance(value, np.generic):
        return value.item()
    return value


def format_message(value: Any, max_array: int = MAX_INLINE_ARRAY) -> str:
    """YAML text of a message or field (no trailing newline)."""
    tree = to_tree(value, max_array)
    text = yaml.safe_dump(tree, default_flow_style=False, sort_keys=False, allow_unicode=True, width=10**9)
    if text.endswith("\n...\n"):  # a bare scalar gets YAML's document end marker
        text = text[: -len("\n...\n")]
    return text.rstrip("\n")


def get_field(msg: Any, path: str) -> Any:
    """`msg.a.b` for path 'a.b'; UserError naming the available fields when one does not exist."""
    value = msg
    for i, name in enumerate(path.split(".")):
        fields = list(value.get_fields_and_field_types()) if hasattr(value, "get_fields_and_field_types") else []
        if name not in fields:
            where = ".".join(path.split(".")[:i]) or type(msg).__name__
            raise UserError(
                f"no field {name!r} in {where} (field path {path!r}); expected one of: {', '.join(fields) or 'none'}"
            )
        value = getattr(value, name)
    return value


def wait_for_topic(node: Any, topic: str, deadline: float | None, stop: Any) -> tuple[str, list[Any]]:
    """Poll the graph until `topic` has a publisher: (type, publisher infos); None-deadline waits forever."""
    while not stop.is_set():
        types = dict(node.get_topic_names_and_types())
        publishers = node.get_publishers_info_by_topic(topic)
        if topic in types and publishers:
            if len(types[topic]) > 1:
                raise UserError(f"topic {topic} has several types ({', '.join(types[topic])}); expected one")
            return types[topic][0], publishers
        if deadline is not None and time.monotonic() > deadline:
            break
        stop.wait(_POLL_S)
    return "", []


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`doe-ros echo TOPIC [--once] [--field a.b] [--timeout S]`."""
    parser.add_argument("topic", help="topic to print, e.g. /doe/plan")
    parser.add_argument("--once", action="store_true", help="print one message and exit")
    parser.add_argument("--field", metavar="a.b", help="print only this field of each message")
    parser.add_argument("--timeout", type=seconds, metavar="S",
                        help="fail if no message arrived within S seconds (default: wait)")
    parser.add_argument("--full", action="store_true", help="print long arrays in full instead of a summary")


def run(args: argparse.Namespace) -> int:
    """Subscribe to `args.topic` with a QoS matching its publishers and print messages."""
    from doe_ros.ros.env import RosProcess, prepare_ros_environment, write_stdout

    prepare_ros_environment()  # before rclpy is imported
    from doe_ros.ros.msgtypes import message_class, subscription_qos

    topic = normalize_topic(args.topic)
    max_array = sys.maxsize if args.full else MAX_INLINE_ARRAY
    deadline = None if args.timeout is None else time.monotonic() + args.timeout
    with RosProcess("doe_ros_echo") as proc:
        msgtype, publishers = wait_for_topic(proc.node, topic, deadline, proc.stop)
        if proc.stop.is_set():
            return 0
        if not msgtype:
            raise UserError(
                f"topic {topic} has no publisher within {args.timeout:g} s; expected a running publisher on "
                "the same ROS_DOMAIN_ID (check the name and the domain)"
            )
        cls = message_class(msgtype)
        if args.field:
            get_field(cls(), args.field)  # a bad path fails now, not at the first message
        inbox: queue.Queue = queue.Queue()
        qos = subscription_qos([p.qos_profile for p in publishers], depth=ECHO_DEPTH)
        proc.node.create_subscription(cls, topic, inbox.put, qos)
        received = 0
        while not proc.stop.is_set():
            try:
                msg = inbox.get(timeout=_POLL_S)
            except queue.Empty:
                if received == 0 and deadline is not None and time.monotonic() > deadline:
                    raise UserError(f"no message on {topic} ({msgtype}) within {args.timeout:g} s") from None
                continue
            value = get_field(msg, args.field) if args.field else msg
            if not write_stdout(format_message(value, max_array) + "\n---"):
                break  # `doe-ros echo ... | head` closed the pipe
            received += 1
            if args.once:
                break
    return 0
