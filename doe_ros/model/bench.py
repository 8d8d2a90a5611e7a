"""Decoder latency benchmark: our KV-cache step vs transformers' Chameleon `generate`, same weights.

Used by `bench/bench_model.py` (and `doe-ros bench model`). transformers is optional: without it only
our numbers are measured. Wall-clock numbers are for people and JSON files; tests never assert them.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace

import torch

from doe_ros.model.checkpoint import load_transformer
from doe_ros.model.config import DoeConfig
from doe_ros.model.transformer import (DoeTransformer, TransformerConfig, auto_decode_weights, auto_prefill_dtype,
                                       cpu_info, form_name)

# the shipped built-in model's decoder (7552-id compact vocabulary, 256 wide, 6 layers), with qk-norm in HF's
# [heads, head_dim] form so both implementations load the very same save_pretrained folder
BUILTIN_BENCH_CONFIG = replace(DoeConfig.builtin().transformer, qk_norm_shape="heads")


SIMD_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_int8")  # what decides the CPU kernels


def host_info() -> dict:
    """Where a benchmark ran, for its report: CPU model, cores, the SIMD flags that pick kernels, torch.
    The same VM type comes with CPUs ~1.7-3x apart per core (README), so a report must say which."""
    cpu = cpu_info()
    return {"cpu": cpu["model"], "cpus": os.cpu_count(), "simd": [f for f in SIMD_FLAGS if f in cpu["flags"]],
            "torch": torch.__version__}


PROC_STAT = "/proc/stat"
STEAL_FIELD = 7  # of the aggregate "cpu" line: user nice system idle iowait irq softirq steal ...


def cpu_times() -> list[int] | None:
    """The host's aggregate CPU times (jiffies) from /proc/stat, or None where there is none (not Linux)."""
    try:
        with open(PROC_STAT, encoding="ascii") as f:
            fields = f.readline().split()
    except OSError:
        return None
    return [int(v) for v in fields[1:]] if fields and fields[0] == "cpu" else None


def steal_pct(before: list[int] | None, after: list[int] | None) -> float | None:
    """The share (%) of all CPU time between two `cpu_times()` that the hypervisor gave to other guests: on a
    shared VM, the reason a run is slower with the same code."""
    if before is None or after is None or len(before) <= STEAL_FIELD:
        return None
    # the fields after steal (guest, guest_nice) are already counted in user and nice (proc(5))
    delta = [b - a for a, b in zip(before[:STEAL_FIELD + 1], after[:STEAL_FIELD + 1])]
    total = sum(delta)
    return round(100.0 * delta[STEAL_FIELD] / total, 1) if total > 0 else None


@dataclass(frozen=True)
class BenchConfig:
    """What to measure; defaults fit the built-in model on a shared CPU in about a minute."""

    prompt_tokens: int = 200  # one frame
    new_tokens: int = 64
    prefill_tokens: int = 1000  # 5 frames x 200 tokens
    contexts: tuple[int, ...] = (100, 200, 400, 800, 1200)
    context_steps: int = 24
    repeats: int = 5
    device: str = "cpu"
    dtype: str = "float32"
    # one intra-op thread: one-token GEMVs gain little from more, and on a shared CPU extra OpenMP
    # threads spin against other jobs (2 threads on the busy 2-core dev box: 15x slower); None = torch default
    threads: int | None = 1
    compare_hf: bool = True
    compile: bool = False  # also time a torch.compile'd step (slow to build on CPU)
    seed: int = 0
    model: dict = field(default_factory=BUILTIN_BENCH_CONFIG.to_dict)

    def to_dict(self) -> dict:
        """Plain dict for the JSON report."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> BenchConfig:
        """Inverse of to_dict."""
        d = dict(d)
        if "contexts" in d:
            d["contexts"] = tuple(d["contexts"])
        return cls(**d)


def _sync(device: torch.device) -> None:
    """Wait for queued GPU work so timings measure it."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _best_times(fns: dict[str, Callable[[], object]], repeats: int, device: torch.device) -> dict[str, float]:
    """Best-of-`repeats` wall seconds per fn, runs interleaved (a b a b ...) after one warm-up each.

    Best-of, not median, and interleaved: the machine is shared, and load from elsewhere only ever adds
    time, and then hits both sides alike.
    """
    for fn in fns.values():
        fn()
    best = {name: float("inf") for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            _sync(device)
            t0 = time.perf_counter()
            fn()
            _sync(device)
            best[name] = min(best[name], time.perf_counter() - t0)
    return best


@torch.inference_mode()
def greedy(
    model: DoeTransformer, prompt: torch.Tensor, n: int, step: Callable | None = None, stamps: list | None = None
) -> torch.Tensor:
    """Prefill + greedy decoding of n new ids (B, n) with our KV cache; `stamps` gets a time per new id."""
    step = step or model.step
    cache = model.new_cache(batch=prompt.shape[0], max_tokens=prompt.shape[1] + n)
    logits = model.prefill(prompt, cache)
    out = torch.empty(prompt.shape[0], n, dtype=torch.long, device=prompt.device)
    for i in range(n):
        out[:, i] = logits.argmax(-1)
        if stamps is not None:
            stamps.append(time.perf_counter())
        if i + 1 < n:
            logits = step(out[:, i], cache)
    return out


def _intervals(stamps: list[float]) -> list[float]:
    """Seconds between consecutive time stamps: one decode step each."""
    return [b - a for a, b in zip(stamps, stamps[1:])]


def _median_ms(seconds: list[float]) -> float:
    """Median in milliseconds: robust to the other jobs sharing the CPU (they add time to some steps)."""
    return 1e3 * statistics.median(seconds)


def build_models(config: TransformerConfig, device: torch.device, dtype: torch.dtype, with_hf: bool):
    """Our model and (optionally) an HF Chameleon with identical weights, via save_pretrained + our loader."""
    if not with_hf:
        model = DoeTransformer(config).to(device=device, dtype=dtype).eval().set_decode_layout()
        return model, None
    import transformers

    hf_cfg = transformers.ChameleonConfig(
        vocab_size=config.vocab_size,
        hidden_size=config.hidden_size,
        intermediate_size=config.intermediate_size,
        num_hidden_layers=config.num_hidden_layers,
        num_attention_heads=config.num_attention_heads,
        num_key_value_heads=config.kv_heads,
        max_position_embeddings=max(config.max_position_embeddings, 4096),
        rope_parameters={"rope_type": "default", "rope_theta": config.rope_theta},
        rms_norm_eps=config.rms_norm_eps,
        swin_norm=config.swin_norm,
        vocabulary_map={},  # no IMGIMG names: HF then masks no logits, so both models rank the same ids
        vq_config=dict(embed_dim=32, num_embeddings=16, latent_channels=32, resolution=32,
                       base_channels=32, channel_multiplier=[1, 2], num_res_blocks=1),
        pad_token_id=1,
    )
    hf = transformers.ChameleonForConditionalGeneration(hf_cfg).eval()
    with tempfile.TemporaryDirectory() as tmp:
        hf.save_pretrained(tmp)
        ours, _ = load_transformer(tmp, device=device, dtype=dtype)
    hf = hf.to(device=device, dtype=dtype)
    hf.generation_config.eos_token_id = None  # always generate exactly the requested count
    hf.generation_config.pad_token_id = 1
    return ours, hf


def run(bench: BenchConfig, log: Callable[[str], None] = print) -> dict:
    """Measure everything in `bench`; returns the JSON-able report."""
    if bench.threads:
        torch.set_num_threads(bench.threads)
    device, dtype = torch.device(bench.device), getattr(torch, bench.dtype)
    config = TransformerConfig.from_dict(bench.model)
    torch.manual_seed(bench.seed)
    ours, hf = build_models(config, device, dtype, bench.compare_hf)
    gen = torch.Generator().manual_seed(bench.seed)
    longest = max(bench.prefill_tokens, bench.prompt_tokens, max(bench.contexts))
    ids = torch.randint(3, config.vocab_size, (1, longest), generator=gen).to(device)
    prompt, n = ids[:, : bench.prompt_tokens], bench.new_tokens
    weight_bytes = sum(p.numel() * p.element_size() for p in ours.parameters())
    cpu0 = cpu_times()
    report: dict = {
        "bench": bench.to_dict(),
        "params": ours.num_parameters(),
        "threads": torch.get_num_threads(),
        "host": host_info(),
        "timing": "decode: median step interval over all repeats, ours and HF interleaved; prefill: best of repeats",
    }
    log(f"model {ours.num_parameters() / 1e6:.1f}M params, {config.num_hidden_layers} layers, "
        f"width {config.hidden_size}, vocab {config.vocab_size}; {torch.get_num_threads()} threads, {device} {dtype}")

    # decode: time stamps at every new token, inside our loop and (via a stopping criterion) inside HF's
    steps: dict[str, list[float]] = {"ours": []}
    if hf is not None:
        steps["hf"] = []
    int8 = auto_decode_weights(device, dtype)  # what DoeWorldModel.from_pretrained turns on here
    if int8 is not None:
        steps[f"ours_{int8}"] = []
    for round_ in range(bench.repeats + 1):  # round 0 warms up and is dropped
        stamps: dict[str, list[float]] = {name: [] for name in steps}
        greedy(ours, prompt, n, stamps=stamps["ours"])
        if hf is not None:
            _hf_generate(hf, prompt, n, stamps["hf"])
        if int8 is not None:
            _with_setting(ours.set_decode_weights, int8,
                          lambda: greedy(ours, prompt, n, stamps=stamps[f"ours_{int8}"]))
        for name in steps:
            steps[name] += _intervals(stamps[name]) if round_ else []
    ours_ms = _median_ms(steps["ours"])
    report.update(ours_ms_per_token=ours_ms, ours_weight_gb_per_s=weight_bytes / (ours_ms * 1e-3) / 1e9)
    log(f"ours: {ours_ms:.2f} ms/token decoding after a {bench.prompt_tokens}-token prompt "
        f"(streams the weights at {report['ours_weight_gb_per_s']:.1f} GB/s)")
    if hf is not None:
        hf_ms = _median_ms(steps["hf"])
        agree, logit_err = _agreement(ours, hf, prompt, n)
        report.update(hf_ms_per_token=hf_ms, speedup_per_token=hf_ms / ours_ms,
                      greedy_tokens_agreeing=agree, max_abs_logit_diff=logit_err)
        log(f"HF generate: {hf_ms:.2f} ms/token -> ours is {hf_ms / ours_ms:.2f}x faster per token; "
            f"greedy tokens agreeing: {agree}/{n}, max |logit diff| on the prompt {logit_err:.1e}")
    if int8 is not None:
        low_ms = _median_ms(steps[f"ours_{int8}"])
        err, spread = _step_error(ours, prompt, int8)
        report.update({f"ours_{int8}_ms_per_token": low_ms, f"{int8}_max_abs_logit_diff": err,
                       "logit_std": spread})
        line = f"ours with {int8} decode weights: {low_ms:.2f} ms/token"
        if hf is not None:
            report[f"speedup_per_token_{int8}"] = report["hf_ms_per_token"] / low_ms
            line += f" -> {report[f'speedup_per_token_{int8}']:.2f}x faster than HF (fp32)"
        log(line + f"; one step's logits differ from the exact ones by at most {err:.1e} (their std {spread:.1e})")

    long_prompt = ids[:, : bench.prefill_tokens]

    def prefill_ours() -> torch.Tensor:
        return ours.prefill(long_prompt, ours.new_cache(max_tokens=bench.prefill_tokens))

    fns = {"ours": prefill_ours}
    if hf is not None:
        fns["hf"] = lambda: _hf_prefill(hf, long_prompt)
    lowp = auto_prefill_dtype(device, dtype)
    if lowp is not None:  # what DoeWorldModel.from_pretrained turns on here: bf16 or int8 matmuls in prefills
        fns[f"ours_{form_name(lowp)}"] = lambda: _with_setting(ours.set_prefill_dtype, lowp, prefill_ours)
    t = _best_times(fns, bench.repeats, device)
    for name, seconds in t.items():
        report[f"{name}_prefill_tokens_per_s"] = bench.prefill_tokens / seconds
        log(f"{name}: prefill {bench.prefill_tokens} tokens in {seconds * 1e3:.0f} ms "
            f"= {bench.prefill_tokens / seconds:.0f} tokens/s")

    report["decode_vs_context"] = [_decode_at(ours, hf, ids, c, bench, device, log) for c in bench.contexts]
    report["host_steal_pct"] = steal_pct(cpu0, cpu_times())  # over the whole measurement
    if bench.compile:
        report.update(_compiled(ours, prompt, n, bench, log))
    return report


def _with_setting(setter: Callable[[object], object], value: object, fn: Callable[[], torch.Tensor]) -> torch.Tensor:
    """fn() with a model setting (set_prefill_dtype, set_decode_weights) at `value`, reset to None (exact) after."""
    setter(value)
    try:
        return fn()
    finally:
        setter(None)


@torch.inference_mode()
def _step_error(model: DoeTransformer, prompt: torch.Tensor, form: str) -> tuple[float, float]:
    """(max |logit difference|, std of the exact logits) of one decoding step after the prompt, `form` vs exact
    weights (a random model's logits are near ties, so greedy agreement would measure little)."""
    cache = model.new_cache(max_tokens=prompt.shape[1])
    model.prefill(prompt[:, :-1], cache)
    exact = model.step(prompt[:, -1], cache)
    cache.truncate(cache.length - 1)
    low = _with_setting(model.set_decode_weights, form, lambda: model.step(prompt[:, -1], cache))
    return (low - exact).abs().max().item(), exact.std().item()


@torch.inference_mode()
def _agreement(ours: DoeTransformer, hf, prompt: torch.Tensor, n: int) -> tuple[int, float]:
    """Leading greedy tokens both produce, and the max logit difference over the prompt.

    A freshly initialised model has near-uniform logits, so summation-order rounding (~1e-6) can flip a
    near-tie; the logit difference is the real parity measure (tests check trained-like random weights).
    """
    a = _hf_generate(hf, prompt, n)[0, prompt.shape[1] :]
    b = greedy(ours, prompt, n)[0]
    differ = (a != b).nonzero()
    agree = int(differ[0]) if len(differ) else n
    err = (hf(prompt).logits.float() - ours(prompt).float()).abs().max().item()
    return agree, err


class _StepClock:
    """A transformers stopping criterion that never stops and stamps the time of every generated token."""

    def __init__(self, stamps: list[float]):
        self.stamps = stamps

    def __call__(self, input_ids: torch.Tensor, scores, **kwargs) -> torch.Tensor:
        self.stamps.append(time.perf_counter())
        return torch.zeros(input_ids.shape[0], dtype=torch.bool, device=input_ids.device)


@torch.inference_mode()
def _hf_generate(hf, prompt: torch.Tensor, n: int, stamps: list[float] | None = None) -> torch.Tensor:
    """HF greedy generate with its KV cache (eos disabled in build_models, so exactly n tokens)."""
    from transformers import StoppingCriteriaList

    criteria = StoppingCriteriaList([_StepClock(stamps)] if stamps is not None else [])
    return hf.generate(prompt, max_new_tokens=n, do_sample=False, use_cache=True, stopping_criteria=criteria)


@torch.inference_mode()
def _hf_prefill(hf, ids: torch.Tensor) -> None:
    """HF forward over a prompt filling a fresh cache, last logits only (what generate's first call does)."""
    hf(ids, use_cache=True, logits_to_keep=1)


@torch.inference_mode()
def _decode_at(ours, hf, ids, context: int, bench: BenchConfig, device, log) -> dict:
    """ms per decoded token with `context` tokens cached: our step vs HF's forward on its DynamicCache."""
    n = bench.context_steps
    cache = ours.new_cache(max_tokens=context + n)
    ours.prefill(ids[:, :context], cache)
    past = hf(ids[:, :context], use_cache=True, logits_to_keep=1).past_key_values if hf is not None else None
    token = ids[:, context - 1]
    times: dict[str, list[float]] = {"ours": [], **({"hf": []} if hf is not None else {})}
    for round_ in range(bench.repeats + 1):
        for i in range(n):  # interleave single steps so load from elsewhere hits both alike
            t0 = time.perf_counter()
            ours.step(token, cache)
            _sync(device)
            t1 = time.perf_counter()
            if hf is not None:
                hf(token[:, None], past_key_values=past, use_cache=True)
                _sync(device)
            t2 = time.perf_counter()
            if round_:  # round 0 warms up
                times["ours"].append(t1 - t0)
                if hf is not None:
                    times["hf"].append(t2 - t1)
        cache.truncate(context)  # every round decodes at the same context length
        if past is not None:
            past.crop(-n)
    row = {"context": context, **{f"{name}_ms": _median_ms(t) for name, t in times.items()}}
    log(f"context {context:5d}: ours {row['ours_ms']:.2f} ms/token"
        + (f", HF forward on its cache {row['hf_ms']:.2f} ms/token" if "hf_ms" in row else ""))
    return row


def _compiled(ours: DoeTransformer, prompt, n: int, bench: BenchConfig, log) -> dict:
    """ms/token of greedy decoding with the forward under torch.compile vs eager, interleaved."""
    forward = torch.compile(ours.forward, dynamic=True)

    @torch.inference_mode()
    def step(token, cache):
        return forward(token.reshape(cache.batch, 1), cache)[:, -1]

    t0 = time.perf_counter()
    greedy(ours, prompt, n, step)
    build_s = time.perf_counter() - t0
    eager: list[float] = []
    compiled: list[float] = []
    for _ in range(bench.repeats):
        stamps: list[float] = []
        greedy(ours, prompt, n, stamps=stamps)
        eager += _intervals(stamps)
        stamps = []
        greedy(ours, prompt, n, step, stamps=stamps)
        compiled += _intervals(stamps)
    out = {"compile_build_s": build_s, "compiled_ms_per_token": _median_ms(compiled),
           "eager_ms_per_token_same_run": _median_ms(eager)}
    log(f"torch.compile: build {build_s:.0f} s, {out['compiled_ms_per_token']:.2f} ms/token "
        f"vs eager {out['eager_ms_per_token_same_run']:.2f} ms/token in the same run")
    return out
