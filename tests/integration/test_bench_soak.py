"""`vtwin bench soak`, the short version CI keeps (the hour-long run is for the notes): the whole
pipeline on looping videos, what it reports, and that every collision message published is
stored once the detectors stop."""

from __future__ import annotations

import json

import pytest

from tests.helpers import vtwin

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.realtime]


def test_bench_soak_short_reports_memory_cpu_queues_and_nothing_lost() -> None:
    res = vtwin("bench", "soak", "--duration", "8", "--warmup", "3", "--json", timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout)
    assert set(out["processes_alive_at_end"]) == {"router", "logger", "collision", "tracker"}
    names = set(out["rss_kib_start"])
    assert {"tracker", "collision", "logger", "detector-cam1"} <= names
    assert set(out["cpu_cores"]) == names and 0 < out["cpu_share"] <= 1
    # Memory sampled between start and end (every 5 s at least), and growth over the second half.
    assert len(out["rss_kib_series"]) >= 2 and out["rss_kib_series"][0]["t_s"] < 1
    assert set(out["rss_kib_series"][-1]["rss_kib"]) == names
    assert set(out["rss_growth_second_half"]) == names and set(out["private_growth"]) == names
    for name, mem in out["kib_end"].items():  # private, files and shared make up the whole
        assert mem["private"] + mem["file"] + mem["shared"] == mem["rss"], name
    assert all(v >= 1 for k, v in out["queue_high"].items() if k.startswith("tracker/"))
    assert out["collision_published"] > 0
    assert out["collision_published"] == out["collision_stored"], out
