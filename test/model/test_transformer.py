"""Tests of doe_ros/model/transformer.py and kv_cache.py on a tiny random decoder."""

from __future__ import annotations

import pytest
import torch

from doe_ros.errors import UserError
from doe_ros.model.transformer import DoeTransformer, TransformerConfig

TINY = TransformerConfig(
    vocab_size=97,
    hidden_size=32,
    intermediate_size=64,
    num_hidden_layers=2,
    num_attention_heads=4,
    max_position_embeddings=16,  # small on purpose: RoPE table and cache must grow past it
)


def make_model(config: TransformerConfig = TINY, seed: int = 0) -> DoeTransformer:
    """A tiny model with every parameter randomised (norms too, so their placement matters)."""
    torch.manual_seed(seed)
    model = DoeTransformer(config).eval()
    with torch.no_grad():
        for name, p in model.named_parameters():
            p.add_(torch.randn_like(p) * (0.3 if "norm" in name else 0.05))
    return model


def ids(batch: int, length: int, seed: int = 1) -> torch.Tensor:
    """Random token ids."""
    return torch.randint(0, TINY.vocab_size, (batch, length), generator=torch.Generator().manual_seed(seed))


def test_config_round_trip_and_validation():
    cfg = TransformerConfig(num_key_value_heads=1, swin_norm=True)
    assert TransformerConfig.from_dict(cfg.to_dict()) == cfg
    assert TransformerConfig.from_dict({}) == TransformerConfig()
    with pytest.raises(UserError, match="bogus"):
        TransformerConfig.from_dict({"bogus": 1})
    with pytest.raises(ValueError, match="qk_norm_shape"):
        TransformerConfig(qk_norm_shape="rows")
    with pytest.raises(ValueError, match="divisible"):
        TransformerConfig(hidden_size=30, num_attention_heads=4)
    with pytest.raises(ValueError, match=">= 1"):
        TransformerConfig(num_hidden_layers=0)


def test_from_hf_config_reads_both_rope_spellings():
    base = dict(vocab_size=300, hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4)
    old = TransformerConfig.from_hf_config({**base, "rope_theta": 5e5})
    new = TransformerConfig.from_hf_config({**base, "rope_parameters": {"rope_type": "default", "rope_theta": 5e5}})
    assert old.rope_theta == new.rope_theta == 5e5
    assert old.qk_norm_shape == "heads"
    with pytest.raises(UserError, match="hidden_size"):
        TransformerConfig.from_hf_config({"vocab_size": 3})


def test_parameter_names_match_hf_layout():
    names = set(dict(make_model().named_parameters()))
    for key in (
        "model.embed_tokens.weight",
        "model.layers.1.self_attn.q_proj.weight",
        "model.layers.1.self_attn.q_norm.bias",
        "model.layers.0.self_attn.k_norm.weight",
        "model.layers.0.mlp.down_proj.weight",
        "model.layers.0.input_layernorm.weight",
        "model.layers.0.post_attention_layernorm.weight",
        "model.norm.weight",
        "lm_head.weight",
    ):
        assert key in names
    sd = make_model().state_dict()
    assert tuple(sd["model.layers.0.self_attn.q_norm.weight"].shape) == (1, 8)
    heads = DoeTransformer(TransformerConfig(**{**TINY.to_dict(), "qk_norm_shape": "heads"})).state_dict()
    assert tuple(heads["model.layers.0.self_attn.q_norm.weight"].shape) == (4, 8)
    assert set(sd) == names  # no persistent buffers: the RoPE table is not checkpoint state


def test_no_decay_names():
    model = make_model(TransformerConfig(**{**TINY.to_dict(), "attention_bias": True}))
    no_decay = set(model.no_decay_parameter_names())
    assert "model.embed_tokens.weight" in no_decay
    assert "model.layers.0.self_attn.q_norm.weight" in no_decay  # 2-D but a norm
    assert "model.layers.0.self_attn.q_proj.bias" in no_decay
    assert "model.norm.weight" in no_decay
    assert "model.layers.0.self_attn.q_proj.weight" not in no_decay
    assert "lm_head.weight" not in no_decay


def test_causality():
    model = make_model()
    x = ids(1, 12)
    y = x.clone()
    y[0, 8:] = (y[0, 8:] + 1) % TINY.vocab_size
    with torch.no_grad():
        a, b = model(x), model(y)
    torch.testing.assert_close(a[:, :8], b[:, :8])
    assert not torch.allclose(a[:, 8:], b[:, 8:])


@pytest.mark.parametrize(
    "overrides",
    [{}, {"num_key_value_heads": 2}, {"swin_norm": True}, {"qk_norm_shape": "heads", "attention_bias": True}],
)
def test_prefill_plus_steps_equals_full_forward(overrides):
    model = make_model(TransformerConfig(**{**TINY.to_dict(), **overrides}))
    x = ids(2, 30)  # longer than max_position_embeddings and the cache's initial capacity
    with torch.no_grad():
        full = model(x)
    cache = model.new_cache(batch=2, max_tokens=4)
    first = model.prefill(x[:, :7], cache)
    second = model.prefill(x[:, 7:19], cache)  # a chunk after cached tokens uses the offset mask
    steps = torch.stack([model.step(x[:, t], cache) for t in range(19, 30)], dim=1)
    assert cache.length == cache.position == 30 and cache.capacity >= 30
    torch.testing.assert_close(first, full[:, 6], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(second, full[:, 18], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(steps, full[:, 19:], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("fused", [False, True])
@pytest.mark.parametrize("overrides", [{}, {"num_key_value_heads": 2, "qk_norm_shape": "heads"}])
def test_forward_rows_equals_each_row_in_its_own_cache(overrides, fused):
    """Rows of one pass in caches of different lengths (CFG's two branches) give what separate passes give:
    logits, cached keys and values, and the caches' lengths and positions; chunks of 1 and 3 tokens."""
    model = make_model(TransformerConfig(**{**TINY.to_dict(), **overrides}))
    if fused:
        model.set_decode_layout()

    def caches():
        long, short = model.new_cache(max_tokens=8), model.new_cache(max_tokens=8)
        model(ids(1, 11, seed=3), long)
        model(ids(1, 2, seed=4), short)
        return long, short

    with torch.no_grad():
        sep = caches()
        joint = caches()
        for n, seed in ((1, 5), (3, 6), (1, 7)):
            x = ids(1, n, seed=seed)
            want = torch.cat([model(x, c) for c in sep])
            got = model.forward_rows(x.repeat(2, 1), joint)
            torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
        for a, b in zip(sep, joint):
            assert (a.length, a.position) == (b.length, b.position)
            for layer in range(TINY.num_hidden_layers):
                torch.testing.assert_close(b.keys[layer][:, :, :b.length], a.keys[layer][:, :, :a.length])
                torch.testing.assert_close(b.values[layer][:, :, :b.length], a.values[layer][:, :, :a.length])
        with pytest.raises(ValueError, match="2 rows need 2 caches"):
            model.forward_rows(ids(2, 1), joint[:1])


def test_chunk_with_cache_returns_all_positions():
    model = make_model()
    x = ids(1, 20)
    with torch.no_grad():
        full = model(x)
        cache = model.new_cache()
        model(x[:, :5], cache)
        chunk = model(x[:, 5:], cache)
    torch.testing.assert_close(chunk, full[:, 5:], atol=1e-5, rtol=1e-5)


def test_fork_is_independent():
    model = make_model()
    x = ids(1, 10)
    cache = model.new_cache()
    model.prefill(x, cache)
    probe = torch.tensor([3])
    before = model.step(probe, cache.fork())
    fork = cache.fork()
    model.prefill(ids(1, 6, seed=7), fork)
    fork.trim_front(4)
    model.step(torch.tensor([5]), fork)
    assert (fork.length, fork.position) == (13, 17)
    assert (cache.length, cache.position) == (10, 10)
    after = model.step(probe, cache)
    torch.testing.assert_close(after, before, atol=0, rtol=0)


def test_trim_front_keeps_relative_positions():
    # one layer: its cached K/V depend only on token and position, so a trimmed cache must equal a
    # fresh run over the kept tokens (deeper layers' K/V also carry the dropped context)
    model = make_model(TransformerConfig(**{**TINY.to_dict(), "num_hidden_layers": 1}))
    x = ids(1, 24)
    cache = model.new_cache()
    model.prefill(x[:, :16], cache)
    cache.trim_front(10)
    assert (cache.length, cache.position) == (6, 16)
    logits = model.prefill(x[:, 16:], cache)
    assert torch.isfinite(logits).all()
    assert (cache.length, cache.position) == (14, 24)
    # RoPE is relative: the trimmed cache equals a fresh run over the last 14 tokens at any offset
    with torch.no_grad():
        fresh = model(x[:, 10:], positions=torch.arange(10, 24))
        shifted = model(x[:, 10:])
    torch.testing.assert_close(logits, fresh[:, -1], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(logits, shifted[:, -1], atol=1e-4, rtol=1e-4)
    with pytest.raises(ValueError, match="trim_front"):
        cache.trim_front(15)


@pytest.mark.parametrize("length, n", [(40, 10), (40, 3), (40, 39), (7, 7), (30, 20)])
def test_trim_front_moves_the_kept_slots_exactly(length, n):
    """trim_front in blocks of n slots (a long trim) or through one copy (a short one), held slots only."""
    from doe_ros.model.kv_cache import KVCache

    cache = KVCache(TINY, max_tokens=64)
    g = torch.Generator().manual_seed(length + n)
    for layer in range(TINY.num_hidden_layers):
        cache.write(layer, 0, torch.randn(1, TINY.kv_heads, length, TINY.head_dim, generator=g),
                    torch.randn(1, TINY.kv_heads, length, TINY.head_dim, generator=g))
    cache.advance(length)
    want = [(k[:, :, n:length].clone(), v[:, :, n:length].clone()) for k, v in zip(cache.keys, cache.values)]
    cache.trim_front(n)
    assert (cache.length, cache.position) == (length - n, length)
    for (k, v), (wk, wv) in zip(zip(cache.keys, cache.values), want):
        assert torch.equal(k[:, :, : length - n], wk) and torch.equal(v[:, :, : length - n], wv)


def test_truncate_rolls_back_exactly():
    model = make_model()
    x = ids(1, 12)
    cache = model.new_cache()
    model.prefill(x[:, :8], cache)
    expected = model.step(torch.tensor([9]), cache.fork())
    model.prefill(ids(1, 5, seed=3), cache)  # speculative tokens, then rejected
    cache.truncate(8)
    assert (cache.length, cache.position) == (8, 8)
    torch.testing.assert_close(model.step(torch.tensor([9]), cache), expected, atol=0, rtol=0)
    with pytest.raises(ValueError, match="truncate"):
        cache.truncate(20)


def test_positions_override_and_inputs_embeds():
    model = make_model()
    x = ids(2, 9)
    with torch.no_grad():
        base = model(x)
        emb = model(None, inputs_embeds=model.model.embed_tokens(x))
        explicit = model(x, positions=torch.arange(9).expand(2, 9))
        moved = model(x, positions=torch.arange(0, 18, 2))  # a uniform shift would change nothing
    torch.testing.assert_close(emb, base)
    torch.testing.assert_close(explicit, base)
    assert not torch.allclose(moved[:, 1:], base[:, 1:], atol=1e-4)
    cache = model.new_cache(batch=2)
    model(x, cache, positions=torch.arange(40, 49))
    assert (cache.length, cache.position) == (9, 49)


def test_batch_mismatch_is_an_error():
    model = make_model()
    with pytest.raises(ValueError, match="batch"):
        model.prefill(ids(2, 3), model.new_cache(batch=1))


def test_training_backward_with_dropout():
    model = make_model(TransformerConfig(**{**TINY.to_dict(), "dropout": 0.1})).train()
    x = ids(2, 12)
    loss = torch.nn.functional.cross_entropy(model(x[:, :-1]).flatten(0, 1), x[:, 1:].flatten())
    loss.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())


def test_trim_front_deep_model_keeps_decoding():
    model = make_model()
    cache = model.new_cache(max_tokens=8)
    for frame in range(5):  # sliding window of 2 frames x 6 tokens
        model.prefill(ids(1, 6, seed=frame), cache)
        if cache.length > 12:
            cache.trim_front(6)
        logits = model.step(torch.tensor([1]), cache)
        assert torch.isfinite(logits).all()
        cache.truncate(cache.length - 1)
    assert (cache.length, cache.position) == (12, 30)


@pytest.mark.parametrize("overrides", [{}, {"num_key_value_heads": 2, "attention_bias": True, "mlp_bias": True}])
def test_decode_layout_keeps_values_and_follows_updates(overrides):
    model = make_model(TransformerConfig(**{**TINY.to_dict(), **overrides}))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    x = ids(2, 20)
    with torch.no_grad():
        ref = model(x)
    model.set_decode_layout()
    attn = model.model.layers[0].self_attn
    assert attn.fused is not None and attn.fused.valid()
    assert not model.lm_head.weight.is_contiguous()
    after = model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    with torch.no_grad():
        torch.testing.assert_close(model(x), ref, atol=1e-5, rtol=1e-5)
    cache = model.new_cache(batch=2)
    model.prefill(x[:, :15], cache)
    steps = torch.stack([model.step(x[:, t], cache) for t in range(15, 20)], dim=1)
    torch.testing.assert_close(steps, ref[:, 15:], atol=1e-5, rtol=1e-5)

    # an in-place update of one member (optimizer step, load_state_dict) is seen by the fused matmul
    with torch.no_grad():
        attn.k_proj.weight.mul_(-1.0)
        changed = model(x)
        model.set_decode_layout(False)
        assert attn.fused is None and attn.k_proj.weight.is_contiguous()
        torch.testing.assert_close(model(x), changed, atol=1e-5, rtol=1e-5)


def test_decode_layout_falls_back_after_to_and_trains():
    model = make_model().set_decode_layout()
    x = ids(1, 10)
    with torch.no_grad():
        ref = model(x)
    model.to(torch.float64)  # replaces every parameter: the fused views are stale now
    assert not model.model.layers[0].mlp.fused.valid()
    with torch.no_grad():
        torch.testing.assert_close(model(x).float(), ref, atol=1e-5, rtol=1e-5)
    model.float().set_decode_layout().train()
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    loss = model(x[:, :-1]).logsumexp(-1).mean()
    loss.backward()
    opt.step()
    assert model.model.layers[0].mlp.fused.valid()  # in-place updates keep the views
    with torch.no_grad():
        fused = model(x)
        model.set_decode_layout(False)
        torch.testing.assert_close(model(x), fused, atol=1e-5, rtol=1e-5)


def test_prefill_dtype_runs_multi_token_passes_in_bf16_and_follows_updates():
    from doe_ros.model.transformer import PREFILL_MIN_TOKENS

    model = make_model().set_decode_layout()
    x = ids(1, 2 * PREFILL_MIN_TOKENS)
    with torch.no_grad():
        ref = model(x)
        model.set_prefill_dtype(torch.bfloat16)
        low = model(x)
        # a chunk runs in bf16: close to fp32, not equal, and the logits stay fp32
        assert low.dtype == torch.float32 and not torch.equal(low, ref)
        torch.testing.assert_close(low, ref, atol=0.05, rtol=0.05)
        # fewer tokens than PREFILL_MIN_TOKENS: the fp32 path, bit for bit
        short = x[:, : PREFILL_MIN_TOKENS - 1]
        model.set_prefill_dtype(None)
        exact = model(short)
        model.set_prefill_dtype(torch.bfloat16)
        assert torch.equal(model(short), exact)
        # an in-place update (an optimizer step) reaches the bf16 copies
        mlp = model.model.layers[1].mlp
        mlp.down_proj.weight.mul_(-1.0)
        changed = model(x)
        model.set_prefill_dtype(None)
        torch.testing.assert_close(changed, model(x), atol=0.05, rtol=0.05)
        assert (changed - low).abs().max() > 0.1
    with pytest.raises(ValueError, match="floating"):
        model.set_prefill_dtype(torch.int8)


@pytest.mark.parametrize("kv_heads, cached, chunked", [(4, 0, False), (4, 9, False), (2, 9, False), (2, 9, True),
                                                      (4, 0, True)])
def test_bf16_attention_is_sdpa_with_bf16_products(kv_heads, cached, chunked, monkeypatch):
    """The attention of bf16 passes: SDPA's result within bf16 rounding, after a cache (the chunk mask) or
    without one (causal), with grouped kv heads too, and in query chunks (a score block of 5 queries)."""
    import torch.nn.functional as F

    from doe_ros.model import transformer
    from doe_ros.model.transformer import _chunk_mask, _lowp_attention

    if chunked:
        monkeypatch.setattr(transformer, "LOWP_SCORES", 5 * 4 * (cached + 12))

    g = torch.Generator().manual_seed(0)
    T, H, D = 12, 4, 16
    q = torch.randn(1, T, H, D, generator=g)
    k, v = torch.randn(1, kv_heads, cached + T, D, generator=g), torch.randn(1, kv_heads, cached + T, D, generator=g)
    mask = _chunk_mask(cached, T, torch.float32, q.device) if cached else None
    want = F.scaled_dot_product_attention(q.transpose(1, 2), k, v, attn_mask=mask, is_causal=not cached,
                                          enable_gqa=kv_heads != H)
    got = _lowp_attention(q, k, v, mask, not cached, torch.bfloat16)
    assert got.dtype == torch.float32 and got.shape == want.shape
    torch.testing.assert_close(got, want, atol=0.03, rtol=0.03)
    assert (got - want).abs().max() > 0  # bf16 products: close, not equal
    if cached:  # the bf16 mask bf16 passes build (0 / -inf are exact in bf16): the same result, bit for bit
        assert torch.equal(_lowp_attention(q, k, v, mask.to(torch.bfloat16), False, torch.bfloat16), got)


def test_bf16_passes_take_the_bf16_attention(monkeypatch):
    from doe_ros.model import transformer
    from doe_ros.model.transformer import PREFILL_MIN_TOKENS

    calls = []
    real = transformer._lowp_attention
    monkeypatch.setattr(transformer, "_lowp_attention", lambda *a: calls.append(a[0].shape[1]) or real(*a))
    model = make_model().set_decode_layout()
    x = ids(1, 2 * PREFILL_MIN_TOKENS)
    with torch.no_grad():
        model(x)
        assert calls == []  # no prefill dtype: SDPA
        model.set_prefill_dtype(torch.bfloat16)
        cache = model.new_cache()
        model(x, cache)
        assert calls == [len(x[0])] * TINY.num_hidden_layers
        model(x[:, :1], cache)  # a decoding step is not a bf16 pass
        model(x, cache, last_only=True)  # the last layer's one query: SDPA
        assert len(calls) == 2 * TINY.num_hidden_layers - 1


def test_int8_prefill_runs_multi_token_passes_close_to_fp32_and_follows_updates():
    from doe_ros.model.transformer import PREFILL_MIN_TOKENS, QINT8, PackedInt8, qint8_available

    if not qint8_available():
        pytest.skip("torch without a CPU quantized engine")
    model = make_model(TransformerConfig(**{**TINY.to_dict(), "attention_bias": True, "mlp_bias": True}))
    x = ids(1, 2 * PREFILL_MIN_TOKENS)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("proj.bias"):
                p.normal_(0.0, 0.2)  # biases start at zero; these must reach the packed matrices
        model.set_decode_layout()
        ref = model(x)
        model.set_prefill_dtype(QINT8)
        low = model(x)
        # every linear in int8 but down_proj, whose heavy-tailed input would cost accuracy
        layer = model.model.layers[0]
        assert all(isinstance(w, PackedInt8) for w in layer.self_attn.fused.weights(QINT8)[::2])
        gate_up, _, down, _ = layer.mlp.fused.weights(QINT8)
        assert isinstance(gate_up, PackedInt8) and down is layer.mlp.down_proj.weight
        # int8 weights times int8 activations: close to fp32, not equal; the logits stay fp32
        assert low.dtype == torch.float32 and not torch.equal(low, ref)
        torch.testing.assert_close(low, ref, atol=0.05, rtol=0.05)
        short = x[:, : PREFILL_MIN_TOKENS - 1]  # a decoding pass keeps the stored weights, bit for bit
        model.set_prefill_dtype(None)
        exact = model(short)
        model.set_prefill_dtype(QINT8)
        assert torch.equal(model(short), exact)
        # an in-place update (an optimizer step) reaches the packed copies, the biases packed with them
        model.model.layers[1].mlp.down_proj.weight.mul_(-1.0)
        model.model.layers[0].self_attn.v_proj.bias.add_(0.5)
        changed = model(x)
        model.set_prefill_dtype(None)
        torch.testing.assert_close(changed, model(x), atol=0.05, rtol=0.05)
        assert (changed - low).abs().max() > 0.1


@pytest.mark.skipif(not hasattr(torch.ops.aten, "_weight_int8pack_mm"), reason="torch without the int8 kernel")
def test_int8_decode_weights_run_short_passes_close_to_fp32_and_follow_updates():
    from doe_ros.model.transformer import INT8, PREFILL_MIN_TOKENS, quantize_int8

    w = torch.randn(48, 32)
    q = quantize_int8(w)
    assert q.rows.dtype == torch.int8 and q.scales.dtype == torch.bfloat16
    # each weight within half a step of its row's scale (the int8 values absorb the scale's bf16 rounding)
    step = q.scales.float()[:, None]
    assert ((q.rows.float() * step - w).abs() <= 0.5 * step + 1e-7).all()

    model = make_model().set_decode_layout()
    prompt, steps = ids(1, 2 * PREFILL_MIN_TOKENS), ids(1, 4, seed=2)

    def decode(vocab=None) -> tuple[torch.Tensor, torch.Tensor]:
        cache = model.new_cache(max_tokens=32)
        prefilled = model(prompt, cache, last_only=True)
        return prefilled, torch.cat([model(steps[:, i : i + 1], cache, vocab=vocab) for i in range(4)], 1)

    with torch.no_grad():
        ref_prefill, ref = decode()
        model.set_decode_weights(INT8)
        prefill, low = decode()
        assert torch.equal(prefill, ref_prefill)  # a prefill never takes the int8 path
        assert low.dtype == torch.float32 and not torch.equal(low, ref)
        torch.testing.assert_close(low, ref, atol=0.05, rtol=0.05)
        _, part = decode(vocab=range(10, 40))  # the output layer's int8 rows, narrowed
        # a frame's bf16 prefill between decoding steps keeps the int8 copies (one per form, not one slot)
        fused = model.model.layers[0].mlp.fused
        held = fused.weights(INT8)[0]
        fused.weights(torch.bfloat16)
        assert fused.weights(INT8)[0] is held
        torch.testing.assert_close(part, low[..., 10:40], atol=1e-5, rtol=1e-5)
        # an in-place update (an optimizer step) reaches the int8 copies; the output layer's too
        model.model.layers[0].self_attn.o_proj.weight.mul_(-1.0)
        model.lm_head.weight.mul_(2.0)
        _, changed = decode()
        model.set_decode_weights(None)
        _, exact = decode()
        torch.testing.assert_close(changed, exact, atol=0.1, rtol=0.05)
        assert (changed - low).abs().max() > 0.1
    with pytest.raises(ValueError, match="int8"):
        model.set_decode_weights("int4")


def test_vocab_range_gives_those_logits_only():
    model = make_model().set_decode_layout()
    x = ids(2, 6)
    with torch.no_grad():
        full = model(x)
        part = model(x, vocab=range(10, 40))
    assert part.shape == (2, 6, 30)
    torch.testing.assert_close(part, full[..., 10:40], atol=1e-6, rtol=1e-6)
    with pytest.raises(ValueError, match="contiguous range"):
        model(x, vocab=range(0, TINY.vocab_size + 1))


def test_read_gives_the_logits_of_those_positions_only():
    model = make_model().set_decode_layout()
    x = ids(2, 9)
    with torch.no_grad():
        full = model(x, vocab=range(10, 40))
        part = model(x, vocab=range(10, 40), read=[7, 0, 3])
    assert part.shape == (2, 3, 30)
    torch.testing.assert_close(part, full[:, [7, 0, 3]], atol=1e-6, rtol=1e-6)
    # a (B, T) bool mask: its True positions, row-major (the labelled positions of a training batch)
    mask = torch.zeros(2, 9, dtype=torch.bool)
    mask[0, [1, 4]] = True
    mask[1, [0, 8]] = True
    with torch.no_grad():
        masked = model(x, read=mask)
        whole = model(x)
    assert masked.shape == (4, whole.shape[-1])
    torch.testing.assert_close(masked, whole[mask], atol=1e-6, rtol=1e-6)
