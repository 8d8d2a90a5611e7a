"""Numerical parity of DoeTransformer with transformers' ChameleonForConditionalGeneration.

A tiny random HF Chameleon is saved with `save_pretrained` and loaded through `load_transformer`.
HF's forward sets the logits of image tokens (vocabulary_map names starting with IMGIMG) to finfo.min
("disallow image tokens"); our transformer returns raw logits and leaves such constraints to decode.py.
So logits are compared on the other columns (and HF's masked columns are checked to be exactly that),
and our greedy loop suppresses the same ids, which is what HF's generate effectively does.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from doe_ros.model.checkpoint import INDEX_FILE, load_transformer

transformers = pytest.importorskip("transformers")

VOCAB = 300
IMAGE_IDS = list(range(10, 18))
VOCAB_MAP = {"<image>": 5, **{f"IMGIMG{chr(ord('A') + i)}Z": tok for i, tok in enumerate(IMAGE_IDS)}}
TOL = 1e-4


def hf_model(num_kv_heads: int = 4, swin_norm: bool = False, shared_qk_norm: bool = False):
    """A tiny random HF Chameleon; every parameter randomised so norm placement and qk-norm rows matter."""
    cfg = transformers.ChameleonConfig(
        vocab_size=VOCAB,
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=num_kv_heads,
        max_position_embeddings=256,
        swin_norm=swin_norm,
        vocabulary_map=VOCAB_MAP,
        vq_config=dict(
            embed_dim=32, num_embeddings=16, latent_channels=32, resolution=32,
            base_channels=32, channel_multiplier=[1, 2], num_res_blocks=1,
        ),
        pad_token_id=1,
    )
    torch.manual_seed(0)
    model = transformers.ChameleonForConditionalGeneration(cfg).eval()
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "vqmodel" in name:
                continue
            p.copy_(torch.randn_like(p) * (0.2 if p.dim() > 1 and "norm" not in name else 0.5))
            if name.endswith("norm.weight"):
                p.add_(1.0)
            if shared_qk_norm and ("q_norm" in name or "k_norm" in name):
                p.copy_(p[:1].expand_as(p))  # Lumina/Doe: one row shared by all heads
    model.generation_config.eos_token_id = None  # generate exactly 64 tokens, never stop early
    return model


def to_single_row_qk_norm(folder: Path) -> None:
    """Rewrite every safetensors file of a save_pretrained folder to the Lumina [1, head_dim] qk-norm form."""
    for file in folder.glob("*.safetensors"):
        tensors = load_file(file)
        tensors = {
            k: (v[:1].clone() if ("q_norm" in k or "k_norm" in k) else v)
            for k, v in tensors.items()
            if not k.startswith("model.vqmodel.")  # Doe/Lumina checkpoints carry no VQ weights
        }
        save_file(tensors, file, metadata={"format": "pt"})


def random_ids(batch: int, length: int) -> torch.Tensor:
    """Ids outside the specials; image ids included (their logits are masked by HF, inputs are fine)."""
    return torch.randint(3, VOCAB, (batch, length), generator=torch.Generator().manual_seed(5))


def assert_logits_match(hf, ours, ids: torch.Tensor) -> float:
    """Compare full-forward logits on non-image columns; return the max abs error."""
    with torch.no_grad():
        ref = hf(ids).logits
        got = ours(ids)
    keep = torch.ones(VOCAB, dtype=torch.bool)
    keep[IMAGE_IDS] = False
    assert (ref[..., ~keep] == torch.finfo(ref.dtype).min).all()
    err = (ref[..., keep] - got[..., keep]).abs().max().item()
    assert err < TOL, f"max abs logit error {err}"
    return err


@torch.inference_mode()
def greedy(model, prompt: torch.Tensor, n: int) -> torch.Tensor:
    """Our KV-cache greedy decoder, suppressing the image ids HF's forward disallows."""
    cache = model.new_cache(batch=prompt.shape[0], max_tokens=prompt.shape[1] + n)
    logits = model.prefill(prompt, cache)
    out = []
    for _ in range(n):
        logits[:, IMAGE_IDS] = float("-inf")
        token = logits.argmax(-1)
        out.append(token)
        logits = model.step(token, cache)
    return torch.stack(out, dim=1)


def test_hf_heads_qk_norm_parity_and_greedy(tmp_path):
    hf = hf_model()
    hf.save_pretrained(tmp_path)
    ours, cfg = load_transformer(tmp_path)
    assert cfg.qk_norm_shape == "heads" and cfg.num_hidden_layers == 2
    assert_logits_match(hf, ours, random_ids(2, 48))
    prompt = random_ids(1, 12)
    with torch.no_grad():
        ref = hf.generate(prompt, max_new_tokens=64, do_sample=False, use_cache=True)[:, prompt.shape[1] :]
    assert ref.shape[1] == 64
    assert torch.equal(greedy(ours, prompt, 64), ref)


def test_lumina_single_row_qk_norm_sharded_without_vq(tmp_path):
    hf = hf_model(shared_qk_norm=True)
    hf.save_pretrained(tmp_path, max_shard_size="40KB")
    assert (tmp_path / INDEX_FILE).is_file() and len(list(tmp_path.glob("*.safetensors"))) > 1
    to_single_row_qk_norm(tmp_path)
    index = json.loads((tmp_path / INDEX_FILE).read_text())
    index["weight_map"] = {k: v for k, v in index["weight_map"].items() if not k.startswith("model.vqmodel.")}
    (tmp_path / INDEX_FILE).write_text(json.dumps(index))
    ours, cfg = load_transformer(tmp_path)
    assert cfg.qk_norm_shape == "single"
    assert tuple(ours.model.layers[0].self_attn.q_norm.weight.shape) == (1, 16)
    assert_logits_match(hf, ours, random_ids(2, 40))


@pytest.mark.parametrize("num_kv_heads,swin_norm", [(2, False), (4, True)])
def test_gqa_and_swin_norm_parity(tmp_path, num_kv_heads, swin_norm):
    hf = hf_model(num_kv_heads=num_kv_heads, swin_norm=swin_norm)
    hf.save_pretrained(tmp_path)
    ours, cfg = load_transformer(tmp_path)
    assert (cfg.kv_heads, cfg.swin_norm) == (num_kv_heads, swin_norm)
    assert_logits_match(hf, ours, random_ids(1, 32))
    prompt = random_ids(1, 8)
    with torch.no_grad():
        ref = hf.generate(prompt, max_new_tokens=16, do_sample=False, use_cache=True)[:, prompt.shape[1] :]
    assert torch.equal(greedy(ours, prompt, 16), ref)
