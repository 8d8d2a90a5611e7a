"""Image tokenizer training: L1 + L2 reconstruction, codebook/commitment losses, EMA codebook, dead-code restarts.

Loss = l1 * |x - x^| + l2 * (x - x^)^2 + beta * commitment (+ codebook loss in straight-through mode).
With `codebook="ema"` the codebook is not trained by gradients: each entry follows the exponential moving
average (decay 0.99) of the encoder outputs assigned to it (van den Oord et al. 2017, appendix), which
converges faster and avoids the codebook loss's tug-of-war with the commitment term. A code nobody picked
for `dead_code_steps` steps is re-seeded from a recent encoder output, so the 1024 entries stay in use.
The codebook starts from encoder outputs of the first batch (uniform +-1/K entries would sit far away from
the latents and collapse onto a handful of codes). No adversarial or perceptual loss: neither is
implemented (no downloadable LPIPS weights here), so there are no flags for them.

Runs alone or under torchrun: ranks split each batch, gradients are DDP-averaged, EMA statistics are
summed over ranks and restarts are chosen on rank 0 and broadcast, so every rank holds the same codebook.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from doe_ros.errors import UserError, from_known
from doe_ros.model.config import DoeConfig
from doe_ros.model.vq import VQGAN, VQConfig
from doe_ros.train.config_file import load_config
from doe_ros.train.data import fitted_images, open_shards
from doe_ros.train.distributed import (BatchPlan, DistEnv, GlobalBatchSampler, all_reduce_sum, init_distributed,
                                       mean_over_ranks)
from doe_ros.train.logs import MetricsLog, summary
from doe_ros.train.optim import OptimConfig, build_optimizer, lr_at, set_lr

log = logging.getLogger("doe_ros.train")

CODEBOOK_MODES = ("ema", "straight_through")
MODEL_PRESETS = ("builtin", "tiny")
CONFIG_FILE = "vq_train_config.json"
LOG_STEM = "vq_log"
RECENT_LATENTS = 8192  # encoder outputs kept for re-seeding dead codes
LOG_COLUMNS = ["step", "lr", "loss", "l1", "l2", "commit", "codebook", "psnr", "usage", "perplexity",
               "restarts", "grad_norm", "img_s", "step_s"]


@dataclass(frozen=True)
class VQTrainConfig:
    """Everything a VQ run depends on; saved as `vq_train_config.json` beside the weights."""

    model: str = "builtin"          # DoeConfig preset whose VQ config and input size are trained
    steps: int = 2000
    batch_size: int = 32            # images per optimizer step over all ranks
    lr: float = 2e-4
    min_lr: float = 2e-5
    warmup_steps: int = 50
    beta1: float = 0.5              # taming-transformers' Adam betas for the autoencoder
    beta2: float = 0.9
    grad_clip: float = 1.0
    l1_weight: float = 1.0
    l2_weight: float = 1.0
    commitment_beta: float = 0.25
    codebook: str = "ema"           # "ema" or "straight_through"
    ema_decay: float = 0.99
    ema_eps: float = 1e-5           # Laplace smoothing of the EMA cluster sizes
    dead_code_steps: int = 100      # 0 disables restarts
    hflip: bool = True              # random horizontal flips (a mirrored road is still a road)
    log_every: int = 20
    save_every: int = 500
    seed: int = 0
    device: str = "auto"
    threads: int = 0                # intra-op CPU threads (0: torch's default)

    def __post_init__(self) -> None:
        if self.codebook not in CODEBOOK_MODES:
            raise UserError(f"vq train config: codebook {self.codebook!r}; expected one of {CODEBOOK_MODES}")
        if self.model not in MODEL_PRESETS:
            raise UserError(f"vq train config: model {self.model!r}; expected one of {MODEL_PRESETS}")
        if self.steps < 1 or self.batch_size < 1:
            raise UserError(f"vq train config: steps and batch_size must be >= 1, got {self.steps}, {self.batch_size}")
        if not 0.0 < self.ema_decay < 1.0:
            raise UserError(f"vq train config: ema_decay must be in (0, 1), got {self.ema_decay}")

    def to_dict(self) -> dict:
        """Plain dict."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> VQTrainConfig:
        """Inverse of `to_dict`; an unknown key is a UserError naming it."""
        return from_known(cls, d, "vq train config")

    def doe_config(self) -> DoeConfig:
        """The model preset this tokenizer is for."""
        return DoeConfig.builtin() if self.model == "builtin" else DoeConfig.tiny()


def psnr(x: torch.Tensor, y: torch.Tensor) -> float:
    """PSNR in dB of two images in [-1, 1] (peak-to-peak 2)."""
    mse = float(F.mse_loss(x.clamp(-1, 1).float(), y.float()))
    return 10.0 * math.log10(4.0 / max(mse, 1e-10))


class _Forward(nn.Module):
    """The part DDP wraps: pixels -> (reconstruction, latent z, codes, codebook loss, commitment loss)."""

    def __init__(self, vq: VQGAN):
        super().__init__()
        self.vq = vq

    def forward(self, x: torch.Tensor):
        z = self.vq.encode_latent(x)
        zq, codebook_loss, commit_loss, codes = self.vq.quantize(z)
        return self.vq.decode_latent(zq), z, codes, codebook_loss, commit_loss


class Codebook:
    """EMA statistics, usage tracking and dead-code restarts of a VQGAN's codebook."""

    def __init__(self, vq: VQGAN, cfg: VQTrainConfig, env: DistEnv):
        self.emb = vq.quantize.embedding.weight
        self.cfg = cfg
        self.env = env
        k, d = self.emb.shape
        dev = self.emb.device
        self.ema = cfg.codebook == "ema"
        self.cluster_size = torch.zeros(k, device=dev)
        self.embed_avg = self.emb.detach().clone()
        self.last_used = torch.zeros(k, dtype=torch.long, device=dev)
        self.window_counts = torch.zeros(k, device=dev)
        self.recent = torch.empty(0, d, device=dev)

    @torch.no_grad()
    def init_from(self, z_flat: torch.Tensor, rng: torch.Generator) -> None:
        """Seed every entry from encoder outputs (rank 0's draw, broadcast)."""
        pick = torch.randint(len(z_flat), (self.emb.shape[0],), generator=rng)
        self.emb.copy_(z_flat[pick.to(z_flat.device)] + 1e-3 * torch.randn(self.emb.shape, generator=rng).to(z_flat))
        self._broadcast()
        self.embed_avg.copy_(self.emb)
        self.cluster_size.fill_(1.0)

    @torch.no_grad()
    def update(self, z_flat: torch.Tensor, codes: torch.Tensor, step: int, rng: torch.Generator) -> int:
        """After a step: EMA update (ema mode), usage bookkeeping, restarts; returns how many codes restarted."""
        k = self.emb.shape[0]
        counts = torch.bincount(codes.reshape(-1), minlength=k).float()
        sums = torch.zeros_like(self.embed_avg).index_add_(0, codes.reshape(-1), z_flat.float())
        all_reduce_sum(self.env, counts)
        if self.ema:
            all_reduce_sum(self.env, sums)
            decay = self.cfg.ema_decay
            self.cluster_size.mul_(decay).add_(counts, alpha=1 - decay)
            self.embed_avg.mul_(decay).add_(sums, alpha=1 - decay)
            n = self.cluster_size.sum()
            smoothed = (self.cluster_size + self.cfg.ema_eps) / (n + k * self.cfg.ema_eps) * n
            self.emb.copy_(self.embed_avg / smoothed[:, None])
        self.window_counts += counts
        self.last_used[counts > 0] = step
        self.recent = torch.cat([z_flat.detach().float(), self.recent])[:RECENT_LATENTS]
        if self.cfg.dead_code_steps <= 0:
            return 0
        dead = torch.nonzero(step - self.last_used >= self.cfg.dead_code_steps).reshape(-1)
        if len(dead) == 0:  # identical on every rank: the counts were all-reduced
            return 0
        pick = torch.randint(len(self.recent), (len(dead),), generator=rng).to(self.recent.device)
        self.emb[dead] = self.recent[pick].to(self.emb.dtype)
        self._broadcast()
        self.embed_avg[dead] = self.emb[dead]
        self.cluster_size[dead] = 1.0
        self.last_used[dead] = step
        return int(len(dead))

    def _broadcast(self) -> None:
        if self.env.distributed:
            dist.broadcast(self.emb.data, src=0)

    def window_stats(self) -> tuple[float, float]:
        """(usage = share of codes used, perplexity of the code histogram) since the last call."""
        c = self.window_counts
        p = c / c.sum().clamp_min(1)
        usage = float((c > 0).float().mean())
        perplexity = float(torch.exp(-(p * torch.log(p.clamp_min(1e-12))).sum()))
        self.window_counts.zero_()
        return usage, perplexity


def train_vq(data: str | Path, out: str | Path, cfg: VQTrainConfig = VQTrainConfig(),
             env: DistEnv | None = None, vq_config: VQConfig | None = None) -> Path:
    """Train a VQGAN on the shards in `data`; writes `save_pretrained` files, config and logs to `out`."""
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    env = env or init_distributed(cfg.device)
    doe = cfg.doe_config()
    width, height = doe.image_width, doe.image_height
    ds = open_shards(data)
    out = Path(out)
    plan = BatchPlan(cfg.batch_size, cfg.batch_size // env.world_size or 1, env.world_size)
    sampler = GlobalBatchSampler(len(ds), plan, env.rank, cfg.seed)
    torch.manual_seed(cfg.seed)  # same init on every rank (DDP also broadcasts rank 0's weights)
    vq = VQGAN(vq_config or doe.vq).to(env.device).train()
    book = Codebook(vq, cfg, env)
    if book.ema:
        vq.quantize.embedding.weight.requires_grad_(False)
    fwd: nn.Module = _Forward(vq)
    if env.distributed:
        fwd = nn.parallel.DistributedDataParallel(fwd, device_ids=[env.device.index] if env.device.type == "cuda"
                                                  else None)
    ocfg = OptimConfig(lr=cfg.lr, min_lr=cfg.min_lr, weight_decay=0.0, beta1=cfg.beta1, beta2=cfg.beta2,
                       warmup_steps=cfg.warmup_steps, total_steps=cfg.steps, grad_clip=cfg.grad_clip)
    opt = build_optimizer(vq, ocfg)
    rng = torch.Generator().manual_seed(cfg.seed + 1)  # same stream on every rank: restarts are rank 0's
    metrics = MetricsLog(out, LOG_STEM, LOG_COLUMNS) if env.is_main else None
    if env.is_main:
        out.mkdir(parents=True, exist_ok=True)
        (out / CONFIG_FILE).write_text(json.dumps(cfg.to_dict(), indent=2) + "\n", encoding="utf-8")
        log.info("vq: %d frames from %s, %d steps x %d images, %s codebook, %d ranks, %s",
                 len(ds), data, cfg.steps, cfg.batch_size, cfg.codebook, env.world_size, env.device)
    bar = tqdm(total=cfg.steps, desc="train vq", unit="step", disable=not env.is_main)
    acc: dict[str, float] = {}
    seen, restarts, t_log = 0, 0, time.perf_counter()
    for step in range(cfg.steps):
        (idx,) = sampler.micro_batches(step)
        imgs = fitted_images(ds, idx, width, height)
        if cfg.hflip:
            flip = np.random.default_rng([cfg.seed, step, env.rank]).random(len(imgs)) < 0.5
            imgs[flip] = imgs[flip, :, ::-1]
        x = torch.from_numpy(np.ascontiguousarray(imgs)).to(env.device).permute(0, 3, 1, 2).float() / 127.5 - 1.0
        if step == 0:
            with torch.no_grad():
                book.init_from(vq.encode_latent(x).permute(0, 2, 3, 1).reshape(-1, vq.cfg.embed_dim), rng)
        set_lr(opt, lr_at(step, ocfg))
        recon, z, codes, codebook_loss, commit_loss = fwd(x)
        l1 = F.l1_loss(recon, x)
        l2 = F.mse_loss(recon, x)
        loss = cfg.l1_weight * l1 + cfg.l2_weight * l2 + cfg.commitment_beta * commit_loss
        if not book.ema:
            loss = loss + codebook_loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = float(torch.nn.utils.clip_grad_norm_(vq.parameters(), cfg.grad_clip if cfg.grad_clip > 0 else 1e12))
        opt.step()
        restarts += book.update(z.detach().permute(0, 2, 3, 1).reshape(-1, z.shape[1]), codes, step, rng)
        seen += len(idx) * env.world_size
        for k, v in (("loss", loss), ("l1", l1), ("l2", l2), ("commit", commit_loss), ("codebook", codebook_loss)):
            acc[k] = acc.get(k, 0.0) + float(v.detach())
        acc["psnr"] = acc.get("psnr", 0.0) + psnr(recon.detach(), x)
        acc["grad_norm"] = acc.get("grad_norm", 0.0) + gnorm
        acc["n"] = acc.get("n", 0.0) + 1
        bar.update(1)
        last = step == cfg.steps - 1
        if (step + 1) % cfg.log_every == 0 or last:
            n = acc.pop("n")
            row = mean_over_ranks(env, {k: v / n for k, v in acc.items()})
            usage, perplexity = book.window_stats()
            dt = time.perf_counter() - t_log
            row.update(step=step + 1, lr=opt.param_groups[0]["lr"], usage=usage, perplexity=perplexity,
                       restarts=restarts, img_s=seen / dt, step_s=n / dt)
            if metrics is not None:
                metrics.write(row)
                bar.set_postfix(loss=f"{row['loss']:.4f}", psnr=f"{row['psnr']:.1f}", usage=f"{usage:.2f}")
                log.info(summary(f"vq step {step + 1}/{cfg.steps}", row,
                                 ["loss", "psnr", "usage", "perplexity", "restarts", "img_s"]))
            acc, seen, restarts, t_log = {}, 0, 0, time.perf_counter()
        if env.is_main and ((step + 1) % cfg.save_every == 0 or last):
            vq.save_pretrained(out)
    bar.close()
    if env.is_main:
        log.info("vq: saved %s", out)
    return out


def load_vq_config(path: str | Path | None, **overrides) -> VQTrainConfig:
    """A VQTrainConfig from a JSON file (if given) with non-None CLI overrides applied."""
    return load_config(VQTrainConfig, path, "vq train config", overrides)
