"""One sample schema for every data source: the built-in world, nuScenes + OmniDrive and rosbag2 bags.

A `Sample` is one 2 Hz front-camera frame with all its ground truth; an `EpisodeData` is a run of
consecutive samples plus what identifies it. Geometry follows DESIGN.md: the odom frame is right-handed,
ego-frame quantities have x forward, y left, yaw counter-clockwise (metres, radians).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np

from doe_ros.world.geometry import relative_pose
from doe_ros.world.types import CameraModel, Episode, WorldFrame


FRAME_PERIOD_NS = 500_000_000  # 2 Hz frames, and plan waypoint k lies k * 0.5 s ahead
PLAN_STEPS = 6  # waypoints per plan (3 s)
SCHEMA_VERSION = 1


@dataclass(frozen=True)
class Camera:
    """Pinhole front camera: intrinsics and (when known) its mount on the ego in the ego frame."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    mount_x: float = 0.0
    mount_y: float = 0.0
    mount_z: float = 0.0
    pitch: float = 0.0  # positive = looking down

    def K(self) -> np.ndarray:
        """The 3x3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict:
        """A JSON-able dict of every field."""
        return {name: getattr(self, name) for name in self.__dataclass_fields__}

    @classmethod
    def from_dict(cls, data: dict) -> Camera:
        """Inverse of `to_dict` (unknown keys are ignored, so newer writers stay readable)."""
        return cls(**{k: v for k, v in data.items() if k in cls.__dataclass_fields__})


@dataclass(frozen=True, eq=False)
class QA:
    """A question about a frame and its answer; counterfactual pairs carry the queried trajectory."""

    kind: str  # "general" | "attention" | "counterfactual" | source-specific (e.g. "vqa")
    question: str
    answer: str
    trajectory: np.ndarray | None = None  # (k, 2) ego-frame points of a counterfactual question
    label: str | None = None  # counterfactual outcome: "safe" | "collision" | "offroad"
    probe: str | None = None  # counterfactual: which perturbation was asked about ("shift_left", "slower", ...)


@dataclass(frozen=True, eq=False)
class Agent:
    """Another traffic participant at the frame's time, as a box in the frame's ego frame."""

    agent_id: int
    x: float
    y: float
    yaw: float
    length: float
    width: float
    height: float
    category: str = "car"
    speed: float = float("nan")  # m/s, NaN when the source does not know it
    color: tuple[int, int, int] = (200, 200, 200)  # RGB, only for display
    future: np.ndarray | None = None  # (p, 3) poses at +0.5 s ... +p*0.5 s, ego frame; NaN rows = unknown


@dataclass(frozen=True, eq=False)
class Sample:
    """One frame: image, stamp, ego state, text, QA, the expert's future, the other agents."""

    image: np.ndarray  # (H, W, 3) uint8 RGB, front camera
    stamp_ns: int  # acquisition time
    ego_pose: np.ndarray | None  # (3,) x, y, yaw in the odom frame; None when the source has no odometry
    ego_speed: float | None  # m/s
    ego_motion: np.ndarray | None  # (3,) dx, dy, dyaw since the previous frame, in that frame's ego frame
    future_plan: np.ndarray  # (p, 3) expert poses at +0.5 s ... +p*0.5 s, cumulative, ego frame
    future_valid: np.ndarray  # (p,) bool; False where the future is unknown (past the episode end)
    agents: tuple[Agent, ...] = ()
    description: str = ""
    action_text: str = ""
    qa: tuple[QA, ...] = ()
    facts: dict = field(default_factory=dict)
    scenario: str = ""
    episode_id: str = ""
    frame_index: int = 0
    camera: Camera | None = None


@dataclass(frozen=True)
class EpisodeMeta:
    """What identifies and reproduces an episode."""

    episode_id: str
    scenario: str
    source: str  # "world" | "nuscenes" | "rosbag2"
    seed: int | None = None
    camera: Camera | None = None
    expert_crashed: bool = False
    split: str = ""
    config: dict = field(default_factory=dict)  # generator / source config (JSON-able)

    def to_dict(self) -> dict:
        """A JSON-able dict (camera as a nested dict)."""
        return {
            "episode_id": self.episode_id,
            "scenario": self.scenario,
            "source": self.source,
            "seed": self.seed,
            "camera": self.camera.to_dict() if self.camera else None,
            "expert_crashed": self.expert_crashed,
            "split": self.split,
            "config": self.config,
        }

    @classmethod
    def from_dict(cls, data: dict) -> EpisodeMeta:
        """Inverse of `to_dict`."""
        camera = data.get("camera")
        return cls(
            episode_id=str(data.get("episode_id", "")),
            scenario=str(data.get("scenario", "")),
            source=str(data.get("source", "")),
            seed=None if data.get("seed") is None else int(data["seed"]),
            camera=Camera.from_dict(camera) if camera else None,
            expert_crashed=bool(data.get("expert_crashed", False)),
            split=str(data.get("split", "")),
            config=dict(data.get("config") or {}),
        )


@dataclass(frozen=True, eq=False)
class EpisodeData:
    """An episode: its metadata and its consecutive samples, oldest first."""

    meta: EpisodeMeta
    samples: tuple[Sample, ...]

    def __len__(self) -> int:
        return len(self.samples)


def episode_id_for(scenario: str, seed: int) -> str:
    """The deterministic id (and output name) of a built-in episode: `highway_000042`."""
    return f"{scenario}_{seed:06d}"


def ego_motion_between(pose_a: np.ndarray, pose_b: np.ndarray) -> np.ndarray:
    """Pose b (x, y, yaw in odom) in the ego frame of pose a: the motion (dx, dy, dyaw) from a to b."""
    return relative_pose(np.asarray(pose_a, dtype=np.float64), pose_b)


def _jsonable(value):
    """Numpy scalars/arrays -> Python, NaN/inf -> None (strict JSON has no NaN)."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    return value


def dumps(value, indent: int | None = None) -> str:
    """Deterministic strict JSON (sorted keys, no NaN) for every JSON payload of bags and shards."""
    separators = (",", ":") if indent is None else (",", ": ")
    return json.dumps(_jsonable(value), sort_keys=True, separators=separators, indent=indent, allow_nan=False)


def rows_or_none(value, columns: int) -> np.ndarray | None:
    """A JSON list of rows back to a float array (None -> NaN); None stays None."""
    if value is None:
        return None
    rows = [[np.nan if v is None else float(v) for v in row] for row in value]
    return np.asarray(rows, dtype=np.float64).reshape(-1, columns)


def camera_from_world(camera: CameraModel) -> Camera:
    """The schema camera of a built-in world camera model."""
    return Camera(
        width=int(camera.width),
        height=int(camera.height),
        fx=float(camera.fx),
        fy=float(camera.fy),
        cx=float(camera.cx),
        cy=float(camera.cy),
        mount_x=float(camera.mount_x),
        mount_y=float(camera.mount_y),
        mount_z=float(camera.mount_z),
        pitch=float(camera.pitch),
    )


def _sample_from_world(frame: WorldFrame, episode: Episode, episode_id: str, camera: Camera) -> Sample:
    agents = tuple(
        Agent(
            agent_id=int(a.agent_id),
            x=float(a.x),
            y=float(a.y),
            yaw=float(a.yaw),
            length=float(a.length),
            width=float(a.width),
            height=float(a.height),
            category=str(a.category),
            speed=float(a.speed),
            color=tuple(int(c) for c in a.color),
            future=None if a.future is None else np.asarray(a.future, dtype=np.float64),
        )
        for a in frame.agents
    )
    qa = tuple(
        QA(
            kind=str(q.kind),
            question=str(q.question),
            answer=str(q.answer),
            trajectory=None if q.trajectory is None else np.asarray(q.trajectory, dtype=np.float64),
            label=q.label,
            probe=q.probe,
        )
        for q in frame.qa
    )
    facts = dict(frame.facts)
    # crashed/on_road have no own field in the schema: they are facts about the frame.
    facts.setdefault("crashed", bool(frame.crashed))
    facts.setdefault("on_road", bool(frame.on_road))
    return Sample(
        image=np.ascontiguousarray(frame.image, dtype=np.uint8),
        stamp_ns=int(frame.stamp_ns),
        ego_pose=np.asarray(frame.ego_pose, dtype=np.float64),
        ego_speed=float(frame.ego_speed),
        ego_motion=None if frame.ego_motion is None else np.asarray(frame.ego_motion, dtype=np.float64),
        future_plan=np.asarray(frame.future_plan, dtype=np.float64),
        future_valid=np.asarray(frame.future_valid, dtype=bool),
        agents=agents,
        description=str(frame.description),
        action_text=str(frame.action_text),
        qa=qa,
        facts=facts,
        scenario=episode.scenario,
        episode_id=episode_id,
        frame_index=int(frame.index),
        camera=camera,
    )


def from_world(episode: Episode, split: str = "") -> EpisodeData:
    """Convert a built-in world `Episode` into the schema."""
    camera = camera_from_world(episode.camera)
    episode_id = episode_id_for(episode.scenario, int(episode.seed))
    meta = EpisodeMeta(
        episode_id=episode_id,
        scenario=episode.scenario,
        source="world",
        seed=int(episode.seed),
        camera=camera,
        expert_crashed=bool(episode.expert_crashed),
        split=split,
        config=dict(episode.config),
    )
    samples = tuple(_sample_from_world(f, episode, episode_id, camera) for f in episode.frames)
    return EpisodeData(meta=meta, samples=samples)
