"""The camera nodes' choice between a frame that waited while the model was busy and the camera's next one."""

from __future__ import annotations

import pytest

from doe_ros.ros.camera_node import ARRIVALS_KEPT, ArrivalClock, worth_waiting


def test_arrival_clock_predicts_the_next_frame_from_the_median_interval():
    clock = ArrivalClock()
    for t in (0.0, 0.1):
        clock.add(t)
        assert clock.next_due() is None  # two arrivals are one interval: not enough to trust
    clock.add(0.2)
    due, period = clock.next_due()
    assert period == pytest.approx(0.1) and due == pytest.approx(0.3)
    # one late frame (a hiccup) moves the median little; the estimate follows the last arrival
    for t in (0.3, 0.55, 0.6, 0.7):
        clock.add(t)
    due, period = clock.next_due()
    assert period == pytest.approx(0.1) and due == pytest.approx(0.8)


def test_arrival_clock_forgets_old_intervals():
    clock = ArrivalClock()
    for i in range(ARRIVALS_KEPT):
        clock.add(i * 1.0)  # 1 Hz
    for i in range(ARRIVALS_KEPT):
        clock.add(ARRIVALS_KEPT + i * 0.05)  # then 20 Hz
    assert clock.next_due()[1] == pytest.approx(0.05)


@pytest.mark.parametrize("age, wait, cap, expected", [
    (0.030, 0.003, 0.05, True),    # a 30 Hz frame 30 ms old, the next due in 3 ms: wait
    (0.020, 0.013, 0.05, True),    # 13 < 2 * 20
    (0.005, 0.028, 0.05, False),   # the waiting frame is nearly fresh: run it
    (0.016, 0.033, 0.05, False),   # waiting longer than twice its age makes outputs staler on average
    (0.150, 0.060, 0.05, False),   # worth it, but longer than the cap (a slow camera)
    (0.030, -0.002, 0.05, False),  # the next frame is overdue: the camera may have stopped
    (0.030, 0.003, 0.0, False),    # cap 0: off
])
def test_worth_waiting(age, wait, cap, expected):
    assert worth_waiting(age, wait, cap) is expected
