from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vtwin.common.reference import ReferenceTracker
from vtwin.common.tracking import Tracker, TrackerConfig

FPS = 20.0


def _drive(
    tracker: Tracker,
    starts: np.ndarray,
    vel: np.ndarray,
    frames: range,
    missing: set[int] = frozenset(),
) -> list[dict[int, np.ndarray]]:
    """Feed vehicles moving at constant velocity; returns per frame {track id: xy}."""
    out = []
    for k in frames:
        t = k / FPS
        det = starts + vel * t
        if k in missing:
            det = det[:0]
        snap = tracker.update(t, det)
        out.append(
            {int(i): xy for i, xy, c in zip(snap.ids, snap.xy, snap.confirmed, strict=True) if c}
        )
    return out


def test_track_survives_missed_frames_without_changing_id() -> None:
    trk = Tracker(TrackerConfig(max_missed_s=0.5))
    frames = _drive(
        trk, np.array([[0.0, 0.0]]), np.array([[12.0, 0.0]]), range(40), missing=set(range(10, 18))
    )  # 0.4 s gap at 12 m/s: 4.8 m of coasting
    ids = {tid for f in frames for tid in f}
    assert len(ids) == 1
    assert all(len(f) == 1 for f in frames[3:])


def test_track_lost_for_longer_than_max_missed_gets_a_new_id_never_reused() -> None:
    trk = Tracker(TrackerConfig(max_missed_s=0.5, min_hits=2))
    frames = _drive(
        trk, np.array([[0.0, 0.0]]), np.array([[5.0, 0.0]]), range(60), missing=set(range(10, 30))
    )  # 1 s gap
    before = {tid for f in frames[:10] for tid in f}
    after = {tid for f in frames[35:] for tid in f}
    assert len(before) == len(after) == 1
    assert min(after) > max(before)


def test_a_gap_with_no_frames_ends_the_tracks_a_vehicle_arriving_there_gets_a_new_one() -> None:
    """No frame at all for 30 s (every camera down, or the demo's next scenario): the standing
    vehicle's track is not matched to the one that later stands where it stood."""
    trk = Tracker(TrackerConfig(max_missed_s=0.5, min_hits=2))
    before = _drive(trk, np.array([[10.0, 0.0]]), np.array([[0.0, 0.0]]), range(20))
    after = _drive(trk, np.array([[10.5, 0.0]]), np.array([[0.0, 0.0]]), range(600, 620))
    old, new = {i for f in before for i in f}, {i for f in after for i in f}
    assert len(old) == len(new) == 1
    assert min(new) > max(old)
    assert after[0] == {}  # the old track is not reported on the first frame after the gap


def test_a_second_gap_soon_after_the_first_ends_the_tracks_too() -> None:
    """Two gaps of 30 s and 20 s with one frame between them: the allowance for a frame's
    interval stays one frame's, not the first gap's."""
    trk = Tracker(TrackerConfig(max_missed_s=0.5, min_hits=1))
    _drive(trk, np.array([[10.0, 0.0]]), np.array([[0.0, 0.0]]), range(20))
    (mid,) = _drive(trk, np.array([[10.0, 0.0]]), np.array([[0.0, 0.0]]), range(600, 601))
    after = _drive(trk, np.array([[10.5, 0.0]]), np.array([[0.0, 0.0]]), range(1000, 1001))
    assert set(after[0]).isdisjoint(mid)


@pytest.mark.parametrize(("max_missed_s", "period_s"), [(0.0, 0.05), (0.5, 1.0), (0.5, 0.05)])
def test_frames_at_any_steady_interval_keep_their_track(
    max_missed_s: float, period_s: float
) -> None:
    """Frames further apart than coasting allows (a 1 s tick), or no coasting at all: a vehicle
    seen in every frame keeps one track."""
    trk = Tracker(TrackerConfig(max_missed_s=max_missed_s, min_hits=2))
    ids = set()
    t0 = 1.766e9  # an epoch clock, as the services stamp frames
    for k in range(30):
        t = t0 + k * period_s
        snap = trk.update(t, [[2.0 * (t - t0), 0.0]])
        ids |= {int(i) for i, c in zip(snap.ids, snap.confirmed, strict=True) if c}
    assert len(ids) == 1


def test_one_false_detection_spawns_no_confirmed_track() -> None:
    trk = Tracker(TrackerConfig(min_hits=3))
    for k in range(10):
        det = [[0.0 + k * 0.5, 0.0]]
        if k == 4:
            det.append([30.0, 30.0])
        snap = trk.update(k / FPS, det)
    assert len(trk.tracks()) == 1
    assert snap.confirmed.sum() == 1


def test_crossing_vehicles_keep_their_ids() -> None:
    """Two vehicles pass within 1 m; global assignment + motion model keep them apart."""
    trk = Tracker()
    starts = np.array([[-10.0, -0.5], [10.0, 0.5]])
    vel = np.array([[10.0, 0.0], [-10.0, 0.0]])
    frames = _drive(trk, starts, vel, range(41))
    first, last = frames[5], frames[-1]
    for tid in first:
        assert tid in last
        assert np.sign(last[tid][0]) != np.sign(first[tid][0])  # each crossed over


def test_reference_tracker_recycles_ids_where_ours_does_not() -> None:
    """Documented difference: the paper reuses a dropped vehicle's ID for the next newcomer."""
    ref = ReferenceTracker(d_trk=3.0)
    ref.step([[0.0, 0.0]])
    ref.step([])
    assert list(ref.step([[50.0, 50.0]])) == [1]
    ours = Tracker(TrackerConfig(min_hits=1, max_missed_s=0.0))
    ours.update(0.0, [[0.0, 0.0]])
    ours.update(0.05, [])
    assert ours.update(0.1, [[50.0, 50.0]]).ids.tolist() == [2]


def test_time_going_backwards_is_rejected() -> None:
    trk = Tracker()
    trk.update(1.0, [])
    with pytest.raises(ValueError, match="backwards"):
        trk.update(0.5, [])


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"d_trk": 0}, "d_trk"),
        ({"min_hits": 0}, "min_hits"),
        ({"max_missed_s": -1}, "max_missed_s"),
        ({"history_len": 1}, "history_len"),
        ({"spawn_length": -1.0}, "spawn_length"),
        ({"spawn_width": float("nan")}, "spawn_width"),
        ({"dup_length": float("inf")}, "dup_length"),
    ],
)
def test_bad_tracker_config_names_the_argument(kwargs: dict, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        TrackerConfig(**kwargs)


def test_history_is_bounded() -> None:
    trk = Tracker(TrackerConfig(history_len=8, min_hits=1))
    _drive(trk, np.array([[0.0, 0.0]]), np.array([[1.0, 0.0]]), range(50))
    assert len(trk.tracks()[0].history) == 8


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.lists(st.tuples(st.floats(-20, 20), st.floats(-20, 20)), max_size=8),
        min_size=1,
        max_size=25,
    )
)
def test_no_two_live_tracks_share_an_id_and_ids_are_never_reused(frames: list) -> None:
    # Duplicate handling off: then every detection must be matched or start a track.
    trk = Tracker(TrackerConfig(min_hits=1, dup_ticks=0))
    seen_dead: set[int] = set()
    alive_before: set[int] = set()
    for k, det in enumerate(frames):
        snap = trk.update(k / FPS, np.asarray(det, dtype=float).reshape(-1, 2))
        ids = snap.ids.tolist()
        assert len(ids) == len(set(ids))
        assert not set(ids) & seen_dead
        seen_dead |= alive_before - set(ids)
        alive_before = set(ids)
        # Every detection is either matched or started a track: nothing is lost.
        assert sorted(d for d in snap.det.tolist() if d >= 0) == list(range(len(det)))


def test_a_twin_track_of_one_vehicle_is_dropped_but_a_follower_is_kept() -> None:
    """Regression: two cameras projected one vehicle 3 m apart along its travel; the twin
    track "collided" with the real one. A real follower keeps a car length plus a gap."""
    trk = Tracker(TrackerConfig(min_hits=2, dup_ticks=4))
    for k in range(30):
        x = 10.0 * k / FPS
        dets = [[x, 0.0], [x - 3.0, 0.2], [x - 9.0, 0.0]]  # vehicle, its twin, a follower
        snap = trk.update(k / FPS, dets)
    ids = sorted(int(i) for i, c in zip(snap.ids, snap.confirmed, strict=True) if c)
    assert ids == [1, 3]


def test_standing_vehicles_side_by_side_are_not_merged() -> None:
    trk = Tracker(TrackerConfig(min_hits=2, dup_ticks=2))
    for k in range(10):
        snap = trk.update(k / FPS, [[0.0, 0.0], [0.0, 3.2]])
    assert snap.confirmed.sum() == 2


@pytest.mark.parametrize(
    ("offset", "starts"),
    [
        ((-7.5, 0.3), False),  # a twin born behind its vehicle, within its footprint
        ((6.0, -1.0), False),  # ... or ahead of it
        ((-9.5, 0.0), True),  # a follower a car length and a gap back
        ((0.0, 3.2), True),  # a vehicle beside it in the next lane
    ],
)
def test_no_track_starts_inside_a_moving_vehicles_footprint(
    offset: tuple[float, float], starts: bool
) -> None:
    """Regression: on the tuning video, twins were born 3.3-8.1 m ahead of or behind their
    vehicle, where the duplicate rule (6 m) did not reach them, and warned against it."""
    trk = Tracker(TrackerConfig(min_hits=2))
    for k in range(10):
        trk.update(k / FPS, [[10.0 * k / FPS, 0.0]])
    for k in range(10, 20):
        x = 10.0 * k / FPS
        snap = trk.update(k / FPS, [[x, 0.0], [x + offset[0], offset[1]]])
    assert (len(snap.ids) == 2) is starts
    if not starts:
        assert snap.det.tolist() == [0]  # the vehicle kept its track, nothing else started
