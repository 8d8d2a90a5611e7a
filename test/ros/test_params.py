"""Node parameters: descriptors and ranges, rejected values with reasons, read-only, params file vs -p,
runtime changes reaching the shared model, topic remapping and namespaces."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("rclpy", reason="rclpy (ros-jazzy-rclpy wheels) not installed")

from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from doe_ros.model.config import DoeConfig  # noqa: E402
from doe_ros.model.world_model import DoeWorldModel  # noqa: E402
from doe_ros.ros.perception import PerceptionNode  # noqa: E402
from doe_ros.ros.planner import PlannerNode  # noqa: E402
from doe_ros.ros.predictor import PredictorNode  # noqa: E402
from doe_ros.ros.session import DriveSession, SessionConfig  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory) -> Path:
    return DoeWorldModel.random_init(DoeConfig.tiny(), seed=0).save_pretrained(tmp_path_factory.mktemp("m") / "tiny")


@pytest.fixture(scope="module")
def loaded(model_dir):
    """Keeps the process's session (the model) alive across tests: nodes join it instead of reloading."""
    session = DriveSession.get_or_create(SessionConfig(model_path=str(model_dir)))
    yield session
    session.release()


def _overrides(model_dir: Path, **values) -> list[Parameter]:
    return [Parameter("model_path", value=str(model_dir))] + [Parameter(k, value=v) for k, v in values.items()]


def _set(node, name: str, value):
    return node.set_parameters([Parameter(name, value=value)])[0]


def test_descriptors_have_ranges_and_read_only_flags(ros, model_dir, loaded):
    node = ros.add(PlannerNode(context=ros.context, parameter_overrides=_overrides(model_dir)))
    d = {p.name: p for p in node.describe_parameters(["model_path", "device", "history_frames", "plan_horizon",
                                                        "text.temperature", "image_topic", "base_frame_id"])}
    assert d["model_path"].read_only and d["device"].read_only and d["image_topic"].read_only
    assert (d["history_frames"].integer_range[0].from_value, d["history_frames"].integer_range[0].to_value) == (1, 16)
    assert d["plan_horizon"].integer_range[0].to_value == 12 and not d["plan_horizon"].read_only
    assert d["text.temperature"].floating_point_range[0].to_value == pytest.approx(2.0)
    assert "frame" in d["base_frame_id"].description
    # sampling defaults come from the checkpoint
    assert node.get_parameter("text.temperature").value == pytest.approx(DoeConfig.tiny().sampling.describe_temperature)
    assert node.get_parameter("text.draft").value is True
    assert node.get_parameter("plan.top_p").value == pytest.approx(DoeConfig.tiny().sampling.plan_top_p)
    assert node.get_parameter("plan.draft").value is True
    assert _set(node, "plan.draft", False).successful and loaded.model.config.sampling.draft_plan is False
    assert _set(node, "plan.top_p", 0.5).successful and loaded.model.config.sampling.plan_top_p == 0.5


@pytest.mark.parametrize(
    "name, value, reason",
    [
        ("plan_horizon", 40, "out of range"),
        ("plan_horizon", 0, "out of range"),
        ("plan_horizon", "six", "Wrong parameter type"),
        ("text.temperature", 1, "Wrong parameter type"),  # an int for a double
        ("text.temperature", 2.5, "out of range"),
        ("text.top_k", -1, "out of range"),
        ("text.draft", 1, "Wrong parameter type"),
        ("plan.top_p", 1.5, "out of range"),
        ("base_frame_id", "/base link", "invalid frame id"),
        ("base_frame_id", "", "invalid frame id"),
        ("model_path", "/elsewhere", "read-only"),
        ("device", "cuda", "read-only"),
        ("history_frames", 3, "read-only"),
        ("diagnostic_updater.period", 0.0, "out of range"),
    ],
)
def test_bad_values_are_rejected_with_a_reason(ros, model_dir, loaded, name, value, reason):
    node = ros.add(PlannerNode(context=ros.context, parameter_overrides=_overrides(model_dir)))
    before = node.get_parameter(name).value
    result = _set(node, name, value)
    assert not result.successful and reason in result.reason, result.reason
    assert node.get_parameter(name).value == before


def test_predictor_ranges_and_valid_changes(ros, model_dir, loaded):
    node = ros.add(PredictorNode(context=ros.context, parameter_overrides=_overrides(model_dir)))
    assert not _set(node, "every_n", 0).successful
    assert not _set(node, "horizon", 13).successful
    assert not _set(node, "image.cfg_scale", 0.5).successful
    assert _set(node, "every_n", 5).successful and node.get_parameter("every_n").value == 5
    assert _set(node, "camera_frame_id", "").successful  # '' = the input's frame id
    assert _set(node, "image.top_k", 7).successful
    assert loaded.model.config.sampling.image_top_k == 7  # reached the shared model
    assert not _set(node, "image.frames", 17).successful
    assert _set(node, "image.frames", 2).successful and loaded.model.config.sampling.imagine_frames == 2
    assert not _set(node, "image.sliding", 1).successful  # a switch takes a bool
    assert _set(node, "image.sliding", False).successful and not loaded.model.config.sampling.imagine_sliding
    assert _set(node, "diagnostic_updater.period", 2.0).successful
    assert node.diagnostics._timer.timer_period_ns == 2_000_000_000


def test_perception_answer_frames(ros, model_dir, loaded):
    node = ros.add(PerceptionNode(context=ros.context, parameter_overrides=_overrides(model_dir)))
    assert not _set(node, "answer.frames", -1).successful
    assert _set(node, "answer.frames", 1).successful and loaded.model.config.sampling.answer_frames == 1


def test_bad_overrides_fail_node_creation_and_release_the_session(ros, model_dir, loaded):
    with pytest.raises(InvalidParameterValueException, match="plan_horizon"):
        PlannerNode(context=ros.context, parameter_overrides=_overrides(model_dir, plan_horizon=99))
    with pytest.raises(InvalidParameterTypeException):
        PerceptionNode(context=ros.context, parameter_overrides=_overrides(model_dir, history_frames="five"))
    with pytest.raises(InvalidParameterValueException, match="invalid device"):
        PerceptionNode(context=ros.context, parameter_overrides=_overrides(model_dir, device="tpu"))
    with pytest.raises(InvalidParameterValueException, match="invalid decode_weights 'int4'"):
        PerceptionNode(context=ros.context, parameter_overrides=_overrides(model_dir, decode_weights="int4"))
    with pytest.raises(InvalidParameterValueException, match="invalid topic name"):
        PerceptionNode(context=ros.context, parameter_overrides=_overrides(model_dir, description_topic="bad topic!"))
    assert loaded._users == 1  # only the fixture holds it: failed nodes gave theirs back


def test_params_file_then_command_line(ros, model_dir, loaded):
    args = ["--ros-args", "--params-file", str(REPO / "config" / "doe_ros.yaml"),
            "-p", f"model_path:={model_dir}", "-p", "plan_horizon:=4"]
    node = ros.add(PlannerNode(context=ros.context, cli_args=args))
    assert node.get_parameter("plan_horizon").value == 4  # -p beats the file
    assert node.get_parameter("base_frame_id").value == "base_link"
    assert node.get_parameter("history_frames").value == 5
    assert node.get_parameter("diagnostic_updater.period").value == pytest.approx(1.0)
    predictor = ros.add(PredictorNode(context=ros.context, cli_args=args))
    assert predictor.get_parameter("horizon").value == 2


def test_topics_follow_remapping_and_namespace(ros, wait_for, model_dir, loaded):
    remap = ["--ros-args", "-r", "camera/front/image_raw:=/cam2/image", "-r", "doe/plan:=/car/plan"]
    ros.add(PlannerNode(context=ros.context, parameter_overrides=_overrides(model_dir), cli_args=remap))
    ros.add(PerceptionNode(context=ros.context, namespace="/car1", parameter_overrides=_overrides(model_dir)))
    probe = ros.node("probe")
    assert wait_for(lambda: probe.count_subscribers("/cam2/image") == 1
                    and probe.count_subscribers("/cam2/image/compressed") == 1
                    and probe.count_publishers("/car/plan") == 1
                    and probe.count_publishers("/doe/plan_markers") == 1, 10)
    assert wait_for(lambda: probe.count_subscribers("/car1/camera/front/image_raw") == 1
                    and probe.count_publishers("/car1/doe/description") == 1
                    and probe.count_subscribers("/car1/doe/question") == 1, 10)


def test_bad_parameter_on_the_command_line_is_one_error_line(tmp_path, domain_id, model_dir):
    proc = subprocess.run([sys.executable, "-m", "doe_ros.ros.predictor", "--ros-args", "-p", f"model_path:={model_dir}",
                           "-p", "every_n:=0"], capture_output=True, text=True, timeout=60, cwd=REPO)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 1 and len(lines) == 1, proc.stderr
    assert lines[0].startswith("predictor: error: ") and "every_n" in lines[0] and "out of range" in lines[0]
