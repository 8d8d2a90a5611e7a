"""tools/grow_layers.py (MODEL.md's depth experiment): the grown model computes what the original did."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest
import torch

from doe_ros.model.config import DoeConfig
from doe_ros.model.world_model import DoeWorldModel

TOOL = Path(__file__).resolve().parents[2] / "tools" / "grow_layers.py"


def _tool():
    spec = importlib.util.spec_from_file_location("grow_layers", TOOL)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def _load(folder: Path) -> DoeWorldModel:
    return DoeWorldModel.from_pretrained(folder, device="cpu", prefill_dtype=None, decode_weights=None)


def test_grown_model_gives_the_same_logits_with_more_layers(tmp_path):
    src = DoeWorldModel.random_init(DoeConfig.tiny(), seed=0).save_pretrained(tmp_path / "tiny")
    n = _load(src).config.transformer.num_hidden_layers
    assert _tool().main([str(src), str(tmp_path / "grown"), "--after", f"0,{n - 1}"]) == 0
    small, grown = _load(src), _load(tmp_path / "grown")
    assert grown.config.transformer.num_hidden_layers == len(grown.transformer.model.layers) == n + 2
    layers = grown.transformer.model.layers
    # the copy after layer 0 holds layer 0's weights, but writes nothing into the residual stream yet
    torch.testing.assert_close(layers[1].self_attn.q_proj.weight, layers[0].self_attn.q_proj.weight)
    assert float(layers[1].self_attn.o_proj.weight.detach().abs().max()) == 0.0
    assert float(layers[1].mlp.down_proj.weight.detach().abs().max()) == 0.0
    assert float(layers[0].mlp.down_proj.weight.detach().abs().max()) > 0.0
    ids = torch.randint(0, small.config.transformer.vocab_size, (2, 40), generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        torch.testing.assert_close(grown.transformer(ids), small.transformer(ids), atol=1e-6, rtol=1e-6)


def test_grow_refuses_a_layer_the_model_has_not(tmp_path):
    src = DoeWorldModel.random_init(DoeConfig.tiny(), seed=0).save_pretrained(tmp_path / "tiny")
    with pytest.raises(SystemExit, match="--after needs layer indices"):
        _tool().main([str(src), str(tmp_path / "grown"), "--after", "99"])
    with pytest.raises(SystemExit, match="missing .*config.json"):
        _tool().main([str(tmp_path), str(tmp_path / "grown"), "--after", "0"])
