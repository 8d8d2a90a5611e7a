"""highway-env traffic with an expert or commanded ego, stepped at 2 Hz, seen through the ego conventions.

This is the ONLY module that touches highway-env's y-right world: positions become odom `(x, -y)`,
headings `-heading`, lateral lane offsets flip sign. Everything it returns is right-handed.

Intersection envs mutate the traffic class's attributes in `_make_vehicles` (reference/sim_feasibility.md);
`WorldSim` runs env creation, reset and every step inside `idm_class_state(...)`, so the mutation never
leaks to other envs of the process. The data layer still runs intersection episodes in their own worker processes.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from typing import Iterator

import gymnasium as gym
import highway_env  # noqa: F401  (registers the envs)
import numpy as np
from highway_env import utils
from highway_env.road.lane import StraightLane
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from doe_ros.world.camera import Renderer, Style, camera_from_config
from doe_ros.world.config import FRAME_DT, POLICY_FREQUENCY, resolve_config
from doe_ros.world.geometry import LaneGeom, RoadMap, box_corners, boxes_overlap, relative_pose, wrap_angle
from doe_ros.world.narrator import describe, scene_facts
from doe_ros.world.types import AgentBox, WorldFrame

STRAIGHT_SAMPLE = 10.0     # m between road samples on straight lanes (a quad stays planar: exact)
CURVED_SAMPLE = 2.0        # m between samples on curved lanes
EPISODE_HORIZON_S = 1e6    # s; highway-env's own `duration` never ends our episodes
MERGE_LANES = (("j", "k", 0), ("k", "b", 0), ("b", "c", 2))
MERGE_WATCH = 100.0        # m; ramp traffic closer than this counts as merging traffic
MERGE_APPROACH_S = 100.0   # m along a->b after which the merge is "ahead"
ROUNDABOUT_RING = {"se", "ex", "ee", "nx", "ne", "wx", "we", "sx"}
CAR_COLORS = np.array([    # RGB palette the per-vehicle colours are jittered from
    [200, 30, 30], [30, 60, 170], [230, 230, 230], [25, 25, 28], [150, 150, 155], [200, 160, 40],
    [40, 120, 60], [120, 40, 120], [90, 60, 40], [210, 100, 30], [70, 140, 200], [180, 180, 160],
])
COLOR_JITTER = 20
EGO_COLOR = (240, 240, 240)
STYLE_STREAM = 1           # independent RNG streams per seed, so changing one part never shifts another
TEXT_STREAM = 2
NS_PER_FRAME = int(FRAME_DT * 1e9)
YIELD_TIMES = np.arange(0.25, 3.01, 0.25)   # s; look-ahead samples of the expert's conflict check
YIELD_RANGE = 40.0         # m; only cars this close are checked
YIELD_MARGIN = 0.5         # m the predicted footprints grow by, each side
YIELD_MOVING = 1.0         # m/s; slower cars count as waiting
IN_LINE_LATERAL = 2.0      # m; a car this close to the ego's heading line ...
IN_LINE_HEADING = 0.5      # rad; ... and heading this similarly is a leader or follower
LANE_GAP_SLACK = 5.0       # m; a lane gap this far from the straight-line distance is a highway-env artefact
YIELD_BRAKE = 5.0          # m/s^2 braking while a conflict is predicted
YIELD_SPEED = 5.0          # m/s; a stopped expert predicts itself moving off at this speed


def _class_attrs(cls: type) -> dict:
    """The upper-case (model parameter) attributes defined on `cls` itself."""
    return {k: v for k, v in vars(cls).items() if k.isupper()}


@contextlib.contextmanager
def idm_class_state(values: dict | None = None) -> Iterator[None]:
    """Run a block with `values` ({class: {attr: value}}) set on the IDM classes; restore their upper-case
    attributes afterwards, whatever the block changed (intersection-v2 writes them in `_make_vehicles`)."""
    classes = (IDMVehicle, TrafficVehicle)
    saved = {cls: _class_attrs(cls) for cls in classes}
    try:
        for cls, attrs in (values or {}).items():
            for k, v in attrs.items():
                setattr(cls, k, v)
        yield
    finally:
        for cls in classes:
            for k in [k for k in vars(cls) if k.isupper() and k not in saved[cls]]:
                delattr(cls, k)
            for k, v in saved[cls].items():
                setattr(cls, k, v)


def set_size(vehicle: Vehicle, length: float, width: float) -> None:
    """Per-vehicle size; `diagonal` (the collision pre-check radius) is cached at init, so refresh it."""
    vehicle.LENGTH = float(length)
    vehicle.WIDTH = float(width)
    vehicle.diagonal = float(np.hypot(length, width))


def hw_to_odom(position: np.ndarray, heading: float) -> np.ndarray:
    """highway-env (x, y-right, heading clockwise-on-screen) -> odom pose (x, y-left, yaw CCW)."""
    return np.array([position[0], -position[1], float(wrap_angle(-heading))])


class TrafficVehicle(IDMVehicle):
    """The other cars: highway-env's IDM/MOBIL, except that braking at a standstill never turns into
    reversing (Vehicle.MIN_SPEED is negative, and IDM cars backed into the waiting ego at junctions)."""

    no_reverse_gain = 10.0     # 1/s; <= the simulation frequency, so one substep of braking stops at 0
    _prediction_key = None
    _prediction = None

    def act(self, action=None) -> None:
        """IDM/MOBIL with the acceleration floored at what stops the car within one substep."""
        super().act(action)
        if not self.crashed:
            self.action["acceleration"] = max(self.action["acceleration"], -self.speed * self.no_reverse_gain)

    def predict_trajectory_constant_speed(self, times: np.ndarray):
        """highway-env's prediction, memoised per state: intersection-v2's RegulatedRoad asks for every
        pair of cars, i.e. N - 1 times per car and regulation step, which was half of its step time."""
        key = (self.position.tobytes(), self.heading, self.speed, self.target_lane_index,
               tuple(self.route or ()), np.asarray(times).tobytes())
        if key != self._prediction_key:
            self._prediction = super().predict_trajectory_constant_speed(times)
            self._prediction_key = key
        return self._prediction


class ExpertVehicle(TrafficVehicle):
    """The IDM/MOBIL expert ego (same model as the traffic, own target speed, politeness and route).

    IDM only follows its lane, so at junctions it drives into crossing traffic; with `yield_to_conflicts`
    it brakes while any nearby car not in its own lane is predicted (constant speed along its route)
    to meet its own predicted path within 3 s.
    """

    yield_to_conflicts = False

    def act(self, action=None) -> None:
        """IDM/MOBIL, then brake for a predicted crossing conflict; never reverse."""
        super().act(action)
        if self.crashed or not self.yield_to_conflicts or not self._conflict_ahead():
            return
        self.action["acceleration"] = max(min(self.action["acceleration"], -YIELD_BRAKE),
                                          -self.speed * self.no_reverse_gain)

    def acceleration(self, ego_vehicle, front_vehicle=None, rear_vehicle=None) -> float:
        """IDM, but for the ego's own gap trust the straight-line distance when the lane distance is absurd:
        highway-env measures a connected next-lane leader in the *current* lane's coordinates, which on a
        roundabout exit gives a tiny or negative gap and brakes the ego to a standstill for nothing."""
        acc = super().acceleration(ego_vehicle, None, rear_vehicle)
        if front_vehicle is None or not isinstance(ego_vehicle, Vehicle):
            return acc
        gap = ego_vehicle.lane_distance_to(front_vehicle)
        if ego_vehicle is self:
            straight = float(np.linalg.norm(front_vehicle.position - self.position))
            if gap <= 0 or abs(gap - straight) > LANE_GAP_SLACK:
                gap = straight
        return acc - self.COMFORT_ACC_MAX * (self.desired_gap(ego_vehicle, front_vehicle) / utils.not_zero(gap)) ** 2

    def _conflict_ahead(self) -> bool:
        """Whether a moving car outside the ego lane (and not behind it) is predicted to overlap the ego."""
        others = [v for v in self.road.vehicles
                  if v is not self and np.linalg.norm(v.position - self.position) < YIELD_RANGE
                  and abs(v.speed) > YIELD_MOVING   # a waiting car only matters if it already blocks: IDM
                  and not self._in_line(v)]
        if not others:
            return False
        speed = self.speed
        self.speed = max(speed, YIELD_SPEED)
        try:
            mine = _predict_boxes(self)
        finally:
            self.speed = speed
        return any(boxes_overlap(mine, _predict_boxes(v)).any() for v in others)


    def _in_line(self, v: Vehicle) -> bool:
        """A leader or follower in the ego's own line of travel: IDM handles those, not the yield check."""
        rel = v.position - self.position
        lateral = abs(rel @ np.array([-np.sin(self.heading), np.cos(self.heading)]))
        return lateral < IN_LINE_LATERAL and abs(wrap_angle(v.heading - self.heading)) < IN_LINE_HEADING


def _predict_boxes(v: Vehicle) -> np.ndarray:
    """Footprints (T, 4, 2), grown by YIELD_MARGIN, at YIELD_TIMES at constant speed along the route
    (straight ahead where highway-env cannot walk the route). Frame-agnostic: highway-env coordinates."""
    try:
        pos, head = v.predict_trajectory_constant_speed(YIELD_TIMES)
        pos, head = np.array(pos), np.array(head)
    except (AttributeError, IndexError, KeyError):
        # not a route follower, or highway-env's route walk indexing a lane id the next road lacks
        pos, head = v.position + YIELD_TIMES[:, None] * v.velocity, np.full(len(YIELD_TIMES), v.heading)
    return box_corners(pos[:, 0], pos[:, 1], head, v.LENGTH + 2 * YIELD_MARGIN, v.WIDTH + YIELD_MARGIN)


class CommandedVehicle(Vehicle):
    """A kinematic ego that moves to a commanded ego-frame pose over one policy step (no dynamics)."""

    def __init__(self, road, position, heading: float, speed: float):
        super().__init__(road, position, heading, speed)
        self._start = (self.position.copy(), float(self.heading))
        self._motion_hw = np.zeros(3)   # (dx forward, d-lateral to the right, d-heading) highway-env style
        self._elapsed = FRAME_DT

    def command(self, motion_ego: np.ndarray) -> None:
        """Start a new step towards `motion_ego` = (dx forward, dy left, dyaw CCW) in the current ego frame."""
        dx, dy, dyaw = (float(v) for v in motion_ego)
        self._start = (self.position.copy(), float(self.heading))
        self._motion_hw = np.array([dx, -dy, -dyaw])
        self._elapsed = 0.0

    def act(self, action=None) -> None:
        """The command is the action; nothing to decide."""

    def step(self, dt: float) -> None:
        """Linear interpolation of the commanded motion; the step ends exactly at the commanded pose."""
        if self._elapsed >= FRAME_DT:
            return
        self._elapsed = min(self._elapsed + dt, FRAME_DT)
        a = self._elapsed / FRAME_DT
        (p0, h0), (dx, dr, dh) = self._start, self._motion_hw
        fwd = np.array([np.cos(h0), np.sin(h0)])
        right = np.array([-np.sin(h0), np.cos(h0)])
        new = p0 + a * dx * fwd + a * dr * right
        self.speed = float(np.linalg.norm(new - self.position) / dt)
        self.position = new
        self.heading = h0 + a * dh
        self.impact = None  # a commanded ego is not pushed; the crash is still flagged by handle_collisions
        self.on_state_update()


@dataclass
class AgentState:
    """Another vehicle at one instant, in odom."""

    agent_id: int
    pose: np.ndarray
    length: float
    width: float
    height: float
    speed: float
    color: tuple[int, int, int]


@dataclass
class SimState:
    """Ground truth of one instant, all in odom / ego conventions; the narrator's and renderer's input."""

    time_s: float
    ego_pose: np.ndarray
    ego_speed: float
    ego_size: tuple[float, float]
    crashed: bool
    on_road: bool
    road_ended: bool                   # the ego drove past the last lane of the network
    agents: list[AgentState]
    scenario: str
    zone: str                          # see narrator.ZONE_PHRASES
    lane_key: tuple[str, str, int]
    lane_index: int                    # 1-based, counted from the left
    lane_count: int
    lane_width: float
    left_lane: str                     # "none" | "free" | "occupied"
    right_lane: str
    left_room: float                   # m from the ego centre to the road edge on the left
    right_room: float
    lead_id: int | None
    lead_distance: float | None        # m between centres
    lead_rel_speed: float | None       # lead speed - ego speed
    merging_vehicle: bool
    lane_change: str | None            # the expert's intent: "left" | "right" | None
    poses: dict[int, np.ndarray] = field(default_factory=dict)   # every vehicle's odom pose, by id


class WorldSim:
    """One highway-env scenario with an expert (IDM/MOBIL) or commanded (kinematic) ego, at 2 Hz."""

    def __init__(self, scenario: str, config: dict | None = None):
        self.config = resolve_config(scenario, config)
        self.scenario = scenario
        base = {"simulation_frequency": self.config["simulation_frequency"],
                "policy_frequency": POLICY_FREQUENCY, "duration": EPISODE_HORIZON_S,
                "other_vehicles_type": f"{__name__}.TrafficVehicle"}
        base.update(self.config["env"])
        with idm_class_state():   # AbstractEnv.__init__ already resets once: scope that mutation too
            self.env = gym.make(self.config["env_id"], config=base).unwrapped
        self._substeps = self.config["simulation_frequency"] // POLICY_FREQUENCY
        self._idm_overrides: dict = {}
        self._registry: dict[int, tuple[Vehicle, dict]] = {}
        self._next_id = 0
        self._road_map: RoadMap | None = None
        self._road_net = None
        self._map_count = 0
        self.rng = np.random.default_rng(0)
        self.ego: Vehicle | None = None
        self.seed: int | None = None
        self.draws: dict = {}
        self.camera = camera_from_config(self.config["camera"])
        self.renderer: Renderer | None = None
        self.text_rng = np.random.default_rng(0)
        self.step_index = 0
        self._prev_pose: np.ndarray | None = None

    # ---------------------------------------------------------------- episode control
    def reset(self, seed: int, ego: str = "expert") -> SimState:
        """New episode for `seed`: per-seed traffic draws, then the ego swapped for `ego` ("expert"|"commanded")."""
        if ego not in ("expert", "commanded"):
            raise ValueError(f"ego must be 'expert' or 'commanded', got {ego!r}")
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)
        np.random.seed(self.seed % (2 ** 32))   # highway-env falls back to the global RNG in places
        u = self.env
        self.draws = self._draw_env_keys()
        u.configure(self.draws)
        with idm_class_state():
            before = {cls: _class_attrs(cls) for cls in (IDMVehicle, TrafficVehicle)}
            u.reset(seed=self.seed)
            self._idm_overrides = {cls: {k: v for k, v in _class_attrs(cls).items()
                                         if attrs.get(k, object()) != v} for cls, attrs in before.items()}
        self._registry, self._next_id = {}, 0
        self._thin_and_add_traffic()
        self._swap_ego(ego)
        self._register_new()
        cam = self.config["camera"]
        self.renderer = Renderer(self.camera, Style.random(np.random.default_rng([self.seed, STYLE_STREAM])),
                                 supersample=cam["supersample"], draw_distance=cam["draw_distance"],
                                 noise_seed=self.seed)
        self.text_rng = np.random.default_rng([self.seed, TEXT_STREAM])
        self.step_index, self._prev_pose = 0, None
        return self.state()

    def step_expert(self) -> SimState:
        """Advance 0.5 s with the expert ego deciding (requires reset(..., ego="expert"))."""
        if not isinstance(self.ego, ExpertVehicle):
            raise ValueError("step_expert needs an expert ego: reset(seed, ego='expert')")
        self._advance()
        return self.state()

    def step_motion(self, motion: np.ndarray) -> SimState:
        """Advance 0.5 s moving the ego by `motion` = (dx, dy, dyaw) in its current ego frame."""
        if not isinstance(self.ego, CommandedVehicle):
            raise ValueError("step_motion needs a commanded ego: reset(seed, ego='commanded')")
        motion = np.asarray(motion, dtype=np.float64).reshape(3)
        if not np.isfinite(motion).all():
            raise ValueError(f"ego motion must be finite, got {motion}")
        self.ego.command(motion)
        self._advance()
        return self.state()

    def close(self) -> None:
        """Release the env."""
        self.env.close()

    # ---------------------------------------------------------------- setup helpers
    def _draw_env_keys(self) -> dict:
        """The per-seed highway-env keys (density, lane count, spawn rates)."""
        draws = {}
        for key, (lo, hi) in sorted(self.config["env_ranges"].items()):
            both_int = isinstance(lo, int) and isinstance(hi, int)
            draws[key] = int(self.rng.integers(lo, hi + 1)) if both_int else float(self.rng.uniform(lo, hi))
        for key, choices in sorted(self.config["env_choices"].items()):
            draws[key] = choices[int(self.rng.integers(len(choices)))]
        return draws

    def _thin_and_add_traffic(self) -> None:
        """Density per seed: drop a share of the env's cars, then add a few on the spawn lanes."""
        u, tr = self.env, self.config["traffic"]
        ego = u.vehicle
        keep = self.rng.uniform(*tr["keep_fraction"])
        u.road.vehicles = [v for v in u.road.vehicles if v is ego or self.rng.uniform() < keep]
        lo, hi = tr["extra_vehicles"]
        n_extra = int(self.rng.integers(int(lo), int(hi) + 1))
        lanes = [tuple(x) for x in tr["spawn_lanes"]]
        for _ in range(n_extra if lanes else 0):
            key = lanes[int(self.rng.integers(len(lanes)))]
            lane = u.road.network.get_lane(key)
            s = float(self.rng.uniform(0.0, lane.length))
            pos = lane.position(s, 0.0)
            if any(np.linalg.norm(v.position - pos) < tr["min_gap"] for v in u.road.vehicles) \
                    or np.linalg.norm(ego.position - pos) < tr["ego_clearance"]:
                continue
            speed = float(lane.speed_limit) * float(self.rng.uniform(*tr["spawn_speed"]))
            car = TrafficVehicle(u.road, pos, lane.heading_at(s), speed=speed)
            car.target_speed = car.speed
            car.randomize_behavior()
            u.road.vehicles.append(car)

    def _swap_ego(self, kind: str) -> None:
        """Replace the env's ego with our expert or commanded vehicle, in place (same index, same state)."""
        u, ex = self.env, self.config["expert"]
        old = u.vehicle
        length = self.rng.uniform(*self.config["traffic"]["length"])
        width = self.rng.uniform(*self.config["traffic"]["width"])
        target = float(self.rng.uniform(*ex["target_speed"]))
        dests = ex["destinations"]
        dest = dests[int(self.rng.integers(len(dests)))] if dests else None
        if kind == "expert":
            ego = ExpertVehicle(u.road, old.position.copy(), heading=old.heading, speed=old.speed,
                                target_speed=target)
            ego.POLITENESS = float(self.rng.uniform(*ex["politeness"]))
            ego.yield_to_conflicts = bool(ex["yield_to_conflicts"])
            if dest is not None:
                ego.plan_route_to(dest)
        else:
            ego = CommandedVehicle(u.road, old.position.copy(), old.heading, old.speed)
        set_size(ego, length, width)
        if isinstance(ego, TrafficVehicle):
            ego.no_reverse_gain = float(self.config["simulation_frequency"])
        u.road.vehicles[u.road.vehicles.index(old)] = ego
        u.controlled_vehicles = [ego]
        u.action_type.controlled_vehicle = ego
        self.ego = ego
        self.draws.update(ego_target_speed=target, ego_destination=dest, ego_length=length, ego_width=width)

    def _register_new(self) -> None:
        """Give every vehicle seen for the first time an id, a size, a height, a colour and a speed draw."""
        tr = self.config["traffic"]
        for v in self.env.road.vehicles:
            if id(v) in self._registry and self._registry[id(v)][0] is v:
                continue
            info = {"id": self._next_id}
            self._next_id += 1
            if v is self.ego:
                info.update(height=1.5, color=EGO_COLOR)
            else:
                set_size(v, self.rng.uniform(*tr["length"]), self.rng.uniform(*tr["width"]))
                if isinstance(v, TrafficVehicle):
                    v.no_reverse_gain = float(self.config["simulation_frequency"])
                v.check_collisions = bool(tr["others_collide"])
                scale = self.rng.uniform(*tr["speed_scale"])
                v.speed *= scale
                if getattr(v, "target_speed", None) is not None:
                    v.target_speed *= scale
                base = CAR_COLORS[int(self.rng.integers(len(CAR_COLORS)))]
                jitter = self.rng.integers(-COLOR_JITTER, COLOR_JITTER + 1, size=3)
                info.update(height=float(self.rng.uniform(*tr["height"])),
                            color=tuple(int(c) for c in np.clip(base + jitter, 0, 255)))
            self._registry[id(v)] = (v, info)

    # ---------------------------------------------------------------- stepping
    def _advance(self) -> None:
        """One policy step (0.5 s) of substeps, without highway-env's observation and reward (not needed)."""
        u = self.env
        self._prev_pose = hw_to_odom(self.ego.position, self.ego.heading)
        self.step_index += 1
        dt = 1.0 / self.config["simulation_frequency"]
        with idm_class_state(self._idm_overrides):
            for _ in range(self._substeps):
                u.road.act()
                u.road.step(dt)
                u.steps += 1
            if self.scenario == "intersection":   # what IntersectionEnv.step adds around the simulation
                u._clear_vehicles()
                u._spawn_vehicle(spawn_probability=u.config["spawn_probability"])
        u.time += FRAME_DT
        self._register_new()

    # ---------------------------------------------------------------- observation
    def render(self, state: SimState) -> np.ndarray:
        """The front-camera image of `state` (RGB uint8)."""
        boxes = np.array([[*a.pose, a.length, a.width, a.height] for a in state.agents]).reshape(-1, 6)
        return self.renderer.render(self.road_map, state.ego_pose, boxes, [a.color for a in state.agents])

    def observe(self) -> WorldFrame:
        """The current frame for a model in the loop: image, pose, motion, agents and description.

        No future exists yet, so `future_plan` is (0, 3), there are no QA pairs and no action text.
        """
        st = self.state()
        facts = scene_facts(st)
        motion = None if self._prev_pose is None else relative_pose(self._prev_pose, st.ego_pose)
        return WorldFrame(index=self.step_index, stamp_ns=self.step_index * NS_PER_FRAME, image=self.render(st),
                          ego_pose=st.ego_pose, ego_speed=st.ego_speed, ego_motion=motion,
                          future_plan=np.zeros((0, 3)), future_valid=np.zeros(0, bool),
                          agents=agent_boxes(st, []), description=describe(facts, self.text_rng),
                          action_text="", qa=[], facts=facts, crashed=st.crashed, on_road=st.on_road)

    # ---------------------------------------------------------------- ground truth
    @property
    def road_map(self) -> RoadMap:
        """The road network as odom polylines, rebuilt only when the network object changes."""
        net = self.env.road.network
        # Hold the network itself: an id() alone can be reused by the next reset's network.
        if self._road_map is None or self._road_net is not net:
            lanes = []
            for key, lane in net.lanes_dict().items():
                step = STRAIGHT_SAMPLE if isinstance(lane, StraightLane) else CURVED_SAMPLE
                n = max(2, int(np.ceil(lane.length / step)) + 1)
                s = np.linspace(0.0, lane.length, n)
                half = np.array([lane.width_at(si) / 2.0 for si in s])
                # highway-env lateral +w/2 is the right edge (y-right world); flip y into odom.
                left = np.array([lane.position(si, -h) for si, h in zip(s, half)]) * [1.0, -1.0]
                right = np.array([lane.position(si, h) for si, h in zip(s, half)]) * [1.0, -1.0]
                lanes.append(LaneGeom(key=key, s=s, left=left, right=right,
                                      left_line=int(lane.line_types[0]), right_line=int(lane.line_types[1])))
            self._map_count += 1
            self._road_map, self._road_net = RoadMap(key=self._map_count, lanes=lanes), net
        return self._road_map

    def agent_info(self, vehicle: Vehicle) -> dict:
        """The registry entry (id, height, colour) of a vehicle on the road."""
        return self._registry[id(vehicle)][1]

    def state(self) -> SimState:
        """Ground truth now (odom / ego conventions)."""
        u, ego = self.env, self.ego
        net = u.road.network
        radius = self.config["agents_radius"]
        agents, poses = [], {}
        for v in u.road.vehicles:
            if v is ego:
                continue
            info = self.agent_info(v)
            poses[info["id"]] = hw_to_odom(v.position, v.heading)
            if np.linalg.norm(v.position - ego.position) > radius:
                continue
            agents.append(AgentState(info["id"], hw_to_odom(v.position, v.heading), float(v.LENGTH),
                                     float(v.WIDTH), info["height"], float(v.speed), info["color"]))
        lane_key = ego.lane_index
        lane = net.get_lane(lane_key)
        s_ego, lat_ego = lane.local_coordinates(ego.position)
        siblings = net.graph[lane_key[0]][lane_key[1]]
        order = sorted(range(len(siblings)), key=lambda j: self._lateral_of(lane, siblings[j], ego.position))
        rank = order.index(lane_key[2])
        width = float(lane.width_at(s_ego))
        left_key = (lane_key[0], lane_key[1], order[rank - 1]) if rank > 0 else None
        right_key = (lane_key[0], lane_key[1], order[rank + 1]) if rank + 1 < len(order) else None
        lead, _ = u.road.neighbour_vehicles(ego, lane_key)
        lead_id = lead_d = lead_dv = None
        if lead is not None and lead in u.road.vehicles and ego.front_distance_to(lead) > 0:
            lead_id = self.agent_info(lead)["id"]
            lead_d = float(np.linalg.norm(lead.position - ego.position))
            lead_dv = float(lead.speed - ego.speed)
        change = None
        target = getattr(ego, "target_lane_index", None)
        if isinstance(ego, ExpertVehicle) and target[:2] == lane_key[:2] and target[2] != lane_key[2]:
            change = "left" if order.index(target[2]) < rank else "right"
        ended = not net.graph.get(lane_key[1]) and s_ego > lane.length
        return SimState(
            time_s=float(u.time), ego_pose=hw_to_odom(ego.position, ego.heading), ego_speed=float(ego.speed),
            ego_size=(float(ego.LENGTH), float(ego.WIDTH)), crashed=bool(ego.crashed),
            on_road=bool(ego.on_road), road_ended=bool(ended), agents=agents, scenario=self.scenario,
            zone=self._zone(lane_key, s_ego), lane_key=tuple(lane_key), lane_index=rank + 1,
            lane_count=len(siblings), lane_width=width,
            left_lane=self._side_state(left_key, ego), right_lane=self._side_state(right_key, ego),
            left_room=rank * width + width / 2.0 + lat_ego,      # hw lateral grows to the right
            right_room=(len(order) - rank - 1) * width + width / 2.0 - lat_ego,
            lead_id=lead_id, lead_distance=lead_d, lead_rel_speed=lead_dv,
            merging_vehicle=self._merging(ego), lane_change=change, poses=poses,
        )

    @staticmethod
    def _lateral_of(ref_lane, other_lane, position: np.ndarray) -> float:
        """Lateral offset (highway-env sign: + right) of another lane's centre from `ref_lane`'s centre."""
        s_other = other_lane.local_coordinates(position)[0]
        return float(ref_lane.local_coordinates(other_lane.position(s_other, 0.0))[1])

    def _side_state(self, key, ego: Vehicle) -> str:
        """'none' (no such lane), 'occupied' (a car alongside or close ahead in it) or 'free'."""
        if key is None:
            return "none"
        lane = self.env.road.network.get_lane(key)
        s_ego = lane.local_coordinates(ego.position)[0]
        nar = self.config["narrator"]
        for v in self.env.road.vehicles:
            if v is ego:
                continue
            s, lat = lane.local_coordinates(v.position)
            if lane.on_lane(v.position, s, lat) and -nar["neighbour_behind"] <= s - s_ego <= nar["neighbour_ahead"]:
                return "occupied"
        return "free"

    def _merging(self, ego: Vehicle) -> bool:
        """A car on the on-ramp (or the merge lane) close to the ego: merge scenario only."""
        if self.scenario != "merge":
            return False
        return any(v is not ego and tuple(v.lane_index) in MERGE_LANES
                   and np.linalg.norm(v.position - ego.position) < MERGE_WATCH
                   for v in self.env.road.vehicles)

    def _zone(self, key, s: float) -> str:
        """Where the ego is in its scenario's layout (narrator.ZONE_PHRASES names them)."""
        a, b = key[0], key[1]
        if self.scenario == "highway":
            return "open"
        if self.scenario == "merge":
            if (a, b) == ("a", "b"):
                return "merge_ahead" if s > MERGE_APPROACH_S else "before_merge"
            return "merge_zone" if (a, b) == ("b", "c") else "after_merge"
        if self.scenario == "roundabout":
            if a in ROUNDABOUT_RING and b in ROUNDABOUT_RING:
                return "inside"
            return "exit" if a in ROUNDABOUT_RING or b.endswith("xr") or b.endswith("xs") else "approach"
        if a.startswith("ir"):
            return "inside"
        return "exit" if a.startswith("il") else "approach"


def agent_boxes(state: SimState, future: list[SimState | None]) -> list[AgentBox]:
    """The agents of `state` as AgentBoxes in its ego frame, each with its poses at the `future` states
    (None or a missing agent -> NaN row); the future is None when `future` is empty."""
    out = []
    for a in state.agents:
        local = relative_pose(state.ego_pose, a.pose)
        fut = None
        if future:
            fut = np.full((len(future), 3), np.nan)
            for k, st in enumerate(future):
                if st is not None and a.agent_id in st.poses:
                    fut[k] = relative_pose(state.ego_pose, st.poses[a.agent_id])
        out.append(AgentBox(agent_id=a.agent_id, x=float(local[0]), y=float(local[1]), yaw=float(local[2]),
                            length=a.length, width=a.width, height=a.height, speed=a.speed, color=a.color,
                            future=fut))
    return out
