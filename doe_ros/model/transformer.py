"""The Chameleon decoder behind Doe-1: one causal transformer over image, text and action tokens.

Numerics follow transformers' `modeling_chameleon.py` (5.x): RMSNorm with fp32 statistics, per-head
LayerNorm qk-norm over head_dim applied before rotate-half RoPE, SwiGLU MLP, untied `lm_head`, pre-norm
or swin-norm blocks. Parameter names equal `ChameleonForConditionalGeneration`'s so HF, Lumina-mGPT and
Doe-1 checkpoints load by name (see checkpoint.py).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
import threading
import warnings
from typing import NamedTuple, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from doe_ros.errors import UserError, from_known
from doe_ros.model.kv_cache import KVCache

QK_NORM_EPS = 1e-5  # hard-wired in Chameleon's qk LayerNorm, independent of rms_norm_eps
INIT_STD = 0.02  # Chameleon's initializer_range
QK_NORM_SHAPES = ("heads", "single")
# A pass over at least this many tokens runs the decoder's linears in `prefill_dtype` when one is set: there
# they are matrix products, which bf16 runs ~2x faster on CPUs with AVX512-BF16/AMX (206 x 256 x 1536:
# 1.73 -> 0.81 ms on the dev box), while one-token matrix-vector steps are faster in fp32 (60 vs 78 us) and
# faster still with int8 weights (set_decode_weights: 24 decoder matrices 954 -> 323 us, out of cache).
PREFILL_MIN_TOKENS = 8
BF16_CPU_FLAGS = ("avx512_bf16", "amx_bf16")  # /proc/cpuinfo flags of CPUs that multiply bf16 natively
INT8 = "int8"  # the weight form of shorter passes with decode weights int8 (DoeTransformer.set_decode_weights)
# the weight form of multi-token passes with prefill dtype int8 (DoeTransformer.set_prefill_dtype): int8 weights
# times int8 activations, quantized per pass (the MLP's down_proj stays exact): on CPUs with AVX2 but without
# native bf16 the fastest matrix products, and "auto" there (held-out metrics as exact fp32 within sampling noise)
QINT8 = "qint8"
INT8_CPU_FLAGS = ("avx2",)  # /proc/cpuinfo flags of CPUs where fbgemm's int8 products beat fp32 ones


@dataclass(frozen=True)
class TransformerConfig:
    """Hyper-parameters of the decoder; defaults are the built-in compact model."""

    vocab_size: int = 7000
    hidden_size: int = 384
    intermediate_size: int = 1024
    num_hidden_layers: int = 6
    num_attention_heads: int = 6
    num_key_value_heads: int | None = None  # None = multi-head attention (kv heads = heads)
    max_position_embeddings: int = 2048
    rms_norm_eps: float = 1e-5
    rope_theta: float = 10000.0
    swin_norm: bool = False
    # "heads": q_norm/k_norm affine params [heads, head_dim] (HF); "single": [1, head_dim] (Lumina/Doe-1)
    qk_norm_shape: str = "single"
    attention_bias: bool = False
    mlp_bias: bool = False
    dropout: float = 0.0  # residual dropout in each block (Lumina-mGPT finetuning uses 0.05)

    def __post_init__(self):
        if min(self.vocab_size, self.hidden_size, self.intermediate_size, self.num_hidden_layers) < 1:
            raise ValueError(f"vocab, widths and layer count must be >= 1: {self}")
        if self.hidden_size % self.num_attention_heads:
            raise ValueError(f"hidden_size {self.hidden_size} not divisible by {self.num_attention_heads} heads")
        if self.num_attention_heads % self.kv_heads:
            raise ValueError(f"{self.num_attention_heads} heads not divisible by {self.kv_heads} kv heads")
        if self.head_dim % 2:
            raise ValueError(f"RoPE needs an even head_dim, got {self.head_dim}")
        if self.qk_norm_shape not in QK_NORM_SHAPES:
            raise ValueError(f"qk_norm_shape must be one of {QK_NORM_SHAPES}, got {self.qk_norm_shape!r}")

    @property
    def head_dim(self) -> int:
        """Width of one attention head."""
        return self.hidden_size // self.num_attention_heads

    @property
    def kv_heads(self) -> int:
        """Key/value heads (fewer than query heads = grouped-query attention)."""
        return self.num_key_value_heads or self.num_attention_heads

    def to_dict(self) -> dict:
        """Plain dict for config.json."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TransformerConfig:
        """Inverse of to_dict; missing keys take defaults, unknown keys are a UserError."""
        return from_known(cls, d, "transformer config")

    @classmethod
    def from_hf_config(cls, d: dict, qk_norm_shape: str = "heads") -> TransformerConfig:
        """Read a transformers ChameleonConfig config.json dict (4.x `rope_theta` or 5.x `rope_parameters`)."""
        if d.get("hidden_act", "silu") != "silu":
            raise UserError(f"Chameleon config: hidden_act {d['hidden_act']!r} unsupported, expected 'silu'")
        rope = d.get("rope_parameters") or d.get("rope_scaling") or {}
        rope_type = rope.get("rope_type", rope.get("type", "default"))
        if rope_type != "default":
            raise UserError(f"Chameleon config: rope_type {rope_type!r} unsupported, expected 'default'")
        theta = rope.get("rope_theta", d.get("rope_theta", 10000.0))
        try:
            return cls(
                vocab_size=d["vocab_size"],
                hidden_size=d["hidden_size"],
                intermediate_size=d["intermediate_size"],
                num_hidden_layers=d["num_hidden_layers"],
                num_attention_heads=d["num_attention_heads"],
                num_key_value_heads=d.get("num_key_value_heads"),
                max_position_embeddings=d.get("max_position_embeddings", 4096),
                rms_norm_eps=d.get("rms_norm_eps", 1e-5),
                rope_theta=float(theta),
                swin_norm=bool(d.get("swin_norm", False)),
                qk_norm_shape=qk_norm_shape,
                attention_bias=bool(d.get("attention_bias", False)),
                mlp_bias=bool(d.get("mlp_bias", False)),
                dropout=float(d.get("dropout", 0.0)),
            )
        except KeyError as e:
            raise UserError(f"Chameleon config.json lacks key {e.args[0]!r}") from None


class RMSNorm(nn.Module):
    """RMSNorm with fp32 statistics; the weight multiplies after casting back (as HF Chameleon/Llama)."""

    def __init__(self, dim: int, eps: float):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # HF's arithmetic; on CPU these few ops beat F.rms_norm, whose kernel decomposes into more of them
        h = x.float()
        h = h * h.pow(2).mean(-1, keepdim=True).add_(self.eps).rsqrt_()
        return self.weight * h.to(x.dtype)


class QKNorm(nn.Module):
    """LayerNorm over head_dim with per-head (or one shared) affine params: Chameleon's qk-norm."""

    def __init__(self, rows: int, head_dim: int):
        super().__init__()
        # rows = heads or 1; [1, head_dim] broadcasts over heads, which equals Lumina's repeat_interleave
        self.weight = nn.Parameter(torch.ones(rows, head_dim))
        self.bias = nn.Parameter(torch.zeros(rows, head_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, T, heads, head_dim)."""
        x = F.layer_norm(x, (x.shape[-1],), None, None, eps=QK_NORM_EPS)
        return torch.addcmul(self.bias, x, self.weight)


class Rotary(nn.Module):
    """Rotate-half (NeoX/Llama) RoPE over the full head_dim with a cos/sin table built lazily per device."""

    def __init__(self, head_dim: int, theta: float, max_positions: int):
        super().__init__()
        self.head_dim = head_dim
        self.theta = theta
        self.size = max_positions
        # plain attributes, not buffers: rebuilt on first use, so meta-device construction (streaming
        # checkpoint load) and .to(device) need no special care. One tuple (cos, sin, signed sin), swapped in
        # whole: a thread reading it never sees tables of two sizes (imagination runs beside other calls).
        self._tables: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None

    def _build(self, size: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Table in fp32 exactly as HF computes it: positions * inv_freq, then cos/sin."""
        inv_freq = 1.0 / (self.theta ** (torch.arange(0, self.head_dim, 2, dtype=torch.float) / self.head_dim))
        freqs = torch.arange(size, dtype=torch.float)[:, None] * inv_freq[None, :]
        emb = torch.cat((freqs, freqs), dim=-1)
        cos, sin = emb.cos().to(device), emb.sin().to(device)
        self._tables = tables = (cos, sin, signed_sin(sin))  # see signed_sin
        self.size = max(self.size, size)
        return tables

    def _covering(self, end: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(cos, sin, signed sin) covering positions [0, end) on `device` (grown by doubling: streams run long)."""
        tables = self._tables
        if tables is None or tables[0].device != device or end > tables[0].shape[0]:
            size = self.size
            while size < end:
                size *= 2
            tables = self._build(size, device)
        return tables

    def reserve(self, end: int, device: torch.device) -> None:
        """Build the tables for positions [0, end) now (exactly that many, unless they cover more already)."""
        tables = self._tables
        if tables is None or tables[0].device != device or end > tables[0].shape[0]:
            self._build(max(end, 0 if tables is None else tables[0].shape[0]), device)

    def table(self, end: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """cos/sin tables covering positions [0, end) on `device`."""
        cos, sin, _ = self._covering(end, device)
        return cos, sin

    def forward(self, start: int, length: int, positions: torch.Tensor | None, device: torch.device):
        """cos/signed_sin rows for contiguous positions (T, head_dim), or for an override (T or B, T, head_dim)."""
        end = start + length if positions is None else int(positions.max()) + 1
        cos, _, sin_signed = self._covering(end, device)
        if positions is None:
            return cos[start:end], sin_signed[start:end]
        return cos[positions], sin_signed[positions]


def signed_sin(sin: torch.Tensor) -> torch.Tensor:
    """sin with its first half negated, so rotate_half(x) * sin == roll(x, D/2) * signed_sin exactly."""
    half = sin.shape[-1] // 2
    return torch.cat((-sin[..., :half], sin[..., half:]), dim=-1)


def rope_signed(x: torch.Tensor, cos: torch.Tensor, sin_signed: torch.Tensor) -> torch.Tensor:
    """Rotate-half RoPE as 3 ops: x * cos + swap_halves(x) * signed_sin (HF's formula up to rounding)."""
    *lead, d = x.shape
    swapped = x.view(*lead, 2, d // 2).flip(-2).view(x.shape)  # a fresh tensor: safe to scale in place
    return torch.addcmul(swapped.mul_(sin_signed), x, cos)


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """x: (..., T, head_dim) rotated by RoPE; cos/sin as HF builds them, broadcast as (T, D) or (B, 1, T, D)."""
    return rope_signed(x, cos, signed_sin(sin))


_PASSES = threading.local()  # forward passes run in each thread (any DoeTransformer), for per-call stats


def passes_in_this_thread() -> int:
    """How many forward passes (`forward` / `forward_rows`) this thread has run: the difference over a call is
    that call's passes (a thread runs one call at a time; other threads' calls are not counted in it)."""
    return getattr(_PASSES, "n", 0)


def _count_pass() -> None:
    _PASSES.n = getattr(_PASSES, "n", 0) + 1


def _chunk_mask(start: int, length: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor | None:
    """The additive mask (0 / -inf) of `length` new tokens after `start` cached ones: query i sees keys up to
    start + i (SDPA's CPU kernel takes an additive mask as is; a boolean one it converts per layer). None for
    one token (it sees every key); with no cached tokens it is the plain causal mask."""
    if length == 1:
        return None
    return torch.full((length, start + length), float("-inf"), dtype=dtype, device=device).triu_(start + 1)


def _mask_dtype(x: torch.Tensor, lowp: torch.dtype | str | None) -> torch.dtype:
    """The chunk mask's dtype in a pass of hidden states `x` in weight form `lowp`: bf16 where the attention
    multiplies in bf16 (its scores are bf16; 0 / -inf are exact there), else the hidden states' dtype."""
    return torch.bfloat16 if lowp == torch.bfloat16 else x.dtype


class ForwardContext(NamedTuple):
    """What every layer of one forward call shares: RoPE rows, the cache and the attention mask."""

    cos: torch.Tensor  # (T, 1, head_dim) or (B, T, 1, head_dim): broadcast over (B, T, heads, head_dim)
    sin_signed: torch.Tensor  # see signed_sin
    cache: KVCache | None
    start: int  # cache slot of the first new token
    mask: torch.Tensor | None  # additive (T, start + T) for a chunk after cached tokens, else None
    causal: bool
    lowp: torch.dtype | str | None  # the fused linears' weight form in this pass (Fused.weights), None = as stored
    # forward_rows: batch row b attends in its own cache, (cache, its first new slot, its mask) per row
    rows: tuple[tuple[KVCache, int, torch.Tensor | None], ...] | None = None


class Fused:
    """Parameters of several modules turned into views of shared tensors, so one op serves them all.

    Names, shapes, values, state_dict, load_state_dict and in-place optimizer updates are unchanged. If any
    member is replaced (`.to()`, a new Parameter), `valid()` turns False and the caller uses the members.
    """

    def __init__(self, modules: list[nn.Module], qint8_out: bool = True, **tensors: torch.Tensor | None):
        self.__dict__.update(tensors)
        self.members = modules
        self.qint8_out = qint8_out  # False: the QINT8 form keeps out_weight exact
        # (parameter dict, name, address): checked every call, so no Module.__getattr__ in the loop
        self._slots = [(m._parameters, name, p.data_ptr()) for m in modules for name, p in m._parameters.items()
                       if p is not None]
        # per form (a prefill's bf16, a decoding step's INT8: both in one frame): (member versions, copies)
        self._copies: dict[torch.dtype | str, tuple[tuple[int, ...], tuple]] = {}

    def valid(self) -> bool:
        """True while every member still is a view into the shared tensors."""
        for params, name, ptr in self._slots:
            p = params[name]
            if p is None or p.data_ptr() != ptr:
                return False
        return True

    def weights(self, form: torch.dtype | str | None = None) -> tuple:
        """(weight, bias, out_weight, out_bias), or copies in another form: a dtype, or INT8 (the matrices as
        Int8Weight), made again after any in-place change of a member (an optimizer step bumps its version)."""
        tensors = (self.weight, self.bias, self.out_weight, self.out_bias)
        if form is None or form == self.weight.dtype:
            return tensors
        versions = tuple(params[name]._version for params, name, _ in self._slots)
        held = self._copies.get(form)
        if held is None or held[0] != versions:
            if form == INT8:
                copies = (quantize_int8(self.weight), self.bias,
                          None if self.out_weight is None else quantize_int8(self.out_weight), self.out_bias)
            elif form == QINT8:  # the biases go into the packed matrices
                out = (self.out_weight, self.out_bias)
                if self.qint8_out and self.out_weight is not None:
                    out = (pack_qint8(*out), None)
                copies = (pack_qint8(self.weight, self.bias), None, *out)
            else:
                copies = tuple(None if t is None else t.to(form) for t in tensors)
            self._copies[form] = held = (versions, copies)
        return held[1]


class Int8Weight(NamedTuple):
    """A linear's weight [out, in] as int8 rows and one bf16 scale per row (symmetric, per output channel)."""

    rows: torch.Tensor  # int8 [out, in], contiguous
    scales: torch.Tensor  # bf16 [out]

    def narrow(self, start: int, stop: int) -> Int8Weight:
        """Output rows [start, stop)."""
        return Int8Weight(self.rows[start:stop], self.scales[start:stop])


def quantize_int8(weight: torch.Tensor) -> Int8Weight:
    """Round each output row to int8 steps of its own scale (max |w| / 127, itself rounded to bf16 first, so
    the int8 values absorb the scale's rounding): weight-only quantization for matrix-vector passes."""
    w = weight.detach().float()
    scales = (w.abs().amax(1) / 127).clamp_min(torch.finfo(torch.bfloat16).tiny).to(torch.bfloat16)
    rows = (w / scales.float()[:, None]).round_().clamp_(-128, 127).to(torch.int8).contiguous()
    return Int8Weight(rows, scales)


class PackedInt8(NamedTuple):
    """A linear as the CPU quantized engine's packed int8 matrix (per output channel scales) and bias."""

    params: torch.ScriptObject  # torch.ops.quantized.linear_prepack's result
    reduce_range: bool  # activations in 7 bits: fbgemm's AVX2 kernels sum u8 x s8 pairs in int16


def pack_qint8(weight: torch.Tensor, bias: torch.Tensor | None) -> PackedInt8:
    """`weight` [out, in] rounded to int8 steps of one scale per output row, packed for
    torch.ops.quantized.linear_dynamic, which quantizes each pass's activations (per tensor) on the fly."""
    w = weight.detach().float().contiguous()
    scales = (w.abs().amax(1) / 127).clamp_min(torch.finfo(torch.float32).tiny).double()
    with warnings.catch_warnings():
        # torch 2.13 deprecates quantized tensors; qint8_available() turns the form off once they are gone
        warnings.filterwarnings("ignore", message=".*quantized tensor creation functions.*")
        q = torch.quantize_per_channel(w, scales, torch.zeros_like(scales, dtype=torch.long), 0, torch.qint8)
    params = torch.ops.quantized.linear_prepack(q, None if bias is None else bias.detach().float())
    return PackedInt8(params, torch.backends.quantized.engine in ("fbgemm", "x86"))


def qint8_available() -> bool:
    """Whether this torch has a CPU quantized engine with the dynamic int8 linear (fbgemm/x86 or qnnpack)."""
    return (hasattr(torch, "quantize_per_channel") and hasattr(torch.ops.quantized, "linear_dynamic")
            and torch.backends.quantized.engine in torch.backends.quantized.supported_engines
            and torch.backends.quantized.engine != "none")


def int8_kernel_available() -> bool:
    """Whether this torch has the CPU int8-weight x bf16-activation matrix kernel (a private op since 2.3)."""
    return hasattr(torch.ops.aten, "_weight_int8pack_mm")


def auto_prefill_dtype(device: torch.device | str, weight_dtype: torch.dtype) -> torch.dtype | str | None:
    """For fp32 weights on a CPU: bfloat16 where it multiplies bf16 natively (it halves the prefill matmuls),
    else QINT8 on AVX2 where torch has the int8 engine (bf16 is emulated there, slower), else None; None on
    GPUs too (the weights are bf16/fp16 already)."""
    if torch.device(device).type != "cpu" or weight_dtype != torch.float32:
        return None
    flags = cpu_info()["flags"]  # empty where unknown (not Linux): stay exact
    if any(flag in flags for flag in BF16_CPU_FLAGS):
        return torch.bfloat16
    return QINT8 if any(flag in flags for flag in INT8_CPU_FLAGS) and qint8_available() else None


def cpu_info() -> dict[str, object]:
    """The first CPU's model name ("AMD EPYC" alone on some VMs: with its family and model numbers) and
    feature flags from /proc/cpuinfo ({"model": "", "flags": []} elsewhere)."""
    info: dict[str, object] = {"model": "", "flags": []}
    fields: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "flags":
                    info["flags"] = value.split()
                    break
                fields.setdefault(key, value.strip())
    except OSError:
        pass
    if fields.get("model name"):
        family, model = fields.get("cpu family", "?"), fields.get("model", "?")
        info["model"] = f"{fields['model name']} (family {family}, model {model})"
    return info


PREFILL_DTYPE_NAMES = ("auto", "weights", "bfloat16", "int8")  # a parameter / CLI option's values


def prefill_dtype_from_name(name: str) -> torch.dtype | str | None:
    """'auto' -> 'auto' (from_pretrained decides), 'weights' -> None (exact), 'bfloat16' -> torch.bfloat16,
    'int8' -> QINT8."""
    if name not in PREFILL_DTYPE_NAMES:
        raise ValueError(f"prefill dtype {name!r}: expected one of {', '.join(PREFILL_DTYPE_NAMES)}")
    return {"auto": "auto", "weights": None, "bfloat16": torch.bfloat16, "int8": QINT8}[name]


DECODE_WEIGHTS_NAMES = ("auto", "weights", INT8)  # a parameter / CLI option's values


def decode_weights_from_name(name: str) -> str | None:
    """'auto' -> 'auto' (from_pretrained decides), 'weights' -> None (exact), 'int8' -> INT8."""
    if name not in DECODE_WEIGHTS_NAMES:
        raise ValueError(f"decode weights {name!r}: expected one of {', '.join(DECODE_WEIGHTS_NAMES)}")
    return None if name == "weights" else name


def form_name(form: torch.dtype | str | None) -> str:
    """A prefill dtype or decode weight form as the parameter value that selects it (the inverse of
    prefill_dtype_from_name / decode_weights_from_name): None -> 'weights', torch.bfloat16 -> 'bfloat16'."""
    if form == QINT8:
        return "int8"
    return "weights" if form is None else str(form).removeprefix("torch.")


def auto_decode_weights(device: torch.device | str, weight_dtype: torch.dtype) -> str | None:
    """INT8 where auto_prefill_dtype picks bf16 (fp32 weights on a CPU with native bf16 products: the int8 kernel
    takes bf16 activations) and this torch has the kernel, else None."""
    if auto_prefill_dtype(device, weight_dtype) != torch.bfloat16 or not int8_kernel_available():
        return None
    return INT8


def linear(x: torch.Tensor, weight: torch.Tensor | Int8Weight, bias: torch.Tensor | None) -> torch.Tensor:
    """F.linear computed in the weight's dtype (an Int8Weight: bf16 activations times int8 rows, fp32
    accumulation in the kernel; a PackedInt8: x quantized to int8 for the pass, int32 accumulation); the result
    comes back in x's dtype."""
    if isinstance(weight, PackedInt8):
        y = torch.ops.quantized.linear_dynamic(x.reshape(-1, x.shape[-1]).float(), weight.params, weight.reduce_range)
        return y.view(*x.shape[:-1], y.shape[-1]).to(x.dtype)
    if isinstance(weight, Int8Weight):
        rows = x.reshape(-1, x.shape[-1]).to(torch.bfloat16)
        y = torch.ops.aten._weight_int8pack_mm(rows, weight.rows, weight.scales)
        y = y.view(*x.shape[:-1], weight.rows.shape[0]).to(x.dtype)
        return y if bias is None else y + bias
    if weight.dtype == x.dtype:
        return F.linear(x, weight, bias)
    return F.linear(x.to(weight.dtype), weight, bias).to(x.dtype)


@torch.no_grad()
def fuse_linears(linears: list[nn.Linear], out: nn.Linear, qint8_out: bool = True) -> Fused:
    """Linears on the same input as one input-major [in, sum(out)] weight: one matmul instead of several.

    `out`, the linear that follows (o_proj, down_proj), keeps its weight; holding it here spares a module call.
    `qint8_out` False keeps it exact in the QINT8 form.
    """
    weight_t = torch.cat([lin.weight for lin in linears]).t().contiguous()
    bias = torch.cat([lin.bias for lin in linears]) if linears[0].bias is not None else None
    offset = 0
    for lin in linears:
        lin.weight.data = weight_t[:, offset : offset + lin.out_features].t()
        if bias is not None:
            lin.bias.data = bias[offset : offset + lin.out_features]
        offset += lin.out_features
    return Fused([*linears, out], qint8_out, weight=weight_t.t(), bias=bias, out_weight=out.weight, out_bias=out.bias)


@torch.no_grad()
def fuse_qk_norms(q_norm: QKNorm, k_norm: QKNorm) -> Fused:
    """q_norm and k_norm stacked as weight/bias (2, rows, head_dim), for q and k viewed as (B, T, 2, heads, D)."""
    weight = torch.stack([q_norm.weight, k_norm.weight])
    bias = torch.stack([q_norm.bias, k_norm.bias])
    for i, norm in enumerate((q_norm, k_norm)):
        norm.weight.data, norm.bias.data = weight[i], bias[i]
    return Fused([q_norm, k_norm], weight=weight, bias=bias)


class Attention(nn.Module):
    """Causal self-attention with qk-norm, RoPE, optional GQA and a KV cache."""

    def __init__(self, config: TransformerConfig):
        super().__init__()
        c = config
        self.heads, self.kv_heads, self.head_dim = c.num_attention_heads, c.kv_heads, c.head_dim
        self.q_proj = nn.Linear(c.hidden_size, self.heads * self.head_dim, bias=c.attention_bias)
        self.k_proj = nn.Linear(c.hidden_size, self.kv_heads * self.head_dim, bias=c.attention_bias)
        self.v_proj = nn.Linear(c.hidden_size, self.kv_heads * self.head_dim, bias=c.attention_bias)
        self.o_proj = nn.Linear(c.hidden_size, c.hidden_size, bias=c.attention_bias)
        single = c.qk_norm_shape == "single"
        self.q_norm = QKNorm(1 if single else self.heads, self.head_dim)
        self.k_norm = QKNorm(1 if single else self.kv_heads, self.head_dim)
        # set by DoeTransformer.set_decode_layout: q/k/v as one linear, q/k norms as one (multi-head only)
        self.fused: Fused | None = None
        self.fused_norm: Fused | None = None

    def forward(self, x: torch.Tensor, ctx: ForwardContext, layer: int, last_only: bool = False) -> torch.Tensor:
        """x: (B, T, hidden); returns (B, T, hidden), or (B, 1, hidden) for the last position alone with
        `last_only` (the keys and values of every position still go into the cache)."""
        B, T, _ = x.shape
        H, KV, D = self.heads, self.kv_heads, self.head_dim
        fused, norm = self.fused, self.fused_norm
        if fused is not None and fused.valid():
            weight, bias, out_weight, out_bias = fused.weights(ctx.lowp)
            qkv = linear(x, weight, bias)  # slices of one output are views: no split, no copies
            q, k, v = qkv[..., : H * D], qkv[..., H * D : (H + KV) * D], qkv[..., (H + KV) * D :]
        else:
            fused = None
            q, k, v = self.q_proj(x), self.k_proj(x), self.v_proj(x)
        # qk-norm and RoPE in (B, T, heads, D), as the projections come out; the transposes are views
        if fused is not None and norm is not None and norm.valid():
            # q and k side by side as (B, T, 2, H, D): one LayerNorm, one affine and one RoPE serve both
            qk = F.layer_norm(qkv[..., : 2 * H * D].view(B, T, 2, H, D), (D,), None, None, eps=QK_NORM_EPS)
            qk = torch.addcmul(norm.bias, qk, norm.weight).view(B, T, 2 * H, D)
            qk = rope_signed(qk, ctx.cos, ctx.sin_signed)
            q, k = qk[:, :, :H], qk[:, :, H:]
        else:
            q = rope_signed(self.q_norm(q.view(B, T, H, D)), ctx.cos, ctx.sin_signed)
            k = rope_signed(self.k_norm(k.view(B, T, KV, D)), ctx.cos, ctx.sin_signed)
        k, v = k.transpose(1, 2), v.view(B, T, KV, D).transpose(1, 2)
        mask, causal = ctx.mask, ctx.causal
        if last_only and T > 1 and ctx.rows is None:  # every key goes into the cache, one query attends
            q, T, mask, causal = q[:, -1:], 1, None, False  # the last query sees every key: no mask
        # a bf16 pass (prefill_dtype) multiplies in bf16 in the attention too
        lowp = torch.bfloat16 if ctx.lowp == torch.bfloat16 else None
        if ctx.rows is not None:  # one cache per batch row: the linears ran on all rows at once
            y = torch.cat([_cached_attention(q[b:b + 1], k[b:b + 1], v[b:b + 1], cache, layer, start, row_mask,
                                             False, lowp)
                           for b, (cache, start, row_mask) in enumerate(ctx.rows)])
        else:
            y = _cached_attention(q, k, v, ctx.cache, layer, ctx.start, mask, causal, lowp)
        y = y.transpose(1, 2).reshape(B, T, H * D)
        return self.o_proj(y) if fused is None else linear(y, out_weight, out_bias)


def _cached_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, cache: KVCache | None, layer: int,
                      start: int, mask: torch.Tensor | None, causal: bool,
                      lowp: torch.dtype | None = None) -> torch.Tensor:
    """q (B, T, heads, D), new k/v (B, kv_heads, T, D): written into `cache` at `start` (when given), then
    attention over everything it holds; returns (B, heads, T, D)."""
    if cache is not None:
        if k.dtype != cache.dtype:
            k, v = k.to(cache.dtype), v.to(cache.dtype)
        k, v = cache.write(layer, start, k, v)
        if k.dtype != q.dtype:
            k, v = k.to(q.dtype), v.to(q.dtype)
    if lowp is not None and q.shape[1] > 1:
        return _lowp_attention(q, k, v, mask, causal, lowp)
    return F.scaled_dot_product_attention(q.transpose(1, 2), k, v, attn_mask=mask, is_causal=causal,
                                          enable_gqa=k.shape[1] != q.shape[2])


LOWP_SCORES = 1 << 24  # _lowp_attention's largest score block (elements): queries go in chunks beyond it


def _lowp_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None, causal: bool,
                    lowp: torch.dtype) -> torch.Tensor:
    """Attention whose two products run in `lowp` (bf16), for (B, T, heads, D) queries and (B, kv_heads, S, D)
    keys/values; returns (B, heads, T, D) in q's dtype.

    On a CPU with native bf16 products both matrix products take about half the time of fp32 ones, while
    SDPA's CPU kernel is no faster for bf16 inputs than for fp32 ones. The scores stay bf16 (the mask's
    0 / -inf add exactly there); the softmax sums in fp32. The query groups of a kv head (GQA) share one
    product. Queries go in chunks whose scores hold at most LOWP_SCORES elements (32 MiB in bf16): a long
    prompt of a large model never holds all of its (heads, T, S) scores at once, as SDPA's kernel does not.
    The mask should be bf16 too (`_mask_dtype`: the forward builds it so, once per pass): an fp32 one gives
    the same result, but turns each layer's in-place add into a promoted copy of the score block."""
    B, T, H, D = q.shape
    KV, S = k.shape[1], k.shape[2]
    G = H // KV
    if causal and mask is None:
        mask = _chunk_mask(S - T, T, lowp, q.device)
    keys, values = k.to(lowp).transpose(-1, -2), v.to(lowp)
    step = max(1, LOWP_SCORES // (B * H * S))
    out = []
    for a in range(0, T, step):
        part = q[:, a:a + step]
        t = part.shape[1]
        qg = (part * D ** -0.5).to(lowp).transpose(1, 2).reshape(B, KV, G * t, D)
        scores = torch.matmul(qg, keys).view(B, KV, G, t, S)
        if mask is not None:
            scores.add_(mask[a:a + t])
        probs = torch.softmax(scores, -1).view(B, KV, G * t, S)  # accumulated in fp32, stored in lowp
        out.append(torch.matmul(probs, values).view(B, H, t, D))
    return (out[0] if len(out) == 1 else torch.cat(out, 2)).to(q.dtype)


class MLP(nn.Module):
    """SwiGLU: down(silu(gate(x)) * up(x))."""

    def __init__(self, config: TransformerConfig):
        super().__init__()
        c = config
        self.gate_proj = nn.Linear(c.hidden_size, c.intermediate_size, bias=c.mlp_bias)
        self.up_proj = nn.Linear(c.hidden_size, c.intermediate_size, bias=c.mlp_bias)
        self.down_proj = nn.Linear(c.intermediate_size, c.hidden_size, bias=c.mlp_bias)
        self.fused: Fused | None = None  # gate+up, set by DoeTransformer.set_decode_layout
        self.hidden = c.intermediate_size

    def forward(self, x: torch.Tensor, lowp: torch.dtype | str | None = None) -> torch.Tensor:
        fused = self.fused
        if fused is None or not fused.valid():
            return self.down_proj(F.silu(self.gate_proj(x)) * self.up_proj(x))
        weight, bias, out_weight, out_bias = fused.weights(lowp)
        gate_up = linear(x, weight, bias)
        gate, up = gate_up[..., : self.hidden], gate_up[..., self.hidden :]
        return linear(F.silu(gate) * up, out_weight, out_bias)


class Block(nn.Module):
    """Pre-norm block `x + f(norm(x))`, or swin-norm `x + norm(f(x))` (Chameleon-34B)."""

    def __init__(self, config: TransformerConfig):
        super().__init__()
        self.self_attn = Attention(config)
        self.mlp = MLP(config)
        self.input_layernorm = RMSNorm(config.hidden_size, config.rms_norm_eps)
        self.post_attention_layernorm = RMSNorm(config.hidden_size, config.rms_norm_eps)
        self.swin_norm = config.swin_norm
        self.dropout = nn.Dropout(config.dropout)

    def forward(self, x: torch.Tensor, ctx: ForwardContext, layer: int, last_only: bool = False) -> torch.Tensor:
        """x: (B, T, hidden) -> (B, T, hidden); with `last_only` (B, 1, hidden), the last position's alone
        (every position's keys and values still go into the cache)."""
        # dropout only while training with p > 0: a no-op module call per branch is measurable per token
        drop = self.dropout if self.training and self.dropout.p > 0 else _identity
        last = (lambda t: t[:, -1:]) if last_only else _identity
        if self.swin_norm:
            x = last(x) + drop(self.input_layernorm(self.self_attn(x, ctx, layer, last_only)))
            return x + drop(self.post_attention_layernorm(self.mlp(x, ctx.lowp)))
        x = last(x) + drop(self.self_attn(self.input_layernorm(x), ctx, layer, last_only))
        return x + drop(self.mlp(self.post_attention_layernorm(x), ctx.lowp))


def _identity(x: torch.Tensor) -> torch.Tensor:
    """Stand-in for dropout at inference."""
    return x


class DecoderStack(nn.Module):
    """The `model.*` namespace of ChameleonForConditionalGeneration (without the VQ model)."""

    def __init__(self, config: TransformerConfig):
        super().__init__()
        self.embed_tokens = nn.Embedding(config.vocab_size, config.hidden_size)
        self.layers = nn.ModuleList(Block(config) for _ in range(config.num_hidden_layers))
        self.norm = RMSNorm(config.hidden_size, config.rms_norm_eps)


class DoeTransformer(nn.Module):
    """Chameleon causal LM: ids (B, T) -> logits (B, T, V), with an optional KV cache."""

    def __init__(self, config: TransformerConfig):
        super().__init__()
        self.config = config
        self.model = DecoderStack(config)
        self.lm_head = nn.Linear(config.hidden_size, config.vocab_size, bias=False)
        self.rotary = Rotary(config.head_dim, config.rope_theta, config.max_position_embeddings)
        # set_prefill_dtype: the dtype (or QINT8) of the decoder's linears in passes of >= PREFILL_MIN_TOKENS tokens
        self.prefill_dtype: torch.dtype | str | None = None
        # set_decode_weights: INT8 = the linears and the output layer of shorter passes use int8 weights
        self.decode_weights: str | None = None
        self.head: Fused | None = None  # lm_head's weight, for its int8 copy (set_decode_layout)
        self.apply(self._init_weights)

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        """Normal(0, 0.02) for linears and embeddings, zero biases (norms init themselves to identity)."""
        if isinstance(module, (nn.Linear, nn.Embedding)):
            nn.init.normal_(module.weight, mean=0.0, std=INIT_STD)
        if isinstance(module, nn.Linear) and module.bias is not None:
            nn.init.zeros_(module.bias)

    def forward(
        self,
        input_ids: torch.Tensor | None,
        cache: KVCache | None = None,
        inputs_embeds: torch.Tensor | None = None,
        positions: torch.Tensor | None = None,
        last_only: bool = False,
        vocab: range | None = None,
        read: Sequence[int] | torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Logits (B, T, V), or (B, 1, V) with `last_only`; only the ids of `vocab` (a range: (B, T,
        len(vocab))) when the caller needs no others (the output layer is the widest matrix), and only at
        the positions `read` when the caller reads no others: positions of every row (B, len(read), ...),
        in that order, or a (B, T) bool mask (N, ...), its True positions in row-major order (training:
        `sequence.loss_targets`).

        With a cache, positions continue from `cache.position` and the new K/V are appended. `positions`
        (T,) or (B, T) overrides the absolute RoPE positions; the cache then continues after the last one.
        """
        _count_pass()
        x = self.model.embed_tokens(input_ids) if inputs_embeds is None else inputs_embeds
        B, T, _ = x.shape
        start = 0
        if cache is not None:
            if cache.batch != B:
                raise ValueError(f"cache batch {cache.batch} != input batch {B}")
            start = cache.reserve(T)
        first = cache.position if cache is not None else 0
        if positions is not None:
            positions = positions.to(x.device)
        cos, sin_signed = self.rotary(first, T, positions, x.device)
        lowp = self._weight_form(T)
        mask = _chunk_mask(start, T, _mask_dtype(x, lowp), x.device) if start > 0 else None
        # rows (.., T, 1, D) broadcast over the heads of (B, T, heads, D); one query after the cache sees
        # every key, and with no earlier tokens a chunk is plain causal
        cos, sin_signed = cos.to(x.dtype).unsqueeze(-2), sin_signed.to(x.dtype).unsqueeze(-2)
        ctx = ForwardContext(cos, sin_signed, cache, start, mask, start == 0 and T > 1, lowp)
        final = len(self.model.layers) - 1
        # the last layer computes the output of the last position alone (its keys and values of all)
        for i, layer in enumerate(self.model.layers):
            x = layer(x, ctx, i, last_only and i == final)
        if cache is not None:
            cache.advance(T, None if positions is None else int(positions.max()) + 1)
        if isinstance(read, torch.Tensor) and read.dtype == torch.bool:
            x = x[read]
        elif read is not None:
            x = x[:, list(read)]
        return self._logits(x, ctx.lowp, last_only, vocab)

    def forward_rows(self, input_ids: torch.Tensor, caches: Sequence[KVCache], last_only: bool = False,
                     vocab: range | None = None) -> torch.Tensor:
        """`forward` of B rows (B, T) where row b continues `caches[b]` (batch 1 each, any lengths): the
        linear layers and the output layer run once for all rows, which costs about what one row costs in
        a decoding step (their weights stream from memory once); attention runs per row in its cache.
        Classifier-free guidance feeds each image token to the conditional and the unconditional branch so.
        Row b equals `forward(input_ids[b:b+1], caches[b])` up to float rounding."""
        B, T = input_ids.shape
        if B != len(caches) or any(c.batch != 1 for c in caches):
            raise ValueError(f"forward_rows: {B} rows need {B} caches of batch 1")
        _count_pass()
        x = self.model.embed_tokens(input_ids)
        starts = [c.reserve(T) for c in caches]
        positions = torch.stack([torch.arange(c.position, c.position + T) for c in caches]).to(x.device)
        cos, sin_signed = self.rotary(0, T, positions, x.device)
        cos, sin_signed = cos.to(x.dtype).unsqueeze(-2), sin_signed.to(x.dtype).unsqueeze(-2)
        lowp = self._weight_form(T)
        rows = tuple((c, s, _chunk_mask(s, T, _mask_dtype(x, lowp), x.device)) for c, s in zip(caches, starts))
        ctx = ForwardContext(cos, sin_signed, None, 0, None, False, lowp, rows)
        for i, layer in enumerate(self.model.layers):
            x = layer(x, ctx, i)
        for c in caches:
            c.advance(T)
        return self._logits(x, ctx.lowp, last_only, vocab)

    def _weight_form(self, tokens: int) -> torch.dtype | str | None:
        """The linears' weight form of a pass of `tokens` tokens per row (set_prefill_dtype / set_decode_weights)."""
        return self.prefill_dtype if tokens >= PREFILL_MIN_TOKENS else self.decode_weights

    def _logits(self, x: torch.Tensor, lowp: torch.dtype | str | None, last_only: bool,
                vocab: range | None) -> torch.Tensor:
        """The final norm and the output layer over the last hidden states (all positions or the last)."""
        if last_only:
            x = x[:, -1:]
        x = self.model.norm(x)
        if vocab is not None and (vocab.step != 1 or not 0 <= vocab.start < vocab.stop <= self.config.vocab_size):
            raise ValueError(f"vocab must be a contiguous range inside [0, {self.config.vocab_size}), got {vocab}")
        head = self.head
        if lowp == INT8 and head is not None and head.valid():
            weight = head.weights(INT8)[0]
            return linear(x, weight if vocab is None else weight.narrow(vocab.start, vocab.stop), None)
        if vocab is None:
            return self.lm_head(x)
        return F.linear(x, self.lm_head.weight[vocab.start : vocab.stop])

    @torch.inference_mode()
    def prefill(self, input_ids: torch.Tensor, cache: KVCache) -> torch.Tensor:
        """Append a prompt chunk (B, T) to the cache; returns the last position's logits (B, V)."""
        return self(input_ids, cache, last_only=True)[:, -1]

    @torch.inference_mode()
    def step(self, token: torch.Tensor | int, cache: KVCache) -> torch.Tensor:
        """Append one token per batch row ((B,), (B, 1) or int) and return its logits (B, V)."""
        if not isinstance(token, torch.Tensor):
            token = torch.tensor([token], device=self.lm_head.weight.device)
        return self(token.reshape(cache.batch, 1), cache)[:, -1]

    def new_cache(self, batch: int = 1, max_tokens: int | None = None, dtype: torch.dtype | None = None) -> KVCache:
        """A cache on this model's device (dtype: the model's on GPU, fp32 on CPU unless given)."""
        device = self.lm_head.weight.device
        if dtype is None:
            dtype = torch.float32 if device.type == "cpu" else self.lm_head.weight.dtype
        return KVCache(self.config, batch, max_tokens, device, dtype)

    @torch.no_grad()
    def set_decode_layout(self, enabled: bool = True) -> DoeTransformer:
        """Fuse q/k/v, gate/up and the q/k norms, stored input-major (same names, shapes and values).

        Decoding one token is a matrix-vector product per linear, bound by how fast the weights stream
        from memory; on CPU BLAS streams a wide input-major [in, out] matrix several times faster than the
        usual [out, in] one, and one wide product beats three narrow ones. For the narrow o_proj and
        down_proj (out = hidden) [out, in] is as fast or faster, so they stay. Training and DDP want the
        default layout, so this is opt-in (load_transformer turns it on; call again after `.to()`).
        Converts one layer at a time: peak extra memory is one layer's weights.
        """
        for block in self.model.layers:
            attn, mlp = block.self_attn, block.mlp
            attn.fused = attn.fused_norm = mlp.fused = None
            for p in (p for m in (attn, mlp) for p in m.parameters()):
                if not p.is_contiguous() or p.untyped_storage().nbytes() != p.nbytes:  # out of an old fusion
                    p.data = p.data.clone(memory_format=torch.contiguous_format)
            if enabled:
                attn.fused = fuse_linears([attn.q_proj, attn.k_proj, attn.v_proj], attn.o_proj)
                if attn.heads == attn.kv_heads:
                    attn.fused_norm = fuse_qk_norms(attn.q_norm, attn.k_norm)
                # down_proj's input, silu(gate) * up, is heavy-tailed: int8 with one scale per pass cost accuracy
                # there (held-out teacher-forced CE +2.3% on descriptions); the other linears in int8 cost <= 0.1%
                mlp.fused = fuse_linears([mlp.gate_proj, mlp.up_proj], mlp.down_proj, qint8_out=False)
        if self.lm_head.weight is not self.model.embed_tokens.weight:  # a tied table stays row-major for lookups
            w = self.lm_head.weight.data
            self.lm_head.weight.data = w.t().contiguous().t() if enabled else w.contiguous()
        self.head = Fused([self.lm_head], weight=self.lm_head.weight, bias=None, out_weight=None, out_bias=None) \
            if enabled else None
        return self

    def set_prefill_dtype(self, dtype: torch.dtype | str | None) -> DoeTransformer:
        """Run the decoder's linear layers of multi-token passes (prefill, plan mask pass) in `dtype`
        (bfloat16), with fp32 accumulation in the kernel, or as QINT8 (CPU only: int8 weights, one scale per
        output row, times the pass's activations quantized to int8, int32 accumulation; the MLP's down_proj stays
        in the model's dtype). With bfloat16 the attention's two products in those passes run in bf16 too
        (`_lowp_attention`). Norms, the softmax's sums, the residual stream, the KV cache and the logits keep
        the model's dtype. None = off. Needs the decode layout (set_decode_layout)."""
        if dtype == QINT8:
            if not qint8_available():
                raise ValueError("prefill dtype int8 needs a CPU quantized engine (torch.backends.quantized)")
            if self.lm_head.weight.device.type != "cpu":
                raise ValueError(f"prefill dtype int8 runs on the CPU only, not {self.lm_head.weight.device}")
        elif dtype is not None and not dtype.is_floating_point:
            raise ValueError(f"prefill dtype must be a floating dtype, {QINT8!r} or None, got {dtype}")
        self.prefill_dtype = dtype
        return self

    def set_decode_weights(self, form: str | None) -> DoeTransformer:
        """INT8: passes of fewer than PREFILL_MIN_TOKENS tokens (decoding steps) multiply bf16 activations by
        int8 copies of the decoder's linears and the output layer (one scale per output row, fp32 accumulation
        in the kernel). A step is a chain of matrix-vector products bound by how fast the weights stream from
        memory, and int8 rows stream 4x fewer bytes. The copies are made on first use and again after any
        change of the weights. None = the weights as stored (exact). Needs the decode layout."""
        if form not in (None, INT8):
            raise ValueError(f"decode weights must be None or {INT8!r}, got {form!r}")
        if form == INT8 and not int8_kernel_available():
            raise ValueError("decode weights int8 need torch.ops.aten._weight_int8pack_mm (torch >= 2.3)")
        self.decode_weights = form
        return self

    def no_decay_parameter_names(self) -> list[str]:
        """Parameters to keep out of weight decay: norms (incl. qk-norm), biases and the embedding table."""
        return [
            name
            for name, p in self.named_parameters()
            if name == "model.embed_tokens.weight" or name.endswith(".bias") or "norm" in name or p.dim() < 2
        ]

    def num_parameters(self) -> int:
        """Total parameter count."""
        return sum(p.numel() for p in self.parameters())
