"""What perception, planner and predictor share: camera + odometry inputs, latest-frame slot, diagnostics.

The camera callbacks only store the newest message in a one-element slot (an unprocessed message that is
overwritten counts as dropped) and wake the node's inference worker: a slow model drops frames and never
queues them, while odometry, questions and diagnostics keep flowing. The worker is a plain thread, not an
executor callback: rclpy's MultiThreadedExecutor busy-loops (holding the GIL) while a ready entity waits
for its busy callback group, which starved the model of the interpreter (measured: a 200-token prefill
took 620 ms instead of 45 ms, and the camera harness in the same process fell from 30 to 8 Hz).
Subclasses convert the session's results into messages in `process()`.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from abc import ABCMeta, abstractmethod
from typing import Any

from nav_msgs.msg import Odometry
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import Header

from doe_ros.ros import params
from doe_ros.ros.convert import ns_to_time, odometry_pose, time_to_ns
from doe_ros.ros.diagnostics import ERROR, OK, WARN, DiagnosticsUpdater, FrameCounters, LatencyStats, Report
from doe_ros.ros.image_conv import ImageError, compressed_to_rgb, image_to_rgb
from doe_ros.ros.session import NS_PER_S, STREAM_RESTART_S, DriveSession, SessionConfig

# Camera: only the newest frame matters (reference/ros2_conventions.md, "Keep only the latest frame").
CAMERA_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
# Odometry is cheap and every sample helps the ego-motion interpolation; best effort matches any publisher.
ODOM_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50, reliability=ReliabilityPolicy.BEST_EFFORT)
OUTPUT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
WARN_EVERY_S = 5.0  # one warning per kind of bad input per this many seconds
COMPRESSED_SUFFIX = "/compressed"  # image_transport's sub-topic for sensor_msgs/CompressedImage
SHUTDOWN_WAIT_S = 60.0  # longest destroy_node waits for an inference in flight
# The inference worker runs Python between torch ops and holds the GIL meanwhile; CPython hands the GIL to a
# waiting thread only every switch interval (5 ms default), and the executor thread needs it several times
# per message. With a fast (small) model that starved the camera callbacks (test_overload: 46% of a 30 Hz
# stream received instead of all); at 1 ms the executor keeps up.
GIL_SWITCH_S = 0.001
ARRIVALS_KEPT = 9  # camera arrival times kept for the period estimate (the median of their 8 intervals)


class ArrivalClock:
    """When the next camera frame is due: the last arrival plus the median of the recent intervals."""

    def __init__(self) -> None:
        self._times: deque[float] = deque(maxlen=ARRIVALS_KEPT)

    def add(self, t: float) -> None:
        """Record an arrival (monotonic seconds)."""
        self._times.append(t)

    def next_due(self) -> tuple[float, float] | None:
        """(expected arrival of the next frame in monotonic seconds, the period), or None before 3 arrivals."""
        times = list(self._times)
        if len(times) < 3:
            return None
        period = sorted(b - a for a, b in zip(times, times[1:]))[(len(times) - 1) // 2]
        return times[-1] + period, period


def worth_waiting(age: float, wait: float, cap: float) -> bool:
    """Whether a worker should wait `wait` s for the next camera frame instead of running on one that is
    `age` s old. Waiting delays this output by `wait` but makes its input `age` younger; with outputs a
    model call C apart, the newest output's input is on average younger when wait < 2 * age (cycle C + wait,
    each output C old when published, vs cycle C, each age + C old). `cap` bounds the wait (slow cameras)."""
    return 0 < wait < min(2 * age, cap)


class LatestSlot:
    """One-element mailbox: `put` replaces what is there (returns True when that was unread)."""

    def __init__(self) -> None:
        self._item: Any = None
        self._lock = threading.Lock()

    def put(self, item: Any) -> bool:
        """Store `item`; True when an unread item was overwritten (a dropped frame)."""
        with self._lock:
            dropped = self._item is not None
            self._item = item
            return dropped

    def take(self) -> Any:
        """The stored item (None when empty); empties the slot."""
        with self._lock:
            item, self._item = self._item, None
            return item


class ThrottledLog:
    """At most one log line per kind of event per `period` seconds, with the count of suppressed ones."""

    def __init__(self, period: float = WARN_EVERY_S):
        self._period = period
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def __call__(self, log: Any, kind: str, message: str) -> None:
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(kind, -float("inf")) < self._period:
                self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
                return
            self._last[kind] = now
            skipped = self._suppressed.pop(kind, 0)
        log(message + (f" ({skipped} more since the last warning)" if skipped else ""))


class CameraNode(Node, metaclass=ABCMeta):
    """Base node: declares parameters, joins the process's DriveSession, feeds it camera frames."""

    TASK = "inference"
    SAMPLING: tuple[str, ...] = ()  # sampling parameter groups this node declares (params.SAMPLING_FIELDS)

    def __init__(self, node_name: str, node_params: list[params.ParamSpec], **kwargs: Any):
        super().__init__(node_name, **kwargs)
        self.session: DriveSession | None = None
        try:
            self._setup(node_params)
        except BaseException:
            self.destroy_node()
            raise

    def _setup(self, node_params: list[params.ParamSpec]) -> None:
        params.declare(self, [*params.SESSION, *params.CAMERA, *node_params])
        self.session = DriveSession.get_or_create(SessionConfig.from_params(params.values(self, params.SESSION)))
        sampling = params.sampling_specs(self.SAMPLING, self.session.sampling_defaults())
        if sampling:
            params.declare(self, sampling)
            self.session.set_sampling(params.sampling_changes(self.get_parameters([s.name for s in sampling])))
        self.add_post_set_parameters_callback(self._on_params_set)
        self.counters = FrameCounters()
        self.latency = LatencyStats()
        self._slot = LatestSlot()
        self._arrivals = ArrivalClock()
        self._warn = ThrottledLog()
        self._last_stamp_ns: int | None = None
        self._wake = threading.Event()  # a frame or a job arrived
        self._stop = threading.Event()  # destroy_node: the worker finishes what it runs and exits
        self._jobs: deque[Callable[[], None]] = deque()  # e.g. questions: run by the worker before frames
        self._reported = {"errors": 0, "rejected": 0}

        input_group = MutuallyExclusiveCallbackGroup()
        self.create_outputs()
        image_topic = self.get_parameter("image_topic").value
        self.create_subscription(Image, image_topic, self._on_image, CAMERA_QOS, callback_group=input_group)
        # image_transport convention: the compressed stream is a sub-topic of the (remapped) base topic.
        compressed_topic = self.resolve_topic_name(image_topic) + COMPRESSED_SUFFIX
        self.create_subscription(CompressedImage, compressed_topic, self._on_compressed, CAMERA_QOS, callback_group=input_group)
        self.create_subscription(Odometry, self.get_parameter("odom_topic").value, self._on_odom, ODOM_QOS, callback_group=input_group)
        max_rate = float(self.get_parameter("max_rate").value)
        self._period = 1.0 / max_rate if max_rate > 0 else 0.0
        self._fresh_wait = float(self.get_parameter("fresh_frame_wait").value)
        self._worker = threading.Thread(target=self._work, name=f"{self.get_name()}_inference", daemon=True)
        if sys.getswitchinterval() > GIL_SWITCH_S:  # process-wide; only ever lowered
            sys.setswitchinterval(GIL_SWITCH_S)
        self.diagnostics = DiagnosticsUpdater(
            self,
            hardware_id=f"{self.session.model_name}@{self.session.device}",
            period=float(self.get_parameter("diagnostic_updater.period").value),
            callback_group=MutuallyExclusiveCallbackGroup(),
        )
        self.diagnostics.add(self.TASK, self._report)
        self._worker.start()
        self.get_logger().info(
            f"ready: model {self.session.model_name!r} on {self.session.device} "
            f"({', '.join(f'{k} {v}' for k, v in self.session.numerics.items())}), camera "
            f"{self.resolve_topic_name(image_topic)} (+{COMPRESSED_SUFFIX})"
        )

    # --- subclass interface ----------------------------------------------------------------------

    @abstractmethod
    def create_outputs(self) -> None:
        """Create publishers (and extra subscriptions) of the node."""

    @abstractmethod
    def process(self, key: int, header: Header) -> bool:
        """Run the node's task on session frame `key` and publish; False when the frame is skipped."""

    # --- callbacks -------------------------------------------------------------------------------

    def _on_image(self, msg: Image) -> None:
        self._store(msg, image_to_rgb)

    def _on_compressed(self, msg: CompressedImage) -> None:
        self._store(msg, compressed_to_rgb)

    def _store(self, msg: Any, convert: Any) -> None:
        received = time.monotonic()
        self._arrivals.add(received)
        self.counters.bump("received")
        if self._slot.put((msg, convert, received)):
            self.counters.bump("dropped")
        self._wake.set()

    def _on_odom(self, msg: Odometry) -> None:
        self.session.add_odometry(*odometry_pose(msg))

    def submit(self, job: Callable[[], None]) -> None:
        """Run `job` on the inference worker (before the next frame); for model work from other callbacks."""
        self._jobs.append(job)
        self._wake.set()

    def _work(self) -> None:
        """The inference worker: jobs first, then the newest frame; at most `max_rate` frames a second."""
        next_start = 0.0
        while not self._stop.is_set():
            self._wake.wait()
            self._wake.clear()
            while self._jobs and not self._stop.is_set():
                job = self._jobs.popleft()
                try:
                    job()
                except Exception as err:  # like a failed frame: counted and reported, the worker lives on
                    self._failed(err)
            if self._stop.is_set():
                break
            if self._period and self._stop.wait(max(0.0, next_start - time.monotonic())):
                break  # closing while pacing
            item = self._slot.take()
            if item is not None and self._fresh_wait > 0:
                item = self._fresher(item)
            if item is not None:
                next_start = time.monotonic() + self._period
                self._run(*item)

    def _fresher(self, item: tuple) -> tuple:
        """`item` (a frame that waited in the slot while the model was busy), or the camera's next frame
        when that is due soon enough to be worth waiting for (`worth_waiting`, at most `fresh_frame_wait`).
        The frame given up counts as dropped."""
        now = time.monotonic()
        estimate = self._arrivals.next_due()
        if estimate is None:
            return item
        due, period = estimate
        if not worth_waiting(now - item[2], due - now, self._fresh_wait):
            return item
        deadline = due + 0.5 * period  # a camera's jitter is fine; a stalled camera is not waited for
        while not self._stop.is_set() and (left := deadline - time.monotonic()) > 0:
            self._wake.wait(left)
            self._wake.clear()
            newer = self._slot.take()
            if newer is not None:
                self.counters.bump("dropped")
                item = newer
                break
        if self._jobs:
            self._wake.set()  # a job came meanwhile: the main loop runs it after this frame
        return item

    def _run(self, msg: Any, convert: Any, received: float) -> None:
        try:
            stamp_ns = self._check_stamp(time_to_ns(msg.header.stamp))
            shared = self.session.shared_frame(stamp_ns, self._last_stamp_ns)
            # another node of the process may have converted this very frame already: decode it once
            known = shared is None and self.session.has_frame(stamp_ns)
            rgb = convert(msg) if shared is None and not known else None
        except ImageError as err:
            self.counters.fail("rejected", str(err))
            self._warn(self.get_logger().warning, err.kind, f"rejected camera frame: {err}")
            return
        header = msg.header
        try:
            if known:
                key = stamp_ns
            elif shared is None:
                key = self.session.observe(rgb, stamp_ns, received)
            else:  # join the frame another node of this process works on: its results are shared
                key = shared
                self.session.count_shared()
                header = Header(stamp=ns_to_time(key), frame_id=msg.header.frame_id)
                received = self.session.received_at(key)
            with self.session.working_on(key):
                published = self.process(key, header)
        except Exception as err:  # a model failure must not kill the node; it is counted and reported
            self._failed(err)
            return
        self._last_stamp_ns = key
        if published:
            self.latency.add(time.monotonic() - received)
            self.counters.bump("processed")
        else:
            self.counters.bump("skipped")

    def _failed(self, err: Exception) -> None:
        """A model failure: counted for /diagnostics and logged (throttled per kind); the node lives on."""
        self.counters.fail("errors", f"{type(err).__name__}: {err}")
        self._warn(self.get_logger().error, f"error:{type(err).__name__}", f"{self.TASK} failed: {type(err).__name__}: {err}")

    def _check_stamp(self, stamp_ns: int) -> int:
        last = self._last_stamp_ns
        if last is not None and stamp_ns == last:
            raise ImageError("duplicate_stamp", f"frame stamp {stamp_ns} ns repeats the previous frame's stamp")
        if last is not None and 0 < last - stamp_ns <= STREAM_RESTART_S * NS_PER_S:
            raise ImageError("stamp_backwards", f"frame stamp {stamp_ns} ns is older than the previous frame ({last} ns)")
        return stamp_ns

    def _on_params_set(self, changed: list[Parameter]) -> None:
        sampling = params.sampling_changes(changed)
        if sampling:
            self.session.set_sampling(sampling)
        for p in changed:
            if p.name == "diagnostic_updater.period":
                self.diagnostics.set_period(float(p.value))
        self.get_logger().info("parameters set: " + ", ".join(f"{p.name}={p.value!r}" for p in changed))

    # --- diagnostics -----------------------------------------------------------------------------

    def _report(self) -> Report:
        c = self.counters.snapshot()
        latency = self.latency.percentiles()
        level, message = OK, "ok"
        if c["errors"] > self._reported["errors"]:
            level, message = ERROR, f"{self.TASK} failed: {c['last_error']}"
        elif c["rejected"] > self._reported["rejected"]:
            level, message = WARN, f"rejected malformed camera frames: {c['last_error']}"
        elif c["received"] == 0:
            message = "waiting for camera frames"
        self._reported = {"errors": c["errors"], "rejected": c["rejected"]}
        values: dict[str, object] = {
            "latency p50 (ms)": f"{latency[0] * 1e3:.1f}" if latency else "n/a",
            "latency p95 (ms)": f"{latency[1] * 1e3:.1f}" if latency else "n/a",
            "frames received": c["received"],
            "frames processed": c["processed"],
            "frames dropped": c["dropped"],
            "frames rejected": c["rejected"],
            "frames skipped": c["skipped"],
            "inference errors": c["errors"],
            "last error": c["last_error"],
            "model": self.session.model_name,
            "device": self.session.device,
            **{f"{k} in use": v for k, v in self.session.numerics.items()},
            "model threads": self.session.threads,
        }
        values.update({f"session {k}": v for k, v in self.session.snapshot().items()})
        return level, message, values

    def destroy_node(self) -> None:
        """Wait for an inference in flight, release the session (the last node frees the model), destroy."""
        if hasattr(self, "_stop"):
            self._stop.set()
            self._wake.set()
        worker = getattr(self, "_worker", None)
        if worker is not None and worker.is_alive() and worker is not threading.current_thread():
            worker.join(SHUTDOWN_WAIT_S)
        if self.session is not None:
            self.session.release()
            self.session = None
        super().destroy_node()
