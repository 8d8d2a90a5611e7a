"""Episode <-> rosbag2 bag (MCAP, metadata version 9) with the DESIGN.md topic contract, via rosbags only.

`write_episode` writes one `EpisodeData` deterministically: every message is logged at its frame's image
stamp, JSON is key-sorted, and nothing reads the wall clock, so the same episode gives byte-identical
files. `read_episode` reads any bag with a camera topic back into the schema; ground-truth topics are
optional and paired to images by stamp. The topic table lives in `bags/README.md`.
"""

from __future__ import annotations

import json
import math
from bisect import bisect_left
from pathlib import Path

import cv2
import numpy as np
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import CompressionFormat, CompressionMode, Reader, StoragePlugin, Writer
from rosbags.rosbag2.errors import WriterError
from rosbags.typesys import Stores, get_typestore

from doe_ros.data.bagio import open_bag
from doe_ros.data.schema import (
    FRAME_PERIOD_NS,
    PLAN_STEPS,
    QA,
    SCHEMA_VERSION,
    Agent,
    Camera,
    EpisodeData,
    EpisodeMeta,
    Sample,
    dumps,
    ego_motion_between,
    rows_or_none,
)
from doe_ros.errors import UserError
from doe_ros.model.pose import quaternion_yaw, wrap_angle

TOPIC_IMAGE = "/camera/front/image_raw"
TOPIC_IMAGE_COMPRESSED = "/camera/front/image_raw/compressed"
TOPIC_CAMERA_INFO = "/doe/gt/camera_info"
TOPIC_ODOM = "/odom"
TOPIC_DESCRIPTION = "/doe/gt/description"
TOPIC_ACTION = "/doe/gt/action"
TOPIC_PLAN = "/doe/gt/plan"
TOPIC_OBJECTS = "/doe/gt/objects"
TOPIC_QA = "/doe/gt/qa"
TOPIC_FRAME = "/doe/gt/frame"
TOPIC_EPISODE = "/doe/gt/episode"

FRAME_CAMERA = "camera_front"
FRAME_ODOM = "odom"
FRAME_BASE = "base_link"

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
# Odometry further than this from an image stamp is not used for its pose (a gap in the recording).
ODOM_MAX_GAP_NS = FRAME_PERIOD_NS
# Ground-truth messages of other recorders may be stamped a little off the image stamp.
GT_STAMP_TOLERANCE_NS = 1_000_000

_TS = get_typestore(Stores.ROS2_JAZZY)
_T = _TS.types
_ZERO = QosTime(0, 0)
# rosbag2 writes these profiles for a sensor-data publisher, a default publisher and a latched one.
QOS_SENSOR = Qos(QosHistory.KEEP_LAST, 5, QosReliability.BEST_EFFORT, QosDurability.VOLATILE, _ZERO, _ZERO,
                 QosLiveliness.AUTOMATIC, _ZERO, False)
QOS_DEFAULT = Qos(QosHistory.KEEP_LAST, 10, QosReliability.RELIABLE, QosDurability.VOLATILE, _ZERO, _ZERO,
                  QosLiveliness.AUTOMATIC, _ZERO, False)
QOS_LATCHED = Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL, _ZERO, _ZERO,
                  QosLiveliness.AUTOMATIC, _ZERO, False)

# topic -> (type, qos), in the order connections are added (fixed, so files are reproducible).
BAG_TOPICS: dict[str, tuple[str, Qos]] = {
    TOPIC_EPISODE: ("std_msgs/msg/String", QOS_LATCHED),
    TOPIC_CAMERA_INFO: ("sensor_msgs/msg/CameraInfo", QOS_SENSOR),
    TOPIC_IMAGE: (IMAGE_TYPE, QOS_SENSOR),
    TOPIC_ODOM: ("nav_msgs/msg/Odometry", QOS_DEFAULT),
    TOPIC_DESCRIPTION: ("std_msgs/msg/String", QOS_DEFAULT),
    TOPIC_ACTION: ("std_msgs/msg/String", QOS_DEFAULT),
    TOPIC_PLAN: ("nav_msgs/msg/Path", QOS_DEFAULT),
    TOPIC_OBJECTS: ("visualization_msgs/msg/MarkerArray", QOS_DEFAULT),
    TOPIC_QA: ("std_msgs/msg/String", QOS_DEFAULT),
    TOPIC_FRAME: ("std_msgs/msg/String", QOS_DEFAULT),
}


# ----------------------------------------------------------------------------------------- messages


def _time(stamp_ns: int):
    return _T["builtin_interfaces/msg/Time"](sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))


def _stamp_ns(time) -> int:
    return int(time.sec) * 1_000_000_000 + int(time.nanosec)


def _header(stamp_ns: int, frame_id: str):
    return _T["std_msgs/msg/Header"](stamp=_time(stamp_ns), frame_id=frame_id)


def _pose(x: float, y: float, yaw: float, z: float = 0.0):
    quat = _T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))
    return _T["geometry_msgs/msg/Pose"](position=_T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=float(z)),
                                        orientation=quat)


def yaw_of(orientation) -> float:
    """Yaw of a quaternion (rotation about z; roll/pitch ignored, the schema is planar)."""
    q = orientation
    return quaternion_yaw(q.w, q.x, q.y, q.z)


def _vector3(x: float, y: float, z: float):
    return _T["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=float(z))


def _string(text: str):
    return _T["std_msgs/msg/String"](data=text)


def _image_msg(sample: Sample):
    image = np.ascontiguousarray(sample.image, dtype=np.uint8)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"sample image must be (H, W, 3) uint8 RGB, got shape {image.shape}")
    h, w, _ = image.shape
    return _T[IMAGE_TYPE](header=_header(sample.stamp_ns, FRAME_CAMERA), height=h, width=w, encoding="rgb8",
                          is_bigendian=0, step=w * 3, data=image.reshape(-1))


def _camera_info_msg(camera: Camera, stamp_ns: int):
    k = camera.K()
    p = np.zeros((3, 4))
    p[:, :3] = k
    roi = _T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return _T["sensor_msgs/msg/CameraInfo"](
        header=_header(stamp_ns, FRAME_CAMERA), height=camera.height, width=camera.width,
        distortion_model="plumb_bob", d=np.zeros(5), k=k.reshape(-1), r=np.eye(3).reshape(-1), p=p.reshape(-1),
        binning_x=0, binning_y=0, roi=roi,
    )


def _odom_msg(sample: Sample):
    pose = sample.ego_pose
    # Twist is in the child frame (base_link): the ego moves along its heading; yaw rate from the last step.
    yaw_rate = 0.0 if sample.ego_motion is None else float(sample.ego_motion[2]) / (FRAME_PERIOD_NS * 1e-9)
    twist = _T["geometry_msgs/msg/Twist"](linear=_vector3(sample.ego_speed or 0.0, 0.0, 0.0),
                                          angular=_vector3(0.0, 0.0, yaw_rate))
    return _T["nav_msgs/msg/Odometry"](
        header=_header(sample.stamp_ns, FRAME_ODOM), child_frame_id=FRAME_BASE,
        pose=_T["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(*pose), covariance=np.zeros(36)),
        twist=_T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)),
    )


def _plan_msg(sample: Sample):
    # Only valid waypoints are written; waypoint k keeps its place through its stamp (+k * 0.5 s).
    poses = [
        _T["geometry_msgs/msg/PoseStamped"](header=_header(sample.stamp_ns + (k + 1) * FRAME_PERIOD_NS, FRAME_BASE),
                                            pose=_pose(*sample.future_plan[k]))
        for k in range(len(sample.future_plan))
        if sample.future_valid[k]
    ]
    return _T["nav_msgs/msg/Path"](header=_header(sample.stamp_ns, FRAME_BASE), poses=poses)


def _marker(agent: Agent, stamp_ns: int):
    T = _T
    r, g, b = (c / 255.0 for c in agent.color)
    return T["visualization_msgs/msg/Marker"](
        header=_header(stamp_ns, FRAME_BASE), ns=agent.category, id=int(agent.agent_id),
        type=T["visualization_msgs/msg/Marker"].CUBE, action=T["visualization_msgs/msg/Marker"].ADD,
        pose=_pose(agent.x, agent.y, agent.yaw, agent.height / 2.0),
        scale=_vector3(agent.length, agent.width, agent.height),
        color=T["std_msgs/msg/ColorRGBA"](r=float(r), g=float(g), b=float(b), a=1.0),
        # Lifetime of one frame: rviz drops a box that the next frame no longer lists.
        lifetime=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=FRAME_PERIOD_NS),
        frame_locked=False, points=[], colors=[], texture_resource="",
        texture=T[COMPRESSED_TYPE](header=_header(0, ""), format="", data=np.zeros(0, np.uint8)),
        uv_coordinates=[], text="", mesh_resource="",
        mesh_file=T["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8)),
        mesh_use_embedded_materials=False,
    )


def _qa_json(sample: Sample) -> str:
    return dumps({"stamp_ns": sample.stamp_ns, "qa": [
        {"kind": q.kind, "question": q.question, "answer": q.answer, "trajectory": q.trajectory, "label": q.label,
         "probe": q.probe}
        for q in sample.qa
    ]})


def _frame_json(sample: Sample) -> str:
    return dumps({
        "stamp_ns": sample.stamp_ns,
        "frame_index": sample.frame_index,
        "facts": sample.facts,
        "agents": [{"id": a.agent_id, "speed": a.speed, "future": a.future} for a in sample.agents],
    })


def _episode_json(episode: EpisodeData) -> str:
    return dumps({
        "schema_version": SCHEMA_VERSION,
        "frames": len(episode.samples),
        "plan_steps": len(episode.samples[0].future_plan) if episode.samples else PLAN_STEPS,
        "frame_period_ns": FRAME_PERIOD_NS,
        **episode.meta.to_dict(),
    })


# ----------------------------------------------------------------------------------------- writing


def write_episode(episode: EpisodeData, path: str | Path, compress: bool = True) -> Path:
    """Write `episode` as an MCAP bag folder `path` (must not exist); `compress` = zstd MCAP chunks."""
    path = Path(path)
    if path.exists():
        raise UserError(f"bag {str(path)!r} exists already; expected a path that does not exist yet")
    if not episode.samples:
        raise ValueError(f"episode {episode.meta.episode_id!r} has no samples; nothing to write")
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    if compress:
        # Chunk-level zstd inside the MCAP file, as `ros2 bag record --storage-preset-profile zstd_fast`.
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    try:
        with writer:
            conns = {topic: writer.add_connection(topic, msgtype, typestore=_TS, offered_qos_profiles=[qos])
                     for topic, (msgtype, qos) in BAG_TOPICS.items()}

            def put(topic: str, stamp_ns: int, msg) -> None:
                writer.write(conns[topic], stamp_ns, _TS.serialize_cdr(msg, conns[topic].msgtype))

            first = episode.samples[0]
            put(TOPIC_EPISODE, first.stamp_ns, _string(_episode_json(episode)))
            camera = episode.meta.camera
            for sample in episode.samples:
                t = sample.stamp_ns
                if camera is not None:
                    put(TOPIC_CAMERA_INFO, t, _camera_info_msg(camera, t))
                put(TOPIC_IMAGE, t, _image_msg(sample))
                if sample.ego_pose is not None:
                    put(TOPIC_ODOM, t, _odom_msg(sample))
                put(TOPIC_DESCRIPTION, t, _string(sample.description))
                put(TOPIC_ACTION, t, _string(sample.action_text))
                put(TOPIC_PLAN, t, _plan_msg(sample))
                put(TOPIC_OBJECTS, t, _T["visualization_msgs/msg/MarkerArray"](
                    markers=[_marker(a, t) for a in sample.agents]))
                put(TOPIC_QA, t, _string(_qa_json(sample)))
                put(TOPIC_FRAME, t, _string(_frame_json(sample)))
    except WriterError as err:
        raise UserError(f"cannot write bag {str(path)!r}: {err}") from None
    return path


# ----------------------------------------------------------------------------------------- reading


def decode_image(msg, msgtype: str, where: str) -> np.ndarray:
    """A sensor_msgs Image or CompressedImage -> (H, W, 3) uint8 RGB; UserError naming `where` otherwise."""
    if msgtype == COMPRESSED_TYPE:
        bgr = cv2.imdecode(np.asarray(msg.data, dtype=np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise UserError(f"{where}: compressed image ({msg.format!r}) does not decode; expected JPEG or PNG")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}
    n = channels.get(msg.encoding)
    if n is None:
        raise UserError(f"{where}: image encoding {msg.encoding!r} is not supported; "
                        f"expected one of {sorted(channels)}")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if data.size < h * step or step < w * n:
        raise UserError(f"{where}: image data has {data.size} bytes, expected {h}x{step} for {w}x{h} {msg.encoding}")
    pixels = data[: h * step].reshape(h, step)[:, : w * n].reshape(h, w, n)
    if msg.encoding == "rgb8":
        return pixels.copy()
    code = {"bgr8": cv2.COLOR_BGR2RGB, "rgba8": cv2.COLOR_RGBA2RGB, "bgra8": cv2.COLOR_BGRA2RGB,
            "mono8": cv2.COLOR_GRAY2RGB}[msg.encoding]
    return cv2.cvtColor(np.ascontiguousarray(pixels), code)


def _nearest(stamps: list[int], target: int, tolerance: int) -> int | None:
    """Index of the stamp closest to `target` within `tolerance`, or None (stamps sorted)."""
    i = bisect_left(stamps, target)
    best = None
    for j in (i - 1, i):
        if 0 <= j < len(stamps) and abs(stamps[j] - target) <= tolerance:
            if best is None or abs(stamps[j] - target) < abs(stamps[best] - target):
                best = j
    return best


class _Odometry:
    """Odometry samples of a bag, interpolated at image stamps."""

    def __init__(self, stamps: list[int], poses: list[tuple[float, float, float]], speeds: list[float]):
        order = np.argsort(np.asarray(stamps, dtype=np.int64), kind="stable")
        self.stamps = [stamps[i] for i in order]
        self.poses = np.asarray([poses[i] for i in order], dtype=np.float64).reshape(-1, 3)
        self.speeds = np.asarray([speeds[i] for i in order], dtype=np.float64)

    def at(self, stamp: int) -> tuple[np.ndarray | None, float | None]:
        """Pose and speed at `stamp` (linear between neighbours), None where odometry has a gap."""
        if not self.stamps:
            return None, None
        i = bisect_left(self.stamps, stamp)
        if i < len(self.stamps) and self.stamps[i] == stamp:
            return self.poses[i].copy(), float(self.speeds[i])
        if 0 < i < len(self.stamps) and self.stamps[i] - self.stamps[i - 1] <= ODOM_MAX_GAP_NS:
            a, b = self.poses[i - 1], self.poses[i]
            f = (stamp - self.stamps[i - 1]) / (self.stamps[i] - self.stamps[i - 1])
            pose = a + f * np.array([b[0] - a[0], b[1] - a[1], float(wrap_angle(b[2] - a[2]))])
            pose[2] = float(wrap_angle(pose[2]))
            return pose, float(self.speeds[i - 1] + f * (self.speeds[i] - self.speeds[i - 1]))
        j = _nearest(self.stamps, stamp, ODOM_MAX_GAP_NS // 2)
        return (None, None) if j is None else (self.poses[j].copy(), float(self.speeds[j]))


class _ByStamp:
    """One ground-truth topic's messages by stamp: exact, else the nearest within GT_STAMP_TOLERANCE_NS."""

    def __init__(self, items: dict[int, object]):
        self.items = items
        self.keys = sorted(items)  # once per topic, not per image

    def __call__(self, stamp: int):
        if stamp in self.items:
            return self.items[stamp]
        j = _nearest(self.keys, stamp, GT_STAMP_TOLERANCE_NS)
        return None if j is None else self.items[self.keys[j]]


def _camera_topic(reader: Reader, path: Path, camera_topic: str | None) -> str:
    topics = {name: info.msgtype for name, info in reader.topics.items()}
    listing = ", ".join(f"{name} ({msgtype})" for name, msgtype in sorted(topics.items())) or "none"
    if camera_topic is not None:
        if topics.get(camera_topic) not in (IMAGE_TYPE, COMPRESSED_TYPE):
            raise UserError(f"bag {str(path)!r} has no image topic {camera_topic!r}; its topics: {listing}")
        return camera_topic
    for name in (TOPIC_IMAGE, TOPIC_IMAGE_COMPRESSED):
        if topics.get(name) in (IMAGE_TYPE, COMPRESSED_TYPE):
            return name
    images = sorted(n for n, t in topics.items() if t == IMAGE_TYPE) + sorted(
        n for n, t in topics.items() if t == COMPRESSED_TYPE)
    if not images:
        raise UserError(f"bag {str(path)!r} has no camera topic (sensor_msgs/msg/Image or CompressedImage, "
                        f"expected {TOPIC_IMAGE}); its topics: {listing}")
    return images[0]


def read_episode(bag: str | Path, camera_topic: str | None = None) -> EpisodeData:
    """Read a bag into `EpisodeData`: one sample per camera message; gt/odometry topics optional."""
    path = Path(bag)
    with open_bag(path) as reader:
        return _read(reader, path, camera_topic)


def _read(reader: Reader, path: Path, camera_topic: str | None) -> EpisodeData:
    cam_topic = _camera_topic(reader, path, camera_topic)
    wanted = {cam_topic, TOPIC_ODOM, TOPIC_DESCRIPTION, TOPIC_ACTION, TOPIC_PLAN, TOPIC_OBJECTS, TOPIC_QA,
              TOPIC_FRAME, TOPIC_EPISODE, TOPIC_CAMERA_INFO}
    conns = [c for c in reader.connections if c.topic in wanted]
    images: list[tuple[int, np.ndarray]] = []
    odom_stamps: list[int] = []
    odom_poses: list[tuple[float, float, float]] = []
    odom_speeds: list[float] = []
    texts: dict[str, dict[int, object]] = {t: {} for t in (TOPIC_DESCRIPTION, TOPIC_ACTION, TOPIC_PLAN,
                                                           TOPIC_OBJECTS, TOPIC_QA, TOPIC_FRAME)}
    episode_info: dict | None = None
    camera_from_info: Camera | None = None
    for conn, log_ns, raw in reader.messages(connections=conns):
        where = f"bag {str(path)!r} topic {conn.topic}"
        msg = _TS.deserialize_cdr(raw, conn.msgtype)
        if conn.topic == cam_topic:
            images.append((_stamp_ns(msg.header.stamp) or log_ns, decode_image(msg, conn.msgtype, where)))
        elif conn.topic == TOPIC_ODOM and conn.msgtype == "nav_msgs/msg/Odometry":
            p = msg.pose.pose
            odom_stamps.append(_stamp_ns(msg.header.stamp) or log_ns)
            odom_poses.append((p.position.x, p.position.y, yaw_of(p.orientation)))
            odom_speeds.append(math.hypot(msg.twist.twist.linear.x, msg.twist.twist.linear.y))
        elif conn.topic == TOPIC_EPISODE and conn.msgtype == "std_msgs/msg/String":
            episode_info = _loads(msg.data, where)
        elif conn.topic == TOPIC_CAMERA_INFO and conn.msgtype == "sensor_msgs/msg/CameraInfo":
            if camera_from_info is None:
                k = msg.k
                camera_from_info = Camera(int(msg.width), int(msg.height), float(k[0]), float(k[4]), float(k[2]),
                                          float(k[5]))
        elif conn.topic in (TOPIC_QA, TOPIC_FRAME) and conn.msgtype == "std_msgs/msg/String":
            data = _loads(msg.data, where)
            texts[conn.topic][int(data.get("stamp_ns", log_ns))] = data
        elif conn.topic in (TOPIC_DESCRIPTION, TOPIC_ACTION) and conn.msgtype == "std_msgs/msg/String":
            texts[conn.topic][log_ns] = msg.data
        elif conn.topic == TOPIC_PLAN and conn.msgtype == "nav_msgs/msg/Path":
            texts[TOPIC_PLAN][_stamp_ns(msg.header.stamp) or log_ns] = msg
        elif conn.topic == TOPIC_OBJECTS and conn.msgtype == "visualization_msgs/msg/MarkerArray":
            stamp = _stamp_ns(msg.markers[0].header.stamp) if msg.markers else log_ns
            texts[TOPIC_OBJECTS][stamp or log_ns] = msg
    if not images:
        raise UserError(f"bag {str(path)!r}: camera topic {cam_topic} has no messages; expected at least one image")
    images.sort(key=lambda item: item[0])

    if episode_info is not None:
        meta = EpisodeMeta.from_dict(episode_info)
        plan_steps = int(episode_info.get("plan_steps", PLAN_STEPS))
    else:
        name = path.stem if path.is_file() else path.name
        meta = EpisodeMeta(episode_id=name, scenario="", source="rosbag2", camera=camera_from_info)
        plan_steps = PLAN_STEPS
    odometry = _Odometry(odom_stamps, odom_poses, odom_speeds)

    gt = {topic: _ByStamp(items) for topic, items in texts.items()}
    samples: list[Sample] = []
    previous_pose: np.ndarray | None = None
    for index, (stamp, image) in enumerate(images):
        pose, speed = odometry.at(stamp)
        motion = None if pose is None or previous_pose is None else ego_motion_between(previous_pose, pose)
        previous_pose = pose
        plan, valid = _plan_from(gt[TOPIC_PLAN](stamp), stamp, plan_steps)
        frame = gt[TOPIC_FRAME](stamp) or {}
        qa = gt[TOPIC_QA](stamp) or {}
        samples.append(Sample(
            image=image,
            stamp_ns=stamp,
            ego_pose=pose,
            ego_speed=speed,
            ego_motion=motion,
            future_plan=plan,
            future_valid=valid,
            agents=_agents_from(gt[TOPIC_OBJECTS](stamp), frame),
            description=str(gt[TOPIC_DESCRIPTION](stamp) or ""),
            action_text=str(gt[TOPIC_ACTION](stamp) or ""),
            qa=tuple(_qa_from(item) for item in qa.get("qa", [])),
            facts=dict(frame.get("facts") or {}),
            scenario=meta.scenario,
            episode_id=meta.episode_id,
            frame_index=int(frame.get("frame_index", index)),
            camera=meta.camera,
        ))
    return EpisodeData(meta=meta, samples=tuple(samples))


def _loads(text: str, where: str) -> dict:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise UserError(f"{where}: message is not JSON ({err}); expected the object documented in bags/README.md")
    if not isinstance(data, dict):
        raise UserError(f"{where}: message is JSON {type(data).__name__}; expected an object")
    return data


def _plan_from(path_msg, stamp: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
    plan = np.zeros((steps, 3))
    valid = np.zeros(steps, dtype=bool)
    if path_msg is None:
        return plan, valid
    for pose in path_msg.poses:
        k = round((_stamp_ns(pose.header.stamp) - stamp) / FRAME_PERIOD_NS) - 1
        if 0 <= k < steps:
            p = pose.pose
            plan[k] = (p.position.x, p.position.y, yaw_of(p.orientation))
            valid[k] = True
    return plan, valid


def _agents_from(marker_array, frame: dict) -> tuple[Agent, ...]:
    if marker_array is None:
        return ()
    extra = {int(a["id"]): a for a in frame.get("agents", [])}
    cube, add = _T["visualization_msgs/msg/Marker"].CUBE, _T["visualization_msgs/msg/Marker"].ADD
    agents = []
    for m in marker_array.markers:
        if m.type != cube or m.action != add:
            continue
        info = extra.get(int(m.id), {})
        speed = info.get("speed")
        agents.append(Agent(
            agent_id=int(m.id),
            x=float(m.pose.position.x),
            y=float(m.pose.position.y),
            yaw=yaw_of(m.pose.orientation),
            length=float(m.scale.x),
            width=float(m.scale.y),
            height=float(m.scale.z),
            category=m.ns or "car",
            speed=float("nan") if speed is None else float(speed),
            color=(round(m.color.r * 255), round(m.color.g * 255), round(m.color.b * 255)),
            future=rows_or_none(info.get("future"), 3),
        ))
    return tuple(agents)


def _qa_from(item: dict) -> QA:
    return QA(kind=str(item.get("kind", "")), question=str(item.get("question", "")),
              answer=str(item.get("answer", "")), trajectory=rows_or_none(item.get("trajectory"), 2),
              label=item.get("label"), probe=item.get("probe"))


def topic_counts(bag: str | Path) -> dict[str, int]:
    """Messages per topic of a bag (from its index), for reports and tests."""
    with open_bag(bag) as reader:
        return {name: int(info.msgcount) for name, info in sorted(reader.topics.items())}
