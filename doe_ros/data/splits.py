"""Named dataset splits of the built-in world, and the rule that keeps training away from evaluation.

Two evaluation splits, every built-in scenario x a seed range: `heldout-v1` (seeds 900000..900099), where
the reported numbers are measured, and `val-v1` (seeds 800000..800099), where settings that are chosen by
measurement (decoding parameters) are chosen, so the held-out numbers stay unbiased. No training split may
contain any of those (scenario, seed) pairs: `check_disjoint` raises, and both `write_shards` and
`doe-ros world --split train` call it before writing anything.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from doe_ros.errors import UserError
from doe_ros.world.config import SCENARIOS


@dataclass(frozen=True)
class EvalSplit:
    """A fixed evaluation set, never trained on: scenarios x the seeds [first_seed, first_seed + count)."""

    name: str
    scenarios: tuple[str, ...]
    first_seed: int
    count: int
    kind: str = "held-out"  # what it is for, in messages: "held-out" (reported metrics) or "validation"

    @property
    def seeds(self) -> range:
        """The split's seeds (the same for every scenario)."""
        return range(self.first_seed, self.first_seed + self.count)

    def contains(self, scenario: str, seed: int) -> bool:
        """Whether (scenario, seed) belongs to the split."""
        return scenario in self.scenarios and seed in self.seeds

    def pairs(self) -> list[tuple[str, int]]:
        """Every (scenario, seed) of the split, scenario-major."""
        return [(s, k) for s in self.scenarios for k in self.seeds]


HELDOUT_SPLIT = EvalSplit(name="heldout-v1", scenarios=SCENARIOS, first_seed=900_000, count=100)
VALIDATION_SPLIT = EvalSplit(name="val-v1", scenarios=SCENARIOS, first_seed=800_000, count=100, kind="validation")
EVAL_SPLITS = {"heldout": HELDOUT_SPLIT, "val": VALIDATION_SPLIT}  # CLI name -> split; never trained on
TRAIN_SPLIT = "train"
# CLI split names -> the name recorded in manifests and bag metadata.
SPLIT_NAMES: dict[str, str] = {TRAIN_SPLIT: TRAIN_SPLIT, **{k: v.name for k, v in EVAL_SPLITS.items()}}


def is_eval_split(name: str) -> bool:
    """Whether a recorded split name is one of the evaluation splits (kept out of training)."""
    return any(name == split.name for split in EVAL_SPLITS.values())


def check_disjoint(train_seeds: Iterable[int], scenario: str | None = None, what: str = "training split") -> None:
    """Raise UserError if any seed (of `scenario`, or of any scenario when None) is in an evaluation split."""
    seeds = sorted({int(s) for s in train_seeds})
    for split in EVAL_SPLITS.values():
        scenarios = split.scenarios if scenario is None else (scenario,)
        clash = [s for s in seeds if any(split.contains(sc, s) for sc in scenarios)]
        if clash:
            shown = ", ".join(str(s) for s in clash[:5]) + (" ..." if len(clash) > 5 else "")
            raise UserError(
                f"{what} overlaps the {split.kind} split {split.name!r} ({len(clash)} seed(s): {shown}); "
                f"expected training seeds outside {split.first_seed}..{split.seeds[-1]}"
            )


def check_heldout(scenario: str, seeds: Iterable[int], split: EvalSplit = HELDOUT_SPLIT) -> None:
    """Raise UserError unless every seed of `scenario` lies inside `split` (an evaluation split)."""
    outside = [int(s) for s in seeds if not split.contains(scenario, int(s))]
    if outside:
        raise UserError(
            f"seeds {outside[:5]} of scenario {scenario!r} are not in the {split.kind} split {split.name!r}; "
            f"expected seeds {split.first_seed}..{split.seeds[-1]}"
        )
