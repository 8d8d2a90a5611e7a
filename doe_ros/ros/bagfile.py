"""Inspect rosbag2 bags (MCAP or sqlite3) with rosbags: summaries, topic selection, raw messages.

No rclpy here, so play, info, the demo and eval's replay can all share it. Opening and validating a bag
(one clear `UserError` per bad input) lives in `doe_ros.data.bagio.open_bag`, shared with the data layer.
"""

from __future__ import annotations

from collections.abc import Collection, Iterator
from dataclasses import dataclass
from pathlib import Path

from rosbags.interfaces import Connection, ConnectionExtRosbag2, Qos, QosHistory
from rosbags.rosbag2 import Reader

from doe_ros.data.bagio import open_bag
from doe_ros.errors import UserError

@dataclass(frozen=True)
class TopicSummary:
    """One topic of a bag, as `ros2 bag info` lists it."""

    name: str
    msgtype: str
    count: int
    serialization_format: str
    qos: tuple[Qos, ...]


@dataclass(frozen=True)
class BagSummary:
    """What a bag holds: storage, files, time range (ns) and topics."""

    path: Path
    storage: str
    files: tuple[tuple[Path, int], ...]  # (file, size in bytes)
    start_ns: int
    end_ns: int  # last message stamp (inclusive)
    message_count: int
    topics: tuple[TopicSummary, ...]

    @property
    def size_bytes(self) -> int:
        return sum(size for _, size in self.files)

    @property
    def duration_ns(self) -> int:
        return max(0, self.end_ns - self.start_ns) if self.message_count else 0


@dataclass(frozen=True)
class BagMessage:
    """One recorded message: topic, type, log time (ns) and its serialized CDR bytes."""

    topic: str
    msgtype: str
    timestamp: int
    data: bytes
    connection: Connection


def describe_qos(qos: Qos) -> str:
    """One short line for people, e.g. 'reliable, volatile, keep_last(10)'."""
    history = qos.history.name.lower()
    if qos.history == QosHistory.KEEP_LAST:
        history += f"({qos.depth})"
    return f"{qos.reliability.name.lower()}, {qos.durability.name.lower()}, {history}"


def storage_of(reader: Reader) -> str:
    """'mcap' or 'sqlite3'."""
    path = Path(reader.path)
    if path.is_file():
        return "mcap" if path.suffix == ".mcap" else "sqlite3"
    files = [f.suffix for f in path.iterdir()]
    return "mcap" if ".mcap" in files else "sqlite3"


def _storage_files(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    return sorted(f for f in path.iterdir() if f.name.endswith((".mcap", ".db3", ".mcap.zstd", ".db3.zstd")))


def summarize(path: str | Path) -> BagSummary:
    """Read a bag's metadata (and validate that its storage opens) into a BagSummary."""
    path = Path(path)
    with open_bag(path) as reader:
        topics = []
        for name, info in sorted(reader.topics.items()):
            ext = info.connections[0].ext
            fmt = ext.serialization_format if isinstance(ext, ConnectionExtRosbag2) else "ros1"
            qos: list[Qos] = []
            for conn in info.connections:
                if isinstance(conn.ext, ConnectionExtRosbag2):
                    qos.extend(conn.ext.offered_qos_profiles)
            msgtype = info.msgtype or ", ".join(sorted({c.msgtype for c in info.connections}))
            topics.append(TopicSummary(name, msgtype, info.msgcount, fmt, tuple(qos)))
        count = reader.message_count
        return BagSummary(
            path=path,
            storage=storage_of(reader),
            files=tuple((f, f.stat().st_size) for f in _storage_files(path)),
            start_ns=reader.start_time if count else 0,
            # rosbags' end_time is one past the last stamp
            end_ns=reader.end_time - 1 if count else 0,
            message_count=count,
            topics=tuple(topics),
        )


def select_connections(reader: Reader, topics: Collection[str] | None) -> list[Connection]:
    """The reader's connections on `topics` (all if None); UserError names topics the bag lacks."""
    if topics is None:
        return list(reader.connections)
    known = {c.topic for c in reader.connections}
    missing = [t for t in topics if t not in known]
    if missing:
        raise UserError(
            f"bag {str(reader.path)!r} has no topic {', '.join(missing)}; it has: {', '.join(sorted(known)) or 'none'}"
        )
    return [c for c in reader.connections if c.topic in set(topics)]


def read_messages(
    bag: str | Path,
    topics: Collection[str] | None = None,
    start_ns: int | None = None,
    stop_ns: int | None = None,
) -> Iterator[BagMessage]:
    """Messages of `bag` on `topics` (all if None) in log-time order, as raw CDR bytes."""
    with open_bag(bag) as reader:
        conns = select_connections(reader, topics)
        if not conns:
            return
        for conn, stamp, data in reader.messages(connections=conns, start=start_ns, stop=stop_ns):
            yield BagMessage(conn.topic, conn.msgtype, stamp, bytes(data), conn)
