from __future__ import annotations

import math

import numpy as np
import pytest

from vtwin.common.evaluation import (
    CollisionOutcome,
    TrackingScorer,
    assign_frame,
    min_time_to_collision,
    post_encroachment,
    summarise_collisions,
)


def _run(
    frames: list[tuple[list[int], list[list[float]], list[int], list[list[float]]]],
) -> dict[str, float]:
    sc = TrackingScorer(max_dist=3.0)
    for gi, gx, ti, tx in frames:
        sc.update(gi, np.array(gx, float).reshape(-1, 2), ti, np.array(tx, float).reshape(-1, 2))
    return sc.summary()


def test_perfect_tracking_scores_one() -> None:
    frames = [([1, 2], [[k, 0], [k, 10]], [7, 8], [[k, 0], [k, 10]]) for k in range(10)]
    s = _run(frames)
    assert s["mota"] == 1.0 and s["idf1"] == 1.0 and s["hota"] == pytest.approx(1.0)


def test_an_id_switch_halfway_hand_checked() -> None:
    """Truth 1 is track 7 for five frames, then track 8.

    MOTA = 1 - 1/10 (one switch); IDF1 = 2*5 / (10 + 10); HOTA: DetA = 1, AssA = 0.5 (each
    pairing has 5 matches of a 10 + 5 - 5 union), so HOTA = sqrt(0.5).
    """
    frames = [([1], [[k, 0]], [7 if k < 5 else 8], [[k, 0]]) for k in range(10)]
    s = _run(frames)
    assert s["mota"] == pytest.approx(0.9)
    assert s["id_switches"] == 1
    assert s["idf1"] == pytest.approx(0.5)
    assert s["deta"] == pytest.approx(1.0)
    assert s["assa"] == pytest.approx(0.5)
    assert s["hota"] == pytest.approx(math.sqrt(0.5))


def test_missed_frames_and_a_far_false_track() -> None:
    """Truth seen 10 frames, tracked 8; one false track 100 m away for 2 frames.

    MOTA = 1 - (2 FN + 2 FP) / 10; IDF1 = 2*8 / (10 + 10).
    """
    frames = []
    for k in range(10):
        ti, tx = ([5], [[k, 0.5]]) if k >= 2 else ([], [])
        if k in (3, 4):
            ti, tx = [*ti, 9], [*tx, [100, 100]]
        frames.append(([1], [[k, 0]], ti, tx))
    s = _run(frames)
    assert s["false_negatives"] == 2 and s["false_positives"] == 2
    assert s["mota"] == pytest.approx(0.6)
    assert s["idf1"] == pytest.approx(16 / 20)
    assert s["motp_m"] == pytest.approx(0.5)


def test_assign_frame_respects_the_radius() -> None:
    r, c = assign_frame([[0, 0], [10, 0]], [[0.5, 0], [20, 0]], 3.0)
    assert r.tolist() == [0] and c.tolist() == [0]


def test_collision_summary_counts_recall_false_alarms_and_lead() -> None:
    hit = CollisionOutcome(
        "a",
        "collision",
        {(1, 2): 5.0},
        first_warning={(1, 2): 3.5},
        first_any={(1, 2): 3.0},
        vehicle_minutes=1.0,
    )
    late = CollisionOutcome(
        "b",
        "collision",
        {(3, 4): 5.0},
        first_warning={(3, 4): 5.5},
        first_any={(3, 4): 4.0},
        vehicle_minutes=1.0,
    )
    quiet = CollisionOutcome("c", "safe", {}, vehicle_minutes=1.0)
    noisy = CollisionOutcome(
        "d", "safe", {}, first_warning={(5, 6): 1.0}, false_pairs={(5, 6)}, vehicle_minutes=1.0
    )
    s = summarise_collisions([hit, late, quiet, noisy])
    assert s["collisions"] == 2
    assert s["collision_recall"] == 0.5  # warned after contact does not count
    assert s["collision_recall_any_p"] == 1.0
    assert s["false_alarm_rate"] == 0.5
    assert s["median_lead_s"] == pytest.approx(1.5)
    assert s["false_warning_pairs_per_vehicle_minute"] == pytest.approx(0.25)


def test_absorbed_scenarios_keep_their_ids_apart() -> None:
    """Regression: both scenarios number from 1; pooled naively, truth 1 of one and truth 1 of
    the other looked like one vehicle tracked by two tracks, halving IDF1."""
    pooled = TrackingScorer()
    for _ in range(2):
        sc = TrackingScorer()
        for k in range(10):
            sc.update([1], [[k, 0]], [1], [[k, 0]])
        pooled.absorb(sc)
    s = pooled.summary()
    assert s["idf1"] == 1.0 and s["mota"] == 1.0 and s["gt_frames"] == 20


def test_average_precision_of_a_hand_checked_case() -> None:
    from vtwin.common.evaluation import average_precision

    # Sorted: right, wrong, right, right of 3 truths. Precision envelope is 1.0 up to recall 1/3
    # (34 of the 101 recall points 0.00..0.33) and 0.75 above (67 points).
    ap = average_precision([0.9, 0.8, 0.7, 0.6], [True, False, True, True], n_truth=3)
    assert ap == pytest.approx((34 * 1.0 + 67 * 0.75) / 101)
    assert average_precision([], [], n_truth=2) == 0.0


def test_detection_scorer_matches_greedily_and_ignores_what_it_should() -> None:
    from vtwin.common.evaluation import DetectionScorer

    sc = DetectionScorer(class_agnostic=True)
    truth = [[0, 0, 10, 10], [20, 0, 30, 10], [40, 0, 50, 10]]
    ignore = [False, False, True]  # the third is too little visible to count
    # Two detections on the first truth (one is a duplicate: wrong), one on the ignored
    # box (neither right nor wrong), one on the second truth at IoU 0.6 and one on nothing.
    boxes = [[0, 0, 10, 10], [0, 0, 10, 9], [40, 0, 50, 10], [22, 0, 30, 10], [60, 0, 70, 10]]
    scores = [0.9, 0.8, 0.95, 0.7, 0.6]
    sc.add(boxes, scores, [0] * 5, truth, [0, 0, 0], ignore)
    # Counted, by score: 0.9 right, 0.8 wrong, 0.7 right (IoU 0.8), 0.6 wrong.
    # Precision 1, 1/2, 2/3, 1/2 at recall 1/2, 1/2, 1, 1; envelope 1 up to 0.5, 2/3 above.
    s = sc.summary()
    assert s["map50"] == pytest.approx((51 * 1.0 + 50 * (2 / 3)) / 101)
    assert s["recall"] == 1.0 and s["truths"] == 2
    # At IoU >= 0.85 the 0.7 detection (IoU 0.8) no longer matches: recall 1/2.
    assert sc.ap(0.85) == pytest.approx(51 / 101)


def test_the_threshold_sweep_hand_checked() -> None:
    from vtwin.common.evaluation import sweep_thresholds

    # Collision at t=5: p 0.3 at 2.0 s, 0.8 at 4.0 s (and 0.9 after contact, which is too late).
    col = CollisionOutcome("a", "collision", {(1, 2): 5.0})
    for t, p in [(2.0, 0.3), (3.0, 0.2), (4.0, 0.8), (6.0, 0.9)]:
        col.record((1, 2), t, p)
    # Safe scenario: one false pair peaking at p 0.4.
    safe = CollisionOutcome("b", "safe", {})
    safe.record((3, 4), 1.0, 0.4)
    rows = sweep_thresholds([col, safe], [0.25, 0.5, 0.85])
    assert [r["collision_recall"] for r in rows] == [1.0, 1.0, 0.0]
    assert [r["false_alarm_rate"] for r in rows] == [1.0, 0.0, 0.0]
    assert rows[0]["median_lead_s"] == 3.0 and rows[1]["median_lead_s"] == 1.0
    assert col.rises[(1, 2)] == [(2.0, 0.3), (4.0, 0.8), (6.0, 0.9)]  # rises only
    assert col.first_at((1, 2), 0.5) == 4.0 and col.first_at((1, 2), 0.95) is None


def test_scenarios_scored_as_blocks_equal_one_scorer_with_their_ids_apart() -> None:
    """absorb() solves each scenario's matching alone; the sums equal the global problem."""
    rng = np.random.default_rng(3)
    one = TrackingScorer(max_dist=3.0)
    parts = []
    for s in range(3):
        part = TrackingScorer(max_dist=3.0)
        for _ in range(15):
            g = np.arange(4)
            gxy = rng.uniform(0, 30, (4, 2))
            t = np.array([0, 1, 2, 5]) + rng.integers(0, 2)
            txy = gxy + rng.normal(0, 1.0, (4, 2))
            part.update(g, gxy, t, txy)
            one.update(g + 100 * s, gxy, t + 100 * s, txy)
        parts.append(part)
    combined = TrackingScorer(max_dist=3.0)
    for p in parts:
        combined.absorb(p)
    a, b = combined.summary(), one.summary()
    assert a.keys() == b.keys()
    for k in a:
        assert a[k] == pytest.approx(b[k], abs=1e-12), k


def _course(t0: float, t1: float, start: tuple[float, float], v: tuple[float, float]):
    t = np.arange(t0, t1, 0.05)
    return t, np.asarray(start) + (t - t0)[:, None] * np.asarray(v)


def test_post_encroachment_of_crossing_courses_is_the_gap_between_their_passes() -> None:
    """A along x through the origin at t = 2 s, B along y through it at t = 3.5 s (10 m/s):
    their courses share the origin 1.5 s apart (less the 1.5 m radius's 0.15 s each way)."""
    ta, xa = _course(0.0, 5.0, (-20.0, 0.0), (10.0, 0.0))
    tb, xb = _course(0.0, 6.0, (0.0, -35.0), (0.0, 10.0))
    pet = post_encroachment(ta, xa, tb, xb, radius=1.5)
    assert pet is not None and 1.2 <= pet <= 1.5
    assert post_encroachment(tb, xb, ta, xa, radius=1.5) == pytest.approx(pet)


def _poses(t: np.ndarray, xy: np.ndarray, v: tuple[float, float]) -> np.ndarray:
    heading = math.atan2(v[1], v[0])
    return np.column_stack([xy, np.full(len(t), heading), np.full(len(t), math.hypot(*v))])


def test_min_time_to_collision_of_two_cars_head_on_is_their_gap_over_their_closing_speed() -> None:
    """60 m apart at 10 m/s each, contact with centres 3 m apart: the time to collision
    shrinks as they close, so the least is at the last frame both are seen."""
    ta, xa = _course(0.0, 1.0, (-30.0, 0.0), (10.0, 0.0))
    tb, xb = _course(0.0, 1.0, (30.0, 0.0), (-10.0, 0.0))
    got = min_time_to_collision(ta, _poses(ta, xa, (10, 0)), tb, _poses(tb, xb, (-10, 0)), 3.0)
    # The least is at the last common frame, 0.95 s on: (57 - 19) / 20.
    assert got == pytest.approx((57.0 - 20.0 * 0.95) / 20.0, abs=1e-9)


def test_min_time_to_collision_of_cars_that_never_close_or_never_meet_is_none() -> None:
    ta, xa = _course(0.0, 2.0, (-30.0, 0.0), (10.0, 0.0))
    tb, xb = _course(0.0, 2.0, (30.0, 5.0), (-10.0, 0.0))  # passing 5 m apart
    assert (
        min_time_to_collision(ta, _poses(ta, xa, (10, 0)), tb, _poses(tb, xb, (-10, 0)), 3.0)
        is None
    )
    tc, xc = _course(5.0, 6.0, (30.0, 0.0), (-10.0, 0.0))  # only once the other has gone
    assert (
        min_time_to_collision(ta, _poses(ta, xa, (10, 0)), tc, _poses(tc, xc, (-10, 0)), 3.0)
        is None
    )


def test_post_encroachment_of_courses_in_adjacent_lanes_is_none() -> None:
    """Two cars passing each other in adjacent lanes 3.2 m apart never share a spot."""
    ta, xa = _course(0.0, 8.0, (-40.0, 0.0), (10.0, 0.0))
    tb, xb = _course(0.0, 8.0, (40.0, 3.2), (-10.0, 0.0))
    assert post_encroachment(ta, xa, tb, xb, radius=1.5) is None
    assert post_encroachment(ta[:0], xa[:0], tb, xb) is None  # a course with no point


def test_post_encroachment_over_long_courses_equals_the_whole_comparison() -> None:
    rng = np.random.default_rng(3)
    ta = np.arange(1300) * 0.05
    xa = np.cumsum(rng.normal(0, 0.5, (1300, 2)), axis=0)
    tb = np.arange(700) * 0.05 + 4.0
    xb = np.cumsum(rng.normal(0, 0.5, (700, 2)), axis=0) + 2.0
    d = np.hypot(*(xa[:, None, :] - xb[None, :, :]).transpose(2, 0, 1))
    i, j = np.nonzero(d <= 1.5)
    want = float(np.min(np.abs(ta[i] - tb[j]))) if len(i) else None
    assert post_encroachment(ta, xa, tb, xb, radius=1.5) == want


def test_post_encroachment_needs_a_time_per_position() -> None:
    with pytest.raises(ValueError, match="one time per position"):
        post_encroachment([0.0, 1.0], [[0.0, 0.0]], [0.0], [[1.0, 1.0]])
