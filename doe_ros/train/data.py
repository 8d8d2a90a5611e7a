"""Shards -> tokenized training examples of the Doe-1 tasks.

Every frame's image is encoded with the trained VQ once; the codes are cached next to the shards
(`vq_codes-<fingerprint>.npy`, keyed by a hash of the VQ weights and the input size, so a retrained
tokenizer never reuses stale codes). An example is a window of consecutive frames of one episode ending
at some frame; a seeded draw per (epoch, example) picks its task from the mix, and the model's own
`SequenceBuilder` turns it into ids, labels and loss weights (the format lives there, not here).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from doe_ros.data.shards import ShardDataset
from doe_ros.errors import UserError, from_known
from doe_ros.model.action import ActionTokenizer
from doe_ros.model.config import DoeConfig
from doe_ros.model.image import fit_image
from doe_ros.model.sequence import SeqFrame, SequenceBuilder, TokenSequence, collate
from doe_ros.model.text import TextTokenizer
from doe_ros.model.vq import VQGAN
from doe_ros.train.distributed import DistEnv, wait_for_main

log = logging.getLogger("doe_ros.train")

TASKS = ("describe", "qa", "counterfactual", "plan", "imagine")
CODES_PREFIX = "vq_codes-"
ENCODE_BATCH = 64
COUNTERFACTUAL_KINDS = ("counterfactual",)


@dataclass(frozen=True)
class TaskMix:
    """Relative sampling weight of each task (renormalised over the tasks an example can serve)."""

    describe: float = 0.2
    qa: float = 0.15
    counterfactual: float = 0.15
    plan: float = 0.3
    imagine: float = 0.2

    def __post_init__(self) -> None:
        if any(getattr(self, t) < 0 for t in TASKS) or sum(getattr(self, t) for t in TASKS) <= 0:
            raise ValueError(f"task mix: weights must be >= 0 with a positive sum, got {asdict(self)}")

    def weights(self) -> np.ndarray:
        """Weights in `TASKS` order."""
        return np.array([getattr(self, t) for t in TASKS], dtype=np.float64)


@dataclass(frozen=True)
class TaskFrames:
    """Frames per example of each task, the latest included (Doe-1: 1 for QA, 5 for planning)."""

    describe: int = 2
    qa: int = 1
    counterfactual: int = 1
    plan: int = 5
    imagine: int = 3

    def __post_init__(self) -> None:
        if any(getattr(self, t) < 1 for t in TASKS) or self.imagine < 2:
            raise ValueError(f"task frames: every task needs >= 1 frame (imagine >= 2), got {asdict(self)}")


@dataclass(frozen=True)
class DataConfig:
    """How shards become examples."""

    mix: TaskMix = field(default_factory=TaskMix)
    frames: TaskFrames = field(default_factory=TaskFrames)
    max_qa: int = 3               # QA pairs per QA example (drawn from the frame's pairs)
    label_history: bool = False   # also put loss on context frames' plan blocks
    # past-motion dropout: the share of planning examples whose context motions lose their lateral part
    # (forward kept, sideways and yaw 0, unlabelled), against copying the past motion (MODEL.md "Steering")
    motion_dropout: float = 0.0
    # the share of examples whose context frames' labelled plan blocks follow their action in words
    # (the narrator's, given, unlabelled), as the last frame's plan of a planning example does (MODEL.md "Steering")
    context_actions: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("motion_dropout", "context_actions"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"data: {name} must lie in [0, 1], got {getattr(self, name)}")

    def to_dict(self) -> dict:
        """Nested plain dict."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> DataConfig:
        """Inverse of `to_dict`; unknown keys are a UserError."""
        d = dict(d)
        if "mix" in d:
            d["mix"] = from_known(TaskMix, d["mix"], "data.mix")
        if "frames" in d:
            d["frames"] = from_known(TaskFrames, d["frames"], "data.frames")
        return from_known(cls, d, "data")

    @property
    def history(self) -> int:
        """The longest window any task needs."""
        return max(getattr(self.frames, t) for t in TASKS)


def open_shards(path: str | Path, what: str = "data") -> ShardDataset:
    """A ShardDataset with at least one episode, else a UserError naming the folder."""
    ds = ShardDataset(path)
    if len(ds.episodes) == 0 or len(ds) == 0:
        raise UserError(f"{what} folder {str(path)!r} holds no episodes; expected shards written by "
                        f"`doe-ros world --format shards` with at least one episode")
    return ds


def fitted_images(ds: ShardDataset, indices: np.ndarray, width: int, height: int) -> np.ndarray:
    """(B, height, width, 3) uint8: the frames at `indices`, centre-cropped and resized to the model size."""
    return np.stack([fit_image(np.asarray(ds.image(int(i))), width, height) for i in indices])


# ------------------------------------------------------------------------------------------ code cache
def vq_fingerprint(vq: VQGAN, width: int, height: int) -> str:
    """A hash of the VQ config, weights and input size: the key of the code cache."""
    h = hashlib.sha256(json.dumps({"cfg": vq.cfg.to_dict(), "size": [width, height]}, sort_keys=True).encode())
    for name, t in sorted(vq.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().float().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def cache_codes(ds: ShardDataset, vq: VQGAN, width: int, height: int, env: DistEnv | None = None,
                device: torch.device | str = "cpu", batch: int = ENCODE_BATCH) -> np.ndarray:
    """(N, h, w) int16 codes of every frame, computed once (by rank 0) and then read from the cache."""
    env = env or DistEnv()
    path = ds.root / f"{CODES_PREFIX}{vq_fingerprint(vq, width, height)}.npy"
    if env.is_main and not path.is_file():
        vq = vq.to(device).eval()
        chunks = []
        # the other ranks wait idle meanwhile (torchrun gives each rank 1 thread): use every core of the machine
        threads = torch.get_num_threads()
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
        torch.set_num_threads(max(threads, cores))
        try:
            for start in tqdm(range(0, len(ds), batch), desc=f"tokenize {ds.root.name}", unit="batch"):
                idx = np.arange(start, min(start + batch, len(ds)))
                chunks.append(vq.encode(torch.from_numpy(fitted_images(ds, idx, width, height))).cpu().numpy())
        finally:
            torch.set_num_threads(threads)
        codes = np.concatenate(chunks).astype(np.int16)
        tmp = path.with_suffix(f".tmp{os.getpid()}.npy")
        np.save(tmp, codes)
        os.replace(tmp, path)  # atomic: another run never reads a half-written cache
        log.info("cached %d frames' VQ codes %s in %s", len(codes), codes.shape[1:], path)
    wait_for_main(env)
    codes = np.load(path)
    if len(codes) != len(ds):
        raise UserError(f"code cache {path} has {len(codes)} frames, the shards {len(ds)}; delete it to rebuild")
    return codes


# ------------------------------------------------------------------------------------------ text
def shard_texts(ds: ShardDataset) -> list[str]:
    """Every description, action text, question and answer of the shards."""
    out: list[str] = []
    for i in range(len(ds)):
        s = ds[i]
        out += [s.description, s.action_text]
        for q in s.qa:
            out += [q.question, q.answer]
    return [t for t in out if t]


def train_text_tokenizer(ds: ShardDataset, config: DoeConfig) -> TextTokenizer:
    """A byte-level BPE trained on the shards' texts and the prompts (deterministic for the same shards)."""
    p = config.prompts
    corpus = shard_texts(ds) + [p.first_image, p.next_image, p.describe, p.action, p.plan]
    size = min(config.text_vocab_size, config.layout.text_count)
    return TextTokenizer.train(corpus, size, config.layout, config.action)


# ------------------------------------------------------------------------------------------ examples
@dataclass(frozen=True)
class FrameRecord:
    """What the sequence builder needs of one shard sample (everything but the pixels)."""

    description: str | None
    action_text: str | None
    qa: tuple[tuple[str, str], ...]
    cf: tuple[tuple[str, str], ...]
    plan: np.ndarray           # (p, 3) cumulative; NaN rows where the future is unknown
    ego_motion: np.ndarray | None


def _record(ds: ShardDataset, i: int) -> FrameRecord:
    s = ds.sample(i, copy_image=False)  # the pixels come from the token codes, never read here
    plan = np.asarray(s.future_plan, dtype=np.float64).copy()
    plan[~np.asarray(s.future_valid, dtype=bool)] = np.nan
    qa = tuple((q.question, q.answer) for q in s.qa if q.kind not in COUNTERFACTUAL_KINDS)
    cf = tuple((q.question, q.answer) for q in s.qa if q.kind in COUNTERFACTUAL_KINDS)
    return FrameRecord(s.description or None, s.action_text or None, qa, cf, plan,
                       None if s.ego_motion is None else np.asarray(s.ego_motion, dtype=np.float64))


class TokenizedDataset:
    """Examples (task, TokenSequence) over the windows of a shard folder; deterministic per (seed, epoch, i)."""

    def __init__(self, ds: ShardDataset, codes: np.ndarray, builder: SequenceBuilder, cfg: DataConfig,
                 max_len: int):
        self.ds = ds
        self.codes = codes
        self.builder = builder
        self.cfg = cfg
        self.max_len = max_len
        self.records = [_record(ds, i) for i in range(len(ds))]
        self.truncated = 0  # examples cut at max_len even with one frame (their tail loses its labels)
        h = cfg.history
        # one window ending at every frame (shorter at an episode's start), never crossing episodes
        self.windows: list[range] = []
        for e in range(len(ds.episodes)):
            r = ds.episode_range(e)
            for end in r:
                self.windows.append(range(max(r.start, end - h + 1), end + 1))
        if not self.windows:
            raise UserError(f"data folder {str(ds.root)!r} holds no frames")

    def __len__(self) -> int:
        return len(self.windows)

    def _frame(self, i: int) -> SeqFrame:
        r = self.records[i]
        return SeqFrame(image_codes=torch.from_numpy(self.codes[i].astype(np.int64)), description=r.description,
                        qa=[], action_text=r.action_text, plan=r.plan, ego_motion=r.ego_motion)

    def available(self, window: range) -> list[str]:
        """Tasks the window's latest frame can serve."""
        last = self.records[window[-1]]
        ok = {"describe": last.description is not None, "qa": bool(last.qa), "counterfactual": bool(last.cf),
              "plan": bool(np.all(np.isfinite(last.plan[0]))),
              "imagine": len(window) >= 2 and last.ego_motion is not None}
        return [t for t in TASKS if ok[t]]

    def task_of(self, index: int, epoch: int) -> str:
        """The task example `index` serves in `epoch` (seeded draw from the mix)."""
        tasks = self.available(self.windows[index])
        if not tasks:
            return "imagine" if len(self.windows[index]) >= 2 else "describe"
        w = np.array([getattr(self.cfg.mix, t) for t in tasks])
        if w.sum() <= 0:
            w = np.ones(len(tasks))
        rng = np.random.default_rng([self.cfg.seed, epoch, index])
        return tasks[int(rng.choice(len(tasks), p=w / w.sum()))]

    def example(self, index: int, epoch: int = 0, task: str | None = None) -> tuple[str, TokenSequence]:
        """(task, sequence) of example `index`, shortened until it fits `max_len`."""
        window = self.windows[index]
        task = task or self.task_of(index, epoch)
        rng = np.random.default_rng([self.cfg.seed, epoch, index, 1])
        n = min(len(window), getattr(self.cfg.frames, task))
        if task == "imagine":
            n = max(n, 2)
        last = self.records[window[-1]]
        pairs = {"qa": last.qa, "counterfactual": last.cf}.get(task, ())
        if len(pairs) > self.cfg.max_qa:
            pick = sorted(rng.choice(len(pairs), self.cfg.max_qa, replace=False))
            pairs = tuple(pairs[k] for k in pick)
        minimum = 2 if task == "imagine" else 1
        lateral = not (task == "plan" and self._chance(self.cfg.motion_dropout, epoch, index, 2))
        actions = self._chance(self.cfg.context_actions, epoch, index, 3)
        while True:  # too long: drop the oldest frames first, then QA pairs, then cut the tail
            frames = [self._frame(i) for i in window[len(window) - n:]]
            frames[-1].qa = list(pairs)
            seq = self._build(task, frames, lateral, actions)
            if len(seq) <= self.max_len:
                return task, seq
            if n > minimum:
                n -= 1
            elif len(pairs) > 1:
                pairs = pairs[:-1]
            else:
                self.truncated += 1
                return task, _truncate(seq, self.max_len)

    def _chance(self, share: float, epoch: int, index: int, stream: int) -> bool:
        """True for `share` of the examples: a draw from the example's own `stream`, so that turning one
        option on leaves every other draw of the example as it was (no draw at all when `share` is 0)."""
        return share > 0 and np.random.default_rng([self.cfg.seed, epoch, index, stream]).random() < share

    def _build(self, task: str, frames: list[SeqFrame], lateral: bool = True, actions: bool = False
               ) -> TokenSequence:
        b, kw = self.builder, {"label_history": self.cfg.label_history, "context_actions": actions}
        if task == "describe":
            return b.describe(frames, **kw)
        if task in ("qa", "counterfactual"):
            return b.qa(frames, **kw)
        if task == "plan":
            return b.plan(frames, lateral_history=lateral, **kw)
        return b.imagine(frames, **kw)

    def batch(self, indices, epoch: int) -> tuple[list[str], torch.Tensor, torch.Tensor, torch.Tensor]:
        """(tasks, ids, labels, weights) of a micro-batch, right-padded."""
        tasks, seqs = zip(*(self.example(int(i), epoch) for i in indices))
        ids, labels, weights = collate(list(seqs), self.builder.layout.pad)
        return list(tasks), ids, labels, weights


def _truncate(seq: TokenSequence, n: int) -> TokenSequence:
    """The first `n` tokens of `seq` (spans clipped, empty ones dropped)."""
    spans = [replace(sp, end=min(sp.end, n)) for sp in seq.spans if sp.start < n]
    return TokenSequence(seq.ids[:n], seq.labels[:n], seq.weights[:n], spans)


def eval_indices(n: int, count: int) -> np.ndarray:
    """`count` evenly spaced example indices (a fixed held-out subset)."""
    return np.unique(np.linspace(0, n - 1, num=min(count, n)).round().astype(np.int64))


def make_builder(config: DoeConfig, text: TextTokenizer) -> SequenceBuilder:
    """The model's sequence builder for this config and tokenizer."""
    return SequenceBuilder(config, config.layout, text, ActionTokenizer(config.action, config.layout))

