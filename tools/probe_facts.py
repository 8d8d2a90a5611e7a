#!/usr/bin/env python3
"""How many description facts can the built-in world's camera frames tell at all? A supervised probe.

A small CNN is trained on the training shards to read the narrator's facts (lane count and index, lead
vehicle none / beyond 50 m / near, its distance and relative speed, the expert's action) straight from the
newest 2 frames, and scored on the held-out shards with the metric of `doe-ros eval vqa`
(`doe_ros.eval.metrics.facts.fact_accuracy`: distance within 2 m, relative speed within 1 m/s). Two inputs:
the pixels at the model's input size, and the VQ tokenizer's codebook vectors of the 16x9 code grid (what the
world model sees). The pixel probe bounds what this resolution allows a learnt reader; the code probe, what
the tokenizer keeps of it.

    tools/probe_facts.py --train TRAIN_SHARDS --heldout models/doe_builtin_work/data/heldout \
        --vq models/doe_builtin/vq --out out/probe_facts.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from doe_ros.data.shards import ShardDataset
from doe_ros.eval.metrics.facts import LEAD_STATE, LEAD_STATES, fact_accuracy, with_lead_state
from doe_ros.model.image import fit_image
from doe_ros.model.vq import VQGAN
from doe_ros.world.narrator import ACTIONS

NO_LEAD, FAR_LEAD, NEAR_LEAD = LEAD_STATES
MAX_LANES = 8
NUMBER_SCALE = {"lead_distance": 10.0, "lead_rel_speed": 2.0}  # regression targets divided by these (m, m/s)


@dataclass(frozen=True)
class ProbeConfig:
    """Training of one probe (the same for both inputs)."""

    steps: int = 1500
    batch: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    width: int = 64
    seed: int = 0
    frames: int = 2          # newest frames stacked on the channels (the first frame of an episode repeats)
    eval_stride: int = 1     # score every n-th held-out sample


def _labels(ds: ShardDataset) -> dict[str, np.ndarray]:
    """Per-sample targets from the GT facts; NaN / -1 where a fact does not apply."""
    n = len(ds)
    out = {"lane_count": np.full(n, -1), "lane_index": np.full(n, -1), "lead": np.zeros(n, dtype=np.int64),
           "action": np.full(n, -1), "lead_distance": np.full(n, np.nan, dtype=np.float32),
           "lead_rel_speed": np.full(n, np.nan, dtype=np.float32)}
    facts = []
    for i in range(n):
        f = ds.sample(i, copy_image=False).facts
        facts.append(f)
        for key in ("lane_count", "lane_index"):
            out[key][i] = -1 if f.get(key) is None else f[key]
        out["action"][i] = ACTIONS.index(f["action"]) if f.get("action") in ACTIONS else -1
        lead = with_lead_state(f).get(LEAD_STATE, NO_LEAD)
        out["lead"][i] = LEAD_STATES.index(lead)
        if f.get("lead_distance") is not None:
            out["lead_distance"][i] = f["lead_distance"]
            out["lead_rel_speed"][i] = f["lead_rel_speed"]
    out["facts"] = facts
    return out


def _previous(ds: ShardDataset, frames: int) -> np.ndarray:
    """(N, frames) indices of each sample's newest `frames` frames, oldest first, clamped to its episode."""
    idx = np.zeros((len(ds), frames), dtype=np.int64)
    for i in range(len(ds)):
        first = ds.episode_range(ds.episode_of(i)).start
        idx[i] = [max(first, i - k) for k in range(frames - 1, -1, -1)]
    return idx


def _frames(ds: ShardDataset, vq: VQGAN) -> np.ndarray:
    """(N, H, W, 3) uint8 frames fitted to whole codes of the tokenizer (as the world model fits them)."""
    images = np.concatenate([np.asarray(a) for a in ds.images])
    ds_px = vq.downsample
    h, w = images.shape[1] // ds_px * ds_px, images.shape[2] // ds_px * ds_px
    if (h, w) == images.shape[1:3]:
        return images
    return np.stack([fit_image(im, w, h) for im in images])


def _pixels(frames: np.ndarray) -> torch.Tensor:
    """(N, 3, H, W) float pixels in [-1, 1]."""
    return torch.from_numpy(frames).permute(0, 3, 1, 2).float().div_(127.5).sub_(1.0)


@torch.inference_mode()
def _code_vectors(frames: np.ndarray, vq: VQGAN, batch: int = 64) -> torch.Tensor:
    """(N, embed_dim, rows, cols) codebook vectors of each frame's VQ codes."""
    parts = []
    for s in range(0, len(frames), batch):
        codes = torch.as_tensor(vq.encode(frames[s : s + batch])).long()
        parts.append(vq.quantize.lookup(codes).float())
    return torch.cat(parts)


class Probe(nn.Module):
    """Conv stack down to the code grid (pixels) or on it (codes), then one head per fact."""

    def __init__(self, in_ch: int, width: int, downsample: int, grid: tuple[int, int], lane_classes: int):
        super().__init__()
        layers: list[nn.Module] = []
        ch = in_ch
        for _ in range(int(math.log2(downsample))):
            layers += [nn.Conv2d(ch, width, 3, stride=2, padding=1), nn.GroupNorm(8, width), nn.SiLU()]
            ch = width
        for _ in range(2):
            layers += [nn.Conv2d(ch, width, 3, padding=1), nn.GroupNorm(8, width), nn.SiLU()]
            ch = width
        self.body = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(grid), nn.Flatten(),
                                  nn.Linear(width * grid[0] * grid[1], 256), nn.SiLU())
        self.heads = nn.ModuleDict({"lane_count": nn.Linear(256, lane_classes), "lane_index": nn.Linear(256, lane_classes),
                                    "lead": nn.Linear(256, len(LEAD_STATES)), "action": nn.Linear(256, len(ACTIONS)),
                                    "lead_distance": nn.Linear(256, 1), "lead_rel_speed": nn.Linear(256, 1)})

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        h = self.body(x)
        return {k: head(h) for k, head in self.heads.items()}


def _loss(out: dict[str, torch.Tensor], y: dict[str, torch.Tensor]) -> torch.Tensor:
    loss = sum(F.cross_entropy(out[k], y[k], ignore_index=-1) for k in ("lane_count", "lane_index", "action"))
    loss = loss + F.cross_entropy(out["lead"], y["lead"])
    for k, scale in NUMBER_SCALE.items():
        m = ~torch.isnan(y[k])
        if m.any():
            loss = loss + F.smooth_l1_loss(out[k][m, 0], y[k][m] / scale)
    return loss


def _batch(feats: torch.Tensor, window: np.ndarray, rows: np.ndarray) -> torch.Tensor:
    """(B, frames * C, H, W): each row's window of frames stacked on the channels."""
    x = feats[torch.from_numpy(window[rows])]  # (B, frames, C, H, W)
    return x.flatten(1, 2)


def train_probe(feats: torch.Tensor, window: np.ndarray, labels: dict, cfg: ProbeConfig, downsample: int,
                grid: tuple[int, int]) -> Probe:
    """AdamW on random batches of the training samples, linear warm-up then cosine learning rate."""
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    probe = Probe(feats.shape[1] * cfg.frames, cfg.width, downsample, grid, MAX_LANES + 1)
    opt = torch.optim.AdamW(probe.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    warmup = max(1, cfg.steps // 20)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / warmup) * 0.5 * (1 + math.cos(math.pi * min(s, cfg.steps) / cfg.steps)))
    ys = {k: torch.from_numpy(v) for k, v in labels.items() if k != "facts"}
    for step in range(cfg.steps):
        rows = rng.integers(0, len(window), cfg.batch)
        loss = _loss(probe(_batch(feats, window, rows)), {k: v[rows] for k, v in ys.items()})
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if step % 250 == 0 or step == cfg.steps - 1:
            print(f"  step {step}: loss {loss.item():.3f}", file=sys.stderr, flush=True)
    return probe.eval()


@torch.inference_mode()
def predict_facts(probe: Probe, feats: torch.Tensor, window: np.ndarray, rows: np.ndarray) -> list[dict]:
    """Fact dicts as `narrator.parse_facts` would give them for the probe's outputs."""
    out: list[dict] = []
    for s in range(0, len(rows), 256):
        o = probe(_batch(feats, window, rows[s : s + 256]))
        for b in range(o["lead"].shape[0]):
            lead = LEAD_STATES[int(o["lead"][b].argmax())]
            f = {"lane_count": int(o["lane_count"][b].argmax()), "lane_index": int(o["lane_index"][b].argmax()),
                 "action": ACTIONS[int(o["action"][b].argmax())], "lead_present": lead != NO_LEAD,
                 "lead_far": lead == FAR_LEAD}
            for key, scale in NUMBER_SCALE.items():  # numbers only in the near-lead sentence
                f[key] = float(o[key][b, 0]) * scale if lead == NEAR_LEAD else None
            out.append(f)
    return out


def prior_facts(labels: dict, n: int) -> list[dict]:
    """The baseline that reads nothing: the training set's commonest class and median value of every fact."""
    def common(v: np.ndarray) -> int:
        v = v[v >= 0]
        return int(np.bincount(v).argmax())
    lead = LEAD_STATES[common(labels["lead"])]
    f = {"lane_count": common(labels["lane_count"]), "lane_index": common(labels["lane_index"]),
         "action": ACTIONS[common(labels["action"])], "lead_present": lead != NO_LEAD,
         "lead_distance": float(np.nanmedian(labels["lead_distance"])),
         "lead_rel_speed": float(np.nanmedian(labels["lead_rel_speed"]))}
    return [dict(f) for _ in range(n)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--train", required=True, help="training shards (doe-ros world --split train --format shards)")
    ap.add_argument("--heldout", required=True, help="held-out shards")
    ap.add_argument("--vq", required=True, help="the VQ tokenizer folder of the model (MODEL/vq)")
    ap.add_argument("--out", required=True, help="JSON file of the results")
    ap.add_argument("--steps", type=int, default=ProbeConfig.steps)
    ap.add_argument("--eval-stride", type=int, default=ProbeConfig.eval_stride)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = ProbeConfig(steps=args.steps, eval_stride=args.eval_stride)
    train, held = ShardDataset(args.train), ShardDataset(args.heldout)
    vq = VQGAN.from_pretrained(args.vq).eval()
    ytrain, yheld = _labels(train), _labels(held)
    wtrain, wheld = _previous(train, cfg.frames), _previous(held, cfg.frames)
    rows = np.arange(0, len(held), cfg.eval_stride)
    truth = [yheld["facts"][i] for i in rows]
    result: dict = {"config": asdict(cfg), "train": str(args.train), "train_samples": len(train),
                    "heldout": str(args.heldout), "heldout_scored": len(rows), "probes": {}}
    result["probes"]["prior"] = fact_accuracy(prior_facts(ytrain, len(rows)), truth)
    ftrain, fheld = _frames(train, vq), _frames(held, vq)
    grid = vq.code_grid(*fheld.shape[1:3])
    inputs = {"pixels": (_pixels, vq.downsample), "codes": (lambda f: _code_vectors(f, vq), 1)}
    for name, (features, down) in inputs.items():
        t0 = time.time()
        xtrain, xheld = features(ftrain), features(fheld)
        print(f"{name}: input {tuple(xtrain.shape[1:])} x {cfg.frames} frames", file=sys.stderr)
        probe = train_probe(xtrain, wtrain, ytrain, cfg, down, grid)
        acc = fact_accuracy(predict_facts(probe, xheld, wheld, rows), truth)
        acc["train_s"] = round(time.time() - t0, 1)
        result["probes"][name] = acc
        print(name, json.dumps({k: v["accuracy"] for k, v in acc["per_fact"].items()}), "pooled",
              f"{acc['overall']:.3f}", file=sys.stderr)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    print(json.dumps({n: {"pooled": p["overall"], **{k: v["accuracy"] for k, v in p["per_fact"].items()}}
                      for n, p in result["probes"].items()}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
