"""Task latencies of the built-in architecture: `describe`/`plan`/`imagine` on a streamed camera.

The model is random-init (an untrained model writes every text up to `max_text_tokens`), so the text
budget is fixed to a trained description's length to keep the numbers meaningful; the images are
random frames at the model's input size. For each history length the stream is warmed up first, so a
call measures the steady state of a camera stream: one new frame encoded, the rest reused from the cache.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import torch

from doe_ros.model.config import DoeConfig
from doe_ros.model.frame import Frame
from doe_ros.model.world_model import DoeWorldModel

FRAME_NS = 500_000_000  # 2 Hz camera
STRAIGHT_STEP = np.array([5.0, 0.0, 0.0])  # ego motion per frame fed with the stream (10 m/s straight)


@dataclass(frozen=True)
class TaskBenchConfig:
    """What to time: history lengths, calls per point, text budget, threads."""

    histories: tuple[int, ...] = (1, 2, 3, 4, 5)
    calls: int = 3                 # timed frames per history length (after one warm-up frame)
    text_tokens: int = 24          # generated text tokens per description / action (a trained model's length)
    imagine_steps: int = 1
    threads: int | None = 1
    seed: int = 0


def _frames(config: DoeConfig, count: int, rng: np.random.Generator, start: int = 0) -> list[Frame]:
    h, w = config.image_height, config.image_width
    return [Frame(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), (start + i) * FRAME_NS,
                  STRAIGHT_STEP.copy() if start + i else None) for i in range(count)]


def _median_ms(samples: list[float]) -> float:
    return round(statistics.median(samples), 2)


def run_tasks(cfg: TaskBenchConfig = TaskBenchConfig(), log: Callable[[str], None] = print) -> dict:
    """Median ms of plan (description included, then cached), describe and imagine per history length."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    base = DoeConfig.builtin()
    rng = np.random.default_rng(cfg.seed)
    rows = []
    for history in cfg.histories:
        config = base.with_changes(history_frames=history,
                                   sampling=replace(base.sampling, max_text_tokens=cfg.text_tokens))
        model = DoeWorldModel.random_init(config, seed=cfg.seed)
        stream = _frames(config, history + cfg.calls, rng)
        model.plan(stream[:history])  # warm-up: fills the context up to the history length
        timings: dict[str, list[float]] = {"plan_cold_ms": [], "plan_cached_ms": [], "imagine_ms": [],
                                           "vq_ms": [], "context_ms": []}
        for i in range(cfg.calls):
            window = stream[i + 1: i + 1 + history]
            t0 = time.perf_counter()
            plan = model.plan(window)  # new frame: image + context + description + action + plan
            timings["plan_cold_ms"].append((time.perf_counter() - t0) * 1e3)
            timings["vq_ms"].append(model.last_stats.vq_ms)
            timings["context_ms"].append(model.last_stats.context_ms)
            t0 = time.perf_counter()
            model.plan(window)  # same frame again: what a second node in the process pays
            timings["plan_cached_ms"].append((time.perf_counter() - t0) * 1e3)
            t0 = time.perf_counter()
            model.imagine(window, plan[: cfg.imagine_steps])
            timings["imagine_ms"].append((time.perf_counter() - t0) * 1e3)
        row = {"history_frames": history, "context_tokens": model.stream.cache.length,
               **{k: _median_ms(v) for k, v in timings.items()}}
        log(f"history {history}: plan {row['plan_cold_ms']} ms (vq {row['vq_ms']}, context {row['context_ms']}), "
            f"cached plan {row['plan_cached_ms']} ms, imagine x{cfg.imagine_steps} {row['imagine_ms']} ms, "
            f"{row['context_tokens']} context tokens")
        rows.append(row)
    return {"bench": "tasks", "text_tokens": cfg.text_tokens, "imagine_steps": cfg.imagine_steps,
            "cfg_scale": base.sampling.cfg_scale, "threads": cfg.threads, "by_history": rows,
            "note": "random-init built-in model with a fixed text budget; plan_cold includes generating the "
                    "description and the action text (Doe-1's o -> d -> a chain)"}
