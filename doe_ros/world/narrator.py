"""Narrator: descriptions, QA, the action in words and counterfactual QA, all from simulator ground truth.

Every sentence comes from a template table; the same table parses text back (`parse_facts`), so a
generated description can be scored fact by fact. Numbers are written plainly and stay inside the
number tokenizer's range [-20, 60): distances beyond 50 m become "more than 50 m ahead".
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING

import numpy as np

from doe_ros.world.config import FRAME_DT
from doe_ros.world.geometry import DrivableGrid, check_trajectory
from doe_ros.world.types import AgentBox, QAPair

if TYPE_CHECKING:
    from doe_ros.world.sim import SimState

NUMBER_RANGE = (-20.0, 60.0)     # the model's number tokens cover [-20, 60)
LEAD_NEAR = 50.0                 # m; farther leads are "more than 50 m ahead"
REL_SPEED_LIMIT = 19.9           # m/s; relative speeds are clipped to stay in range
SPEED_LIMIT_TEXT = 59.9          # m/s
STOP_SPEED = 0.5                 # m/s; below this the ego is stopped
ACCEL_THRESHOLD = 0.8            # m/s^2 over the next 0.5 s: slowing down / speeding up
TURN_YAW = 0.6                   # rad of heading change over the plan: a turn
SLOW_FOR_LEAD = 40.0             # m; slowing with a lead this close is "for the lead vehicle"
ATTENTION_MAX = 3                # vehicles named in the attention answer
ATTENTION_AHEAD = (-5.0, 50.0)   # m, ego-frame x window of vehicles worth attention
ATTENTION_SIDE = 12.0            # m, |y| window
GENERAL_QUESTIONS = 2            # general QA pairs per frame
OFFROAD_MARGIN = 2.5             # m past the road edge the off-road probe aims for
INTO_LEAD_STEP = 1               # the into-lead probe reaches the lead's spot at waypoint 1 (0.5 s)
MIN_PROBE_POINTS = 2             # shorter probes (after cutting at the number range) are dropped
OFFROAD_TRIES = 4                # off-road probe: lateral offsets tried per side, OFFROAD_STEP apart
OFFROAD_STEP = 4.0               # m

ZONE_PHRASES: dict[tuple[str, str], str] = {
    ("highway", "open"): "on a straight multi-lane highway",
    ("merge", "before_merge"): "on a highway well before an on-ramp",
    ("merge", "merge_ahead"): "on a highway approaching an on-ramp merge",
    ("merge", "merge_zone"): "in the merge zone where the on-ramp joins",
    ("merge", "after_merge"): "on a highway past the on-ramp merge",
    ("roundabout", "approach"): "approaching a roundabout",
    ("roundabout", "inside"): "driving inside a roundabout",
    ("roundabout", "exit"): "leaving a roundabout",
    ("intersection", "approach"): "approaching an intersection",
    ("intersection", "inside"): "crossing an intersection",
    ("intersection", "exit"): "leaving an intersection",
}
_PHRASE_ZONE = {v: k for k, v in ZONE_PHRASES.items()}

# field name -> (regex, parser)
_INT = (r"-?\d+(?:\.0+)?", lambda v: int(float(v)))  # "19" or, from number tokens, "19.00"
_FLOAT = (r"-?\d+(?:\.\d+)?", float)
_FIELDS = {
    "lane_index": _INT, "lane_count": _INT, "target_speed": _INT,
    "ego_speed": _FLOAT, "lead_distance": _FLOAT, "lead_rel_speed": _FLOAT,
    "scene": ("|".join(re.escape(p) for p in sorted(_PHRASE_ZONE, key=len, reverse=True)), str),
}

_NO_LEAD = {"lead_distance": None, "lead_rel_speed": None}
# Sentence groups of a description: (group, [(facts the state fixes, [templates])]).
DESCRIPTION_GROUPS: list[tuple[str, list[tuple[dict, list[str]]]]] = [
    ("scene", [({}, ["The ego vehicle is {scene}.", "We are {scene}.", "Right now the car is {scene}."])]),
    ("lane", [({}, ["It drives in lane {lane_index} of {lane_count}, counted from the left.",
                    "The ego vehicle is in lane {lane_index} from the left, out of {lane_count}.",
                    "Lane {lane_index} of {lane_count} from the left is the ego lane."])]),
    ("speed", [({}, ["Its speed is {ego_speed} m/s.", "The ego vehicle moves at {ego_speed} m/s.",
                     "Current speed: {ego_speed} m/s."])]),
    ("lead", [
        ({"lead_present": True, "lead_far": False},
         ["A vehicle is {lead_distance} m ahead in the same lane, with a relative speed of {lead_rel_speed} m/s.",
          "The lead vehicle is {lead_distance} m ahead; its relative speed is {lead_rel_speed} m/s.",
          "Ahead in the ego lane, at {lead_distance} m, a car drives with relative speed {lead_rel_speed} m/s."]),
        ({"lead_present": True, "lead_far": True, **_NO_LEAD},
         ["The nearest vehicle in the ego lane is more than 50 m ahead.",
          "The lead vehicle is more than 50 m ahead."]),
        ({"lead_present": False, "lead_far": False, **_NO_LEAD},
         ["There is no vehicle ahead in the ego lane.", "The ego lane ahead is empty."]),
    ]),
    *[(side, [
        ({f"{side}_lane": "none"}, [f"There is no lane to the {side}.", f"No lane exists on the {side}."]),
        ({f"{side}_lane": "free"}, [f"The {side} lane is free.", f"Nobody drives in the {side} lane nearby."]),
        ({f"{side}_lane": "occupied"}, [f"There is a vehicle in the {side} lane.",
                                        f"The {side} lane is occupied nearby."]),
    ]) for side in ("left", "right")],
    ("merging", [
        ({"merging_vehicle": True}, ["A vehicle is merging from the on-ramp on the right.",
                                     "Traffic is joining from the on-ramp."]),
        ({"merging_vehicle": False}, ["No vehicle is merging from the on-ramp.",
                                      "The on-ramp is clear."]),
    ]),
]

ACTION_GROUPS: list[tuple[str, list[tuple[dict, list[str]]]]] = [("action", [
    ({"action": "keep_lane"}, ["Keep the lane at {target_speed} m/s.",
                               "Stay in the current lane at about {target_speed} m/s.",
                               "Continue in this lane at {target_speed} m/s."]),
    ({"action": "change_left"}, ["Change to the left lane.", "Move over into the left lane."]),
    ({"action": "change_right"}, ["Change to the right lane.", "Move over into the right lane."]),
    ({"action": "slow_down_for_lead"}, ["Slow down for the lead vehicle.",
                                        "Brake gently behind the lead vehicle."]),
    ({"action": "slow_down"}, ["Slow down.", "Reduce speed."]),
    ({"action": "speed_up"}, ["Speed up.", "Accelerate."]),
    ({"action": "stop"}, ["Stop.", "Come to a stop."]),
    ({"action": "turn_left"}, ["Turn left.", "Steer left along the road."]),
    ({"action": "turn_right"}, ["Turn right.", "Steer right along the road."]),
])]
ACTIONS = tuple(state["action"] for state, _ in ACTION_GROUPS[0][1])

ANSWERS = {
    "safe": ["This trajectory is relatively safe.", "Following it would be relatively safe."],
    "collision_at": ["Following this trajectory, the ego vehicle would collide with the vehicle at {where}.",
                     "This would lead to a collision with the vehicle at {where}."],
    "collision": ["Following this trajectory, the ego vehicle would collide with another vehicle."],
    "also_offroad": " It would also leave the drivable area.",
    "offroad": ["This trajectory would take the ego vehicle out of the drivable area.",
                "Following it, the car would leave the drivable area."],
}


def fmt1(x: float) -> str:
    """One decimal, never "-0.0"."""
    v = round(float(x), 1)
    return f"{0.0 if v == 0 else v:.1f}"


def fmt_point(x: float, y: float) -> str:
    """A coordinate pair as the tokenizer reads it: "(12.34, -1.50)"."""
    def f(v):
        v = round(float(v), 2)
        return f"{0.0 if v == 0 else v:.2f}"
    return f"({f(x)}, {f(y)})"


def in_number_range(values) -> bool:
    """All values inside the number tokenizer's range."""
    a = np.asarray(values, dtype=np.float64)
    return bool(np.all((a >= NUMBER_RANGE[0]) & (a < NUMBER_RANGE[1])))


# ---------------------------------------------------------------------------- facts and text
def scene_facts(state: "SimState") -> dict:
    """The structured truth a description states, rounded exactly as the text writes it."""
    facts = {
        "road": state.scenario, "zone": state.zone,
        "lane_index": int(state.lane_index), "lane_count": int(state.lane_count),
        "ego_speed": float(fmt1(min(max(state.ego_speed, 0.0), SPEED_LIMIT_TEXT))),
        "lead_present": state.lead_distance is not None, "lead_far": False,
        "lead_distance": None, "lead_rel_speed": None,
        "left_lane": state.left_lane, "right_lane": state.right_lane,
        "merging_vehicle": bool(state.merging_vehicle),
    }
    if state.lead_distance is not None:
        if state.lead_distance >= LEAD_NEAR:
            facts["lead_far"] = True
        else:
            facts["lead_distance"] = float(fmt1(state.lead_distance))
            rel = float(np.clip(state.lead_rel_speed, -REL_SPEED_LIMIT, REL_SPEED_LIMIT))
            facts["lead_rel_speed"] = float(fmt1(rel))
    return facts


def _render_group(states: list[tuple[dict, list[str]]], facts: dict, rng: np.random.Generator) -> str:
    """The sentence of a group whose state matches `facts`, in a randomly chosen phrasing."""
    for fixed, templates in states:
        if all(facts.get(k) == v for k, v in fixed.items()):
            return render_template(templates[int(rng.integers(len(templates)))], facts)
    raise ValueError(f"no template state matches facts {facts}")


def render_template(template: str, facts: dict) -> str:
    """One template filled from `facts` (floats with one decimal, the scene phrase from road + zone)."""
    values = {k: (fmt1(v) if _FIELDS.get(k) is _FLOAT and v is not None else v) for k, v in facts.items()}
    values["scene"] = ZONE_PHRASES.get((facts.get("road"), facts.get("zone")), "")
    return template.format(**values)


def describe(facts: dict, rng: np.random.Generator) -> str:
    """A description of the scene (front-camera view: nothing behind the ego is mentioned)."""
    parts = []
    for group, states in DESCRIPTION_GROUPS:
        if group == "merging" and facts["road"] != "merge":
            continue
        parts.append(_render_group(states, facts, rng))
    return " ".join(parts)


def action_sentence(action: str, target_speed: int, rng: np.random.Generator) -> str:
    """The ego action in words."""
    return _render_group(ACTION_GROUPS[0][1], {"action": action, "target_speed": int(target_speed)}, rng)


def _compile(groups) -> list[tuple[re.Pattern, dict]]:
    """One anchored regex per template, with the facts its state fixes."""
    out = []
    for _, states in groups:
        for fixed, templates in states:
            for template in templates:
                pattern, pos = "", 0
                for m in re.finditer(r"\{(\w+)\}", template):
                    pattern += re.escape(template[pos:m.start()])
                    pattern += f"(?P<{m.group(1)}>{_FIELDS[m.group(1)][0]})"
                    pos = m.end()
                pattern += re.escape(template[pos:])
                out.append((re.compile(rf"^{pattern}$"), fixed))
    return out


_PARSERS = _compile(DESCRIPTION_GROUPS + ACTION_GROUPS)


def parse_facts(text: str) -> dict:
    """Facts stated by a description and/or action text written with these templates (unknown sentences
    are ignored); `merging_vehicle` defaults to False where the text does not mention the on-ramp."""
    facts: dict = {}
    for sentence in re.split(r"(?<=[.!?])\s+", text.strip()):
        for regex, fixed in _PARSERS:
            m = regex.match(sentence.strip())
            if not m:
                continue
            facts.update(fixed)
            for name, value in m.groupdict().items():
                if name == "scene":
                    facts["road"], facts["zone"] = _PHRASE_ZONE[value]
                else:
                    facts[name] = _FIELDS[name][1](value)
            break
    if "road" in facts:
        facts.setdefault("merging_vehicle", False)
    return facts


# ---------------------------------------------------------------------------- action
def action_label(state: "SimState", next_speed: float | None, plan: np.ndarray, plan_valid: np.ndarray) -> str:
    """The expert's next move as one of ACTIONS, from its actual future (speed, lane intent, heading)."""
    speed_next = state.ego_speed if next_speed is None else next_speed
    if speed_next < STOP_SPEED:
        return "stop"
    if state.lane_change == "left":
        return "change_left"
    if state.lane_change == "right":
        return "change_right"
    valid = np.flatnonzero(plan_valid)
    if len(valid) and state.scenario in ("roundabout", "intersection"):
        yaw = float(plan[valid[-1], 2])
        if abs(yaw) > TURN_YAW:
            return "turn_left" if yaw > 0 else "turn_right"
    accel = (speed_next - state.ego_speed) / FRAME_DT
    if accel < -ACCEL_THRESHOLD:
        near = state.lead_distance is not None and state.lead_distance < SLOW_FOR_LEAD
        return "slow_down_for_lead" if near else "slow_down"
    if accel > ACCEL_THRESHOLD:
        return "speed_up"
    return "keep_lane"


# ---------------------------------------------------------------------------- QA
def general_qa(facts: dict, description: str, rng: np.random.Generator) -> list[QAPair]:
    """A few general questions about the scene, answered from the facts."""
    lead_sentence = _render_group(dict(DESCRIPTION_GROUPS)["lead"], facts, rng)
    pool = [
        ("How many lanes does this road have, and which one is the ego vehicle in?",
         f"The ego vehicle is in lane {facts['lane_index']} from the left, out of {facts['lane_count']}."),
        ("How fast is the ego vehicle driving?", f"The ego vehicle moves at {fmt1(facts['ego_speed'])} m/s."),
        ("Is there a vehicle ahead in the ego lane?", lead_sentence),
        ("Can the ego vehicle change to the left lane?",
         {"none": "No, there is no lane to the left.", "free": "Yes, the left lane is free.",
          "occupied": "Not now, there is a vehicle in the left lane."}[facts["left_lane"]]),
        ("Can the ego vehicle change to the right lane?",
         {"none": "No, there is no lane to the right.", "free": "Yes, the right lane is free.",
          "occupied": "Not now, there is a vehicle in the right lane."}[facts["right_lane"]]),
        ("Describe the driving scene.", description),
    ]
    picks = rng.choice(len(pool), size=min(GENERAL_QUESTIONS, len(pool)), replace=False)
    return [QAPair(question=pool[i][0], answer=pool[i][1], kind="general") for i in sorted(picks)]


def attention_qa(agents: list[AgentBox], lead_id: int | None, lane_width: float) -> QAPair:
    """Which vehicles matter now: the closest ones ahead or alongside, with ego-frame positions."""
    near = [a for a in agents if ATTENTION_AHEAD[0] <= a.x < ATTENTION_AHEAD[1] and abs(a.y) < ATTENTION_SIDE
            and in_number_range([a.x, a.y])]
    near.sort(key=lambda a: (a.agent_id != lead_id, np.hypot(a.x, a.y)))
    parts = []
    for a in near[:ATTENTION_MAX]:
        if a.agent_id == lead_id:
            where = "the lead vehicle in the ego lane"
        elif abs(a.y) < lane_width / 2:
            where = "the vehicle in the ego lane"
        else:
            where = "the vehicle on the left" if a.y > 0 else "the vehicle on the right"
        parts.append(f"{where} at {fmt_point(a.x, a.y)}, moving at {fmt1(min(a.speed, SPEED_LIMIT_TEXT))} m/s")
    if parts:
        answer = "Pay attention to " + "; ".join(parts) + "."
    else:
        answer = "No vehicle needs special attention; the road ahead is clear."
    return QAPair(question="Which vehicles should the ego vehicle pay attention to?", answer=answer,
                  kind="attention")


def _along(plan_xy: np.ndarray, factor: float) -> np.ndarray:
    """The plan's path travelled `factor` times as far at each waypoint (extrapolated past its end)."""
    pts = np.vstack([np.zeros((1, 2)), plan_xy])
    seg = np.diff(pts, axis=0)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
    target = s[1:] * factor
    out = np.stack([np.interp(target, s, pts[:, 0]), np.interp(target, s, pts[:, 1])], -1)
    beyond = target > s[-1]
    if beyond.any() and s[-1] > 0:
        d = seg[-1] / max(np.hypot(*seg[-1]), 1e-9)
        out[beyond] = pts[-1] + d * (target[beyond] - s[-1])[:, None]
    return out


def probe_trajectories(state: "SimState", plan: np.ndarray, agents: list[AgentBox], narrator_cfg: dict,
                       grid: DrivableGrid) -> list[tuple[str, np.ndarray]]:
    """The queried trajectories (name, (k, 2|3) ego frame): the expert's, shifted, slower/faster, into the
    lead vehicle, off the road."""
    k = len(plan)
    ramp = np.minimum(1.0, np.arange(1, k + 1) / 2.0)[:, None]      # full offset after 1 s
    shift = narrator_cfg["lateral_shift"]
    slow, fast = narrator_cfg["speed_factors"]
    probes = [("expert", plan.copy()),
              ("shift_left", plan[:, :2] + ramp * [0.0, shift]),
              ("shift_right", plan[:, :2] - ramp * [0.0, shift]),
              ("slower", _along(plan[:, :2], slow)),
              ("faster", _along(plan[:, :2], fast))]
    lead = next((a for a in agents if a.agent_id == state.lead_id), None)
    if lead is not None and lead.future is not None and state.lead_distance is not None \
            and state.lead_distance < LEAD_NEAR:
        fut = lead.future[:k, :2]
        j = min(INTO_LEAD_STEP, k) - 1
        if not np.isnan(fut[: j + 1]).any():
            traj = [fut[j] * (i + 1) / (j + 1) for i in range(j + 1)]   # straight at the lead's spot at j
            for i in range(j + 1, k):                                    # then stay on it
                if np.isnan(fut[i]).any():
                    break
                traj.append(fut[i])
            probes.append(("into_lead", np.array(traj)))
    offset = _offroad_offset(state, plan, grid)
    if offset is not None:
        probes.append(("off_road", plan[:, :2] + [0.0, offset]))
    return probes


def _offroad_offset(state: "SimState", plan: np.ndarray, grid: DrivableGrid) -> float | None:
    """The smallest sideways offset (ego y, + left) that puts the first waypoint off the lanes: the road
    edge plus a margin, further out where another road lies beside this one (junctions)."""
    c, s = np.cos(state.ego_pose[2]), np.sin(state.ego_pose[2])
    best = None
    for room, sign in ((state.left_room, 1.0), (state.right_room, -1.0)):
        for i in range(OFFROAD_TRIES):
            off = sign * (room + OFFROAD_MARGIN + i * OFFROAD_STEP)
            x, y = plan[0, 0], plan[0, 1] + off
            odom = state.ego_pose[:2] + [c * x - s * y, s * x + c * y]
            if not grid.contains(odom[None])[0]:
                if best is None or abs(off) < abs(best):
                    best = off
                break
    return best


def counterfactual_qa(state: "SimState", plan: np.ndarray, plan_valid: np.ndarray, agents: list[AgentBox],
                      grid: DrivableGrid, narrator_cfg: dict, rng: np.random.Generator) -> list[QAPair]:
    """OmniDrive-style "If you follow the trajectory [PT, ...], what would happen?" pairs, labelled by
    checking the ego box along each trajectory against the agents' future boxes and the drivable grid."""
    k = int(np.argmin(plan_valid)) if not plan_valid.all() else len(plan_valid)
    if k < 2:
        return []
    plan = plan[:k]
    others = []
    for a in agents:
        fut = a.future if a.future is not None else np.full((k, 3), np.nan)
        others.append((a.agent_id, np.vstack([[a.x, a.y, a.yaw], fut[:k]]), a.length, a.width))
    by_id = {a.agent_id: a for a in agents}
    out = []
    for name, traj in probe_trajectories(state, plan, agents, narrator_cfg, grid):
        traj = traj.copy()
        traj[:, :2] = np.round(traj[:, :2], 2)           # check exactly what the question says
        inside = [in_number_range(p) for p in traj[:, :2]]
        n_ok = inside.index(False) if False in inside else len(traj)
        if n_ok < MIN_PROBE_POINTS:                      # keep the prefix the number tokens can write
            continue
        traj = traj[:n_ok]
        result = check_trajectory(traj, state.ego_pose, state.ego_size, others, grid)
        if result.label == "collision":
            hit = by_id[result.agent_id]
            if in_number_range([hit.x, hit.y]):
                options = [t.format(where=fmt_point(hit.x, hit.y)) for t in ANSWERS["collision_at"]]
            else:
                options = ANSWERS["collision"]
        else:
            options = ANSWERS[result.label]
        answer = options[int(rng.integers(len(options)))]
        if result.label == "collision" and result.offroad:
            answer += ANSWERS["also_offroad"]
        points = ", ".join(fmt_point(x, y) for x, y in traj[:, :2])
        out.append(QAPair(question=f"If you follow the trajectory [PT, {points}], what would happen?",
                          answer=answer, kind="counterfactual",
                          trajectory=traj[:, :2].copy(), label=result.label, probe=name))
    return out
