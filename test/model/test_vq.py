"""VQGAN image tokenizer: taming layout, Meta checkpoint loading, HF parity, safetensors (doe_ros/model/vq.py)."""

import argparse

import numpy as np
import pytest
import torch
import yaml

from doe_ros.errors import UserError
from doe_ros.model.vq import VQGAN, VQConfig

TINY = VQConfig(ch=32, ch_mult=(1, 2), num_res_blocks=1, z_channels=32, embed_dim=16, n_embed=64,
                attn_resolutions=(16,), resolution=32)


def _taming_keys(cfg: VQConfig) -> set[str]:
    """Parameter names of taming's VQModel for `cfg`, written out from its construction rules."""
    keys: set[str] = set()

    def wb(p):
        keys.update({f"{p}.weight", f"{p}.bias"})

    def res(p, cin, cout):
        for n in ("norm1", "conv1", "norm2", "conv2"):
            wb(f"{p}.{n}")
        if cin != cout:
            wb(f"{p}.nin_shortcut")

    def attn(p):
        for n in ("norm", "q", "k", "v", "proj_out"):
            wb(f"{p}.{n}")

    n, ch = len(cfg.ch_mult), cfg.ch
    wb("encoder.conv_in")
    r = cfg.resolution
    c = ch
    for i, m in enumerate(cfg.ch_mult):
        for j in range(cfg.num_res_blocks):
            res(f"encoder.down.{i}.block.{j}", c, ch * m)
            c = ch * m
            if r in cfg.attn_resolutions:
                attn(f"encoder.down.{i}.attn.{j}")
        if i != n - 1:
            wb(f"encoder.down.{i}.downsample.conv")
            r //= 2
    for side in ("encoder", "decoder"):
        res(f"{side}.mid.block_1", c, c)
        attn(f"{side}.mid.attn_1")
        res(f"{side}.mid.block_2", c, c)
        wb(f"{side}.norm_out")
        wb(f"{side}.conv_out")
    wb("decoder.conv_in")
    for i in reversed(range(n)):
        for j in range(cfg.num_res_blocks + 1):
            res(f"decoder.up.{i}.block.{j}", c, ch * cfg.ch_mult[i])
            c = ch * cfg.ch_mult[i]
            if r in cfg.attn_resolutions:
                attn(f"decoder.up.{i}.attn.{j}")
        if i != 0:
            wb(f"decoder.up.{i}.upsample.conv")
            r *= 2
    wb("quant_conv")
    wb("post_quant_conv")
    keys.add("quantize.embedding.weight")
    return keys


def _random_state_dict(cfg: VQConfig, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random weights with taming names and shapes (what a Meta checkpoint of this size would hold)."""
    g = torch.Generator().manual_seed(seed)
    shapes = {k: v.shape for k, v in VQGAN(cfg).state_dict().items()}
    sd = {}
    for k, s in shapes.items():
        t = torch.randn(s, generator=g)
        sd[k] = t * 0.1 + (1.0 if ".norm" in k and k.endswith(".weight") else 0.0)  # GroupNorm scales near 1
    sd["quantize.embedding.weight"] = torch.randn(shapes["quantize.embedding.weight"], generator=g)
    return sd


def _write_meta(tmp_path, cfg: VQConfig, sd: dict, extra: dict | None = None):
    """Meta's structure: vqgan.ckpt = {"state_dict": ...}, vqgan.yaml = model.params.{embed_dim, n_embed, ddconfig}."""
    ckpt, yml = tmp_path / "vqgan.ckpt", tmp_path / "vqgan.yaml"
    torch.save({"state_dict": sd, **(extra or {})}, ckpt)
    dd = {"double_z": False, "z_channels": cfg.z_channels, "resolution": cfg.resolution, "in_channels": 3,
          "out_ch": 3, "ch": cfg.ch, "ch_mult": list(cfg.ch_mult), "num_res_blocks": cfg.num_res_blocks,
          "attn_resolutions": list(cfg.attn_resolutions), "dropout": 0.0}
    doc = {"model": {"target": "taming.models.vqgan.VQModel",
                     "params": {"embed_dim": cfg.embed_dim, "n_embed": cfg.n_embed, "ddconfig": dd,
                                "lossconfig": {"target": "torch.nn.Identity"}}}}
    yml.write_text(yaml.safe_dump(doc))
    return ckpt, yml


@pytest.fixture(scope="module")
def meta_files(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("meta")
    sd = _random_state_dict(TINY)
    return (*_write_meta(tmp, TINY, {**sd, "loss.discriminator.main.0.weight": torch.zeros(2)}), sd)


@pytest.fixture(scope="module")
def model(meta_files):
    torch.manual_seed(0)
    ckpt, yml, _ = meta_files
    return VQGAN.from_chameleon(ckpt, yml)


def _images(b=2, h=32, w=48, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (b, h, w, 3), dtype=np.uint8)


def test_taming_names():
    assert set(VQGAN(TINY).state_dict()) == _taming_keys(TINY)
    cham = set(VQGAN(VQConfig(ch=32, ch_mult=(1, 1, 2), num_res_blocks=2, attn_resolutions=(8,),
                              resolution=32)).state_dict())
    assert "decoder.up.2.upsample.conv.weight" in cham and "decoder.up.0.upsample.conv.weight" not in cham
    assert "decoder.up.0.block.2.nin_shortcut.weight" not in cham and "decoder.up.1.block.0.nin_shortcut.weight" in cham
    assert "encoder.down.2.attn.1.proj_out.weight" in cham and "decoder.up.2.attn.2.q.weight" in cham


def test_presets():
    c = VQConfig.chameleon()
    assert (c.ch, c.ch_mult, c.z_channels, c.embed_dim, c.n_embed) == (128, (1, 1, 2, 2, 4), 256, 256, 8192)
    assert c.downsample == 16
    b = VQConfig.builtin()
    assert b.downsample == 8 and b.n_embed == 1024
    assert VQGAN(b).code_grid(72, 128) == (9, 16)
    assert VQConfig.from_dict(b.to_dict()) == b
    with pytest.raises(ValueError, match="GroupNorm"):
        VQConfig(ch=48)


def test_meta_checkpoint_loads(model, meta_files):
    _, _, sd = meta_files
    assert model.cfg == TINY
    own = model.state_dict()
    assert all(torch.equal(own[k], v) for k, v in sd.items())


def test_codes_match_transformers(model):
    from transformers import ChameleonVQVAE, ChameleonVQVAEConfig

    hf_cfg = ChameleonVQVAEConfig(embed_dim=TINY.embed_dim, num_embeddings=TINY.n_embed, double_latent=False,
                                  latent_channels=TINY.z_channels, resolution=TINY.resolution, in_channels=3,
                                  base_channels=TINY.ch, channel_multiplier=list(TINY.ch_mult),
                                  num_res_blocks=TINY.num_res_blocks, attn_resolutions=list(TINY.attn_resolutions),
                                  dropout=0.0, attn_type="vanilla")
    hf = ChameleonVQVAE(hf_cfg).eval()
    hf.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("decoder.")}, strict=True)
    imgs = _images(3, 32, 48, seed=1)
    ours = model.encode(imgs)
    x = torch.from_numpy(imgs).permute(0, 3, 1, 2).float() / 127.5 - 1.0
    with torch.no_grad():
        out = hf.encode(x)
        latent = hf.quant_conv(out.last_hidden_state)
    assert ours.shape == (3, 16, 24) and ours.dtype == torch.long
    assert len(torch.unique(ours)) > 8  # a meaningful comparison, not all one code
    assert torch.equal(ours.reshape(-1), out.image_tokens.reshape(-1))
    with torch.no_grad():
        assert (model.encode_latent(x) - latent).abs().max().item() < 1e-5


def test_decode_shapes_and_batching(model):
    imgs = _images(2)
    codes = model.encode(imgs)
    assert torch.equal(model.encode(imgs[1]), codes[1])  # unbatched == batched row
    assert torch.equal(model.encode(torch.from_numpy(imgs)), codes)
    rec = model.decode(codes)
    assert rec.shape == (2, 32, 48, 3) and rec.dtype == np.uint8
    one = model.decode(codes[0])
    assert one.shape == (32, 48, 3)
    # conv kernels differ with batch size: pixels may round to a neighbouring uint8 value, never further
    assert np.abs(one.astype(int) - rec[0]).max() <= 1
    assert np.array_equal(model.decode(codes.numpy()), rec)


def test_forward_straight_through(model):
    model.train()
    try:
        x = torch.from_numpy(_images(1)).permute(0, 3, 1, 2).float() / 127.5 - 1.0
        x.requires_grad_(True)
        recon, cb, commit, codes = model(x)
        assert recon.shape == x.shape and codes.shape == (1, 16, 24)
        assert cb.item() > 0 and abs(cb.item() - commit.item()) < 1e-6  # same distance, different gradient paths
        (recon.square().mean() + cb + 0.25 * commit).backward()
        assert model.encoder.conv_in.weight.grad.abs().sum() > 0  # gradient reaches the encoder (straight-through)
        assert model.quantize.embedding.weight.grad.abs().sum() > 0
    finally:
        model.zero_grad(set_to_none=True)
        model.eval()


def test_input_validation(model):
    with pytest.raises(ValueError, match="expected dtype uint8, got float32"):
        model.encode(np.zeros((32, 48, 3), np.float32))
    with pytest.raises(ValueError, match=r"expected shape \(H, W, 3\) or \(B, H, W, 3\), got \(32, 48\)"):
        model.encode(np.zeros((32, 48), np.uint8))
    with pytest.raises(ValueError, match="divisible by 2, got 33x48"):
        model.encode(np.zeros((33, 48, 3), np.uint8))
    with pytest.raises(ValueError, match=r"\[0, 64\)"):
        model.decode(torch.full((2, 2), 64))


def test_pickle_only_checkpoint_refused(tmp_path):
    sd = _random_state_dict(TINY)
    ckpt, yml = _write_meta(tmp_path, TINY, sd, extra={"hparams": argparse.Namespace(lr=1e-4)})
    with pytest.raises(UserError, match=r"refused, it is not loadable with torch.load\(weights_only=True\): "
                                         r"it pickles argparse.Namespace"):
        VQGAN.from_chameleon(ckpt, yml)
    ckpt.write_bytes(b"not a checkpoint at all")
    with pytest.raises(UserError, match="not a readable torch checkpoint"):
        VQGAN.from_chameleon(ckpt, yml)


def test_missing_key_and_shape_mismatch_named(tmp_path):
    sd = _random_state_dict(TINY)
    del sd["decoder.conv_out.bias"]
    sd["quant_conv.weight"] = torch.zeros(16, 32, 3, 3)
    sd["encoder.extra.weight"] = torch.zeros(1)
    ckpt, yml = _write_meta(tmp_path, TINY, sd)
    with pytest.raises(UserError) as e:
        VQGAN.from_chameleon(ckpt, yml)
    msg = str(e.value)
    assert "missing keys decoder.conv_out.bias" in msg
    assert "unexpected keys encoder.extra.weight" in msg
    assert "quant_conv.weight: checkpoint (16, 32, 3, 3), model (16, 32, 1, 1)" in msg


def test_bad_yaml_and_missing_files(tmp_path, meta_files):
    ckpt, _, _ = meta_files
    bad = tmp_path / "bad.yaml"
    bad.write_text("model: {params: {embed_dim: 4}}\n")
    with pytest.raises(UserError, match="model.params"):
        VQGAN.from_chameleon(ckpt, bad)
    with pytest.raises(UserError, match="not found"):
        VQGAN.from_chameleon(tmp_path / "nope.ckpt", meta_files[1])


def test_save_from_pretrained_exact(model, tmp_path):
    model.save_pretrained(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["vq.safetensors", "vq_config.json"]
    back = VQGAN.from_pretrained(tmp_path)
    a, b = model.state_dict(), back.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    imgs = _images(1)
    assert torch.equal(back.encode(imgs), model.encode(imgs))
    with pytest.raises(UserError, match="missing vq_config.json"):
        VQGAN.from_pretrained(tmp_path / "empty")
