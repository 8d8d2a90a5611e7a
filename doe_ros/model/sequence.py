"""Frames -> token ids + labels + loss weights in the Doe-1 conversation format, and the Doe-1 loss.

One sequence (reference/doe1_lumina.md 1.4) is `BOS` once, then per frame a list of turns, every turn
being `tokens + SEP` with no role strings:

    draw prompt SEP | BOI size(h) size(w) (w codes + NEWLINE) x h EOI SEP      (observation o_t)
    "Summarize what the image shows." SEP | description SEP                  (d_t)
    question SEP | answer SEP  (x n)                                          (QA / counterfactual QA)
    "What should be the next move?" SEP | action in words SEP
    "Give the next 6 plans." SEP | BOA x y yaw EOA  M x 5(p-1)  SEP          (a_t, paper eq. 6)

`|` separates the prompt (label -100) from the assistant answer (labelled). The first frame of a
sequence uses the "first frame" draw prompt, later frames the "next frame" one. Context (history)
frames carry only the image and the plan block, whose waypoint is the motion that was actually
executed (= the next frame's ego_motion).

Label alignment (the usual causal-LM convention, shift done in `doe_loss`): `labels[t]` is the target
of `logits[t - 1]`. For the future-motion mask (reference 1.5) the *input* at mask position t is a
mask id while `labels[t]` is the real token of waypoints 2..p that the mask stands for. So the logits
at the position *preceding* each mask token (the EOA of waypoint 1 and the first 5(p-1)-1 masks;
`logits[-5p-2:-2]` when the sequence ends `EOA, masks, SEP`) predict waypoints 2..p in one forward
pass, exactly what `decode.decode_plan` reads at inference.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from doe_ros.model.action import TOKENS_PER_WAYPOINT
from doe_ros.model.pose import poses_to_steps, steps_to_poses

if TYPE_CHECKING:  # only for hints
    from doe_ros.model.action import ActionTokenizer
    from doe_ros.model.config import DoeConfig
    from doe_ros.model.text import TextTokenizer
    from doe_ros.model.vocab import VocabLayout

IGNORE = -100  # label of positions the loss skips (PyTorch's cross_entropy default ignore_index)


# ---------------------------------------------------------------------------------------------------
# Inputs and outputs


@dataclass
class SeqFrame:
    """One frame as the sequence builder sees it (independent of the data layer).

    `plan` is (p, 3) cumulative poses (x, y, yaw) at +0.5 s ... in this frame's ego frame (rows with
    NaN are unknown and get no label); `ego_motion` is (dx, dy, dyaw) since the previous frame.
    """

    image_codes: torch.Tensor | None = None  # (h, w) VQ codebook indices
    description: str | None = None
    qa: list[tuple[str, str]] = field(default_factory=list)
    action_text: str | None = None
    plan: np.ndarray | None = None
    ego_motion: np.ndarray | None = None


@dataclass(frozen=True)
class Span:
    """A named half-open range [start, end) of a token sequence (one turn or block)."""

    kind: str  # "bos" | "prompt" | "image" | "description" | "qa" | "action" | "plan"
    start: int
    end: int
    frame: int = -1  # index of the frame it belongs to, -1 for BOS


@dataclass
class TokenSequence:
    """Token ids with per-position labels (target of the previous position's logits) and loss weights."""

    ids: list[int] = field(default_factory=list)
    labels: list[int] = field(default_factory=list)
    weights: list[float] = field(default_factory=list)
    spans: list[Span] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.ids)

    def add(self, kind: str, ids: Sequence[int], labels: Sequence[int] | None = None,
            weights: Sequence[float] | None = None, frame: int = -1) -> Span:
        """Append one block; `labels=None` means unlabelled (prompt or context)."""
        ids = [int(i) for i in ids]
        labels = [IGNORE] * len(ids) if labels is None else [int(v) for v in labels]
        if weights is None:
            weights = [0.0 if v == IGNORE else 1.0 for v in labels]
        if not len(ids) == len(labels) == len(weights):
            raise ValueError(f"block {kind!r}: {len(ids)} ids, {len(labels)} labels, {len(weights)} weights")
        span = Span(kind, len(self.ids), len(self.ids) + len(ids), frame)
        self.ids += ids
        self.labels += labels
        self.weights += [float(w) for w in weights]
        self.spans.append(span)
        return span

    def extend(self, other: "TokenSequence") -> None:
        """Append another sequence (its spans shifted)."""
        off = len(self.ids)
        self.ids += other.ids
        self.labels += other.labels
        self.weights += other.weights
        self.spans += [Span(s.kind, s.start + off, s.end + off, s.frame) for s in other.spans]

    def tensors(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(ids, labels, weights) as 1-D tensors (long, long, float32)."""
        return (torch.tensor(self.ids, dtype=torch.long), torch.tensor(self.labels, dtype=torch.long),
                torch.tensor(self.weights, dtype=torch.float32))


def collate(seqs: Sequence[TokenSequence], pad_id: int, max_len: int | None = None
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Right-pad sequences into (B, T) ids/labels/weights; `max_len` truncates from the right."""
    lengths = [len(s) if max_len is None else min(len(s), max_len) for s in seqs]
    t = max(lengths)
    ids = torch.full((len(seqs), t), pad_id, dtype=torch.long)
    labels = torch.full((len(seqs), t), IGNORE, dtype=torch.long)
    weights = torch.zeros((len(seqs), t), dtype=torch.float32)
    for b, (s, n) in enumerate(zip(seqs, lengths)):
        i, l, w = s.tensors()
        ids[b, :n], labels[b, :n], weights[b, :n] = i[:n], l[:n], w[:n]
    return ids, labels, weights


# ---------------------------------------------------------------------------------------------------
# The builder


@dataclass(frozen=True)
class Turns:
    """Which turns a frame contributes and whether each is labelled."""

    image: bool = True
    label_image: bool = False
    description: bool = False
    qa: bool = False
    action: bool = False
    plan: bool = False
    label_text: bool = True
    label_plan: bool = True
    draw_prompt: bool = True  # False when the image was already drawn by the caller (streams)


class SequenceBuilder:
    """Builds training sequences and inference prompts in the Doe-1 format for one model config."""

    def __init__(self, config: "DoeConfig", layout: "VocabLayout", text: "TextTokenizer",
                 action: "ActionTokenizer"):
        self.config = config
        self.layout = layout
        self.text = text
        self.action = action
        self.horizon = config.horizon
        self._prompt_cache: dict[str, list[int]] = {}

    # -- token helpers --------------------------------------------------------------------------------

    def encode_text(self, s: str) -> list[int]:
        """Text -> ids (no BOS/SEP); prompts are cached since they repeat every frame."""
        return [int(i) for i in self.text.encode(s)]

    def prompt_ids(self, s: str) -> list[int]:
        """A user turn `prompt SEP` as ids (cached: prompts repeat every frame)."""
        if s not in self._prompt_cache:
            self._prompt_cache[s] = self.encode_text(s) + [self.layout.sep]
        return self._prompt_cache[s]

    def image_block_ids(self, codes: torch.Tensor) -> list[int]:
        """`BOI, size(h/u), size(w/u), (w code ids + NEWLINE) x h, EOI` (without the turn's SEP; u = size unit)."""
        codes = torch.as_tensor(codes)
        if codes.dim() != 2:
            raise ValueError(f"image codes: expected a (h, w) tensor, got shape {tuple(codes.shape)}")
        h, w = codes.shape
        lay = self.layout
        unit = self.config.size_token_unit  # Lumina's size tokens count 2x2-latent grids
        if h % unit or w % unit:
            raise ValueError(f"image codes: expected h and w divisible by the size-token unit {unit}, got {h}x{w}")
        grid = torch.as_tensor(lay.codes_to_ids(codes.long())).reshape(h, w)
        rows = torch.cat([grid, torch.full((h, 1), lay.img_newline, dtype=grid.dtype)], dim=1)
        return [lay.boi, lay.size_token(h // unit), lay.size_token(w // unit), *rows.flatten().tolist(), lay.eoi]

    def waypoint_ids(self, motion: np.ndarray) -> list[int]:
        """One waypoint block `[BOA, x, y, yaw, EOA]`."""
        return [int(i) for i in self.action.encode_waypoint(np.asarray(motion, dtype=np.float64))]

    def mask_ids(self) -> list[int]:
        """The 5(p-1) future-motion mask tokens that replace waypoints 2..p (eq. 6)."""
        return [int(i) for i in self.action.mask_ids(self.horizon - 1)]

    def plan_block_ids(self, first: np.ndarray) -> list[int]:
        """The plan answer `[BOA x y yaw EOA] + masks + SEP` for waypoint 1 = `first`."""
        return self.waypoint_ids(first) + self.mask_ids() + [self.layout.sep]

    def plan_turn_ids(self, first: np.ndarray) -> list[int]:
        """A context frame's plan turn: the plan prompt, then `plan_block_ids(first)`."""
        return self.prompt_ids(self.config.prompts.plan) + self.plan_block_ids(first)

    def plan_turn_prefix(self) -> list[int]:
        """What every plan turn starts with, whatever its waypoint: the plan prompt and BOA."""
        return self.prompt_ids(self.config.prompts.plan) + [self.layout.boa]

    def encode_blocks(self, plan: np.ndarray) -> np.ndarray:
        """(p, 3) cumulative poses -> (p, 3) values in the model's plan encoding."""
        plan = np.asarray(plan, dtype=np.float64).reshape(-1, 3)
        if self.config.plan_encoding == "per_step":
            return poses_to_steps(plan)
        return plan

    def decode_blocks(self, values: np.ndarray) -> np.ndarray:
        """(p, 3) values in the model's plan encoding -> (p, 3) cumulative poses."""
        values = np.asarray(values, dtype=np.float64).reshape(-1, 3)
        if self.config.plan_encoding == "per_step":
            return steps_to_poses(values)
        return values

    # -- blocks -----------------------------------------------------------------------------------------

    def add_bos(self, seq: TokenSequence) -> None:
        """BOS, once, at the very start."""
        seq.add("bos", [self.layout.bos])

    def add_prompt(self, seq: TokenSequence, prompt: str, frame: int) -> None:
        """A user turn: `prompt SEP`, unlabelled."""
        seq.add("prompt", self.prompt_ids(prompt), frame=frame)

    def add_answer(self, seq: TokenSequence, kind: str, text: str, label: bool, frame: int) -> None:
        """An assistant text turn `text SEP`; the SEP is labelled too so the model learns to stop."""
        ids = self.encode_text(text) + [self.layout.sep]
        seq.add(kind, ids, ids if label else None, frame=frame)

    def draw_prompt(self, first: bool) -> str:
        """The prompt that asks for a frame's image (Doe-1 uses a different one for the first frame)."""
        p = self.config.prompts
        return p.first_image if first else p.next_image

    def add_image(self, seq: TokenSequence, codes: torch.Tensor, label: bool, frame: int,
                  first: bool, prompt: bool = True) -> None:
        """Draw prompt, then the image block + SEP as the assistant answer."""
        if prompt:
            self.add_prompt(seq, self.draw_prompt(first), frame)
        ids = self.image_block_ids(codes) + [self.layout.sep]
        seq.add("image", ids, ids if label else None, frame=frame)

    def add_plan(self, seq: TokenSequence, first: np.ndarray, future: np.ndarray | None, label: bool,
                 frame: int) -> None:
        """Plan prompt, then `[BOA x y yaw EOA] + masks + SEP`.

        `first` is waypoint 1 in the model's encoding (its motion from now, the same in both encodings);
        `future` is (p-1, 3) encoded waypoints 2..p, the targets of the mask positions (NaN rows and
        None: unlabelled). Action-token labels weigh `config.action_loss_weight`.
        """
        self.add_prompt(seq, self.config.prompts.plan, frame)
        ids = self.plan_block_ids(first)
        wp1, masks = ids[:TOKENS_PER_WAYPOINT], ids[TOKENS_PER_WAYPOINT:-1]
        if not label:
            seq.add("plan", ids, frame=frame)
            return
        aw = self.config.action_loss_weight
        labels = list(wp1)
        weights = [aw] * len(wp1)
        per = TOKENS_PER_WAYPOINT
        n_future = len(masks) // per
        fut = None if future is None else np.asarray(future, dtype=np.float64).reshape(-1, 3)
        for k in range(n_future):
            if fut is not None and k < len(fut) and np.all(np.isfinite(fut[k])):
                labels += self.waypoint_ids(fut[k])
                weights += [aw] * per
            else:
                labels += [IGNORE] * per
                weights += [0.0] * per
        labels.append(self.layout.sep)
        weights.append(1.0)
        seq.add("plan", ids, labels, weights, frame=frame)

    # -- frames -------------------------------------------------------------------------------------------

    def executed_first(self, frames: Sequence[SeqFrame], i: int) -> np.ndarray | None:
        """Waypoint 1 of frame i as executed: the next frame's ego_motion, else the frame's own plan[0]."""
        if i + 1 < len(frames) and frames[i + 1].ego_motion is not None:
            return np.asarray(frames[i + 1].ego_motion, dtype=np.float64)
        plan = frames[i].plan
        if plan is not None and np.all(np.isfinite(np.asarray(plan)[0])):
            return np.asarray(plan, dtype=np.float64)[0]
        return None

    def add_frame(self, seq: TokenSequence, frame: SeqFrame, i: int, turns: Turns,
                  first_wp: np.ndarray | None = None) -> None:
        """Append frame i's turns (in Doe-1 order: image, description, QA, action, plan)."""
        if turns.image:
            if frame.image_codes is None:
                raise ValueError(f"frame {i}: image turn requested but image_codes is None")
            self.add_image(seq, frame.image_codes, turns.label_image, i, first=(i == 0),
                           prompt=turns.draw_prompt)
        p = self.config.prompts
        if turns.description and frame.description is not None:
            self.add_prompt(seq, p.describe, i)
            self.add_answer(seq, "description", frame.description, turns.label_text, i)
        if turns.qa:
            for q, a in frame.qa:
                self.add_prompt(seq, q, i)
                self.add_answer(seq, "qa", a, turns.label_text, i)
        if turns.action and frame.action_text is not None:
            self.add_prompt(seq, p.action, i)
            self.add_answer(seq, "action", frame.action_text, turns.label_text, i)
        if turns.plan:
            future = None
            if frame.plan is not None:
                enc = self.encode_blocks(np.asarray(frame.plan, dtype=np.float64))
                future = enc[1:]
                if first_wp is None and np.all(np.isfinite(enc[0])):
                    first_wp = enc[0]
            if first_wp is None:
                raise ValueError(f"frame {i}: plan turn needs a plan or the next frame's ego_motion")
            self.add_plan(seq, first_wp, future, turns.label_plan, i)

    def _history(self, frames: Sequence[SeqFrame], label: bool, lateral: bool = True,
                 actions: bool = False) -> TokenSequence:
        """BOS + frames[:-1] as context: image + plan block with the executed first waypoint.

        `lateral=False` is past-motion dropout (ChauffeurNet, Bansal et al. 2018): every context waypoint
        keeps its forward motion but loses its sideways motion and yaw, and gets no label (it is not what
        the car did), so the example's plan must be read from the frames rather than copied from the past.
        `actions=True` puts each context frame's action in words (given, unlabelled) before its labelled
        plan block, so that every plan the example teaches follows its action in words, as a reasoned plan
        (o -> d -> a) does at inference.
        """
        seq = TokenSequence()
        self.add_bos(seq)
        for i in range(len(frames) - 1):
            wp = self.executed_first(frames, i)
            if wp is not None and not lateral:
                wp = np.array([wp[0], 0.0, 0.0])
            labelled = label and lateral
            turns = Turns(action=actions and labelled and wp is not None, plan=wp is not None,
                          label_text=False, label_plan=labelled)
            self.add_frame(seq, frames[i], i, turns, wp)
        return seq

    @staticmethod
    def _check(frames: Sequence[SeqFrame]) -> None:
        if len(frames) == 0:
            raise ValueError("a sequence needs at least one frame")

    # -- training sequences ---------------------------------------------------------------------------

    def describe(self, frames: Sequence[SeqFrame], label_history: bool = False,
                 context_actions: bool = False) -> TokenSequence:
        """Perception (o -> d): history context, last frame's image, description labelled.

        `context_actions`, in every task's builder: the context frames' actions in words (`_history`)."""
        self._check(frames)
        seq = self._history(frames, label_history, actions=context_actions)
        self.add_frame(seq, frames[-1], len(frames) - 1, Turns(description=True))
        return seq

    def qa(self, frames: Sequence[SeqFrame], label_history: bool = False,
           context_actions: bool = False) -> TokenSequence:
        """Visual QA: like `describe`, then the last frame's QA turns, all answers labelled."""
        self._check(frames)
        seq = self._history(frames, label_history, actions=context_actions)
        self.add_frame(seq, frames[-1], len(frames) - 1, Turns(description=True, qa=True))
        return seq

    counterfactual_qa = qa  # same format: the trajectory is written into the question text

    def plan(self, frames: Sequence[SeqFrame], label_history: bool = False,
             lateral_history: bool = True, context_actions: bool = False) -> TokenSequence:
        """Planning (d -> a): history, last frame's description and action in words, then the plan.

        `lateral_history=False`: the context's past motions lose their lateral part (see `_history`).
        """
        self._check(frames)
        last = frames[-1]
        if last.plan is None:
            raise ValueError("plan task: the last frame needs a (p, 3) plan")
        seq = self._history(frames, label_history, lateral_history, context_actions)
        self.add_frame(seq, last, len(frames) - 1, Turns(description=True, action=True, plan=True))
        return seq

    def imagine(self, frames: Sequence[SeqFrame], label_history: bool = False,
                context_actions: bool = False) -> TokenSequence:
        """Prediction (a -> o): frames[:-1] with their executed waypoints, then frames[-1]'s image labelled."""
        if len(frames) < 2:
            raise ValueError("imagine task: needs at least two frames (context + the frame to draw)")
        if frames[-1].ego_motion is None:
            raise ValueError("imagine task: the last frame needs the ego_motion that led to it")
        seq = self._history(frames, label_history, actions=context_actions)
        n = len(frames) - 1
        self.add_frame(seq, frames[-1], n, Turns(label_image=True))
        return seq

    # -- inference prompts (ids up to where generation starts) ----------------------------------------

    def describe_prompt(self, frames: Sequence[SeqFrame]) -> list[int]:
        """Context + last image + the describe prompt; generation writes the description."""
        self._check(frames)
        seq = self._history(frames, False)
        self.add_frame(seq, frames[-1], len(frames) - 1, Turns())
        self.add_prompt(seq, self.config.prompts.describe, len(frames) - 1)
        return seq.ids

    def answer_prompt(self, frames: Sequence[SeqFrame], question: str) -> list[int]:
        """Context + last image (+ its description, when known) + question; generation writes the answer."""
        self._check(frames)
        seq = self._history(frames, False)
        self.add_frame(seq, frames[-1], len(frames) - 1, Turns(description=True, qa=True))
        self.add_prompt(seq, question, len(frames) - 1)
        return seq.ids

    def plan_prompt(self, frames: Sequence[SeqFrame]) -> list[int]:
        """Context + last image + description + action text (when known) + the plan prompt."""
        self._check(frames)
        seq = self._history(frames, False)
        self.add_frame(seq, frames[-1], len(frames) - 1, Turns(description=True, action=True))
        self.add_prompt(seq, self.config.prompts.plan, len(frames) - 1)
        return seq.ids

    def imagine_prompt(self, frames: Sequence[SeqFrame], motion: np.ndarray) -> list[int]:
        """Context + last image + plan block with waypoint 1 = `motion` + the next-frame draw prompt."""
        self._check(frames)
        seq = self._history(frames, False)
        n = len(frames) - 1
        self.add_frame(seq, frames[-1], n, Turns())
        self.add_plan(seq, np.asarray(motion, dtype=np.float64), None, False, n)
        self.add_prompt(seq, self.draw_prompt(False), n + 1)
        return seq.ids


# ---------------------------------------------------------------------------------------------------
# Loss


def loss_targets(labels: torch.Tensor, weights: torch.Tensor | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(B, T) labels (and weights) -> (rows, targets, w): `rows` (B, T) bool marks the positions whose
    logits the loss reads (the next position has a label: `labels[t]` is the target of `logits[t - 1]`),
    `targets` (N,) and `w` (N,) are their targets and weights in row-major order (w = 1 without weights).

    A training pass computes the output layer at `rows` alone (`DoeTransformer.forward(read=rows)`): about
    a quarter of the positions of a task-mix batch, where the output layer is the widest matrix."""
    rows = torch.zeros_like(labels, dtype=torch.bool)
    rows[:, :-1] = labels[:, 1:] != IGNORE
    targets = labels[:, 1:][rows[:, :-1]]
    w = torch.ones(targets.shape, device=labels.device) if weights is None else weights[:, 1:][rows[:, :-1]].float()
    return rows, targets, w


def packed_loss(logits: torch.Tensor, targets: torch.Tensor, w: torch.Tensor,
                z_loss_weight: float = 1e-5) -> tuple[torch.Tensor, dict[str, float]]:
    """`doe_loss` over the labelled positions alone: logits (N, V) of the `rows` of `loss_targets`, with
    its `targets` and `w` -> (loss, stats)."""
    if logits.dim() != 2 or logits.shape[0] != targets.shape[0]:
        raise ValueError(f"packed_loss: expected logits (N, V) for {targets.shape[0]} targets, "
                         f"got {tuple(logits.shape)}")
    flat = logits.float()
    ce = F.cross_entropy(flat, targets, reduction="none")
    n = targets.shape[0]
    ce_loss = (ce * w).sum() / w.sum().clamp_min(1e-8)
    z = torch.logsumexp(flat, dim=-1).pow(2).sum() / max(n, 1)
    loss = ce_loss + z_loss_weight * z
    with torch.no_grad():
        heavy = w > 1.0  # the up-weighted (action) positions
        stats = {
            "loss": float(loss),
            "ce_weighted": float(ce_loss),
            "ce": float(ce.sum() / max(n, 1)),
            "z_loss": float(z),
            "action_ce": float((ce * heavy).sum() / heavy.sum().clamp_min(1)),
            "tokens": n,
            "action_tokens": int(heavy.sum()),
        }
    return loss, stats


def doe_loss(logits: torch.Tensor, labels: torch.Tensor, weights: torch.Tensor | None = None,
             z_loss_weight: float = 1e-5) -> tuple[torch.Tensor, dict[str, float]]:
    """Weighted next-token cross-entropy + z-loss (reference 1.8) -> (loss, stats).

    `labels[b, t]` is the target of `logits[b, t - 1]` (the shift happens here). The cross-entropy is
    the weighted mean `sum(w * ce) / sum(w)` over labelled positions, so x5 action weights raise the
    share of action tokens without changing the loss scale; z-loss = mean over labelled positions of
    `logsumexp(logits)^2`, as in Lumina-mGPT. The same as `packed_loss` of the labelled positions' logits.
    """
    if logits.dim() != 3 or labels.shape != logits.shape[:2]:
        raise ValueError(f"doe_loss: expected logits (B, T, V) and labels (B, T), got "
                         f"{tuple(logits.shape)} and {tuple(labels.shape)}")
    rows, targets, w = loss_targets(labels, weights)
    return packed_loss(logits[rows], targets, w, z_loss_weight)
