"""Benchmark the world-model decoder: `.venv/bin/python bench/bench_model.py --json out.json`.

Prints ms per decoded token (our KV-cache step vs transformers' Chameleon generate on identical weights),
prefill tokens/s, decode latency vs context length, and the task latencies of the built-in architecture
(plan / imagine on a streamed camera vs history length); writes the numbers as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from doe_ros.model.bench import BenchConfig, run
from doe_ros.model.bench_tasks import TaskBenchConfig, run_tasks


def main(argv: list[str] | None = None) -> int:
    """Parse flags, run the benchmark, print and optionally save the JSON report."""
    d = BenchConfig()
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", type=Path, help="write the report here")
    p.add_argument("--device", default=d.device)
    p.add_argument("--dtype", default=d.dtype, choices=["float32", "bfloat16", "float16"])
    p.add_argument("--threads", type=int, default=d.threads, help="intra-op threads (0 = torch default)")
    p.add_argument("--prompt-tokens", type=int, default=d.prompt_tokens)
    p.add_argument("--new-tokens", type=int, default=d.new_tokens)
    p.add_argument("--prefill-tokens", type=int, default=d.prefill_tokens)
    p.add_argument("--contexts", type=int, nargs="+", default=list(d.contexts))
    p.add_argument("--repeats", type=int, default=d.repeats)
    p.add_argument("--no-hf", action="store_true", help="skip the transformers comparison")
    p.add_argument("--compile", action="store_true", help="also time a torch.compile'd step")
    p.add_argument("--no-tasks", action="store_true", help="skip the plan/imagine task latencies")
    p.add_argument("--text-tokens", type=int, default=TaskBenchConfig.text_tokens,
                   help="generated tokens per text in the task latencies")
    a = p.parse_args(argv)
    bench = BenchConfig(
        prompt_tokens=a.prompt_tokens, new_tokens=a.new_tokens, prefill_tokens=a.prefill_tokens,
        contexts=tuple(a.contexts), repeats=a.repeats, device=a.device, dtype=a.dtype, threads=a.threads or None,
        compare_hf=not a.no_hf, compile=a.compile,
    )
    log = lambda line: print(line, file=sys.stderr)  # noqa: E731
    report = run(bench, log=log)
    if not a.no_tasks:
        report["tasks"] = run_tasks(TaskBenchConfig(text_tokens=a.text_tokens, threads=a.threads or None), log=log)
    text = json.dumps(report, indent=2)
    print(text)
    if a.json:
        a.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
