"""The pinhole camera and the renderer (doe_ros/world/camera.py), on synthetic roads and real episodes."""

import numpy as np
import pytest

from doe_ros.world.camera import NEAR, Renderer, Style, _clip_near, camera_from_config, ego_to_camera, project
from doe_ros.world.config import SCENARIOS, default_config
from doe_ros.world.geometry import LaneGeom, RoadMap
from doe_ros.world.sim import WorldSim, agent_boxes

CAM = camera_from_config(default_config("highway")["camera"])


def test_projection_conventions():
    far_ahead = np.array([[1e4, 0.0, CAM.mount_z]])
    uv, valid = project(CAM, far_ahead)
    assert valid[0] and uv[0, 0] == pytest.approx(CAM.cx)
    assert uv[0, 1] == pytest.approx(CAM.cy - CAM.fy * np.tan(CAM.pitch), abs=0.05)  # the horizon
    uv, valid = project(CAM, np.array([[20.0, 3.0, 0.0], [20.0, -3.0, 0.0], [-5.0, 0.0, 0.0]]))
    assert uv[0, 0] < CAM.cx < uv[1, 0]          # +y (left) lands left of the centre
    assert uv[0, 1] > CAM.cy                     # the ground ahead is below the centre
    assert valid[:2].all() and not valid[2]      # behind the camera


def test_near_plane_clipping():
    quad = ego_to_camera(CAM, np.array([[-10.0, 2.0, 0.0], [30.0, 2.0, 0.0], [30.0, -2.0, 0.0], [-10.0, -2.0, 0.0]]))
    clipped = _clip_near(quad)
    assert len(clipped) >= 4 and (clipped[:, 2] >= NEAR - 1e-9).all()
    assert len(_clip_near(quad[[0, 3, 3]] * [1, 1, 0] - [0, 0, 1])) == 0     # wholly behind


def _straight_road(x0: float, x1: float, half_width: float) -> RoadMap:
    s = np.linspace(0.0, x1 - x0, 5)
    xs = x0 + s
    lane = LaneGeom(key=("a", "b", 0), s=s, left=np.column_stack([xs, np.full_like(xs, half_width)]),
                    right=np.column_stack([xs, np.full_like(xs, -half_width)]), left_line=2, right_line=1)
    return RoadMap(key=1, lanes=[lane])


def test_a_road_under_the_camera_renders_without_mirrored_garbage():
    style = Style()
    image = Renderer(CAM, style).render(_straight_road(-200.0, 400.0, 2.0), np.zeros(3), np.zeros((0, 6)), [])
    bottom = image[-1, CAM.width // 2].astype(int)
    assert np.abs(bottom - style.asphalt).sum() < 30           # asphalt right under the camera
    assert image[0, CAM.width // 2, 2] > image[0, CAM.width // 2, 0]     # blue sky on top
    corner = image[-1, 2].astype(int)                          # grass beside a 4 m road
    assert corner[1] > corner[0] and np.abs(corner - style.asphalt).sum() > 40


def _scenes(scenario: str, seed: int, steps: int):
    sim = WorldSim(scenario)
    states = [sim.reset(seed)]
    for _ in range(steps):
        if states[-1].crashed:
            break
        states.append(sim.step_expert())
    return sim, states


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_images_are_not_blank(scenario):
    sim, states = _scenes(scenario, 1, 2)
    image = sim.render(states[-1])
    assert image.shape == (CAM.height, CAM.width, 3) and image.dtype == np.uint8
    assert image.std() > 20
    top, bottom = image[:5].reshape(-1, 3).mean(0), image[-5:].reshape(-1, 3).mean(0)
    assert top[2] > top[0] + 30                    # sky is blue
    assert np.abs(top - bottom).sum() > 60         # the bottom is ground, not sky


PROBE = (255, 0, 255)   # a colour nothing else in the scene has


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_projected_agent_boxes_land_on_rendered_vehicles(scenario):
    # Real traffic, every car painted PROBE: the projected centre of each gt box must show a (shaded,
    # slightly fogged) PROBE pixel, and the plain render must differ from the road-only render somewhere.
    sim, states = _scenes(scenario, 3, 8)
    probe_renderer = Renderer(sim.camera, Style(window=PROBE, light=PROBE))   # every car part is PROBE
    checked = 0
    for st in states:
        boxes = np.array([[*a.pose, a.length, a.width, a.height] for a in st.agents]).reshape(-1, 6)
        painted = probe_renderer.render(sim.road_map, st.ego_pose, boxes, [PROBE] * len(boxes))
        for box in agent_boxes(st, []):
            if not 6.0 < box.x < 60.0:
                continue
            uv, valid = project(sim.camera, np.array([[box.x, box.y, box.height / 2.0]]))
            if not valid[0]:
                continue
            u, v = np.round(uv[0]).astype(int)
            r, g, b = painted[v, u].astype(int)
            assert r > g + 60 and b > g + 60, f"agent {box.agent_id} at ({u}, {v}) shows {painted[v, u]}"
            checked += 1
        road_only = sim.renderer.render(sim.road_map, st.ego_pose, np.zeros((0, 6)), [])
        assert len(boxes) == 0 or (sim.render(st) != road_only).any()
    assert checked > 0
