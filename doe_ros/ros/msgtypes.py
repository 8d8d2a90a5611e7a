"""Message types and QoS: 'pkg/msg/Name' -> rclpy class, rosbags Qos <-> rclpy QoSProfile, msgdefs.

rclpy has no `get_message` and rosidl_runtime_py is not a wheel, so classes come from importlib. QoS
rules follow rosbag2: a recorder matches its publishers (best effort if any publisher is, transient local
only if all are), a player offers what was recorded.
"""

from __future__ import annotations

import importlib
import os
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rclpy.duration import Duration
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.typesys import Stores, get_typestore, get_types_from_msg
from rosbags.typesys.base import TypesysError

from doe_ros.errors import UserError

# rosbag2's default queue (rclcpp::QoS default, KEEP_LAST 10) for a profile without a usable depth.
DEFAULT_DEPTH = 10
# Graph info reports history UNKNOWN/depth 0 (DDS does not propagate it); a recorder needs a deep queue
# so a burst on one topic is not dropped while the writer is busy with another.
RECORD_DEPTH = 100
# RMW_DURATION_INFINITE; rosbag2 v9 writes it as {sec: 9223372036, nsec: 854775807}.
_INFINITE_NS = 2**63 - 1
_NAME_RE = re.compile(
    r"^(?P<pkg>[A-Za-z_][A-Za-z0-9_]*)/(?:(?P<kind>msg|srv|action)/)?(?P<name>[A-Za-z_][A-Za-z0-9_]*)$"
)


def normalize_type(msgtype: str) -> str:
    """'pkg/Name' or 'pkg/msg/Name' -> 'pkg/msg/Name'; UserError on anything else."""
    match = _NAME_RE.match(msgtype.strip())
    if not match:
        raise UserError(f"bad message type {msgtype!r}: expected 'package/msg/Name', e.g. 'std_msgs/msg/String'")
    return f"{match['pkg']}/{match['kind'] or 'msg'}/{match['name']}"


def message_class(msgtype: str) -> type:
    """The rclpy message class for 'pkg/msg/Name' (imports `pkg.msg`)."""
    pkg, kind, name = normalize_type(msgtype).split("/")
    try:
        module = importlib.import_module(f"{pkg}.{kind}")
    except ImportError as err:
        raise UserError(
            f"unknown message type {msgtype!r}: cannot import Python module '{pkg}.{kind}' ({err}); "
            "expected its interface package to be installed (e.g. a ros-jazzy-* wheel) or sourced"
        ) from None
    cls = getattr(module, name, None)
    if not isinstance(cls, type):
        raise UserError(f"unknown message type {msgtype!r}: module '{pkg}.{kind}' has no message '{name}'")
    return cls


# --- QoS ---------------------------------------------------------------------------------------------

def _to_duration(t: QosTime) -> Duration:
    return Duration(nanoseconds=min(int(t.sec) * 10**9 + int(t.nsec), _INFINITE_NS))


def _to_qostime(d: Duration) -> QosTime:
    ns = d.nanoseconds
    return QosTime(ns // 10**9, ns % 10**9)


_HISTORY = {QosHistory.KEEP_LAST: HistoryPolicy.KEEP_LAST, QosHistory.KEEP_ALL: HistoryPolicy.KEEP_ALL}
_RELIABILITY = {
    QosReliability.RELIABLE: ReliabilityPolicy.RELIABLE,
    QosReliability.BEST_EFFORT: ReliabilityPolicy.BEST_EFFORT,
    QosReliability.SYSTEM_DEFAULT: ReliabilityPolicy.SYSTEM_DEFAULT,
    QosReliability.BEST_AVAILABLE: ReliabilityPolicy.BEST_AVAILABLE,
}
_DURABILITY = {
    QosDurability.VOLATILE: DurabilityPolicy.VOLATILE,
    QosDurability.TRANSIENT_LOCAL: DurabilityPolicy.TRANSIENT_LOCAL,
    QosDurability.SYSTEM_DEFAULT: DurabilityPolicy.SYSTEM_DEFAULT,
    QosDurability.BEST_AVAILABLE: DurabilityPolicy.BEST_AVAILABLE,
}
_LIVELINESS = {
    QosLiveliness.AUTOMATIC: LivelinessPolicy.AUTOMATIC,
    QosLiveliness.MANUAL_BY_TOPIC: LivelinessPolicy.MANUAL_BY_TOPIC,
    QosLiveliness.SYSTEM_DEFAULT: LivelinessPolicy.SYSTEM_DEFAULT,
    QosLiveliness.BEST_AVAILABLE: LivelinessPolicy.BEST_AVAILABLE,
}


def _enum_by_name(enum_type: Any, name: str, unknown: Any) -> Any:
    return enum_type.__members__.get(name, unknown)


def to_rclpy_qos(qos: Qos) -> QoSProfile:
    """A rosbags Qos (bag metadata) as an rclpy QoSProfile; UNKNOWN policies become rosbag2's defaults."""
    history = _HISTORY.get(qos.history, HistoryPolicy.KEEP_LAST)
    depth = int(qos.depth) if history == HistoryPolicy.KEEP_LAST and qos.depth > 0 else DEFAULT_DEPTH
    return QoSProfile(
        history=history,
        depth=depth,
        reliability=_RELIABILITY.get(qos.reliability, ReliabilityPolicy.RELIABLE),
        durability=_DURABILITY.get(qos.durability, DurabilityPolicy.VOLATILE),
        deadline=_to_duration(qos.deadline),
        lifespan=_to_duration(qos.lifespan),
        liveliness=_LIVELINESS.get(qos.liveliness, LivelinessPolicy.AUTOMATIC),
        liveliness_lease_duration=_to_duration(qos.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(qos.avoid_ros_namespace_conventions),
    )


def from_rclpy_qos(profile: QoSProfile) -> Qos:
    """An rclpy QoSProfile (e.g. a publisher's, from the graph) as a rosbags Qos for bag metadata."""
    return Qos(
        _enum_by_name(QosHistory, profile.history.name, QosHistory.UNKNOWN),
        int(profile.depth),
        _enum_by_name(QosReliability, profile.reliability.name, QosReliability.UNKNOWN),
        _enum_by_name(QosDurability, profile.durability.name, QosDurability.UNKNOWN),
        _to_qostime(profile.deadline),
        _to_qostime(profile.lifespan),
        _enum_by_name(QosLiveliness, profile.liveliness.name, QosLiveliness.UNKNOWN),
        _to_qostime(profile.liveliness_lease_duration),
        bool(profile.avoid_ros_namespace_conventions),
    )


def playback_qos(offered: Sequence[Qos]) -> QoSProfile:
    """The QoS a player offers for a recorded connection: the recorded profile, else the default.

    Several publishers that disagreed on reliability or durability get rosbag2's default (reliable,
    volatile), which every subscriber that matched one of them also matches.
    """
    if not offered:
        return QoSProfile(depth=DEFAULT_DEPTH)
    profile = to_rclpy_qos(offered[0])
    if len({(q.reliability, q.durability) for q in offered}) > 1:
        profile.reliability = ReliabilityPolicy.RELIABLE
        profile.durability = DurabilityPolicy.VOLATILE
    return profile


def subscription_qos(publishers: Sequence[QoSProfile], depth: int = RECORD_DEPTH) -> QoSProfile:
    """A subscription QoS compatible with every publisher (rosbag2's recorder rule).

    Best effort if any publisher is best effort (a reliable reader would not match it); transient local
    only if all are (so late-joining gets the latched samples without rejecting volatile writers).
    """
    best_effort = any(p.reliability == ReliabilityPolicy.BEST_EFFORT for p in publishers)
    latched = bool(publishers) and all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in publishers)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


# --- message definitions for bag writing ---------------------------------------------------------------

_UNKNOWN_TYPE_RE = re.compile(r"Type '([^']+)' is unknown")
_MAX_DEPENDENCIES = 200


def _share_dirs() -> list[Path]:
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    prefixes.append(sys.prefix)
    return [Path(p) / "share" for p in dict.fromkeys(prefixes)]


def _load_msg_file(typestore: Any, msgtype: str) -> bool:
    pkg, kind, name = msgtype.split("/")
    for share in _share_dirs():
        path = share / pkg / kind / f"{name}.msg"
        if path.is_file():
            typestore.register(get_types_from_msg(path.read_text(), msgtype))
            return True
    return False


class MessageDefinitions:
    """Message definitions + RIHS01 hashes for bag connections: rosbags' Jazzy store, extended on demand
    from the `.msg` files that installed interface packages ship under `share/<pkg>/msg/`."""

    def __init__(self) -> None:
        self.typestore = get_typestore(Stores.ROS2_JAZZY)

    def get(self, msgtype: str) -> tuple[str, str]:
        """(msgdef, rihs01) for 'pkg/msg/Name'; UserError when no definition can be found."""
        msgtype = normalize_type(msgtype)
        for _ in range(_MAX_DEPENDENCIES):
            try:
                msgdef, _digest = self.typestore.generate_msgdef(msgtype, ros_version=2)
                return msgdef, self.typestore.hash_rihs01(msgtype)
            except TypesysError as err:
                match = _UNKNOWN_TYPE_RE.search(str(err))
                if not match or not _load_msg_file(self.typestore, normalize_type(match[1])):
                    missing = match[1] if match else msgtype
                    raise UserError(
                        f"no message definition for {missing!r} (needed by {msgtype!r}): expected "
                        f"share/<pkg>/msg/<Name>.msg under AMENT_PREFIX_PATH or {sys.prefix}"
                    ) from None
        raise UserError(f"message definition of {msgtype!r} has too many dependencies")
