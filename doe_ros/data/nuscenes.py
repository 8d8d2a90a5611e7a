"""nuScenes + OmniDrive-nuScenes QA loaded into the sample schema, one `EpisodeData` per scene.

Layout (reference/eval_conventions.md 2.1, reference/doe1_lumina.md 1.3):

    data_root/<cams['CAM_FRONT']['data_path'] without its './data/nuscenes/' prefix>   CAM_FRONT images
    info pickle {'infos': [...]} (e.g. nuscenes2d_ego_temporal_infos_val.pkl)        per keyframe info
    qa_root/desc/{split}/{token}.json   {"description": str, "action": str}
    qa_root/vqa/{split}/{token}.json    [{"question", "answer"}, ...] (attention/action/counterfactual)
    qa_root/conv/{split}/{token}.json   [{"question", "answer"}, ...] (general conversation)

OmniDrive's "ego" infos hold every box and trajectory in the ego (IMU) frame of the keyframe, x forward,
y left, the same frame as our schema: `gt_planning` (1, 6, 3) cumulative (x, y, yaw), `gt_boxes` (N, 7+)
`[x, y, z, l, w, h, yaw, ...]`, `gt_fut_traj` (N, T, 2) per-step offsets (VAD layout, summed here),
`gt_fut_yaw` (N, T) per-step yaw changes, `gt_velocity` (N, 2).
"""

from __future__ import annotations

import json
import math
import pickle
import re
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from doe_ros.data.schema import (
    PLAN_STEPS,
    QA,
    Agent,
    Camera,
    EpisodeData,
    EpisodeMeta,
    Sample,
    ego_motion_between,
)
from doe_ros.errors import UserError
from doe_ros.model.pose import quaternion_yaw

CAMERA = "CAM_FRONT"
# Doe-1's gen_data.py slices data_path[16:] to drop this prefix; we strip it by name instead.
PATH_PREFIXES = ("./data/nuscenes/", "data/nuscenes/")
COUNTERFACTUAL_RE = re.compile(r"If you follow the trajectory", re.IGNORECASE)
# OmniDrive prints points as "(+x.xx, +y.yy)" (eval_conventions.md 1.5).
POINT_RE = re.compile(r"\(([+-]?\d*\.?\d+)\s*,\s*([+-]?\d*\.?\d+)\)")
REQUIRED_INFO_KEYS = ("token", "cams", "gt_planning")
US_TO_NS = 1000


def load_infos(info_path: str | Path) -> list[dict]:
    """The `infos` list of an OmniDrive/nuScenes info pickle; UserError if missing or malformed."""
    path = Path(info_path)
    if not path.is_file():
        raise UserError(f"nuScenes info pickle {str(path)!r} does not exist; expected e.g. "
                        "nuscenes2d_ego_temporal_infos_val.pkl")
    # pickle.load is banned elsewhere in this project; here it reads the user's own dataset file, which
    # exists only as a pickle (nuScenes/OmniDrive info format). Never point this at untrusted downloads.
    try:
        with path.open("rb") as f:
            data = pickle.load(f)
    except (pickle.UnpicklingError, EOFError, AttributeError, ModuleNotFoundError, ValueError) as err:
        raise UserError(f"{str(path)!r} is not a readable info pickle ({err}); "
                        "expected a dict with key 'infos'") from None
    infos = data.get("infos") if isinstance(data, dict) else None
    if not isinstance(infos, list):
        raise UserError(f"{str(path)!r} has no 'infos' list; expected {{'infos': [...], 'metadata': ...}}")
    for i, info in enumerate(infos):
        missing = [k for k in REQUIRED_INFO_KEYS if k not in info]
        if missing:
            raise UserError(f"{str(path)!r}: info {i} lacks {missing}; "
                            f"expected OmniDrive infos with {list(REQUIRED_INFO_KEYS)}")
    return infos


def image_path(info: dict, data_root: Path) -> Path:
    """Where the CAM_FRONT image of `info` lives under `data_root`."""
    raw = str(info["cams"][CAMERA]["data_path"])
    if Path(raw).is_absolute():
        return Path(raw)
    for prefix in PATH_PREFIXES:
        if raw.startswith(prefix):
            raw = raw[len(prefix):]
            break
    return data_root / raw


def _yaw_from_quaternion(q) -> float:
    w, x, y, z = (float(v) for v in q)  # nuScenes stores quaternions as (w, x, y, z)
    return quaternion_yaw(w, x, y, z)


def ego_pose(info: dict) -> np.ndarray | None:
    """(x, y, yaw) of the ego in the global frame, from `ego2global_translation/rotation`."""
    if "ego2global_translation" in info and "ego2global_rotation" in info:
        t = np.asarray(info["ego2global_translation"], dtype=np.float64)
        return np.array([t[0], t[1], _yaw_from_quaternion(info["ego2global_rotation"])])
    return None


def _read_json(path: Path, expected: str):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise UserError(f"{str(path)!r} is not JSON ({err}); expected {expected}") from None


def _qa_list(path: Path, kind_of) -> tuple[QA, ...]:
    if not path.is_file():
        return ()
    items = _read_json(path, "a list of {question, answer}")
    if not isinstance(items, list) or not all(isinstance(q, dict) and "question" in q and "answer" in q for q in items):
        raise UserError(f"{str(path)!r}: expected a list of {{\"question\": str, \"answer\": str}}")
    out = []
    for q in items:
        kind = kind_of(q["question"])
        trajectory = None
        if kind == "counterfactual":
            points = POINT_RE.findall(q["question"])
            trajectory = np.asarray(points, dtype=np.float64).reshape(-1, 2) if points else None
        out.append(QA(kind=kind, question=str(q["question"]), answer=str(q["answer"]), trajectory=trajectory))
    return tuple(out)


def _agents(info: dict) -> tuple[Agent, ...]:
    raw = info.get("gt_boxes")
    empty = raw is None or np.size(raw) == 0
    boxes = np.zeros((0, 7)) if empty else np.asarray(raw, dtype=np.float64).reshape(len(raw), -1)
    n = len(boxes)
    names = list(info.get("gt_names", ["car"] * n))
    velocity = info.get("gt_velocity")
    velocity = np.full((n, 2), np.nan) if velocity is None else np.asarray(velocity, dtype=np.float64).reshape(n, -1)
    ids = info.get("instance_inds", info.get("gt_inds", range(n)))
    fut, fut_mask, fut_yaw = info.get("gt_fut_traj"), info.get("gt_fut_traj_mask"), info.get("gt_fut_yaw")
    agents = []
    for i, box in enumerate(boxes):
        future = None
        if fut is not None:
            steps = np.asarray(fut[i], dtype=np.float64).reshape(-1, 2)[:PLAN_STEPS]
            mask = (np.ones(len(steps), dtype=bool) if fut_mask is None
                    else np.asarray(fut_mask[i], dtype=bool).reshape(-1, 2)[:PLAN_STEPS].all(axis=1))
            dyaw = np.zeros(len(steps)) if fut_yaw is None else np.asarray(fut_yaw[i], dtype=np.float64)[: len(steps)]
            future = np.empty((len(steps), 3))
            future[:, :2] = box[:2] + np.cumsum(steps, axis=0)  # VAD offsets are per step
            future[:, 2] = box[6] + np.cumsum(dyaw)
            # A step the mask drops makes every later position unknown too (offsets are chained).
            future[~np.cumprod(mask).astype(bool)] = np.nan
        agents.append(Agent(
            agent_id=i if isinstance(ids[i], str) else int(ids[i]),
            x=float(box[0]), y=float(box[1]), yaw=float(box[6]),
            length=float(box[3]), width=float(box[4]), height=float(box[5]),
            category=str(names[i]) if i < len(names) else "car",
            speed=float(np.hypot(velocity[i][0], velocity[i][1])),
            future=future,
        ))
    return tuple(agents)


def _camera(info: dict, image: np.ndarray) -> Camera:
    cam = info["cams"][CAMERA]
    k = np.asarray(cam.get("cam_intrinsic", np.eye(3)), dtype=np.float64)
    mount = np.asarray(cam.get("sensor2ego_translation", (0.0, 0.0, 0.0)), dtype=np.float64)
    h, w = image.shape[:2]
    return Camera(width=w, height=h, fx=float(k[0, 0]), fy=float(k[1, 1]), cx=float(k[0, 2]), cy=float(k[1, 2]),
                  mount_x=float(mount[0]), mount_y=float(mount[1]), mount_z=float(mount[2]))


def _speed(info: dict, pose: np.ndarray | None, previous: tuple[np.ndarray | None, int] | None,
           stamp: int) -> float | None:
    can_bus = info.get("can_bus")
    if can_bus is not None and len(can_bus) >= 16:
        return float(np.linalg.norm(np.asarray(can_bus, dtype=np.float64)[13:16]))  # BEVFormer layout: velocity
    if pose is not None and previous is not None and previous[0] is not None and stamp > previous[1]:
        return float(np.hypot(*(pose[:2] - previous[0][:2])) / ((stamp - previous[1]) * 1e-9))
    return None


def iter_nuscenes(info_path: str | Path, data_root: str | Path, qa_root: str | Path | None = None,
                  split: str = "val") -> Iterator[EpisodeData]:
    """Yield one `EpisodeData` per scene (keyframes sorted by `frame_idx`), loading images scene by scene."""
    data_root = Path(data_root)
    infos = load_infos(info_path)
    qa = None if qa_root is None else Path(qa_root)
    for info in infos:  # fail before any loading: name the first missing file
        for needed in _files_of(info, data_root, qa, split):
            if not needed.is_file():
                raise UserError(f"nuScenes file {str(needed)!r} does not exist (token {info['token']}); "
                                f"expected the layout in doe_ros/data/nuscenes.py")
    scenes: dict[str, list[dict]] = {}
    for info in infos:
        scenes.setdefault(str(info.get("scene_token", info["token"])), []).append(info)
    for scene_token, frames in scenes.items():
        frames.sort(key=lambda x: int(x.get("frame_idx", 0)))
        yield _scene(scene_token, frames, data_root, qa, split, Path(info_path))


def load_nuscenes(info_path: str | Path, data_root: str | Path, qa_root: str | Path | None = None,
                  split: str = "val") -> list[EpisodeData]:
    """Every scene of the info pickle as `EpisodeData` (all images in memory: use `iter_nuscenes` for full val)."""
    return list(iter_nuscenes(info_path, data_root, qa_root, split))


def _files_of(info: dict, data_root: Path, qa: Path | None, split: str) -> list[Path]:
    files = [image_path(info, data_root)]
    if qa is not None:
        files.append(qa / "desc" / split / f"{info['token']}.json")
    return files


def _scene(scene_token: str, frames: list[dict], data_root: Path, qa: Path | None, split: str,
           info_path: Path) -> EpisodeData:
    samples = []
    previous: tuple[np.ndarray | None, int] | None = None
    previous_idx: int | None = None
    camera = None
    for info in frames:
        token = str(info["token"])
        file = image_path(info, data_root)
        bgr = cv2.imread(str(file), cv2.IMREAD_COLOR)
        if bgr is None:
            raise UserError(f"nuScenes image {str(file)!r} does not decode; expected a JPEG/PNG CAM_FRONT image")
        image = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        camera = camera or _camera(info, image)
        stamp = int(info.get("timestamp", 0)) * US_TO_NS
        pose = ego_pose(info)
        frame_idx = int(info.get("frame_idx", len(samples)))
        contiguous = previous is not None and previous_idx == frame_idx - 1
        motion = (ego_motion_between(previous[0], pose)
                  if contiguous and pose is not None and previous[0] is not None else None)
        plan = np.asarray(info["gt_planning"], dtype=np.float64).reshape(-1, 3)[:PLAN_STEPS]
        mask = info.get("gt_planning_mask")
        valid = (np.ones(len(plan), dtype=bool) if mask is None
                 else np.asarray(mask, dtype=bool).reshape(len(plan), -1).all(axis=1))
        description, action = "", ""
        qa_pairs: tuple[QA, ...] = ()
        if qa is not None:
            desc_file = qa / "desc" / split / f"{token}.json"
            desc = _read_json(desc_file, '{"description": str, "action": str}')
            if not isinstance(desc, dict):
                raise UserError(f"{str(desc_file)!r}: expected an object with 'description' and 'action'")
            description, action = str(desc.get("description", "")), str(desc.get("action", ""))
            qa_pairs = _qa_list(qa / "vqa" / split / f"{token}.json",
                                lambda q: "counterfactual" if COUNTERFACTUAL_RE.search(q) else "vqa")
            qa_pairs += _qa_list(qa / "conv" / split / f"{token}.json", lambda q: "general")
        facts = {"token": token, "frame_idx": frame_idx}
        for key in ("location", "gt_planning_command", "ego_command"):
            if key in info:
                facts[key] = np.asarray(info[key]).tolist()
        samples.append(Sample(
            image=image, stamp_ns=stamp, ego_pose=pose, ego_speed=_speed(info, pose, previous, stamp),
            ego_motion=motion, future_plan=plan, future_valid=valid, agents=_agents(info),
            description=description, action_text=action, qa=qa_pairs, facts=facts, scenario="nuscenes",
            episode_id=scene_token, frame_index=frame_idx, camera=camera,
        ))
        previous, previous_idx = (pose, stamp), frame_idx
    meta = EpisodeMeta(episode_id=scene_token, scenario="nuscenes", source="nuscenes", camera=camera, split=split,
                       config={"info_path": str(info_path), "data_root": str(data_root),
                               "qa_root": None if qa is None else str(qa)})
    return EpisodeData(meta=meta, samples=tuple(samples))
