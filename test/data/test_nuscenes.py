"""doe_ros/data/nuscenes.py on a tiny fixture in the OmniDrive-nuScenes layout, written by the test."""

from __future__ import annotations

import json
import math
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from doe_ros.data.nuscenes import load_nuscenes
from doe_ros.errors import UserError

SCENES = {"scene-a": 3, "scene-b": 1}


def _quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]  # nuScenes (w, x, y, z)


def write_fixture(root: Path) -> Path:
    """data_root with CAM_FRONT images, an info pickle with 4 infos and desc/vqa/conv JSON; returns the pickle."""
    infos = []
    for scene, count in SCENES.items():
        for idx in range(count):
            token = f"{scene}-tok{idx}"
            rel = f"samples/CAM_FRONT/{token}.png"
            image = np.zeros((90, 160, 3), np.uint8)
            image[:45] = (200, 150, 90)  # BGR sky
            image[45:, 10 * idx:10 * idx + 30] = (0, 0, 255)
            (root / "samples" / "CAM_FRONT").mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / rel), image)
            plan = np.zeros((1, 6, 3), np.float32)
            plan[0, :, 0] = np.arange(1, 7) * 4.0
            mask = np.ones((1, 6, 2), bool)
            if scene == "scene-b":
                mask[0, 4:] = False
            infos.append({
                "token": token, "scene_token": scene, "frame_idx": idx,
                "timestamp": 1_533_000_000_000_000 + idx * 500_000,  # microseconds
                "cams": {"CAM_FRONT": {"data_path": f"./data/nuscenes/{rel}",
                                       "cam_intrinsic": np.array([[120.0, 0, 80], [0, 120.0, 45], [0, 0, 1]]),
                                       "sensor2ego_translation": [1.7, 0.0, 1.5]}},
                "ego2global_translation": [100.0 + 4.0 * idx, 50.0, 0.0],
                "ego2global_rotation": _quat(0.0),
                "gt_planning": plan, "gt_planning_mask": mask,
                "gt_boxes": np.array([[12.0, 3.0, 0.5, 4.5, 1.9, 1.6, 0.1]]),
                "gt_names": np.array(["car"]),
                "gt_velocity": np.array([[3.0, 4.0]]),
                "gt_fut_traj": np.tile([[2.0, 0.0]], (1, 6, 1)),
                "gt_fut_traj_mask": np.concatenate([np.ones((1, 3, 2)), np.zeros((1, 3, 2))], axis=1),
                "gt_fut_yaw": np.zeros((1, 6)),
                "location": "boston-seaport",
            })
            for kind, payload in (
                ("desc", {"description": f"A road, frame {idx}.", "action": "Go straight."}),
                ("vqa", [{"question": "If you follow the trajectory [PT, (+1.50, +0.00), (+3.00, -0.50)], "
                                      "what would happen?", "answer": "It is safe."},
                         {"question": "What should you pay attention to?", "answer": "The car ahead."}]),
                ("conv", [{"question": "Is it daytime?", "answer": "Yes."}]),
            ):
                d = root / "qa" / kind / "val"
                d.mkdir(parents=True, exist_ok=True)
                (d / f"{token}.json").write_text(json.dumps(payload))
    path = root / "nuscenes2d_ego_temporal_infos_val.pkl"
    with path.open("wb") as f:
        pickle.dump({"infos": infos, "metadata": {"version": "v1.0-mini"}}, f)
    return path


def test_fixture_loads_into_the_schema(tmp_path):
    info = write_fixture(tmp_path)
    episodes = load_nuscenes(info, tmp_path, tmp_path / "qa", split="val")
    assert [e.meta.episode_id for e in episodes] == ["scene-a", "scene-b"]
    a = episodes[0]
    assert len(a) == 3 and a.meta.source == "nuscenes"
    s0, s1 = a.samples[0], a.samples[1]
    assert s0.image.shape == (90, 160, 3) and tuple(s0.image[0, 0]) == (90, 150, 200)  # BGR file -> RGB
    assert s1.stamp_ns - s0.stamp_ns == 500_000_000
    np.testing.assert_allclose(s1.ego_pose, [104.0, 50.0, 0.0])
    assert s0.ego_motion is None
    np.testing.assert_allclose(s1.ego_motion, [4.0, 0.0, 0.0], atol=1e-9)
    assert s1.ego_speed == pytest.approx(8.0)
    np.testing.assert_allclose(s0.future_plan[:, 0], np.arange(1, 7) * 4.0)
    assert s0.future_valid.all() and episodes[1].samples[0].future_valid.tolist() == [True] * 4 + [False] * 2
    assert s0.description == "A road, frame 0." and s0.action_text == "Go straight."
    assert [q.kind for q in s0.qa] == ["counterfactual", "vqa", "general"]
    np.testing.assert_allclose(s0.qa[0].trajectory, [[1.5, 0.0], [3.0, -0.5]])
    car = s0.agents[0]
    assert (car.x, car.y, car.length, car.width, car.category) == (12.0, 3.0, 4.5, 1.9, "car")
    assert car.speed == pytest.approx(5.0)
    np.testing.assert_allclose(car.future[:3, 0], [14.0, 16.0, 18.0])
    assert np.isnan(car.future[3:]).all()
    assert s0.camera.fx == 120.0 and s0.camera.mount_x == 1.7
    assert s0.facts["token"] == "scene-a-tok0" and s0.facts["location"] == "boston-seaport"


def test_missing_files_are_named(tmp_path):
    info = write_fixture(tmp_path)
    missing = tmp_path / "samples" / "CAM_FRONT" / "scene-a-tok1.png"
    missing.unlink()
    with pytest.raises(UserError, match="scene-a-tok1.png"):
        load_nuscenes(info, tmp_path, tmp_path / "qa")
    cv2.imwrite(str(missing), np.zeros((9, 16, 3), np.uint8))
    (tmp_path / "qa" / "desc" / "val" / "scene-b-tok0.json").unlink()
    with pytest.raises(UserError, match=r"desc/val/scene-b-tok0.json"):
        load_nuscenes(info, tmp_path, tmp_path / "qa")
    with pytest.raises(UserError, match="nope.pkl"):
        load_nuscenes(tmp_path / "nope.pkl", tmp_path)
    assert len(load_nuscenes(info, tmp_path)) == 2  # without QA nothing else is needed
