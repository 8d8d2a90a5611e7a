"""Show what a bag holds: storage, files, size, duration, time range, and per topic type, count and QoS.

Like `ros2 bag info`; reads with rosbags only (no ROS needed).
"""

from __future__ import annotations

import argparse
from datetime import datetime, timezone

from doe_ros.ros.bagfile import BagSummary, describe_qos, summarize
from doe_ros.ros.env import write_stdout


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`doe-ros info BAG`."""
    parser.add_argument("bag", help="bag folder (or .mcap/.db3 file)")


def _size(n: int) -> str:
    value = float(n)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if value < 1024 or unit == "GiB":
            return f"{value:.1f} {unit}" if unit != "B" else f"{n} B"
        value /= 1024
    raise AssertionError("unreachable")


def _stamp(ns: int) -> str:
    human = datetime.fromtimestamp(ns / 1e9, tz=timezone.utc).strftime("%b %d %Y %H:%M:%S.%f")[:-3]
    return f"{human} UTC ({ns // 10**9}.{ns % 10**9:09d})"


def format_summary(s: BagSummary) -> str:
    """The `info` text for a BagSummary."""
    lines = [
        f"Files:             {', '.join(f.name for f, _ in s.files)}",
        f"Bag size:          {_size(s.size_bytes)}",
        f"Storage id:        {s.storage}",
        f"Duration:          {s.duration_ns / 1e9:.3f}s",
        f"Start:             {_stamp(s.start_ns)}" if s.message_count else "Start:             -",
        f"End:               {_stamp(s.end_ns)}" if s.message_count else "End:               -",
        f"Messages:          {s.message_count}",
        f"Topics:            {len(s.topics)}",
        "Topic information:",
    ]
    for t in s.topics:
        qos = "; ".join(describe_qos(q) for q in t.qos) or "default (none recorded)"
        lines.append(
            f"  Topic: {t.name} | Type: {t.msgtype} | Count: {t.count} | "
            f"Serialization Format: {t.serialization_format} | QoS: {qos}"
        )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Print the summary of `args.bag`."""
    write_stdout(format_summary(summarize(args.bag)))
    return 0
