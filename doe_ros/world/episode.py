"""`generate_episode`: run the expert, then assemble WorldFrames (image, poses, plan, agents, text, QA).

The sim runs `plan_steps` frames past the last emitted frame so every frame has the expert's actual
3 s future. Intersection envs mutate IDMVehicle class attributes; `WorldSim` scopes that mutation to
its own calls, and the data layer additionally generates intersection episodes in worker processes.
"""

from __future__ import annotations

import json
import time

import numpy as np

from doe_ros.world.config import resolve_config
from doe_ros.world.geometry import relative_pose
from doe_ros.world.narrator import (action_label, action_sentence, attention_qa, counterfactual_qa, describe,
                                    general_qa, scene_facts)
from doe_ros.world.sim import NS_PER_FRAME, SimState, WorldSim, agent_boxes
from doe_ros.world.types import Episode, WorldFrame


_SIM_CACHE: dict[str, WorldSim] = {}   # one env per scenario+config and process: gym.make costs ~70 ms


def _sim_for(scenario: str, cfg: dict) -> WorldSim:
    """A WorldSim for this resolved config, reused across episodes (reset(seed) fully re-seeds it)."""
    key = json.dumps(cfg, sort_keys=True)
    if key not in _SIM_CACHE:
        for old in _SIM_CACHE.values():
            old.close()
        _SIM_CACHE.clear()
        _SIM_CACHE[key] = WorldSim(scenario, cfg)
    return _SIM_CACHE[key]


def _run_expert(sim: WorldSim, seed: int, n_states: int) -> list[SimState]:
    """States from reset until `n_states`, a crash or the end of the road (that state included)."""
    states = [sim.reset(seed, ego="expert")]
    while len(states) < n_states and not (states[-1].crashed or states[-1].road_ended):
        states.append(sim.step_expert())
    return states


def generate_episode(scenario: str, seed: int, config: dict | None = None,
                     timings: dict | None = None) -> Episode:
    """One deterministic expert episode of `scenario` for `seed`; `timings` (if given) receives the
    seconds spent in sim / render / narrate."""
    cfg = resolve_config(scenario, config)
    p, n_frames = cfg["plan_steps"], cfg["frames"]
    clock = {"sim": 0.0, "render": 0.0, "narrate": 0.0}
    t0 = time.perf_counter()
    sim = _sim_for(scenario, cfg)
    states = _run_expert(sim, seed, n_frames + p)
    clock["sim"] += time.perf_counter() - t0
    # The last usable state: not past the road's end; a crash state is kept (flagged) and ends it.
    usable = len(states) - (1 if states[-1].road_ended else 0)
    crash_at = next((i for i, s in enumerate(states) if s.crashed), None)
    count = min(n_frames, usable if crash_at is None else min(usable, crash_at + 1))
    grid = sim.road_map.drivable()
    frames = []
    for t in range(count):
        st = states[t]
        t0 = time.perf_counter()
        image = sim.render(st)
        t1 = time.perf_counter()
        frames.append(_frame(t, st, states[:usable], image, grid, cfg, sim.text_rng))
        clock["render"] += t1 - t0
        clock["narrate"] += time.perf_counter() - t1
    if timings is not None:
        timings.update(clock, frames=len(frames), states=len(states))
    return Episode(scenario=scenario, seed=int(seed), frames=frames, camera=sim.camera,
                   expert_crashed=any(s.crashed for s in states[: len(frames)]),
                   config={**cfg, "draws": dict(sim.draws)})


def _frame(t: int, st: SimState, states: list[SimState], image: np.ndarray, grid, cfg: dict,
           rng: np.random.Generator) -> WorldFrame:
    """Frame `t` of an episode whose usable states are `states`."""
    p = cfg["plan_steps"]
    future = [states[t + k] if t + k < len(states) else None for k in range(1, p + 1)]
    valid = np.array([f is not None for f in future])
    plan = np.zeros((p, 3))   # invalid rows stay zero (nuScenes gt_planning convention, with the mask)
    for k, f in enumerate(future):
        if f is not None:
            plan[k] = relative_pose(st.ego_pose, f.ego_pose)
    agents = agent_boxes(st, future)
    facts = scene_facts(st)
    next_speed = future[0].ego_speed if future[0] is not None else None
    action = action_label(st, next_speed, plan, valid)
    facts["action"] = action
    description = describe(facts, rng)
    action_text = action_sentence(action, round(next_speed if next_speed is not None else st.ego_speed), rng)
    qa = general_qa(facts, description, rng)
    qa.append(attention_qa(agents, st.lead_id, st.lane_width))
    if cfg["narrator"]["counterfactual"]:
        qa += counterfactual_qa(st, plan, valid, agents, grid, cfg["narrator"], rng)
    motion = None if t == 0 else relative_pose(states[t - 1].ego_pose, st.ego_pose)
    return WorldFrame(index=t, stamp_ns=t * NS_PER_FRAME, image=image, ego_pose=st.ego_pose,
                      ego_speed=st.ego_speed, ego_motion=motion, future_plan=plan, future_valid=valid,
                      agents=agents, description=description, action_text=action_text, qa=qa, facts=facts,
                      crashed=st.crashed, on_road=st.on_road)
