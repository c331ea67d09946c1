"""Suite mixes, signal programs and the conflict measures, without SUMO."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from vtwin.twin.network import Connection, SignalProgram
from vtwin.twin.scenario import ConflictPair, _max_decel, _pet, _right_of_way
from vtwin.twin.suite import DEFAULT_MIX, SuiteOptions, _kinds, parse_mix

ALL = ("rear-end", "red-light", "failure-to-yield", "merge", "scripted")


def test_parse_mix_reads_kind_share_pairs() -> None:
    assert parse_mix("rear-end=0.3, merge=0.7") == (("rear-end", 0.3), ("merge", 0.7))
    assert parse_mix("scripted") == (("scripted", 1.0),)
    with pytest.raises(argparse.ArgumentTypeError, match="number"):
        parse_mix("rear-end=lots")


@pytest.mark.parametrize(
    "mix, error",
    [
        ((("crash", 1.0),), "unknown kind 'crash'"),
        ((("merge", -1.0),), "must be >= 0"),
        ((("merge", 0.0),), "must not all be 0"),
    ],
)
def test_bad_mixes_are_refused_naming_the_problem(mix: tuple, error: str) -> None:
    with pytest.raises(ValueError, match=error):
        SuiteOptions(out=None, mix=mix)  # type: ignore[arg-type]


def test_kinds_follow_the_shares_and_pair_each_collision_with_a_near_miss() -> None:
    kinds = _kinds(100, DEFAULT_MIX, ALL)
    counts = {k: kinds.count(k) for k in set(kinds)}
    assert counts == {"rear-end": 30, "red-light": 20, "failure-to-yield": 30, "merge": 20}
    assert all(kinds[2 * i] == kinds[2 * i + 1] for i in range(50))


def test_kinds_a_network_cannot_stage_are_left_out_or_refused() -> None:
    kinds = _kinds(10, DEFAULT_MIX, ("rear-end", "merge", "scripted"))
    assert set(kinds) == {"rear-end", "merge"}
    with pytest.raises(ValueError, match="can stage none of red-light"):
        _kinds(4, (("red-light", 1.0),), ("rear-end", "scripted"))


def test_signal_program_is_periodic_and_shifted_by_its_offset() -> None:
    prog = SignalProgram("A", 0.0, ((10.0, "Gr"), (2.0, "yr"), (10.0, "rG")))
    assert [prog.state_at(t) for t in (0, 9.9, 10.5, 12.0, 21.9, 22.0)] == [
        "Gr", "Gr", "yr", "rG", "rG", "Gr"
    ]  # fmt: skip
    later = SignalProgram("A", 5.0, prog.phases)
    assert later.state_at(5.0) == "Gr" and later.state_at(4.9) == "rG"


def _link(state: str) -> Connection:
    return Connection("a", "b", 0, 0, None, "s", state=state)


@pytest.mark.parametrize(
    "sig_a, sig_b, states, expected",
    [
        ("r", "G", ("O", "O"), "b"),  # red against green
        ("g", "G", ("o", "O"), "b"),  # a permissive left turn yields to the protected one
        (None, None, ("m", "M"), "b"),  # a minor road yields
        (None, None, ("M", "m"), "a"),
        (None, None, ("M", "M"), None),
    ],
)
def test_right_of_way_by_signal_then_priority(
    sig_a: str | None, sig_b: str | None, states: tuple[str, str], expected: str | None
) -> None:
    pair = ConflictPair("Z", "x", "y", 0, 0, link_a=_link(states[0]), link_b=_link(states[1]))
    assert _right_of_way(pair, sig_a, sig_b) == expected


def test_pet_is_the_gap_between_one_leaving_and_the_other_entering() -> None:
    t = np.arange(0, 10, 0.05)
    at = np.array([0.0, 0.0])
    # a drives along x through the origin at 10 m/s, there at t=3; b along y, there at t=5.
    pa = np.column_stack([10 * (t - 3), np.zeros_like(t)])
    pb = np.column_stack([np.zeros_like(t), 10 * (t - 5)])
    pet = _pet(t, pa, 4.0, t, pb, 4.0, at, radius=1.0)
    # a leaves the 3 m circle at t=3.3, b enters it at t=4.7.
    assert pet == pytest.approx(1.4, abs=0.06)
    assert _pet(t, pa, 4.0, t, pa + [0.0, 0.5], 4.0, at) == 0.0


def test_max_decel_finds_the_hardest_braking() -> None:
    t = np.arange(0, 6, 0.05)
    v = np.clip(12 - 6 * np.clip(t - 2, 0, None), 0, None)  # brakes at 6 m/s^2 from t=2
    pose = np.column_stack([np.zeros((len(t), 3)), v])
    assert _max_decel(t, pose) == pytest.approx(6.0, abs=0.05)
    assert _max_decel(t, pose, until=1.9) == 0.0


def test_a_conflict_driver_held_up_on_its_lead_in_is_not_on_schedule() -> None:
    """A lag the driver can make up by its due time at CATCH_UP of its speed is on schedule;
    a longer one (a red light on the way in) is not, nor is a lead as large."""
    from vtwin.twin.scenario import ScenarioPlan, _on_schedule
    from vtwin.twin.traffic import CATCH_UP, Phase, SimResult, VehicleSpec

    lead = Phase(2.0, 10.0, lead_in=True)
    script = Phase(9.0, 10.0, due_s=7.0)  # 5 s from the end of the lead-in to its due time
    spec = VehicleSpec("s0", ("a", "b"), -3.0, phases=(lead, script))
    plan = ScenarioPlan("s", "collision", 1, (spec,), ConflictPair("Z", "a", "b", 1, 1), 7.0)

    def sim(lag: float) -> SimResult:
        return SimResult(np.zeros(0), [], [], lags={"s0": lag})

    most = CATCH_UP * 10.0 * 5.0  # metres made up by the due time
    assert _on_schedule(plan, sim(0.9 * most)) and _on_schedule(plan, sim(-0.9 * most))
    assert not _on_schedule(plan, sim(1.1 * most)) and not _on_schedule(plan, sim(-1.1 * most))
    assert _on_schedule(plan, SimResult(np.zeros(0), [], []))  # no lead-in: nothing to judge
