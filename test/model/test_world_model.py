"""DoeWorldModel (doe_ros/model/world_model.py): the DESIGN.md contract on a random-init tiny model."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
import yaml
from safetensors.torch import save_file

from doe_ros.errors import UserError
from doe_ros.model import DoeConfig, DoeWorldModel, Frame
from doe_ros.model.sequence import SeqFrame
from doe_ros.model.text import write_chameleon_standin
from doe_ros.model.transformer import DoeTransformer, TransformerConfig
from doe_ros.model.vq import VQConfig, VQGAN
from doe_ros.model.decode import SampleSpec, generate_image, image_block_codes
from doe_ros.model.pose import poses_to_steps
from doe_ros.model.world_model import builtin_corpus

TINY = DoeConfig.tiny()
MOTION = np.array([4.0, 0.05, 0.01])
pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def model() -> DoeWorldModel:
    return DoeWorldModel.random_init(TINY, seed=0)


def make_frames(n: int, seed: int = 0, sizes=((900, 1600), (144, 256), (32, 64))) -> list[Frame]:
    """n frames 0.5 s apart of mixed camera resolutions; the first has no ego_motion."""
    rng = np.random.default_rng(seed)
    return [Frame(rng.integers(0, 256, (*sizes[i % len(sizes)], 3), dtype=np.uint8), 1_000 + i * 500_000_000,
                  None if i == 0 else MOTION * (1 + 0.1 * i)) for i in range(n)]


def test_config_presets_round_trip_and_validate():
    for cfg in (DoeConfig.builtin(), DoeConfig.tiny()):
        assert DoeConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    b = DoeConfig.builtin()
    assert b.grid == (9, 16) and b.image_block_len() == 157 and b.plan_encoding == "per_step"
    assert b.layout.n_image_codes == b.vq.n_embed == 1024 and b.transformer.vocab_size == b.layout.size
    with pytest.raises(ValueError, match="plan_encoding"):
        TINY.with_changes(plan_encoding="absolute")
    with pytest.raises(ValueError, match="horizon"):
        TINY.with_changes(horizon=7)
    with pytest.raises(UserError, match="bogus"):
        DoeConfig.from_dict({"bogus": 1})


def test_tasks_return_the_contract_types(model):
    frames = make_frames(3)
    model.reset()
    text = model.describe(frames)
    assert isinstance(text, str)
    answer = model.answer(frames, "Is it safe to change lanes?")
    assert isinstance(answer, str)
    plan = model.plan(frames)
    assert plan.shape == (TINY.horizon, 3) and plan.dtype == np.float64 and np.all(np.isfinite(plan))
    actions = np.array([[4.0, 0.0, 0.0], [8.0, 0.2, 0.05], [12.0, 0.5, 0.1]])
    codes: list = []
    images = model.imagine(frames, actions, codes_out=codes)
    assert len(images) == 3 and len(codes) == 3
    for img, grid in zip(images, codes):
        assert img.shape == (TINY.image_height, TINY.image_width, 3) and img.dtype == np.uint8
        assert tuple(grid.shape) == TINY.grid and np.array_equal(model.vq.decode(grid), img)  # the frame's codes


def test_drafted_plans_are_the_plans_of_plain_decoding():
    """sampling.draft_plan only changes how many passes a plan takes: a stream gets the same direct and
    reasoned plans with and without it, and a plan whose draft holds takes fewer passes."""

    def run(draft: bool):
        m = DoeWorldModel.random_init(TINY, seed=0)
        m.config = m.config.with_changes(sampling=replace(m.config.sampling, draft_plan=draft, max_text_tokens=8))
        frames, plans, passes = make_frames(7, seed=5, sizes=((32, 64),)), [], []
        for i in range(2, 8):
            window = frames[max(0, i - 3):i]
            plans += [m.plan(window, reason=False), m.plan(window)]
        return plans, m

    plain, _ = run(False)
    drafted, m = run(True)
    for a, b in zip(plain, drafted):
        np.testing.assert_allclose(a, b, atol=1e-9)
    assert set(m._last_plan) == {False, True}
    # the same frames planned again from a fresh context, so the draft is their own plan: it holds, and the
    # plan takes the masks' pass only where plain decoding feeds x and y first (two passes more)
    frames = make_frames(3, seed=5, sizes=((32, 64),))
    m.reset()
    plan = m.plan(frames, reason=False)
    m.reset()
    assert np.allclose(m.plan(frames, reason=False), plan)
    passes_drafted = m.last_stats.passes
    m.reset()
    m._last_plan.clear()
    assert np.allclose(m.plan(frames, reason=False), plan)
    assert m.last_stats.passes == passes_drafted + 2


def test_drafted_text_turns_give_the_texts_of_plain_decoding():
    """sampling.draft_text only changes how many passes a text takes: a stream of frames gets the same sampled
    descriptions, answers and reasoned plans with and without it; the turns remembered stay bounded."""
    from doe_ros.model.world_model import DRAFT_TEXTS, DRAFT_TURNS

    def run(draft: bool, questions: list[str]):
        m = DoeWorldModel.random_init(TINY, seed=0)
        m.config = m.config.with_changes(sampling=replace(m.config.sampling, draft_text=draft, max_text_tokens=24))
        frames, out = make_frames(6, seed=3, sizes=((32, 64),)), []
        for i in range(2, 7):
            window = frames[max(0, i - 3):i]
            out += [m.describe(window), m.answer(window, questions[i % len(questions)]), m.plan(window).round(6)]
        return out, m

    questions = ["Is it safe to change lanes?", "What is ahead?"]
    plain, _ = run(False, questions)
    drafted, m = run(True, questions)
    assert len(plain) == len(drafted)
    m.describe(make_frames(1, seed=9, sizes=((32, 64),)))  # a new frame: prefill + drafted description
    s = m.last_stats
    assert 1 <= s.passes and s.passes <= s.tokens_generated + 2  # BOS + prefill, then at most one a token
    for a, b in zip(plain, drafted):
        assert np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b
    assert set(m._last_text) == {"describe", "action", *("answer:" + q for q in questions)}
    assert all(len(texts) <= DRAFT_TEXTS for texts in m._last_text.values())
    for i in range(DRAFT_TURNS + 3):  # a question topic asking ever new questions
        m.answer(make_frames(1, sizes=((32, 64),)), f"question {i}?")
    assert len(m._last_text) == DRAFT_TURNS and "answer:question 0?" not in m._last_text


def test_bad_inputs_raise_value_error(model):
    good = make_frames(2)
    cases = [
        ([Frame(np.zeros((32, 64, 3), np.float32), 0)], "uint8"),
        ([Frame(np.zeros((32, 64), np.uint8), 0)], "shape"),
        ([Frame(np.zeros((32, 64, 4), np.uint8), 0)], "shape"),
        ([good[1], good[0]], "increase"),
        ([], "at least one"),
        ([Frame(good[0].image, 0, np.array([1.0, np.nan, 0.0]))], "ego_motion"),
    ]
    for frames, match in cases:
        with pytest.raises(ValueError, match=match):
            model.plan(frames)
    with pytest.raises(ValueError, match=r"\(k, 3\)"):
        model.imagine(good, np.zeros((2, 2)))
    with pytest.raises(ValueError, match="question"):
        model.answer(good, "  ")


def test_save_and_load_round_trip(model, tmp_path):
    frames = make_frames(3, seed=1)
    model.reset()
    plan, text = model.plan(frames), model.describe(frames)
    folder = model.save_pretrained(tmp_path / "ckpt")
    assert {"config.json", "model.safetensors", "vq", "text"} <= {p.name for p in folder.iterdir()}
    cfg = json.loads((folder / "config.json").read_text())
    assert cfg["doe"]["plan_encoding"] == "per_step" and "transformer" in cfg
    # exact numerics like random_init's (the default picks bf16 or int8 prefills by the CPU)
    loaded = DoeWorldModel.from_pretrained(folder, prefill_dtype=None, decode_weights=None)
    assert loaded.config == model.config and loaded.numerics() == {"prefill_dtype": "weights", "decode_weights": "weights"}
    np.testing.assert_array_equal(loaded.plan(frames), plan)
    assert loaded.describe(frames) == text


def test_streaming_encodes_only_the_new_frame(model):
    frames = make_frames(6, seed=2)
    model.reset()
    model.plan(frames[:5])
    s = model.last_stats
    assert s.frames_encoded == 5 and s.tokens_reused == 0
    f0_len = model.stream.frames[0].length
    f4_image = model.stream.frames[4].length
    model.plan(frames[1:6])
    s = model.last_stats
    assert s.frames_encoded == 1
    assert s.tokens_trimmed == f0_len
    kept = model.stream.frames[:4]  # BOS + f1..f4 were reused; f4's plan block is new
    plan_block = len(kept[-1].plan_ids)
    assert s.tokens_reused == 1 + sum(f.length for f in kept) - plan_block
    # + f5's plan prefix, fed with its image (the reasoned plan then dropped it: its description follows the image)
    assert s.tokens_encoded == plan_block + model.stream.frames[4].length + len(model.builder.plan_turn_prefix())
    assert model.stream.plan_prefix == []
    assert model.stream.stamps == [f.stamp_ns for f in frames[1:6]]
    assert model.stream.cache.length == len(model._live_ids())
    assert f4_image > 0
    # the same frames again: nothing is encoded, the plan is the cached one
    again = model.plan(frames[1:6])
    assert model.last_stats.tokens_encoded == 0 and model.last_stats.tokens_generated == 0
    assert again.shape == (TINY.horizon, 3)
    # more frames than history_frames: only the last history_frames are kept
    model.describe(make_frames(8, seed=2))
    assert len(model.stream.frames) == TINY.history_frames


def test_trim_re_places_bos_just_before_the_kept_frames(model):
    frames = make_frames(6, seed=3)
    model.reset()
    model.describe(frames[:5])
    model.describe(frames[1:6])
    cache = model.stream.cache
    first_pos = cache.position - cache.length  # BOS's absolute position now
    ref = model.transformer.new_cache()
    with torch.inference_mode():
        model.transformer(torch.tensor([[TINY.layout.bos]]), ref, positions=torch.tensor([first_pos]))
    for layer in range(TINY.transformer.num_hidden_layers):
        assert torch.allclose(cache.keys[layer][:, :, 0], ref.keys[layer][:, :, 0], atol=1e-5)
        assert torch.allclose(cache.values[layer][:, :, 0], ref.values[layer][:, :, 0], atol=1e-6)


def test_incremental_stream_equals_one_shot_encoding():
    frames = make_frames(4, seed=4)
    a = DoeWorldModel.random_init(TINY, seed=0)
    for n in range(1, 5):  # frame by frame, with tasks in between
        a.plan(frames[:n])
        a.describe(frames[:n])
    b = DoeWorldModel.random_init(TINY, seed=0)
    b.describe(frames)
    assert a._live_ids() == b._live_ids()
    assert torch.allclose(a.next_token_logits(), b.next_token_logits(), atol=1e-4)


def test_a_replaced_newest_frame_re_encodes_only_that_frame():
    # a camera node asks about an in-between frame, then the next keyframe: the shared history stays cached
    frames = make_frames(5, seed=5)
    between = Frame(frames[4].image, frames[3].stamp_ns + 100_000_000, MOTION)
    a = DoeWorldModel.random_init(TINY, seed=0)
    a.plan([*frames[:3], between])
    a.plan(frames[:4])
    assert a.last_stats.frames_encoded == 1 and a.stream.stamps == [f.stamp_ns for f in frames[:4]]
    assert a.stream.cache.length == len(a._live_ids())
    b = DoeWorldModel.random_init(TINY, seed=0)
    b.describe(frames[:4])
    assert a._live_ids() == b._live_ids()
    assert torch.allclose(a.next_token_logits(), b.next_token_logits(), atol=1e-4)
    a.describe(frames[:2])  # an older window: truncated back, not re-encoded
    assert a.last_stats.frames_encoded == 0 and a.stream.stamps == [f.stamp_ns for f in frames[:2]]
    assert a.stream.cache.length == len(a._live_ids())


def test_a_history_frame_swapped_out_and_back_in_is_restored_not_re_encoded():
    # 30 Hz camera, 2 Hz history: an in-between frame plans on a window without the newest history frame
    # (f3), the next history frame (f4) brings f3 back: f3's cache slots are put back, only f4 is encoded
    frames = make_frames(5, seed=6)
    between = Frame(frames[4].image, frames[3].stamp_ns + 150_000_000, MOTION * 0.3)
    a = DoeWorldModel.random_init(TINY, seed=0)
    a.plan(frames[:4])
    a.plan([*frames[:3], between])
    assert a.last_stats.frames_encoded == 1 and a.last_stats.frames_restored == 0
    a.plan(frames[:5])
    s = a.last_stats
    assert s.frames_restored == 1 and s.frames_encoded == 1
    assert a.stream.stamps == [f.stamp_ns for f in frames[:5]]
    assert a.stream.cache.length == len(a._live_ids())
    b = DoeWorldModel.random_init(TINY, seed=0)
    b.describe(frames[:5])
    assert a._live_ids() == b._live_ids()
    assert torch.allclose(a.next_token_logits(), b.next_token_logits(), atol=1e-4)
    # another ego motion before the same frame: its slots do not match and it is encoded again
    a.plan([*frames[:3], between])
    moved = Frame(frames[3].image, frames[3].stamp_ns, MOTION * 2)
    a.plan([*frames[:3], moved])
    assert a.last_stats.frames_restored == 0 and a.last_stats.frames_encoded == 1


def test_stream_uses_the_training_sequence_format(model):
    frames = make_frames(3, seed=5)
    model.reset()
    model.describe(frames)
    seq = [SeqFrame(image_codes=e.codes, ego_motion=f.ego_motion) for e, f in zip(model.stream.frames, frames)]
    prompt = model.builder.describe_prompt(seq)
    describe = model.builder.prompt_ids(TINY.prompts.describe)
    assert model._live_ids() + describe == prompt


def test_tasks_never_pollute_the_live_context(model):
    frames = make_frames(3, seed=6)
    model.reset()
    model.describe(frames)
    before, length = model.next_token_logits(), model.stream.cache.length
    model.imagine(frames, np.array([[4.0, 0.0, 0.0]]))
    model.answer(frames, "What is ahead?")
    model.plan(frames)
    assert model.stream.cache.length == length
    assert torch.equal(model.next_token_logits(), before)


def test_imagine_generates_outside_the_lock_so_other_calls_proceed(monkeypatch):
    import threading

    from doe_ros.model import world_model as wm

    model = DoeWorldModel.random_init(TINY, seed=0)
    frames = make_frames(3, seed=11)
    ref = model.imagine(frames, np.array([[4.0, 0.0, 0.0]]))
    generating, release = threading.Event(), threading.Event()
    real = wm.generate_image

    def slow_generate_image(*args, **kwargs):  # imagination that takes until the main thread says so
        generating.set()
        assert release.wait(30)
        return real(*args, **kwargs)

    monkeypatch.setattr(wm, "generate_image", slow_generate_image)
    out = []
    worker = threading.Thread(target=lambda: out.append(model.imagine(frames, np.array([[4.0, 0.0, 0.0]]))))
    worker.start()
    assert generating.wait(30)
    try:  # a plan for a newer frame while the imagination is under way
        newer = Frame(frames[-1].image, frames[-1].stamp_ns + 500_000_000, MOTION)
        assert model.plan(frames[1:] + [newer], reason=False).shape == (TINY.horizon, 3)
    finally:
        release.set()
    worker.join(30)
    assert len(out) == 1 and all(np.array_equal(a, b) for a, b in zip(out[0], ref))  # the fork was untouched


def test_description_is_cached_per_frame(model):
    frames = make_frames(2, seed=7)
    model.reset()
    text = model.describe(frames)
    generated = model.last_stats.tokens_generated
    assert generated > 0
    model.plan(frames)
    s = model.last_stats
    assert s.description_cached
    entry = model.stream.frames[-1]
    assert s.tokens_generated == len(entry.action_ids) + 5 * TINY.horizon
    assert model.describe(frames) == text and model.last_stats.tokens_generated == 0


def test_direct_plan_generates_no_text_and_leaves_the_context(model):
    frames = make_frames(3, seed=9)
    model.reset()
    model.describe(frames[:2])
    length = model.stream.cache.length
    plan = model.plan(frames, reason=False)
    s, entry = model.last_stats, model.stream.frames[-1]
    assert plan.shape == (TINY.horizon, 3) and np.all(np.isfinite(plan))
    assert s.tokens_generated == 5 * TINY.horizon  # the plan block only: no description, no action text
    assert entry.description_ids is None and entry.action_ids is None and entry.first_wp is not None
    # the plan prompt and BOA were fed with the image (the held plan prefix): the plan starts from their logits
    assert s.tokens_prompt == 0 and model.stream.plan_prefix == model.builder.plan_turn_prefix()
    before = model.next_token_logits()
    assert np.array_equal(model.plan(frames, reason=False), plan) and model.last_stats.tokens_generated == 0
    assert torch.equal(model.next_token_logits(), before)
    assert model.stream.cache.length > length  # the new frame joined the context, the plan turn did not
    model.plan(frames)  # the reasoned plan is its own (cached separately), with its text turns
    assert model.last_stats.tokens_generated > 5 * TINY.horizon


def test_held_plan_prefix_plans_like_a_fed_plan_prompt(model):
    """A direct plan from the held plan prefix's logits equals one that feeds the plan prompt itself, and the
    next frame's prefill continuing after the held prefix gives the same context as one that feeds it whole."""
    frames = make_frames(4, seed=12)
    model.reset()
    held = model.plan(frames[:3], reason=False)
    tip = model.stream.frames[-1]
    model.stream.drop_plan_prefix()
    tip.direct_plan = tip.first_wp = None
    fed = model.plan(frames[:3], reason=False)
    assert model.last_stats.tokens_prompt == len(model.builder.prompt_ids(TINY.prompts.plan))
    np.testing.assert_allclose(fed, held, atol=1e-6)
    model.plan(frames, reason=False)  # f3 after f2, whose plan prefix is not held (dropped above)
    dropped = model.next_token_logits()
    model.reset()
    model.plan(frames[:3], reason=False)
    model.plan(frames, reason=False)  # f3 after f2's held prefix
    torch.testing.assert_close(model.next_token_logits(), dropped, atol=1e-4, rtol=1e-4)
    assert model.stream.cache.length == len(model._live_ids())


def test_unknown_ego_motion_uses_the_planned_first_waypoint(model):
    frames = make_frames(2, seed=8)
    blind = Frame(frames[1].image, frames[1].stamp_ns, None)
    for plan_first in (True, False):
        model.reset()
        if plan_first:
            model.plan(frames[:1])
        else:
            model.describe(frames[:1])
        model.describe([frames[0], blind])
        entry = model.stream.frames[0]
        assert entry.first_wp is not None
        n = len(model.builder.prompt_ids(TINY.prompts.plan))
        assert entry.plan_ids[n:n + 5] == model.builder.waypoint_ids(entry.first_wp)


def test_rebuild_re_encodes_from_bos_when_positions_grow():
    cfg = TINY.with_changes(rebuild_position=700)  # a 5-frame tiny context is ~540 tokens
    frames = make_frames(12, seed=9)
    a = DoeWorldModel.random_init(cfg, seed=0)
    rope = a.transformer.rotary._tables  # built at load for every position the stream reaches
    assert rope[0].shape[0] >= cfg.rebuild_position
    rebuilds = 0
    for n in range(1, 13):
        window = frames[max(0, n - cfg.history_frames):n]
        a.describe(window)
        assert a.stream.cache.position <= cfg.rebuild_position
        if a.last_stats.rebuilt:
            rebuilds += 1
            # right after a rebuild the context is exactly what a fresh model builds from these frames
            b = DoeWorldModel.random_init(cfg, seed=0)
            b.describe(window)
            assert a._live_ids() == b._live_ids()
            assert torch.allclose(a.next_token_logits(), b.next_token_logits(), atol=1e-4)
    assert rebuilds >= 1
    assert a.transformer.rotary._tables is rope  # never rebuilt larger mid-stream: memory stays flat


# ------------------------------------------------------------------------------------------------ HF folder
def _hf_chameleon_folder(root):
    """A tiny Lumina/Doe-1 style folder: HF config.json + weights, tokenizer/{text_tokenizer.json, vqgan.*}."""
    tcfg = TransformerConfig(vocab_size=65536, hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                             num_attention_heads=2, max_position_embeddings=4096, qk_norm_shape="single")
    torch.manual_seed(0)
    save_file(DoeTransformer(tcfg).state_dict(), str(root / "model.safetensors"))
    hf = {"model_type": "chameleon", "vocab_size": 65536, "hidden_size": 32, "intermediate_size": 64,
          "num_hidden_layers": 1, "num_attention_heads": 2, "max_position_embeddings": 4096,
          "rope_theta": 10000.0, "hidden_act": "silu"}
    (root / "config.json").write_text(json.dumps(hf))
    tok = root / "tokenizer"
    tok.mkdir()
    write_chameleon_standin(tok / "text_tokenizer.json", builtin_corpus()[:200], vocab_size=300)
    vq = VQConfig(ch=32, ch_mult=(1, 1, 1, 1, 1), num_res_blocks=1, z_channels=8, embed_dim=8, n_embed=8192,
                  resolution=64)
    torch.save({"state_dict": VQGAN(vq).state_dict()}, tok / "vqgan.ckpt")
    dd = {"double_z": False, "z_channels": 8, "resolution": 64, "in_channels": 3, "out_ch": 3, "ch": 32,
          "ch_mult": [1, 1, 1, 1, 1], "num_res_blocks": 1, "attn_resolutions": [], "dropout": 0.0}
    (tok / "vqgan.yaml").write_text(yaml.safe_dump(
        {"model": {"params": {"embed_dim": 8, "n_embed": 8192, "ddconfig": dd}}}))
    return root


def test_hf_chameleon_folder_loads_through_the_same_code(tmp_path):
    m = DoeWorldModel.from_pretrained(_hf_chameleon_folder(tmp_path))
    cfg = m.config
    assert cfg.layout.name == "chameleon" and cfg.plan_encoding == "cumulative"
    assert (cfg.image_width, cfg.image_height, cfg.grid) == (672, 384, (24, 42))
    frames = make_frames(1, sizes=((900, 1600),))
    m.describe(frames)
    block = m.stream.frames[0].image_ids
    # Lumina's block: BOI, <reserved08812> (12 grids), <reserved08821> (21 grids), 24 rows of 42 + newline, EOI
    assert block[:3] == [8197, 8816, 8825] and block[-2:] == [8196, 8710]
    assert len(block) == 1036 + 1
    plan = m.plan(frames)
    assert plan.shape == (6, 3) and np.all(np.isfinite(plan))
    assert m.stream.frames[0].plan is plan or np.array_equal(m.stream.frames[0].plan, plan)
    assert m.layout.boa == 10004  # Doe-1's action-block hint (reference 1.5)


def test_sampling_streams_are_per_frame_and_task(model):
    from doe_ros.model.world_model import FrameEntry

    def draws(stamp, task):
        return torch.rand(4, generator=model._generator(FrameEntry(stamp, None, [], []), task))

    assert torch.equal(draws(1_000, "describe"), draws(1_000, "describe"))  # same inputs, same samples
    assert not torch.equal(draws(1_000, "describe"), draws(500_001_000, "describe"))  # frames independent
    assert not torch.equal(draws(1_000, "describe"), draws(1_000, "action"))


def test_the_action_in_words_samples_with_its_own_settings(model):
    """action.* decodes the action before a reasoned plan, answer.* the answers: one does not reach the other; a
    config.json from before the split (no action keys) decodes the action with its answer settings, as then."""
    from doe_ros.model.config import SamplingConfig

    old = SamplingConfig.from_dict({"answer_temperature": 0.2, "answer_top_k": 3})
    assert (old.action_temperature, old.action_top_k) == (0.2, 3)
    assert SamplingConfig.from_dict({"answer_temperature": 0.2, "action_temperature": 0.7}).action_temperature == 0.7
    frames = make_frames(3, seed=5)
    base = model.config

    def action_ids(**sampling) -> list[int]:
        model.config = base.with_changes(sampling=replace(base.sampling, max_text_tokens=12, **sampling))
        model.reset()
        model.plan(frames)
        return list(model.stream.frames[-1].action_ids)

    try:
        greedy = action_ids(action_temperature=0.0, answer_temperature=0.0)
        assert action_ids(action_temperature=0.0, answer_temperature=2.0, answer_top_k=0) == greedy
        assert action_ids(action_temperature=2.0, action_top_k=0, answer_temperature=0.0) != greedy
        # `action_text` (what the evaluation scores) is the very text a reasoned plan follows, in either order
        model.config = base.with_changes(sampling=replace(base.sampling, max_text_tokens=12))
        model.reset()
        text = model.action_text(frames)
        model.plan(frames)
        assert model._text(model.stream.frames[-1].action_ids) == text and model.last_stats.task == "plan"
        model.reset()
        model.plan(frames)
        assert model.action_text(frames) == text
    finally:
        model.config = base
        model.reset()


def test_next_frame_scores_agree_with_greedy_imagination():
    """Teacher-forced on the codes greedy unguided imagination drew, every cell's likeliest code is the one drawn
    (each was the argmax given the cells before it); other codes score lower, and log-probabilities are <= 0."""
    model = DoeWorldModel.random_init(TINY, seed=3)
    model.config = model.config.with_changes(sampling=replace(model.config.sampling, image_temperature=0.0,
                                                              cfg_scale=1.0))
    frames = make_frames(3, seed=5)
    drawn: list[torch.Tensor] = []
    model.imagine(frames, MOTION[None], codes_out=drawn)
    scores = model.next_frame_scores(frames, MOTION, drawn[0])
    assert scores.predicted.shape == scores.logprob.shape == TINY.grid
    assert torch.equal(scores.predicted, drawn[0])
    assert bool((scores.logprob <= 0).all())
    other = (drawn[0] + 1) % TINY.vq.n_embed
    worse = model.next_frame_scores(frames, MOTION, other)
    assert float(worse.logprob.mean()) < float(scores.logprob.mean())
    with pytest.raises(ValueError, match="grid"):
        model.next_frame_scores(frames, MOTION, drawn[0][:-1])
    with pytest.raises(ValueError, match="motion"):
        model.next_frame_scores(frames, MOTION[:2], drawn[0])


@pytest.mark.parametrize("sliding", [True, False])
def test_imagination_caches_are_sized_for_their_window(sliding, monkeypatch):
    """A fresh imagination context (imagine_frames) is sized for the window and the frames drawn in it, not
    for max_position_embeddings tokens, and never has to grow while they are drawn."""
    model = DoeWorldModel.random_init(TINY, seed=4)
    model.config = model.config.with_changes(sampling=replace(model.config.sampling, imagine_frames=2,
                                                              imagine_sliding=sliding))
    frames = make_frames(4, seed=8)
    model.describe(frames)  # the live context first: its cache is the full-length one
    made = []
    real = model.transformer.new_cache
    monkeypatch.setattr(model.transformer, "new_cache",
                        lambda *a, **k: made.append((cache := real(*a, **k), cache.capacity)) or cache)
    model.imagine(frames, np.array([[4.0, 0.0, 0.0], [8.0, 0.1, 0.0], [12.0, 0.2, 0.0]]))
    windows = [(c, cap) for c, cap in made if c.length > TINY.image_block_len()]  # not guidance's image-only caches
    assert len(windows) == (3 if sliding else 1)
    for cache, capacity in windows:
        assert cache.capacity == capacity  # the bound held: no growth (a copy of the whole cache) mid-frame
        assert capacity - cache.length < model._frame_tokens()  # room left: less than one more frame


def test_imagine_frames_encodes_the_newest_frames_afresh():
    """sampling.imagine_frames 2 on a 4-frame context imagines what a model given only the newest 2 frames does
    (BOS, the first-image prompt, positions from 0: the imagine task's training layout), and leaves the live
    context of all 4 frames as it was."""
    frames = make_frames(4, seed=8)
    base = DoeWorldModel.random_init(TINY, seed=4)
    short = DoeWorldModel.random_init(TINY, seed=4)
    short.config = short.config.with_changes(sampling=replace(short.config.sampling, imagine_frames=2))
    actions = np.cumsum(np.array([MOTION, MOTION]), axis=0)
    mine: list[torch.Tensor] = []
    short.imagine(frames, actions, codes_out=mine)
    ref: list[torch.Tensor] = []
    base.imagine(frames[-2:], actions, codes_out=ref)
    assert all(torch.equal(a, b) for a, b in zip(mine, ref))
    assert short.stream.stamps == [f.stamp_ns for f in frames]
    full: list[torch.Tensor] = []
    base.reset()
    base.imagine(frames, actions, codes_out=full)  # the whole context draws other frames
    assert not all(torch.equal(a, b) for a, b in zip(full, ref))
    scores = short.next_frame_scores(frames, MOTION, mine[0])
    base.reset()  # (a live context trimmed to 2 frames keeps keys computed after the older ones)
    assert torch.allclose(scores.logprob, base.next_frame_scores(frames[-2:], MOTION, mine[0]).logprob, atol=1e-5)
    with pytest.raises(ValueError, match="imagine_frames"):
        replace(short.config.sampling, imagine_frames=-1)


def test_imagine_sliding_draws_every_frame_after_the_newest_frames_afresh():
    """sampling.imagine_sliding with imagine_frames 2: the first imagined frame is the one imagine_frames alone
    draws; the third is drawn after exactly the first two imagined frames (each with the plan turn that led on
    from it), encoded from BOS as the imagine task's examples hold them (greedy, no guidance: comparable)."""
    frames = make_frames(3, seed=10)
    greedy = replace(TINY.sampling, image_temperature=0.0, cfg_scale=1.0, imagine_frames=2)
    sliding = DoeWorldModel.random_init(TINY, seed=6)
    sliding.config = sliding.config.with_changes(sampling=replace(greedy, imagine_sliding=True))
    plain = DoeWorldModel.random_init(TINY, seed=6)
    plain.config = plain.config.with_changes(sampling=greedy)
    actions = np.cumsum(np.array([MOTION, MOTION, MOTION]), axis=0)
    mine: list[torch.Tensor] = []
    ref: list[torch.Tensor] = []
    sliding.imagine(frames, actions, codes_out=mine)
    plain.imagine(frames, actions, codes_out=ref)
    assert torch.equal(mine[0], ref[0])
    b, sep = sliding.builder, sliding.layout.sep
    turns = [b.plan_turn_ids(step) for step in poses_to_steps(actions)]
    spans = [(b.image_block_ids(mine[i]) + [sep], turns[i + 1]) for i in (0, 1)]
    ids = sliding._window_ids(spans) + b.prompt_ids(b.draw_prompt(False))
    block, _ = generate_image(sliding.transformer, sliding.transformer.new_cache(), None, sliding.masks, *TINY.grid,
                              TINY.size_token_unit, SampleSpec(0.0, 0), 1.0, None, prefix=ids)
    assert torch.equal(image_block_codes(block, sliding.layout, TINY.size_token_unit), mine[2])
    assert sliding.stream.stamps == [f.stamp_ns for f in frames]  # the live context as it was


def test_image_keep_bias_keeps_the_newest_frames_codes():
    """sampling.image_keep_bias: each imagined cell's score of the code the newest frame holds there is raised;
    a huge bias imagines the last real frame's codes again, frame after frame; 0 (the default) imagines what
    no prior does; a negative bias is refused."""
    frames = make_frames(3, seed=11)
    actions = np.cumsum(np.array([MOTION, MOTION]), axis=0)
    for sliding in (False, True):
        sampling = replace(TINY.sampling, imagine_frames=2, imagine_sliding=sliding)
        wm = DoeWorldModel.random_init(TINY, seed=7)
        wm.config = wm.config.with_changes(sampling=replace(sampling, image_keep_bias=1e4))
        kept: list[torch.Tensor] = []
        wm.imagine(frames, actions, codes_out=kept)
        last = wm.stream.frames[-1].codes
        assert all(torch.equal(c, last) for c in kept)
        plain = DoeWorldModel.random_init(TINY, seed=7)
        plain.config = plain.config.with_changes(sampling=sampling)
        free: list[torch.Tensor] = []
        plain.imagine(frames, actions, codes_out=free)
        zero = DoeWorldModel.random_init(TINY, seed=7)
        zero.config = zero.config.with_changes(sampling=replace(sampling, image_keep_bias=0.0))
        same: list[torch.Tensor] = []
        zero.imagine(frames, actions, codes_out=same)
        assert all(torch.equal(a, b) for a, b in zip(free, same))
        assert not all(torch.equal(c, last) for c in free)
    with pytest.raises(ValueError, match="image_keep_bias"):
        replace(TINY.sampling, image_keep_bias=-1.0)


def test_draft_image_imagines_the_same_frames():
    """sampling.draft_image (unguided imagination): each cell's code drafted from the newest frame and checked
    several a pass gives the frames one pass per code gives, sliding or not."""
    frames = make_frames(3, seed=12)
    actions = np.cumsum(np.array([MOTION, MOTION, MOTION]), axis=0)
    for sliding in (False, True):
        got = {}
        for draft in (False, True):
            wm = DoeWorldModel.random_init(TINY, seed=8)
            wm.config = wm.config.with_changes(sampling=replace(
                TINY.sampling, cfg_scale=1.0, image_keep_bias=2.0, imagine_frames=2, imagine_sliding=sliding,
                draft_image=draft))
            got[draft] = []
            wm.imagine(frames, actions, codes_out=got[draft])
        assert all(torch.equal(a, b) for a, b in zip(got[False], got[True]))


def test_answer_frames_answers_on_the_newest_frames_afresh():
    """sampling.answer_frames 1 on a 4-frame context answers as a model given only the newest frame and the
    same description does (BOS, the first-image prompt, positions from 0: the QA tasks' training layout); the
    description itself is made in the live context of all 4 frames, which is left as it was."""
    frames = make_frames(4, seed=9)
    question = "Is it safe to change lanes?"
    short = DoeWorldModel.random_init(TINY, seed=5)
    short.config = short.config.with_changes(sampling=replace(short.config.sampling, answer_frames=1))
    base = DoeWorldModel.random_init(TINY, seed=5)
    mine = short.answer(frames, question)
    assert short.stream.stamps == [f.stamp_ns for f in frames]
    description = short.stream.frames[-1].description_ids
    assert short._text(description) == base.describe(frames)  # made on all 4 frames
    base.reset()
    base.describe(frames[-1:])
    base.stream.frames[-1].description_ids = list(description)  # the 4-frame description, after 1 frame
    assert base.answer(frames[-1:], question) == mine
    base.reset()
    assert base.answer(frames, question) != mine  # the whole context answers otherwise
    assert short.answer(frames, question) == mine  # the description cached: the same answer
    with pytest.raises(ValueError, match="answer_frames"):
        replace(short.config.sampling, answer_frames=-1)
