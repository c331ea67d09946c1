"""Frame alignment across cameras: complete slots, the bounded wait, late frames; each
camera's frame rate against the site's."""

from __future__ import annotations

import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vtwin.common.alignment import AlignConfig, FrameAligner, FrameRates


def _aligner(wait: float = 0.1) -> FrameAligner[str]:
    a: FrameAligner[str] = FrameAligner(AlignConfig(period_s=0.1, max_wait_s=wait))
    a.set_live({"c1", "c2"})
    return a


def test_a_slot_is_emitted_once_every_live_camera_has_sent() -> None:
    a = _aligner()
    a.add("c1", 10.0, "a", now=0.0)
    assert a.ready(now=0.01) == []  # c2 not yet
    a.add("c2", 10.02, "b", now=0.02)
    (tick,) = a.ready(now=0.02)
    assert tick.t == 10.0 and set(tick.frames) == {"c1", "c2"} and not tick.timed_out


def test_a_slow_camera_is_waited_for_at_most_max_wait() -> None:
    a = _aligner(wait=0.1)
    a.add("c1", 10.0, "a", now=0.0)
    assert a.ready(now=0.09) == []
    (tick,) = a.ready(now=0.1)
    assert tick.timed_out and set(tick.frames) == {"c1"}
    # Its frame arrives afterwards: late, counted, not used.
    assert not a.add("c2", 10.0, "b", now=0.15)
    assert a.late == 1


def test_a_frame_sent_twice_or_overtaken_keeps_the_newer_frame_of_its_slot() -> None:
    """A flaky link delivers a camera's frame twice, or an older frame after a newer one of
    the same slot: the slot keeps the newer one, the others are counted ``stale``."""
    a = _aligner()
    assert a.add("c1", 10.02, "new", now=0.0)
    assert not a.add("c1", 10.02, "again", now=0.01)  # the same frame again
    assert not a.add("c1", 10.01, "old", now=0.01)  # an older one, overtaken on the way
    assert a.add("c1", 10.03, "newer", now=0.01)  # a faster camera: its newest is kept
    a.add("c2", 10.0, "b", now=0.02)
    (tick,) = a.ready(now=0.02)
    assert tick.frames["c1"] == (10.03, "newer")
    assert (a.stale, a.replaced, a.late) == (2, 1, 0)
    assert not a.add("c1", 10.03, "newer", now=0.03)  # once emitted: late
    assert a.late == 1


def test_a_camera_that_sent_a_later_frame_counts_as_done_with_the_earlier_slot() -> None:
    a = _aligner()
    a.add("c1", 10.0, "a", now=0.0)
    a.add("c2", 10.1, "b", now=0.0)  # c2 skipped slot 100
    ticks = a.ready(now=0.0)
    assert [t.slot for t in ticks] == [100]
    a.add("c1", 10.1, "c", now=0.01)
    assert [t.slot for t in a.ready(now=0.01)] == [101]


def test_a_camera_that_is_not_live_is_not_waited_for() -> None:
    a = _aligner()
    a.set_live({"c1"})
    a.add("c1", 10.0, "a", now=0.0)
    assert len(a.ready(now=0.0)) == 1


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(st.sampled_from(["c1", "c2", "c3"]), st.integers(0, 40), st.floats(0, 2)),
        max_size=60,
    )
)
def test_ticks_come_in_time_order_and_no_frame_is_lost_or_used_twice(
    frames: list[tuple[str, int, float]],
) -> None:
    a: FrameAligner[int] = FrameAligner(AlignConfig(period_s=0.1, max_wait_s=0.3))
    a.set_live({"c1", "c2", "c3"})
    emitted = []
    accepted = 0
    now = 0.0
    for n, (cam, slot, dt) in enumerate(frames):
        now += dt
        accepted += a.add(cam, slot * 0.1, n, now)
        emitted.extend(a.ready(now))
    emitted.extend(a.flush())
    slots = [t.slot for t in emitted]
    assert slots == sorted(slots) and len(set(slots)) == len(slots)
    used = sum(len(t.frames) for t in emitted)
    assert used + a.replaced == accepted
    assert accepted + a.late + a.stale == len(frames)


@settings(max_examples=50, deadline=None)
@given(
    fps=st.sampled_from([10.0, 15.0, 20.0, 25.0, 30.0]),
    jitter=st.floats(0.0, 0.004),
    dropped=st.integers(0, 5),
)
def test_a_cameras_rate_is_measured_through_jitter_and_dropped_frames(
    fps: float, jitter: float, dropped: int
) -> None:
    """The median interval of the last frames: a few frames dropped and a few milliseconds of
    capture jitter leave the rate where it is; it is off the site's exactly when it differs."""
    rates = FrameRates(20.0)
    rng = random.Random(int(fps * 1000 + dropped))
    gone = set(rng.sample(range(5, 60), dropped))
    for k in range(60):
        if k not in gone:
            rates.add("c1", 100.0 + k / fps + rng.uniform(-jitter, jitter))
    assert rates.rate("c1") == pytest.approx(fps, rel=0.1)
    assert ("c1" in rates.off()) == (fps != 20.0)


def test_a_rate_needs_half_a_window_and_ignores_repeated_frames() -> None:
    rates = FrameRates(20.0, window=10)
    for k in range(5):
        rates.add("c1", k * 0.1)
        rates.add("c1", k * 0.1)  # the same frame again (a replay, a flaky link)
    assert rates.rate("c1") is None and rates.off() == {}
    rates.add("c1", 0.5)
    assert rates.rate("c1") == pytest.approx(10.0)
    assert rates.off() == {"c1": pytest.approx(10.0)}
    with pytest.raises(ValueError, match="fps"):
        FrameRates(0.0)
