"""Scenario presets of the built-in world, highway-env style: `default_config(scenario)` plus validation.

A config is a plain JSON-able dict (it is saved with every episode). `resolve_config(scenario, overrides)`
merges user overrides into the preset and rejects unknown scenarios, unknown keys and malformed values
with a `UserError` that lists the valid choices.
"""

from __future__ import annotations

import copy
from typing import Any

from doe_ros.errors import UserError

# The ConnectedLane variants search neighbours across lane segments (reference/sim_feasibility.md).
ENV_IDS: dict[str, str] = {
    "highway": "highway-v0",
    "merge": "merge-v1",
    "roundabout": "roundabout-v1",
    "intersection": "intersection-v2",
}
SCENARIOS: tuple[str, ...] = tuple(ENV_IDS)

FRAME_DT = 0.5          # s; 2 Hz frames are a project-wide contract (DESIGN.md "Time")
POLICY_FREQUENCY = 2    # Hz, = 1 / FRAME_DT


def _common() -> dict[str, Any]:
    """Keys shared by every scenario (the per-scenario presets override some of them)."""
    return {
        "frames": 40,                   # 20 s at 2 Hz
        "plan_steps": 6,                # future waypoints per frame (3 s)
        "simulation_frequency": 10,     # Hz; must be a multiple of 2 (15 Hz drifts, see reference)
        "agents_radius": 80.0,          # m; other vehicles farther than this are not reported
        "env": {},                      # highway-env config overrides for the env's own default_config()
        "env_ranges": {},               # per-seed uniform draws of numeric env keys: {key: [lo, hi]}
        "env_choices": {},              # per-seed draws of env keys from a list: {key: [a, b, ...]}
        "traffic": {
            "keep_fraction": [0.75, 1.0],   # share of the env's own vehicles kept (density)
            "extra_vehicles": [0, 0],       # extra IDM cars dropped on `spawn_lanes` (inclusive range)
            "spawn_lanes": [],              # [[from, to, id], ...] lanes the extra cars start on
            "speed_scale": [0.85, 1.15],    # multiplies each car's speed and target speed
            "length": [4.2, 5.6],           # m
            "width": [1.75, 2.15],          # m
            "height": [1.4, 1.9],           # m (renderer only; highway-env has no height)
            "min_gap": 15.0,                # m; extra cars never start closer than this to another car
            "ego_clearance": 40.0,          # m; ... nor closer than this to the ego (it could not stop)
            "spawn_speed": [0.5, 0.8],      # extra cars start at this share of their lane's speed limit
            "others_collide": True,         # check collisions between non-ego cars (the ego always is)
        },
        "expert": {
            "target_speed": [22.0, 30.0],   # m/s, drawn per seed
            "destinations": [],             # route end nodes, one drawn per seed ([] = follow the road)
            "politeness": [0.0, 0.3],       # MOBIL politeness, drawn per seed
            "yield_to_conflicts": False,    # brake for predicted crossing traffic (junctions)
        },
        "camera": {
            "width": 256,
            "height": 144,
            "fov_deg": 70.0,                # horizontal field of view
            "mount_x": 1.5,                 # m ahead of the ego centre
            "mount_y": 0.0,
            "mount_z": 1.5,                 # m above the ground
            "pitch_deg": 2.0,               # looking down
            "supersample": 2,               # draw at k x size, then area-downscale (anti-aliasing)
            "draw_distance": 160.0,         # m; road and cars beyond are not drawn (fog hides them)
        },
        "narrator": {
            "counterfactual": True,         # add counterfactual QA pairs
            "lateral_shift": 3.5,           # m; the sideways-shift probes
            "speed_factors": [0.5, 1.4],    # the slower / faster probes
            "neighbour_ahead": 40.0,        # m; a car this far ahead (or less) in a side lane occupies it
            "neighbour_behind": 8.0,        # m; ... or this far behind (alongside)
        },
    }


_PRESETS: dict[str, dict[str, Any]] = {
    "highway": {
        "env": {"vehicles_count": 20, "initial_lane_id": None, "ego_spacing": 2},
        "env_ranges": {"vehicles_density": [0.8, 1.5]},
        "env_choices": {"lanes_count": [3, 4]},
        # As highway-fast-v0: IDM cars on a straight road do not hit each other; skipping their pairwise
        # checks saves ~15% of the step. Collisions with the ego are still detected.
        "traffic": {"others_collide": False},
    },
    "merge": {
        # The merge road is 460 m long: the ego reaches its end after ~18 s at highway speed.
        "frames": 30,
        "traffic": {"extra_vehicles": [0, 3],
                    "spawn_lanes": [["a", "b", 0], ["a", "b", 1], ["j", "k", 0]]},
        "expert": {"target_speed": [20.0, 27.0], "destinations": ["d"]},
    },
    "roundabout": {
        "traffic": {"extra_vehicles": [0, 3],
                    "spawn_lanes": [["se", "ex", 0], ["ex", "ee", 1], ["ee", "nx", 0], ["nx", "ne", 1],
                                    ["ne", "wx", 0], ["eer", "ees", 0], ["ner", "nes", 0]],
                    "speed_scale": [0.7, 1.0]},
        "expert": {"target_speed": [8.0, 12.0], "destinations": ["exr", "nxr", "wxr"], "yield_to_conflicts": True},
    },
    "intersection": {
        "frames": 30,
        # RegulatedRoad's right-of-way checks are quadratic in the car count: keep the junction moderate.
        # A car spawns with this probability every 0.5 s and stays ~20 s: [0.15, 0.35] keeps ~6-14 around.
        "env_ranges": {"spawn_probability": [0.15, 0.35], "initial_vehicle_count": [5, 10]},
        "traffic": {"keep_fraction": [1.0, 1.0], "speed_scale": [0.9, 1.1]},
        "expert": {"target_speed": [7.0, 10.0], "destinations": ["o1", "o2", "o3"], "yield_to_conflicts": True},
    },
}


def default_config(scenario: str) -> dict[str, Any]:
    """The preset of `scenario` (a fresh dict); UserError for an unknown scenario."""
    if scenario not in ENV_IDS:
        raise UserError(f"unknown world scenario {scenario!r}; valid choices: {', '.join(SCENARIOS)}")
    cfg = _common()
    _merge(cfg, copy.deepcopy(_PRESETS[scenario]), path="", strict=True)
    cfg["scenario"] = scenario
    cfg["env_id"] = ENV_IDS[scenario]
    return cfg


def resolve_config(scenario: str, overrides: dict | None = None) -> dict[str, Any]:
    """`default_config(scenario)` with `overrides` merged in and validated."""
    cfg = default_config(scenario)
    if overrides:
        if not isinstance(overrides, dict):
            raise UserError(f"world config overrides must be a dict, got {type(overrides).__name__}")
        overrides = dict(overrides)
        for fixed in ("scenario", "env_id"):
            if fixed in overrides and overrides.pop(fixed) != cfg[fixed]:
                raise UserError(f"world config key {fixed!r} cannot be overridden (it is {cfg[fixed]!r}); "
                                "pick the scenario instead")
        _merge(cfg, copy.deepcopy(overrides), path="", strict=True)
    _validate(cfg)
    return cfg


# Keys whose value is a free-form dict of highway-env keys (checked against the env, not the preset).
_ENV_DICTS = ("env", "env_ranges", "env_choices")


def _merge(base: dict, update: dict, path: str, strict: bool) -> None:
    """Deep-merge `update` into `base`; unknown keys and type mismatches raise UserError."""
    for key, value in update.items():
        where = f"{path}{key}"
        if key not in base:
            if strict and path.rstrip(".") not in _ENV_DICTS:
                raise UserError(f"unknown world config key {where!r}; valid keys here: "
                                f"{', '.join(sorted(base))}")
            base[key] = value
            continue
        old = base[key]
        if isinstance(old, dict):
            if not isinstance(value, dict):
                raise UserError(f"world config key {where!r} must be a dict, got {value!r}")
            _merge(old, value, path=f"{where}.", strict=strict)
        elif path.rstrip(".") in _ENV_DICTS:
            base[key] = value
        else:
            base[key] = _coerce(where, old, value)


def _coerce(where: str, old: Any, value: Any) -> Any:
    """`value` converted to the type of the preset's `old`, or UserError."""
    if isinstance(old, bool):
        if not isinstance(value, bool):
            raise UserError(f"world config key {where!r} must be true or false, got {value!r}")
        return value
    if isinstance(old, (int, float)):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise UserError(f"world config key {where!r} must be a number, got {value!r}")
        if isinstance(old, int) and not isinstance(value, int):
            raise UserError(f"world config key {where!r} must be an integer, got {value!r}")
        return value
    if isinstance(old, list):
        if not isinstance(value, (list, tuple)):
            raise UserError(f"world config key {where!r} must be a list, got {value!r}")
        return list(value)
    return value


def _check_range(where: str, value: Any) -> None:
    """A [lo, hi] pair of numbers with lo <= hi."""
    ok = (isinstance(value, list) and len(value) == 2
          and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
          and value[0] <= value[1])
    if not ok:
        raise UserError(f"world config key {where!r} must be a [low, high] pair with low <= high, "
                        f"got {value!r}")


def _validate(cfg: dict[str, Any]) -> None:
    """Semantic checks the type merge cannot do."""
    if cfg["frames"] < 1 or cfg["plan_steps"] < 1:
        raise UserError(f"world config: frames and plan_steps must be >= 1, got {cfg['frames']}, "
                        f"{cfg['plan_steps']}")
    sim_hz = cfg["simulation_frequency"]
    if sim_hz < POLICY_FREQUENCY or sim_hz % POLICY_FREQUENCY:
        raise UserError(f"world config: simulation_frequency must be a positive multiple of "
                        f"{POLICY_FREQUENCY} Hz (frames are 0.5 s apart), got {sim_hz}")
    for group in ("traffic", "expert"):
        for key, value in cfg[group].items():
            if key in ("spawn_lanes", "destinations", "min_gap", "ego_clearance", "others_collide",
                       "yield_to_conflicts"):
                continue
            _check_range(f"{group}.{key}", value)
    _check_range("narrator.speed_factors", cfg["narrator"]["speed_factors"])
    for key, value in cfg["env_ranges"].items():
        _check_range(f"env_ranges.{key}", value)
    for key, value in cfg["env_choices"].items():
        if not isinstance(value, list) or not value:
            raise UserError(f"world config key 'env_choices.{key}' must be a non-empty list, got {value!r}")
    for lane in cfg["traffic"]["spawn_lanes"]:
        if not (isinstance(lane, list) and len(lane) == 3 and isinstance(lane[2], int)):
            raise UserError(f"world config: traffic.spawn_lanes entries are [from, to, id], got {lane!r}")
    cam = cfg["camera"]
    if cam["width"] < 16 or cam["height"] < 16 or not 10.0 <= cam["fov_deg"] <= 150.0 or cam["supersample"] < 1:
        raise UserError(f"world config: camera needs width/height >= 16, fov_deg in [10, 150] and "
                        f"supersample >= 1, got {cam}")
    env_keys = set(_env_default_keys(cfg["env_id"]))
    for group in _ENV_DICTS:
        unknown = sorted(set(cfg[group]) - env_keys)
        if unknown:
            raise UserError(f"unknown highway-env key(s) {unknown} in world config {group!r} for "
                            f"{cfg['env_id']}; valid keys: {', '.join(sorted(env_keys))}")


def _env_default_keys(env_id: str) -> list[str]:
    """The keys of the highway-env env class's own default_config()."""
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the envs)

    entry = gym.spec(env_id).entry_point
    module, name = entry.split(":")
    cls = getattr(__import__(module, fromlist=[name]), name)
    return list(cls.default_config())
