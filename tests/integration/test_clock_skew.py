"""Camera hosts whose clocks are off: the tracker measures each against its own, corrects small
steady offsets and flags one too far off (real processes, real Zenoh on 127.0.0.1)."""

from __future__ import annotations

import json
import re
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from tests.integration.conftest import free_endpoint, in_process_collisions, router_and_tracker

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.faults, pytest.mark.realtime]

REPO = Path(__file__).resolve().parents[2]
TICK_S = 0.05

# Per camera, (offset, drift): cam2's host half a second ahead, cam3's half a second behind,
# cam4's gaining 10 ms a second from 0.2 s ahead (about 0.5 s ahead at the end: the 12 s
# scenario plays in 24 s at half speed, after the detectors' 5 s start). cam4 starts well
# clear of the 0.1 s that a camera's first second leaves uncorrected (ClockConfig's
# warmup_deadband_s). From 0.1 s (plus the 0-50 ms drifted before frame 0), its first
# frames' measured offset, short by the transit (tens of milliseconds while four detectors
# start at once), can fall under 0.1 s: those frames go two slots late, uncorrected, and the
# correction that follows can put two of its frames in one slot. This test once failed in CI
# with `replaced` 1; that is the one way to it found, though six runs here (three with a core
# kept busy) did not repeat the failure.
SKEWS = {"cam2": (0.5, 0.0), "cam3": (-0.5, 0.0), "cam4": (0.2, 0.01)}


def _skewed_run(bus_suite: Path, info: dict[str, Any], tmp_path: Path) -> dict[str, Any]:
    """The collision scenario through every service, cameras 2-4 stamping with skewed clocks;
    half speed, queues deep and the tracker patient, so a slow moment loses no frame.

    Frame 0 is captured at the centre of a tracker slot, so every frame sits mid-slot and a
    corrected capture time puts it in the same slot as the in-process replay whenever the
    correction is right to within half a slot (25 ms). Started anywhere else, a frame a few
    milliseconds short of a slot's edge would go to the next slot when its camera's
    correction leaves it that much late (the measured offset is short by the transit, up to
    about 15 ms for the first frames), and the fused tracks would differ from the in-process
    replay's for a reason that is not the clocks' (this test failed that way about one run in
    three before frame 0 was put mid-slot)."""
    from vtwin.common.messages import decode_detections
    from vtwin.services.up import (
        ProcessGroup,
        UpOptions,
        child_env,
        mid_slot_start,
        start_services,
    )
    from vtwin.services.watch import Recorder

    endpoint = free_endpoint()
    site = bus_suite / "site.yaml"
    opts = UpOptions(
        site=site, listen=endpoint, db=tmp_path / "log.sqlite", max_wait_ms=5000, stall_s=5
    )
    group = ProcessGroup(child_env(endpoint), tmp_path / "logs")
    stamps: dict[str, list[float]] = {}
    offsets: list[tuple[float, dict[str, float]]] = []
    try:
        start_services(group, opts)
        with Recorder("twin", endpoint) as rec:
            rec.wait_for_services(("tracker", "collision", "logger"))
            rec.session.declare_subscriber(
                "vtwin/twin/cam/*/detections",
                lambda s: stamps.setdefault(
                    (m := decode_detections(s.payload.to_bytes())).cam, []
                ).append(m.t),
            )
            start_at = mid_slot_start(5.0)
            group.start(
                "signals",
                ["signals", "--site", str(site), "--truth", str(bus_suite / info["id"] /
                 "truth.msgpack"), "--start-at", f"{start_at:.3f}"],
            )  # fmt: skip
            for k in range(1, 5):
                cam = f"cam{k}"
                offset, drift = SKEWS.get(cam, (0.0, 0.0))
                group.start(
                    f"detector-{cam}",
                    ["detector", "--site", str(site), "--camera", cam, "--source",
                     str(bus_suite / info["id"] / f"{cam}.mp4"), "--start-at", f"{start_at:.3f}",
                     "--replay-speed", "0.5", "--queue", "60", "--clock-offset-s", str(offset),
                     "--clock-drift", str(drift)],
                    role="detector",
                )  # fmt: skip
            seen = 0
            deadline = time.time() + 120
            while group.running("detector") and time.time() < deadline:
                for st in rec.status.statuses():
                    if st.service == "tracker" and st.t > seen and st.offsets:
                        seen = st.t
                        offsets.append((st.t, dict(st.offsets)))
                time.sleep(0.2)
            assert not group.running("detector"), "the detectors did not finish in 120 s"
            time.sleep(6.0)  # the tracker's last slots wait up to 5 s for the cameras gone
            _, cols = rec.take()
            counts = rec.status.counts("tracker")
    finally:
        group.stop_all()
    return {
        "cols": cols,
        "counts": counts,
        "offsets": offsets,
        "start": min(stamps["cam1"]),
        "stamps": stamps,
        "start_at": start_at,
    }


def _first_warnings(msgs: list[Any], start: float) -> dict[tuple[int, int], float]:
    first: dict[tuple[int, int], float] = {}
    for m in sorted(msgs, key=lambda m: m.t):
        if m.p >= 0.5:
            first.setdefault(m.ids, round(m.t - start, 3))
    return first


def test_skewed_camera_clocks_are_measured_corrected_and_give_the_same_warnings(
    bus_suite: Path, tmp_path: Path
) -> None:
    """Cameras half a second ahead, half a second behind and drifting: the tracker reports
    each offset within 20 ms, and the collision messages warn the same pairs as the in-process
    replay of the same videos (unskewed by construction), each first warned within one tick
    of it."""
    manifest = json.loads((bus_suite / "manifest.json").read_text())
    info = next(s for s in manifest["scenarios"] if s["label"] == "collision")
    run = _skewed_run(bus_suite, info, tmp_path)
    counts, start = run["counts"], run["start"]
    # The stamps really were skewed: cam2's frame 0 half a second after cam1's.
    assert min(run["stamps"]["cam2"]) - start == pytest.approx(0.5, abs=0.01)
    assert min(run["stamps"]["cam3"]) - start == pytest.approx(-0.5, abs=0.01)
    # Measured: every status after the first seconds gives each offset within 20 ms.
    steady = [(t, o) for t, o in run["offsets"] if t > run["start_at"] + 2.0]
    assert len(steady) >= 10, run["offsets"]
    for t, o in steady:
        assert abs(o["cam1"]) < 0.02, o
        assert o["cam2"] == pytest.approx(0.5, abs=0.02), o
        assert o["cam3"] == pytest.approx(-0.5, abs=0.02), o
        # cam4's clock gains 10 ms a second from its detector's start, 0-5 s before frame 0.
        since = t - run["start_at"]
        o4, drift = SKEWS["cam4"]
        assert o4 + drift * since - 0.02 < o["cam4"] < o4 + drift * (since + 5.0) + 0.02, o
    assert counts.get("ticks") == int(info["duration_s"] * info["fps"]), counts
    assert counts.get("clock_off") == 0, counts
    # Every corrected frame went to its own slot: none after its slot, none two to a slot.
    assert counts.get("late") == 0 and counts.get("replaced") == 0, counts

    local = in_process_collisions(bus_suite, info, start)
    dist = _first_warnings([m for _, m in run["cols"]], start)
    here = _first_warnings(local, start)
    assert here, "the in-process replay warned nothing: nothing to compare"
    assert set(dist) == set(here), (dist, here, counts)
    for pair, t in here.items():
        assert abs(dist[pair] - t) <= TICK_S + 1e-6, (pair, dist[pair], t)
    err = {
        c: max(abs(o[c] - SKEWS[c][0]) for _, o in steady) for c in ("cam2", "cam3")
    }  # fmt: skip
    print(
        f"offsets measured (steady): cam2 within {err['cam2'] * 1e3:.1f} ms of +0.5 s, cam3 "
        f"within {err['cam3'] * 1e3:.1f} ms of -0.5 s, cam4 {steady[0][1]['cam4']:+.3f} -> "
        f"{steady[-1][1]['cam4']:+.3f} s; {len(here)} pair(s) warned in both, first warnings "
        f"{sorted((dist[k] - here[k]) * 1e3 for k in here)} ms apart; late "
        f"{counts.get('late')}, timed out {counts.get('timed_out')}, ticks {counts.get('ticks')}"
    )


def test_a_camera_whose_clock_is_too_far_off_is_flagged_and_not_fused_until_fixed(
    bus_suite: Path, tmp_path: Path
) -> None:
    """cam2's host 3 s ahead (more than --max-clock-offset-s 1): the tracker reports it
    ``clock``, does not wait for it or use its frames (counted ``clock_off``), logs why, and
    keeps ticking on cam1; once cam2's clock is right again it is up and used."""
    from vtwin.common.messages import DetectionsMessage, decode_status, decode_tracks, encode
    from vtwin.services.bus import Keys, ZenohOptions, open_session

    log_file = tmp_path / "tracker.log"
    with router_and_tracker(bus_suite / "site.yaml", log_file) as (endpoint, tracker):
        statuses: list[Any] = []
        ticks: list[Any] = []
        keys = Keys("twin")
        with open_session(ZenohOptions("client", (endpoint,))) as s:
            s.declare_subscriber(
                keys.status, lambda x: statuses.append(decode_status(x.payload.to_bytes()))
            )
            s.declare_subscriber(
                keys.tracks, lambda x: ticks.append(decode_tracks(x.payload.to_bytes()))
            )
            tokens = [
                s.liveliness().declare_token(keys.alive("detector", f"{c}/test"))
                for c in ("cam1", "cam2")
            ]
            deadline = time.time() + 20
            while not statuses and time.time() < deadline:
                time.sleep(0.1)

            def frames(seconds: float, cam2_ahead: float, seq0: int) -> None:
                for k in range(int(seconds / TICK_S)):
                    now = time.time()
                    for cam, ahead in (("cam1", 0.0), ("cam2", cam2_ahead)):
                        msg = DetectionsMessage(cam, seq0 + k, now + ahead, (1280, 720))
                        s.put(keys.detections(cam), encode(replace(msg, sent=now + ahead)))
                    time.sleep(TICK_S)

            frames(3.0, 3.0, 0)
            time.sleep(0.5)  # a status of while it was sending (cam1 not yet stalled)
            flagged = [st for st in statuses if st.service == "tracker"][-1]
            ticks_flagged = len(ticks)
            frames(2.0, 0.0, 60)
            time.sleep(0.5)  # a status of while it was sending (cam1 not yet stalled)
            fixed = [st for st in statuses if st.service == "tracker"][-1]
            for tok in tokens:
                tok.undeclare()
        assert tracker.poll() is None
        assert flagged.cams["cam2"] == "clock" and flagged.cams["cam1"] == "up", flagged
        assert flagged.offsets["cam2"] == pytest.approx(3.0, abs=0.05), flagged.offsets
        assert flagged.counts["clock_off"] >= 50, flagged.counts
        assert ticks_flagged >= 40, "cam1 was held up by the flagged camera"
        assert fixed.cams["cam2"] == "up" and abs(fixed.offsets["cam2"]) < 0.05, fixed
    log = log_file.read_text()
    assert re.search(
        r"camera cam2: clock \+(2\.9\d+|3\.0\d+) s off ours, more than "
        r"--max-clock-offset-s 1: its frames are not used",
        log,
    ), log
    assert "its frames used again" in log
