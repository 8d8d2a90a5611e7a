"""The reproduction recipe of the shipped built-in model: data -> VQ -> tokens -> world model -> `doe_builtin`.

1. Generate training episodes of every built-in scenario with `doe-ros world --format shards` (seeds from
   `train_seed`, refused by the generator if they touch the held-out split) and a small held-out set
   (seeds of `heldout-v1`) for periodic evaluation.
2. Train the VQ tokenizer on the training frames.
3. Tokenize every frame once (cached next to the shards) and train the world model.
4. Optionally (`finetune_episodes` > 0; the `full` preset does) fine-tune it on new episodes: generate
   training episodes of seeds the first stage never saw (from `finetune_seed`), then train from the
   stage-1 model saved in fp16 (`WORK/stage1`, as `doe-ros train lm --init` would) under `finetune`'s
   shorter schedule. New episodes raise the description facts where more steps on the old ones do not
   (MODEL.md, "What the frames hold").
5. Save the final model to `OUT/doe_builtin` (weights in fp16) with this recipe's config.

Every stage skips work that is already done (complete shards, a trained VQ with the same config, LM
checkpoints to resume from), so an interrupted run continues where it stopped. Under torchrun, rank 0
generates data while the others wait; VQ and LM training use every rank.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch

from doe_ros.data.splits import HELDOUT_SPLIT, SCENARIOS
from doe_ros.errors import UserError, check_known
from doe_ros.model.world_model import DoeWorldModel
from doe_ros.train.distributed import DistEnv, barrier, init_distributed, wait_for_main
from doe_ros.train.data import DataConfig, TaskMix
from doe_ros.train.lm_train import LATEST_FILE, LMTrainConfig, train_lm
from doe_ros.train.optim import OptimConfig
from doe_ros.train.vq_train import CONFIG_FILE as VQ_CONFIG_FILE
from doe_ros.train.vq_train import VQTrainConfig, train_vq

log = logging.getLogger("doe_ros.train")

SCALES = ("small", "full")
MODEL_DIR = "doe_builtin"
WORK_DIR = "doe_builtin_work"
RECIPE_FILE = "recipe.json"
MANIFEST = "manifest.json"
CARD_FILE = "MODEL.md"


@dataclass(frozen=True)
class RecipeConfig:
    """What the recipe generates and trains; `preset(scale)` gives the two shipped scales."""

    scale: str = "small"
    scenarios: tuple[str, ...] = SCENARIOS
    train_episodes: int = 2         # per scenario
    train_seed: int = 0             # first training seed (held-out seeds are refused by the generator)
    heldout_episodes: int = 1       # per scenario, from the held-out split's first seed
    frames: int | None = None       # frames per episode (None: the scenario preset)
    image_size: str = "128x72"      # rendered at the model's input size (the renderer supersamples 2x)
    workers: int = 2
    vq: VQTrainConfig = field(default_factory=VQTrainConfig)
    lm: LMTrainConfig = field(default_factory=LMTrainConfig)
    finetune_episodes: int = 0      # per scenario, for the fine-tune stage (0: no fine-tune stage)
    finetune_seed: int = 100        # first seed of the fine-tune episodes; must not overlap the stage-1 seeds
    finetune: LMTrainConfig = field(default_factory=LMTrainConfig)

    def __post_init__(self) -> None:
        if self.finetune_episodes > 0 and self.finetune_seed < self.train_seed + self.train_episodes \
                and self.train_seed < self.finetune_seed + self.finetune_episodes:
            raise UserError(f"recipe config: finetune seeds {self.finetune_seed}.."
                            f"{self.finetune_seed + self.finetune_episodes - 1} overlap the training seeds "
                            f"{self.train_seed}..{self.train_seed + self.train_episodes - 1}; the fine-tune "
                            f"stage is for episodes the first stage never saw")

    def to_dict(self) -> dict:
        """Nested plain dict."""
        return asdict(self)

    @classmethod
    def preset(cls, scale: str) -> RecipeConfig:
        """`small`: a sanity run of every stage (about 1.5 h on one shared CPU core before the fine-tune stage was
        added); `full`: the shipped budget."""
        if scale == "small":
            lm = LMTrainConfig(steps=100, global_batch=8, micro_batch=4,
                               optim=OptimConfig(lr=1e-3, min_lr=1e-4, warmup_steps=20),
                               eval_every=50, eval_examples=32, save_every=50, log_every=10)
            return cls(scale="small", train_episodes=2, heldout_episodes=1,
                       vq=VQTrainConfig(steps=200, batch_size=8, warmup_steps=20, dead_code_steps=50,
                                        log_every=10, save_every=100),
                       lm=lm, finetune_episodes=1,
                       finetune=replace(lm, steps=50, optim=OptimConfig(lr=3e-4, min_lr=3e-5, warmup_steps=5,
                                                                        total_steps=50)))
        if scale == "full":  # the shipped model: about 4 h on 2 CPU cores under torchrun (MODEL.md)
            # trained to 1800 steps first, then resumed on to 3600 under the longer cosine
            lm = LMTrainConfig(steps=3600, global_batch=8, micro_batch=1,
                               optim=OptimConfig(lr=1e-3, min_lr=1e-4, warmup_steps=100,
                                                 total_steps=3600, extended_from=(1800,)),
                               # context frames' plan blocks labelled too: obs -> plan on every
                               # frame of every example, the planner's text-free path (paper eq. 6)
                               data=DataConfig(mix=TaskMix(describe=0.3, qa=0.15, counterfactual=0.1,
                                                           plan=0.25, imagine=0.2),
                                               label_history=True),
                               eval_every=250, eval_examples=32, save_every=250, log_every=10)
            return cls(scale="full", train_episodes=100, heldout_episodes=10,
                       vq=VQTrainConfig(steps=1500, batch_size=8, lr=5e-4, min_lr=5e-5, warmup_steps=50,
                                        dead_code_steps=100, log_every=25, save_every=500),
                       lm=lm,
                       # the same task mix on 100 new episodes per scenario, at 0.3x stage 1's peak rate
                       finetune_episodes=100, finetune_seed=100,
                       finetune=replace(lm, steps=600, optim=OptimConfig(lr=3e-4, min_lr=3e-5, warmup_steps=20,
                                                                         total_steps=600)))
        raise UserError(f"--scale {scale!r}: expected one of {SCALES}")

    @classmethod
    def from_dict(cls, d: dict, base: RecipeConfig | None = None) -> RecipeConfig:
        """`base` (default: the `scale` preset) with the keys of `d` applied; unknown keys are a UserError."""
        d = dict(d)
        check_known(cls, d, "recipe config")
        base = base or cls.preset(d.get("scale", "small"))
        if "vq" in d:
            d["vq"] = VQTrainConfig.from_dict({**base.vq.to_dict(), **d["vq"]})
        for stage in ("lm", "finetune"):
            if stage in d:
                merged = getattr(base, stage).to_dict()
                for key, value in d[stage].items():
                    nested = isinstance(value, dict) and isinstance(merged.get(key), dict)
                    merged[key] = {**merged[key], **value} if nested else value
                d[stage] = LMTrainConfig.from_dict(merged)
        if "scenarios" in d:
            d["scenarios"] = tuple(d["scenarios"])
        return replace(base, **d)

    def on_device(self, device: str) -> RecipeConfig:
        """The same recipe with every trainer on `device`."""
        return replace(self, vq=replace(self.vq, device=device), lm=replace(self.lm, device=device),
                       finetune=replace(self.finetune, device=device))


def _generate(out: Path, cfg: RecipeConfig, split: str, episodes: int, seed: int) -> Path:
    """`episodes` per scenario of `split` from `seed` via `doe-ros world --format shards` (skipped when
    complete shards exist)."""
    from doe_ros.data import generate

    if (out / MANIFEST).is_file():
        log.info("recipe: reusing %s shards in %s", split, out)
        return out
    if out.exists():  # an interrupted generation: its shards are incomplete
        shutil.rmtree(out)
    args = argparse.Namespace(scenario=list(cfg.scenarios), episodes=episodes, seed=seed, out=out, format="shards",
                              workers=cfg.workers, split=split, frames=cfg.frames, image_size=cfg.image_size,
                              shard_size=1000, no_compress=False)
    generate.run(args)
    return out


def _vq_done(folder: Path, cfg: VQTrainConfig) -> bool:
    """A finished VQ run with the same training config."""
    file = folder / VQ_CONFIG_FILE
    if not (folder / "vq.safetensors").is_file() or not file.is_file():
        return False
    saved = json.loads(file.read_text(encoding="utf-8"))
    mine = cfg.to_dict()
    return {k: v for k, v in saved.items() if k != "device"} == {k: v for k, v in mine.items() if k != "device"} \
        and (folder / "vq_log.csv").is_file() and _logged_steps(folder / "vq_log.csv") >= cfg.steps


def _logged_steps(csv_path: Path) -> int:
    """The last step in a log CSV (0 when empty)."""
    lines = csv_path.read_text(encoding="utf-8").strip().splitlines()
    return int(lines[-1].split(",")[0]) if len(lines) > 1 else 0


def _latest(run_dir: Path) -> Path | None:
    """`run_dir` when it holds a checkpoint to resume from."""
    return run_dir if (run_dir / LATEST_FILE).is_file() else None


def _save_fp16(model_dir: Path, target: Path) -> None:
    """`model_dir` re-saved to `target` in fp16 (half the size on disk; every load on the CPU runs it in fp32)."""
    if target.exists():
        shutil.rmtree(target)
    DoeWorldModel.from_pretrained(model_dir, device="cpu").save_pretrained(target, dtype=torch.float16)


def _finetune(work: Path, stage1: Path, cfg: RecipeConfig, eval_data: Path | None, env: DistEnv) -> Path:
    """The fine-tune stage: new episodes, then training from the stage-1 model in fp16; returns its final model."""
    data_dir, init, run_dir = work / "data" / "finetune", work / "stage1", work / "finetune"
    resume = _latest(run_dir)  # a resumed fine-tune continues from its checkpoint: no init folder needed
    if env.is_main:
        _generate(data_dir, cfg, "train", cfg.finetune_episodes, cfg.finetune_seed)
        if resume is None:
            _save_fp16(stage1, init)  # the stage-1 model as it would ship; `train lm --init` of that folder
    wait_for_main(env)
    return train_lm(cfg.finetune, data_dir, run_dir, resume=resume, init=None if resume else init,
                    eval_data=eval_data, env=env)


def run_recipe(out: str | Path, cfg: RecipeConfig, env: DistEnv | None = None) -> Path:
    """Run every stage; returns `OUT/doe_builtin`."""
    env = env or init_distributed(cfg.lm.device)
    out = Path(out)
    work = out / WORK_DIR
    train_dir, heldout_dir = work / "data" / "train", work / "data" / "heldout"
    if env.is_main:
        work.mkdir(parents=True, exist_ok=True)
        (work / RECIPE_FILE).write_text(json.dumps(cfg.to_dict(), indent=2) + "\n", encoding="utf-8")
        _generate(train_dir, cfg, "train", cfg.train_episodes, cfg.train_seed)
        if cfg.heldout_episodes > 0:
            _generate(heldout_dir, cfg, "heldout", cfg.heldout_episodes, HELDOUT_SPLIT.first_seed)
    wait_for_main(env)
    vq_dir = work / "vq"
    if _vq_done(vq_dir, cfg.vq):
        log.info("recipe: reusing the trained VQ in %s", vq_dir)
    else:
        train_vq(train_dir, vq_dir, cfg.vq, env)
    barrier(env)
    eval_data = heldout_dir if cfg.heldout_episodes > 0 else None
    lm_dir = work / "lm"
    final = train_lm(cfg.lm, train_dir, lm_dir, vq=vq_dir, resume=_latest(lm_dir), eval_data=eval_data, env=env)
    if cfg.finetune_episodes > 0:
        final = _finetune(work, final, cfg, eval_data, env)
    target = out / MODEL_DIR
    if env.is_main:
        card = (target / CARD_FILE).read_text(encoding="utf-8") if (target / CARD_FILE).is_file() else None
        _save_fp16(final, target)
        (target / RECIPE_FILE).write_text(json.dumps(cfg.to_dict(), indent=2) + "\n", encoding="utf-8")
        if card is not None:  # the model card documents the recipe; re-measure with its eval commands
            (target / CARD_FILE).write_text(card, encoding="utf-8")
        log.info("recipe: the built-in model is in %s", target)
    wait_for_main(env)
    return target

