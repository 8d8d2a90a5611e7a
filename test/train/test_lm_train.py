"""doe_ros/train/lm_train.py: a real tiny run (logs, eval, checkpoints), exact resume, refused resumes, errors."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from doe_ros.data.shards import ShardDataset, write_shards
from doe_ros.errors import UserError
from doe_ros.model import Frame
from doe_ros.model.action import frozen_row_ids
from doe_ros.model.world_model import DoeWorldModel
from doe_ros.train.data import TASKS
from doe_ros.train.distributed import DistEnv
from doe_ros.train.lm_train import LMTrainConfig, Trainer, load_lm_config, save_checkpoint, train_lm
from doe_ros.train.optim import OptimConfig

THREADS = 1  # intra-op threads: two per process are several times slower on the shared 2-core machine


def _cfg(**kw) -> LMTrainConfig:
    base = dict(model="tiny", steps=3, global_batch=2, micro_batch=1, log_every=1, save_every=0, eval_every=0,
                eval_examples=4, device="cpu", threads=THREADS, optim=OptimConfig(lr=3e-3, warmup_steps=1))
    base.update(kw)
    return LMTrainConfig(**base)


def test_a_run_learns_logs_per_task_evaluates_and_saves(shards, vq_dir, tmp_path):
    # the whole 12-example set is every step's global batch, so the loss must fall step over step
    cfg = _cfg(steps=4, global_batch=12, micro_batch=4)
    run = tmp_path / "run"
    final = train_lm(cfg, shards["train"], run, vq=vq_dir, eval_data=shards["heldout"], env=DistEnv())
    rows = list(csv.DictReader((run / "train_log.csv").open()))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4]
    losses = [float(r["loss"]) for r in rows]
    assert losses[-1] < losses[0] - 0.3, losses
    assert {f"ce_{t}" for t in TASKS} <= set(rows[0]) and float(rows[0]["tok_s"]) > 0
    assert any(rows[-1][f"ce_{t}"] for t in ("plan", "imagine", "describe"))
    assert float(rows[0]["z_loss"]) > 0 and float(rows[0]["action_ce"]) > 0
    (ev,) = list(csv.DictReader((run / "eval_log.csv").open()))
    assert ev["step"] == "4" and int(ev["examples"]) == 4 and np.isfinite(float(ev["ce"]))
    assert len((run / "train_log.jsonl").read_text().splitlines()) == 4
    ckpt = run / "checkpoint-000004"
    assert (run / "latest").read_text().strip() == ckpt.name
    for name in ("config.json", "model.safetensors", "optimizer.pt", "rng-rank0.pt", "trainer_state.json"):
        assert (ckpt / name).is_file(), name
    state = json.loads((ckpt / "trainer_state.json").read_text())
    assert state["step"] == 4 and LMTrainConfig.from_dict(state["train_config"]) == cfg
    model = DoeWorldModel.from_pretrained(final)
    ds = ShardDataset(shards["train"])
    frames = [Frame(ds[i].image, ds[i].stamp_ns, ds[i].ego_motion) for i in (1, 2)]
    assert model.plan(frames).shape == (6, 3)
    # the sinusoidal number/action rows never moved
    from doe_ros.model.action import sinusoidal_rows

    ids, rows0 = sinusoidal_rows(model.config.layout, model.config.transformer.hidden_size, model.config.action)
    torch.testing.assert_close(model.transformer.model.embed_tokens.weight[ids], rows0, rtol=0, atol=0)
    assert torch.equal(ids, frozen_row_ids(model.config.layout))


def test_resume_continues_bit_for_bit(shards, vq_dir, tmp_path):
    cfg = _cfg(steps=3)
    straight = train_lm(cfg, shards["train"], tmp_path / "a", vq=vq_dir, env=DistEnv())
    env = DistEnv()
    first = Trainer(cfg, shards["train"], tmp_path / "b", vq=vq_dir, env=env)
    first.train_step(0)
    first.train_step(1)
    ckpt = save_checkpoint(tmp_path / "b", first.model, first.opt, 2, cfg, env)
    # a checkpoint saved with other decoding settings: the run's preset ones win (they are not trained)
    saved = json.loads((ckpt / "config.json").read_text())
    preset = first.model.config.sampling
    saved["doe"]["sampling"].update(plan_value_mean=not preset.plan_value_mean, describe_top_k=7)
    (ckpt / "config.json").write_text(json.dumps(saved))
    resumed = train_lm(cfg, shards["train"], tmp_path / "b", resume=tmp_path / "b", env=env)
    a, b = load_file(straight / "model.safetensors"), load_file(resumed / "model.safetensors")
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert ckpt.name == "checkpoint-000002"
    assert DoeWorldModel.from_pretrained(resumed).config.sampling == preset

    with pytest.raises(UserError, match=r"transformer\.hidden_size is 64 there.*expects 32"):
        Trainer(_cfg(transformer={"hidden_size": 32}), shards["train"], tmp_path / "c", resume=ckpt, env=env)
    with pytest.raises(UserError, match="not a training checkpoint"):
        Trainer(cfg, shards["train"], tmp_path / "d", resume=straight, env=env)


def test_bfloat16_on_the_cpu_autocasts(shards, vq_dir, tmp_path):
    """dtype bfloat16 trains under bf16 autocast on a CPU too (it was fp32 there whatever was asked): the first
    step's logged loss is the fp32 one up to bf16 rounding, not to the last digit; `auto` stays fp32 there."""
    losses = {}
    for dtype in ("float32", "bfloat16", "auto"):
        trainer = Trainer(_cfg(steps=1, dtype=dtype), shards["train"], tmp_path / dtype, vq=vq_dir, env=DistEnv())
        losses[dtype] = trainer.train_step(0)["sums"]["loss"]
    assert losses["auto"] == losses["float32"]
    assert losses["bfloat16"] != losses["float32"]
    assert losses["bfloat16"] == pytest.approx(losses["float32"], rel=2e-2)


def test_unknown_keys_bad_batches_and_empty_data_are_clear_errors(shards, vq_dir, tmp_path):
    with pytest.raises(UserError, match=r"unknown key\(s\) \['stepz'\]"):
        LMTrainConfig.from_dict({"stepz": 3})
    with pytest.raises(UserError, match=r"optim\.lrr"):
        LMTrainConfig.from_dict({"optim": {"lrr": 1e-3}})
    with pytest.raises(UserError, match=r"data\.mix.*'plann'"):
        LMTrainConfig.from_dict({"data": {"mix": {"plann": 1.0}}})
    with pytest.raises(UserError, match=r"transformer\.width"):
        LMTrainConfig.from_dict({"transformer": {"width": 3}})
    (tmp_path / "lm.json").write_text(json.dumps({"model": "tiny", "globalbatch": 4}))
    with pytest.raises(UserError, match="globalbatch"):
        load_lm_config(tmp_path / "lm.json")
    (tmp_path / "bad.json").write_text(json.dumps({"data": {"motion_dropout": 2}}))
    with pytest.raises(UserError, match=r"bad\.json: data: motion_dropout must lie in \[0, 1\]"):
        load_lm_config(tmp_path / "bad.json")  # a value out of range is one clear error too, not a traceback
    with pytest.raises(UserError, match="multiple of micro_batch"):
        Trainer(_cfg(global_batch=3, micro_batch=2), shards["train"], tmp_path / "e", vq=vq_dir, env=DistEnv())
    with pytest.raises(UserError, match="needs --vq"):
        Trainer(_cfg(), shards["train"], tmp_path / "f", env=DistEnv())
    write_shards([], tmp_path / "empty")
    with pytest.raises(UserError, match="holds no episodes"):
        Trainer(_cfg(), tmp_path / "empty", tmp_path / "g", vq=vq_dir, env=DistEnv())


def test_init_fine_tunes_from_a_saved_model(shards, vq_dir, tmp_path):
    base = train_lm(_cfg(steps=2), shards["train"], tmp_path / "base", vq=vq_dir, env=DistEnv())
    env = DistEnv()
    ft = Trainer(_cfg(steps=2), shards["train"], tmp_path / "ft", init=base, env=env)
    saved = DoeWorldModel.from_pretrained(base, prefill_dtype=None, decode_weights=None)
    assert ft.start_step == 0 and not ft.opt.state  # a fresh optimizer and schedule
    assert ft.model.text.tokenizer.to_str() == saved.text.tokenizer.to_str()  # the model's BPE, not a new one
    start = {k: v.clone() for k, v in ft.model.transformer.state_dict().items()}
    want = saved.transformer.state_dict()
    assert start.keys() == want.keys() and all(torch.equal(start[k], want[k]) for k in start)
    final = ft.run()
    moved = load_file(final / "model.safetensors")
    assert any(not torch.equal(moved[k], load_file(base / "model.safetensors")[k]) for k in moved)
    assert json.loads((final / "train_summary.json").read_text())["init"] == str(base)
    # resumed from its checkpoint (no --init then), the run still names the folder it started from
    longer = _cfg(steps=3, optim=OptimConfig(lr=3e-3, warmup_steps=1, total_steps=3, extended_from=(2,)))
    resumed = train_lm(longer, shards["train"], tmp_path / "ft", resume=tmp_path / "ft", env=env)
    assert json.loads((resumed / "train_summary.json").read_text())["init"] == str(base)
    assert json.loads((tmp_path / "ft" / "checkpoint-000003" / "trainer_state.json").read_text())["init"] == str(base)

    with pytest.raises(UserError, match=r"init: .* is not a saved model folder"):
        Trainer(_cfg(), shards["train"], tmp_path / "x", init=tmp_path / "nothing", env=env)
    with pytest.raises(UserError, match=r"transformer\.hidden_size is 64 there.*expects 32"):
        Trainer(_cfg(transformer={"hidden_size": 32}), shards["train"], tmp_path / "y", init=base, env=env)
    with pytest.raises(UserError, match="not both"):
        Trainer(_cfg(), shards["train"], tmp_path / "z", init=base, resume=tmp_path / "ft", env=env)
