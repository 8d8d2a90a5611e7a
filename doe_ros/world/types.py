"""What the built-in world hands to the data layer: one Episode of WorldFrames (numpy and str only).

All geometry is already in the DESIGN.md conventions: the `odom` frame is right-handed (x east-ish,
y left, yaw counter-clockwise); ego-frame quantities have x forward, y left, yaw CCW. highway-env's
y-right world never leaves `doe_ros/world/`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class AgentBox:
    """Another traffic participant at the frame's time, in the ego frame of that frame."""

    agent_id: int
    x: float
    y: float
    yaw: float
    length: float
    width: float
    height: float
    speed: float
    category: str = "car"  # class name; the built-in world only has cars
    color: tuple[int, int, int] = (200, 200, 200)
    # (p, 3) future poses (x, y, yaw) at +0.5 s ... +p*0.5 s in this frame's ego frame; rows past the
    # episode end (or after the agent leaves) are NaN.
    future: np.ndarray | None = None


@dataclass
class QAPair:
    """A question about the frame and its ground-truth answer."""

    question: str
    answer: str
    kind: str  # "general" | "attention" | "counterfactual"
    # counterfactual only: the queried trajectory ((k, 2) ego-frame points) and its label
    trajectory: np.ndarray | None = None
    label: str | None = None  # "safe" | "collision" | "offroad"
    # counterfactual only: which perturbation was queried ("expert", "shift_left", "shift_right", "slower",
    # "faster", "into_lead", "off_road"), so consumers can pick or balance them
    probe: str | None = None


@dataclass
class WorldFrame:
    """One 2 Hz frame of a built-in episode, with every piece of ground truth the project needs."""

    index: int
    stamp_ns: int
    image: np.ndarray                 # (H, W, 3) uint8 RGB, front camera
    ego_pose: np.ndarray              # (3,) x, y, yaw in the odom frame
    ego_speed: float                  # m/s
    ego_motion: np.ndarray | None     # (3,) dx, dy, dyaw since the previous frame (its ego frame)
    future_plan: np.ndarray           # (p, 3) expert poses at +0.5 s ... +p*0.5 s, cumulative, ego frame
    future_valid: np.ndarray          # (p,) bool, False past the end of the episode
    agents: list[AgentBox]
    description: str
    action_text: str                  # the ego action in words
    qa: list[QAPair]
    facts: dict                       # structured truth behind the text (lane index/count, lead, action)
    crashed: bool = False
    on_road: bool = True


@dataclass
class CameraModel:
    """Pinhole front camera: intrinsics and its mount on the ego (ego frame, metres, radians)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    mount_x: float   # forward of the ego centre
    mount_y: float   # left of the ego centre
    mount_z: float   # above the ground
    pitch: float     # positive = looking down

    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass
class Episode:
    """A whole built-in episode: its frames plus what identifies and reproduces it."""

    scenario: str
    seed: int
    frames: list[WorldFrame]
    camera: CameraModel
    expert_crashed: bool
    config: dict = field(default_factory=dict)  # the resolved scenario config (JSON-able)
