"""bringup: perception, planner and predictor in one process, sharing one DriveSession (one model).

Python composition = several nodes on one MultiThreadedExecutor (ros2/examples `composed.py`); this
replaces a launch file and a component container, neither of which exists as a wheel. Every node
executable goes through `run_nodes`: the Jazzy demo init/spin/shutdown block, one error line and exit
code 1 for what a user can get wrong (checkpoint, parameter), and the teardown order that does not abort
at exit (executor, nodes, context). SIGINT and SIGTERM end the spin with exit code 0: our own handlers only
set a flag that the spin loop checks, so the context is shut down after the executor and the nodes, never
under a callback that is still running (rclpy's handlers shut the context down at once, and a node then
crashed or hung at exit now and then when a signal arrived during inference).
"""

from __future__ import annotations

import signal
import sys
import threading
from typing import Any

import rclpy
from rclpy.context import Context
from rclpy.exceptions import NameValidationException, ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from doe_ros.errors import UserError
from doe_ros.ros.camera_node import CameraNode
from doe_ros.ros.perception import PerceptionNode
from doe_ros.ros.planner import PlannerNode
from doe_ros.ros.predictor import PredictorNode

NODE_CLASSES: tuple[type[CameraNode], ...] = (PerceptionNode, PlannerNode, PredictorNode)
# Each node's inference callback may block on the shared model lock; two more threads keep the camera,
# odometry and diagnostics callbacks running meanwhile.
SPARE_THREADS = 2
SPIN_POLL_S = 0.1  # how often the spin loop looks at the stop flag set by SIGINT/SIGTERM
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def executor_threads(n_nodes: int) -> int:
    """Threads for a MultiThreadedExecutor running `n_nodes` camera nodes."""
    return n_nodes + SPARE_THREADS


def create_nodes(context: Context | None = None, classes: tuple[type[CameraNode], ...] = NODE_CLASSES,
                 **kwargs: Any) -> list[CameraNode]:
    """Instantiate `classes` in `context` (they share the process's session); destroys them on failure."""
    nodes: list[CameraNode] = []
    try:
        for cls in classes:
            nodes.append(cls(context=context, **kwargs))
    except BaseException:
        for node in nodes:
            node.destroy_node()
        raise
    return nodes


def run_nodes(program: str, classes: tuple[type[CameraNode], ...], args: list[str] | None = None) -> int:
    """init, create `classes`, spin until SIGINT/SIGTERM, shut down in order; the process's exit code."""
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in STOP_SIGNALS}
    executor = MultiThreadedExecutor(num_threads=executor_threads(len(classes)))
    nodes: list[CameraNode] = []
    code = 0
    try:
        nodes = create_nodes(classes=tuple(classes))
        for node in nodes:
            executor.add_node(node)
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=SPIN_POLL_S)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (UserError, ParameterException, NameValidationException) as err:
        print(f"{program}: error: {err}", file=sys.stderr)
        code = 1
    finally:
        executor.shutdown()
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return code


def main(args: list[str] | None = None) -> int:
    """`bringup` executable: all three nodes in one process."""
    return run_nodes("bringup", NODE_CLASSES, args)


if __name__ == "__main__":
    raise SystemExit(main())
