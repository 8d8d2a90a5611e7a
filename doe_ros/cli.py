"""The `doe-ros` command: a thin argparse front over the layers below.

Each sub-command lives in its own module exposing `add_arguments(parser)` and `run(args) -> int`; this
file only maps names to modules (imported lazily, so `doe-ros info` does not import torch).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from doe_ros.errors import run_reporting

# name -> (module implementing it, one-line help). Keep in step with DESIGN.md "The doe-ros command".
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("doe_ros.ros.demo", "replay a bundled bag through the live nodes; print and save what they say"),
    "world": ("doe_ros.data.generate", "generate built-in world episodes into bags or shards"),
    "train": ("doe_ros.train.cli", "train the image tokenizer and the world model (runs under torchrun)"),
    "play": ("doe_ros.ros.bag_play", "play a bag: publish its messages with the recorded timing and QoS"),
    "record": ("doe_ros.ros.bag_record", "record topics into a new bag (MCAP or sqlite3)"),
    "echo": ("doe_ros.ros.topic_echo", "print the messages of a topic as YAML"),
    "info": ("doe_ros.ros.bag_info", "show what a bag holds: storage, duration, topics, counts, QoS"),
    "replay": ("doe_ros.eval.replay", "rosbag replay evaluation: play a bag into the live nodes, score what they say"),
    "drive": ("doe_ros.eval.drive", "closed-loop driving in the built-in world: model vs expert vs constant velocity"),
    "eval": ("doe_ros.eval.dataset", "dataset-level metrics without ROS: planning, VQA, generated video"),
    "bench": ("doe_ros.bench", "latency and throughput benchmarks (model, nodes, world, eval); JSON output"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="doe-ros", description="Doe-1 driving world model tools.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module_name, help_text) in COMMANDS.items():
        module = importlib.import_module(module_name)
        cmd = sub.add_parser(name, help=help_text, description=(module.__doc__ or help_text).strip())
        module.add_arguments(cmd)
        cmd.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_reporting(f"doe-ros {args.command}", lambda: args._run(args))


if __name__ == "__main__":
    sys.exit(main())
