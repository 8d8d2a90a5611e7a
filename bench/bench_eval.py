"""Benchmark of the evaluation layer: planning-eval throughput (samples/s) and closed-loop drive steps/s.

    python bench/bench_eval.py --model random-tiny --out /tmp/bench_eval.json

Planning eval runs on fresh built-in shards (generated here from held-out seeds into a temp folder), once
for the baselines only (`--model none`: data loading + metric cost) and once with the model. Drive runs
each policy for a few short episodes. Times are wall-clock and process CPU; on a shared machine compare
the CPU figures. Prints JSON (and writes it with --out).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from doe_ros.data.schema import from_world
from doe_ros.data.shards import write_shards
from doe_ros.data.splits import HELDOUT_SPLIT
from doe_ros.eval.dataset import EvalConfig, evaluate, load_model
from doe_ros.eval.drive import POLICIES, Driver, DriveConfig
from doe_ros.world.episode import generate_episode

import doe_ros.eval.metrics  # noqa: E402,F401  (imports torch: keep that one-time cost out of the timings)


def bench_planning(data: Path, model: str, workers: int) -> dict:
    """Samples/s of `doe-ros eval planning` (wall and CPU of this process)."""
    cpu0, wall0 = time.process_time(), time.perf_counter()
    metrics = evaluate(EvalConfig(task="planning", data=str(data), model=model, workers=workers), progress=False)
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    n = metrics["num_evaluated"]
    return {"model": model, "workers": workers, "samples": n, "samples_per_s_wall": round(n / wall, 2),
            "samples_per_s_cpu_parent": round(n / cpu, 2) if cpu > 0 else None}


def bench_drive(scenario: str, model_spec: str, episodes: int, steps: int) -> dict:
    """Closed-loop steps/s per policy (sim + render + policy + tracking)."""
    model, _ = load_model(model_spec)
    driver = Driver(DriveConfig(scenario=scenario, steps=steps), model)
    out = {}
    try:
        for policy in POLICIES:
            n, cpu0, wall0 = 0, time.process_time(), time.perf_counter()
            for seed in range(HELDOUT_SPLIT.first_seed, HELDOUT_SPLIT.first_seed + episodes):
                n += driver.episode(policy, seed).steps_driven
            cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
            out[policy] = {"steps": n, "steps_per_s_wall": round(n / wall, 2), "steps_per_s_cpu": round(n / cpu, 2)}
    finally:
        driver.close()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="random-tiny", help="checkpoint folder or random / random-tiny")
    parser.add_argument("--scenario", default="highway")
    parser.add_argument("--episodes", type=int, default=2, help="episodes for the shards and per drive policy")
    parser.add_argument("--frames", type=int, default=12, help="frames per generated episode")
    parser.add_argument("--steps", type=int, default=8, help="drive steps per episode")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--out", help="also write the JSON here")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "shards"
        seeds = range(HELDOUT_SPLIT.first_seed, HELDOUT_SPLIT.first_seed + args.episodes)
        write_shards((from_world(generate_episode(args.scenario, s, {"frames": args.frames}), split=HELDOUT_SPLIT.name)
                      for s in seeds), data, split=HELDOUT_SPLIT.name)
        result = {"scenario": args.scenario,
                  "planning_eval": [bench_planning(data, "none", 1), bench_planning(data, args.model, args.workers)],
                  "drive": bench_drive(args.scenario, args.model, args.episodes, args.steps)}
    text = json.dumps(result, indent=2, sort_keys=True)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
