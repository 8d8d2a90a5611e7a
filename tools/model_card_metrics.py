#!/usr/bin/env python3
"""Print the quality tables of models/doe_builtin/MODEL.md from `doe-ros eval` outputs (no hand-copied numbers).

    tools/model_card_metrics.py --planning out/card/planning --planning-direct out/card/planning_direct \
        --vqa out/card/vqa --video out/card/video

(--vqa and --video may be left out: the tables of the sections given.)

Each folder holds the metrics.json that `doe-ros eval TASK --out FOLDER` wrote.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


def load(folder: Path | None) -> dict | None:
    """metrics.json of an eval output folder (None when not given)."""
    return None if folder is None else json.loads((folder / "metrics.json").read_text(encoding="utf-8"))


def num(v, digits: int = 2, pct: bool = False) -> str:
    """A table cell: '-' for missing/NaN, percentages with one decimal."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{100 * v:.1f}%" if pct else f"{v:.{digits}f}"


def planning_table(m: dict, direct: dict | None) -> list[str]:
    """L2 in both conventions and collisions: model (reasoned / direct), constant velocity, expert."""
    rows = [("model, reasoned (o -> d -> a)", m["planning"]["model"])]
    if direct is not None:
        rows.append(("model, direct (o -> a)", direct["planning"]["model"]))
    rows += [("constant velocity", m["planning"]["constant_velocity"]), ("expert (GT)", m["planning"]["expert"])]
    out = [f"Held-out samples: {m['num_evaluated']} ({m['data']}).", "",
           "| planner | L2 1s | L2 2s | L2 3s | L2 1s UniAD | L2 2s UniAD | L2 3s UniAD | coll. 1s | coll. 2s | coll. 3s |"
           " coll. 3s OmniDrive |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in rows:
        out.append(f"| {name} | {num(r['l2_1s'])} | {num(r['l2_2s'])} | {num(r['l2_3s'])} | {num(r['l2_1s_uniad'])} | "
                   f"{num(r['l2_2s_uniad'])} | {num(r['l2_3s_uniad'])} | {num(r['collision_1s'], pct=True)} | "
                   f"{num(r['collision_2s'], pct=True)} | {num(r['collision_3s'], pct=True)} | "
                   f"{num(r['collision_omnidrive_3s'], pct=True)} |")
    return out


def scenario_table(m: dict, direct: dict | None) -> list[str]:
    """Per scenario: L2 at 3 s, ST-P3 collisions at 3 s and the longitudinal / lateral bias at 3 s of each planner."""
    runs = [("reasoned", m, "model")] + ([("direct", direct, "model")] if direct is not None else []) \
        + [("constant velocity", m, "constant_velocity")]
    out = ["| scenario | samples | " + " | ".join(f"L2 3s {n}" for n, _, _ in runs) + " | "
           + " | ".join(f"coll. 3s {n}" for n, _, _ in runs) + " | "
           + " | ".join(f"along / across 3s {n}" for n, _, _ in runs) + " |",
           "|---|---|" + "---|" * (3 * len(runs))]
    for g in m["by_scenario"]:
        rows = [run["by_scenario"][g][key] for _, run, key in runs]
        out.append(f"| {g} | {int(rows[0]['num_samples'])} | " + " | ".join(num(r["l2_3s"]) for r in rows) + " | "
                   + " | ".join(num(r["collision_3s"], pct=True) for r in rows) + " | "
                   + " | ".join(f"{r['longitudinal_bias_3s']:+.2f} / {r['lateral_bias_3s']:+.2f}" for r in rows) + " |")
    return out


def vqa_tables(m: dict) -> list[str]:
    """Fact accuracy per fact, caption scores of descriptions and answers, counterfactual keyword AP/AR."""
    f = m["facts"]
    out = [f"Held-out samples: {m['num_evaluated']}. Facts parsed from the generated description (and the action from "
           "the generated action in words) with `narrator.parse_facts`; distance within 2 m, relative speed within 1 m/s.",
           "", "| fact | accuracy | right / compared |", "|---|---|---|"]
    for key, r in f["per_fact"].items():
        out.append(f"| {key} | {num(r['accuracy'], pct=True)} | {r['right']} / {r['compared']} |")
    out.append(f"| **all facts pooled** | **{num(f['overall'], pct=True)}** | |")
    out += ["", "| text | BLEU-4 | ROUGE-L | CIDEr-D | METEOR |", "|---|---|---|---|---|"]
    for name in ("descriptions", "answers"):
        s = m.get(name) or {}
        out.append(f"| {name} | {num(s.get('BLEU-4'), 3)} | {num(s.get('ROUGE-L'), 3)} | {num(s.get('CIDEr-D'), 3)} | "
                   f"{num(s.get('METEOR'), 3)} |")
    cf = m.get("counterfactual")
    if cf:
        out += ["", f"Counterfactual answers ({cf['label']}): AP {num(cf['ap_mean'], 3)}, AR {num(cf['ar_mean'], 3)}."]
    return out


def video_table(m: dict) -> list[str]:
    """PSNR/SSIM of imagined frames vs copying the last frame, and the references in the model's token space."""
    v = m["video"]
    out = [f"Held-out samples scored: {m['num_scored']} (frames imagined along the GT plan, compared at the model's "
           "input size).", "",
           "| | PSNR +0.5 s | PSNR +1.5 s | SSIM +0.5 s | SSIM +1.5 s | codes matching +0.5 s | +1.5 s |",
           "|---|---|---|---|---|---|---|"]
    for name, key in (("model", "model"), ("copy last frame", "copy_last_frame"),
                      ("copy last frame's codes", "copy_last_codes"), ("tokenizer round trip", "tokenizer")):
        match = [v.get(f"{key}_code_match_{t}") for t in ("0.5s", "1.5s")]
        out.append(f"| {name} | {num(v[f'{key}_psnr_0.5s'])} | {num(v[f'{key}_psnr_1.5s'])} | "
                   f"{num(v[f'{key}_ssim_0.5s'], 3)} | {num(v[f'{key}_ssim_1.5s'], 3)} | "
                   + " | ".join(num(x, pct=True) for x in match) + " |")
    tf_match, tf_nll = v.get("model_teacher_forced_code_match_0.5s"), v.get("model_teacher_forced_nll_0.5s")
    if tf_match is not None:
        out += ["", f"Teacher-forced (+0.5 s, each cell predicted from the real cells before it, no guidance): the "
                f"model's likeliest code matches the real frame's at {num(tf_match, pct=True)} of cells, "
                f"cross-entropy {num(tf_nll, 3)} nats per code."]
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--planning", type=Path, required=True)
    p.add_argument("--planning-direct", type=Path)
    p.add_argument("--vqa", type=Path)
    p.add_argument("--video", type=Path)
    a = p.parse_args(argv)
    planning, direct = load(a.planning), load(a.planning_direct)
    lines = ["### Planning", "", *planning_table(planning, direct), ""]
    if planning.get("by_scenario"):
        lines += ["By scenario (signed errors along / across the expert's heading at 3 s, m: along < 0 is behind "
                  "it, across > 0 left of it):", "", *scenario_table(planning, direct), ""]
    if a.vqa:
        lines += ["### Perception and QA", "", *vqa_tables(load(a.vqa)), ""]
    if a.video:
        lines += ["### Prediction", "", *video_table(load(a.video))]
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
