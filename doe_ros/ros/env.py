"""Process-level ROS plumbing for the command-line tools: environment, one context, clean teardown.

`prepare_ros_environment()` must run before rclpy is imported. `RosProcess` owns one rclpy context, one
node and a background executor, turns SIGINT/SIGTERM into a `stop` event, and tears down in the order
that does not abort at exit (reference/ros2_conventions.md, "Shutdown"): executor, spin thread, nodes,
context.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from pathlib import Path
from typing import Any

# How often a waiting main thread wakes up; Python only runs signal handlers between bytecodes, so a
# bounded wait keeps Ctrl-C responsive.
_WAIT_SLICE_S = 0.1
# How often a spin loop looks at its stop flag between `spin_once` calls.
SPIN_POLL_S = 0.1


def prepare_ros_environment() -> None:
    """Add `sys.prefix` to AMENT_PREFIX_PATH when it holds an ament index that is not listed yet.

    The PyPI ROS wheels install `share/ament_index` into the environment but set no AMENT_PREFIX_PATH,
    so ament_index lookups fail until the prefix is added. Appended, so a sourced ROS install wins.
    """
    prefix = Path(sys.prefix)
    if not (prefix / "share" / "ament_index").is_dir():
        return
    entries = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    if any(_same_path(p, prefix) for p in entries):
        return
    os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join([*entries, str(prefix)])


def write_stdout(text: str) -> bool:
    """Print `text` and flush; False (and quiet from now on) when the reader left, as in `... | head`."""
    try:
        sys.stdout.write(text + "\n")
        sys.stdout.flush()
        return True
    except BrokenPipeError:
        # point stdout at /dev/null so the interpreter's final flush does not raise again
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return False


def _same_path(a: str, b: Path) -> bool:
    try:
        return Path(a).resolve() == b.resolve()
    except OSError:
        return False


class SpinThread:
    """Spins an executor in a daemon thread; `stop()` ends the loop, joins the thread, then shuts the executor down.

    Shutting an executor down while another thread is inside `spin()` races with its wait-set construction
    (rclpy issue #968, open: the spin thread dies with "'NoneType' object has no attribute 'handle'" when the
    executor's guard condition is destroyed under it). Here the executor is only shut down once nothing
    spins it, which keeps the shutdown order of reference/ros2_conventions.md (executor, spin thread, nodes,
    context) without the race.
    """

    def __init__(self, executor: Any, name: str):
        self.executor = executor
        self._halt = threading.Event()
        self._thread = threading.Thread(target=self._spin, name=name, daemon=True)

    def _spin(self) -> None:
        from rclpy.executors import ExternalShutdownException

        try:
            while not self._halt.is_set() and self.executor.context.ok():
                self.executor.spin_once(timeout_sec=SPIN_POLL_S)
        except ExternalShutdownException:
            pass

    def start(self) -> None:
        """Start spinning (once)."""
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Leave the spin loop, join the thread (at most `timeout` s), shut the executor down."""
        self._halt.set()
        if self._thread.is_alive():
            self._thread.join(timeout)
        self.executor.shutdown()


class RosProcess:
    """One rclpy context + node + spinning executor for a CLI tool; use as a context manager.

    `stop` is set on SIGINT/SIGTERM (rclpy's own handlers are disabled so the tool decides how to finish,
    e.g. the recorder still closes its bag).
    """

    def __init__(self, node_name: str, num_threads: int = 2):
        prepare_ros_environment()
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import MultiThreadedExecutor
        from rclpy.node import Node
        from rclpy.signals import SignalHandlerOptions

        self._rclpy = rclpy
        self.stop = threading.Event()
        self.context = Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node(node_name, context=self.context)
        self.executor = MultiThreadedExecutor(num_threads=num_threads, context=self.context)
        self.executor.add_node(self.node)
        self._spinner = SpinThread(self.executor, f"{node_name}-spin")
        self._old_handlers: dict[int, Any] = {}
        self._adopted: list[Any] = []
        self._closed = False

    def _on_signal(self, signum: int, frame: object) -> None:
        self.stop.set()

    def __enter__(self) -> RosProcess:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old_handlers[sig] = signal.signal(sig, self._on_signal)
        self._spinner.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def adopt(self, node: Any) -> None:
        """Spin `node` (created in `self.context`) too; `close` destroys it after the executor has stopped.
        Removing a node from the spinning executor and destroying it raced with the spin thread, which could
        still be adding the node's handles to its wait set (InvalidHandle, and the spin thread died)."""
        self._adopted.append(node)
        self.executor.add_node(node)

    def wait(self, done: threading.Event | None = None, timeout: float | None = None) -> bool:
        """Block until `done` is set, a signal arrives, or `timeout` passes; True if `done` was set."""
        import time

        deadline = None if timeout is None else time.monotonic() + timeout
        while not self.stop.is_set():
            if done is not None and done.is_set():
                return True
            left = _WAIT_SLICE_S if deadline is None else min(_WAIT_SLICE_S, deadline - time.monotonic())
            if left <= 0:
                break
            (done or self.stop).wait(left)
        return done is not None and done.is_set()

    def close(self) -> None:
        """Executor, spin thread, nodes, context: in that order (else rclpy may abort at exit)."""
        if self._closed:
            return
        self._closed = True
        self._spinner.stop()
        for node in reversed(self._adopted):
            node.destroy_node()
        self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.context)
        for sig, handler in self._old_handlers.items():
            signal.signal(sig, handler)
