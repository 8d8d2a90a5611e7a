"""doe_ros/ros/session.py: the process singleton, shared per-frame work, history window, ego motion."""

from __future__ import annotations

import json
import math
import threading

import numpy as np
import pytest

from doe_ros.errors import UserError
from doe_ros.model.config import DoeConfig
from doe_ros.model.world_model import DoeWorldModel
from doe_ros.model.pose import relative_pose
from doe_ros.ros.session import (DriveSession, OdometryBuffer, SessionConfig, _torch_default_threads, auto_threads,
                                  resolve_model_path)

NS = 1_000_000_000


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    """A real (untrained) tiny checkpoint, loaded by path like a user would."""
    return DoeWorldModel.random_init(DoeConfig.tiny(), seed=0).save_pretrained(tmp_path_factory.mktemp("m") / "tiny")


@pytest.fixture
def session(model_dir):
    s = DriveSession.get_or_create(SessionConfig(model_path=str(model_dir), history_frames=3))
    yield s
    s.release()
    assert DriveSession._instance is None


def _image(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (48, 80, 3), dtype=np.uint8)


def test_singleton_is_shared_and_freed_by_the_last_user(model_dir):
    config = SessionConfig(model_path=str(model_dir))
    a = DriveSession.get_or_create(config)
    b = DriveSession.get_or_create(config)
    assert a is b
    with pytest.raises(UserError, match=r"history_frames=2 \(session has 5\)"):
        DriveSession.get_or_create(SessionConfig(model_path=str(model_dir), history_frames=2))
    a.release()
    assert DriveSession._instance is b
    b.release()
    assert DriveSession._instance is None


def test_one_frame_shared_by_all_tasks_computes_each_once(session):
    key = session.observe(_image(0), 10 * NS)
    assert session.observe(_image(0), 10 * NS) == key  # a second node observing the same frame
    plan = session.plan(key)  # the planner first: generates the description itself
    assert plan.shape == (6, 3) and np.all(np.isfinite(plan))
    description = session.describe(key)  # perception afterwards reuses it
    images = session.imagine(key, plan[:1])
    assert session.imagine(key, plan[:1]) is images
    assert len(images) == 1 and images[0].shape == (32, 64, 3) and images[0].dtype == np.uint8
    assert isinstance(description, str)
    s = session.snapshot()
    assert (s["frames"], s["describe_calls"], s["plan_calls"], s["imagine_calls"]) == (1, 1, 1, 1)
    assert s["describe_hits"] == 1 and s["imagine_hits"] == 1


def test_plan_without_reasoning_skips_the_description(model_dir):
    s = DriveSession.get_or_create(SessionConfig(model_path=str(model_dir), history_frames=3, plan_reasoning=False))
    try:
        key = s.observe(_image(1), 10 * NS)
        plan = s.plan(key)
        assert plan.shape == (6, 3) and np.all(np.isfinite(plan))
        snap = s.snapshot()
        assert (snap["plan_calls"], snap["describe_calls"]) == (1, 0)  # planned straight from the image
        assert s.model.last_stats.tokens_generated == 5 * 6
        assert isinstance(s.describe(key), str)  # perception still describes the frame on its own
    finally:
        s.release()


def test_concurrent_callers_share_one_computation(session):
    key = session.observe(_image(1), 20 * NS)
    results: list[str] = []
    threads = [threading.Thread(target=lambda: results.append(session.describe(key))) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert len(results) == 3 and len(set(results)) == 1
    s = session.snapshot()
    assert s["describe_calls"] == 1 and s["describe_hits"] == 2


def test_history_window_keyframes_and_odometry_motion(session):
    # Odometry: driving straight along +y of the odom frame (heading +90 deg), 4 m/s.
    for i in range(0, 31):
        t = 100 * NS + i * NS // 10
        session.add_odometry(t, 0.0, 0.4 * i, math.pi / 2)
    stamps = [100 * NS + k * NS // 2 for k in range(5)]  # 2 Hz
    keys = [session.observe(_image(k), t) for k, t in enumerate(stamps)]
    # A 30 Hz frame just after a 2 Hz one is no history frame, and its own window keeps the 2 Hz spacing.
    between = session.observe(_image(9), stamps[4] + NS // 30)
    window = session.window(keys[4])
    assert [f.stamp_ns for f in window] == stamps[2:]  # history_frames=3
    for f in window[1:]:
        np.testing.assert_allclose(f.ego_motion, [2.0, 0.0, 0.0], atol=1e-9)  # 0.5 s * 4 m/s forward
    assert [f.stamp_ns for f in session.window(between)] == [stamps[2], stamps[3], stamps[4] + NS // 30]
    assert [f.stamp_ns for f in session.window(keys[4])] == stamps[2:]  # not joined by the 30 Hz frame
    assert session.snapshot()["motion_odom"] >= 3


def test_without_odometry_motion_comes_from_the_executed_plan(session):
    k0 = session.observe(_image(3), 200 * NS)
    first_plan = session.plan(k0)
    k1 = session.observe(_image(4), 200 * NS + NS // 2)
    window = session.window(k1)
    np.testing.assert_allclose(window[-1].ego_motion, first_plan[0])
    assert session.snapshot()["motion_plan"] == 1


def test_stream_restart_clears_the_history(session):
    session.observe(_image(5), 300 * NS)
    session.observe(_image(6), 300 * NS + NS // 2)
    key = session.observe(_image(7), 5 * NS)  # the bag played again from its start
    assert [f.stamp_ns for f in session.window(key)] == [5 * NS]


def test_answer_needs_a_frame(model_dir):
    s = DriveSession.get_or_create(SessionConfig(model_path=str(model_dir)))
    try:
        with pytest.raises(UserError, match="no camera frame received yet"):
            s.answer("what is ahead?")
        s.observe(_image(8), NS)
        assert isinstance(s.answer("what is ahead?"), str)
    finally:
        s.release()


def test_sampling_settings_change_the_shared_model(session):
    assert session.sampling_defaults()["describe_temperature"] == pytest.approx(0.3)
    session.set_sampling({"describe_temperature": 0.0, "image_top_k": 4})
    assert session.model.config.sampling.describe_temperature == 0.0
    assert session.sampling_defaults()["image_top_k"] == 4


def test_sampling_changes_do_not_wait_for_a_model_call_in_flight(session):
    """A parameter callback runs on the executor: it must not wait for the model (seconds for a description)."""
    busy, release = threading.Event(), threading.Event()

    def model_call():  # holds the model as describe/plan/answer do
        with session._model_lock:
            busy.set()
            release.wait(30)

    worker = threading.Thread(target=model_call)
    worker.start()
    try:
        assert busy.wait(10)
        setter = threading.Thread(target=session.set_sampling, args=({"answer_top_k": 2},))
        setter.start()
        setter.join(5)
        assert not setter.is_alive(), "set_sampling waited for the model call in flight"
        assert session.model.config.sampling.answer_top_k == 2
    finally:
        release.set()
        worker.join()


def test_missing_and_corrupt_checkpoints_name_the_path(tmp_path, model_dir):
    missing = tmp_path / "nope"
    with pytest.raises(UserError, match=f"model checkpoint '{missing}' does not exist"):
        DriveSession.get_or_create(SessionConfig(model_path=str(missing)))
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "config.json").write_text(json.dumps(json.loads((model_dir / "config.json").read_text())))
    (corrupt / "model.safetensors").write_bytes(b"\x00garbage" * 10)
    with pytest.raises(UserError, match=str(corrupt)):
        DriveSession.get_or_create(SessionConfig(model_path=str(corrupt)))
    assert DriveSession._instance is None


def test_builtin_model_lookup_explains_where_it_looked(tmp_path):
    candidates = [tmp_path / "a", tmp_path / "b"]
    with pytest.raises(UserError, match="built-in model is not installed .*'.*a', '.*b'.*model_path:="):
        resolve_model_path("", candidates)
    (tmp_path / "b").mkdir()
    assert resolve_model_path("", candidates) == tmp_path / "b"


def test_odometry_interpolation_and_relative_motion():
    buf = OdometryBuffer()
    assert buf.add(0, 0.0, 0.0, 0.0) and buf.add(NS // 10, 1.0, 0.0, 0.2)
    assert not buf.add(NS // 10, 5.0, 5.0, 0.0)  # the same sample from a second node
    x, y, yaw = buf.pose_at(NS // 20)
    assert (x, y, yaw) == pytest.approx((0.5, 0.0, 0.1))
    assert buf.pose_at(10 * NS) is None
    # just after the newest sample: extrapolated at the last velocity (no waiting for the next sample)
    assert buf.pose_at(NS // 10 + NS // 20) == pytest.approx((1.5, 0.0, 0.3))
    assert buf.pose_at(NS // 10 + NS // 5) == pytest.approx((1.0, 0.0, 0.2))  # too far ahead: nearest sample
    np.testing.assert_allclose(relative_pose(np.array([1.0, 1.0, math.pi / 2]), np.array([1.0, 3.0, math.pi])), [2.0, 0.0, math.pi / 2], atol=1e-12)


def test_a_node_joins_the_frame_another_node_works_on(session):
    a = session.observe(_image(10), 400 * NS, received=1.0)
    # a second node takes a newer frame 0.2 s later: it joins frame a (unless it already did a)
    assert session.shared_frame(400 * NS + NS // 5, newer_than=None) == a
    assert session.shared_frame(400 * NS + NS // 5, newer_than=a) is None
    assert session.shared_frame(400 * NS + 2 * NS, newer_than=None) is None  # done and too old to share
    with session.working_on(a):  # ... unless a node is working on it right now
        assert session.shared_frame(400 * NS + 2 * NS, newer_than=None) == a
    assert session.shared_frame(400 * NS + 2 * NS, newer_than=None) is None
    assert session.shared_frame(a, newer_than=None) is None  # its own frame is already there
    assert session.has_frame(a) and not session.has_frame(a + 1)  # a second node need not decode frame a again
    assert session.received_at(a) == 1.0


def test_auto_threads_take_every_core_for_a_node_alone_and_leave_one_when_nodes_share_the_process():
    assert [auto_threads(n, 1, env={}) for n in (1, 2, 8)] == [1, 2, 8]
    assert [auto_threads(n, 3, env={}) for n in (1, 2, 8)] == [1, 1, 7]
    assert auto_threads(4, 3, env={"OMP_NUM_THREADS": "4"}) == 4  # the user's setting stands


def test_session_threads_follow_the_nodes_that_share_it(model_dir, monkeypatch):
    from doe_ros.ros import session as session_module

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(session_module, "_torch_default_threads", lambda: 4)
    config = SessionConfig(model_path=str(model_dir))
    first = DriveSession.get_or_create(config)
    try:
        assert first.threads == 4  # a node alone (ros2 run doe_ros planner)
        second = DriveSession.get_or_create(config)
        assert second is first and first.threads == 3  # bringup: a core for the other nodes' callbacks
        second.release()
        assert first.threads == 4
    finally:
        first.release()


def test_every_model_call_runs_on_the_session_model_thread_with_its_thread_count(model_dir, monkeypatch):
    """One thread runs the model (one OpenMP pool in the process): the load and every task, whichever thread
    asks; the callers' own torch thread count stays as it was. Beside another user (bringup) imagination
    runs in the caller's thread instead, so the model thread stays free for plans."""
    import torch

    from doe_ros.ros import session as session_module

    def recording(fn, where):
        def wrapper(*args, **kwargs):
            where.append((threading.current_thread().name, torch.get_num_threads()))
            return fn(*args, **kwargs)
        return wrapper

    before = torch.get_num_threads()
    loaded = []
    monkeypatch.setattr(session_module, "load_model", recording(session_module.load_model, loaded))
    for asked, expected in ((0, _torch_default_threads()), (3, 3)):
        loaded.clear()
        s = DriveSession.get_or_create(SessionConfig(model_path=str(model_dir), num_threads=asked))
        try:
            calls = []
            for task in ("describe", "plan", "answer", "imagine"):
                monkeypatch.setattr(s.model, task, recording(getattr(s.model, task), calls))
            key = s.observe(_image(asked), (20 + asked) * NS)
            callers = [threading.Thread(target=s.plan, args=(key,)),
                       threading.Thread(target=s.answer, args=("Is there a car ahead?", key))]
            for t in callers:
                t.start()
                t.join()
            s.imagine(key, s.plan(key)[:1])
            names = {name for name, _ in loaded + calls}
            assert len(names) == 1 and names.pop().startswith(session_module.MODEL_THREAD)
            assert [n for _, n in loaded + calls] == [expected] * 5  # load, describe, plan, answer, imagine
            assert torch.get_num_threads() == before
            second = DriveSession.get_or_create(SessionConfig(model_path=str(model_dir), num_threads=asked))
            calls.clear()
            s.imagine(key, s.plan(key)[:1] * 2)  # other actions: imagined afresh, here in the caller's thread
            assert [name for name, _ in calls] == [threading.current_thread().name]
            second.release()
        finally:
            s.release()
    torch.set_num_threads(before)
