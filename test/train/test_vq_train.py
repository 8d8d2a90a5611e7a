"""doe_ros/train/vq_train.py: a real (tiny) VQ run, the EMA codebook, dead-code restarts, config errors."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from doe_ros.data.shards import write_shards
from doe_ros.errors import UserError
from doe_ros.model.config import DoeConfig
from doe_ros.model.vq import VQGAN
from doe_ros.train.distributed import DistEnv
from doe_ros.train.vq_train import Codebook, VQTrainConfig, load_vq_config, psnr, train_vq

THREADS = 1  # intra-op threads: two per process are several times slower on the shared 2-core machine


def test_a_run_saves_a_loadable_tokenizer_its_config_and_logs(vq_dir, shards):
    vq = VQGAN.from_pretrained(vq_dir)
    tiny = DoeConfig.tiny()
    assert vq.cfg == tiny.vq
    from doe_ros.data.shards import ShardDataset
    from doe_ros.train.data import fitted_images

    imgs = fitted_images(ShardDataset(shards["train"]), np.arange(3), tiny.image_width, tiny.image_height)
    assert tuple(vq.encode(imgs).shape) == (3, *tiny.grid)
    saved = VQTrainConfig.from_dict(json.loads((vq_dir / "vq_train_config.json").read_text()))
    assert saved.model == "tiny" and saved.steps == 2 and saved.codebook == "ema"
    rows = list(csv.DictReader((vq_dir / "vq_log.csv").open()))
    assert [r["step"] for r in rows] == ["1", "2"]
    for key in ("loss", "psnr", "usage", "perplexity", "l1", "l2", "commit"):
        assert np.isfinite(float(rows[-1][key])), key
    assert 0 < float(rows[-1]["usage"]) <= 1 and float(rows[-1]["perplexity"]) >= 1
    assert (vq_dir / "vq_log.jsonl").read_text().count("\n") == 2


def _codebook_after_one_step(shards, tmp_path, mode: str, lr: float) -> torch.Tensor:
    cfg = VQTrainConfig(model="tiny", steps=1, batch_size=2, codebook=mode, lr=lr, min_lr=0.0, warmup_steps=0,
                        dead_code_steps=0, log_every=1, device="cpu", threads=THREADS)
    out = train_vq(shards["train"], tmp_path / f"{mode}-{lr}", cfg, env=DistEnv())
    return VQGAN.from_pretrained(out).quantize.embedding.weight.detach()


def test_straight_through_trains_the_codebook_by_gradient_and_ema_without(shards, tmp_path):
    init = _codebook_after_one_step(shards, tmp_path, "straight_through", 1e-12)  # ~ the data initialisation
    st = _codebook_after_one_step(shards, tmp_path, "straight_through", 1e-2)
    ema = _codebook_after_one_step(shards, tmp_path, "ema", 1e-12)
    assert (st - init).abs().max() > 1e-4   # the optimizer moved the entries (codebook loss)
    assert (ema - init).abs().max() > 1e-4  # no learning rate to speak of: the EMA moved them


def _book(mode: str, dead: int = 0) -> tuple[Codebook, torch.nn.Parameter]:
    torch.manual_seed(0)
    vq = VQGAN(DoeConfig.tiny().vq)
    cfg = VQTrainConfig(model="tiny", codebook=mode, ema_decay=0.9, ema_eps=0.0, dead_code_steps=dead)
    return Codebook(vq, cfg, DistEnv()), vq.quantize.embedding.weight


def test_ema_codebook_moves_each_entry_to_the_average_of_its_latents():
    book, emb = _book("ema")
    d = emb.shape[1]
    book.cluster_size.fill_(1.0)
    book.embed_avg.copy_(emb.detach())
    start = emb.detach().clone()
    z = torch.stack([torch.full((d,), 2.0), torch.full((d,), 4.0)])
    codes = torch.tensor([5, 5])
    book.update(z, codes, step=0, rng=torch.Generator().manual_seed(0))
    # cluster 5: size 0.9 * 1 + 0.1 * 2 = 1.1, sum 0.9 * e5 + 0.1 * (2 + 4); the others shrink size and sum
    # alike, so they keep their entries (eps = 0: no Laplace smoothing)
    want5 = (0.9 * start[5] + 0.1 * 6.0) / 1.1
    torch.testing.assert_close(emb[5], want5)
    torch.testing.assert_close(emb[0], start[0])
    assert int(book.last_used[5]) == 0


def test_dead_codes_are_reseeded_from_recent_encoder_outputs():
    book, emb = _book("straight_through", dead=2)
    z = torch.randn(6, emb.shape[1])
    rng = torch.Generator().manual_seed(0)
    codes = torch.tensor([1, 1, 2, 2, 3, 3])
    assert book.update(z, codes, step=0, rng=rng) == 0
    assert book.update(z, codes, step=1, rng=rng) == 0
    restarted = book.update(z, codes, step=2, rng=rng)
    assert restarted == emb.shape[0] - 3  # every code but 1, 2, 3 went unused for 2 steps
    for row in emb[0], emb[4], emb[-1]:
        assert torch.isclose(row[None], z).all(dim=1).any()  # each new entry is one of the recent latents
    assert int(book.last_used[0]) == 2
    usage, perplexity = book.window_stats()
    assert usage == pytest.approx(3 / emb.shape[0]) and perplexity == pytest.approx(3.0)


def test_psnr_of_identical_and_offset_images():
    x = torch.zeros(1, 3, 4, 4)
    assert psnr(x + 0.1, x) == pytest.approx(10 * np.log10(4 / 0.01))
    assert psnr(x, x) > 90


def test_unknown_config_key_and_empty_data_are_clear_errors(tmp_path):
    with pytest.raises(UserError, match="unknown key.*'codebok'"):
        VQTrainConfig.from_dict({"codebok": "ema"})
    (tmp_path / "vq.json").write_text('{"stepz": 3}')
    with pytest.raises(UserError, match="stepz"):
        load_vq_config(tmp_path / "vq.json")
    with pytest.raises(UserError, match="codebook 'kmeans'"):
        VQTrainConfig(codebook="kmeans")
    write_shards([], tmp_path / "empty")
    with pytest.raises(UserError, match="holds no episodes"):
        train_vq(tmp_path / "empty", tmp_path / "out", VQTrainConfig(model="tiny", device="cpu"), env=DistEnv())
