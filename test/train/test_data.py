"""doe_ros/train/data.py: the VQ code cache, windows, the seeded task mix, sequences that fit."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from doe_ros.data.shards import ShardDataset
from doe_ros.model.config import DoeConfig
from doe_ros.model.sequence import IGNORE
from doe_ros.model.vq import VQGAN
from doe_ros.train.data import (TASKS, DataConfig, TaskMix, TokenizedDataset, cache_codes, eval_indices,
                                fitted_images, make_builder, train_text_tokenizer)

TINY = DoeConfig.tiny()


@pytest.fixture(scope="module")
def parts(shards, vq_dir):
    ds = ShardDataset(shards["train"])
    vq = VQGAN.from_pretrained(vq_dir)
    codes = cache_codes(ds, vq, TINY.image_width, TINY.image_height)
    text = train_text_tokenizer(ds, TINY)
    return ds, vq, codes, make_builder(TINY, text)


def test_codes_are_encoded_once_and_keyed_by_the_tokenizer(parts, tmp_path):
    ds, vq, codes, _ = parts
    files = sorted(ds.root.glob("vq_codes-*.npy"))
    assert len(files) == 1
    stamp = files[0].stat().st_mtime_ns
    again = cache_codes(ds, vq, TINY.image_width, TINY.image_height)
    assert files[0].stat().st_mtime_ns == stamp and np.array_equal(again, codes)
    want = vq.encode(torch.from_numpy(fitted_images(ds, np.arange(len(ds)), TINY.image_width, TINY.image_height)))
    assert codes.shape == (len(ds), *TINY.grid) and np.array_equal(codes, want.numpy())
    torch.manual_seed(123)
    other = VQGAN(vq.cfg)
    cache_codes(ds, other, TINY.image_width, TINY.image_height)
    assert len(sorted(ds.root.glob("vq_codes-*.npy"))) == 2  # a different tokenizer never reuses stale codes


def test_one_window_per_frame_inside_its_episode(parts):
    ds, _, codes, builder = parts
    data = TokenizedDataset(ds, codes, builder, DataConfig(), max_len=512)
    assert len(data) == len(ds) == 12
    for w in data.windows:
        assert len({ds.episode_of(i) for i in w}) == 1 and 1 <= len(w) <= DataConfig().history
    assert [len(w) for w in data.windows[:6]] == [1, 2, 3, 4, 5, 5]


def test_motion_dropout_touches_a_share_of_the_planning_examples_only(parts):
    ds, _, codes, builder = parts
    plain = TokenizedDataset(ds, codes, builder, DataConfig(label_history=True), max_len=2048)
    cfg = DataConfig(label_history=True, motion_dropout=0.5)
    data = TokenizedDataset(ds, codes, builder, cfg, max_len=2048)
    for i in range(len(data)):
        (t0, a), (t1, b) = plain.example(i), data.example(i)
        assert t0 == t1  # the task draw is unchanged, and so is every other task's example
        if t0 != "plan":
            assert a.ids == b.ids and a.labels == b.labels
    dropped = planned = 0
    for i in (i for i in range(len(data)) if "plan" in data.available(data.windows[i])):
        (_, a), (_, b) = plain.example(i, task="plan"), data.example(i, task="plan")
        planned += 1
        want = builder.plan([data._frame(j) for j in data.windows[i]], label_history=True, lateral_history=False)
        if b.labels != a.labels:  # dropped: the context's plan blocks lose their labels
            dropped += 1
            assert b.ids == want.ids and b.labels == want.labels
        else:
            assert b.ids == a.ids
    assert planned >= 8 and 0.2 < dropped / planned < 0.8
    with pytest.raises(ValueError, match="motion_dropout"):
        DataConfig(motion_dropout=1.5)


def test_context_actions_add_words_to_a_share_of_the_examples(parts):
    ds, _, codes, builder = parts
    plain = TokenizedDataset(ds, codes, builder, DataConfig(label_history=True), max_len=2048)
    data = TokenizedDataset(ds, codes, builder, DataConfig(label_history=True, context_actions=0.5), max_len=2048)
    worded = with_context = 0
    for i in range(len(data)):
        (t0, a), (t1, b) = plain.example(i), data.example(i)
        assert t0 == t1  # the task draw is unchanged, and so is every label (the words are given)
        assert [v for v in b.labels if v != IGNORE] == [v for v in a.labels if v != IGNORE]
        last = max(s.frame for s in a.spans)
        if last > 0:
            with_context += 1
            words = [s for s in b.spans if s.kind == "action" and s.frame < last]
            assert len(words) in (0, last)  # all the context frames' words, or none
            worded += bool(words)
            assert (len(b) > len(a)) == bool(words) and (b.ids == a.ids) != bool(words)
        else:
            assert b.ids == a.ids  # no context: nothing for the words to precede
    assert with_context >= 6 and 0 < worded < with_context
    with pytest.raises(ValueError, match="context_actions"):
        DataConfig(context_actions=-0.1)


def test_task_draws_are_seeded_and_follow_the_mix(parts):
    ds, _, codes, builder = parts
    a = TokenizedDataset(ds, codes, builder, DataConfig(seed=3), max_len=512)
    b = TokenizedDataset(ds, codes, builder, DataConfig(seed=3), max_len=512)
    draws = [[a.task_of(i, e) for i in range(len(a))] for e in range(6)]
    assert draws == [[b.task_of(i, e) for i in range(len(b))] for e in range(6)]
    assert len({t for row in draws for t in row}) >= 3 and draws[0] != draws[1]
    only = TokenizedDataset(ds, codes, builder, DataConfig(mix=TaskMix(describe=0, qa=0, counterfactual=0, plan=1,
                                                                            imagine=0)), max_len=512)
    assert {only.task_of(i, e) for i in range(len(only)) for e in range(3)} == {"plan"}
    assert set(TASKS) >= {t for row in draws for t in row}


def test_plan_example_weighs_actions_and_labels_the_masks(parts):
    ds, _, codes, builder = parts
    data = TokenizedDataset(ds, codes, builder, DataConfig(), max_len=2048)
    task, seq = data.example(4, task="plan")
    assert task == "plan"
    plan = [s for s in seq.spans if s.kind == "plan"][-1]
    labels = seq.labels[plan.start:plan.end]
    weights = seq.weights[plan.start:plan.end]
    lay = TINY.layout
    assert labels[0] == lay.boa and seq.ids[plan.start + 5] == lay.mask_base  # masks in the input ...
    assert all(lay.xy_start <= v < lay.yaw_start + lay.yaw_count for v in (labels[6], labels[7], labels[8]))
    assert weights[:-1] == [5.0] * 30 and weights[-1] == 1.0  # ... real waypoints 2..6 as their labels, x5
    images = [s for s in seq.spans if s.kind == "image"]
    assert len(images) == 5 and all(v == IGNORE for s in images for v in seq.labels[s.start:s.end])


def test_imagine_labels_only_the_last_image_and_long_examples_drop_old_frames(parts):
    ds, _, codes, builder = parts
    data = TokenizedDataset(ds, codes, builder, DataConfig(), max_len=2048)
    _, seq = data.example(5, task="imagine")
    images = [s for s in seq.spans if s.kind == "image"]
    assert len(images) == 3
    assert all(v != IGNORE for v in seq.labels[images[-1].start:images[-1].end])
    assert all(v == IGNORE for s in images[:-1] for v in seq.labels[s.start:s.end])
    full = len(data.example(5, task="plan")[1])
    short = TokenizedDataset(ds, codes, builder, DataConfig(), max_len=full - 1)
    _, cut = short.example(5, task="plan")
    assert len(cut) < full and len([s for s in cut.spans if s.kind == "image"]) < 5
    tiny = TokenizedDataset(ds, codes, builder, DataConfig(), max_len=100)  # not even one frame fits
    _, stub = tiny.example(5, task="qa")
    assert len(stub) == 100 and tiny.truncated == 1 and stub.spans[-1].end <= 100


def test_eval_indices_are_fixed_and_spread():
    assert eval_indices(100, 5).tolist() == [0, 25, 50, 74, 99]
    assert eval_indices(3, 10).tolist() == [0, 1, 2]
