"""Description fact accuracy: compare facts parsed from a generated description with the ground-truth facts.

The narrator (doe_ros/world/narrator.py, `parse_facts(text)`) turns text into a dict; this module only
compares dicts. A fact is scored on a sample when the GT has it (key present, not None); a generated dict
that lacks it counts as wrong. Distances and speeds count as right within a tolerance, the rest must match.
This is our own metric for the built-in world (no published convention to follow).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence


@dataclass(frozen=True)
class FactSpec:
    """One fact: its key in the dicts, and an absolute tolerance (None = exact match)."""

    key: str
    tolerance: float | None = None


DEFAULT_FACTS = (
    FactSpec("lane_index"),
    FactSpec("lane_count"),
    FactSpec("lead_present"),
    FactSpec("lead_distance", tolerance=2.0),    # metres
    FactSpec("lead_rel_speed", tolerance=1.0),   # m/s
    FactSpec("action"),
)


def _matches(pred, gt, spec: FactSpec) -> bool:
    """Whether a generated value equals the GT (or lies within the spec's tolerance)."""
    if pred is None:
        return False
    if spec.tolerance is None:
        return pred == gt
    try:
        pred, gt = float(pred), float(gt)
    except (TypeError, ValueError):
        return False
    return math.isfinite(pred) and abs(pred - gt) <= spec.tolerance


def fact_accuracy(predicted: Sequence[dict], truth: Sequence[dict],
                  specs: Sequence[FactSpec] = DEFAULT_FACTS) -> dict:
    """Per-fact accuracy, `overall` (all compared facts pooled) and counts; NaN for a fact never in the GT."""
    if len(predicted) != len(truth):
        raise ValueError(f"need one predicted dict per GT dict, got {len(predicted)} and {len(truth)}")
    out: dict = {"num_samples": len(truth), "per_fact": {}}
    right_total = compared_total = 0
    for spec in specs:
        compared = right = 0
        for pred, gt in zip(predicted, truth):
            if gt.get(spec.key) is None:
                continue
            compared += 1
            right += _matches(pred.get(spec.key), gt[spec.key], spec)
        out["per_fact"][spec.key] = {"accuracy": right / compared if compared else math.nan,
                                     "right": right, "compared": compared}
        right_total += right
        compared_total += compared
    out["overall"] = right_total / compared_total if compared_total else math.nan
    return out


LEAD_STATE = "lead"  # derived fact: one of LEAD_STATES
LEAD_STATES = ("none", "far", "near")  # no lead vehicle / "more than 50 m ahead" (no numbers) / a distance stated


def with_lead_state(facts: dict) -> dict:
    """`facts` plus LEAD_STATE where `lead_present` is known: which of the three lead sentences applies, so a
    confusion table shows whether a missed distance was a wrong number or no number at all."""
    if facts.get("lead_present") is None:
        return dict(facts)
    none, far, near = LEAD_STATES
    state = none if not facts["lead_present"] else far if facts.get("lead_far") else near
    return {**facts, LEAD_STATE: state}


NOT_STATED = "(not stated)"  # a confusion table's column for a generated text that states no value


def fact_confusion(predicted: Sequence[dict], truth: Sequence[dict], key: str) -> dict:
    """How the generated values of one exact-match fact (e.g. the action) spread over its true values:
    {"labels": every value seen, sorted, "counts": {true value: {generated value or NOT_STATED: n}}}, over
    the samples whose GT has the fact. Values are keyed by their str() (JSON object keys)."""
    if len(predicted) != len(truth):
        raise ValueError(f"need one predicted dict per GT dict, got {len(predicted)} and {len(truth)}")
    counts: dict[str, dict[str, int]] = {}
    for pred, gt in zip(predicted, truth):
        if gt.get(key) is None:
            continue
        stated = NOT_STATED if pred.get(key) is None else str(pred[key])
        row = counts.setdefault(str(gt[key]), {})
        row[stated] = row.get(stated, 0) + 1
    seen = {label for row in counts.values() for label in row} | set(counts)
    labels = sorted(seen - {NOT_STATED}) + ([NOT_STATED] if NOT_STATED in seen else [])
    return {"labels": labels, "counts": {t: counts[t] for t in sorted(counts)}}
