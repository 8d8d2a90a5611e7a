"""perception node: camera -> /doe/description (std_msgs/String); /doe/question -> /doe/answer.

Run alone with `perception --ros-args -p model_path:=<checkpoint>` (or `python -m doe_ros.ros.perception`).
"""

from __future__ import annotations

from typing import Any

from std_msgs.msg import Header, String

from doe_ros.errors import UserError
from doe_ros.ros import params
from doe_ros.ros.camera_node import OUTPUT_QOS, CameraNode


class PerceptionNode(CameraNode):
    """Describes each camera frame and answers questions about the newest one."""

    SAMPLING = ("text", "answer")

    def __init__(self, **kwargs: Any):
        super().__init__("perception", params.PERCEPTION, **kwargs)

    def create_outputs(self) -> None:
        """Description and answer publishers; questions are answered on the inference worker."""
        self._description_pub = self.create_publisher(String, self.get_parameter("description_topic").value, OUTPUT_QOS)
        self._answer_pub = self.create_publisher(String, self.get_parameter("answer_topic").value, OUTPUT_QOS)
        self.create_subscription(String, self.get_parameter("question_topic").value, self._on_question, OUTPUT_QOS)

    def process(self, key: int, header: Header) -> bool:
        """Publish the frame's description."""
        self._description_pub.publish(String(data=self.session.describe(key)))
        return True

    def _on_question(self, msg: String) -> None:
        question = msg.data.strip()
        if not question:
            self.get_logger().warning("ignored an empty question")
            return
        self.submit(lambda: self._answer(question))

    def _answer(self, question: str) -> None:
        try:
            answer = self.session.answer(question)
        except UserError as err:  # no frame yet: say so instead of leaving the asker waiting
            self.get_logger().warning(f"question {question!r}: {err}")
            answer = f"I cannot answer yet: {err}."
        except Exception as err:
            self.counters.fail("errors", f"answer: {type(err).__name__}: {err}")
            self.get_logger().error(f"answering {question!r} failed: {type(err).__name__}: {err}")
            return
        self._answer_pub.publish(String(data=answer))
        self.get_logger().info(f"Q: {question!r} A: {answer!r}")


def main(args: list[str] | None = None) -> int:
    """`perception` executable."""
    from doe_ros.ros.bringup import run_nodes

    return run_nodes("perception", (PerceptionNode,), args)


if __name__ == "__main__":
    raise SystemExit(main())
