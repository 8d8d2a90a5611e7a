"""Record topics into a new bag (MCAP by default, metadata version 9), like `ros2 bag record`.

Types come from the graph, subscriptions are raw (the CDR bytes go straight into the bag) with a QoS that
matches the publishers, and each connection stores its publishers' offered QoS. Stamps are receive
times. `BagRecorder` is the in-process API; `doe-ros record` wraps it. A bag that could not be finished
(topic never appeared, error) is removed rather than left looking complete.
"""

from __future__ import annotations

import argparse
import shutil
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rosbags.rosbag2 import StoragePlugin, Writer

from doe_ros.errors import UserError
from doe_ros.ros.argtypes import float_type

if TYPE_CHECKING:
    from rclpy.node import Node

STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
BAG_VERSION = 9  # what Jazzy's ros2 bag writes
_DISCOVERY_POLL_S = 0.05


def normalize_topic(topic: str) -> str:
    """'/x' for 'x' (the tools' nodes live in the root namespace); UserError for an empty name."""
    topic = topic.strip()
    if not topic or topic == "/":
        raise UserError(f"bad topic name {topic!r}: expected e.g. '/camera/front/image_raw'")
    return topic if topic.startswith("/") else "/" + topic


def check_output(out: str | Path, storage: str) -> Path:
    """Validate the output folder and storage name before anything is created."""
    out = Path(out)
    if storage not in STORAGES:
        raise UserError(f"unknown storage {storage!r}; expected one of {', '.join(STORAGES)}")
    if out.exists():
        raise UserError(f"output {str(out)!r} exists already; expected a new folder name (bags are never overwritten)")
    if not out.parent.is_dir():
        raise UserError(f"cannot create bag {str(out)!r}: folder {str(out.parent)!r} does not exist")
    return out


class _WriterThread:
    """A rosbags Writer owned by one worker thread: sqlite3 objects must stay in the thread that made
    them, and subscription callbacks only enqueue (disk latency never blocks the executor)."""

    def __init__(self, out: Path, plugin: StoragePlugin):
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="bag-writer")
        self.writer = Writer(out, version=BAG_VERSION, storage_plugin=plugin)
        self.error: BaseException | None = None
        self._pool.submit(self.writer.open).result()

    def add_connection(self, *args: Any, **kwargs: Any) -> Any:
        return self._pool.submit(self.writer.add_connection, *args, **kwargs).result()

    def write(self, conn: Any, stamp: int, data: bytes) -> None:
        self._pool.submit(self.writer.write, conn, stamp, data).add_done_callback(self._check)

    def _check(self, future: Future) -> None:
        if future.exception() is not None and self.error is None:
            self.error = future.exception()

    def close(self) -> None:
        """Write what is queued, then the metadata."""
        try:
            self._pool.submit(self.writer.close).result()
        finally:
            self._pool.shutdown()
        if self.error is not None:
            raise self.error

    def abort(self) -> None:
        try:
            self._pool.submit(self.writer.abort).result()
        finally:
            self._pool.shutdown()


class BagRecorder:
    """Records `topics` seen by `node` into a new bag at `out`; the caller spins `node`.

    `start()` opens the bag and subscribes to each topic as soon as it appears in the graph; `ready` is
    set once all are subscribed. `stop()` finishes the bag (returns per-topic counts), `abort()` removes
    it. `on_message(topic, stamp_ns, data)` runs in the executor for each message, once it is queued for
    the writer thread.
    """

    def __init__(
        self,
        node: Node,
        out: str | Path,
        topics: Sequence[str],
        storage: str = "mcap",
        on_message: Callable[[str, int, bytes], None] | None = None,
    ):
        if not topics:
            raise UserError("no topics to record; expected at least one topic name")
        self.node = node
        self.out = check_output(out, storage)
        self.storage = storage
        self.topics = list(dict.fromkeys(normalize_topic(t) for t in topics))
        self.on_message = on_message
        self.counts: dict[str, int] = {t: 0 for t in self.topics}
        self.ready = threading.Event()
        self.settled = threading.Event()  # ready, or discovery failed (see .error)
        self._lock = threading.Lock()
        self._writer: _WriterThread | None = None
        self._connections: dict[str, Any] = {}
        self._subscriptions: list[Any] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    @property
    def missing(self) -> list[str]:
        """Topics not subscribed yet (not seen in the graph)."""
        with self._lock:
            return [t for t in self.topics if t not in self._connections]

    @property
    def subscriptions(self) -> list[Any]:
        """The raw subscriptions made so far (e.g. to wait until they matched their publishers)."""
        return list(self._subscriptions)

    def start(self) -> BagRecorder:
        """Open the bag and start discovering and subscribing in a background thread."""
        from doe_ros.ros.msgtypes import MessageDefinitions

        if self._thread is not None:
            raise RuntimeError("BagRecorder.start() called twice")
        self._definitions = MessageDefinitions()
        self._writer = _WriterThread(self.out, STORAGES[self.storage])
        self._thread = threading.Thread(target=self._discover, name="bag-recorder-discovery", daemon=True)
        self._thread.start()
        return self

    def wait_ready(self, timeout: float | None = None) -> bool:
        """Wait until every topic is subscribed; True if so. Raises what made discovery fail."""
        self.settled.wait(timeout)
        if self.error is not None:
            raise self.error
        return self.ready.is_set()

    def _discover(self) -> None:
        try:
            while not self._stop.is_set() and self.missing:
                types = dict(self.node.get_topic_names_and_types())
                for topic in self.missing:
                    publishers = self.node.get_publishers_info_by_topic(topic)
                    if topic in types and publishers:
                        self._subscribe(topic, types[topic][0], publishers)
                if self.missing:
                    self._stop.wait(_DISCOVERY_POLL_S)
            if not self.missing:
                self.ready.set()
        except BaseException as err:  # surfaced through .error; a thread cannot raise to its caller
            self.error = err
        finally:
            self.settled.set()

    def _subscribe(self, topic: str, msgtype: str, publishers: list[Any]) -> None:
        from doe_ros.ros.msgtypes import from_rclpy_qos, message_class, subscription_qos

        cls = message_class(msgtype)
        profiles = [p.qos_profile for p in publishers if p.topic_type == msgtype]
        msgdef, rihs01 = self._definitions.get(msgtype)
        with self._lock:
            if self._writer is None:
                return
            conn = self._writer.add_connection(
                topic, msgtype, msgdef=msgdef, rihs01=rihs01,
                offered_qos_profiles=[from_rclpy_qos(p) for p in profiles],
            )
            self._connections[topic] = conn

        def on_raw(data: bytes, info: dict) -> None:
            stamp = info.get("received_timestamp") or time.time_ns()
            with self._lock:
                if self._writer is None:
                    return
                self._writer.write(conn, stamp, data)
                self.counts[topic] += 1
            if self.on_message is not None:
                self.on_message(topic, stamp, data)

        sub = self.node.create_subscription(cls, topic, on_raw, subscription_qos(profiles), raw=True)
        self._subscriptions.append(sub)
        self.node.get_logger().info(f"recording {topic} ({msgtype}, {len(profiles)} publisher(s))")

    def _shutdown_io(self, drain: bool = False) -> _WriterThread | None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(5)
        if drain:
            self._drain()
        # The subscriptions stay, inert (on_raw writes nothing once the writer is gone), until the node is
        # destroyed after its executor stopped: destroying one while another thread spins the node can kill the
        # spin thread with InvalidHandle (ros2/rclpy#1284: the executor adds the destroyed subscription's event
        # handlers to its wait set; seen in make test).
        with self._lock:
            writer, self._writer = self._writer, None
        return writer

    def _drain(self) -> None:
        """Write the messages the subscriptions already hold but the executor has not delivered yet: a
        SIGINT right after the last message arrived used to drop it (test_bag_tools: 3 of 5 recorded).
        Takes as the executor does; a message is taken once, whichever thread gets it."""
        from rclpy.exceptions import InvalidHandle

        for sub in self._subscriptions:
            while True:
                try:
                    with sub.handle:
                        taken = sub.handle.take_message(sub.msg_type, sub.raw)
                except InvalidHandle:  # destroyed meanwhile: nothing left to take
                    break
                if taken is None:
                    break
                sub.callback(*taken)  # on_raw(data, info)

    def stop(self) -> dict[str, int]:
        """Take what is still pending and finish the bag (metadata written); returns messages per topic."""
        writer = self._shutdown_io(drain=True)
        if writer is not None:
            try:
                writer.close()
            except BaseException:
                self._remove(writer)
                raise
        return dict(self.counts)

    def abort(self) -> None:
        """Stop writing and delete the unfinished bag."""
        writer = self._shutdown_io()
        if writer is not None:
            self._remove(writer)

    def _remove(self, writer: _WriterThread) -> None:
        try:
            writer.abort()
        finally:
            shutil.rmtree(self.out, ignore_errors=True)

    def __enter__(self) -> BagRecorder:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, *exc: object) -> None:
        if exc_type is None:
            self.stop()
        else:
            self.abort()


# --- command line ------------------------------------------------------------------------------------

seconds = float_type("a number of seconds")  # argparse type: a number of seconds > 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`doe-ros record OUT TOPIC... [--duration S] [--storage mcap|sqlite3] [--timeout S]`."""
    parser.add_argument("out", help="new bag folder to create")
    parser.add_argument("topics", nargs="+", metavar="TOPIC", help="topics to record")
    parser.add_argument("--duration", type=seconds, metavar="S", help="stop after S seconds (default: Ctrl-C)")
    parser.add_argument("--storage", choices=sorted(STORAGES), default="mcap", help="storage plugin (default mcap)")
    parser.add_argument("--timeout", type=seconds, metavar="S",
                        help="fail if a topic has no publisher within S seconds (default: wait)")


def run(args: argparse.Namespace) -> int:
    """Record until SIGINT/SIGTERM or --duration; fail cleanly if topics never appear."""
    from doe_ros.ros.env import RosProcess

    check_output(args.out, args.storage)
    topics = [normalize_topic(t) for t in args.topics]
    started = time.monotonic()
    with RosProcess("doe_ros_recorder") as proc:
        recorder = BagRecorder(proc.node, args.out, topics, storage=args.storage).start()
        try:
            proc.wait(recorder.settled, timeout=args.timeout)
            if recorder.error is not None:
                raise recorder.error
            if not recorder.ready.is_set() and not proc.stop.is_set():
                missing = recorder.missing
                raise UserError(
                    f"no publisher for {', '.join(missing)} within {args.timeout:g} s; expected a running "
                    f"publisher on the same ROS_DOMAIN_ID (the unfinished bag {args.out} was removed)"
                )
            if args.duration is not None:
                proc.wait(timeout=max(0.0, started + args.duration - time.monotonic()))
            else:
                proc.wait()
        except BaseException:
            recorder.abort()
            raise
        counts = recorder.stop()
    total = sum(counts.values())
    per_topic = ", ".join(f"{t}: {n}" for t, n in counts.items())
    print(f"recorded {total} messages to {args.out} ({per_topic})", flush=True)
    return 0
