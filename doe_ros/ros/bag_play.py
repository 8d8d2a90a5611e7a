"""Play a bag: publish its recorded CDR bytes with the recorded timing and QoS (like `ros2 bag play`).

`BagPlayer` is the in-process API (a thread publishing through a node the caller spins); `doe-ros play`
wraps it. Messages are scheduled against a monotonic clock (start + bag offset / rate), so a late
message never delays the rest. With `--clock`, rosgraph_msgs/Clock carries bag time on /clock.
"""

from __future__ import annotations

import argparse
import itertools
import threading
import time
from collections.abc import Callable, Collection
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from doe_ros.data.bagio import open_bag
from doe_ros.errors import UserError
from doe_ros.ros.argtypes import float_type
from doe_ros.ros.bagfile import BagMessage, select_connections

if TYPE_CHECKING:
    from rclpy.node import Node

CLOCK_TOPIC = "/clock"
DEFAULT_CLOCK_HZ = 40.0  # ros2 bag play --clock default
# How long the player waits for subscribers before playing; bounded so a bag can be played into an
# empty graph.
DEFAULT_MATCH_TIMEOUT_S = 2.0
_MATCH_POLL_S = 0.01


@dataclass(frozen=True)
class PlayOptions:
    """How to play: speed, looping, topic filter, /clock, where to start, how long to wait for matching."""

    rate: float = 1.0
    loop: bool = False
    topics: tuple[str, ...] | None = None
    clock: bool = False
    clock_hz: float = DEFAULT_CLOCK_HZ
    start_offset_s: float = 0.0
    match_timeout_s: float = DEFAULT_MATCH_TIMEOUT_S
    match_all: bool = False  # wait for a subscriber on every topic, not just on one
    delay_s: float = 0.0  # extra wait after matching (ros2 bag play --delay)


@dataclass(frozen=True)
class _TopicPlan:
    topic: str
    msgtype: str
    qos: tuple[Any, ...]  # rosbags Qos of its first connection


def plan_playback(
    bag: str | Path, topics: Collection[str] | None, start_offset_s: float = 0.0
) -> tuple[list[_TopicPlan], int, int]:
    """Validate `bag` for playback: (topics to publish, first and last stamp in ns). UserError if bad."""
    with open_bag(bag) as reader:
        conns = select_connections(reader, topics)
        by_topic: dict[str, _TopicPlan] = {}
        for conn in conns:
            known = by_topic.get(conn.topic)
            if known and known.msgtype != conn.msgtype:
                raise UserError(
                    f"bag {str(bag)!r}: topic {conn.topic} has two types ({known.msgtype}, {conn.msgtype}); "
                    "expected one type per topic (pick topics with --topics)"
                )
            if not known:
                by_topic[conn.topic] = _TopicPlan(conn.topic, conn.msgtype, tuple(conn.ext.offered_qos_profiles))
        count = sum(c.msgcount for c in conns)
        start, end = (reader.start_time, reader.end_time - 1) if count else (0, 0)
    if start_offset_s < 0:
        raise UserError(f"start offset {start_offset_s} s is negative; expected >= 0")
    if count and start + int(start_offset_s * 1e9) > end:
        raise UserError(
            f"start offset {start_offset_s} s is past the end of bag {str(bag)!r} "
            f"(duration {(end - start) / 1e9:.3f} s)"
        )
    return list(by_topic.values()), start, end


class BagPlayer:
    """Publishes a bag through `node` from a background thread; `done` is set when it finished.

    `on_message(msg)` runs in the player thread after each publish (keep it cheap). The caller spins
    `node`; the player only creates publishers on it (destroyed again by `close()`).

    Before playing it waits (up to `match_timeout_s`) until a publisher (with `match_all`: each) sees a
    subscriber. The subscriber's side matches a little later, and what DDS sends before that is lost,
    so in-process callers should `prepare()`, wait until their subscriptions' `get_publisher_count() > 0`,
    then `start()`; between processes, `delay_s` leaves that time.
    """

    def __init__(
        self,
        bag: str | Path,
        node: Node,
        options: PlayOptions = PlayOptions(),
        on_message: Callable[[BagMessage], None] | None = None,
    ):
        if options.rate <= 0:
            raise UserError(f"rate {options.rate} is not positive; expected a speed factor > 0")
        self.bag = Path(bag)
        self.node = node
        self.options = options
        self.on_message = on_message
        self.plans, self.start_ns, self.end_ns = plan_playback(bag, options.topics, options.start_offset_s)
        self.done = threading.Event()
        self.published = 0
        self.loops = 0
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._publishers: dict[str, Any] = {}
        self._clock_pub: Any = None
        self._prepared = False
        self._thread: threading.Thread | None = None

    def prepare(self) -> BagPlayer:
        """Create the publishers now (start() does it otherwise), e.g. to let subscribers match first."""
        if self._prepared:
            return self
        self._prepared = True
        from rclpy.event_handler import PublisherEventCallbacks
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock

        from doe_ros.ros.msgtypes import message_class, playback_qos

        # No QoS event handlers: they are waitables of the node, and close() destroying them while an executor
        # spins the node raced with its wait set (rclpy InvalidHandle in the spin thread, which then stopped:
        # ~1 in 18 runs of test_play_options_*). The subscribers' side still warns of incompatible QoS.
        events = PublisherEventCallbacks(use_default_callbacks=False)
        for plan in self.plans:
            cls = message_class(plan.msgtype)
            self._publishers[plan.topic] = self.node.create_publisher(cls, plan.topic, playback_qos(plan.qos),
                                                                      event_callbacks=events)
        if self.options.clock:
            # ClockQoS as rosbag2 uses it: only the newest time matters
            qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
            self._clock_pub = self.node.create_publisher(Clock, CLOCK_TOPIC, qos, event_callbacks=events)
        return self

    def start(self) -> BagPlayer:
        """Create the publishers and start playing in a background thread."""
        if self._thread is not None:
            raise RuntimeError("BagPlayer.start() called twice")
        self.prepare()
        self._thread = threading.Thread(target=self._run, name="bag-player", daemon=True)
        self._thread.start()
        return self

    def wait(self, timeout: float | None = None) -> bool:
        """Wait until playback finished (never, with loop, unless stopped); True if it did."""
        return self.done.wait(timeout)

    def stop(self) -> None:
        """Ask the player to stop after the current message."""
        self._stop.set()

    def close(self) -> None:
        """Stop, join the thread and destroy the publishers."""
        self.stop()
        if self._thread is not None:
            self._thread.join(5)
        for pub in [*self._publishers.values(), self._clock_pub]:
            if pub is not None:
                self.node.destroy_publisher(pub)
        self._publishers.clear()
        self._clock_pub = None

    def play(self, timeout: float | None = None) -> int:
        """Blocking: start, wait, close; returns the number of messages published."""
        self.start()
        try:
            self.wait(timeout)
        finally:
            self.close()
        if self.error is not None:
            raise self.error
        return self.published

    def __enter__(self) -> BagPlayer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- player thread ---------------------------------------------------------------------------

    def _wait_for_subscribers(self) -> None:
        deadline = time.monotonic() + self.options.match_timeout_s
        pubs = list(self._publishers.values())
        matched = all if self.options.match_all else any
        while time.monotonic() < deadline and not self._stop.is_set():
            if matched(p.get_subscription_count() > 0 for p in pubs):
                break
            self._stop.wait(_MATCH_POLL_S)
        if self.options.delay_s > 0:
            self._stop.wait(self.options.delay_s)

    def _run(self) -> None:
        try:
            self._wait_for_subscribers()
            first = self.start_ns + int(self.options.start_offset_s * 1e9)
            while not self._stop.is_set():
                played = self._play_once(first)
                self.loops += 1
                if not self.options.loop or played == 0:  # an empty selection would loop forever
                    break
        except BaseException as err:  # surfaced through .error / play(); a thread cannot raise to its caller
            self.error = err
        finally:
            self.done.set()

    def _publish_clock(self, bag_ns: int) -> None:
        from builtin_interfaces.msg import Time
        from rosgraph_msgs.msg import Clock

        # exact ints: with ROS_PYTHON_CHECK_FIELDS unset a wrong type is serialized as garbage
        self._clock_pub.publish(Clock(clock=Time(sec=int(bag_ns // 10**9), nanosec=int(bag_ns % 10**9))))

    def _sleep_until(self, wall: float, first_ns: int, wall0: float) -> bool:
        """Sleep until monotonic time `wall`, publishing /clock ticks meanwhile; False if stopped."""
        while True:
            now = time.monotonic()
            if self._clock_pub is not None:
                period = 1.0 / self.options.clock_hz
                next_tick = wall0 + (int((now - wall0) / period) + 1) * period
                if next_tick < wall:
                    if self._stop.wait(max(0.0, next_tick - now)):
                        return False
                    self._publish_clock(first_ns + int((next_tick - wall0) * self.options.rate * 1e9))
                    continue
            if now >= wall:
                return True
            if self._stop.wait(wall - now):
                return False

    def _play_once(self, first_ns: int) -> int:
        """One pass over the bag from `first_ns`; returns how many messages went out."""
        topics = [p.topic for p in self.plans]
        with open_bag(self.bag) as reader:
            conns = select_connections(reader, topics)
            if not conns:  # rosbags reads an empty connection list as "all"
                return 0
            messages = reader.messages(connections=conns, start=first_ns)
            first = next(messages, None)
            # time zero after opening the bag and reading the first message: that cost is not the bag's
            wall0 = time.monotonic()
            if self._clock_pub is not None:
                self._publish_clock(first_ns)
            count = 0
            for conn, stamp, data in itertools.chain([first], messages) if first else ():
                target = wall0 + (stamp - first_ns) / 1e9 / self.options.rate
                if not self._sleep_until(target, first_ns, wall0):
                    break
                raw = bytes(data)  # rclpy publishes bytes, not memoryview
                self._publishers[conn.topic].publish(raw)
                self.published += 1
                count += 1
                if self.on_message is not None:
                    self.on_message(BagMessage(conn.topic, conn.msgtype, stamp, raw, conn))
        return count


# --- command line ------------------------------------------------------------------------------------

positive_float = float_type()                   # argparse type: a float > 0
non_negative_float = float_type(zero_ok=True)   # argparse type: a float >= 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`doe-ros play BAG [--rate R] [--loop] [--topics T...] [--clock [HZ]] [--start-offset S]`."""
    parser.add_argument("bag", help="bag folder (MCAP or sqlite3), or a .mcap/.db3 file")
    parser.add_argument("--rate", type=positive_float, default=1.0, help="speed factor (default 1.0)")
    parser.add_argument("--loop", action="store_true", help="start again at the end (until Ctrl-C)")
    parser.add_argument("--topics", nargs="+", metavar="T", help="play only these topics")
    parser.add_argument(
        "--clock", type=positive_float, nargs="?", const=DEFAULT_CLOCK_HZ, default=None, metavar="HZ",
        help=f"publish bag time on /clock (rosgraph_msgs/Clock) at HZ (default {DEFAULT_CLOCK_HZ:g})",
    )
    parser.add_argument("--start-offset", type=non_negative_float, default=0.0, metavar="S",
                        help="skip the first S seconds of the bag")
    parser.add_argument("--delay", type=non_negative_float, default=0.0, metavar="S",
                        help="wait S more seconds after subscribers matched before playing")
    parser.add_argument("--wait-for-subscribers", type=non_negative_float, default=DEFAULT_MATCH_TIMEOUT_S,
                        metavar="S", help="wait up to S seconds for a subscriber before starting "
                        f"(default {DEFAULT_MATCH_TIMEOUT_S:g})")
    parser.add_argument("--wait-for-all", action="store_true",
                        help="with --wait-for-subscribers: wait for a subscriber on every played topic")


def run(args: argparse.Namespace) -> int:
    """Play `args.bag` until it ends (or Ctrl-C / SIGTERM)."""
    from doe_ros.ros.env import RosProcess

    options = PlayOptions(
        rate=args.rate, loop=args.loop, topics=tuple(args.topics) if args.topics else None,
        clock=args.clock is not None, clock_hz=args.clock or DEFAULT_CLOCK_HZ,
        start_offset_s=args.start_offset, match_timeout_s=args.wait_for_subscribers, match_all=args.wait_for_all,
        delay_s=args.delay,
    )
    plan_playback(args.bag, options.topics, options.start_offset_s)  # bad input fails before ROS starts
    with RosProcess("doe_ros_player") as proc:
        player = BagPlayer(args.bag, proc.node, options)
        started = time.monotonic()
        player.start()
        proc.wait(player.done)
        player.close()
        if player.error is not None:
            raise player.error
        took = time.monotonic() - started
        print(f"played {player.published} messages from {args.bag} in {took:.2f} s", flush=True)
    return 0
