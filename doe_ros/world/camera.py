"""Front-camera renderer of the built-in world: a pinhole camera over flat-shaded roads and 3D car boxes.

Painter's algorithm without a z-buffer: background (sky gradient, fogged grass) -> every road quad ->
every lane marking -> cars far to near. Every polygon is clipped in camera space against the near plane
(z >= NEAR) before projection (points behind the camera would project mirrored) and filled on its own
with `cv2.fillConvexPoly` (`fillPoly` with several polygons fills even-odd and punches holes) with
sub-pixel `shift`. Road and marking quads are built once per road network and windowed around the ego
each frame with one vectorised distance test, so highway's 10 km lanes cost nothing when out of range.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from doe_ros.world.geometry import RoadMap, box_corners, points_to_frame
from doe_ros.world.types import CameraModel

NEAR = 0.5               # m, near clipping plane
SHIFT = 4                # fixed-point fraction bits of polygon vertices (1/16 px)
FOG_START = 30.0         # m; no fog closer than this
FOG_MAX = 0.85           # fog share at the draw distance
BEHIND = 10.0            # m behind the ego still considered (near-plane clipping keeps what shows)
MARK_HALF_WIDTH = 0.08   # m, half width of a painted line
DASH_LENGTH = 3.0        # m, striped line: dash ...
DASH_PERIOD = 9.0        # m ... and dash + gap
GROUND_CLEARANCE = 0.25  # m between the road and a car body (the shadow fills it)
SHADOW_GROW = 0.15       # m the shadow extends past the body footprint
WINDOW_BAND = (0.6, 0.9)  # window band, as fractions of the car height ...
WINDOW_SPAN = (0.08, 0.92)  # ... and of the face's width (front and rear)
SIDE_WINDOW_SPAN = (0.25, 0.78)  # side windows: the cabin, not the bonnet and boot
LIGHT_BAND = (0.38, 0.55)  # rear lights, fractions of the car height
LIGHT_INSET = 0.05       # fraction of the car width between a rear light and the side
LIGHT_WIDTH = 0.22       # fraction of the car width per rear light
ROOF_SHADE, ROOF_LIFT = 1.1, 10.0   # the roof catches the most light
# Faces of a box as (footprint corner a, corner b, shade, is the rear face, window span); corners FL, RL, RR, FR.
FACES = ((1, 2, 0.8, True, WINDOW_SPAN), (3, 0, 0.9, False, WINDOW_SPAN),
         (0, 1, 0.7, False, SIDE_WINDOW_SPAN), (2, 3, 0.7, False, SIDE_WINDOW_SPAN))
GUARD_BAND = 4           # image widths beyond the borders vertices are clamped to (keeps int32 fixed point)
NOISE_AMPLITUDE = 10.0   # grass texture, +- grey levels
STYLE_JITTER = {"sky_top": 20, "sky_horizon": 12, "grass": 18, "asphalt": 15}   # per-episode colour spread
DEDUP_TOLERANCE = 0.05  # m; marking quads whose centres agree this closely are one line
LINE_NONE = 0
LINE_STRIPED = 1


@dataclass(frozen=True)
class Style:
    """Colours of a scene (RGB); `random` varies them per episode so the model cannot key on one look."""

    sky_top: tuple = (70, 120, 200)
    sky_horizon: tuple = (185, 205, 225)
    grass: tuple = (80, 125, 60)
    asphalt: tuple = (85, 85, 90)
    marking: tuple = (235, 235, 225)
    shadow: tuple = (30, 30, 32)
    window: tuple = (35, 45, 60)
    light: tuple = (220, 20, 20)

    @classmethod
    def random(cls, rng: np.random.Generator) -> "Style":
        """Small per-episode variations of sky, grass and asphalt (+- STYLE_JITTER grey levels)."""
        def jit(c, amount):
            return tuple(int(v) for v in np.clip(np.array(c) + rng.integers(-amount, amount + 1, 3), 0, 255))
        base = cls()
        grey = int(rng.integers(-STYLE_JITTER["asphalt"], STYLE_JITTER["asphalt"] + 1))
        return cls(sky_top=jit(base.sky_top, STYLE_JITTER["sky_top"]),
                   sky_horizon=jit(base.sky_horizon, STYLE_JITTER["sky_horizon"]),
                   grass=jit(base.grass, STYLE_JITTER["grass"]),
                   asphalt=tuple(int(np.clip(v + grey, 0, 255)) for v in base.asphalt))


def camera_from_config(cam: dict) -> CameraModel:
    """The CameraModel of a `config["camera"]` dict (pixel-centre convention: u = 0 is pixel 0's centre)."""
    width, height = int(cam["width"]), int(cam["height"])
    fx = (width / 2.0) / np.tan(np.deg2rad(cam["fov_deg"]) / 2.0)
    return CameraModel(width=width, height=height, fx=float(fx), fy=float(fx), cx=(width - 1) / 2.0,
                       cy=(height - 1) / 2.0, mount_x=float(cam["mount_x"]), mount_y=float(cam["mount_y"]),
                       mount_z=float(cam["mount_z"]), pitch=float(np.deg2rad(cam["pitch_deg"])))


def ego_to_camera(camera: CameraModel, pts: np.ndarray) -> np.ndarray:
    """Ego-frame points (..., 3) (x fwd, y left, z up) -> camera frame (x right, y down, z forward)."""
    r = pts - np.array([camera.mount_x, camera.mount_y, camera.mount_z])
    c, s = np.cos(camera.pitch), np.sin(camera.pitch)
    return np.stack([-r[..., 1], -s * r[..., 0] - c * r[..., 2], c * r[..., 0] - s * r[..., 2]], axis=-1)


def project(camera: CameraModel, points_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) of ego-frame points (N, 3) and whether each is in front and in the image."""
    pc = ego_to_camera(camera, np.asarray(points_ego, dtype=np.float64))
    z = np.maximum(pc[..., 2], 1e-6)
    uv = np.stack([camera.fx * pc[..., 0] / z + camera.cx, camera.fy * pc[..., 1] / z + camera.cy], -1)
    valid = ((pc[..., 2] >= NEAR) & (uv[..., 0] >= -0.5) & (uv[..., 0] < camera.width - 0.5)
             & (uv[..., 1] >= -0.5) & (uv[..., 1] < camera.height - 0.5))
    return uv, valid


def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman of a camera-space polygon (n, 3) against z >= NEAR."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= NEAR, b[2] >= NEAR
        if ina:
            out.append(a)
        if ina != inb:
            t = (NEAR - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if len(out) >= 3 else np.zeros((0, 3))


def _fog(colors: np.ndarray, dist: np.ndarray, fog_color: np.ndarray, far: float) -> np.ndarray:
    """Blend colours (N, 3) towards the horizon colour with distance (N,)."""
    a = FOG_MAX * np.clip((dist - FOG_START) / max(far - FOG_START, 1.0), 0.0, 1.0)
    return colors * (1.0 - a[:, None]) + fog_color[None, :] * a[:, None]


class Renderer:
    """Draws front-camera frames of a road map with cars, at `camera`'s size (supersampled internally)."""

    def __init__(self, camera: CameraModel, style: Style | None = None, supersample: int = 2,
                 draw_distance: float = 160.0, noise_seed: int = 0):
        self.camera = camera
        self.style = style or Style()
        self.k = int(supersample)
        self.draw_distance = float(draw_distance)
        k = self.k
        # Intrinsics of the large canvas: pixel i of the small image covers k pixels of the large one.
        self._big = CameraModel(width=camera.width * k, height=camera.height * k, fx=camera.fx * k,
                                fy=camera.fy * k, cx=k * (camera.cx + 0.5) - 0.5, cy=k * (camera.cy + 0.5) - 0.5,
                                mount_x=camera.mount_x, mount_y=camera.mount_y, mount_z=camera.mount_z,
                                pitch=camera.pitch)
        self._fog_color = np.array(self.style.sky_horizon, dtype=np.float64)
        self._background = self._make_background(noise_seed)
        self._map_key = None
        self._road = self._marks = self._road_c = self._marks_c = None

    # ------------------------------------------------------------------ static layers
    def _make_background(self, noise_seed: int) -> np.ndarray:
        """Sky gradient above the horizon, grass fading into fog below it (large canvas)."""
        cam, st = self._big, self.style
        h, w = cam.height, cam.width
        rows = np.arange(h, dtype=np.float64)
        # Ray angle below the horizon of each row; > 0 rows see the ground.
        below = np.arctan((rows - cam.cy) / cam.fy) + cam.pitch
        horizon = cam.cy - cam.fy * np.tan(cam.pitch)
        t = np.clip(rows / max(horizon, 1.0), 0.0, 1.0)[:, None]
        sky = np.array(st.sky_top) * (1 - t) + np.array(st.sky_horizon) * t
        dist = np.where(below > 1e-4, cam.mount_z / np.tan(np.maximum(below, 1e-4)), 1e9)
        ground = _fog(np.tile(np.array(st.grass, dtype=np.float64), (h, 1)), np.minimum(dist, self.draw_distance),
                      self._fog_color, self.draw_distance)
        img = np.where((below > 0)[:, None], ground, sky)[:, None, :].repeat(w, axis=1)
        noise = np.random.default_rng(noise_seed).normal(0.0, NOISE_AMPLITUDE, (h, w, 1))
        img = img + noise * (below > 0)[:, None, None] * np.clip(1 - dist / self.draw_distance, 0, 1)[:, None, None]
        return np.clip(img, 0, 255).astype(np.uint8)

    def _build_map(self, road_map: RoadMap) -> None:
        """Road and marking quads of a network (odom, (M, 4, 2)) with their centres for windowing."""
        road = road_map.quads()
        marks = []
        for lane in road_map.lanes:
            for edge, kind in ((lane.left, lane.left_line), (lane.right, lane.right_line)):
                if kind == LINE_NONE or len(lane.s) < 2:
                    continue
                if kind == LINE_STRIPED:
                    starts = np.arange(0.0, lane.s[-1] - DASH_LENGTH, DASH_PERIOD)
                    s0, s1 = starts, starts + DASH_LENGTH
                else:
                    s0, s1 = lane.s[:-1], lane.s[1:]
                if len(s0) == 0:
                    continue
                a = np.stack([np.interp(s0, lane.s, edge[:, 0]), np.interp(s0, lane.s, edge[:, 1])], -1)
                b = np.stack([np.interp(s1, lane.s, edge[:, 0]), np.interp(s1, lane.s, edge[:, 1])], -1)
                d = b - a
                n = np.stack([-d[:, 1], d[:, 0]], -1) / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
                off = n * MARK_HALF_WIDTH
                marks.append(np.stack([a + off, b + off, b - off, a - off], axis=1))
        marks = np.concatenate(marks) if marks else np.zeros((0, 4, 2))
        # Adjacent lanes both paint their shared line: keep one copy of each quad.
        _, first = np.unique(np.round(marks.mean(1) / DEDUP_TOLERANCE), axis=0, return_index=True)
        marks = marks[np.sort(first)]
        self._road, self._road_c = road, road.mean(1)
        self._marks, self._marks_c = marks, marks.mean(1)
        self._map_key = road_map.key

    # ------------------------------------------------------------------ drawing
    def render(self, road_map: RoadMap, ego_pose: np.ndarray, boxes: np.ndarray,
               colors: list[tuple[int, int, int]]) -> np.ndarray:
        """RGB frame (H, W, 3) uint8 of `road_map` seen from `ego_pose` (odom), with cars `boxes`.

        `boxes` is (N, 6): x, y, yaw (odom), length, width, height; `colors` one RGB per box.
        """
        if self._map_key != road_map.key:   # ids are ints: compare with !=, never `is not`
            self._build_map(road_map)
        img = self._background.copy()
        self._draw_ground(img, self._road, self._road_c, ego_pose, np.array(self.style.asphalt, dtype=np.float64))
        self._draw_ground(img, self._marks, self._marks_c, ego_pose,
                          np.array(self.style.marking, dtype=np.float64))
        self._draw_cars(img, ego_pose, np.asarray(boxes, dtype=np.float64).reshape(-1, 6), colors)
        if self.k > 1:
            img = cv2.resize(img, (self.camera.width, self.camera.height), interpolation=cv2.INTER_AREA)
        return img

    def _draw_ground(self, img: np.ndarray, quads: np.ndarray, centres: np.ndarray, ego_pose: np.ndarray,
                     color: np.ndarray) -> None:
        """Fill the ground quads (odom) near the ego (the sliding window), fogged by distance."""
        if len(quads) == 0:
            return
        centres = points_to_frame(ego_pose, centres)
        keep = ((centres[:, 0] > -BEHIND) & (centres[:, 0] < self.draw_distance)
                & (np.abs(centres[:, 1]) < self.draw_distance))
        if not keep.any():
            return
        local = points_to_frame(ego_pose, quads[keep])
        pts = np.concatenate([local, np.zeros(local.shape[:-1] + (1,))], axis=-1)
        dist = np.hypot(centres[keep, 0], centres[keep, 1])
        cols = _fog(np.tile(color, (len(pts), 1)), dist, self._fog_color, self.draw_distance)
        self._fill(img, ego_to_camera(self._big, pts), cols)

    def _fill(self, img: np.ndarray, polys: np.ndarray, cols: np.ndarray) -> None:
        """Clip, project and fill camera-space polygons (M, n, 3), one fillConvexPoly each."""
        cam = self._big
        z = polys[..., 2]
        front = (z >= NEAR).all(axis=1)
        some = (z >= NEAR).any(axis=1)
        out: list[tuple[np.ndarray, tuple]] = []
        scale = float(1 << SHIFT)
        if front.any():
            p = polys[front]
            uv = np.stack([cam.fx * p[..., 0] / p[..., 2] + cam.cx, cam.fy * p[..., 1] / p[..., 2] + cam.cy], -1)
            vis = ~((uv[..., 0] < 0).all(1) | (uv[..., 0] >= cam.width).all(1)
                    | (uv[..., 1] < 0).all(1) | (uv[..., 1] >= cam.height).all(1))
            fixed = np.round(np.clip(uv[vis], -GUARD_BAND * cam.width, (GUARD_BAND + 1) * cam.width) * scale).astype(np.int32)
            out.extend(zip(fixed, cols[front][vis].tolist()))
        for idx in np.flatnonzero(some & ~front):
            p = _clip_near(polys[idx])
            if len(p) < 3:
                continue
            uv = np.stack([cam.fx * p[:, 0] / p[:, 2] + cam.cx, cam.fy * p[:, 1] / p[:, 2] + cam.cy], -1)
            fixed = np.round(np.clip(uv, -GUARD_BAND * cam.width, (GUARD_BAND + 1) * cam.width) * scale).astype(np.int32)
            out.append((fixed, cols[idx].tolist()))
        for q, c in out:
            cv2.fillConvexPoly(img, q, c, cv2.LINE_8, SHIFT)

    def _draw_cars(self, img: np.ndarray, ego_pose: np.ndarray, boxes: np.ndarray, colors) -> None:
        """3D boxes, far to near, all cars in one vectorised batch: shadow, visible faces, windows, lights, roof."""
        if len(boxes) == 0:
            return
        xy = points_to_frame(ego_pose, boxes[:, :2])
        yaw = boxes[:, 2] - ego_pose[2]
        dist = np.hypot(xy[:, 0], xy[:, 1])
        keep = (dist <= self.draw_distance) & (xy[:, 0] > -BEHIND)
        order = [i for i in np.argsort(-dist) if keep[i]]
        if not order:
            return
        xy, yaw, dist, dims = xy[order], yaw[order], dist[order], boxes[order, 3:6]
        base = np.array([colors[i] for i in order], dtype=np.float64)
        n = len(order)
        length, width, height = dims[:, 0], dims[:, 1], dims[:, 2]
        shadow2 = box_corners(xy[:, 0], xy[:, 1], yaw, length + 2 * SHADOW_GROW, width + 2 * SHADOW_GROW)
        foot = box_corners(xy[:, 0], xy[:, 1], yaw, length, width)           # FL, RL, RR, FR (CCW)
        lo = np.concatenate([foot, np.full((n, 4, 1), GROUND_CLEARANCE)], -1)
        hi = np.concatenate([foot, np.broadcast_to(height[:, None, None], (n, 4, 1))], -1)
        cam_pos = np.array([self.camera.mount_x, self.camera.mount_y, self.camera.mount_z])
        st = self.style
        quads, cols, vis = [np.concatenate([shadow2, np.zeros((n, 4, 1))], -1)], [np.tile(st.shadow, (n, 1))], \
            [np.ones(n, bool)]
        for a, b, shade, rear, span in FACES:
            quad = np.stack([lo[:, a], lo[:, b], hi[:, b], hi[:, a]], axis=1)            # (n, 4, 3)
            normal = np.cross(quad[:, 1] - quad[:, 0], quad[:, 3] - quad[:, 0])
            seen = np.einsum("ij,ij->i", normal, cam_pos - quad.mean(1)) > 0            # back-face culling
            parts = [(quad, base * shade), (_band(quad, height, *WINDOW_BAND, *span), st.window)]
            if rear:
                parts += [(_band(quad, height, *LIGHT_BAND, LIGHT_INSET, LIGHT_INSET + LIGHT_WIDTH), st.light),
                          (_band(quad, height, *LIGHT_BAND, 1 - LIGHT_INSET - LIGHT_WIDTH, 1 - LIGHT_INSET),
                           st.light)]
            for q, c in parts:
                quads.append(q)
                cols.append(np.broadcast_to(np.asarray(c, dtype=np.float64), (n, 3)))
                vis.append(seen)
        quads.append(hi)
        cols.append(np.minimum(base * ROOF_SHADE + ROOF_LIFT, 255))
        vis.append(height < cam_pos[2])          # the roof shows only from above
        polys = np.stack(quads, axis=1).reshape(-1, 4, 3)        # car-major: far car's parts first
        colors_ = np.stack(cols, axis=1).reshape(-1, 3)
        mask = np.stack(vis, axis=1).reshape(-1)
        fogged = _fog(colors_[mask], np.repeat(dist, len(quads))[mask], self._fog_color, self.draw_distance)
        self._fill(img, ego_to_camera(self._big, polys[mask]), fogged)


def _band(quad: np.ndarray, height: np.ndarray, v0: float, v1: float, u0: float, u1: float) -> np.ndarray:
    """Sub-quads (n, 4, 3) of side faces (bottom a, bottom b, top b, top a) between height/width fractions."""
    a0, b0 = quad[:, 0], quad[:, 1]
    full = (height - GROUND_CLEARANCE)[:, None]

    def at(u: float, v: float) -> np.ndarray:
        bottom = a0 + (b0 - a0) * u
        return np.concatenate([bottom[:, :2], GROUND_CLEARANCE + full * v], -1)
    return np.stack([at(u0, v0), at(u1, v0), at(u1, v1), at(u0, v1)], axis=1)
