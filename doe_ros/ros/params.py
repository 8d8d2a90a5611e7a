"""Every node parameter in one table: name, default, description, range, read-only flag, extra check.

`declare(node, specs)` registers one validation callback (so values from `--ros-args -p`, a params
file or `set_parameters` are checked with a reason) and declares the parameters with descriptors
(ROS checks type, range and read-only itself). Topic names are relative, so a namespace and
`--ros-args -r` remapping apply to them.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.exceptions import InvalidTopicNameException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.validate_topic_name import validate_topic_name

from doe_ros.ros.session import DTYPES as SESSION_DTYPES

Value = bool | int | float | str
Check = Callable[[Value], str | None]  # returns the reason a value is invalid, None when it is fine

DEVICE_RE = re.compile(r"^(cpu|mps|cuda(:\d+)?)$")
DTYPES = tuple(SESSION_DTYPES)  # the dtypes a DriveSession loads a model in
FRAME_ID_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_./-]*$")
MAX_HISTORY_FRAMES = 16
MAX_HORIZON = 12  # 6 s of 0.5 s waypoints
MAX_TOP_K = 65536  # the largest vocabulary (Chameleon)
FRESH_FRAME_WAIT_S = 0.05  # fresh_frame_wait's default: at most 1.5 periods of a 30 Hz camera


def _topic(value: Value) -> str | None:
    try:
        validate_topic_name(str(value))
    except InvalidTopicNameException as err:
        return f"invalid topic name {value!r}: {str(err).splitlines()[0]}"
    return None


def _device(value: Value) -> str | None:
    return None if DEVICE_RE.match(str(value)) else f"invalid device {value!r}; expected 'cpu', 'cuda', 'cuda:N' or 'mps'"


def _dtype(value: Value) -> str | None:
    return None if value in DTYPES else f"invalid dtype {value!r}; expected one of {', '.join(DTYPES)}"


def _transformer_names(param: str, names: str) -> Check:
    """A check that the value is one of doe_ros.model.transformer's tuple `names` (the parameter's values)."""
    def check(value: Value) -> str | None:
        from doe_ros.model import transformer  # torch: imported when a node checks it

        allowed = getattr(transformer, names)
        return None if value in allowed else f"invalid {param} {value!r}; expected one of {', '.join(allowed)}"
    return check


def _frame_id(empty_ok: bool) -> Check:
    def check(value: Value) -> str | None:
        if value == "" and empty_ok:
            return None
        if not FRAME_ID_RE.match(str(value)):
            return f"invalid frame id {value!r}; expected letters, digits, '_', '.', '/', '-' (no leading '/')"
        return None

    return check


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: default (its type is the parameter type), description, optional range and check."""

    name: str
    default: Value
    description: str
    range: tuple[float, float] | None = None
    read_only: bool = False
    check: Check | None = None

    def descriptor(self) -> ParameterDescriptor:
        """The ParameterDescriptor ROS enforces (type from the default, range, read-only)."""
        desc = ParameterDescriptor(name=self.name, description=self.description, read_only=self.read_only)
        if self.range is not None:
            lo, hi = self.range
            if isinstance(self.default, int) and not isinstance(self.default, bool):
                desc.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
            else:
                desc.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
        return desc


# Sampling parameters per modality -> the model's SamplingConfig field they set. Plans are deterministic
# (plan.top_p only sets which bins their value mean averages).
# Their defaults come from the checkpoint (declared after the session loads it); they configure the one
# shared model of the process, so the last value set by any node wins.
SAMPLING_FIELDS: dict[str, list[tuple[str, str, tuple[float, float] | None, str]]] = {
    "text": [
        ("temperature", "describe_temperature", (0.0, 2.0), "sampling temperature of descriptions (0 = greedy)"),
        ("top_k", "describe_top_k", (0, MAX_TOP_K), "top-k of description tokens (0 = whole vocabulary)"),
        ("draft", "draft_text", None, "decode descriptions and answers several tokens a pass, drafted from the "
         "last texts of the same turn and checked against the model's own picks (the same text, fewer passes)"),
    ],
    "answer": [
        ("temperature", "answer_temperature", (0.0, 2.0), "sampling temperature of answers (0 = greedy)"),
        ("top_k", "answer_top_k", (0, MAX_TOP_K), "top-k of answer tokens (0 = whole vocabulary)"),
        ("frames", "answer_frames", (0, 16), "newest frames an answer sees (then the frame's description and the "
         "question), encoded afresh from BOS as the QA tasks train (0 = every history frame)"),
    ],
    "action": [
        ("temperature", "action_temperature", (0.0, 2.0), "sampling temperature of the action in words before a "
         "reasoned plan (0 = greedy)"),
        ("top_k", "action_top_k", (0, MAX_TOP_K), "top-k of the action's tokens (0 = whole vocabulary)"),
    ],
    "image": [
        ("temperature", "image_temperature", (0.0, 2.0), "sampling temperature of imagined image tokens (0 = greedy)"),
        ("top_k", "image_top_k", (0, MAX_TOP_K), "top-k of image tokens (0 = whole codebook)"),
        ("cfg_scale", "cfg_scale", (1.0, 20.0), "classifier-free guidance inside images (1 = off)"),
        ("frames", "imagine_frames", (0, 16), "newest frames imagination sees, encoded afresh from BOS as the imagine "
         "task trains (0 = every history frame)"),
        ("sliding", "imagine_sliding", None, "every later imagined frame also sees only the newest image.frames frames, "
         "real or imagined, encoded afresh (off: it follows the first in its growing context)"),
        ("keep_bias", "image_keep_bias", (0.0, 20.0), "persistence prior: added to the score of the code the "
         "newest frame holds at each cell (0 = off)"),
        ("draft", "draft_image", None, "without guidance (image.cfg_scale 1), draft each cell's code from the "
         "newest frame and check several a pass (the same frames, fewer passes)"),
    ],
    "plan": [
        ("top_p", "plan_top_p", (0.0, 1.0), "probability mass of the bins whose mean decodes each plan value, where "
         "the checkpoint decodes plans by value mean (0 = the most likely bin)"),
        ("draft", "draft_plan", None, "guess waypoint 1's lateral step and yaw from the last plan and check them in "
         "the future-motion masks' pass (the same plan, two passes fewer when the guess holds)"),
    ],
}


def sampling_specs(modalities: Iterable[str], model_defaults: dict[str, Value]) -> list[ParamSpec]:
    """`<modality>.<name>` parameters with the checkpoint's values (`model_defaults`: field -> value) as defaults."""
    specs = []
    for modality in modalities:
        for name, model_field, value_range, description in SAMPLING_FIELDS[modality]:
            default = model_defaults[model_field]
            if value_range is None:  # a switch
                default = bool(default)
            else:
                default = int(default) if isinstance(value_range[0], int) else float(default)
            specs.append(ParamSpec(f"{modality}.{name}", default, description, value_range))
    return specs


def sampling_changes(params: Iterable[Parameter]) -> dict[str, Value]:
    """The model SamplingConfig fields set by a list of parameters (non-sampling ones are skipped)."""
    fields = {f"{m}.{name}": model_field for m, rows in SAMPLING_FIELDS.items() for name, model_field, _, _ in rows}
    return {fields[p.name]: p.value for p in params if p.name in fields}


# The DriveSession's parameters: every camera node declares them; the first node in a process creates the
# session from them, later nodes must agree (one model per process).
SESSION = [
    ParamSpec("model_path", "", "checkpoint folder of the world model ('' = the built-in model)", read_only=True),
    ParamSpec("device", "cpu", "torch device of the model", read_only=True, check=_device),
    ParamSpec("dtype", "auto", "model weights dtype (auto = float32 on cpu, bfloat16 on accelerators)", read_only=True, check=_dtype),
    ParamSpec("prefill_dtype", "auto", "linear layers of multi-token passes (auto = for float32 weights on a CPU, "
              "bfloat16 where it is native, else int8 on AVX2; int8 = int8 weights and activations, down_proj "
              "exact; weights = the weights' dtype, exact)", read_only=True,
              check=_transformer_names("prefill_dtype", "PREFILL_DTYPE_NAMES")),
    ParamSpec("decode_weights", "auto", "weights of decoding passes, under 8 tokens (int8 = int8 copies, 4x fewer "
              "bytes a step; auto = int8 where prefills run in bfloat16; weights = as stored, exact)", read_only=True,
              check=_transformer_names("decode_weights", "DECODE_WEIGHTS_NAMES")),
    ParamSpec("history_frames", 5, "camera frames of context given to the model (incl. the current one)", (1, MAX_HISTORY_FRAMES), read_only=True),
    ParamSpec(
        "history_period", 0.5,
        "minimum seconds between two history frames (the model's frame period; 0 = keep every frame)",
        (0.0, 10.0), read_only=True,
    ),
    ParamSpec(
        "plan_reasoning", True,
        "plan through the description and the action in words (Doe-1's chain); false = straight from the image (several times faster)",
        read_only=True,
    ),
    ParamSpec(
        "num_threads", 0,
        "intra-op CPU threads of the model, process-wide (0 = auto: one per core for a node alone, one less "
        "(at least 1) when several nodes share the process; OMP_NUM_THREADS when set)",
        (0, 256), read_only=True,
    ),
]

CAMERA = [
    ParamSpec("image_topic", "camera/front/image_raw", "camera image topic (its '/compressed' sub-topic is also read)", read_only=True, check=_topic),
    ParamSpec("odom_topic", "odom", "odometry of the ego vehicle, for the history's ego motion", read_only=True, check=_topic),
    ParamSpec("max_rate", 0.0, "most inferences per second (0 = as fast as frames arrive and the model allows)", (0.0, 100.0), read_only=True),
    ParamSpec(
        "fresh_frame_wait", FRESH_FRAME_WAIT_S,
        "longest wait (s) for the camera's next frame instead of one that waited while the model was busy, "
        "taken when it makes outputs fresher on average (0 = always the waiting frame)",
        (0.0, 1.0), read_only=True,
    ),
    ParamSpec("diagnostic_updater.period", 1.0, "seconds between /diagnostics messages", (0.1, 60.0)),
]

PERCEPTION = [
    ParamSpec("description_topic", "doe/description", "output: description of each frame", read_only=True, check=_topic),
    ParamSpec("question_topic", "doe/question", "input: questions about the current scene", read_only=True, check=_topic),
    ParamSpec("answer_topic", "doe/answer", "output: answers to the questions", read_only=True, check=_topic),
]

PLANNER = [
    ParamSpec("plan_topic", "doe/plan", "output: planned waypoints (nav_msgs/Path)", read_only=True, check=_topic),
    ParamSpec("markers_topic", "doe/plan_markers", "output: plan and description markers for RViz/Foxglove", read_only=True, check=_topic),
    ParamSpec("plan_horizon", 6, "waypoints published per plan (0.5 s apart; at most what the model predicts)", (1, MAX_HORIZON)),
    ParamSpec("base_frame_id", "base_link", "frame of the plan (the ego vehicle)", check=_frame_id(empty_ok=False)),
]

PREDICTOR = [
    ParamSpec("imagined_topic", "doe/imagined/image", "output: imagined future camera frames (rgb8)", read_only=True, check=_topic),
    ParamSpec("horizon", 2, "future frames imagined per prediction (0.5 s apart, following the plan)", (1, MAX_HORIZON)),
    ParamSpec("every_n", 1, "predict on every n-th camera frame received", (1, 1000)),
    ParamSpec("camera_frame_id", "", "frame id of imagined frames ('' = the input image's frame id)", check=_frame_id(empty_ok=True)),
]


def declare(node: Node, specs: Iterable[ParamSpec]) -> None:
    """Register the validation callback for `specs`, then declare them (overrides are validated too).

    Raises rclpy's InvalidParameterValueException / InvalidParameterTypeException for a bad override.
    """
    specs = list(specs)
    checks = {s.name: s.check for s in specs if s.check is not None}

    def validate(params: list[Parameter]) -> SetParametersResult:
        for param in params:
            check = checks.get(param.name)
            reason = check(param.value) if check is not None else None
            if reason:
                return SetParametersResult(successful=False, reason=f"{param.name}: {reason}")
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(validate)
    node.declare_parameters("", [(s.name, s.default, s.descriptor()) for s in specs])


def values(node: Node, specs: Iterable[ParamSpec]) -> dict[str, Value]:
    """Current values of `specs` as a dict."""
    return {s.name: node.get_parameter(s.name).value for s in specs}
