"""Right-handed geometry of the built-in world: poses, boxes, the drivable grid, trajectory checks.

Everything here is in the right-handed `odom` frame (y left, yaw counter-clockwise) or an ego frame (x forward,
y left). highway-env's y-right world is converted in `sim.py` before anything reaches this module.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

# The SE(2) pose math lives in the model layer (numpy only); re-exported for the world's users.
from doe_ros.model.pose import compose_pose, relative_pose, wrap_angle  # noqa: F401

GRID_RESOLUTION = 0.5   # m per drivable-grid cell
GRID_MARGIN = 5.0       # m of empty border around the road network
STILL_STEP = 0.05       # m; a shorter step has no direction of travel
CHECK_SUBSTEPS = 4      # interpolated checks per 0.5 s step: a car moves ~12 m per step on a highway


def points_to_frame(ref: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Odom points (..., 2) in the frame of `ref`."""
    c, s = np.cos(ref[2]), np.sin(ref[2])
    dx, dy = pts[..., 0] - ref[0], pts[..., 1] - ref[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def box_corners(x, y, yaw, length, width) -> np.ndarray:
    """Corners (..., 4, 2) of oriented boxes, counter-clockwise from front-left; arguments broadcast."""
    x, y, yaw, length, width = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64)
                                                     for v in (x, y, yaw, length, width)))
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = length / 2.0, width / 2.0
    local = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])  # (+x,+y) first, CCW
    lx = local[:, 0] * hl[..., None]
    ly = local[:, 1] * hw[..., None]
    return np.stack([x[..., None] + c[..., None] * lx - s[..., None] * ly,
                     y[..., None] + s[..., None] * lx + c[..., None] * ly], axis=-1)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test of convex quads `a` (..., 4, 2) against `b` (..., 4, 2) -> (...) bool."""
    a, b = np.broadcast_arrays(a, b)
    overlap = np.ones(a.shape[:-2], dtype=bool)
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=-2) - poly               # (..., 4, 2)
        axes = np.stack([-edges[..., 1], edges[..., 0]], -1)    # edge normals
        pa = np.einsum("...ij,...kj->...ik", axes, a)           # (..., 4 axes, 4 corners)
        pb = np.einsum("...ij,...kj->...ik", axes, b)
        sep = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
        overlap &= ~sep.any(-1)
    return overlap


@dataclass
class LaneGeom:
    """One lane as sampled polylines in odom: its two edges, centre line and edge marking types."""

    key: tuple[str, str, int]
    s: np.ndarray          # (N,) arc length of the samples
    left: np.ndarray       # (N, 2) left edge (in the driving direction)
    right: np.ndarray      # (N, 2) right edge
    left_line: int         # highway-env LineType of the left edge (0 none, 1 striped, 2/3 continuous)
    right_line: int


@dataclass
class RoadMap:
    """The road network of an episode as odom geometry; `key` changes when the network does."""

    key: int
    lanes: list[LaneGeom]
    _grid: "DrivableGrid | None" = field(default=None, repr=False)

    def quads(self) -> np.ndarray:
        """All lane-surface quads (M, 4, 2): consecutive samples of each lane's two edges."""
        out = [np.stack([ln.left[:-1], ln.left[1:], ln.right[1:], ln.right[:-1]], axis=1)
               for ln in self.lanes if len(ln.s) > 1]
        return np.concatenate(out) if out else np.zeros((0, 4, 2))

    def drivable(self) -> "DrivableGrid":
        """The drivable grid of this network (built once)."""
        if self._grid is None:
            self._grid = DrivableGrid.from_quads(self.quads())
        return self._grid


@dataclass
class DrivableGrid:
    """A boolean raster of the lane surfaces (odom), for fast off-road checks of many points."""

    origin: np.ndarray     # (2,) odom x, y of cell (0, 0)
    resolution: float
    mask: np.ndarray       # (rows = y cells, cols = x cells) bool

    @classmethod
    def from_quads(cls, quads: np.ndarray, resolution: float = GRID_RESOLUTION) -> "DrivableGrid":
        """Rasterise lane quads (M, 4, 2); each quad filled on its own (no even-odd holes)."""
        lo = quads.reshape(-1, 2).min(0) - GRID_MARGIN
        hi = quads.reshape(-1, 2).max(0) + GRID_MARGIN
        cols, rows = (np.ceil((hi - lo) / resolution).astype(int) + 1)
        mask = np.zeros((rows, cols), np.uint8)
        shift = 3  # sub-cell precision of the polygon edges
        pix = np.round((quads - lo) / resolution * (1 << shift)).astype(np.int32)
        for q in pix:
            cv2.fillConvexPoly(mask, q, 1, lineType=cv2.LINE_8, shift=shift)
        return cls(origin=lo, resolution=resolution, mask=mask.astype(bool))

    def contains(self, pts: np.ndarray) -> np.ndarray:
        """Which odom points (..., 2) lie on a lane."""
        ij = np.floor((np.asarray(pts) - self.origin) / self.resolution + 0.5).astype(int)
        rows, cols = self.mask.shape
        inside = (ij[..., 0] >= 0) & (ij[..., 0] < cols) & (ij[..., 1] >= 0) & (ij[..., 1] < rows)
        out = np.zeros(ij.shape[:-1], dtype=bool)
        out[inside] = self.mask[ij[..., 1][inside], ij[..., 0][inside]]
        return out


@dataclass
class TrajectoryCheck:
    """What following a trajectory leads to, from the simulator's ground truth."""

    label: str                          # "safe" | "collision" | "offroad" (a collision outranks leaving the road)
    step: int | None = None             # 1-based waypoint at (or before) which it happens
    agent_id: int | None = None         # the vehicle hit
    where: tuple[float, float] | None = None   # ego-frame position of the vehicle hit (at its time)
    offroad: bool = False               # the trajectory leaves the lanes (also set beside a collision)


def trajectory_yaws(points: np.ndarray) -> np.ndarray:
    """Heading along ego-frame points (k, 2) starting from the origin: direction of travel per step."""
    prev = np.vstack([np.zeros((1, 2)), points[:-1]])
    d = points - prev
    yaw = np.arctan2(d[:, 1], d[:, 0])
    still = np.hypot(d[:, 0], d[:, 1]) < STILL_STEP
    last = 0.0
    for i in range(len(yaw)):   # a stationary step keeps the previous heading
        if still[i]:
            yaw[i] = last
        last = yaw[i]
    return yaw


def check_trajectory(traj: np.ndarray, ego_pose: np.ndarray, ego_size: tuple[float, float],
                     agents: list[tuple[int, np.ndarray, float, float]], grid: DrivableGrid,
                     substeps: int = CHECK_SUBSTEPS) -> TrajectoryCheck:
    """Label ego-frame `traj` (k, 2|3): "collision" if the ego box meets an agent's box at any time, else
    "offroad" if the ego centre leaves the lanes, else "safe" (the collision is the graver outcome).

    `agents` holds (id, poses (k+1, 3) ego frame: now, then the same times as traj, NaN = unknown,
    length, width); `ego_pose` (odom) places the trajectory on the drivable grid.
    """
    traj = np.asarray(traj, dtype=np.float64)
    k = len(traj)
    yaw = traj[:, 2] if traj.shape[1] > 2 else trajectory_yaws(traj[:, :2])
    ego = np.vstack([np.zeros((1, 3)), np.column_stack([traj[:, :2], yaw])])       # (k+1, 3)
    alpha = np.arange(1, substeps + 1) / substeps
    seg = _interp(ego, alpha)                                                      # (k, S, 3)
    hit_at, hit = None, None
    if agents:
        poses = np.full((len(agents), k + 1, 3), np.nan)
        for i, (_, p, _, _) in enumerate(agents):
            n = min(len(p), k + 1)
            poses[i, :n] = p[:n]
        dims = np.array([[a[2], a[3]] for a in agents])                           # (A, 2)
        a = _interp(poses, alpha)                                                  # (A, k, S, 3)
        reach = (np.hypot(*dims.T) + np.hypot(*ego_size)) / 2.0                    # circle pre-check
        near = np.hypot(a[..., 0] - seg[None, ..., 0], a[..., 1] - seg[None, ..., 1]) <= reach[:, None, None]
        idx = np.argwhere(near)                                                    # NaN compares False
        if len(idx):
            ai, st, su = idx.T
            ego_box = box_corners(seg[st, su, 0], seg[st, su, 1], seg[st, su, 2], ego_size[0], ego_size[1])
            other = a[ai, st, su]
            ov = boxes_overlap(ego_box, box_corners(other[:, 0], other[:, 1], other[:, 2],
                                                   dims[ai, 0], dims[ai, 1]))
            if ov.any():
                order = np.lexsort((su[ov], st[ov]))[0]                            # earliest in time
                j = np.flatnonzero(ov)[order]
                hit_at = (int(st[j]), int(su[j]))
                hit = (agents[ai[j]][0], other[j, :2])
    on_road = grid.contains(_to_odom_xy(ego_pose, seg[..., :2]))                   # (k, S)
    off_at = None
    if not on_road.all():
        j = int(np.argmax(~on_road.reshape(-1)))
        off_at = divmod(j, substeps)
    if hit_at is not None:
        return TrajectoryCheck("collision", hit_at[0] + 1, int(hit[0]), (float(hit[1][0]), float(hit[1][1])),
                               offroad=off_at is not None)
    if off_at is not None:
        return TrajectoryCheck("offroad", off_at[0] + 1, offroad=True)
    return TrajectoryCheck("safe")


def _interp(poses: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """(..., k+1, 3) poses -> (..., k, S, 3) states at fractions `alpha` of each step (yaw: short arc)."""
    p0, p1 = poses[..., :-1, None, :], poses[..., 1:, None, :]
    out = p0 + (p1 - p0) * alpha[:, None]
    out[..., 2] = p0[..., 2] + wrap_angle(p1[..., 2] - p0[..., 2]) * alpha
    return out


def _to_odom_xy(ref: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Ego-frame points (..., 2) of `ref` in odom."""
    c, s = np.cos(ref[2]), np.sin(ref[2])
    return np.stack([ref[0] + c * pts[..., 0] - s * pts[..., 1],
                     ref[1] + s * pts[..., 0] + c * pts[..., 1]], axis=-1)
