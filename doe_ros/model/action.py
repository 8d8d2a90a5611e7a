"""Action tokenizer: waypoints (dx, dy, yaw) <-> `[BOA, x-bin, y-bin, yaw-bin, EOA]`, plus number tokens.

Bins follow Doe-1's released decoder (reference/doe1_lumina.md §1.5): x and y share 4000 bins of 0.02 m over
[-20, 60) m, yaw has 340 bins of 0.01 rad over [-1.7, 1.7). Numbers in text reuse the x/y bins (paper eq. 5).
The bin embeddings are fixed sinusoids (paper eq. 5: scale 10000 for displacements, 1000 for yaw), frozen
(zero gradient) and kept out of weight decay by the trainer.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Sequence

import numpy as np
import torch
from torch import nn

from doe_ros.model.vocab import VocabLayout

TOKENS_PER_WAYPOINT = 5  # BOA, x, y, yaw, EOA


@dataclass(frozen=True)
class ActionConfig:
    """Bin grids of the action/number tokenizer and the plan horizon (waypoints at 0.5 s steps)."""

    x_min: float = -20.0
    x_res: float = 0.02
    n_xy: int = 4000
    yaw_min: float = -1.7
    yaw_res: float = 0.01
    n_yaw: int = 340
    horizon: int = 6
    xy_scale: float = 10000.0   # sinusoid scale constant for displacement / number bins (paper §4.1)
    yaw_scale: float = 1000.0   # ... and for yaw bins

    def to_dict(self) -> dict[str, Any]:
        """Plain dict for config.json."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ActionConfig:
        """Inverse of `to_dict`; unknown keys are ignored so older configs keep loading."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


def _to_bins(values: np.ndarray, vmin: float, res: float, n: int) -> tuple[np.ndarray, int]:
    """Nearest bin index of each value (round half up), clipped to [0, n); returns (bins, how many clipped)."""
    values = np.asarray(values, dtype=np.float64)
    if not np.all(np.isfinite(values)):
        raise ValueError(f"action/number values must be finite, got {values}")
    raw = np.floor((values - vmin) / res + 0.5).astype(np.int64)
    clipped = int(np.count_nonzero((raw < 0) | (raw >= n)))
    return np.clip(raw, 0, n - 1), clipped


class ActionTokenizer:
    """Encodes waypoints and text numbers into the layout's bins; `clip_count` counts out-of-range values."""

    def __init__(self, cfg: ActionConfig, layout: VocabLayout):
        if layout.xy_count != cfg.n_xy or layout.yaw_count != cfg.n_yaw:
            raise ValueError(f"layout {layout.name} has {layout.xy_count} x/y and {layout.yaw_count} yaw bins, "
                             f"ActionConfig expects {cfg.n_xy} and {cfg.n_yaw}")
        self.cfg = cfg
        self.layout = layout
        self.clip_count = 0

    # ---------------------------------------------------------------- numbers (shared x/y bins)
    def value_to_number_id(self, v: float) -> int:
        """Token id of a number (metres or plain text number) on the 0.02 grid; clips and counts."""
        b, c = _to_bins(np.array([v]), self.cfg.x_min, self.cfg.x_res, self.cfg.n_xy)
        self.clip_count += c
        return self.layout.xy_start + int(b[0])

    def number_value(self, token_id: int) -> float:
        """Value of a number/x/y token id (rounded to the grid's 2 decimals to drop float noise)."""
        k = int(token_id) - self.layout.xy_start
        if not 0 <= k < self.cfg.n_xy:
            raise ValueError(f"id {token_id} is not a number token: expected {self.layout.number_ids()}")
        return round(self.cfg.x_min + k * self.cfg.x_res, 10)

    def is_number(self, token_id: int) -> bool:
        """Whether `token_id` is a number (x/y) bin."""
        return 0 <= int(token_id) - self.layout.xy_start < self.cfg.n_xy

    # ---------------------------------------------------------------- waypoints and plans
    def encode_plan(self, plan: np.ndarray | Sequence[Sequence[float]]) -> list[int]:
        """(p, 3) waypoints (dx, dy, yaw) -> 5 ids per waypoint `[BOA, x, y, yaw, EOA]`."""
        plan = np.asarray(plan, dtype=np.float64)
        if plan.ndim != 2 or plan.shape[1] != 3:
            raise ValueError(f"plan: expected shape (p, 3), got {plan.shape}")
        c = self.cfg
        xy, n1 = _to_bins(plan[:, :2], c.x_min, c.x_res, c.n_xy)
        yaw, n2 = _to_bins(plan[:, 2], c.yaw_min, c.yaw_res, c.n_yaw)
        self.clip_count += n1 + n2
        lay = self.layout
        ids = np.stack([np.full(len(plan), lay.boa), xy[:, 0] + lay.xy_start, xy[:, 1] + lay.xy_start,
                        yaw + lay.yaw_start, np.full(len(plan), lay.eoa)], axis=1)
        return [int(i) for i in ids.reshape(-1)]

    def encode_waypoint(self, z: Sequence[float]) -> list[int]:
        """One waypoint (dx, dy, yaw) -> `[BOA, x, y, yaw, EOA]`."""
        return self.encode_plan(np.asarray(z, dtype=np.float64).reshape(1, 3))

    def decode_plan(self, ids: Sequence[int] | np.ndarray | torch.Tensor, strict: bool = True) -> np.ndarray:
        """5 ids per waypoint -> (p, 3) float64; `strict` also checks the BOA/EOA anchors."""
        ids = np.asarray(ids.tolist() if isinstance(ids, torch.Tensor) else ids, dtype=np.int64).reshape(-1)
        if ids.size % TOKENS_PER_WAYPOINT:
            raise ValueError(f"plan ids: expected a multiple of {TOKENS_PER_WAYPOINT}, got {ids.size}")
        blocks = ids.reshape(-1, TOKENS_PER_WAYPOINT)
        lay, c = self.layout, self.cfg
        if strict and not (np.all(blocks[:, 0] == lay.boa) and np.all(blocks[:, 4] == lay.eoa)):
            raise ValueError(f"plan ids: each waypoint must be [BOA={lay.boa}, x, y, yaw, EOA={lay.eoa}], "
                             f"got {blocks.tolist()}")
        xy = blocks[:, 1:3] - lay.xy_start
        yaw = blocks[:, 3] - lay.yaw_start
        if np.any((xy < 0) | (xy >= c.n_xy)) or np.any((yaw < 0) | (yaw >= c.n_yaw)):
            raise ValueError(f"plan ids: x/y must be in {lay.number_ids()} and yaw in {lay.yaw_ids()}, "
                             f"got {blocks.tolist()}")
        out = np.empty((len(blocks), 3), dtype=np.float64)
        out[:, :2] = c.x_min + xy * c.x_res
        out[:, 2] = c.yaw_min + yaw * c.yaw_res
        return out

    def decode_waypoint(self, ids5: Sequence[int] | np.ndarray | torch.Tensor, strict: bool = True) -> np.ndarray:
        """`[BOA, x, y, yaw, EOA]` -> (3,) (dx, dy, yaw)."""
        out = self.decode_plan(ids5, strict=strict)
        if len(out) != 1:
            raise ValueError(f"decode_waypoint: expected {TOKENS_PER_WAYPOINT} ids, got {5 * len(out)}")
        return out[0]

    def mask_ids(self, n_future: int | None = None, per_step: int = TOKENS_PER_WAYPOINT) -> list[int]:
        """Future-motion mask (paper eq. 6): `per_step` copies of `mask_base + i` for future steps i."""
        n_future = self.cfg.horizon - 1 if n_future is None else n_future
        if not 0 <= n_future <= self.layout.mask_count:
            raise ValueError(f"mask_ids: n_future must be in [0, {self.layout.mask_count}], got {n_future}")
        return [self.layout.mask_base + i for i in range(n_future) for _ in range(per_step)]


# -------------------------------------------------------------------- fixed sinusoidal embeddings
def sinusoidal_embedding(t: torch.Tensor, dim: int, scale: float) -> torch.Tensor:
    """Paper eq. 5: column 2i = sin(t / scale^(2i/d)), column 2i+1 = cos(t / scale^((2i+1)/d)); (len(t), dim)."""
    t = t.to(torch.float64).reshape(-1, 1)
    cols = torch.arange(dim, dtype=torch.float64)
    # The exponent is the column's own index over d, as eq. 5 writes it (cos uses (2i+1)/d, not 2i/d).
    angle = t / torch.pow(torch.tensor(float(scale), dtype=torch.float64), cols / dim)
    out = torch.where(cols.long() % 2 == 0, torch.sin(angle), torch.cos(angle))
    return out.to(torch.float32)


def bin_steps(cfg: ActionConfig, kind: str) -> torch.Tensor:
    """Signed value of every bin in resolution steps (0 m -> 0): the `t` fed to the sinusoids."""
    vmin, res, n = ((cfg.x_min, cfg.x_res, cfg.n_xy) if kind == "xy" else (cfg.yaw_min, cfg.yaw_res, cfg.n_yaw))
    return torch.arange(n, dtype=torch.float64) + round(vmin / res)


def sinusoidal_rows(layout: VocabLayout, dim: int, cfg: ActionConfig = ActionConfig(),
                    amplitude: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """(ids, weights) for the x/y/number and yaw bins: the fixed embedding rows of those tokens.

    A bin's vector is a function of the value v it stands for (in resolution steps, v / res, so 0 m is
    t = 0), not of its index in the vocabulary or in the range: the paper's T(x) = round(x / r) + b with
    b = 0. That keeps a value's vector independent of where a layout puts the bins and of the range's lower
    end, so compact and Chameleon layouts embed 1.50 m identically. Steps (not metres) keep adjacent bins a
    full radian apart in the fastest column, and the scales fit the ranges: 4000 steps over 10000, 340 over
    1000, so the slowest column turns less than half a radian across the whole range and never wraps.
    """
    ids = frozen_row_ids(layout)
    w = torch.cat([sinusoidal_embedding(bin_steps(cfg, "xy"), dim, cfg.xy_scale),
                   sinusoidal_embedding(bin_steps(cfg, "yaw"), dim, cfg.yaw_scale)]) * amplitude
    return ids, w


def frozen_row_ids(layout: VocabLayout) -> torch.Tensor:
    """Ids whose embedding rows are fixed (x/y/number and yaw bins), for freezing and the no-decay group."""
    return torch.tensor(list(layout.number_ids()) + list(layout.yaw_ids()), dtype=torch.long)


def freeze_rows(embedding: nn.Embedding, ids: torch.Tensor) -> torch.utils.hooks.RemovableHandle:
    """Zero the gradient of rows `ids` of `embedding.weight` on every backward; returns the hook handle.

    Zero gradient alone does not keep a row fixed under AdamW's decoupled weight decay: put the weight in a
    no-decay group (or re-copy the rows after the step). `frozen_rows(embedding)` returns the ids.
    """
    ids = torch.as_tensor(ids, dtype=torch.long).to(embedding.weight.device)
    embedding.register_buffer("frozen_row_ids", ids, persistent=False)  # moves with .to(device)

    def hook(grad: torch.Tensor) -> torch.Tensor:
        return grad.index_fill(0, embedding.frozen_row_ids, 0.0)

    return embedding.weight.register_hook(hook)


def frozen_rows(embedding: nn.Embedding) -> torch.Tensor:
    """The row ids `freeze_rows` froze on this embedding (empty when none)."""
    ids = getattr(embedding, "frozen_row_ids", None)
    return ids if ids is not None else torch.empty(0, dtype=torch.long)


@torch.no_grad()
def init_number_rows(embedding: nn.Embedding, layout: VocabLayout, cfg: ActionConfig = ActionConfig(),
                     amplitude: float = 1.0) -> torch.Tensor:
    """Write the sinusoidal rows into `embedding` and freeze them; returns the frozen ids."""
    ids, w = sinusoidal_rows(layout, embedding.embedding_dim, cfg, amplitude)
    embedding.weight[ids.to(embedding.weight.device)] = w.to(embedding.weight)
    freeze_rows(embedding, ids)
    return ids



@torch.no_grad()
def init_bin_head(lm_head: nn.Linear, layout: VocabLayout, cfg: ActionConfig = ActionConfig(),
                  std: float = 0.02) -> torch.Tensor:
    """Start the output rows of the x/y/number and yaw bins as the sinusoidal table (elements ~`std`).

    A free random head treats 4000 displacement bins as unrelated classes; starting from the input table
    gives neighbouring values similar logits from the first step (the dot product of two rows falls off
    with the distance of their values), so a small model learns "about 12 m" before it learns "12.34 m".
    The rows stay trainable. Returns the ids written.
    """
    ids, w = sinusoidal_rows(layout, lm_head.in_features, cfg)
    lm_head.weight[ids.to(lm_head.weight.device)] = (w * std * math.sqrt(2.0)).to(lm_head.weight)
    return ids
