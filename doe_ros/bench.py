"""`doe-ros bench NAME [ARGS...]`: run one of the benchmarks in bench/ (they print and write JSON).

NAME is model (decoder vs transformers), nodes (live node latency), world (episode generation) or eval
(evaluation throughput); `all` runs each with its defaults. Arguments after NAME go to the benchmark
(`doe-ros bench model --json out.json`). Benchmarks are never timed tests: they report, they do not assert.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from doe_ros.errors import UserError
from doe_ros.resources import find_resource

BENCHMARKS = ("model", "nodes", "world", "eval")


def bench_script(name: str) -> Path:
    """The script of benchmark `name` in the checkout's or the install's bench/ folder."""
    folder = find_resource("bench")
    script = folder / f"bench_{name}.py" if folder else None
    if script is None or not script.is_file():
        raise UserError(f"benchmark script bench_{name}.py not found (looked in the checkout and share/doe_ros/bench)")
    return script


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", choices=(*BENCHMARKS, "all"), help="which benchmark")
    parser.add_argument("args", nargs=argparse.REMAINDER, help="arguments passed to the benchmark (see its --help)")


def run(args: argparse.Namespace) -> int:
    names = BENCHMARKS if args.name == "all" else (args.name,)
    if args.name == "all" and args.args:
        raise UserError("`doe-ros bench all` takes no benchmark arguments; run one benchmark to pass them")
    worst = 0
    for name in names:
        print(f"== doe-ros bench {name}", file=sys.stderr, flush=True)
        worst = max(worst, subprocess.call([sys.executable, str(bench_script(name)), *args.args]))
    return worst
