"""planner node: camera -> /doe/plan (nav_msgs/Path in base_link) + /doe/plan_markers (MarkerArray).

The Path header carries the image stamp; pose k is stamped +k*0.5 s. Run alone with
`planner --ros-args -p model_path:=<checkpoint>` (or `python -m doe_ros.ros.planner`).
"""

from __future__ import annotations

from typing import Any

from nav_msgs.msg import Path
from std_msgs.msg import Header
from visualization_msgs.msg import MarkerArray

from doe_ros.ros import params
from doe_ros.ros.camera_node import OUTPUT_QOS, CameraNode
from doe_ros.ros.convert import plan_markers, plan_to_path, time_to_ns


class PlannerNode(CameraNode):
    """Plans the next waypoints for each camera frame (reusing the frame's description when known)."""

    SAMPLING = ("text", "action", "plan")

    def __init__(self, **kwargs: Any):
        super().__init__("planner", params.PLANNER, **kwargs)
        self._horizon_warned = False

    def create_outputs(self) -> None:
        """Path and marker publishers."""
        self._path_pub = self.create_publisher(Path, self.get_parameter("plan_topic").value, OUTPUT_QOS)
        self._markers_pub = self.create_publisher(MarkerArray, self.get_parameter("markers_topic").value, OUTPUT_QOS)

    def process(self, key: int, header: Header) -> bool:
        """Publish the frame's plan (first plan_horizon waypoints) and its markers."""
        plan = self.session.plan(key)
        horizon = int(self.get_parameter("plan_horizon").value)
        if horizon > len(plan) and not self._horizon_warned:
            self._horizon_warned = True
            self.get_logger().warning(f"plan_horizon {horizon} > the model's {len(plan)} waypoints; publishing {len(plan)}")
        plan = plan[:horizon]
        frame_id = self.get_parameter("base_frame_id").value
        stamp_ns = time_to_ns(header.stamp)
        self._path_pub.publish(plan_to_path(plan, stamp_ns, frame_id, self.session.plan_dt_s))
        # the marker shows the frame's description; planning from the image alone never waits for one
        reasoned = self.session.config.plan_reasoning
        text = self.session.describe(key) if reasoned else (self.session.known_description(key) or "")
        self._markers_pub.publish(plan_markers(plan, text, stamp_ns, frame_id))
        return True


def main(args: list[str] | None = None) -> int:
    """`planner` executable."""
    from doe_ros.ros.bringup import run_nodes

    return run_nodes("planner", (PlannerNode,), args)


if __name__ == "__main__":
    raise SystemExit(main())
