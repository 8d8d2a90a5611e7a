"""Pure message builders and readers: plan -> Path / MarkerArray, diagnostics, Odometry -> planar pose.

No node state here; every field is set with its exact Python type (`float(...)`, `bytes` levels), since
rclpy serialises a wrong type into garbage when ROS_PYTHON_CHECK_FIELDS is unset.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion, Vector3
from nav_msgs.msg import Odometry, Path
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from doe_ros.model.pose import quaternion_yaw

NS_PER_S = 1_000_000_000
PLAN_COLOR = (0.1, 0.9, 0.3, 1.0)
TEXT_COLOR = (1.0, 1.0, 1.0, 1.0)
PLAN_LINE_WIDTH_M = 0.25
TEXT_HEIGHT_M = 0.6
TEXT_LIFT_M = 2.5  # the description floats above the ego vehicle


def time_to_ns(stamp: Time) -> int:
    """builtin_interfaces/Time as integer nanoseconds."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def ns_to_time(ns: int) -> Time:
    """Integer nanoseconds as builtin_interfaces/Time."""
    return Time(sec=int(ns // NS_PER_S), nanosec=int(ns % NS_PER_S))


def yaw_to_quaternion(yaw: float) -> Quaternion:
    """A rotation about +z by `yaw` radians."""
    return Quaternion(x=0.0, y=0.0, z=float(math.sin(yaw / 2.0)), w=float(math.cos(yaw / 2.0)))


def quaternion_to_yaw(q: Quaternion) -> float:
    """The heading (rotation about +z) of a quaternion, in radians."""
    return quaternion_yaw(q.w, q.x, q.y, q.z)


def plan_to_path(plan: np.ndarray, stamp_ns: int, frame_id: str, dt_s: float) -> Path:
    """(p, 3) cumulative (x, y, yaw) waypoints as a Path: header at `stamp_ns`, pose k at +k*dt."""
    path = Path(header=Header(stamp=ns_to_time(stamp_ns), frame_id=frame_id))
    dt_ns = int(round(dt_s * NS_PER_S))
    for k, (x, y, yaw) in enumerate(np.asarray(plan, dtype=np.float64), start=1):
        pose = Pose(position=Point(x=float(x), y=float(y), z=0.0), orientation=yaw_to_quaternion(float(yaw)))
        path.poses.append(PoseStamped(header=Header(stamp=ns_to_time(stamp_ns + k * dt_ns), frame_id=frame_id), pose=pose))
    return path


def _color(rgba: tuple[float, float, float, float]) -> ColorRGBA:
    return ColorRGBA(r=float(rgba[0]), g=float(rgba[1]), b=float(rgba[2]), a=float(rgba[3]))


def plan_markers(plan: np.ndarray, description: str, stamp_ns: int, frame_id: str, ns: str = "doe_plan") -> MarkerArray:
    """RViz/Foxglove view of a plan: a LINE_STRIP from the ego origin through the waypoints + the description."""
    header = Header(stamp=ns_to_time(stamp_ns), frame_id=frame_id)
    line = Marker(header=header, ns=ns, id=0, type=Marker.LINE_STRIP, action=Marker.ADD)
    line.pose.orientation.w = 1.0
    line.scale = Vector3(x=PLAN_LINE_WIDTH_M, y=0.0, z=0.0)
    line.color = _color(PLAN_COLOR)
    line.points = [Point(x=0.0, y=0.0, z=0.0)] + [
        Point(x=float(x), y=float(y), z=0.0) for x, y, _ in np.asarray(plan, dtype=np.float64)
    ]
    text = Marker(header=header, ns=ns, id=1, type=Marker.TEXT_VIEW_FACING, action=Marker.ADD, text=description)
    text.pose.position.z = TEXT_LIFT_M
    text.pose.orientation.w = 1.0
    text.scale = Vector3(x=0.0, y=0.0, z=TEXT_HEIGHT_M)
    text.color = _color(TEXT_COLOR)
    return MarkerArray(markers=[line, text])


def diagnostic_status(
    name: str, hardware_id: str, level: bytes, message: str, values: Mapping[str, object]
) -> DiagnosticStatus:
    """One DiagnosticStatus; `level` is one of DiagnosticStatus.OK/WARN/ERROR/STALE (bytes)."""
    if not isinstance(level, bytes):
        raise TypeError(f"diagnostic level must be bytes (DiagnosticStatus.OK, ...), got {level!r}")
    return DiagnosticStatus(
        level=level,
        name=name,
        message=message,
        hardware_id=hardware_id,
        values=[KeyValue(key=str(k), value=str(v)) for k, v in values.items()],
    )


def diagnostic_array(statuses: list[DiagnosticStatus], stamp: Time) -> DiagnosticArray:
    """A DiagnosticArray stamped `stamp`."""
    return DiagnosticArray(header=Header(stamp=stamp), status=statuses)


def odometry_pose(msg: Odometry) -> tuple[int, float, float, float]:
    """(stamp_ns, x, y, yaw) of the body in the odometry frame."""
    p = msg.pose.pose
    return time_to_ns(msg.header.stamp), float(p.position.x), float(p.position.y), quaternion_to_yaw(p.orientation)
