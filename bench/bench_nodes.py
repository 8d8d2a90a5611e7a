"""Benchmark the live nodes: `.venv/bin/python bench/bench_nodes.py --duration 60 --json out/bench_nodes.json`.

Runs `--nodes` (default perception, planner and predictor, like `bringup`, one shared model) in one
process, on the executor `run_nodes` gives them (`bringup.make_executor`), against a 30 Hz camera with
10 Hz odometry (published from a second process, as a camera driver would) for `--duration` seconds after
a warm-up, and reports per node the latency (image receipt -> publish) p50/p95, frames
received/processed/dropped, the session's shared-work counters, and the process RSS after warm-up and at
the end. For the planner also what a consumer of /doe/plan sees: from the image's publication (its stamp)
to the plan's arrival in the camera process (`stamp_to_plan_p50_ms` / `_p95_ms`, DDS both ways included). Before the camera starts, the first node's model task is timed alone on the same frames
(`model_alone`: no camera, executor or DDS), so a run's latencies can be set beside what the model costs
on the CPU that day; `model_calls` has the means of the calls in the nodes, with `caller_waiting_pct`, the
share of their time the model thread was off the CPU (with one model thread: waiting for the GIL or a
core), and `host_steal_pct`, the share of the host's CPU time over the measured window that the hypervisor
gave to other guests (/proc/stat): a shared VM's slow phases, apart from the code. The camera repeats the
frames of a bundled bag (`--bag`; random pixels with `--bag ''`). `--model ''` (default) is the shipped built-in
model; `--config tiny|builtin` uses a random-init model of that preset instead.
"""

from __future__ import annotations

import argparse
import json
import queue
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

NS = 1_000_000_000
RSS_EVERY_S = 10.0
SENT_KEPT = 900  # image stamps the camera remembers to time plans by (30 s at 30 Hz)
ALONE_S = 5.0  # seconds of model calls timed alone, after the history filled


def rss_bytes() -> int:
    """Resident set size of this process (Linux /proc)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096


class SyntheticCamera:
    """Publishes rgb8 frames at `rate` Hz and odometry at 10 Hz on a simulated clock, from its own process
    (a camera driver is another process on a vehicle: in the nodes' process it would compete for their GIL).
    It also subscribes to the planner's /doe/plan, whose header carries the image stamp, and times each plan
    from the moment that image was published to the moment the plan arrived back (`plan_latencies`): the
    image stamp -> output latency a consumer of the plan sees, DDS both ways included.
    """

    def __init__(self, rate: float, hw: tuple[int, int], frames: list[np.ndarray] | None, subscribers: int):
        import multiprocessing as mp

        rng = np.random.default_rng(0)
        frames = frames or [rng.integers(0, 256, (*hw, 3), dtype=np.uint8) for _ in range(16)]
        self.image_hw = list(frames[0].shape[:2])
        ctx = mp.get_context("spawn")
        self.ready, self.go, self.stop = ctx.Event(), ctx.Event(), ctx.Event()
        self._published = ctx.Value("l", 0)
        self._plans = ctx.Queue()  # the camera's (arrival, latency) pairs, sent once as it stops
        self._plan_times: list[tuple[float, float]] | None = None
        self.process = ctx.Process(target=_camera_main, daemon=True,
                                   args=(rate, frames, subscribers, self.ready, self.go, self.stop, self._published,
                                         self._plans))

    @property
    def published(self) -> int:
        """Images published so far."""
        return int(self._published.value)

    def plan_latencies(self, start: float, end: float) -> list[float]:
        """Image publish -> plan arrival (s) of the plans that arrived between monotonic `start` and `end`
        (after `close`)."""
        return [lat for t, lat in self._plan_times or [] if start <= t <= end]

    def close(self) -> None:
        self.stop.set()
        self.go.set()
        if self._plan_times is None and self.process.is_alive():
            try:  # drained before the join: a process that put into a queue waits until it is read
                self._plan_times = self._plans.get(timeout=10)
            except queue.Empty:
                self._plan_times = []
        self.process.join(10)
        if self.process.is_alive():
            self.process.kill()


def _camera_main(rate, frames, subscribers, ready, go, stop, published, plans) -> None:
    """The camera process: wait until `subscribers` nodes subscribed (`ready`), start on `go`, publish; time
    the plans that come back (sent on `plans` as it stops)."""
    import rclpy
    from nav_msgs.msg import Odometry
    from nav_msgs.msg import Path as PathMsg
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import Image

    from doe_ros.ros.camera_node import CAMERA_QOS, OUTPUT_QOS
    from doe_ros.ros.convert import ns_to_time, time_to_ns
    from doe_ros.ros.image_conv import rgb_to_image

    context = Context()
    rclpy.init(context=context)
    node = Node("bench_camera", context=context)
    image_pub = node.create_publisher(Image, "/camera/front/image_raw", CAMERA_QOS)
    odom_pub = node.create_publisher(Odometry, "/odom", OUTPUT_QOS)
    sent: dict[int, float] = {}  # image stamp -> when it was published (monotonic, the newest SENT_KEPT)
    arrivals: list[tuple[float, float]] = []

    def on_plan(msg) -> None:
        now = time.monotonic()
        t = sent.get(time_to_ns(msg.header.stamp))
        if t is not None:
            arrivals.append((now, now - t))

    node.create_subscription(PathMsg, "/doe/plan", on_plan, OUTPUT_QOS)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        while image_pub.get_subscription_count() < subscribers and not stop.is_set():
            time.sleep(0.05)
        ready.set()
        go.wait()
        start = time.monotonic()
        i = 0
        per_odom = max(1, round(rate / 10.0))
        while not stop.is_set():
            stamp = 1000 * NS + int(i * NS / rate)
            if i % per_odom == 0:
                odom = Odometry()
                odom.header.stamp = ns_to_time(stamp)
                odom.header.frame_id = "odom"
                odom.child_frame_id = "base_link"
                odom.pose.pose.position.x = float(5.0 * (stamp - 1000 * NS) / NS)
                odom.pose.pose.orientation.w = 1.0
                odom_pub.publish(odom)
            image = rgb_to_image(frames[i % len(frames)], ns_to_time(stamp), "camera_front")
            sent[stamp] = time.monotonic()  # before publishing: a plan can arrive before publish() returns
            image_pub.publish(image)
            if len(sent) > SENT_KEPT:
                del sent[next(iter(sent))]
            published.value += 1
            i += 1
            while not stop.is_set() and (left := start + i / rate - time.monotonic()) > 0:
                executor.spin_once(timeout_sec=left)  # plans come back between frames
    finally:
        plans.put(arrivals)
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def make_model(config_name: str, folder: Path) -> Path:
    """A random-init model of the named DoeConfig preset, saved like a checkpoint."""
    from doe_ros.model.config import DoeConfig
    from doe_ros.model.world_model import DoeWorldModel

    config = getattr(DoeConfig, config_name)()
    return DoeWorldModel.random_init(config, seed=0).save_pretrained(folder / config_name)


def bag_frames(bag: Path) -> list[np.ndarray]:
    """The RGB camera frames of a bag written by the project (doe-ros world)."""
    from doe_ros.data.bag import read_episode

    return [np.asarray(s.image) for s in read_episode(bag).samples]


NODE_NAMES = ("perception", "planner", "predictor")
CALL_KEYS = ("vq_ms", "context_ms", "task_ms", "total_ms", "caller_cpu_ms", "tokens_encoded", "tokens_reused",
             "tokens_prompt", "tokens_generated", "passes", "frames_encoded", "frames_restored")


def model_alone(model, frames: list[np.ndarray], task: str, plan_reasoning: bool, history: int, horizon: int,
                seconds: float = ALONE_S) -> dict:
    """`task` (plan, describe or imagine) timed on the model alone, one new 2 Hz history frame per call at
    5 m/s straight, for `seconds` after the history filled; the model's stream is reset after."""
    from doe_ros.model.frame import Frame

    step = np.array([2.5, 0.0, 0.0])
    actions = np.cumsum(np.tile(step, (horizon, 1)), axis=0)  # imagine: straight on at the same speed
    window: list = []
    rows: list[tuple[float, float, float, float]] = []
    deadline = None
    i = 0
    while deadline is None or time.monotonic() < deadline or len(rows) < 3:
        frame = Frame(frames[i % len(frames)], (i + 1) * NS // 2, step.copy() if i else None)
        window = [*window, frame][-history:]
        t0 = time.perf_counter()
        if task == "plan":
            model.plan(window, reason=plan_reasoning)
        elif task == "describe":
            model.describe(window)
        else:
            model.imagine(window, actions)
        ms = (time.perf_counter() - t0) * 1e3
        s = model.last_stats
        if i >= history:  # the history is full: one new frame per call, as in the nodes' steady state
            rows.append((ms, s.vq_ms, s.context_ms - s.vq_ms, s.task_ms))
        elif i == history - 1:
            deadline = time.monotonic() + seconds
        i += 1
    model.reset()
    a = np.array(rows)
    p50 = np.median(a, axis=0)
    return {"task": task, "calls": len(rows), "p50_ms": round(float(p50[0]), 1),
            "p95_ms": round(float(np.percentile(a[:, 0], 95)), 1), "vq_ms_p50": round(float(p50[1]), 1),
            "prefill_ms_p50": round(float(p50[2]), 1), "task_ms_p50": round(float(p50[3]), 1)}


def model_call_means(before: dict, after: dict) -> dict:
    """Per model call over the measured window (all tasks): where the time goes (VQ encoding, context
    prefill, the task at the tip) and how many tokens each call encoded, reused and generated."""
    calls = after.get("calls", 0) - before.get("calls", 0)
    means = {k: round((after.get(k, 0) - before.get(k, 0)) / calls, 1) if calls else None for k in CALL_KEYS}
    # with one model thread: the share of a call's time its thread was off the CPU (waiting for the GIL
    # held by the executor's Python, or for a core); with more threads also their joins
    wall = after.get("total_ms", 0) - before.get("total_ms", 0)
    cpu = after.get("caller_cpu_ms", 0) - before.get("caller_cpu_ms", 0)
    waiting = round(100.0 * (1.0 - cpu / wall), 1) if wall > 0 else None
    return {"calls": calls, **means, "caller_waiting_pct": waiting}


def run(model: Path, duration: float, warmup: float, rate: float, history: int, horizon: int,
        hw: tuple[int, int], frames: list[np.ndarray] | None = None, node_names: tuple[str, ...] = NODE_NAMES,
        plan_reasoning: bool = True, threads: int = 0, prefill_dtype: str = "auto", decode_weights: str = "auto",
        fresh_frame_wait: float | None = None, draft_text: bool = True, draft_image: bool = True) -> dict:
    """The benchmark itself; returns the JSON report."""
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from doe_ros.model.bench import cpu_times, host_info, steal_pct
    from doe_ros.ros.bringup import NODE_CLASSES, create_nodes, make_executor
    from doe_ros.ros.env import SpinThread

    context = Context()
    rclpy.init(context=context)
    classes = tuple(c for name, c in zip(NODE_NAMES, NODE_CLASSES) if name in node_names)  # bringup's order
    executor = make_executor(len(classes), context)  # what run_nodes spins them on
    nodes = []
    camera = None

    spinner = SpinThread(executor, "bench-spin")  # stops spinning before the executor shuts down (rclpy#968)
    wait = threading.Event()
    try:
        t_load = time.monotonic()
        nodes = create_nodes(context=context, classes=classes, parameter_overrides=[
            Parameter("model_path", value=str(model)), Parameter("history_frames", value=int(history)),
            Parameter("horizon", value=int(horizon)), Parameter("plan_reasoning", value=bool(plan_reasoning)),
            Parameter("num_threads", value=int(threads)), Parameter("prefill_dtype", value=prefill_dtype),
            Parameter("decode_weights", value=decode_weights), Parameter("text.draft", value=bool(draft_text)),
            Parameter("image.draft", value=bool(draft_image)),
            *([] if fresh_frame_wait is None else [Parameter("fresh_frame_wait", value=float(fresh_frame_wait))])])
        load_s = time.monotonic() - t_load
        session = nodes[0].session
        task = "plan" if "planner" in node_names else "describe" if "perception" in node_names else "imagine"
        rng = np.random.default_rng(0)
        # on the session's model thread, where the nodes' calls run too (DriveSession.run)
        alone = session.run(model_alone, session.model, frames or [rng.integers(0, 256, (*hw, 3), dtype=np.uint8)],
                            task, plan_reasoning, session.history_frames, horizon)
        for node in nodes:
            executor.add_node(node)
        spinner.start()
        camera = SyntheticCamera(rate, hw, frames, len(nodes))
        camera.process.start()
        if not camera.ready.wait(60):
            raise RuntimeError("the camera process did not see the nodes' subscriptions within 60 s")
        camera.go.set()
        while not all(n.counters.snapshot()["processed"] >= history for n in nodes):
            wait.wait(0.1)  # warm-up: the history is full and every code path ran
        wait.wait(warmup)
        for node in nodes:  # measure the steady state only
            node.latency.reset()
        before = {n.get_name(): n.counters.snapshot() for n in nodes}
        model = nodes[0].session.model
        totals0 = dict(model.totals)
        rss0 = rss_bytes()
        cpu0 = cpu_times()
        t0 = time.monotonic()
        published0 = camera.published
        rss_trace = []  # (s, MiB) every RSS_EVERY_S: a leak grows steadily, warm-up growth levels off
        while (now := time.monotonic() - t0) < duration:
            rss_trace.append([round(now, 1), round(rss_bytes() / 2**20, 1)])
            wait.wait(min(RSS_EVERY_S, duration - now))
        rss1 = rss_bytes()
        steal = steal_pct(cpu0, cpu_times())
        elapsed = time.monotonic() - t0
        published = camera.published - published0
        camera.close()
        plan_times = camera.plan_latencies(t0, t0 + elapsed)
        forms = nodes[0].session.numerics
        report = {
            "model": nodes[0].session.model_name, "model_load_s": round(load_s, 2), "duration_s": round(elapsed, 1),
            "camera_hz": rate, "image_hw": camera.image_hw,
            "camera_source": "bag" if frames else "random pixels", "plan_reasoning": plan_reasoning,
            "history_frames": nodes[0].session.history_frames,
            "predictor_horizon": horizon, "published_frames": published,
            "rss_mib_after_warmup": round(rss0 / 2**20, 1), "rss_mib_end": round(rss1 / 2**20, 1),
            "rss_growth_pct": round(100.0 * (rss1 - rss0) / rss0, 2), "rss_mib_trace": rss_trace,
            "host": host_info(), "host_steal_pct": steal,
            "num_threads": int(threads), "model_threads": nodes[0].session.threads,
            "prefill_dtype": prefill_dtype, "decode_weights": decode_weights,
            # what `auto` chose on this CPU, in the parameters' names ('weights': the weights as loaded)
            "prefill_form": forms["prefill_dtype"], "decode_form": forms["decode_weights"],
            "fresh_frame_wait": nodes[0].get_parameter("fresh_frame_wait").value,
            "draft_text": model.config.sampling.draft_text, "draft_image": model.config.sampling.draft_image,
            "nodes": {},
            "session": nodes[0].session.snapshot(),
            "model_calls": model_call_means(totals0, dict(model.totals)), "model_alone": alone,
        }
        for node in nodes:
            c, b = node.counters.snapshot(), before[node.get_name()]
            lat = node.latency.percentiles()
            report["nodes"][node.get_name()] = {
                "latency_p50_ms": round(lat[0] * 1e3, 1) if lat else None,
                "latency_p95_ms": round(lat[1] * 1e3, 1) if lat else None,
                "received": c["received"] - b["received"], "processed": c["processed"] - b["processed"],
                "dropped": c["dropped"] - b["dropped"], "rejected": c["rejected"] - b["rejected"],
                "errors": c["errors"] - b["errors"],
                "outputs_per_s": round((c["processed"] - b["processed"]) / elapsed, 3),
            }
        if plan_times:  # what a consumer of /doe/plan sees: image stamp (its publication) -> the plan's arrival
            report["nodes"]["planner"].update(
                stamp_to_plan_p50_ms=round(float(np.percentile(plan_times, 50)) * 1e3, 1),
                stamp_to_plan_p95_ms=round(float(np.percentile(plan_times, 95)) * 1e3, 1),
                plans_timed=len(plan_times))
        return report
    finally:
        spinner.stop()
        for node in nodes:
            node.destroy_node()
        if camera is not None:
            camera.close()
        rclpy.try_shutdown(context=context)


def main(argv: list[str] | None = None) -> int:
    """Parse flags, run, print and optionally save the JSON report."""
    from doe_ros.model.transformer import DECODE_WEIGHTS_NAMES, PREFILL_DTYPE_NAMES

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, help="checkpoint folder (default: the shipped built-in model)")
    p.add_argument("--config", choices=["tiny", "builtin"], help="use a random-init model of this preset instead")
    p.add_argument("--bag", default="bags/highway_000007",
                   help="camera frames from this bag (relative: among the package's bundled files; '' = random pixels)")
    p.add_argument("--nodes", default=",".join(NODE_NAMES), help="comma-separated nodes to run in the process")
    p.add_argument("--plan-reasoning", choices=["true", "false"], default="true",
                   help="the plan_reasoning parameter (false: plan straight from the image)")
    p.add_argument("--duration", type=float, default=60.0, help="measured seconds after warm-up")
    p.add_argument("--warmup", type=float, default=5.0, help="seconds after the history first filled")
    p.add_argument("--rate", type=float, default=30.0, help="camera Hz")
    p.add_argument("--history", type=int, default=5, help="history_frames parameter")
    p.add_argument("--horizon", type=int, default=2, help="predictor horizon")
    p.add_argument("--size", type=int, nargs=2, default=[360, 640], metavar=("H", "W"),
                   help="camera image size of random pixels (a bag keeps its own)")
    p.add_argument("--threads", type=int, default=0,
                   help="num_threads parameter: torch CPU threads of the process (0: the nodes' auto count)")
    p.add_argument("--prefill-dtype", default="auto", choices=PREFILL_DTYPE_NAMES,
                   help="prefill_dtype parameter (auto: bf16 matmuls in prefills on a CPU with native bf16, "
                        "else int8 ones on AVX2; int8: int8 matmuls; weights: exact)")
    p.add_argument("--decode-weights", default="auto", choices=DECODE_WEIGHTS_NAMES,
                   help="decode_weights parameter (auto: int8 copies for one-token passes where prefills run in bf16)")
    p.add_argument("--fresh-frame-wait", type=float,
                   help="fresh_frame_wait parameter (s; 0: always run on the frame that waited; default: the node's)")
    p.add_argument("--draft-text", choices=["true", "false"], default="true",
                   help="text.draft parameter (false: one pass per text token)")
    p.add_argument("--draft-image", choices=["true", "false"], default="true",
                   help="image.draft parameter (false: one pass per imagined code)")
    p.add_argument("--json", type=Path, help="write the report here")
    a = p.parse_args(argv)
    from doe_ros.resources import find_resource
    from doe_ros.ros.session import resolve_model_path

    names = tuple(n.strip() for n in a.nodes.split(",") if n.strip())
    if not names or set(names) - set(NODE_NAMES):
        p.error(f"--nodes {a.nodes!r}: expected a comma-separated subset of {','.join(NODE_NAMES)}")
    frames = None
    if a.bag:
        bag = Path(a.bag) if Path(a.bag).exists() else find_resource(a.bag)
        if bag is None:
            p.error(f"--bag {a.bag!r}: no such bag here or among the bundled files")
        frames = bag_frames(bag)
    with tempfile.TemporaryDirectory() as tmp:
        model = make_model(a.config, Path(tmp)) if a.config else (a.model or resolve_model_path(""))
        report = run(model, a.duration, a.warmup, a.rate, a.history, a.horizon, tuple(a.size), frames, names,
                     a.plan_reasoning == "true", a.threads, a.prefill_dtype, a.decode_weights,
                     a.fresh_frame_wait, a.draft_text == "true", a.draft_image == "true")
    text = json.dumps(report, indent=2)
    print(text)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
