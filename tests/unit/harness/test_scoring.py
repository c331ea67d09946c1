"""Scoring figures computed from per-scenario reports."""

from __future__ import annotations

from typing import Any

import pytest

from vtwin.harness.scoring import seen_in_time


def _col(seen_s: float, lead_s: float | None) -> dict[str, Any]:
    return {"seen_s": seen_s, "lead_s": lead_s, "warned_before": lead_s is not None}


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


def test_seen_in_time_without_such_collisions_says_none() -> None:
    got = seen_in_time([{"collisions": [_col(1.0, 0.5)]}], 3.0)
    assert got["collisions"] == 0 and got["collision_recall"] is None
    assert got["median_lead_s"] is None
