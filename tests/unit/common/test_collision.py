from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from tests.helpers import line, predictions
from vtwin.common.collision import CollisionConfig, assess_collisions
from vtwin.common.reference import collision_reference

T = 3.0
TIMES = np.linspace(0.0, T, 31)  # the reference's t_k = (k - 1) / (M - 1) * T
CFG = CollisionConfig(d=2.0, dt=0.25)


def _turn(
    start: tuple[float, float],
    speed: float,
    turn_at: float,
    heading_after: tuple[int, int],
    times: np.ndarray,
) -> np.ndarray:
    """North from ``start`` at ``speed``; at ``turn_at`` seconds continue along heading_after."""
    pts = line(start, (0.0, speed), np.minimum(times, turn_at))
    after = np.maximum(times - turn_at, 0.0)[:, None] * speed * np.asarray(heading_after, float)
    return pts + after


def _worked_example(hyps_of_a: list[str], delay_b: float = 0.0) -> dict:
    """The paper's Results case: A (id 4) goes straight, B (id 2) crosses its path.

    A's candidate futures are straight, left and right; left and right leave A's approach
    10 m before the crossing point, so only straight meets B, which arrives at the same time.
    """
    a = {
        "S_straight": line((0.0, -15.0), (0.0, 10.0), TIMES),
        "S_left": _turn((0.0, -15.0), 10.0, 0.5, (-1, 0), TIMES),
        "S_right": _turn((0.0, -15.0), 10.0, 0.5, (1, 0), TIMES),
    }
    b = {"E_straight": line((15.0 + 10.0 * delay_b, 0.0), (-10.0, 0.0), TIMES)}
    return {4: {p: a[p] for p in hyps_of_a}, 2: b}


STAGES = [
    (["S_straight", "S_left", "S_right"], 1 / 3),
    (["S_straight", "S_left"], 1 / 2),
    (["S_straight"], 1.0),
]


@pytest.mark.parametrize(("hyps", "p"), STAGES)
def test_papers_worked_example_probability_rises_as_hypotheses_are_eliminated(
    hyps: list[str], p: float
) -> None:
    """1/3 -> 1/2 -> 1 as vehicle 4's path hypotheses are eliminated; default and reference."""
    futures = _worked_example(hyps)
    (ours,) = assess_collisions(predictions(futures, TIMES), CFG)
    (ref,) = collision_reference(futures, CFG.d, CFG.dt, T)
    for risk in (ours, ref):
        assert risk.ids == (2, 4)
        assert risk.p == pytest.approx(p)
        assert risk.n_comb == len(hyps) and risk.n_col == 1
    assert ours.paths == ("E_straight", "S_straight")
    assert ours.at == pytest.approx((0.0, 0.0), abs=1.0)
    assert ours.in_s == pytest.approx(1.5, abs=0.15)


@pytest.mark.parametrize("delay", [0.6, 1.0, 2.0])
def test_paths_that_cross_at_times_more_than_dt_apart_give_zero(delay: float) -> None:
    """The safe case: the futures cross in space, but B reaches the crossing later."""
    futures = _worked_example(["S_straight", "S_left", "S_right"], delay_b=delay)
    assert assess_collisions(predictions(futures, TIMES), CFG) == []
    assert collision_reference(futures, CFG.d, CFG.dt, T) == []


def test_meeting_point_is_the_earliest_of_all_colliding_combinations() -> None:
    """Documented difference: the reference reports the first combination its loops find."""
    a = {
        "late": line((0.0, -25.0), (0.0, 10.0), TIMES),
        "soon": line((0.0, -5.0), (0.0, 10.0), TIMES),
    }
    b = {"x": line((5.0, 0.0), (-10.0, 0.0), TIMES), "y": line((25.0, 0.0), (-10.0, 0.0), TIMES)}
    (risk,) = assess_collisions(predictions({1: a, 2: b}, TIMES), CFG)
    assert risk.paths == ("soon", "x")
    assert risk.in_s == pytest.approx(0.5, abs=0.15)


def _random_futures(draw: st.DrawFn, n_veh: int) -> dict:
    futures = {}
    for v in range(n_veh):
        hyps = {}
        for h in range(draw(st.integers(1, 3))):
            start = (draw(st.floats(-15, 15)), draw(st.floats(-15, 15)))
            vel = (draw(st.floats(-12, 12)), draw(st.floats(-12, 12)))
            hyps[f"p{h}"] = line(start, vel, TIMES[::3])
        futures[v + 1] = hyps
    return futures


@st.composite
def scenes(draw: st.DrawFn) -> tuple[dict, float, float]:
    n_veh = draw(st.integers(1, 5))
    dt = draw(st.floats(0.01, 0.9))
    # |t_k - t_l| == dt exactly is a floating-point tie that either side may break either way.
    step = TIMES[3] - TIMES[0]
    assume(abs(dt / step - round(dt / step)) > 1e-6)
    return _random_futures(draw, n_veh), draw(st.floats(0.5, 4.0)), dt


@settings(max_examples=120, deadline=None)
@given(scenes())
def test_default_equals_the_reference_on_random_scenes(scene: tuple[dict, float, float]) -> None:
    """Same pairs, p, N_comb and N_col as Alg. 5 as written."""
    futures, d, dt = scene
    times = TIMES[::3]
    cfg = CollisionConfig(d=d, dt=dt, comfortable_decel=None)
    ours = assess_collisions(predictions(futures, times), cfg)
    ref = collision_reference(futures, d, dt, float(times[-1]))
    assert [(r.ids, r.n_comb, r.n_col) for r in ours] == [(r.ids, r.n_comb, r.n_col) for r in ref]
    for r in ours:
        assert 0.0 < r.p <= 1.0
        assert r.ids[0] < r.ids[1]
        assert 0.0 <= r.in_s <= times[-1]


@settings(max_examples=80, deadline=None)
@given(scenes())
def test_probability_is_symmetric_in_the_pair(scene: tuple[dict, float, float]) -> None:
    """Relabelling the vehicles (which reverses every pair's order) changes no probability."""
    futures, d, dt = scene
    times = TIMES[::3]
    cfg = CollisionConfig(d=d, dt=dt)
    ours = {r.ids: r.p for r in assess_collisions(predictions(futures, times), cfg)}
    flipped = {100 - v: hyp for v, hyp in futures.items()}
    theirs = {r.ids: r.p for r in assess_collisions(predictions(flipped, times), cfg)}
    assert {(100 - b, 100 - a): p for (a, b), p in theirs.items()} == pytest.approx(ours)


@settings(max_examples=40, deadline=None)
@given(st.data())
def test_a_lone_vehicle_never_collides(data: st.DataObject) -> None:
    futures = _random_futures(data.draw, 1)
    assert assess_collisions(predictions(futures, TIMES[::3]), CFG) == []


def test_many_vehicles_are_chunked_without_changing_the_answer() -> None:
    rng = np.random.default_rng(5)
    futures = {
        v: {"p": line(rng.uniform(-30, 30, 2), rng.uniform(-10, 10, 2), TIMES)}
        for v in range(1, 60)
    }
    pred = predictions(futures, TIMES)
    whole = assess_collisions(pred, CollisionConfig(d=2.0, dt=0.25))
    chunked = assess_collisions(pred, CollisionConfig(d=2.0, dt=0.25, chunk=7))
    assert whole == chunked
    assert len(whole) > 0


@pytest.mark.parametrize(
    ("kwargs", "name"), [({"d": 0}, "d"), ({"dt": -1}, "dt"), ({"chunk": 0}, "chunk")]
)
def test_bad_collision_config_names_the_argument(kwargs: dict, name: str) -> None:
    with pytest.raises(ValueError, match=f"^{name} must"):
        CollisionConfig(**kwargs)


def _following(gap: float, v_follow: float, v_lead: float) -> dict:
    lead = line((gap, 0.0), (v_lead, 0.0), TIMES)
    follow = line((0.0, 0.0), (v_follow, 0.0), TIMES)
    return {1: {"lane": follow}, 2: {"lane": lead}}


def test_a_follower_that_can_brake_comfortably_is_no_risk() -> None:
    """Documented difference: a car approaching a queue 25 m ahead at 10 m/s closing speed
    needs 2 m/s^2 to stop behind it; the paper's test calls it a certain collision."""
    scene = predictions(_following(25.0, 10.0, 0.0), TIMES)
    scene = dataclasses.replace(scene, speed=np.array([10.0, 0.0]))
    assert assess_collisions(scene, CollisionConfig(comfortable_decel=None))[0].p == 1.0
    assert assess_collisions(scene, CollisionConfig(comfortable_decel=3.0, same_way="brake")) == []


def test_a_follower_closing_too_fast_to_brake_is_still_a_risk() -> None:
    """8 m behind, closing at 12 m/s: stopping in time needs about 20 m/s^2."""
    scene = predictions(_following(8.0, 14.0, 2.0), TIMES)
    scene = dataclasses.replace(scene, speed=np.array([14.0, 2.0]))
    (risk,) = assess_collisions(scene, CollisionConfig(comfortable_decel=3.0, same_way="brake"))
    assert risk.p == 1.0
    assert assess_collisions(scene, CollisionConfig(same_way="count"))[0].p == 1.0
    # The default leaves every same-way conflict to the driver behind.
    assert assess_collisions(scene, CollisionConfig()) == []


def test_same_way_rule_leaves_a_crossing_conflict_alone() -> None:
    """Two vehicles crossing at right angles meet at the origin after 1 s: every same-way
    setting warns."""
    a = line((-10.0, 0.0), (10.0, 0.0), TIMES)
    b = line((0.0, -10.0), (0.0, 10.0), TIMES)
    scene = predictions({1: {"east": a}, 2: {"north": b}}, TIMES)
    scene = dataclasses.replace(scene, speed=np.array([10.0, 10.0]))
    for rule in ("ignore", "brake", "count"):
        (risk,) = assess_collisions(scene, CollisionConfig(same_way=rule))
        assert risk.p == 1.0 and risk.in_s == pytest.approx(1.0, abs=0.15)


def test_unknown_same_way_rule_is_named() -> None:
    with pytest.raises(ValueError, match="same_way must be"):
        CollisionConfig(same_way="sometimes")


def test_two_standing_vehicles_give_the_same_answer_in_either_order() -> None:
    """Regression (found by the symmetry property): with one vehicle standing and one creeping
    1 mm per step, the braking test took the creeping one's heading in one order and no heading
    in the other, so the pair collided or not depending on which was listed first."""
    still = line((0.0, 0.0), (0.0, 0.0), TIMES[::3])
    creep = line((0.0, 0.0), (0.0, 0.006), TIMES[::3])
    one = assess_collisions(predictions({1: {"a": still}, 2: {"b": creep}}, TIMES[::3]), CFG)
    two = assess_collisions(predictions({1: {"b": creep}, 2: {"a": still}}, TIMES[::3]), CFG)
    assert [r.p for r in one] == [r.p for r in two] == []


def test_time_to_collision_of_hand_checked_cases() -> None:
    from vtwin.common.collision import time_to_collision

    # Head-on, 20 m apart, closing at 10 m/s, radius 2: contact when 2 m apart, after 1.8 s.
    # Already within the radius: 0. Parallel at 5 m: never. Moving apart: never.
    ttc = time_to_collision(
        [[20, 0], [1, 0], [0, 5], [10, 0]],
        [[-10, 0], [0, 0], [1, 0], [5, 0]],
        radius=2.0,
    )
    assert ttc[0] == pytest.approx(1.8) and ttc[1] == 0.0
    assert np.isinf(ttc[2]) and np.isinf(ttc[3])


def test_ttc_baseline_warns_a_crossing_pair_and_not_a_far_one() -> None:
    from vtwin.common.collision import ttc_risks

    ids = np.array([4, 2, 9])
    xy = np.array([[-10.0, 0.0], [0.0, 10.0], [100.0, 100.0]])
    vel = np.array([[10.0, 0.0], [0.0, -10.0], [0.0, 10.0]])
    (risk,) = ttc_risks(ids, xy, vel, radius=1.5, horizon_s=3.0)
    assert risk.ids == (2, 4) and risk.p == 1.0
    assert 0.8 < risk.in_s < 1.0  # they meet at the origin after 1 s, 1.5 m before that
    assert ttc_risks(ids, xy, vel, radius=1.5, horizon_s=0.5) == []


@settings(max_examples=150, deadline=None)
@given(scenes(), st.data())
def test_the_array_form_of_alg5_gives_the_literal_summary(
    scene: tuple[dict, float, float], data: st.DataObject
) -> None:
    """``literal=False`` decides combinations in one array operation: the same summary as the
    loops as written, the meeting point and its paths included, with futures of any length."""
    futures, d, dt = scene
    horizon = float(TIMES[::3][-1])
    for hyps in futures.values():
        for p in list(hyps):
            hyps[p] = hyps[p][: data.draw(st.integers(0, len(hyps[p])))]
    assert collision_reference(futures, d, dt, horizon, literal=False) == collision_reference(
        futures, d, dt, horizon
    )
