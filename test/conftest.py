"""Shared fixtures. ROS fixtures import rclpy lazily so the non-ROS layers test without it.

Hermetic ROS: tools/run_tests.sh exports ROS_LOG_DIR, ROS_PYTHON_CHECK_FIELDS=1 and localhost-only
discovery; every test gets its own DDS domain id so tests (and parallel runs) cannot cross-talk.
"""

from __future__ import annotations

import itertools
import os
import threading

import pytest

_DOMAIN_BASE = os.getpid() % 50  # two concurrent runs start apart
_domain_counter = itertools.count()


def next_domain_id() -> int:
    """A DDS domain id in 1..100 not used by an earlier test of this run (ROS docs: keep ids <= 101)."""
    return 1 + (_DOMAIN_BASE + 37 * next(_domain_counter)) % 100


@pytest.fixture
def domain_id(monkeypatch) -> int:
    """A fresh domain id, also exported as ROS_DOMAIN_ID for child processes of the test."""
    did = next_domain_id()
    monkeypatch.setenv("ROS_DOMAIN_ID", str(did))
    return did


class RosHandle:
    """A private rclpy context with a background executor; `node(name)` adds a spinning node."""

    def __init__(self, domain: int):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import MultiThreadedExecutor

        from doe_ros.ros.env import SpinThread

        self.rclpy = rclpy
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.executor = MultiThreadedExecutor(num_threads=4, context=self.context)
        self.nodes = []
        self._spinner = SpinThread(self.executor, "test-spin")
        self._spinner.start()

    def node(self, name: str, **kwargs):
        from rclpy.node import Node

        n = Node(name, context=self.context, **kwargs)
        self.add(n)
        return n

    def add(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def close(self) -> None:
        # Order matters (reference/ros2_conventions.md): spin thread and executor, nodes, context.
        self._spinner.stop()
        for n in self.nodes:
            n.destroy_node()
        self.rclpy.try_shutdown(context=self.context)


@pytest.fixture
def ros(domain_id):
    """A running rclpy context on this test's own domain."""
    pytest.importorskip("rclpy", reason="rclpy (ros-jazzy-rclpy wheels) not installed")
    handle = RosHandle(domain_id)
    yield handle
    handle.close()


def wait_for(predicate, timeout: float = 10.0, interval: float = 0.01) -> bool:
    """Poll `predicate` until it is true or `timeout` seconds pass; returns its last value."""
    import time

    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value or time.monotonic() > deadline:
            return bool(value)
        threading.Event().wait(interval)


@pytest.fixture(name="wait_for")
def wait_for_fixture():
    """The `wait_for(predicate, timeout)` helper, as a fixture (tests are not an importable package)."""
    return wait_for
