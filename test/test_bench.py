"""The benchmarks' own logic (they report and never assert timings; these tests check what they count)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from doe_ros.model.config import DoeConfig
from doe_ros.model.frame import Frame
from doe_ros.model.world_model import DoeWorldModel

BENCH = Path(__file__).resolve().parents[1] / "bench"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def tiny():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield DoeWorldModel.random_init(DoeConfig.tiny(), seed=0)
    torch.set_num_threads(n)


@pytest.mark.parametrize("task", ["plan", "describe", "imagine"])
def test_model_alone_times_steady_state_calls_and_resets_the_stream(tiny, task):
    bench_nodes = _load("bench_nodes")
    cfg = tiny.config
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (cfg.image_height, cfg.image_width, 3), dtype=np.uint8) for _ in range(3)]
    history = 2
    report = bench_nodes.model_alone(tiny, frames, task, False, history, horizon=1, seconds=0.0)
    assert report["task"] == task and report["calls"] == 3  # the minimum, after the history filled
    assert 0 < report["p50_ms"] <= report["p95_ms"]
    assert report["vq_ms_p50"] > 0 and report["task_ms_p50"] > 0
    last = tiny.last_stats  # the last timed call: one new frame after a full history kept in the cache
    assert last.frames_encoded == 1 and last.tokens_reused > 0 and last.tokens_trimmed > 0
    assert tiny.stream.frames == [] and tiny.stream.cache.length == 0  # the nodes start on a clean stream


def test_host_info_names_the_cpu_and_the_flags_that_pick_kernels(monkeypatch):
    from doe_ros.model import bench, transformer

    info = bench.host_info()
    assert set(info) == {"cpu", "cpus", "simd", "torch"} and info["cpus"] >= 1
    assert set(info["simd"]) <= set(bench.SIMD_FLAGS)
    fake = {"model": "Test CPU", "flags": ["fpu", "avx2", "avx512_bf16"]}
    monkeypatch.setattr(bench, "cpu_info", lambda: fake)
    monkeypatch.setattr(transformer, "cpu_info", lambda: fake)
    assert bench.host_info()["simd"] == ["avx2", "avx512_bf16"] and bench.host_info()["cpu"] == "Test CPU"
    assert transformer.auto_prefill_dtype("cpu", torch.float32) == torch.bfloat16  # native bf16: prefills in bf16
    decode = transformer.INT8 if transformer.int8_kernel_available() else None  # int8 copies with bf16 prefills
    assert transformer.auto_decode_weights("cpu", torch.float32) == decode
    fake["flags"] = ["avx2"]  # emulated bf16 is slower: int8 prefills where torch has the engine, exact decoding
    expected = transformer.QINT8 if transformer.qint8_available() else None
    assert transformer.auto_prefill_dtype("cpu", torch.float32) == expected
    assert transformer.auto_decode_weights("cpu", torch.float32) is None
    fake["flags"] = ["sse4_2"]  # neither: exact
    assert transformer.auto_prefill_dtype("cpu", torch.float32) is None
    assert transformer.auto_prefill_dtype("cpu", torch.bfloat16) is None  # low-precision weights: as stored


def test_steal_is_the_share_of_cpu_time_between_two_readings(tmp_path, monkeypatch):
    from doe_ros.model import bench

    # user nice system idle iowait irq softirq steal: 300 jiffies pass, 30 of them stolen
    assert bench.steal_pct([100, 0, 10, 500, 0, 0, 0, 5], [300, 0, 20, 560, 0, 0, 0, 35]) == 10.0
    assert bench.steal_pct(None, [1] * 8) is None and bench.steal_pct([1] * 8, [1] * 8) is None
    # guest time is part of user time already: counted once
    assert bench.steal_pct([100, 0, 10, 500, 0, 0, 0, 5, 50, 0], [300, 0, 20, 560, 0, 0, 0, 35, 150, 0]) == 10.0
    stat = tmp_path / "stat"
    stat.write_text("cpu  2238223 0 183011 768707 4806 0 2595 109925 0 0\ncpu0 1 2 3 4 5 6 7 8 0 0\n")
    monkeypatch.setattr(bench, "PROC_STAT", str(stat))
    assert bench.cpu_times() == [2238223, 0, 183011, 768707, 4806, 0, 2595, 109925, 0, 0]
    monkeypatch.setattr(bench, "PROC_STAT", str(tmp_path / "none"))
    assert bench.cpu_times() is None


def test_form_names_are_the_parameter_values():
    from doe_ros.model.transformer import QINT8, decode_weights_from_name, form_name, prefill_dtype_from_name

    assert [form_name(f) for f in (None, torch.bfloat16, "int8", QINT8)] == ["weights", "bfloat16", "int8", "int8"]
    # the inverse of the parameter parsers
    assert all(prefill_dtype_from_name(form_name(f)) == f for f in (None, torch.bfloat16, QINT8))
    assert all(decode_weights_from_name(form_name(f)) == f for f in (None, "int8"))


def test_model_calls_report_the_callers_cpu_time_and_the_share_it_waited(tiny):
    bench_nodes = _load("bench_nodes")
    cfg = tiny.config
    rng = np.random.default_rng(1)
    before = dict(tiny.totals)
    tiny.plan([Frame(rng.integers(0, 256, (cfg.image_height, cfg.image_width, 3), dtype=np.uint8), 10**9)],
              reason=False)
    s = tiny.last_stats
    # one torch thread: the call's compute ran on the calling thread, and never took longer than the wall time
    assert 0 < s.caller_cpu_ms <= s.total_ms + 1.0
    means = bench_nodes.model_call_means(before, dict(tiny.totals))
    assert means["calls"] == 1 and means["caller_cpu_ms"] == round(s.caller_cpu_ms, 1)
    tiny.reset()
    # the waiting share is over the whole window: 2 calls of 100 ms wall with 150 ms of CPU in all -> 25%
    window = bench_nodes.model_call_means({"calls": 1, "total_ms": 50, "caller_cpu_ms": 50},
                                          {"calls": 3, "total_ms": 250, "caller_cpu_ms": 200})
    assert window["calls"] == 2 and window["caller_waiting_pct"] == 25.0 and window["total_ms"] == 100.0
    assert bench_nodes.model_call_means({}, {})["caller_waiting_pct"] is None
