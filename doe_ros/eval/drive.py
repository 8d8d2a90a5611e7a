"""`doe-ros drive`: closed-loop driving in the built-in world with the model (or a baseline) at the wheel.

Every 0.5 s the rendered front-camera frame joins the history and the policy plans 3 s ahead; the ego
tracks the plan with a kinematic bicycle under steering/acceleration limits (doe_ros/eval/tracking.py)
for one step; highway-env traffic reacts. Policies: `model` (DoeWorldModel.plan on the camera history),
`expert` (the IDM/MOBIL expert driving the ego itself: the reference), `constant-velocity` (the last
executed motion repeated, the straight-ahead speed on the first step).

Per episode, and averaged per policy:

- collision: the ego crashed (highway-env's collision flag); the episode ends there.
- off-road: the ego centre left the lane surfaces (the world's drivable grid); the episode ends there.
- route_completion: share of the requested steps driven before a collision / leaving the road / the road's end.
- progress (EP): the ego's final position projected onto the expert's path of the same seed and length,
  as a share of the expert's progress, clipped to [0, 1]; 1 when the expert moved less than
  `MIN_EXPERT_PROGRESS` (NAVSIM normalises by PDM-Closed the same way).
- TTC: both the ego and each car ahead keep their current speed and heading for `ttc_horizon_s`; the
  first time their boxes overlap is the time to collision. TTC = 1 unless it drops below
  `ttc_threshold_s` (nuPlan's `time_to_collision_within_bound` bound 0.95 s, recalled) at some step.
- comfort (C): 1 if longitudinal/lateral acceleration, yaw rate/acceleration and jerk from the 2 Hz poses
  stay inside nuPlan's `ego_is_comfortable` bounds (values recalled from nuplan-devkit; see ComfortLimits).
- PDMS-style composite, following NAVSIM v1 (reference/eval_conventions.md 5):
  `PDMS = NC * DAC * (5 * EP + 5 * TTC + 2 * C) / 12`, NC = 0 on a collision else 1 (NAVSIM's NC is
  at-fault with 1/2 for some cases; highway-env does not assign fault), DAC = 0 off-road else 1.
  NAVSIM scores a 4 s non-reactive log replay; this is a reactive closed loop, so the numbers are
  "PDMS-style", not comparable with navtest.

The imagined closed loop (model only): after `imagined_warmup` real steps the model plans on frames it
imagined itself (imagine along its own first waypoint -> plan on that imagined frame -> ...), for
`imagined_steps` steps, while the simulator rolls out the same plans through the tracker. Per step:
PSNR/SSIM of the imagined frame vs the simulator's frame (and of the branch frame, copy-last-frame),
and the error between the pose the model believes it reached (its waypoints composed) and the
simulator's pose.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from doe_ros.errors import UserError
from doe_ros.eval.tracking import PlanTracker, TrackerConfig, constant_velocity_plan

POLICIES = ("model", "expert", "constant-velocity")
MIN_EXPERT_PROGRESS = 5.0   # m; below it EP is 1 (NAVSIM: no progress to compare with)
PDMS_WEIGHTS = {"progress": 5.0, "ttc": 5.0, "comfort": 2.0}   # NAVSIM v1 weighted terms
PLAN_STEPS = 6


@dataclass(frozen=True)
class ComfortLimits:
    """nuPlan `ego_is_comfortable` bounds (recalled from nuplan-devkit's metric config; check before citing)."""

    max_lon_accel: float = 2.40      # m/s^2
    min_lon_accel: float = -4.05     # m/s^2
    max_abs_lat_accel: float = 4.89  # m/s^2
    max_abs_yaw_rate: float = 0.95   # rad/s
    max_abs_yaw_accel: float = 1.93  # rad/s^2
    max_abs_lon_jerk: float = 4.13   # m/s^3
    max_abs_mag_jerk: float = 8.37   # m/s^3


@dataclass(frozen=True)
class DriveConfig:
    """One closed-loop run: scenario, seeds, policies, lengths and the metric settings."""

    scenario: str = "highway"
    episodes: int = 4
    seed: int = 900_000
    steps: int = 20
    policies: tuple[str, ...] = POLICIES
    model: str = ""
    device: str = "cpu"
    imagined_warmup: int = 2
    imagined_steps: int = 4
    videos: int = 2
    video_format: str = "mp4"
    ttc_threshold_s: float = 0.95
    ttc_horizon_s: float = 3.0
    ttc_dt_s: float = 0.1
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    comfort: ComfortLimits = field(default_factory=ComfortLimits)


# ------------------------------------------------------------------------------------------- metrics


def time_to_collision(state, cfg: DriveConfig) -> float:
    """Seconds until the ego box meets a car ahead, both at constant speed and heading (inf if never)."""
    from doe_ros.world.geometry import box_corners, boxes_overlap, relative_pose

    ego = state.ego_pose
    ahead = [a for a in state.agents if relative_pose(ego, a.pose)[0] > 0.0]
    if not ahead:
        return math.inf
    ts = np.arange(0.0, cfg.ttc_horizon_s + 1e-9, cfg.ttc_dt_s)
    v = max(float(state.ego_speed), 0.0)
    ego_boxes = box_corners(ego[0] + v * math.cos(ego[2]) * ts, ego[1] + v * math.sin(ego[2]) * ts,
                            np.full_like(ts, ego[2]), *state.ego_size)                      # (T, 4, 2)
    poses = np.array([a.pose for a in ahead])                                                # (A, 3)
    speeds = np.array([a.speed for a in ahead])[:, None]
    ax = poses[:, :1] + speeds * np.cos(poses[:, 2:3]) * ts
    ay = poses[:, 1:2] + speeds * np.sin(poses[:, 2:3]) * ts
    dims = np.array([[a.length, a.width] for a in ahead])
    other = box_corners(ax, ay, np.broadcast_to(poses[:, 2:3], ax.shape), dims[:, :1], dims[:, 1:])
    hit = boxes_overlap(ego_boxes[None], other)                                              # (A, T)
    first = np.flatnonzero(hit.any(axis=0))
    return float(ts[first[0]]) if len(first) else math.inf


def comfort_values(poses: np.ndarray, dt: float) -> dict[str, float]:
    """Extremes of acceleration, yaw rate/acceleration and jerk from 2 Hz odom poses (n, 3); NaN where the
    episode is too short to measure them (accelerations need 3 poses, jerk 4)."""
    from doe_ros.world.geometry import relative_pose, wrap_angle

    out = {k: math.nan for k in ("max_lon_accel", "min_lon_accel", "max_abs_lat_accel", "max_abs_yaw_rate",
                            "max_abs_yaw_accel", "max_abs_lon_jerk", "max_abs_mag_jerk", "mean_abs_lon_jerk")}
    if len(poses) < 2:
        return out
    motion = np.array([relative_pose(poses[k], poses[k + 1]) for k in range(len(poses) - 1)])
    speed = np.hypot(motion[:, 0], motion[:, 1]) / dt
    yaw_rate = wrap_angle(motion[:, 2]) / dt
    velocity = np.diff(poses[:, :2], axis=0) / dt           # odom velocity vectors
    out["max_abs_lat_accel"] = float(np.max(np.abs(speed * yaw_rate)))
    out["max_abs_yaw_rate"] = float(np.max(np.abs(yaw_rate)))
    if len(speed) >= 2:
        lon = np.diff(speed) / dt
        out["max_lon_accel"], out["min_lon_accel"] = float(lon.max()), float(lon.min())
        out["max_abs_yaw_accel"] = float(np.max(np.abs(np.diff(yaw_rate) / dt)))
    if len(speed) >= 3:
        lon_jerk = np.diff(np.diff(speed)) / dt ** 2
        jerk = np.diff(np.diff(velocity, axis=0), axis=0) / dt ** 2
        out["max_abs_lon_jerk"] = float(np.max(np.abs(lon_jerk)))
        out["mean_abs_lon_jerk"] = float(np.mean(np.abs(lon_jerk)))
        out["max_abs_mag_jerk"] = float(np.max(np.hypot(jerk[:, 0], jerk[:, 1])))
    return out


def is_comfortable(values: dict[str, float], limits: ComfortLimits) -> bool:
    """Whether every measured comfort value lies inside the nuPlan bounds (unmeasured NaN values pass)."""
    v = {k: x for k, x in values.items() if not math.isnan(x)}
    return not (v.get("max_lon_accel", 0.0) > limits.max_lon_accel or v.get("min_lon_accel", 0.0) < limits.min_lon_accel
                or v.get("max_abs_lat_accel", 0.0) > limits.max_abs_lat_accel
                or v.get("max_abs_yaw_rate", 0.0) > limits.max_abs_yaw_rate
                or v.get("max_abs_yaw_accel", 0.0) > limits.max_abs_yaw_accel
                or v.get("max_abs_lon_jerk", 0.0) > limits.max_abs_lon_jerk
                or v.get("max_abs_mag_jerk", 0.0) > limits.max_abs_mag_jerk)


def progress_along(route: np.ndarray, point: np.ndarray) -> float:
    """Arc length of `point`'s closest point on the polyline `route` (n, 2+)."""
    xy = np.asarray(route, dtype=np.float64)[:, :2]
    if len(xy) < 2:
        return 0.0
    a, b = xy[:-1], xy[1:]
    seg = b - a
    length = np.hypot(seg[:, 0], seg[:, 1])
    t = np.clip(np.einsum("ij,ij->i", point[:2] - a, seg) / np.maximum(length ** 2, 1e-12), 0.0, 1.0)
    closest = a + seg * t[:, None]
    i = int(np.argmin(np.hypot(*(closest - point[:2]).T)))
    return float(np.concatenate([[0.0], np.cumsum(length)])[i] + t[i] * length[i])


def pdms(nc: float, dac: float, ep: float, ttc: float, comfort: float) -> float:
    """NAVSIM v1: NC * DAC * (5 EP + 5 TTC + 2 C) / 12."""
    w = PDMS_WEIGHTS
    return nc * dac * (w["progress"] * ep + w["ttc"] * ttc + w["comfort"] * comfort) / sum(w.values())


# ------------------------------------------------------------------------------------------- episodes


@dataclass
class Episode:
    """What one closed-loop episode produced (poses in odom)."""

    policy: str
    seed: int
    poses: list[np.ndarray]
    steps_driven: int = 0
    crashed: bool = False
    offroad: bool = False
    road_ended: bool = False
    min_ttc_s: float = math.inf
    video_frames: list[np.ndarray] = field(default_factory=list)
    seconds: float = 0.0


class Driver:
    """Runs episodes of one scenario: one WorldSim reused across seeds and policies."""

    def __init__(self, cfg: DriveConfig, model=None):
        """Create the simulator (and keep the model, if any)."""
        from doe_ros.world.sim import WorldSim

        self.cfg = cfg
        self.model = model
        self.sim = WorldSim(cfg.scenario, {"frames": max(cfg.steps, 1)})
        self.tracker = PlanTracker(cfg.tracker)
        self.history = int(model.config.history_frames) if model is not None else 1

    def close(self) -> None:
        """Release the simulator."""
        self.sim.close()

    def _blank(self) -> np.ndarray:
        """A black frame of the model's image size (no prediction yet)."""
        return np.zeros((int(self.model.config.image_height), int(self.model.config.image_width), 3), np.uint8)

    def _reset(self, seed: int, policy: str):
        state = self.sim.reset(seed, ego="expert" if policy == "expert" else "commanded")
        self.tracker.reset(state.ego_speed)
        if self.model is not None:
            self.model.reset()
        return state

    def episode(self, policy: str, seed: int, video: bool = False) -> Episode:
        """Drive `cfg.steps` steps (fewer on a collision, leaving the road or the road's end)."""
        from doe_ros.eval.video import side_by_side
        from doe_ros.model.frame import Frame

        if policy not in POLICIES:
            raise UserError(f"unknown policy {policy!r}; expected one of {', '.join(POLICIES)}")
        if policy == "model" and self.model is None:
            raise UserError("policy 'model' needs a model (--model)")
        started = time.perf_counter()
        state = self._reset(seed, policy)
        grid = self.sim.road_map.drivable()
        ep = Episode(policy=policy, seed=seed, poses=[state.ego_pose.copy()])
        frames: deque = deque(maxlen=self.history)
        last_motion = None
        predicted = None  # the model's imagined frame for the coming step (videos)
        for _ in range(self.cfg.steps):
            ep.min_ttc_s = min(ep.min_ttc_s, time_to_collision(state, self.cfg))
            if policy == "expert":
                state = self.sim.step_expert()
            else:
                if policy == "model":
                    obs = self.sim.observe()
                    frames.append(Frame(obs.image, obs.stamp_ns, obs.ego_motion))
                    plan = np.asarray(self.model.plan(list(frames)), dtype=np.float64)
                    if video:
                        ep.video_frames.append(side_by_side(
                            [obs.image, predicted if predicted is not None else self._blank()],
                            [f"input t={obs.stamp_ns / 1e9:.1f}s", "imagined from t-0.5s"]))
                        predicted = self.model.imagine(list(frames), plan[:1])[0]
                else:
                    motion = last_motion if last_motion is not None else np.array(
                        [state.ego_speed * self.cfg.tracker.step_s, 0.0, 0.0])
                    plan = constant_velocity_plan(motion, PLAN_STEPS)
                step = self.tracker.step(plan)
                last_motion = step.motion
                state = self.sim.step_motion(step.motion)
            ep.poses.append(state.ego_pose.copy())
            ep.steps_driven += 1
            if state.crashed:
                ep.crashed = True
                break
            if not bool(grid.contains(state.ego_pose[:2])):
                ep.offroad = True
                break
            if state.road_ended:
                ep.road_ended = True
                break
        ep.seconds = time.perf_counter() - started
        return ep

    def imagined_rollout(self, seed: int, video: bool = False) -> dict:
        """The model plans inside its own imagined frames; per-step divergence from the simulator."""
        from doe_ros.eval.metrics import psnr, ssim
        from doe_ros.eval.video import side_by_side
        from doe_ros.model.frame import Frame
        from doe_ros.model.image import fit_image
        from doe_ros.world.geometry import compose_pose, relative_pose

        cfg, model = self.cfg, self.model
        w, h = int(model.config.image_width), int(model.config.image_height)
        state = self._reset(seed, "model")
        frames: list = []
        for _ in range(cfg.imagined_warmup):
            obs = self.sim.observe()
            frames.append(Frame(obs.image, obs.stamp_ns, obs.ego_motion))
            state = self.sim.step_motion(self.tracker.step(model.plan(frames[-self.history:])).motion)
            if state.crashed:
                return {"seed": seed, "steps": [], "reason": "crashed during the real warm-up steps"}
        obs = self.sim.observe()
        frames.append(Frame(obs.image, obs.stamp_ns, obs.ego_motion))
        branch_pose, branch_image = state.ego_pose.copy(), fit_image(obs.image, w, h)
        believed = np.zeros(3)
        steps, video_frames = [], []
        for j in range(cfg.imagined_steps):
            window = frames[-self.history:]
            plan = np.asarray(model.plan(window), dtype=np.float64)
            imagined = model.imagine(window, plan[:1])[0]
            state = self.sim.step_motion(self.tracker.step(plan).motion)
            real = self.sim.observe().image
            real_fit = fit_image(real, w, h)
            believed = compose_pose(believed, plan[0])
            actual = relative_pose(branch_pose, state.ego_pose)
            steps.append({"step": j + 1, "psnr": psnr(imagined, real_fit), "ssim": ssim(imagined, real_fit),
                          "copy_last_psnr": psnr(branch_image, real_fit),
                          "copy_last_ssim": ssim(branch_image, real_fit),
                          "pose_error_m": float(np.hypot(*(believed[:2] - actual[:2]))),
                          "yaw_error_rad": float(abs(math.remainder(believed[2] - actual[2], 2 * math.pi))),
                          "crashed": bool(state.crashed)})
            if video:
                video_frames.append(side_by_side([real, imagined], [f"simulator +{0.5 * (j + 1):.1f}s",
                                                                    "imagined (plans on it)"]))
            frames.append(Frame(imagined, frames[-1].stamp_ns + int(cfg.tracker.step_s * 1e9), plan[0]))
            if state.crashed:
                break
        return {"seed": seed, "steps": steps, "video_frames": video_frames}


# ------------------------------------------------------------------------------------------- scoring


def score_episode(ep: Episode, route: np.ndarray, cfg: DriveConfig) -> dict:
    """Per-episode metrics of `ep` against the expert's `route` of the same seed."""
    poses = np.array(ep.poses)
    expert_progress = progress_along(route, route[-1])
    ego_progress = progress_along(route, poses[-1])
    ep_score = 1.0 if expert_progress < MIN_EXPERT_PROGRESS else float(np.clip(ego_progress / expert_progress, 0, 1))
    comfort = comfort_values(poses, cfg.tracker.step_s)
    c = float(is_comfortable(comfort, cfg.comfort))
    ttc = float(ep.min_ttc_s >= cfg.ttc_threshold_s)
    nc, dac = float(not ep.crashed), float(not ep.offroad)
    return {
        "seed": ep.seed, "steps_driven": ep.steps_driven, "collision": ep.crashed, "offroad": ep.offroad,
        "road_ended": ep.road_ended, "route_completion": ep.steps_driven / max(cfg.steps, 1)
        if not ep.road_ended else 1.0,
        "progress": ep_score, "progress_m": ego_progress, "expert_progress_m": expert_progress,
        "distance_m": float(np.sum(np.hypot(*np.diff(poses[:, :2], axis=0).T))) if len(poses) > 1 else 0.0,
        "min_ttc_s": ep.min_ttc_s if math.isfinite(ep.min_ttc_s) else None, "ttc": ttc,
        "comfort": c, "comfort_values": comfort, "nc": nc, "dac": dac, "pdms": pdms(nc, dac, ep_score, ttc, c),
        "seconds": ep.seconds, "poses": poses,
    }


AGGREGATES = ("collision_rate", "offroad_rate", "route_completion", "progress", "progress_m", "ttc", "min_ttc_s",
              "comfort", "mean_abs_lon_jerk", "max_abs_lon_jerk", "nc", "dac", "pdms", "steps_per_s")


def aggregate(rows: list[dict]) -> dict:
    """Means over episodes of one policy (min_ttc_s over the episodes where a car came into reach)."""
    if not rows:
        return {k: None for k in AGGREGATES}
    ttcs = [r["min_ttc_s"] for r in rows if r["min_ttc_s"] is not None]
    steps, secs = sum(r["steps_driven"] for r in rows), sum(r["seconds"] for r in rows)
    return {
        "collision_rate": float(np.mean([r["collision"] for r in rows])),
        "offroad_rate": float(np.mean([r["offroad"] for r in rows])),
        "route_completion": float(np.mean([r["route_completion"] for r in rows])),
        "progress": float(np.mean([r["progress"] for r in rows])),
        "progress_m": float(np.mean([r["progress_m"] for r in rows])),
        "ttc": float(np.mean([r["ttc"] for r in rows])),
        "min_ttc_s": float(np.mean(ttcs)) if ttcs else None,
        "comfort": float(np.mean([r["comfort"] for r in rows])),
        "mean_abs_lon_jerk": _nanmean([r["comfort_values"]["mean_abs_lon_jerk"] for r in rows]),
        "max_abs_lon_jerk": _nanmean([r["comfort_values"]["max_abs_lon_jerk"] for r in rows]),
        "nc": float(np.mean([r["nc"] for r in rows])),
        "dac": float(np.mean([r["dac"] for r in rows])),
        "pdms": float(np.mean([r["pdms"] for r in rows])),
        "steps_per_s": steps / secs if secs > 0 else None,
    }


def _nanmean(values: list[float]) -> float | None:
    """Mean over the measured (non-NaN) values; None when there is none."""
    finite = [v for v in values if not math.isnan(v)]
    return float(np.mean(finite)) if finite else None


def aggregate_imagined(rollouts: list[dict]) -> dict:
    """Per imagined step: mean PSNR/SSIM (model and copy-last-frame) and pose/yaw error over the episodes."""
    by_step: dict[int, list[dict]] = {}
    for r in rollouts:
        for s in r["steps"]:
            by_step.setdefault(s["step"], []).append(s)
    keys = ("psnr", "ssim", "copy_last_psnr", "copy_last_ssim", "pose_error_m", "yaw_error_rad")

    def mean(values: list[float]) -> float | None:
        finite = [v for v in values if math.isfinite(v)]  # PSNR is +inf for identical frames
        return float(np.mean(finite)) if finite else None

    per_step = []
    for k, v in sorted(by_step.items()):
        row = {"step": k, "episodes": len(v), **{m: mean([s[m] for s in v]) for m in keys}}
        row["identical_frames"] = {m: sum(not math.isfinite(s[m]) for s in v) for m in ("psnr", "copy_last_psnr")}
        per_step.append(row)
    return {"per_step": per_step, "reasons": [r["reason"] for r in rollouts if r.get("reason")],
            "psnr_note": "means over finite values; identical frames (PSNR +inf) are counted in identical_frames"}


def drive(cfg: DriveConfig, out: Path | None = None, progress: bool = True) -> dict:
    """Run every policy over the seeds (and the imagined loop); returns the results dict."""
    from tqdm import tqdm

    from doe_ros.eval.dataset import load_model
    from doe_ros.world.config import SCENARIOS

    if cfg.scenario not in SCENARIOS:
        raise UserError(f"unknown scenario {cfg.scenario!r}; expected one of {', '.join(SCENARIOS)}")
    if cfg.episodes < 1 or cfg.steps < 1:
        raise UserError(f"--episodes and --steps must be >= 1, got {cfg.episodes} and {cfg.steps}")
    unknown = [p for p in cfg.policies if p not in POLICIES]
    if unknown:
        raise UserError(f"unknown policy {unknown[0]!r}; expected one of {', '.join(POLICIES)}")
    model, model_info = (None, None)
    if "model" in cfg.policies:
        model, model_info = load_model(cfg.model, cfg.device)
    driver = Driver(cfg, model)
    seeds = [cfg.seed + i for i in range(cfg.episodes)]
    results: dict = {"config": asdict(cfg), "model": model_info, "seeds": seeds, "policies": {},
                     "pdms_formula": "NC * DAC * (5 * EP + 5 * TTC + 2 * C) / 12 (NAVSIM v1 weights)"}
    videos: list[str] = []
    try:
        work = len(seeds) * (len(cfg.policies) + ("expert" not in cfg.policies))
        bar = tqdm(total=work, desc=f"drive {cfg.scenario}", unit="episode", disable=not progress)
        routes = {}
        expert_eps = {}
        for seed in seeds:  # the expert's path of each seed is the progress reference of every policy
            expert_eps[seed] = driver.episode("expert", seed)
            routes[seed] = np.array(expert_eps[seed].poses)
            bar.update(1)
        for policy in cfg.policies:
            rows = []
            for i, seed in enumerate(seeds):
                video = policy == "model" and i < cfg.videos and out is not None
                ep = expert_eps[seed] if policy == "expert" else driver.episode(policy, seed, video=video)
                if policy != "expert":
                    bar.update(1)
                rows.append(score_episode(ep, routes[seed], cfg))
                if video and ep.video_frames:
                    path = out / f"video_model_seed{seed}.{cfg.video_format}"
                    videos.append(str(_write_video(path, ep.video_frames)))
            results["policies"][policy] = {"metrics": aggregate(rows), "episodes": rows}
        bar.close()
        if model is not None and cfg.imagined_steps > 0:
            rollouts = []
            for i, seed in enumerate(tqdm(seeds, desc="imagined loop", unit="episode", disable=not progress)):
                r = driver.imagined_rollout(seed, video=out is not None and i < cfg.videos)
                if r.get("video_frames"):
                    videos.append(str(_write_video(out / f"video_imagined_seed{seed}.{cfg.video_format}",
                                                   r["video_frames"])))
                r.pop("video_frames", None)
                rollouts.append(r)
            results["imagined_loop"] = {**aggregate_imagined(rollouts), "episodes": rollouts}
        else:
            results["imagined_loop"] = {"per_step": [], "reasons": ["no model policy or --imagined-steps 0"],
                                        "episodes": []}
    finally:
        driver.close()
    results["videos"] = videos
    return results


def _write_video(path: Path, frames: list[np.ndarray]) -> Path:
    from doe_ros.eval.video import write_video

    return write_video(path, frames, fps=2.0)


def write_outputs(results: dict, out: Path) -> Path:
    """drive_metrics.json + report.md with bars, trajectories and the imagined-loop divergence."""
    from doe_ros.eval.plots import bars_figure, divergence_figure, trajectories_figure
    from doe_ros.eval.report import MarkdownReport, write_json

    write_json(out / "drive_metrics.json", results)
    cfg = results["config"]
    rep = MarkdownReport(out, f"doe-ros drive: {cfg['scenario']}, {cfg['episodes']} episodes x {cfg['steps']} steps")
    model = results.get("model")
    if model:
        note = " — UNTRAINED (random init): a floor, not a result." if model["untrained"] else "."
        rep.text(f"Model `{model['name']}`{note}")
    rep.text(f"Seeds {results['seeds'][0]}..{results['seeds'][-1]}. PDMS-style composite: {results['pdms_formula']}.")
    metrics = {p: v["metrics"] for p, v in results["policies"].items()}
    rep.table(["policy", *AGGREGATES], [[p, *[m[k] for k in AGGREGATES]] for p, m in metrics.items()])
    rep.figure(bars_figure(metrics, ["collision_rate", "offroad_rate", "route_completion", "progress", "ttc", "comfort",
                                     "pdms"], "closed loop per policy"), "policies")
    tracks = {p: [np.asarray(e["poses"]) for e in v["episodes"]] for p, v in results["policies"].items()}
    rep.figure(trajectories_figure(tracks, "ego paths (odom)"), "trajectories")
    per_step = results["imagined_loop"]["per_step"]
    if per_step:
        rep.heading("imagined closed loop", 2)
        rep.table(["step", "episodes", "PSNR", "copy-last PSNR", "SSIM", "pose error (m)", "yaw error (rad)"],
                  [[s["step"], s["episodes"], s["psnr"], s["copy_last_psnr"], s["ssim"], s["pose_error_m"],
                    s["yaw_error_rad"]] for s in per_step])
        steps = [s["step"] for s in per_step]
        rep.figure(divergence_figure(steps, {"psnr": [s["psnr"] for s in per_step],
                                             "pose_error_m": [s["pose_error_m"] for s in per_step]},
                                     {"psnr": "PSNR (dB) vs simulator", "pose_error_m": "pose error (m)"},
                                     "imagined vs simulated rollout"), "imagined_divergence")
    if results["videos"]:
        rep.bullets([f"[{Path(v).name}]({Path(v).name})" for v in results["videos"]])
    return rep.save()


# ------------------------------------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`doe-ros drive --scenario S --episodes N --seed K [--policy P ...] [--model M] [--out DIR]`."""
    parser.add_argument("--scenario", default="highway",
                        help="built-in scenario (highway, merge, roundabout, intersection)")
    parser.add_argument("--episodes", type=int, default=4, help="episodes per policy (seeds K..K+N-1)")
    parser.add_argument("--seed", type=int, default=900_000, help="first seed (default: the held-out split's first)")
    parser.add_argument("--steps", type=int, default=20, help="0.5 s steps per episode (default 20 = 10 s)")
    parser.add_argument("--policy", action="append", choices=[*POLICIES, "all"],
                        help="policy to drive (repeatable; default all three)")
    parser.add_argument("--model", default="", help="checkpoint folder, or 'random' / 'random-tiny' (untrained); "
                        "default: the built-in model")
    parser.add_argument("--device", default="cpu", help="torch device of the model")
    parser.add_argument("--imagined-steps", type=int, default=4,
                        help="steps the model drives in imagined frames (0 = off)")
    parser.add_argument("--imagined-warmup", type=int, default=2, help="real steps before the imagined loop")
    parser.add_argument("--videos", type=int, default=2, help="episodes written as videos")
    parser.add_argument("--video-format", choices=("mp4", "gif"), default="mp4")
    parser.add_argument("--out", default="out/drive", help="output folder")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Drive, write drive_metrics.json + report.md + videos, print per-policy metrics as JSON."""
    from doe_ros.eval.report import jsonable

    chosen = args.policy or ["all"]
    policies = POLICIES if "all" in chosen else tuple(dict.fromkeys(chosen))
    cfg = DriveConfig(scenario=args.scenario, episodes=args.episodes, seed=args.seed, steps=args.steps,
                      policies=policies, model=args.model, device=args.device, imagined_warmup=args.imagined_warmup,
                      imagined_steps=args.imagined_steps, videos=args.videos, video_format=args.video_format)
    out = Path(args.out)
    os.makedirs(out, exist_ok=True)
    results = drive(cfg, out, progress=not args.no_progress)
    report = write_outputs(results, out)
    summary = {"report": str(report), "policies": {p: v["metrics"] for p, v in results["policies"].items()},
               "imagined_loop": results["imagined_loop"]["per_step"]}
    print(json.dumps(jsonable(summary), sort_keys=True))
    return 0
