"""AdamW with a decay / no-decay split and a cosine learning-rate schedule with linear warm-up.

Weight decay 0.1 (paper 4.1, Lumina-mGPT) applies to matrices only. Norm weights, biases, embedding tables
and every parameter holding frozen rows (the sinusoidal number/action rows of `action.freeze_rows`) go to
the no-decay group: AdamW's decoupled decay would otherwise shrink a zero-gradient row every step.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class OptimConfig:
    """AdamW and schedule hyper-parameters (step counts are optimizer steps, not micro-batches)."""

    lr: float = 3e-4
    min_lr: float = 3e-5
    weight_decay: float = 0.1
    beta1: float = 0.9
    beta2: float = 0.95
    eps: float = 1e-8
    warmup_steps: int = 100
    total_steps: int = 1000
    grad_clip: float = 1.0  # max global grad norm; 0 disables clipping
    # The total_steps of earlier plans of the same run, ascending: a run trained to 1800 steps and then
    # resumed with total_steps 3600 has extended_from (1800,). Step s follows the cosine of the first length
    # above s, so the learning rate jumps back up where an extension starts (a warm restart); () = one cosine.
    extended_from: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.lr <= 0 or self.min_lr < 0 or self.min_lr > self.lr:
            raise ValueError(f"optim: expected 0 <= min_lr <= lr and lr > 0, got lr={self.lr} min_lr={self.min_lr}")
        if self.warmup_steps < 0 or self.total_steps < 1:
            raise ValueError(f"optim: expected warmup_steps >= 0 and total_steps >= 1, got "
                             f"{self.warmup_steps} and {self.total_steps}")
        lengths = tuple(int(n) for n in self.extended_from)  # a JSON config gives a list
        object.__setattr__(self, "extended_from", lengths)
        if any(not a < b for a, b in zip((0, *lengths), (*lengths, self.total_steps))):
            raise ValueError(f"optim: extended_from must ascend strictly between 0 and total_steps "
                             f"{self.total_steps}, got {list(lengths)}")

    def to_dict(self) -> dict:
        """Plain dict for the saved train config."""
        return asdict(self)


def no_decay_names(model: nn.Module) -> set[str]:
    """Names of parameters kept out of weight decay: norms, biases, vectors and embeddings (frozen rows)."""
    names: set[str] = set()
    for module_name, module in model.named_modules():
        prefix = f"{module_name}." if module_name else ""
        is_norm = (isinstance(module, (nn.LayerNorm, nn.GroupNorm, nn.BatchNorm2d))
                   or "norm" in type(module).__name__.lower())  # RMSNorm, QKNorm
        is_embedding = isinstance(module, nn.Embedding)  # also where action.freeze_rows puts the frozen rows
        for pname, p in module.named_parameters(recurse=False):
            if is_norm or is_embedding or p.dim() < 2 or pname == "bias":
                names.add(prefix + pname)
    if hasattr(model, "no_decay_parameter_names"):  # the model's own list (e.g. DoeTransformer) adds to ours
        names |= set(model.no_decay_parameter_names())
    return names


def param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """Two AdamW groups over the trainable parameters: `decay` (matrices) and `no_decay` (the rest)."""
    skip = no_decay_names(model)
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            (no_decay if name in skip else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay, "name": "decay"},
            {"params": no_decay, "weight_decay": 0.0, "name": "no_decay"}]


def build_optimizer(model: nn.Module, cfg: OptimConfig) -> torch.optim.AdamW:
    """AdamW over `param_groups(model)` at the schedule's step-0 learning rate."""
    return torch.optim.AdamW(param_groups(model, cfg.weight_decay), lr=lr_at(0, cfg),
                             betas=(cfg.beta1, cfg.beta2), eps=cfg.eps)


def lr_at(step: int, cfg: OptimConfig) -> float:
    """Learning rate of optimizer step `step` (0-based): linear warm-up to `lr`, cosine down to `min_lr` at
    the end of the current plan (`extended_from`, then `total_steps`)."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    total = next((n for n in cfg.extended_from if step < n), cfg.total_steps)
    span = max(1, total - cfg.warmup_steps)
    progress = min(1.0, (step - cfg.warmup_steps) / span)
    return cfg.min_lr + 0.5 * (cfg.lr - cfg.min_lr) * (1.0 + math.cos(math.pi * progress))


def set_lr(optimizer: torch.optim.Optimizer, lr: float) -> None:
    """Write `lr` into every parameter group."""
    for group in optimizer.param_groups:
        group["lr"] = lr
