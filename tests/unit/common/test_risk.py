"""Expectation against intention: a red-light runner is warned, a driver braking to its stop
line is not, a follower closing on a stopped queue is; signals decide who yields."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from vtwin.common.collision import CollisionConfig, CollisionRisk
from vtwin.common.conflicts import JunctionRules, StopLine, rules_from_hand
from vtwin.common.messages import TracksMessage, decode_tracks, encode
from vtwin.common.paths import PathMap, RoutePath
from vtwin.common.pipeline import CollisionStage, predictions_from_tracks, tracks_message
from vtwin.common.prediction import Predictions, travel
from vtwin.common.risk import (
    AlarmRule,
    RiskConfig,
    RiskModel,
    TwinPairs,
    p_goes,
    rear_end_risks,
    same_way_weights,
)
from vtwin.common.rules import PathConflict, PathLink, RulesError, SiteRules

TIMES = 3.0 * np.arange(1, 31) / 30
PATHS = {
    "ns": RoutePath("ns", np.array([[0.0, -60.0], [0.0, 60.0]])),
    "ew": RoutePath("ew", np.array([[-60.0, 0.0], [60.0, 0.0]])),
}
# ns crosses ew at arc length 60 on both; ns yields by priority; both have a stop line at 52.
RULES = SiteRules(
    (PathConflict("ns", "ew", "crossing", 60.0, 60.0, "J", yields="a"),),
    {"ns": (PathLink("J", 52.0, "T", 0),), "ew": (PathLink("J", 52.0, "T", 1),)},
)


def _pred(vehicles: list[tuple[int, str, float, float, float]], braking_forecast: bool = False):
    """One hypothesis per vehicle ``(id, path, s, v, a)``; the forecast at constant speed
    unless ``braking_forecast`` (then it follows ``a``)."""
    ids = [p for p, *_ in vehicles]
    futures, s, v, a, path = [], [], [], [], []
    for _, pid, s0, v0, a0 in vehicles:
        acc = np.array([a0 if braking_forecast else 0.0])
        along = s0 + travel(np.array([v0]), acc, TIMES, 1.5)[0]
        futures.append(PATHS[pid].at(along))
        s.append(s0)
        v.append(v0)
        a.append(a0)
        path.append(["ew", "ns"].index(pid))
    return Predictions(
        owner=np.array(ids, dtype=np.int64),
        path=np.array(path, dtype=np.int64),
        index=np.zeros(len(ids), dtype=np.int64),
        s=np.array(s),
        speed=np.array(v),
        future=np.stack(futures),
        times=TIMES,
        path_ids=("ew", "ns"),
        accel=np.array(a),
    )


def _risk(model: RiskModel, pred: Predictions) -> CollisionRisk | None:
    risks = model.assess(pred)
    return risks[0] if risks else None


# ns at s=36 and 12 m/s meets ew (s=40, 10 m/s) at the crossing in 2 s.
CROSSING = [(1, "ns", 36.0, 12.0, 0.0), (2, "ew", 40.0, 10.0, 0.0)]


def test_red_light_runner_is_warned_and_named_as_the_one_that_must_stop() -> None:
    model = RiskModel(CollisionConfig(), RULES)
    model.set_signal("T", "rG")
    r = _risk(model, _pred(CROSSING))
    assert r is not None and r.p >= 0.5
    assert r.kind == "crossing" and r.yields == 1


def test_driver_braking_to_its_stop_line_is_not_warned() -> None:
    model = RiskModel(CollisionConfig(), RULES)
    model.set_signal("T", "rG")
    # It brakes at 4.6 m/s^2: it stops at 36 + 144 / 9.2 = 51.7 m, before the line. Even
    # with a forecast that ignores the braking, the expectation says it complies.
    braking = [(1, "ns", 36.0, 12.0, -4.6), CROSSING[1]]
    r = _risk(model, _pred(braking))
    assert r is None or r.p < 0.05


def test_rules_written_by_hand_warn_the_runner_and_not_the_driver_braking_to_its_line() -> None:
    """The same junction as RULES, written as a person would for a real site (who gives way,
    stop lines as ground points): the conflict point comes from the geometry, the same
    warnings follow."""
    lines = (StopLine("ns", at=(0.0, -8.0), tls="T", link=0), StopLine("ew", at=(-8.0, 0.0),
             tls="T", link=1))  # fmt: skip
    hand = rules_from_hand(PathMap(list(PATHS.values())), [JunctionRules("J", {"ns": ["ew"]},
                           lines)])  # fmt: skip
    (c,) = hand.conflicts
    assert c.yields == ("a" if c.a == "ns" else "b") and abs(c.s_a - 59.0) < 0.3
    for junction_rules in (RULES, hand):
        model = RiskModel(CollisionConfig(), junction_rules)
        model.set_signal("T", "rG")
        r = _risk(model, _pred(CROSSING))
        assert r is not None and r.p >= 0.5 and r.yields == 1
        r = _risk(model, _pred([(1, "ns", 36.0, 12.0, -4.6), CROSSING[1]]))
        assert r is None or r.p < 0.05


def test_green_for_both_with_priority_to_the_other_and_no_rules_count_as_the_forecast() -> None:
    protected = RiskModel(CollisionConfig(), RULES)
    protected.set_signal("T", "GG")  # neither must yield: the forecast alone
    assert _risk(protected, _pred(CROSSING)).p == pytest.approx(1.0)
    bare = RiskModel(CollisionConfig(), SiteRules())
    assert _risk(bare, _pred(CROSSING)).p == pytest.approx(1.0)


def test_without_a_signal_feed_the_junction_priority_decides() -> None:
    model = RiskModel(CollisionConfig(), RULES)
    far = [(1, "ns", 43.0, 6.0, 0.0), (2, "ew", 60.0 - 10.0 * 17.0 / 6.0, 10.0, 0.0)]
    # ns must yield (priority); 9 m before its stop line at 6 m/s it can still stop at
    # 2 m/s^2: only the floor counts. With ew yielding instead, ew (20 m before its line at
    # 10 m/s, not braking) counts more.
    assert _risk(model, _pred(far)).p == pytest.approx(RiskConfig().floor)
    flipped = SiteRules((dataclasses.replace(RULES.conflicts[0], yields="b"),), RULES.links)
    r = _risk(RiskModel(CollisionConfig(), flipped), _pred(far))
    assert r.yields == 2 and r.p > 2 * RiskConfig().floor


def test_permissive_green_yields_to_protected_green() -> None:
    model = RiskModel(CollisionConfig(), RULES)
    model.set_signal("T", "Gg")  # ns protected, ew permissive: ew must yield
    r = _risk(model, _pred(CROSSING))
    assert r.yields == 2
    assert r.p < 1.0


def test_follower_closing_on_a_stopped_queue_is_warned_and_a_braking_one_is_not() -> None:
    cfg = RiskConfig()
    # 11.5 m bumper to bumper at 13 m/s: stopping takes 7.3 m/s^2.
    closing = _pred([(1, "ns", 34.0, 13.0, 0.0), (2, "ns", 50.0, 0.0, 0.0)])
    (r,) = rear_end_risks(closing, cfg, d=1.5)
    assert r.kind == "rear-end" and r.yields == 1 and r.p > 0.5
    braking = _pred([(1, "ns", 34.0, 13.0, -6.5), (2, "ns", 50.0, 0.0, 0.0)])
    assert rear_end_risks(braking, cfg, d=1.5) == []
    # A leader cruising ahead (not braking) is ordinary following.
    cruising = _pred([(1, "ns", 34.0, 13.0, 0.0), (2, "ns", 45.0, 11.0, 0.0)])
    assert rear_end_risks(cruising, cfg, d=1.5) == []
    # The model reports it too, with the rear-end kind.
    model = RiskModel(CollisionConfig(), RULES)
    assert _risk(model, closing).kind == "rear-end"


# Two lanes of one road (ns north at x=0, sn south at x=-3.2) and a right turn off ns at y=5.
LANES = PathMap(
    [
        RoutePath("ns", np.array([[0.0, -60.0], [0.0, 60.0]])),
        RoutePath("sn", np.array([[-3.2, 60.0], [-3.2, -60.0]])),
        RoutePath("ne", np.array([[0.0, -60.0], [0.0, 5.0], [60.0, 5.0]])),
    ]
)


def _hypotheses(rows: list[tuple[int, str, float, float, float, float]]) -> Predictions:
    """Hypotheses ``(vehicle, path, s, v, a, weight)`` on :data:`LANES`, forecast standing."""
    paths = {p.id: p for p in LANES.paths}
    return Predictions(
        owner=np.array([r[0] for r in rows], dtype=np.int64),
        path=np.array([LANES.index_of[r[1]] for r in rows], dtype=np.int64),
        index=np.zeros(len(rows), dtype=np.int64),
        s=np.array([r[2] for r in rows]),
        speed=np.array([r[3] for r in rows]),
        future=np.stack([np.repeat(paths[r[1]].at(r[2])[None], len(TIMES), 0) for r in rows]),
        times=TIMES,
        path_ids=tuple(LANES.ids),
        weight=np.array([r[5] for r in rows]),
        accel=np.array([r[4] for r in rows]),
    )


def test_a_leader_standing_on_the_opposite_lane_is_not_followed_into() -> None:
    """A follower at 13 m/s, 11.5 m behind a bus standing at y=-10 whose point lies between
    the two lanes (its route posterior: 0.05 on the follower's lane, 0.95 on the opposite one).
    Without the paths' directions the rule takes the bus as standing in the lane; with them,
    only the bus's weight on going the follower's way counts. A leader in the lane, which may
    go straight or turn right later, counts in full."""
    cfg = RiskConfig()
    between = _hypotheses(
        [(1, "ns", 34.0, 13.0, 0.0, 1.0), (2, "ns", 50.0, 0.0, 0.0, 0.05)]
        + [(2, "sn", 70.0, 0.0, 0.0, 0.95)]
    )
    way = same_way_weights(between, LANES)
    np.testing.assert_allclose(way, [1.0, 0.05, 0.95])
    (blind,) = rear_end_risks(between, cfg, d=1.5)
    assert blind.p > 0.5
    (seen,) = rear_end_risks(between, cfg, d=1.5, path_map=LANES)
    assert seen.p == pytest.approx(0.05 * blind.p)
    model = RiskModel(CollisionConfig(), SiteRules(), path_map=LANES)
    assert all(r.p < 0.1 for r in model.assess(between))
    in_lane = _hypotheses(
        [(1, "ns", 34.0, 13.0, 0.0, 1.0), (2, "ns", 50.0, 0.0, 0.0, 0.6)]
        + [(2, "ne", 50.0, 0.0, 0.0, 0.4)]
    )
    way = same_way_weights(in_lane, LANES)
    np.testing.assert_allclose(way, [1.0, 1.0, 1.0])
    (r,) = rear_end_risks(in_lane, cfg, d=1.5, path_map=LANES)
    assert r.p > 0.5


@given(
    s=st.floats(0, 50),
    v=st.floats(0, 20),
    a=st.floats(-8, 2),
    dv=st.floats(0, 5),
)
def test_p_goes_is_a_probability_that_grows_with_speed(
    s: float, v: float, a: float, dv: float
) -> None:
    cfg = RiskConfig()
    stop = np.array([52.0])
    g1 = p_goes(np.array([s]), np.array([v]), np.array([a]), stop, cfg)[0]
    g2 = p_goes(np.array([s]), np.array([v + dv]), np.array([a]), stop, cfg)[0]
    assert cfg.floor <= g1 <= 1.0
    if v >= cfg.stopped_v:
        assert g2 >= g1 - 1e-12


def test_alarm_rule_needs_p_held_for_its_ticks() -> None:
    rule = AlarmRule(0.5, hold=3)

    def tick(p: float) -> float:
        r = CollisionRisk((1, 2), p, 1, 1, ("", ""), (0.0, 0.0), 1.0)
        return rule.update([r])[(1, 2)]

    assert [tick(p) for p in (0.9, 0.9, 0.9, 0.4, 0.9)] == [0.0, 0.0, 0.9, 0.4, 0.4]
    assert rule.update([]) == {}
    with pytest.raises(ValueError, match="hold"):
        AlarmRule(hold=0)


def test_collision_stage_applies_a_signal_from_its_capture_time_on() -> None:
    stage = CollisionStage(CollisionConfig(), lambda xy: "J", RiskModel(CollisionConfig(), RULES))
    pred = _pred(CROSSING)
    msg = _as_message(pred, t=100.0)
    stage.set_signal("T", "GG", t=100.0)
    stage.set_signal("T", "rG", t=100.5)  # not yet at t=100
    _, risks = stage.step(msg)
    assert risks[0].p == pytest.approx(1.0)
    _, risks = stage.step(_as_message(pred, t=100.5))
    assert risks[0].p < 1.0 and risks[0].yields == 1


def _as_message(pred: Predictions, t: float, unseen: tuple[int, ...] = ()) -> TracksMessage:
    """``pred`` as the tracker publishes it, every track seen by a camera this tick but those
    in ``unseen`` (coasting on their forecasts)."""
    from vtwin.common.pipeline import TickResult
    from vtwin.common.tracking import TrackSnapshot

    n = len(pred)
    snap = TrackSnapshot(
        ids=pred.owner.copy(),
        xy=pred.future[:, 0].copy(),
        velocity=np.zeros((n, 2)),
        confirmed=np.ones(n, dtype=bool),
        det=np.array([-1 if i in unseen else k for k, i in enumerate(pred.owner.tolist())]),
        last_hit=np.full(n, t),
    )
    msg = tracks_message(0, TickResult(t, snap, pred), [("c1",)] * n, 3.0)
    return decode_tracks(encode(msg))


def test_a_track_no_camera_sees_raises_no_risk_and_holds_what_it_had() -> None:
    """A coasting track (occluded, or gone from view) cannot start a warning; a pair already
    warned keeps at most the ``p`` it had while the track coasts, and is judged afresh once
    the track is seen again."""
    stage = CollisionStage(CollisionConfig(), lambda xy: "J", RiskModel(CollisionConfig(), RULES))
    crossing = _pred(CROSSING)
    out, risks = stage.step(_as_message(crossing, 1.0, unseen=(2,)))
    assert out == [] and risks == []
    _, seen = stage.step(_as_message(crossing, 1.05))
    assert seen and seen[0].p > 0
    # Coasting now, on a forecast that would raise p: held at what was last published.
    runner = _pred([(1, "ns", 40.0, 14.0, 0.0), (2, "ew", 44.0, 12.0, 0.0)])
    _, fresh = CollisionStage(
        CollisionConfig(), lambda xy: "J", RiskModel(CollisionConfig(), RULES)
    ).step(_as_message(runner, 1.1))
    out, held = stage.step(_as_message(runner, 1.1, unseen=(2,)))
    assert fresh[0].p > seen[0].p
    assert held[0].p == pytest.approx(seen[0].p) and held[0].alarm_level <= seen[0].p + 1e-12
    assert [m.p for m in out] == [held[0].p]
    _, again = stage.step(_as_message(runner, 1.15))
    assert again[0].p == pytest.approx(fresh[0].p)


def test_hypothesis_kinematics_survive_the_wire() -> None:
    pred = _pred(CROSSING)
    back = predictions_from_tracks(_as_message(pred, 1.0))
    order = np.argsort(back.owner)
    assert np.allclose(back.s[order], [36.0, 40.0])
    assert np.allclose(back.speed[order], [12.0, 10.0])
    assert np.allclose(back.accel[order], 0.0)


def test_rules_round_trip_and_bad_rules_name_the_entry() -> None:
    doc = RULES.to_dict()
    back = SiteRules.from_dict(doc, {"ns", "ew"})
    assert back.conflicts == RULES.conflicts and back.links == RULES.links
    assert back.conflict("ew", "ns").yields == "b"
    bad = {**doc, "conflicts": [{**doc["conflicts"][0], "b": "nope"}]}
    with pytest.raises(RulesError, match=r"conflicts\[0\]\.b names path 'nope'"):
        SiteRules.from_dict(bad, {"ns", "ew"})
    with pytest.raises(RulesError, match="s_a must be a number"):
        SiteRules.from_dict({"conflicts": [{**doc["conflicts"][0], "s_a": "x"}]}, None)
    with pytest.raises(RulesError, match="yields"):
        PathConflict("a", "b", "crossing", 1.0, 1.0, yields="c")


def test_paths_file_keeps_its_rules(tmp_path) -> None:
    pmap = PathMap(list(PATHS.values()), rules=RULES)
    pmap.save(tmp_path / "paths.json")
    back = PathMap.load(tmp_path / "paths.json")
    assert back.rules.conflicts == RULES.conflicts
    # A map without rules writes none and reads back without.
    PathMap(list(PATHS.values())).save(tmp_path / "bare.json")
    assert not PathMap.load(tmp_path / "bare.json").rules


def test_predicted_pet_warns_a_runner_before_the_forecasts_meet() -> None:
    # ns runs the red at 14 m/s, 28 m before its line: it reaches the crossing (s=60) in
    # 36 / 14 = 2.57 s; ew (green, 10 m/s) 0.7 s later, 7 m short of it when ns is there.
    # The forecasts do not meet (1.5 m, 0.3 s); the predicted post-encroachment time is 0.7 s.
    runner = [(1, "ns", 24.0, 14.0, 0.0), (2, "ew", 60.0 - 10.0 * (36 / 14 + 0.7), 10.0, 0.0)]
    off = RiskModel(CollisionConfig(), RULES, RiskConfig(ppet_s=None))
    off.set_signal("T", "rG")
    assert _risk(off, _pred(runner)) is None
    on = RiskModel(CollisionConfig(), RULES, RiskConfig(ppet_s=0.8))
    on.set_signal("T", "rG")
    r = _risk(on, _pred(runner))
    assert r is not None and r.yields == 1 and r.p > 0.3
    # The same two with green for ns: nobody must yield, the pPET test does not apply.
    on.set_signal("T", "GG")
    assert _risk(on, _pred(runner)) is None
    # And 1.5 s apart: no conflict.
    apart = [runner[0], (2, "ew", 60.0 - 10.0 * (36 / 14 + 1.5), 10.0, 0.0)]
    on.set_signal("T", "rG")
    assert _risk(on, _pred(apart)) is None


def test_a_priority_driver_braking_for_a_runner_does_not_take_the_warning_away() -> None:
    # ns runs the red at 12 m/s, 2 s from the crossing; ew, with green, brakes at 3 m/s^2
    # 20 m before it (10 m/s): at that rate it would stop at 16.7 m, short of the point, but
    # braking is its answer to the runner. Held at its speed it arrives 0 s after ns.
    runner = [(1, "ns", 36.0, 12.0, 0.0), (2, "ew", 40.0, 10.0, -3.0)]
    for hold, warned in ((False, False), (True, True)):
        model = RiskModel(CollisionConfig(), RULES, RiskConfig(ppet_hold=hold))
        model.set_signal("T", "rG")
        r = _risk(model, _pred(runner, braking_forecast=True))
        assert (r is not None and r.p >= 0.5) is warned, (hold, r)
    # The runner's own braking still counts, through P(goes): braking to its line, it is not.
    model = RiskModel(CollisionConfig(), RULES)
    model.set_signal("T", "rG")
    stopping = [(1, "ns", 36.0, 12.0, -4.6), (2, "ew", 40.0, 10.0, 0.0)]
    r = _risk(model, _pred(stopping, braking_forecast=True))
    assert r is None or r.p < 0.1


def test_arrival_times_brake_stop_and_pass() -> None:
    from vtwin.common.risk import _arrival

    t = _arrival(
        np.array([20.0, 20.0, 20.0, -1.0, -5.0, 20.0]),
        np.array([10.0, 10.0, 10.0, 5.0, 5.0, 10.0]),
        np.array([0.0, -5.0, 2.0, 0.0, 0.0, np.nan]),
    )
    assert t[0] == pytest.approx(2.0)
    assert np.isinf(t[1])  # stops after 10 m
    assert t[2] == pytest.approx((-10 + np.sqrt(100 + 80)) / 2)
    assert t[3] == 0.0 and np.isinf(t[4])  # on the point now / long past it
    assert t[5] == pytest.approx(2.0)  # unknown acceleration: constant speed


def test_every_message_the_stage_publishes_decodes() -> None:
    """Regression: rear-end risks once had empty path names, which every subscriber (watch,
    the logger) rejected."""
    from vtwin.common.messages import decode_collision

    stage = CollisionStage(CollisionConfig(), lambda xy: "J", RiskModel(CollisionConfig(), RULES))
    closing = _pred([(1, "ns", 34.0, 13.0, 0.0), (2, "ns", 50.0, 0.0, 0.0)])
    out, risks = stage.step(_as_message(closing, 1.0))
    assert [r.kind for r in risks] == ["rear-end"]
    for m in out:
        assert decode_collision(encode(m)) == m
        assert m.paths == ("ns", "ns") and m.kind == "rear-end" and m.yields == 1
    cleared, _ = stage.step(_as_message(_pred([(3, "ew", 0.0, 5.0, 0.0)]), 1.05))
    assert [(m.p, m.kind) for m in cleared] == [(0.0, "rear-end")]
    assert decode_collision(encode(cleared[0])) == cleared[0]


# A slip road joining a main road: "ramp" merges into "main" at (0, 0), arc length 60 on main
# and 50 on ramp; the ramp gives way.
MERGE_PATHS = {
    "main": RoutePath("main", np.array([[-60.0, 0.0], [60.0, 0.0]])),
    "ramp": RoutePath("ramp", np.array([[-30.0, -40.0], [0.0, 0.0], [60.0, 0.0]])),
}
MERGE_RULES = SiteRules((PathConflict("ramp", "main", "merging", 50.0, 60.0, "M", yields="a"),))


def _merge_pred(vehicles: list[tuple[int, str, float, float, float]]) -> Predictions:
    """One hypothesis per vehicle ``(id, path, s, v, a)`` on the slip road's paths, each
    forecast with its acceleration."""
    order = ("main", "ramp")
    futures = [
        MERGE_PATHS[p].at(s0 + travel(np.array([v0]), np.array([a0]), TIMES, 1.5)[0])
        for _, p, s0, v0, a0 in vehicles
    ]
    return Predictions(
        owner=np.array([k for k, *_ in vehicles], dtype=np.int64),
        path=np.array([order.index(p) for _, p, *_ in vehicles], dtype=np.int64),
        index=np.zeros(len(vehicles), dtype=np.int64),
        s=np.array([s for *_, s, _, _ in vehicles]),
        speed=np.array([v for *_, v, _ in vehicles]),
        future=np.stack(futures),
        times=TIMES,
        path_ids=order,
        accel=np.array([a for *_, a in vehicles]),
    )


@pytest.mark.parametrize(
    ("vehicles", "old_at_least", "new_at_most", "new_at_least"),
    [
        # The main-road car (14 m/s, 12 m out) passes first; the merging one (7.7 m/s, 9.5 m
        # out, speeding up at 2 m/s^2) only has to ease off to slot in a car length behind.
        ([(1, "main", 48.0, 14.0, 0.0), (2, "ramp", 40.5, 7.7, 2.0)], 0.5, 0.05, 0.0),
        # The merging car (14 m/s, 3 m out) goes first, 3 m ahead of a main-road car (16 m/s,
        # 11 m out) that need only brake at 0.65 m/s^2 to stay behind: ordinary driving.
        ([(1, "main", 49.0, 16.0, 0.0), (2, "ramp", 47.0, 14.0, 0.0)], 0.5, 0.05, 0.0),
        # The merging car (6 m/s, 3 m out) pulls out in front of a main-road car at 16 m/s
        # 15 m out, which would have to brake at 20 m/s^2: warned, as before.
        ([(1, "main", 45.0, 16.0, 0.0), (2, "ramp", 47.0, 6.0, 0.0)], 0.5, 1.0, 0.9),
    ],
)
def test_a_merge_counts_how_hard_the_second_one_must_brake_to_follow_the_first(
    vehicles: list[tuple[int, str, float, float, float]],
    old_at_least: float,
    new_at_most: float,
    new_at_least: float,
) -> None:
    """merge_follow (an option, off by default): whoever reaches the merge point second follows
    the first into the lane;
    the merge is a danger when that takes hard braking, not when the two merely arrive close
    together (which the crossing test, the previous rule, counted as a collision)."""
    pred = _merge_pred(vehicles)
    old = _risk(RiskModel(CollisionConfig(), MERGE_RULES, RiskConfig(merge_follow=False)), pred)
    assert old is not None and old.p >= old_at_least and old.kind == "merging"
    new = _risk(RiskModel(CollisionConfig(), MERGE_RULES, RiskConfig(merge_follow=True)), pred)
    p = 0.0 if new is None else new.p
    assert new_at_least <= p <= new_at_most
    if new is not None:
        assert new.yields == 2


def test_a_merge_on_red_is_judged_by_stopping() -> None:
    """On a red light the one that must stop complies by stopping, not by fitting in: the
    easy merge above is warned as before when its light is red."""
    rules = SiteRules(MERGE_RULES.conflicts, {"ramp": (PathLink("M", 45.0, "T", 0),)})
    model = RiskModel(CollisionConfig(), rules, RiskConfig(merge_follow=True))
    pred = _merge_pred([(1, "main", 48.0, 14.0, 0.0), (2, "ramp", 40.5, 7.7, 2.0)])
    model.set_signal("T", "r")
    r = _risk(model, pred)
    assert r is not None and r.p >= 0.5
    model.set_signal("T", "G")
    r = _risk(model, pred)
    assert r is None or r.p <= 0.05


def test_twin_pairs_are_born_beside_each_other_and_released_once_apart() -> None:
    twins = TwinPairs(8.5)
    # Tracks there at the first update were not born then (a service starting on a busy site).
    assert twins.update({1: (0.0, 0.0), 2: (5.0, 0.0)}) == set()
    # 3 is confirmed 4 m behind 1 (and 9 m from 2): a twin of 1; 4 comes into view 30 m away.
    assert twins.update({1: (1.0, 0.0), 2: (6.0, 0.0), 3: (-3.0, 0.0), 4: (31.0, 0.0)}) == {(1, 3)}
    assert twins.update({1: (2.0, 0.0), 2: (7.0, 0.0), 3: (-5.0, 0.0), 4: (30.0, 0.0)}) == {(1, 3)}
    # Once 8.5 m apart they are two vehicles, and coming close again does not make them twins.
    assert twins.update({1: (3.0, 0.0), 2: (8.0, 0.0), 3: (-5.5, 0.0), 4: (29.0, 0.0)}) == set()
    assert twins.update({1: (4.0, 0.0), 2: (9.0, 0.0), 3: (0.0, 0.0), 4: (28.0, 0.0)}) == set()
    # Two born together beside each other; a pair is dropped when one of its tracks ends.
    assert twins.update({1: (5.0, 0.0), 5: (40.0, 0.0), 6: (40.0, 3.0)}) == {(5, 6)}
    assert twins.update({5: (41.0, 0.0)}) == set()
    # Off: nothing is a twin.
    off = TwinPairs(0.0)
    off.update({1: (0.0, 0.0)})
    assert off.update({1: (0.0, 0.0), 2: (0.0, 0.0)}) == set()


def test_a_twin_that_lags_behind_a_stopping_vehicle_stays_a_twin_until_the_release() -> None:
    """Regression (held-out video): a twin confirmed 6 m behind a vehicle that was stopping
    lagged to 9.3 m, then closed in again and was warned against it as rear-end."""
    twins = TwinPairs(8.5, 12.0)
    twins.update({1: (0.0, 0.0)})
    track = [(-6.1, True), (-9.3, True), (-6.1, True), (-12.5, False), (-6.0, False)]
    for x, twin in track:
        assert twins.update({1: (0.0, 0.0), 2: (x, 0.0)}) == ({(1, 2)} if twin else set())
    assert RiskModel(CollisionConfig(), RULES).twins.release == RiskConfig().twin_release_m


def test_twin_pairs_reject_bad_input() -> None:
    with pytest.raises(ValueError, match="radius_m"):
        TwinPairs(-1.0)
    with pytest.raises(ValueError, match="release_m"):
        TwinPairs(8.5, 6.0)
    with pytest.raises(ValueError, match="twin_release_m"):
        RiskConfig(twin_m=8.5, twin_release_m=float("inf"))
    with pytest.raises(ValueError, match="twin_m"):
        RiskConfig(twin_m=float("nan"))
    twins = TwinPairs()
    with pytest.raises(ValueError, match="finite"):
        twins.update({1: (float("nan"), 0.0)})
    assert twins.update({}) == set()


def _within(positions: dict[int, tuple[float, float]], r: float) -> set[tuple[int, int]]:
    return {
        (a, b)
        for a in positions
        for b in positions
        if a < b and np.hypot(*np.subtract(positions[a], positions[b])) < r
    }


@given(
    st.lists(
        st.dictionaries(
            st.integers(0, 12),
            st.tuples(st.floats(-30, 30), st.floats(-30, 30)),
            max_size=8,
        ),
        min_size=1,
        max_size=12,
    )
)
def test_twin_pairs_are_live_close_and_born_close(ticks) -> None:
    """Every pair given is of two tracks live now, closer than the release distance now, and
    the younger was born closer than the radius to the other, which was live then; the pairs
    are exactly those that have stayed within the release distance every tick since."""
    radius, release = 8.5, 12.0
    twins = TwinPairs(radius, release)
    expected: set[tuple[int, int]] = set()
    previous: set[int] | None = None
    for positions in ticks:
        got = twins.update(positions)
        close = _within(positions, radius)
        expected &= _within(positions, release)
        if previous is not None:
            expected |= {(a, b) for a, b in close if (a in previous) != (b in previous)}
            expected |= {(a, b) for a, b in close if a not in previous and b not in previous}
        previous = set(positions)
        assert got == expected


def test_a_track_born_beside_a_braking_vehicle_raises_no_risk_against_it() -> None:
    """A second track of one vehicle (born a few metres behind it) closing on it looks like a
    follower that cannot stop; it raises no risk against its own vehicle, while a vehicle
    coming into view far behind the same leader does, and so does the twin once it is as far
    apart as two vehicles."""
    leader = (2, "ns", 50.0, 0.0, 0.0)

    def stage() -> CollisionStage:
        s = CollisionStage(CollisionConfig(), lambda xy: "J", RiskModel(CollisionConfig(), RULES))
        s.step(_as_message(_pred([leader]), 1.0))
        return s

    twin = stage()
    _, risks = twin.step(_as_message(_pred([(1, "ns", 43.5, 13.0, 0.0), leader]), 1.05))
    assert risks == []
    _, apart = twin.step(_as_message(_pred([(1, "ns", 34.0, 13.0, 0.0), leader]), 1.1))
    assert [r.ids for r in apart] == [(1, 2)] and apart[0].kind == "rear-end"
    far = stage()
    _, risks = far.step(_as_message(_pred([(1, "ns", 34.0, 13.0, 0.0), leader]), 1.05))
    assert [r.ids for r in risks] == [(1, 2)] and risks[0].p > 0.5
    # Without positions (the model alone) every pair counts, as before.
    model = RiskModel(CollisionConfig(), RULES)
    assert _risk(model, _pred([(1, "ns", 43.5, 13.0, 0.0), leader])) is not None
