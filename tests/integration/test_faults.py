"""Faults injected into real processes: what was published is stored, exactly once."""

from __future__ import annotations

import json
import signal
import sqlite3
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from tests.integration.conftest import free_endpoint

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.faults, pytest.mark.realtime]


@contextmanager
def running_scenario(
    bus_suite: Path,
    tmp_path: Path,
    wait_for: int,
    replay_speed: float = 1.0,
    sources: dict[str, str] | None = None,
) -> Iterator[Any]:
    """All services of the demo's collision scenario as processes, a recording client, and the
    detectors started; yields once ``wait_for`` collision messages have arrived (``0``: once
    tracks flow). ``sources`` replaces some cameras' videos. Stops every process it started."""
    from vtwin.services.up import (
        ProcessGroup,
        UpOptions,
        child_env,
        start_detectors,
        start_services,
    )
    from vtwin.services.watch import Recorder

    manifest = json.loads((bus_suite / "manifest.json").read_text())
    info = next(s for s in manifest["scenarios"] if s["label"] == "collision")
    endpoint = free_endpoint()
    opts = UpOptions(
        site=bus_suite / "site.yaml",
        listen=endpoint,
        db=tmp_path / "log.sqlite",
        replay_speed=replay_speed,
    )
    group = ProcessGroup(child_env(endpoint), tmp_path / "logs")
    pairs = [(f"cam{k}", str(bus_suite / info["id"] / f"cam{k}.mp4")) for k in range(1, 5)]
    pairs = [(cam, (sources or {}).get(cam, src)) for cam, src in pairs]
    try:
        start_services(group, opts)
        with Recorder("twin", endpoint) as rec:
            rec.wait_for_services(("tracker", "collision", "logger"))
            start_detectors(group, opts, pairs, time.time() + 4.0)
            deadline = time.time() + 40
            while time.time() < deadline and (
                len(rec.collisions) < wait_for or (wait_for == 0 and not rec.tracks)
            ):
                time.sleep(0.05)
            if wait_for:
                assert rec.collisions, "no collision message before the fault"
            else:
                assert rec.tracks, "no tracks before the fault"
            yield SimpleNamespace(group=group, rec=rec, opts=opts, endpoint=endpoint)
    finally:
        group.stop_all()


def _kill(group: Any, role: str) -> None:
    (child,) = [c for c in group.children if c.role == role and c.proc.poll() is None]
    child.proc.send_signal(signal.SIGKILL)
    child.proc.wait()


def _until(what: str, cond: Any, timeout: float) -> float:
    """Seconds until ``cond()`` holds (polled every 20 ms); fails the test after ``timeout``."""
    t0 = time.time()
    while not cond():
        if time.time() - t0 > timeout:
            raise AssertionError(f"{what}: not within {timeout:.0f} s")
        time.sleep(0.02)
    return time.time() - t0


def _tracker_status(rec: Any, after: float) -> Any:
    """The newest tracker status published after wall time ``after`` (None if none yet)."""
    sts = [s for s in rec.status.statuses() if s.service == "tracker" and s.t > after]
    return max(sts, key=lambda s: s.t) if sts else None


def _cam_state(rec: Any, cam: str, after: float) -> str | None:
    st = _tracker_status(rec, after)
    return st.cams.get(cam) if st is not None else None


def test_logger_killed_mid_scenario_and_restarted_stores_every_message_once(
    bus_suite: Path, tmp_path: Path
) -> None:
    """kill -9 the logger while collision messages flow, restart it on the same file: the
    collision service's AdvancedPublisher cache and the logger's history query fill the gap."""
    db = tmp_path / "log.sqlite"
    with running_scenario(bus_suite, tmp_path, wait_for=5, replay_speed=0.5) as run:
        group, rec = run.group, run.rec
        _kill(group, "logger")
        killed_at = len(rec.collisions)
        # Down until messages were published without it (not a fixed time: a slow machine
        # may publish nothing in a second or two), and at least 1.5 s.
        time.sleep(1.5)
        _until(
            "collision messages while the logger is down",
            lambda: len(rec.collisions) > killed_at + 2,
            20,
        )  # noqa: E501
        missed_while_down = len(rec.collisions) - killed_at
        restarted = time.time()
        group.start("logger-2", ["logger", "--db", str(db), "--site", str(run.opts.site)], "logger")
        while group.running("detector"):
            time.sleep(0.1)
        time.sleep(2.0)
        _, cols = rec.take()
    sent = {(round(m.t, 6), m.ids) for _, m in cols}
    with sqlite3.connect(db) as con:
        rows = con.execute("SELECT t, a, b, received FROM collision").fetchall()
    stored = [(round(t, 6), (a, b)) for t, a, b, _ in rows]
    assert len(stored) == len(set(stored)), "a message stored twice"
    assert set(stored) == sent, f"lost {len(sent - set(stored))} of {len(sent)}"
    assert missed_while_down > 0, "the logger was down while nothing was published"
    # Some rows were recovered after the restart from messages published before it.
    recovered = [r for r in rows if r[3] >= restarted and r[0] < restarted]
    assert recovered
    print(
        f"published {len(sent)}, stored {len(stored)}, {missed_while_down} published while the "
        f"logger was down, {len(recovered)} recovered after the restart"
    )


def test_router_killed_and_restarted_services_reconnect_and_nothing_is_lost(
    bus_suite: Path, tmp_path: Path
) -> None:
    """kill -9 the router while collision messages flow and start a new one on the same
    endpoint: every service reconnects by itself, and every collision message the collision
    service published (its own count) ends up in the database once."""
    from vtwin.services.router import wait_for_endpoint

    db = tmp_path / "log.sqlite"
    with running_scenario(bus_suite, tmp_path, wait_for=3) as run:
        group, rec = run.group, run.rec
        _kill(group, "router")
        time.sleep(1.0)
        t_restart = time.time()
        group.start("router-2", ["router", "--listen", run.endpoint], "router")
        assert wait_for_endpoint(run.endpoint, 15)
        ticks_before = len(rec.tracks)
        # Every service is back: fresh status from each, and ticks flow again.
        back: dict[str, float] = {}
        deadline = time.time() + 20
        while time.time() < deadline and len(back) < 4:
            for st in rec.status.statuses():
                if st.t > t_restart + 0.5:
                    back.setdefault(st.service, time.time() - t_restart)
            time.sleep(0.1)
        while group.running("detector"):
            time.sleep(0.1)
        time.sleep(2.5)
        ticks_after = len(rec.tracks) - ticks_before
        published = rec.status.counts("collision").get("published", 0)
    assert set(back) >= {"tracker", "collision", "logger", "detector"}, back
    assert ticks_after > 0, "no tracks after the router came back"
    with sqlite3.connect(db) as con:
        rows = con.execute("SELECT t, a, b FROM collision").fetchall()
    assert len(rows) == len(set(rows))
    assert published > 0 and len(rows) == published, f"published {published}, stored {len(rows)}"
    print(f"published {published}, stored {len(rows)}; back after {back}")


def test_stopped_detector_is_reported_down_within_about_a_second_and_comes_back(
    bus_suite: Path, tmp_path: Path
) -> None:
    """SIGSTOP one detector: the tracker stops waiting for it (ticks keep coming from the other
    three cameras without waiting out each slot), status says the camera is not up within
    about a second (the Zenoh lease is 1 s), and SIGCONT brings it back up."""
    with running_scenario(bus_suite, tmp_path, wait_for=0, replay_speed=0.5) as run:
        group, rec = run.group, run.rec
        _until("cam2 up", lambda: _cam_state(rec, "cam2", 0) == "up", 10)
        (det,) = [c for c in group.children if c.name == "detector-cam2"]
        t_stop = time.time()
        det.proc.send_signal(signal.SIGSTOP)
        try:
            # Status is published once a second: what counts is the first status that says so.
            to_stalled = _until(
                "cam2 not up", lambda: _cam_state(rec, "cam2", t_stop) not in (None, "up"), 5
            )
            to_down = _until("cam2 down", lambda: _cam_state(rec, "cam2", t_stop) == "down", 5)
            st0 = _tracker_status(rec, t_stop)
            n0 = len(rec.tracks)
            time.sleep(2.0)
            st1 = _tracker_status(rec, st0.t)
            ticks = len(rec.tracks) - n0
        finally:
            t_cont = time.time()
            det.proc.send_signal(signal.SIGCONT)
        back = _until("cam2 up again", lambda: _cam_state(rec, "cam2", t_cont) == "up", 10)
    assert st1 is not None and st1.cams["cam2"] == "down"
    assert all(st1.cams[c] == "up" for c in ("cam1", "cam3", "cam4")), st1.cams
    # 2 s of 20 fps video at half speed is 20 ticks; none waited out for the stopped camera.
    assert ticks >= 15, ticks
    assert st1.counts["timed_out"] - st0.counts["timed_out"] <= 4
    print(
        f"SIGSTOP: status not up after {to_stalled:.2f} s, down after {to_down:.2f} s;"
        f" {ticks} ticks in 2 s without it; SIGCONT: up again after {back:.2f} s"
    )


def test_tracker_killed_and_restarted_the_pipeline_resumes(bus_suite: Path, tmp_path: Path) -> None:
    """kill -9 the tracker and start a new one: tracks (fresh ids, seq from 0) and collision
    ticks resume, and the collision service's status shows the tracker down, then up, and
    counts the restart."""
    with running_scenario(bus_suite, tmp_path, wait_for=0, replay_speed=0.5) as run:
        group, rec = run.group, run.rec

        def collision_status(after: float) -> Any:
            sts = [s for s in rec.status.statuses() if s.service == "collision" and s.t > after]
            return sts[0] if sts else None

        _until("collision ticks", lambda: (collision_status(0) or _Empty).counts.get("ticks"), 10)
        _kill(group, "tracker")
        t_kill = time.time()
        down = _until(
            "status: tracker down",
            lambda: (collision_status(t_kill) or _Empty).info.get("tracker") == "down",
            5,
        )
        t_restart = time.time()
        group.start("tracker-2", ["tracker", "--site", str(run.opts.site)], "tracker")
        resumed = _until(
            "tracks again", lambda: any(a > t_restart for a, _ in list(rec.tracks)), 30
        )
        st = None

        def restarted() -> bool:
            nonlocal st
            st = collision_status(t_restart + resumed)
            return (
                st is not None
                and st.info.get("tracker") == "up"
                and st.counts.get("tracker_restarts", 0) >= 1
            )

        _until("status: tracker up and restart counted", restarted, 10)
        new = [m for a, m in list(rec.tracks) if a > t_restart]
        trackers = {s.instance for s in rec.status.statuses() if s.service == "tracker"}
    assert new[0].seq == 0, "the new tracker's first tick"
    assert len(trackers) == 2, trackers
    assert st is not None and st.counts["ticks"] > 0
    print(
        f"tracker kill -9: status down after {down:.2f} s; a new tracker's first tracks"
        f" {resumed:.2f} s after its start; {len(new)} ticks from it"
    )


def test_collision_service_killed_and_restarted_nothing_received_is_lost(
    bus_suite: Path, tmp_path: Path
) -> None:
    """kill -9 the collision service mid-scenario and start a new one: collision messages
    resume from the new instance, and every message a client received (from either instance)
    is in the database exactly once."""
    db = tmp_path / "log.sqlite"
    with running_scenario(bus_suite, tmp_path, wait_for=3, replay_speed=0.5) as run:
        group, rec = run.group, run.rec
        _kill(group, "collision")
        t_kill = time.time()
        time.sleep(1.0)
        group.start("collision-2", ["collision", "--site", str(run.opts.site)], "collision")

        def new_instance_ticks() -> bool:
            sts = [s for s in rec.status.statuses() if s.service == "collision" and s.t > t_kill]
            return bool(sts) and sts[0].counts.get("ticks", 0) > 0

        resumed = _until("collision ticks from the new instance", new_instance_ticks, 30)
        while group.running("detector"):
            time.sleep(0.1)
        time.sleep(2.0)
        _, cols = rec.take()
        instances = {s.instance for s in rec.status.statuses() if s.service == "collision"}
    after = [m for a, m in cols if a > t_kill + resumed]
    sent = {(round(m.t, 6), m.ids) for _, m in cols}
    with sqlite3.connect(db) as con:
        rows = con.execute("SELECT t, a, b FROM collision").fetchall()
    stored = [(round(t, 6), (a, b)) for t, a, b in rows]
    assert len(instances) == 2, instances
    assert after, "no collision message from the new instance"
    assert len(stored) == len(set(stored)), "a message stored twice"
    assert set(stored) == sent, f"received {len(sent)}, stored {len(stored)}"
    print(
        f"collision kill -9: new instance ticking {resumed:.2f} s after its start;"
        f" received {len(sent)}, stored {len(stored)} ({len(after)} from the new instance)"
    )


class _Empty:
    counts: dict[str, int] = {}
    info: dict[str, str] = {}


def test_a_source_that_cannot_be_opened_or_ends_stops_only_its_camera(
    bus_suite: Path, tmp_path: Path
) -> None:
    """cam3's video is not a video: its detector exits 1 naming the source; cam4's video ends
    after 2 s: its detector ends, status shows it down; cam1 and cam2 go on and collision
    messages keep flowing into the database."""
    import cv2

    manifest = json.loads((bus_suite / "manifest.json").read_text())
    sid = next(s["id"] for s in manifest["scenarios"] if s["label"] == "collision")
    broken = tmp_path / "cam3.mp4"
    broken.write_bytes(b"\x00\x00\x00\x18ftypmp42 not really a video")
    short = tmp_path / "cam4.mp4"
    cap = cv2.VideoCapture(str(bus_suite / sid / "cam4.mp4"))
    out = None
    for _ in range(40):  # 2 s of 20 fps
        ok, frame = cap.read()
        assert ok
        if out is None:
            h, w = frame.shape[:2]
            out = cv2.VideoWriter(str(short), cv2.VideoWriter_fourcc(*"mp4v"), 20.0, (w, h))
        out.write(frame)
    assert out is not None
    out.release()
    cap.release()
    db = tmp_path / "log.sqlite"
    sources = {"cam3": str(broken), "cam4": str(short)}
    with running_scenario(bus_suite, tmp_path, wait_for=0, sources=sources) as run:
        group, rec = run.group, run.rec
        (cam3,) = [c for c in group.children if c.name == "detector-cam3"]
        (cam4,) = [c for c in group.children if c.name == "detector-cam4"]
        _until("cam3's detector exits", lambda: cam3.proc.poll() is not None, 20)
        _until("cam4's video ends", lambda: cam4.proc.poll() is not None, 20)
        t_end = time.time()
        state = _until(
            "status: cam3 and cam4 down, cam1 and cam2 up",
            lambda: (
                (st := _tracker_status(rec, t_end)) is not None
                and st.cams == {"cam1": "up", "cam2": "up", "cam3": "down", "cam4": "down"}
            ),
            5,
        )
        n0 = len(rec.tracks)
        while group.running("detector"):
            time.sleep(0.1)
        ticks_after = len(rec.tracks) - n0
        time.sleep(2.0)
        _, cols = rec.take()
    log3 = (tmp_path / "logs" / "detector-cam3.log").read_text()
    assert cam3.proc.returncode == 1
    assert f"source {str(broken)!r}: OpenCV cannot open it" in log3
    assert cam4.proc.returncode == 0
    assert ticks_after > 100, "cam1 and cam2 went on"
    with sqlite3.connect(db) as con:
        stored = set(con.execute("SELECT t, a, b FROM collision").fetchall())
    assert cols and stored == {(m.t, *m.ids) for _, m in cols}
    print(
        f"cam3 unopenable, cam4 ended: status right {state:.2f} s after; {ticks_after} ticks"
        f" from cam1+cam2 afterwards; {len(cols)} collision messages, all stored"
    )
