"""Fixtures of the data tests: synthetic world Episodes (numpy content) and real generated ones."""

from __future__ import annotations

import numpy as np
import pytest

from doe_ros.world.geometry import relative_pose
from doe_ros.world.types import AgentBox, CameraModel, Episode, QAPair, WorldFrame

STAMP0 = 1_700_000_000_000_000_000
PERIOD = 500_000_000
PLAN = 6


def synthetic_episode(seed: int = 1, frames: int = 8, scenario: str = "highway", crashed: bool = False) -> Episode:
    """A world Episode with seed-dependent images, a curving ego path and one agent with a future."""
    rng = np.random.default_rng(seed)
    camera = CameraModel(width=64, height=36, fx=45.7, fy=45.7, cx=32.0, cy=18.0, mount_x=1.5, mount_y=0.0,
                         mount_z=1.5, pitch=0.035)
    n = frames + PLAN
    yaw = np.cumsum(np.full(n, 0.02 + 0.01 * rng.random()))
    step = 10.0 + rng.random()
    xy = np.cumsum(np.stack([step * np.cos(yaw), step * np.sin(yaw)], axis=1), axis=0)
    poses = np.column_stack([xy, yaw])
    out = []
    for i in range(frames):
        image = rng.integers(0, 256, size=(camera.height, camera.width, 3), dtype=np.uint8)
        future_idx = np.arange(i + 1, i + 1 + PLAN)
        valid = future_idx < frames
        plan = relative_pose(poses[i], poses[np.minimum(future_idx, n - 1)])
        plan[~valid] = 0.0
        agent_future = np.column_stack([np.arange(1, PLAN + 1) * 9.0 + 20.0, np.full(PLAN, 3.5), np.zeros(PLAN)])
        agent_future[~valid] = np.nan
        out.append(WorldFrame(
            index=i,
            stamp_ns=STAMP0 + i * PERIOD,
            image=image,
            ego_pose=poses[i],
            ego_speed=step / 0.5,
            ego_motion=None if i == 0 else relative_pose(poses[i - 1], poses[i]),
            future_plan=plan,
            future_valid=valid,
            agents=[AgentBox(agent_id=7, x=20.0 - i, y=3.5, yaw=0.05, length=4.8, width=1.9, height=1.6, speed=18.0,
                             color=(200, 30, 40), future=agent_future),
                    AgentBox(agent_id=9, x=-12.0, y=-3.5, yaw=-0.02, length=5.2, width=2.0, height=1.5, speed=21.0)],
            description=f"Frame {i}: two cars, one ahead in the left lane.",
            action_text="keep lane and cruise",
            qa=[QAPair(question="How many cars are ahead?", answer="One.", kind="general"),
                QAPair(question="If you follow the trajectory [PT, (+5.00, +0.00), (+10.00, +3.50)], what happens?",
                       answer="You would hit the car ahead.", kind="counterfactual",
                       trajectory=np.array([[5.0, 0.0], [10.0, 3.5]]), label="collision")],
            facts={"lane_index": 1, "lane_count": 3, "lead": {"id": 7, "gap": 20.0 - i}},
        ))
    return Episode(scenario=scenario, seed=seed, frames=out, camera=camera, expert_crashed=crashed,
                   config={"frames": frames, "scenario": scenario})


@pytest.fixture
def make_episode():
    """Factory for synthetic world Episodes: `make_episode(seed=1, frames=8, scenario="highway")`."""
    return synthetic_episode


_REAL: dict[tuple[str, int, int], Episode] = {}


def real_episode(scenario: str = "highway", seed: int = 3, frames: int = 10) -> Episode:
    """A real built-in world episode (cached per test process; generation takes about a second)."""
    from doe_ros.world.episode import generate_episode

    key = (scenario, seed, frames)
    if key not in _REAL:
        _REAL[key] = generate_episode(scenario, seed, {"frames": frames})
    return _REAL[key]


@pytest.fixture
def make_real_episode():
    """Factory for real generated Episodes: `make_real_episode("highway", seed, frames)`."""
    return real_episode

