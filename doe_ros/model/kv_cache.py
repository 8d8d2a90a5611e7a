"""Preallocated per-layer key/value cache for incremental decoding (gpt-fast style).

The cache is the model's rolling context: it is kept across frames, forked for what-if prediction,
trimmed at the front for a sliding history window and truncated to discard speculative tokens.
Keys are stored after RoPE, so `position` (the next absolute RoPE position) is tracked separately from
`length` (tokens held): trimming the front drops tokens but positions keep counting, which keeps the
relative distances between the remaining and the new tokens right.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from doe_ros.model.transformer import TransformerConfig


def default_cache_dtype(device: torch.device | str) -> torch.dtype:
    """fp32 on CPU (bf16 matmuls are slow there), bf16 on accelerators."""
    return torch.float32 if torch.device(device).type == "cpu" else torch.bfloat16


class KVCache:
    """Per-layer K/V buffers of shape (batch, kv_heads, capacity, head_dim), grown by doubling when full."""

    def __init__(
        self,
        config: TransformerConfig,
        batch: int = 1,
        max_tokens: int | None = None,
        device: torch.device | str = "cpu",
        dtype: torch.dtype | None = None,
    ):
        capacity = max_tokens if max_tokens is not None else config.max_position_embeddings
        if batch < 1 or capacity < 1:
            raise ValueError(f"KVCache needs batch >= 1 and max_tokens >= 1, got {batch}, {capacity}")
        self.batch = batch
        self.num_layers = config.num_hidden_layers
        self.kv_heads = config.kv_heads
        self.head_dim = config.head_dim
        self.device = torch.device(device)
        self.dtype = dtype if dtype is not None else default_cache_dtype(self.device)
        self.length = 0  # tokens held
        self.position = 0  # absolute RoPE position of the next token
        self.keys = [self._empty(capacity) for _ in range(self.num_layers)]
        self.values = [self._empty(capacity) for _ in range(self.num_layers)]

    def _empty(self, capacity: int) -> torch.Tensor:
        """One uninitialised buffer; only the first `length` slots are ever read."""
        shape = (self.batch, self.kv_heads, capacity, self.head_dim)
        # a normal tensor even when allocated inside inference_mode (prefill/step grow the cache there):
        # an inference tensor could not be updated in place later, outside inference mode
        with torch.inference_mode(False):
            return torch.empty(shape, device=self.device, dtype=self.dtype)

    @property
    def capacity(self) -> int:
        """Tokens the buffers hold before they must grow."""
        return self.keys[0].shape[2]

    @property
    def nbytes(self) -> int:
        """Bytes allocated for all layers' keys and values."""
        return 2 * sum(k.numel() * k.element_size() for k in self.keys)

    def reserve(self, n: int) -> int:
        """Make room for n more tokens (growing by doubling, never per step) and return the write offset."""
        need = self.length + n
        if need > self.capacity:
            capacity = max(need, 2 * self.capacity)
            for buffers in (self.keys, self.values):
                for i, old in enumerate(buffers):
                    new = self._empty(capacity)
                    new[:, :, : self.length].copy_(old[:, :, : self.length])
                    buffers[i] = new
        return self.length

    def write(self, layer: int, start: int, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Store k/v (B, kv_heads, T, head_dim) at `start` and return views of everything up to them."""
        n = k.shape[2]
        keys, values = self.keys[layer], self.values[layer]
        keys.narrow(2, start, n).copy_(k)
        values.narrow(2, start, n).copy_(v)
        return keys.narrow(2, 0, start + n), values.narrow(2, 0, start + n)

    def advance(self, n: int, next_position: int | None = None) -> None:
        """Commit n tokens written by every layer; positions continue at `next_position` if given."""
        self.length += n
        self.position = self.position + n if next_position is None else next_position

    def fork(self) -> KVCache:
        """An independent copy: what the fork appends, trims or truncates never touches this cache."""
        other = KVCache.__new__(KVCache)
        other.__dict__.update(self.__dict__)
        other.keys = [self._copy(k) for k in self.keys]
        other.values = [self._copy(v) for v in self.values]
        return other

    def _copy(self, buf: torch.Tensor) -> torch.Tensor:
        """A same-capacity buffer with the held tokens copied (the rest stays uninitialised)."""
        new = self._empty(buf.shape[2])
        new[:, :, : self.length].copy_(buf[:, :, : self.length])
        return new

    def copy_span(self, start: int, end: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Copies of every layer's K/V in slots [start, end), to put back later with `append_span`."""
        if not 0 <= start <= end <= self.length:
            raise ValueError(f"copy_span({start}, {end}) with {self.length} tokens held")
        return [(k[:, :, start:end].clone(), v[:, :, start:end].clone()) for k, v in zip(self.keys, self.values)]

    def append_span(self, span: list[tuple[torch.Tensor, torch.Tensor]]) -> None:
        """Append K/V taken by `copy_span` (keys keep the RoPE positions they were computed at: append them
        where the cache's position is the one they started at)."""
        n = span[0][0].shape[2]
        start = self.reserve(n)
        for layer, (k, v) in enumerate(span):
            self.write(layer, start, k, v)
        self.advance(n)

    def trim_front(self, n: int) -> None:
        """Drop the oldest n tokens (sliding history window); `position` keeps counting."""
        if not 0 <= n <= self.length:
            raise ValueError(f"trim_front({n}) with {self.length} tokens held")
        if n == 0:
            return
        keep = self.length - n
        for buf in [*self.keys, *self.values]:
            _shift_front(buf, n, keep)
        self.length = keep

    def truncate(self, length: int) -> None:
        """Roll back to the first `length` tokens (discard speculative ones); positions roll back too."""
        if not 0 <= length <= self.length:
            raise ValueError(f"truncate({length}) with {self.length} tokens held")
        self.position -= self.length - length
        self.length = length

    def reset(self) -> None:
        """Forget everything (buffers are kept for reuse)."""
        self.length = 0
        self.position = 0

    def __repr__(self) -> str:
        return (
            f"KVCache(layers={self.num_layers}, batch={self.batch}, length={self.length}, "
            f"position={self.position}, capacity={self.capacity}, dtype={self.dtype})"
        )


SHIFT_BLOCKS = 8  # _shift_front moves a trim's kept slots in at most this many blocks


def _shift_front(buf: torch.Tensor, n: int, keep: int) -> None:
    """Move slots [n, n + keep) of a (B, heads, slots, D) buffer to [0, keep) in blocks of n slots: no
    block's source overlaps its destination, and each is read before a later block overwrites it, so no
    copy of the whole span is needed first. A short trim of a long cache copies the span instead."""
    if n * SHIFT_BLOCKS < keep:
        buf[:, :, :keep].copy_(buf[:, :, n : n + keep].clone())
        return
    for a in range(0, keep, n):
        b = min(a + n, keep)
        buf[:, :, a:b].copy_(buf[:, :, a + n : b + n])
