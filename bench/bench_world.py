"""Benchmark of the built-in world: episode generation frames/s per core, per-frame sim / render / narrate
time, median render time, and the expert's crash rate, per scenario. Prints JSON (and writes it with --out).

    python bench/bench_world.py --episodes 4 --out /tmp/bench_world.json

Single process = one core. Times are wall-clock (`*_ms`) and process CPU (`cpu_*`); on a shared machine the
CPU figures are the ones to compare.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from doe_ros.world.config import SCENARIOS
from doe_ros.world.episode import generate_episode
from doe_ros.world.sim import WorldSim

RENDER_REPEATS = 3     # renders per state for the median render time
RENDER_STATES = 20     # states per scenario used for it
TARGET_FPS = 30.0      # frames/s per core the data pipeline wants


def bench_scenario(scenario: str, episodes: int, first_seed: int) -> dict:
    """Generation throughput and crash rate over `episodes` seeds, plus a render-only median."""
    totals = {"sim": 0.0, "render": 0.0, "narrate": 0.0}
    frames = crashed = 0
    cpu0, wall0 = time.process_time(), time.perf_counter()
    for seed in range(first_seed, first_seed + episodes):
        t: dict = {}
        ep = generate_episode(scenario, seed, timings=t)
        frames += len(ep.frames)
        crashed += ep.expert_crashed
        for k in totals:
            totals[k] += t[k]
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    sim = WorldSim(scenario)
    states = [sim.reset(first_seed)]
    while len(states) < RENDER_STATES and not states[-1].crashed:
        states.append(sim.step_expert())
    sim.render(states[0])    # first call builds the road cache
    cpu_r, wall_r = [], []
    for st in states:
        for _ in range(RENDER_REPEATS):
            c, w = time.process_time(), time.perf_counter()
            sim.render(st)
            cpu_r.append(time.process_time() - c)
            wall_r.append(time.perf_counter() - w)
    return {
        "episodes": episodes, "frames": frames,
        "frames_per_s_cpu": round(frames / cpu, 1), "frames_per_s_wall": round(frames / wall, 1),
        "meets_target": frames / cpu >= TARGET_FPS,
        "sim_ms": round(1e3 * totals["sim"] / frames, 2), "render_ms": round(1e3 * totals["render"] / frames, 2),
        "narrate_ms": round(1e3 * totals["narrate"] / frames, 2),
        "render_median_ms": round(1e3 * float(np.median(wall_r)), 2),
        "cpu_render_median_ms": round(1e3 * float(np.median(cpu_r)), 2),
        "expert_crash_rate": round(crashed / episodes, 3),
    }


def main() -> None:
    """Parse arguments, run every scenario, print JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--scenarios", nargs="*", default=list(SCENARIOS), choices=SCENARIOS)
    ap.add_argument("--out", default=None, help="also write the JSON here")
    args = ap.parse_args()
    result = {"target_frames_per_s": TARGET_FPS,
              "scenarios": {s: bench_scenario(s, args.episodes, args.seed) for s in args.scenarios}}
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")


if __name__ == "__main__":
    main()
