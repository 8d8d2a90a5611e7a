"""predictor node: camera -> /doe/imagined/image (rgb8 sensor_msgs/Image), future frames along the plan.

Every `every_n`-th camera frame, imagines `horizon` frames following the frame's plan (the planner's,
shared in one process), stamped +k*0.5 s after the input in the camera's frame. Run alone with
`predictor --ros-args -p model_path:=<checkpoint>` (or `python -m doe_ros.ros.predictor`).
"""

from __future__ import annotations

from typing import Any

from sensor_msgs.msg import Image
from std_msgs.msg import Header

from doe_ros.ros import params
from doe_ros.ros.camera_node import OUTPUT_QOS, CameraNode
from doe_ros.ros.convert import NS_PER_S, ns_to_time, time_to_ns
from doe_ros.ros.image_conv import rgb_to_image


class PredictorNode(CameraNode):
    """Imagines the next camera frames of the ego's planned future."""

    SAMPLING = ("text", "action", "image")

    def __init__(self, **kwargs: Any):
        super().__init__("predictor", params.PREDICTOR, **kwargs)
        self._received_at_last_run: int | None = None

    def create_outputs(self) -> None:
        """The imagined image publisher."""
        self._image_pub = self.create_publisher(Image, self.get_parameter("imagined_topic").value, OUTPUT_QOS)

    def process(self, key: int, header: Header) -> bool:
        """Imagine and publish `horizon` frames, or skip until every_n frames arrived since the last run."""
        received = self.counters.snapshot()["received"]
        every_n = int(self.get_parameter("every_n").value)
        if self._received_at_last_run is not None and received - self._received_at_last_run < every_n:
            return False
        self._received_at_last_run = received
        plan = self.session.plan(key)
        horizon = min(int(self.get_parameter("horizon").value), len(plan))
        images = self.session.imagine(key, plan[:horizon])
        frame_id = self.get_parameter("camera_frame_id").value or header.frame_id
        stamp_ns = time_to_ns(header.stamp)
        step_ns = int(round(self.session.plan_dt_s * NS_PER_S))
        for k, rgb in enumerate(images, start=1):
            self._image_pub.publish(rgb_to_image(rgb, ns_to_time(stamp_ns + k * step_ns), frame_id))
        return True


def main(args: list[str] | None = None) -> int:
    """`predictor` executable."""
    from doe_ros.ros.bringup import run_nodes

    return run_nodes("predictor", (PredictorNode,), args)


if __name__ == "__main__":
    raise SystemExit(main())
