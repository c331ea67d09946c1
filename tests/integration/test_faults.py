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

pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.faults]


@contextmanager
def running_scenario(bus_suite: Path, tmp_path: Path, wait_for: int) -> Iterator[Any]:
    """All services of the demo's collision scenario as processes, a recording client, and the
    detectors started; yields once ``wait_for`` collision messages have arrived. Stops every
    process it started."""
    from services.demo import Recorder
    from services.up import ProcessGroup, UpOptions, child_env, start_detectors, start_services

    manifest = json.loads((bus_suite / "manifest.json").read_text())
    info = next(s for s in manifest["scenarios"] if s["label"] == "collision")
    endpoint = free_endpoint()
    opts = UpOptions(site=bus_suite / "site.yaml", listen=endpoint, db=tmp_path / "log.sqlite")
    group = ProcessGroup(child_env(endpoint), tmp_path / "logs")
    pairs = [(f"cam{k}", str(bus_suite / info["id"] / f"cam{k}.mp4")) for k in range(1, 5)]
    try:
        start_services(group, opts)
        with Recorder("twin", endpoint) as rec:
            rec.wait_for_services(("tracker", "collision", "logger"))
            start_detectors(group, opts, pairs, time.time() + 4.0)
            deadline = time.time() + 40
            while len(rec.collisions) < wait_for and time.time() < deadline:
                time.sleep(0.05)
            assert rec.collisions, "no collision message before the fault"
            yield SimpleNamespace(group=group, rec=rec, opts=opts, endpoint=endpoint)
    finally:
        group.stop_all()


def _kill(group: Any, role: str) -> None:
    (child,) = [c for c in group.children if c.role == role and c.proc.poll() is None]
    child.proc.send_signal(signal.SIGKILL)
    child.proc.wait()


def test_logger_killed_mid_scenario_and_restarted_stores_every_message_once(
    bus_suite: Path, tmp_path: Path
) -> None:
    """kill -9 the logger while collision messages flow, restart it on the same file: the
    collision service's AdvancedPublisher cache and the logger's history query fill the gap."""
    db = tmp_path / "log.sqlite"
    with running_scenario(bus_suite, tmp_path, wait_for=5) as run:
        group, rec = run.group, run.rec
        _kill(group, "logger")
        killed_at = len(rec.collisions)
        time.sleep(1.5)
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
    from services.router import wait_for_endpoint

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
