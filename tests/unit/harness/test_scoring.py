"""Scoring figures computed from per-scenario reports."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from vtwin.harness.scoring import GHOST_M, ScenarioRun, false_alarm_causes, seen_in_time


def _col(seen_s: float, lead_s: float | None, tracked_s: float | None = None) -> dict[str, Any]:
    return {
        "seen_s": seen_s,
        "tracked_s": seen_s if tracked_s is None else tracked_s,
        "lead_s": lead_s,
        "warned_before": lead_s is not None,
    }


def test_seen_in_time_keeps_the_collisions_in_view_long_enough() -> None:
    per = [
        {"collisions": [_col(5.0, 2.0), _col(0.8, None)]},
        {"collisions": [_col(3.0, None)]},
        {"collisions": []},
        {"collisions": [_col(4.0, 1.0), _col(2.9, 0.4)]},
    ]
    got = seen_in_time(per, 3.0)
    assert got["collisions"] == 3 and got["of"] == 5
    assert got["collision_recall"] == pytest.approx(2 / 3)
    assert got["median_lead_s"] == pytest.approx(1.5)


def test_seen_in_time_says_how_long_tracks_took_after_both_were_in_view() -> None:
    per = [
        {"collisions": [_col(5.0, 2.0, tracked_s=4.0), _col(3.5, None, tracked_s=2.5)]},
        {"collisions": [_col(2.0, 0.4, tracked_s=1.5)]},
    ]
    got = seen_in_time(per, 3.0)
    assert got["collisions"] == 2 and got["tracked"] == 1
    assert got["median_track_delay_s"] == pytest.approx(1.0)


def test_seen_in_time_without_such_collisions_says_none() -> None:
    got = seen_in_time([{"collisions": [_col(1.0, 0.5)]}], 3.0)
    assert got["collisions"] == 0 and got["collision_recall"] is None
    assert got["median_lead_s"] is None


def _fp(cause: str, pet: float | None) -> dict[str, Any]:
    return {"cause": cause, "true_pet_s": pet}


def test_background_false_alarms_split_by_whether_the_true_courses_met() -> None:
    """A background pair whose courses never met was warned of a route not taken (apart); one
    whose courses met was a conflict that a driver gave way in (crossed). Safe scenarios only."""
    per = [
        {"label": "safe", "false_pairs": [_fp("background", None)]},
        {"label": "safe", "false_pairs": [_fp("background", 2.5), _fp("background", None)]},
        {"label": "safe", "false_pairs": [_fp("spurious", None)]},
        {"label": "safe", "false_pairs": []},
        {"label": "collision", "false_pairs": [_fp("background", 1.2)]},
    ]
    got = false_alarm_causes(per)
    assert got["false_alarm_background"] == pytest.approx(2 / 4)
    assert got["false_alarm_background_apart"] == pytest.approx(2 / 4)
    assert got["false_alarm_background_crossed"] == pytest.approx(1 / 4)
    assert got["false_alarm_spurious"] == pytest.approx(1 / 4)


def test_the_rate_without_conflicts_leaves_out_only_safe_scenarios_whose_every_pair_was_one() -> (
    None
):
    """A scenario counts without conflicts only where one of its false pairs was not a
    serious conflict; the plain rate counts every falsely warned safe scenario."""
    conflict = {**_fp("near-miss", 1.4), "conflict": True}
    per = [
        {"label": "safe", "false_pairs": [conflict]},
        {
            "label": "safe",
            "false_pairs": [conflict, {**_fp("background", None), "conflict": False}],
        },
        {"label": "safe", "false_pairs": [_fp("spurious", None)]},  # no flag: not a conflict
        {"label": "safe", "false_pairs": []},
    ]
    got = false_alarm_causes(per)
    assert got["false_alarm_rate_without_conflicts"] == pytest.approx(2 / 4)
    assert got["false_alarm_rate_without_near_collisions"] == pytest.approx(3 / 4)


def test_a_track_of_no_vehicle_is_named_by_the_nearest_true_vehicle() -> None:
    """Twin of a followed vehicle, dragged off one no track follows, beside one under the
    visibility floor, or no vehicle near (a false detection that lasted)."""
    vehicles = np.array([10, 11, 12])
    xy = np.array([[0.0, 0.0], [30.0, 0.0], [60.0, 0.0]])
    observable = {10, 11}
    to_truth = {1: 10}  # track 1 follows vehicle 10; none follows 11 or 12

    def kind(at: tuple[float, float]) -> str:
        return ScenarioRun.ghost_kind(np.array(at), vehicles, xy, observable, to_truth)

    assert kind((4.0, 0.0)) == "twin"
    assert kind((30.0, 3.0)) == "off"
    assert kind((61.0, 0.0)) == "unseen"
    assert kind((15.0, 0.0)) == "phantom"
    assert kind((GHOST_M + 0.5, 0.0)) == "phantom"
    assert ScenarioRun.ghost_kind(np.zeros(2), np.zeros(0), np.zeros((0, 2)), set(), {}) == (
        "phantom"
    )


def test_spurious_false_alarms_split_by_what_the_track_was() -> None:
    per = [
        {"label": "safe", "false_pairs": [{**_fp("spurious", None), "ghosts": ["twin"]}]},
        {
            "label": "safe",
            "false_pairs": [
                {**_fp("spurious", None), "ghosts": ["twin", "phantom"]},
                _fp("background", None),
            ],
        },
        {"label": "safe", "false_pairs": [_fp("spurious", None)]},  # from an older report
        {"label": "collision", "false_pairs": [{**_fp("spurious", None), "ghosts": ["off"]}]},
    ]
    got = false_alarm_causes(per)
    assert got["false_alarm_spurious"] == pytest.approx(3 / 3)
    assert got["false_alarm_spurious_twin"] == pytest.approx(2 / 3)
    assert got["false_alarm_spurious_phantom"] == pytest.approx(1 / 3)
    assert got["false_alarm_spurious_off"] == 0 and got["false_alarm_spurious_unseen"] == 0


def test_a_background_pair_with_a_vehicle_the_twin_removed_in_view_is_counted_apart() -> None:
    """``vanished`` on a false pair (a vehicle SUMO removed at its route's end while a camera
    saw it) counts the scenario under ``false_alarm_background_vanished`` too, for
    background pairs only."""
    per = [
        {"label": "safe", "false_pairs": [{**_fp("background", None), "vanished": ["b4"]}]},
        {"label": "safe", "false_pairs": [{**_fp("background", None), "vanished": []}]},
        {"label": "safe", "false_pairs": [{**_fp("following", None), "vanished": ["b2"]}]},
        {"label": "safe", "false_pairs": [_fp("background", None)]},  # a report of before
    ]
    got = false_alarm_causes(per)
    assert got["false_alarm_background_vanished"] == pytest.approx(1 / 4)
    assert got["false_alarm_background"] == pytest.approx(3 / 4)


def test_a_vehicle_vanishes_in_view_only_if_a_camera_saw_it_at_its_last_pose() -> None:
    """Vehicle 0 ends at frame 10 of 40 while seen: removed in view, at 0.5 s. Vehicle 1 ends
    at frame 10 too, but was last seen at frame 5 (it drove out of view first). Vehicle 2
    is there to the last frame."""
    from types import SimpleNamespace

    frames = np.concatenate([np.arange(11), np.arange(11), np.arange(41)])
    owner = np.repeat([0, 1, 2], [11, 11, 41])
    run = ScenarioRun.__new__(ScenarioRun)  # the scoring state alone, no pipeline
    run.truth = SimpleNamespace(  # type: ignore[assignment]
        pose_frame=frames, pose_vehicle=owner, pose=np.zeros((len(frames), 4)), fps=20.0
    )
    run.last_seen = {0: 0.5, 1: 0.25, 2: 2.0}
    assert run.vanished_in_view(0) == pytest.approx(0.5)
    assert run.vanished_in_view(1) is None
    assert run.vanished_in_view(2) is None


def _braking_run(speeds: np.ndarray, meeting: float) -> ScenarioRun:
    """A scoring state whose scripted offender (vehicle 0, at 20 fps) drives at ``speeds``."""
    from types import SimpleNamespace

    run = ScenarioRun.__new__(ScenarioRun)  # the scoring state alone, no pipeline
    n = len(speeds)
    pose = np.zeros((n, 4))
    pose[:, 3] = speeds
    run.truth = SimpleNamespace(  # type: ignore[assignment]
        pose_frame=np.arange(n),
        pose_vehicle=np.zeros(n, dtype=int),
        pose=pose,
        fps=20.0,
        vehicles=[SimpleNamespace(vid="s0")],
    )
    run.info = {"conflict": {"offender": "s0", "planned_meeting_t": meeting}}
    return run


def test_a_scripted_offender_brakes_when_its_speed_first_falls_faster_than_2_m_s2() -> None:
    """10 m/s to 6 s, then 4 m/s^2 of braking: it shows itself at 6 s. One holding its
    speed never does (a near miss by timing), and neither does one that only braked gently."""
    t = np.arange(200) / 20.0
    braking = np.where(t < 6.0, 10.0, np.maximum(10.0 - 4.0 * (t - 6.0), 0.0))
    assert _braking_run(braking, 7.0).offender_brakes() == pytest.approx(6.0, abs=0.1)
    assert _braking_run(np.full(200, 10.0), 7.0).offender_brakes() is None
    gentle = np.where(t < 6.0, 10.0, np.maximum(10.0 - 1.0 * (t - 6.0), 0.0))
    assert _braking_run(gentle, 7.0).offender_brakes() is None
    # Braking long before the planned meeting (a stop at a light) does not count.
    early = np.where(t < 1.0, 10.0, np.maximum(10.0 - 4.0 * (t - 1.0), 0.0))
    assert _braking_run(early, 9.0).offender_brakes() is None


def test_near_misses_warned_before_their_offender_braked_are_counted_apart() -> None:
    per = [
        {"label": "safe", "false_pairs": [{**_fp("near-miss", 1.2), "before_braking": True}]},
        {"label": "safe", "false_pairs": [{**_fp("near-miss", 1.2), "before_braking": False}]},
        {"label": "safe", "false_pairs": [{**_fp("near-collision", 0.6), "before_braking": True}]},
        {"label": "safe", "false_pairs": [_fp("background", None)]},
    ]
    got = false_alarm_causes(per)
    assert got["false_alarm_scripted_before_braking"] == pytest.approx(2 / 4)
    assert got["false_alarm_near_miss"] == pytest.approx(2 / 4)
