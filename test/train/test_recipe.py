"""doe_ros/train/recipe.py via `doe-ros train builtin`: every stage on a tiny recipe, then a rerun reusing them."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors import safe_open

from doe_ros.cli import main
from doe_ros.data.shards import ShardDataset
from doe_ros.data.splits import HELDOUT_SPLIT
from doe_ros.errors import UserError
from doe_ros.model.world_model import DoeWorldModel
from doe_ros.train.lm_train import FINAL_DIR, SUMMARY_FILE
from doe_ros.train.recipe import RecipeConfig

TINY_LM = {"model": "tiny", "steps": 2, "global_batch": 2, "micro_batch": 1, "log_every": 1, "eval_every": 0,
           "eval_examples": 2, "threads": 1, "optim": {"warmup_steps": 1, "total_steps": 2}}
TINY_RECIPE = {
    "scenarios": ["merge"], "train_episodes": 1, "heldout_episodes": 1, "frames": 4, "image_size": "64x36",
    "workers": 1,
    "vq": {"model": "tiny", "steps": 2, "batch_size": 2, "log_every": 1, "threads": 1},
    "lm": TINY_LM,
    "finetune_episodes": 1, "finetune_seed": 1, "finetune": TINY_LM,
}


def test_builtin_command_runs_every_stage_then_reuses_them(tmp_path):
    cfg_file = tmp_path / "recipe.json"
    cfg_file.write_text(json.dumps(TINY_RECIPE))
    out = tmp_path / "models"
    assert main(["train", "builtin", "--out", str(out), "--device", "cpu", "--config", str(cfg_file)]) == 0
    work = out / "doe_builtin_work"
    train, heldout = ShardDataset(work / "data" / "train"), ShardDataset(work / "data" / "heldout")
    assert train.split == "train" and heldout.split == HELDOUT_SPLIT.name
    assert {e.seed for e in train.episodes} == {0}
    finetune = ShardDataset(work / "data" / "finetune")
    assert finetune.split == "train" and {e.seed for e in finetune.episodes} == {1}  # episodes stage 1 never saw
    assert all(HELDOUT_SPLIT.contains(e.scenario, e.seed) for e in heldout.episodes)
    assert list(train.root.glob("vq_codes-*.npy")) and list(heldout.root.glob("vq_codes-*.npy"))
    model = DoeWorldModel.from_pretrained(out / "doe_builtin")
    assert model.config.name == "tiny"
    # the fine-tune starts from the stage-1 model (saved in fp16) and the shipped model is its result
    stage1 = DoeWorldModel.from_pretrained(work / "stage1")
    assert json.loads((work / "finetune" / FINAL_DIR / SUMMARY_FILE).read_text())["init"] == str(work / "stage1")
    weights = dict(model.transformer.named_parameters())
    assert any(not torch.equal(p, weights[n]) for n, p in stage1.transformer.named_parameters())
    saved = json.loads((out / "doe_builtin" / "recipe.json").read_text())
    assert saved["lm"]["steps"] == 2 and saved["vq"]["steps"] == 2 and saved["scale"] == "small"
    assert (work / "lm" / "eval_log.csv").read_text().count("\n") == 2  # header + the final evaluation

    with safe_open(str(out / "doe_builtin" / "model.safetensors"), "pt") as f:  # shipped in fp16
        assert {f.get_tensor(k).dtype for k in f.keys()} == {torch.float16}
    (out / "doe_builtin" / "MODEL.md").write_text("the card\n")

    vq_stamp = (work / "vq" / "vq.safetensors").stat().st_mtime_ns
    stage1_stamp = (work / "stage1" / "model.safetensors").stat().st_mtime_ns
    shard_stamp = (work / "data" / "train" / "manifest.json").stat().st_mtime_ns
    assert main(["train", "builtin", "--out", str(out), "--device", "cpu", "--config", str(cfg_file)]) == 0
    assert (work / "vq" / "vq.safetensors").stat().st_mtime_ns == vq_stamp
    assert (work / "data" / "train" / "manifest.json").stat().st_mtime_ns == shard_stamp
    assert (work / "lm" / "train_log.csv").read_text().count("\n") == 3  # resumed at step 2: no new steps
    assert (work / "finetune" / "train_log.csv").read_text().count("\n") == 3
    assert (work / "stage1" / "model.safetensors").stat().st_mtime_ns == stage1_stamp  # resumed: not re-saved
    assert (out / "doe_builtin" / "MODEL.md").read_text() == "the card\n"  # the card survives a re-run


def test_presets_and_bad_recipe_keys():
    small, full = RecipeConfig.preset("small"), RecipeConfig.preset("full")
    assert full.train_episodes > small.train_episodes and full.lm.steps > small.lm.steps
    assert full.lm.model == "builtin" and full.lm.global_batch == 8 and full.lm.data.label_history
    with pytest.raises(UserError, match="train_episodez"):
        RecipeConfig.from_dict({"train_episodez": 3})
    with pytest.raises(UserError, match="stepz"):
        RecipeConfig.from_dict({"vq": {"stepz": 3}})
    assert full.finetune_seed >= full.train_seed + full.train_episodes and full.finetune.steps < full.lm.steps
    with pytest.raises(UserError, match="finetune seeds 50..149 overlap the training seeds 0..99"):
        RecipeConfig.from_dict({"scale": "full", "finetune_seed": 50})
    assert RecipeConfig.from_dict({"scale": "full", "finetune_seed": 50, "finetune_episodes": 0}).finetune_episodes == 0
    with pytest.raises(UserError, match="--scale 'medium'"):
        RecipeConfig.preset("medium")
