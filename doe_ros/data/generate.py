"""Generate built-in world episodes into rosbag2 bags (one folder per episode) or training shards.

Episode seeds are SEED, SEED+1, ... per scenario; outputs are named `<scenario>_<seed:06d>`. Training
splits refuse held-out seeds and leave out episodes in which the expert crashed (counted and reported).
Intersection episodes always run in a fresh worker process, because highway-env's intersection env
mutates IDMVehicle class attributes for every env created later in the same process.
"""

from __future__ import annotations

import argparse
import multiprocessing
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from doe_ros.data.schema import EpisodeData, episode_id_for, from_world
from doe_ros.data.splits import (
    EVAL_SPLITS,
    HELDOUT_SPLIT,
    SCENARIOS,
    SPLIT_NAMES,
    TRAIN_SPLIT,
    check_disjoint,
    check_heldout,
    is_eval_split,
)
from doe_ros.errors import UserError

FORMATS = ("bag", "shards")
ISOLATED_SCENARIOS = ("intersection",)  # scenarios whose env leaks class state into its process
IN_FLIGHT_PER_WORKER = 2  # tasks queued ahead per worker: keeps workers busy, bounds held results


@dataclass(frozen=True)
class Task:
    """One episode to generate (and, for bags, to write)."""

    scenario: str
    seed: int
    overrides: dict
    fmt: str
    out: str
    split: str
    compress: bool = True


@dataclass(frozen=True)
class TaskResult:
    """What a worker reports back; `episode` only for the shard format (bags are written by the worker)."""

    scenario: str
    seed: int
    frames: int
    expert_crashed: bool
    written: bool
    bytes: int
    seconds: float
    episode: EpisodeData | None = None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the `doe-ros world` options."""
    parser.add_argument("--scenario", nargs="+", required=True, metavar="S",
                        help=f"scenario(s): {', '.join(SCENARIOS)} or all")
    parser.add_argument("--episodes", type=int, default=1, help="episodes per scenario (default 1)")
    parser.add_argument("--seed", type=int, default=None,
                        help=f"first seed (default 0; {HELDOUT_SPLIT.first_seed} for --split heldout, "
                             f"{EVAL_SPLITS['val'].first_seed} for --split val)")
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    parser.add_argument("--format", choices=FORMATS, default="bag", help="one MCAP bag per episode, or shards")
    parser.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    parser.add_argument("--split", choices=sorted(SPLIT_NAMES), default="train",
                        help=f"train (refuses evaluation seeds, drops expert crashes), heldout ({HELDOUT_SPLIT.name}: "
                             f"reported metrics) or val ({EVAL_SPLITS['val'].name}: choosing settings)")
    parser.add_argument("--frames", type=int, default=None, help="frames per episode (default: scenario preset)")
    parser.add_argument("--image-size", default=None, metavar="WxH", help="camera size (default 256x144)")
    parser.add_argument("--shard-size", type=int, default=1000, help="samples per shard (--format shards)")
    parser.add_argument("--no-compress", action="store_true", help="bags without zstd MCAP chunk compression")


def parse_scenarios(values: list[str]) -> list[str]:
    """Scenario names (or `all`) in the given order without duplicates; UserError listing valid choices."""
    out: list[str] = []
    for value in values:
        names = SCENARIOS if value == "all" else (value,)
        for name in names:
            if name not in SCENARIOS:
                raise UserError(f"unknown scenario {name!r}; valid choices: {', '.join(SCENARIOS)}, all")
            if name not in out:
                out.append(name)
    return out


def parse_image_size(text: str) -> tuple[int, int]:
    """'256x144' -> (256, 144); UserError otherwise."""
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.isdigit() and int(p) > 0 for p in parts):
        raise UserError(f"--image-size {text!r}: expected WIDTHxHEIGHT in pixels, e.g. 256x144")
    return int(parts[0]), int(parts[1])


def world_overrides(frames: int | None, image_size: str | None) -> dict:
    """The world-config overrides implied by --frames and --image-size."""
    overrides: dict = {}
    if frames is not None:
        if frames < 1:
            raise UserError(f"--frames {frames}: expected at least 1")
        overrides["frames"] = frames
    if image_size is not None:
        width, height = parse_image_size(image_size)
        overrides["camera"] = {"width": width, "height": height}
    return overrides


def plan_tasks(scenarios: list[str], episodes: int, seed: int, split: str, fmt: str, out: Path,
               overrides: dict, compress: bool = True) -> list[Task]:
    """All tasks in output order; enforces the split rules before anything runs."""
    if episodes < 1:
        raise UserError(f"--episodes {episodes}: expected at least 1")
    seeds = list(range(seed, seed + episodes))
    split_name = SPLIT_NAMES[split]
    for scenario in scenarios:
        if split_name == TRAIN_SPLIT:
            what = f"training split ({scenario} seeds {seeds[0]}..{seeds[-1]})"
            check_disjoint(seeds, scenario=scenario, what=what)
        else:
            check_heldout(scenario, seeds, EVAL_SPLITS[split])
    tasks = [Task(s, k, overrides, fmt, str(out), split_name, compress) for s in scenarios for k in seeds]
    if fmt == "bag":
        bags = [out / episode_id_for(t.scenario, t.seed) for t in tasks]
        taken = [str(b) for b in bags if b.exists()]
        if taken:
            raise UserError(f"bag folder {taken[0]!r} exists already ({len(taken)} of {len(tasks)}); "
                            "expected a new output folder or remove them")
    return tasks


def keeps(split: str, expert_crashed: bool) -> bool:
    """Whether an episode goes into `split`: training splits drop expert crashes; evaluation splits keep (flag)
    them."""
    return is_eval_split(split) or not expert_crashed


def run_task(task: Task) -> TaskResult:
    """Generate one episode; write its bag (bag format) unless a training split drops it."""
    from doe_ros.data.bag import write_episode
    from doe_ros.world.episode import generate_episode  # imported here: highway-env loads only in workers

    start = time.perf_counter()
    episode = from_world(generate_episode(task.scenario, task.seed, task.overrides or None), split=task.split)
    keep = keeps(task.split, episode.meta.expert_crashed)
    size = 0
    if keep and task.fmt == "bag":
        path = write_episode(episode, Path(task.out) / episode.meta.episode_id, compress=task.compress)
        size = sum(f.stat().st_size for f in path.iterdir())
    return TaskResult(task.scenario, task.seed, len(episode.samples), episode.meta.expert_crashed, keep, size,
                      time.perf_counter() - start, episode if keep and task.fmt == "shards" else None)


class _Now:
    """A task run in this process when its result is asked for (same interface as AsyncResult)."""

    def __init__(self, task: Task):
        self.task = task

    def get(self) -> TaskResult:
        return run_task(self.task)


class _Runner:
    """Runs tasks on worker pools: isolated scenarios one per fresh process, the rest on W workers."""

    def __init__(self, workers: int):
        self.workers = workers
        self._ctx = multiprocessing.get_context("spawn")  # no fork: the parent may hold threads (tqdm)
        self._shared = None
        self._isolated = None

    def submit(self, task: Task):
        if task.scenario in ISOLATED_SCENARIOS:
            if self._isolated is None:
                self._isolated = self._ctx.Pool(self.workers, maxtasksperchild=1)
            return self._isolated.apply_async(run_task, (task,))
        if self.workers == 1:
            return _Now(task)
        if self._shared is None:
            self._shared = self._ctx.Pool(self.workers)
        return self._shared.apply_async(run_task, (task,))

    def close(self) -> None:
        for pool in (self._shared, self._isolated):
            if pool is not None:
                pool.terminate()
                pool.join()


def run_tasks(tasks: list[Task], workers: int) -> Iterator[TaskResult]:
    """Results in task order, at most `IN_FLIGHT_PER_WORKER * workers` tasks ahead."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    runner = _Runner(workers)
    pending: deque = deque()
    todo = iter(tasks)
    try:
        for task in todo:
            pending.append(runner.submit(task))
            if len(pending) >= IN_FLIGHT_PER_WORKER * workers:
                break
        while pending:
            result = pending.popleft().get()
            for task in todo:
                pending.append(runner.submit(task))
                break
            yield result
    finally:
        runner.close()


def run(args: argparse.Namespace) -> int:
    """`doe-ros world`: generate, write, report."""
    scenarios = parse_scenarios(args.scenario)
    if args.workers < 1 or args.shard_size < 1:
        raise UserError(f"--workers {args.workers} / --shard-size {args.shard_size}: expected at least 1")
    seed = args.seed if args.seed is not None else (EVAL_SPLITS[args.split].first_seed if args.split in EVAL_SPLITS
                                                    else 0)
    overrides = world_overrides(args.frames, args.image_size)
    out: Path = args.out
    tasks = plan_tasks(scenarios, args.episodes, seed, args.split, args.format, out, overrides,
                       compress=not args.no_compress)
    out.mkdir(parents=True, exist_ok=True)
    excluded: list[str] = []
    results: list[TaskResult] = []
    start = time.perf_counter()
    bar = tqdm(total=len(tasks), desc="doe-ros world", unit="episode")

    def tracked() -> Iterator[TaskResult]:
        for result in run_tasks(tasks, args.workers):
            results.append(result)
            if not result.written:
                excluded.append(episode_id_for(result.scenario, result.seed))
            bar.update(1)
            yield result

    try:
        stream = tracked()
        if args.format == "shards":
            from doe_ros.data.shards import write_shards

            # `excluded` is filled while write_shards consumes the stream, before it writes the manifest.
            generator = {"command": "doe-ros world", "scenarios": scenarios, "episodes_per_scenario": args.episodes,
                         "first_seed": seed, "overrides": overrides, "excluded_expert_crashed": excluded}
            write_shards((r.episode for r in stream if r.episode is not None), out, args.shard_size,
                         split=SPLIT_NAMES[args.split], generator=generator)
        else:
            for _ in stream:
                pass
    finally:
        bar.close()
    seconds = time.perf_counter() - start
    written = [r for r in results if r.written]
    frames = sum(r.frames for r in written)
    size = sum(r.bytes for r in written)
    what = (f"{len(written)} bag(s), {size / 1e6:.1f} MB" if args.format == "bag"
            else f"shards of {len(written)} episode(s)")
    print(f"doe-ros world: wrote {what} ({frames} frames) to {out} in {seconds:.1f} s "
          f"[split {SPLIT_NAMES[args.split]}, seeds {seed}..{seed + args.episodes - 1}]")
    crashed = [episode_id_for(r.scenario, r.seed) for r in results if r.expert_crashed]
    if excluded:
        print(f"doe-ros world: excluded {len(excluded)} expert-crashed episode(s) from the training split: "
              f"{', '.join(excluded)}")
    elif crashed:
        print(f"doe-ros world: kept {len(crashed)} expert-crashed episode(s) (flagged in metadata): "
              f"{', '.join(crashed)}")
    return 0
