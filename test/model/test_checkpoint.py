"""Tests of doe_ros/model/checkpoint.py: our folder round trip, HF-style folders, and the error messages."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from doe_ros.errors import UserError
from doe_ros.model.checkpoint import (
    CONFIG_FILE,
    INDEX_FILE,
    WEIGHTS_FILE,
    load_config,
    load_tensors,
    load_transformer,
    save_folder,
    save_transformer,
)
from doe_ros.model.transformer import DoeTransformer, TransformerConfig

TINY = TransformerConfig(
    vocab_size=61, hidden_size=32, intermediate_size=48, num_hidden_layers=2, num_attention_heads=4
)


class NotATensor:
    """Any custom object: a pickle holding it can only be loaded by a full, unsafe unpickle."""

    def __init__(self):
        self.payload = [1, 2, 3]


def make_model(config: TransformerConfig = TINY) -> DoeTransformer:
    """A tiny random model."""
    torch.manual_seed(0)
    return DoeTransformer(config).eval()


def hf_config_dict(config: TransformerConfig) -> dict:
    """The config.json fields transformers' ChameleonConfig writes (the ones the loader reads)."""
    return {
        "model_type": "chameleon",
        "vocab_size": config.vocab_size,
        "hidden_size": config.hidden_size,
        "intermediate_size": config.intermediate_size,
        "num_hidden_layers": config.num_hidden_layers,
        "num_attention_heads": config.num_attention_heads,
        "num_key_value_heads": config.num_attention_heads,
        "max_position_embeddings": config.max_position_embeddings,
        "rope_theta": config.rope_theta,
        "hidden_act": "silu",
        "tie_word_embeddings": False,
    }


def assert_same_state(a: DoeTransformer, b: DoeTransformer) -> None:
    """Bit-exact equality of two models' state dicts."""
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for key in sa:
        assert torch.equal(sa[key], sb[key]), key


def test_round_trip_is_exact_and_keeps_other_sections(tmp_path):
    model = make_model()
    vq = {"vq.quantize.embedding.weight": torch.randn(8, 4)}
    save_transformer(
        tmp_path, model, config={"vocab": {"layout": "compact"}}, extra_state=vq, extra_files={"text.json": "{}"}
    )
    loaded, cfg = load_transformer(tmp_path)
    assert cfg == TINY and not loaded.training
    assert_same_state(model, loaded)
    assert load_config(tmp_path)["vocab"] == {"layout": "compact"}
    assert (tmp_path / "text.json").read_text() == "{}"
    assert torch.equal(load_tensors(tmp_path, "vq.")["quantize.embedding.weight"], vq["vq.quantize.embedding.weight"])
    assert not loaded.lm_head.weight.is_contiguous()  # input-major decode layout, same values
    x = torch.randint(0, TINY.vocab_size, (1, 9))
    with torch.no_grad():  # only BLAS summation order differs between the layouts
        torch.testing.assert_close(loaded(x), model(x), atol=1e-6, rtol=1e-5)
    save_transformer(tmp_path / "again", loaded)  # a decode-layout model saves (contiguous copies)
    again, _ = load_transformer(tmp_path / "again", decode_layout=False)
    assert again.lm_head.weight.is_contiguous()
    assert_same_state(model, again)


def test_dtype_cast_on_load(tmp_path):
    save_transformer(tmp_path, make_model())
    loaded, _ = load_transformer(tmp_path, dtype=torch.bfloat16)
    assert {p.dtype for p in loaded.parameters()} == {torch.bfloat16}
    assert all(p.device.type == "cpu" for p in loaded.parameters())


def test_sharded_folder_with_index_loads(tmp_path):
    model = make_model()
    save_folder(tmp_path, {"transformer": TINY.to_dict()}, model.state_dict(), max_shard_bytes=20_000)
    shards = sorted(tmp_path.glob("model-*-of-*.safetensors"))
    assert len(shards) > 1 and (tmp_path / INDEX_FILE).is_file() and not (tmp_path / WEIGHTS_FILE).exists()
    loaded, _ = load_transformer(tmp_path)
    assert_same_state(model, loaded)
    shards[-1].unlink()
    with pytest.raises(UserError, match=shards[-1].name):
        load_transformer(tmp_path)


def test_hf_folder_heads_and_tied_and_pickle_free_bin(tmp_path):
    heads = TransformerConfig(**{**TINY.to_dict(), "qk_norm_shape": "heads"})
    model = make_model(heads)
    (tmp_path / CONFIG_FILE).write_text(json.dumps(hf_config_dict(heads)))
    state = dict(model.state_dict())
    state["model.vqmodel.quant_conv.weight"] = torch.zeros(2, 2, 1, 1)  # HF's VQ encoder: ignored
    torch.save(state, tmp_path / "pytorch_model.bin")  # tensors only: loads with weights_only=True
    loaded, cfg = load_transformer(tmp_path)
    assert cfg.qk_norm_shape == "heads"
    assert_same_state(model, loaded)

    tied = tmp_path / "tied"
    state.pop("lm_head.weight")
    save_folder(tied, {**hf_config_dict(heads), "tie_word_embeddings": True}, state)
    loaded, _ = load_transformer(tied)
    assert loaded.lm_head.weight is loaded.model.embed_tokens.weight


def test_pickle_only_bin_is_refused(tmp_path):
    (tmp_path / CONFIG_FILE).write_text(json.dumps(hf_config_dict(TINY)))
    torch.save({"model.norm.weight": torch.ones(32), "extra": NotATensor()}, tmp_path / "pytorch_model.bin")
    with pytest.raises(UserError, match="refusing to unpickle") as err:
        load_transformer(tmp_path)
    assert "pytorch_model.bin" in str(err.value)


def test_missing_files_are_named(tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        load_transformer(tmp_path / "nowhere")
    with pytest.raises(UserError, match=CONFIG_FILE):
        load_transformer(tmp_path)
    (tmp_path / CONFIG_FILE).write_text(json.dumps({"transformer": TINY.to_dict()}))
    with pytest.raises(UserError, match=WEIGHTS_FILE):
        load_transformer(tmp_path)
    (tmp_path / CONFIG_FILE).write_text("{not json")
    with pytest.raises(UserError, match="not valid JSON"):
        load_config(tmp_path)
    (tmp_path / CONFIG_FILE).write_text(json.dumps({"model_type": "llama"}))
    with pytest.raises(UserError, match="llama"):
        load_transformer(tmp_path)


def rewrite_weights(folder, edit) -> None:
    """Apply `edit(dict)` to the folder's single safetensors file."""
    tensors = load_file(folder / WEIGHTS_FILE)
    edit(tensors)
    save_file(tensors, folder / WEIGHTS_FILE)


def test_missing_unexpected_and_misshaped_keys_are_named(tmp_path):
    save_transformer(tmp_path, make_model())
    rewrite_weights(tmp_path, lambda t: t.pop("model.layers.1.mlp.up_proj.weight"))
    with pytest.raises(UserError, match=r"missing key model\.layers\.1\.mlp\.up_proj\.weight"):
        load_transformer(tmp_path)

    save_transformer(tmp_path, make_model())
    rewrite_weights(tmp_path, lambda t: t.update({"model.layers.7.mlp.up_proj.weight": torch.zeros(1)}))
    with pytest.raises(UserError, match=r"unexpected key model\.layers\.7\.mlp\.up_proj\.weight"):
        load_transformer(tmp_path)

    save_transformer(tmp_path, make_model())
    rewrite_weights(tmp_path, lambda t: t.update({"model.norm.weight": torch.ones(31)}))
    with pytest.raises(UserError, match=r"model\.norm\.weight has shape \(31,\), the config expects \(32,\)"):
        load_transformer(tmp_path)


def test_hf_qk_norm_rows_must_be_one_or_heads(tmp_path):
    state = make_model(TransformerConfig(**{**TINY.to_dict(), "qk_norm_shape": "heads"})).state_dict()
    state = {k: (v[:2].clone() if "_norm." in k and "self_attn" in k else v) for k, v in state.items()}
    save_folder(tmp_path, hf_config_dict(TINY), state)
    with pytest.raises(UserError, match=r"q_norm\.weight has 2 rows; expected 1 .* or 4"):
        load_transformer(tmp_path)
