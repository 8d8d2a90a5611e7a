"""DoeWorldModel (DESIGN.md contract): describe / answer / plan / imagine over a rolling camera stream.

The live context is a `ContextStream`: one KV cache holding `BOS` and, per kept frame, its draw prompt +
image block and (once the next frame has arrived) its plan block with the executed first waypoint. A call
with frames [f1..f5] after [f0..f4] trims f0 from the front of the cache, appends f4's plan block (f5's
ego_motion, or the model's own planned waypoint when that is None) and f5's image: nothing else is
re-encoded. Frames the cache holds past the call's shared prefix (an in-between camera frame) are
truncated away, with the plan block before them. Task suffixes (description, answer, plan) are fed after
the tip and truncated back, imagine runs in a fork, so generated tokens never pollute the live context.

Every frame's plan block starts with the same tokens (plan prompt, BOA), whatever the ego motion written
after them, so they are fed in the frame's own prefill and held after its image (`ContextStream.plan_prefix`):
a plan straight from the image starts from their logits (one forward pass fewer), the next frame's prefill
continues after them, and a task that needs the tip right after the image (describe, answer, reasoned plan,
imagine) drops them first.
"""

from __future__ import annotations

import hashlib
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np
import torch

from doe_ros.errors import UserError
from doe_ros.model.action import ActionTokenizer, init_bin_head, init_number_rows
from doe_ros.model.checkpoint import is_hf_chameleon, load_config, load_transformer, save_transformer
from doe_ros.model.config import DoeConfig
from doe_ros.model.decode import (SampleSpec, VocabMasks, decode_plan, feed, generate_image, generate_image_drafted,
                                  generate_text, image_block_codes)
from doe_ros.model.frame import Frame
from doe_ros.model.image import check_image, fit_image
from doe_ros.model.kv_cache import KVCache
from doe_ros.model.pose import poses_to_steps
from doe_ros.model.sequence import SequenceBuilder
from doe_ros.model.text import TextTokenizer
from doe_ros.model.transformer import (DoeTransformer, apply_rope, auto_decode_weights, auto_prefill_dtype,
                                       decode_weights_from_name, form_name, passes_in_this_thread,
                                       prefill_dtype_from_name)
from doe_ros.model.vocab import chameleon_layout
from doe_ros.model.vq import VQGAN

DOE_SECTION = "doe"       # our section of config.json (checkpoint.py keeps `transformer` beside it)
VQ_DIR = "vq"             # VQGAN.save_pretrained folder inside a checkpoint
TEXT_DIR = "text"         # TextTokenizer.save folder inside a checkpoint
HF_TOKENIZER_DIR = "tokenizer"  # Lumina/Doe-1: tokenizer/{text_tokenizer.json, vqgan.yaml, vqgan.ckpt}
DRAFT_TEXTS = 4   # earlier texts per turn that drafts are looked up in (sampling.draft_text)
DRAFT_TURNS = 64  # turns remembered (answers: one per question asked), the oldest forgotten first
TEXT_ROOM = 8  # cache slots a text turn may take beyond max_text_tokens (its SEP, the last picks fed): sizes caches


# ---------------------------------------------------------------------------------------------------
# The rolling context


@dataclass
class FrameEntry:
    """One frame in the live context: its tokens, and what the model said about it (cached)."""

    stamp_ns: int
    codes: torch.Tensor                 # (h, w) VQ codes of the fitted image
    prompt_ids: list[int]               # the draw prompt + SEP it was encoded with
    image_ids: list[int]                # image block + SEP
    plan_ids: list[int] | None = None   # plan prompt + plan block + SEP, once appended
    description_ids: list[int] | None = None   # generated description + SEP
    action_ids: list[int] | None = None        # generated action-in-words + SEP
    plan: np.ndarray | None = None      # the model's (p, 3) cumulative plan for this frame (reasoned)
    direct_plan: np.ndarray | None = None  # ... planned straight from the image (no text turns)
    first_wp: np.ndarray | None = None  # waypoint 1 of that plan (the motion it would execute)

    @property
    def ids(self) -> list[int]:
        """This frame's tokens as held in the cache."""
        return self.prompt_ids + self.image_ids + (self.plan_ids or [])

    @property
    def length(self) -> int:
        """Tokens of this frame in the cache."""
        return len(self.prompt_ids) + len(self.image_ids) + len(self.plan_ids or [])


@dataclass(frozen=True)
class NextFrameScores:
    """`DoeWorldModel.next_frame_scores`: per cell of a true next frame, what the model predicts from the true
    cells before it."""

    predicted: torch.Tensor  # (h, w) codebook indices: the likeliest code of each cell
    logprob: torch.Tensor    # (h, w) log-probability (nats) of the true code, among the image codes


@dataclass
class TailStash:
    """The frame `_drop_tail` last removed, with its cache slots: putting the same frame back at the same
    place copies them instead of encoding it again. (A fast camera's in-between frames plan on a history
    that skips the newest history frame, so every new history frame swaps it out and back in.)"""

    prev_stamp: int          # the frame it followed
    position: int            # absolute position of its first token (the previous frame's plan block)
    plan_ids: list[int]      # that plan block (the ego motion it was written with)
    entry: FrameEntry        # its prompt and image tokens
    kv: list[tuple[torch.Tensor, torch.Tensor]]  # per layer: K/V of plan_ids + prompt + image


@dataclass
class ContextStream:
    """The KV-cached context of a camera stream: cache + per-frame token spans keyed by stamp_ns."""

    cache: KVCache
    frames: list[FrameEntry] = field(default_factory=list)
    bos_kv: list[tuple[torch.Tensor, torch.Tensor]] | None = None  # BOS's un-rotated K/V per layer
    stash: TailStash | None = None
    plan_prefix: list[int] = field(default_factory=list)  # the tip frame's plan prefix held after its image
    prefix_logits: torch.Tensor | None = None  # after it: the logits of waypoint 1's x (the xy bins only)

    @property
    def stamps(self) -> list[int]:
        """Stamps of the frames held, oldest first."""
        return [f.stamp_ns for f in self.frames]

    @property
    def pending(self) -> FrameEntry | None:
        """The latest frame (its plan block waits for the next frame's ego_motion)."""
        return self.frames[-1] if self.frames else None

    def take_stash(self, stamp_ns: int) -> TailStash | None:
        """The stash if it holds frame `stamp_ns` for exactly the cache's tip (used up); else None (kept:
        another frame goes here first, the stashed one may come back after it)."""
        stash = self.stash
        tip = self.cache.position - len(self.plan_prefix)  # the stash starts with the whole plan block
        if stash is None or stash.entry.stamp_ns != stamp_ns or not self.frames \
                or stash.prev_stamp != self.pending.stamp_ns or stash.position != tip:
            return None
        self.stash = None
        return stash

    @property
    def image_end(self) -> int:
        """Cache length up to the end of the last image (before a held plan prefix)."""
        return self.cache.length - len(self.plan_prefix)

    def drop_plan_prefix(self) -> None:
        """Truncate the held plan prefix: the tip is right after the last image again."""
        self.cache.truncate(self.image_end)
        self.plan_prefix, self.prefix_logits = [], None


@dataclass
class CallStats:
    """What one call cost: tokens appended to the live context vs reused, task tokens, timings (ms)."""

    task: str = ""
    frames_encoded: int = 0
    frames_restored: int = 0  # frames put back from the tail stash (no VQ, no prefill)
    tokens_encoded: int = 0   # appended to the live context (images, plan blocks, BOS)
    tokens_reused: int = 0    # live-context tokens kept from earlier calls
    tokens_trimmed: int = 0   # dropped from the front (frames older than history_frames)
    tokens_prompt: int = 0    # task suffix fed after the tip (prompts, cached answers)
    tokens_generated: int = 0
    passes: int = 0           # forward passes of the call (with text drafting, fewer than tokens generated)
    description_cached: bool = False
    rebuilt: bool = False
    vq_ms: float = 0.0
    context_ms: float = 0.0
    task_ms: float = 0.0
    total_ms: float = 0.0
    # CPU time of the calling thread during the call: with one torch thread all of the model's compute, so
    # total_ms - caller_cpu_ms is time the call waited (for the GIL, or for a core); torch's extra intra-op
    # threads are not counted in it
    caller_cpu_ms: float = 0.0

    def to_dict(self) -> dict:
        """Plain dict (for /diagnostics and benchmarks)."""
        return dict(self.__dict__)


# ---------------------------------------------------------------------------------------------------
# A small built-in corpus for the random-init BPE (the trained model ships its own tokenizer)

_OBJECTS = ["car", "truck", "bus", "van", "motorcycle", "vehicle"]
_COLORS = ["white", "black", "red", "blue", "grey", "silver"]
_LANES = ["left", "right", "same", "adjacent", "middle"]
_ACTIONS = ["keep the lane", "slow down", "accelerate", "change to the left lane",
            "change to the right lane", "stop", "turn left", "turn right", "yield", "follow the lead vehicle"]


def builtin_corpus() -> list[str]:
    """Templated driving sentences (descriptions, QA, actions) with numbers, for training a small BPE."""
    rng = np.random.default_rng(0)
    out = []
    for i in range(400):
        o, c, lane = _OBJECTS[i % 6], _COLORS[(i // 6) % 6], _LANES[i % 5]
        d, v = round(float(rng.uniform(2, 80)), 2), round(float(rng.uniform(0, 35)), 1)
        a = _ACTIONS[i % len(_ACTIONS)]
        out += [
            f"The ego vehicle is driving on a highway with {1 + i % 4} lanes at {v} m/s.",
            f"A {c} {o} is in the {lane} lane, {d} m ahead, moving at {v} m/s.",
            f"There is a {o} at ({d}, {-d / 10:.2f}) that may affect the ego vehicle.",
            f"What should the ego vehicle do? It should {a}.",
            "If the ego vehicle follows the trajectory, it will be safe. The road ahead is clear.",
            f"Is there a collision risk with the {o} in front? No, the distance is {d} meters.",
            f"The ego car should {a} because the {o} ahead is slowing down.",
            "The traffic is light, the weather is clear and the lane markings are visible.",
        ]
    return out


# ---------------------------------------------------------------------------------------------------
# The model


def new_transformer(config: DoeConfig) -> DoeTransformer:
    """A freshly initialised decoder: frozen sinusoidal bin embeddings, bin output rows from the same table."""
    transformer = DoeTransformer(config.transformer)
    init_number_rows(transformer.model.embed_tokens, config.layout, config.action)
    init_bin_head(transformer.lm_head, config.layout, config.action)
    return transformer


class DoeWorldModel:
    """Doe-1 style world model over a camera stream (see DESIGN.md for the contract)."""

    def __init__(self, config: DoeConfig, transformer: DoeTransformer, vq: VQGAN, text: TextTokenizer):
        self.config = config
        self.transformer = transformer.eval()
        self.vq = vq.eval()
        self.text = text
        self.layout = config.layout
        self.action = ActionTokenizer(config.action, self.layout)
        self.builder = SequenceBuilder(config, self.layout, text, self.action)
        self.device = transformer.lm_head.weight.device
        self.masks = VocabMasks(self.layout, transformer.config.vocab_size, self.device)
        # A camera stream's positions climb to rebuild_position (then it re-encodes from BOS), plus one frame's
        # turns: its RoPE table, built now, keeps a long-running node's memory flat instead of doubling it
        # minutes into a drive (12.6 MB more at load for the built-in model, 14 MB in all).
        self.transformer.rotary.reserve(config.rebuild_position + transformer.config.max_position_embeddings,
                                        self.device)
        self.stream = ContextStream(self.transformer.new_cache())
        self.last_stats = CallStats()
        self.totals: dict[str, float] = {}
        self._lock = threading.RLock()  # one DriveSession may call from several callback groups
        # the last DRAFT_TEXTS texts (ids) of each turn ("describe", "action", "answer:" + question), oldest
        # first: where the next text of the turn looks up its drafts
        self._last_text: dict[str, list[list[int]]] = {}
        # waypoint 1's (y, yaw) ids of the last plan per mode (reasoned or not): the next plan's draft
        self._last_plan: dict[bool, tuple[int, int]] = {}

    # ------------------------------------------------------------------ construction and files
    @classmethod
    def random_init(cls, config: DoeConfig | None = None, seed: int = 0,
                    corpus: Sequence[str] | None = None) -> DoeWorldModel:
        """A real, untrained model; its BPE is trained on `corpus` (default `builtin_corpus()`); deterministic."""
        config = config or DoeConfig.builtin()
        if config.layout.name != "compact":
            raise UserError(f"random_init needs a compact-layout config, got {config.layout.name!r}")
        torch.manual_seed(seed)
        text = TextTokenizer.train(list(corpus) if corpus is not None else builtin_corpus(), min(config.text_vocab_size, config.layout.text_count),
                                   config.layout, config.action)
        return cls(config, new_transformer(config), VQGAN(config.vq), text)

    @classmethod
    def from_pretrained(cls, path: str | Path, device: str | torch.device = "cpu", dtype: torch.dtype | None = None,
                        prefill_dtype: torch.dtype | str | None = "auto",
                        decode_weights: str | None = "auto") -> DoeWorldModel:
        """Our folder (config.json `doe` section) or an HF Chameleon / Lumina-mGPT / Doe-1 folder.

        `prefill_dtype`: the dtype of the decoder's linear layers in multi-token passes (see
        DoeTransformer.set_prefill_dtype); "auto" = for fp32 weights on a CPU, bfloat16 where it is native, else
        "int8" on AVX2 (int8 weights times int8 activations), None elsewhere = the weights' dtype (exact). `decode_weights`:
        "int8" = int8 weight copies in the shorter passes (DoeTransformer.set_decode_weights); "auto" = int8
        where the prefills run in bfloat16, None = exact. Both None: the stored weights' numerics in every pass. Either also takes its parameter's names
        (PREFILL_DTYPE_NAMES, DECODE_WEIGHTS_NAMES: "weights" = None).
        """
        if isinstance(prefill_dtype, str):
            prefill_dtype = prefill_dtype_from_name(prefill_dtype)
        if decode_weights is not None:
            decode_weights = decode_weights_from_name(decode_weights)
        folder = Path(path)
        cfg = load_config(folder)
        transformer, tcfg = load_transformer(folder, device, dtype)
        if prefill_dtype == "auto":
            prefill_dtype = auto_prefill_dtype(device, transformer.lm_head.weight.dtype)
        transformer.set_prefill_dtype(prefill_dtype)
        if decode_weights == "auto":
            decode_weights = auto_decode_weights(device, transformer.lm_head.weight.dtype)
        transformer.set_decode_weights(decode_weights)
        if DOE_SECTION in cfg:
            config = DoeConfig.from_dict(cfg[DOE_SECTION]).with_changes(transformer=tcfg)
            # the bin rows are frozen, so re-writing them is exact for fp32 files and undoes fp16 storage
            init_number_rows(transformer.model.embed_tokens, config.layout, config.action)
            vq = VQGAN.from_pretrained(folder / VQ_DIR, device=device)
            text = TextTokenizer.load(folder / TEXT_DIR, config.layout)
        elif is_hf_chameleon(cfg):
            tok = folder / HF_TOKENIZER_DIR
            files = {n: tok / n for n in ("text_tokenizer.json", "vqgan.yaml", "vqgan.ckpt")}
            missing = [str(p) for p in files.values() if not p.is_file()]
            if missing:
                raise UserError(f"Chameleon checkpoint {folder}: missing {', '.join(missing)} "
                                f"(Meta's tokenizer files, expected in {tok})")
            layout = chameleon_layout(files["text_tokenizer.json"])
            vq = VQGAN.from_chameleon(files["vqgan.ckpt"], files["vqgan.yaml"]).to(device)
            config = DoeConfig.doe1(layout, tcfg, vq.cfg)
            text = TextTokenizer.from_chameleon(files["text_tokenizer.json"], layout, config.action)
        else:
            raise UserError(f"checkpoint {folder}: config.json has neither a '{DOE_SECTION}' section nor "
                            f"model_type 'chameleon'")
        return cls(config, transformer, vq, text)

    def save_pretrained(self, path: str | Path, dtype: torch.dtype | None = None) -> Path:
        """Write config.json (`doe` + `transformer` sections), model.safetensors, vq/ and text/.

        `dtype` (e.g. torch.float16) stores the transformer's float weights in that type (the shipped
        model: half the size); loading on the CPU casts them back to fp32.
        """
        folder = Path(path)
        save_transformer(folder, self.transformer, {DOE_SECTION: self.config.to_dict()}, dtype=dtype)
        self.vq.save_pretrained(folder / VQ_DIR)
        self.text.save(folder / TEXT_DIR)
        return folder

    # ------------------------------------------------------------------ public tasks
    def describe(self, frames: Sequence[Frame]) -> str:
        """Perception: a description of the latest frame (cached per frame)."""
        return self._text_task("describe", frames, self._description)

    def answer(self, frames: Sequence[Frame], question: str) -> str:
        """Visual QA about the latest frame (after its description, as in Doe-1's QA turns). With
        `sampling.answer_frames` the answer sees only the newest frames, encoded afresh (`_fresh_context`),
        then the description made in the live context."""
        if not isinstance(question, str) or not question.strip():
            raise ValueError(f"question: expected a non-empty str, got {question!r}")
        question = question.strip()

        def qa_turn(entry: FrameEntry, stats: CallStats) -> list[int]:
            s = self.config.sampling
            turn = self.builder.encode_text(question) + [self.layout.sep]
            cache = self.stream.cache
            # room after the window: the describe turn and the answer (each at most max_text_tokens, plus a
            # draft's look-ahead), and the question
            prompt = self.builder.prompt_ids(self.config.prompts.describe)
            fresh = self._fresh_context(s.answer_frames, len(prompt) + len(turn) + 2 * (s.max_text_tokens + TEXT_ROOM))
            if fresh is None or entry.description_ids is None:
                self._description(entry, stats)  # at the live tip, where the frame's description is made
            if fresh is not None:  # the newest frames afresh, the description, then the question
                cache, ids = fresh
                turn = ids + prompt + entry.description_ids + turn
            logits = self._feed_task(turn, stats, cache)
            return self._generate_text(logits, SampleSpec(s.answer_temperature, s.answer_top_k), entry,
                                       "answer:" + question, stats, cache)

        return self._text_task("answer", frames, qa_turn)

    def action_text(self, frames: Sequence[Frame]) -> str:
        """The action in words for the latest frame (after its description), exactly as a reasoned plan
        generates and then follows it (`sampling.action_*`, the same random stream); kept for that plan."""
        return self._text_task("action", frames, self._action)

    def plan(self, frames: Sequence[Frame], reason: bool = True) -> np.ndarray:
        """Planning: (p, 3) cumulative poses (x, y, yaw) at +0.5 s .. +p*0.5 s in the latest ego frame.

        `reason=True` is Doe-1's chain (observation -> description -> action in words -> plan);
        `reason=False` plans straight from the image, in the format of the context frames (image, plan
        prompt, plan block): no text is generated, so it answers several times faster.
        """
        with self._lock:
            stats = self._begin("plan")
            entry = self._sync(frames, stats)
            t0 = time.perf_counter()
            plan = self._plan_tip(entry, stats, reason)
            stats.task_ms = _ms(t0)
            self._end(stats)
            return plan.copy()

    def imagine(self, frames: Sequence[Frame], actions: np.ndarray,
                codes_out: list[torch.Tensor] | None = None) -> list[np.ndarray]:
        """Prediction: one imagined frame (config size, uint8 RGB) per waypoint of `actions` (k, 3) cumulative.
        With `codes_out`, each frame's generated (h, w) code grid is appended to it too (evaluation compares
        the codes themselves with the real frame's).

        The live context is locked only while it is brought to `frames` and forked (or its newest
        `sampling.imagine_frames` frames' tokens copied, to encode afresh): the frames are generated outside
        it, so other calls (a planner on the next camera frame) run meanwhile instead of waiting
        seconds. The transformer's forward may run in two threads at once: its state is per call, except the
        RoPE table (only ever grown, same values) and the bf16 weight copies (rebuilt whole, then swapped in).
        """
        actions = np.asarray(actions, dtype=np.float64)
        if actions.ndim != 2 or actions.shape[1] != 3 or len(actions) == 0 or not np.all(np.isfinite(actions)):
            raise ValueError(f"actions: expected a finite (k, 3) array of cumulative poses, got shape {actions.shape}")
        with self._lock:
            stats = self._begin("imagine")
            entry = self._sync(frames, stats)
            config, gen = self.config, self._generator(entry, "imagine")
            s = config.sampling
            n = s.imagine_frames
            # with imagine_sliding: the newest frames' (image ids, plan turn after it), real then imagined
            spans = self._frame_spans(n) if s.imagine_sliding and n else None
            frame_tokens = self._frame_tokens()
            # a fresh context holds one imagined frame when sliding (each next one gets its own), else all
            cache, fresh = self._imagine_context((1 if spans is not None else len(actions)) * frame_tokens)
            keep = entry.codes  # the persistence prior's codes: the newest frame, real, then each imagined one
        t0 = time.perf_counter()
        if fresh:
            feed(self.transformer, cache, fresh)
            stats.tokens_prompt += len(fresh)
        h_w = config.grid
        b = self.builder
        images = []
        for k, motion in enumerate(poses_to_steps(actions)):
            turn = b.plan_turn_ids(motion)
            ids = turn + b.prompt_ids(b.draw_prompt(False))
            if spans is not None:
                spans[-1] = (spans[-1][0], turn)
                if k > 0:  # the frame after an imagined one: the newest n frames afresh, as the task trains
                    ids = self._window_ids(spans[-n:]) + b.prompt_ids(b.draw_prompt(False))
                    cache = self._window_cache(len(ids) + frame_tokens, cache.dtype)
            stats.tokens_prompt += len(ids)
            spec, keep_ids = SampleSpec(s.image_temperature, s.image_top_k), self.layout.codes_to_ids(keep)
            if s.draft_image and s.cfg_scale == 1.0:
                block, _ = generate_image_drafted(self.transformer, cache, self.masks, h_w[0], h_w[1],
                                                  config.size_token_unit, spec, b.image_block_ids(keep), gen,
                                                  prefix=ids, keep=keep_ids, keep_bias=s.image_keep_bias)
            else:
                block, _ = generate_image(self.transformer, cache, None, self.masks, h_w[0], h_w[1],
                                          config.size_token_unit, spec, s.cfg_scale, gen, prefix=ids, keep=keep_ids,
                                          keep_bias=s.image_keep_bias)
            if spans is not None:
                spans.append((block, None))
            stats.tokens_generated += len(block)
            codes = keep = image_block_codes(block, self.layout, config.size_token_unit)
            images.append(self._decode_image(codes))
            if codes_out is not None:
                codes_out.append(codes)
        stats.task_ms = _ms(t0)
        with self._lock:
            self._end(stats)
        return images

    @torch.inference_mode()
    def next_frame_scores(self, frames: Sequence[Frame], motion: np.ndarray, codes: torch.Tensor) -> NextFrameScores:
        """Teacher-forced prediction of the frame after `frames` reached by `motion` ((3,) dx, dy, dyaw, the
        convention of `Frame.ego_motion`), whose true (h, w) VQ `codes` are given: every cell is predicted from
        the context and the true cells before it, in one pass, with no guidance and no sampling. Sets the
        model's one-step prediction apart from what free-running generation (`imagine`) adds to it: the
        errors of its own earlier cells, guidance, temperature."""
        codes = torch.as_tensor(codes).long().cpu()
        h, w = self.config.grid
        if tuple(codes.shape) != (h, w):
            raise ValueError(f"codes: expected the {h}x{w} grid of the config, got shape {tuple(codes.shape)}")
        motion = np.asarray(motion, dtype=np.float64)
        if motion.shape != (3,) or not np.all(np.isfinite(motion)):
            raise ValueError(f"motion: expected a finite (3,) array, got shape {motion.shape}")
        with self._lock:
            stats = self._begin("score_next_frame")
            self._sync(frames, stats)
            cache, fresh = self._imagine_context(self._frame_tokens())
        if fresh:
            feed(self.transformer, cache, fresh)
        b = self.builder
        prompt = b.plan_turn_ids(motion) + b.prompt_ids(b.draw_prompt(False))
        block = b.image_block_ids(codes)
        window = self.masks.window(self.masks.image_codes)
        x = torch.tensor([prompt + block], dtype=torch.long, device=self.device)
        logits = self.transformer(x, cache, vocab=window)[0].float()
        # the code of cell (r, c) is block[3 + r * (w + 1) + c]; the logits that predict it sit one before
        cells = torch.arange(h * w)
        at = len(prompt) + 3 + (cells // w) * (w + 1) + cells % w - 1
        allowed = self.masks.image_codes[window.start:window.stop]  # a window may hold other ids too
        logp = torch.log_softmax(logits[at.to(logits.device)].masked_fill(~allowed, float("-inf")), dim=-1).cpu()
        ids = torch.as_tensor(self.layout.codes_to_ids(codes.flatten())).long() - window.start
        with self._lock:
            self._end(stats)
        return NextFrameScores(
            predicted=self.layout.ids_to_codes(logp.argmax(-1) + window.start).reshape(h, w),
            logprob=logp.gather(1, ids[:, None]).reshape(h, w))

    def _imagine_context(self, room: int) -> tuple[KVCache, list[int]]:
        """(cache, ids still to feed into it) that imagination starts from, ending with the live context's last
        image (call under the lock; feed the ids outside it). A fork of the live context (the what-if leaves it
        untouched), or, when `sampling.imagine_frames` keeps fewer frames than it holds, `_fresh_context`."""
        fresh = self._fresh_context(self.config.sampling.imagine_frames, room)
        if fresh is not None:
            return fresh
        cache = self.stream.cache.fork()
        cache.truncate(self.stream.image_end)  # the fork's tip: the image
        return cache, []

    def _fresh_context(self, n: int, room: int) -> tuple[KVCache, list[int]] | None:
        """A new cache and the ids that encode the live context's newest `n` frames in it from BOS, up to the
        last image: the layout of a task's training example of n frames (the first kept frame under the
        first-image prompt, positions from 0; the live context's kept frames were encoded after older ones).
        None when n is 0 or keeps every frame held. The cache is sized for the ids and `room` more tokens (it
        grows if a turn needs more). Call under the lock."""
        st = self.stream
        if n <= 0 or n >= len(st.frames):
            return None
        ids = self._window_ids(self._frame_spans(n))
        return self._window_cache(len(ids) + room, st.cache.dtype), ids

    def _window_cache(self, tokens: int, dtype: torch.dtype) -> KVCache:
        """A cache for a window's `tokens` tokens, sized for them rather than for max_position_embeddings: a
        real checkpoint's full-length cache takes gigabytes (the built-in model's 24 MB), and imagination
        allocates one per imagined frame."""
        return self.transformer.new_cache(max_tokens=tokens, dtype=dtype)

    def _frame_tokens(self) -> int:
        """The most tokens one frame adds to a window: the plan turn that leads to it, its draw prompt, its
        image block and SEP."""
        b = self.builder
        prompt = max(len(b.prompt_ids(b.draw_prompt(first))) for first in (True, False))
        return len(b.plan_turn_ids(np.zeros(3))) + prompt + self.config.image_block_len() + 1

    def _frame_spans(self, n: int) -> list[tuple[list[int], list[int] | None]]:
        """(image ids, plan turn after it) of the live context's newest `n` frames; the tip frame's plan turn is
        None (it is written when the next frame brings its ego motion)."""
        return [(f.image_ids, f.plan_ids) for f in self.stream.frames[-n:]]

    def _window_ids(self, spans: Sequence[tuple[list[int], list[int] | None]]) -> list[int]:
        """BOS, then per frame (image ids, the plan turn after it or None) the draw prompt (the first-image one
        first), the image and the plan turn: frames encoded from BOS as a training example holds them."""
        b = self.builder
        ids = [self.layout.bos]
        for i, (image_ids, plan_ids) in enumerate(spans):
            ids += b.prompt_ids(b.draw_prompt(first=i == 0)) + image_ids + (plan_ids or [])
        return ids

    def numerics(self) -> dict[str, str]:
        """The weight forms in use as the values of the parameters that select them (what "auto" chose on this
        machine), e.g. {"prefill_dtype": "int8", "decode_weights": "weights"}."""
        return {"prefill_dtype": form_name(self.transformer.prefill_dtype),
                "decode_weights": form_name(self.transformer.decode_weights)}

    def reset(self) -> None:
        """Forget the live context (the next call encodes all its frames)."""
        with self._lock:
            self.stream = ContextStream(self.transformer.new_cache())

    def next_token_logits(self) -> torch.Tensor:
        """Logits after the live context's last token, computed in a fork (diagnostics and tests)."""
        with self._lock:
            cache = self.stream.cache.fork()
            cache.truncate(cache.length - 1)
            last = self._live_ids()[-1]
            return feed(self.transformer, cache, [last]).float().cpu()

    # ------------------------------------------------------------------ the stream
    def _begin(self, task: str) -> CallStats:
        stats = CallStats(task=task)
        stats._t0 = time.perf_counter()  # type: ignore[attr-defined]
        stats._cpu0 = time.thread_time()  # type: ignore[attr-defined]
        stats._passes0 = passes_in_this_thread()  # type: ignore[attr-defined]
        return stats

    def _end(self, stats: CallStats) -> None:
        stats.total_ms = _ms(stats._t0)  # type: ignore[attr-defined]
        stats.caller_cpu_ms = (time.thread_time() - stats._cpu0) * 1000.0  # type: ignore[attr-defined]
        stats.passes = passes_in_this_thread() - stats._passes0  # type: ignore[attr-defined]
        del stats._t0, stats._cpu0, stats._passes0  # type: ignore[attr-defined]
        self.last_stats = stats
        for k, v in stats.to_dict().items():
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                self.totals[k] = self.totals.get(k, 0) + v
        self.totals["calls"] = self.totals.get("calls", 0) + 1

    def _check_frames(self, frames: Sequence[Frame]) -> list[Frame]:
        """Validate frames (ValueError naming what is wrong) and keep the last history_frames."""
        if isinstance(frames, Frame):
            frames = [frames]
        frames = list(frames)
        if not frames:
            raise ValueError("frames: expected at least one Frame, got none")
        for i, f in enumerate(frames):
            if not isinstance(f, Frame):
                raise ValueError(f"frames[{i}]: expected doe_ros.model.Frame, got {type(f).__name__}")
            check_image(f.image, f"frames[{i}].image")
            if f.ego_motion is not None:
                m = np.asarray(f.ego_motion, dtype=np.float64)
                if m.shape != (3,) or not np.all(np.isfinite(m)):
                    raise ValueError(f"frames[{i}].ego_motion: expected a finite (3,) array or None, got {m}")
        stamps = [int(f.stamp_ns) for f in frames]
        if any(b <= a for a, b in zip(stamps, stamps[1:])):
            raise ValueError(f"frames: stamps must increase strictly (oldest first), got {stamps}")
        return frames[-self.config.history_frames:]

    def _sync(self, frames: Sequence[Frame], stats: CallStats) -> FrameEntry:
        """Bring the live context to exactly `frames` (last history_frames), reusing what it already holds."""
        frames = self._check_frames(frames)
        t0 = time.perf_counter()
        st = self.stream
        want = [int(f.stamp_ns) for f in frames]
        have = st.stamps
        keep_from, common = None, 0
        if have and want[0] in have:
            keep_from = have.index(want[0])
            tail = have[keep_from:]
            while common < min(len(tail), len(want)) and tail[common] == want[common]:
                common += 1
        if keep_from is None:
            self.stream = st = ContextStream(st.cache)
            st.cache.reset()
            keep_from = 0
        if keep_from + common < len(st.frames):
            # a newer frame than `want` holds (e.g. an in-between camera frame of another node): drop it
            self._drop_tail(keep_from + common)
        new = frames[common:]
        if keep_from:
            self._trim(keep_from, stats)
        stats.tokens_reused = st.cache.length
        # the absolute position must stay where the fp32 RoPE table is exact: re-encode from BOS
        need = len(new) * 2 * self.config.image_block_len() + 64  # upper bound of what `new` appends
        if st.frames and st.cache.position + need > self.config.rebuild_position:
            self._rebuild(stats)
        for f in new:
            self._append(f, stats)
        stats.context_ms = _ms(t0)
        return st.frames[-1]

    def _append(self, frame: Frame, stats: CallStats) -> None:
        """Encode one new frame: the previous frame's plan block, then this frame's draw prompt + image."""
        st = self.stream
        b = self.builder
        stash = st.take_stash(int(frame.stamp_ns))
        if stash is not None:  # the same frame at the same place: its codes are known
            entry = FrameEntry(stash.entry.stamp_ns, stash.entry.codes, stash.entry.prompt_ids, stash.entry.image_ids)
        else:
            t0 = time.perf_counter()
            codes = self._encode_image(frame.image)  # first: a failure here leaves the stream as it was
            stats.vq_ms += _ms(t0)
            entry = FrameEntry(int(frame.stamp_ns), codes, b.prompt_ids(b.draw_prompt(first=not st.frames)),
                               b.image_block_ids(codes) + [self.layout.sep])
        ids = entry.prompt_ids + entry.image_ids
        if not st.frames:
            st.drop_plan_prefix()
            st.cache.reset()
            feed(self.transformer, st.cache, [self.layout.bos])
            # BOS sits at position 0, so its cached keys are un-rotated: keep them to re-place BOS on trims
            st.bos_kv = [(k[:, :, :1].clone(), v[:, :, :1].clone())
                         for k, v in zip(st.cache.keys, st.cache.values)]
            stats.tokens_encoded += 1
        else:
            prev = st.pending
            if frame.ego_motion is not None:
                first = np.asarray(frame.ego_motion, dtype=np.float64)
            else:  # unknown motion: assume the model executed its own first waypoint
                if prev.first_wp is None:  # planned in the context frames' own format: no text turns
                    self._plan_tip(prev, stats, reason=False)
                first = prev.first_wp
            prev.plan_ids = b.plan_turn_ids(first)
            ids = prev.plan_ids + ids  # one prefill for the previous plan block and this image
        if stash is not None and stash.plan_ids == prev.plan_ids:  # ... after the same ego motion
            stats.tokens_reused += len(ids) - len(st.plan_prefix)  # the held prefix counted as reused already
            st.drop_plan_prefix()  # the stashed span holds the whole plan block
            st.cache.append_span(stash.kv)
            stats.frames_restored += 1
        else:
            prefix = b.plan_turn_prefix()
            held = len(st.plan_prefix)  # the start of the previous frame's plan turn, already in the cache
            # ... and this frame's plan prefix, in the same pass: its logits are waypoint 1's x
            st.prefix_logits = feed(self.transformer, st.cache, ids[held:] + prefix, self.layout.number_ids())
            st.plan_prefix = prefix
            stats.frames_encoded += 1
            stats.tokens_encoded += len(ids) - held + len(prefix)
        st.frames.append(entry)

    def _drop_tail(self, n_frames: int) -> None:
        """Keep only the first `n_frames` frames: truncate the cache back to the end of the last kept image
        (its plan block goes too: it was written with the dropped frame's ego motion)."""
        st = self.stream
        kept = st.frames[:n_frames]
        last, first_dropped = kept[-1], st.frames[n_frames]
        cache = st.cache
        end = 1 + sum(f.length for f in kept) - len(last.plan_ids or [])  # 1: BOS
        position = cache.position - cache.length + end
        old = st.stash
        # One slot. A stashed frame stays while frames after the same predecessor replace each other at
        # its place (in-between frames); it is the one that comes back. Else the dropped frame takes it.
        if last.plan_ids is not None and not (old is not None and old.position == position
                                              and old.prev_stamp == last.stamp_ns
                                              and old.entry.stamp_ns != first_dropped.stamp_ns):
            n = len(last.plan_ids) + len(first_dropped.prompt_ids) + len(first_dropped.image_ids)
            st.stash = TailStash(last.stamp_ns, position, list(last.plan_ids), first_dropped,
                                 cache.copy_span(end, end + n))
        st.drop_plan_prefix()  # at the tip: it goes with the tail
        cache.truncate(end)
        last.plan_ids = None
        st.frames = kept

    def _trim(self, n_frames: int, stats: CallStats) -> None:
        """Drop the oldest frames from the front of the cache, keeping BOS just before the new first frame."""
        st = self.stream
        dropped = st.frames[:n_frames]
        n = sum(f.length for f in dropped)
        cache = st.cache
        # the kept tokens start at this absolute position; BOS goes into the slot just before them
        first_kept = cache.position - (cache.length - 1 - n)
        cache.trim_front(n)
        cos, sin = self.transformer.rotary.table(first_kept, cache.device)
        c, s = cos[first_kept - 1], sin[first_kept - 1]
        for layer, (k, v) in enumerate(st.bos_kv):
            cache.write(layer, 0, apply_rope(k.float(), c, s).to(cache.dtype), v)
        st.frames = st.frames[n_frames:]
        stats.tokens_trimmed += n

    def _rebuild(self, stats: CallStats) -> None:
        """Re-encode the kept frames from a fresh BOS (positions restart at 0)."""
        st = self.stream
        b = self.builder
        st.drop_plan_prefix()
        st.cache.reset()
        ids = [self.layout.bos]
        for i, f in enumerate(st.frames):
            f.prompt_ids = b.prompt_ids(b.draw_prompt(first=i == 0))
            ids += f.ids
        feed(self.transformer, st.cache, ids)
        st.bos_kv = [(k[:, :, :1].clone(), v[:, :, :1].clone()) for k, v in zip(st.cache.keys, st.cache.values)]
        stats.tokens_encoded += len(ids)
        stats.tokens_reused = 0
        stats.rebuilt = True

    def _live_ids(self) -> list[int]:
        """The live context's token ids as held in the cache (BOS + frames)."""
        ids = [self.layout.bos]
        for f in self.stream.frames:
            ids += f.ids
        return ids + self.stream.plan_prefix

    # ------------------------------------------------------------------ task pieces (run at the tip)
    def _feed_task(self, ids: list[int], stats: CallStats, cache: KVCache | None = None) -> torch.Tensor:
        """Feed `ids` at the tip of `cache` (default: the live context's); the logits after the last."""
        stats.tokens_prompt += len(ids)
        return feed(self.transformer, self.stream.cache if cache is None else cache, ids)

    def _description(self, entry: FrameEntry, stats: CallStats) -> list[int]:
        """Feed the describe turn at the tip: the cached description, or a newly generated one."""
        prompt = self.builder.prompt_ids(self.config.prompts.describe)
        if entry.description_ids is not None:
            stats.description_cached = True
            self._feed_task(prompt + entry.description_ids, stats)
            return entry.description_ids
        logits = self._feed_task(prompt, stats)
        s = self.config.sampling
        ids = self._generate_text(logits, SampleSpec(s.describe_temperature, s.describe_top_k), entry, "describe",
                                  stats)
        entry.description_ids = ids
        return ids

    def _text_task(self, task: str, frames: Sequence[Frame],
                   turn: Callable[[FrameEntry, CallStats], list[int]]) -> str:
        """A text task at the tip of the live context brought to `frames`: `turn(entry, stats)` feeds and
        generates after the image (truncated after); returns the text it generated."""
        with self._lock:
            stats = self._begin(task)
            entry = self._sync(frames, stats)
            t0 = time.perf_counter()
            with self._scratch(after_image=True):
                ids = turn(entry, stats)
            stats.task_ms = _ms(t0)
            self._end(stats)
            return self._text(ids)

    def _action(self, entry: FrameEntry, stats: CallStats) -> list[int]:
        """Feed the description and the action turn at the tip: the cached action in words, or a newly generated one."""
        self._description(entry, stats)
        prompt = self.builder.prompt_ids(self.config.prompts.action)
        if entry.action_ids is not None:
            self._feed_task(prompt + entry.action_ids, stats)
            return entry.action_ids
        logits = self._feed_task(prompt, stats)
        s = self.config.sampling
        entry.action_ids = self._generate_text(logits, SampleSpec(s.action_temperature, s.action_top_k), entry,
                                               "action", stats)
        return entry.action_ids

    def _generate_text(self, logits: torch.Tensor, spec: SampleSpec, entry: FrameEntry, turn: str,
                       stats: CallStats, cache: KVCache | None = None) -> list[int]:
        """One text turn at the tip of `cache` (default: the live context's; its SEP fed), drafted from the
        turn's last DRAFT_TEXTS texts when `sampling.draft_text` (the same text either way); `turn` also seeds
        the generator."""
        s = self.config.sampling
        recent = self._last_text.pop(turn, [])
        self._last_text[turn] = recent  # the newest turn last: the oldest goes first
        while len(self._last_text) > DRAFT_TURNS:
            del self._last_text[next(iter(self._last_text))]
        ids, _ = generate_text(self.transformer, self.stream.cache if cache is None else cache, logits, self.masks,
                               spec, s.max_text_tokens,
                               self._generator(entry, turn), drafts=recent if s.draft_text else ())
        stats.tokens_generated += len(ids)
        recent.append(ids)
        del recent[:-DRAFT_TEXTS]
        return ids

    def _plan_tip(self, entry: FrameEntry, stats: CallStats, reason: bool = True) -> np.ndarray:
        """Plan for the frame at the tip; cached per mode. `reason`: after the description and the action in
        words (Doe-1), else straight after the image (the context frames' format)."""
        cached = entry.plan if reason else entry.direct_plan
        if cached is not None:
            return cached
        with self._scratch(after_image=reason):  # the description follows the image
            if reason:
                self._action(entry, stats)
            values = self._plan_block(stats, reason)
        if reason or entry.first_wp is None:  # a reasoned plan, when there is one, is the executed motion
            entry.first_wp = values[0].copy()
        plan = self.builder.decode_blocks(values)
        if reason:
            entry.plan = plan
        else:
            entry.direct_plan = plan
        return plan

    def _plan_block(self, stats: CallStats, reason: bool) -> np.ndarray:
        """Decode one plan block at the cache tip -> (p, 3) encoded waypoints: after the held plan prefix
        (its logits are known), else after feeding the plan prompt. With `sampling.draft_plan`, waypoint 1's
        y and yaw are drafted from the last plan of the same mode (`decode_plan(draft=...)`)."""
        st = self.stream
        held = bool(st.plan_prefix)  # at the tip (a task that feeds after the image drops it first)
        prompt = [] if held else self.builder.prompt_ids(self.config.prompts.plan)
        stats.tokens_prompt += len(prompt)
        s = self.config.sampling
        draft = self._last_plan.get(reason, ()) if s.draft_plan else ()
        ids = decode_plan(self.transformer, st.cache, st.prefix_logits, self.masks, self.builder.mask_ids(),
                          value_mean=s.plan_value_mean, top_p=s.plan_top_p, prefix=prompt, boa_fed=held, draft=draft)
        self._last_plan[reason] = (ids[2], ids[3])
        stats.tokens_generated += len(ids)
        return self.action.decode_plan(ids)

    @contextmanager
    def _scratch(self, after_image: bool) -> Iterator[None]:
        """Task tokens fed inside are truncated after; `after_image`: the task's turns follow the image, so
        the held plan prefix goes first."""
        if after_image:
            self.stream.drop_plan_prefix()
        cache = self.stream.cache
        tip = cache.length
        try:
            yield
        finally:
            cache.truncate(tip)

    # ------------------------------------------------------------------ helpers
    def _generator(self, entry: FrameEntry, task: str) -> torch.Generator:
        """A fresh CPU generator per call, seeded from the sampling seed, the frame's stamp and the task: the
        same inputs give the same samples, and different frames get independent draws (one seed for every
        call made all answers share their random numbers: an eval's sampled outputs moved together)."""
        key = f"{int(self.config.sampling.seed)}|{entry.stamp_ns}|{task}".encode()
        seed = int.from_bytes(hashlib.blake2b(key, digest_size=8).digest(), "little") >> 1
        return torch.Generator().manual_seed(seed)

    def _text(self, ids: list[int]) -> str:
        body = [i for i in ids if i != self.layout.sep]
        return self.text.decode(body).strip()

    @torch.inference_mode()
    def _encode_image(self, image: np.ndarray) -> torch.Tensor:
        """Any camera frame -> (h, w) VQ codes of the config-size fitted image."""
        fitted = fit_image(image, self.config.image_width, self.config.image_height)
        codes = torch.as_tensor(self.vq.encode(fitted)).long().cpu()
        if codes.shape != self.config.grid:
            raise ValueError(f"VQ grid {tuple(codes.shape)} does not match the config grid {self.config.grid}")
        return codes

    @torch.inference_mode()
    def _decode_image(self, codes: torch.Tensor) -> np.ndarray:
        img = self.vq.decode(codes)
        img = img.cpu().numpy() if isinstance(img, torch.Tensor) else np.asarray(img)
        return np.ascontiguousarray(img.astype(np.uint8, copy=False))


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000.0
