"""Constrained decoding over DoeTransformer + KVCache: grammars per modality, CFG inside images, plans.

A grammar says which ids may come next given what it has emitted: an int when the next token is forced
(no logits needed), else a boolean mask over the vocabulary. `generate` samples under a grammar, feeding
every emitted token into the cache, so the cache always holds the whole generated block.

- text: BPE/number ids until SEP (forced after `max_tokens`); image codes and action ids are never allowed.
  With earlier texts of the same turn as drafts (`generate_text_drafted`), several ids are checked per pass
  and the text stays exactly plain decoding's.
- image: `BOI, size(h), size(w), (w codes + NEWLINE) x h, EOI, SEP`; newline and EOI are forced by counting.
  Classifier-free guidance (Lumina-mGPT, reference/doe1_lumina.md 2) runs only on image-code steps: the
  unconditional branch is the tokens from the last BOI onward in a cache of its own, and
  `scores = g * (cond - uncond) + uncond`; skipped when g == 1.
- plan: `[BOA, x, y, yaw, EOA]` greedy (`decode_plan`), then mask ids + SEP in ONE forward pass whose
  logits give waypoints 2..p (see sequence.py for the alignment); with a draft of y and yaw, those go
  into that pass too and are checked there.

Unlike Doe-1's released eval loop (reference/doe1_lumina.md 1.6), the configured per-modality top-k and the
CFG scale are really applied, and BOS is written once, at the start of a stream, never per call.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import torch

from doe_ros.model.action import TOKENS_PER_WAYPOINT

if TYPE_CHECKING:
    from doe_ros.model.kv_cache import KVCache
    from doe_ros.model.transformer import DoeTransformer
    from doe_ros.model.vocab import VocabLayout


VALUE_TOP_P = 0.9  # default probability mass of the bins averaged by `value_mean`


@dataclass(frozen=True)
class SampleSpec:
    """How one modality is sampled: temperature 0 = greedy argmax; top_k 0 = no truncation.

    `value_mean` (number and action bins only): instead of the most likely bin, the bin nearest the
    probability-weighted mean of the likeliest bins holding `top_p` of the mass (the nucleus; top_p 0: the
    most likely bin alone); deterministic.
    """

    temperature: float = 0.0
    top_k: int = 0
    value_mean: bool = False
    top_p: float = VALUE_TOP_P


GREEDY = SampleSpec()


# ---------------------------------------------------------------------------------------------------
# Vocabulary masks


class VocabMasks:
    """Boolean masks over the vocabulary, built once per layout and device."""

    def __init__(self, layout: "VocabLayout", vocab_size: int, device: torch.device | str = "cpu"):
        lay = layout
        self.layout = lay
        self.size = vocab_size
        dev = torch.device(device)
        if vocab_size < lay.size:
            raise ValueError(f"model vocab {vocab_size} is smaller than the layout's {lay.size} ids")

        def mask(ranges) -> torch.Tensor:
            m = torch.zeros(vocab_size, dtype=torch.bool)
            for r in ranges:
                m[r.start:r.stop] = True
            return m

        codes = torch.zeros(vocab_size, dtype=torch.bool)
        codes[torch.as_tensor(lay.image_code_ids, dtype=torch.long)] = True
        self.image_codes = codes.to(dev)
        self.xy = mask([lay.number_ids()]).to(dev)
        self.yaw = mask([lay.yaw_ids()]).to(dev)
        # size 0 would be an empty image: never sampled
        self.size_tokens = mask([range(lay.size_token_base + 1, lay.size_token_base + lay.size_token_count)]).to(dev)
        # Chameleon's text span encloses reserved ids: clear every non-text block explicitly.
        text = mask([lay.text_ids(), lay.number_ids()])
        text &= ~codes
        text &= ~mask([lay.yaw_ids(), lay.mask_ids(),
                       range(lay.size_token_base, lay.size_token_base + lay.size_token_count)])
        for sid in lay.specials().values():
            text[sid] = False
        text[lay.sep] = True
        self.text = text.to(dev)
        action = mask([lay.yaw_ids(), lay.mask_ids()])
        action[lay.boa] = action[lay.eoa] = True
        self.action_only = action.to(dev)  # ids that never occur in text (x/y bins double as numbers)
        self._windows: dict[int, tuple[torch.Tensor, range]] = {}

    def window(self, allowed: torch.Tensor) -> range:
        """The smallest id range holding every id of the mask `allowed` (cached per mask): the logits a
        sampling step needs (image codes: 1024 of the built-in model's 7552 ids)."""
        hit = self._windows.get(id(allowed))
        if hit is None or hit[0] is not allowed:
            ids = allowed.nonzero().flatten()
            window = range(int(ids[0]), int(ids[-1]) + 1) if ids.numel() else range(self.size)
            hit = self._windows[id(allowed)] = (allowed, window)
        return hit[1]


# ---------------------------------------------------------------------------------------------------
# Grammars


class Grammar(ABC):
    """Base: `allowed()` -> forced id or bool mask; `advance(tok)`; `done`; `guided` (CFG applies)."""

    done: bool = False
    guided: bool = False

    @abstractmethod
    def allowed(self) -> int | torch.Tensor:
        """The forced next id, or a (V,) bool mask of the ids allowed next."""

    @abstractmethod
    def advance(self, token: int) -> None:
        """Record the emitted token."""

    def prior_scores(self, scores: torch.Tensor, window: range) -> torch.Tensor:
        """The next token's `scores` (of the ids in `window`, after guidance) with this grammar's prior on them;
        the base has none and returns them as they are."""
        return scores


class TextGrammar(Grammar):
    """Text turn: text/number ids until SEP; SEP forced after `max_tokens` content tokens."""

    def __init__(self, masks: VocabMasks, max_tokens: int):
        self.masks = masks
        self.max_tokens = max_tokens
        self.count = 0
        self.done = False

    def allowed(self) -> int | torch.Tensor:
        if self.count >= self.max_tokens:
            return self.masks.layout.sep
        return self.masks.text

    def advance(self, token: int) -> None:
        self.count += 1
        if token == self.masks.layout.sep:
            self.done = True


class ImageGrammar(Grammar):
    """`BOI, size(h), size(w), rows, EOI, SEP`; size tokens are forced when h/w are given, else sampled.

    `unit` is latent rows/columns per size-token step (Lumina's size tokens count 2x2-latent grids).
    `keep` ((h, w) image code ids, e.g. the previous frame's) with `keep_bias` > 0 is a persistence prior:
    the score of the id `keep` holds at the cell being drawn is raised by `keep_bias` (`prior_scores`).
    """

    def __init__(self, masks: VocabMasks, h: int | None = None, w: int | None = None, unit: int = 1,
                 end_turn: bool = True, keep: torch.Tensor | None = None, keep_bias: float = 0.0):
        self.masks = masks
        self.lay = masks.layout
        self.h, self.w, self.unit = h, w, unit
        self.end_turn = end_turn
        if keep is not None and keep_bias and (h, w) != tuple(keep.shape):
            raise ValueError(f"keep: expected the {h}x{w} grid of the image, got shape {tuple(keep.shape)}")
        self.keep = keep.tolist() if keep is not None and keep_bias else None
        self.keep_bias = float(keep_bias)
        self.stage = 0  # 0 BOI, 1 size h, 2 size w, 3 body, 4 SEP, 5 done
        self.row = self.col = 0
        self.emitted: list[int] = []
        self.done = False

    @property
    def guided(self) -> bool:
        """True while the next token is an image code (not a forced newline/EOI)."""
        return self.stage == 3 and self.col < self.w

    def _size_id(self, n: int | None) -> int | torch.Tensor:
        if n is None:
            return self.masks.size_tokens
        if n % self.unit:
            raise ValueError(f"image side {n} is not a multiple of the size-token unit {self.unit}")
        return self.lay.size_token(n // self.unit)

    def allowed(self) -> int | torch.Tensor:
        if self.stage == 0:
            return self.lay.boi
        if self.stage == 1:
            return self._size_id(self.h)
        if self.stage == 2:
            return self._size_id(self.w)
        if self.stage == 3:
            if self.col == self.w:
                return self.lay.img_newline
            if self.row == self.h:
                return self.lay.eoi
            return self.masks.image_codes
        return self.lay.sep

    def advance(self, token: int) -> None:
        self.emitted.append(token)
        if self.stage in (1, 2):
            n = (token - self.lay.size_token_base) * self.unit
            if self.stage == 1:
                self.h = n
            else:
                self.w = n
            if n <= 0:
                raise ValueError(f"image size token {token} gives an empty side")
            self.stage += 1
        elif self.stage == 0:
            self.stage = 1
        elif self.stage == 3:
            if token == self.lay.eoi:
                self.stage = 4 if self.end_turn else 5
            elif token == self.lay.img_newline:
                self.row += 1
                self.col = 0
            else:
                self.col += 1
        else:
            self.stage = 5
        self.done = self.stage == 5

    def prior_scores(self, scores: torch.Tensor, window: range) -> torch.Tensor:
        """`scores` (of the ids in `window`) with the persistence prior added at the current cell (a copy; the
        scores themselves when there is no prior or the next token is not an image code)."""
        if self.keep is None or not self.guided:
            return scores
        scores = scores.float().clone()
        scores[self.keep[self.row][self.col] - window.start] += self.keep_bias
        return scores

    @property
    def since_boi(self) -> list[int]:
        """Tokens emitted from BOI onward (the unconditional branch's prompt)."""
        return list(self.emitted)


class PlanGrammar(Grammar):
    """One waypoint block `[BOA, x, y, yaw, EOA]`."""

    def __init__(self, masks: VocabMasks):
        self.masks = masks
        self.pos = 0
        self.done = False

    def allowed(self) -> int | torch.Tensor:
        lay, m = self.masks.layout, self.masks
        return (lay.boa, m.xy, m.xy, m.yaw, lay.eoa)[self.pos]

    def advance(self, token: int) -> None:
        self.pos += 1
        self.done = self.pos == TOKENS_PER_WAYPOINT


# ---------------------------------------------------------------------------------------------------
# Sampling and the generation loop


def guided_scores(cond: torch.Tensor, uncond: torch.Tensor, scale: float) -> torch.Tensor:
    """Classifier-free guidance: `scale * (cond - uncond) + uncond` (scale 1 returns cond)."""
    if scale == 1.0:
        return cond
    return scale * (cond - uncond) + uncond


NUCLEUS_TOPK = 256  # nucleus_mean_id looks at this many top ids first (sorting all 7552 ids: 380 us, top 256: 25 us)


def nucleus_mean_id(scores: torch.Tensor, top_p: float = VALUE_TOP_P) -> int:
    """The id nearest the probability-weighted mean id of the top-p nucleus of masked (V,) scores (the
    likeliest ids whose mass first reaches `top_p`; at least the likeliest one).

    For ordered bins (a contiguous id range standing for evenly spaced values) the mean id is the mean
    value: the L2-optimal point estimate of the value under the model, where the argmax of a broad
    distribution jumps between neighbouring modes. The mean is rounded to the nearest allowed id.
    """
    return nucleus_mean_ids(scores[None], top_p)[0]


def nucleus_mean_ids(scores: torch.Tensor, top_p: float = VALUE_TOP_P) -> list[int]:
    """`nucleus_mean_id` of each row of masked (R, V) scores, in one pass of batched ops (a plan's 15 values
    at once)."""
    probs = torch.softmax(scores.float(), dim=-1)
    # a trained model's nucleus is a few dozen bins: the top NUCLEUS_TOPK ids, sorted, unless they hold
    # less than the nucleus mass (then every id)
    p, ids = torch.topk(probs, min(NUCLEUS_TOPK, probs.shape[-1]))
    if bool((p.sum(-1) < top_p).any()):
        p, ids = torch.sort(probs, dim=-1, descending=True)
    cum = torch.cumsum(p, -1)
    keep = torch.searchsorted(cum, torch.full((len(p), 1), top_p)).clamp(max=p.shape[-1] - 1) + 1
    p = p * (torch.arange(p.shape[-1]) < keep)  # the nucleus of each row; the ids after it weigh 0
    mean = (p * ids.to(p.dtype)).sum(-1) / p.sum(-1)
    nearest = mean.round().long()
    inside = torch.isfinite(scores.gather(-1, nearest[:, None]))[:, 0]  # bins are contiguous id ranges
    # outside the allowed range: the nucleus id nearest the mean
    off = torch.where(p > 0, (ids.to(p.dtype) - mean[:, None]).abs(), torch.inf).argmin(-1)
    return torch.where(inside, nearest, ids.gather(-1, off[:, None])[:, 0]).tolist()


def sample(scores: torch.Tensor, allowed: torch.Tensor, spec: SampleSpec,
           generator: torch.Generator | None) -> int:
    """Pick one id among `allowed` from (V,) scores: greedy, value mean, or temperature + top-k sampling.

    A sampled pick consumes the same amount of the generator's stream for every call on scores of one size,
    so the n-th pick of a generation is the same draw however the logits were computed
    (`generate_text_drafted` relies on it)."""
    scores = scores.float().masked_fill(~allowed, float("-inf"))
    if spec.value_mean:
        return nucleus_mean_id(scores, spec.top_p)
    if spec.temperature <= 0:
        return int(scores.argmax())
    scores = scores / spec.temperature
    k = spec.top_k
    # k beyond the allowed ids keeps them all (the k-th score is -inf): no per-token count of `allowed`
    if 0 < k < scores.numel():
        kth = torch.topk(scores, k).values[-1]
        scores = scores.masked_fill(scores < kth, float("-inf"))
    # sample on the CPU so a CPU torch.Generator gives the same draw whatever device the model uses
    probs = torch.softmax(scores, dim=-1).cpu()
    return int(torch.multinomial(probs, 1, generator=generator))


@torch.inference_mode()
def feed(model: "DoeTransformer", cache: "KVCache", ids: list[int], vocab: range | None = None) -> torch.Tensor:
    """Append `ids` to the cache in one forward pass; returns the last position's logits (V,), or only
    those of the ids in `vocab`."""
    if not ids:
        raise ValueError("feed: no ids")
    x = torch.tensor([ids], dtype=torch.long, device=model.lm_head.weight.device)
    return model(x, cache, last_only=True, vocab=vocab)[0, -1]


@torch.inference_mode()
def feed_rows(model: "DoeTransformer", caches: Sequence["KVCache"], ids: list[int],
              vocab: range | None = None) -> torch.Tensor:
    """`feed` of the same `ids` into each cache in one pass (DoeTransformer.forward_rows); returns the last
    position's logits per cache (len(caches), V or len(vocab))."""
    if not ids:
        raise ValueError("feed_rows: no ids")
    x = torch.tensor([ids] * len(caches), dtype=torch.long, device=model.lm_head.weight.device)
    return model.forward_rows(x, caches, last_only=True, vocab=vocab)[:, -1]


@dataclass
class Trace:
    """Per sampled step: the grammar kind, the id window scored and the final scores of its ids (after
    CFG, before masking): scores[i][j] is the score of id windows[i][j]."""

    kinds: list[str]
    scores: list[torch.Tensor]
    windows: list[range]

    @classmethod
    def empty(cls) -> "Trace":
        """A trace with no steps yet."""
        return cls([], [], [])


@torch.inference_mode()
def generate(model: "DoeTransformer", cache: "KVCache", logits: torch.Tensor | None, grammar: Grammar,
             spec: SampleSpec = GREEDY, generator: torch.Generator | None = None, cfg_scale: float = 1.0,
             feed_last: bool = True, trace: Trace | None = None,
             prefix: Sequence[int] = (), pair_cfg: bool = True) -> tuple[list[int], torch.Tensor | None]:
    """Sample tokens under `grammar` from `logits` (the next-token logits of the cache's last position).

    With a `prefix` (a prompt not yet in the cache) `logits` is unused and may be None: the prefix is fed
    first. Every emitted token is fed into `cache`, except with `feed_last=False` the last sampled token
    and the forced ones after it (the caller feeds them with what comes next). Forced tokens
    (BOI and sizes, newlines, EOI, SEP, BOA) need no logits of their own, so they go in one forward pass
    with whatever precedes them and the next sampled token's logits come from that pass. Returns (tokens,
    the next-token logits after the last fed token, or None when it was not fed). `cfg_scale != 1` runs
    the unconditional image branch for the image codes (from the last BOI, in its own cache); with `pair_cfg`
    both branches take each new token in one pass (`feed_rows`), else one pass each (the same scores up to
    float rounding).
    """
    out: list[int] = []
    pending = list(prefix)  # emitted (or prompt) tokens not yet in the cache
    ucache = None
    ulogits = None
    use_cfg = cfg_scale != 1.0 and isinstance(grammar, ImageGrammar)
    masks: VocabMasks | None = getattr(grammar, "masks", None)
    while not grammar.done:
        allowed = grammar.allowed()
        if isinstance(allowed, int):
            tok = allowed
        else:
            # only the logits of the allowed ids' window are computed (the caller's come whole: cut)
            window = masks.window(allowed) if masks is not None else range(allowed.numel())
            guided = use_cfg and grammar.guided
            if pending and guided and ucache is not None and pair_cfg:
                # both branches take the same new ids: one pass with a row per branch
                logits, ulogits = feed_rows(model, (cache, ucache), pending, window)
            elif pending:
                logits = feed(model, cache, pending, window)
                if guided and ucache is not None:
                    ulogits = feed(model, ucache, pending, window)
            elif logits.shape[-1] != len(window):
                logits = logits[window.start : window.stop]
            if guided and ucache is None:
                # BOI + size tokens are in: start the unconditional branch from them, in its own cache sized
                # for the whole block (rows of w codes + newline, EOI), so it never grows mid-image
                body = grammar.h * (grammar.w + 1) + 1
                ucache = model.new_cache(max_tokens=len(grammar.since_boi) + body, dtype=cache.dtype)
                ulogits = feed(model, ucache, grammar.since_boi, window)
            pending = []
            scores = logits
            if ulogits is not None and grammar.guided:
                scores = guided_scores(logits.float(), ulogits.float(), cfg_scale)
            scores = grammar.prior_scores(scores, window)
            if trace is not None:
                trace.kinds.append(type(grammar).__name__)
                trace.scores.append(scores.detach().float().cpu().clone())
                trace.windows.append(window)
            tok = window.start + sample(scores, allowed[window.start : window.stop], spec, generator)
        grammar.advance(tok)
        out.append(tok)
        if grammar.done and not feed_last:
            return out, None  # `pending` (from the last sampled token on) is left to the caller
        pending.append(tok)
    return out, feed(model, cache, pending)


def generate_text(model, cache, logits, masks: VocabMasks, spec: SampleSpec, max_tokens: int,
                  generator: torch.Generator | None = None, trace: Trace | None = None,
                  drafts: Sequence[Sequence[int]] = ()) -> tuple[list[int], torch.Tensor]:
    """A text answer up to and including SEP (fed into the cache); returns (ids, next logits).

    With `drafts` (earlier texts' ids, e.g. the last frames' descriptions) the tokens are proposed from them
    and checked several per forward pass (`generate_text_drafted`): the same text, fewer passes.
    """
    if drafts:
        if trace is not None:
            raise ValueError("generate_text: a trace records one sampled step per pass; pass no drafts")
        return generate_text_drafted(model, cache, logits, masks, spec, max_tokens, drafts, generator)
    ids, logits = generate(model, cache, logits, TextGrammar(masks, max_tokens), spec, generator, trace=trace)
    return ids, logits


DRAFT_TOKENS = 6  # draft ids verified per pass: with the sampled id a 7-token pass, under PREFILL_MIN_TOKENS
DRAFT_NGRAM = 3   # longest suffix of the output looked up in the references


def lookup_draft(out: Sequence[int], references: Sequence[Sequence[int]], n: int,
                 ngram: int = DRAFT_NGRAM) -> list[int]:
    """Prompt-lookup drafting: up to `n` ids that follow, in one of the `references` (texts, newest last),
    an occurrence of the longest suffix (at most `ngram` ids) of `out`; among several, the one nearest
    `out`'s own length (texts of one template line up), then the newest text. While `out` is empty: the
    start of the newest reference. [] when no suffix occurs."""
    if n <= 0 or not references:
        return []
    if not out:
        return list(references[-1][:n])
    refs = [list(ref) for ref in references]  # list slices compare with the list `tail`
    for g in range(min(ngram, len(out)), 0, -1):
        tail = list(out[-g:])
        best: tuple[int, int] | None = None  # (distance from len(out), -reference index) -> smaller wins
        hit: list[int] = []
        for r, ref in enumerate(refs):
            for i in range(len(ref) - g):  # an occurrence with ids after it
                if ref[i:i + g] == tail:
                    key = (abs(i + g - len(out)), -r)
                    if best is None or key < best:
                        best, hit = key, ref[i + g:i + g + n]
        if hit:
            return hit
    return []


@torch.inference_mode()
def generate_text_drafted(model, cache, logits, masks: VocabMasks, spec: SampleSpec, max_tokens: int,
                          references: Sequence[Sequence[int]], generator: torch.Generator | None = None,
                          draft_tokens: int = DRAFT_TOKENS) -> tuple[list[int], torch.Tensor]:
    """`generate_text` with drafts looked up in `references` (speculative decoding, a lookup draft).

    Each pass feeds the last picked id and up to `draft_tokens` ids proposed by `lookup_draft`. Its logits
    give the pick at every position in turn, made exactly as plain decoding makes it (the same `sample`
    call, the same generator, in position order); a draft id is kept while it equals the pick, and the
    first pick that differs is the next id. So the text is the one plain decoding gives, token for token,
    greedy or sampled, whatever the references hold (up to the float rounding of a longer pass); only the
    number of passes changes. The rejected drafts are truncated from the cache. A pass of 7 ids costs 1.7-2x
    a single-id pass on a 2-core CPU (streaming the weights dominates both). Returns (ids up to and including
    SEP, the next-token logits after SEP).
    """
    grammar = TextGrammar(masks, max_tokens)
    window = masks.window(masks.text)
    allowed = masks.text[window.start:window.stop]

    def pick(row: torch.Tensor) -> int:
        forced = grammar.allowed()
        if isinstance(forced, int):  # max_tokens reached: SEP
            return forced
        scores = row if row.shape[-1] == len(window) else row[window.start:window.stop]
        return window.start + sample(scores, allowed, spec, generator)

    out: list[int] = []
    tok = pick(logits)
    while True:
        grammar.advance(tok)
        out.append(tok)
        if grammar.done:
            return out, feed(model, cache, [tok])
        drafts = lookup_draft(out, references, min(draft_tokens, grammar.max_tokens - grammar.count))
        tok, row = _verify_drafts(model, cache, tok, drafts, pick, grammar, out)
        if tok is None:  # SEP came as a kept draft: it is in the cache, `row` follows it
            return out, row


def _verify_drafts(model, cache, tok: int, drafts: list[int], pick, grammar: Grammar, out: list[int],
                   vocab: range | None = None) -> tuple[int | None, torch.Tensor]:
    """One drafted pass: feed the last pick `tok` and `drafts`; keep each draft while it equals the pick made
    from the pass's logits (advancing `grammar`, appending to `out`), and truncate the rest from the cache.
    Returns (the next pick, not in the cache yet, or None when the grammar ended on a kept draft; the logits
    row after the last kept id, of the ids in `vocab` only when given)."""
    x = torch.tensor([[tok, *drafts]], dtype=torch.long, device=model.lm_head.weight.device)
    rows = model(x, cache, vocab=vocab)[0]  # rows[j]: logits of the id after chunk token j
    kept = 0
    for j in range(len(drafts) + 1):
        tok = pick(rows[j])
        if j == len(drafts) or tok != drafts[j]:
            break
        grammar.advance(tok)
        out.append(tok)
        kept += 1
        if grammar.done:
            break
    cache.truncate(cache.length - (len(drafts) - kept))
    return (None if grammar.done else tok), rows[kept]


@torch.inference_mode()
def generate_image_drafted(model, cache, masks: VocabMasks, h: int, w: int, unit: int, spec: SampleSpec,
                           draft: Sequence[int], generator: torch.Generator | None = None, prefix: Sequence[int] = (),
                           keep: torch.Tensor | None = None, keep_bias: float = 0.0,
                           draft_tokens: int = DRAFT_TOKENS) -> tuple[list[int], torch.Tensor]:
    """`generate_image` without guidance (and with its persistence prior `keep` / `keep_bias`), each id drafted
    from `draft`, an h x w image block `BOI .. EOI` (the newest frame's, `SequenceBuilder.image_block_ids`).

    As `generate_text_drafted`: each pass feeds the last pick and up to `draft_tokens` ids of `draft` that
    follow it (its codes, newlines and EOI), and every code is picked from the pass's logits exactly as
    `generate` picks it (the same scores, prior and `sample` call, in cell order), so the block is the one
    plain decoding draws, up to the float rounding of a longer pass. SEP, the block's last id, is never
    drafted: it is fed after the drafted passes, in one that returns the next-token logits over the whole
    vocabulary."""
    grammar = ImageGrammar(masks, h, w, unit, keep=keep, keep_bias=keep_bias)
    window = masks.window(masks.image_codes)
    allowed = masks.image_codes[window.start:window.stop]
    head = []  # BOI and the size tokens: forced
    while isinstance(grammar.allowed(), int):
        head.append(grammar.allowed())
        grammar.advance(head[-1])
    draft = list(draft)
    if draft[:len(head)] != head or len(draft) != len(head) + h * (w + 1) + 1:
        raise ValueError(f"draft: expected an image block BOI .. EOI of {h}x{w} codes")

    def pick(row: torch.Tensor) -> int:
        forced = grammar.allowed()
        if isinstance(forced, int):  # a newline, EOI or SEP
            return forced
        return window.start + sample(grammar.prior_scores(row, window), allowed, spec, generator)

    out = list(head)
    tok = pick(feed(model, cache, list(prefix) + head, window))
    while True:
        grammar.advance(tok)
        out.append(tok)
        if grammar.done:
            return out, feed(model, cache, [tok])
        drafts = draft[len(out):len(out) + draft_tokens]
        if not drafts:  # EOI was the pick: SEP is forced, fed with it
            sep = grammar.allowed()
            grammar.advance(sep)
            out.append(sep)
            return out, feed(model, cache, [tok, sep])
        tok, _ = _verify_drafts(model, cache, tok, drafts, pick, grammar, out, window)  # SEP is never a draft


def generate_image(model, cache, logits, masks: VocabMasks, h: int, w: int, unit: int, spec: SampleSpec,
                   cfg_scale: float = 1.0, generator: torch.Generator | None = None,
                   trace: Trace | None = None, prefix: Sequence[int] = (), keep: torch.Tensor | None = None,
                   keep_bias: float = 0.0) -> tuple[list[int], torch.Tensor]:
    """An image block `BOI .. EOI SEP` of h x w latent codes (fed into the cache, after `prefix` if given),
    with the persistence prior `keep` / `keep_bias` of `ImageGrammar`; returns (ids, next logits)."""
    grammar = ImageGrammar(masks, h, w, unit, keep=keep, keep_bias=keep_bias)
    return generate(model, cache, logits, grammar, spec, generator, cfg_scale, trace=trace, prefix=prefix)


def image_block_codes(ids: list[int], layout: "VocabLayout", unit: int = 1) -> torch.Tensor:
    """Parse `BOI, size(h), size(w), rows, EOI[, SEP]` into an (h, w) tensor of codebook indices."""
    if len(ids) < 4 or ids[0] != layout.boi:
        raise ValueError("image block: expected ids starting with BOI, size(h), size(w)")
    h = (ids[1] - layout.size_token_base) * unit
    w = (ids[2] - layout.size_token_base) * unit
    body = ids[3:3 + h * (w + 1)]
    if len(body) != h * (w + 1) or ids[3 + h * (w + 1)] != layout.eoi:
        raise ValueError(f"image block: expected {h} rows of {w} codes + newline, then EOI")
    grid = torch.tensor(body, dtype=torch.long).view(h, w + 1)
    if not bool((grid[:, -1] == layout.img_newline).all()):
        raise ValueError("image block: a row does not end with the newline token")
    return layout.ids_to_codes(grid[:, :-1])


class _UpToX(PlanGrammar):
    """`PlanGrammar` that stops after waypoint 1's x (a drafted plan feeds the rest itself)."""

    def advance(self, token: int) -> None:
        super().advance(token)
        self.done = self.pos == 2


@torch.inference_mode()
def decode_plan(model: "DoeTransformer", cache: "KVCache", logits: torch.Tensor, masks: VocabMasks,
                mask_ids: list[int], value_mean: bool = False, top_p: float = VALUE_TOP_P, prefix: Sequence[int] = (),
                boa_fed: bool = False, draft: Sequence[int] = ()) -> list[int]:
    """Waypoint 1 under `PlanGrammar` (after `prefix`, a plan prompt not yet fed, if given; with `boa_fed`
    the cache ends with BOA already and `logits` are the next token's, at least over the xy bins), then
    `[yaw, EOA] + mask_ids + [SEP]` in one forward pass (yaw is the last sampled token of waypoint 1).

    The logits at EOA and all masks but the last (the reference's
    `logits[-27:-2]`) predict the real tokens the masks stand for; each slot is restricted to its bin
    range (BOA/EOA slots are written as anchors). Every bin is the argmax, or with `value_mean` the bin
    nearest the mean of its `top_p` nucleus (`nucleus_mean_id`). Returns 5 * p ids `[BOA x y yaw EOA] x p`;
    the cache ends up holding the whole plan block including SEP.

    `draft`: guessed ids of waypoint 1's y and yaw (e.g. the last plan's): fed right after x, with the masks,
    in the same pass, and kept when they equal the picks the model makes there; then the plan takes one pass
    after x instead of three. A guess that misses is replaced by the pick and the rest fed again. The plan
    is the undrafted one up to the float rounding of a longer pass.
    """
    lay = masks.layout
    spec = SampleSpec(value_mean=value_mean, top_p=top_p)
    grammar = _UpToX(masks) if draft else PlanGrammar(masks)
    if boa_fed:
        grammar.advance(lay.boa)
    wp1, _ = generate(model, cache, logits, grammar, spec, feed_last=False, prefix=prefix)
    if boa_fed:
        wp1 = [lay.boa, *wp1]
    # only the bin ids are ever picked here: logits of the id range spanning both bin blocks
    xy, yaw = lay.number_ids(), lay.yaw_ids()
    bins = range(min(xy.start, yaw.start), max(xy.stop, yaw.stop))
    window = slice(bins.start, bins.stop)
    slot_masks = (None, masks.xy[window], masks.xy[window], masks.yaw[window], None)

    def pick_all(rows: torch.Tensor, slots: list[int]) -> list[int]:
        """The bin id of each (window) row of scores in its slot's range, in one batched call: the argmax, or
        the nucleus mean with `value_mean` (what `sample` picks with this spec, for all 15 values at once)."""
        allowed = torch.stack([slot_masks[slot] for slot in slots])
        scores = rows.float().masked_fill(~allowed, float("-inf"))
        picks = nucleus_mean_ids(scores, top_p) if value_mean else scores.argmax(-1).tolist()
        return [bins.start + i for i in picks]

    def pick(scores: torch.Tensor, slot: int) -> int:
        return pick_all(scores[None], [slot])[0]

    # the masks whose logits are read: the value slots (x, y, yaw); BOA/EOA slots are written as anchors
    value_masks = [j for j in range(len(mask_ids)) if slot_masks[j % TOKENS_PER_WAYPOINT] is not None]

    def rest_pass(head: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
        """Feed `head + [EOA] + mask_ids + [SEP]`; the logits after each head token (row i follows head[i])
        and those predicting the value slots of the masks (row i: `value_masks[i]`, which follows the fed
        token just before that mask)."""
        x = torch.tensor([[*head, lay.eoa, *mask_ids, lay.sep]], dtype=torch.long, device=model.lm_head.weight.device)
        n = len(head)
        out = model(x, cache, vocab=bins, read=[*range(n), *(n + j for j in value_masks)])[0].float()
        return out[:n], out[n:]

    if draft:
        x_id, (y_draft, yaw_draft) = wp1[-1], draft
        start = cache.length
        head, values = rest_pass([x_id, y_draft, yaw_draft])
        y_id = pick(head[0], 2)
        yaw_id = pick(head[1], 3) if y_id == y_draft else None
        if yaw_id is not None and yaw_id != yaw_draft:  # y right, yaw missed: keep x and y, feed the rest
            cache.truncate(start + 2)
            _, values = rest_pass([yaw_id])
        elif yaw_id is None:  # y missed: keep x, feed the picked y, then the rest after the yaw it leads to
            cache.truncate(start + 1)
            yaw_id = pick(feed(model, cache, [y_id], bins).float(), 3)
            _, values = rest_pass([yaw_id])
        wp1 = [*wp1, y_id, yaw_id, lay.eoa]
    else:
        # yaw and EOA of waypoint 1 are not in the cache yet: they go in the same pass as the masks
        _, values = rest_pass([wp1[-2]])
    picked = dict(zip(value_masks, pick_all(values, [j % TOKENS_PER_WAYPOINT for j in value_masks])))
    ids = list(wp1)
    for j in range(len(mask_ids)):
        slot = j % TOKENS_PER_WAYPOINT
        ids.append(lay.boa if slot == 0 else lay.eoa if slot == TOKENS_PER_WAYPOINT - 1 else picked[j])
    return ids
