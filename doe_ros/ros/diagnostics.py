"""A tiny diagnostic_updater: DiagnosticArray on /diagnostics at a fixed period, plus latency/frame counters.

ros/diagnostics' `diagnostic_updater` is not a wheel; this keeps its conventions (status name
"<node>: <task>", hardware_id set, bytes levels, period from `diagnostic_updater.period`).
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.callback_groups import CallbackGroup
from rclpy.node import Node

from doe_ros.ros.convert import diagnostic_array, diagnostic_status

DIAGNOSTICS_TOPIC = "/diagnostics"
DIAGNOSTICS_DEPTH = 10
LATENCY_WINDOW = 200  # latencies kept for the percentiles (a few minutes at 1-2 Hz, seconds at 30 Hz)

OK, WARN, ERROR, STALE = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR, DiagnosticStatus.STALE

# A task reports (level, message, key/values).
Report = tuple[bytes, str, dict[str, object]]


class LatencyStats:
    """Rolling window of latencies (seconds) with p50/p95; thread-safe."""

    def __init__(self, window: int = LATENCY_WINDOW):
        self._values: deque[float] = deque(maxlen=window)
        self._lock = threading.Lock()

    def add(self, seconds: float) -> None:
        """Record one latency."""
        with self._lock:
            self._values.append(float(seconds))

    def reset(self) -> None:
        """Forget every sample (e.g. after a warm-up)."""
        with self._lock:
            self._values.clear()

    def percentiles(self) -> tuple[float, float] | None:
        """(p50, p95) in seconds over the window, None before the first sample."""
        with self._lock:
            if not self._values:
                return None
            values = np.fromiter(self._values, dtype=np.float64)
        return float(np.percentile(values, 50)), float(np.percentile(values, 95))


@dataclass
class FrameCounters:
    """What happened to camera frames: received, processed, dropped (overwritten), rejected (malformed)."""

    received: int = 0
    processed: int = 0
    dropped: int = 0
    rejected: int = 0
    skipped: int = 0  # deliberately not processed (e.g. the predictor's every_n)
    errors: int = 0  # inference failures
    last_error: str = ""
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def bump(self, name: str, n: int = 1) -> None:
        """Increment one counter."""
        with self.lock:
            setattr(self, name, getattr(self, name) + n)

    def fail(self, name: str, message: str) -> None:
        """Increment `name` ('rejected' or 'errors') and remember the message as the last error."""
        with self.lock:
            setattr(self, name, getattr(self, name) + 1)
            self.last_error = message

    def snapshot(self) -> dict[str, int | str]:
        """A consistent copy of every counter."""
        with self.lock:
            return {
                "received": self.received,
                "processed": self.processed,
                "dropped": self.dropped,
                "rejected": self.rejected,
                "skipped": self.skipped,
                "errors": self.errors,
                "last_error": self.last_error,
            }


class DiagnosticsUpdater:
    """Publishes one DiagnosticStatus per registered task on /diagnostics every `period` seconds."""

    def __init__(self, node: Node, hardware_id: str, period: float = 1.0, callback_group: CallbackGroup | None = None):
        self._node = node
        self.hardware_id = hardware_id
        self._tasks: list[tuple[str, Callable[[], Report]]] = []
        self._pub = node.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_DEPTH)
        self._timer = node.create_timer(period, self.update, callback_group=callback_group)

    def add(self, task_name: str, report: Callable[[], Report]) -> None:
        """Register a task; its status is named '<node name>: <task_name>'."""
        self._tasks.append((task_name, report))

    def set_period(self, period: float) -> None:
        """Change the publishing period (seconds)."""
        self._timer.timer_period_ns = int(period * 1e9)
        self._timer.reset()

    def update(self) -> None:
        """Collect every task's report and publish them in one DiagnosticArray."""
        statuses = []
        for task_name, report in self._tasks:
            level, message, values = report()
            statuses.append(diagnostic_status(f"{self._node.get_name()}: {task_name}", self.hardware_id, level, message, values))
        self._pub.publish(diagnostic_array(statuses, self._node.get_clock().now().to_msg()))
