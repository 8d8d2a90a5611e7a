"""Open-loop planning metrics: L2 at 1/2/3 s and collision rate, in the conventions of ST-P3/VAD/UniAD/OmniDrive/Doe-1.

All geometry is in the ego frame of the current frame (x forward, y left, yaw counter-clockwise), as
OmniDrive and Doe-1 store `gt_planning` (reference/eval_conventions.md 1.5). Plans are cumulative waypoints
at +0.5 s ... +T*0.5 s; "k s" reads the first 2k waypoints (averaged) or waypoint 2k-1 (per-step).

Which number is which (eval_conventions.md 1.2-1.4):

- `l2_{k}s` — averaged, "ST-P3/VAD/Doe-1" (the headline): mean_n (1/(2k)) sum_{t<2k} e_t (VAD
  `compute_L2(pred[:cur_time], gt[:cur_time])`, Doe-1 `l2[:cur_time].sum() / cur_time / cnt`).
- `l2_{k}s_uniad` — per-step, UniAD default `planning_evaluation_strategy="uniad"`: mean_n e_{2k-1}.
- `collision_{k}s` — ST-P3 lineage geometry (0.5 m grid over +-50 m, axis-aligned 4.084 x 1.85 m ego box
  shifted +0.5 m, vehicles + pedestrians, steps where the GT plan already collides are masked), reduced
  as VAD/GenAD/OccWorld: the fraction of colliding steps among the first 2k, averaged over samples.
- `collision_{k}s_uniad` — same geometry, UniAD reduction: the collision flag at step 2k-1 only.
- `collision_omnidrive_{k}s` — OmniDrive geometry (0.1 m grid, ego box offset +0.5+0.985793 m and rotated
  by each segment's heading, vehicles only, GT-collision steps masked), OmniDrive reduction
  `obj_box_coll.max()`: a sample counts once if any of its first 2k steps collides.
- `collision_doe1_{k}s` — OmniDrive geometry with Doe-1's reduction `coll.mean()` over the first 2k steps.

Collision values are fractions in [0, 1]; the papers print them in percent (x100). `*_avg` is the mean of
the 1 s, 2 s and 3 s values ("Avg." column, eval_conventions.md 1.1).

Where the L2 comes from (no paper reports these; they say why a planner misses):
- `longitudinal_bias_{k}s` / `lateral_bias_{k}s` — the signed error at waypoint 2k-1 along and across the
  expert's heading there (GT yaw; the ego x axis for 2-column plans), averaged over samples: longitudinal
  < 0 is behind the expert (too slow), lateral > 0 is left of it.
- `longitudinal_abs_{k}s` / `lateral_abs_{k}s` — the same components' mean absolute value.
- `collided_samples` and `collided_<kind>` — samples whose plan collides at some step (ST-P3 geometry, the
  whole horizon, GT-collision steps masked), by `collision_kind`: `another_way` (the last waypoint more than
  `APART_M` across the expert's heading: the lateral offset at which UniAD/VAD already give another driving
  command), else `ahead` / `behind` (more than `AHEAD_M` along it at the first colliding step: drove on where
  the expert waited or slowed, or fell behind it), else `other`.

Invalid futures follow VAD (eval_conventions.md 1.6): "`fut_valid_flag` is True only if 6 next samples
exist in the scene ... Invalid samples contribute nothing and are left out of the denominator
(`num_valid`)". OmniDrive's rule is the same ("a sample is scored only if `gt_planning_mask[0].all()`").
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Protocol, Sequence

import numpy as np

# nuScenes detection classes drawn as obstacles. UniAD's `vehicle_id_list = [0, 1, 2, 3, 4, 6, 7]` picks
# car, truck, construction_vehicle, bus, trailer, motorcycle, bicycle from the nuScenes class order.
VEHICLE_CATEGORIES = frozenset(
    {"car", "truck", "construction_vehicle", "bus", "trailer", "motorcycle", "bicycle", "vehicle"}
)
# ST-P3 ORs the `pedestrian` labels in; VAD draws the `human` category too.
HUMAN_CATEGORIES = frozenset({"pedestrian", "human"})

STEP_SECONDS = 0.5  # nuScenes keyframes at 2 Hz (eval_conventions.md 1.1)

# What each key family of `PlanningAccumulator.compute()` means, for labelling tables and reports.
CONVENTIONS = {
    "l2_{k}s": "L2 (m) averaged over the first 2k waypoints: ST-P3/VAD/Doe-1 convention (headline)",
    "l2_{k}s_uniad": "L2 (m) at waypoint 2k-1 only: UniAD per-step convention",
    "collision_{k}s": "collision fraction, ST-P3 grid/box, mean over the first 2k steps (VAD/GenAD/OccWorld)",
    "collision_{k}s_uniad": "collision fraction, ST-P3 grid/box, flag at step 2k-1 (UniAD)",
    "collision_omnidrive_{k}s": "collision fraction, OmniDrive grid/yaw-aware box, any of the first 2k steps (max)",
    "collision_doe1_{k}s": "collision fraction, OmniDrive grid/yaw-aware box, mean over the first 2k steps (Doe-1)",
}
# ... and the error components (not published by any paper: they say why a planner misses; no "avg" key)
TRACK_CONVENTIONS = {
    "longitudinal_bias_{k}s": "signed error (m) at waypoint 2k-1 along the expert's heading (< 0: behind it)",
    "lateral_bias_{k}s": "signed error (m) at waypoint 2k-1 across the expert's heading (> 0: left of it)",
    "longitudinal_abs_{k}s": "mean |error| (m) at waypoint 2k-1 along the expert's heading",
    "lateral_abs_{k}s": "mean |error| (m) at waypoint 2k-1 across the expert's heading",
}
# ... and the samples that collide, by why (`collision_kind`; counts, not fractions)
APART_M = 2.0   # across the expert's heading at the last waypoint: UniAD/VAD's command threshold (eval_conventions 1.5)
AHEAD_M = 1.0   # along it at the first colliding step
COLLISION_KINDS = ("another_way", "ahead", "behind", "other")
SKIPPED = "skipped"  # `PlanningAccumulator.add`'s outcome of a sample left out (invalid future)
COLLIDED_CONVENTIONS = {
    "collided_samples": "samples whose plan collides at some step of the horizon (ST-P3 grid/box, GT steps masked)",
    "collided_another_way": f"... whose last waypoint is more than {APART_M:g} m across the expert's heading "
                            "(another route)",
    "collided_ahead": f"... otherwise more than {AHEAD_M:g} m ahead of the expert at the first colliding step "
                      "(did not wait)",
    "collided_behind": f"... otherwise more than {AHEAD_M:g} m behind the expert at the first colliding step",
    "collided_other": "... the rest",
}


class AgentLike(Protocol):
    """Any box with these attributes (our `Agent`, or the built-in world's `AgentBox`) can be scored."""

    x: float
    y: float
    yaw: float
    length: float
    width: float
    future: np.ndarray | None
    category: str


@dataclass(frozen=True)
class Agent:
    """Another road user now (ego frame) and its future poses (T, 2|3) at the plan's steps.

    NaN rows (or `future=None`) are unknown and occupy nothing, as VAD draws only `gt_agent_fut_mask == 1`.
    """

    x: float
    y: float
    yaw: float
    length: float
    width: float
    future: np.ndarray | None = None
    category: str = "car"


@dataclass(frozen=True)
class CollisionConfig:
    """Geometry of one collision convention: BEV grid, ego footprint, which agents occupy cells."""

    name: str
    resolution: float          # metres per BEV cell
    bound: float               # the grid spans [-bound, bound] on both axes
    ego_length: float = 4.084  # ST-P3 `_C.EGO.HEIGHT`
    ego_width: float = 1.85    # ST-P3 `_C.EGO.WIDTH`
    ego_offset: float = 0.5    # box centre this far ahead of the waypoint
    yaw_aware: bool = False    # rotate the ego box by the segment heading (OmniDrive) or keep it axis-aligned
    min_heading_step: float = 1.0  # OmniDrive: heading 0 when the segment is shorter than this (`delta.norm() < 1`)
    include_humans: bool = True


# ST-P3 `X_BOUND = Y_BOUND = [-50.0, 50.0, 0.5]`, polygon corners `[+-H/2 + 0.5, +-W/2]`, axis-aligned.
STP3 = CollisionConfig(name="stp3", resolution=0.5, bound=50.0, ego_offset=0.5, yaw_aware=False,
                       include_humans=True)
# OmniDrive `planning_utils.py`: `[-50.0, 50.0, 0.1]`, `-self.H / 2. + 0.5 + 0.985793` ("the distance
# between the LiDAR and the IMU(ego)"), box rotated by `atan2` of each segment, `category_index` "vehicle only".
OMNIDRIVE = CollisionConfig(name="omnidrive", resolution=0.1, bound=50.0, ego_offset=0.5 + 0.985793,
                            yaw_aware=True, include_humans=False)


def _plan_pair(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both plans as float64 (N, T, 2|3) arrays of the same N and T (ValueError otherwise)."""
    pred, gt = np.asarray(pred, dtype=np.float64), np.asarray(gt, dtype=np.float64)
    if pred.shape[:2] != gt.shape[:2] or pred.ndim != 3 or pred.shape[-1] < 2 or gt.shape[-1] < 2:
        raise ValueError(f"plans must both be (N, T, 2|3); got pred {pred.shape} and gt {gt.shape}")
    return pred, gt


def l2_errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Per-step Euclidean error on (x, y) only, yaw ignored (all codebases): (N, T, 2|3) x2 -> (N, T)."""
    pred, gt = _plan_pair(pred, gt)
    return np.linalg.norm(pred[..., :2] - gt[..., :2], axis=-1)


def track_errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Per-step (along, across) components of pred - gt in the expert's heading at that step: (N, T, 2|3) x2
    -> (N, T, 2). The heading is the GT yaw (third column); a 2-column GT plan points along the ego x axis."""
    pred, gt = _plan_pair(pred, gt)
    d = pred[..., :2] - gt[..., :2]
    yaw = gt[..., 2] if gt.shape[-1] > 2 else np.zeros(gt.shape[:2])
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def horizon_table(per_step: np.ndarray, mode: str) -> dict[int, float]:
    """Reduce (N, T) per-step values to {k seconds: value}: "avg" = mean of the first 2k, "per_step" = step 2k-1."""
    per_step = np.asarray(per_step, dtype=np.float64)
    steps_per_second = int(round(1.0 / STEP_SECONDS))
    out = {}
    for k in range(1, per_step.shape[1] // steps_per_second + 1):
        n = k * steps_per_second
        if mode == "avg":
            out[k] = float(per_step[:, :n].mean()) if len(per_step) else math.nan
        elif mode == "per_step":
            out[k] = float(per_step[:, n - 1].mean()) if len(per_step) else math.nan
        else:
            raise ValueError(f"mode must be 'avg' or 'per_step', got {mode!r}")
    return out


def _grid_centres(values: np.ndarray, cfg: CollisionConfig) -> np.ndarray:
    """Metric centres of the cells at integer indices `values` (`bx = bound_low + dx/2`, ST-P3 `gen_dx_bx`)."""
    return -cfg.bound + cfg.resolution / 2.0 + values * cfg.resolution


@functools.lru_cache(maxsize=8)
def _ego_cells(cfg: CollisionConfig) -> np.ndarray:
    """Centres (M, 2) of the cells the ego box covers at the origin (skimage `polygon`: centre inside)."""
    n = int(round(2 * cfg.bound / cfg.resolution))
    centres = _grid_centres(np.arange(n), cfg)
    x_lo, x_hi = cfg.ego_offset - cfg.ego_length / 2, cfg.ego_offset + cfg.ego_length / 2
    w = cfg.ego_width / 2
    xs = centres[(centres >= x_lo) & (centres <= x_hi)]
    ys = centres[(centres >= -w) & (centres <= w)]
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    cells = np.stack([gx.ravel(), gy.ravel()], axis=-1)
    cells.setflags(write=False)  # shared through the cache
    return cells


def _ego_footprints(traj: np.ndarray, cfg: CollisionConfig) -> list[np.ndarray]:
    """Per waypoint, centres (M, 2) of the BEV cells under the ego box, rasterised as ST-P3/OmniDrive do."""
    base = _ego_cells(cfg)
    n = int(round(2 * cfg.bound / cfg.resolution))
    dx = cfg.resolution
    origin_idx = cfg.bound / dx - 0.5  # fractional index of the metric origin, (0 - bx) / dx
    prev = np.zeros(2)
    out = []
    for p in traj:
        if not np.all(np.isfinite(p)):
            out.append(np.zeros((0, 2)))
            continue
        cells = base
        if cfg.yaw_aware:
            delta = p - prev
            # OmniDrive: `cur_rotate_angle = atan2(dy, dx)`, set to 0 when `delta.norm() < 1`.
            heading = math.atan2(delta[1], delta[0]) if np.linalg.norm(delta) >= cfg.min_heading_step else 0.0
            c, s = math.cos(heading), math.sin(heading)
            cells = base @ np.array([[c, s], [-s, c]])  # row vectors: v @ R(h)^T = R(h) v
        prev = p
        # Cell index of the box at the origin; OmniDrive rounds the rotated cells back onto the grid
        # (`tmp.round()`), for the axis-aligned box this is exact.
        idx = np.round(cells / dx + origin_idx)
        # Both codebases translate the rasterised box by `traj / dx` and truncate: `(rc + traj/dx).astype(int32)`
        # with integer rc, i.e. a whole-cell shift of floor(p / dx). Cells off the +-50 m grid are dropped
        # (the originals clip them onto the border row, which only matters 50 m out).
        idx = idx + np.floor(p / dx)
        inside = np.all((idx >= 0) & (idx < n), axis=1)
        out.append(_grid_centres(idx[inside], cfg))
    return out


def _counts_as_obstacle(category: str, cfg: CollisionConfig) -> bool:
    """Whether an agent of `category` occupies the grid in this convention (nuScenes names like 'vehicle.car' too)."""
    cat = category.lower()
    if cat in VEHICLE_CATEGORIES or cat.startswith("vehicle."):
        return True
    return cfg.include_humans and (cat in HUMAN_CATEGORIES or cat.startswith("human."))


def _obstacle_tracks(agents: Sequence[AgentLike], steps: int, cfg: CollisionConfig) -> tuple[np.ndarray, np.ndarray]:
    """Future poses (A, steps, 3), NaN where unknown, and half sizes (A, 2) of the agents that count as obstacles."""
    poses, half = [], []
    for agent in agents:
        if not _counts_as_obstacle(agent.category, cfg) or agent.future is None:
            continue
        fut = np.asarray(agent.future, dtype=np.float64)
        track = np.full((steps, 3), np.nan)
        m = min(steps, len(fut))
        track[:m, :2] = fut[:m, :2]
        # A future without yaw keeps the current heading.
        track[:m, 2] = fut[:m, 2] if fut.shape[1] > 2 else agent.yaw
        poses.append(track)
        half.append((agent.length / 2, agent.width / 2))
    return np.array(poses).reshape(-1, steps, 3), np.array(half, dtype=np.float64).reshape(-1, 2)


def _occupied(points: np.ndarray, poses: np.ndarray, half: np.ndarray) -> bool:
    """Whether a cell centre (M, 2) lies in a box (A, 3: x, y, yaw; half sizes (A, 2)); NaN boxes are absent."""
    # VAD draws a box only where `gt_agent_fut_mask == 1`: unknown future poses occupy nothing.
    known = np.all(np.isfinite(poses), axis=1)
    if len(points) == 0 or not known.any():
        return False
    poses, half = poses[known], half[known]
    c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
    rel = points[None, :, :] - poses[:, None, :2]
    # Into each agent's frame, R(yaw)^T (p - centre). Our yaw is already in the ego frame, so VAD's
    # `-(yaw + pi/2)` LiDAR conversion does not apply. Cells count by centre, like skimage `polygon`.
    lx = rel[..., 0] * c + rel[..., 1] * s
    ly = -rel[..., 0] * s + rel[..., 1] * c
    return bool(np.any((np.abs(lx) <= half[:, :1]) & (np.abs(ly) <= half[:, 1:])))


def box_collisions(traj: np.ndarray, agents: Sequence[AgentLike], cfg: CollisionConfig) -> np.ndarray:
    """(T,) bool: does the ego box at waypoint t overlap an obstacle at future step t (`obj_box_col`)."""
    traj = np.asarray(traj, dtype=np.float64)[:, :2]
    poses, half = _obstacle_tracks(agents, len(traj), cfg)
    # Waypoint t (at +(t+1)*0.5 s) meets the boxes at the same future time: UniAD reads
    # `segmentation[0][:, [1,2,3,4,5,6]]`, OmniDrive `bev_seg[1:]` (the current frame prepended then dropped).
    return np.array([_occupied(cells, poses[:, t], half) for t, cells in enumerate(_ego_footprints(traj, cfg))],
                    dtype=bool)


def collision_kind(track: np.ndarray, collided: np.ndarray) -> str | None:
    """Why a plan collides, from its (T, 2) along/across errors (`track_errors` of one sample) and its (T,)
    collision flags: one of COLLISION_KINDS, None when it never collides."""
    if not collided.any():
        return None
    if abs(track[-1, 1]) > APART_M:
        return "another_way"
    along = track[int(np.argmax(collided)), 0]
    return "ahead" if along > AHEAD_M else "behind" if along < -AHEAD_M else "other"


def masked_collisions(pred: np.ndarray, gt: np.ndarray, agents: Sequence[AgentLike],
                      cfg: CollisionConfig) -> np.ndarray:
    """(T,) bool: pred collides at t and the GT plan does not (`m2 = logical_not(gt_box_coll)`, ST-P3/OmniDrive)."""
    return box_collisions(pred, agents, cfg) & ~box_collisions(gt, agents, cfg)


class PlanningAccumulator:
    """Collects batches of plans and reports every L2 and collision convention at once, over all samples or
    over the samples of one group (`add(..., groups=)`, e.g. the scenario)."""

    def __init__(self, stp3: CollisionConfig = STP3, omnidrive: CollisionConfig = OMNIDRIVE):
        """Keep per-sample step errors and collision flags; geometries default to the published ones."""
        self.stp3, self.omnidrive = stp3, omnidrive
        self._errors: list[np.ndarray] = []
        self._track: list[np.ndarray] = []
        self._coll_stp3: list[np.ndarray] = []
        self._coll_omni: list[np.ndarray] = []
        self._groups: list[str] = []  # of each kept sample
        self._kinds: list[str | None] = []  # of each kept sample: `collision_kind`
        self._skipped: list[str] = []  # the group of each skipped sample

    @property
    def num_skipped(self) -> int:
        """Samples left out for an invalid future (VAD rule)."""
        return len(self._skipped)

    @property
    def groups(self) -> list[str]:
        """The groups samples were added under, sorted."""
        return sorted(set(self._groups) | set(self._skipped))

    def add(self, pred: np.ndarray, gt: np.ndarray, valid: np.ndarray,
            agents: Sequence[Sequence[AgentLike]] | None = None, groups: Sequence[str] | None = None
            ) -> list[str | None]:
        """Add N samples: plans (N, T, 2|3), gt validity (N, T) bool, per sample its agents (or None) and its
        group name (or ""). Returns what became of each: SKIPPED (left out), else its `collision_kind` (None:
        no collision)."""
        pred, gt = np.asarray(pred, dtype=np.float64), np.asarray(gt, dtype=np.float64)
        valid = np.asarray(valid, dtype=bool)
        errors, track = l2_errors(pred, gt), track_errors(pred, gt)
        if valid.shape != errors.shape:
            raise ValueError(f"valid must be {errors.shape} like the plans, got {valid.shape}")
        if agents is None:
            agents = [[] for _ in range(len(pred))]
        if groups is None:
            groups = [""] * len(pred)
        if len(agents) != len(pred) or len(groups) != len(pred):
            raise ValueError(f"agents and groups must hold one entry per sample ({len(pred)}), "
                             f"got {len(agents)} and {len(groups)}")
        outcomes: list[str | None] = []
        for i in range(len(pred)):
            # VAD rule: a sample without all T valid future steps is left out of sums and count.
            if not valid[i].all():
                self._skipped.append(str(groups[i]))
                outcomes.append(SKIPPED)
                continue
            if not np.all(np.isfinite(pred[i, :, :2])):
                raise ValueError(f"predicted plan of sample {i} has non-finite waypoints")
            self._errors.append(errors[i])
            self._track.append(track[i])
            self._coll_stp3.append(masked_collisions(pred[i], gt[i], agents[i], self.stp3))
            self._kinds.append(collision_kind(track[i], self._coll_stp3[-1]))
            self._coll_omni.append(masked_collisions(pred[i], gt[i], agents[i], self.omnidrive))
            self._groups.append(str(groups[i]))
            outcomes.append(self._kinds[-1])
        return outcomes

    def compute(self, group: str | None = None) -> dict[str, float]:
        """All metrics as floats (see the module docstring for each key's convention) over every sample, or
        over those of `group`; NaN with no samples."""
        keep = [i for i, g in enumerate(self._groups) if group is None or g == group]
        skipped = sum(1 for g in self._skipped if group is None or g == group)
        out: dict[str, float] = {"num_samples": float(len(keep)), "num_skipped": float(skipped)}
        if not keep:
            return out
        errors = np.stack([self._errors[i] for i in keep])
        stp3 = np.stack([self._coll_stp3[i] for i in keep]).astype(np.float64)
        omni = np.stack([self._coll_omni[i] for i in keep]).astype(np.float64)
        omni_any = np.maximum.accumulate(omni, axis=1)  # max over the first 2k steps == running max at 2k-1
        tables = {
            "l2_{}s": horizon_table(errors, "avg"),
            "l2_{}s_uniad": horizon_table(errors, "per_step"),
            "collision_{}s": horizon_table(stp3, "avg"),
            "collision_{}s_uniad": horizon_table(stp3, "per_step"),
            "collision_omnidrive_{}s": horizon_table(omni_any, "per_step"),
            "collision_doe1_{}s": horizon_table(omni, "avg"),
        }
        for pattern, table in tables.items():
            for k, value in table.items():
                out[pattern.format(k)] = value
            # "Avg." = mean of the 1/2/3 s columns (eval_conventions.md 1.1).
            out[pattern.format("avg").replace("avgs", "avg")] = float(np.mean(list(table.values())))
        track = np.stack([self._track[i] for i in keep])
        for i, axis in enumerate(("longitudinal", "lateral")):
            for kind, values in (("bias", track[..., i]), ("abs", np.abs(track[..., i]))):
                for k, value in horizon_table(values, "per_step").items():
                    out[f"{axis}_{kind}_{k}s"] = value  # TRACK_CONVENTIONS
        kinds = [self._kinds[i] for i in keep]
        out["collided_samples"] = float(sum(k is not None for k in kinds))
        for kind in COLLISION_KINDS:
            out[f"collided_{kind}"] = float(kinds.count(kind))
        return out
