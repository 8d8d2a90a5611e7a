"""Doe-1 sequence format and loss (doe_ros/model/sequence.py) on the tiny config."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from doe_ros.model.action import ActionTokenizer
from doe_ros.model.config import DoeConfig
from doe_ros.model.pose import poses_to_steps, steps_to_poses
from doe_ros.model.sequence import (IGNORE, SeqFrame, SequenceBuilder, collate, doe_loss, loss_targets,
                                    packed_loss)
from doe_ros.model.text import TextTokenizer

CORPUS = ["A white car is 12 m ahead in the left lane.", "Keep the lane and slow down.",
          "Is it safe to turn left? Yes, the road is clear."] * 30
pytestmark = pytest.mark.usefixtures("one_thread")


def _builder(encoding: str = "per_step") -> SequenceBuilder:
    cfg = DoeConfig.tiny().with_changes(plan_encoding=encoding)
    text = TextTokenizer.train(CORPUS, 300, cfg.layout, cfg.action)
    return SequenceBuilder(cfg, cfg.layout, text, ActionTokenizer(cfg.action, cfg.layout))


@pytest.fixture(scope="module")
def builder() -> SequenceBuilder:
    return _builder()


def _plan(v: float = 8.0, yaw_rate: float = 0.05) -> np.ndarray:
    """A curving constant-speed plan: cumulative poses at 0.5 s steps."""
    return steps_to_poses(np.tile([v * 0.5, 0.0, yaw_rate], (6, 1)))


def _frames(builder: SequenceBuilder, n: int = 3, seed: int = 0) -> list[SeqFrame]:
    g = torch.Generator().manual_seed(seed)
    h, w = builder.config.grid
    out = []
    for i in range(n):
        out.append(SeqFrame(
            image_codes=torch.randint(0, builder.layout.n_image_codes, (h, w), generator=g),
            description=f"A car is {10 + i} m ahead.", qa=[("Is it safe?", "Yes, keep the lane.")],
            action_text="Keep the lane.", plan=_plan(8.0 + i),
            ego_motion=None if i == 0 else np.array([4.0 + 0.1 * i, 0.05, 0.02])))
    return out


def _spans(seq, kind):
    return [s for s in seq.spans if s.kind == kind]


def test_plan_sequence_format(builder):
    frames = _frames(builder)
    seq = builder.plan(frames)
    lay, cfg = builder.layout, builder.config
    assert seq.ids[0] == lay.bos and seq.ids.count(lay.bos) == 1
    assert seq.labels[0] == IGNORE
    # every turn (all spans but BOS) ends with exactly one SEP, and SEPs occur nowhere else
    turns = [s for s in seq.spans if s.kind != "bos"]
    for s in turns:
        assert seq.ids[s.end - 1] == lay.sep
        assert lay.sep not in seq.ids[s.start:s.end - 1]
    assert seq.ids.count(lay.sep) == len(turns)
    # history frames: draw prompt, image, plan prompt, plan; last frame adds description and action turns
    kinds = [(s.frame, s.kind) for s in turns]
    assert kinds == [(0, "prompt"), (0, "image"), (0, "prompt"), (0, "plan"),
                     (1, "prompt"), (1, "image"), (1, "prompt"), (1, "plan"),
                     (2, "prompt"), (2, "image"), (2, "prompt"), (2, "description"), (2, "prompt"),
                     (2, "action"), (2, "prompt"), (2, "plan")]
    first_prompt = builder.encode_text(cfg.prompts.first_image)
    next_prompt = builder.encode_text(cfg.prompts.next_image)
    assert seq.ids[1:1 + len(first_prompt)] == first_prompt
    s = turns[4]
    assert seq.ids[s.start:s.end - 1] == next_prompt


def test_image_block_structure(builder):
    frames = _frames(builder)
    seq = builder.plan(frames)
    lay = builder.layout
    h, w = builder.config.grid
    for s, frame in zip(_spans(seq, "image"), frames):
        block = seq.ids[s.start:s.end]
        assert len(block) == builder.config.image_block_len() + 1  # + the turn's SEP
        assert block[:3] == [lay.boi, lay.size_token(h), lay.size_token(w)]
        assert block[-2:] == [lay.eoi, lay.sep]
        rows = torch.tensor(block[3:-2]).view(h, w + 1)
        assert bool((rows[:, -1] == lay.img_newline).all())
        assert torch.equal(lay.ids_to_codes(rows[:, :-1]), frame.image_codes)


def test_labels_only_on_answers(builder):
    seq = builder.plan(_frames(builder))
    for s in seq.spans:
        labels, ids = seq.labels[s.start:s.end], seq.ids[s.start:s.end]
        if s.kind in ("bos", "prompt", "image") or s.frame < 2:
            assert all(v == IGNORE for v in labels), s  # prompts and context frames are never targets
        elif s.kind in ("description", "action"):
            assert labels == ids and all(w == 1.0 for w in seq.weights[s.start:s.end])
    assert all((w == 0.0) == (v == IGNORE) for w, v in zip(seq.weights, seq.labels))


def test_plan_block_masks_and_targets(builder):
    frames = _frames(builder)
    seq = builder.plan(frames)
    lay, act = builder.layout, builder.action
    s = _spans(seq, "plan")[-1]
    ids, labels, weights = seq.ids[s.start:s.end], seq.labels[s.start:s.end], seq.weights[s.start:s.end]
    p = builder.config.horizon
    assert len(ids) == 5 * p + 1
    enc = poses_to_steps(frames[-1].plan)  # the tiny config encodes plans per step
    assert ids[:5] == act.encode_waypoint(enc[0])
    assert ids[5:-1] == [lay.mask_base + i for i in range(p - 1) for _ in range(5)]
    assert ids[-1] == lay.sep
    # input = mask ids, target = the real tokens of waypoints 2..p (parallel prediction, eq. 6)
    assert labels[:-1] == act.encode_plan(enc)
    assert labels[-1] == lay.sep
    assert weights[:-1] == [5.0] * (5 * p) and weights[-1] == 1.0
    # history frames carry the executed motion (= the next frame's ego_motion) + masks, unlabelled
    for hs, nxt in zip(_spans(seq, "plan")[:-1], frames[1:]):
        assert seq.ids[hs.start:hs.start + 5] == act.encode_waypoint(nxt.ego_motion)
        assert seq.ids[hs.start + 5:hs.end - 1] == ids[5:-1]


def test_past_motion_dropout_keeps_forward_motion_only(builder):
    frames = _frames(builder, n=4)
    full = builder.plan(frames, label_history=True)
    drop = builder.plan(frames, label_history=True, lateral_history=False)
    act = builder.action
    assert len(drop) == len(full)
    plans_full, plans_drop = _spans(full, "plan"), _spans(drop, "plan")
    for hs, nxt in zip(plans_drop[:-1], frames[1:]):
        # the context waypoint keeps the executed forward motion, its sideways motion and yaw are gone,
        # and it is no target (the car did not drive it)
        assert drop.ids[hs.start:hs.start + 5] == act.encode_waypoint(np.array([nxt.ego_motion[0], 0.0, 0.0]))
        assert drop.ids[hs.start:hs.start + 5] != full.ids[hs.start:hs.start + 5]
        assert all(v == IGNORE for v in drop.labels[hs.start:hs.end])
    assert any(v != IGNORE for hs in plans_full[:-1] for v in full.labels[hs.start:hs.end])
    # everything else, the plan to learn included, is as without dropout
    last = plans_full[-1]
    assert drop.ids[last.start:] == full.ids[last.start:] and drop.labels[last.start:] == full.labels[last.start:]
    for a, b in zip(full.spans, drop.spans):
        if a.kind != "plan":
            assert full.ids[a.start:a.end] == drop.ids[b.start:b.end]


def test_context_actions_put_given_words_before_every_labelled_plan_block(builder):
    frames = _frames(builder, n=4)
    frames[1].action_text = "Turn right."
    full = builder.plan(frames, label_history=True)
    words = builder.plan(frames, label_history=True, context_actions=True)
    # each context frame: image, then the action prompt and its words, then the plan block
    kinds = [(s.frame, s.kind) for s in words.spans if s.kind != "bos"]
    for i in range(3):
        assert kinds[6 * i:6 * i + 6] == [(i, "prompt"), (i, "image"), (i, "prompt"), (i, "action"),
                                          (i, "prompt"), (i, "plan")]
    said = [words.ids[s.start:s.end - 1] for s in _spans(words, "action")]
    assert said[:3] == [builder.encode_text(f.action_text) for f in frames[:3]]
    for s in _spans(words, "action")[:3]:  # given, not taught: no label on the context's words
        assert all(v == IGNORE for v in words.labels[s.start:s.end])
    # every plan block keeps its ids and labels; nothing but the words is new
    for a, b in zip(_spans(full, "plan"), _spans(words, "plan")):
        assert full.ids[a.start:a.end] == words.ids[b.start:b.end]
        assert full.labels[a.start:a.end] == words.labels[b.start:b.end]
    spans = words.spans
    added = {j for j, s in enumerate(spans) if s.kind == "action" and s.frame < 3}
    added |= {j - 1 for j in added}  # and the action prompt before each
    assert [words.ids[s.start:s.end] for j, s in enumerate(spans) if j not in added] == \
        [full.ids[s.start:s.end] for s in full.spans]
    # an unlabelled context (inference prompts) and a dropped past motion get no words
    assert builder.plan(frames, context_actions=True).ids == builder.plan(frames).ids
    dropped = builder.plan(frames, label_history=True, lateral_history=False, context_actions=True)
    assert dropped.ids == builder.plan(frames, label_history=True, lateral_history=False).ids


def test_cumulative_encoding_and_unknown_waypoints():
    b = _builder("cumulative")
    frames = _frames(b)
    plan = frames[-1].plan.copy()
    plan[4:] = np.nan  # past the episode end: no target
    frames[-1].plan = plan
    seq = b.plan(frames)
    s = _spans(seq, "plan")[-1]
    labels = seq.labels[s.start:s.end]
    assert labels[:20] == b.action.encode_plan(plan[:4])
    assert labels[20:30] == [IGNORE] * 10
    assert seq.weights[s.start + 20:s.start + 30] == [0.0] * 10


def test_prompt_builders_are_prefixes_of_training_sequences(builder):
    frames = _frames(builder)
    seq = builder.plan(frames)
    prompt = builder.plan_prompt(frames)
    assert seq.ids[:len(prompt)] == prompt
    assert seq.labels[len(prompt)] != IGNORE  # generation starts at the first labelled token
    desc = builder.describe(frames)
    prompt = builder.describe_prompt(frames)
    assert desc.ids[:len(prompt)] == prompt and desc.labels[len(prompt)] != IGNORE
    qa = builder.qa(frames)
    last = SeqFrame(frames[-1].image_codes, frames[-1].description, ego_motion=frames[-1].ego_motion)
    prompt = builder.answer_prompt([*frames[:-1], last], frames[-1].qa[0][0])
    assert qa.ids[:len(prompt)] == prompt and qa.labels[len(prompt)] != IGNORE
    img = builder.imagine(frames)
    prompt = builder.imagine_prompt(frames[:-1], frames[-1].ego_motion)
    assert img.ids[:len(prompt)] == prompt
    s = _spans(img, "image")[-1]
    assert s.start == len(prompt) and img.labels[s.start:s.end] == img.ids[s.start:s.end]


def test_task_validation(builder):
    frames = _frames(builder)
    with pytest.raises(ValueError, match="at least one frame"):
        builder.describe([])
    with pytest.raises(ValueError, match="two frames"):
        builder.imagine(frames[:1])
    no_plan = [*frames[:-1], SeqFrame(frames[-1].image_codes)]
    with pytest.raises(ValueError, match="plan"):
        builder.plan(no_plan)
    with pytest.raises(ValueError, match=r"\(h, w\)"):
        builder.image_block_ids(torch.zeros(4, dtype=torch.long))


def test_collate_pads_without_targets(builder):
    a, b = builder.describe(_frames(builder, 1)), builder.plan(_frames(builder, 2))
    ids, labels, weights = collate([a, b], builder.layout.pad)
    assert ids.shape == (2, max(len(a), len(b)))
    assert bool((labels[0, len(a):] == IGNORE).all()) and bool((weights[0, len(a):] == 0).all())
    assert ids[1].tolist() == b.ids


def test_doe_loss_weighting_shift_and_z_loss(builder):
    seq = builder.plan(_frames(builder, 2))
    ids, labels, weights = collate([seq], builder.layout.pad)
    V = builder.config.transformer.vocab_size
    logits = torch.randn(1, ids.shape[1], V, generator=torch.Generator().manual_seed(0))
    loss, stats = doe_loss(logits, labels, weights, z_loss_weight=1e-5)
    # reference computation: position t-1 predicts label t
    lp = torch.log_softmax(logits[0, :-1], -1)
    tgt, w = labels[0, 1:], weights[0, 1:]
    valid = tgt != IGNORE
    ce = -lp[valid].gather(1, tgt[valid][:, None])[:, 0]
    want_ce = (ce * w[valid]).sum() / w[valid].sum()
    z = torch.logsumexp(logits[0, :-1][valid], -1).pow(2).mean()
    assert torch.allclose(loss, want_ce + 1e-5 * z, atol=1e-5)
    assert stats["action_tokens"] == int((w == 5.0).sum()) > 0
    assert stats["tokens"] == int(valid.sum())
    # action weights matter: uniform weights give the plain mean instead
    plain, _ = doe_loss(logits, labels, None, z_loss_weight=0.0)
    assert torch.allclose(plain, ce.mean(), atol=1e-5)
    # a perfect predictor has ~zero cross-entropy, proving the one-step shift
    perfect = torch.full_like(logits, -30.0)
    perfect[0, :-1][valid] = perfect[0, :-1][valid].scatter(1, tgt[valid][:, None], 30.0)
    best, st = doe_loss(perfect, labels, weights, z_loss_weight=0.0)
    assert float(best) < 1e-6 and st["ce"] < 1e-6
    with pytest.raises(ValueError, match="logits"):
        doe_loss(logits[0], labels, weights)


def test_packed_loss_is_doe_loss_of_the_labelled_positions(builder):
    """Training computes the output layer at the labelled positions alone: the same loss, stats and
    gradients as the loss over every position's logits."""
    seqs = [builder.plan(_frames(builder, 2)), builder.plan(_frames(builder, 1))]
    ids, labels, weights = collate(seqs, builder.layout.pad)
    V = builder.config.transformer.vocab_size
    logits = torch.randn(2, ids.shape[1], V, generator=torch.Generator().manual_seed(1), requires_grad=True)
    rows, targets, w = loss_targets(labels, weights)
    assert int(rows.sum()) == int((labels != IGNORE).sum()) and not bool(rows[:, -1].any())
    assert targets.tolist() == labels[:, 1:][labels[:, 1:] != IGNORE].tolist()
    whole, st_whole = doe_loss(logits, labels, weights)
    (g_whole,) = torch.autograd.grad(whole, logits)
    part = logits[rows].detach().requires_grad_(True)
    packed, st_packed = packed_loss(part, targets, w)
    (g_part,) = torch.autograd.grad(packed, part)
    torch.testing.assert_close(packed, whole, atol=1e-6, rtol=1e-6)
    assert st_packed.keys() == st_whole.keys()
    for k in st_whole:
        assert st_packed[k] == pytest.approx(st_whole[k], rel=1e-6)
    torch.testing.assert_close(g_part, g_whole[rows], atol=1e-9, rtol=1e-6)
    assert float(g_whole[~rows].abs().max()) == 0.0  # the other positions' logits get no gradient at all
    with pytest.raises(ValueError, match="packed_loss"):
        packed_loss(part[:-1], targets, w)
