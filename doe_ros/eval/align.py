"""Outputs of the live nodes <-> the input frames they answer, by stamp (DESIGN.md stamp contract).

- A plan (nav_msgs/Path) carries the input image stamp in its header: matched exactly (within
  `STAMP_TOLERANCE_NS`).
- A description (std_msgs/String) has no header. The planner's marker array carries the same
  description as a TEXT marker stamped at the image stamp: that is the stamped match. Without it,
  descriptions are matched by order, but only when every input got exactly one (lockstep replay).
- Imagined frames are stamped +k * step after their input and published back to back per prediction:
  a run of stamps s + step, s + 2 step, ... (at most `horizon` long) belongs to the input stamped s.

Everything that cannot be matched is listed with its stamp and the reason; nothing is dropped silently.
"""

from __future__ import annotations

from bisect import bisect_left
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

STAMP_TOLERANCE_NS = 1_000_000  # 1 ms: stamps are copied, never re-measured


@dataclass(frozen=True)
class Unaligned:
    """An output that matches no input, or an input without an output: which, when, why."""

    topic: str
    stamp_ns: int | None
    reason: str

    def to_dict(self) -> dict:
        """JSON-able form."""
        return {"topic": self.topic, "stamp_ns": self.stamp_ns, "reason": self.reason}


@dataclass
class Alignment:
    """Per input stamp: the plan, description and imagined frames (by step k) the nodes produced."""

    inputs: list[int]
    plans: dict[int, np.ndarray] = field(default_factory=dict)
    descriptions: dict[int, str] = field(default_factory=dict)
    description_source: dict[int, str] = field(default_factory=dict)   # "marker" | "order"
    imagined: dict[int, dict[int, np.ndarray]] = field(default_factory=dict)
    unaligned: list[Unaligned] = field(default_factory=list)


def match_stamp(inputs: Sequence[int], stamp: int, tolerance: int = STAMP_TOLERANCE_NS) -> int | None:
    """The input stamp equal to `stamp` within `tolerance` (inputs sorted), or None."""
    i = bisect_left(inputs, stamp)
    best = None
    for j in (i - 1, i):
        if 0 <= j < len(inputs) and abs(inputs[j] - stamp) <= tolerance:
            if best is None or abs(inputs[j] - stamp) < abs(best - stamp):
                best = inputs[j]
    return best


def _nearest_text(inputs: Sequence[int], stamp: int) -> str:
    if not inputs:
        return "there are no input frames"
    i = min(range(len(inputs)), key=lambda j: abs(inputs[j] - stamp))
    return f"nearest input {inputs[i]} ns is {(stamp - inputs[i]) / 1e6:+.1f} ms away"


def align(inputs: Sequence[int], plans: Sequence[tuple[int, np.ndarray]],
          marker_texts: Sequence[tuple[int, str]], descriptions: Sequence[str],
          imagined: Sequence[tuple[int, np.ndarray]], step_ns: int, horizon: int,
          topics: dict[str, str] | None = None) -> Alignment:
    """Match recorded outputs (in recording order) to the sorted input stamps."""
    names = {"plan": "/doe/plan", "markers": "/doe/plan_markers", "description": "/doe/description",
             "imagined": "/doe/imagined/image", **(topics or {})}
    inputs = sorted(int(s) for s in inputs)
    out = Alignment(inputs=inputs)
    for stamp, plan in plans:
        key = match_stamp(inputs, stamp)
        if key is None:
            out.unaligned.append(Unaligned(names["plan"], stamp, "header stamp matches no input frame; "
                                           + _nearest_text(inputs, stamp)))
        elif key in out.plans:
            out.unaligned.append(Unaligned(names["plan"], stamp, "a second plan for the same input frame (first kept)"))
        else:
            out.plans[key] = np.asarray(plan, dtype=np.float64)
    for stamp, text in marker_texts:
        key = match_stamp(inputs, stamp)
        if key is None:
            out.unaligned.append(Unaligned(names["markers"], stamp, "marker stamp matches no input frame; "
                                           + _nearest_text(inputs, stamp)))
        elif key not in out.descriptions:
            out.descriptions[key], out.description_source[key] = text, "marker"
    _align_descriptions_by_order(out, descriptions, names["description"])
    _align_imagined(out, imagined, step_ns, horizon, names["imagined"])
    for key in inputs:
        if key not in out.plans:
            out.unaligned.append(Unaligned(names["plan"], key, "no plan was recorded for this input frame"))
    return out


def _align_descriptions_by_order(out: Alignment, descriptions: Sequence[str], topic: str) -> None:
    """Unstamped descriptions: usable by order only when there is exactly one per input frame."""
    missing = [k for k in out.inputs if k not in out.descriptions]
    if not missing:
        return
    if len(descriptions) == len(out.inputs):
        for key, text in zip(out.inputs, descriptions):
            if key not in out.descriptions:
                out.descriptions[key], out.description_source[key] = text, "order"
        return
    for key in missing:
        out.unaligned.append(Unaligned(topic, key, f"std_msgs/String has no stamp and no stamped plan marker carried "
                                                   f"this frame's text; {len(descriptions)} descriptions for "
                                                   f"{len(out.inputs)} inputs cannot be matched by order"))


def _align_imagined(out: Alignment, imagined: Sequence[tuple[int, np.ndarray]], step_ns: int, horizon: int,
                    topic: str) -> None:
    """Group back-to-back runs of +step stamps and attach each run to the input one step before it."""
    group: list[tuple[int, np.ndarray]] = []

    def flush() -> None:
        if not group:
            return
        base_stamp = group[0][0] - step_ns
        key = match_stamp(out.inputs, base_stamp)
        if key is None:
            for stamp, _ in group:
                out.unaligned.append(Unaligned(topic, stamp, f"its prediction starts at {group[0][0]} ns, and "
                                               f"{step_ns / 1e9:g} s before that is no input frame; "
                                               + _nearest_text(out.inputs, base_stamp)))
        elif key in out.imagined:
            out.unaligned.append(Unaligned(topic, group[0][0], "a second prediction for the same input (first kept)"))
        else:
            out.imagined[key] = {k: img for k, (_, img) in enumerate(group, start=1)}
        group.clear()

    for stamp, image in imagined:
        continues = group and abs(stamp - (group[-1][0] + step_ns)) <= STAMP_TOLERANCE_NS and len(group) < horizon
        if not continues:
            flush()
        group.append((int(stamp), image))
    flush()
