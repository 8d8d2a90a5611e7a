"""`doe-ros eval planning|vqa|video`: dataset-level evaluation without ROS, sharded over processes.

Every sample of the data (built-in shards, or nuScenes + OmniDrive via `doe_ros.data.nuscenes`) is scored
with its episode history (up to the model's `history_frames`, never across episodes):

- planning: the model's plan and two baselines beside it, scored by `PlanningAccumulator` in every L2 and
  collision convention (doe_ros/eval/metrics/planning.py). `constant-velocity` repeats the last ego
  motion of the history (the motion since the previous frame; the speed straight ahead on a first
  frame). `expert` is the ground-truth plan itself: L2 0 and no collision by construction (GT-collision
  steps are masked), a check of the pipeline, not a competitor. Where a planner misses: its error along and
  across the expert's heading (signed bias, mean absolute) and, when the data holds several scenarios,
  every metric per scenario (`by_scenario`).
- vqa: descriptions (BLEU/ROUGE-L/CIDEr-D/METEOR, fact accuracy of `narrator.parse_facts` against the
  frame's facts, with the confusion of the stated action, lane count and lead sentence: none, far or a
  distance) and answers to the frame's QA
  pairs (captions; keyword AP/AR on counterfactual pairs).
- video: frames imagined along the GT plan vs the episode's real frames at +0.5 s and +1.5 s (PSNR, SSIM,
  FID on an in-project random-conv extractor), beside the copy-last-frame baseline. With a model, two
  references in its own token space say where the error comes from: `tokenizer` (the real frame through
  the VQ and back: the best any predicted code grid can score) and `copy_last_codes` (the last frame's codes
  decoded: "nothing changes" said in tokens), and `code_match` is the fraction of grid cells whose code
  equals the real frame's (the imagined codes, and the last frame's). `model_teacher_forced` scores the
  +0.5 s frame's real codes under the model, each cell predicted from the real cells before it
  (`DoeWorldModel.next_frame_scores`): its likeliest code's match and the cross-entropy (nats per code), the
  one-step prediction without what free-running generation adds (its own earlier cells, guidance, sampling).

Writes `metrics.json` (and `report.md` with plots) into --out and prints the headline numbers as JSON;
vqa also writes `predictions.jsonl`, one line per sample: its generated description and action in words,
each scored question with the model's answer, and their references (to read what the model said, e.g. two
models side by side); planning with a model writes one too: each sample's plan beside the expert's, and why it
collides (`collision_kind`: another way, ahead of or behind the expert; null when it does not).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from doe_ros.errors import UserError

TASKS = ("planning", "vqa", "video")
IMAGINE_STEPS = (1, 3)          # imagined frames compared: +0.5 s and +1.5 s
# (per-sample key prefix, name in metrics.json, metrics) of the imagined frames and the references beside
# them; code_match only where codes are predicted (the tokenizer round trip matches every code by definition)
VIDEO_METRICS = ("psnr", "ssim", "code_match")
VIDEO_REFERENCES = (("", "model", VIDEO_METRICS), ("copy_last_", "copy_last_frame", ("psnr", "ssim")),
                    ("copy_last_codes_", "copy_last_codes", VIDEO_METRICS),
                    ("tokenizer_", "tokenizer", ("psnr", "ssim")))
TEACHER_FORCED = ("teacher_forced_", "model_teacher_forced", ("code_match", "nll"))  # +0.5 s only
DESCRIPTION_FACTS = ("lane_index", "lane_count", "lead_present", "lead_distance", "lead_rel_speed")
ACTION_FACTS = ("action",)      # stated by the action-in-words turn that follows the description
CONFUSION_FACTS = ("action", "lane_count")  # exact-match facts whose confusion table the vqa report shows
PREDICTIONS = "predictions"              # vqa, planning: the per-sample outputs; written apart from metrics.json
PREDICTIONS_FILE = "predictions.jsonl"
# (and metrics.facts.LEAD_STATE: none / far / near, derived from the lead sentence)
CHUNKS_PER_WORKER = 4           # work items per worker: a balanced pool without losing context reuse
RANDOM_MODELS = {"random": "builtin", "random-builtin": "builtin", "random-tiny": "tiny"}
RANDOM_SEED = 0
NONE_MODEL = "none"


@dataclass(frozen=True)
class EvalConfig:
    """One dataset evaluation run."""

    task: str
    data: str = ""
    nuscenes_info: str = ""
    nuscenes_root: str = ""
    nuscenes_qa: str = ""
    model: str = ""
    workers: int = 1
    stride: int = 1
    limit: int = 0                  # at most this many samples (0 = all)
    history: int = 0                # frames per model input (0 = the model's history_frames)
    qa_per_sample: int = 2
    meteor: bool = True
    device: str = "cpu"
    direct_plan: bool = False       # planning: straight from the image (the nodes' plan_reasoning:=false)
    prefill_dtype: str = "auto"     # the nodes' prefill_dtype parameter: auto | weights (exact) | bfloat16 | int8
    decode_weights: str = "auto"    # the nodes' decode_weights parameter: auto | weights (exact) | int8


# ------------------------------------------------------------------------------------------- models


def load_model(spec: str, device: str = "cpu", prefill_dtype: str = "auto", decode_weights: str = "auto"):
    """(model or None, info): a checkpoint folder, 'random'/'random-tiny' (untrained), 'none', or '' = built-in."""
    if spec == NONE_MODEL:
        return None, {"name": NONE_MODEL, "untrained": False, "path": None}
    from doe_ros.model.config import DoeConfig
    from doe_ros.model.world_model import DoeWorldModel

    if spec in RANDOM_MODELS:
        preset = RANDOM_MODELS[spec]
        model = DoeWorldModel.random_init(getattr(DoeConfig, preset)(), seed=RANDOM_SEED)
        return model, {"name": f"random-init {preset} (seed {RANDOM_SEED})", "untrained": True, "path": None}
    if not spec:
        from doe_ros.ros.session import builtin_model_candidates

        found = [c for c in builtin_model_candidates() if c.is_dir()]
        if not found:
            raise UserError("no --model given and the built-in model is not installed (looked in "
                            + ", ".join(str(c) for c in builtin_model_candidates())
                            + "); pass --model CHECKPOINT, or --model random / random-tiny for an untrained model")
        spec = str(found[0])
    path = Path(spec)
    if not (path / "config.json").is_file():
        raise UserError(f"model {spec!r} is not a checkpoint folder (no config.json); expected a folder written by "
                        "save_pretrained, 'random', 'random-tiny' or 'none'")
    model = DoeWorldModel.from_pretrained(path, device=device, prefill_dtype=prefill_dtype,
                                          decode_weights=decode_weights)
    return model, {"name": path.name, "untrained": False, "path": str(path)}


def model_frames(samples: Sequence) -> list:
    """Samples (oldest first) as the model's Frames."""
    from doe_ros.model.frame import Frame

    return [Frame(image=np.asarray(s.image), stamp_ns=int(s.stamp_ns), ego_motion=s.ego_motion) for s in samples]


# ------------------------------------------------------------------------------------------- data


class SampleSource:
    """Samples by global index with episode boundaries: shards (memory-mapped) or nuScenes (in memory)."""

    def __init__(self, cfg: EvalConfig):
        """Open the data named by `cfg` (UserError naming what is missing)."""
        if cfg.data:
            from doe_ros.data.shards import ShardDataset

            self._shards = ShardDataset(cfg.data)
            self._episodes = [self._shards.episode_range(e) for e in range(len(self._shards.episodes))]
            self.name = str(cfg.data)
        elif cfg.nuscenes_info:
            from doe_ros.data.nuscenes import load_nuscenes

            if not cfg.nuscenes_root:
                raise UserError("--nuscenes-info needs --nuscenes-root (the folder holding samples/CAM_FRONT)")
            episodes = load_nuscenes(cfg.nuscenes_info, cfg.nuscenes_root, cfg.nuscenes_qa or None)
            self._flat = [s for e in episodes for s in e.samples]
            self._episodes, start = [], 0
            for e in episodes:
                self._episodes.append(range(start, start + len(e.samples)))
                start += len(e.samples)
            self._shards = None
            self.name = str(cfg.nuscenes_info)
        else:
            raise UserError("no data: pass --data SHARD_DIR (doe-ros world --format shards) or --nuscenes-info PKL")
        self._starts = np.array([r.start for r in self._episodes], dtype=np.int64)

    def __len__(self) -> int:
        return self._episodes[-1].stop if self._episodes else 0

    def __getitem__(self, index: int):
        return self._shards[index] if self._shards is not None else self._flat[index]

    def episode(self, index: int) -> range:
        """The global index range of the episode holding sample `index`."""
        return self._episodes[int(np.searchsorted(self._starts, index, side="right")) - 1]


def sample_indices(source: SampleSource, cfg: EvalConfig) -> list[int]:
    """The samples evaluated: every `stride`-th, at most `limit`."""
    indices = list(range(0, len(source), max(1, cfg.stride)))
    return indices[: cfg.limit] if cfg.limit > 0 else indices


def chunks(indices: list[int], workers: int) -> list[list[int]]:
    """Contiguous pieces of `indices` (consecutive samples reuse the model's context)."""
    if not indices:
        return []
    n = max(1, min(len(indices), workers * CHUNKS_PER_WORKER))
    return [list(c) for c in np.array_split(np.asarray(indices), n) if len(c)]


# ------------------------------------------------------------------------------------------- per-sample work


def constant_velocity_baseline(sample, steps: int) -> np.ndarray:
    """The constant-velocity plan of a sample: its last ego motion repeated (speed ahead when unknown)."""
    from doe_ros.eval.tracking import constant_velocity_plan
    from doe_ros.world.config import FRAME_DT

    if sample.ego_motion is not None:
        motion = np.asarray(sample.ego_motion, dtype=np.float64)
    else:
        motion = np.array([float(sample.ego_speed or 0.0) * FRAME_DT, 0.0, 0.0])
    return constant_velocity_plan(motion, steps)


class _Worker:
    """Per process: the data source and the model, loaded once (pool initializer)."""

    source: SampleSource | None = None
    model: Any = None
    cfg: EvalConfig | None = None


def _init_worker(cfg: EvalConfig, single_thread: bool = False) -> None:
    if single_thread and cfg.model != NONE_MODEL:
        import torch

        torch.set_num_threads(1)  # W workers on W cores: no oversubscription
    _Worker.cfg = cfg
    _Worker.source = SampleSource(cfg)
    _Worker.model, _ = load_model(cfg.model, cfg.device, cfg.prefill_dtype, cfg.decode_weights)


def _worker_numerics() -> dict:
    """The weight forms of this worker's model ("auto" resolved on this CPU), as the nodes' parameters name them."""
    return {} if _Worker.model is None else _Worker.model.numerics()


def _history(source: SampleSource, index: int, history: int) -> list:
    episode = source.episode(index)
    return [source[j] for j in range(max(episode.start, index - history + 1), index + 1)]


def _history_len(cfg: EvalConfig, model) -> int:
    if cfg.history > 0:
        return cfg.history
    return int(model.config.history_frames) if model is not None else 1


def _work(indices: list[int]) -> list[dict]:
    """Evaluate one contiguous chunk of samples in this process."""
    cfg, source, model = _Worker.cfg, _Worker.source, _Worker.model
    out = []
    h = _history_len(cfg, model)
    episode = None
    for i in indices:
        if model is not None and source.episode(i) != episode:
            # Stamps restart per episode: never let the model's context reuse another episode's frames.
            episode = source.episode(i)
            model.reset()
        window = _history(source, i, h)
        sample = window[-1]
        if cfg.task == "planning":
            steps = len(sample.future_plan)
            item = {"index": i, "cv": constant_velocity_baseline(sample, steps)}
            if model is not None:
                plan = model.plan(model_frames(window), reason=not cfg.direct_plan)
                item["model"] = np.asarray(plan, dtype=np.float64)[:steps]
        elif cfg.task == "vqa":
            item = {"index": i}
            if model is not None:
                frames = model_frames(window)
                item["description"] = model.describe(frames)
                item["action_text"] = model.action_text(frames)  # the one a reasoned plan follows
                item["answers"] = [model.answer(frames, q.question) for q in _qa_subset(sample, cfg.qa_per_sample)]
        else:
            item = _video_item(source, model, window, i)
        out.append(item)
    return out


def _qa_subset(sample, n: int) -> list:
    """Up to n QA pairs of a sample: counterfactual ones first (they carry labels), then the rest."""
    qa = sorted(sample.qa, key=lambda q: q.kind != "counterfactual")
    return qa[:n]


def _video_item(source: SampleSource, model, window: list, index: int) -> dict:
    """Imagined vs real frames at +0.5 s / +1.5 s, and copy-last-frame, for one sample."""
    from doe_ros.eval.metrics import psnr, ssim
    from doe_ros.model.image import fit_image

    sample = window[-1]
    episode = source.episode(index)
    need = max(IMAGINE_STEPS)
    item: dict = {"index": index}
    if index + need >= episode.stop or not np.asarray(sample.future_valid[:need]).all():
        item["skipped"] = f"fewer than {need} future frames in the episode"
        return item
    h, w = sample.image.shape[:2]
    if model is not None:
        w, h = int(model.config.image_width), int(model.config.image_height)
    real = {k: fit_image(np.asarray(source[index + k].image), w, h) for k in IMAGINE_STEPS}
    last = fit_image(np.asarray(sample.image), w, h)
    for k in IMAGINE_STEPS:
        item[f"copy_last_psnr_{k}"] = psnr(last, real[k])
        item[f"copy_last_ssim_{k}"] = ssim(last, real[k])
    item["real"] = real
    if model is not None:
        codes: list = []
        imagined = model.imagine(model_frames(window), np.asarray(sample.future_plan[:need], dtype=np.float64),
                                 codes_out=codes)
        item["imagined"] = {k: imagined[k - 1] for k in IMAGINE_STEPS}
        vq = model.vq
        last_codes = vq.encode(last).cpu()
        last_round_trip = vq.decode(last_codes)
        for k in IMAGINE_STEPS:
            item[f"psnr_{k}"] = psnr(imagined[k - 1], real[k])
            item[f"ssim_{k}"] = ssim(imagined[k - 1], real[k])
            real_codes = vq.encode(real[k]).cpu()
            if k == 1:  # the one-step prediction of the same frame (the first waypoint is its motion)
                prefix, _, _ = TEACHER_FORCED
                scores = model.next_frame_scores(model_frames(window), np.asarray(sample.future_plan[0]), real_codes)
                item[f"{prefix}code_match_1"] = float((scores.predicted == real_codes).float().mean())
                item[f"{prefix}nll_1"] = float(-scores.logprob.mean())
            round_trip = vq.decode(real_codes)
            item[f"tokenizer_psnr_{k}"] = psnr(round_trip, real[k])
            item[f"tokenizer_ssim_{k}"] = ssim(round_trip, real[k])
            item[f"copy_last_codes_psnr_{k}"] = psnr(last_round_trip, real[k])
            item[f"copy_last_codes_ssim_{k}"] = ssim(last_round_trip, real[k])
            item[f"code_match_{k}"] = float((codes[k - 1].cpu() == real_codes).float().mean())
            item[f"copy_last_codes_code_match_{k}"] = float((last_codes == real_codes).float().mean())
    return item


# ------------------------------------------------------------------------------------------- running


def evaluate(cfg: EvalConfig, progress: bool = True) -> dict:
    """Run the evaluation of `cfg`; returns the metrics dict (also what metrics.json holds)."""
    from tqdm import tqdm

    if cfg.task not in TASKS:
        raise UserError(f"unknown eval task {cfg.task!r}; expected one of {', '.join(TASKS)}")
    if cfg.workers < 1:
        raise UserError(f"--workers {cfg.workers}: expected at least 1")
    source = SampleSource(cfg)
    indices = sample_indices(source, cfg)
    if not indices:
        raise UserError(f"data {source.name!r} holds no samples")
    started = time.perf_counter()
    pieces = chunks(indices, cfg.workers)
    results: list[dict] = []
    bar = tqdm(total=len(indices), desc=f"eval {cfg.task}", unit="sample", disable=not progress)
    if cfg.workers == 1:
        _init_worker(cfg)
        model_info = {**load_model_info(cfg), **_worker_numerics()}
        for piece in pieces:
            results += _work(piece)
            bar.update(len(piece))
    else:
        ctx = multiprocessing.get_context("spawn")  # torch and highway-env state never forks
        with ctx.Pool(cfg.workers, initializer=_init_worker, initargs=(cfg, True)) as pool:
            for part in pool.imap(_work, pieces):
                results += part
                bar.update(len(part))
            model_info = {**load_model_info(cfg), **pool.apply(_worker_numerics)}  # every worker loads alike
    bar.close()
    seconds = time.perf_counter() - started
    results.sort(key=lambda r: r["index"])
    scorer = {"planning": _score_planning, "vqa": _score_vqa, "video": _score_video}[cfg.task]
    metrics = scorer(source, results, cfg)
    metrics.update(task=cfg.task, data=source.name, model=model_info, config=asdict(cfg),
                   num_evaluated=len(results), seconds=seconds,
                   samples_per_s=len(results) / seconds if seconds > 0 else None)
    return metrics


def load_model_info(cfg: EvalConfig) -> dict:
    """The model description of a run (without loading weights twice in the parent)."""
    if cfg.model == NONE_MODEL:
        return {"name": NONE_MODEL, "untrained": False, "path": None}
    if cfg.model in RANDOM_MODELS:
        return {"name": f"random-init {RANDOM_MODELS[cfg.model]} (seed {RANDOM_SEED})", "untrained": True, "path": None}
    return {"name": Path(cfg.model).name if cfg.model else "builtin", "untrained": False, "path": cfg.model or None}


def _score_planning(source: SampleSource, results: list[dict], cfg: EvalConfig) -> dict:
    from doe_ros.eval.metrics.planning import (  # no torch import for baselines
        COLLIDED_CONVENTIONS,
        CONVENTIONS,
        SKIPPED,
        TRACK_CONVENTIONS,
        PlanningAccumulator,
    )

    names = ["constant_velocity", "expert"] + (["model"] if any("model" in r for r in results) else [])
    accs = {name: PlanningAccumulator() for name in names}
    predictions = []
    for r in results:
        s = source[r["index"]]
        gt, valid, agents, group = s.future_plan[None], s.future_valid[None], [list(s.agents)], [s.scenario]
        plans = {"constant_velocity": r["cv"], "expert": s.future_plan, "model": r.get("model")}
        outcome = {name: acc.add(plans[name][None], gt, valid, agents, group)[0] for name, acc in accs.items()}
        if "model" in accs:
            scored = outcome["model"] != SKIPPED
            predictions.append({"index": int(r["index"]), "scenario": s.scenario, "scored": scored,
                                "collision": outcome["model"] if scored else None,
                                "plan": np.round(plans["model"], 3).tolist(),
                                "expert": np.round(s.future_plan, 3).tolist()})
    out = {"planning": {name: acc.compute() for name, acc in accs.items()},
           "conventions": {**CONVENTIONS, **TRACK_CONVENTIONS, **COLLIDED_CONVENTIONS},
           "baselines": {"constant_velocity": "last ego motion of the history repeated over the horizon",
                         "expert": "the ground-truth plan itself (pipeline check: L2 0, no collision)"}}
    scenarios = accs["expert"].groups
    if len(scenarios) > 1:  # where each planner misses (the built-in world's scenarios; nuScenes is one)
        out["by_scenario"] = {g: {name: acc.compute(g) for name, acc in accs.items()} for g in scenarios}
    if predictions:
        out[PREDICTIONS] = predictions
    return out


def stated_facts(description: str, action_text: str = "") -> dict:
    """The facts a generated description states (DESCRIPTION_FACTS and the derived lead sentence, none / far /
    near) and the action its action-in-words answer states, as `narrator.parse_facts` reads them."""
    from doe_ros.eval.metrics.facts import LEAD_STATE, with_lead_state
    from doe_ros.world.narrator import parse_facts

    described = with_lead_state(parse_facts(description))
    facts = {k: v for k, v in described.items() if k in (*DESCRIPTION_FACTS, LEAD_STATE)}
    facts.update({k: v for k, v in parse_facts(action_text).items() if k in ACTION_FACTS})
    return facts


def _score_vqa(source: SampleSource, results: list[dict], cfg: EvalConfig) -> dict:
    from doe_ros.eval.metrics import caption_scores, counterfactual_scores, fact_accuracy, fact_confusion
    from doe_ros.eval.metrics.facts import DEFAULT_FACTS, LEAD_STATE, FactSpec, with_lead_state

    out: dict = {"descriptions": None, "facts": None, "answers": None, "counterfactual": None, "reasons": {}}
    if not any("description" in r for r in results):
        out["reasons"]["all"] = "no model (--model none): nothing generates text"
        return out
    preds = {str(r["index"]): r["description"] for r in results}
    refs = {str(r["index"]): [source[r["index"]].description] for r in results}
    usable = {k: v for k, v in refs.items() if v[0]}
    if usable:
        out["descriptions"] = _drop_per_sample(caption_scores({k: preds[k] for k in usable}, usable, meteor=cfg.meteor))
    else:
        out["reasons"]["descriptions"] = "the data has no reference descriptions"
    keys = DESCRIPTION_FACTS + ACTION_FACTS
    specs = [s for s in DEFAULT_FACTS if s.key in keys] or [FactSpec(k) for k in keys]
    truth = [source[r["index"]].facts for r in results]
    if any(any(t.get(s.key) is not None for s in specs) for t in truth):
        stated = [stated_facts(r["description"], r.get("action_text", "")) for r in results]
        out["facts"] = fact_accuracy(stated, truth, specs)
        # which actions the model takes for which: what a fact's accuracy alone does not tell
        truth = [with_lead_state(f) for f in truth]
        out["facts"]["confusion"] = {k: fact_confusion(stated, truth, k) for k in (*CONFUSION_FACTS, LEAD_STATE)
                                     if any(t.get(k) is not None for t in truth)}
    else:
        out["reasons"]["facts"] = "the data's facts hold none of " + ", ".join(keys)
    answers, answer_refs, cf_pred, cf_ref, predictions = {}, {}, {}, {}, []
    for r in results:
        s = source[r["index"]]
        pairs = list(zip(_qa_subset(s, cfg.qa_per_sample), r["answers"]))
        for j, (qa, answer) in enumerate(pairs):
            key = f"{r['index']}:{j}"
            answers[key], answer_refs[key] = answer, [qa.answer]
            if qa.kind == "counterfactual":
                cf_pred[key], cf_ref[key] = answer, qa.label or qa.answer
        predictions.append(_prediction(s, r, pairs))
    if answers:
        out["answers"] = _drop_per_sample(caption_scores(answers, answer_refs, meteor=cfg.meteor))
    else:
        out["reasons"]["answers"] = "the data has no QA pairs"
    if cf_pred:
        out["counterfactual"] = counterfactual_scores(cf_pred, cf_ref)
    else:
        out["reasons"]["counterfactual"] = "no counterfactual QA pairs among the evaluated ones"
    out["examples"] = [{"index": r["index"], "generated": r["description"],
                        "reference": source[r["index"]].description} for r in results[:5]]
    out[PREDICTIONS] = predictions
    return out


def _prediction(sample, result: dict, pairs: list) -> dict:
    """One line of predictions.jsonl: what the model generated for a sample, beside the references."""
    qa = [{"kind": q.kind, "question": q.question, "answer": a, "reference": q.answer} for q, a in pairs]
    return {"index": int(result["index"]), "description": result["description"], "reference": sample.description,
            "action_text": result.get("action_text", ""), "qa": qa}


def _drop_per_sample(scores: dict) -> dict:
    return {k: v for k, v in scores.items() if k != "per_sample"}


def _score_video(source: SampleSource, results: list[dict], cfg: EvalConfig) -> dict:
    from doe_ros.eval.metrics import RandomConvFeatures, fid

    scored = [r for r in results if "skipped" not in r]
    out: dict = {"num_scored": len(scored), "num_skipped": len(results) - len(scored), "video": {}, "reasons": {}}
    for k in IMAGINE_STEPS:
        label = f"{k * 0.5:.1f}s"
        for prefix, name, metrics in VIDEO_REFERENCES:
            for metric in metrics:
                values = [r[f"{prefix}{metric}_{k}"] for r in scored if f"{prefix}{metric}_{k}" in r]
                key = f"{name}_{metric}_{label}"
                out["video"][key] = float(np.mean(values)) if values else None
                if not values:
                    no_model = name != "copy_last_frame" and scored
                    out["reasons"][key] = "no model (--model none)" if no_model else "no sample has the future frames"
        if k == IMAGINE_STEPS[0]:
            prefix, name, metrics = TEACHER_FORCED
            for metric in metrics:
                values = [r[f"{prefix}{metric}_{k}"] for r in scored if f"{prefix}{metric}_{k}" in r]
                out["video"][f"{name}_{metric}_{label}"] = float(np.mean(values)) if values else None
        imagined = [r["imagined"][k] for r in scored if "imagined" in r]
        real = [r["real"][k] for r in scored if "imagined" in r]
        key = f"model_fid_{label}"
        if len(imagined) >= 2:
            extractor = RandomConvFeatures()
            out["video"][key], out["fid_extractor"] = fid(np.stack(real), np.stack(imagined), extractor)
        else:
            out["video"][key] = None
            out["reasons"][key] = "FID needs at least 2 imagined frames"
    return out


# ------------------------------------------------------------------------------------------- report


def write_report(metrics: dict, out: Path) -> Path:
    """metrics.json + report.md (+ PNGs) in `out`."""
    from doe_ros.eval.metrics.planning import COLLISION_KINDS
    from doe_ros.eval.plots import bars_figure, horizon_figure
    from doe_ros.eval.report import MarkdownReport, write_json

    predictions = metrics.get(PREDICTIONS)
    metrics = {k: v for k, v in metrics.items() if k != PREDICTIONS}
    write_json(out / "metrics.json", metrics)
    if predictions is not None:
        with open(out / PREDICTIONS_FILE, "w", encoding="utf-8") as f:
            f.writelines(json.dumps(p, ensure_ascii=False) + "\n" for p in predictions)
    rep = MarkdownReport(out, f"doe-ros eval {metrics['task']}")
    model = metrics["model"]
    forms = f" (prefill_dtype {model['prefill_dtype']}, decode_weights {model['decode_weights']})" \
        if "prefill_dtype" in model else ""
    rep.text(f"Data `{metrics['data']}`, model `{model['name']}`{forms}"
             + (" (UNTRAINED: numbers are a floor, not a result)" if model.get("untrained") else "")
             + f", {metrics['num_evaluated']} samples in {metrics['seconds']:.1f} s.")
    if metrics["task"] == "planning":
        names = list(metrics["planning"])
        for family, label in (("l2_{}s", "L2 (m), averaged ST-P3/VAD/Doe-1"),
                              ("l2_{}s_uniad", "L2 (m), per-step UniAD"),
                              ("collision_{}s", "collision, ST-P3 grid"),
                              ("collision_doe1_{}s", "collision, OmniDrive grid, Doe-1 mean")):
            rep.heading(label, 3)
            rows = [[n, *[metrics["planning"][n].get(family.format(k)) for k in (1, 2, 3)],
                     metrics["planning"][n].get(family.format("avg").replace("avgs", "avg")),
                     metrics["planning"][n].get("num_samples")] for n in names]
            rep.table(["policy", "1s", "2s", "3s", "avg", "samples"], rows)
        rivals = [n for n in names if n != "expert"]  # the expert's errors are 0 by construction
        rep.heading("error along / across the expert's heading (m, at the waypoint; bias: signed mean)", 3)
        rep.table(["policy", *[f"{axis} {kind} {k}s" for axis in ("longitudinal", "lateral") for kind in ("bias", "abs")
                               for k in (1, 3)]],
                  [[n, *[metrics["planning"][n].get(f"{axis}_{kind}_{k}s") for axis in ("longitudinal", "lateral")
                         for kind in ("bias", "abs") for k in (1, 3)]] for n in rivals])
        if metrics.get("by_scenario"):
            rep.heading("by scenario: L2 3s (m, averaged) / collision 3s (ST-P3) / longitudinal and lateral bias 3s", 3)
            rep.table(["scenario", "samples", *[f"{n} {m}" for n in rivals for m in ("L2", "coll.", "lon.", "lat.")]],
                      [[g, int(by[rivals[0]].get("num_samples", 0)),
                        *[by[n].get(key) for n in rivals
                          for key in ("l2_3s", "collision_3s", "longitudinal_bias_3s", "lateral_bias_3s")]]
                       for g, by in metrics["by_scenario"].items()])
        rep.heading("samples whose plan collides (ST-P3 grid, any step), by why", 3)
        kinds = ["samples", *COLLISION_KINDS]
        rep.table(["policy", *kinds], [[n, *[int(metrics["planning"][n].get(f"collided_{k}", 0)) for k in kinds]]
                                       for n in rivals])
        if predictions is not None:
            rep.text(f"Every sample's plan beside the expert's, and why it collides: `{PREDICTIONS_FILE}`.")
        series = {n.replace("_", "-"): {f"{k}s": metrics["planning"][n].get(f"l2_{k}s") for k in (1, 2, 3)}
                  for n in names}
        rep.figure(horizon_figure(series, "L2 (m, averaged)", "L2 vs horizon"), "l2_vs_horizon")
    elif metrics["task"] == "vqa":
        for section in ("descriptions", "answers"):
            scores = metrics.get(section)
            if scores:
                rep.heading(section, 3)
                keys = [k for k in ("BLEU-4", "ROUGE-L", "CIDEr-D", "METEOR") if k in scores]
                rep.table(keys, [[scores[k] for k in keys]])
        if metrics.get("facts"):
            rep.heading("fact accuracy", 3)
            rep.table(["fact", "accuracy", "compared"],
                      [[k, v["accuracy"], v["compared"]] for k, v in metrics["facts"]["per_fact"].items()])
            for key, conf in (metrics["facts"].get("confusion") or {}).items():
                rep.heading(f"{key}: true (rows) vs stated (columns)", 3)
                rep.table([key, *conf["labels"]],
                          [[t, *(row.get(label, 0) for label in conf["labels"])] for t, row in conf["counts"].items()])
        if metrics.get("counterfactual"):
            cf = metrics["counterfactual"]
            rep.heading(cf["label"], 3)
            rep.table(["category", "AP", "AR"], [[c, v["ap"], v["ar"]] for c, v in cf["per_category"].items()])
        if predictions is not None:
            rep.text(f"Every sample's generated texts beside their references: `{PREDICTIONS_FILE}`.")
        if metrics.get("examples"):
            rep.heading("examples", 3)
            rep.table(["sample", "generated", "reference"],
                      [[e["index"], e["generated"], e["reference"]] for e in metrics["examples"]])
    else:
        v = metrics["video"]
        rep.table(["metric", "model", "copy-last-frame", "copy-last-codes", "tokenizer round trip"],
                  [[f"{m} {t}", *(v.get(f"{name}_{m}_{t}") for _, name, _ in VIDEO_REFERENCES)]
                   for m in VIDEO_METRICS for t in ("0.5s", "1.5s")])
        _, name, _ = TEACHER_FORCED
        rep.text(f"Teacher-forced +0.5 s (each cell from the real cells before it): likeliest code matches "
                 f"{v.get(f'{name}_code_match_0.5s')}, cross-entropy {v.get(f'{name}_nll_0.5s')} nats per code")
        rep.text(f"FID (+0.5 s / +1.5 s): {v.get('model_fid_0.5s')} / {v.get('model_fid_1.5s')} "
                 f"({metrics.get('fid_extractor', 'n/a')})")
        values = {"model": {k: v.get(f"model_{k}") for k in ("psnr_0.5s", "psnr_1.5s")},
                  "copy-last": {k: v.get(f"copy_last_frame_{k}") for k in ("psnr_0.5s", "psnr_1.5s")}}
        rep.figure(bars_figure(values, ["psnr_0.5s", "psnr_1.5s"], "PSNR (dB)"), "psnr")
    for key, reason in (metrics.get("reasons") or {}).items():
        rep.text(f"`{key}`: not computed ({reason})")
    return rep.save()


def headline(metrics: dict) -> dict:
    """The few numbers printed on stdout."""
    task = metrics["task"]
    if task == "planning":
        return {name: {k: m.get(k) for k in ("l2_1s", "l2_2s", "l2_3s", "l2_avg", "collision_avg", "num_samples")}
                for name, m in metrics["planning"].items()}
    if task == "vqa":
        d = metrics.get("descriptions") or {}
        return {"descriptions": {k: d.get(k) for k in ("BLEU-4", "ROUGE-L", "CIDEr-D", "METEOR")},
                "facts_overall": (metrics.get("facts") or {}).get("overall")}
    return metrics["video"]


# ------------------------------------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`doe-ros eval planning|vqa|video --data DIR [--model M] [--workers W] ...`."""
    from doe_ros.model.transformer import DECODE_WEIGHTS_NAMES, PREFILL_DTYPE_NAMES

    parser.add_argument("task", choices=TASKS, help="what to evaluate")
    parser.add_argument("--data", default="", help="shard folder (doe-ros world --format shards)")
    parser.add_argument("--nuscenes-info", default="", help="nuScenes/OmniDrive info pickle (instead of --data)")
    parser.add_argument("--nuscenes-root", default="", help="nuScenes data root (with samples/CAM_FRONT)")
    parser.add_argument("--nuscenes-qa", default="", help="OmniDrive QA root (desc/, vqa/, conv/)")
    parser.add_argument("--model", default="",
                        help="checkpoint folder; 'random' / 'random-tiny' (untrained), 'none' (baselines only); "
                             "default: the built-in model")
    parser.add_argument("--workers", type=int, default=1, help="processes (each loads the model once)")
    parser.add_argument("--stride", type=int, default=1, help="evaluate every n-th sample")
    parser.add_argument("--limit", type=int, default=0, help="at most this many samples (0 = all)")
    parser.add_argument("--history", type=int, default=0, help="frames per input (0 = the model's history)")
    parser.add_argument("--qa-per-sample", type=int, default=2, help="vqa: QA pairs asked per sample")
    parser.add_argument("--no-meteor", action="store_true", help="vqa: skip METEOR (saves the JVM start)")
    parser.add_argument("--direct-plan", action="store_true",
                        help="planning: plan straight from the image, without the description and action "
                             "turns (the nodes' plan_reasoning:=false)")
    parser.add_argument("--device", default="cpu", help="torch device of the model")
    parser.add_argument("--prefill-dtype", default="auto", choices=PREFILL_DTYPE_NAMES,
                        help="linear layers of multi-token passes (auto: bf16 on a CPU with native bf16, "
                             "else int8 on AVX2; weights: exact)")
    parser.add_argument("--decode-weights", default="auto", choices=DECODE_WEIGHTS_NAMES,
                        help="weights of one-token decoding passes (auto: int8 where prefills run in bf16; "
                             "weights: exact)")
    parser.add_argument("--out", default="", help="output folder (default out/eval_TASK)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Evaluate, write metrics.json + report.md, print the headline JSON."""
    from doe_ros.eval.report import jsonable

    cfg = EvalConfig(task=args.task, data=args.data, nuscenes_info=args.nuscenes_info,
                     nuscenes_root=args.nuscenes_root, nuscenes_qa=args.nuscenes_qa, model=args.model,
                     workers=args.workers, stride=args.stride, limit=args.limit, history=args.history,
                     qa_per_sample=args.qa_per_sample, meteor=not args.no_meteor, device=args.device,
                     direct_plan=args.direct_plan, prefill_dtype=args.prefill_dtype,
                     decode_weights=args.decode_weights)
    metrics = evaluate(cfg, progress=not args.no_progress)
    out = Path(args.out or os.path.join("out", f"eval_{args.task}"))
    report = write_report(metrics, out)
    print(json.dumps(jsonable({"task": cfg.task, "model": metrics["model"]["name"], "samples": metrics["num_evaluated"],
                               "samples_per_s": metrics["samples_per_s"], "report": str(report),
                               "headline": headline(metrics)}), sort_keys=True))
    return 0
