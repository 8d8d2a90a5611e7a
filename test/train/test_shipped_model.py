"""The shipped built-in model (models/doe_builtin, MODEL.md): it loads within its size budget, every task
answers in the contract's types, and on held-out frames it never saw its description names the lane count
the world says (computed here from a freshly simulated held-out episode, not a stored string)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from doe_ros.model.frame import Frame
from doe_ros.resources import find_resource

SIZE_LIMIT_BYTES = 40 * 1024 * 1024
# held-out split heldout-v1: seeds 900000..900099; the first frames of two scenarios with different roads
HELDOUT_CASES = [("highway", 900_001), ("merge", 900_002)]
FRAMES = 3


@pytest.fixture(scope="module")
def shipped() -> Path:
    path = find_resource("models/doe_builtin")
    assert path is not None and (path / "config.json").is_file(), \
        "models/doe_builtin is missing: the package ships its trained built-in model (see MODEL.md)"
    return path


@pytest.fixture(scope="module")
def model(shipped):
    """The shipped model in its stored (fp32) numerics in every pass. The fast CPU paths ("auto": bf16 or int8
    prefills, int8 decoding) depend on what the CPU has, and a borderline token can flip between them (the
    highway case below reads 4 lanes with int8 prefills on an AVX2-only CPU, 3 in fp32 and with bf16 prefills):
    these checks are of the model, the same on every CPU; the fast paths are checked against the stored
    numerics in test_transformer.py and measured in MODEL.md."""
    from doe_ros.model.world_model import DoeWorldModel

    return DoeWorldModel.from_pretrained(shipped, device="cpu", prefill_dtype="weights", decode_weights="weights")


def heldout_episode(scenario: str, seed: int, size: tuple[int, int], n: int = FRAMES) -> tuple[list[Frame], list]:
    """The first `n` frames of a held-out episode rendered at the model's input size, as the model's Frames and
    as the world's (facts, expert plan)."""
    from doe_ros.world.episode import generate_episode

    width, height = size
    ep = generate_episode(scenario, seed, {"frames": n, "camera": {"width": width, "height": height}})
    frames = [Frame(f.image, f.stamp_ns, None if f.ego_motion is None else np.asarray(f.ego_motion))
              for f in ep.frames]
    return frames, list(ep.frames)


def heldout_frames(scenario: str, seed: int, size: tuple[int, int]) -> tuple[list[Frame], dict]:
    """The first FRAMES frames of a held-out episode rendered at the model's input size, and the last one's facts."""
    frames, world = heldout_episode(scenario, seed, size)
    return frames, world[-1].facts


def test_shipped_folder_is_complete_and_within_budget(shipped):
    files = [p for p in shipped.rglob("*") if p.is_file()]
    total = sum(p.stat().st_size for p in files)
    assert total <= SIZE_LIMIT_BYTES, f"{shipped} holds {total / 2**20:.1f} MiB (limit 40 MiB)"
    names = {p.relative_to(shipped).as_posix() for p in files}
    assert {"config.json", "model.safetensors", "MODEL.md"} <= names
    assert any(n.startswith("vq/") for n in names) and any(n.startswith("text/") for n in names)


def test_shipped_model_records_the_full_preset(shipped):
    # MODEL.md's reproduction command runs preset `full`: it must be the recipe this model was made by
    import json

    from doe_ros.train.recipe import RecipeConfig

    made_by = json.loads((shipped / "recipe.json").read_text(encoding="utf-8"))
    assert made_by == json.loads(json.dumps(RecipeConfig.preset("full").to_dict()))


def test_shipped_model_is_the_trained_builtin(model):
    from doe_ros.model.config import DoeConfig
    from doe_ros.world.narrator import parse_facts

    b = DoeConfig.builtin()
    assert model.config.grid == b.grid and model.config.transformer == b.transformer
    assert model.config.vq == b.vq
    assert model.config.sampling == b.sampling  # decoding is not trained: the preset's, as a rerun would save it
    # trained: it speaks the narrator's language (an untrained model's text parses to no facts)
    frames, _ = heldout_frames("highway", 900_000, (model.config.image_width, model.config.image_height))
    model.reset()
    facts = parse_facts(model.describe(frames))
    assert {"road", "lane_index", "lane_count"} <= set(facts), facts


def test_outputs_are_well_formed(model):
    frames, _ = heldout_frames("roundabout", 900_003, (model.config.image_width, model.config.image_height))
    model.reset()
    text = model.describe(frames)
    assert isinstance(text, str) and text.strip()
    answer = model.answer(frames, "What should be the next move?")
    assert isinstance(answer, str) and answer.strip()
    plan = model.plan(frames)
    assert plan.shape == (model.config.horizon, 3) and np.all(np.isfinite(plan))
    # a plan of a car on a road: forward, within the speed range of the world (< 40 m/s)
    assert 0.0 <= plan[-1, 0] <= 40.0 * model.config.step_s * model.config.horizon
    imagined = model.imagine(frames, plan[:1])
    assert len(imagined) == 1
    assert imagined[0].shape == (model.config.image_height, model.config.image_width, 3)
    assert imagined[0].dtype == np.uint8


def test_direct_plans_keep_the_highway_speed(model):
    # on a held-out highway the expert keeps ~25 m/s: the first waypoint (0.5 s) of a plan straight from the
    # image must travel what the expert travels, within 0.5 m on average over the frames after a full history
    # (plan values decoded from a too wide nucleus fell ~2 m short here: MODEL.md, "Decoding of plan values")
    frames, world = heldout_episode("highway", 900_004, (model.config.image_width, model.config.image_height),
                                    n=model.config.history_frames + 3)
    model.reset()
    errors = []
    for t in range(model.config.history_frames - 1, len(frames)):
        plan = model.plan(frames[: t + 1], reason=False)
        errors.append(plan[0, 0] - world[t].future_plan[0, 0])
    assert np.mean(np.abs(errors)) < 0.5, errors


@pytest.mark.parametrize("scenario,seed", HELDOUT_CASES)
def test_description_names_the_right_lane_count(model, scenario, seed):
    from doe_ros.world.narrator import parse_facts

    frames, truth = heldout_frames(scenario, seed, (model.config.image_width, model.config.image_height))
    model.reset()
    text = model.describe(frames)
    stated = parse_facts(text)
    assert "lane_count" in stated, f"no lane sentence in {text!r}"
    assert stated["lane_count"] == truth["lane_count"], f"{text!r} vs truth {truth}"
