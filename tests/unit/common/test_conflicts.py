"""Where paths meet, from their geometry (crossing, merging; not a diverge, a continuation or
opposite lanes), and a junction's rules written by hand turned into the risk model's rules."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vtwin.common.conflicts import JunctionRules, StopLine, path_conflicts, rules_from_hand
from vtwin.common.paths import PathMap, RoutePath
from vtwin.common.rules import RulesError, SiteRules


def _line(pid: str, a: tuple[float, float], b: tuple[float, float], step: float = 0.25):
    n = int(np.hypot(b[0] - a[0], b[1] - a[1]) / step) + 1
    return RoutePath(pid, np.linspace(a, b, n))


def _curve(pid: str, *legs: tuple[float, float]) -> RoutePath:
    pts = [np.linspace(p, q, int(np.hypot(q[0] - p[0], q[1] - p[1]) / 0.25) + 1)[:-1]
           for p, q in zip(legs[:-1], legs[1:], strict=True)]  # fmt: skip
    return RoutePath(pid, np.vstack([*pts, np.array([legs[-1]])]))


NS = _line("ns", (0.0, -60.0), (0.0, 60.0))
EW = _line("ew", (-60.0, 0.0), (60.0, 0.0))


def test_two_roads_cross_where_they_first_come_within_a_metre() -> None:
    (c,) = path_conflicts(PathMap([NS, EW]))
    assert (c.a, c.b, c.kind) == ("ns", "ew", "crossing")
    assert c.s_a == pytest.approx(59.0, abs=0.3) and c.s_b == pytest.approx(59.0, abs=0.3)


def test_a_turn_into_the_road_merges_where_it_joins() -> None:
    # From the south, a right turn into the eastbound lane of EW at x = 5.
    turn = _curve("turn", (5.0, -40.0), (5.0, -5.0), (7.0, -1.0), (10.0, 0.0), (60.0, 0.0))
    (c,) = path_conflicts(PathMap([EW, turn]))
    assert c.kind == "merging" and {c.a, c.b} == {"ew", "turn"}
    seen = c if c.a == "ew" else c.swapped()
    assert 62.0 < seen.s_a < 70.5  # where the turn comes within 1 m, x about 3..10


def test_paths_that_part_continue_or_run_side_by_side_do_not_conflict() -> None:
    straight = _line("straight", (-60.0, 0.0), (60.0, 0.0))
    left = _curve("left", (-60.0, 0.0), (-5.0, 0.0), (0.0, 5.0), (0.0, 60.0))  # parts from it
    onward = _line("onward", (55.0, 0.0), (120.0, 0.0))  # the next zone's path goes on
    back = _line("back", (60.0, 3.5), (-60.0, 3.5))  # the opposite lane
    parallel = _line("parallel", (-60.0, -3.5), (60.0, -3.5))
    assert path_conflicts(PathMap([straight, left, onward, parallel])) == []
    assert path_conflicts(PathMap([straight, back])) == []
    # The left turn does cross the opposite lane.
    (c,) = path_conflicts(PathMap([left, back]))
    assert c.kind == "crossing"


@settings(max_examples=60, deadline=None)
@given(
    angle=st.floats(35.0, 145.0),
    x=st.floats(-20.0, 20.0),
    y=st.floats(-20.0, 20.0),
)
def test_a_crossing_lies_just_before_the_true_intersection_on_both(
    angle: float, x: float, y: float
) -> None:
    """Two straight roads through (x, y) at any angle of 35-145 degrees: one crossing, each
    conflict point before the intersection by at most 1 m / sin(angle) (plus a point's step),
    the same seen from either side."""
    u = np.array([np.cos(np.radians(angle)), np.sin(np.radians(angle))])
    p = np.array([x, y])
    a = _line("a", (x - 50.0, y), (x + 50.0, y))
    b = _line("b", tuple(p - 50 * u), tuple(p + 50 * u))
    (c,) = path_conflicts(PathMap([a, b]))
    (r,) = path_conflicts(PathMap([b, a]))
    assert c.kind == "crossing" == r.kind
    reach = 1.0 / np.sin(np.radians(angle)) + 0.3
    for s in (c.s_a, c.s_b):
        assert 50.0 - reach <= s <= 50.0 + 0.3
    assert (r.a, r.s_a, r.s_b) == ("b", pytest.approx(c.s_b), pytest.approx(c.s_a))


def _hand(*junctions: JunctionRules) -> SiteRules:
    return rules_from_hand(PathMap([NS, EW], rules=SiteRules(turn_counts={"ns": 3.0})), junctions)


def test_rules_by_hand_say_who_gives_way_where_and_keep_the_turn_counts() -> None:
    rules = _hand(
        JunctionRules(
            "J",
            {"ns": ["ew"]},
            (StopLine("ns", at=(0.4, -8.0), tls="T", link=0), StopLine("ew", s=52.0)),
        )
    )
    (c,) = rules.conflicts
    assert (c.a, c.b, c.node, c.yields) == ("ns", "ew", "J", "a")
    assert rules.link("ns", "J").stop_s == pytest.approx(52.0, abs=0.3)
    assert (rules.link("ns", "J").tls, rules.link("ns", "J").link) == ("T", 0)
    assert rules.link("ew", "J").stop_s == 52.0 and rules.link("ew", "J").tls is None
    assert rules.turn_counts == {"ns": 3.0}
    # Named by no one: the two meet as equals (a signal may still decide).
    (c,) = _hand(JunctionRules("J", {})).conflicts
    assert c.yields is None and c.node == ""


@pytest.mark.parametrize(
    ("junction", "message"),
    [
        (JunctionRules("J", {"nx": ["ew"]}), "J.yields names path 'nx', which the path map does "
         "not have (it has ew, ns)"),
        (JunctionRules("J", {"ns": ["ew"], "ew": ["ns"]}), "cannot both give way"),
        (JunctionRules("J", {}, (StopLine("ns"),)), "stop line of 'ns': give 'at' or 's'"),
        (JunctionRules("J", {}, (StopLine("ns", s=3.0, tls="T"),)), "'tls' needs 'link'"),
    ],
)  # fmt: skip
def test_bad_rules_by_hand_name_the_junction_and_the_problem(
    junction: JunctionRules, message: str
) -> None:
    with pytest.raises(RulesError, match="rules: ") as exc:
        _hand(junction)
    assert message in str(exc.value)


def test_giving_way_to_a_path_that_never_meets_it_is_an_error() -> None:
    far = _line("far", (-60.0, 30.0), (60.0, 30.0))
    with pytest.raises(RulesError, match="'far' gives way to 'ew', but the two paths do not"):
        rules_from_hand(PathMap([NS, EW, far]), [JunctionRules("J", {"far": ["ew"]})])
