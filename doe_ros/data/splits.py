"""Named dataset splits of the built-in world, and the rule that keeps training away from evaluation.

The held-out split `heldout-v1` is every built-in scenario x seeds 900000..900099. No training split
may contain any of those (scenario, seed) pairs: `check_disjoint` raises, and both `write_shards` and
`doe-ros world --split train` call it before writing anything.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from doe_ros.errors import UserError
from doe_ros.world.config import SCENARIOS


@dataclass(frozen=True)
class HeldOutSplit:
    """A fixed evaluation set: scenarios x a contiguous seed range [first_seed, first_seed + count)."""

    name: str
    scenarios: tuple[str, ...]
    first_seed: int
    count: int

    @property
    def seeds(self) -> range:
        """The held-out seeds (the same for every scenario)."""
        return range(self.first_seed, self.first_seed + self.count)

    def contains(self, scenario: str, seed: int) -> bool:
        """Whether (scenario, seed) belongs to the held-out set."""
        return scenario in self.scenarios and seed in self.seeds

    def pairs(self) -> list[tuple[str, int]]:
        """Every (scenario, seed) of the split, scenario-major."""
        return [(s, k) for s in self.scenarios for k in self.seeds]


HELDOUT_SPLIT = HeldOutSplit(name="heldout-v1", scenarios=SCENARIOS, first_seed=900_000, count=100)
TRAIN_SPLIT = "train"
# CLI split names -> the name recorded in manifests and bag metadata.
SPLIT_NAMES: dict[str, str] = {"train": TRAIN_SPLIT, "heldout": HELDOUT_SPLIT.name}


def check_disjoint(train_seeds: Iterable[int], scenario: str | None = None, what: str = "training split") -> None:
    """Raise UserError if any seed (of `scenario`, or of any scenario when None) is held out."""
    seeds = sorted({int(s) for s in train_seeds})
    scenarios = HELDOUT_SPLIT.scenarios if scenario is None else (scenario,)
    clash = [s for s in seeds if any(HELDOUT_SPLIT.contains(sc, s) for sc in scenarios)]
    if clash:
        shown = ", ".join(str(s) for s in clash[:5]) + (" ..." if len(clash) > 5 else "")
        raise UserError(
            f"{what} overlaps the held-out split {HELDOUT_SPLIT.name!r} ({len(clash)} seed(s): {shown}); "
            f"expected training seeds outside {HELDOUT_SPLIT.first_seed}..{HELDOUT_SPLIT.seeds[-1]}"
        )


def check_heldout(scenario: str, seeds: Iterable[int]) -> None:
    """Raise UserError unless every seed of `scenario` lies inside the held-out split."""
    outside = [int(s) for s in seeds if not HELDOUT_SPLIT.contains(scenario, int(s))]
    if outside:
        raise UserError(
            f"seeds {outside[:5]} of scenario {scenario!r} are not in the held-out split {HELDOUT_SPLIT.name!r}; "
            f"expected seeds {HELDOUT_SPLIT.first_seed}..{HELDOUT_SPLIT.seeds[-1]}"
        )
