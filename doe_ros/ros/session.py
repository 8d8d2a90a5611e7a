"""DriveSession: the one world model of a process, the rolling camera history and per-frame results.

Nodes in one process share a session (`DriveSession.get_or_create(config)`), so each camera frame is
turned into a `Frame` once, its description is generated once (the planner reuses what perception
generated, or generates it first itself), its plan once (the predictor imagines along the planner's
plan) - whichever node asks first computes, the others wait on the model lock and read the cache.
A node alone computes what it needs. The model itself runs on one thread of the session
(`DriveSession.run`), whichever node asks, so the process keeps one OpenMP worker pool. Ego motion for the
history comes from odometry between frame stamps when odometry arrives, else from the session's own
executed plan (its first waypoint).

No rclpy here: nodes convert messages and call this class.
"""

from __future__ import annotations

import functools
import math
import os
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from doe_ros.errors import UserError
from doe_ros.model.frame import Frame
from doe_ros.model.pose import relative_pose

NS_PER_S = 1_000_000_000
# A frame counts as a new history frame when at least this fraction of history_period has passed
# since the previous one (camera jitter must not halve a 2 Hz history).
KEYFRAME_TOLERANCE = 0.9
# A stamp this far before the newest history frame starts a new stream (a bag played again): the history
# restarts. Nearer than that it is a late frame and keeps the history.
STREAM_RESTART_S = 1.0
# A node about to start on a new frame joins a frame another node of the process is working on right now
# (however old: it is at most one inference old), or one finished at most this much older: the work is
# shared, and its output comes sooner and no staler than a fresh frame's would (that one would wait for
# the model lock, then be computed from scratch).
SHARE_WINDOW_S = 1.0
MAX_ENTRIES = 16  # per-frame results kept for nodes lagging behind the newest frame
ODOM_BUFFER = 4096  # odometry samples kept (40 s at 100 Hz)
ODOM_MAX_GAP_S = 0.25  # farthest an odometry sample may be from a frame stamp to be used for it
ODOM_EXTRAPOLATE_S = 0.12  # a frame up to this much newer than the newest odometry sample takes its pose from
# the last two samples' velocity, so a 10 Hz odometry never delays a 30 Hz camera frame
ODOM_WAIT_S = 0.2  # how long a newer frame waits for odometry at its stamp when odometry is flowing (a loaded
# machine can deliver the odometry of a frame tens of ms after its image)
ODOM_ACTIVE_S = 2.0  # odometry counts as flowing when a sample arrived this recently (monotonic)
MODEL_THREAD = "doe_model"  # the name of the session's model thread (see DriveSession.run)
DTYPES = {"auto": None, "float32": "float32", "bfloat16": "bfloat16", "float16": "float16"}


@dataclass(frozen=True)
class SessionConfig:
    """What a session is created from (the nodes' read-only parameters)."""

    model_path: str = ""
    device: str = "cpu"
    dtype: str = "auto"
    prefill_dtype: str = "auto"
    decode_weights: str = "auto"
    history_frames: int = 5
    history_period: float = 0.5
    plan_reasoning: bool = True         # plan via description + action in words (Doe-1), else from the image
    num_threads: int = 0                # torch intra-op threads for the process (0: auto_threads())

    @classmethod
    def from_params(cls, params: dict[str, Any]) -> SessionConfig:
        """From a node's parameter dict (extra keys are ignored)."""
        return cls(**{f.name: params[f.name] for f in fields(cls) if f.name in params})


def auto_threads(default: int, nodes: int, env: dict[str, str] | None = None) -> int:
    """The model's intra-op threads for `num_threads` 0, for a session shared by `nodes` nodes: torch's
    `default` (one per core) for a node alone; one less, at least 1, when several nodes share the process
    (bringup); `default` itself whenever OMP_NUM_THREADS is set (the user chose).

    A node alone spins on a SingleThreadedExecutor (bringup.make_executor), whose Python leaves the model
    thread the GIL: on 2 cores with a 30 Hz camera the direct planner answered in p50 111-134 / p95 148-164 ms
    with 2 threads vs 171-173 / 191-205 ms with 1 (interleaved `doe-ros bench nodes` runs). bringup's nodes
    spin on a MultiThreadedExecutor, which kept a model thread waiting for the GIL for 26-33% of a call at 2
    threads (p95 256-435 ms), and their workers take turns with each other: `make demo` took 246 s with 1
    thread vs 272 and 324 s with 2."""
    env = os.environ if env is None else env
    if nodes <= 1 or env.get("OMP_NUM_THREADS"):
        return default
    return max(1, default - 1)


@functools.cache
def _torch_default_threads() -> int:
    """torch's intra-op thread count (one per core, OMP_NUM_THREADS when set) when the first session of the
    process asks, before any session set its own (a later session in the process, e.g. in tests, must not
    inherit an explicit count of an earlier one)."""
    import torch

    return torch.get_num_threads()


def builtin_model_candidates() -> list[Path]:
    """Where the built-in model is looked for: the checkout's models/, then the install's share folder."""
    from doe_ros.resources import share_dirs

    return [base / "models" / "doe_builtin" for base in share_dirs()]


def resolve_model_path(model_path: str, builtin: list[Path] | None = None) -> Path:
    """The checkpoint folder for a `model_path` parameter ('' = the first existing `builtin` candidate,
    default `builtin_model_candidates()`); UserError if absent."""
    if model_path:
        path = Path(model_path).expanduser()
        if not path.exists():
            raise UserError(f"model checkpoint {str(path)!r} does not exist; expected a folder with config.json and weights")
        if not path.is_dir():
            raise UserError(f"model checkpoint {str(path)!r} is not a folder; expected a folder with config.json and weights")
        return path
    candidates = builtin_model_candidates() if builtin is None else builtin
    for candidate in candidates:
        if candidate.is_dir():
            return candidate
    tried = ", ".join(repr(str(c)) for c in candidates)
    raise UserError(f"no model_path given and the built-in model is not installed (looked in {tried}); "
                    "pass -p model_path:=<checkpoint folder>")


def load_model(path: Path, device: str, dtype: str, prefill_dtype: str = "auto", decode_weights: str = "auto") -> Any:
    """DoeWorldModel.from_pretrained with one UserError naming the folder for any failure."""
    import torch

    from doe_ros.model.world_model import DoeWorldModel

    torch_dtype = None if DTYPES[dtype] is None else getattr(torch, DTYPES[dtype])
    try:
        return DoeWorldModel.from_pretrained(str(path), device=device, dtype=torch_dtype,
                                             prefill_dtype=prefill_dtype, decode_weights=decode_weights)
    except UserError as err:
        message = str(err)
        raise UserError(message if str(path) in message else f"cannot load model checkpoint {str(path)!r}: {message}") from None
    except Exception as err:  # a corrupt checkpoint fails in json, safetensors or torch: all mean "bad folder"
        raise UserError(f"cannot load model checkpoint {str(path)!r}: {type(err).__name__}: {err}") from None


class OdometryBuffer:
    """Recent planar odometry poses; `pose_at(stamp)` interpolates between the two samples around it."""

    def __init__(self, size: int = ODOM_BUFFER):
        self._stamps: deque[int] = deque(maxlen=size)
        self._poses: deque[tuple[float, float, float]] = deque(maxlen=size)
        self.last_arrival = -math.inf  # monotonic seconds

    def add(self, stamp_ns: int, x: float, y: float, yaw: float) -> bool:
        """Append a sample; older-or-equal stamps (the same odometry seen by another node) are ignored."""
        if self._stamps and stamp_ns <= self._stamps[-1]:
            return False
        self._stamps.append(int(stamp_ns))
        self._poses.append((float(x), float(y), float(yaw)))
        self.last_arrival = time.monotonic()
        return True

    @property
    def latest_stamp(self) -> int | None:
        """Stamp of the newest sample."""
        return self._stamps[-1] if self._stamps else None

    def pose_at(self, stamp_ns: int) -> tuple[float, float, float] | None:
        """Pose at `stamp_ns`: interpolated between the samples around it; after the newest sample (by at
        most ODOM_EXTRAPOLATE_S) extrapolated at the last two samples' velocity; else the nearest sample
        within ODOM_MAX_GAP_S; None when there is none."""
        if not self._stamps:
            return None
        stamps = np.fromiter(self._stamps, dtype=np.int64, count=len(self._stamps))
        i = int(np.searchsorted(stamps, stamp_ns))
        gap = ODOM_MAX_GAP_S * NS_PER_S
        if i < len(stamps) and stamps[i] == stamp_ns:
            return self._poses[i]
        if 0 < i < len(stamps):
            t0, t1 = stamps[i - 1], stamps[i]
            if t1 - t0 > 2 * gap:
                return None
            return self._blend(i, (stamp_ns - t0) / (t1 - t0))
        n = len(stamps)
        if i == n >= 2 and stamp_ns - stamps[-1] <= ODOM_EXTRAPOLATE_S * NS_PER_S:
            t0, t1 = stamps[-2], stamps[-1]
            if t1 - t0 <= 2 * gap:
                return self._blend(n - 1, (stamp_ns - t0) / (t1 - t0))  # > 1: beyond the newest sample
        nearest = 0 if i == 0 else n - 1
        return self._poses[nearest] if abs(int(stamps[nearest]) - stamp_ns) <= gap else None

    def _blend(self, j: int, a: float) -> tuple[float, float, float]:
        """Pose a of the way from sample j-1 to sample j (a > 1 extrapolates), yaw along the short way."""
        (x0, y0, th0), (x1, y1, th1) = self._poses[j - 1], self._poses[j]
        dth = math.atan2(math.sin(th1 - th0), math.cos(th1 - th0))
        return x0 + a * (x1 - x0), y0 + a * (y1 - y0), th0 + a * dth


@dataclass
class _Entry:
    """One camera frame and what was computed for it."""

    stamp_ns: int
    image: np.ndarray
    received: float = 0.0  # monotonic seconds when the first node received the message
    workers: int = 0  # nodes working on this frame right now
    frame: Frame | None = None  # built (ego motion resolved) when first needed
    description: str | None = None
    plan: np.ndarray | None = None
    imagined: dict[bytes, list[np.ndarray]] = field(default_factory=dict)


@dataclass
class SessionStats:
    """Model calls vs cache hits per task: how much work the nodes of a process shared."""

    frames: int = 0
    shared_frames: int = 0  # a node joined a frame another node was working on
    describe_calls: int = 0
    describe_hits: int = 0
    plan_calls: int = 0
    plan_hits: int = 0
    imagine_calls: int = 0
    imagine_hits: int = 0
    answer_calls: int = 0
    motion_odom: int = 0
    motion_plan: int = 0
    motion_none: int = 0


class DriveSession:
    """The process-wide world model + camera history; thread-safe (one lock around the model)."""

    _instance: DriveSession | None = None
    _instance_lock = threading.Lock()

    def __init__(self, config: SessionConfig):
        self.config = config
        self._users = 0
        self.model_path = resolve_model_path(config.model_path)
        # Every model call runs on this one thread, the load included (see `run`); its ident is set when the
        # thread starts (the executor starts it on the first submit)
        self._model_ident: int | None = None
        self._model_thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix=MODEL_THREAD,
                                                initializer=self._mark_model_thread)
        try:
            self.model = self.run(load_model, self.model_path, config.device, config.dtype, config.prefill_dtype,
                                  config.decode_weights)
        except BaseException:
            self._model_thread.shutdown(wait=False)
            raise
        self.model_name = self.model_path.name
        self.device = config.device
        self.numerics = self.model.numerics()  # the weight forms "auto" chose here, for diagnostics and logs
        # The model keeps at most its own history_frames of context; more would be encoded for nothing.
        self.history_frames = min(config.history_frames, int(self.model.config.history_frames))
        self.plan_dt_s = float(self.model.config.step_s)
        self.stats = SessionStats()
        self._model_lock = threading.RLock()  # describe() runs inside plan()
        self._config_lock = threading.Lock()  # read-modify-write of the model's config (set_sampling)
        self._state = threading.Condition()  # guards entries, history and odometry
        self._entries: OrderedDict[int, _Entry] = OrderedDict()
        self._history: deque[_Entry] = deque(maxlen=2 * self.history_frames)
        self._odom = OdometryBuffer()

    # --- lifetime --------------------------------------------------------------------------------

    @classmethod
    def get_or_create(cls, config: SessionConfig) -> DriveSession:
        """The process's session: created (model loaded) on first use, shared after; counts users.

        A second config that differs from the first is a UserError: one model per process.
        """
        with cls._instance_lock:
            session = cls._instance
            if session is None:
                session = cls._instance = cls(config)
            elif session.config != config:
                diff = [f"{f.name}={getattr(config, f.name)!r} (session has {getattr(session.config, f.name)!r})"
                        for f in fields(config) if getattr(config, f.name) != getattr(session.config, f.name)]
                raise UserError("a DriveSession with other parameters already runs in this process: " + ", ".join(diff))
            session._users += 1
            return session

    def release(self) -> None:
        """One user is done; the last one frees the model (and its thread) so a later get_or_create loads afresh."""
        with DriveSession._instance_lock:
            self._users -= 1
            if self._users <= 0 and DriveSession._instance is self:
                DriveSession._instance = None
                self._model_thread.shutdown(wait=False)

    def run(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        """`fn(*args, **kwargs)` on the session's model thread, with the session's torch threads; its result
        (or its exception). Every model call of the session goes through here.

        Why one thread: OpenMP gives each thread that runs a parallel region its own pool of worker threads,
        kept while that thread lives. Once the pools of a process hold more threads than there are cores,
        libgomp's workers stop spinning between regions and sleep at once (its "throttled" spin count), and
        each of the hundreds of small regions of a model call then waits for a wake-up. On 2 cores a model
        loaded in the main thread and run in a node's worker made two pools: the direct plan took p50
        115-126 ms instead of 87-106 ms with one pool (a second, idle pool made the difference; interleaved
        runs of the same 40 calls). A call from the model thread itself runs inline.
        """
        if threading.get_ident() == self._model_ident:
            return fn(*args, **kwargs)
        return self._model_thread.submit(self._on_model_thread, fn, args, kwargs).result()

    def _mark_model_thread(self) -> None:
        self._model_ident = threading.get_ident()

    def _on_model_thread(self, fn: Callable[..., Any], args: tuple, kwargs: dict) -> Any:
        self.use_threads()  # per call: the auto count follows the nodes that joined the session
        return fn(*args, **kwargs)

    # --- inputs ----------------------------------------------------------------------------------

    def add_odometry(self, stamp_ns: int, x: float, y: float, yaw: float) -> None:
        """One odometry pose (odom frame); duplicates from other nodes of the process are ignored."""
        with self._state:
            if self._odom.add(stamp_ns, x, y, yaw):
                self._state.notify_all()

    def shared_frame(self, stamp_ns: int, newer_than: int | None) -> int | None:
        """The newest frame already in the session that a node taking frame `stamp_ns` should work on instead.

        Candidates are older than `stamp_ns`, newer than `newer_than` (the node's last frame), and either
        being worked on (see `working_on`) or at most SHARE_WINDOW_S older; None when there is none (the
        node then observes its own frame).
        """
        with self._state:
            for key, entry in reversed(self._entries.items()):
                if key == stamp_ns:
                    return None  # already in the session: just use it
                recent = stamp_ns - key <= SHARE_WINDOW_S * NS_PER_S
                if key < stamp_ns and (entry.workers > 0 or recent) and (newer_than is None or key > newer_than):
                    return key
            return None

    @contextmanager
    def working_on(self, key: int) -> Iterator[None]:
        """Mark frame `key` as being worked on by a node (other nodes may then join it)."""
        entry = self._entry(key)
        with self._state:
            entry.workers += 1
        try:
            yield
        finally:
            with self._state:
                entry.workers -= 1

    def has_frame(self, stamp_ns: int) -> bool:
        """Whether frame `stamp_ns` is already in the session (another node of the process observed it)."""
        with self._state:
            return stamp_ns in self._entries

    def count_shared(self) -> None:
        """A node joined another node's frame (see shared_frame)."""
        self._count("shared_frames")

    def received_at(self, key: int) -> float:
        """Monotonic time the first node of the process received frame `key`."""
        return self._entry(key).received

    def observe(self, image: np.ndarray, stamp_ns: int, received: float | None = None) -> int:
        """Register a camera frame (HxWx3 uint8 RGB) received at monotonic `received`; returns its key (the
        stamp). Idempotent per stamp."""
        with self._state:
            if stamp_ns in self._entries:
                self._entries.move_to_end(stamp_ns)
                return stamp_ns
            last = self._history[-1].stamp_ns if self._history else None
            if last is not None and last - stamp_ns > STREAM_RESTART_S * NS_PER_S:
                self._history.clear()
                last = None
            min_gap = self.config.history_period * KEYFRAME_TOLERANCE * NS_PER_S
            keyframe = last is None or stamp_ns - last >= min_gap
            entry = _Entry(stamp_ns=stamp_ns, image=image, received=time.monotonic() if received is None else received)
            self._entries[stamp_ns] = entry
            while len(self._entries) > MAX_ENTRIES:
                self._entries.popitem(last=False)
            if keyframe:
                self._history.append(entry)
            self.stats.frames += 1
            return stamp_ns

    # --- model tasks -----------------------------------------------------------------------------

    def known_description(self, key: int) -> str | None:
        """The description of frame `key` if some node already had it generated, else None (never generates)."""
        return self._entry(key).description

    def describe(self, key: int) -> str:
        """The description of frame `key` (generated once per frame, shared by every node)."""
        entry = self._entry(key)
        if entry.description is not None:
            self._count("describe_hits")
            return entry.description
        with self._model_lock:
            if entry.description is None:
                entry.description = self.run(self.model.describe, self._frames(entry))
                self._count("describe_calls")
            else:
                self._count("describe_hits")
        return entry.description

    def plan(self, key: int) -> np.ndarray:
        """(p, 3) waypoints of frame `key`. With `plan_reasoning` the frame's description is generated
        first (or reused) and the plan follows it and the action in words; without, it is planned
        straight from the image."""
        entry = self._entry(key)
        if entry.plan is not None:
            self._count("plan_hits")
            return entry.plan
        with self._model_lock:
            if entry.plan is None:
                reason = self.config.plan_reasoning
                if reason:
                    self.describe(key)
                plan = np.asarray(self.run(self.model.plan, self._frames(entry), reason=reason), dtype=np.float64)
                entry.plan = plan.reshape(-1, 3)
                self._count("plan_calls")
            else:
                self._count("plan_hits")
        return entry.plan

    def imagine(self, key: int, actions: np.ndarray) -> list[np.ndarray]:
        """Imagined future frames of frame `key` along `actions` (k, 3); cached per frame and actions."""
        entry = self._entry(key)
        actions = np.ascontiguousarray(actions, dtype=np.float64).reshape(-1, 3)
        action_key = actions.tobytes()
        cached = entry.imagined.get(action_key)
        if cached is not None:
            self._count("imagine_hits")
            return cached
        frames = self._frames(entry)
        if self._users > 1:
            # Beside other nodes (bringup), in the caller's thread and not under the model lock: the model
            # locks its live context only to fork it (or to copy its newest frames' tokens, with
            # sampling.imagine_frames) and generates the frames outside it, so the planner and perception keep
            # answering on the model thread during the seconds this takes.
            self.use_threads()
            imagined = list(self.model.imagine(frames, actions))
        else:  # a predictor alone plans and imagines in turn: both on the model thread (one OpenMP pool)
            imagined = list(self.run(self.model.imagine, frames, actions))
        self._count("imagine_calls")
        with self._state:  # a concurrent call for the same key: the first one stays
            return entry.imagined.setdefault(action_key, imagined)

    def answer(self, question: str, key: int | None = None) -> str:
        """Answer a question about frame `key` (default: the newest frame); UserError before any frame."""
        with self._state:
            if key is None:
                if not self._entries:
                    raise UserError("no camera frame received yet; cannot answer a question about the scene")
                key = next(reversed(self._entries))
        entry = self._entry(key)
        with self._model_lock:
            text = self.run(self.model.answer, self._frames(entry), question)
            self._count("answer_calls")
        return text

    def window(self, key: int) -> list[Frame]:
        """The frames the model sees for frame `key`, oldest first (ego motion resolved)."""
        return self._frames(self._entry(key))

    def sampling_defaults(self) -> dict[str, Any]:
        """The model's current per-modality sampling settings (SamplingConfig fields)."""
        return asdict(self.model.config.sampling)

    def set_sampling(self, changes: dict[str, Any]) -> None:
        """Change the shared model's sampling settings (e.g. describe_temperature); never waits for the model.

        The model's config is swapped in one assignment (the model reads its sampling settings afresh for
        each generation, so a call in flight takes the change from its next one). Not under the model lock: a
        parameter callback holding up the executor for a model call (up to seconds for a description) would
        keep camera frames and odometry waiting too.
        """
        if not changes:
            return
        with self._config_lock:  # two nodes' parameter callbacks: neither change is lost
            config = self.model.config
            self.model.config = config.with_changes(sampling=replace(config.sampling, **changes))

    @property
    def threads(self) -> int:
        """The model's torch threads: `num_threads`, or for 0 auto_threads for the nodes sharing the session now."""
        return self.config.num_threads or auto_threads(_torch_default_threads(), self._users)

    def use_threads(self) -> None:
        """Give the calling thread the session's torch thread count (`threads`); `run` calls it on the model
        thread before every call, as nodes may have joined (0.3 us a call). OpenMP keeps the count per thread:
        one set in another thread does not reach it."""
        import torch

        torch.set_num_threads(self.threads)

    def snapshot(self) -> dict[str, int]:
        """A copy of the sharing counters."""
        with self._state:
            return {f.name: getattr(self.stats, f.name) for f in fields(self.stats)}

    # --- history ---------------------------------------------------------------------------------

    def _count(self, name: str) -> None:
        with self._state:
            setattr(self.stats, name, getattr(self.stats, name) + 1)

    def _entry(self, key: int) -> _Entry:
        with self._state:
            entry = self._entries.get(key)
        if entry is None:
            raise KeyError(f"frame {key} is no longer in the session (older than the last {MAX_ENTRIES} frames)")
        return entry

    def _frames(self, entry: _Entry) -> list[Frame]:
        """The model input ending at `entry`: history frames at least ~history_period apart, going back from
        it (history_frames in all, it included), oldest first."""
        min_gap = self.config.history_period * KEYFRAME_TOLERANCE * NS_PER_S
        with self._state:
            window = [entry]
            for e in reversed(self._history):
                if len(window) >= self.history_frames:
                    break
                if window[-1].stamp_ns - e.stamp_ns >= max(min_gap, 1):
                    window.append(e)
            window.reverse()
            frames = []
            previous = None
            for e in window:
                if e.frame is None:
                    self._resolve(e, previous)
                frames.append(e.frame)
                previous = e
            return frames

    def _resolve(self, entry: _Entry, previous: _Entry | None) -> None:
        """Build entry.frame with the ego motion since `previous` (odometry, else previous plan, else None)."""
        motion, source = None, "none"
        if previous is not None:
            motion = self._odom_motion(previous.stamp_ns, entry.stamp_ns)
            if motion is not None:
                source = "odom"
            elif previous.plan is not None and len(previous.plan):
                # Executed plan: the first waypoint, scaled to the actual time between the frames.
                scale = (entry.stamp_ns - previous.stamp_ns) / (self.plan_dt_s * NS_PER_S)
                motion, source = previous.plan[0] * scale, "plan"
        entry.frame = Frame(image=entry.image, stamp_ns=entry.stamp_ns, ego_motion=motion)
        setattr(self.stats, f"motion_{source}", getattr(self.stats, f"motion_{source}") + 1)

    def _odom_motion(self, t0: int, t1: int) -> np.ndarray | None:
        """Odometry motion between two stamps; waits briefly for odometry at t1 when it is flowing."""
        latest = self._odom.latest_stamp
        if latest is not None and latest < t1 - ODOM_EXTRAPOLATE_S * NS_PER_S \
                and time.monotonic() - self._odom.last_arrival < ODOM_ACTIVE_S:
            deadline = time.monotonic() + ODOM_WAIT_S
            while (self._odom.latest_stamp or 0) < t1 and time.monotonic() < deadline:
                self._state.wait(deadline - time.monotonic())
        p0, p1 = self._odom.pose_at(t0), self._odom.pose_at(t1)
        if p0 is None or p1 is None:
            return None
        return relative_pose(np.asarray(p0), np.asarray(p1))

