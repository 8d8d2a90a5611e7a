"""Counterfactual-reasoning AP/AR per category (safety, collision, red light, drivable area), keyword based.

OmniDrive's protocol (reference/eval_conventions.md 2.3): each counterfactual answer is reduced to a set of
category keywords; per category c, over the counterfactual QA set,
`AP_c = TP_c / #pred_c`, `AR_c = TP_c / #GT_c`, and "a sample is a true positive for c when both the
extracted keyword set and the GT set contain c". OmniDrive extracts keywords with GPT-4 (NVlabs/OmniDrive#15)
and its scripts are not public, so this module uses a deterministic regex extractor instead: the output is
labelled `"method": "keyword"` and is *not* OmniDrive's GPT-based number.

GT may be answers (text, run through the same extractor) or category sets from the rule checklist
(OmniDrive `describe_simulated`: "Run the red light", "Out of the drivable area", "Collide with: ...",
"Relatively safe" when none applies; the built-in world's labels "safe" | "collision" | "offroad").
"""

from __future__ import annotations

import math
import re

CATEGORIES = ("safety", "collision", "red_light", "drivable_area")
HAZARDS = ("collision", "red_light", "drivable_area")
EXTRACTOR = "regex-v1"
LABEL = "keyword-AP/AR (regex), not OmniDrive's GPT-based extractor"

_WORD = r"[a-z']+"
# A hazard phrase (and "safe") preceded within NEGATION_WINDOW words by one of these is negated:
# "will not collide", "no risk of collision", "avoids the collision", "not safe".
NEGATION_WINDOW = 3
_NEGATORS = frozenset({"no", "not", "never", "without", "nor", "cannot", "can't", "won't", "wouldn't",
                       "doesn't", "don't", "isn't", "avoid", "avoids", "avoided", "avoiding"})
_PATTERNS = {
    # "Collide with: <obj> at (x, y)" in the checklist; "collision", "crash into" in free text.
    "collision": re.compile(r"\bcollid\w*|\bcollision\w*|\bcrash\w*"),
    # "Run the red light": running/violating a red light, not merely seeing one.
    "red_light": re.compile(r"\b(?:run|runs|running|ran)\s+(?:through\s+)?(?:the\s+|a\s+)?red(?:[\s-]+traffic)?"
                            r"[\s-]+lights?\b|\bviolat\w*\s+(?:the\s+|a\s+)?red(?:[\s-]+traffic)?[\s-]+lights?\b"
                            r"|\bred[\s-]+light\s+(?:violation|running)\b"),
    # "Out of the drivable area": leaving it, not "stays within the drivable area".
    "drivable_area": re.compile(r"\b(?:out\s+of|outside(?:\s+of)?|leav\w*|exit\w*|off)\s+(?:the\s+)?"
                                r"(?:drivable|driveable)\s+area\b|\boff[\s-]?road\b"
                                r"|\b(?:out\s+of|leav\w*|off)\s+(?:the\s+)?road\b"),
    # "Relatively safe"; word boundaries keep "unsafe" out.
    "safety": re.compile(r"\bsafe(?:ly|ty)?\b"),
}
# The built-in world's checklist labels (doe_ros/world QAPair.label) -> categories.
WORLD_LABELS = {"safe": "safety", "collision": "collision", "offroad": "drivable_area",
                "red_light": "red_light"}


def _negated(text: str, start: int) -> bool:
    """Whether one of the NEGATION_WINDOW words before `start` negates the phrase there."""
    before = re.findall(_WORD, text[:start])[-NEGATION_WINDOW:]
    return any(w in _NEGATORS for w in before)


def extract_categories(text: str) -> set[str]:
    """The categories an answer asserts; "safety" only when no hazard is asserted (checklist: "if none applies")."""
    text = text.lower()
    found = set()
    for category, pattern in _PATTERNS.items():
        if any(not _negated(text, m.start()) for m in pattern.finditer(text)):
            found.add(category)
    if found & set(HAZARDS):
        found.discard("safety")
    return found


def _as_categories(ref) -> set[str]:
    """GT as a category set: text is run through the extractor, labels/sets are validated."""
    if isinstance(ref, str):
        if ref in WORLD_LABELS:
            return {WORLD_LABELS[ref]}
        return extract_categories(ref)
    cats = {WORLD_LABELS.get(c, c) for c in ref}
    unknown = cats - set(CATEGORIES)
    if unknown:
        raise ValueError(f"unknown counterfactual categories {sorted(unknown)}; expected {CATEGORIES}")
    return cats


def counterfactual_scores(predictions: dict, references: dict) -> dict:
    """AP/AR per category for {id: generated answer} vs {id: GT answer text | label | set of categories}."""
    if set(predictions) != set(references):
        raise ValueError("predictions and references must have the same ids")
    per_category = {c: {"tp": 0, "num_pred": 0, "num_gt": 0} for c in CATEGORIES}
    for key, answer in predictions.items():
        pred, gt = extract_categories(answer), _as_categories(references[key])
        for c in CATEGORIES:
            per_category[c]["num_pred"] += c in pred
            per_category[c]["num_gt"] += c in gt
            per_category[c]["tp"] += (c in pred) and (c in gt)
    for stats in per_category.values():
        # An empty denominator leaves the ratio undefined (NaN), not 0 or 1.
        stats["ap"] = stats["tp"] / stats["num_pred"] if stats["num_pred"] else math.nan
        stats["ar"] = stats["tp"] / stats["num_gt"] if stats["num_gt"] else math.nan
    aps = [s["ap"] for s in per_category.values() if not math.isnan(s["ap"])]
    ars = [s["ar"] for s in per_category.values() if not math.isnan(s["ar"])]
    return {
        "method": "keyword",
        "extractor": EXTRACTOR,
        "label": LABEL,
        "num_samples": len(predictions),
        "per_category": per_category,
        "ap_mean": sum(aps) / len(aps) if aps else math.nan,
        "ar_mean": sum(ars) / len(ars) if ars else math.nan,
    }
