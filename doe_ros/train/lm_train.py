"""World-model training: next-token loss over interleaved Doe-1 sequences, under torchrun/DDP or alone.

Per optimizer step: the global batch is cut into micro-batches (distributed.GlobalBatchSampler), each rank
runs its share with gradient accumulation (DDP syncs on the last one only), the loss is the sequence
module's Doe-1 loss (weighted CE with actions x5, plus z-loss 1e-5; `sequence.packed_loss`, the output
layer computed at the labelled positions alone), then grad clipping and AdamW with a cosine schedule.
bf16 autocast on CUDA, fp32 on CPU (bf16 autocast there too with dtype bfloat16).
Checkpoints are folders: the DoeWorldModel files (`save_pretrained`), `trainer_state.json` (step + the train
config), `optimizer.pt` (tensors only, loaded with weights_only=True) and one `rng-rank{r}.pt` per rank.
Resuming refuses a checkpoint whose architecture differs from the run's config and names the first
differing field.

Fine-tuning (`init`): a run may start from the weights of a saved model folder (`save_pretrained`, e.g. the
shipped `models/doe_builtin` or a converted checkpoint) instead of fresh ones: its VQ and BPE are kept, the
architecture is checked the same way, and the optimizer and schedule start at step 0.
"""

from __future__ import annotations

import contextlib
import json
import logging
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from tqdm import tqdm

from doe_ros.errors import UserError, check_known
from doe_ros.model.action import freeze_rows, frozen_row_ids, frozen_rows
from doe_ros.model.config import DoeConfig
from doe_ros.model.sequence import IGNORE, TokenSequence, collate, loss_targets, packed_loss
from doe_ros.model.text import TextTokenizer
from doe_ros.model.transformer import TransformerConfig
from doe_ros.model.vq import VQGAN
from doe_ros.model.world_model import DoeWorldModel, new_transformer
from doe_ros.train.config_file import load_config
from doe_ros.train.data import (TASKS, DataConfig, TokenizedDataset, cache_codes, eval_indices, make_builder,
                                open_shards, train_text_tokenizer)
from doe_ros.train.distributed import (BatchPlan, DistEnv, GlobalBatchSampler, all_reduce_sum, barrier,
                                       broadcast_object, init_distributed)
from doe_ros.train.logs import MetricsLog, summary
from doe_ros.train.optim import OptimConfig, build_optimizer, lr_at, set_lr

log = logging.getLogger("doe_ros.train")

MODEL_PRESETS = ("builtin", "tiny")
DTYPES = ("auto", "float32", "bfloat16")
STATE_FILE = "trainer_state.json"
OPTIM_FILE = "optimizer.pt"
RNG_FILE = "rng-rank{rank}.pt"
LATEST_FILE = "latest"      # in the run folder: the name of the newest complete checkpoint
FINAL_DIR = "model"         # in the run folder: the final DoeWorldModel (no trainer state)
SUMMARY_FILE = "train_summary.json"
TRAIN_STEM, EVAL_STEM = "train_log", "eval_log"
STAT_KEYS = ("loss", "ce", "ce_weighted", "z_loss", "action_ce")
SUM_KEYS = ("loss", "ce_weighted", "ce_sum", "z_sum", "labelled", "action_sum", "action_tokens")
TRAIN_COLUMNS = (["step", "epoch", "lr", *STAT_KEYS, "grad_norm", "tokens", "tok_s", "step_s"]
                 + [f"ce_{t}" for t in TASKS])
EVAL_COLUMNS = (["step", "examples", "ce", "action_ce"] + [f"ce_{t}" for t in TASKS]
                + ["plan_l2_1s", "plan_l2_2s", "plan_l2_3s", "plan_examples"])


@dataclass(frozen=True)
class LMTrainConfig:
    """Everything a world-model run depends on; saved in every checkpoint's trainer_state.json."""

    model: str = "builtin"                 # DoeConfig preset
    transformer: dict = field(default_factory=dict)  # overrides of the preset's TransformerConfig fields
    steps: int = 1000                      # optimizer steps (the schedule's total_steps)
    global_batch: int = 24                 # sequences per optimizer step over all ranks (paper: 24)
    micro_batch: int = 4                   # sequences per forward pass on one rank
    optim: OptimConfig = field(default_factory=OptimConfig)
    data: DataConfig = field(default_factory=DataConfig)
    eval_every: int = 200                  # 0 = only at the end (when eval data is given)
    eval_examples: int = 64
    save_every: int = 200
    keep_checkpoints: int = 2
    log_every: int = 10
    seed: int = 0
    device: str = "auto"
    dtype: str = "auto"                    # auto: bf16 autocast on CUDA, fp32 on CPU; bfloat16: autocast on
                                           # either (one process on this 2-vCPU Zen 4 VM: 1.35x the tokens/s of
                                           # fp32; 2 DDP ranks there: no faster, README)
    threads: int = 0                       # intra-op CPU threads per process (0: torch's default); on a
                                           # shared CPU 1 thread per rank is often faster than 2

    def __post_init__(self) -> None:
        if self.model not in MODEL_PRESETS:
            raise UserError(f"lm train config: model {self.model!r}; expected one of {MODEL_PRESETS}")
        if self.dtype not in DTYPES:
            raise UserError(f"lm train config: dtype {self.dtype!r}; expected one of {DTYPES}")
        if self.steps < 1:
            raise UserError(f"lm train config: steps must be >= 1, got {self.steps}")
        if self.optim.total_steps != self.steps:
            # one source of truth for the schedule length
            object.__setattr__(self, "optim", _optim(replace, self.optim, total_steps=self.steps))

    def to_dict(self) -> dict:
        """Nested plain dict."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> LMTrainConfig:
        """Inverse of `to_dict`; an unknown key anywhere is a UserError naming it."""
        d = dict(d)
        check_known(cls, d, "lm train config")
        if "optim" in d:
            o = dict(d["optim"])
            check_known(OptimConfig, o, "lm train config", prefix="optim.")
            d["optim"] = _optim(OptimConfig, **o)
        if "data" in d:
            d["data"] = DataConfig.from_dict(d["data"])
        if "transformer" in d:
            check_known(TransformerConfig, d["transformer"], "lm train config", prefix="transformer.")
        return cls(**d)

    def doe_config(self, vq: VQGAN | None = None) -> DoeConfig:
        """The architecture this config asks for (with the VQ's config when given)."""
        base = DoeConfig.builtin() if self.model == "builtin" else DoeConfig.tiny()
        tcfg = TransformerConfig.from_dict({**base.transformer.to_dict(), **self.transformer})
        cfg = base.with_changes(transformer=tcfg)
        if vq is not None:
            cfg = cfg.with_changes(vq=vq.cfg)
            if vq.cfg.n_embed != cfg.layout.n_image_codes:
                raise UserError(f"VQ has n_embed={vq.cfg.n_embed} codes but the {self.model} layout holds "
                                f"{cfg.layout.n_image_codes} image ids; train the VQ with --model {self.model}")
        return cfg


def load_lm_config(path: str | Path | None, **overrides) -> LMTrainConfig:
    """LMTrainConfig from a JSON file (if given) with non-None top-level overrides applied."""
    return load_config(LMTrainConfig, path, "lm train config", overrides)


# ------------------------------------------------------------------------------------------ architecture check
ARCH_FIELDS = ("transformer", "layout", "vq", "image_width", "image_height", "plan_encoding", "horizon",
               "size_token_unit")


def _flatten(d, prefix: str = "") -> dict:
    if isinstance(d, dict):
        out = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: list(d) if isinstance(d, tuple) else d}


def check_architecture(expected: DoeConfig, found: DoeConfig, where: str | Path) -> None:
    """UserError naming the first architecture field in which checkpoint `where` differs from the run."""
    want = _flatten({k: expected.to_dict()[k] for k in ARCH_FIELDS})
    have = _flatten({k: found.to_dict()[k] for k in ARCH_FIELDS})
    for key in sorted(set(want) | set(have)):
        if want.get(key) != have.get(key):
            raise UserError(f"checkpoint {where} has a different architecture: {key} is {have.get(key)!r} there, "
                            f"this run's config expects {want.get(key)!r}")


# ------------------------------------------------------------------------------------------ checkpoints
def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint folder, or a run folder whose `latest` file names one."""
    path = Path(path)
    if (path / LATEST_FILE).is_file():
        path = path / (path / LATEST_FILE).read_text(encoding="utf-8").strip()
    if not (path / STATE_FILE).is_file():
        raise UserError(f"resume: {path} is not a training checkpoint (no {STATE_FILE}); expected a "
                        f"checkpoint-NNNNNN folder or a run folder with a '{LATEST_FILE}' file")
    return path


def _optim(make, *args, **kwargs) -> OptimConfig:
    """An OptimConfig from `make` (OptimConfig or dataclasses.replace); a bad value is a UserError naming it."""
    try:
        return make(*args, **kwargs)
    except ValueError as e:
        raise UserError(f"lm train config: {e}") from None


def save_checkpoint(run_dir: Path, model: DoeWorldModel, opt: torch.optim.Optimizer, step: int,
                    cfg: LMTrainConfig, env: DistEnv, init: str | None = None) -> Path:
    """Write checkpoint-<step> (model, optimizer, step, config, per-rank RNG, the `init` folder a fine-tune
    started from) and point `latest` at it."""
    folder = run_dir / f"checkpoint-{step:06d}"
    if env.is_main:
        model.save_pretrained(folder)
        torch.save(opt.state_dict(), folder / OPTIM_FILE)
        state = {"step": step, "world_size": env.world_size, "train_config": cfg.to_dict()}
        if init is not None:
            state["init"] = init
        (folder / STATE_FILE).write_text(json.dumps(state, indent=2) + "\n", encoding="utf-8")
    barrier(env)
    rng = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available() and env.device.type == "cuda":
        rng["cuda"] = torch.cuda.get_rng_state(env.device)
    torch.save(rng, folder / RNG_FILE.format(rank=env.rank))
    barrier(env)
    if env.is_main:
        (run_dir / LATEST_FILE).write_text(folder.name + "\n", encoding="utf-8")
        old = sorted(run_dir.glob("checkpoint-*"))[:-cfg.keep_checkpoints] if cfg.keep_checkpoints > 0 else []
        for stale in old:
            shutil.rmtree(stale, ignore_errors=True)
        log.info("saved checkpoint %s", folder)
    return folder


def _load_tensors_only(path: Path):
    """torch.load that never unpickles code."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise UserError(f"resume: missing {path}") from None
    except Exception as e:  # UnpicklingError on anything but tensors/containers
        raise UserError(f"resume: {path} is not a tensors-only torch file ({type(e).__name__}: {e})") from None


# ------------------------------------------------------------------------------------------ model set-up
def text_from_rank0(ds, config: DoeConfig, env: DistEnv) -> TextTokenizer:
    """Rank 0 trains the BPE on the shards and sends it to the others (all ranks tokenize alike)."""
    from tokenizers import Tokenizer

    blob = train_text_tokenizer(ds, config).tokenizer.to_str() if env.is_main else None
    blob = broadcast_object(env, blob)
    return TextTokenizer(Tokenizer.from_str(blob), config.layout, offset=config.layout.text_start,
                         action_cfg=config.action)


def resolve_init(path: str | Path) -> Path:
    """The saved model folder a fine-tuning run starts from; a clear UserError when it is not one."""
    path = Path(path)
    if not (path / "config.json").is_file():
        raise UserError(f"init: {path} is not a saved model folder (no config.json); expected a folder written "
                        f"by save_pretrained, e.g. models/doe_builtin or a training run's model/")
    return path


def build_model(cfg: LMTrainConfig, ds, vq_dir: str | Path | None, resume: Path | None,
                env: DistEnv, init: Path | None = None) -> DoeWorldModel:
    """A fresh model (VQ from `vq_dir`, BPE from the shards), or the weights of a checkpoint (`resume`) or of a
    saved model (`init`), architecture-checked against the run's config."""
    start = resume if resume is not None else init
    if start is not None:
        model = DoeWorldModel.from_pretrained(start, device="cpu", prefill_dtype=None,  # trains exact
                                              decode_weights=None)
        vq = VQGAN.from_pretrained(vq_dir) if vq_dir is not None else model.vq
        expected = cfg.doe_config(vq)
        check_architecture(expected, model.config, start)
        # decoding settings are not trained: the run's preset wins over what the checkpoint was saved with
        model.config = model.config.with_changes(sampling=expected.sampling)
    else:
        if vq_dir is None:
            raise UserError("lm: a fresh run needs --vq (a folder written by `doe-ros train vq`)")
        vq = VQGAN.from_pretrained(vq_dir)
        config = cfg.doe_config(vq)
        text = text_from_rank0(ds, config, env)
        torch.manual_seed(cfg.seed)  # identical initial weights on every rank
        model = DoeWorldModel(config, new_transformer(config), vq, text)
    # loading stores q/k/v and gate/up fused for fast decoding; gradients must reach the separate Parameters
    model.transformer.set_decode_layout(False)
    emb = model.transformer.model.embed_tokens
    if frozen_rows(emb).numel() == 0:  # a loaded model has its sinusoidal rows but no hook yet
        freeze_rows(emb, frozen_row_ids(model.config.layout))
    model.transformer.to(env.device).train()
    model.vq.to(env.device).eval()
    return model


# ------------------------------------------------------------------------------------------ steps
def autocast(env: DistEnv, dtype: str):
    """bf16 autocast on CUDA (unless float32 is asked for); on a CPU plain fp32 unless bfloat16 is asked for
    (`auto` stays fp32 there: the shipped model's recipe trained so, and a CPU without native bf16 emulates it)."""
    if env.device.type == "cuda" and dtype in ("auto", "bfloat16"):
        return torch.autocast(device_type="cuda", dtype=torch.bfloat16)
    if env.device.type == "cpu" and dtype == "bfloat16":
        return torch.autocast(device_type="cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext()


@torch.no_grad()
def task_stats(logits: torch.Tensor, targets: torch.Tensor, w: torch.Tensor, rows: torch.Tensor,
               tasks: list[str], z_loss_weight: float) -> dict[str, tuple[float, int]]:
    """task -> (summed token CE, labelled tokens) of the batch rows serving it; `logits`, `targets`, `w` and
    `rows` as `packed_loss` and `loss_targets` give them (the labelled positions of the batch alone)."""
    owner = rows.nonzero()[:, 0]  # the batch row of each labelled position
    out = {}
    for task in sorted(set(tasks)):
        keep = torch.tensor([t == task for t in tasks], device=rows.device)[owner]
        _, s = packed_loss(logits[keep], targets[keep], w[keep], z_loss_weight)
        out[task] = (s["ce"] * s["tokens"], s["tokens"])
    return out


def _ntokens(ids: torch.Tensor, labels: torch.Tensor, pad: int) -> int:
    """Non-padding tokens of a right-padded batch (a labelled pad or BOS still counts)."""
    return int(((ids != pad) | (labels != IGNORE)).sum())


class Trainer:
    """One run: model, data, optimizer, sampler; `run()` trains from the current step to `cfg.steps`."""

    def __init__(self, cfg: LMTrainConfig, data: str | Path, out: str | Path, vq: str | Path | None = None,
                 eval_data: str | Path | None = None, resume: str | Path | None = None,
                 env: DistEnv | None = None, init: str | Path | None = None):
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        self.env = env or init_distributed(cfg.device)
        self.out = Path(out)
        ds = open_shards(data)
        ckpt = resolve_checkpoint(resume) if resume is not None else None
        if ckpt is not None and init is not None:
            raise UserError("lm: give --resume (continue a run) or --init (start a run from a model's weights), "
                            "not both; a resumed fine-tuning run needs only --resume")
        self.start_step = 0
        self.init = resolve_init(init) if init is not None else None
        # the model folder the run's weights first came from: --init, or what the resumed checkpoint says
        self.started_from = str(self.init) if self.init is not None else None
        if ckpt is not None:
            state = json.loads((ckpt / STATE_FILE).read_text(encoding="utf-8"))
            self.start_step = int(state["step"])
            self.started_from = state.get("init")
        self.model = build_model(cfg, ds, vq, ckpt, self.env, init=self.init)
        self.cfg = cfg
        m = self.model
        self.z_loss_weight = m.config.z_loss_weight
        self.pad = m.layout.pad
        w, h = m.config.image_width, m.config.image_height
        builder = make_builder(m.config, m.text)
        max_len = m.config.transformer.max_position_embeddings
        codes = cache_codes(ds, m.vq, w, h, self.env, self.env.device)
        self.train_set = TokenizedDataset(ds, codes, builder, cfg.data, max_len)
        self.eval_set = None
        if eval_data is not None:
            eds = open_shards(eval_data, what="eval data")
            self.eval_set = TokenizedDataset(eds, cache_codes(eds, m.vq, w, h, self.env, self.env.device), builder,
                                             cfg.data, max_len)
        self.plan = BatchPlan(cfg.global_batch, cfg.micro_batch, self.env.world_size)
        self.sampler = GlobalBatchSampler(len(self.train_set), self.plan, self.env.rank, cfg.data.seed)
        self.net: nn.Module = m.transformer
        if self.env.distributed:
            ids = [self.env.device.index] if self.env.device.type == "cuda" else None
            self.net = nn.parallel.DistributedDataParallel(m.transformer, device_ids=ids)
        self.opt = build_optimizer(m.transformer, cfg.optim)
        if ckpt is not None:
            self._restore(ckpt)
        self.metrics = MetricsLog(self.out, TRAIN_STEM, TRAIN_COLUMNS) if self.env.is_main else None
        self.eval_metrics = MetricsLog(self.out, EVAL_STEM, EVAL_COLUMNS) if self.env.is_main else None
        if self.env.is_main:
            n = m.transformer.num_parameters()
            log.info("lm: %s (%.1fM params), %d examples from %s, global batch %d = %d ranks x %d accum x %d, "
                     "%s, steps %d..%d", m.config.name, n / 1e6, len(self.train_set), data, cfg.global_batch,
                     self.env.world_size, self.plan.accum_steps, cfg.micro_batch, self.env.device,
                     self.start_step, cfg.steps)

    def _restore(self, ckpt: Path) -> None:
        """Optimizer state and this rank's RNG from a checkpoint."""
        self.opt.load_state_dict(_load_tensors_only(ckpt / OPTIM_FILE))
        rng_file = ckpt / RNG_FILE.format(rank=self.env.rank)
        if rng_file.is_file():  # absent when the world size changed: the data order is step-seeded anyway
            rng = _load_tensors_only(rng_file)
            torch.set_rng_state(rng["torch"])
            if "cuda" in rng and self.env.device.type == "cuda":
                torch.cuda.set_rng_state(rng["cuda"], self.env.device)
        log.info("resumed from %s at step %d", ckpt, self.start_step)

    def train_step(self, step: int) -> dict:
        """One optimizer step over this rank's micro-batches; returns local sums for logging."""
        cfg, env = self.cfg, self.env
        set_lr(self.opt, lr_at(step, cfg.optim))
        epoch = self.sampler.epoch_of(step)
        micro = self.sampler.micro_batches(step)
        sums = {k: 0.0 for k in SUM_KEYS}
        per_task: dict[str, list[float]] = {t: [0.0, 0.0] for t in TASKS}
        tokens = 0
        for k, idx in enumerate(micro):
            tasks, ids, labels, weights = self.train_set.batch(idx, epoch)
            ids, labels, weights = ids.to(env.device), labels.to(env.device), weights.to(env.device)
            last = k == len(micro) - 1
            sync = contextlib.nullcontext() if last or not env.distributed else self.net.no_sync()
            rows, targets, w = loss_targets(labels, weights)
            with sync:
                with autocast(env, cfg.dtype):
                    logits = self.net(ids, read=rows)  # the output layer only where the loss reads it
                loss, stats = packed_loss(logits, targets, w, self.z_loss_weight)
                (loss / len(micro)).backward()
            sums["loss"] += stats["loss"] / len(micro)  # the optimised objective: mean over micro-batches
            sums["ce_weighted"] += stats["ce_weighted"] / len(micro)
            sums["ce_sum"] += stats["ce"] * stats["tokens"]  # the rest token-weighted, across micro-batches
            sums["z_sum"] += stats["z_loss"] * stats["tokens"]
            sums["labelled"] += stats["tokens"]
            sums["action_sum"] += stats["action_ce"] * stats["action_tokens"]
            sums["action_tokens"] += stats["action_tokens"]
            for t, (ce_sum, n) in task_stats(logits.detach(), targets, w, rows, tasks, self.z_loss_weight).items():
                per_task[t][0] += ce_sum
                per_task[t][1] += n
            tokens += _ntokens(ids, labels, self.pad)
        clip = cfg.optim.grad_clip if cfg.optim.grad_clip > 0 else float("inf")
        gnorm = float(torch.nn.utils.clip_grad_norm_(self.model.transformer.parameters(), clip))
        self.opt.step()
        self.opt.zero_grad(set_to_none=True)
        return {"sums": sums, "per_task": per_task, "tokens": tokens, "grad_norm": gnorm}

    def _reduce(self, steps: list[dict]) -> dict:
        """Average the logged steps over steps and ranks; per-task CE is token-weighted."""
        keys = list(SUM_KEYS)
        vec = [sum(s["sums"][k] for s in steps) for k in keys]
        vec += [sum(s["per_task"][t][i] for s in steps) for t in TASKS for i in (0, 1)]
        vec += [sum(s["tokens"] for s in steps)]
        t = all_reduce_sum(self.env, torch.tensor(vec, dtype=torch.float64, device=self._reduce_device()))
        t = t.cpu().tolist()
        v = dict(zip(keys, t))
        n = len(steps) * self.env.world_size
        row = {"loss": v["loss"] / n, "ce_weighted": v["ce_weighted"] / n, "ce": v["ce_sum"] / max(v["labelled"], 1),
               "z_loss": v["z_sum"] / max(v["labelled"], 1),
               "action_ce": v["action_sum"] / v["action_tokens"] if v["action_tokens"] else None}
        base = len(keys)
        for j, task in enumerate(TASKS):
            s, c = t[base + 2 * j], t[base + 2 * j + 1]
            row[f"ce_{task}"] = s / c if c else None
        row["tokens"] = int(t[-1])
        row["grad_norm"] = float(np.mean([s["grad_norm"] for s in steps]))
        return row

    def _reduce_device(self) -> torch.device:
        return self.env.device if self.env.device.type == "cuda" else torch.device("cpu")

    @torch.no_grad()
    def evaluate(self, step: int) -> dict | None:
        """Held-out loss per task (fixed examples, task draws of epoch 0) and teacher-forced plan L2."""
        if self.eval_set is None:
            return None
        env, es = self.env, self.eval_set
        self.net.eval()
        idx = eval_indices(len(es), self.cfg.eval_examples)[env.rank::env.world_size]
        per_task = {t: [0.0, 0.0] for t in TASKS}
        ce_sum = act_sum = n_tok = n_act = 0.0
        l2 = np.zeros(3)
        n_plan = 0
        for start in range(0, len(idx), self.cfg.micro_batch):
            chunk = idx[start:start + self.cfg.micro_batch]
            tasks, seqs = zip(*(es.example(int(i), 0) for i in chunk))
            ids, labels, weights = (x.to(env.device) for x in collate(list(seqs), self.pad))
            with autocast(env, self.cfg.dtype):
                logits = self.model.transformer(ids)
            rows, targets, w = loss_targets(labels, weights)
            flat = logits[rows]
            _, s = packed_loss(flat, targets, w, self.z_loss_weight)
            ce_sum += s["ce"] * s["tokens"]
            n_tok += s["tokens"]
            act_sum += s["action_ce"] * s["action_tokens"]
            n_act += s["action_tokens"]
            for t, (cs, c) in task_stats(flat, targets, w, rows, list(tasks), self.z_loss_weight).items():
                per_task[t][0] += cs
                per_task[t][1] += c
            for b, (task, seq) in enumerate(zip(tasks, seqs)):
                if task == "plan":
                    err = plan_l2(logits[b].float(), seq, self.train_set.builder)
                    if err is not None:
                        l2 += err
                        n_plan += 1
        self.net.train()
        vec = [ce_sum, n_tok, act_sum, n_act, *[v for t in TASKS for v in per_task[t]], *l2.tolist(), n_plan,
               len(idx)]
        t = all_reduce_sum(env, torch.tensor(vec, dtype=torch.float64, device=self._reduce_device())).cpu().tolist()
        row = {"step": step, "ce": t[0] / max(t[1], 1), "action_ce": t[2] / t[3] if t[3] else None}
        for j, task in enumerate(TASKS):
            s, c = t[4 + 2 * j], t[5 + 2 * j]
            row[f"ce_{task}"] = s / c if c else None
        base = 4 + 2 * len(TASKS)
        n_plan = t[base + 3]
        for j, sec in enumerate(("1s", "2s", "3s")):
            row[f"plan_l2_{sec}"] = t[base + j] / n_plan if n_plan else None
        row["plan_examples"] = int(n_plan)
        row["examples"] = int(t[base + 4])
        if self.eval_metrics is not None:
            self.eval_metrics.write(row)
            log.info(summary(f"eval step {step}", row, ["ce", "action_ce", *[f"ce_{t}" for t in TASKS],
                                                         "plan_l2_1s", "plan_l2_2s", "plan_l2_3s"]))
        return row

    def run(self) -> Path:
        """Train to `cfg.steps`, with periodic logs, evaluation and checkpoints; returns the final model folder."""
        cfg, env = self.cfg, self.env
        bar = tqdm(total=cfg.steps, initial=self.start_step, desc="train lm", unit="step", disable=not env.is_main)
        window: list[dict] = []
        t0 = time.perf_counter()
        for step in range(self.start_step, cfg.steps):
            window.append(self.train_step(step))
            bar.update(1)
            done = step + 1
            last = done == cfg.steps
            if done % cfg.log_every == 0 or last:
                row = self._reduce(window)
                dt = time.perf_counter() - t0
                row.update(step=done, epoch=self.sampler.epoch_of(step), lr=self.opt.param_groups[0]["lr"],
                           tok_s=row["tokens"] / dt, step_s=len(window) / dt)
                if self.metrics is not None:
                    self.metrics.write(row)
                    bar.set_postfix(loss=f"{row['loss']:.3f}", tok_s=f"{row['tok_s']:.0f}")
                    log.info(summary(f"step {done}/{cfg.steps}", row, ["loss", "ce", "action_ce", "z_loss",
                                                                        "grad_norm", "lr", "tok_s", "step_s"]))
                window, t0 = [], time.perf_counter()
            if self.eval_set is not None and ((cfg.eval_every and done % cfg.eval_every == 0) or last):
                self.evaluate(done)
            if (cfg.save_every and done % cfg.save_every == 0) or last:
                save_checkpoint(self.out, self.model, self.opt, done, cfg, env, init=self.started_from)
                t0 = time.perf_counter()  # saving is not training time
        bar.close()
        divergence = self.rank_divergence()
        final = self.out / FINAL_DIR
        if env.is_main:
            self.model.transformer.eval()
            self.model.save_pretrained(final)
            (final / "train_config.json").write_text(json.dumps(cfg.to_dict(), indent=2) + "\n", encoding="utf-8")
            summary_row = {"steps": cfg.steps, "world_size": env.world_size, "rank_param_max_abs_diff": divergence}
            if self.started_from is not None:
                summary_row["init"] = self.started_from
            (final / SUMMARY_FILE).write_text(json.dumps(summary_row, indent=2) + "\n", encoding="utf-8")
            log.info("lm: final model in %s", final)
        barrier(env)
        return final

    @torch.no_grad()
    def rank_divergence(self) -> float:
        """Max |param - rank 0's param| over all parameters and ranks (0.0 alone); logged, a DDP sanity check."""
        if not self.env.distributed:
            return 0.0
        worst = torch.zeros((), dtype=torch.float64, device=self._reduce_device())
        for p in self.model.transformer.parameters():
            ref = p.detach().clone()
            dist.broadcast(ref, src=0)
            worst = torch.maximum(worst, (p.detach() - ref).abs().max().double().to(worst.device))
        dist.all_reduce(worst, op=dist.ReduceOp.MAX)
        value = float(worst)
        if self.env.is_main:
            (log.info if value == 0.0 else log.warning)(
                "ddp: parameters across %d ranks differ by at most %.3g", self.env.world_size, value)
        return value


def plan_l2(logits: torch.Tensor, seq: TokenSequence, builder) -> np.ndarray | None:
    """Teacher-forced plan L2 (m) averaged over the first 2, 4, 6 waypoints (1 s, 2 s, 3 s), or None.

    Each labelled waypoint token is the argmax over its own bin range (x/y or yaw) of the logits one
    position earlier, so the error is the model's, not a grammar slip's; examples whose future is only
    partly known are skipped.
    """
    span = [s for s in seq.spans if s.kind == "plan"][-1]
    labels = seq.labels[span.start:span.end - 1]  # without the closing SEP
    p = builder.horizon
    if len(labels) != 5 * p or any(v == IGNORE for v in labels):
        return None
    lay = builder.layout
    xy0, yaw0 = lay.xy_start, lay.yaw_start
    pred = []
    for k in range(p):
        row = [lay.boa]
        for slot in (1, 2, 3):
            pos = span.start + 5 * k + slot - 1  # the logits one position before the token predict it
            lo, n = (xy0, lay.xy_count) if slot < 3 else (yaw0, lay.yaw_count)
            row.append(lo + int(torch.argmax(logits[pos, lo:lo + n])))
        pred += row + [lay.eoa]
    a = builder.action
    got = builder.decode_blocks(a.decode_plan(pred))[:, :2]
    want = builder.decode_blocks(a.decode_plan(labels))[:, :2]
    err = np.linalg.norm(got - want, axis=1)
    return np.array([err[:2].mean(), err[:4].mean(), err[:6].mean()])


def train_lm(cfg: LMTrainConfig, data: str | Path, out: str | Path, vq: str | Path | None = None,
             eval_data: str | Path | None = None, resume: str | Path | None = None,
             env: DistEnv | None = None, init: str | Path | None = None) -> Path:
    """Train (or resume, or fine-tune from `init`'s weights) a world model; returns the final model folder."""
    return Trainer(cfg, data, out, vq, eval_data, resume, env, init).run()
