"""doe_ros/train/optim.py: decay / no-decay groups, frozen rows under AdamW, the cosine schedule."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from doe_ros.model.action import frozen_row_ids, init_number_rows
from doe_ros.model.config import DoeConfig
from doe_ros.model.transformer import DoeTransformer
from doe_ros.model.vq import VQGAN
from doe_ros.train.optim import OptimConfig, build_optimizer, lr_at, no_decay_names, param_groups


def _tiny_lm() -> tuple[DoeTransformer, DoeConfig]:
    cfg = DoeConfig.tiny()
    torch.manual_seed(0)
    model = DoeTransformer(cfg.transformer)
    init_number_rows(model.model.embed_tokens, cfg.layout, cfg.action)
    return model, cfg


def test_groups_split_matrices_from_norms_biases_and_embeddings():
    model, _ = _tiny_lm()
    groups = {g["name"]: g for g in param_groups(model, 0.1)}
    assert groups["decay"]["weight_decay"] == 0.1 and groups["no_decay"]["weight_decay"] == 0.0
    names = {id(p): n for n, p in model.named_parameters()}
    decay = {names[id(p)] for p in groups["decay"]["params"]}
    no_decay = {names[id(p)] for p in groups["no_decay"]["params"]}
    assert decay.isdisjoint(no_decay) and decay | no_decay == set(names.values())
    assert "model.embed_tokens.weight" in no_decay
    assert "model.layers.0.self_attn.q_norm.bias" in no_decay and "model.layers.0.input_layernorm.weight" in no_decay
    assert "model.norm.weight" in no_decay
    assert {"model.layers.0.self_attn.q_proj.weight", "model.layers.1.mlp.down_proj.weight", "lm_head.weight"} <= decay


def test_vq_groups_keep_groupnorm_biases_and_codebook_out_of_decay():
    vq = VQGAN(DoeConfig.tiny().vq)
    skip = no_decay_names(vq)
    assert "quantize.embedding.weight" in skip
    assert "encoder.conv_in.bias" in skip and "encoder.norm_out.weight" in skip
    assert "encoder.conv_in.weight" not in skip and "decoder.conv_out.weight" not in skip


def _steps(model: DoeTransformer, opt: torch.optim.Optimizer, n: int) -> None:
    gen = torch.Generator().manual_seed(1)
    for _ in range(n):
        ids = torch.randint(0, model.config.vocab_size, (2, 16), generator=gen)
        loss = model(ids).float().pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()


def test_frozen_rows_stay_fixed_under_adamw_with_weight_decay():
    model, cfg = _tiny_lm()
    emb = model.model.embed_tokens.weight
    ids = frozen_row_ids(cfg.layout)
    frozen0 = emb[ids].detach().clone()
    other0 = emb[:ids.min()].detach().clone()
    q0 = model.model.layers[0].self_attn.q_proj.weight.detach().clone()
    _steps(model, build_optimizer(model, OptimConfig(lr=1e-2, weight_decay=0.1, warmup_steps=0)), 3)
    assert torch.equal(emb[ids], frozen0)
    assert not torch.equal(emb[:ids.min()], other0)  # the learnable rows did train
    assert not torch.equal(model.model.layers[0].self_attn.q_proj.weight, q0)


def test_decaying_the_embedding_would_shrink_the_frozen_rows():
    # the control of the test above: zero gradient alone does not protect a row from decoupled decay
    model, cfg = _tiny_lm()
    emb = model.model.embed_tokens.weight
    ids = frozen_row_ids(cfg.layout)
    frozen0 = emb[ids].detach().clone()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2, weight_decay=0.1)
    _steps(model, opt, 3)
    assert emb[ids].norm() < frozen0.norm()


def test_schedule_warms_up_linearly_then_follows_a_cosine_to_min_lr():
    cfg = OptimConfig(lr=1e-3, min_lr=1e-4, warmup_steps=10, total_steps=110)
    assert lr_at(0, cfg) == pytest.approx(1e-4)
    assert lr_at(4, cfg) == pytest.approx(5e-4)
    assert lr_at(9, cfg) == pytest.approx(1e-3)
    assert lr_at(10, cfg) == pytest.approx(1e-3)
    assert lr_at(60, cfg) == pytest.approx(0.5 * (1e-3 + 1e-4))
    assert lr_at(35, cfg) == pytest.approx(1e-4 + 0.45e-3 * (1 + math.cos(math.pi * 0.25)))
    assert lr_at(110, cfg) == pytest.approx(1e-4) and lr_at(500, cfg) == pytest.approx(1e-4)
    after = [lr_at(s, cfg) for s in range(10, 111)]
    assert all(a >= b for a, b in zip(after, after[1:]))


def test_an_extended_schedule_is_the_first_plan_then_the_longer_one():
    # how the shipped model was made: trained to 1800 steps, then resumed with a 3600-step cosine
    first = OptimConfig(lr=1e-3, min_lr=1e-4, warmup_steps=100, total_steps=1800)
    longer = replace(first, total_steps=3600)
    extended = replace(longer, extended_from=[1800])  # a list, as a JSON config gives it
    assert extended.extended_from == (1800,)
    for step in (0, 99, 100, 900, 1799):
        assert lr_at(step, extended) == lr_at(step, first)
    for step in (1800, 1809, 2700, 3599, 3600):
        assert lr_at(step, extended) == lr_at(step, longer)
    assert lr_at(1799, extended) == pytest.approx(1e-4, rel=1e-4)
    assert lr_at(1800, extended) == pytest.approx(5.70e-4, rel=1e-3)  # the warm restart


@pytest.mark.parametrize("lengths", [(1800, 1800), (2000, 1800), (0,), (3600,), (4000,)])
def test_extended_from_must_ascend_inside_the_run(lengths):
    with pytest.raises(ValueError, match="extended_from"):
        OptimConfig(total_steps=3600, extended_from=lengths)


def test_optimizer_starts_at_the_schedules_first_lr():
    model, _ = _tiny_lm()
    cfg = OptimConfig(lr=1e-3, warmup_steps=4)
    opt = build_optimizer(model, cfg)
    assert all(g["lr"] == pytest.approx(2.5e-4) for g in opt.param_groups)
    assert opt.defaults["betas"] == (0.9, 0.95)


@pytest.mark.parametrize("kwargs", [{"lr": 0.0}, {"lr": 1e-4, "min_lr": 1e-3}, {"total_steps": 0},
                                    {"warmup_steps": -1}])
def test_bad_optim_configs_are_refused(kwargs):
    with pytest.raises(ValueError, match="optim"):
        OptimConfig(**kwargs)


def test_a_bad_schedule_in_a_train_config_is_one_user_error():
    from doe_ros.errors import UserError
    from doe_ros.train.lm_train import LMTrainConfig

    with pytest.raises(UserError, match="lr=-1"):
        LMTrainConfig.from_dict({"optim": {"lr": -1}})
    # --steps shorter than an extension the config names
    with pytest.raises(UserError, match="extended_from"):
        LMTrainConfig.from_dict({"steps": 1000, "optim": {"total_steps": 3600, "extended_from": [1800]}})
