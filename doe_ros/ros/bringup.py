"""bringup: perception, planner and predictor in one process, sharing one DriveSession (one model).

Python composition = several nodes on one MultiThreadedExecutor (ros2/examples `composed.py`); this
replaces a launch file and a component container, neither of which exists as a wheel. A node alone
(`ros2 run doe_ros planner`) spins on a SingleThreadedExecutor: none of its callbacks blocks (inference
runs on the node's worker thread), and the executor's own Python work between callbacks holds the GIL
the model thread needs between its ops (see `make_executor`). Every node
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
from rclpy.executors import Executor, ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from doe_ros.errors import UserError
from doe_ros.ros.camera_node import CameraNode
from doe_ros.ros.env import SPIN_POLL_S  # how often the spin loop looks at the stop flag of SIGINT/SIGTERM
from doe_ros.ros.perception import PerceptionNode
from doe_ros.ros.planner import PlannerNode
from doe_ros.ros.predictor import PredictorNode

NODE_CLASSES: tuple[type[CameraNode], ...] = (PerceptionNode, PlannerNode, PredictorNode)
# Several nodes: one executor thread per node plus two, so that the callbacks of one node never wait for
# another's (their inference runs on the nodes' own worker threads, not in callbacks).
SPARE_THREADS = 2
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def executor_threads(n_nodes: int) -> int:
    """Threads for a MultiThreadedExecutor running `n_nodes` camera nodes."""
    return n_nodes + SPARE_THREADS


def make_executor(n_nodes: int, context: Context | None = None) -> Executor:
    """The executor of `n_nodes` camera nodes: a SingleThreadedExecutor for one, else a MultiThreadedExecutor
    with `executor_threads(n_nodes)` threads.

    A camera node's callbacks only store frames, odometry and questions and swap settings; none waits for
    the model. Per event, rclpy's MultiThreadedExecutor runs more Python than the single-threaded one
    (the callback goes to a thread pool, whose completion wakes the spin loop again), and all of it holds the
    GIL the model thread needs between its torch ops: with a 30 Hz camera the planner's model thread waited
    for 6.3-6.7% of each call with it and 2.9-3.7% with the single-threaded executor (`doe-ros bench nodes`,
    `caller_waiting_pct`, 1 model thread, 2 cores); with 2 model threads 26-33% vs 11-13%, and the direct
    planner's p95 was 256-435 vs 148-164 ms. For bringup's three nodes the executor made no difference
    (their workers wait for each other's GIL far more); it keeps the MultiThreadedExecutor.
    """
    if n_nodes == 1:
        return SingleThreadedExecutor(context=context)
    return MultiThreadedExecutor(num_threads=executor_threads(n_nodes), context=context)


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
    executor = make_executor(len(classes))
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
