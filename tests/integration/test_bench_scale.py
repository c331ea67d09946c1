"""`vtwin bench scale`, short: replayed detections from 8 cameras into one tracker, 2 sites on
one bus with one logger, and (as root, with iproute2) two hosts with the link cut. Timing is
reported, not asserted; what is asserted holds on any machine: every tick made from the
replayed frames, every collision message stored once, nothing lost across the cut."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import vtwin

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.realtime]


def test_bench_scale_short() -> None:
    res = vtwin(
        "bench", "scale", "--cameras", "8", "--sites", "2", "--seconds", "4", "--json",
        timeout=600,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout)
    eight = out["cameras"]["8"]
    for key in ("keeps_up", "tick_ms_p50", "tick_ms_p99", "tracker_cpu"):
        assert key in eight
    assert eight["frames"] == 80 and eight["ticks"] >= 78, eight
    assert eight["messages_per_s"] == 8 * 20
    assert eight["dropped"] == 0 and 0 < eight["tick_ms_p50"] <= eight["tick_ms_p99"]
    sites = out["sites"]
    assert sites["sites"] == 2 and sites["published"] > 0, sites
    assert sites["every_message_stored_once"] and sites["duplicates"] == 0, sites
    hosts = out["hosts"]
    if os.geteuid() != 0 or shutil.which("ip") is None:
        assert "skipped" in hosts
        return
    assert hosts["published"] > 0 and hosts["nothing_lost"], hosts
    # Frames sent while the link was down could not cross (live data is not replayed).
    assert hosts["detections_received"] < hosts["detections_sent"], hosts
    print(json.dumps(out))


def test_replayed_detections_name_their_classes_as_the_detector_does(bus_suite: Path) -> None:
    """The scale bench's messages are a detector's: boxes of each vehicle's class, with the
    model's class names (fusion places a bus by its class)."""
    from vtwin.benchmarks.scale import make_replay
    from vtwin.common.detection import TWIN_CLASSES
    from vtwin.common.messages import decode_detections

    replay = make_replay(bus_suite, bus_suite / "site.yaml", 1000.0, seconds=2.0)
    msgs = [decode_detections(p) for row in replay.payloads for p in row]
    assert all(m.classes == dict(enumerate(TWIN_CLASSES)) for m in msgs)
    cls = np.concatenate([m.boxes[:, 5] for m in msgs])
    assert len(cls) and set(np.unique(cls)) <= set(range(len(TWIN_CLASSES)))
