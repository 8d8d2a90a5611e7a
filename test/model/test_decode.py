"""Constrained decoding (doe_ros/model/decode.py) over a tiny random transformer."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from doe_ros.model.action import ActionTokenizer
from doe_ros.model.config import DoeConfig
from doe_ros.model.decode import (DRAFT_TOKENS, GREEDY, ImageGrammar, SampleSpec, TextGrammar, Trace, VocabMasks, decode_plan, feed,
                                  generate, generate_image, generate_image_drafted, generate_text, guided_scores,
                                  image_block_codes, lookup_draft, nucleus_mean_id)
from doe_ros.model.transformer import DoeTransformer, passes_in_this_thread

CFG = DoeConfig.tiny()
LAY = CFG.layout
H, W = CFG.grid
pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def model() -> DoeTransformer:
    torch.manual_seed(0)
    m = DoeTransformer(CFG.transformer).eval()
    with torch.no_grad():  # larger weights than the 0.02 init, so logits are far from uniform
        for p in m.parameters():
            if p.dim() > 1:
                p.normal_(0, 0.3)
    return m


@pytest.fixture(scope="module")
def masks() -> VocabMasks:
    return VocabMasks(LAY, CFG.transformer.vocab_size)


def _context(model, seed: int = 0, n: int = 24):
    """A cache holding BOS + some random text/image ids, and the next-token logits."""
    g = torch.Generator().manual_seed(seed)
    ids = [LAY.bos] + torch.randint(LAY.text_start, LAY.text_start + 200, (n,), generator=g).tolist() + [LAY.sep]
    cache = model.new_cache()
    return cache, feed(model, cache, ids), ids


def _check_block(block: list[int], h: int, w: int):
    assert block[:3] == [LAY.boi, LAY.size_token(h), LAY.size_token(w)]
    assert block[-2:] == [LAY.eoi, LAY.sep]
    body = torch.tensor(block[3:-2])
    assert body.numel() == h * (w + 1)
    rows = body.view(h, w + 1)
    assert bool((rows[:, -1] == LAY.img_newline).all())
    assert bool(LAY.is_image_code(rows[:, :-1]).all())


@pytest.mark.parametrize("cfg_scale", [1.0, 3.0])
def test_image_blocks_are_well_formed(model, masks, cfg_scale):
    for seed in range(2):
        cache, logits, ids = _context(model, seed)
        block, _ = generate_image(model, cache, logits, masks, H, W, 1, SampleSpec(1.0, 0), cfg_scale,
                                  torch.Generator().manual_seed(seed))
        _check_block(block, H, W)
        assert cache.length == len(ids) + len(block)  # the whole block is in the cache
        codes = image_block_codes(block, LAY)
        assert codes.shape == (H, W) and int(codes.max()) < LAY.n_image_codes


def test_forced_tokens_share_a_forward_pass_and_guidance_reads_the_right_logits(model, masks):
    # Forced tokens (BOI, sizes, newlines, EOI) are fed together with the tokens before them; the scores
    # of every sampled code must still be CFG over the conditional logits after the whole sequence so far
    # and the unconditional logits after BOI.. (one uncached forward pass each, as the reference).
    cache, _, ctx = _context(model, 4)
    prompt = [LAY.text_start + 5, LAY.text_start + 9, LAY.sep]
    trace = Trace.empty()
    block, _ = generate_image(model, cache, None, masks, H, W, 1, SampleSpec(1.0, 0), 3.0,
                              torch.Generator().manual_seed(0), trace=trace, prefix=prompt)
    _check_block(block, H, W)
    assert cache.length == len(ctx) + len(prompt) + len(block)
    with torch.no_grad():
        cond = model(torch.tensor([ctx + prompt + block]))[0]
        uncond = model(torch.tensor([block]))[0]
    sampled = [j for j, t in enumerate(block) if LAY.is_image_code(torch.tensor(t))]
    assert len(trace.scores) == len(sampled) == H * W
    for step, j in enumerate(sampled):
        want = guided_scores(cond[len(ctx) + len(prompt) + j - 1], uncond[j - 1], 3.0)
        window = trace.windows[step]  # the image codes' id range: no other logits are computed
        assert window == range(min(LAY.image_code_ids), max(LAY.image_code_ids) + 1)
        torch.testing.assert_close(trace.scores[step], want[window.start : window.stop], atol=1e-4, rtol=1e-4)


def test_sampled_image_size_follows_size_tokens(model, masks):
    cache, logits, _ = _context(model, 3)
    grammar = ImageGrammar(masks)  # h, w not given: the model picks the size tokens
    block, _ = generate(model, cache, logits, grammar, SampleSpec(1.0, 0), torch.Generator().manual_seed(0))
    h, w = block[1] - LAY.size_token_base, block[2] - LAY.size_token_base
    assert h >= 1 and w >= 1
    _check_block(block, h, w)


def test_plan_decodes_to_p_waypoints_and_reads_the_right_logits(model, masks):
    act = ActionTokenizer(CFG.action, LAY)
    cache, logits, ctx = _context(model, 1)
    mask_ids = act.mask_ids(CFG.horizon - 1)
    ids = decode_plan(model, cache, logits, masks, mask_ids)
    plan = act.decode_plan(ids)  # strict: BOA/EOA anchors and bin ranges checked
    assert plan.shape == (CFG.horizon, 3) and np.all(np.isfinite(plan))
    assert cache.length == len(ctx) + 5 + len(mask_ids) + 1
    # the same waypoints from one uncached forward pass over context + wp1 + masks + SEP: the logits at
    # positions [-27:-2] (the EOA and the first 24 masks) predict waypoints 2..6
    full = ctx + ids[:5] + mask_ids + [LAY.sep]
    with torch.no_grad():
        out = model(torch.tensor([full]))[0]
    read = out[-len(mask_ids) - 2:-2]
    for j in range(len(mask_ids)):
        slot = j % 5
        if slot in (1, 2):
            assert ids[5 + j] == int(read[j].masked_fill(~masks.xy, -1e9).argmax())
        elif slot == 3:
            assert ids[5 + j] == int(read[j].masked_fill(~masks.yaw, -1e9).argmax())
    # waypoint 1 is the constrained greedy choice at each of its positions
    n = len(ctx)
    assert ids[1] == int(out[n].masked_fill(~masks.xy, -1e9).argmax())
    assert ids[2] == int(out[n + 1].masked_fill(~masks.xy, -1e9).argmax())
    assert ids[3] == int(out[n + 2].masked_fill(~masks.yaw, -1e9).argmax())


def test_plan_after_a_prefix_equals_the_plan_after_feeding_it(model, masks):
    act = ActionTokenizer(CFG.action, LAY)
    mask_ids = act.mask_ids(CFG.horizon - 1)
    prompt = [LAY.text_start + 3, LAY.text_start + 7, LAY.sep]
    cache, _, _ = _context(model, 2)
    fed = decode_plan(model, cache, feed(model, cache, prompt), masks, mask_ids, value_mean=True)
    after_fed = cache.length
    cache, _, _ = _context(model, 2)
    assert decode_plan(model, cache, None, masks, mask_ids, value_mean=True, prefix=prompt) == fed
    assert cache.length == after_fed


def test_drafted_plan_equals_the_plain_one_and_takes_one_pass_when_the_guess_holds(model, masks):
    act = ActionTokenizer(CFG.action, LAY)
    mask_ids = act.mask_ids(CFG.horizon - 1)
    prompt = [LAY.text_start + 3, LAY.text_start + 7, LAY.sep]

    def run(draft, prefix=()):
        cache, logits, _ = _context(model, 4)
        before = passes_in_this_thread()
        ids = decode_plan(model, cache, None if prefix else logits, masks, mask_ids, value_mean=True,
                          prefix=prefix, draft=draft)
        return ids, cache, passes_in_this_thread() - before

    for prefix in ((), prompt):
        plain, plain_cache, plain_passes = run((), prefix)
        assert plain_passes == 4  # (the prompt +) BOA, x, y, then yaw + masks
        y, yaw = plain[2], plain[3]
        other_y = y + 1 if y + 1 < LAY.number_ids().stop else y - 1
        other_yaw = yaw + 1 if yaw + 1 < LAY.yaw_ids().stop else yaw - 1
        # after BOA, a right guess takes one pass; yaw missed: two; y missed: three (x + guesses + masks, y, the
        # rest), as many as without a guess
        for draft, passes in (((y, yaw), 1), ((y, other_yaw), 2), ((other_y, yaw), 3), ((other_y, other_yaw), 3)):
            ids, cache, n = run(draft, prefix)
            assert ids == plain, draft
            assert n == 1 + passes, draft
            assert cache.length == plain_cache.length and cache.position == plain_cache.position
            for got, want in zip(cache.keys + cache.values, plain_cache.keys + plain_cache.values):
                torch.testing.assert_close(got[:, :, :cache.length], want[:, :, :cache.length], atol=1e-5, rtol=1e-5)


def test_text_stops_at_sep_and_has_no_image_or_action_ids(model, masks):
    for seed in range(3):
        cache, logits, _ = _context(model, seed)
        ids, _ = generate_text(model, cache, logits, masks, SampleSpec(1.0, 0), 20,
                               torch.Generator().manual_seed(seed))
        assert ids[-1] == LAY.sep and LAY.sep not in ids[:-1] and len(ids) <= 21
        t = torch.tensor(ids)
        assert not bool(LAY.is_image_code(t).any())
        assert not bool(masks.action_only[t].any())
        assert not bool(masks.size_tokens[t].any())
    cache, logits, _ = _context(model, 0)
    ids, _ = generate_text(model, cache, logits, masks, GREEDY, 3)
    assert len(ids) <= 4 and ids[-1] == LAY.sep  # SEP forced after max_tokens


@pytest.mark.parametrize("spec", [GREEDY, SampleSpec(1.0, 8)])
def test_guided_branches_in_one_pass_give_the_same_image(model, masks, spec):
    """pair_cfg feeds each token to both CFG branches as rows of one pass: the same block as a pass each."""
    for seed in range(2):
        blocks = []
        for pair in (False, True):
            cache, logits, _ = _context(model, seed)
            block, nxt = generate(model, cache, logits, ImageGrammar(masks, H, W, 1), spec,
                                  torch.Generator().manual_seed(seed), cfg_scale=3.0, pair_cfg=pair)
            blocks.append((block, cache.length, nxt))
        assert blocks[0][0] == blocks[1][0] and blocks[0][1] == blocks[1][1]
        torch.testing.assert_close(blocks[0][2], blocks[1][2], atol=1e-4, rtol=1e-4)


def test_lookup_draft_continues_the_matching_reference():
    refs = [[1, 2, 3, 4, 5, 9], [1, 2, 7, 8, 2, 3, 6]]
    assert lookup_draft([], refs, 3) == [1, 2, 7]              # nothing yet: the newest text's start
    assert lookup_draft([1, 2], refs, 2) == [7, 8]             # both match at 2: the newest text wins
    assert lookup_draft([9, 2, 3], refs, 2) == [4, 5]          # [2, 3] at 1-2 lies nearer position 3 than 4-5
    assert lookup_draft([8, 7, 2, 3, 4], refs, 5) == [5, 9]    # the longest suffix ([2, 3, 4]) first; ends at 9
    assert lookup_draft([0, 6], refs, 4) == []                 # 6 ends its text: nothing follows
    assert lookup_draft([0, 42], refs, 4) == [] and lookup_draft([1], [], 4) == [] and lookup_draft([1], refs, 0) == []


@pytest.mark.parametrize("spec, max_tokens", [(GREEDY, 24), (SampleSpec(1.0, 0), 24), (SampleSpec(0.5, 5), 24),
                                              (SampleSpec(0.5, 5), 3)])
def test_drafted_text_is_plain_decodings_text(model, masks, spec, max_tokens):
    """Drafts change the number of passes only: the same ids, cache and next logits as plain decoding, for any
    references (its own text, so every draft is kept; random ids; a text sharing only a stretch)."""
    for seed in range(3):
        cache, logits, _ = _context(model, seed)
        passes = passes_in_this_thread()
        plain, plain_next = generate_text(model, cache, logits, masks, spec, max_tokens,
                                          torch.Generator().manual_seed(seed))
        plain_passes = passes_in_this_thread() - passes
        plain_length, plain_cache = cache.length, [k[:, :, :cache.length].clone() for k in cache.keys]
        rng = np.random.default_rng(seed)
        noise = rng.integers(LAY.text_start, LAY.text_start + 200, 30).tolist()
        for refs in ([plain], [noise], [noise[:5] + plain[3:9] + noise[5:]], [noise, plain]):
            cache, logits, _ = _context(model, seed)
            passes = passes_in_this_thread()
            ids, nxt = generate_text(model, cache, logits, masks, spec, max_tokens,
                                     torch.Generator().manual_seed(seed), drafts=refs)
            assert ids == plain
            if refs == [plain]:  # every draft kept: DRAFT_TOKENS + 1 ids a pass (plain: one), SEP perhaps alone
                assert passes_in_this_thread() - passes <= -(-plain_passes // (DRAFT_TOKENS + 1)) + 1
            assert cache.length == plain_length and cache.position == plain_length
            for k, want in zip(cache.keys, plain_cache):
                torch.testing.assert_close(k[:, :, :cache.length], want, atol=1e-4, rtol=1e-4)
            torch.testing.assert_close(nxt, plain_next, atol=1e-3, rtol=1e-3)


def test_seeded_sampling_is_reproducible(model, masks):
    def run(seed):
        cache, logits, _ = _context(model, 5)
        block, _ = generate_image(model, cache, logits, masks, H, W, 1, SampleSpec(1.0, 8), 1.0,
                                  torch.Generator().manual_seed(seed))
        return block

    assert run(7) == run(7)
    assert run(7) != run(8)


def test_cfg_changes_scores_only_inside_images(model, masks):
    # text: guidance is never applied, whatever the scale
    traces = []
    for scale in (1.0, 3.0):
        cache, logits, _ = _context(model, 2)
        tr = Trace.empty()
        generate(model, cache, logits, TextGrammar(masks, 10), GREEDY, cfg_scale=scale, trace=tr)
        traces.append(tr)
    assert len(traces[0].scores) == len(traces[1].scores)
    assert all(torch.equal(a, b) for a, b in zip(traces[0].scores, traces[1].scores))
    # image: the first code step's scores are g * (cond - uncond) + uncond, uncond = from BOI onward only
    cache, logits, ctx = _context(model, 2)
    tr = Trace.empty()
    generate_image(model, cache, logits, masks, H, W, 1, GREEDY, 3.0, trace=tr)
    assert tr.kinds and set(tr.kinds) == {"ImageGrammar"}
    assert len(tr.scores) == H * W  # only code steps are sampled; newline/EOI are forced
    c2 = model.new_cache()
    cond = feed(model, c2, ctx + [LAY.boi, LAY.size_token(H), LAY.size_token(W)]).float()
    uncond = feed(model, model.new_cache(), [LAY.boi, LAY.size_token(H), LAY.size_token(W)]).float()
    window = slice(tr.windows[0].start, tr.windows[0].stop)
    assert torch.allclose(tr.scores[0], guided_scores(cond, uncond, 3.0)[window], atol=1e-4)
    assert not torch.allclose(tr.scores[0], cond[window], atol=1e-3)
    assert guided_scores(cond, uncond, 1.0) is cond


def test_keep_prior_raises_the_kept_code_at_each_cell(model, masks):
    """The persistence prior adds keep_bias to the score of the id `keep` holds at the cell being drawn, after
    guidance: a huge bias draws the kept grid itself, bias 0 draws what no prior does (the same generator)."""
    keep_codes = torch.arange(H * W).view(H, W) % LAY.n_image_codes
    keep = LAY.codes_to_ids(keep_codes)
    blocks = {}
    for name, bias in (("none", None), ("zero", 0.0), ("huge", 1e4)):
        cache, logits, _ = _context(model, 5)
        tr = Trace.empty()
        kwargs = {} if bias is None else {"keep": keep, "keep_bias": bias}
        blocks[name], _ = generate_image(model, cache, logits, masks, H, W, 1, SampleSpec(1.0, 0), 3.0,
                                         torch.Generator().manual_seed(1), trace=tr, **kwargs)
        if name == "huge":
            first = tr.scores[0]
            assert int(first.argmax()) == int(keep[0, 0]) - tr.windows[0].start
    assert blocks["zero"] == blocks["none"]
    assert torch.equal(image_block_codes(blocks["huge"], LAY), keep_codes)
    assert not torch.equal(image_block_codes(blocks["none"], LAY), keep_codes)
    # a moderate bias moves the scores of the kept ids only, by exactly the bias
    cache, logits, _ = _context(model, 5)
    plain, biased = Trace.empty(), Trace.empty()
    generate_image(model, cache, logits, masks, H, W, 1, GREEDY, 3.0, trace=plain)
    cache, logits, _ = _context(model, 5)
    generate_image(model, cache, logits, masks, H, W, 1, GREEDY, 3.0, trace=biased, keep=keep, keep_bias=2.0)
    kept = int(keep[0, 0]) - biased.windows[0].start
    diff = biased.scores[0] - plain.scores[0]
    assert diff[kept] == pytest.approx(2.0) and int(diff.abs().gt(1e-6).sum()) == 1
    with pytest.raises(ValueError, match="keep"):
        ImageGrammar(masks, H, W, keep=keep[:, :2], keep_bias=1.0)


@pytest.mark.parametrize("spec", [GREEDY, SampleSpec(1.0, 0), SampleSpec(0.5, 8)])
def test_drafted_image_is_the_plain_image(model, masks, spec):
    """Drafting each cell from a grid (unguided) draws the block plain decoding draws, with or without the
    persistence prior, whether the drafts mostly hold (a prior of 30 on them) or mostly miss; the cache ends
    the same and the next-token logits after SEP match; fewer passes when drafts hold."""
    for seed, bias in ((0, 0.0), (1, 30.0), (2, 0.0)):
        draft = LAY.codes_to_ids(torch.randint(0, LAY.n_image_codes, (H, W), generator=torch.Generator().manual_seed(seed)))
        prompt = [LAY.text_start + 5, LAY.sep]
        cache, _, ctx = _context(model, seed)
        ref, ref_next = generate_image(model, cache, None, masks, H, W, 1, spec, 1.0,
                                       torch.Generator().manual_seed(seed), prefix=prompt, keep=draft, keep_bias=bias)
        cache2, _, _ = _context(model, seed)
        block = [LAY.boi, LAY.size_token(H), LAY.size_token(W),
                 *torch.cat([draft, torch.full((H, 1), LAY.img_newline)], 1).flatten().tolist(), LAY.eoi]
        before = passes_in_this_thread()
        mine, next_logits = generate_image_drafted(model, cache2, masks, H, W, 1, spec, block,
                                                   torch.Generator().manual_seed(seed), prefix=prompt, keep=draft,
                                                   keep_bias=bias)
        passes = passes_in_this_thread() - before
        assert mine == ref
        _check_block(mine, H, W)
        assert cache2.length == cache.length == len(ctx) + len(prompt) + len(ref)
        torch.testing.assert_close(next_logits, ref_next, atol=1e-4, rtol=1e-4)
        kept = int((image_block_codes(mine, LAY) == LAY.ids_to_codes(draft)).sum())
        if bias:
            assert kept > H * W // 2 and passes < H * W  # the drafts held: several cells a pass
    with pytest.raises(ValueError, match="draft"):  # a block of another size
        generate_image_drafted(model, _context(model, 0)[0], masks, H, W, 1, spec, block[:-2] + [LAY.eoi])


def test_image_block_codes_rejects_malformed_blocks():
    good = [LAY.boi, LAY.size_token(1), LAY.size_token(2), LAY.image_code_ids[0], LAY.image_code_ids[1],
            LAY.img_newline, LAY.eoi]
    assert image_block_codes(good, LAY).tolist() == [[0, 1]]
    with pytest.raises(ValueError, match="newline"):
        image_block_codes(good[:5] + [LAY.image_code_ids[2], LAY.eoi], LAY)
    with pytest.raises(ValueError, match="BOI"):
        image_block_codes(good[1:], LAY)


def test_value_mean_picks_the_bin_nearest_the_nucleus_mean():
    scores = torch.full((20,), float("-inf"))
    scores[[4, 5, 6]] = torch.log(torch.tensor([0.45, 0.1, 0.45]))
    assert nucleus_mean_id(scores) == 5  # the argmax (4 or 6) would sit 1 bin off the mean
    scores[[4, 5, 6]] = torch.log(torch.tensor([0.6, 0.3, 0.1]))
    assert nucleus_mean_id(scores) == 4  # the 90% nucleus is {4, 5}: mean 4.33
    scores = torch.full((20,), -1e4)
    scores[10] = 0.0
    assert nucleus_mean_id(scores) == 10  # a peaked distribution: its argmax


def test_value_mean_nucleus_mass():
    # two bins of a mode region (10, 14) and a far tail (2): a 90% nucleus averages the tail in too
    scores = torch.full((20,), -1e4)  # every bin allowed: the mean's own bin is picked
    scores[[2, 10, 14]] = torch.log(torch.tensor([0.25, 0.4, 0.35]))
    assert nucleus_mean_id(scores, 0.9) == 9  # {10, 14, 2}: mean 9.4
    assert nucleus_mean_id(scores, 0.5) == 12  # {10, 14}: mean 11.87
    assert nucleus_mean_id(scores, 0.0) == 10  # the most likely bin alone


def test_value_mean_of_a_broad_distribution_sorts_everything():
    from doe_ros.model.decode import NUCLEUS_TOPK

    def by_full_sort(scores, top_p):  # the definition: sort all ids, keep the top_p nucleus, mean id
        p, ids = torch.sort(torch.softmax(scores, -1), descending=True)
        keep = int((torch.cumsum(p, 0) < top_p).sum()) + 1
        return round(float((p[:keep] * ids[:keep]).sum() / p[:keep].sum()))

    gen = torch.Generator().manual_seed(0)
    for width in (3.0, 0.05):  # nucleus inside the top NUCLEUS_TOPK ids / far wider than them
        scores = torch.randn(8 * NUCLEUS_TOPK, generator=gen) * width
        for top_p in (0.9, 0.3):
            assert nucleus_mean_id(scores, top_p) == by_full_sort(scores, top_p)


def test_value_means_of_a_batch_are_each_rows_value_mean():
    """nucleus_mean_ids of rows with narrow, broad and masked distributions (one whose mean falls outside
    its allowed range: the nucleus id nearest the mean) equals each row's own value mean."""
    from doe_ros.model.decode import NUCLEUS_TOPK, nucleus_mean_ids

    gen = torch.Generator().manual_seed(1)
    rows = [torch.randn(4 * NUCLEUS_TOPK, generator=gen) * w for w in (3.0, 0.05, 1.0)]
    gap = torch.full((4 * NUCLEUS_TOPK,), float("-inf"))
    gap[[10, 30]] = torch.log(torch.tensor([0.6, 0.4]))  # two allowed ids: their mean (18) is not allowed
    rows.append(gap)
    for top_p in (0.9, 0.3):
        want = [nucleus_mean_id_by_row(r, top_p) for r in rows]
        assert nucleus_mean_ids(torch.stack(rows), top_p) == want
    assert nucleus_mean_ids(gap[None], 0.9) == [10]


def nucleus_mean_id_by_row(scores: torch.Tensor, top_p: float) -> int:
    """The value mean of one row, by its definition (sort every id; the nucleus id nearest the mean when the
    mean's own id is not allowed)."""
    p, ids = torch.sort(torch.softmax(scores, -1), descending=True)
    keep = int((torch.cumsum(p, 0) < top_p).sum()) + 1
    p, ids = p[:keep], ids[:keep]
    mean = float((p * ids).sum() / p.sum())
    if torch.isfinite(scores[round(mean)]):
        return round(mean)
    return int(ids[torch.argmin((ids - mean).abs())])


def test_value_mean_plans_stay_valid(model, masks):
    act = ActionTokenizer(CFG.action, LAY)
    cache, logits, _ = _context(model, 1)
    ids = decode_plan(model, cache, logits, masks, act.mask_ids(CFG.horizon - 1), value_mean=True)
    plan = act.decode_plan(ids)  # strict: anchors and bin ranges
    assert plan.shape == (CFG.horizon, 3) and np.all(np.isfinite(plan))
