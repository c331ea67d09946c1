"""Camera clocks measured from when messages were sent and arrived."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vtwin.common.clock import CameraClocks, ClockConfig


def _feed(
    clocks: CameraClocks, cam: str, offset: float, transits: list[float], t0: float = 1000.0
) -> float:
    """Messages at 20 Hz from a host ``offset`` ahead, each ``transit`` on the way; returns
    the wall time of the last arrival."""
    arrived = t0
    for k, transit in enumerate(transits):
        sent_wall = t0 + k * 0.05
        arrived = sent_wall + transit
        clocks.observe(cam, sent_wall + offset, arrived)
    return arrived


def test_a_camera_in_step_keeps_its_capture_times() -> None:
    clocks = CameraClocks()
    assert clocks.correct("cam1", 5.0) == 5.0  # nothing heard yet: as sent
    _feed(clocks, "cam1", 0.004, [0.002, 0.015, 0.008] * 10)  # NTP-close, jittery network
    assert clocks.correct("cam1", 5.0) == 5.0
    assert clocks.offset("cam1") == pytest.approx(0.002)
    assert not clocks.flagged("cam1")


@pytest.mark.parametrize("offset", [0.4, -0.4, 0.9, -0.05])
def test_an_offset_clock_is_measured_and_its_capture_times_put_on_ours(offset: float) -> None:
    clocks = CameraClocks()
    rng = np.random.default_rng(1)
    _feed(clocks, "cam2", offset, list(0.001 + rng.exponential(0.01, 40)))
    measured = clocks.offset("cam2")
    assert measured is not None and offset - 0.01 < measured <= offset - 0.001
    corrected = clocks.correct("cam2", 2000.0 + offset)  # captured at 2000.0 by our clock
    assert corrected is not None and abs(corrected - 2000.0) < 0.01
    assert clocks.offsets() == {"cam2": measured}


def test_a_slow_detector_is_not_taken_for_a_clock_behind() -> None:
    """Inference and queues delay a frame between capture and sending, not on the way: the
    offset comes from the sending time, so it stays near zero."""
    clocks = CameraClocks()
    _feed(clocks, "cam3", 0.0, [0.001] * 20)  # sent right away, whatever the capture time
    assert clocks.correct("cam3", 999.5) == 999.5  # a frame captured half a second earlier


def test_a_clock_too_far_off_is_flagged_until_it_is_fixed() -> None:
    clocks = CameraClocks(ClockConfig(max_offset_s=1.0))
    assert clocks.observe("cam4", 999.0 - 3.0, 999.001)  # the first message flags it
    assert not clocks.observe("cam4", 999.05 - 3.0, 999.051)  # still flagged: no change
    last = _feed(clocks, "cam4", -3.0, [0.002] * 20)
    assert clocks.flagged("cam4") and clocks.correct("cam4", 10.0) is None
    # The host's clock is set right (forward): its first message says so.
    _feed(clocks, "cam4", 0.0, [0.002], t0=last + 0.05)
    assert not clocks.flagged("cam4") and clocks.correct("cam4", 10.0) == 10.0


def test_a_clock_set_back_is_measured_afresh_within_a_second() -> None:
    clocks = CameraClocks(ClockConfig(max_offset_s=1.0))
    last = _feed(clocks, "cam4", 3.0, [0.002] * 40)
    assert clocks.flagged("cam4")
    last = _feed(clocks, "cam4", 0.0, [0.002] * 15, t0=last + 0.05)
    assert clocks.flagged("cam4")  # 0.75 s: every message could still be held up on the way
    _feed(clocks, "cam4", 0.0, [0.002] * 6, t0=last + 0.05)
    assert not clocks.flagged("cam4") and clocks.correct("cam4", 10.0) == 10.0
    assert clocks.offset("cam4") == pytest.approx(-0.002)


def test_a_busy_second_is_not_taken_for_a_clock_behind() -> None:
    """Every message of a second held up 30 ms (a busy host): the measure keeps the quick
    messages of the seconds before, and the capture times stay as they are."""
    clocks = CameraClocks()
    last = _feed(clocks, "cam1", 0.0, [0.002] * 60)
    last = _feed(clocks, "cam1", 0.0, [0.03] * 30, t0=last + 0.05)
    assert clocks.offset("cam1") == pytest.approx(-0.002)
    assert clocks.correct("cam1", 5.0) == 5.0
    # Held up for longer than the window, it is measured behind, as it must be then.
    _feed(clocks, "cam1", 0.0, [0.03] * 120, t0=last + 0.05)
    assert clocks.offset("cam1") == pytest.approx(-0.03)


def test_a_drifting_clock_is_followed_within_the_window() -> None:
    clocks = CameraClocks(ClockConfig(window_s=1.0))
    for k in range(400):  # 20 s at 20 Hz, gaining 20 ms a second from 0.1 s ahead
        wall = 1000.0 + k * 0.05
        offset = 0.1 + 0.02 * (wall - 1000.0)
        clocks.observe("cam1", wall + offset, wall + 0.002)
        measured = clocks.offset("cam1")
        assert measured is not None and abs(measured - (offset - 0.002)) < 1e-9
    clocks = CameraClocks(ClockConfig(window_s=1.0))
    for k in range(400):  # losing 20 ms a second: the window's oldest message leads
        wall = 1000.0 + k * 0.05
        offset = 0.5 - 0.02 * (wall - 1000.0)
        clocks.observe("cam1", wall + offset, wall + 0.002)
    assert abs(clocks.offset("cam1") - (offset - 0.002)) <= 0.02 * 1.0 + 1e-9  # type: ignore[operator]


@settings(max_examples=200, deadline=None)
@given(
    offset=st.floats(-0.99, 0.99),
    transits=st.lists(st.floats(0.0, 0.2), min_size=1, max_size=60),
)
def test_the_measured_offset_is_the_true_one_less_the_windows_shortest_transit(
    offset: float, transits: list[float]
) -> None:
    """Transit only delays: the measure is never ahead of the true offset, and behind it by
    the shortest transit of the messages that arrived in the window (here a second)."""
    clocks = CameraClocks(ClockConfig(window_s=1.0, setback_s=0.25))
    last = _feed(clocks, "c", offset, transits)
    arrivals = [1000.0 + k * 0.05 + tr for k, tr in enumerate(transits)]
    window = [tr for a, tr in zip(arrivals, transits, strict=True) if a >= last - 1.0]
    measured = clocks.offset("c")
    assert measured is not None and measured <= offset + 1e-9
    assert measured == pytest.approx(offset - min(window), abs=1e-9)


def test_settings_are_checked() -> None:
    with pytest.raises(ValueError, match="window_s"):
        ClockConfig(window_s=0)
    with pytest.raises(ValueError, match="setback_window_s"):
        ClockConfig(window_s=0.5)
    with pytest.raises(ValueError, match="deadband_s < max_offset_s"):
        ClockConfig(max_offset_s=0.01)
    with pytest.raises(ValueError, match="deadband_s <= warmup_deadband_s"):
        ClockConfig(warmup_deadband_s=0.01)
    with pytest.raises(ValueError, match="warmup_s >= 0"):
        ClockConfig(warmup_s=-1.0)


def test_a_slow_start_is_not_taken_for_a_clock_behind_but_a_clock_off_is_corrected_at_once() -> (
    None
):
    """A busy host's first messages all wait 25-40 ms: within the first second that is left
    alone (later, a whole window of such waits is still a clock 25 ms behind); a clock 0.3 s
    ahead is corrected from its first message; a detector heard afresh after a silence longer
    than the window gets the first second's allowance again."""
    clocks = CameraClocks()
    _feed(clocks, "cam1", 0.0, [0.025, 0.04, 0.03, 0.035] * 4)  # 0.75 s of messages
    assert clocks.offset("cam1") == pytest.approx(-0.025)
    assert clocks.correct("cam1", 1000.0) == 1000.0
    _feed(clocks, "cam1", 0.0, [0.025] * 30, t0=1001.0)  # a second later: still 25 ms each
    assert clocks.correct("cam1", 1002.0) == pytest.approx(1002.025)
    clocks.observe("cam2", 1000.3, 1000.001)
    assert clocks.correct("cam2", 1000.3) == pytest.approx(1000.001)
    _feed(clocks, "cam1", 0.0, [0.03] * 4, t0=1010.0)  # restarted after 7 s of silence
    assert clocks.correct("cam1", 1010.0) == 1010.0
